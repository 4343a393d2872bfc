//! `prusalink` end to end on loopback: the real binary's `print --driver prusalink` against
//! `mock-printer --dialect prusalink` (a mock SL1S behind PrusaLink's legacy API: API key or HTTP
//! Digest, multipart upload opened through the format reader, its own print clock), the real
//! daemon printing a queued job on it, and the driver and client in-process where a test must
//! answer a printer error or look at one request.

use lampshade::printer::driver::{control_channel, CancellationToken, Control, DriverEvent, DriverKind};
use lampshade::printer::driver::{DriverSpec, JobFile, Outcome, Proof, Start};
use lampshade::printer::journal::read_journal;
use lampshade::printer::prusalink::client::{Auth, Client, ClientError};
use lampshade::printer::prusalink::mock::{PrusaLinkFaults, PrusaLinkMock, PrusaLinkMockOptions};
use lampshade::slice::format;
use lampshade::slice::profile::{Material, Profiles};
use lampshade::slice::{job_header, slice_mesh, SliceOptions};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{expected_journal, solids, Mock, BIN};

/// The mock's clock and the host's poll run at this scale: a layer (≈ 6 printer s) is ≈ 120 ms.
const SCALE: &str = "0.02";
const KEY: &str = "Hh5mPq2ZtK9wXr3L";
const PASSWORD: &str = "correct horse battery";

/// A material of the SL1's shape: one bottom layer, one faded one.
fn material() -> Material {
    Material {
        name: "prusalink test resin".into(),
        layer_height_mm: 0.1,
        exposure_s: 2.0,
        bottom_layers: 1,
        bottom_exposure_s: 10.0,
        transition_layers: 1,
        lift_mm: 5.0,
        lift_speed_mm_min: 180.0,
        bottom_lift_mm: 8.0,
        bottom_lift_speed_mm_min: 60.0,
        retract_speed_mm_min: 210.0,
        bottom_retract_speed_mm_min: 120.0,
        light_off_delay_s: 0.5,
        bottom_light_off_delay_s: 1.0,
        pwm: 200,
        bottom_pwm: 255,
        density_g_ml: 1.1,
        price_per_litre: 30.0,
    }
}

/// A ring sliced for the built-in profile `key` (`sl1s`: `.sl1s` at 1620 × 2560; `sl1`: `.sl1` at
/// 1440 × 2560), written at `path`: 15 layers of 0.1 mm.
fn sliced_job(key: &str, path: &Path) -> PathBuf {
    let profiles = Profiles::builtin();
    let printer = profiles.printer(key).unwrap();
    let m = material();
    let mesh = solids::closed_ring(12.0, 2.0, 1.5, 96);
    let opts = SliceOptions { layer_height_mm: None, aa: 1 };
    let mut layers = Vec::new();
    let summary = slice_mesh(&mesh, printer, &m, &opts, |l| {
        layers.push(l.layer);
        Ok(())
    })
    .unwrap();
    let mut w = format::create(path, &job_header(printer, "test", &m, 0.1, 1, None)).unwrap();
    for l in &layers {
        w.write_layer(l).unwrap();
    }
    let previews: Vec<image::RgbImage> =
        printer.format.preview_sizes().iter().map(|&(pw, ph)| image::RgbImage::new(pw, ph)).collect();
    w.finish(&job_header(printer, "test", &m, 0.1, 1, Some(&summary)), &previews).unwrap();
    path.to_path_buf()
}

fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

struct Rig {
    dir: tempfile::TempDir,
    addr: String,
    storage: PathBuf,
    journal: PathBuf,
    requests: PathBuf,
    job: PathBuf,
    key_file: PathBuf,
    password_file: PathBuf,
    _mock: Mock,
}

impl Rig {
    /// A mock SL1S (API key and Digest password both accepted) with `extra` arguments, and a job
    /// sliced for the profile `job_for`.
    fn new(job_for: &str, extra: &[&str]) -> Rig {
        let dir = tempfile::tempdir().unwrap();
        let addr = format!("127.0.0.1:{}", free_tcp_port());
        let storage = dir.path().join("printer-storage");
        let journal = dir.path().join("journal.jsonl");
        let requests = dir.path().join("requests.log");
        let ext = if job_for == "sl1" { "sl1" } else { "sl1s" };
        let job = sliced_job(job_for, &dir.path().join(format!("ring.{ext}")));
        let key_file = dir.path().join("sl1s.key");
        std::fs::write(&key_file, format!("{KEY}\n")).unwrap();
        let password_file = dir.path().join("sl1s.pw");
        std::fs::write(&password_file, format!("{PASSWORD}\n")).unwrap();
        let child = Command::new(BIN)
            .args(["mock-printer", "--dialect", "prusalink", "--listen", &addr, "--printer", "sl1s"])
            .args(["--api-key", KEY, "--password", PASSWORD, "--time-scale", SCALE])
            .arg("--storage")
            .arg(&storage)
            .arg("--journal")
            .arg(&journal)
            .arg("--command-log")
            .arg(&requests)
            .args(extra)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mock = Mock(child);
        let t0 = Instant::now();
        while std::net::TcpStream::connect(&addr).is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the mock PrusaLink printer did not listen on {addr}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        Rig { dir, addr, storage, journal, requests, job, key_file, password_file, _mock: mock }
    }

    fn print(&self, auth: &[&std::ffi::OsStr]) -> Output {
        Command::new(BIN)
            .args(["print", "--driver", "prusalink", "--address", &self.addr, "--time-scale", SCALE])
            .arg("--job")
            .arg(&self.job)
            .args(auth)
            .output()
            .unwrap()
    }

    fn with_key(&self) -> Output {
        self.print(&["--api-key-file".as_ref(), self.key_file.as_os_str()])
    }

    fn requests(&self) -> Vec<String> {
        std::fs::read_to_string(&self.requests).unwrap_or_default().lines().map(str::to_string).collect()
    }

    fn uploads(&self) -> usize {
        self.requests().iter().filter(|l| l.starts_with("POST /api/files/local ")).count()
    }

    fn our_files(&self) -> Vec<String> {
        std::fs::read_dir(&self.storage)
            .map(|d| {
                d.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with("lampshade-"))
                    .collect()
            })
            .unwrap_or_default()
    }
}

/// A finished print: every layer once, in order, from the file as uploaded, progress to N of N,
/// and the job's file gone from the printer afterwards.
fn assert_printed_whole(r: &Rig, out: &Output) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let layers = format::open(&r.job).unwrap().layer_count();
    assert!(layers >= 10, "{layers}");
    assert!(stderr.contains(&format!("layer {layers} of {layers}")), "{stderr}");
    let j = read_journal(&r.journal).unwrap();
    let name = j.first().map(|e| e.job.clone()).unwrap_or_default();
    assert!(name.starts_with("lampshade-") && name.ends_with(".sl1s"), "{name}");
    assert_eq!(j, expected_journal(&r.job, &name));
    assert!(r.our_files().is_empty(), "the ended job's file stays on the printer: {:?}", r.our_files());
}

#[test]
fn an_sl1s_job_goes_up_with_the_api_key_and_prints_layer_for_layer() {
    let r = Rig::new("sl1s", &[]);
    let out = r.with_key();
    assert_printed_whole(&r, &out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("prusalink printer Prusa SL1S") && stderr.contains("1620x2560"), "{stderr}");
    // One upload, taken (201), then started by name.
    let req = r.requests();
    assert_eq!(r.uploads(), 1, "{req:?}");
    assert!(req.iter().any(|l| l == "POST /api/files/local 201"), "{req:?}");
    assert!(
        req.iter().any(|l| l.starts_with("POST /api/files/local/lampshade-") && l.ends_with(" 204")),
        "{req:?}"
    );
    assert!(req.iter().all(|l| !l.ends_with(" 401")), "the key is sent with every request: {req:?}");
}

#[test]
fn http_digest_with_the_printers_user_prints_the_same_job() {
    let r = Rig::new("sl1s", &[]);
    let out = r.print(&["--password-file".as_ref(), r.password_file.as_os_str()]);
    assert_printed_whole(&r, &out);
    // The first request is challenged; the answers after it pass on the nonce it gave.
    let req = r.requests();
    let refused = req.iter().filter(|l| l.ends_with(" 401")).count();
    assert!(refused >= 1 && refused * 10 < req.len(), "{refused} of {} refused: {req:?}", req.len());
    // A wrong user is refused, naming the user and what to check.
    let out = r.print(&[
        "--password-file".as_ref(),
        r.password_file.as_os_str(),
        "--user".as_ref(),
        "admin".as_ref(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("user \"admin\"") && stderr.contains("password_file"), "{stderr}");
}

#[test]
fn a_wrong_api_key_is_refused_with_a_clear_error_before_anything_is_sent() {
    let r = Rig::new("sl1s", &[]);
    std::fs::write(&r.key_file, "not-the-key\n").unwrap();
    let out = r.with_key();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("refused the API key")
            && stderr.contains("HTTP 401")
            && stderr.contains("api_key_file"),
        "{stderr}"
    );
    assert_eq!(r.uploads(), 0, "{:?}", r.requests());
    assert!(read_journal(&r.journal).map(|j| j.is_empty()).unwrap_or(true));
}

#[test]
fn a_job_for_another_display_is_refused_before_upload() {
    // An SL1's .sl1 (1440 × 2560) for an SL1S (1620 × 2560).
    let r = Rig::new("sl1", &[]);
    let out = r.with_key();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("1440x2560") && stderr.contains("1620x2560"), "{stderr}");
    assert_eq!(r.uploads(), 0, "nothing is sent: {:?}", r.requests());
    assert!(r.our_files().is_empty());
    // The printer itself refuses such a project too, in its words, and keeps nothing of it.
    let rt = tokio::runtime::Runtime::new().unwrap();
    let c = Client::new(&r.addr, Auth::ApiKey(KEY.into()), Duration::from_secs(5)).unwrap();
    let e = rt.block_on(c.upload(&r.job, "lampshade-x.sl1", Duration::from_secs(30))).unwrap_err();
    match &e {
        ClientError::Refused { status: 409, message, .. } => {
            assert!(message.contains("WRONG PRINTER MODEL") && message.contains("1440x2560"), "{message}")
        }
        e => panic!("{e:?}"),
    }
    assert!(rt.block_on(c.files()).unwrap().is_empty());
}

#[test]
fn a_reboot_mid_print_is_interrupted_also_under_digest() {
    // The reboot forgets the nonces: the client's next answer is stale and must be asked anew,
    // so what the driver reports is the printer's state, not a refused password.
    let r = Rig::new("sl1s", &["--faults", "reboot-at=4"]);
    let out = r.print(&["--password-file".as_ref(), r.password_file.as_os_str()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("interrupted after layer"), "{stderr}");
    assert!(stderr.contains("no longer has lampshade-") || stderr.contains("rebooted"), "{stderr}");
    let j = read_journal(&r.journal).unwrap();
    assert_eq!(j.len(), 5, "layers 0..=4 exposed before the reboot");
}

#[test]
fn a_dropped_network_mid_print_is_followed_to_the_end() {
    let r = Rig::new("sl1s", &["--faults", "disconnect-at=3"]);
    let out = r.with_key();
    assert_printed_whole(&r, &out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("link lost") || stderr.contains("reconnect"), "{stderr}");
}

/// A spec for the driver in-process against `mock`.
fn spec(mock: &PrusaLinkMock, key_file: &Path) -> DriverSpec {
    let mut s = DriverSpec::new("sl1s-1", DriverKind::Prusalink, "");
    s.address = Some(mock.addr().to_string());
    s.api_key_file = Some(key_file.to_path_buf());
    s.time_scale = 0.02;
    s.reconnect_for = Duration::from_secs(10);
    s
}

fn mock_with(dir: &Path, faults: PrusaLinkFaults) -> PrusaLinkMock {
    let mut o = PrusaLinkMockOptions::new("127.0.0.1:0".parse().unwrap(), dir.join("storage"));
    o.api_key = Some(KEY.into());
    o.time_scale = 0.02;
    o.faults = faults;
    PrusaLinkMock::spawn(o).unwrap()
}

#[test]
fn a_printer_error_pauses_with_its_words_and_resume_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let mock = mock_with(dir.path(), PrusaLinkFaults { error_at: Some(2), ..Default::default() });
    let key = dir.path().join("key");
    std::fs::write(&key, KEY).unwrap();
    let path = sliced_job("sl1s", &dir.path().join("ring.sl1s"));
    let job = JobFile::open("job-7", &path).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (outcome, events) = rt.block_on(async {
        let mut d = lampshade::printer::open_driver(spec(&mock, &key)).unwrap();
        d.connect().await.unwrap();
        d.check(&job).await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (control, control_rx) = control_channel();
        let job2 = job.clone();
        let run = tokio::spawn(async move {
            let o = d.print(&job2, Start::Beginning, tx, control_rx, CancellationToken::new()).await;
            (d, o)
        });
        let mut seen = Vec::new();
        while let Some(e) = rx.recv().await {
            if let DriverEvent::Paused { printer_error: true, .. } = &e {
                // The printer holds the print while paused: no layer after the error's.
                tokio::time::sleep(Duration::from_millis(300)).await;
                assert_eq!(mock.journal().len(), 3);
                control.send(Control::Resume).unwrap();
            }
            seen.push(e);
        }
        let (_d, o) = run.await.unwrap();
        (o, seen)
    });
    assert_eq!(outcome, Ok(Outcome::Finished));
    let paused: Vec<&DriverEvent> =
        events.iter().filter(|e| matches!(e, DriverEvent::Paused { .. })).collect();
    match paused.as_slice() {
        [DriverEvent::Paused { reason, printer_error: true }] => {
            assert!(reason.contains("RESIN TOO LOW") && reason.contains("10108"), "{reason}")
        }
        p => panic!("{p:?}"),
    }
    assert!(events.contains(&DriverEvent::Resumed));
    let name = mock.journal()[0].job.clone();
    assert_eq!(mock.journal(), expected_journal(&path, &name));
}

#[test]
fn after_shutdown_a_new_driver_proves_the_print_and_follows_it_to_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let mock = mock_with(dir.path(), PrusaLinkFaults::default());
    let key = dir.path().join("key");
    std::fs::write(&key, KEY).unwrap();
    let path = sliced_job("sl1s", &dir.path().join("ring.sl1s"));
    let job = JobFile::open("job-8", &path).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut d = lampshade::printer::open_driver(spec(&mock, &key)).unwrap();
        d.connect().await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_control, control_rx) = control_channel();
        let shutdown = CancellationToken::new();
        let stop = shutdown.clone();
        let watch = tokio::spawn(async move {
            while let Some(e) = rx.recv().await {
                if matches!(e, DriverEvent::LayerFinished(ref p) if p.layer == 3) {
                    stop.cancel();
                }
            }
        });
        let o = d.print(&job, Start::Beginning, tx, control_rx, shutdown).await.unwrap();
        let _ = watch.await;
        let Outcome::Detached { last_finished: Some(k) } = o else { panic!("{o:?}") };
        assert!(k >= 2, "{o:?}");
        // A new driver (the daemon restarted): the printer proves it holds the print.
        let mut d = lampshade::printer::open_driver(spec(&mock, &key)).unwrap();
        d.connect().await.unwrap();
        let proof = d.proof_of("job-8", Some(k)).await.unwrap();
        let Proof::Holds(Some(at)) = proof else { panic!("{proof:?}") };
        assert!(at >= k, "{at} < {k}");
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_control, control_rx) = control_channel();
        let o = d.print(&job, Start::Resume { next: at + 1 }, tx, control_rx, CancellationToken::new()).await;
        assert_eq!(o, Ok(Outcome::Finished));
        // Finished and cleaned: nothing to prove any more.
        assert_eq!(d.proof_of("job-8", None).await.unwrap(), Proof::Nothing);
    });
    let name = mock.journal()[0].job.clone();
    assert_eq!(mock.journal(), expected_journal(&path, &name));
    assert_eq!(mock.requests().iter().filter(|l| l.starts_with("POST /api/files/local ")).count(), 1);
}

/// The daemon prints a queued `.sl1s` job on a PrusaLink printer named in its config (API key in
/// a file): the printer exposed it layer for layer, the job is done, its file gone from the printer.
#[test]
fn the_daemon_prints_a_queued_job_on_a_prusalink_printer() {
    use lampshade::farm::spool::{read_records, JobState};
    let r = Rig::new("sl1s", &[]);
    let root = r.dir.path().join("spool");
    let id = "ring-20261224-1";
    let layers = format::open(&r.job).unwrap().layer_count();
    common::farm::queue_sliced_job(&root, id, &r.job, "sl1s", layers);
    let cfg = format!(
        "on_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n\
         [[printer]]\nname = \"sl1s-1\"\ndriver = \"prusalink\"\naddress = \"{}\"\napi_key_file = {:?}\n\
         time_scale = 0.02\nprofile = \"sl1s\"\nmaterial = \"standard\"\n",
        r.addr, r.key_file
    );
    let cfg_path = r.dir.path().join("lampshade.toml");
    std::fs::write(&cfg_path, cfg).unwrap();
    let log = r.dir.path().join("daemon.log");
    let daemon = Mock(
        Command::new(BIN)
            .args(["daemon", "--config"])
            .arg(&cfg_path)
            .env("RUST_LOG", "info")
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let t0 = Instant::now();
    let done = loop {
        if let Some(d) = read_records(&root.join("done")).into_iter().find(|j| j.id == id) {
            break d;
        }
        let failed = read_records(&root.join("failed"));
        assert!(
            failed.is_empty() && t0.elapsed() < Duration::from_secs(60),
            "the job did not finish: work {:?}\nfailed {failed:?}\n{}",
            read_records(&root.join("work")),
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    drop(daemon);
    assert_eq!(done.state, JobState::Done, "{done:?}");
    let name = lampshade::printer::job_name::file_name_for(&format!("{id}.c0"), format::Format::Sl1s);
    let j = read_journal(&r.journal).unwrap();
    assert_eq!(j, expected_journal(&root.join("done").join(id).join("job.sl1s"), &name));
    assert!(r.our_files().is_empty(), "the ended job's file stays on the printer: {:?}", r.our_files());
}
