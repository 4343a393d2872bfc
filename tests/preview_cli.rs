//! `lampshade preview` run as the real binary on a lampshade made by `lampshade generate`.

use std::path::{Path, PathBuf};

mod common;
use common::run;

fn assets() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets")
}

/// A cylinder shade and the lampshade generated from it with the astronaut photo.
fn make_lampshade(dir: &Path, radius: &str) -> (PathBuf, PathBuf) {
    let shade = dir.join(format!("shade{radius}.stl"));
    let lamp = dir.join(format!("lamp{radius}.stl"));
    let s = shade.to_str().unwrap();
    let out = run(&[
        "surface",
        "--shape",
        "cylinder",
        "--radius",
        radius,
        "--height",
        "60",
        "--segments",
        "96",
        "--rows",
        "24",
        "--out",
        s,
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let img = assets().join("astronaut.jpg");
    let out =
        run(&["generate", "--surface", s, "--image", img.to_str().unwrap(), "--out", lamp.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    (shade, lamp)
}

#[test]
fn preview_writes_a_sheet_of_the_stated_size_and_prints_the_score() {
    let dir = tempfile::tempdir().unwrap();
    let (shade, lamp) = make_lampshade(dir.path(), "30");
    let png = dir.path().join("preview.png");
    let img = assets().join("astronaut.jpg");
    let goo = dir.path().join("goo");
    let out = run(&[
        "preview",
        "--mesh",
        lamp.to_str().unwrap(),
        "--surface",
        shade.to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
        "--goo-png",
        goo.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // "ssim 0.93 psnr 24.1 dB"
    let words: Vec<&str> = stdout.split_whitespace().collect();
    assert_eq!((words[0], words[2], words[4]), ("ssim", "psnr", "dB"), "{stdout}");
    let ssim: f64 = words[1].parse().unwrap();
    let psnr: f64 = words[3].parse().unwrap();
    assert!(ssim > 0.5 && ssim <= 1.0 && psnr > 10.0, "{stdout}");
    let sheet = image::open(&png).unwrap();
    assert_eq!((sheet.width(), sheet.height()), (1600, 1280));
    assert_eq!(image::open(dir.path().join("goo-116.png")).unwrap().width(), 116);
    assert_eq!(image::open(dir.path().join("goo-290.png")).unwrap().height(), 290);
}

#[test]
fn a_foreign_mesh_is_still_drawn_and_what_was_not_measured_is_said() {
    let dir = tempfile::tempdir().unwrap();
    let (shade, _) = make_lampshade(dir.path(), "30");
    let (_, other) = make_lampshade(dir.path(), "36");
    let png = dir.path().join("p.png");
    let out = run(&[
        "preview",
        "--mesh",
        other.to_str().unwrap(),
        "--surface",
        shade.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("not measured at") && stderr.contains("not on the mesh"), "{stderr}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("no --image"));
    assert_eq!(image::open(&png).unwrap().width(), 1600);
}

#[test]
fn bad_inputs_are_named_and_inputs_are_never_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let (shade, lamp) = make_lampshade(dir.path(), "30");
    let before = std::fs::read(&lamp).unwrap();
    let out = run(&[
        "preview",
        "--mesh",
        lamp.to_str().unwrap(),
        "--surface",
        shade.to_str().unwrap(),
        "--out",
        lamp.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("overwrite an input"));
    assert_eq!(std::fs::read(&lamp).unwrap(), before);

    let junk = dir.path().join("junk.stl");
    std::fs::write(&junk, b"solid nothing here").unwrap();
    let png = dir.path().join("p.png");
    let out = run(&[
        "preview",
        "--mesh",
        junk.to_str().unwrap(),
        "--surface",
        shade.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("junk.stl"), "{stderr}");
    assert!(!stderr.contains("panicked"));

    let out = run(&[
        "preview",
        "--mesh",
        lamp.to_str().unwrap(),
        "--surface",
        shade.to_str().unwrap(),
        "--transmission-per-mm",
        "1.5",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("transmission"));
    assert!(!png.exists());
}

#[test]
fn both_flat_maps_shape_distortion_is_drawn_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let (shade, lamp) = (dir.path().join("vase.stl"), dir.path().join("lamp.stl"));
    let (s, l) = (shade.to_str().unwrap(), lamp.to_str().unwrap());
    let out = run(&["surface", "--shape", "vase", "--radius", "40", "--height", "100", "--out", s]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let img = assets().join("astronaut.jpg");
    let img = img.to_str().unwrap();
    let out = run(&["generate", "--surface", s, "--image", img, "--flatten", "conformal", "--out", l]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let png = dir.path().join("preview.png");
    let out = run(&[
        "preview",
        "--mesh",
        l,
        "--surface",
        s,
        "--image",
        img,
        "--flatten",
        "conformal",
        "--compare-flattenings",
        "--out",
        png.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // "paper map: s1/s2 median 1.358, area ratio median 0.739"
    let median = |name: &str| -> f64 {
        let line = stdout.lines().find(|l| l.starts_with(&format!("{name} map:"))).expect(name);
        line.split_whitespace().nth(4).unwrap().trim_end_matches(',').parse().unwrap()
    };
    let (paper, conformal) = (median("paper"), median("conformal"));
    // The vase squashes the paper's map where it bulges; the conformal map keeps shapes.
    assert!(paper > 1.08 && conformal < 1.03 && paper - 1.0 > 3.0 * (conformal - 1.0), "{stdout}");

    // The panel holds one strip per map, the paper's on top, on one σ1/σ2 scale (viridis: lighter is
    // more distorted), so the paper's strip is the lighter one.
    let sheet = image::open(&png).unwrap().to_rgb8();
    let strip_light = |y0: u32, y1: u32| {
        let (mut sum, mut n) = (0.0, 0u32);
        for y in y0..y1 {
            for x in 14..620 {
                let p = sheet.get_pixel(x, y).0;
                if p != [30, 30, 38] && p != [16, 16, 22] {
                    sum += 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64;
                    n += 1;
                }
            }
        }
        assert!(n > 10_000, "strip {y0}..{y1} drew {n} pixels");
        sum / n as f64
    };
    let (top, bottom) = (strip_light(996, 1116), strip_light(1152, 1272));
    assert!(top > bottom + 30.0, "paper strip {top:.0}, conformal strip {bottom:.0}");
}
