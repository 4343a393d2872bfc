//! The real binary: `lampshade print --driver direct` against `mock-printer --dialect direct` (a
//! Marlin motion board with a file-backed framebuffer). The board journals what the panel showed at
//! each light-on; the journal must equal the `.goo` layer for layer.

use lampshade::printer::journal::{read_journal, JournalEntry};
use lampshade::slice::format::goo::{decode_runs, GooHeader, GooReader, GooWriter, LayerDef, RleEncoder};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;
use common::{start_mock, BIN};

/// Panel of the test printer: a mono panel three times as wide as its 24-bit framebuffer.
const PANEL: (u32, u32) = (48, 20);
const FB: &str = "16x20x24";
/// Host and board clocks both run this much faster than real time.
const SCALE: &str = "0.02";

struct Rig {
    dir: tempfile::TempDir,
    /// Host and board clock scale.
    scale: &'static str,
    job: PathBuf,
    config: PathBuf,
    fb: PathBuf,
    journal: PathBuf,
    /// Every command the board took, one a line.
    commands: PathBuf,
    link: PathBuf,
}

impl Rig {
    fn new(layers: u32) -> Rig {
        Rig::with_scale(layers, SCALE)
    }

    /// A rig whose clocks run at `scale` (slower than [`SCALE`] where a fault must land inside an
    /// exposure).
    fn with_scale(layers: u32, scale: &'static str) -> Rig {
        Rig::with_job(layers, scale, |k| if k < 3 { 2.0 } else { 1.0 })
    }

    /// A rig whose job exposes layer k for `exposure(k)` s.
    fn with_job(layers: u32, scale: &'static str, exposure: impl Fn(u32) -> f32) -> Rig {
        let dir = tempfile::tempdir().unwrap();
        let job = dir.path().join("shade.goo");
        write_job(&job, layers, exposure);
        let config = dir.path().join("lampshade.toml");
        std::fs::write(
            &config,
            format!(
                "[profiles.tiny-mono]\nbase = \"saturn3-ultra\"\nname = \"Tiny mono\"\nresolution_px = [{}, {}]\ndisplay_mm = [4.8, 2.0]\n",
                PANEL.0, PANEL.1
            ),
        )
        .unwrap();
        let fb = dir.path().join("fb0");
        let journal = dir.path().join("journal.jsonl");
        let link = dir.path().join("board0");
        let commands = dir.path().join("commands.log");
        Rig { dir, scale, job, config, fb, journal, commands, link }
    }

    fn mock(&self, faults: &str) -> common::Mock {
        start_mock(
            &self.link,
            &[
                "--dialect",
                "direct",
                "--config",
                self.config.to_str().unwrap(),
                "--printer",
                "tiny-mono",
                "--framebuffer",
                self.fb.to_str().unwrap(),
                "--fb-geometry",
                FB,
                "--journal",
                self.journal.to_str().unwrap(),
                "--command-log",
                self.commands.to_str().unwrap(),
                "--time-scale",
                self.scale,
                "--faults",
                faults,
            ],
        )
    }

    fn print(&self, fb: &Path, geometry: &str) -> Output {
        Command::new(BIN)
            .args(["print", "--driver", "direct", "--port"])
            .arg(&self.link)
            .arg("--job")
            .arg(&self.job)
            .arg("--framebuffer")
            .arg(fb)
            .args(["--fb-geometry", geometry, "--time-scale", self.scale])
            .output()
            .unwrap()
    }

    fn journal(&self) -> Vec<JournalEntry> {
        if !self.journal.exists() {
            return Vec::new();
        }
        read_journal(&self.journal).unwrap()
    }

    /// The commands the board took so far.
    fn commands(&self) -> Vec<String> {
        std::fs::read_to_string(&self.commands).unwrap_or_default().lines().map(str::to_string).collect()
    }
}

/// A job whose every layer has its own grey pattern (anti-aliased edges, a moving bar), its own z,
/// and `exposure(k)` s of light.
fn write_job(path: &Path, layers: u32, exposure: impl Fn(u32) -> f32) {
    let header = GooHeader {
        printer_name: "Tiny mono".into(),
        x_resolution: PANEL.0 as u16,
        y_resolution: PANEL.1 as u16,
        total_layers: layers,
        ..GooHeader::default()
    };
    let mut w = GooWriter::create(path, header.clone()).unwrap();
    for k in 0..layers {
        let mut e = RleEncoder::new();
        for y in 0..PANEL.1 {
            for x in 0..PANEL.0 {
                let bar = (x + k) % PANEL.0 < 7 && y > 2;
                let v = if bar {
                    255
                } else if (x + y + k) % 11 == 0 {
                    (x * 5 + k) as u8
                } else {
                    0
                };
                e.run(v, 1);
            }
        }
        let def = LayerDef {
            z_mm: 0.05 * (k + 1) as f32,
            exposure_s: exposure(k),
            off_time_s: 0.2,
            lift_mm: 2.0,
            lift_speed: 600.0,
            retract_mm: 2.0,
            retract_speed: 900.0,
            pwm: 255,
            ..LayerDef::default()
        };
        w.write_layer(&def, &e.finish()).unwrap();
    }
    w.finish(header).unwrap();
}

/// What the journal must hold for `job`: every layer once, in order, its z, exposure and the CRC
/// of its mask decoded to 8-bit grey rows.
fn expected(job: &Path) -> Vec<(f32, f32, u32)> {
    let mut r = GooReader::open(job).unwrap();
    (0..r.layer_count())
        .map(|k| {
            let (def, rle) = r.read_layer(k).unwrap();
            let mut px = Vec::new();
            decode_runs(&rle, |v, n| px.extend(std::iter::repeat_n(v, n as usize))).unwrap();
            (def.z_mm, def.exposure_s, crc32fast::hash(&px))
        })
        .collect()
}

fn assert_journal_matches(rig: &Rig, stderr: &str) {
    assert_journal_is_the_job(rig, stderr, expected(&rig.job).len(), &[]);
}

/// The journal holds the job's first `layers` layers, each exactly once and in order, with the
/// job's z and mask; exposures are the job's except for the `cut` layers (a fault ended them early).
fn assert_journal_is_the_job(rig: &Rig, stderr: &str, layers: usize, cut: &[u32]) {
    let want = &expected(&rig.job)[..layers];
    let got = rig.journal();
    assert_eq!(got.len(), want.len(), "every layer exposed exactly once: {got:?}\n{stderr}");
    for (i, (e, (z, exposure, crc))) in got.iter().zip(want).enumerate() {
        assert_eq!(e.index, i as u32);
        assert!((e.z - z).abs() < 1e-3, "layer {i}: z {} on the board, {z} in the job\n{stderr}", e.z);
        assert_eq!(e.crc, *crc, "layer {i}: the panel showed another mask\n{stderr}");
        // Never shorter than the job asks; never longer than scheduling noise allows (5 s of
        // board time is 100 ms of real time at the default scale).
        if cut.contains(&(i as u32)) {
            assert!(e.exposure < *exposure, "layer {i} was cut: {} s\n{stderr}", e.exposure);
        } else {
            assert!(
                e.exposure >= exposure * 0.98 && e.exposure < exposure + 5.0,
                "layer {i}: {} s\n{stderr}",
                e.exposure
            );
        }
        assert!(e.job.starts_with("shade"), "{}", e.job);
    }
}

#[test]
fn the_framebuffer_journal_equals_the_job_layer_for_layer() {
    let rig = Rig::new(40);
    let _m = rig.mock("");
    let out = rig.print(&rig.fb, FB);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("layer 40 of 40"), "{stderr}");
    assert_journal_matches(&rig, &stderr);
}

#[test]
fn a_lost_board_is_reconnected_and_the_print_goes_on_at_the_proven_layer() {
    let rig = Rig::new(30);
    let _m = rig.mock("disconnect-at=11,bit-error=2e-5");
    let out = rig.print(&rig.fb, FB);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("link lost"), "{stderr}");
    assert!(stderr.contains("reconnected"), "{stderr}");
    assert_journal_matches(&rig, &stderr);
}

#[test]
fn a_link_lost_during_an_exposure_goes_on_without_exposing_that_layer_twice() {
    // At 0.1 a normal layer's exposure is 100 ms and the board resets 50 ms into exposure 5.
    let rig = Rig::with_scale(12, "0.1");
    let _m = rig.mock("disconnect-lit=5");
    let out = rig.print(&rig.fb, FB);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("link lost") && stderr.contains("reconnected"), "{stderr}");
    assert!(stderr.contains("layer 5: exposure cut"), "{stderr}");
    assert!(stderr.contains("layer 12 of 12"), "{stderr}");
    // Layer 5 is in the journal once, with the exposure the reset ended; 6.. follow it.
    assert_journal_is_the_job(&rig, &stderr, 12, &[5]);
}

#[test]
fn a_link_lost_as_the_light_goes_on_is_interrupted_rather_than_exposed_twice() {
    let rig = Rig::new(12);
    let _m = rig.mock("disconnect-on-light=4");
    let out = rig.print(&rig.fb, FB);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("interrupted after layer 3"), "{stderr}");
    assert!(stderr.contains("whether it was exposed is unknown"), "{stderr}");
    // The light did go on for layer 4 (the board journaled it at its reset): once, and no more.
    assert_journal_is_the_job(&rig, &stderr, 5, &[4]);
}

#[test]
fn a_framebuffer_missing_or_too_small_is_refused_naming_printer_and_problem() {
    let rig = Rig::new(5);
    let _m = rig.mock("");
    let missing = rig.dir.path().join("no-fb");
    let out = rig.print(&missing, FB);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains(rig.link.to_str().unwrap()), "names the printer: {stderr}");
    assert!(stderr.contains("no-fb") && stderr.contains("does not exist"), "{stderr}");
    let small = rig.dir.path().join("small-fb");
    std::fs::write(&small, vec![0u8; 15 * 20 * 3]).unwrap();
    let out = rig.print(&small, "15x20x24");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains(rig.link.to_str().unwrap()) && stderr.contains("small-fb"), "{stderr}");
    assert!(stderr.contains("smaller than the job's 48x20"), "{stderr}");
    assert!(rig.journal().is_empty(), "nothing exposed");
}

#[test]
fn a_board_error_pauses_in_its_words_and_resume_prints_to_the_end() {
    use lampshade::printer::direct::mock::{BoardFaults, BoardOptions, MockBoard};
    use lampshade::printer::direct::DirectDriver;
    use lampshade::printer::driver::{
        control_channel, CancellationToken, Control, DriverEvent, DriverKind, DriverSpec, JobFile, Outcome,
        PrinterDriver, Start,
    };
    let rig = Rig::new(12);
    let mut o = BoardOptions::new(&rig.link);
    o.time_scale = 0.02;
    o.framebuffer = Some(rig.fb.clone());
    o.fb_geometry = Some(lampshade::printer::direct::framebuffer::FbGeometry::parse(FB).unwrap());
    o.panel = PANEL;
    o.faults = BoardFaults::parse("error-at=4").unwrap();
    let board = MockBoard::spawn(o).unwrap();
    let mut spec = DriverSpec::new("vat-2", DriverKind::Direct, &rig.link);
    spec.framebuffer = Some(rig.fb.clone());
    spec.fb_geometry = Some(FB.into());
    spec.time_scale = 0.02;
    let job = JobFile::open("shade-1", &rig.job).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (outcome, paused) = rt.block_on(async {
        let mut d = DirectDriver::new(spec);
        d.check(&job).await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (ctl, ctl_rx) = control_channel();
        let print = d.print(&job, Start::Beginning, tx, ctl_rx, CancellationToken::new());
        tokio::pin!(print);
        let mut paused = Vec::new();
        let mut finished_before_pause = None;
        let mut last = None;
        loop {
            tokio::select! {
                out = &mut print => break (out, (paused, finished_before_pause)),
                Some(e) = rx.recv() => match e {
                    DriverEvent::Paused { reason, printer_error } => {
                        assert!(printer_error);
                        paused.push(reason);
                        finished_before_pause = last;
                        ctl.send(Control::Resume).unwrap();
                    }
                    DriverEvent::LayerFinished(p) => last = Some(p.layer),
                    _ => {}
                },
            }
        }
    });
    assert_eq!(outcome.unwrap(), Outcome::Finished);
    let (reasons, finished) = paused;
    assert_eq!(reasons.len(), 1, "{reasons:?}");
    assert!(reasons[0].contains("Printer stopped due to errors"), "{reasons:?}");
    assert_eq!(finished, Some(5), "paused after layer 4 (5 of 12) was proven");
    let want = expected(&rig.job);
    let got = board.journal();
    assert_eq!(got.len(), want.len(), "{got:?}");
    for (e, (z, _, crc)) in got.iter().zip(&want) {
        assert!((e.z - z).abs() < 1e-3 && e.crc == *crc, "{e:?}");
    }
}

/// A daemon on its own spool driving this rig's board and framebuffer as printer `vat-1`, with
/// the rig's job queued as `JOB` (sliced already, so the print starts at once).
struct Farm {
    root: PathBuf,
    cfg: PathBuf,
    notify: std::os::unix::net::UnixDatagram,
    /// Daemon starts so far (each logs to its own file).
    starts: std::cell::Cell<u32>,
    dir: PathBuf,
}

const JOB: &str = "ring-20261224-1";

impl Farm {
    fn new(rig: &Rig) -> Farm {
        Farm::with_printer_lines(rig, "")
    }

    /// The same, `lines` added to the printer's `[[printer]]` table.
    fn with_printer_lines(rig: &Rig, lines: &str) -> Farm {
        let dir = rig.dir.path().to_path_buf();
        let root = dir.join("spool");
        let layers = expected(&rig.job).len() as u32;
        common::farm::queue_sliced_job(&root, JOB, &rig.job, "tiny-mono", layers);
        let cfg = dir.join("daemon.toml");
        std::fs::write(
            &cfg,
            format!(
                "stop_timeout_secs = 10\non_printer_failure = \"fail\"\n\
                 [spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n\
                 [profiles.tiny-mono]\nbase = \"saturn3-ultra\"\nname = \"Tiny mono\"\nresolution_px = [{}, {}]\ndisplay_mm = [4.8, 2.0]\n\
                 [[printer]]\nname = \"vat-1\"\ndriver = \"direct\"\nport = {:?}\nframebuffer = {:?}\nfb_geometry = \"{FB}\"\n\
                 time_scale = {}\nprofile = \"tiny-mono\"\nmaterial = \"standard\"\n{lines}\n",
                PANEL.0, PANEL.1, rig.link, rig.fb, rig.scale
            ),
        )
        .unwrap();
        let notify = std::os::unix::net::UnixDatagram::bind(dir.join("notify.sock")).unwrap();
        notify.set_read_timeout(Some(std::time::Duration::from_millis(200))).unwrap();
        Farm { root, cfg, notify, starts: std::cell::Cell::new(0), dir }
    }

    /// Start the daemon and wait for READY=1.
    fn start(&self) -> common::farm::Proc {
        self.starts.set(self.starts.get() + 1);
        let log = self.log_path(self.starts.get());
        let d = common::farm::spawn_daemon(&self.cfg, &self.dir, &log);
        common::farm::wait_ready(&self.notify, &log);
        d
    }

    fn log_path(&self, run: u32) -> PathBuf {
        self.dir.join(format!("daemon{run}.log"))
    }

    /// What every daemon run logged, for a failing test's message.
    fn logs(&self) -> String {
        (1..=self.starts.get())
            .map(|k| {
                format!(
                    "--- daemon run {k}:\n{}",
                    std::fs::read_to_string(self.log_path(k)).unwrap_or_default()
                )
            })
            .collect()
    }

    /// The job once it is done (in done/) or interrupted (in work/), waiting `secs` at most.
    fn ended(&self, secs: f64) -> lampshade::farm::spool::JobRecord {
        use lampshade::farm::spool::{read_records, JobState};
        let t0 = std::time::Instant::now();
        loop {
            let done = read_records(&self.root.join("done")).into_iter().find(|j| j.id == JOB);
            let stuck = read_records(&self.root.join("work"))
                .into_iter()
                .find(|j| j.id == JOB && j.state == JobState::Interrupted);
            if let Some(j) = done.or(stuck) {
                return j;
            }
            assert!(
                t0.elapsed().as_secs_f64() < secs,
                "the job neither finished nor was interrupted: {:?}\n{}",
                read_records(&self.root.join("work")),
                self.logs()
            );
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }
}

/// The journal is the job's layers in order, each at most once (a prefix of it), and no exposure
/// is longer than its layer's (0.5 s of board time for the host's clock).
fn assert_no_layer_twice_nor_lit_too_long(rig: &Rig, context: &str) -> usize {
    let want = expected(&rig.job);
    let got = rig.journal();
    assert!(got.len() <= want.len(), "more exposures than layers: {got:?}\n{context}");
    for (i, (e, (z, exposure, crc))) in got.iter().zip(&want).enumerate() {
        assert!(
            (e.z - z).abs() < 1e-3 && e.crc == *crc,
            "exposure {i} is not layer {i} (z {} on the board, {z} in the job): a layer exposed twice?\n{got:?}\n{context}",
            e.z
        );
        assert!(
            e.exposure <= exposure + 0.5,
            "layer {i} was lit {} s, {exposure} s planned\n{got:?}\n{context}",
            e.exposure
        );
    }
    got.len()
}

/// Wait until the board's command log has a line `cond` accepts; the number of lines then.
fn wait_command(rig: &Rig, what: &str, secs: f64, cond: impl Fn(&str) -> bool) -> usize {
    let t0 = std::time::Instant::now();
    loop {
        let c = rig.commands();
        if let Some(at) = c.iter().position(|l| cond(l)) {
            return at + 1;
        }
        assert!(t0.elapsed().as_secs_f64() < secs, "the board never took {what}: {c:?}");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

/// Issue 33, item 1: the daemon is killed 3 s into layer 0's 30 s exposure (6 s at time scale
/// 0.2) and restarted 1 s later. The light left on must go off before anything moves, and layer 0,
/// which may have been lit, is never exposed again: the job is interrupted saying so.
#[test]
fn a_daemon_killed_mid_exposure_turns_the_light_off_first_and_never_exposes_that_layer_again() {
    use lampshade::farm::spool::JobState;
    let rig = Rig::with_job(4, "0.2", |k| if k == 0 { 30.0 } else { 2.5 });
    let _m = rig.mock("");
    let farm = Farm::new(&rig);
    let mut d = farm.start();
    wait_command(&rig, "layer 0's light-on", 30.0, |c| c == "M106 S255");
    std::thread::sleep(std::time::Duration::from_secs(3));
    common::farm::kill9(&mut d);
    let before = rig.commands().len();
    assert!(rig.journal().is_empty(), "the light was still on for layer 0: nothing journaled yet");
    std::thread::sleep(std::time::Duration::from_secs(1));
    let _d = farm.start();
    let job = farm.ended(60.0);
    let logs = farm.logs();
    let after: Vec<String> = rig.commands().split_off(before);
    let first = |pred: &dyn Fn(&str) -> bool| after.iter().position(|c| pred(c));
    let off = first(&|c| c == "M107")
        .unwrap_or_else(|| panic!("no light-off after the restart: {after:?}\n{logs}"));
    let motion = first(&|c| c.starts_with("G28") || c.starts_with("G1") || c.starts_with("G0"));
    assert!(motion.is_none_or(|m| off < m), "the plate moved before the light went off: {after:?}\n{logs}");
    assert!(first(&|c| c == "M106 S255").is_none(), "lit again after the restart: {after:?}\n{logs}");
    // Layer 0 once, lit from the old daemon's light-on to the new one's light-off: less than planned.
    assert_eq!(assert_no_layer_twice_nor_lit_too_long(&rig, &logs), 1, "{:?}\n{logs}", rig.journal());
    eprintln!(
        "layer 0 lit {:.1} s of its 30 s; the restart's commands: {after:?}",
        rig.journal()[0].exposure
    );
    assert_eq!(job.state, JobState::Interrupted, "{job:?}\n{logs}");
    let reason = job.error.map(|e| e.reason).unwrap_or_default();
    assert!(reason.contains("vat-1") && reason.contains("layer 0"), "{reason}");
    assert!(reason.contains("not exposed again"), "{reason}");
    assert_eq!(job.last_finished_layer, None, "{reason}");
}

/// Issue 33, item 2: the daemon is killed within a few ms of the board's journal line for layer
/// 4's light-off (before, or just after, the host heard its `ok`, and before the farm saved the
/// layer). After the restart no layer is exposed twice: the print goes on from layer 5 where the
/// host's record proves layer 4's light-off acknowledged, and is interrupted otherwise.
#[test]
fn a_daemon_killed_as_a_layers_light_goes_off_never_exposes_that_layer_twice() {
    use lampshade::farm::spool::JobState;
    let rig = Rig::with_job(10, "0.05", |_| 2.5);
    let _m = rig.mock("");
    let farm = Farm::new(&rig);
    let mut d = farm.start();
    let t0 = std::time::Instant::now();
    // The fifth journal line is layer 4's light-off, written as the board takes it (before its ok).
    let lines =
        || std::fs::read(&rig.journal).map(|b| b.iter().filter(|&&c| c == b'\n').count()).unwrap_or(0);
    while lines() < 5 {
        assert!(t0.elapsed().as_secs() < 30, "layer 4 never went dark\n{}", farm.logs());
        std::thread::sleep(std::time::Duration::from_micros(200));
    }
    common::farm::kill9(&mut d);
    let _d = farm.start();
    let job = farm.ended(60.0);
    let logs = farm.logs();
    let n = assert_no_layer_twice_nor_lit_too_long(&rig, &logs);
    if job.state == JobState::Interrupted {
        let reason = job.error.map(|e| e.reason).unwrap_or_default();
        assert!(reason.contains("layer 4") && reason.contains("not exposed again"), "{reason}\n{logs}");
        assert_eq!(n, 5, "layers 0-4 exposed, once each\n{logs}");
        assert_eq!(job.last_finished_layer, Some(3), "{reason}");
        eprintln!("interrupted: {reason}");
    } else {
        assert_eq!(job.state, JobState::Done, "{job:?}\n{logs}");
        assert_eq!(n, 10, "every layer once\n{logs}");
        // Proven by the farm's state or, when the kill beat its save, by the driver's record.
        let print_log = std::fs::read_to_string(farm.root.join("done").join(JOB).join("print.log")).unwrap();
        assert!(print_log.contains("layer 4 finished") && print_log.contains("from layer 5"), "{print_log}");
        eprintln!(
            "resumed from layer 5, proven by {}",
            if print_log.contains("light record") { "the light record" } else { "the farm's state" }
        );
    }
}

/// `lampshade print --driver direct --record FILE`, killed mid-exposure, then `--resume` with
/// the same record: the light goes off before anything moves and the layer that was lit is not
/// exposed again (the CLI's resume knows only what the record proves).
#[test]
fn the_cli_resumed_after_a_kill_mid_exposure_turns_the_light_off_and_stops_interrupted() {
    let rig = Rig::with_job(4, "0.1", |k| if k == 0 { 10.0 } else { 1.0 });
    let _m = rig.mock("");
    let record = rig.dir.path().join("light.record");
    let print = |resume: bool| {
        let mut c = Command::new(BIN);
        c.args(["print", "--driver", "direct", "--port"])
            .arg(&rig.link)
            .arg("--job")
            .arg(&rig.job)
            .arg("--framebuffer")
            .arg(&rig.fb)
            .args(["--fb-geometry", FB, "--time-scale", rig.scale, "--record"])
            .arg(&record);
        if resume {
            c.arg("--resume");
        }
        c
    };
    let mut first = common::farm::Proc(print(false).stderr(std::process::Stdio::null()).spawn().unwrap());
    wait_command(&rig, "layer 0's light-on", 30.0, |c| c == "M106 S255");
    std::thread::sleep(std::time::Duration::from_millis(300));
    common::farm::kill9(&mut first);
    let before = rig.commands().len();
    let out = print(true).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("interrupted after layer none") && stderr.contains("layer 0's light-on"),
        "{stderr}"
    );
    assert!(stderr.contains("not exposed again") && stderr.contains("the light is off now"), "{stderr}");
    let after = rig.commands().split_off(before);
    let off = after.iter().position(|c| c == "M107").unwrap_or_else(|| panic!("{after:?}"));
    assert!(!after[..off].iter().any(|c| c.starts_with('G') || c.starts_with("M106")), "{after:?}");
    assert!(!after.iter().any(|c| c.starts_with('G') || c.starts_with("M106")), "moved or lit: {after:?}");
    assert_eq!(assert_no_layer_twice_nor_lit_too_long(&rig, &stderr), 1, "{stderr}");
}

/// The driver's light record proves layers its caller's state missed (the farm saves a layer
/// only after its event): a resume from layer 0 goes on after the last layer the record proves,
/// reporting it finished first, and every layer is exposed once.
#[test]
fn the_light_record_proves_the_layers_a_resume_missed_and_the_print_goes_on_after_them() {
    use lampshade::printer::direct::DirectDriver;
    use lampshade::printer::driver::{
        control_channel, CancellationToken, DriverEvent, DriverKind, DriverSpec, JobFile, Outcome,
        PrinterDriver, Start,
    };
    let rig = Rig::new(12);
    let _m = rig.mock("");
    let mut spec = DriverSpec::new("vat-3", DriverKind::Direct, &rig.link);
    spec.framebuffer = Some(rig.fb.clone());
    spec.fb_geometry = Some(FB.into());
    spec.time_scale = 0.02;
    let job = JobFile::open("shade-4.c0", &rig.job).unwrap().with_record(rig.dir.path().join("record"));
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (detached, notes, finished, resumed) = rt.block_on(async {
        // A shutdown after layer 5 (6 of 12) lets go of the print between layers.
        let mut d = DirectDriver::new(spec.clone());
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_ctl, ctl_rx) = control_channel();
        let shutdown = CancellationToken::new();
        let stop = shutdown.clone();
        tokio::spawn(async move {
            while let Some(e) = rx.recv().await {
                if matches!(&e, DriverEvent::LayerFinished(p) if p.layer == 6) {
                    stop.cancel();
                }
            }
        });
        let detached = d.print(&job, Start::Beginning, tx, ctl_rx, shutdown).await.unwrap();
        // The caller lost what it saved: it resumes from layer 0.
        let mut d = DirectDriver::new(spec);
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_ctl, ctl_rx) = control_channel();
        let resumed = d.print(&job, Start::Resume { next: 0 }, tx, ctl_rx, CancellationToken::new()).await;
        let (mut notes, mut finished) = (Vec::new(), Vec::new());
        while let Ok(e) = rx.try_recv() {
            match e {
                DriverEvent::Note(n) => notes.push(n),
                DriverEvent::LayerFinished(p) => finished.push(p.layer),
                _ => {}
            }
        }
        (detached, notes, finished, resumed)
    });
    let Outcome::Detached { last_finished: Some(k) } = detached else { panic!("{detached:?}") };
    assert!(k >= 5, "{k}");
    assert_eq!(resumed.unwrap(), Outcome::Finished);
    assert!(notes.iter().any(|n| n.contains(&format!("proves layer {k} finished"))), "{notes:?}");
    assert_eq!(finished, (k + 1..=12).collect::<Vec<_>>(), "layer {k} reported proven first, then the rest");
    assert_journal_matches(&rig, &format!("{notes:?}"));
}

/// With `light_on = ""` the panel is the light, and a frame buffer keeps what it shows when its
/// writer dies: the daemon killed while layer 0's mask is up, the restarted one blanks the panel
/// before anything moves and never shows that layer again.
#[test]
fn a_daemon_killed_while_the_panel_is_the_light_blanks_it_first_and_never_shows_that_layer_again() {
    use lampshade::farm::spool::JobState;
    let rig = Rig::with_job(4, "0.1", |k| if k == 0 { 10.0 } else { 1.0 });
    let _m = rig.mock("");
    let farm = Farm::with_printer_lines(&rig, "light_on = \"\"");
    let lit = || std::fs::read(&rig.fb).unwrap_or_default().iter().any(|&b| b != 0);
    let mut d = farm.start();
    // Layer 0's mask goes up after its moves (`M400`) and the light-off delay (20 ms here).
    wait_command(&rig, "layer 0's moves", 30.0, |c| c == "M400");
    let t0 = std::time::Instant::now();
    while !lit() {
        assert!(t0.elapsed().as_secs() < 10, "layer 0's mask never went up\n{}", farm.logs());
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    common::farm::kill9(&mut d);
    assert!(lit(), "the dead daemon's mask stays on the panel");
    let before = rig.commands().len();
    let _d = farm.start();
    let job = farm.ended(60.0);
    let logs = farm.logs();
    assert!(!lit(), "the panel is still lit\n{logs}");
    let after = rig.commands().split_off(before);
    assert!(!after.iter().any(|c| c.starts_with('G')), "moved after the restart: {after:?}\n{logs}");
    assert_eq!(job.state, JobState::Interrupted, "{job:?}\n{logs}");
    let reason = job.error.map(|e| e.reason).unwrap_or_default();
    assert!(reason.contains("layer 0") && reason.contains("not exposed again"), "{reason}");
    assert!(reason.contains("the panel is black now"), "{reason}");
}
