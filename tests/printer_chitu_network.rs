//! `chitu-network` end to end, loopback only: the real binary's `print --driver chitu-network`
//! against `mock-printer --dialect chitu-network` (a mock networked ChiTu board on a UDP port), and
//! the driver in-process where the test must watch the upload land or pause and resume the print.

use lampshade::job::PrintLayer;
use lampshade::printer::chitu_network::mock::{ChituNetMock, ChituNetMockOptions, NetFaults};
use lampshade::printer::chitu_network::ChituNetworkDriver;
use lampshade::printer::driver::{control_channel, CancellationToken, Control, DriverEvent, DriverKind};
use lampshade::printer::driver::{DriverSpec, JobFile, Outcome, PrinterDriver, Start};
use lampshade::printer::journal::read_journal;
use lampshade::slice::format::{mask_from_runs, FileFormat, Format, JobHeader, PrintSettings};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{expected_journal, Mock, BIN};

const LAYERS: u32 = 12;
/// The mock's clock and the host's poll both run at this scale: a layer (5 printer s) is 100 ms.
const SCALE: &str = "0.02";

/// A `.ctb` job of `w`x`h` px whose layers differ (so their CRCs do), 5 printer seconds a layer;
/// its masks alternate in runs, so a wide job's file spans many upload datagrams.
fn job(dir: &Path, w: u32, h: u32) -> PathBuf {
    let path = dir.join(format!("ring-{w}x{h}.ctb"));
    let header = JobHeader {
        format: FileFormat::new(Format::Ctb),
        printer_name: "test board".into(),
        material_name: "standard".into(),
        resolution_px: [w, h],
        display_mm: [w as f32 * 0.1, h as f32 * 0.1],
        z_max_mm: 10.0,
        mirror_x: true,
        mirror_y: false,
        layer_height_mm: 0.05,
        layers: LAYERS,
        aa: 1,
        settings: PrintSettings { exposure_s: 3.0, bottom_exposure_s: 3.0, ..PrintSettings::default() },
        print_time_s: 0.0,
        volume_mm3: 0.0,
        weight_g: 0.0,
        price: 0.0,
    };
    let mut writer = lampshade::slice::format::create(&path, &header).unwrap();
    let px = w * h;
    for k in 0..LAYERS {
        // Runs of varying length: a file that does not compress to nothing.
        let mut runs = Vec::new();
        let mut left = px;
        let mut i = 0u32;
        while left > 0 {
            let n = (1 + (i * 7 + k * 13) % 23).min(left);
            runs.push((if i % 2 == 0 { 0u8 } else { 255u8 }, n));
            left -= n;
            i += 1;
        }
        let layer = PrintLayer {
            index: k,
            z_mm: 0.05 * (k + 1) as f32,
            exposure_s: 3.0,
            light_off_delay_s: 0.0,
            lift_mm: 2.0,
            lift_speed_mm_min: 120.0,
            retract_speed_mm_min: 120.0,
            pwm: 255,
            mask: mask_from_runs(runs),
        };
        writer.write_layer(&layer).unwrap();
    }
    writer.finish(&header, &[]).unwrap();
    path
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

struct Rig {
    dir: tempfile::TempDir,
    /// The mock's clock and the host's poll both run at this scale.
    scale: String,
    addr: String,
    storage: PathBuf,
    journal: PathBuf,
    log: PathBuf,
    job: PathBuf,
    _mock: Mock,
}

impl Rig {
    /// The mock on a free loopback port, with `faults`, and a small job.
    fn new(faults: &str) -> Rig {
        Rig::at_scale(faults, SCALE)
    }

    /// The same with both clocks at `scale`.
    fn at_scale(faults: &str, scale: &str) -> Rig {
        let dir = tempfile::tempdir().unwrap();
        let storage = dir.path().join("sd");
        std::fs::create_dir(&storage).unwrap();
        let (journal, log) = (dir.path().join("journal.jsonl"), dir.path().join("commands.log"));
        let addr = format!("127.0.0.1:{}", free_udp_port());
        let child = Command::new(BIN)
            .args(["mock-printer", "--dialect", "chitu-network", "--listen", &addr, "--time-scale", scale])
            .arg("--storage")
            .arg(&storage)
            .arg("--journal")
            .arg(&journal)
            .arg("--command-log")
            .arg(&log)
            .args(["--faults", faults])
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mock = Mock(child);
        // Up once it answers M4001.
        let probe = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        probe.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
        let t = Instant::now();
        loop {
            let _ = probe.send_to(b"M4001\0", &addr);
            let mut buf = [0u8; 512];
            if probe.recv_from(&mut buf).is_ok_and(|(n, _)| buf[..n].starts_with(b"ok")) {
                break;
            }
            assert!(t.elapsed() < Duration::from_secs(5), "the mock did not answer on {addr}");
        }
        let job = job(dir.path(), 16, 8);
        Rig { addr, storage, journal, log, job, scale: scale.to_string(), dir, _mock: mock }
    }

    fn print(&self, extra: &[&str]) -> Output {
        Command::new(BIN)
            .args([
                "print",
                "--driver",
                "chitu-network",
                "--address",
                &self.addr,
                "--time-scale",
                &self.scale,
            ])
            .arg("--job")
            .arg(&self.job)
            .args(extra)
            .output()
            .unwrap()
    }

    fn commands(&self) -> Vec<String> {
        std::fs::read_to_string(&self.log).unwrap_or_default().lines().map(str::to_string).collect()
    }

    /// A daemon config for the spool at `root`: one printer `vat-net` on this board, its profile
    /// the job's 16x8 display.
    fn daemon_config(&self, root: &Path) -> PathBuf {
        let cfg = format!(
            "on_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n\
             [profiles.tiny-chitu]\nbase = \"saturn3-ultra\"\nname = \"Tiny ChiTu\"\nresolution_px = [16, 8]\ndisplay_mm = [1.6, 0.8]\nformat = \"ctb\"\n\
             [[printer]]\nname = \"vat-net\"\ndriver = \"chitu-network\"\naddress = \"{addr}\"\n\
             time_scale = {scale}\nprofile = \"tiny-chitu\"\nmaterial = \"standard\"\n",
            addr = self.addr,
            scale = self.scale,
        );
        let path = self.dir.path().join("lampshade.toml");
        std::fs::write(&path, cfg).unwrap();
        path
    }

    /// The layers the board exposed so far.
    fn exposed(&self) -> usize {
        read_journal(&self.journal).map_or(0, |j| j.len())
    }

    /// The job file's name on the board, from its `M28`.
    fn name(&self) -> String {
        let cmds = self.commands();
        cmds.iter().find_map(|c| c.strip_prefix("M28 ")).expect("an M28 upload").to_string()
    }
}

#[test]
fn a_ctb_job_prints_over_udp_layer_for_layer() {
    let r = Rig::new("");
    // A file of an earlier print of ours goes; a user's own file stays.
    std::fs::write(r.storage.join("lampshade-old-1.ctb"), b"ended print").unwrap();
    std::fs::write(r.storage.join("benchy.ctb"), b"the user's file").unwrap();
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("layer {LAYERS} of {LAYERS}")), "{stderr}");
    let name = r.name();
    let cmds = r.commands();
    let at = |c: &str| cmds.iter().position(|x| x == c).unwrap_or_else(|| panic!("no `{c}` in {cmds:?}"));
    assert_eq!(cmds[0], "M4001", "M4001 comes first");
    assert!(at("M30 lampshade-old-1.ctb") < at(&format!("M28 {name}")), "{cmds:?}");
    assert!(at(&format!("M28 {name}")) < at("M29"), "{cmds:?}");
    assert!(at("M29") < at(&format!("M6030 ':{name}'")), "{cmds:?}");
    let listed_after_upload =
        cmds.iter().skip(at("M29")).take_while(|c| !c.starts_with("M6030")).any(|c| c.starts_with("M20"));
    assert!(listed_after_upload, "the board's list is checked between M29 and M6030: {cmds:?}");
    assert_eq!(read_journal(&r.journal).unwrap(), expected_journal(&r.job, &name));
    assert!(!r.storage.join(&name).exists(), "the ended job's file stays on the board");
    assert!(r.storage.join("benchy.ctb").exists());
}

#[test]
fn a_refused_datagram_is_sent_again_and_the_print_goes_on() {
    let r = Rig::new("resend-at=2");
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let name = r.name();
    let data: Vec<String> = r.commands().into_iter().filter(|c| c.starts_with("<data ")).collect();
    assert!(data.len() >= 3, "{data:?}");
    // The second datagram was refused: it went again at its own offset.
    assert_eq!(data[1], data[2], "{data:?}");
    assert_eq!(read_journal(&r.journal).unwrap(), expected_journal(&r.job, &name));
}

#[test]
fn a_job_for_another_display_is_refused_before_upload() {
    let r = Rig::new("");
    let out = r.print(&["--printer", "saturn3-ultra"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("sliced for 16x8 px"), "{stderr}");
    assert!(!r.commands().iter().any(|c| c.starts_with("M28")), "nothing was uploaded: {:?}", r.commands());
    assert!(std::fs::read_dir(&r.storage).unwrap().next().is_none());
}

/// What an in-process run left: the outcome, every event, the mock, the job and the run's folder.
type Run = (Outcome, Vec<DriverEvent>, ChituNetMock, PathBuf, PathBuf);

/// The driver in-process against an in-process mock with `faults`, both clocks at 0.02.
fn in_process(
    faults: NetFaults,
    w: u32,
    h: u32,
    act: impl Fn(&DriverEvent, &Path, &tokio::sync::mpsc::UnboundedSender<Control>) + Send + 'static,
) -> Run {
    in_process_at(0.02, faults, w, h, act)
}

/// The same with both clocks at `scale`.
fn in_process_at(
    scale: f64,
    faults: NetFaults,
    w: u32,
    h: u32,
    act: impl Fn(&DriverEvent, &Path, &tokio::sync::mpsc::UnboundedSender<Control>) + Send + 'static,
) -> Run {
    let dir = tempfile::tempdir().unwrap().keep();
    let storage = dir.join("sd");
    std::fs::create_dir(&storage).unwrap();
    let mut o = ChituNetMockOptions::new("127.0.0.1:0".parse().unwrap(), &storage);
    o.time_scale = scale;
    o.faults = faults;
    o.seed = 7;
    let mock = ChituNetMock::spawn(o).unwrap();
    let path = job(&dir, w, h);
    let jf = JobFile::open("net-1", &path).unwrap();
    let mut spec = DriverSpec::new("vat-net", DriverKind::ChituNetwork, "");
    spec.address = Some(mock.addr().to_string());
    spec.time_scale = scale;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (outcome, events) = rt.block_on(async move {
        let mut d = ChituNetworkDriver::new(spec);
        d.check(&jf).await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (control, control_rx) = control_channel();
        let print = d.print(&jf, Start::Beginning, tx, control_rx, CancellationToken::new());
        let watch = async move {
            let mut seen = Vec::new();
            while let Some(e) = rx.recv().await {
                act(&e, &storage, &control);
                seen.push(e);
            }
            seen
        };
        let (outcome, seen) =
            tokio::time::timeout(Duration::from_secs(60), async { tokio::join!(print, watch) })
                .await
                .expect("the print ended within 60 s");
        (outcome.unwrap(), seen)
    });
    (outcome, events, mock, path, dir)
}

#[test]
fn over_a_lossy_reordering_lan_the_file_on_the_board_is_byte_identical() {
    let copy = std::sync::Arc::new(std::sync::Mutex::new(None::<Vec<u8>>));
    let c = copy.clone();
    // The board's copy, read the moment the print starts (it is deleted once the print ends).
    let (outcome, events, mock, job, _dir) = in_process(
        NetFaults { drop: 0.05, reorder: 0.05, ..NetFaults::default() },
        400,
        300,
        move |e, storage, _| {
            if matches!(e, DriverEvent::LayerStarted(0)) && c.lock().unwrap().is_none() {
                let f = std::fs::read_dir(storage)
                    .unwrap()
                    .map(|e| e.unwrap().path())
                    .find(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("lampshade-")));
                *c.lock().unwrap() = f.map(|p| std::fs::read(p).unwrap());
            }
        },
    );
    assert_eq!(outcome, Outcome::Finished, "{events:?}");
    let want = std::fs::read(&job).unwrap();
    assert!(want.len() > 40 * 0x500, "the job spans many datagrams ({} bytes)", want.len());
    let got = copy.lock().unwrap().clone().expect("the board held the file when the print started");
    assert!(got == want, "the board's copy differs from the job ({} vs {} bytes)", got.len(), want.len());
    let note = events
        .iter()
        .find_map(|e| match e {
            DriverEvent::Note(n) if n.starts_with("uploaded ") => Some(n.clone()),
            _ => None,
        })
        .unwrap();
    assert!(!note.contains(" 0 re-sent after a timeout"), "5 % loss cost no re-send? {note}");
    assert_eq!(mock.journal(), expected_journal(&job, "lampshade-net-1.ctb"));
}

#[test]
fn pause_and_resume_over_udp_finish_the_print() {
    let (outcome, events, mock, job, _dir) =
        in_process(NetFaults::default(), 16, 8, |e, _, control| match e {
            DriverEvent::LayerFinished(p) if p.layer == 3 => {
                let _ = control.send(Control::Pause);
            }
            DriverEvent::Paused { .. } => {
                let c = control.clone();
                std::thread::spawn(move || {
                    std::thread::sleep(Duration::from_millis(300));
                    let _ = c.send(Control::Resume);
                });
            }
            _ => {}
        });
    assert_eq!(outcome, Outcome::Finished, "{events:?}");
    let paused = events.iter().position(|e| matches!(e, DriverEvent::Paused { printer_error: false, .. }));
    let resumed = events.iter().position(|e| matches!(e, DriverEvent::Resumed));
    assert!(paused.is_some() && resumed > paused, "{events:?}");
    assert_eq!(mock.journal(), expected_journal(&job, "lampshade-net-1.ctb"));
}

#[test]
fn the_chitubox_package_lists_uploads_to_and_starts_a_print_on_the_mock() {
    // An independent client: PyPI `chitubox`'s `chitucli` (it talks to UDP port 3000 only).
    let python = Command::new("python3").args(["-c", "import chitubox"]).output();
    if !python.is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: python3 with the `chitubox` package (pip install chitubox) is not available");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let storage = dir.path().join("sd");
    std::fs::create_dir(&storage).unwrap();
    // A loopback address of its own, so port 3000 is free whatever else runs.
    let ip = "127.0.30.1";
    let mut o = ChituNetMockOptions::new(format!("{ip}:3000").parse().unwrap(), &storage);
    o.time_scale = 0.02;
    let mock = match ChituNetMock::spawn(o) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("skipped: cannot listen on {ip}:3000 ({e})");
            return;
        }
    };
    let job = job(dir.path(), 16, 8);
    let name = job.file_name().unwrap().to_str().unwrap().to_string();
    let cli = |args: &[&str]| {
        let out = Command::new("python3").args(["-m", "chitubox", "--ip", ip]).args(args).output().unwrap();
        assert!(out.status.success(), "chitucli {args:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    cli(&["--upload", job.to_str().unwrap()]);
    assert_eq!(std::fs::read(storage.join(&name)).unwrap(), std::fs::read(&job).unwrap());
    assert!(cli(&["--list"]).contains(&name), "the list names the upload");
    cli(&["--print", &name]);
    let t = Instant::now();
    while mock.journal().len() < LAYERS as usize {
        assert!(t.elapsed() < Duration::from_secs(20), "the print did not finish: {:?}", mock.journal());
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(mock.journal(), expected_journal(&job, &name));
}

#[test]
fn shutdown_lets_go_and_a_new_driver_proves_and_follows_the_print() {
    let dir = tempfile::tempdir().unwrap();
    let storage = dir.path().join("sd");
    std::fs::create_dir(&storage).unwrap();
    let mut o = ChituNetMockOptions::new("127.0.0.1:0".parse().unwrap(), &storage);
    o.time_scale = 0.02;
    let mock = ChituNetMock::spawn(o).unwrap();
    let path = job(dir.path(), 16, 8);
    let jf = JobFile::open("net-2", &path).unwrap();
    let mut spec = DriverSpec::new("vat-net", DriverKind::ChituNetwork, "");
    spec.address = Some(mock.addr().to_string());
    spec.time_scale = 0.02;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (detached, proof, resumed) = rt.block_on(async move {
        let mut first = ChituNetworkDriver::new(spec.clone());
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_control, control_rx) = control_channel();
        let shutdown = CancellationToken::new();
        let s = shutdown.clone();
        let watch = tokio::spawn(async move {
            while let Some(e) = rx.recv().await {
                if matches!(e, DriverEvent::LayerFinished(ref p) if p.layer == 3) {
                    s.cancel();
                }
            }
        });
        let detached = first.print(&jf, Start::Beginning, tx, control_rx, shutdown).await.unwrap();
        first.close().await;
        let _ = watch.await;
        let mut second = ChituNetworkDriver::new(spec);
        let proof = second.proof_of("net-2", Some(2)).await.unwrap();
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_control, control_rx) = control_channel();
        let next = match detached {
            Outcome::Detached { last_finished } => last_finished.map_or(0, |l| l + 1),
            _ => 0,
        };
        let resumed = second
            .print(&jf, Start::Resume { next }, tx, control_rx, CancellationToken::new())
            .await
            .unwrap();
        (detached, proof, resumed)
    });
    assert!(matches!(detached, Outcome::Detached { last_finished: Some(l) } if l >= 2), "{detached:?}");
    assert!(matches!(proof, lampshade::printer::driver::Proof::Holds(_)), "{proof:?}");
    assert_eq!(resumed, Outcome::Finished);
    assert_eq!(
        mock.journal(),
        expected_journal(&path, "lampshade-net-2.ctb"),
        "every layer once, none again"
    );
}

#[test]
fn a_board_that_stops_answering_mid_print_is_followed_to_the_end_once_it_answers_again() {
    // Slow enough (a layer is 0.5 s) that the board still prints when it answers again.
    let r = Rig::at_scale("disconnect-at=2,disconnect-s=1.5", "0.1");
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("link lost"), "{stderr}");
    assert!(stderr.contains("reconnected"), "{stderr}");
    assert!(stderr.contains(&format!("layer {LAYERS} of {LAYERS}")), "{stderr}");
    let cmds = r.commands();
    let gone = cmds.iter().position(|c| c == "<disconnected>").expect("the board went silent");
    let greeted_again = cmds.iter().skip(gone).filter(|c| *c == "M4001").count();
    assert!(greeted_again >= 1, "the host greeted the board again after the silence: {cmds:?}");
    // Followed, not started again: one M6030, every layer once.
    assert_eq!(cmds.iter().filter(|c| c.starts_with("M6030")).count(), 1, "{cmds:?}");
    assert_eq!(read_journal(&r.journal).unwrap(), expected_journal(&r.job, &r.name()));
    assert!(!r.storage.join(r.name()).exists(), "the ended job's file stays on the board");
}

#[test]
fn a_board_that_rebooted_mid_print_is_interrupted() {
    let r = Rig::new("reboot-at=5");
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("interrupted after layer"), "{stderr}");
    assert!(stderr.contains("rebooted or lost the job"), "{stderr}");
    let j = read_journal(&r.journal).unwrap();
    assert_eq!(j.len(), 6, "the board exposed layers 0..=5 before it rebooted");
    assert!(!r.storage.join(r.name()).exists(), "the interrupted print's file stays on the board");
}

#[test]
fn a_printer_error_pauses_in_its_own_words_and_resume_finishes() {
    use lampshade::printer::chitu_network::mock::ERROR_WORDS;
    let (outcome, events, mock, job, _dir) =
        in_process(NetFaults { error_at: Some(3), ..NetFaults::default() }, 16, 8, |e, _, control| {
            if matches!(e, DriverEvent::Paused { printer_error: true, .. }) {
                let _ = control.send(Control::Resume);
            }
        });
    assert_eq!(outcome, Outcome::Finished, "{events:?}");
    let paused: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            DriverEvent::Paused { reason, printer_error } => Some((reason.clone(), *printer_error)),
            _ => None,
        })
        .collect();
    assert_eq!(paused, vec![(ERROR_WORDS.to_string(), true)], "{events:?}");
    let at_pause = events.iter().position(|e| matches!(e, DriverEvent::Paused { .. })).unwrap();
    let resumed = events.iter().position(|e| *e == DriverEvent::Resumed).expect("resumed");
    assert!(resumed > at_pause, "{events:?}");
    let finished: Vec<u32> = events
        .iter()
        .filter_map(|e| match e {
            DriverEvent::LayerFinished(p) => Some(p.layer),
            _ => None,
        })
        .collect();
    assert_eq!(finished, (1..=LAYERS).collect::<Vec<_>>());
    assert_eq!(mock.journal(), expected_journal(&job, "lampshade-net-1.ctb"));
}

/// The driver let go (a daemon shutting down) and the board printed on alone to its end: a new
/// driver finds the board idle with the print's file selected, and going on with the job judges
/// the end from what the board tells (its selected file, Z at the last layer's height).
#[test]
fn a_print_that_ended_while_no_driver_followed_it_is_proven_finished_by_a_new_driver() {
    use lampshade::printer::driver::Proof;
    let dir = tempfile::tempdir().unwrap();
    let storage = dir.path().join("sd");
    std::fs::create_dir(&storage).unwrap();
    let log = dir.path().join("commands.log");
    let mut o = ChituNetMockOptions::new("127.0.0.1:0".parse().unwrap(), &storage);
    o.time_scale = 0.02;
    o.command_log = Some(log.clone());
    let mock = ChituNetMock::spawn(o).unwrap();
    let path = job(dir.path(), 16, 8);
    let jf = JobFile::open("net-3", &path).unwrap();
    let mut spec = DriverSpec::new("vat-net", DriverKind::ChituNetwork, "");
    spec.address = Some(mock.addr().to_string());
    spec.time_scale = 0.02;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (detached, proof, outcome, events) = rt.block_on(async {
        let mut first = ChituNetworkDriver::new(spec.clone());
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_control, control_rx) = control_channel();
        let shutdown = CancellationToken::new();
        let s = shutdown.clone();
        tokio::spawn(async move {
            while let Some(e) = rx.recv().await {
                if matches!(e, DriverEvent::LayerFinished(ref p) if p.layer == 3) {
                    s.cancel();
                }
            }
        });
        let detached = first.print(&jf, Start::Beginning, tx, control_rx, shutdown).await.unwrap();
        first.close().await;
        // The board prints on alone, to its end and past its end phase.
        let t = Instant::now();
        while mock.journal().len() < LAYERS as usize {
            assert!(t.elapsed() < Duration::from_secs(20), "the board did not finish: {:?}", mock.journal());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
        let recorded = match detached {
            Outcome::Detached { last_finished } => last_finished,
            _ => None,
        };
        let mut second = ChituNetworkDriver::new(spec);
        let proof = second.proof_of("net-3", recorded).await.unwrap();
        let next = match proof {
            Proof::Holds(l) => l.map_or(0, |l| l + 1),
            _ => 0,
        };
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_control, control_rx) = control_channel();
        let outcome = second
            .print(&jf, Start::Resume { next }, tx, control_rx, CancellationToken::new())
            .await
            .unwrap();
        second.close().await;
        let mut events = Vec::new();
        while let Ok(e) = rx.try_recv() {
            events.push(e);
        }
        (detached, proof, outcome, events)
    });
    let Outcome::Detached { last_finished: Some(k) } = detached else { panic!("{detached:?}") };
    assert!(k >= 2, "let go after layer 3 finished: {k}");
    assert_eq!(proof, Proof::Holds(Some(k)), "the board holds the print's file; the record's layer stands");
    assert_eq!(outcome, Outcome::Finished, "{events:?}");
    let how = events
        .iter()
        .find_map(|e| match e {
            DriverEvent::Ended { how } => Some(how.clone()),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no end judged: {events:?}"));
    assert!(how.contains("lampshade-net-3.ctb selected"), "{how}");
    assert!(how.contains("Z at the last layer's height (0.600 mm)"), "{how}");
    assert_eq!(mock.journal(), expected_journal(&path, "lampshade-net-3.ctb"), "every layer once");
    let cmds: Vec<String> = std::fs::read_to_string(&log).unwrap().lines().map(str::to_string).collect();
    assert_eq!(cmds.iter().filter(|c| c.starts_with("M6030")).count(), 1, "started once: {cmds:?}");
    assert!(!storage.join("lampshade-net-3.ctb").exists(), "the ended job's file stays on the board");
}

/// Issue 30: the daemon is killed mid-print and the board finishes the print on its own, idle with
/// the file selected at the last layer's height. The daemon restarted asks the board what it holds
/// and judges the end from what the board tells: the job is done, neither uploaded nor started again,
/// every layer exposed once.
#[test]
fn a_print_that_finished_while_the_daemon_was_down_is_done() {
    use lampshade::farm::spool::{read_records, JobState};
    let r = Rig::new("");
    let root = r.dir.path().join("spool");
    let id = "ring-20261224-1";
    common::farm::queue_sliced_job(&root, id, &r.job, "tiny-chitu", LAYERS);
    let cfg = r.daemon_config(&root);
    let killed = r.dir.path().join("daemon-killed.log");
    let mut d = common::farm::spawn_daemon(&cfg, r.dir.path(), &killed);
    common::farm::wait_until(30.0, "a layer recorded finished", &killed, || {
        let work = read_records(&root.join("work"));
        work.into_iter().find(|j| j.id == id && j.last_finished_layer >= Some(2)).map(|_| ())
    });
    common::farm::kill9(&mut d);
    assert!(r.exposed() < LAYERS as usize, "the daemon was killed mid-print");
    let log = r.dir.path().join("daemon.log");
    common::farm::wait_until(30.0, "the board to finish on its own", &killed, || {
        (r.exposed() == LAYERS as usize).then_some(())
    });
    // Past its end phase (2 printer s): idle, the file still selected.
    std::thread::sleep(Duration::from_millis(400));
    let _d = common::farm::spawn_daemon(&cfg, r.dir.path(), &log);
    let done = common::farm::wait_until(30.0, "the job done", &log, || {
        let work = read_records(&root.join("work"));
        if let Some(j) = work.iter().find(|j| j.id == id && j.state == JobState::Interrupted) {
            panic!("interrupted: {:?}\n{}", j.error, common::farm::history_notes(j));
        }
        read_records(&root.join("done")).into_iter().find(|j| j.id == id)
    });
    let notes = common::farm::history_notes(&done);
    // Resumed from the layer the board was proven at, not started again from layer 0.
    let from: Vec<u32> =
        notes.lines().filter_map(|l| l.split("copy 1/1 from layer ").nth(1)?.trim().parse().ok()).collect();
    assert!(from.len() == 2 && from[0] == 0 && from[1] > 0, "{notes}");
    assert!(notes.contains("idle with") && notes.contains("selected"), "{notes}");
    assert!(notes.contains("Z at the last layer's height (0.600 mm)"), "{notes}");
    let name = r.name();
    assert_eq!(read_journal(&r.journal).unwrap(), expected_journal(&r.job, &name), "each layer once");
    let cmds = r.commands();
    assert_eq!(cmds.iter().filter(|c| c.starts_with("M28")).count(), 1, "uploaded once: {cmds:?}");
    assert_eq!(cmds.iter().filter(|c| c.starts_with("M6030")).count(), 1, "started once: {cmds:?}");
    assert!(!r.storage.join(&name).exists(), "the ended job's file stays on the board");
}
