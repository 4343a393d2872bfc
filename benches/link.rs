//! Printer link benchmark (issue 4).
//!
//! 1. Typical layer size: goo-RLE of a lampshade ring on a 12K display (11520×5120, 19 µm),
//!    estimated with this bench's own small goo-RLE encoder on synthetic anti-aliased rings.
//! 2. Link efficiency: mask bytes per second over the line rate at an emulated 115200 and
//!    921600 baud (the mock throttles what it reads; its printer runs instantly).
//! 3. Lead: a 3000-layer 12K job at the printer's real speed, simulated with the time scale s
//!    (motion and exposure × s, line rate ÷ s, so every ratio is the real one). Reports how many
//!    layers (and printer seconds) the host keeps ahead of the exposing layer and whether the
//!    printer ever waited for data.
//!
//! Run: `CARGO_TARGET_DIR=/work/bench-target cargo bench --bench link`
//! (`LINK_BENCH_LAYERS=300` shortens part 3, `LINK_BENCH_SCALE` sets s, default 0.005: at a smaller
//! s, scheduling jitter on a loaded machine (milliseconds) becomes many printer-seconds).

use lampshade::printer::host::{
    control_channel, ConnectOptions, PrintEvent, PrintOutcome, PrintSession, Start,
};
use lampshade::printer::job::PrintLayer;
use lampshade::printer::mock::{MockOptions, MockPrinter};
use std::time::Instant;

const W: usize = 11520;
const H: usize = 5120;
const PITCH_MM: f64 = 0.019;

/// Append one goo run (value, length) to `out`, using diff chunks for small steps.
fn goo_run(out: &mut Vec<u8>, prev: &mut u8, v: u8, mut len: u32) {
    let d = v as i32 - *prev as i32;
    if v != 0 && v != 255 && d != 0 && d.abs() <= 15 && len <= 255 {
        let sign = if d > 0 { 0x00 } else { 0x20 };
        if len == 1 {
            out.push(0x80 | sign | d.unsigned_abs() as u8);
        } else {
            out.extend_from_slice(&[0x90 | sign | d.unsigned_abs() as u8, len as u8]);
        }
        *prev = v;
        return;
    }
    while len > 0 {
        let l = len.min((1 << 28) - 1);
        len -= l;
        let tag = match v {
            0 => 0x00,
            255 => 0xC0,
            _ => 0x40,
        };
        let low = (l & 0xF) as u8;
        let hi = l >> 4;
        let (nb, code) = match hi {
            0 => (0, 0x00),
            h if h < 1 << 8 => (1, 0x10),
            h if h < 1 << 16 => (2, 0x20),
            _ => (3, 0x30),
        };
        out.push(tag | code | low);
        if tag == 0x40 {
            out.push(v);
        }
        for i in (0..nb).rev() {
            out.push((hi >> (8 * i)) as u8);
        }
    }
    *prev = v;
}

/// A goo-RLE layer of an anti-aliased ring whose outer radius carries a lithophane relief.
fn ring_layer(r_in_mm: f64, wall_min_mm: f64, wall_max_mm: f64, phase: f64) -> Vec<u8> {
    let (cx, cy) = (W as f64 / 2.0, H as f64 / 2.0);
    let r_in = r_in_mm / PITCH_MM;
    let relief = |a: f64| {
        // A photo's worth of variation around the ring: several frequencies.
        let t = 0.5
            + 0.25 * (7.0 * a + phase).sin()
            + 0.15 * (23.0 * a + 2.0 * phase).sin()
            + 0.1 * (61.0 * a).sin();
        (wall_min_mm + (wall_max_mm - wall_min_mm) * t.clamp(0.0, 1.0)) / PITCH_MM
    };
    let mut out = vec![0x55];
    let (mut run_v, mut run_len, mut prev) = (0u8, 0u32, 0u8);
    let r_max = r_in + wall_max_mm / PITCH_MM + 2.0;
    for y in 0..H {
        let dy = y as f64 + 0.5 - cy;
        let (x0, x1) = if dy.abs() < r_max {
            let half = (r_max * r_max - dy * dy).sqrt();
            (((cx - half).floor().max(0.0)) as usize, ((cx + half).ceil() as usize).min(W))
        } else {
            (W, W)
        };
        let mut push = |v: u8, n: u32| {
            if v == run_v {
                run_len += n;
            } else {
                if run_len > 0 {
                    goo_run(&mut out, &mut prev, run_v, run_len);
                }
                run_v = v;
                run_len = n;
            }
        };
        push(0, x0 as u32);
        // Inside the hole every pixel is 0: skip it.
        let hole = if dy.abs() < r_in - 1.0 { (r_in - 1.0).powi(2) - dy * dy } else { -1.0 };
        let (h0, h1) = if hole > 0.0 {
            let h = hole.sqrt();
            ((cx - h).ceil() as usize, (cx + h).floor() as usize)
        } else {
            (x1, x1)
        };
        let mut x = x0;
        while x < x1 {
            if x == h0 && h1 > h0 {
                push(0, (h1 - h0) as u32);
                x = h1;
                continue;
            }
            let dx = x as f64 + 0.5 - cx;
            let d = (dx * dx + dy * dy).sqrt();
            let r_out = r_in + relief(dy.atan2(dx));
            // Pixel coverage of the annulus, one-pixel linear ramps at both edges.
            let c = ((r_out - d + 0.5).clamp(0.0, 1.0) - (r_in - d + 0.5).clamp(0.0, 1.0)).max(0.0);
            push((c * 255.0).round() as u8, 1);
            x += 1;
        }
        push(0, (W - x1) as u32);
    }
    goo_run(&mut out, &mut prev, run_v, run_len);
    let sum = out[1..].iter().fold(0u8, |a, &b| a.wrapping_add(b));
    out.push(!sum);
    out
}

fn layer(index: u32, mask: Vec<u8>) -> PrintLayer {
    PrintLayer {
        index,
        z_mm: 0.05 * (index + 1) as f32,
        exposure_s: 2.5,
        light_off_delay_s: 0.5,
        lift_mm: 6.0,
        lift_speed_mm_min: 60.0,
        retract_speed_mm_min: 180.0,
        pwm: 255,
        mask,
    }
}

struct Run {
    secs: f64,
    bytes: u64,
    outcome: PrintOutcome,
    stats: lampshade::printer::mock::MockStats,
    mean_ahead_host: f64,
}

fn run(job: Vec<PrintLayer>, baud_limit: u32, host_baud: u32, time_scale: f64) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let mut o = MockOptions::new(dir.path().join("printer0"));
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
    // 1. Typical layer sizes.
    println!("== typical lampshade layer at 12K (11520x5120, 19 µm), goo-RLE, estimated ==");
    let t = Instant::now();
    let rings: Vec<Vec<u8>> =
        [(40.0, 0.8, 3.0, 0.0), (44.0, 0.8, 3.0, 1.0), (36.0, 0.8, 3.0, 2.0), (42.0, 0.6, 2.4, 3.0)]
            .iter()
            .map(|&(r, a, b, p)| ring_layer(r, a, b, p))
            .collect();
    for (i, r) in rings.iter().enumerate() {
        println!("ring {i}: {:.1} KB", r.len() as f64 / 1e3);
    }
    let mean = rings.iter().map(|r| r.len()).sum::<usize>() as f64 / rings.len() as f64;
    println!("mean {:.1} KB per layer ({:.1} s to encode 4)", mean / 1e3, t.elapsed().as_secs_f64());

    // 2. Link efficiency; the printer runs instantly so the line is the bottleneck.
    println!("\n== link efficiency (mask bytes/s over baud/10) ==");
    for (baud, layers) in [(115200u32, 3u32), (921600, 16)] {
        let job: Vec<_> = (0..layers).map(|i| layer(i, rings[i as usize % rings.len()].clone())).collect();
        let r = run(job, baud, baud, 0.0);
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

    // 3. Lead on a 3000-layer job at the printer's real speed (simulated).
    let n: u32 = std::env::var("LINK_BENCH_LAYERS").ok().and_then(|v| v.parse().ok()).unwrap_or(3000);
    let s: f64 = std::env::var("LINK_BENCH_SCALE").ok().and_then(|v| v.parse().ok()).unwrap_or(0.005);
    let layer_s = 0.5 + 2.5 + 6.0 + 2.0;
    println!("\n== lead: {n} layers, {layer_s} s per layer at real speed, simulated with time scale {s} ==");
    for (baud, n) in [(921600u32, n), (115200, n.min(300))] {
        let job: Vec<_> = (0..n).map(|i| layer(i, rings[i as usize % rings.len()].clone())).collect();
        let r = run(job, (baud as f64 / s) as u32, baud, s);
        let st = &r.stats;
        let mean_ahead = st.sum_ahead as f64 / st.layers_executed.max(1) as f64;
        println!(
            "{baud:>7} baud, {n} layers: {:?} in {:.1} s wall ({:.1} h printer time); layers stored ahead at each layer start: mean {:.2}, max {} (= {:.0} s of printing); host-side mean {:.2}; printer waited for data {} times, {:.1} printer-s in all, longest {:.1} printer-s",
            r.outcome,
            r.secs,
            r.secs / s / 3600.0,
            mean_ahead,
            st.max_ahead,
            mean_ahead * layer_s,
            r.mean_ahead_host,
            st.starved,
            st.starved_s,
            st.starved_max_s
        );
    }
}
