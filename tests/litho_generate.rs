//! The whole pipeline on small surfaces: a closed genus-1 solid whose walls are exactly d_i apart.

use lampshade::litho::image::GrayImage;
use lampshade::litho::{self, Curve, Lithophane, Params};
use lampshade::mesh::{intersect, shapes, topology, TriMesh};

#[path = "geometry/mod.rs"]
mod geometry;
use geometry::max_distance_to;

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

/// Unit normals of the inner-wall vertices (0..n of the solid), from the inner wall's faces turned
/// to face away from the axis: into the material.
fn inner_normals(m: &TriMesh, n: usize) -> Vec<[f64; 3]> {
    let mut acc = vec![[0.0f64; 3]; n];
    for t in m.triangles.iter().filter(|t| t.iter().all(|&v| (v as usize) < n)) {
        let [a, b, c] = t.map(|v| m.positions[v as usize]);
        let (u, w) = ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
        // The inner wall faces the axis; its reverse points into the wall.
        let f = [-(u[1] * w[2] - u[2] * w[1]), -(u[2] * w[0] - u[0] * w[2]), -(u[0] * w[1] - u[1] * w[0])];
        for &v in t {
            for k in 0..3 {
                acc[v as usize][k] += f[k];
            }
        }
    }
    acc.iter()
        .map(|v| {
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            v.map(|c| c / l)
        })
        .collect()
}

/// Everything issues 2 and 10 ask of the result.
fn assert_sound(surface: &TriMesh, lit: &Lithophane, params: &Params) {
    let m = &lit.mesh;
    let edges = topology::edge_report(m);
    assert!(edges.boundary_edges.is_empty(), "{} boundary edges", edges.boundary_edges.len());
    assert!(edges.nonmanifold_edges.is_empty() && edges.misoriented_edges.is_empty());
    assert_eq!(topology::euler_characteristic(m), 0);
    assert!(m.signed_volume() > 0.0);
    assert!(intersect::self_intersections(m, 10).is_empty(), "self-intersecting");
    let nw = lit.report.vertices_wall;
    assert_eq!(nw, lit.report.grid.cols * lit.report.grid.rows);
    assert_eq!(m.vertex_count(), 2 * nw);
    // The inner wall lies on the input surface.
    let off = max_distance_to(&m.positions[..nw], surface);
    assert!(off <= 0.01, "inner wall is {off} mm off the input surface");
    // Each outer vertex is its mapped thickness from its inner vertex along the inner normal.
    let normals = inner_normals(m, nw);
    let mut along = vec![f64::NAN; nw];
    for (c, &v) in lit.inner_to_mesh.iter().enumerate() {
        let v = v as usize;
        let (a, b, n) = (m.positions[v], m.positions[v + nw], normals[v]);
        along[v] = (0..3).map(|k| (b[k] - a[k]) * n[k]).sum::<f64>();
        assert!(lit.thickness[c] >= params.tmin - 1e-12 && lit.thickness[c] <= params.tmax + 1e-12);
        if lit.report.poisson_vertices == 0 {
            assert!(
                (along[v] - lit.thickness[c]).abs() <= 0.02 * lit.thickness[c],
                "vertex {v}: {} along the normal vs {}",
                along[v],
                lit.thickness[c]
            );
        }
    }
    let w = &lit.report.wall_error;
    assert!(w.samples > nw / 2 && w.unmeasured == 0, "{w:?}");
    assert!(w.worst_relative <= w.bound_relative && w.bound_relative <= 0.02, "{w:?}");
    assert_eq!(lit.report.flipped_triangles, 0);
    assert!(lit.report.warnings.iter().all(|w| !w.contains("fixed-boundary")), "{:?}", lit.report.warnings);
    assert_eq!(lit.report.self_intersections, Some(0));
}

/// A coarse grid (2 mm) keeps these tests quick; the grid's size does not change what they check.
fn unrefined() -> Params {
    Params { spacing_mm: Some(2.0), ..Params::default() }
}

#[test]
fn shapes_become_closed_genus_one_solids() {
    let image = photo(120, 160);
    let params = unrefined();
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
    let params = Params { curve: Curve::BeerLambert { transmission_per_mm: 0.5 }, ..unrefined() };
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
    let params = unrefined();
    let lit = litho::generate(&s, &GrayImage { width: w, height: h, pixels }, &params).unwrap();
    let m = &lit.mesh;
    let n = lit.report.vertices_wall;
    let thick = |v: usize| {
        let (a, b) = (m.positions[v], m.positions[v + n]);
        ((0..3).map(|k| (b[k] - a[k]).powi(2)).sum::<f64>()).sqrt()
    };
    let (mut left, mut right) = (0, 0);
    for v in 0..n {
        let p = m.positions[v];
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
    for (c, p) in lit.inner.positions.iter().enumerate() {
        let y = p[1];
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
    // Refining a sound input past the limit is refused too.
    let fine = Params { max_triangles: 1000, spacing_mm: Some(0.2), ..Params::default() };
    assert!(litho::generate(&s, &image, &fine).unwrap_err().to_string().contains("limit"));
    let empty = GrayImage { width: 0, height: 0, pixels: vec![] };
    assert!(litho::generate(&s, &empty, &p).is_err());
    // Degenerate: all vertices on one point.
    let mut flat = shapes::cylinder(10.0, 20.0, 12, 2);
    for q in &mut flat.positions {
        *q = [1.0, 1.0, 1.0];
    }
    assert!(litho::generate(&flat, &image, &p).is_err());
}

#[test]
fn coarse_cad_cylinder_is_refined_to_the_mapped_pixel_size() {
    // 200 long slivers, as CAD exports a cylinder.
    let (r, h) = (40.0, 120.0);
    let s = shapes::cylinder(r, h, 100, 1);
    let image = photo(90, 60);
    let params = Params::default();
    let lit = litho::generate(&s, &image, &params).unwrap();
    assert_sound(&s, &lit, &params);
    // About one vertex per mapped pixel (§3.2), never far finer.
    let [l, d] = lit.flat_size;
    let alpha = lit.cover.alpha;
    let mapped = (l * alpha) * (d * alpha);
    let nv = lit.report.vertices_wall as f64;
    assert!(nv >= 0.75 * mapped && nv <= 1.25 * mapped, "{nv} vertices for {mapped} mapped pixels");
    // New vertices lie on the input faces: between the polygon's inradius and its circumradius.
    let inr = r * (std::f64::consts::PI / 100.0).cos();
    for p in &lit.mesh.positions[..lit.report.vertices_wall] {
        let rr = (p[0] * p[0] + p[2] * p[2]).sqrt();
        assert!(rr >= inr - 1e-9 && rr <= r + 1e-9 && p[1] >= -1e-9 && p[1] <= h + 1e-9);
    }
}

/// `m` with its vertex ids and face order shuffled, as an exporter that keeps edit order writes.
fn shuffled(m: &TriMesh, seed: u64) -> TriMesh {
    let mut rng = fastrand::Rng::with_seed(seed);
    let mut perm: Vec<u32> = (0..m.vertex_count() as u32).collect();
    rng.shuffle(&mut perm);
    let mut positions = vec![[0.0; 3]; m.vertex_count()];
    for (old, &new) in perm.iter().enumerate() {
        positions[new as usize] = m.positions[old];
    }
    let mut triangles: Vec<[u32; 3]> = m.triangles.iter().map(|t| t.map(|v| perm[v as usize])).collect();
    rng.shuffle(&mut triangles);
    TriMesh::new(positions, triangles)
}

#[test]
fn a_surface_in_random_face_order_gives_the_same_shell_and_errors_in_its_own_ids() {
    let image = photo(120, 160);
    let params = unrefined();
    let vase = twisted_vase();
    let mixed = shuffled(&vase, 12);
    let a = litho::generate(&vase, &image, &params).unwrap();
    let b = litho::generate(&mixed, &image, &params).unwrap();
    assert_sound(&mixed, &b, &params);
    assert_eq!(b.report.vertices_in, mixed.vertex_count());
    assert_eq!((a.report.grid.cols, a.report.grid.rows), (b.report.grid.cols, b.report.grid.rows));
    let [lo, hi] = b.report.thickness_range_mm;
    assert!(hi - lo > 0.5, "thickness barely varies ({lo}..{hi})");
    // A fin on one edge makes it non-manifold; the error names that edge's vertices as the
    // shuffled file numbers them, not as the locality copy does.
    let mut finned = mixed.clone();
    let [p, q, _] = finned.triangles[777];
    finned.positions.push([0.0, 60.0, 0.0]);
    finned.triangles.push([q, p, finned.positions.len() as u32 - 1]);
    let e = litho::generate(&finned, &image, &params).unwrap_err();
    match e {
        litho::LithoError::Topology(topology::TopologyError::NonManifoldEdges { count: 1, example }) => {
            let mut got = example;
            got.sort_unstable();
            let mut want = [p, q];
            want.sort_unstable();
            assert_eq!(got, want);
        }
        other => panic!("{other}"),
    }
}
