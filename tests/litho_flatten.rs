//! Flattening (paper §3.3): sizes, no inverted triangles, robustness on slivers.

use lampshade::litho::{self, cut, flatten, laplacian};
use lampshade::mesh::topology;
use lampshade::mesh::{shapes, TriMesh};
use std::f64::consts::TAU;

#[test]
fn cylinder_unrolls_to_its_circumference_by_its_height() {
    let (r, h) = (40.0, 90.0);
    let m = shapes::cylinder(r, h, 128, 40);
    let u = litho::unroll(&m).unwrap();
    let [l, d] = u.size;
    assert!((l / (TAU * r) - 1.0).abs() < 1e-3, "width {l} vs {}", TAU * r);
    assert!((d / h - 1.0).abs() < 1e-3, "height {d} vs {h}");
    // The flat coordinates really span the rectangle, and the map keeps areas on a developable surface.
    let (xmin, xmax) = u.flat.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p[0]), b.max(p[0])));
    let (ymin, ymax) = u.flat.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p[1]), b.max(p[1])));
    assert!(((xmax - xmin) / (TAU * r) - 1.0).abs() < 1e-3);
    assert!(((ymax - ymin) / h - 1.0).abs() < 1e-3);
    assert_eq!(u.flipped, 0);
    assert!(
        (u.distortion.area_ratio.min - 1.0).abs() < 2e-3 && (u.distortion.area_ratio.max - 1.0).abs() < 2e-3
    );
    assert!(u.distortion.sigma_ratio.max < 1.005);
}

#[test]
fn front_unrolls_to_the_centre_and_plus_x_to_the_right() {
    let m = shapes::cylinder(30.0, 60.0, 64, 16);
    let u = litho::unroll(&m).unwrap();
    for (c, p) in u.flat.iter().enumerate() {
        let q = u.cut.positions[c];
        let a = q[0].atan2(q[2]); // 0 at the front, +π/2 at +x
        if a.abs() < 3.0 {
            let expect = a / std::f64::consts::PI * u.size[0] / 2.0;
            assert!((p[0] - expect).abs() < 0.02 * u.size[0], "vertex {c}: x {} vs {expect}", p[0]);
        }
        assert!((p[1] - (q[1] - 30.0)).abs() < 1e-6);
    }
}

fn twisted_vase() -> TriMesh {
    // Non-rotational: the radius carries a five-lobed bump that grows with height.
    let mut m = shapes::vase(45.0, 120.0, 120, 40);
    for p in &mut m.positions {
        let a = p[0].atan2(p[2]);
        let s = 1.0 + 0.08 * (5.0 * a).sin() * (p[1] / 120.0);
        p[0] *= s;
        p[2] *= s;
    }
    m
}

#[test]
fn shapes_flatten_without_inverted_triangles() {
    let shapes = [
        shapes::cone(50.0, 25.0, 80.0, 96, 24),
        shapes::sphere_zone(50.0, -35.0, 40.0, 96, 30),
        shapes::vase(40.0, 100.0, 96, 30),
        twisted_vase(),
    ];
    for (i, m) in shapes.iter().enumerate() {
        let u = litho::unroll(m).unwrap();
        assert_eq!(u.flipped, 0, "shape {i}");
        assert!(u.warnings.is_empty(), "shape {i}: {:?}", u.warnings);
        assert_eq!(flatten::flipped_count(&u.cut, &u.flat), 0, "shape {i}");
        assert!(u.flat.iter().all(|p| p[0].is_finite() && p[1].is_finite()), "shape {i}");
        assert!(u.distortion.area_ratio.median > 0.5 && u.distortion.area_ratio.median < 2.0, "shape {i}");
    }
}

#[test]
fn slivers_and_obtuse_triangles_give_a_clean_map() {
    // Few columns and many rows: every triangle is a long sliver with an obtuse corner after a shear.
    let mut m = shapes::cylinder(30.0, 200.0, 40, 400);
    for p in &mut m.positions {
        let a = p[0].atan2(p[2]) + 0.004 * p[1];
        let r = 30.0;
        (p[0], p[2]) = (r * a.sin(), r * a.cos());
    }
    // And a CAD-style cylinder of 2 × 100 long faces.
    let coarse = shapes::cylinder(30.0, 200.0, 100, 1);
    for m in [m, coarse] {
        let u = litho::unroll(&m).unwrap();
        assert!(u.flat.iter().all(|p| p[0].is_finite() && p[1].is_finite()));
        assert_eq!(flatten::flipped_count(&u.cut, &u.flat), 0);
    }
}

#[test]
fn periodic_fallback_maps_the_rims_to_the_rectangles_sides_without_folds() {
    let m = twisted_vase();
    let [a, b] = topology::check_lampshade(&m).unwrap();
    let (bottom, top) =
        if m.positions[a[0] as usize][1] < m.positions[b[0] as usize][1] { (a, b) } else { (b, a) };
    let c = cut::cut_along(&m, &cut::seam_path(&m, &bottom, &top).unwrap()).unwrap();
    let weights = laplacian::cotangent_weights(&m);
    let pattern = laplacian::Pattern::new(&weights, &m.positions).unwrap();
    let mut rims = vec![false; m.vertex_count()];
    for &v in bottom.iter().chain(&top) {
        rims[v as usize] = true;
    }
    let system = laplacian::System::new(&weights, &pattern, rims.clone()).unwrap();
    let (half_l, half_d) = (150.0, 60.0);
    let uv = flatten::periodic_map(&c, &weights, &system, half_l, half_d);
    assert_eq!(flatten::flipped_count(&c.mesh, &uv), 0);
    // The band fills the strip between the rims, which lie on the rectangle's bottom and top and
    // run from its left side to its right.
    for (k, p) in uv.iter().enumerate() {
        assert!(p[1].abs() <= half_d + 1e-9, "vertex {k} at y {}", p[1]);
        assert!(p[0].abs() <= 2.0 * half_l, "vertex {k} at x {}", p[0]);
        if rims[c.original[k] as usize] {
            assert!((p[1].abs() - half_d).abs() < 1e-9, "rim vertex {k} at y {}", p[1]);
        }
    }
    for chain in [&c.bottom, &c.top] {
        let x: Vec<f64> = chain.iter().map(|&v| uv[v as usize][0]).collect();
        assert!((x[0] + half_l).abs() < 1e-9 && (x[x.len() - 1] - half_l).abs() < 1e-9, "{x:?}");
        assert!(x.windows(2).all(|w| w[1] > w[0]), "a rim runs left to right");
    }
    // A seam vertex and its copy are exactly one width apart at the same height.
    for (&l, &r) in c.left.iter().zip(&c.right) {
        let (p, q) = (uv[l as usize], uv[r as usize]);
        assert!((q[0] - p[0] - 2.0 * half_l).abs() < 1e-9 && (q[1] - p[1]).abs() < 1e-12, "{p:?} {q:?}");
    }
    // Its area is the rectangle's: the strip is covered once.
    let area: f64 = c
        .mesh
        .triangles
        .iter()
        .map(|t| {
            let [a, b, d] = t.map(|v| uv[v as usize]);
            0.5 * ((b[0] - a[0]) * (d[1] - a[1]) - (b[1] - a[1]) * (d[0] - a[0]))
        })
        .sum();
    assert!((area / (4.0 * half_l * half_d) - 1.0).abs() < 1e-9, "area {area}");
}

#[test]
fn conformal_map_of_a_cylinder_is_its_development() {
    let (r, h) = (40.0, 90.0);
    let m = shapes::cylinder(r, h, 128, 40);
    let u = litho::unroll_with(&m, litho::Flattening::Conformal).unwrap();
    let [l, d] = u.size;
    assert!((l / (TAU * r) - 1.0).abs() < 2e-3, "width {l} vs {}", TAU * r);
    assert!((d / h - 1.0).abs() < 2e-3, "height {d} vs {h}");
    assert_eq!(u.flipped, 0);
    assert!(u.distortion.sigma_ratio.max < 1.01, "{:?}", u.distortion.sigma_ratio);
    assert!((u.distortion.area_ratio.min - 1.0).abs() < 5e-3, "{:?}", u.distortion.area_ratio);
}

#[test]
fn conformal_map_keeps_angles_where_the_papers_squashes_them() {
    for (name, m) in [("vase", shapes::vase(40.0, 100.0, 96, 30)), ("twisted vase", twisted_vase())] {
        let paper = litho::unroll(&m).unwrap();
        let conf = litho::unroll_with(&m, litho::Flattening::Conformal).unwrap();
        assert_eq!(conf.flipped, 0, "{name}");
        let (p, c) = (paper.distortion.sigma_ratio, conf.distortion.sigma_ratio);
        eprintln!(
            "{name}: σ1/σ2 median paper {:.3}, conformal {:.3}; p95 {:.3} / {:.3}",
            p.median, c.median, p.p95, c.p95
        );
        // Discretely conformal: off by the mesh's resolution of the lobes, not by the shape.
        assert!(c.median < 1.05 && c.p95 < 1.2, "{name}: conformal σ1/σ2 {c:?}");
        assert!(c.median - 1.0 < (p.median - 1.0) / 3.0, "{name}: conformal {c:?} vs paper {p:?}");
        // Rims are the rectangle's bottom and top; a seam vertex and its copy are one width apart.
        let [w, d] = conf.size;
        for (k, q) in conf.flat.iter().enumerate() {
            assert!(q[1] >= -d / 2.0 - 1e-9 && q[1] <= d / 2.0 + 1e-9, "{name}: vertex {k} at y {}", q[1]);
        }
        let n = m.positions.len();
        let mut copies = 0;
        for c in 0..conf.cut.positions.len() {
            let o = conf.original[c] as usize;
            if c >= n {
                let orig = (0..n).find(|&i| conf.original[i] as usize == o).unwrap();
                let dx = conf.flat[c][0] - conf.flat[orig][0];
                assert!((dx - w).abs() < 1e-6 * w, "{name}: seam jump {dx} vs width {w}");
                assert!((conf.flat[c][1] - conf.flat[orig][1]).abs() < 1e-9);
                copies += 1;
            }
        }
        assert!(copies > 10, "{name}: {copies} seam copies");
        // The map keeps the surface's area overall.
        let area: f64 = (0..m.face_count())
            .map(|f| {
                let [a, b, c] = m.corners(f);
                let (e1, e2) =
                    ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
                let x = [
                    e1[1] * e2[2] - e1[2] * e2[1],
                    e1[2] * e2[0] - e1[0] * e2[2],
                    e1[0] * e2[1] - e1[1] * e2[0],
                ];
                0.5 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
            })
            .sum();
        assert!((w * d / area - 1.0).abs() < 1e-9, "{name}: rectangle {w}×{d} vs area {area}");
    }
}

#[test]
fn a_conformal_lampshade_is_closed_and_as_thick_as_mapped() {
    let m = twisted_vase();
    let pixels = (0..96 * 64).map(|k| ((k % 96) * 7 + (k / 96) * 3) as f32 % 256.0 / 255.0).collect();
    let img = litho::image::GrayImage { width: 96, height: 64, pixels };
    let params =
        litho::Params { spacing_mm: Some(1.5), flatten: litho::Flattening::Conformal, ..Default::default() };
    let out = litho::generate(&m, &img, &params).unwrap();
    let r = &out.report;
    assert_eq!(r.flattening, litho::Flattening::Conformal);
    assert!(lampshade::mesh::topology::edge_report(&out.mesh).is_closed_manifold());
    assert_eq!(r.euler_characteristic, 0, "a closed genus-1 shell");
    assert_eq!(r.self_intersections, Some(0));
    assert!(r.distortion.sigma_ratio.median < 1.05, "{:?}", r.distortion.sigma_ratio);
    assert!(r.wall_error.worst_relative <= r.wall_error.bound_relative, "{:?}", r.wall_error);
    // The grid follows the conformal rectangle.
    assert_eq!(r.flat_size_mm, out.flat_size);
    assert_eq!(r.grid.cols, (r.flat_size_mm[0] / 1.5).round() as usize);
}

#[test]
fn a_dense_cad_vase_is_flattened_conformally_through_a_regular_grid() {
    // Past FLATTEN_MAX_FACES, like a CAD export: rings much closer than segments (0.3 vs 1.3 mm).
    let profile: Vec<(f64, f64)> = (0..330)
        .map(|i| {
            let h = 100.0 * i as f64 / 329.0;
            (45.0 + 17.0 * (std::f64::consts::PI * h / 100.0).sin(), h)
        })
        .collect();
    let m = shapes::revolve(&profile, 300, 1);
    assert!(m.face_count() > litho::FLATTEN_MAX_FACES);
    let pixels = (0..128 * 96).map(|k| ((k % 128) * 2) as f32 / 255.0).collect();
    let img = litho::image::GrayImage { width: 128, height: 96, pixels };
    let run = |flatten| {
        let params = litho::Params { spacing_mm: Some(1.0), flatten, ..Default::default() };
        litho::generate(&m, &img, &params).unwrap().report
    };
    let (paper, conf) = (run(litho::Flattening::Paper), run(litho::Flattening::Conformal));
    let (p, c) = (paper.distortion.sigma_ratio.median, conf.distortion.sigma_ratio.median);
    eprintln!("dense CAD vase σ1/σ2 median: paper {p:.3}, conformal {c:.3}");
    assert!(c < 1.05 && c - 1.0 < (p - 1.0) / 3.0, "paper {p}, conformal {c}");
    assert!(conf.faces_flattened < litho::FLATTEN_MAX_FACES, "{}", conf.faces_flattened);
    assert_eq!(conf.euler_characteristic, 0);
    assert_eq!(conf.self_intersections, Some(0));
}
