//! Preview speed: render a 1.6M-face lampshade at 1600 × 1000, measure its wall, build the sheet.
//!
//! `cargo bench --bench preview` (set `PREVIEW_BENCH_SEGMENTS` / `PREVIEW_BENCH_ROWS` for other sizes).
//! Target (issue 6): one render under 2 s on 2 cores.

use lampshade::litho::image::GrayImage;
use lampshade::litho::Curve;
#[path = "../tests/common/cylinder_shell.rs"]
mod cylinder_shell;
use cylinder_shell::{cylinder_shell, image_thickness};
use lampshade::preview::flatmap::FlatRect;
use lampshade::preview::render::{render_lit, View};
use lampshade::preview::thickness::{measure_inner, measure_solid, WallProbe};
use lampshade::preview::{build_preview, file_previews, Labels, Optics, SheetInput};
use std::f64::consts::PI;
use std::time::Instant;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn main() {
    let segments = env("PREVIEW_BENCH_SEGMENTS", 1000);
    let rows = env("PREVIEW_BENCH_ROWS", 400);
    let (r, h) = (60.0, 150.0);
    let (w, hh) = (800u32, 400u32);
    let img = GrayImage {
        width: w,
        height: hh,
        pixels: (0..w * hh)
            .map(|i| {
                let (x, y) = ((i % w) as f32 / w as f32, (i / w) as f32 / hh as f32);
                0.5 + 0.4 * ((x * 25.0).sin() * (y * 9.0).cos())
            })
            .collect(),
    };
    let optics = Optics::default();
    let rect = FlatRect { size: [2.0 * PI * r, h], centre: [0.0, 0.0] };
    let d = image_thickness(&img, rect, optics, Curve::BeerLambert { transmission_per_mm: 0.5 });
    let t = Instant::now();
    let shell = cylinder_shell(r, h, segments, rows, &d);
    let mesh = &shell.mesh;
    println!(
        "bench preview: mesh {} faces, {} vertices (built in {:.2} s), {} threads",
        mesh.face_count(),
        mesh.vertex_count(),
        t.elapsed().as_secs_f64(),
        rayon::current_num_threads()
    );

    let light = vec![0.8f32; mesh.vertex_count()];
    for view in [View::Front, View::BackSeam] {
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let t = Instant::now();
            let out = render_lit(mesh, &light, view, 1600, 1000, 1);
            best = best.min(t.elapsed().as_secs_f64());
            std::hint::black_box(out);
        }
        println!("render {view:?} 1600x1000: {best:.3} s (best of 3; target < 2 s)");
    }
    let t = Instant::now();
    let out = render_lit(mesh, &light, View::Front, 1600, 1000, 2);
    println!("render Front 1600x1000 with 2x2 supersampling: {:.3} s", t.elapsed().as_secs_f64());
    std::hint::black_box(out);

    let t = Instant::now();
    let probe = WallProbe::new(mesh, 8.2);
    println!("bvh build: {:.3} s", t.elapsed().as_secs_f64());
    let t = Instant::now();
    let solid = measure_solid(&probe, mesh);
    println!("measure {} solid vertices: {:.3} s", solid.per_vertex.len(), t.elapsed().as_secs_f64());
    let t = Instant::now();
    let inner = measure_inner(&probe, &shell.inner);
    println!(
        "measure {} inner vertices: {:.3} s, range {:?}, unmeasured {:?}",
        inner.per_vertex.len(),
        t.elapsed().as_secs_f64(),
        inner.range(),
        inner.unmeasured_counts()
    );

    let labels = Labels { mesh: "bench".into(), ..Labels::default() };
    let t = Instant::now();
    let p = build_preview(&SheetInput {
        mesh,
        inner: &shell.inner,
        flat: &shell.flat,
        rect: None,
        image: Some(&img),
        controls: Default::default(),
        fitting_from: None,
        optics,
        labels: &labels,
        compare: &[],
    });
    println!(
        "whole sheet {}x{} (measure, grid {}x{}, renders, maps, score): {:.3} s; {:?}",
        p.sheet.width(),
        p.sheet.height(),
        p.grid_size[0],
        p.grid_size[1],
        t.elapsed().as_secs_f64(),
        p.fidelity
    );
    let t = Instant::now();
    let g = file_previews(mesh, &optics, lampshade::slice::format::Format::Goo.preview_sizes());
    println!(
        "goo previews (measure + 2 renders): {:.3} s, {}x{} and {}x{}",
        t.elapsed().as_secs_f64(),
        g[0].width(),
        g[0].height(),
        g[1].width(),
        g[1].height()
    );
}
