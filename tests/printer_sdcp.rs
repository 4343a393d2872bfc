//! `sdcp` end to end on loopback: the real binary's `print --driver sdcp` and `discover` against
//! `mock-printer --dialect sdcp` (a mock SDCP V3 printer: WebSocket, chunked HTTP upload with MD5,
//! its own print clock), the real daemon printing a queued job on it, and the driver in-process
//! where the test must answer a printer error with a resume.

use lampshade::printer::driver::{control_channel, CancellationToken, Control, DriverEvent, DriverKind};
use lampshade::printer::driver::{DriverSpec, JobFile, Outcome, Start};
use lampshade::printer::journal::read_journal;
use lampshade::printer::sdcp::mock::{SdcpFaults, SdcpMock, SdcpMockOptions};
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::sdcp::{free_tcp_port, free_udp_port, noisy_job, LAYERS, PROFILE, RES, SCALE};
use common::{expected_journal, Mock, BIN};

struct Rig {
    dir: tempfile::TempDir,
    addr: String,
    storage: PathBuf,
    journal: PathBuf,
    uploads: PathBuf,
    job: PathBuf,
    cfg: PathBuf,
    /// The profile the mock takes its display and model from.
    printer: &'static str,
    mock: Option<Mock>,
}

impl Rig {
    fn new(mock_args: &[&str]) -> Rig {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("profiles.toml");
        std::fs::write(&cfg, PROFILE).unwrap();
        let mut r = Rig {
            addr: format!("127.0.0.1:{}", free_tcp_port()),
            storage: dir.path().join("printer-storage"),
            journal: dir.path().join("journal.jsonl"),
            uploads: dir.path().join("uploads.log"),
            job: noisy_job(&dir.path().join("ring.goo")),
            cfg,
            dir,
            printer: "tiny-sdcp",
            mock: None,
        };
        r.start(mock_args);
        r
    }

    fn start(&mut self, extra: &[&str]) {
        let child = Command::new(BIN)
            .args(["mock-printer", "--dialect", "sdcp", "--listen", &self.addr, "--printer", self.printer])
            .arg("--config")
            .arg(&self.cfg)
            .arg("--storage")
            .arg(&self.storage)
            .args(["--time-scale", SCALE])
            .arg("--journal")
            .arg(&self.journal)
            .arg("--upload-log")
            .arg(&self.uploads)
            .args(extra)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mock = Mock(child);
        let t0 = Instant::now();
        while std::net::TcpStream::connect(&self.addr).is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the mock SDCP printer did not listen on {}",
                self.addr
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        self.mock = Some(mock);
    }

    fn print(&self, extra: &[&str]) -> Output {
        Command::new(BIN)
            .args(["print", "--driver", "sdcp", "--address", &self.addr, "--time-scale", SCALE])
            .arg("--job")
            .arg(&self.job)
            .args(extra)
            .output()
            .unwrap()
    }

    /// One line per chunk the printer received: (uuid, offset, outcome).
    fn chunks(&self) -> Vec<(String, u64, String)> {
        std::fs::read_to_string(&self.uploads)
            .unwrap_or_default()
            .lines()
            .map(|l| {
                let mut w = l.splitn(4, ' ');
                let uuid = w.next().unwrap().to_string();
                let offset = w.next().unwrap().parse().unwrap();
                let _len = w.next();
                (uuid, offset, w.next().unwrap_or("").to_string())
            })
            .collect()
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

/// A finished print: every layer exposed once, in order, from the file as uploaded, and progress
/// reported to N of N; the job file is gone from the printer afterwards.
fn assert_printed_whole(r: &Rig, out: &Output) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("layer {LAYERS} of {LAYERS}")), "{stderr}");
    let j = read_journal(&r.journal).unwrap();
    let name = j.first().map(|e| e.job.clone()).unwrap_or_default();
    assert!(name.starts_with("lampshade-") && name.ends_with(".goo"), "{name}");
    assert_eq!(j, expected_journal(&r.job, &name));
    assert!(r.our_files().is_empty(), "the ended job's file stays on the printer: {:?}", r.our_files());
}

#[test]
fn a_job_is_uploaded_in_chunks_and_printed_to_the_last_layer() {
    let mut r = Rig::new(&[]);
    // A file of an earlier print of ours is cleared; the owner's own file is not touched.
    r.mock = None;
    std::fs::write(r.storage.join("lampshade-old-1.goo"), b"ended print").unwrap();
    std::fs::write(r.storage.join("benchy.goo"), b"the owner's file").unwrap();
    r.start(&[]);
    let out = r.print(&[]);
    assert_printed_whole(&r, &out);
    assert!(r.storage.join("benchy.goo").exists());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("removed ended job files") && stderr.contains("lampshade-old-1.goo"), "{stderr}");
    let size = std::fs::metadata(&r.job).unwrap().len();
    let chunks = r.chunks();
    assert!(size > 1 << 20, "the job takes more than one chunk: {size}");
    let offsets: Vec<u64> = chunks.iter().map(|c| c.1).collect();
    let want: Vec<u64> = (0..size.div_ceil(1 << 20)).map(|k| k << 20).collect();
    assert_eq!(offsets, want, "1 MB chunks in order: {chunks:?}");
    assert!(chunks.iter().all(|c| c.2 == "ok" && c.0 == chunks[0].0), "one transfer: {chunks:?}");
    assert!(stderr.contains("sdcp printer Tiny SDCP"), "{stderr}");
}

#[test]
fn a_dropped_websocket_is_reopened_and_the_print_followed_to_the_end() {
    let r = Rig::new(&["--faults", "disconnect-at=6"]);
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("link lost"), "{stderr}");
    assert!(stderr.contains("reconnected"), "{stderr}");
    assert_printed_whole(&r, &out);
    // Every layer reported once, in order, across the drop.
    let reported: Vec<u32> = stderr
        .lines()
        .filter_map(|l| l.strip_prefix("layer ")?.split_whitespace().next()?.parse().ok())
        .collect();
    assert_eq!(reported, (1..=LAYERS).collect::<Vec<_>>(), "{stderr}");
}

#[test]
fn a_corrupted_chunk_fails_the_printers_md5_check_and_the_file_goes_again() {
    let r = Rig::new(&["--faults", "chunk-corrupt=0"]);
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("MD5 check") && stderr.contains("sending the file again"), "{stderr}");
    let chunks = r.chunks();
    let n = std::fs::metadata(&r.job).unwrap().len().div_ceil(1 << 20) as usize;
    assert!(n >= 2 && chunks.len() == 2 * n, "{chunks:?}");
    let (first, again) = chunks.split_at(n);
    assert_eq!(first[0].2, "corrupted", "{chunks:?}");
    assert_eq!(first[n - 1].2, "md5-failed", "the printer's check of the whole file failed: {chunks:?}");
    // The second transfer has its own Uuid, starts at 0 and is taken whole.
    assert!(first.iter().all(|c| c.0 == first[0].0) && again.iter().all(|c| c.0 == again[0].0));
    assert_ne!(first[0].0, again[0].0);
    let offsets: Vec<u64> = again.iter().map(|c| c.1).collect();
    assert_eq!(offsets, (0..n as u64).map(|k| k << 20).collect::<Vec<_>>());
    assert!(again.iter().all(|c| c.2 == "ok"), "{chunks:?}");
    // What the printer exposed is the job, byte for byte (each layer's CRC).
    assert_printed_whole(&r, &out);
}

#[test]
fn a_lost_chunk_is_sent_again_at_its_offset() {
    let r = Rig::new(&["--faults", "chunk-lost=1"]);
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("refused the chunk") && stderr.contains("sending it again"), "{stderr}");
    let chunks = r.chunks();
    assert_eq!(chunks[1].2, "lost", "{chunks:?}");
    assert_eq!((chunks[2].1, chunks[2].2.as_str()), (chunks[1].1, "ok"), "the same chunk again: {chunks:?}");
    assert!(chunks.iter().all(|c| c.0 == chunks[0].0), "one transfer: {chunks:?}");
    assert_printed_whole(&r, &out);
}

#[test]
fn a_printer_that_rebooted_mid_print_ends_interrupted() {
    let r = Rig::new(&["--faults", "reboot-at=5"]);
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("interrupted after layer"), "{stderr}");
    assert!(stderr.contains("rebooted"), "{stderr}");
    let j = read_journal(&r.journal).unwrap();
    assert_eq!(j.len(), 6, "the printer exposed layers 0..=5 before it rebooted");
}

#[test]
fn a_job_for_another_display_fails_before_upload_in_the_printers_words() {
    let mut r = Rig::new(&[]);
    // The same mock, now with a 12K Saturn's display.
    r.mock = None;
    r.printer = "saturn3-ultra";
    r.start(&[]);
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains(&r.addr), "names the printer: {stderr}");
    assert!(stderr.contains("sliced for 256x128 px"), "{stderr}");
    assert!(
        stderr.contains("Resolution \"11520x5120\"") && stderr.contains("Elegoo Saturn 3 Ultra"),
        "the printer's words: {stderr}"
    );
    assert!(r.chunks().is_empty(), "nothing uploaded: {:?}", r.chunks());
    assert!(read_journal(&r.journal).map_or(true, |j| j.is_empty()));
    assert!(r.job.exists(), "the job is kept");
}

#[test]
fn discovery_on_a_loopback_port_lists_the_printer() {
    let udp = free_udp_port();
    let r = Rig::new(&["--discovery-port", &udp.to_string(), "--mainboard-id", "00000000cafe0001"]);
    let port = r.addr.rsplit(':').next().unwrap().to_string();
    let out = Command::new(BIN)
        .args([
            "discover",
            "--timeout",
            "1",
            "--to",
            "127.0.0.1",
            "--port",
            &udp.to_string(),
            "--control-port",
            &port,
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = stdout.lines().find(|l| l.contains("00000000cafe0001")).unwrap_or_else(|| panic!("{stdout}"));
    for want in ["mock-tiny-sdcp", "Tiny SDCP", "V1.0.0", "256x128", "127.0.0.1"] {
        assert!(line.contains(want), "{want} in {line}");
    }
    // Nothing answers on another port.
    let out = Command::new(BIN)
        .args(["discover", "--timeout", "0.3", "--to", "127.0.0.1", "--port", &free_udp_port().to_string()])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no SDCP printer answered"));
}

/// The daemon prints a queued job on an SDCP printer named in its config: the printer exposed the
/// job's `.goo` layer for layer, the job is done, and its file is gone from the printer.
#[test]
fn the_daemon_prints_a_queued_job_on_an_sdcp_printer() {
    use lampshade::farm::spool::{read_records, JobState};
    let r = Rig::new(&[]);
    let root = r.dir.path().join("spool");
    let id = "ring-20261216-1";
    common::farm::queue_sliced_job(&root, id, &r.job, "tiny-sdcp", LAYERS);
    let cfg = format!(
        "on_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n\
         {PROFILE}[[printer]]\nname = \"net-1\"\ndriver = \"sdcp\"\naddress = \"{}\"\ntime_scale = 0.02\n\
         profile = \"tiny-sdcp\"\nmaterial = \"standard\"\n",
        r.addr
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
    let j = read_journal(&r.journal).unwrap();
    let name = lampshade::printer::job_name::file_name_for(
        &format!("{id}.c0"),
        lampshade::slice::format::Format::Goo,
    );
    assert_eq!(j, expected_journal(&root.join("done").join(id).join("job.goo"), &name));
    assert!(r.our_files().is_empty(), "the ended job's file stays on the printer: {:?}", r.our_files());
}

/// In-process: a printer error pauses the print in the printer's words; a resume finishes it.
#[test]
fn a_printer_error_pauses_in_its_own_words_and_resume_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let job_path = noisy_job(&dir.path().join("ring.goo"));
    let mut o = SdcpMockOptions::new("127.0.0.1:0".parse().unwrap(), dir.path().join("storage"));
    o.resolution = RES;
    o.time_scale = 0.02;
    o.faults = SdcpFaults { error_at: Some(3), ..SdcpFaults::default() };
    let mock = SdcpMock::spawn(o).unwrap();
    let mut spec = DriverSpec::new("net-a", DriverKind::Sdcp, "");
    spec.address = Some(mock.addr().to_string());
    spec.time_scale = 0.02;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (outcome, events) = rt.block_on(async move {
        let mut d = lampshade::printer::open_driver(spec).unwrap();
        let job = JobFile::open("job-7", &job_path).unwrap();
        d.connect().await.unwrap();
        d.check(&job).await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (ctl, ctl_rx) = control_channel();
        let collector = tokio::spawn(async move {
            let mut seen = Vec::new();
            while let Some(e) = rx.recv().await {
                if matches!(e, DriverEvent::Paused { printer_error: true, .. }) {
                    let _ = ctl.send(Control::Resume);
                }
                seen.push(e);
            }
            seen
        });
        let outcome = d.print(&job, Start::Beginning, tx, ctl_rx, CancellationToken::new()).await;
        d.close().await;
        (outcome, collector.await.unwrap())
    });
    assert_eq!(outcome.unwrap(), Outcome::Finished);
    let paused: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            DriverEvent::Paused { reason, printer_error } => Some((reason.clone(), *printer_error)),
            _ => None,
        })
        .collect();
    assert_eq!(
        paused,
        vec![("resin level low detected (ErrorStatusReason 3)".to_string(), true)],
        "{events:?}"
    );
    let at_pause = events.iter().position(|e| matches!(e, DriverEvent::Paused { .. })).unwrap();
    assert!(events.iter().skip(at_pause).any(|e| *e == DriverEvent::Resumed), "{events:?}");
    let finished: Vec<u32> = events
        .iter()
        .filter_map(|e| if let DriverEvent::LayerFinished(p) = e { Some(p.layer) } else { None })
        .collect();
    assert_eq!(finished, (1..=LAYERS).collect::<Vec<_>>());
    let name = lampshade::printer::job_name::file_name_for("job-7", lampshade::slice::format::Format::Goo);
    assert_eq!(mock.journal(), expected_journal(&dir.path().join("ring.goo"), &name));
}

/// In-process: shutdown lets go at once; a new driver proves the print from the printer's status
/// and follows it to the end without starting it again.
#[test]
fn shutdown_lets_go_and_a_new_driver_proves_and_follows_the_print() {
    let dir = tempfile::tempdir().unwrap();
    let job_path = noisy_job(&dir.path().join("ring.goo"));
    let mut o = SdcpMockOptions::new("127.0.0.1:0".parse().unwrap(), dir.path().join("storage"));
    o.resolution = RES;
    o.time_scale = 0.02;
    let mock = SdcpMock::spawn(o).unwrap();
    let mut spec = DriverSpec::new("net-b", DriverKind::Sdcp, "");
    spec.address = Some(mock.addr().to_string());
    spec.time_scale = 0.02;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let task_before = std::sync::Arc::new(std::sync::Mutex::new(None));
    let (detached, proof, resumed) = rt.block_on(async {
        let job = JobFile::open("job-8", &job_path).unwrap();
        let mut d = lampshade::printer::open_driver(spec.clone()).unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_ctl, ctl_rx) = control_channel();
        let shutdown = CancellationToken::new();
        let stop = shutdown.clone();
        tokio::spawn(async move {
            while let Some(e) = rx.recv().await {
                if matches!(&e, DriverEvent::LayerFinished(p) if p.layer == 3) {
                    stop.cancel();
                }
            }
        });
        let detached = d.print(&job, Start::Beginning, tx, ctl_rx, shutdown).await.unwrap();
        d.close().await;
        *task_before.lock().unwrap() = mock.task_id();
        let mut d = lampshade::printer::open_driver(spec).unwrap();
        let proof = d.proof_of("job-8", None).await.unwrap();
        let next = match proof {
            lampshade::printer::driver::Proof::Holds(l) => l.map_or(0, |l| l + 1),
            _ => 0,
        };
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_ctl, ctl_rx) = control_channel();
        let resumed = d.print(&job, Start::Resume { next }, tx, ctl_rx, CancellationToken::new()).await;
        d.close().await;
        (detached, proof, resumed)
    });
    let Outcome::Detached { last_finished: Some(k) } = detached else { panic!("{detached:?}") };
    assert!(k >= 2, "{k}");
    let lampshade::printer::driver::Proof::Holds(Some(held)) = proof else { panic!("{proof:?}") };
    assert!(held >= k && held < LAYERS - 1, "{held}");
    assert!(task_before.lock().unwrap().is_some(), "the printer was printing when the driver let go");
    assert_eq!(resumed.unwrap(), Outcome::Finished);
    // Started once: every layer exposed once, and a single upload.
    let name = lampshade::printer::job_name::file_name_for("job-8", lampshade::slice::format::Format::Goo);
    assert_eq!(mock.journal(), expected_journal(&job_path, &name));
    let uuids: std::collections::BTreeSet<_> = mock.chunks().into_iter().map(|c| c.uuid).collect();
    assert_eq!(uuids.len(), 1);
}

/// In-process: a configured mainboard id that the printer at the address does not have is a
/// connect error naming both, before anything is sent.
#[test]
fn another_mainboard_at_the_address_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = SdcpMockOptions::new("127.0.0.1:0".parse().unwrap(), dir.path().join("storage"));
    o.resolution = RES;
    let mock = SdcpMock::spawn(o).unwrap();
    let mut spec = DriverSpec::new("net-c", DriverKind::Sdcp, "");
    spec.address = Some(mock.addr().to_string());
    spec.mainboard_id = Some("00000000deadbeef".into());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let e =
        rt.block_on(async { lampshade::printer::open_driver(spec).unwrap().connect().await }).unwrap_err();
    assert_eq!(e.kind, lampshade::printer::driver::ErrorKind::Connect);
    assert!(e.message.contains("00000000deadbeef") && e.message.contains("000000000001d354"), "{e}");
    assert!(mock.chunks().is_empty());
}

/// In-process: a printer named only by its mainboard id is found by discovery (a loopback port)
/// and reached on the SDCP control port, 3030 (skipped where that port is taken on this host).
#[test]
fn a_printer_named_by_mainboard_id_is_found_by_discovery_and_prints() {
    if std::net::TcpListener::bind("127.0.0.1:3030").is_err() {
        println!("skipped: 127.0.0.1:3030 is in use here");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let job_path = noisy_job(&dir.path().join("ring.goo"));
    let mut o = SdcpMockOptions::new("127.0.0.1:3030".parse().unwrap(), dir.path().join("storage"));
    o.discovery = Some("127.0.0.1:0".parse().unwrap());
    o.resolution = RES;
    o.time_scale = 0.02;
    o.mainboard_id = "00000000beef0002".into();
    let mock = SdcpMock::spawn(o).unwrap();
    let mut spec = DriverSpec::new("net-d", DriverKind::Sdcp, "");
    spec.mainboard_id = Some("00000000BEEF0002".into());
    spec.discovery = mock.discovery_addr().unwrap();
    spec.time_scale = 0.02;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let outcome = rt.block_on(async {
        let mut d = lampshade::printer::open_driver(spec).unwrap();
        let job = JobFile::open("job-9", &job_path).unwrap();
        d.check(&job).await.unwrap();
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_ctl, ctl_rx) = control_channel();
        let o = d.print(&job, Start::Beginning, tx, ctl_rx, CancellationToken::new()).await;
        d.close().await;
        o
    });
    assert_eq!(outcome.unwrap(), Outcome::Finished);
    let name = lampshade::printer::job_name::file_name_for("job-9", lampshade::slice::format::Format::Goo);
    assert_eq!(mock.journal(), expected_journal(&job_path, &name));
}

/// Issue 33: the daemon is killed mid-print and the printer finishes the print on its own, then
/// reports the job's file `Complete`. The daemon restarted takes that as the proof of a finished
/// print: the job is done (not interrupted with a hint to print it again), its record says the
/// printer reported the file complete, and the print was neither uploaded nor started again.
#[test]
fn a_print_that_finished_while_the_daemon_was_down_is_done() {
    use common::farm::{history_notes, kill9, spawn_daemon, wait_until};
    use lampshade::farm::spool::{read_records, JobState};
    let r = Rig::new(&[]);
    let root = r.dir.path().join("spool");
    let id = "ring-20261216-5";
    common::farm::queue_sliced_job(&root, id, &r.job, "tiny-sdcp", LAYERS);
    let cfg = format!(
        "on_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n\
         {PROFILE}[[printer]]\nname = \"net-1\"\ndriver = \"sdcp\"\naddress = \"{}\"\ntime_scale = 0.02\n\
         profile = \"tiny-sdcp\"\nmaterial = \"standard\"\n",
        r.addr
    );
    let cfg_path = r.dir.path().join("lampshade.toml");
    std::fs::write(&cfg_path, cfg).unwrap();
    let exposed = || read_journal(&r.journal).map_or(0, |j| j.len());
    let killed_log = r.dir.path().join("daemon-killed.log");
    let mut d = spawn_daemon(&cfg_path, r.dir.path(), &killed_log);
    wait_until(60.0, "layer 3 recorded finished", &killed_log, || {
        let work = read_records(&root.join("work"));
        work.into_iter().find(|j| j.id == id && j.last_finished_layer >= Some(3)).map(|_| ())
    });
    kill9(&mut d);
    assert!(exposed() < LAYERS as usize, "the daemon was killed mid-print");
    let log = r.dir.path().join("daemon.log");
    wait_until(30.0, "the printer to finish on its own", &log, || {
        (exposed() == LAYERS as usize).then_some(())
    });
    std::thread::sleep(Duration::from_millis(200));
    let _d = spawn_daemon(&cfg_path, r.dir.path(), &log);
    let done = wait_until(30.0, "the job done", &log, || {
        let work = read_records(&root.join("work"));
        if let Some(j) = work.iter().find(|j| j.id == id && j.state == JobState::Interrupted) {
            panic!("interrupted: {:?}\n{}", j.error, history_notes(j));
        }
        read_records(&root.join("done")).into_iter().find(|j| j.id == id)
    });
    let name = lampshade::printer::job_name::file_name_for(
        &format!("{id}.c0"),
        lampshade::slice::format::Format::Goo,
    );
    let notes = history_notes(&done);
    assert!(
        notes.contains(&format!(
            "net-1: copy 1 finished while the daemon was down: the printer reported {name} complete"
        )),
        "{notes}"
    );
    let j = read_journal(&r.journal).unwrap();
    assert_eq!(j, expected_journal(&root.join("done").join(id).join("job.goo"), &name), "each layer once");
    let uuids: std::collections::BTreeSet<_> = r.chunks().into_iter().map(|c| c.0).collect();
    assert_eq!(uuids.len(), 1, "uploaded once");
    assert!(r.our_files().is_empty(), "the ended job's file stays on the printer: {:?}", r.our_files());
}
