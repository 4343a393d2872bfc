//! `lampshade preview` run as the real binary on a lampshade made by `lampshade generate`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lampshade"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("run lampshade")
}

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
