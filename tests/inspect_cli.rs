//! `lampshade inspect` and `slice --out`'s extension check, as the real binary.

use std::path::Path;

mod common;
use common::solids;

fn lampshade(args: &[&str]) -> (bool, String, String) {
    let out = common::lampshade().args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn inspect_reads_a_sliced_job_checks_every_layer_and_writes_one_as_png() {
    let dir = tempfile::tempdir().unwrap();
    let stl = dir.path().join("ring.stl");
    // A 30 mm ring, 2 mm wall, 1 mm tall: 20 layers of 0.05 mm on the generic 4K panel.
    common::write_stl(&stl, &solids::closed_ring(15.0, 2.0, 1.0, 512));
    let job = dir.path().join("ring.goo");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (ok, _, err) =
        lampshade(&["slice", "--mesh", &s(&stl), "--printer", "generic-4k", "--out", &s(&job)]);
    assert!(ok, "{err}");

    let (ok, out, err) = lampshade(&["inspect", &s(&job), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["format"], ".goo");
    assert_eq!(v["layers"], 20);
    assert_eq!(v["header"]["resolution_px"], serde_json::json!([3840, 2400]));
    assert_eq!(v["previews"], serde_json::json!([[116, 116], [290, 290]]));
    // Every layer is the annulus: π (15² − 13²) mm² within the rasterizer's exactness.
    let annulus = std::f64::consts::PI * (15.0f64.powi(2) - 13.0f64.powi(2));
    for a in v["lit_area_mm2"].as_array().unwrap() {
        let a = a.as_f64().unwrap();
        assert!((a - annulus).abs() / annulus < 1e-3, "{a} vs {annulus}");
    }

    let png = dir.path().join("layer7.png");
    let (ok, out, err) = lampshade(&["inspect", &s(&job), "--layer", "7", "--png", &s(&png)]);
    assert!(ok, "{err}");
    assert!(out.contains(".goo file") && out.contains("every layer decodes"), "{out}");
    let img = image::open(&png).unwrap().to_luma8();
    assert_eq!(img.dimensions(), (3840, 2400));
    let lit: f64 = img.pixels().map(|p| p.0[0] as f64 / 255.0).sum::<f64>() * 0.05 * 0.05;
    assert!((lit - annulus).abs() / annulus < 1e-3, "{lit}");

    // A flipped byte inside a layer's image data: the layer's checksum names it.
    let mut bytes = std::fs::read(&job).unwrap();
    let at = 195_477 + 66 + 4 + 3;
    bytes[at] ^= 0x10;
    let bad = dir.path().join("bad.goo");
    std::fs::write(&bad, &bytes).unwrap();
    let (ok, _, err) = lampshade(&["inspect", &s(&bad)]);
    assert!(!ok && err.contains("bad.goo") && err.contains("layer 0"), "{err}");
    // Cut off: the reader says where the layers stop.
    let cut = dir.path().join("cut.goo");
    std::fs::write(&cut, &std::fs::read(&job).unwrap()[..300_000]).unwrap();
    let (ok, _, err) = lampshade(&["inspect", &s(&cut)]);
    assert!(!ok && err.contains("cut.goo") && err.contains("past the end"), "{err}");
    // Not a job file at all.
    let (ok, _, err) = lampshade(&["inspect", &s(&stl)]);
    assert!(!ok && err.contains("ring.stl") && err.contains("not a printer job file"), "{err}");
}

#[test]
fn slice_refuses_an_extension_the_printer_does_not_read() {
    let dir = tempfile::tempdir().unwrap();
    let stl = dir.path().join("ring.stl");
    common::write_stl(&stl, &solids::closed_ring(15.0, 2.0, 1.0, 64));
    let out = dir.path().join("ring.ctb");
    let (ok, _, err) = lampshade(&[
        "slice",
        "--mesh",
        stl.to_str().unwrap(),
        "--printer",
        "saturn3-ultra",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("ring.ctb") && err.contains(".goo") && err.contains("*.goo"), "{err}");
    assert!(!out.exists());
}

/// A missing input is named once, with its path and the OS's reason once (issue 32 item 5: it
/// said "No such file or directory (os error 2)" twice).
#[test]
fn a_missing_file_is_said_once_with_its_path() {
    let dir = tempfile::tempdir().unwrap();
    let nope = dir.path().join("nope.stl");
    let out = dir.path().join("o.stl");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    for args in [
        vec![
            "generate".to_string(),
            "--surface".into(),
            s(&nope),
            "--image".into(),
            s(&nope),
            "--out".into(),
            s(&out),
        ],
        vec![
            "slice".into(),
            "--mesh".into(),
            s(&nope),
            "--printer".into(),
            "generic-4k".into(),
            "--out".into(),
            s(&dir.path().join("o.goo")),
        ],
        vec!["inspect".into(), s(&dir.path().join("nope.goo"))],
    ] {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let (ok, _, err) = lampshade(&a);
        assert!(!ok && err.contains("nope."), "{args:?}: {err}");
        assert_eq!(err.matches("os error 2").count(), 1, "{args:?}: {err}");
    }
}
