//! `lampshade demo`, the README's run command, as the real binary: from nothing to a finished print
//! on the mock printer, every layer of the sliced file executed exactly once, outputs where it says.

use std::path::Path;

mod common;

#[test]
fn demo_prints_the_sample_end_to_end_and_shows_its_outputs() {
    let d = tempfile::tempdir().unwrap();
    let o = common::lampshade().args(["demo", "--timeout", "240", "--dir"]).arg(d.path()).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "demo failed\nstdout:\n{stdout}\nstderr:\n{stderr}");

    let done = d.path().join("spool").join("done");
    let jobs: Vec<_> = std::fs::read_dir(&done).unwrap().filter_map(|e| e.ok()).map(|e| e.path()).collect();
    assert_eq!(jobs.len(), 1, "one finished job: {jobs:?}");
    let job = &jobs[0];
    assert!(stdout.contains(&job.display().to_string()), "the demo names its output folder:\n{stdout}");
    for f in [
        "inputs/astronaut.jpg",
        "inputs/astronaut.stl",
        "lampshade.stl",
        "job.goo",
        "report.json",
        "preview.png",
        "print.log",
    ] {
        assert!(job.join(f).exists(), "no {f} in {}", job.display());
    }

    // The journal holds each sliced layer once, in order, with the file's z, exposure and mask.
    let mut goo = lampshade::slice::format::goo::open_job(&job.join("job.goo")).unwrap();
    let journal = std::fs::read_to_string(d.path().join("printer0-journal.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = journal.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len() as u32, goo.layer_count());
    assert!(goo.layer_count() > 100, "a real shade has many layers, got {}", goo.layer_count());
    for (j, k) in lines.iter().zip(0..) {
        let l = goo.layer(k).unwrap();
        assert_eq!(j["index"].as_u64(), Some(k as u64));
        assert!((j["z"].as_f64().unwrap() - l.z_mm as f64).abs() < 1e-4, "z of layer {k}");
        assert_eq!(j["crc"].as_u64(), Some(crc32fast::hash(&l.mask) as u64), "mask of layer {k}");
    }
    // The lampshade printed is closed.
    let m = lampshade::mesh::io::read_mesh(&job.join("lampshade.stl")).unwrap();
    assert!(lampshade::slice::check_closed(&m).is_ok());
    assert!(Path::new(&job.join("preview.png")).metadata().unwrap().len() > 10_000);
}

/// `lampshade demo --driver chitu`: the sample sliced as a `.ctb` for a mock Mars 2 Pro's ChiTu
/// board (the file it opens), printed whole from its drive.
#[test]
fn demo_on_a_chitu_board_prints_a_ctb() {
    let d = tempfile::tempdir().unwrap();
    let o = common::lampshade()
        .args(["demo", "--driver", "chitu", "--timeout", "240", "--dir"])
        .arg(d.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "demo failed\nstdout:\n{stdout}\nstderr:\n{stderr}");
    let done = d.path().join("spool").join("done");
    let job = std::fs::read_dir(&done).unwrap().filter_map(|e| e.ok()).map(|e| e.path()).next().unwrap();
    assert!(job.join("job.ctb").exists() && !job.join("job.goo").exists(), "{}", job.display());
    let mut ctb = lampshade::slice::format::open(&job.join("job.ctb")).unwrap();
    assert_eq!(ctb.header().format.format, lampshade::slice::format::Format::Ctb);
    let journal = std::fs::read_to_string(d.path().join("printer0-journal.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = journal.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len() as u32, ctb.layer_count(), "every layer exposed once");
    for (j, k) in lines.iter().zip(0..) {
        let l = ctb.layer(k).unwrap();
        assert_eq!(j["index"].as_u64(), Some(k as u64));
        assert_eq!(j["crc"].as_u64(), Some(crc32fast::hash(&l.mask) as u64), "mask of layer {k}");
    }
}
