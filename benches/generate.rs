//! Benchmark of `litho::generate`: a 400k-vertex vase and a 500 × 800 synthetic photo.
//!
//! Prints seconds per stage and peak memory (VmHWM). `LAMPSHADE_BENCH_VERTICES=2000000` runs the
//! 2M-vertex case instead (one size per process so the peak memory figure is that size's own).
//! Target on 2 cores: ≤ 2 s for generate at 400k vertices, ≤ 1 GB peak.

use lampshade::litho::image::GrayImage;
use lampshade::litho::{generate_with, Params, Stage};
use lampshade::mesh::shapes;
use std::time::Instant;

fn photo(w: u32, h: u32) -> GrayImage {
    let mut pixels = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f32 / w as f32 - 0.5, y as f32 / h as f32 - 0.4);
            let face = (-(u * u + v * v) * 10.0).exp();
            let stripes = 0.5 + 0.5 * ((x as f32) * 0.07).sin() * ((y as f32) * 0.05).cos();
            pixels.push((0.7 * face + 0.3 * stripes).clamp(0.0, 1.0));
        }
    }
    GrayImage { width: w, height: h, pixels }
}

fn peak_memory_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// User + system CPU seconds of this process (the machine is shared, so wall time alone misleads).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    // Fields 14 and 15 of stat (utime, stime) sit at 11 and 12 after the name; 100 ticks per second.
    let tick = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

fn main() {
    let target: usize =
        std::env::var("LAMPSHADE_BENCH_VERTICES").ok().and_then(|s| s.parse().ok()).unwrap_or(400_000);
    // Rows and columns in the shade's aspect (circumference ≈ 2 × height).
    let rows = ((target as f64 / 1.6).sqrt()).round() as usize;
    let segments = target.div_ceil(rows + 1);
    let t = Instant::now();
    let surface = shapes::vase(60.0, 200.0, segments, rows);
    let image = photo(500, 800);
    println!(
        "input: vase {} vertices, {} faces (built in {:.2} s); image 500 × 800",
        surface.vertex_count(),
        surface.face_count(),
        t.elapsed().as_secs_f64()
    );
    println!("memory before generate: {:.0} MB", peak_memory_mb().unwrap_or(f64::NAN));
    let params = Params::default();
    let cpu0 = cpu_seconds();
    let t = Instant::now();
    let mut stages: Vec<(Stage, f64)> = Vec::new();
    let lit =
        generate_with(&surface, &image, &params, &mut |s| stages.push((s, cpu_seconds()))).expect("generate");
    let total = t.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - cpu0;
    let cpu_end = cpu_seconds();
    println!("  stage      wall s   CPU s");
    for (i, s) in lit.report.stage_seconds.iter().enumerate() {
        let c0 = stages.get(i).map_or(0.0, |x| x.1);
        let c1 = stages.get(i + 1).map_or(cpu_end, |x| x.1);
        println!("  {:<8} {:>7.3} {:>7.2}", s.stage, s.seconds, c1 - c0);
    }
    let verify: f64 =
        lit.report.stage_seconds.iter().filter(|s| s.stage == "verify").map(|s| s.seconds).sum();
    println!(
        "generate total: {total:.3} s wall ({:.3} s without the self-intersection check), {cpu:.2} s CPU",
        total - verify
    );
    if let Ok(l) = std::fs::read_to_string("/proc/loadavg") {
        println!("load average: {}", l.trim());
    }
    println!(
        "refined: {} vertices, {} faces at {:.3} mm spacing",
        lit.report.vertices_refined, lit.report.faces_refined, lit.report.spacing_mm
    );
    println!(
        "output: {} vertices, {} faces, flat {:.1} × {:.1} mm, thickness {:.2}..{:.2} mm, χ = {}, \
         self-intersections {:?}, warnings {:?}",
        lit.mesh.vertex_count(),
        lit.mesh.face_count(),
        lit.flat_size[0],
        lit.flat_size[1],
        lit.report.thickness_range_mm[0],
        lit.report.thickness_range_mm[1],
        lit.report.euler_characteristic,
        lit.report.self_intersections,
        lit.report.warnings
    );
    println!(
        "distortion: area ratio median {:.3} (p5 {:.3}, p95 {:.3}); σ1/σ2 median {:.3}, p95 {:.3}, max {:.3}",
        lit.report.distortion.area_ratio.median,
        lit.report.distortion.area_ratio.p5,
        lit.report.distortion.area_ratio.p95,
        lit.report.distortion.sigma_ratio.median,
        lit.report.distortion.sigma_ratio.p95,
        lit.report.distortion.sigma_ratio.max
    );
    let t = Instant::now();
    let pairs = lampshade::mesh::intersect::self_intersections(&lit.mesh, 100).len();
    println!(
        "self-intersection check alone: {:.3} s ({pairs} pairs) on {} faces",
        t.elapsed().as_secs_f64(),
        lit.mesh.face_count()
    );
    println!("peak memory (VmHWM): {:.0} MB", peak_memory_mb().unwrap_or(f64::NAN));
}
