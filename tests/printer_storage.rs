//! `storage`, a printer with no link, through the real daemon: the job file is copied to the
//! printer's drive (a temp dir is the printer) and verified, the job waits `at-printer` until the
//! operator says `printed` or `failed --reason`, on the command line or the web page's API, and a
//! restart (SIGTERM or `kill -9`) keeps it waiting without copying or removing the file.

mod common;

use common::farm::{history_notes, kill9, spawn_daemon, wait_until, Proc};
use lampshade::farm::spool::{read_records, JobRecord, JobState};
use lampshade::printer::job_name::file_name_for;
use lampshade::slice::format::Format;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

const LAYERS: u32 = 6;
const TOKEN: &str = "stick-token-7c1d";

/// A small job for the 16x8 display of the `tiny-photon` profile, its layers differing: a `.pm5s`,
/// what an Anycubic Photon Mono M5s reads from its stick.
fn small_job(dir: &Path) -> PathBuf {
    use lampshade::job::PrintLayer;
    use lampshade::slice::format::{mask_from_runs, FileFormat, Format, JobHeader, PrintSettings};
    let path = dir.join("ring.pm5s");
    let header = JobHeader {
        format: FileFormat::new(Format::Pm5s),
        printer_name: "Tiny Photon".into(),
        material_name: "standard".into(),
        resolution_px: [16, 8],
        display_mm: [1.6, 0.8],
        z_max_mm: 10.0,
        mirror_x: true,
        mirror_y: false,
        layer_height_mm: 0.05,
        layers: LAYERS,
        aa: 1,
        settings: PrintSettings {
            exposure_s: 2.0,
            bottom_exposure_s: 2.0,
            pwm: 255,
            bottom_pwm: 255,
            ..PrintSettings::default()
        },
        print_time_s: 0.0,
        volume_mm3: 0.0,
        weight_g: 0.0,
        price: 0.0,
    };
    let mut w = lampshade::slice::format::create(&path, &header).unwrap();
    for k in 0..LAYERS {
        let lit = 1 + (k * 11) % 120;
        w.write_layer(&PrintLayer {
            index: k,
            z_mm: 0.05 * (k + 1) as f32,
            exposure_s: 2.0,
            light_off_delay_s: 0.0,
            lift_mm: 0.0,
            lift_speed_mm_min: 0.0,
            retract_speed_mm_min: 0.0,
            pwm: 255,
            mask: mask_from_runs([(0, 128 - lit), (255, lit)]),
        })
        .unwrap();
    }
    w.finish(&header, &[]).unwrap();
    path
}

/// A spool with sliced jobs queued for printer `vat-1`, whose drive is `stick/`.
struct Rig {
    dir: tempfile::TempDir,
    stick: PathBuf,
    root: PathBuf,
    cfg: PathBuf,
    log: PathBuf,
    job: PathBuf,
    http: Option<String>,
}

impl Rig {
    /// Jobs `ids` queued (printed in this order); `http`: serve the API on a free loopback port.
    fn new(ids: &[&str], http: bool) -> Rig {
        let dir = tempfile::tempdir().unwrap();
        let stick = dir.path().join("stick");
        std::fs::create_dir(&stick).unwrap();
        let root = dir.path().join("spool");
        let job = small_job(dir.path());
        for id in ids {
            common::farm::queue_sliced_job(&root, id, &job, "tiny-photon", LAYERS);
        }
        let mut cfg = format!(
            "on_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n\
             [status]\nfile = {:?}\nsocket = {:?}\n\
             [profiles.tiny-photon]\nbase = \"photon-mono-m5s\"\nname = \"Tiny Photon\"\nresolution_px = [16, 8]\ndisplay_mm = [1.6, 0.8]\n\
             [[printer]]\nname = \"vat-1\"\ndriver = \"storage\"\nstorage = {stick:?}\nprofile = \"tiny-photon\"\nmaterial = \"standard\"\n",
            dir.path().join("status.json"),
            dir.path().join("status.sock"),
        );
        let mut base = None;
        if http {
            let token = dir.path().join("http-token");
            std::fs::write(&token, format!("{TOKEN}\n")).unwrap();
            let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
            cfg += &format!("[http]\nlisten = \"127.0.0.1:{port}\"\ntoken_file = {token:?}\n");
            base = Some(format!("http://127.0.0.1:{port}"));
        }
        let path = dir.path().join("lampshade.toml");
        std::fs::write(&path, cfg).unwrap();
        Rig { log: dir.path().join("daemon.log"), cfg: path, stick, root, job, http: base, dir }
    }

    fn start(&self) -> Proc {
        spawn_daemon(&self.cfg, self.dir.path(), &self.log)
    }

    /// `lampshade ARGS --config CFG`.
    fn cli(&self, args: &[&str]) -> Output {
        Command::new(common::BIN).args(args).arg("--config").arg(&self.cfg).output().unwrap()
    }

    /// Where job `id`'s (first copy's) file goes on the drive.
    fn file(&self, id: &str) -> PathBuf {
        self.stick.join(file_name_for(&format!("{id}.c0"), Format::Pm5s))
    }

    fn record(&self, sub: &str, id: &str) -> Option<JobRecord> {
        read_records(&self.root.join(sub)).into_iter().find(|r| r.id == id)
    }

    fn wait_in(&self, sub: &str, id: &str, state: JobState) -> JobRecord {
        wait_until(30.0, &format!("{id} {state} in {sub}/"), &self.log, || {
            self.record(sub, id).filter(|r| r.state == state)
        })
    }

    /// The job's print.log in work/.
    fn print_log(&self, id: &str) -> String {
        std::fs::read_to_string(self.root.join("work").join(id).join("print.log")).unwrap_or_default()
    }

    /// Our files on the drive and the others, by name.
    fn drive(&self) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(&self.stick)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }
}

fn ok(out: &Output) -> String {
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{text}");
    text
}

fn refused(out: &Output) -> String {
    let text = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    text
}

/// The copy on the drive is the job byte for byte under its print's name, the job is `at-printer`
/// on vat-1 in `status --json`, and `printed` finishes it as a normal print (done/, the record
/// saying the operator reported it). A file the daemon did not write stays on the drive.
#[test]
fn the_job_file_is_copied_verified_and_waits_at_the_printer_until_printed() {
    let id = "ring-20270101-1";
    let r = Rig::new(&[id], false);
    std::fs::write(r.stick.join("benchy.pwmx"), b"the user's own").unwrap();
    let _d = r.start();
    let rec = r.wait_in("work", id, JobState::AtPrinter);
    assert_eq!(rec.printer.as_deref(), Some("vat-1"));
    assert_eq!(std::fs::read(r.file(id)).unwrap(), std::fs::read(&r.job).unwrap(), "byte for byte");
    let log = r.print_log(id);
    assert!(log.contains("size and CRC-32 verified"), "{log}");
    assert!(log.contains(&format!("on the printer's drive as {}", r.file(id).display())), "{log}");
    let status: serde_json::Value = serde_json::from_str(&ok(&r.cli(&["status", "--json"]))).unwrap();
    let entry = status["queue"].as_array().unwrap().iter().find(|q| q["id"] == id).cloned();
    let entry = entry.unwrap_or_else(|| panic!("{status:#}"));
    assert_eq!((entry["state"].as_str(), entry["printer"].as_str()), (Some("at-printer"), Some("vat-1")));
    let text = ok(&r.cli(&["status"]));
    assert!(text.contains(id) && text.contains("at-printer"), "{text}");
    // It stays waiting: nothing but the operator ends it.
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(r.record("work", id).unwrap().state, JobState::AtPrinter);
    let said = ok(&r.cli(&["printed", id]));
    assert!(said.contains("printed requested (job was at-printer)"), "{said}");
    let done = r.wait_in("done", id, JobState::Done);
    assert_eq!(done.copies_done, 1);
    let notes = history_notes(&done);
    assert!(notes.contains("the operator reported that the print came out"), "{notes}");
    assert!(r.drive().contains(&"benchy.pwmx".to_string()), "{:?}", r.drive());
}

/// `printed` and `failed` apply to a job at the printer only; `failed` needs the operator's
/// reason, which becomes the failed job's error word for word.
#[test]
fn failed_at_the_printer_fails_the_job_in_the_operators_words() {
    let id = "ring-20270101-2";
    let r = Rig::new(&[id], false);
    for args in [&["printed", id][..], &["failed", id, "--reason", "resin ran out"][..]] {
        let e = refused(&r.cli(args));
        assert!(e.contains("is queued") && e.contains("applies to jobs at a printer with no link"), "{e}");
    }
    assert!(!r.root.join("work").join(id).join("printed").exists(), "nothing recorded");
    let _d = r.start();
    r.wait_in("work", id, JobState::AtPrinter);
    let e = refused(&r.cli(&["failed", id]));
    assert!(e.contains("needs the operator's reason"), "{e}");
    let e = refused(&r.cli(&["printed", id, "--reason", "x"]));
    assert!(e.contains("--reason goes with failed only"), "{e}");
    ok(&r.cli(&["failed", id, "--reason", "resin ran out"]));
    let failed = r.wait_in("failed", id, JobState::Failed);
    let error = failed.error.unwrap();
    assert_eq!(error.reason, "failed at the printer: resin ran out");
    let on_disk: serde_json::Value =
        serde_json::from_slice(&std::fs::read(r.root.join("failed").join(id).join("state.json")).unwrap())
            .unwrap();
    assert_eq!(on_disk["error"]["reason"], "failed at the printer: resin ran out");
    assert_eq!(on_disk["error"]["stage"], "print");
    let e = refused(&r.cli(&["printed", id]));
    assert!(e.contains("no job"), "a failed job is no longer in work/: {e}");
}

/// SIGTERM, then `kill -9`, while the job waits at the printer: each restart finds the file on the
/// drive (the proof), keeps the job at-printer (never printing or interrupted), neither copies the
/// file again nor removes it; `printed` then finishes it.
#[test]
fn a_restart_while_at_the_printer_keeps_the_job_waiting_and_the_file_untouched() {
    let id = "ring-20270101-3";
    let r = Rig::new(&[id], false);
    let mut d = r.start();
    r.wait_in("work", id, JobState::AtPrinter);
    let placed = std::fs::metadata(r.file(id)).unwrap();
    let waits = |r: &Rig| r.print_log(id).matches("on the printer's drive as").count();
    assert_eq!(waits(&r), 1);
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(d.0.id() as i32), nix::sys::signal::Signal::SIGTERM)
        .unwrap();
    let status = d.0.wait().unwrap();
    assert!(status.success(), "{status}: {}", std::fs::read_to_string(&r.log).unwrap_or_default());
    assert_eq!(r.record("work", id).unwrap().state, JobState::AtPrinter, "recorded waiting at shutdown");
    for (k, crash) in [(2, true), (3, false)] {
        let mut d = r.start();
        wait_until(30.0, "the job found waiting again", &r.log, || (waits(&r) == k).then_some(()));
        let rec = r.record("work", id).unwrap();
        assert_eq!(rec.state, JobState::AtPrinter, "{}", history_notes(&rec));
        let now = std::fs::metadata(r.file(id)).unwrap();
        assert_eq!((now.ino(), now.mtime_nsec()), (placed.ino(), placed.mtime_nsec()), "not copied again");
        if crash {
            kill9(&mut d);
            continue;
        }
        let log = r.print_log(id);
        assert_eq!(log.matches("size and CRC-32 verified").count(), 1, "copied once: {log}");
        assert_eq!(log.matches("is still on the drive, the job byte for byte").count(), 2, "{log}");
        ok(&r.cli(&["printed", id]));
        let done = r.wait_in("done", id, JobState::Done);
        // From the first wait on, the record never says printing or interrupted.
        let first = done.history.iter().position(|t| t.state == JobState::AtPrinter).unwrap();
        let after: Vec<JobState> = done.history[first..].iter().map(|t| t.state).collect();
        assert!(
            after.iter().all(|s| matches!(s, JobState::AtPrinter | JobState::Done)),
            "{}",
            history_notes(&done)
        );
        assert!(r.file(id).exists(), "the file stays on the drive until the next print is copied");
    }
}

/// The web page's API: the status and the event stream show the job at-printer; `printed` and
/// `failed` need the token, apply to a job at the printer only, `failed` needs a reason; the
/// next job's copy removes the ended print's file.
#[test]
fn printed_and_failed_through_the_api() {
    use reqwest::blocking::Client;
    use reqwest::StatusCode;
    let (a, b) = ("ring-20270101-4", "ring-20270101-5");
    let r = Rig::new(&[a, b], true);
    std::fs::write(r.stick.join("benchy.pwmx"), b"the user's own").unwrap();
    let base = r.http.clone().unwrap();
    let http = Client::builder().timeout(Duration::from_secs(30)).build().unwrap();
    let post = |path: &str, token: bool, body: Option<&str>| {
        let mut req = http.post(format!("{base}{path}"));
        if token {
            req = req.bearer_auth(TOKEN);
        }
        if let Some(b) = body {
            req = req.header("content-type", "application/json").body(b.to_string());
        }
        let resp = req.send().unwrap();
        let code = resp.status();
        (code, resp.json::<serde_json::Value>().unwrap_or_default())
    };
    let _d = r.start();
    r.wait_in("work", a, JobState::AtPrinter);
    let status: serde_json::Value = http.get(format!("{base}/api/status")).send().unwrap().json().unwrap();
    let job = status["jobs"].as_array().unwrap().iter().find(|j| j["id"] == a).cloned().unwrap();
    assert_eq!(job["state"], "at-printer", "{status:#}");
    assert_eq!(status["by_state"]["at-printer"], 1, "{status:#}");
    // The event stream's first event is the same document.
    let mut events = http.get(format!("{base}/api/events")).send().unwrap();
    let mut seen = String::new();
    let mut buf = [0u8; 4096];
    while !seen.contains("\n\n") {
        let n = std::io::Read::read(&mut events, &mut buf).unwrap();
        assert!(n > 0, "the stream ended: {seen}");
        seen += &String::from_utf8_lossy(&buf[..n]);
    }
    assert!(seen.starts_with("event: status") && seen.contains(r#""state":"at-printer""#), "{seen}");
    drop(events);

    let (code, body) = post(&format!("/api/jobs/{b}/printed"), true, None);
    assert_eq!(code, StatusCode::CONFLICT, "{body}");
    assert!(body["error"].as_str().unwrap().contains("is queued"), "{body}");
    let (code, _) = post(&format!("/api/jobs/{a}/printed"), false, None);
    assert_eq!(code, StatusCode::UNAUTHORIZED);
    let (code, _) = post(&format!("/api/jobs/{a}/failed"), false, Some(r#"{"reason": "x"}"#));
    assert_eq!(code, StatusCode::UNAUTHORIZED);
    for bad in [None, Some("not json"), Some(r#"{"reason": "   "}"#), Some(r#"{"why": "x"}"#)] {
        let (code, body) = post(&format!("/api/jobs/{a}/failed"), true, bad);
        assert_eq!(code, StatusCode::BAD_REQUEST, "{bad:?}: {body}");
        assert!(body["error"].is_string(), "{body}");
    }
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(r.record("work", a).unwrap().state, JobState::AtPrinter, "refused requests changed nothing");

    let (code, body) = post(&format!("/api/jobs/{a}/printed"), true, None);
    assert_eq!(code, StatusCode::OK, "{body}");
    assert_eq!((body["requested"].as_str(), body["state"].as_str()), (Some("printed"), Some("at-printer")));
    r.wait_in("done", a, JobState::Done);
    r.wait_in("work", b, JobState::AtPrinter);
    let b_name = r.file(b).file_name().unwrap().to_string_lossy().into_owned();
    assert_eq!(
        r.drive(),
        ["benchy.pwmx".to_string(), b_name],
        "the ended print's file went, the user's stayed"
    );
    let (code, body) = post(&format!("/api/jobs/{a}/printed"), true, None);
    assert_eq!(code, StatusCode::CONFLICT, "a finished job: {body}");

    let (code, body) =
        post(&format!("/api/jobs/{b}/failed"), true, Some(r#"{"reason": "the plate came loose"}"#));
    assert_eq!(code, StatusCode::OK, "{body}");
    let failed = r.wait_in("failed", b, JobState::Failed);
    assert_eq!(failed.error.unwrap().reason, "failed at the printer: the plate came loose");
}
