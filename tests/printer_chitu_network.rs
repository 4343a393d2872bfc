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
    _dir: tempfile::TempDir,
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
        let dir = tempfile::tempdir().unwrap();
        let storage = dir.path().join("sd");
        std::fs::create_dir(&storage).unwrap();
        let (journal, log) = (dir.path().join("journal.jsonl"), dir.path().join("commands.log"));
        let addr = format!("127.0.0.1:{}", free_udp_port());
        let child = Command::new(BIN)
            .args(["mock-printer", "--dialect", "chitu-network", "--listen", &addr, "--time-scale", SCALE])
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
        Rig { addr, storage, journal, log, job, _dir: dir, _mock: mock }
    }

    fn print(&self, extra: &[&str]) -> Output {
        Command::new(BIN)
            .args(["print", "--driver", "chitu-network", "--address", &self.addr, "--time-scale", SCALE])
            .arg("--job")
            .arg(&self.job)
            .args(extra)
            .output()
            .unwrap()
    }

    fn commands(&self) -> Vec<String> {
        std::fs::read_to_string(&self.log).unwrap_or_default().lines().map(str::to_string).collect()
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

/// The driver in-process against an in-process mock with `faults`.
fn in_process(
    faults: NetFaults,
    w: u32,
    h: u32,
    act: impl Fn(&DriverEvent, &Path, &tokio::sync::mpsc::UnboundedSender<Control>) + Send + 'static,
) -> (Outcome, Vec<DriverEvent>, ChituNetMock, PathBuf, PathBuf) {
    let dir = tempfile::tempdir().unwrap().keep();
    let storage = dir.join("sd");
    std::fs::create_dir(&storage).unwrap();
    let mut o = ChituNetMockOptions::new("127.0.0.1:0".parse().unwrap(), &storage);
    o.time_scale = 0.02;
    o.faults = faults;
    o.seed = 7;
    let mock = ChituNetMock::spawn(o).unwrap();
    let path = job(&dir, w, h);
    let jf = JobFile::open("net-1", &path).unwrap();
    let mut spec = DriverSpec::new("vat-net", DriverKind::ChituNetwork, "");
    spec.address = Some(mock.addr().to_string());
    spec.time_scale = 0.02;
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
        NetFaults { drop: 0.05, reorder: 0.05, resend_at: None },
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
