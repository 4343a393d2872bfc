//! The host streams whole jobs to the mock printer over real pseudo-terminals, with and without
//! line faults; the mock's journal must match the job layer for layer.

use lampshade::job::PrintLayer;
use lampshade::printer::journal::{read_journal, JournalEntry};
use lampshade::printer::lampshade::mock::{Faults, MockOptions, MockPrinter};
use lampshade::printer::lampshade::session::{
    control_channel, ConnectOptions, PrintEvent, PrintOutcome, PrintSession, Start,
};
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
    control_script: impl FnOnce(lampshade::printer::lampshade::session::PrintControl) + Send + 'static,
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

fn faulty_job(
    faults: &str,
    seed: u64,
    layers: u32,
    id: &str,
) -> (PrintOutcome, Vec<PrintEvent>, Vec<JournalEntry>, Vec<JournalEntry>, MockPrinter, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let m = mock(dir.path(), Faults::parse(faults).unwrap(), seed);
    let job = synthetic_job(layers, seed);
    let want = expected_journal(&job, id);
    let (outcome, events) = run_print(m.link(), job, id, |_| {});
    let got = read_journal(&dir.path().join("journal.jsonl")).unwrap();
    (outcome, events, got, want, m, dir)
}

#[test]
fn bit_errors_at_1e_5_are_resent_and_the_job_is_intact() {
    let (outcome, events, got, want, m, _d) = faulty_job("bit-error=1e-5", 11, 50, "bits");
    assert_eq!(outcome, PrintOutcome::Finished { layers: 50 });
    assert_eq!(got, want);
    let st = m.stats();
    assert!(st.bits_flipped > 20, "the fault fired: {st:?}");
    assert!(st.frames_bad > 0, "{st:?}");
    assert!(events.iter().any(|e| matches!(e, PrintEvent::FrameResent { .. })));
}

#[test]
fn dropped_acks_at_one_percent_lose_nothing() {
    let (outcome, _events, got, want, m, _d) = faulty_job("drop-ack=0.01", 12, 50, "acks");
    assert_eq!(outcome, PrintOutcome::Finished { layers: 50 });
    assert_eq!(got, want);
    assert!(m.stats().acks_dropped > 5, "{:?}", m.stats());
}

#[test]
fn a_disconnect_mid_job_reconnects_and_resumes_without_repeating_or_skipping() {
    let at = fastrand::Rng::with_seed(99).u32(5..40);
    let (outcome, events, got, want, m, _d) = faulty_job(&format!("disconnect-at={at}"), 13, 50, "disc");
    assert_eq!(outcome, PrintOutcome::Finished { layers: 50 });
    assert_eq!(m.stats().disconnects, 1);
    // One for one: no layer exposed twice, none skipped.
    assert_eq!(got, want);
    assert!(events.iter().any(|e| matches!(e, PrintEvent::Reconnected { .. })), "disconnect at {at}");
}

#[test]
fn a_printer_that_stalls_is_reported_silent_and_the_job_goes_on_intact() {
    // 3 s of silence: longer than the host's 2 s command timeout, so it must notice and say so.
    let (outcome, events, got, want, m, _d) = faulty_job("stall-at=8,stall-s=3", 14, 24, "stall");
    assert_eq!(outcome, PrintOutcome::Finished { layers: 24 });
    assert_eq!(m.stats().stalls, 1);
    assert_eq!(got, want, "no layer exposed twice or skipped");
    let silent = events.iter().position(|e| matches!(e, PrintEvent::NotAnswering { .. }));
    let back = events
        .iter()
        .rposition(|e| matches!(e, PrintEvent::Answering { .. } | PrintEvent::Reconnected { .. }));
    let (Some(silent), Some(back)) = (silent, back) else { panic!("stall not reported: {events:?}") };
    assert!(silent < back, "{events:?}");
    if let PrintEvent::NotAnswering { silent, .. } = &events[silent] {
        assert!(*silent >= Duration::from_secs(2), "{silent:?}");
    }
}

#[test]
fn a_reboot_mid_job_ends_it_interrupted_at_the_last_finished_layer() {
    let (outcome, _events, got, want, m, _d) = faulty_job("reboot-at=17", 14, 40, "boot");
    assert_eq!(m.stats().reboots, 1);
    match outcome {
        PrintOutcome::Interrupted { last_finished, .. } => assert_eq!(last_finished, Some(17)),
        other => panic!("expected interrupted, got {other:?}"),
    }
    assert_eq!(got, want[..18].to_vec());
}

#[test]
fn a_printer_fault_pauses_the_job_until_resumed() {
    let dir = tempfile::tempdir().unwrap();
    let m = mock(dir.path(), Faults::parse("error-at=9").unwrap(), 15);
    let job = synthetic_job(20, 15);
    let want = expected_journal(&job, "fault");
    let journal = dir.path().join("journal.jsonl");
    let j2 = journal.clone();
    let (outcome, events) = run_print(m.link(), job, "fault", move |c| {
        // Wait for the fault to hold the printer at layer 9, check it stays there, then resume.
        let t = Instant::now();
        while read_journal(&j2).map(|j| j.len()).unwrap_or(0) < 10 && t.elapsed() < Duration::from_secs(20) {
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(read_journal(&j2).unwrap().len(), 10, "no layer runs while the fault stands");
        c.resume();
    });
    assert_eq!(outcome, PrintOutcome::Finished { layers: 20 });
    assert!(events.iter().any(|e| matches!(e, PrintEvent::PrinterError(r) if r.contains("resin"))));
    assert_eq!(read_journal(&journal).unwrap(), want);
}

#[test]
fn pause_holds_the_printer_and_resume_finishes_the_job() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = MockOptions::new(dir.path().join("printer0"));
    o.time_scale = 0.002;
    o.journal = Some(dir.path().join("journal.jsonl"));
    let m = MockPrinter::spawn(o).unwrap();
    let job = synthetic_job(30, 16);
    let want = expected_journal(&job, "pause");
    let journal = dir.path().join("journal.jsonl");
    let j2 = journal.clone();
    let (outcome, events) = run_print(m.link(), job, "pause", move |c| {
        let t = Instant::now();
        while read_journal(&j2).map(|j| j.len()).unwrap_or(0) < 5 && t.elapsed() < Duration::from_secs(20) {
            std::thread::sleep(Duration::from_millis(5));
        }
        c.pause();
        // The layer exposing when the pause arrives may finish; then nothing moves.
        std::thread::sleep(Duration::from_millis(200));
        let held = read_journal(&j2).unwrap().len();
        std::thread::sleep(Duration::from_millis(400));
        assert_eq!(read_journal(&j2).unwrap().len(), held, "paused printer kept exposing");
        assert!(held < 30);
        c.resume();
    });
    assert_eq!(outcome, PrintOutcome::Finished { layers: 30 });
    assert!(events.iter().any(|e| matches!(e, PrintEvent::Paused(_))));
    assert!(events.iter().any(|e| matches!(e, PrintEvent::Resumed)));
    assert_eq!(read_journal(&journal).unwrap(), want);
}

#[test]
fn cancel_stops_the_job_and_reports_the_last_layer() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = MockOptions::new(dir.path().join("printer0"));
    o.time_scale = 0.002;
    o.journal = Some(dir.path().join("journal.jsonl"));
    let m = MockPrinter::spawn(o).unwrap();
    let job = synthetic_job(40, 17);
    let want = expected_journal(&job, "cancel");
    let j2 = dir.path().join("journal.jsonl");
    let (outcome, _events) = run_print(m.link(), job, "cancel", move |c| {
        let t = Instant::now();
        while read_journal(&j2).map(|j| j.len()).unwrap_or(0) < 8 && t.elapsed() < Duration::from_secs(20) {
            std::thread::sleep(Duration::from_millis(5));
        }
        c.cancel();
    });
    let PrintOutcome::Cancelled { last_finished } = outcome else { panic!("{outcome:?}") };
    std::thread::sleep(Duration::from_millis(300));
    let got = read_journal(&dir.path().join("journal.jsonl")).unwrap();
    assert!(got.len() >= 8 && got.len() < 40, "{}", got.len());
    assert_eq!(got, want[..got.len()].to_vec());
    // The printer proves where it stopped.
    assert!(last_finished.is_some_and(|l| l as usize + 1 >= got.len() - 1 && (l as usize) < got.len()));
}

/// Connect, retrying while a previous session's port handles are still closing.
async fn connect_retry(port: &str) -> PrintSession {
    let t = Instant::now();
    loop {
        match PrintSession::connect(port, 921600, fast_opts()).await {
            Ok(s) => return s,
            Err(e) if t.elapsed() < Duration::from_secs(3) => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(e) => panic!("{e}"),
        }
    }
}

#[test]
fn a_restarted_host_resumes_only_where_the_printer_proves_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = MockOptions::new(dir.path().join("printer0"));
    o.time_scale = 0.002;
    o.journal = Some(dir.path().join("journal.jsonl"));
    let m = MockPrinter::spawn(o).unwrap();
    let port = m.link().to_str().unwrap().to_string();
    let job = synthetic_job(30, 21);
    let want = expected_journal(&job, "restart");
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        // First host: dies (its future is dropped) somewhere mid-job, mid-transfer or not.
        let mut s = connect_retry(&port).await;
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_c, crx) = control_channel();
        let r = tokio::time::timeout(
            Duration::from_millis(150),
            s.print("restart", Box::new(job.clone()), Start::Beginning, tx, crx),
        )
        .await;
        assert!(r.is_err(), "the job should still be running when the host dies");
        drop(s);
        // A different job id is refused: the printer holds "restart".
        let mut s = connect_retry(&port).await;
        let st = s.status().await.unwrap();
        assert_eq!(st.job.as_deref(), Some("restart"));
        assert!(st.next > 0 && st.next < 30, "{st:?}");
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_c, crx) = control_channel();
        let e = s.print("other", Box::new(job.clone()), Start::Resume, tx, crx).await.unwrap_err();
        assert!(e.to_string().contains("cannot resume job other"), "{e}");
        // The right job resumes from the printer's own record.
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_c, crx) = control_channel();
        let out = s.print("restart", Box::new(job.clone()), Start::Resume, tx, crx).await.unwrap();
        assert_eq!(out, PrintOutcome::Finished { layers: 30 });
    });
    assert_eq!(read_journal(&dir.path().join("journal.jsonl")).unwrap(), want);
}

#[test]
fn the_mock_answers_garbage_and_bad_commands_with_errors_and_keeps_working() {
    use std::io::{Read, Write};
    let dir = tempfile::tempdir().unwrap();
    let m = mock(dir.path(), Faults::default(), 3);
    {
        let mut p = serialport::new(m.link().to_str().unwrap(), 115200)
            .timeout(Duration::from_millis(100))
            .open_native()
            .unwrap();
        let mut noise = vec![0u8; 20_000];
        fastrand::Rng::with_seed(4).fill(&mut noise);
        p.write_all(&noise).unwrap();
        p.write_all(b"\nM110 N0\nN1 M6001 L0 S10*1\nN1 M6001 L0 S10*").unwrap();
        let cs = lampshade::printer::lampshade::protocol::line_checksum("N1 M6001 L0 S10");
        p.write_all(
            format!(
                "{cs}\nN2 M6000 J L0*{}\n",
                lampshade::printer::lampshade::protocol::line_checksum("N2 M6000 J L0")
            )
            .as_bytes(),
        )
        .unwrap();
        p.write_all(b"FROB 12\nM6001 L0 S10 F4096 C0 Z1 E1 D1 H1 U1 R1 P1\n").unwrap();
        let mut got = String::new();
        let t = Instant::now();
        let mut buf = [0u8; 1024];
        while t.elapsed() < Duration::from_millis(800) {
            if let Ok(n) = p.read(&mut buf) {
                got.push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        }
        assert!(got.contains("Error:checksum mismatch") && got.contains("Resend: 1"), "{got}");
        assert!(got.contains("Error:M6001 needs C"), "{got}");
        assert!(got.contains("Error:M6000 L0"), "{got}");
        // Unnumbered lines (noise, the tail of a line a flipped bit split) answer nothing a host
        // could take for the answer to its command: no Error, no ok.
        assert!(got.contains("echo:ignored unnumbered line \"FROB 12\""), "{got}");
        assert!(got.contains("echo:ignored unnumbered line \"M6001 L0 S10"), "{got}");
        assert!(!got.contains("unknown command"), "{got}");
    }
    assert!(m.is_running());
    std::thread::sleep(Duration::from_millis(100));
    let job = synthetic_job(5, 5);
    let want = expected_journal(&job, "after");
    let (out, _) = run_print(m.link(), job, "after", |_| {});
    assert_eq!(out, PrintOutcome::Finished { layers: 5 });
    assert_eq!(read_journal(&dir.path().join("journal.jsonl")).unwrap(), want);
}

#[test]
fn a_host_killed_mid_frame_leaves_a_printer_the_next_host_can_connect_to() {
    // Seen in the three-host farm test: a daemon `kill -9`'d mid-frame left the printer waiting
    // for the rest of a 4 KB payload, and it took the restarted daemon's handshakes for it: "no
    // lampshade printer answered (heard nothing)" for a minute, and the print was lost.
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let m = mock(dir.path(), Faults::default(), 6);
    {
        let mut p = serialport::new(m.link().to_str().unwrap(), 115200).open_native().unwrap();
        // A DATA frame header (protocol §4) promising 4096 bytes, and 300 of them.
        let mut h = vec![0xB5, 0xAD, 7, 0, 1, 0, 0, 0, 0, 0];
        h.extend_from_slice(&4096u16.to_le_bytes());
        let (mut a, mut b) = (0u32, 0u32);
        for &x in &h[2..12] {
            a = (a + x as u32) % 255;
            b = (b + a) % 255;
        }
        h.extend_from_slice(&(((b << 8) | a) as u16).to_le_bytes());
        h.extend(std::iter::repeat_n(0x5A, 300));
        p.write_all(&h).unwrap();
        p.flush().unwrap();
    }
    // The next host at once, as a daemon restarted by systemd would be.
    let rt = tokio::runtime::Runtime::new().unwrap();
    let connected = rt.block_on(PrintSession::connect(m.link().to_str().unwrap(), 921600, fast_opts()));
    assert!(connected.is_ok(), "{:?}", connected.err());
    assert!(m.is_running());
}

/// A job whose layer `fail_at` reads once (the link check) and then fails, as a file does whose
/// drive went away mid-print.
struct FailsMidJob {
    layers: Vec<PrintLayer>,
    fail_at: u32,
    reads: u32,
}

impl lampshade::job::LayerSource for FailsMidJob {
    fn layer_count(&self) -> u32 {
        self.layers.len() as u32
    }
    fn layer(&mut self, index: u32) -> Result<PrintLayer, lampshade::job::LayerError> {
        if index == self.fail_at {
            self.reads += 1;
            if self.reads > 1 {
                return Err(lampshade::job::LayerError { index, reason: "job.goo: read error".into() });
            }
        }
        Ok(self.layers[index as usize].clone())
    }
}

#[test]
fn a_job_the_host_gives_up_on_is_cancelled_so_the_next_job_prints() {
    let dir = tempfile::tempdir().unwrap();
    let m = mock(dir.path(), Faults::default(), 5);
    let port = m.link().to_str().unwrap().to_string();
    let first = synthetic_job(12, 31);
    let second = synthetic_job(6, 32);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut s = connect_retry(&port).await;
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_c, crx) = control_channel();
        let job = FailsMidJob { layers: first.clone(), fail_at: 7, reads: 0 };
        let out = s.print("first", Box::new(job), Start::Beginning, tx, crx).await.unwrap();
        let PrintOutcome::Failed { reason, .. } = out else { panic!("{out:?}") };
        assert!(reason.contains("job.goo") && reason.contains("cancelled on the printer"), "{reason}");
        let st = s.status().await.unwrap();
        assert_eq!((st.job.as_deref(), st.state.as_str()), (Some("first"), "cancelled"), "{st:?}");
        // The printer takes the next job instead of answering "busy with job first".
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_c, crx) = control_channel();
        let out = s.print("second", Box::new(second.clone()), Start::Beginning, tx, crx).await.unwrap();
        assert_eq!(out, PrintOutcome::Finished { layers: 6 });
    });
    let got = read_journal(&dir.path().join("journal.jsonl")).unwrap();
    let (a, b): (Vec<_>, Vec<_>) = got.into_iter().partition(|e| e.job == "first");
    assert!(a.len() <= 7, "nothing of the first job past its unreadable layer: {}", a.len());
    assert_eq!(a, expected_journal(&first, "first")[..a.len()].to_vec());
    assert_eq!(b, expected_journal(&second, "second"));
}
