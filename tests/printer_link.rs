//! The host streams whole jobs to the mock printer over real pseudo-terminals, with and without
//! line faults; the mock's journal must match the job layer for layer.

use lampshade::printer::host::{
    control_channel, ConnectOptions, PrintEvent, PrintOutcome, PrintSession, Start,
};
use lampshade::printer::job::PrintLayer;
use lampshade::printer::mock::{read_journal, Faults, JournalEntry, MockOptions, MockPrinter};
use std::path::Path;
use std::time::{Duration, Instant};

/// A job of `n` layers whose masks look like goo RLE data (runs of a few byte shapes), 20–200 KB.
fn synthetic_job(n: u32, seed: u64) -> Vec<PrintLayer> {
    let mut rng = fastrand::Rng::with_seed(seed);
    (0..n)
        .map(|i| {
            let size = rng.usize(20_000..200_000);
            let mut mask = Vec::with_capacity(size + 8);
            while mask.len() < size {
                match rng.u8(0..4) {
                    0 => mask.extend_from_slice(&[0x30 | rng.u8(0..16), rng.u8(..), rng.u8(..)]),
                    1 => mask.extend_from_slice(&[0xF0 | rng.u8(0..16), rng.u8(..)]),
                    2 => mask.extend_from_slice(&[0x40 | rng.u8(0..16), rng.u8(1..255)]),
                    _ => mask.push(0x80 | rng.u8(0..64)),
                }
            }
            PrintLayer {
                index: i,
                z_mm: 0.05 * (i + 1) as f32,
                exposure_s: if i < 4 { 30.0 } else { 2.5 + (i % 3) as f32 * 0.1 },
                light_off_delay_s: 0.5,
                lift_mm: 6.0,
                lift_speed_mm_min: 60.0,
                retract_speed_mm_min: 180.0,
                pwm: 255,
                mask,
            }
        })
        .collect()
}

fn expected_journal(job: &[PrintLayer], id: &str) -> Vec<JournalEntry> {
    job.iter()
        .map(|l| JournalEntry {
            job: id.to_string(),
            index: l.index,
            z: l.z_mm,
            exposure: l.exposure_s,
            crc: crc32fast::hash(&l.mask),
        })
        .collect()
}

fn mock(dir: &Path, faults: Faults, seed: u64) -> MockPrinter {
    let mut o = MockOptions::new(dir.join("printer0"));
    o.time_scale = 0.0005;
    o.journal = Some(dir.join("journal.jsonl"));
    o.faults = faults;
    o.seed = seed;
    MockPrinter::spawn(o).expect("mock printer starts")
}

fn fast_opts() -> ConnectOptions {
    ConnectOptions { reconnect_for: Duration::from_secs(10), ..ConnectOptions::default() }
}

/// Print `job` and return the outcome and every event.
fn run_print(
    port: &Path,
    job: Vec<PrintLayer>,
    id: &str,
    control_script: impl FnOnce(lampshade::printer::host::PrintControl) + Send + 'static,
) -> (PrintOutcome, Vec<PrintEvent>) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut s =
            PrintSession::connect(port.to_str().unwrap(), 921600, fast_opts()).await.expect("connects");
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (control, control_rx) = control_channel();
        let c2 = control.clone();
        let script = tokio::task::spawn_blocking(move || control_script(c2));
        let outcome = tokio::time::timeout(
            Duration::from_secs(60),
            s.print(id, Box::new(job), Start::Beginning, tx, control_rx),
        )
        .await
        .expect("print finishes in time")
        .expect("print starts");
        drop(control);
        let _ = script.await;
        let mut events = Vec::new();
        while let Ok(e) = rx.try_recv() {
            events.push(e);
        }
        (outcome, events)
    })
}

#[test]
fn a_full_job_reaches_the_printer_layer_for_layer() {
    let dir = tempfile::tempdir().unwrap();
    let m = mock(dir.path(), Faults::default(), 1);
    let job = synthetic_job(60, 7);
    let want = expected_journal(&job, "clean");
    let t = Instant::now();
    let (outcome, events) = run_print(m.link(), job, "clean", |_| {});
    assert_eq!(outcome, PrintOutcome::Finished { layers: 60 });
    let got = read_journal(&dir.path().join("journal.jsonl")).unwrap();
    assert_eq!(got, want);
    let progress: Vec<_> = events
        .iter()
        .filter_map(|e| if let PrintEvent::LayerFinished(p) = e { Some(p.clone()) } else { None })
        .collect();
    assert_eq!(progress.len(), 60);
    assert_eq!(progress.last().unwrap().layer, 60);
    assert!((progress.last().unwrap().percent - 100.0).abs() < 1e-9);
    assert!(progress.iter().all(|p| p.throughput_bps > 0.0));
    assert!(events.iter().any(|e| matches!(e, PrintEvent::LinkCheck { too_slow: false, .. })));
    let st = m.stats();
    assert_eq!(st.frames_bad, 0);
    eprintln!("clean job: {:?} {st:?}", t.elapsed());
}
