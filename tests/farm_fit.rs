//! The daemon (real binary, real stages) sends a shade that fits no configured printer to `failed/`
//! saying by how much, per axis, it is too large for the largest printer.

use lampshade::farm::spool::{read_records, StageError};
use std::fs;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

mod common;

/// A child process killed when dropped.
struct Proc(Child);
impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A daemon (real binary) on a spool under `dir` whose printers (profile names) are never reached,
/// generating at 1.5–2 mm spacing; its stderr goes to `dir/daemon.log`. Returns it and the spool root.
fn daemon_with_absent_printers(
    dir: &std::path::Path,
    spacing_mm: f64,
    layer_mm: f64,
    profiles: &[&str],
) -> (Proc, std::path::PathBuf) {
    let root = dir.join("spool");
    let mut cfg = format!(
        "[spool]\nroot = {root:?}\nsettle_secs = 0.2\npair_timeout_secs = 5.0\npoll_interval_secs = 0.5\n\
         [generate]\ntmin = 0.8\ntmax = 2.0\ncurve = \"linear\"\ntransmission_per_mm = 0.5\nspacing_mm = {spacing_mm}\n\
         [materials.fast]\nbase = \"standard\"\nlayer_height_mm = {layer_mm}\n"
    );
    for (i, p) in profiles.iter().enumerate() {
        let port = dir.join(format!("no-printer-{i}"));
        cfg += &format!(
            "[[printer]]\nname = \"p{i}\"\nport = {port:?}\nprofile = \"{p}\"\nmaterial = \"fast\"\n"
        );
    }
    let cfg_path = dir.join("lampshade.toml");
    fs::write(&cfg_path, cfg).unwrap();
    fs::create_dir_all(root.join("inbox")).unwrap();
    let daemon = Proc(
        common::lampshade()
            .args(["daemon", "--config"])
            .arg(&cfg_path)
            .env_remove("NOTIFY_SOCKET")
            .stderr(fs::File::create(dir.join("daemon.log")).unwrap())
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    (daemon, root)
}

#[test]
fn a_shade_too_tall_for_every_printer_fails_naming_the_overflow_of_the_largest() {
    let t = tempfile::tempdir().unwrap();
    // Two printers that are never reached (the job fails before printing): a 4K one and the
    // Jupiter SE, the largest (277.848 × 156.264 × 300 mm).
    let (mut daemon, root) = daemon_with_absent_printers(t.path(), 2.0, 0.1, &["generic-4k", "jupiter-se"]);
    let stage = t.path().join("stage");
    fs::create_dir_all(&stage).unwrap();
    // 320 mm tall: 20 mm over the Jupiter's Z, far over the 4K printer's 200 mm.
    let shade = lampshade::mesh::shapes::cylinder(15.0, 320.0, 24, 8);
    lampshade::mesh::io::write_stl(&stage.join("tall.stl"), &shade).unwrap();
    image::GrayImage::from_fn(24, 32, |x, y| image::Luma([((x * 9 + y * 5) % 256) as u8]))
        .save(stage.join("tall.png"))
        .unwrap();
    let inbox = root.join("inbox");
    fs::rename(stage.join("tall.png"), inbox.join("tall.png")).unwrap();
    fs::rename(stage.join("tall.stl"), inbox.join("tall.stl")).unwrap();

    let t0 = Instant::now();
    let failed = loop {
        let f = read_records(&root.join("failed"));
        if !f.is_empty() {
            break f;
        }
        let log = fs::read_to_string(t.path().join("daemon.log")).unwrap_or_default();
        assert!(daemon.0.try_wait().unwrap().is_none(), "the daemon exited; its log:\n{log}");
        assert!(t0.elapsed() < Duration::from_secs(120), "the job never failed; daemon log:\n{log}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(failed.len(), 1);
    let dir = root.join("failed").join(&failed[0].id);
    let e: StageError = serde_json::from_slice(&fs::read(dir.join("error.json")).unwrap()).unwrap();
    assert_eq!(e.stage, "slice", "{e:?}");
    for want in ["fits no configured printer", "jupiter-se", "Elegoo Jupiter SE", "20.00 mm in z"] {
        assert!(e.reason.contains(want), "{want:?} missing from {:?}", e.reason);
    }
    assert!(!e.reason.contains("in x") && !e.reason.contains("in y"), "{:?}", e.reason);
    assert!(dir.join("inputs").join("tall.stl").exists(), "inputs kept");
    assert!(!dir.join("job.goo").exists(), "nothing sliced");
}

/// Issue 14 through the daemon: a job's `fitting = "e27"` is generated onto the shade and the job is
/// sliced from that rim, the spider on the plate (`slice.json` names the rim).
#[test]
fn a_job_with_a_fitting_is_sliced_from_the_fitting_rim() {
    let t = tempfile::tempdir().unwrap();
    let (mut daemon, root) = daemon_with_absent_printers(t.path(), 1.5, 0.2, &["generic-4k"]);
    let stage = t.path().join("stage");
    fs::create_dir_all(&stage).unwrap();
    let shade = lampshade::mesh::shapes::cylinder(40.0, 30.0, 64, 4);
    lampshade::mesh::io::write_stl(&stage.join("hung.stl"), &shade).unwrap();
    image::GrayImage::from_fn(48, 24, |x, y| image::Luma([((x * 5 + y * 3) % 256) as u8]))
        .save(stage.join("hung.png"))
        .unwrap();
    fs::write(stage.join("hung.toml"), "fitting = \"e27\"\nspokes = 4\n").unwrap();
    let inbox = root.join("inbox");
    for f in ["hung.toml", "hung.png", "hung.stl"] {
        fs::rename(stage.join(f), inbox.join(f)).unwrap();
    }
    // The printer is never there: the job waits for it once sliced, which is all this needs.
    let t0 = Instant::now();
    let dir = loop {
        let found = ["work", "done", "failed"].iter().find_map(|s| {
            fs::read_dir(root.join(s))
                .ok()?
                .flatten()
                .map(|e| e.path())
                .find(|p| p.join("slice.json").exists())
        });
        if let Some(d) = found {
            break d;
        }
        let log = fs::read_to_string(t.path().join("daemon.log")).unwrap_or_default();
        assert!(daemon.0.try_wait().unwrap().is_none(), "the daemon exited; its log:\n{log}");
        assert!(t0.elapsed() < Duration::from_secs(120), "the job was never sliced; daemon log:\n{log}");
        std::thread::sleep(Duration::from_millis(100));
    };
    let json = |name: &str| -> serde_json::Value {
        serde_json::from_slice(&fs::read(dir.join(name)).unwrap()).unwrap()
    };
    let (generate, slice) = (json("generate.json"), json("slice.json"));
    assert_eq!(generate["fitting"]["genus"], 5, "{generate}");
    assert_eq!(generate["plate_rim"], "top");
    assert_eq!(slice["plate_rim"], "top", "{slice}");
    let m = lampshade::mesh::io::read_mesh(&dir.join("lampshade.stl")).unwrap();
    assert!(lampshade::mesh::topology::edge_report(&m).is_closed_manifold());
}
