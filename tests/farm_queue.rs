//! The farm's shared queue against the machine's real PostgreSQL, each test on a schema of its own:
//! intake once, claims exactly once under contention, leases and the fencing token, started prints
//! never handed over, the schema's versions, a server that kills its connections, NOTIFY.

mod common;

use common::pg::{Schema, URL};
use lampshade::farm::queue::{QueueError, SharedQueue, StateWrite, Submitted, WorkingPrinter};
use std::collections::HashSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

async fn host(s: &Schema, name: &str, lease_s: f64) -> SharedQueue {
    SharedQueue::connect(URL, &s.0, name, Duration::from_secs_f64(lease_s)).await.unwrap()
}

fn pair(stem: &str, salt: u8) -> Vec<(String, Vec<u8>)> {
    vec![(format!("{stem}.png"), vec![salt; 1000]), (format!("{stem}.stl"), vec![salt ^ 0x5a; 3000])]
}

fn printers(names: &[&str]) -> Vec<WorkingPrinter> {
    names.iter().map(|n| WorkingPrinter { name: n.to_string(), material: "standard".into() }).collect()
}

fn state(s: &str) -> StateWrite {
    StateWrite { state: s.into(), ..Default::default() }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hosts_starting_together_apply_each_migration_once_and_a_newer_schema_is_refused() {
    let s = Schema::new("q_migrate");
    let (a, b, c) = tokio::join!(
        SharedQueue::connect(URL, &s.0, "a", Duration::from_secs(5)),
        SharedQueue::connect(URL, &s.0, "b", Duration::from_secs(5)),
        SharedQueue::connect(URL, &s.0, "c", Duration::from_secs(5)),
    );
    a.unwrap();
    b.unwrap();
    c.unwrap();
    assert_eq!(s.count("SELECT count(*) FROM {s}.schema_version"), 1);
    common::pg::sql(&format!("INSERT INTO {}.schema_version (version, name) VALUES (99, 'future')", s.0));
    let err = SharedQueue::connect(URL, &s.0, "d", Duration::from_secs(5)).await.err().expect("refused");
    assert!(matches!(err, QueueError::Newer { found: 99, known: 1, .. }), "{err}");
    assert!(err.to_string().contains("upgrade"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unreachable_database_is_an_error_that_names_it() {
    let s = Schema::new("q_unreach");
    let t0 = Instant::now();
    let err = SharedQueue::connect("postgres://postgres@127.0.0.1:1/test", &s.0, "a", Duration::from_secs(5))
        .await
        .err()
        .expect("no database on port 1");
    let text = err.to_string();
    assert!(matches!(err, QueueError::Unreachable { .. }), "{text}");
    assert!(text.contains("127.0.0.1:1/test"), "{text}");
    assert!(t0.elapsed() < Duration::from_secs(15), "gave up in time");
    let bad = SharedQueue::connect("mysql://x", &s.0, "a", Duration::from_secs(5)).await.err().unwrap();
    assert!(matches!(bad, QueueError::Url(_)), "{bad}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_pair_seen_by_two_hosts_is_one_job_and_different_bytes_are_two() {
    let s = Schema::new("q_intake");
    let (a, b) = (host(&s, "a", 5.0).await, host(&s, "b", 5.0).await);
    let files = pair("anna", 1);
    let (ra, rb) = tokio::join!(a.submit("anna", &files, None, None), b.submit("anna", &files, None, None));
    let (ra, rb) = (ra.unwrap(), rb.unwrap());
    let news = [&ra, &rb].iter().filter(|r| matches!(r, Submitted::New(_))).count();
    assert_eq!(news, 1, "{ra:?} {rb:?}");
    let id = match (&ra, &rb) {
        (Submitted::New(id), Submitted::Known { id: k, .. })
        | (Submitted::Known { id: k, .. }, Submitted::New(id)) => {
            assert_eq!(id, k);
            id.clone()
        }
        _ => unreachable!(),
    };
    // Dropped again later: still that job.
    assert_eq!(
        a.submit("anna", &files, None, None).await.unwrap(),
        Submitted::Known { id, state: "waiting".into() }
    );
    assert!(matches!(a.submit("anna", &pair("anna", 2), None, None).await.unwrap(), Submitted::New(_)));
    assert_eq!(s.count("SELECT count(*) FROM {s}.jobs"), 2);
    assert_eq!(s.count("SELECT count(*) FROM {s}.inputs"), 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn racing_hosts_claim_every_job_exactly_once_with_its_inputs() {
    let s = Schema::new("q_race");
    let a = host(&s, "a", 30.0).await;
    for k in 0..30u8 {
        a.submit(&format!("job{k}"), &pair(&format!("job{k}"), k), None, None).await.unwrap();
    }
    let mut tasks = Vec::new();
    for h in 0..3 {
        let q = host(&s, &format!("h{h}"), 30.0).await;
        for _ in 0..4 {
            let q = q.clone();
            tasks.push(tokio::spawn(async move {
                let mut got = Vec::new();
                while let Some(c) = q.claim(&printers(&["p0"])).await.unwrap() {
                    assert_eq!(c.files.len(), 2, "inputs come with the claim");
                    assert_eq!(c.files[0].1.len(), 1000);
                    got.push((c.lease.job, q.host().to_string()));
                }
                got
            }));
        }
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    let ids: HashSet<&String> = all.iter().map(|(j, _)| j).collect();
    assert_eq!(all.len(), 30, "each claimed once: {all:?}");
    assert_eq!(ids.len(), 30);
    assert_eq!(s.count("SELECT count(*) FROM {s}.jobs WHERE state = 'claimed' AND epoch = 1"), 30);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn claims_take_only_jobs_an_idle_printer_fits() {
    let s = Schema::new("q_fit");
    let a = host(&s, "a", 5.0).await;
    a.submit("tough", &pair("tough", 1), None, Some("Tough")).await.unwrap();
    a.submit("p9", &pair("p9", 2), Some("p9"), None).await.unwrap();
    assert!(a.claim(&printers(&["p0"])).await.unwrap().is_none(), "standard p0 fits neither");
    let tough = vec![WorkingPrinter { name: "p1".into(), material: "tough".into() }];
    assert!(a.claim(&tough).await.unwrap().unwrap().lease.job.starts_with("tough-"));
    assert!(a.claim(&printers(&["P9"])).await.unwrap().unwrap().lease.job.starts_with("p9-"));
    assert!(a.claim(&[]).await.unwrap().is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_host_past_its_lease_is_refused_by_the_fencing_token_and_never_starts_the_print() {
    let s = Schema::new("q_fence");
    let (a, b) = (host(&s, "a", 0.5).await, host(&s, "b", 30.0).await);
    a.submit("anna", &pair("anna", 1), None, None).await.unwrap();
    let held = a.claim(&printers(&["p0"])).await.unwrap().unwrap().lease;
    a.write(&held, &state("generating")).await.unwrap();
    // Within its lease nobody else may take it.
    assert!(b.claim(&printers(&["p0"])).await.unwrap().is_none());
    tokio::time::sleep(Duration::from_millis(800)).await;
    let taken = b.claim(&printers(&["p0"])).await.unwrap().unwrap().lease;
    assert_eq!(taken.job, held.job);
    assert_eq!(taken.epoch, held.epoch + 1);
    // A wakes up: every write it makes under the old epoch is refused, and recorded.
    let err = a.write(&held, &state("printing")).await.unwrap_err();
    assert!(err.is_fenced(), "{err}");
    assert!(err.to_string().contains(&format!("lease epoch {}", held.epoch)), "{err}");
    assert!(a.renew(std::slice::from_ref(&held)).await.unwrap().is_empty(), "its renewal is refused too");
    assert_eq!(s.count("SELECT count(*) FROM {s}.refused WHERE host = 'a'"), 2);
    assert_eq!(s.count("SELECT count(*) FROM {s}.jobs WHERE started"), 0, "A's print never began");
    b.write(
        &taken,
        &StateWrite { state: "printing".into(), printer: Some("p0".into()), ..Default::default() },
    )
    .await
    .unwrap();
    assert_eq!(b.renew(std::slice::from_ref(&taken)).await.unwrap(), vec![taken.clone()]);
    let done = StateWrite {
        state: "done".into(),
        outputs: Some(vec![("/x/job.goo".into(), 42)]),
        ..Default::default()
    };
    b.write(&taken, &done).await.unwrap();
    let board = b.board().await.unwrap();
    let j = &board.jobs[0];
    assert_eq!((j.state.as_str(), j.host.as_deref(), j.lease_s), ("done", Some("b"), None));
    assert_eq!(j.outputs.as_ref().unwrap()[0]["bytes"], 42);
    assert_eq!(board.refused, 2);
    // Only changes of state are journalled: waiting, claimed ×2, generating, printing, done.
    assert_eq!(s.count("SELECT count(*) FROM {s}.events"), 6);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_started_print_whose_host_went_quiet_is_interrupted_not_handed_over() {
    let s = Schema::new("q_started");
    let (a, b) = (host(&s, "a", 0.5).await, host(&s, "b", 30.0).await);
    a.submit("anna", &pair("anna", 1), None, None).await.unwrap();
    let held = a.claim(&printers(&["p0"])).await.unwrap().unwrap().lease;
    a.write(
        &held,
        &StateWrite { state: "printing".into(), printer: Some("p0".into()), ..Default::default() },
    )
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    // Expired, but its printer holds the part: nobody else may claim it.
    assert!(b.claim(&printers(&["p0"])).await.unwrap().is_none());
    assert_eq!(b.sweep().await.unwrap().len(), 1);
    assert!(b.claim(&printers(&["p0"])).await.unwrap().is_none());
    let w = StateWrite { state: "printing".into(), last_layer: Some(7), ..Default::default() };
    assert!(a.write(&held, &w).await.unwrap_err().is_fenced());
    // Its own host comes back and proves the print: a new epoch, and it goes on.
    assert!(b.reacquire(&held.job, "printing").await.unwrap().is_none(), "only its own host");
    let back = a.reacquire(&held.job, "printing").await.unwrap().unwrap();
    assert_eq!(back.epoch, held.epoch + 2);
    a.write(&back, &w).await.unwrap();
    // Quiet again; this time an operator retries it elsewhere: the first host cannot take it back.
    tokio::time::sleep(Duration::from_millis(800)).await;
    b.sweep().await.unwrap();
    assert!(b.retry(&held.job).await.unwrap());
    assert!(a.reacquire(&held.job, "printing").await.unwrap().is_none());
    let again = b.claim(&printers(&["p0"])).await.unwrap().unwrap();
    assert_eq!(again.lease.job, held.job);
    assert!(a.write(&back, &w).await.unwrap_err().is_fenced());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_the_server_kills_are_replaced() {
    let s = Schema::new("q_kill");
    let a = host(&s, "a", 30.0).await;
    a.submit("one", &pair("one", 1), None, None).await.unwrap();
    let killed = common::pg::sql(
        "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity
         WHERE application_name = 'lampshade' AND pid <> pg_backend_pid()",
    )[0]
    .get::<_, i64>(0);
    assert!(killed >= 1, "the pool's connections were there to kill");
    // The first use of a dead connection may fail; the pool then connects anew.
    let mut ok = None;
    for _ in 0..3 {
        match a.submit("two", &pair("two", 2), None, None).await {
            Ok(r) => {
                ok = Some(r);
                break;
            }
            Err(e) => eprintln!("while reconnecting: {e}"),
        }
    }
    assert!(matches!(ok, Some(Submitted::New(_))), "{ok:?}");
    assert!(a.claim(&printers(&["p0"])).await.unwrap().is_some());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn notify_wakes_a_listening_host_within_a_second_and_survives_a_killed_connection() {
    let s = Schema::new("q_notify");
    let (a, b) = (host(&s, "a", 5.0).await, host(&s, "b", 5.0).await);
    let wake = Arc::new(tokio::sync::Notify::new());
    let stop = tokio_util::sync::CancellationToken::new();
    let task = b.listen(wake.clone(), stop.clone());
    // The first wake says it is listening.
    tokio::time::timeout(Duration::from_secs(5), wake.notified()).await.expect("listening");
    let t0 = Instant::now();
    a.submit("anna", &pair("anna", 1), None, None).await.unwrap();
    tokio::time::timeout(Duration::from_secs(1), wake.notified()).await.expect("woken by NOTIFY");
    eprintln!("NOTIFY to wake: {:?}", t0.elapsed());
    common::pg::sql(
        "SELECT pg_terminate_backend(pid) FROM pg_stat_activity
         WHERE application_name = 'lampshade' AND query LIKE 'LISTEN%'",
    );
    tokio::time::timeout(Duration::from_secs(5), wake.notified()).await.expect("listening again");
    a.submit("bert", &pair("bert", 2), None, None).await.unwrap();
    tokio::time::timeout(Duration::from_secs(1), wake.notified()).await.expect("woken after the reconnect");
    stop.cancel();
    task.await.unwrap();
}
