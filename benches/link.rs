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
//! 4. Direct drive: a 12K-like mono panel (11520×5120 panel pixels on a 3840×5120×24 file-backed
//!    framebuffer) driven by the `direct` driver against the mock Marlin board, both clocks scaled by
//!    `LINK_BENCH_DIRECT_SCALE` (default 0.2). Reports how long after the board's light-off `ok` the
//!    next mask was on the framebuffer (max and p99, real ms; the target is 50 ms) and how long the
//!    board ever waited for the host. `LINK_BENCH_ONLY=direct` runs this part alone.
//!
//! 5. ChiTu: the shell's job (part 1) written to a `.goo` and printed through `chitu-serial`
//!    against the mock ChiTu board (clock × `LINK_BENCH_CHITU_SCALE`, default 0.01; stopped after
//!    `LINK_BENCH_CHITU_LAYERS`, default 20). Reports how long the printer waited for the host:
//!    copy into the storage + verify, re-attach + `M23` + `M6030`, `M6030` to the first layer, and
//!    the `M4000` poll round trip. `LINK_BENCH_ONLY=chitu` runs parts 1 and 5 alone.
//!
//! 6. SDCP: the same job uploaded and printed through `sdcp` against the mock SDCP V3 printer on
//!    loopback (clock × `LINK_BENCH_SDCP_SCALE`, default 0.01; stopped after `LINK_BENCH_SDCP_LAYERS`,
//!    default 5). Reports the upload throughput (1 MB multipart chunks, MD5 checked by the printer)
//!    and the time from the claim (the driver's `print`) to the printer's first layer, split into
//!    upload, start and the printer's own homing. `LINK_BENCH_ONLY=sdcp` runs parts 1 and 6 alone.
//!
//! 7. Uploads (issue 30.8): a ~300 MB job (`LINK_BENCH_UPLOAD_MB`, default 300) in each network
//!    printer's own format, written by the project's writers with synthetic layers (runs of varied
//!    length, so the files do not compress to nothing; the slicer's lampshade is not ~300 MB in every
//!    format), uploaded on loopback to the mock of each: `chitu-network` (`.ctb` at 12K over UDP,
//!    0x500-byte datagrams each answered), `prusalink` (`.sl1s` at 1620×2560, one multipart POST)
//!    and `sdcp` V3 (`.goo` at 12K, 1 MB chunks, MD5). Reports the upload rate the driver measured
//!    and, from the claim (the driver's `print`), the upload's end, the printer first seen printing
//!    and its first layer finished (clock × `LINK_BENCH_UPLOAD_SCALE`, default 0.01; stopped after
//!    that layer). `LINK_BENCH_ONLY=upload` runs this part alone.
//!
//! Run: `CARGO_TARGET_DIR=/work/bench-target cargo bench --bench link`
//! (`LINK_BENCH_LAYERS=300` shortens part 3, `LINK_BENCH_SCALE` sets s, default 0.005: at a smaller
//! s, scheduling jitter on a loaded machine (milliseconds) becomes many printer-seconds).

use lampshade::job::PrintLayer;
use lampshade::printer::lampshade::mock::{MockModel, MockOptions, MockPrinter};
use lampshade::printer::lampshade::session::{
    control_channel, layer_seconds, ConnectOptions, PrintEvent, PrintOutcome, PrintSession, Start,
};
use lampshade::slice::profile::Profiles;
use lampshade::slice::{slice_mesh, SliceOptions};
#[path = "../tests/common/solids.rs"]
mod solids;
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

/// A 12K-like job: a ring whose radius grows with the layer, anti-aliased edges, 16 grey steps.
fn write_direct_job(path: &std::path::Path, layers: u32) {
    use lampshade::slice::format::goo::{GooHeader, GooWriter, LayerDef, RleEncoder};
    let (w, h) = (11520u32, 5120u32);
    let header = GooHeader {
        printer_name: "12K-like mono".into(),
        x_resolution: w as u16,
        y_resolution: h as u16,
        total_layers: layers,
        ..GooHeader::default()
    };
    let mut gw = GooWriter::create(path, header.clone()).unwrap();
    for k in 0..layers {
        let mut e = RleEncoder::new();
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let (r_out, r_in) = (2000.0 + 10.0 * k as f64, 1900.0 + 10.0 * k as f64);
        for y in 0..h {
            let dy = (y as f64 - cy).abs();
            let mut x = 0u32;
            // Per row: black, an edge ramp, white, an edge ramp, black inside, mirrored.
            let half = |r: f64| if dy < r { (r * r - dy * dy).sqrt() } else { 0.0 };
            let (o, i) = (half(r_out), half(r_in));
            let mut edges: Vec<(u32, u8, u32)> = Vec::new();
            if o > 0.0 {
                let xo0 = (cx - o) as u32;
                let xo1 = (cx + o) as u32;
                if i > 0.0 {
                    let xi0 = (cx - i) as u32;
                    let xi1 = (cx + i) as u32;
                    edges.extend([(xo0, 255, xi0), (xi1, 255, xo1)]);
                } else {
                    edges.push((xo0, 255, xo1));
                }
            }
            for (a, v, b) in edges {
                if b < a + 8 {
                    continue;
                }
                e.run(0, a - x);
                for s in 0..4u32 {
                    e.run((64 * s + 48) as u8, 1);
                }
                e.run(v, b.saturating_sub(a + 8));
                for s in 0..4u32 {
                    e.run((255 - 64 * s) as u8, 1);
                }
                x = b;
            }
            e.run(0, w - x);
        }
        let def = LayerDef {
            z_mm: 0.05 * (k + 1) as f32,
            exposure_s: 2.5,
            off_time_s: 0.5,
            lift_mm: 5.0,
            lift_speed: 180.0,
            retract_mm: 5.0,
            retract_speed: 240.0,
            pwm: 255,
            ..LayerDef::default()
        };
        gw.write_layer(&def, &e.finish()).unwrap();
    }
    gw.finish(header).unwrap();
}

/// Part 4: direct drive on a 12K-like framebuffer.
fn bench_direct() {
    use lampshade::printer::direct::framebuffer::FbGeometry;
    use lampshade::printer::direct::mock::{BoardOptions, MockBoard};
    use lampshade::printer::direct::DirectDriver;
    use lampshade::printer::driver::{
        control_channel, CancellationToken, DriverKind, DriverSpec, JobFile, PrinterDriver, Start,
    };
    let layers: u32 =
        std::env::var("LINK_BENCH_DIRECT_LAYERS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let scale: f64 =
        std::env::var("LINK_BENCH_DIRECT_SCALE").ok().and_then(|v| v.parse().ok()).unwrap_or(0.2);
    println!(
        "== direct drive: {layers} layers, 11520x5120 mono panel on a 3840x5120x24 file framebuffer, clocks × {scale} (load {}) ==",
        load()
    );
    let dir = tempfile::tempdir().unwrap();
    let job_path = dir.path().join("ring.goo");
    let t = Instant::now();
    write_direct_job(&job_path, layers);
    println!(
        "job written in {:.1} s ({:.1} MB)",
        t.elapsed().as_secs_f64(),
        std::fs::metadata(&job_path).unwrap().len() as f64 / 1e6
    );
    let fb = dir.path().join("fb0");
    let geometry = "3840x5120x24";
    let mut o = BoardOptions::new(dir.path().join("board0"));
    o.time_scale = scale;
    o.framebuffer = Some(fb.clone());
    o.fb_geometry = Some(FbGeometry::parse(geometry).unwrap());
    o.panel = (11520, 5120);
    let board = MockBoard::spawn(o).unwrap();
    let mut spec = DriverSpec::new("bench-12k", DriverKind::Direct, board.link());
    spec.framebuffer = Some(fb);
    spec.fb_geometry = Some(geometry.into());
    spec.time_scale = scale;
    let job = JobFile::open("bench", &job_path).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let t = Instant::now();
    let (outcome, timings) = rt.block_on(async {
        let mut d = DirectDriver::new(spec);
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        let (_c, crx) = control_channel();
        let out = d.print(&job, Start::Beginning, tx, crx, CancellationToken::new()).await;
        (out, d.timings())
    });
    let secs = t.elapsed().as_secs_f64();
    let st = board.stats();
    let mut ms: Vec<f64> = timings.mask_after_light_off.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    ms.sort_by(f64::total_cmp);
    let pct =
        |p: f64| ms.get(((ms.len().max(1) - 1) as f64 * p).round() as usize).copied().unwrap_or(f64::NAN);
    println!(
        "{outcome:?} in {secs:.1} s wall; {} exposures journaled, {} with the framebuffer changed while lit",
        st.exposures, st.changed_while_lit
    );
    println!(
        "next mask on the framebuffer after light-off: max {:.1} ms, p99 {:.1} ms, median {:.1} ms over {} layers (target 50 ms)",
        pct(1.0),
        pct(0.99),
        pct(0.5),
        ms.len()
    );
    println!(
        "board waited for the host: after a light-off ok at most {:.1} ms real until the next command; \
         after M400's ok at most {:.1} ms real until light-on, of which the layer's light-off delay is {:.1} ms",
        st.max_wait_after_light_off_s * scale * 1e3,
        st.max_wait_move_to_light_s * scale * 1e3,
        0.5 * scale * 1e3
    );
}

/// Percentile `p` of sorted `v` (NaN when empty).
fn percentile(v: &[f64], p: f64) -> f64 {
    v.get(((v.len().max(1) - 1) as f64 * p).round() as usize).copied().unwrap_or(f64::NAN)
}

/// Part 5: how long a ChiTu board waits for the host to start a 12K job, and the poll latency.
fn bench_chitu(job: &[PrintLayer]) {
    use lampshade::printer::chitu::mock::{ChituMock, ChituMockOptions};
    use lampshade::printer::chitu::ChituDriver;
    use lampshade::printer::driver::{DriverKind, DriverSpec, JobFile, PrinterDriver};
    let scale: f64 =
        std::env::var("LINK_BENCH_CHITU_SCALE").ok().and_then(|v| v.parse().ok()).unwrap_or(0.01);
    let stop_after: u32 =
        std::env::var("LINK_BENCH_CHITU_LAYERS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("shade-12k.goo");
    let size = write_goo_12k(&path, job);
    println!(
        "\n== chitu-serial: {} layers at 12K, {:.1} MB .goo, mock ChiTu board on a pty, clock × {scale}, stopped after {stop_after} layers (load {}) ==",
        job.len(),
        size as f64 / 1e6,
        load()
    );
    let storage = dir.path().join("usb");
    std::fs::create_dir(&storage).unwrap();
    let link = dir.path().join("chitu0");
    let mut o = ChituMockOptions::new(&link, &storage);
    o.time_scale = scale;
    let mock = ChituMock::spawn(o).unwrap();
    let flag = dir.path().join("reattach");
    let mut spec = DriverSpec::new("bench-chitu", DriverKind::ChituSerial, &link);
    spec.storage = Some(storage);
    spec.time_scale = scale;
    spec.storage_reattach = Some(format!("touch {}", flag.display()));
    let jf = JobFile::open("bench-chitu", &path).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let reattach = mock.reattach_handle();
    let (outcome, t, wall) = rt.block_on(async move {
        // The in-process stand-in for re-binding the gadget: the mock re-reads its drive.
        let watcher = tokio::spawn(async move {
            loop {
                if std::fs::remove_file(&flag).is_ok() {
                    reattach();
                }
                tokio::time::sleep(std::time::Duration::from_millis(2)).await;
            }
        });
        let mut d = ChituDriver::new(spec);
        d.check(&jf).await.unwrap();
        let (out, wall) = print_until(&mut d, &jf, stop_after).await;
        watcher.abort();
        (out, d.timings().clone(), wall)
    });
    let ms = |d: Option<std::time::Duration>| d.map_or(f64::NAN, |d| d.as_secs_f64() * 1e3);
    let copy = ms(t.copy_and_verify);
    println!(
        "{outcome:?} in {:.1} s wall; copy into the storage + verify (size, CRC-32): {copy:.0} ms ({:.0} MB/s); re-attach + M23 + M6030: {:.0} ms",
        wall.as_secs_f64(),
        size as f64 / 1e6 / (copy / 1e3),
        ms(t.select_and_start)
    );
    let first = ms(t.start_to_first_layer);
    println!(
        "M6030 ok to the first layer (the board's own homing, {:.1} printer-s in the mock): {first:.0} ms = {:.2} printer-s, seen at the host's poll interval",
        lampshade::printer::chitu::mock::HOMING_S,
        first / 1e3 / scale
    );
    let mut rt_ms: Vec<f64> = t.m4000_round_trips.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    rt_ms.sort_by(f64::total_cmp);
    println!(
        "M4000 round trip over {} polls: median {:.2} ms, p99 {:.2} ms, max {:.2} ms (a pty: no line-rate delay; a reply of ~60 B adds ~5 ms at 115200)",
        rt_ms.len(),
        percentile(&rt_ms, 0.5),
        percentile(&rt_ms, 0.99),
        percentile(&rt_ms, 1.0)
    );
}

/// The shell's job as a 12K `.goo` at `path`; its size.
fn write_goo_12k(path: &std::path::Path, job: &[PrintLayer]) -> u64 {
    use lampshade::slice::format::goo::{GooHeader, GooWriter, LayerDef};
    let header = GooHeader {
        printer_name: "saturn3-ultra".into(),
        x_resolution: 11520,
        y_resolution: 5120,
        total_layers: job.len() as u32,
        ..GooHeader::default()
    };
    let mut w = GooWriter::create(path, header.clone()).unwrap();
    for l in job {
        w.write_layer(&LayerDef::from_print(l), &l.mask).unwrap();
    }
    w.finish(header).unwrap();
    std::fs::metadata(path).unwrap().len()
}

/// Print `jf` on `d` from the beginning, stopping after `stop_after` layers, and close the driver:
/// the outcome and the wall time of the print.
async fn print_until(
    d: &mut dyn lampshade::printer::driver::PrinterDriver,
    jf: &lampshade::printer::driver::JobFile,
    stop_after: u32,
) -> (Result<lampshade::printer::driver::Outcome, lampshade::printer::driver::DriverError>, std::time::Duration)
{
    use lampshade::printer::driver::{control_channel, CancellationToken, Control, DriverEvent, Start};
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
    let (ctl, crx) = control_channel();
    let stopper = tokio::spawn(async move {
        while let Some(e) = rx.recv().await {
            if matches!(e, DriverEvent::LayerFinished(p) if p.layer >= stop_after) {
                let _ = ctl.send(Control::Stop);
            }
        }
    });
    let t0 = Instant::now();
    let out = d.print(jf, Start::Beginning, tx, crx, CancellationToken::new()).await;
    let wall = t0.elapsed();
    d.close().await;
    let _ = stopper.await;
    (out, wall)
}

fn bench_sdcp(job: &[PrintLayer]) {
    use lampshade::printer::driver::{DriverKind, DriverSpec, JobFile, PrinterDriver};
    use lampshade::printer::sdcp::mock::{SdcpMock, SdcpMockOptions, HOMING_S};
    use lampshade::printer::sdcp::SdcpDriver;
    let scale: f64 = std::env::var("LINK_BENCH_SDCP_SCALE").ok().and_then(|v| v.parse().ok()).unwrap_or(0.01);
    let stop_after: u32 =
        std::env::var("LINK_BENCH_SDCP_LAYERS").ok().and_then(|v| v.parse().ok()).unwrap_or(5);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("shade-12k.goo");
    let size = write_goo_12k(&path, job);
    println!(
        "\n== sdcp: {} layers at 12K, {:.1} MB .goo, mock SDCP V3 printer on loopback, clock × {scale}, stopped after {stop_after} layers (load {}) ==",
        job.len(),
        size as f64 / 1e6,
        load()
    );
    let mut o = SdcpMockOptions::new("127.0.0.1:0".parse().unwrap(), dir.path().join("printer-storage"));
    o.time_scale = scale;
    let mock = SdcpMock::spawn(o).unwrap();
    let mut spec = DriverSpec::new("bench-sdcp", DriverKind::Sdcp, "");
    spec.address = Some(mock.addr().to_string());
    spec.time_scale = scale;
    let jf = JobFile::open("bench-sdcp", &path).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (outcome, t, wall) = rt.block_on(async move {
        let mut d = SdcpDriver::new(spec).unwrap();
        d.check(&jf).await.unwrap();
        let (out, wall) = print_until(&mut d, &jf, stop_after).await;
        (out, d.timings().clone(), wall)
    });
    let ms = |d: Option<std::time::Duration>| d.map_or(f64::NAN, |d| d.as_secs_f64() * 1e3);
    let up = t.upload.clone().unwrap_or_default();
    println!(
        "{outcome:?} in {:.1} s wall; upload {:.1} MB in {} chunks: {:.0} ms = {:.1} MB/s ({} re-sent)",
        wall.as_secs_f64(),
        up.bytes as f64 / 1e6,
        up.requests,
        up.elapsed.as_secs_f64() * 1e3,
        up.mb_per_s(),
        up.resent + up.restarted
    );
    let first = ms(t.claim_to_first_layer);
    let start = ms(t.claim_to_start);
    println!(
        "claim to the printer's first layer: {first:.0} ms = clean-up, the host's MD5 of the file, upload, the printer's MD5 check and file list, Cmd 128 ({start:.0} ms) + the printer's homing ({HOMING_S:.1} printer-s × {scale} = {:.0} ms) and the status push",
        HOMING_S * scale * 1e3
    );
    println!("mock journal: {} layers exposed before the stop", mock.journal().len());
}

/// A synthetic job of about `target` bytes at `path` in `format` for `profile`'s display: layers of
/// 0/255 runs whose lengths vary from 1 to `2 * mean - 1` px (layer `k` shifts the pattern, so no two
/// layers are alike); its size and layer count. The layer count is found from a 3-layer probe.
fn synthetic_job(
    path: &std::path::Path,
    profile: &str,
    format: lampshade::slice::format::Format,
    mean: u32,
    target: u64,
) -> (u64, u32) {
    use lampshade::slice::format::{self, FileFormat, Format};
    let profiles = Profiles::builtin();
    let printer = profiles.printer(profile).unwrap();
    let mut material = profiles.material("standard").unwrap().clone();
    if format == Format::Sl1s {
        // Prusa's firmware exposes one bottom layer, then its faded ones.
        (material.bottom_layers, material.transition_layers) = (1, 1);
    }
    let material = &material;
    let [w, h] = printer.resolution_px;
    let layer = |k: u32| {
        let mut runs = Vec::new();
        let (mut left, mut i) = (w * h, 0u32);
        while left > 0 {
            let n = (1 + (i.wrapping_mul(2_654_435_761) ^ k.wrapping_mul(40_503)) % (2 * mean - 1)).min(left);
            runs.push((if i % 2 == 0 { 0u8 } else { 255u8 }, n));
            left -= n;
            i += 1;
        }
        PrintLayer {
            index: k,
            z_mm: 0.05 * (k + 1) as f32,
            exposure_s: if k == 0 { 2.0 } else { 1.5 },
            light_off_delay_s: 0.5,
            lift_mm: 5.0,
            lift_speed_mm_min: 180.0,
            retract_speed_mm_min: 180.0,
            pwm: 255,
            mask: format::mask_from_runs(runs),
        }
    };
    let write = |layers: u32| {
        let mut header = lampshade::slice::job_header(printer, "standard", material, 0.05, 1, None);
        header.format = FileFormat::new(format);
        header.layers = layers;
        let mut wr = format::create(path, &header).unwrap();
        for k in 0..layers {
            wr.write_layer(&layer(k)).unwrap();
        }
        let previews: Vec<image::RgbImage> =
            format.preview_sizes().iter().map(|&(pw, ph)| image::RgbImage::new(pw, ph)).collect();
        wr.finish(&header, &previews).unwrap();
        std::fs::metadata(path).unwrap().len()
    };
    let (one, three) = (write(1), write(3));
    let per_layer = ((three - one) / 2).max(1);
    let layers = (target.saturating_sub(one) / per_layer + 1).max(2) as u32;
    (write(layers), layers)
}

/// When each step of a print happened, from the claim (the driver's `print`).
#[derive(Debug, Default)]
struct Steps {
    uploaded: Option<std::time::Duration>,
    note: String,
    printing: Option<std::time::Duration>,
    first_layer: Option<std::time::Duration>,
}

/// Print `jf` on `d` until its first layer finished, then stop it; when each step came.
async fn print_first_layer(
    d: &mut dyn lampshade::printer::driver::PrinterDriver,
    jf: &lampshade::printer::driver::JobFile,
) -> (Result<lampshade::printer::driver::Outcome, lampshade::printer::driver::DriverError>, Steps) {
    use lampshade::printer::driver::{control_channel, CancellationToken, Control, DriverEvent, Start};
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
    let (ctl, crx) = control_channel();
    let t0 = tokio::time::Instant::now();
    let watch = tokio::spawn(async move {
        let mut s = Steps::default();
        while let Some(e) = rx.recv().await {
            match e {
                DriverEvent::Note(n) if n.starts_with("uploaded ") && s.uploaded.is_none() => {
                    s.uploaded = Some(t0.elapsed());
                    s.note = n;
                }
                DriverEvent::LayerStarted(0) if s.printing.is_none() => s.printing = Some(t0.elapsed()),
                DriverEvent::LayerFinished(_) if s.first_layer.is_none() => {
                    s.first_layer = Some(t0.elapsed());
                    let _ = ctl.send(Control::Stop);
                }
                _ => {}
            }
        }
        s
    });
    let out = d.print(jf, Start::Beginning, tx, crx, CancellationToken::new()).await;
    d.close().await;
    (out, watch.await.unwrap())
}

/// Part 7: upload rate and claim → first layer on each network printer's mock, a ~300 MB job each.
fn bench_uploads() {
    use lampshade::printer::driver::{DriverKind, DriverSpec, JobFile, PrinterDriver};
    use lampshade::slice::format::Format;
    let env = |k: &str, d: f64| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let scale = env("LINK_BENCH_UPLOAD_SCALE", 0.01);
    let target = (env("LINK_BENCH_UPLOAD_MB", 300.0) * 1e6) as u64;
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let ms = |d: Option<std::time::Duration>| d.map_or(f64::NAN, |d| d.as_secs_f64() * 1e3);
    let report = |what: &str, size: u64, out: &dyn std::fmt::Debug, s: &Steps, homing_s: f64| {
        println!("{what}: {out:?}; the driver's note: {}", s.note);
        let up = ms(s.uploaded);
        println!(
            "  claim → upload done {up:.0} ms ({:.1} MB/s over the claim, clean-up and checks included); → printer seen printing {:.0} ms; → first layer finished {:.0} ms (homing {homing_s:.1} printer-s × {scale} = {:.0} ms, then layer 0's time)",
            size as f64 / 1e6 / (up / 1e3),
            ms(s.printing),
            ms(s.first_layer),
            homing_s * scale * 1e3
        );
    };

    // chitu-network: a .ctb at 12K over UDP.
    {
        use lampshade::printer::chitu_network::mock::{ChituNetMock, ChituNetMockOptions, HOMING_S};
        use lampshade::printer::chitu_network::ChituNetworkDriver;
        let path = dir.path().join("job-12k.ctb");
        let t = Instant::now();
        let (size, layers) = synthetic_job(&path, "saturn3-ultra", Format::Ctb, 150, target);
        println!(
            "\n== uploads: chitu-network, {:.1} MB .ctb, {layers} synthetic 12K layers (written in {:.1} s), mock board on loopback UDP (load {}) ==",
            size as f64 / 1e6,
            t.elapsed().as_secs_f64(),
            load()
        );
        let storage = dir.path().join("chitu-sd");
        std::fs::create_dir(&storage).unwrap();
        let mut o = ChituNetMockOptions::new("127.0.0.1:0".parse().unwrap(), &storage);
        o.time_scale = scale;
        let mock = ChituNetMock::spawn(o).unwrap();
        let mut spec = DriverSpec::new("bench-chitu-net", DriverKind::ChituNetwork, "");
        spec.address = Some(mock.addr().to_string());
        spec.time_scale = scale;
        let jf = JobFile::open("bench-net", &path).unwrap();
        let (out, steps, up) = rt.block_on(async {
            let mut d = ChituNetworkDriver::new(spec);
            d.check(&jf).await.unwrap();
            let (out, steps) = print_first_layer(&mut d, &jf).await;
            (out, steps, d.last_upload().cloned())
        });
        report("chitu-network", size, &out, &steps, HOMING_S);
        if let Some(u) = up {
            println!(
                "  upload {:.1} MB in {:.1} s = {:.1} MB/s: {} datagrams, {} re-sent after a timeout, {} resends asked, {} whole uploads",
                u.bytes as f64 / 1e6,
                u.took.as_secs_f64(),
                u.bytes as f64 / 1e6 / u.took.as_secs_f64(),
                u.datagrams,
                u.timeouts,
                u.resends,
                u.attempts
            );
        }
        drop(mock);
        let _ = std::fs::remove_file(&path);
    }

    // prusalink: an .sl1s at the SL1S's 1620×2560, one multipart POST.
    {
        use lampshade::printer::prusalink::mock::{PrusaLinkMock, PrusaLinkMockOptions, HOMING_S};
        use lampshade::printer::prusalink::PrusaLinkDriver;
        let path = dir.path().join("job-sl1s.sl1s");
        let t = Instant::now();
        let (size, layers) = synthetic_job(&path, "sl1s", Format::Sl1s, 12, target);
        println!(
            "\n== uploads: prusalink, {:.1} MB .sl1s, {layers} synthetic 1620×2560 layers (written in {:.1} s), mock SL1S on loopback HTTP (load {}) ==",
            size as f64 / 1e6,
            t.elapsed().as_secs_f64(),
            load()
        );
        let key = dir.path().join("sl1s.key");
        std::fs::write(&key, "bench-key-0123456789\n").unwrap();
        let mut o =
            PrusaLinkMockOptions::new("127.0.0.1:0".parse().unwrap(), dir.path().join("sl1s-storage"));
        o.api_key = Some("bench-key-0123456789".into());
        o.time_scale = scale;
        let mock = PrusaLinkMock::spawn(o).unwrap();
        let mut spec = DriverSpec::new("bench-sl1s", DriverKind::Prusalink, "");
        spec.address = Some(mock.addr().to_string());
        spec.api_key_file = Some(key);
        spec.time_scale = scale;
        let jf = JobFile::open("bench-sl1s", &path).unwrap();
        let (out, steps) = rt.block_on(async {
            let mut d = PrusaLinkDriver::new(spec).unwrap();
            d.check(&jf).await.unwrap();
            print_first_layer(&mut d, &jf).await
        });
        report("prusalink", size, &out, &steps, HOMING_S);
        drop(mock);
        let _ = std::fs::remove_file(&path);
    }

    // sdcp V3: a .goo at 12K, 1 MB multipart chunks with the file's MD5.
    {
        use lampshade::printer::sdcp::mock::{SdcpMock, SdcpMockOptions, HOMING_S};
        use lampshade::printer::sdcp::SdcpDriver;
        let path = dir.path().join("job-12k.goo");
        let t = Instant::now();
        let (size, layers) = synthetic_job(&path, "saturn3-ultra", Format::Goo, 150, target);
        println!(
            "\n== uploads: sdcp V3, {:.1} MB .goo, {layers} synthetic 12K layers (written in {:.1} s), mock printer on loopback HTTP (load {}) ==",
            size as f64 / 1e6,
            t.elapsed().as_secs_f64(),
            load()
        );
        let mut o = SdcpMockOptions::new("127.0.0.1:0".parse().unwrap(), dir.path().join("sdcp-storage"));
        o.time_scale = scale;
        let mock = SdcpMock::spawn(o).unwrap();
        let mut spec = DriverSpec::new("bench-sdcp-up", DriverKind::Sdcp, "");
        spec.address = Some(mock.addr().to_string());
        spec.time_scale = scale;
        let jf = JobFile::open("bench-sdcp-up", &path).unwrap();
        let (out, steps, t) = rt.block_on(async {
            let mut d = SdcpDriver::new(spec).unwrap();
            d.check(&jf).await.unwrap();
            let (out, steps) = print_first_layer(&mut d, &jf).await;
            (out, steps, d.timings().clone())
        });
        report("sdcp V3", size, &out, &steps, HOMING_S);
        println!(
            "  the driver's own: claim → Cmd 128 acknowledged {:.0} ms, claim → first status with layer 0 exposing {:.0} ms",
            ms(t.claim_to_start),
            ms(t.claim_to_first_layer)
        );
        drop(mock);
    }
}

fn main() {
    println!("load average at start: {}", load());
    let only = std::env::var("LINK_BENCH_ONLY").unwrap_or_default();
    if only.is_empty() || only == "upload" {
        bench_uploads();
    }
    if only == "upload" {
        return;
    }
    if only.is_empty() || only == "direct" {
        bench_direct();
    }
    if only == "direct" {
        return;
    }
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
    if only.is_empty() || only == "chitu" {
        bench_chitu(&job);
    }
    if only.is_empty() || only == "sdcp" {
        bench_sdcp(&job);
    }
    if only == "chitu" || only == "sdcp" {
        return;
    }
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
