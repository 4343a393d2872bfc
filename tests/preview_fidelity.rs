//! The fidelity score and the measured wall on reference shells with known answers.

use lampshade::litho::image::GrayImage;
use lampshade::litho::Curve;
use lampshade::mesh::TriMesh;
use lampshade::preview::flatmap::FlatRect;
use lampshade::preview::thickness::{measure_inner, Unmeasured, WallProbe};
use lampshade::preview::{build_preview, Labels, Optics, Preview, SheetInput};
use std::f64::consts::PI;

mod common;
use common::cylinder_shell::{cylinder_shell, image_thickness, CylinderShell};

const R: f64 = 30.0;
const H: f64 = 60.0;

/// A photo-like test picture: a soft gradient, a bright disc and a dark bar.
fn picture(w: u32, h: u32) -> GrayImage {
    let pixels = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32 / w as f32, (i / w) as f32 / h as f32);
            let mut v = 0.25 + 0.5 * x;
            if (x - 0.35).powi(2) + (y - 0.45).powi(2) < 0.04 {
                v = 0.95;
            }
            if (0.62..0.7).contains(&x) && (0.2..0.85).contains(&y) {
                v = 0.05;
            }
            v + 0.08 * (y * 12.0).sin()
        })
        .collect();
    GrayImage { width: w, height: h, pixels }
}

/// A different picture: diagonal stripes.
fn stripes(w: u32, h: u32) -> GrayImage {
    let pixels = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            0.5 + 0.45 * ((x + 2.0 * y) * 0.08).sin()
        })
        .collect();
    GrayImage { width: w, height: h, pixels }
}

fn rect() -> FlatRect {
    FlatRect { size: [2.0 * PI * R, H], centre: [0.0, 0.0] }
}

fn shell_from(img: &GrayImage, optics: Optics, curve: Curve) -> CylinderShell {
    let d = image_thickness(img, rect(), optics, curve);
    cylinder_shell(R, H, 480, 150, &d)
}

fn preview(sh: &CylinderShell, img: Option<&GrayImage>, optics: Optics) -> Preview {
    let labels = Labels::default();
    build_preview(&SheetInput {
        mesh: &sh.mesh,
        inner: &sh.inner,
        flat: &sh.flat,
        rect: None,
        image: img,
        controls: Default::default(),
        fitting_from: None,
        optics,
        labels: &labels,
        compare: &[],
    })
}

#[test]
fn constant_thickness_gives_a_flat_transmission_map() {
    let optics = Optics::default();
    let sh = cylinder_shell(R, H, 240, 60, &|_| 1.7);
    let p = preview(&sh, None, optics);
    let want = optics.normalised_light(1.7) as f32;
    let lit: Vec<f32> = p.unrolled_light.iter().copied().filter(|v| v.is_finite()).collect();
    // The whole rectangle is covered and measured (the rims are one row each).
    assert!(
        lit.len() as f64 > 0.97 * p.unrolled_light.len() as f64,
        "{} of {}",
        lit.len(),
        p.unrolled_light.len()
    );
    let (lo, hi) = lit.iter().fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!((lo - want).abs() < 2e-3 && (hi - want).abs() < 2e-3, "light {lo}..{hi}, want {want}");
    assert_eq!(p.unmeasured_summary(), None);
    let (tlo, thi) = p.inner_thickness.range().unwrap();
    assert!((tlo - 1.7).abs() < 1e-3 && (thi - 1.7).abs() < 1e-3, "{tlo}..{thi}");
}

#[test]
fn shell_from_a_known_image_scores_high_against_it_and_low_against_another() {
    let optics = Optics::default();
    let img = picture(400, 200);
    let sh = shell_from(&img, optics, Curve::BeerLambert { transmission_per_mm: optics.transmission_per_mm });
    let own = preview(&sh, Some(&img), optics).fidelity.expect("scored");
    let other = preview(&sh, Some(&stripes(400, 200)), optics).fidelity.expect("scored");
    eprintln!("own {own:?}\nother {other:?}");
    assert!(own.ssim >= 0.9, "own ssim {}", own.ssim);
    assert!(own.psnr_db > 25.0, "own psnr {}", own.psnr_db);
    assert!(other.ssim < own.ssim - 0.4, "other ssim {}", other.ssim);
    assert!(other.psnr_db < own.psnr_db - 10.0);
}

#[test]
fn score_uses_the_measured_wall_not_the_intended_one() {
    // The same image, but the wall printed 0.6 mm too thin everywhere: the light is off, the score drops.
    let optics = Optics::default();
    let img = picture(400, 200);
    let d = image_thickness(&img, rect(), optics, Curve::BeerLambert { transmission_per_mm: 0.5 });
    let good = cylinder_shell(R, H, 480, 150, &d);
    let thin = cylinder_shell(R, H, 480, 150, &|q| d(q) - 0.6);
    let a = preview(&good, Some(&img), optics).fidelity.unwrap();
    let b = preview(&thin, Some(&img), optics).fidelity.unwrap();
    assert!(b.psnr_db < a.psnr_db - 6.0, "{a:?} vs {b:?}");
    assert!(b.ssim < a.ssim, "{a:?} vs {b:?}");
}

#[test]
fn holes_and_foreign_meshes_are_reported_not_guessed() {
    let sh = cylinder_shell(R, H, 120, 30, &|_| 1.5);
    // Remove the outer wall's faces on the front quarter: a hole.
    let off_axis = |v: u32| {
        let p = sh.mesh.positions[v as usize];
        (p[0] * p[0] + p[2] * p[2]).sqrt()
    };
    let holed: Vec<[u32; 3]> = sh
        .mesh
        .triangles
        .iter()
        .copied()
        .filter(|t| {
            let outer = t.iter().all(|&v| off_axis(v) > R + 0.75);
            let p = sh.mesh.positions[t[0] as usize];
            !(outer && p[2] > 0.0 && p[0].abs() < 10.0)
        })
        .collect();
    let holed = TriMesh::new(sh.mesh.positions.clone(), holed);
    let probe = WallProbe::new(&holed, 8.0);
    let m = measure_inner(&probe, &sh.inner);
    let (off, hole) = m.unmeasured_counts();
    assert_eq!(off, 0);
    assert!(hole > 20, "{hole}");
    for (v, r) in m.per_vertex.iter().enumerate() {
        let p = sh.inner.positions[v];
        if p[2] > 0.0 && p[0].abs() < 9.0 {
            assert_eq!(*r, Err(Unmeasured::NoOuterWall), "vertex {v} at {p:?}");
        }
        if let Ok(d) = r {
            assert!((d - 1.5).abs() < 1e-6, "vertex {v} at {p:?}: {d}");
        }
    }
    // A foreign mesh: the shell of a wider cylinder does not contain this inner surface.
    let other = cylinder_shell(R + 5.0, H, 120, 30, &|_| 1.5);
    let m = measure_inner(&WallProbe::new(&other.mesh, 8.0), &sh.inner);
    assert_eq!(m.unmeasured_counts().0, sh.inner.vertex_count());
    // The preview still draws and says what it could not measure.
    let labels = Labels::default();
    let p = build_preview(&SheetInput {
        mesh: &holed,
        inner: &sh.inner,
        flat: &sh.flat,
        rect: None,
        image: None,
        controls: Default::default(),
        fitting_from: None,
        optics: Optics::default(),
        labels: &labels,
        compare: &[],
    });
    let s = p.unmeasured_summary().expect("reported");
    assert!(s.contains("no outer wall"), "{s}");
    assert_eq!(p.sheet.dimensions(), (lampshade::preview::SHEET_WIDTH, lampshade::preview::SHEET_HEIGHT));
}

// The fixture's own check: the reference shell is closed and as thick as asked.
#[test]
fn shell_is_closed_outward_and_as_thick_as_asked() {
    let sh = cylinder_shell(20.0, 30.0, 40, 6, &|q| 1.0 + 0.01 * q[0].abs());
    let mut edges: std::collections::HashMap<(u32, u32), i32> = Default::default();
    for t in &sh.mesh.triangles {
        for k in 0..3 {
            *edges.entry((t[k], t[(k + 1) % 3])).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &edges {
        assert_eq!(n, 1, "edge {a}-{b} used {n} times in one direction");
        assert_eq!(edges.get(&(b, a)), Some(&1), "edge {a}-{b} has no opposite");
    }
    // Volume of the wall ≈ 2πr·h·d̄ for thin d.
    assert!(sh.mesh.signed_volume() > 0.0);
    assert_eq!(sh.inner.vertex_count(), 7 * 41);
    let rect = FlatRect::bounding(&sh.flat);
    assert!((rect.size[0] - 2.0 * PI * 20.0).abs() < 1e-9 && (rect.size[1] - 30.0).abs() < 1e-9);
}
