//! Slicing benchmark: a 1M-face lithophane-like lampshade shell, 150 mm tall, 0.05 mm layers
//! (3000 layers) on an 11520 × 5120 display with 16-step anti-aliasing.
//! Target on 2 cores: ≤ 3 s and ≤ 300 MB peak resident memory.
//!
//! Prints: mesh build time, slice time into an in-memory sink (counting bytes), slice time writing a
//! real `.goo` file, and VmHWM after each.

use lampshade::slice::format::goo::GooWriter;
use lampshade::slice::profile::Profiles;
use lampshade::slice::{goo_header, slice_mesh, solids, SliceOptions};
use std::time::Instant;

fn vm_hwm_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// CPU seconds used by the whole process so far (user + system, all threads).
fn cpu_secs() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let rest = s.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(f64::NAN);
    (tick(11) + tick(12)) / 100.0
}

fn main() {
    let t = Instant::now();
    let mesh = solids::lampshade_shell(150.0, 500, 500);
    println!(
        "bench slice: mesh {} faces, {} vertices built in {:.2} s",
        mesh.face_count(),
        mesh.vertex_count(),
        t.elapsed().as_secs_f64()
    );
    let profiles = Profiles::builtin();
    let printer = profiles.printer("saturn3-ultra").unwrap();
    let material = profiles.material("standard").unwrap();
    let opts = SliceOptions { layer_height_mm: Some(0.05), aa: 16 };
    println!("bench slice: {} rayon threads", rayon::current_num_threads());

    let (t, c) = (Instant::now(), cpu_secs());
    let mut bytes = 0u64;
    let s = slice_mesh(&mesh, printer, material, &opts, |l| {
        bytes += l.layer.mask.len() as u64;
        Ok(())
    })
    .unwrap();
    let secs = t.elapsed().as_secs_f64();
    println!(
        "bench slice: {} layers at 11520x5120 aa16 in {secs:.2} s wall, {:.2} s CPU ({:.2} ms/layer), \
         masks {:.1} MB, resin {:.1} ml, peak RSS {:.0} MB",
        s.layers,
        cpu_secs() - c,
        secs * 1000.0 / s.layers as f64,
        bytes as f64 / 1e6,
        s.resin_volume_mm3 / 1000.0,
        vm_hwm_mb()
    );

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bench.goo");
    let (t, c) = (Instant::now(), cpu_secs());
    let header = goo_header(printer, "standard", material, 0.05, 16, None);
    let mut w = GooWriter::create(&path, header).unwrap();
    let s = slice_mesh(&mesh, printer, material, &opts, |l| Ok(w.write_print_layer(&l.layer)?)).unwrap();
    w.finish(goo_header(printer, "standard", material, 0.05, 16, Some(&s))).unwrap();
    let secs = t.elapsed().as_secs_f64();
    let size = std::fs::metadata(&path).unwrap().len();
    println!(
        "bench slice: same job written to .goo in {secs:.2} s wall, {:.2} s CPU ({:.1} MB file), peak RSS {:.0} MB",
        cpu_secs() - c,
        size as f64 / 1e6,
        vm_hwm_mb()
    );
}
