//! What the farm guarantees under abuse, through the real binary: a disk that fills mid-print
//! pauses the print instead of printing what the farm could not record, and `kill -9` at random
//! instants across a batch on a faulting printer loses no job and prints no layer twice.

mod common;

use common::farm::{kill9, FarmOptions, FarmRig, Tmpfs};
use lampshade::farm::spool::{JobState, StageError};
use std::fs;
use std::time::{Duration, Instant};

#[test]
fn a_disk_that_fills_mid_print_pauses_the_print_until_space_is_freed() {
    let t = tempfile::tempdir().unwrap();
    let Some(disk) = Tmpfs::mount(&t.path().join("spool"), "16m") else { return };
    let rig = FarmRig::new(FarmOptions {
        time_scale: 0.02,
        root: Some(t.path().join("spool")),
        limits: "min_free_mb = 0",
        ..FarmOptions::default()
    });
    let _d = rig.start();
    rig.drop_pair("full", 12.0, false);
    rig.wait_for("a few layers printed", 120.0, |r| {
        r.records("work")
            .first()
            .is_some_and(|j| j.state == JobState::Printing && r.printed(&j.id).len() >= 5)
    });
    let id = rig.records("work")[0].id.clone();
    let ballast = disk.fill(0);
    rig.wait_for("the print paused for want of space", 30.0, |r| {
        let s = r.status();
        s["printers"][0]["state"] == "paused"
            && s["disk"].as_str().is_some_and(|d| d.contains("cannot record the progress"))
    });
    // Paused at the printer: nothing more is exposed while the farm cannot record it.
    std::thread::sleep(Duration::from_millis(800));
    let held = rig.printed(&id).len();
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(rig.printed(&id).len(), held, "layers printed while their progress could not be saved");
    let layers = rig.records("work")[0].layers.unwrap() as usize;
    assert!(held < layers, "the print finished before the disk filled");
    assert!(rig.log().contains("pausing the print until it can be recorded"), "{}", rig.log());

    fs::remove_file(ballast).unwrap();
    rig.wait_for("the job done once space is back", 120.0, |r| r.records("done").len() == 1);
    assert!(rig.status()["disk"].is_null(), "{}", rig.status());
    rig.assert_printed_once(&rig.records("done")[0]);
}

#[test]
fn kill_9_at_twenty_random_instants_loses_no_job_and_prints_no_layer_twice() {
    let seed = std::env::var("SOAK_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or_else(|| {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs()
    });
    eprintln!("SOAK_SEED={seed}");
    let mut rng = fastrand::Rng::with_seed(seed);
    // The printer drops its link once and raises an error once (cleared at the printer after 1 s),
    // whether or not the daemon is alive when it does.
    let rig = FarmRig::new(FarmOptions {
        faults: "disconnect-at=15,error-at=35,error-clear-s=1",
        time_scale: 0.02,
        ..FarmOptions::default()
    });
    let mut d = rig.start();
    for s in ["one", "two", "three"] {
        rig.drop_pair(s, 6.0, false);
    }
    let mut at_kills = Vec::new();
    for _ in 0..20 {
        std::thread::sleep(Duration::from_millis(rng.u64(100..1000)));
        let states: Vec<String> = ["work", "done", "failed"]
            .iter()
            .flat_map(|sub| rig.records(sub))
            .map(|r| format!("{}:{:?}", r.stem, r.state))
            .collect();
        at_kills.push(format!("[{}] {} layers", states.join(" "), rig.journal().len()));
        kill9(&mut d);
        d = rig.start();
    }
    eprintln!("states at the kills:\n{}", at_kills.join("\n"));

    // An interrupted job is one whose start the printer never took: the operator retries it.
    let t0 = Instant::now();
    loop {
        let ended = rig.records("done").len() + rig.records("failed").len();
        if ended == 3 {
            break;
        }
        for j in rig.records("work").into_iter().filter(|j| j.state == JobState::Interrupted) {
            assert!(rig.printed(&j.id).is_empty(), "{}: interrupted after printing layers", j.id);
            let out = rig.job(&["retry", &j.id]);
            assert!(out.status.success(), "{out:?}");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(180),
            "batch never ended: {:#?}\n{}",
            rig.records("work"),
            rig.log()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(rig.records("work").is_empty(), "{:?}", rig.records("work"));
    for r in rig.records("failed") {
        let e: StageError = serde_json::from_slice(
            &fs::read(rig.root.join("failed").join(&r.id).join("error.json")).unwrap(),
        )
        .unwrap();
        assert!(!e.reason.is_empty(), "{}: failed without a reason", r.id);
        eprintln!("{} failed: {e}", r.stem);
    }
    for r in rig.records("done") {
        rig.assert_printed_once(&r);
    }
    // No layer of any job, done or failed, was exposed twice.
    let mut seen = std::collections::BTreeSet::new();
    for j in rig.journal() {
        assert!(seen.insert((j.1.clone(), j.2)), "layer {} of {} printed twice", j.2, j.1);
    }
}
