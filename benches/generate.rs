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
//! topology and simplify to lean on);
//! `LAMPSHADE_BENCH_SHAPE=cone` takes a Blender-style cone instead (r 60 → 30 mm over 120 mm, 1800
//! segments 0.21 mm apart at the base and 103 rings 1.18 mm apart: long thin faces the other way
//! round, 185k vertices, scaled by `LAMPSHADE_BENCH_VERTICES`);
//! `LAMPSHADE_BENCH_PHOTO=4032x3024` takes a phone-sized photo instead of 512 × 512. The photo is
//! written as a JPEG and its decoding counts in the read, as a user's file does.
//! Target on 2 cores: ≤ 2 s read to write with verification, ≤ 1 GB peak.

mod shared;

use lampshade::litho::image::load_gray;
use lampshade::litho::{generate_with, Params, Stage};
use lampshade::mesh::{io, shapes, TriMesh};
use shared::{cpu_seconds, photo};
use std::f64::consts::{PI, TAU};
use std::time::Instant;

/// A surface of revolution as CAD and Blender write it: `rings` rings over `height` mm, `segments`
/// around, radius r(h), quads split in two (the project's one ring builder, a ring per profile point).
fn revolve(rings: usize, segments: usize, height: f64, radius: impl Fn(f64) -> f64) -> TriMesh {
    let profile: Vec<(f64, f64)> = (0..rings)
        .map(|i| {
            let h = height * i as f64 / (rings - 1) as f64;
            (radius(h), h)
        })
        .collect();
    shapes::revolve(&profile, segments, 1)
}

fn peak_memory_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn main() {
    let cone = std::env::var("LAMPSHADE_BENCH_SHAPE").is_ok_and(|s| s == "cone");
    let target: usize = std::env::var("LAMPSHADE_BENCH_VERTICES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(if cone { 185_400 } else { 400_000 });
    let (w, h): (u32, u32) = std::env::var("LAMPSHADE_BENCH_PHOTO")
        .ok()
        .and_then(|s| s.split_once('x').and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?))))
        .unwrap_or((512, 512));
    let (rings, segments, height) = if cone {
        let k = (target as f64 / 185_400.0).sqrt();
        let rings = (103.0 * k).round() as usize;
        (rings, target.div_ceil(rings), 120.0)
    } else {
        // 400k vertices: 790 rings 0.19 mm apart, 507 segments (0.73 mm at the widest radius).
        let k = (target as f64 / 400_000.0).sqrt();
        let rings = (790.0 * k).round() as usize;
        (rings, target.div_ceil(rings), 150.0)
    };
    let dir = tempfile::tempdir().expect("temporary directory");
    let surface_path = dir.path().join("surface.stl");
    let photo_path = dir.path().join("photo.jpg");
    let out_path = dir.path().join("lampshade.stl");
    {
        let mut vase = if cone {
            revolve(rings, segments, height, |h| 60.0 - 30.0 * h / height)
        } else {
            revolve(rings, segments, height, |h| {
                45.0 + 17.0 * (PI * h / 150.0).sin() - 10.0 * (h / 150.0).powi(2)
            })
        };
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
            "input: {} {} vertices, {} faces{}, rings {:.3} mm apart, {} segments ({:.3} mm at r = {}); \
             JPEG {w} × {h}",
            if cone { "Blender-style cone" } else { "CAD vase" },
            vase.vertex_count(),
            vase.face_count(),
            if shuffled { " in random order" } else { "" },
            height / (rings - 1) as f64,
            segments,
            TAU * if cone { 60.0 } else { 62.0 } / segments as f64,
            if cone { 60 } else { 62 }
        );
        let p = photo(w, h);
        // In colour, as a phone writes it: the loader turns it grey (paper §3.4).
        let tint = |v: f32, k: f32| (v * k * 255.0).round() as u8;
        image::RgbImage::from_fn(w, h, |x, y| {
            let v = p.get(x, y);
            image::Rgb([tint(v, 1.0), tint(v, 0.9), tint(v, 0.8)])
        })
        .save(&photo_path)
        .expect("write the photo");
    }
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
    let image = load_gray(&photo_path, 100_000_000).expect("read the photo");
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
