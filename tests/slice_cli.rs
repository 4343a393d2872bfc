//! `lampshade slice` and `lampshade printers` run as the real binary.

mod common;

fn lampshade(args: &[&str]) -> (bool, String, String) {
    let out = common::lampshade().args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn printers_lists_builtins_and_config_additions() {
    let (ok, out, err) = lampshade(&["printers"]);
    assert!(ok, "{err}");
    for key in ["saturn3-ultra", "mars4-ultra", "photon-mono-m5s", "jupiter-se", "generic-4k", "standard"] {
        assert!(out.contains(key), "{key} missing from:\n{out}");
    }
    assert!(
        out.contains("11520 × 5120") && out.contains("5448 × 3064") && out.contains("mirrored in x"),
        "{out}"
    );
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("lampshade.toml");
    std::fs::write(&cfg, "[materials.mine]\nbase = \"standard\"\nname = \"My grey\"\n").unwrap();
    let (ok, out, err) = lampshade(&["printers", "--config", cfg.to_str().unwrap()]);
    assert!(ok && out.contains("My grey"), "{out}{err}");
}

#[test]
fn bad_config_unknown_printer_and_missing_mesh_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("lampshade.toml");
    std::fs::write(&cfg, "[profiles.saturn3-ultra]\nz_max = 250\n").unwrap();
    let out = dir.path().join("job.goo");
    let (ok, _, err) = lampshade(&[
        "slice",
        "--mesh",
        "nope.stl",
        "--printer",
        "saturn3-ultra",
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("lampshade.toml") && err.contains("line 2, column 1") && err.contains("z_max"),
        "{err}"
    );
    let (ok, _, err) =
        lampshade(&["slice", "--mesh", "nope.stl", "--printer", "saturn9", "--out", out.to_str().unwrap()]);
    assert!(!ok && err.contains("saturn9") && err.contains("saturn3-ultra"), "{err}");
    let (ok, _, err) = lampshade(&[
        "slice",
        "--mesh",
        "nope.stl",
        "--printer",
        "saturn3-ultra",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("nope.stl"), "{err}");
    assert!(!out.exists());
    let (ok, _, err) = lampshade(&[
        "slice",
        "--mesh",
        "x.stl",
        "--printer",
        "saturn3-ultra",
        "--out",
        "o.goo",
        "--aa",
        "17",
    ]);
    assert!(!ok && err.contains("17"), "{err}");
}

#[test]
fn slice_writes_goo_pngs_and_report() {
    let dir = tempfile::tempdir().unwrap();
    let stl = dir.path().join("ring.stl");
    common::write_stl(&stl, &common::solids::closed_ring(20.0, 2.0, 0.3, 512));
    let out = dir.path().join("ring.goo");
    let pngs = dir.path().join("layers");
    let report = dir.path().join("slice.json");
    let (ok, _, err) = lampshade(&[
        "slice",
        "--mesh",
        stl.to_str().unwrap(),
        "--printer",
        "generic-4k",
        "--out",
        out.to_str().unwrap(),
        "--png-dir",
        pngs.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        "--aa",
        "8",
    ]);
    assert!(ok, "{err}");
    let mut job = lampshade::slice::format::goo::open_job(&out).unwrap();
    assert_eq!(job.layer_count(), 6);
    job.layer(5).unwrap();
    let img = image::open(pngs.join("layer_00003.png")).unwrap().to_luma8();
    assert_eq!(img.dimensions(), (3840, 2400));
    let lit: f64 = img.pixels().map(|p| p.0[0] as f64 / 255.0).sum::<f64>() * 0.05 * 0.05;
    let annulus = std::f64::consts::PI * (400.0 - 324.0);
    assert!((lit - annulus).abs() / annulus < 2e-3, "{lit} vs {annulus}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["layers"], 6);
    assert_eq!(r["lit_area_mm2"].as_array().unwrap().len(), 6);
    assert!(r["peak_memory_bytes"].as_u64().unwrap() > 0 && r["print_time_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn slice_refuses_a_part_too_large_and_an_open_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("big.goo");
    let stl = dir.path().join("big.stl");
    common::write_stl(&stl, &common::solids::closed_ring(70.0, 2.0, 10.0, 128));
    let (ok, _, err) = lampshade(&[
        "slice",
        "--mesh",
        stl.to_str().unwrap(),
        "--printer",
        "saturn3-ultra",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("too large") && err.contains("in y"), "{err}");
    assert!(!out.exists() && !dir.path().join("big.goo.part").exists());
    let mut open = common::solids::closed_ring(20.0, 2.0, 1.0, 64);
    open.triangles.truncate(open.triangles.len() - 2);
    common::write_stl(&stl, &open);
    let (ok, _, err) = lampshade(&[
        "slice",
        "--mesh",
        stl.to_str().unwrap(),
        "--printer",
        "saturn3-ultra",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("big.stl") && err.contains("open edges"), "{err}");
}

#[test]
fn a_118_by_127_mm_part_fits_the_saturn_turned_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let stl = dir.path().join("shade.stl");
    // Mesh (x, y, z) = 118 × 0.1 × 127: on the plate 118 (x) × 127 (y) × 0.1 (z), deeper than the
    // Saturn's 122.88 mm y, so it fits only turned a quarter.
    common::write_stl(&stl, &common::solids::block([118.0, 0.1, 127.0]));
    let out = dir.path().join("shade.goo");
    let report = dir.path().join("slice.json");
    let (ok, _, err) = lampshade(&[
        "slice",
        "--mesh",
        stl.to_str().unwrap(),
        "--printer",
        "saturn3-ultra",
        "--out",
        out.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        "--aa",
        "1",
    ]);
    assert!(ok, "{err}");
    assert!(err.contains("turned 90°"), "{err}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["turn_deg"], 90);
    let size: Vec<f64> = r["size_mm"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!((size[0] - 127.0).abs() < 1e-3 && (size[1] - 118.0).abs() < 1e-3, "{size:?}");
    // Every layer is the whole block, 118 × 127 mm (edges fall between pixels, so allow a row/column).
    for a in r["lit_area_mm2"].as_array().unwrap() {
        let a = a.as_f64().unwrap();
        assert!((a - 118.0 * 127.0).abs() < 127.0 * 0.024 + 118.0 * 0.019, "{a}");
    }
}
