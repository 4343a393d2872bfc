//! End to end over real pseudo-terminals with the real binary: a ring solid is sliced by
//! `lampshade slice`, `lampshade mock-printer` pretends to be the same printer profile, and
//! `lampshade print` streams the `.goo` to it. The printer's journal must match the file's layers
//! one for one.

use lampshade::printer::journal::read_journal;
use std::path::Path;
use std::process::{Command, Output};

mod common;
use common::{start_mock, BIN};

fn run(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().unwrap()
}

/// Slice a small closed ring (20 mm radius, 2 mm wall, 0.6 mm tall) at 0.1 mm for `printer`.
fn sliced_ring(dir: &Path, printer: &str) -> std::path::PathBuf {
    let stl = dir.join("ring.stl");
    lampshade::mesh::io::write_stl(&stl, &common::solids::closed_ring(20.0, 2.0, 0.6, 256)).unwrap();
    let goo = dir.join("job.goo");
    let out = run(&[
        "slice",
        "--mesh",
        stl.to_str().unwrap(),
        "--printer",
        printer,
        "--layer-height",
        "0.1",
        "--out",
        goo.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "slice: {}", String::from_utf8_lossy(&out.stderr));
    goo
}

#[test]
fn a_sliced_job_reaches_the_mock_printer_layer_for_layer() {
    let dir = tempfile::tempdir().unwrap();
    let goo = sliced_ring(dir.path(), "generic-4k");
    let link = dir.path().join("p0");
    let journal = dir.path().join("j.jsonl");
    let _m = start_mock(
        &link,
        &["--printer", "generic-4k", "--time-scale", "0.002", "--journal", journal.to_str().unwrap()],
    );
    let out = run(&["print", "--port", link.to_str().unwrap(), "--job", goo.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");

    // What the file holds, read back through the slicer's reader.
    let mut job = lampshade::slice::format::goo::open_job(&goo).unwrap();
    let n = job.layer_count();
    assert_eq!(n, 6, "0.6 mm at 0.1 mm");
    let want: Vec<(u32, f32, f32, u32)> = (0..n)
        .map(|i| {
            let l = job.layer(i).unwrap();
            (l.index, l.z_mm, l.exposure_s, crc32fast::hash(&l.mask))
        })
        .collect();
    // Bottom layers expose longer than normal ones: the journal must carry each layer's own.
    assert!(want[0].2 > want[5].2, "{want:?}");
    let got: Vec<(u32, f32, f32, u32)> =
        read_journal(&journal).unwrap().into_iter().map(|e| (e.index, e.z, e.exposure, e.crc)).collect();
    assert_eq!(got, want);

    // Progress: layer k of N with percent, elapsed, ETA and throughput; the link check up front.
    assert!(stderr.contains("printer generic-4k"), "{stderr}");
    assert!(stderr.contains("link ok: layers average"), "{stderr}");
    for k in 1..=n {
        assert!(stderr.contains(&format!("layer {k} of {n} (")), "no layer {k} in {stderr}");
    }
    let last = stderr.lines().find(|l| l.starts_with(&format!("layer {n} of {n}"))).unwrap();
    assert!(
        last.contains("(100.0 %)") && last.contains("elapsed 0:00:") && last.contains("ETA 0:00:00"),
        "{last}"
    );
    assert!(last.contains("KB/s") && !last.contains("link 0.0 KB/s"), "{last}");
    assert!(stderr.contains(&format!("finished: {n} layers")), "{stderr}");
}

#[test]
fn a_job_sliced_for_another_display_is_refused_before_sending() {
    let dir = tempfile::tempdir().unwrap();
    let goo = sliced_ring(dir.path(), "generic-4k");
    let link = dir.path().join("p0");
    let journal = dir.path().join("j.jsonl");
    let _m = start_mock(
        &link,
        &["--printer", "saturn3-ultra", "--time-scale", "0", "--journal", journal.to_str().unwrap()],
    );
    let out = run(&["print", "--port", link.to_str().unwrap(), "--job", goo.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("job.goo") && stderr.contains("3840x2400") && stderr.contains("11520x5120"),
        "{stderr}"
    );
    assert!(read_journal(&journal).map_or(true, |j| j.is_empty()), "nothing may be exposed");
}

#[test]
fn ten_prints_in_a_row_on_a_noisy_line_expose_every_layer_once() {
    // The held-out run: with bit-error=1e-5 and drop-ack=0.01, a flipped bit turned `N1303` into
    // `O1303`, the printer answered `unknown command` and 5 of 9 prints failed.
    let dir = tempfile::tempdir().unwrap();
    let stl = dir.path().join("ring.stl");
    lampshade::mesh::io::write_stl(&stl, &common::solids::closed_ring(20.0, 2.0, 6.0, 256)).unwrap();
    let goo = dir.path().join("job.goo");
    let out = run(&[
        "slice",
        "--mesh",
        stl.to_str().unwrap(),
        "--printer",
        "generic-4k",
        "--layer-height",
        "0.025",
        "--out",
        goo.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "slice: {}", String::from_utf8_lossy(&out.stderr));
    let mut job = lampshade::slice::format::goo::open_job(&goo).unwrap();
    let want: Vec<(u32, u32)> =
        (0..job.layer_count()).map(|i| (i, crc32fast::hash(&job.layer(i).unwrap().mask))).collect();
    assert_eq!(want.len(), 240);
    for run_no in 0..10 {
        let link = dir.path().join(format!("p{run_no}"));
        let journal = dir.path().join(format!("j{run_no}.jsonl"));
        let seed = (run_no + 11).to_string();
        let _m = start_mock(
            &link,
            &[
                "--printer",
                "generic-4k",
                "--time-scale",
                "0",
                "--faults",
                "bit-error=1e-5,drop-ack=0.01",
                "--seed",
                &seed,
                "--journal",
                journal.to_str().unwrap(),
            ],
        );
        let out = run(&["print", "--port", link.to_str().unwrap(), "--job", goo.to_str().unwrap()]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "print {run_no}: {stderr}");
        let got: Vec<(u32, u32)> =
            read_journal(&journal).unwrap().into_iter().map(|e| (e.index, e.crc)).collect();
        assert_eq!(got, want, "print {run_no}: every layer exactly once, intact");
    }
}

#[test]
fn a_host_stopped_mid_layer_past_the_printers_transfer_timeout_finishes_the_job_once() {
    // Seen in the three-host farm test: a host SIGSTOPped mid-transfer came back to `layer_abort`
    // then `Error:transfer timeout`, took the error for the refusal of its new announcement,
    // failed the job and left the printer holding it, busy for every later job.
    use nix::sys::signal::{kill, Signal};
    use nix::unistd::Pid;
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().unwrap();
    let goo = sliced_ring(dir.path(), "generic-4k");
    let mut job = lampshade::slice::format::goo::open_job(&goo).unwrap();
    let want: Vec<(u32, u32)> =
        (0..job.layer_count()).map(|i| (i, crc32fast::hash(&job.layer(i).unwrap().mask))).collect();
    let mean = (0..job.layer_count()).map(|i| job.layer(i).unwrap().mask.len()).sum::<usize>() / want.len();
    // A line slow enough that one layer takes about two seconds, and small frames (below): for the
    // first 1.5 s of each layer the host holds frames it has not sent, so a stop lands in a transfer.
    let baud = ((mean * 10 / 2) as u32).max(1200).to_string();
    // A stop in the last half second of a layer leaves nothing unsent and the printer sees no
    // timeout: on a machine so loaded that the stop comes that late, the scenario is tried again.
    // Every print must be whole either way.
    let mut missed = Vec::new();
    for attempt in 0..3 {
        let link = dir.path().join(format!("p{attempt}"));
        let journal = dir.path().join(format!("j{attempt}.jsonl"));
        let _m = start_mock(
            &link,
            &[
                "--printer",
                "generic-4k",
                "--time-scale",
                "0",
                "--baud-limit",
                &baud,
                // Frames of 512 B, 8 in flight: 4 KB of a 15 KB layer, so for most of each layer the
                // host holds frames it has not sent, and a stop leaves the printer waiting for them.
                // (With 4 KB frames the whole layer sits in the pty's buffer at once, and the
                // printer reads it all even while the host is stopped.)
                "--max-payload",
                "512",
                "--journal",
                journal.to_str().unwrap(),
            ],
        );
        let host = Command::new(BIN)
            .args([
                "print",
                "--port",
                link.to_str().unwrap(),
                "--baud",
                &baud,
                "--job",
                goo.to_str().unwrap(),
            ])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let t0 = Instant::now();
        while read_journal(&journal).map_or(0, |j| j.len()) < 1 {
            assert!(t0.elapsed() < Duration::from_secs(30), "the first layer was never exposed");
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(300));
        let pid = Pid::from_raw(host.id() as i32);
        kill(pid, Signal::SIGSTOP).unwrap();
        // Longer than the printer's 5 s transfer timeout, counted from the last frame it read: the
        // line drains for up to a second after the stop.
        std::thread::sleep(Duration::from_millis(8000));
        kill(pid, Signal::SIGCONT).unwrap();
        let out = host.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "attempt {attempt}: {stderr}");
        let got: Vec<(u32, u32)> =
            read_journal(&journal).unwrap().into_iter().map(|e| (e.index, e.crc)).collect();
        assert_eq!(got, want, "attempt {attempt}: every layer exactly once, intact");
        if stderr.contains("transfer timeout") {
            eprintln!(
                "the stop landed in a transfer on attempt {attempt}; missed:\n{}",
                missed.join("\n-----\n")
            );
            return;
        }
        missed.push(stderr);
    }
    panic!("no stop landed in a transfer in 3 attempts:\n{}", missed.join("\n-----\n"));
}
