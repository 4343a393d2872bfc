//! A printer that faults mid-print, through the real daemon and a mock printer process: the job
//! shows `paused` with the printer's words, goes on when the printer clears or the operator says
//! `lampshade resume`, and `lampshade cancel` ends a print.

mod common;

use common::farm::{FarmOptions, FarmRig as Rig};
use lampshade::farm::spool::{JobState, StageError};
use std::fs;
use std::time::Duration;

/// One mock printer (generic-4k) with `faults`, at `time_scale`, and a daemon config naming it.
fn rig(faults: &str, time_scale: f64) -> Rig {
    Rig::new(FarmOptions { faults, time_scale, ..FarmOptions::default() })
}

fn paused_with_printer_words(rig: &Rig) -> bool {
    let paused = rig.records("work").iter().any(|j| j.state == JobState::Paused);
    let s = rig.status();
    let p = &s["printers"][0];
    paused && p["state"] == "paused" && p["last_error"].as_str().is_some_and(|e| e.contains("resin low"))
}

#[test]
fn a_printer_error_pauses_the_job_and_it_goes_on_when_the_printer_clears() {
    // The fault clears at the printer after 2 s, as its operator pressing resume there would.
    let rig = rig("error-at=3,error-clear-s=2", 0.01);
    let _d = rig.start();
    rig.drop_pair("a", 6.0, false);
    rig.wait_for("the job paused with the printer's words", 90.0, paused_with_printer_words);
    let log = rig.log();
    assert!(log.contains("WARN") && log.contains("resin low"), "{log}");
    rig.wait_for("the job done", 90.0, |r| r.records("done").len() == 1);
    let done = &rig.records("done")[0];
    let layers = done.layers.unwrap();
    assert_eq!(rig.printed(&done.id), (0..layers).collect::<Vec<_>>(), "every layer once, in order");
}

#[test]
fn the_operator_resumes_a_paused_job_and_cancels_a_printing_one() {
    let rig = rig("error-at=3", 0.02);
    let _d = rig.start();
    rig.drop_pair("a", 6.0, false);
    rig.wait_for("the job paused", 90.0, paused_with_printer_words);
    let id = rig.records("work")[0].id.clone();
    // Nothing moves while the printer is in fault.
    let before = rig.printed(&id).len();
    let bad = rig.job(&["cancel", "no-such-job"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no job no-such-job"), "{bad:?}");
    let pause = rig.job(&["pause", &id]);
    assert!(!pause.status.success(), "pausing a paused job is refused");
    assert!(String::from_utf8_lossy(&pause.stderr).contains("is paused"), "{pause:?}");
    assert_eq!(rig.printed(&id).len(), before, "printed while the printer was in fault");
    let out = rig.job(&["resume", &id[..id.len() - 2]]);
    assert!(out.status.success(), "{out:?}");
    rig.wait_for("the job done", 90.0, |r| r.records("done").len() == 1);
    let layers = rig.records("done")[0].layers.unwrap();
    assert_eq!(rig.printed(&id), (0..layers).collect::<Vec<_>>(), "every layer once, in order");

    // A second job, cancelled mid-print: it ends in failed/ saying so, the printer stops.
    rig.drop_pair("b", 12.0, false);
    rig.wait_for("b printing a few layers", 90.0, |r| {
        r.records("work")
            .first()
            .is_some_and(|j| j.state == JobState::Printing && r.printed(&j.id).len() >= 3)
    });
    let b = rig.records("work")[0].id.clone();
    let out = rig.job(&["cancel", &b]);
    assert!(out.status.success(), "{out:?}");
    rig.wait_for("b failed", 30.0, |r| r.records("failed").len() == 1);
    let err: StageError =
        serde_json::from_slice(&fs::read(rig.root.join("failed").join(&b).join("error.json")).unwrap())
            .unwrap();
    assert!(err.reason.contains("stopped by the operator"), "{err:?}");
    let n = rig.printed(&b).len() as u32;
    assert!(n < rig.records("failed")[0].layers.unwrap(), "cancelled, yet every layer printed");
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(rig.printed(&b).len() as u32, n, "the printer went on after the cancel");
}
