//! Slicing benchmark on shells like users': each shell is a binary STL run through
//! `lampshade::slice::pipeline::slice_file`, the very path of `lampshade slice` (read, stand upright,
//! check closed, slice, encode, write a real `.goo` into a temporary folder, previews), on the
//! Saturn 3 Ultra (11520 × 5120), 0.05 mm layers, 16-step anti-aliasing.
//!
//! Shells (`LAMPSHADE_BENCH_SHELLS=vase,cylinder,freeform,builtin`, default all, in that order):
//! - `vase`: the 0.9-scaled vase, r(h) = 0.9 · (45 + 17 sin(πh/150) − 10 (h/150)²) mm,
//!   150 mm tall, made a lithophane by `lampshade::litho::generate_with` with a synthetic photo at
//!   0.3 mm spacing (about 1.6M faces; 0.335 mm gave 1.25M). Target on 2 cores: ≤ 3 s wall, ≤ 300 MB peak.
//! - `cylinder`: `lampshade surface --shape cylinder` (r 50 mm, 120 mm tall), same photo and spacing.
//! - `freeform`: the twisted three-lobed band (`lampshade surface --shape freeform`), same again.
//! - `builtin`: `solids::lampshade_shell(150, 500, 500)`, the bench's former 1M-face shell.
//!
//! Formats (`LAMPSHADE_BENCH_FORMATS=goo,ctb,cbddlp,pwmx,sl1s`, default those five, one per family
//! and `.cbddlp`'s bit planes): every shell is written in each, the Saturn 3 Ultra's panel with its
//! format swapped, and each line gives its wall time against `.goo`'s (issue 29: within 1.3×).
//!
//! Generated shells are cached under `target/bench-cache/` by their parameters, so a re-run measures
//! only slicing. Peak memory is VmHWM, reset (`/proc/self/clear_refs`) before each shell.

mod shared;

use lampshade::litho::{generate_with, Params};
use lampshade::mesh::{io, shapes, TriMesh};
use lampshade::slice::format::Format;
use lampshade::slice::pipeline::{slice_file, SliceFile};
use lampshade::slice::profile::Profiles;
use lampshade::slice::SliceOptions;
#[path = "../tests/common/solids.rs"]
mod solids;
use shared::{cpu_seconds, photo};
use std::f64::consts::PI;
use std::path::{Path, PathBuf};
use std::time::Instant;

fn status_mb(field: &str) -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix(field))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Vertex spacing of the generated shells, mm: about 1.6M faces on the vase.
const SPACING_MM: f64 = 0.3;

/// `target/` of this build (the bench binary lives in `target/<profile>/deps/`).
fn target_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("bench path");
    exe.ancestors().nth(3).map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("target"))
}

/// The shell `name` as a cached STL, generating it when missing.
fn shell_stl(name: &str) -> PathBuf {
    let dir = target_dir().join("bench-cache");
    std::fs::create_dir_all(&dir).expect("cache folder");
    let key = match name {
        "builtin" => "builtin-shell-h150-r500-s500".to_string(),
        "vase" => format!("litho-vase0.9-h150-photo512-spacing{SPACING_MM}"),
        "cylinder" => format!("litho-cylinder-r50-h120-photo512-spacing{SPACING_MM}"),
        "freeform" => format!("litho-freeform-r50-h120-photo512-spacing{SPACING_MM}"),
        other => panic!("unknown shell {other}: vase, cylinder, freeform or builtin"),
    };
    let path = dir.join(format!("{key}.stl"));
    if path.exists() {
        return path;
    }
    let t = Instant::now();
    let mesh = if name == "builtin" {
        solids::lampshade_shell(150.0, 500, 500)
    } else {
        let surface: TriMesh = match name {
            "vase" => {
                let profile: Vec<(f64, f64)> = (0..=150)
                    .map(|i| {
                        let h = i as f64;
                        (0.9 * (45.0 + 17.0 * (PI * h / 150.0).sin() - 10.0 * (h / 150.0).powi(2)), h)
                    })
                    .collect();
                shapes::revolve(&profile, 256, 1)
            }
            "cylinder" => shapes::cylinder(50.0, 120.0, 256, 64),
            _ => shapes::freeform(50.0, 120.0, 256, 64),
        };
        let params = Params { spacing_mm: Some(SPACING_MM), ..Params::default() };
        generate_with(&surface, &photo(512, 512), &params, &mut |_| {}).expect("generate the shell").mesh
    };
    // Written beside and renamed, so an interrupted run leaves no half shell in the cache.
    let part = dir.join(format!("{key}.stl.part"));
    io::write_stl(&part, &mesh).expect("write the shell");
    std::fs::rename(&part, &path).expect("cache the shell");
    println!(
        "  (made {name}: {} faces in {:.1} s, cached as {})",
        mesh.face_count(),
        t.elapsed().as_secs_f64(),
        path.display()
    );
    path
}

fn main() {
    let shells =
        std::env::var("LAMPSHADE_BENCH_SHELLS").unwrap_or_else(|_| "vase,cylinder,freeform,builtin".into());
    let profiles = Profiles::builtin();
    let printer = profiles.printer("saturn3-ultra").unwrap();
    let material = profiles.material("standard").unwrap();
    // Prusa's firmware exposes exactly one first layer: the .sl1 writer refuses more.
    let one_bottom = lampshade::slice::profile::Material { bottom_layers: 1, ..material.clone() };
    println!(
        "bench slice: {} at {}x{}, 0.05 mm layers, aa 16; {} rayon threads, {} cores",
        printer.name,
        printer.resolution_px[0],
        printer.resolution_px[1],
        rayon::current_num_threads(),
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    let formats: Vec<Format> = std::env::var("LAMPSHADE_BENCH_FORMATS")
        .unwrap_or_else(|_| "goo,ctb,cbddlp,pwmx,sl1s".into())
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            Format::from_path(Path::new(&format!("x.{s}"))).unwrap_or_else(|| panic!("unknown format {s}"))
        })
        .collect();
    for name in shells.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let stl = shell_stl(name);
        let mut goo_wall = None;
        for &format in &formats {
            let printer = &lampshade::slice::profile::PrinterProfile {
                format,
                format_version: None,
                ..printer.clone()
            };
            let dir = tempfile::tempdir().unwrap();
            let out = dir.path().join(format!("{name}.{}", format.extension()));
            // Peak memory per shell: reset VmHWM to the current resident size.
            let _ = std::fs::write("/proc/self/clear_refs", "5");
            let rss0 = status_mb("VmRSS:");
            let job = SliceFile {
                mesh: &stl,
                printer,
                material_key: "standard",
                material: if format.family() == lampshade::slice::format::Family::Zip {
                    &one_bottom
                } else {
                    material
                },
                opts: SliceOptions { layer_height_mm: Some(0.05), aa: 16 },
                out: &out,
                plate: lampshade::litho::fitting::Rim::Bottom,
                // As `lampshade slice` renders them.
                render: &|m, sizes| {
                    lampshade::farm::pipeline::file_thumbnails(
                        m,
                        &lampshade::preview::Optics::default(),
                        sizes,
                    )
                },
            };
            let (t, c) = (Instant::now(), cpu_seconds());
            let run = slice_file(&job, |_| Ok(())).expect("slice");
            let wall = t.elapsed().as_secs_f64();
            let cpu = cpu_seconds() - c;
            let size = std::fs::metadata(&out).unwrap().len();
            let s = &run.summary;
            if format == Format::Goo {
                goo_wall = Some(wall);
            }
            let ratio = goo_wall.map_or(String::new(), |g| format!(" ({:.2}x .goo)", wall / g));
            println!(
            "{name}: {} faces, {} layers -> {:.1} MB {format}: {wall:.2} s wall{ratio}, {cpu:.2} s CPU ({:.2} ms/layer), \
             peak RSS {:.0} MB (from {:.0} MB), resin {:.1} ml",
            run.faces,
            s.layers,
            size as f64 / 1e6,
            wall * 1000.0 / s.layers as f64,
            status_mb("VmHWM:"),
            rss0,
            s.resin_volume_mm3 / 1000.0,
        );
            let stages: Vec<String> =
                run.stage_seconds.iter().map(|st| format!("{} {:.3}", st.stage, st.seconds)).collect();
            println!("  stages (s): {}", stages.join(", "));
        }
    }
    if let Ok(l) = std::fs::read_to_string("/proc/loadavg") {
        println!("load average: {}", l.trim());
    }
}
