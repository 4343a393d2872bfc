//! One suite for both implementations of the scheduler's queue interface (`JobQueue`): the local
//! spool queue (two daemons on one folder) and the farm's PostgreSQL queue (two hosts, each with
//! its own spool, on one schema). Each test runs against both.

mod common;

use common::pg::{Schema, URL};
use lampshade::farm::intake::SizeCaps;
use lampshade::farm::queue::host::HostQueue;
use lampshade::farm::queue::local::LocalQueue;
use lampshade::farm::queue::{JobQueue, SharedQueue, WorkingPrinter};
use lampshade::farm::spool::{ClaimedJob, Dropped, JobState, Spool};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio_util::sync::CancellationToken;

/// One host on the queue under test.
struct Host {
    queue: Arc<dyn JobQueue>,
    spool: Spool,
}

/// Two hosts on one queue, and what keeps it alive.
struct Bench {
    hosts: Vec<Host>,
    /// How to start host `k` again on its own spool (a restart after a crash).
    again: Box<dyn Fn(usize) -> Host + Send>,
    _keep: Vec<Box<dyn std::any::Any + Send>>,
    stop: CancellationToken,
    /// The database schema, for the PostgreSQL queue.
    schema: Option<String>,
}

impl Drop for Bench {
    fn drop(&mut self) {
        self.stop.cancel();
    }
}

#[derive(Clone, Copy, Debug)]
enum Kind {
    Local,
    Postgres,
}

fn printers() -> Vec<WorkingPrinter> {
    vec![WorkingPrinter { name: "vat-1".into(), material: "standard".into() }]
}

async fn bench(kind: Kind) -> Bench {
    let stop = CancellationToken::new();
    match kind {
        Kind::Local => {
            // Two daemons on one folder: one spool root, so one inbox both see.
            let tmp = tempfile::tempdir().unwrap();
            let root = tmp.path().to_path_buf();
            let make = move |_k: usize| {
                let spool = Spool::open(&root).unwrap();
                Host { queue: Arc::new(LocalQueue::new(spool.clone())), spool }
            };
            let hosts = vec![make(0), make(1)];
            Bench { hosts, again: Box::new(make), _keep: vec![Box::new(tmp)], stop, schema: None }
        }
        Kind::Postgres => {
            let schema = Schema::new("jq");
            let tmps: Vec<_> = (0..2).map(|_| tempfile::tempdir().unwrap()).collect();
            let roots: Vec<PathBuf> = tmps.iter().map(|t| t.path().to_path_buf()).collect();
            let name = schema.0.clone();
            let rt = tokio::runtime::Handle::current();
            let st = stop.clone();
            let make = move |k: usize| {
                let (roots, name, st) = (roots.clone(), name.clone(), st.clone());
                // Connecting is async; the harness builds hosts from sync code, so on a thread.
                let rt = rt.clone();
                std::thread::spawn(move || {
                    rt.block_on(async move {
                        let q = SharedQueue::connect(URL, &name, &format!("h{k}"), Duration::from_secs(5))
                            .await
                            .unwrap();
                        let spool = Spool::open(&roots[k]).unwrap();
                        let hq = HostQueue::new(q, spool.clone());
                        tokio::spawn(hq.clone().run_mirror(st.child_token()));
                        Host { queue: hq, spool }
                    })
                })
                .join()
                .unwrap()
            };
            let hosts = vec![make(0), make(1)];
            let name = Some(schema.0.clone());
            let keep: Vec<Box<dyn std::any::Any + Send>> = vec![Box::new(schema), Box::new(tmps)];
            Bench { hosts, again: Box::new(make), _keep: keep, stop, schema: name }
        }
    }
}

/// Put a pair into `host`'s inbox (the same bytes for the same stem) and name it as the watcher does.
fn drop_pair(host: &Host, stem: &str) -> Dropped {
    let png = host.spool.inbox.join(format!("{stem}.png"));
    let stl = host.spool.inbox.join(format!("{stem}.stl"));
    std::fs::write(&png, format!("photo of {stem}").repeat(50)).unwrap();
    std::fs::write(&stl, format!("solid {stem}\nendsolid {stem}\n")).unwrap();
    Dropped::Files { stem: stem.into(), files: vec![png, stl] }
}

/// Intake, then claim until the queue gives nothing more.
async fn take_all(host: &Host, ready: Vec<Dropped>) -> Vec<ClaimedJob> {
    let mut got = host.queue.intake(ready, &SizeCaps::default()).await;
    loop {
        let more = host.queue.claim(&printers(), 4).await;
        if more.is_empty() {
            return got;
        }
        got.extend(more);
    }
}

fn inbox_is_empty(host: &Host) -> bool {
    std::fs::read_dir(&host.spool.inbox).unwrap().next().is_none()
}

async fn each_pair_seen_by_both_hosts_is_claimed_once(kind: Kind) {
    let b = bench(kind).await;
    let stems: Vec<String> = (0..6).map(|k| format!("shade{k}")).collect();
    // Both hosts see every pair (a shared drop folder, or the same pair dropped on each).
    let ready: Vec<Vec<Dropped>> =
        b.hosts.iter().map(|h| stems.iter().map(|s| drop_pair(h, s)).collect()).collect();
    let mut ready = ready.into_iter();
    let (r0, r1) = (ready.next().unwrap(), ready.next().unwrap());
    let (a, c) = tokio::join!(take_all(&b.hosts[0], r0), take_all(&b.hosts[1], r1));
    let mut count: HashMap<String, usize> = HashMap::new();
    for j in a.iter().chain(c.iter()) {
        assert_eq!(j.record.state, JobState::Claimed, "{kind:?}: {}", j.id());
        assert_eq!(j.record.inputs.image.as_deref(), Some(format!("{}.png", j.record.stem).as_str()));
        *count.entry(j.record.stem.clone()).or_default() += 1;
    }
    for s in &stems {
        assert_eq!(count.get(s), Some(&1), "{kind:?}: {s} claimed {:?} times: {count:?}", count.get(s));
    }
    assert_eq!(count.len(), stems.len(), "{kind:?}: {count:?}");
    // The queue holds them now: nothing is left in the inboxes to be taken again.
    assert!(b.hosts.iter().all(inbox_is_empty), "{kind:?}: inputs left in an inbox");
    let (a2, c2) = tokio::join!(take_all(&b.hosts[0], vec![]), take_all(&b.hosts[1], vec![]));
    assert!(a2.is_empty() && c2.is_empty(), "{kind:?}: claimed again");
}

async fn a_printed_job_is_never_claimed_again(kind: Kind) {
    let b = bench(kind).await;
    let d = drop_pair(&b.hosts[0], "lamp");
    let mut got = take_all(&b.hosts[0], vec![d]).await;
    assert_eq!(got.len(), 1, "{kind:?}");
    let mut job = got.pop().unwrap();
    let q = &b.hosts[0].queue;
    q.start_print(&job.record, "vat-1").await.unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    job.transition(JobState::Printing, "printing on vat-1").unwrap();
    job.record.copies_done = 1;
    let rec = job.record.clone();
    let dir = job.finish_done(&b.hosts[0].spool).unwrap_or_else(|_| panic!("{kind:?}: finish"));
    q.finished(&rec, &dir);
    assert!(dir.join("inputs").join("lamp.stl").exists(), "{kind:?}: {}", dir.display());
    assert_eq!(q.unstarted(), 0, "{kind:?}: the ended job still counts as waiting to start");
    let (a, c) = tokio::join!(take_all(&b.hosts[0], vec![]), take_all(&b.hosts[1], vec![]));
    assert!(a.is_empty() && c.is_empty(), "{kind:?}: a printed job was claimed again");
}

async fn a_restarted_host_keeps_its_jobs_and_retakes_a_started_print(kind: Kind) {
    let b = bench(kind).await;
    let ready = vec![drop_pair(&b.hosts[0], "bell"), drop_pair(&b.hosts[0], "drum")];
    let got = take_all(&b.hosts[0], ready).await;
    assert_eq!(got.len(), 2, "{kind:?}");
    let (mut printing, waiting) = {
        let mut it = got.into_iter();
        (it.next().unwrap(), it.next().unwrap())
    };
    let q = b.hosts[0].queue.clone();
    q.start_print(&printing.record, "vat-1").await.unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    printing.transition(JobState::Printing, "printing on vat-1").unwrap();
    let ids = [printing.id().to_string(), waiting.id().to_string()];
    // The host dies: its locks go with it.
    drop((printing, waiting));
    let again = (b.again)(0);
    let found = {
        let spool = again.spool.clone();
        tokio::task::spawn_blocking(move || spool.adopt_orphans()).await.unwrap().unwrap()
    };
    let mut kept = Vec::new();
    for mut job in found {
        if again.queue.keep_found(&mut job).await {
            kept.push(job);
        }
    }
    let mut kept_ids: Vec<String> = kept.iter().map(|j| j.id().to_string()).collect();
    kept_ids.sort();
    let mut want = ids.to_vec();
    want.sort();
    assert_eq!(kept_ids, want, "{kind:?}: the restarted host lost its jobs");
    let started = kept.iter().find(|j| j.id() == ids[0]).unwrap();
    assert_eq!(started.record.state, JobState::Printing, "{kind:?}");
    // Its printer proves the print: the host takes it back and may print it again.
    assert!(again.queue.retake(started).await.unwrap(), "{kind:?}: retake refused");
    again.queue.start_print(&started.record, "vat-1").await.unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    // Nobody else takes either meanwhile.
    let other = take_all(&b.hosts[1], vec![]).await;
    assert!(other.is_empty(), "{kind:?}: another host claimed a held job");
}

async fn an_interrupted_job_stays_this_hosts_until_an_operator_retries_it(kind: Kind) {
    let b = bench(kind).await;
    let d = drop_pair(&b.hosts[0], "cone");
    let mut job = take_all(&b.hosts[0], vec![d]).await.pop().expect("claimed");
    let q = b.hosts[0].queue.clone();
    q.start_print(&job.record, "vat-1").await.unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    job.transition(JobState::Printing, "printing on vat-1").unwrap();
    let id = job.id().to_string();
    // Interrupted here before the database hears of it (it still says printing, on this host).
    assert!(q.released(std::slice::from_ref(&id)).await.is_empty(), "{kind:?}: released while printing");
    job.transition(JobState::Interrupted, "vat-1: the printer stopped answering").unwrap();
    if let Some(s) = &b.schema {
        // The interruption reaches the database through the host's mirror.
        let t = std::time::Instant::now();
        let interrupted = format!("SELECT count(*) FROM {s}.jobs WHERE state = 'interrupted'");
        while common::pg::sql(&interrupted)[0].get::<_, i64>(0) != 1 {
            assert!(t.elapsed() < Duration::from_secs(10), "interrupted state never written");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    assert!(q.released(std::slice::from_ref(&id)).await.is_empty(), "{kind:?}: released unasked");
    assert!(take_all(&b.hosts[1], vec![]).await.is_empty(), "{kind:?}: taken while interrupted");
    let Some(s) = &b.schema else { return }; // one host: only its own operator retries it
    let op = SharedQueue::connect(URL, s, "operator", Duration::from_secs(5)).await.unwrap();
    assert!(op.retry(&id).await.unwrap());
    assert_eq!(q.released(std::slice::from_ref(&id)).await, vec![id.clone()], "{kind:?}");
    let other = take_all(&b.hosts[1], vec![]).await;
    assert_eq!(other.iter().map(|j| j.id()).collect::<Vec<_>>(), [id.as_str()]);
    // Claimed elsewhere now: still not the first host's.
    assert_eq!(q.released(std::slice::from_ref(&id)).await, vec![id.clone()], "{kind:?}");
}

async fn a_retry_here_while_the_interruption_waits_for_the_database_prints_under_the_retrys_lease(
    kind: Kind,
) {
    let b = bench(kind).await;
    let d = drop_pair(&b.hosts[0], "vase");
    let mut job = take_all(&b.hosts[0], vec![d]).await.pop().expect("claimed");
    let q = b.hosts[0].queue.clone();
    q.start_print(&job.record, "vat-1").await.unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    job.transition(JobState::Printing, "printing on vat-1").unwrap();
    // The database refuses the host's write of `interrupted` for now (as when it drops every
    // connection just as the print stops), so that write waits in the host's mirror.
    if let Some(s) = &b.schema {
        common::pg::sql(&format!("CREATE TABLE {s}.outage ()"));
        common::pg::sql(&format!("INSERT INTO {s}.outage DEFAULT VALUES"));
        common::pg::sql(&format!("CREATE SEQUENCE {s}.refusals"));
        common::pg::sql(&format!(
            "CREATE FUNCTION {s}.refuse() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN
                 IF NEW.state = 'interrupted' AND EXISTS (SELECT 1 FROM {s}.outage) THEN
                     PERFORM nextval('{s}.refusals');
                     RAISE EXCEPTION 'the database is going away';
                 END IF;
                 RETURN NEW;
             END $$"
        ));
        common::pg::sql(&format!(
            "CREATE TRIGGER refuse BEFORE UPDATE ON {s}.jobs FOR EACH ROW EXECUTE FUNCTION {s}.refuse()"
        ));
    }
    job.transition(JobState::Interrupted, "vat-1 cannot prove which layer it finished").unwrap();
    if let Some(s) = &b.schema {
        let t = std::time::Instant::now();
        let tried = format!("SELECT count(*) FROM {s}.refusals WHERE is_called");
        while common::pg::sql(&tried)[0].get::<_, i64>(0) == 0 {
            assert!(t.elapsed() < Duration::from_secs(10), "the interruption was never written");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    // Meanwhile this host's operator retries it here, as the scheduler does, and the database is back.
    assert!(q.retake(&job).await.unwrap_or_else(|e| panic!("{kind:?}: {e}")), "{kind:?}: retake refused");
    job.record.last_finished_layer = None;
    job.record.error = None;
    job.transition(JobState::Queued, "retry requested by the operator").unwrap();
    if let Some(s) = &b.schema {
        common::pg::sql(&format!("DELETE FROM {s}.outage"));
    }
    // The old interruption must neither end the retry's lease nor overwrite its state.
    q.start_print(&job.record, "vat-1")
        .await
        .unwrap_or_else(|e| panic!("{kind:?}: the retry cannot start: {e}"));
    job.transition(JobState::Printing, "printing on vat-1").unwrap();
    let Some(s) = &b.schema else { return };
    // Past the mirror's next attempt (a second after a refusal), the database still has it printing.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let row = &common::pg::sql(&format!("SELECT state, host FROM {s}.jobs"))[0];
    assert_eq!(
        (row.get::<_, String>(0), row.get::<_, Option<String>>(1)),
        ("printing".to_string(), Some("h0".to_string()))
    );
    assert!(q.released(std::slice::from_ref(&job.record.id)).await.is_empty(), "the retry was released");
}

macro_rules! both {
    ($($name:ident),*) => {
        mod local {
            $(#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn $name() { super::$name(super::Kind::Local).await })*
        }
        mod postgres {
            $(#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn $name() { super::$name(super::Kind::Postgres).await })*
        }
    };
}

both!(
    each_pair_seen_by_both_hosts_is_claimed_once,
    a_printed_job_is_never_claimed_again,
    a_restarted_host_keeps_its_jobs_and_retakes_a_started_print,
    an_interrupted_job_stays_this_hosts_until_an_operator_retries_it,
    a_retry_here_while_the_interruption_waits_for_the_database_prints_under_the_retrys_lease
);
