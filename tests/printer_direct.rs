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
    link: PathBuf,
}

impl Rig {
    fn new(layers: u32) -> Rig {
        Rig::with_scale(layers, SCALE)
    }

    /// A rig whose clocks run at `scale` (slower than [`SCALE`] where a fault must land inside an
    /// exposure).
    fn with_scale(layers: u32, scale: &'static str) -> Rig {
        let dir = tempfile::tempdir().unwrap();
        let job = dir.path().join("shade.goo");
        write_job(&job, layers);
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
        Rig { dir, scale, job, config, fb, journal, link }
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
}

/// A job whose every layer has its own grey pattern (anti-aliased edges, a moving bar), its own z,
/// and bottom layers exposed longer.
fn write_job(path: &Path, layers: u32) {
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
            exposure_s: if k < 3 { 2.0 } else { 1.0 },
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
