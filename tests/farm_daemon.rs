//! The daemon end to end with the real binary, real stages, mock printers on ptys (separate
//! processes, so they outlive a `kill -9` of the daemon) and a fake NOTIFY_SOCKET.

mod common;

use common::farm::{kill9, FarmOptions, FarmRig as Rig};
use lampshade::farm::spool::{JobState, StageError};
use std::collections::BTreeMap;
use std::fs;
use std::time::Duration;

/// `printers` mock printers (generic-4k) at `time_scale`, and a daemon config naming them.
fn rig(printers: usize, time_scale: f64) -> Rig {
    Rig::new(FarmOptions { printers, time_scale, ..FarmOptions::default() })
}

#[test]
fn three_pairs_print_on_two_printers_a_broken_one_and_an_unpaired_one_fail() {
    let rig = rig(2, 0.01);
    let _d = rig.start();
    for s in ["a", "b", "c"] {
        rig.drop_pair(s, 6.0, false);
    }
    rig.drop_pair("broken", 6.0, true);
    // An image whose surface never comes.
    let inbox = rig.root.join("inbox");
    image::GrayImage::new(8, 8).save(inbox.join("lonely.png")).unwrap();
    // A surface written slowly, in place: never claimed while it grows.
    let slow = inbox.join("slow.stl");
    image::GrayImage::new(8, 8).save(inbox.join("slow.png")).unwrap();
    for i in 0..8 {
        use std::io::Write;
        fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&slow)
            .unwrap()
            .write_all(format!("{i}").as_bytes())
            .unwrap();
        std::thread::sleep(Duration::from_millis(150));
        let taken = rig.records("work").iter().chain(rig.records("failed").iter()).any(|r| r.stem == "slow");
        assert!(!taken, "slow.stl was claimed while still being written");
    }
    rig.wait_for("3 done, 3 failed", 60.0, |r| {
        r.records("done").len() == 3 && r.records("failed").len() == 3
    });
    let failed: BTreeMap<String, StageError> = rig
        .records("failed")
        .into_iter()
        .map(|r| {
            let e = fs::read(rig.root.join("failed").join(&r.id).join("error.json")).unwrap();
            (r.stem.clone(), serde_json::from_slice(&e).unwrap())
        })
        .collect();
    assert_eq!(failed["broken"].stage, "read-surface", "{:?}", failed["broken"]);
    assert!(failed["broken"].reason.contains("broken.stl"), "{:?}", failed["broken"]);
    assert_eq!(failed["lonely"].stage, "pair");
    assert!(failed["lonely"].reason.contains("missing a surface"), "{:?}", failed["lonely"]);
    assert_eq!(
        failed["slow"].stage, "read-surface",
        "the slow file was garbage, but only judged once complete"
    );
    for r in rig.records("done") {
        let d = rig.root.join("done").join(&r.id);
        for f in ["lampshade.stl", "job.goo", "report.json", "print.log", "preview.png"] {
            assert!(d.join(f).exists(), "{}: no {f}", r.id);
        }
        let sheet = image::open(d.join("preview.png")).unwrap();
        assert_eq!(
            (sheet.width(), sheet.height()),
            (lampshade::preview::SHEET_WIDTH, lampshade::preview::SHEET_HEIGHT)
        );
        rig.assert_printed_once(&r);
    }
    let printers: std::collections::BTreeSet<usize> = rig.journal().iter().map(|j| j.0).collect();
    assert_eq!(printers.len(), 2, "both printers took jobs from one queue");
}

#[test]
fn kill_9_mid_slice_and_mid_print_loses_nothing_and_prints_nothing_twice() {
    let rig = rig(1, 0.01);
    let mut d = rig.start();
    rig.drop_pair("first", 8.0, false);
    rig.drop_pair("second", 8.0, false);
    // Kill as soon as a job is past generation (slicing or queued) — before anything printed.
    rig.wait_for("a job slicing", 30.0, |r| {
        r.records("work").iter().any(|j| matches!(j.state, JobState::Slicing | JobState::Queued))
    });
    kill9(&mut d);
    let mut d = rig.start();
    // Now kill mid-print.
    rig.wait_for("a few layers printed", 30.0, |r| r.journal().len() >= 5);
    kill9(&mut d);
    let at_kill = rig.journal().len();
    let _d = rig.start();
    rig.wait_for("both done", 60.0, |r| r.records("done").len() == 2);
    assert!(rig.records("failed").is_empty(), "{:?}", rig.records("failed"));
    assert!(rig.records("work").is_empty());
    assert!(rig.journal().len() > at_kill);
    for r in rig.records("done") {
        assert_eq!(r.state, JobState::Done);
        rig.assert_printed_once(&r);
    }
}

#[test]
fn kill_9_just_after_a_print_starts_goes_on_from_the_printers_own_record() {
    // A slow printer (time scale 0.05: bottom layers take a second or more), so the kill lands
    // while the first layer is still exposing and the printer has finished none.
    let rig = rig(1, 0.05);
    let mut d = rig.start();
    rig.drop_pair("early", 8.0, false);
    rig.wait_for("the print started", 60.0, |r| {
        r.records("work").iter().any(|j| j.state == JobState::Printing)
    });
    let none_finished = rig.journal().is_empty();
    eprintln!("killed with no layer finished: {none_finished}");
    kill9(&mut d);
    let _d = rig.start();
    // Either the printer had accepted the print (it holds it: the daemon goes on from its record),
    // or the kill came before the start reached it (it holds nothing: the job waits for the
    // operator, since an idle printer cannot prove a layer was not exposed before a reboot).
    rig.wait_for("the job done or interrupted", 120.0, |r| {
        r.records("done").len() == 1 || r.records("work").iter().any(|j| j.state == JobState::Interrupted)
    });
    if let Some(j) = rig.records("work").into_iter().find(|j| j.state == JobState::Interrupted) {
        assert!(rig.journal().is_empty(), "interrupted, yet layers were printed");
        eprintln!("the printer had not taken the print; retrying as the operator would");
        fs::write(rig.root.join("work").join(&j.id).join("retry"), b"").unwrap();
    } else if none_finished {
        let r = &rig.records("done")[0];
        let log = fs::read_to_string(rig.root.join("done").join(&r.id).join("print.log")).unwrap();
        // The printer may have finished a layer while the daemon was down.
        assert!(log.contains("no layer finished") || log.contains("printer proves layer"), "{log}");
    }
    rig.wait_for("the job done", 120.0, |r| r.records("done").len() == 1);
    assert!(rig.records("failed").is_empty(), "{:?}", rig.records("failed"));
    assert!(rig.records("work").is_empty(), "{:?}", rig.records("work"));
    rig.assert_printed_once(&rig.records("done")[0]);
}
