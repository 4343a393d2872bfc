//! Benchmark of `lampshade generate` from file to file: an anisotropic CAD-style vase (rings
//! 0.19 mm apart, segments about 0.73 mm, r(h) = 45 + 17 sin(πh/150) − 10 (h/150)² mm, 150 mm tall)
//! written as binary STL, and a 512 × 512 synthetic photo.
//!
//! Prints seconds per stage (read, each pipeline stage with verification, write) and peak memory
//! (VmHWM). `LAMPSHADE_BENCH_VERTICES=2000000` runs the 2M-vertex case instead (rings and segments
//! both closer by the same factor; one size per process so the peak memory is that size's own);
//! `LAMPSHADE_BENCH_FLATTEN=conformal` flattens with the angle-preserving map;
//! `LAMPSHADE_BENCH_ORDER=shuffled` writes the faces in random order, each starting at a random
//! corner, as an exporter that keeps edit order does (no ring-by-ring locality for the weld,
//! topology and simplify to lean on).
//! Target on 2 cores: ≤ 2 s read to write with verification, ≤ 1 GB peak.

mod shared;

use lampshade::litho::{generate_with, Params, Stage};
use lampshade::mesh::{io, TriMesh};
use shared::{cpu_seconds, photo};
use std::f64::consts::{PI, TAU};
use std::time::Instant;

/// The vase as a CAD revolve writes it: `rings` rings, `segments` around, quads split in two.
fn cad_vase(rings: usize, segments: usize) -> TriMesh {
    let radius = |h: f64| 45.0 + 17.0 * (PI * h / 150.0).sin() - 10.0 * (h / 150.0).powi(2);
    let mut positions = Vec::with_capacity(rings * segments);
    for i in 0..rings {
        let h = 150.0 * i as f64 / (rings - 1) as f64;
        let r = radius(h);
        for j in 0..segments {
            let a = TAU * j as f64 / segments as f64;
            positions.push([r * a.sin(), h, r * a.cos()]);
        }
    }
    let idx = |i: usize, j: usize| (i * segments + j % segments) as u32;
    let mut triangles = Vec::with_capacity(2 * (rings - 1) * segments);
    for i in 0..rings - 1 {
        for j in 0..segments {
            triangles.push([idx(i, j), idx(i, j + 1), idx(i + 1, j + 1)]);
            triangles.push([idx(i, j), idx(i + 1, j + 1), idx(i + 1, j)]);
        }
    }
    TriMesh::new(positions, triangles)
}

fn peak_memory_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn main() {
    let target: usize =
        std::env::var("LAMPSHADE_BENCH_VERTICES").ok().and_then(|s| s.parse().ok()).unwrap_or(400_000);
    // 400k vertices: 790 rings 0.19 mm apart, 507 segments (0.73 mm at the widest radius).
    let k = (target as f64 / 400_000.0).sqrt();
    let rings = (790.0 * k).round() as usize;
    let segments = target.div_ceil(rings);
    let dir = tempfile::tempdir().expect("temporary directory");
    let surface_path = dir.path().join("vase.stl");
    let out_path = dir.path().join("lampshade.stl");
    {
        let mut vase = cad_vase(rings, segments);
        let shuffled = std::env::var("LAMPSHADE_BENCH_ORDER").is_ok_and(|s| s == "shuffled");
        if shuffled {
            let mut rng = fastrand::Rng::with_seed(10);
            rng.shuffle(&mut vase.triangles);
            for t in &mut vase.triangles {
                t.rotate_left(rng.usize(0..3));
            }
        }
        io::write_stl(&surface_path, &vase).expect("write the input");
        println!(
            "input: CAD vase {} vertices, {} faces{}, rings {:.3} mm apart, {} segments ({:.3} mm at r = 62); \
             image 512 × 512",
            vase.vertex_count(),
            vase.face_count(),
            if shuffled { " in random order" } else { "" },
            150.0 / (rings - 1) as f64,
            segments,
            TAU * 62.0 / segments as f64
        );
    }
    let image = photo(512, 512);
    println!("memory before read: {:.0} MB", peak_memory_mb().unwrap_or(f64::NAN));
    // `LAMPSHADE_BENCH_FLATTEN=conformal` runs the angle-preserving map instead of the paper's.
    let flatten = std::env::var("LAMPSHADE_BENCH_FLATTEN").ok().map_or(Ok(Default::default()), |s| s.parse());
    let params = Params {
        flatten: flatten.expect("LAMPSHADE_BENCH_FLATTEN: paper or conformal"),
        ..Params::default()
    };
    let cpu0 = cpu_seconds();
    let t = Instant::now();
    let surface = io::read_mesh(&surface_path).expect("read the input");
    let read = t.elapsed().as_secs_f64();
    let mut stages: Vec<(Stage, f64)> = Vec::new();
    let lit =
        generate_with(surface, &image, &params, &mut |s| stages.push((s, cpu_seconds()))).expect("generate");
    let cpu_gen_end = cpu_seconds();
    let tw = Instant::now();
    io::write_stl(&out_path, &lit.mesh).expect("write the output");
    let write = tw.elapsed().as_secs_f64();
    let total = t.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - cpu0;
    println!("  stage      wall s   CPU s");
    println!("  {:<8} {:>7.3}", "read", read);
    for (i, s) in lit.report.stage_seconds.iter().enumerate() {
        let c0 = stages.get(i).map_or(0.0, |x| x.1);
        let c1 = stages.get(i + 1).map_or(cpu_gen_end, |x| x.1);
        println!("  {:<8} {:>7.3} {:>7.2}", s.stage, s.seconds, c1 - c0);
    }
    println!("  {:<8} {:>7.3}", "write", write);
    println!("read to write with verification: {total:.3} s wall, {cpu:.2} s CPU");
    if let Ok(l) = std::fs::read_to_string("/proc/loadavg") {
        println!("load average: {}", l.trim());
    }
    let r = &lit.report;
    println!(
        "flattened {} vertices / {} faces; grid {} × {} at {:.3} mm (pixel {:.3} mm, floor {:.2} mm)",
        r.vertices_flattened,
        r.faces_flattened,
        r.grid.cols,
        r.grid.rows,
        r.spacing_mm,
        r.pixel_mm,
        r.min_spacing_mm
    );
    println!(
        "output: {} vertices, {} faces, flat {:.1} × {:.1} mm, thickness {:.2}..{:.2} mm, χ = {}, \
         self-intersections {:?}, warnings {:?}",
        lit.mesh.vertex_count(),
        lit.mesh.face_count(),
        lit.flat_size[0],
        lit.flat_size[1],
        r.thickness_range_mm[0],
        r.thickness_range_mm[1],
        r.euler_characteristic,
        r.self_intersections,
        r.warnings
    );
    let w = &r.wall_error;
    println!(
        "wall along the inner normal, measured − target: min {:+.4}, p1 {:+.4}, p99 {:+.4}, max {:+.4} mm; \
         worst {:.3} % (bound {:.0} %), {} samples, {} unmeasured",
        w.min_mm,
        w.p1_mm,
        w.p99_mm,
        w.max_mm,
        w.worst_relative * 100.0,
        w.bound_relative * 100.0,
        w.samples,
        w.unmeasured
    );
    println!(
        "distortion: area ratio median {:.3} (p5 {:.3}, p95 {:.3}); σ1/σ2 median {:.3}, p95 {:.3}, max {:.3}",
        r.distortion.area_ratio.median,
        r.distortion.area_ratio.p5,
        r.distortion.area_ratio.p95,
        r.distortion.sigma_ratio.median,
        r.distortion.sigma_ratio.p95,
        r.distortion.sigma_ratio.max
    );
    println!("peak memory (VmHWM): {:.0} MB", peak_memory_mb().unwrap_or(f64::NAN));
}
