//! A farm of three daemon processes, each on its own spool with two mock printers, sharing one
//! PostgreSQL queue: pairs dropped across their inboxes are each printed exactly once, though one
//! host is `kill -9`'d mid-print and another is stopped past its lease; a job interrupted on one host
//! and retried on the farm prints once, and its first host drops its copy.

mod common;

use common::farm::{assert_journal_matches, kill9, FarmOptions, FarmRig, JournalLine};
use common::pg::{sql, Schema, URL};
use lampshade::farm::spool::JobState;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::fs;
use std::io::Write;
use std::time::{Duration, Instant};

const LEASE_S: f64 = 2.0;

/// Put a rig's daemon on the shared queue as `host`.
fn join_farm(rig: &FarmRig, s: &Schema, host: &str) {
    let mut f = fs::OpenOptions::new().append(true).open(&rig.cfg).unwrap();
    write!(f, "\n[queue]\nurl = {URL:?}\nschema = {:?}\nhost = {host:?}\nlease_secs = {LEASE_S}\n", s.0)
        .unwrap();
}

fn jobs_where(s: &Schema, cond: &str) -> i64 {
    s.count(&format!("SELECT count(*) FROM {{s}}.jobs WHERE {cond}"))
}

fn wait_until(what: &str, secs: f64, rigs: &[FarmRig], s: &Schema, cond: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        if t0.elapsed().as_secs_f64() > secs {
            let board: Vec<String> = sql(&format!(
                "SELECT id || ' ' || state || ' ' || coalesce(host, '-') || ' e' || epoch || ' ' || coalesce(error, '') FROM {}.jobs ORDER BY id",
                s.0
            ))
            .iter()
            .map(|r| r.get::<_, String>(0))
            .collect();
            let logs: Vec<String> =
                rigs.iter().map(|r| format!("{}\n{}", r.log(), r.earlier_logs())).collect();
            panic!(
                "timed out waiting for {what}\njobs:\n{}\nlogs:\n{}",
                board.join("\n"),
                logs.join("\n-----\n")
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn three_hosts_print_every_pair_once_through_a_kill_and_a_stop_past_the_lease() {
    let s = Schema::new("farm3");
    let rigs: Vec<FarmRig> =
        (0..3).map(|_| FarmRig::new(FarmOptions { printers: 2, ..Default::default() })).collect();
    for (k, r) in rigs.iter().enumerate() {
        join_farm(r, &s, &format!("h{k}"));
    }
    let mut daemons: Vec<_> = rigs.iter().map(|r| r.start()).collect();
    let t0 = Instant::now();
    for k in 0..30 {
        rigs[k % 3].drop_pair(&format!("s{k:02}"), 3.0 + (k % 4) as f64 * 0.5, false);
    }
    // The same pair seen by two hosts is one job.
    rigs[0].drop_pair("twin", 3.0, false);
    rigs[1].drop_pair("twin", 3.0, false);
    let total = 31;
    wait_until("every drop submitted", 30.0, &rigs, &s, || jobs_where(&s, "true") == total);

    // h2 dies mid-print; its printers keep what they hold.
    wait_until("h2 printing", 60.0, &rigs, &s, || jobs_where(&s, "host = 'h2' AND state = 'printing'") > 0);
    kill9(&mut daemons[2]);
    let killed_at = Instant::now();

    // h1 stops, holding a lease, for longer than the lease; the others take or interrupt its jobs.
    wait_until("h1 holding a job", 60.0, &rigs, &s, || {
        jobs_where(&s, "host = 'h1' AND state NOT IN ('done', 'failed', 'waiting')") > 0
    });
    let h1 = Pid::from_raw(daemons[1].0.id() as i32);
    kill(h1, Signal::SIGSTOP).unwrap();
    std::thread::sleep(Duration::from_secs_f64(LEASE_S * 2.5));
    kill(h1, Signal::SIGCONT).unwrap();
    wait_until("h1's stale lease refused", 20.0, &rigs, &s, || {
        s.count("SELECT count(*) FROM {s}.refused WHERE host = 'h1'") > 0
    });

    // h2 comes back: its printers prove where its prints stopped and it finishes them.
    std::thread::sleep(Duration::from_secs_f64((LEASE_S * 2.0 - killed_at.elapsed().as_secs_f64()).max(0.0)));
    daemons[2] = rigs[2].start();
    // The database drops every connection of the farm's (as a restart of it does): pools and
    // listeners connect again and the batch goes on.
    let dropped = sql(
        "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity WHERE application_name = 'lampshade'",
    )[0]
    .get::<_, i64>(0);
    assert!(dropped >= 3, "each host had connections to drop: {dropped}");
    // A print whose start the printer never took cannot be proven: its host's operator retries it,
    // and it prints there again under a new lease.
    wait_until("every job done", 300.0, &rigs, &s, || {
        for r in &rigs {
            for j in r.records("work").into_iter().filter(|j| j.state == JobState::Interrupted) {
                let printed: Vec<JournalLine> =
                    rigs.iter().flat_map(|r| r.journal()).filter(|l| l.1.starts_with(&j.id)).collect();
                assert!(printed.is_empty(), "{}: interrupted after printing {} layers", j.id, printed.len());
                let out = r.job(&["retry", &j.id]);
                // The record read above can be older than the daemon's answer to the retry of the
                // last poll: then the job is queued again already, and this retry is refused.
                let retaken =
                    String::from_utf8_lossy(&out.stderr).contains("applies to interrupted or paused jobs");
                assert!(out.status.success() || retaken, "{out:?}");
            }
        }
        jobs_where(&s, "state = 'done'") == total
    });
    eprintln!("{total} jobs on 3 hosts in {:.1} s", t0.elapsed().as_secs_f64());

    let journal: Vec<JournalLine> = rigs.iter().flat_map(|r| r.journal()).collect();
    let ids: Vec<String> =
        sql(&format!("SELECT id FROM {}.jobs ORDER BY id", s.0)).iter().map(|r| r.get(0)).collect();
    for id in &ids {
        let homes: Vec<&FarmRig> = rigs.iter().filter(|r| r.root.join("done").join(id).exists()).collect();
        assert_eq!(homes.len(), 1, "{id} finished on exactly one host");
        assert_journal_matches(&journal, &homes[0].root.join("done").join(id).join("job.goo"), id);
    }
    for r in &rigs {
        assert!(r.records("failed").is_empty(), "nothing failed: {:#?}", r.records("failed"));
        assert!(r.records("work").is_empty(), "no copy left behind: {:#?}", r.records("work"));
    }
    assert_eq!(jobs_where(&s, "outputs IS NOT NULL AND host IS NOT NULL"), total, "outputs recorded");
    let refused = s.count("SELECT count(*) FROM {s}.refused WHERE host = 'h1'");
    eprintln!("writes of h1 refused by the fencing token: {refused}");

    // The operator's view: every host and job from the database.
    let out = rigs[0].job(&["status", "--farm", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let board: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(board["hosts"].as_array().unwrap().len(), 3);
    assert_eq!(board["jobs"].as_array().unwrap().len(), total as usize);
    assert!(board["refused"].as_i64().unwrap() >= 1);
    let text = rigs[0].job(&["status", "--farm"]);
    assert!(
        String::from_utf8_lossy(&text.stdout).contains("h2"),
        "{}",
        String::from_utf8_lossy(&text.stdout)
    );
}

#[test]
fn a_daemon_whose_queue_database_is_unreachable_refuses_to_start_and_says_where() {
    let rig = FarmRig::new(FarmOptions::default());
    let mut f = fs::OpenOptions::new().append(true).open(&rig.cfg).unwrap();
    write!(f, "\n[queue]\nurl = \"postgres://postgres@127.0.0.1:1/test\"\n").unwrap();
    let out =
        std::process::Command::new(common::BIN).args(["daemon", "--config"]).arg(&rig.cfg).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("queue database 127.0.0.1:1/test"), "{err}");
}

#[test]
fn a_job_interrupted_on_one_host_and_retried_on_the_farm_prints_once_and_leaves_no_copy_behind() {
    let s = Schema::new("farmr");
    // h0's printer reboots at layer 3 of its first print: that print cannot be proven.
    let h0 = FarmRig::new(FarmOptions { printers: 1, faults: "reboot-at=3", ..Default::default() });
    let h1 = FarmRig::new(FarmOptions { printers: 1, ..Default::default() });
    join_farm(&h0, &s, "h0");
    join_farm(&h1, &s, "h1");
    let rigs = [h0, h1];
    let _d0 = rigs[0].start();
    rigs[0].drop_pair("lamp", 3.0, false);
    wait_until("the print interrupted on h0", 90.0, &rigs, &s, || {
        rigs[0].records("work").iter().any(|j| j.state == JobState::Interrupted)
            && jobs_where(&s, "state = 'interrupted' AND host = 'h0'") == 1
    });
    let id = rigs[0].records("work")[0].id.clone();
    let _d1 = rigs[1].start();
    // The operator gives it to the farm rather than to h0's printer.
    let out = rigs[0].job(&["retry", "--farm", &id]);
    assert!(out.status.success(), "{out:?}");
    wait_until("printed again", 120.0, &rigs, &s, || jobs_where(&s, "state = 'done'") == 1);
    wait_until("h0 dropped its interrupted copy", 30.0, &rigs, &s, || rigs[0].records("work").is_empty());
    let homes: Vec<&FarmRig> = rigs.iter().filter(|r| r.root.join("done").join(&id).exists()).collect();
    assert_eq!(homes.len(), 1, "{id} finished on exactly one host");
    let goo = homes[0].root.join("done").join(&id).join("job.goo");
    // The print that finished is whole, from its layer 0 on; on h0 the rebooted attempt's first
    // layers come before it in the same journal.
    let mine: Vec<JournalLine> = homes[0].journal().into_iter().filter(|l| l.1.starts_with(&id)).collect();
    let from = mine.iter().rposition(|l| l.2 == 0).expect("a layer 0 printed");
    assert_journal_matches(&mine[from..], &goo, &id);
    let before: Vec<u32> = rigs[0].journal().iter().filter(|l| l.1.starts_with(&id)).map(|l| l.2).collect();
    eprintln!("printed on {}; h0's journal of it: {before:?}", if from > 0 { "h0" } else { "h1" });
    assert!(rigs[0].records("failed").is_empty() && rigs[1].records("failed").is_empty());
}
