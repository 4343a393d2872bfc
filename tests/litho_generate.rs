//! The whole pipeline on small surfaces: a closed genus-1 solid whose walls are exactly d_i apart.

use lampshade::litho::image::GrayImage;
use lampshade::litho::{self, Curve, Lithophane, Params};
use lampshade::mesh::{intersect, shapes, topology, TriMesh};

/// A smooth synthetic photo: a radial blob plus a diagonal ramp.
fn photo(w: u32, h: u32) -> GrayImage {
    let mut pixels = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f32 / w as f32 - 0.5, y as f32 / h as f32 - 0.4);
            let blob = (-(u * u + v * v) * 12.0).exp();
            pixels.push((0.6 * blob + 0.4 * (x + y) as f32 / (w + h) as f32).clamp(0.0, 1.0));
        }
    }
    GrayImage { width: w, height: h, pixels }
}

fn twisted_vase() -> TriMesh {
    let mut m = shapes::vase(45.0, 120.0, 120, 40);
    for p in &mut m.positions {
        let a = p[0].atan2(p[2]);
        let s = 1.0 + 0.08 * (5.0 * a).sin() * (p[1] / 120.0);
        p[0] *= s;
        p[2] *= s;
    }
    m
}

/// Everything issue 2 asks of the result.
fn assert_sound(surface: &TriMesh, lit: &Lithophane, params: &Params) {
    let m = &lit.mesh;
    let n = surface.vertex_count();
    let edges = topology::edge_report(m);
    assert!(edges.boundary_edges.is_empty(), "{} boundary edges", edges.boundary_edges.len());
    assert!(edges.nonmanifold_edges.is_empty() && edges.misoriented_edges.is_empty());
    assert_eq!(topology::euler_characteristic(m), 0);
    assert!(m.signed_volume() > 0.0);
    assert!(intersect::self_intersections(m, 10).is_empty(), "self-intersecting");
    assert_eq!(m.vertex_count(), 2 * n);
    // Inner wall is the input surface (no refinement needed at these sizes).
    for i in 0..n {
        let (p, q) = (m.positions[i], surface.positions[i]);
        assert!((0..3).all(|k| (p[k] - q[k]).abs() < 1e-9));
    }
    // Every outer vertex is exactly d_i from its inner vertex; seam copies agree.
    for (c, &v) in lit.inner_to_mesh.iter().enumerate() {
        let (a, b) = (m.positions[v as usize], m.positions[v as usize + n]);
        let d = ((0..3).map(|k| (b[k] - a[k]).powi(2)).sum::<f64>()).sqrt();
        assert!((d - lit.thickness[c]).abs() < 1e-6, "vertex {v}: {d} vs {}", lit.thickness[c]);
        assert!(lit.thickness[c] >= params.tmin - 1e-12 && lit.thickness[c] <= params.tmax + 1e-12);
    }
    assert_eq!(lit.report.flipped_triangles, 0);
    assert!(lit.report.warnings.iter().all(|w| !w.contains("fixed-boundary")), "{:?}", lit.report.warnings);
    assert_eq!(lit.report.self_intersections, Some(0));
}

#[test]
fn shapes_become_closed_genus_one_solids() {
    let image = photo(120, 160);
    let params = Params::default();
    for (name, s) in [
        ("cylinder", shapes::cylinder(40.0, 90.0, 96, 30)),
        ("cone", shapes::cone(50.0, 25.0, 80.0, 96, 24)),
        ("sphere zone", shapes::sphere_zone(50.0, -35.0, 40.0, 96, 30)),
        ("twisted vase", twisted_vase()),
    ] {
        let lit = litho::generate(&s, &image, &params).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_sound(&s, &lit, &params);
        let [lo, hi] = lit.report.thickness_range_mm;
        assert!(hi - lo > 0.5, "{name}: thickness barely varies ({lo}..{hi})");
    }
}

#[test]
fn beer_lambert_stays_in_range() {
    let s = shapes::cylinder(30.0, 60.0, 64, 20);
    let params = Params { curve: Curve::BeerLambert { transmission_per_mm: 0.5 }, ..Params::default() };
    let lit = litho::generate(&s, &photo(64, 64), &params).unwrap();
    assert_sound(&s, &lit, &params);
}

#[test]
fn photo_reads_right_way_round_from_the_front() {
    // Left half bright, right half dark; top quarter bright.
    let (w, h) = (200u32, 200u32);
    let mut pixels = vec![0.0f32; (w * h) as usize];
    for y in 0..h {
        for x in 0..w {
            pixels[(y * w + x) as usize] = if x < w / 2 { 1.0 } else { 0.0 };
        }
    }
    let s = shapes::cylinder(40.0, 100.0, 96, 30);
    let params = Params::default();
    let lit = litho::generate(&s, &GrayImage { width: w, height: h, pixels }, &params).unwrap();
    let m = &lit.mesh;
    let n = s.vertex_count();
    let thick = |v: usize| {
        let (a, b) = (m.positions[v], m.positions[v + n]);
        ((0..3).map(|k| (b[k] - a[k]).powi(2)).sum::<f64>()).sqrt()
    };
    let (mut left, mut right) = (0, 0);
    for v in 0..n {
        let p = s.positions[v];
        // Seen from +z, the viewer's left is −x.
        if p[2] > 20.0 && p[0] < -10.0 {
            assert!((thick(v) - params.tmin).abs() < 1e-6, "front-left vertex {v} is {} thick", thick(v));
            left += 1;
        }
        if p[2] > 20.0 && p[0] > 10.0 {
            assert!((thick(v) - params.tmax).abs() < 1e-6, "front-right vertex {v} is {} thick", thick(v));
            right += 1;
        }
    }
    assert!(left > 20 && right > 20);

    // Top bright, bottom dark: the image's top lands at the shade's top.
    let mut pixels = vec![0.0f32; (w * h) as usize];
    for y in 0..h / 2 {
        for x in 0..w {
            pixels[(y * w + x) as usize] = 1.0;
        }
    }
    let lit = litho::generate(&s, &GrayImage { width: w, height: h, pixels }, &params).unwrap();
    for (c, &v) in lit.inner_to_mesh.iter().enumerate() {
        let y = s.positions[v as usize][1];
        if y > 70.0 {
            assert!((lit.thickness[c] - params.tmin).abs() < 1e-9);
        } else if y < 30.0 {
            assert!((lit.thickness[c] - params.tmax).abs() < 1e-9);
        }
    }
}

#[test]
fn z_axis_input_is_turned_and_reported() {
    let s = shapes::cone(40.0, 30.0, 70.0, 64, 20);
    let z = TriMesh::new(s.positions.iter().map(|p| [p[0], -p[2], p[1]]).collect(), s.triangles.clone());
    let lit = litho::generate(&z, &photo(80, 80), &Params::default()).unwrap();
    assert!(
        lit.report.warnings.iter().any(|w| w.contains("rotated +z axis to +y")),
        "{:?}",
        lit.report.warnings
    );
    assert_sound(&z, &lit, &Params::default());
}

#[test]
fn bad_surfaces_and_settings_are_errors_not_panics() {
    let image = photo(16, 16);
    let p = Params::default();
    // Closed: a cylinder with both rims fanned shut.
    let mut closed = shapes::cylinder(10.0, 20.0, 12, 2);
    for (ring, y, flip) in [(0u32, 0.0, true), (24u32, 20.0, false)] {
        closed.positions.push([0.0, y, 0.0]);
        let c = closed.positions.len() as u32 - 1;
        for k in 0..12 {
            let (a, b) = (ring + k, ring + (k + 1) % 12);
            closed.triangles.push(if flip { [b, a, c] } else { [a, b, c] });
        }
    }
    let e = litho::generate(&closed, &image, &p).unwrap_err().to_string();
    assert!(e.contains("no boundary loop") && e.contains("open top and bottom"), "{e}");
    let mut nan = shapes::cylinder(10.0, 20.0, 12, 2);
    nan.positions[4][0] = f64::NAN;
    assert!(litho::generate(&nan, &image, &p).unwrap_err().to_string().contains("non-finite"));
    let mut tri = shapes::cylinder(10.0, 20.0, 12, 2);
    let [a, b, _] = tri.triangles[3];
    tri.positions.push([50.0, 50.0, 50.0]);
    tri.triangles.push([a, b, tri.positions.len() as u32 - 1]);
    assert!(litho::generate(&tri, &image, &p).unwrap_err().to_string().contains("more than two triangles"));
    let s = shapes::cylinder(10.0, 20.0, 12, 2);
    let bad = Params { tmin: 3.0, tmax: 2.0, ..Params::default() };
    assert!(litho::generate(&s, &image, &bad).is_err());
    let small = Params { max_triangles: 10, ..Params::default() };
    assert!(litho::generate(&s, &image, &small).unwrap_err().to_string().contains("over the limit"));
    let empty = GrayImage { width: 0, height: 0, pixels: vec![] };
    assert!(litho::generate(&s, &empty, &p).is_err());
    // Degenerate: all vertices on one point.
    let mut flat = shapes::cylinder(10.0, 20.0, 12, 2);
    for q in &mut flat.positions {
        *q = [1.0, 1.0, 1.0];
    }
    assert!(litho::generate(&flat, &image, &p).is_err());
}
