//! A printer that faults mid-print, through the real daemon and a mock printer process: the job
//! shows `paused` with the printer's words, goes on when the printer clears or the operator says
//! `lampshade resume`, and `lampshade cancel` ends a print.

use lampshade::farm::spool::{read_records, JobRecord, JobState, StageError};
use std::fs;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_lampshade");

struct Proc(Child);
impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

struct Rig {
    t: tempfile::TempDir,
    root: PathBuf,
    cfg: PathBuf,
    journal: PathBuf,
    _mock: Proc,
}

impl Rig {
    /// One mock printer (generic-4k) with `faults`, at `time_scale`, and a daemon config naming it.
    fn new(faults: &str, time_scale: f64) -> Rig {
        let t = tempfile::tempdir().unwrap();
        let root = t.path().join("spool");
        let link = t.path().join("printer0");
        let journal = t.path().join("journal.jsonl");
        let mock = Proc(
            Command::new(BIN)
                .args(["mock-printer", "--printer", "generic-4k", "--time-scale", &time_scale.to_string()])
                .args(["--faults", faults, "--link"])
                .arg(&link)
                .arg("--journal")
                .arg(&journal)
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        );
        let t0 = Instant::now();
        while !link.exists() {
            assert!(t0.elapsed() < Duration::from_secs(10), "mock printer did not start");
            std::thread::sleep(Duration::from_millis(20));
        }
        let cfg = format!(
            "stop_timeout_secs = 10\non_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npair_timeout_secs = 2.0\npoll_interval_secs = 0.5\n\
             [generate]\ntmin = 0.8\ntmax = 2.0\ncurve = \"linear\"\ntransmission_per_mm = 0.5\nspacing_mm = 1.0\n[status]\nfile = {:?}\n\
             [materials.fast]\nbase = \"standard\"\nlayer_height_mm = 0.1\nbottom_layers = 1\ntransition_layers = 0\n\
             [[printer]]\nname = \"p0\"\nport = {link:?}\nprofile = \"generic-4k\"\nmaterial = \"fast\"\n",
            t.path().join("status.json")
        );
        let cfg_path = t.path().join("lampshade.toml");
        fs::write(&cfg_path, cfg).unwrap();
        Rig { t, root, cfg: cfg_path, journal, _mock: mock }
    }

    fn start(&self) -> Proc {
        Proc(
            Command::new(BIN)
                .args(["daemon", "--config"])
                .arg(&self.cfg)
                .env("RUST_LOG", "info")
                .stderr(fs::File::create(self.t.path().join("daemon.log")).unwrap())
                .spawn()
                .unwrap(),
        )
    }

    fn drop_pair(&self, stem: &str, height_mm: f64) {
        let stage = self.t.path().join("stage");
        fs::create_dir_all(&stage).unwrap();
        let stl = stage.join(format!("{stem}.stl"));
        lampshade::mesh::io::write_stl(&stl, &lampshade::mesh::shapes::cylinder(15.0, height_mm, 32, 4))
            .unwrap();
        let png = stage.join(format!("{stem}.png"));
        image::GrayImage::from_fn(40, 30, |x, y| image::Luma([((x * 6 + y * 2) % 256) as u8]))
            .save(&png)
            .unwrap();
        let inbox = self.root.join("inbox");
        fs::create_dir_all(&inbox).unwrap();
        fs::rename(&png, inbox.join(format!("{stem}.png"))).unwrap();
        fs::rename(&stl, inbox.join(format!("{stem}.stl"))).unwrap();
    }

    fn records(&self, sub: &str) -> Vec<JobRecord> {
        read_records(&self.root.join(sub))
    }

    fn status(&self) -> serde_json::Value {
        fs::read(self.t.path().join("status.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or(serde_json::Value::Null)
    }

    fn wait_for(&self, what: &str, secs: f64, cond: impl Fn(&Rig) -> bool) {
        let t0 = Instant::now();
        while !cond(self) {
            if t0.elapsed().as_secs_f64() > secs {
                let log = fs::read_to_string(self.t.path().join("daemon.log")).unwrap_or_default();
                panic!(
                    "timed out waiting for {what}\nwork: {:#?}\nstatus: {}\nlog:\n{log}",
                    self.records("work"),
                    self.status()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn job(&self, args: &[&str]) -> std::process::Output {
        Command::new(BIN).args(args).arg("--config").arg(&self.cfg).output().unwrap()
    }

    /// Layer indices the printer executed for job `id`, in order.
    fn printed(&self, id: &str) -> Vec<u32> {
        fs::read_to_string(&self.journal)
            .unwrap_or_default()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|j| j["job"].as_str().unwrap().starts_with(id))
            .map(|j| j["index"].as_u64().unwrap() as u32)
            .collect()
    }

    fn paused_with_printer_words(&self) -> bool {
        let paused = self.records("work").iter().any(|j| j.state == JobState::Paused);
        let s = self.status();
        let p = &s["printers"][0];
        paused && p["state"] == "paused" && p["last_error"].as_str().is_some_and(|e| e.contains("resin low"))
    }
}

#[test]
fn a_printer_error_pauses_the_job_and_it_goes_on_when_the_printer_clears() {
    // The fault clears at the printer after 2 s, as its operator pressing resume there would.
    let rig = Rig::new("error-at=3,error-clear-s=2", 0.01);
    let _d = rig.start();
    rig.drop_pair("a", 6.0);
    rig.wait_for("the job paused with the printer's words", 90.0, Rig::paused_with_printer_words);
    let log = fs::read_to_string(rig.t.path().join("daemon.log")).unwrap();
    assert!(log.contains("WARN") && log.contains("resin low"), "{log}");
    rig.wait_for("the job done", 90.0, |r| r.records("done").len() == 1);
    let done = &rig.records("done")[0];
    let layers = done.layers.unwrap();
    assert_eq!(rig.printed(&done.id), (0..layers).collect::<Vec<_>>(), "every layer once, in order");
}

#[test]
fn the_operator_resumes_a_paused_job_and_cancels_a_printing_one() {
    let rig = Rig::new("error-at=3", 0.02);
    let _d = rig.start();
    rig.drop_pair("a", 6.0);
    rig.wait_for("the job paused", 90.0, Rig::paused_with_printer_words);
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
    rig.drop_pair("b", 12.0);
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
