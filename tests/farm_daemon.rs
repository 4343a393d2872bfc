//! The daemon end to end with the real binary, real stages, mock printers on ptys (separate
//! processes, so they outlive a `kill -9` of the daemon) and a fake NOTIFY_SOCKET.

use lampshade::farm::spool::{read_records, JobRecord, JobState, StageError};
use std::collections::BTreeMap;
use std::fs;
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_lampshade");

/// A child process killed when dropped.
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
    mocks: Vec<(Proc, PathBuf)>,
    notify: UnixDatagram,
}

impl Rig {
    /// A spool and `printers` mock printers (generic-4k, scaled time) with a config naming them.
    fn new(printers: usize, time_scale: f64) -> Rig {
        let t = tempfile::tempdir().unwrap();
        let root = t.path().join("spool");
        let mut cfg = format!(
            "stop_timeout_secs = 10\non_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.3\npair_timeout_secs = 2.0\npoll_interval_secs = 1.0\n\
             [generate]\ntmin = 0.8\ntmax = 2.0\ncurve = \"linear\"\ntransmission_per_mm = 0.5\nspacing_mm = 1.0\n\
             [limits]\nworkers = 2\n[status]\nfile = {:?}\n\
             [materials.fast]\nbase = \"standard\"\nlayer_height_mm = 0.1\nbottom_layers = 1\ntransition_layers = 0\n",
            t.path().join("status.json")
        );
        let mut mocks = Vec::new();
        for k in 0..printers {
            let link = t.path().join(format!("printer{k}"));
            let journal = t.path().join(format!("journal{k}.jsonl"));
            let child = Command::new(BIN)
                .args([
                    "mock-printer",
                    "--printer",
                    "generic-4k",
                    "--time-scale",
                    &time_scale.to_string(),
                    "--link",
                ])
                .arg(&link)
                .arg("--journal")
                .arg(&journal)
                .stderr(Stdio::null())
                .spawn()
                .unwrap();
            let t0 = Instant::now();
            while !link.exists() {
                assert!(t0.elapsed() < Duration::from_secs(10), "mock printer {k} did not start");
                std::thread::sleep(Duration::from_millis(20));
            }
            cfg += &format!("[[printer]]\nname = \"p{k}\"\nport = {link:?}\nprofile = \"generic-4k\"\nmaterial = \"fast\"\n");
            mocks.push((Proc(child), journal));
        }
        let cfg_path = t.path().join("lampshade.toml");
        fs::write(&cfg_path, cfg).unwrap();
        let notify = UnixDatagram::bind(t.path().join("notify.sock")).unwrap();
        notify.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
        let stage = t.path().join("stage");
        fs::create_dir_all(&stage).unwrap();
        Rig { t, root, cfg: cfg_path, mocks, notify }
    }

    /// Start the daemon and wait for READY=1.
    fn start(&self) -> Proc {
        // Wrapped in `Proc` at once: its Drop kills and waits, also when an assert fails.
        let child = Proc(
            Command::new(BIN)
                .args(["daemon", "--config"])
                .arg(&self.cfg)
                .env("NOTIFY_SOCKET", self.t.path().join("notify.sock"))
                .env("RUST_LOG", "info")
                .stderr(fs::File::create(self.t.path().join("daemon.log")).unwrap())
                .spawn()
                .unwrap(),
        );
        let t0 = Instant::now();
        let mut buf = [0u8; 4096];
        loop {
            if let Ok(n) = self.notify.recv(&mut buf) {
                if String::from_utf8_lossy(&buf[..n]).contains("READY=1") {
                    return child;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(15), "daemon never sent READY=1");
        }
    }

    /// Write a pair outside the inbox, then move it in (complete at once).
    fn drop_pair(&self, stem: &str, height_mm: f64, broken: bool) {
        let stage = self.t.path().join("stage");
        let shade = lampshade::mesh::shapes::cylinder(15.0, height_mm, 32, 4);
        let stl = stage.join(format!("{stem}.stl"));
        if broken {
            fs::write(&stl, b"solid broken\nfacet normal 0 0 1\nouter loop\nvertex 0 0").unwrap();
        } else {
            lampshade::mesh::io::write_stl(&stl, &shade).unwrap();
        }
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

    fn wait_for(&self, what: &str, secs: f64, cond: impl Fn(&Rig) -> bool) {
        let t0 = Instant::now();
        while !cond(self) {
            if t0.elapsed().as_secs_f64() > secs {
                let log = fs::read_to_string(self.t.path().join("daemon.log")).unwrap_or_default();
                panic!(
                    "timed out waiting for {what}\nwork: {:#?}\nfailed: {:#?}\nlog:\n{log}",
                    self.records("work"),
                    self.records("failed")
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Every journal line of every mock printer: (printer, job, index, z, exposure, crc).
    fn journal(&self) -> Vec<(usize, String, u32, f64, f64, u32)> {
        let mut v = Vec::new();
        for (k, (_, path)) in self.mocks.iter().enumerate() {
            for line in fs::read_to_string(path).unwrap_or_default().lines() {
                let j: serde_json::Value = serde_json::from_str(line).unwrap();
                v.push((
                    k,
                    j["job"].as_str().unwrap().to_string(),
                    j["index"].as_u64().unwrap() as u32,
                    j["z"].as_f64().unwrap(),
                    j["exposure"].as_f64().unwrap(),
                    j["crc"].as_u64().unwrap() as u32,
                ));
            }
        }
        v
    }

    /// Check a done job's journal against its sliced file, layer for layer, exactly once each.
    fn assert_printed_once(&self, r: &JobRecord) {
        let goo = self.root.join("done").join(&r.id).join("job.goo");
        let mut src = lampshade::slice::format::goo::open_job(&goo).unwrap();
        let journal = self.journal();
        let mine: Vec<_> = journal.iter().filter(|j| j.1.starts_with(&r.id)).collect();
        assert_eq!(mine.len() as u32, src.layer_count(), "{}: each layer once", r.id);
        for (j, k) in mine.iter().zip(0..) {
            let l = src.layer(k).unwrap();
            assert_eq!(j.2, k, "{}: layers in order", r.id);
            assert!((j.3 - l.z_mm as f64).abs() < 1e-4, "{}: z of layer {k}", r.id);
            assert!((j.4 - l.exposure_s as f64).abs() < 1e-4, "{}: exposure of layer {k}", r.id);
            assert_eq!(j.5, crc32fast::hash(&l.mask), "{}: mask of layer {k}", r.id);
        }
    }
}

fn kill9(p: &mut Proc) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(p.0.id() as i32), nix::sys::signal::Signal::SIGKILL)
        .unwrap();
    let _ = p.0.wait();
}

#[test]
fn three_pairs_print_on_two_printers_a_broken_one_and_an_unpaired_one_fail() {
    let rig = Rig::new(2, 0.01);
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
    let rig = Rig::new(1, 0.01);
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
    let rig = Rig::new(1, 0.05);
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
