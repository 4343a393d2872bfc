//! Printer link benchmark (issue 4).
//!
//! 1. Typical layer size: the slicer's own `.goo` layers of a 1M-face lithophane-like lampshade
//!    shell (`slice::solids::lampshade_shell`, 150 mm, 0.05 mm layers = 3000 layers) on the
//!    saturn3-ultra 12K display (11520×5120, 19×24 µm, 16-step anti-aliasing), standard resin.
//! 2. Link efficiency: mask bytes per second over the line rate at an emulated 115200 and
//!    921600 baud (the mock throttles what it reads; its printer runs instantly).
//! 3. Lead: the whole 3000-layer job, with the material's real bottom/transition/normal settings,
//!    at the printer's real speed simulated with the time scale s (motion and exposure × s, line
//!    rate ÷ s, so every ratio is the real one). Reports how many layers (and printer seconds) the
//!    host keeps ahead of the exposing layer and whether the printer ever waited for data.
//!
//! Run: `CARGO_TARGET_DIR=/work/bench-target cargo bench --bench link`
//! (`LINK_BENCH_LAYERS=300` shortens part 3, `LINK_BENCH_SCALE` sets s, default 0.005: at a smaller
//! s, scheduling jitter on a loaded machine (milliseconds) becomes many printer-seconds).

use lampshade::printer::job::PrintLayer;
use lampshade::printer::lampshade::mock::{MockModel, MockOptions, MockPrinter};
use lampshade::printer::lampshade::session::{
    control_channel, layer_seconds, ConnectOptions, PrintEvent, PrintOutcome, PrintSession, Start,
};
use lampshade::slice::profile::Profiles;
use lampshade::slice::{slice_mesh, solids, SliceOptions};
use std::time::Instant;

/// Every layer of the lampshade shell as the slicer encodes it for the saturn3-ultra.
fn sliced_lampshade() -> Vec<PrintLayer> {
    let mesh = solids::lampshade_shell(150.0, 500, 500);
    let profiles = Profiles::builtin();
    let printer = profiles.printer("saturn3-ultra").unwrap();
    let material = profiles.material("standard").unwrap();
    let opts = SliceOptions { layer_height_mm: Some(0.05), aa: 16 };
    let mut layers = Vec::new();
    slice_mesh(&mesh, printer, material, &opts, |l| {
        layers.push(l.layer);
        Ok(())
    })
    .unwrap();
    layers
}

/// `n` layers cut from `job` starting at `from`, renumbered from 0.
fn sub_job(job: &[PrintLayer], from: usize, n: usize) -> Vec<PrintLayer> {
    job[from..from + n].iter().enumerate().map(|(i, l)| PrintLayer { index: i as u32, ..l.clone() }).collect()
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ")
}

struct Run {
    secs: f64,
    bytes: u64,
    outcome: PrintOutcome,
    stats: lampshade::printer::lampshade::mock::MockStats,
    mean_ahead_host: f64,
}

fn run(job: Vec<PrintLayer>, baud_limit: u32, host_baud: u32, time_scale: f64) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let mut o = MockOptions::new(dir.path().join("printer0"));
    // The printer the job was sliced for, as `mock-printer --printer saturn3-ultra` announces it.
    let p = Profiles::builtin().printer("saturn3-ultra").unwrap().clone();
    let [px, py] = p.pitch_mm();
    o.model = MockModel {
        name: "saturn3-ultra".into(),
        resolution: (p.resolution_px[0], p.resolution_px[1]),
        pitch_um: ((px * 1e3) as f32, (py * 1e3) as f32),
        z_max_mm: p.z_max_mm as f32,
    };
    o.time_scale = time_scale;
    o.baud_limit = Some(baud_limit);
    let m = MockPrinter::spawn(o).unwrap();
    let bytes: u64 = job.iter().map(|l| l.mask.len() as u64).sum();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (secs, outcome, ahead) = rt.block_on(async {
        let mut s = PrintSession::connect(m.link().to_str().unwrap(), host_baud, ConnectOptions::default())
            .await
            .unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_c, crx) = control_channel();
        let t = Instant::now();
        let out = s.print("bench", Box::new(job), Start::Beginning, tx, crx).await.unwrap();
        let secs = t.elapsed().as_secs_f64();
        let (mut n, mut sum) = (0u64, 0u64);
        while let Ok(e) = rx.try_recv() {
            if let PrintEvent::LayerFinished(p) = e {
                n += 1;
                sum += p.ahead as u64;
            }
        }
        (secs, out, sum as f64 / n.max(1) as f64)
    });
    Run { secs, bytes, outcome, stats: m.stats(), mean_ahead_host: ahead }
}

fn main() {
    println!("load average at start: {}", load());
    // 1. Typical layer sizes, from the slicer itself.
    println!("== lampshade layers at 12K (11520x5120, 19x24 µm, aa16), goo-RLE from slice_mesh ==");
    let t = Instant::now();
    let job = sliced_lampshade();
    let mut sizes: Vec<usize> = job.iter().map(|l| l.mask.len()).collect();
    let total: usize = sizes.iter().sum();
    sizes.sort_unstable();
    let pct = |p: f64| sizes[((sizes.len() - 1) as f64 * p).round() as usize] as f64 / 1e3;
    println!(
        "{} layers sliced in {:.1} s; mask KB per layer: mean {:.1}, min {:.1}, median {:.1}, p95 {:.1}, max {:.1}; {:.1} MB in all",
        job.len(),
        t.elapsed().as_secs_f64(),
        total as f64 / job.len() as f64 / 1e3,
        pct(0.0),
        pct(0.5),
        pct(0.95),
        pct(1.0),
        total as f64 / 1e6
    );
    let normal = &job[job.len() / 2];
    println!(
        "a normal layer: {:.1} s at the printer ({} s exposure), {:.1} KB → needs {:.1} KB/s; 115200 baud carries 11.5 KB/s",
        layer_seconds(normal),
        normal.exposure_s,
        normal.mask.len() as f64 / 1e3,
        normal.mask.len() as f64 / layer_seconds(normal) / 1e3
    );

    // 2. Link efficiency; the printer runs instantly so the line is the bottleneck.
    println!("\n== link efficiency (mask bytes/s over baud/10), layers from the middle of the shell ==");
    for (baud, layers) in [(115200u32, 3usize), (921600, 16)] {
        let part = sub_job(&job, job.len() / 2, layers);
        let r = run(part, baud, baud, 0.0);
        let line = baud as f64 / 10.0;
        let eff = r.bytes as f64 / r.secs / line;
        println!(
            "{baud:>7} baud: {:.0} KB in {:.2} s = {:.2} KB/s of {:.2} KB/s line → {:.1} % ({:?})",
            r.bytes as f64 / 1e3,
            r.secs,
            r.bytes as f64 / r.secs / 1e3,
            line / 1e3,
            100.0 * eff,
            r.outcome
        );
    }

    // 3. Lead on the whole job at the printer's real speed (simulated).
    let n: usize = std::env::var("LINK_BENCH_LAYERS").ok().and_then(|v| v.parse().ok()).unwrap_or(job.len());
    let n = n.min(job.len());
    let s: f64 = std::env::var("LINK_BENCH_SCALE").ok().and_then(|v| v.parse().ok()).unwrap_or(0.005);
    println!(
        "\n== lead: the shell's layers at real speed, simulated with time scale {s} (load {}) ==",
        load()
    );
    for (baud, n) in [(921600u32, n), (115200, n.min(300))] {
        let part = sub_job(&job, 0, n);
        let printer_s: f64 = part.iter().map(layer_seconds).sum();
        let r = run(part, (baud as f64 / s) as u32, baud, s);
        let st = &r.stats;
        let mean_ahead = st.sum_ahead as f64 / st.layers_executed.max(1) as f64;
        println!(
            "{baud:>7} baud, {n} layers: {:?} in {:.1} s wall ({:.2} h printer time, {:.2} h nominal); layers stored ahead at each layer start: mean {:.2}, max {} (≈ {:.0} s of printing); host-side mean {:.2}; printer waited for data {} times, {:.1} printer-s in all, longest {:.1} printer-s",
            r.outcome,
            r.secs,
            r.secs / s / 3600.0,
            printer_s / 3600.0,
            mean_ahead,
            st.max_ahead,
            mean_ahead * printer_s / n as f64,
            r.mean_ahead_host,
            st.starved,
            st.starved_s,
            st.starved_max_s
        );
    }
    println!("load average at end: {}", load());
}
