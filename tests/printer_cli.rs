//! The real binary: `mock-printer` in plain G-code mode with injected resend requests, dropped
//! oks and busy keep-alives, and `send` streaming a file to it.

use std::process::Command;
use std::time::{Duration, Instant};

mod common;
use common::{start_mock, BIN};

#[test]
fn send_delivers_every_line_once_in_order_despite_resends_and_lost_oks() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("printer0");
    let journal = dir.path().join("gcode.jsonl");
    let _m = start_mock(
        &link,
        &[
            "--gcode",
            "--journal",
            journal.to_str().unwrap(),
            "--faults",
            "resend=0.05,drop-ack=0.02,busy=0.02",
            "--seed",
            "5",
        ],
    );
    let mut text = String::from("; lampshade test file\nG28\nG90\n");
    let mut want = vec!["G28".to_string(), "G90".to_string()];
    for i in 0..300 {
        let c = format!("G1 Z{:.2} F{}", 0.05 * i as f64, 300 + i);
        text.push_str(&format!("{c} ; layer {i}\n"));
        want.push(c);
    }
    text.push_str("M84\n");
    want.push("M84".into());
    let file = dir.path().join("job.gcode");
    std::fs::write(&file, text).unwrap();
    let out = Command::new(BIN)
        .args(["send", "--port", link.to_str().unwrap(), "--ok-timeout-ms", "150"])
        .arg(&file)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let got: Vec<(u32, String)> = std::fs::read_to_string(&journal)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["line"].as_u64().unwrap() as u32, v["cmd"].as_str().unwrap().to_string())
        })
        .collect();
    let want: Vec<(u32, String)> = want.into_iter().enumerate().map(|(i, c)| (i as u32 + 1, c)).collect();
    assert_eq!(got, want);
    // The faults fired and were handled: the summary names them.
    let count = |label: &str| -> u32 {
        let i = stderr.find(label).unwrap_or_else(|| panic!("no `{label}` in {stderr}"));
        let head = stderr[..i].trim_end();
        let digits: String = head.chars().rev().take_while(|c| c.is_ascii_digit()).collect();
        digits.chars().rev().collect::<String>().parse().unwrap()
    };
    assert!(count(" resent on request") > 3, "{stderr}");
    assert!(count(" lost oks recovered") > 1, "{stderr}");
    assert!(count(" busy)") > 1, "{stderr}");
}

#[test]
fn send_to_a_missing_port_fails_fast_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a.gcode");
    std::fs::write(&file, "G28\n").unwrap();
    let t = Instant::now();
    let out = Command::new(BIN).args(["send", "--port", "/dev/no-such-printer"]).arg(&file).output().unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("/dev/no-such-printer") && stderr.contains("no such serial port"), "{stderr}");
    assert!(t.elapsed() < Duration::from_secs(2));
}

#[test]
fn mock_printer_refuses_bad_arguments_clearly() {
    let out =
        Command::new(BIN).args(["mock-printer", "--link", "/tmp/x", "--printer", "nope"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no printer named `nope`"));
    let out = Command::new(BIN)
        .args(["mock-printer", "--link", "/tmp/x", "--faults", "drop-ack=7"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("probability"));
}

#[test]
fn the_mock_printer_subcommand_runs_a_job_through_a_disconnect() {
    use lampshade::job::PrintLayer;
    use lampshade::printer::lampshade::session::{
        control_channel, ConnectOptions, PrintOutcome, PrintSession, Start,
    };
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("printer0");
    let journal = dir.path().join("journal.jsonl");
    let _m = start_mock(
        &link,
        &[
            "--time-scale",
            "0.0005",
            "--journal",
            journal.to_str().unwrap(),
            "--faults",
            "disconnect-at=7",
            "--printer",
            "mars4-ultra",
        ],
    );
    let mut rng = fastrand::Rng::with_seed(8);
    let job: Vec<PrintLayer> = (0..20)
        .map(|i| PrintLayer {
            index: i,
            z_mm: 0.03 * (i + 1) as f32,
            exposure_s: 2.0,
            light_off_delay_s: 0.5,
            lift_mm: 5.0,
            lift_speed_mm_min: 90.0,
            retract_speed_mm_min: 150.0,
            pwm: 200,
            mask: (0..rng.usize(20_000..60_000)).map(|_| rng.u8(..)).collect(),
        })
        .collect();
    let crcs: Vec<u32> = job.iter().map(|l| crc32fast::hash(&l.mask)).collect();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (outcome, printer) = rt.block_on(async {
        let mut s =
            PrintSession::connect(link.to_str().unwrap(), 115200, ConnectOptions::default()).await.unwrap();
        let printer = s.capabilities().printer.clone();
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_c, crx) = control_channel();
        (s.print("sub", Box::new(job), Start::Beginning, tx, crx).await.unwrap(), printer)
    });
    assert_eq!(outcome, PrintOutcome::Finished { layers: 20 });
    assert_eq!(printer, "mars4-ultra");
    let got: Vec<(u32, u32)> = lampshade::printer::journal::read_journal(&journal)
        .unwrap()
        .into_iter()
        .map(|e| (e.index, e.crc))
        .collect();
    assert_eq!(got, crcs.into_iter().enumerate().map(|(i, c)| (i as u32, c)).collect::<Vec<_>>());
}
