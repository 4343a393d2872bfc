//! Issue 10 through the real binary: shades from `lampshade surface` and files written the way CAD
//! and Blender write them (long thin faces, rings much closer than segments, dense meshes, 200-face
//! coarse ones, needles, 4M-face dense ones) each become a closed genus-1 shell whose size follows the photo, whose inner wall is
//! the input surface and whose wall, measured along the inner normal, is as thick as mapped.

use lampshade::mesh::{io, shapes, TriMesh};
use std::collections::HashMap;
use std::f64::consts::{PI, TAU};
use std::path::{Path, PathBuf};
use std::process::Command;

#[path = "geometry/mod.rs"]
mod geometry;
use geometry::{max_distance_to, ray_triangle};

mod common;
use common::BIN;

/// A band written as CAD revolves export it: `rings` heights, `segments` around, radius r(h),
/// each quad split into two triangles, one STL facet each (nothing shared).
fn write_cad_band(path: &Path, heights: &[f64], segments: usize, radius: impl Fn(f64) -> f64) {
    let profile: Vec<(f64, f64)> = heights.iter().map(|&h| (radius(h), h)).collect();
    io::write_stl(path, &shapes::revolve(&profile, segments, 1)).unwrap();
}

fn heights(h: f64, gap: f64) -> Vec<f64> {
    let n = (h / gap).round() as usize;
    (0..=n).map(|i| h * i as f64 / n as f64).collect()
}

/// Mid grey everywhere except a black band at the left edge and a white one at the right, so
/// Eq. 3.8 spans the whole thickness range and the front half of a shade is all 1.7 mm.
fn write_test_photo(path: &Path) {
    let img = image::GrayImage::from_fn(96, 64, |x, _| {
        image::Luma([if x < 6 {
            0
        } else if x >= 90 {
            255
        } else {
            128
        }])
    });
    img.save(path).unwrap();
}

fn surface_cmd(dir: &Path, name: &str, args: &[&str]) -> PathBuf {
    let p = dir.join(name);
    let o = Command::new(BIN).arg("surface").args(args).arg("--out").arg(&p).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    p
}

fn generate(surface: &Path, image: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let report = out.with_extension("json");
    let o = Command::new(BIN)
        .arg("generate")
        .arg("--surface")
        .arg(surface)
        .arg("--image")
        .arg(image)
        .arg("--out")
        .arg(out)
        .arg("--report")
        .arg(&report)
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}: {}", surface.display(), String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap()
}

/// Closed, consistently oriented (every edge once each way), one piece, genus 1 (χ = 0).
fn assert_closed_genus_one(m: &TriMesh, name: &str) {
    let mut uses: HashMap<[u32; 2], (u32, u32)> = HashMap::new();
    for t in &m.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            let e = uses.entry([a.min(b), a.max(b)]).or_insert((0, 0));
            if a < b {
                e.0 += 1
            } else {
                e.1 += 1
            }
        }
    }
    assert!(uses.values().all(|&u| u == (1, 1)), "{name}: not closed and oriented");
    let chi = m.vertex_count() as i64 - uses.len() as i64 + m.face_count() as i64;
    assert_eq!(chi, 0, "{name}: Euler characteristic");
    assert!(m.signed_volume() > 0.0, "{name}");
}

/// The checks of issue 10 on one shade of radius about `r`, axis y, rims at its lowest and highest y.
fn check_shell(name: &str, surface: &Path, out: &Path, report: &serde_json::Value, r: f64) {
    let input = io::read_mesh(surface).unwrap();
    let m = io::read_mesh(out).unwrap();
    assert_closed_genus_one(&m, name);
    // Vertex count within 25 % of the grid the photo maps to (two walls).
    let [l, d] = [0, 1].map(|k| report["flat_size_mm"][k].as_f64().unwrap());
    let alpha = (96.0 / l).min(64.0 / d);
    let s = (1.0 / alpha).max(0.2);
    let expected = 2.0 * (l / s) * (d / s);
    let got = m.vertex_count() as f64;
    assert!((got / expected - 1.0).abs() <= 0.25, "{name}: {got} vertices for a grid of {expected}");
    // Inner and outer faces by which way they face the axis. The rim strips join the inner wall's
    // rim (at the input's rim heights) to the outer wall: no face touching a rim counts as inner.
    let (lo, hi) = input.bounds().unwrap();
    let on_rim = |p: [f64; 3]| (p[1] - lo[1]).abs() < 1e-4 || (p[1] - hi[1]).abs() < 1e-4;
    let radial = |p: [f64; 3]| [p[0], 0.0, p[2]];
    let mut inner_n: HashMap<u32, [f64; 3]> = HashMap::new();
    let mut outer = Vec::new();
    for (f, t) in m.triangles.iter().enumerate() {
        let c = m.corners(f);
        let (u, v) = ([0, 1, 2].map(|k| c[1][k] - c[0][k]), [0, 1, 2].map(|k| c[2][k] - c[0][k]));
        let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        let nl = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        let mid = radial([0, 1, 2].map(|k| (c[0][k] + c[1][k] + c[2][k]) / 3.0));
        let ml = (mid[0] * mid[0] + mid[2] * mid[2]).sqrt();
        let side = (n[0] * mid[0] + n[2] * mid[2]) / (nl * ml);
        if side < -0.3 && !c.iter().any(|&p| on_rim(p)) {
            for &w in t {
                let e = inner_n.entry(w).or_insert([0.0; 3]);
                for k in 0..3 {
                    e[k] -= n[k]; // into the wall
                }
            }
        } else if side > 0.3 {
            outer.push(c);
        }
    }
    let mut inner: Vec<(u32, [f64; 3])> = inner_n.into_iter().collect();
    inner.sort_unstable_by_key(|e| e.0);
    let points: Vec<[f64; 3]> = inner.iter().map(|e| m.positions[e.0 as usize]).collect();
    let off = max_distance_to(&points, &input);
    assert!(off <= 0.01, "{name}: inner wall {off} mm off the input surface");
    // The front half maps the photo's mid grey: 1.7 mm, measured along the inner normal at every
    // sample more than 1 mm from a rim.
    let samples: Vec<&(u32, [f64; 3])> = inner
        .iter()
        .filter(|(v, _)| {
            let p = m.positions[*v as usize];
            p[2] > 0.3 * r && p[1] > lo[1] + 1.0 && p[1] < hi[1] - 1.0
        })
        .collect();
    assert!(samples.len() > 20, "{name}: {} samples", samples.len());
    let step = (samples.len() / 300).max(1);
    for (v, n) in samples.into_iter().step_by(step) {
        let nl = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        let dir = n.map(|c| c / nl);
        let o = m.positions[*v as usize];
        let t = outer.iter().filter_map(|&tri| ray_triangle(o, dir, tri)).fold(f64::INFINITY, f64::min);
        assert!((t - 1.7).abs() <= 0.02 * 1.7, "{name}: wall {t} mm along the normal at {o:?}, target 1.7");
    }
    let w = &report["wall_error"];
    assert!(w["worst_relative"].as_f64().unwrap() <= w["bound_relative"].as_f64().unwrap(), "{name}: {w}");
}

#[test]
fn shades_from_surface_and_cad_files_follow_the_photo() {
    let d = tempfile::tempdir().unwrap();
    let photo = d.path().join("photo.png");
    write_test_photo(&photo);
    let common = ["--segments", "96", "--rows", "24"];
    let mut cases: Vec<(&str, PathBuf, f64)> = vec![
        (
            "cylinder",
            surface_cmd(
                d.path(),
                "cyl.stl",
                &[
                    "--shape",
                    "cylinder",
                    "--radius",
                    "30",
                    "--height",
                    "40",
                    "--segments",
                    "64",
                    "--rows",
                    "8",
                ],
            ),
            30.0,
        ),
        (
            "vase",
            surface_cmd(
                d.path(),
                "vase.stl",
                &[&["--shape", "vase", "--radius", "35", "--height", "60"][..], &common].concat(),
            ),
            35.0,
        ),
        (
            "freeform",
            surface_cmd(
                d.path(),
                "free.stl",
                &[&["--shape", "freeform", "--radius", "35", "--height", "50"][..], &common].concat(),
            ),
            35.0,
        ),
    ];
    // 200 long slivers, 2.2 mm × 60 mm: a coarse CAD cylinder.
    let slivers = d.path().join("slivers.stl");
    write_cad_band(&slivers, &[0.0, 60.0], 100, |_| 35.0);
    cases.push(("200 slivers", slivers, 35.0));
    // Rings 0.19 mm apart, segments about 2.3 mm: a CAD revolve of a vase profile.
    let rings = d.path().join("rings.stl");
    write_cad_band(&rings, &heights(40.0, 0.19), 100, |h| 38.0 + 5.0 * (PI * h / 40.0).sin());
    cases.push(("close rings", rings, 38.0));
    // Dense: 360k faces, flattened through a simplified copy.
    let dense = d.path().join("dense.stl");
    write_cad_band(&dense, &heights(40.0, 40.0 / 300.0), 600, |_| 30.0);
    cases.push(("dense", dense, 30.0));
    // Denser: 4M faces, 0.04 mm rings and 0.094 mm segments round a vase profile.
    let dense4m = d.path().join("dense4m.stl");
    write_cad_band(&dense4m, &heights(40.0, 0.04), 2000, |h| 30.0 + 4.0 * (PI * h / 40.0).sin());
    cases.push(("4M faces", dense4m, 30.0));
    // Needles: 2000 faces 0.11 mm wide and 50 mm tall, as a cylinder with only its two rims has.
    let needles = d.path().join("needles.stl");
    write_cad_band(&needles, &[0.0, 50.0], 1000, |_| 35.0);
    cases.push(("needles", needles, 35.0));
    // Blender's cone: 1800 segments 0.14 mm apart at the base, rings 1.2 mm apart.
    let cone = d.path().join("cone.stl");
    write_cad_band(&cone, &heights(48.0, 1.2), 1800, |h| 40.0 - 12.0 * h / 48.0);
    cases.push(("Blender cone", cone, 28.0));
    for (name, surface, r) in &cases {
        let out = d.path().join(format!("{}-out.stl", name.replace(' ', "-")));
        let report = generate(surface, &photo, &out, &[]);
        eprintln!("{name}: {} faces in, {} out", report["faces_in"], report["faces_out"]);
        check_shell(name, surface, &out, &report, *r);
        std::fs::remove_file(&out).unwrap();
    }
}

#[test]
fn a_phone_photo_on_a_small_shade_works_with_default_settings() {
    let d = tempfile::tempdir().unwrap();
    let photo = d.path().join("phone.jpg");
    image::RgbImage::from_fn(4032, 3024, |x, y| {
        image::Rgb([(x / 16) as u8, (y / 12) as u8, ((x + y) / 28) as u8])
    })
    .save(&photo)
    .unwrap();
    let shade = surface_cmd(
        d.path(),
        "shade.stl",
        &["--shape", "cylinder", "--radius", "40", "--height", "100", "--segments", "128", "--rows", "10"],
    );
    let out = d.path().join("lampshade.stl");
    let report = generate(&shade, &photo, &out, &[]);
    // 4032 px over 251 mm is 0.06 mm a pixel: the grid stops at the 0.2 mm floor.
    assert_eq!(report["spacing_mm"].as_f64().unwrap(), 0.2);
    assert!(report["pixels_per_cell"].as_f64().unwrap() > 5.0, "{}", report["pixels_per_cell"]);
    let (l, h) = (TAU * 40.0, 100.0);
    let expected = 2.0 * (l / 0.2) * (h / 0.2);
    let got = report["vertices_out"].as_f64().unwrap();
    assert!((got / expected - 1.0).abs() <= 0.25, "{got} vertices for a grid of {expected}");
    let [fl, fd] = [0, 1].map(|k| report["flat_size_mm"][k].as_f64().unwrap());
    assert!((fl / l - 1.0).abs() < 0.01 && (fd / h - 1.0).abs() < 0.01, "{fl} × {fd}");
    assert_eq!(report["self_intersections"].as_u64(), Some(0));
    assert!(report["wall_error"]["worst_relative"].as_f64().unwrap() <= 0.02);
}

#[test]
fn the_twisted_shade_previews_about_as_well_as_the_cylinder() {
    let d = tempfile::tempdir().unwrap();
    let photo = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets").join("coffee.jpg");
    let mut ssim = Vec::new();
    for shape in ["cylinder", "freeform"] {
        let shade = surface_cmd(
            d.path(),
            &format!("{shape}.stl"),
            &["--shape", shape, "--radius", "40", "--height", "60", "--segments", "96", "--rows", "24"],
        );
        let out = d.path().join(format!("{shape}-out.stl"));
        let preview = d.path().join(format!("{shape}.png"));
        let report = generate(&shade, &photo, &out, &["--preview", preview.to_str().unwrap()]);
        ssim.push(report["fidelity"]["ssim"].as_f64().expect("the report carries the score"));
    }
    assert!(ssim[1] >= ssim[0] - 0.03, "freeform ssim {} vs cylinder {}", ssim[1], ssim[0]);
}
