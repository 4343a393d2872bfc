//! `lampshade mock-printer`: a mock resin printer behind a pseudo-terminal (or, `--dialect sdcp`
//! or `prusalink`, on a loopback network address).

use anyhow::Context;
use lampshade::printer::lampshade::mock::{Faults, MockModel, MockOptions, MockPrinter};
use lampshade::slice::profile::PrinterProfile;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Arguments of `lampshade mock-printer`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Where to place the symlink to the pty the host opens (e.g. /tmp/printer0); not for sdcp.
    #[arg(long)]
    pub link: Option<PathBuf>,
    /// sdcp: the TCP address of the WebSocket and upload server (e.g. 127.0.0.1:3030);
    /// prusalink: of its HTTP API (e.g. 127.0.0.1:8080).
    #[arg(long)]
    pub listen: Option<std::net::SocketAddr>,
    /// prusalink: the API key it takes (X-Api-Key).
    #[arg(long)]
    pub api_key: Option<String>,
    /// prusalink: the HTTP Digest password it takes (for --user).
    #[arg(long)]
    pub password: Option<String>,
    /// prusalink: the HTTP Digest user.
    #[arg(long, default_value = lampshade::printer::prusalink::client::DEFAULT_USER)]
    pub user: String,
    /// sdcp: answer discovery (M99999) on this UDP port, on the --listen address.
    #[arg(long)]
    pub discovery_port: Option<u16>,
    /// sdcp: the mainboard id reported.
    #[arg(long, default_value = lampshade::printer::sdcp::mock::MAINBOARD_ID)]
    pub mainboard_id: String,
    /// sdcp: append one line per upload chunk received (uuid offset length outcome).
    #[arg(long)]
    pub upload_log: Option<PathBuf>,
    /// Printer profile to pretend to be (see `lampshade printers`): resolution, pitch and Z announced.
    #[arg(long, default_value = "saturn3-ultra")]
    pub printer: String,
    /// Config whose `[profiles.*]` override and extend the built-in printer profiles.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Multiply every motion and exposure time by this (1 = real speed, 0 = instant).
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f64,
    /// Append one JSON line per executed layer (or G-code line) to this file.
    #[arg(long)]
    pub journal: Option<PathBuf>,
    /// Throttle the line to this baud rate (10 bits per byte).
    #[arg(long)]
    pub baud_limit: Option<u32>,
    /// Faults, comma-separated. lampshade: bit-error=P,drop-ack=P,busy=P,resend=P,disconnect-at=K,
    /// reboot-at=K,error-at=K,error-clear-s=S,stall-at=K,stall-s=S; chitu: disconnect-at, reboot-at,
    /// error-at; direct: disconnect-at=K,disconnect-lit=K (hang up mid-exposure),
    /// disconnect-on-light=K (hang up right after the light-on's ok),error-at=K,drop-ok=P,bit-error=P;
    /// sdcp: disconnect-at=K,reboot-at=K,error-at=K,chunk-lost=N,chunk-corrupt=N (the N-th upload chunk);
    /// chitu-network: drop=P (lost datagrams), reorder=P, resend-at=K (the K-th data datagram);
    /// sdcp-v1: disconnect-at=K,reboot-at=K,error-at=K,download-corrupt=N (the N-th download);
    /// prusalink: disconnect-at=K,reboot-at=K,error-at=K.
    #[arg(long, default_value = "")]
    pub faults: String,
    /// Plain G-code mode (for `lampshade send`): journal every executed line.
    #[arg(long)]
    pub gcode: bool,
    /// Seed for the fault generator.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Layer slots the printer holds.
    #[arg(long, default_value_t = 4)]
    pub slots: u32,
    /// Largest frame payload accepted, bytes.
    #[arg(long, default_value_t = 4096)]
    pub max_payload: u32,
    /// What the printer speaks: lampshade (the framed protocol), chitu (a ChiTu board's M-codes,
    /// printing from --storage), direct (a Marlin motion board behind a framebuffer), sdcp (an
    /// Elegoo SDCP V3 network printer on --listen), sdcp-v1 (an SDCP V1 printer answering UDP on
    /// --listen, joining the broker M66666 names), chitu-network (a networked ChiTu board on the
    /// UDP address --listen, keeping files in --storage), prusalink (a Prusa SL1/SL1S's PrusaLink API
    /// on --listen; give it --printer sl1s or sl1).
    #[arg(long, default_value = "lampshade", value_parser = ["lampshade", "chitu", "chitu-network", "direct", "sdcp", "sdcp-v1", "prusalink"])]
    pub dialect: String,
    /// direct: the file-backed framebuffer read at each light-on (made when missing).
    #[arg(long)]
    pub framebuffer: Option<PathBuf>,
    /// direct: framebuffer geometry WxHxBPP, e.g. 3840x5120x24 for a 12K mono panel.
    #[arg(long)]
    pub fb_geometry: Option<String>,
    /// direct: the command that turns the UV light on.
    #[arg(long, default_value = "M106 S255")]
    pub light_on: String,
    /// direct: the command that turns the UV light off.
    #[arg(long, default_value = "M107")]
    pub light_off: String,
    /// chitu: the directory the board sees as its USB drive (re-read on SIGUSR1, the re-attach);
    /// sdcp, prusalink: where uploaded files are kept (a temporary directory when left out).
    #[arg(long)]
    pub storage: Option<PathBuf>,
    /// chitu: reproduce known firmware: bytes-remaining (M4000 counts down), broken-m4000, or
    /// idle-at-end (idle the instant the last layer ends).
    #[arg(long)]
    pub firmware_quirk: Option<String>,
    /// chitu, direct: append every line the board receives to this file; prusalink: one line per
    /// request answered (METHOD /path STATUS).
    #[arg(long)]
    pub command_log: Option<PathBuf>,
}

/// Run `lampshade mock-printer` until SIGINT or SIGTERM.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.dialect == "sdcp" || args.dialect == "sdcp-v1" {
        return run_sdcp(args);
    }
    if args.dialect == "chitu-network" {
        return run_chitu_network(args);
    }
    if args.dialect == "prusalink" {
        return run_prusalink(args);
    }
    let Some(link) = args.link.clone() else {
        anyhow::bail!("--dialect {} needs --link PATH (where the pty's symlink goes)", args.dialect);
    };
    if args.dialect == "chitu" {
        return run_chitu(args, link);
    }
    let profiles = super::printers::profiles_with(args.config.as_deref())?;
    let model = mock_model(&args.printer, profiles.printer(&args.printer)?);
    if args.dialect == "direct" {
        return run_direct(args, link, &model);
    }
    if !(args.time_scale >= 0.0 && args.time_scale.is_finite()) {
        anyhow::bail!("--time-scale {}: must be a finite number ≥ 0", args.time_scale);
    }
    if !(1..=16384).contains(&args.max_payload) {
        anyhow::bail!("--max-payload {}: must lie in 1..=16384", args.max_payload);
    }
    if args.slots == 0 {
        anyhow::bail!("--slots 0: the printer needs at least one layer slot");
    }
    let faults = Faults::parse(&args.faults).map_err(|e| anyhow::anyhow!("--faults: {e}"))?;
    let mut o = MockOptions::new(&link);
    o.model = model.clone();
    o.time_scale = args.time_scale;
    o.journal = args.journal;
    o.baud_limit = args.baud_limit;
    o.faults = faults;
    o.gcode = args.gcode;
    o.seed = args.seed;
    o.slots = args.slots;
    o.max_payload = args.max_payload;
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    let mut m = MockPrinter::spawn(o)?;
    let target = std::fs::read_link(&link).map(|p| p.display().to_string()).unwrap_or_default();
    eprintln!(
        "mock printer {} ({}x{} px, {}x{} µm, Z {} mm) on {} → {target}",
        model.name,
        model.resolution.0,
        model.resolution.1,
        model.pitch_um.0,
        model.pitch_um.1,
        model.z_max_mm,
        link.display()
    );
    while !stop.load(Ordering::Relaxed) && m.is_running() {
        std::thread::sleep(Duration::from_millis(50));
    }
    let s = m.stats();
    m.stop();
    eprintln!(
        "mock printer stopped: {} layers executed, {} G-code lines, {} bytes in, {} bad frames, starved {} times",
        s.layers_executed, s.gcode_lines, s.bytes_in, s.frames_bad, s.starved
    );
    Ok(())
}

/// `--dialect direct`: a Marlin motion board with a file-backed framebuffer, until SIGINT or SIGTERM.
fn run_direct(args: Args, link: PathBuf, model: &MockModel) -> anyhow::Result<()> {
    use lampshade::printer::direct::framebuffer::FbGeometry;
    use lampshade::printer::direct::mock::{BoardFaults, BoardOptions, MockBoard};
    if !(args.time_scale > 0.0 && args.time_scale.is_finite()) {
        anyhow::bail!("--time-scale {}: the direct board needs a finite number > 0", args.time_scale);
    }
    let mut o = BoardOptions::new(&link);
    o.time_scale = args.time_scale;
    o.journal = args.journal;
    o.command_log = args.command_log;
    o.framebuffer = args.framebuffer;
    o.fb_geometry = args
        .fb_geometry
        .as_deref()
        .map(FbGeometry::parse)
        .transpose()
        .map_err(|e| anyhow::anyhow!("--fb-geometry: {e}"))?;
    o.panel = model.resolution;
    o.light_on = args.light_on;
    o.light_off = args.light_off;
    o.faults = BoardFaults::parse(&args.faults).map_err(|e| anyhow::anyhow!("--faults: {e}"))?;
    o.seed = args.seed;
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    let fb = o.framebuffer.as_ref().map_or("none".to_string(), |p| p.display().to_string());
    let mut b = MockBoard::spawn(o)?;
    let target = std::fs::read_link(&link).map(|p| p.display().to_string()).unwrap_or_default();
    eprintln!(
        "mock direct-drive board for {} ({}x{} px panel, framebuffer {fb}) on {} → {target}",
        model.name,
        model.resolution.0,
        model.resolution.1,
        link.display()
    );
    while !stop.load(Ordering::Relaxed) && b.is_running() {
        std::thread::sleep(Duration::from_millis(50));
    }
    let s = b.stats();
    b.stop();
    eprintln!(
        "mock board stopped: {} exposures, {} resends requested, {} oks dropped, {} hang-ups, {} changed while lit",
        s.exposures, s.resends_requested, s.oks_dropped, s.disconnects, s.changed_while_lit
    );
    Ok(())
}

/// `lampshade mock-printer --dialect chitu`: a mock ChiTu board printing from `--storage`, until
/// SIGINT or SIGTERM; SIGUSR1 re-attaches its drive (it re-reads the directory).
fn run_chitu(args: Args, link: PathBuf) -> anyhow::Result<()> {
    use lampshade::printer::chitu::mock::{ChituMock, ChituMockOptions};
    let storage = args.storage.ok_or_else(|| anyhow::anyhow!("--dialect chitu needs --storage DIR"))?;
    if !storage.is_dir() {
        anyhow::bail!("--storage {}: not a directory", storage.display());
    }
    if !(args.time_scale >= 0.0 && args.time_scale.is_finite()) {
        anyhow::bail!("--time-scale {}: must be a finite number ≥ 0", args.time_scale);
    }
    let faults = Faults::parse(&args.faults).map_err(|e| anyhow::anyhow!("--faults: {e}"))?;
    let honoured = Faults {
        disconnect_at: faults.disconnect_at,
        reboot_at: faults.reboot_at,
        error_at: faults.error_at,
        stall_s: faults.stall_s,
        ..Faults::default()
    };
    if faults != honoured {
        anyhow::bail!(
            "--faults {}: the chitu dialect knows disconnect-at, reboot-at and error-at only",
            args.faults
        );
    }
    let mut o = ChituMockOptions::new(&link, &storage);
    o.time_scale = args.time_scale;
    o.journal = args.journal;
    o.command_log = args.command_log;
    o.quirk = args.firmware_quirk.as_deref().unwrap_or("none").parse().context("--firmware-quirk")?;
    o.faults = faults;
    let stop = Arc::new(AtomicBool::new(false));
    let reattach = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGUSR1, reattach.clone())?;
    let mut m = ChituMock::spawn(o)?;
    eprintln!("mock ChiTu board on {} printing from {}", link.display(), storage.display());
    while !stop.load(Ordering::Relaxed) && m.is_running() {
        if reattach.swap(false, Ordering::Relaxed) {
            m.reattach();
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let layers = m.journal().len();
    m.stop();
    eprintln!("mock ChiTu board stopped: {layers} layers exposed");
    Ok(())
}

/// `lampshade mock-printer --dialect chitu-network`: a mock networked ChiTu board on the UDP
/// address `--listen`, keeping files in `--storage`, until SIGINT or SIGTERM.
fn run_chitu_network(args: Args) -> anyhow::Result<()> {
    use lampshade::printer::chitu_network::mock::{ChituNetMock, ChituNetMockOptions, NetFaults};
    let Some(listen) = args.listen else {
        anyhow::bail!("--dialect chitu-network needs --listen ADDR:PORT (e.g. 127.0.0.1:3000)");
    };
    let storage =
        args.storage.ok_or_else(|| anyhow::anyhow!("--dialect chitu-network needs --storage DIR"))?;
    if !storage.is_dir() {
        anyhow::bail!("--storage {}: not a directory", storage.display());
    }
    if !(args.time_scale >= 0.0 && args.time_scale.is_finite()) {
        anyhow::bail!("--time-scale {}: must be a finite number ≥ 0", args.time_scale);
    }
    let mut o = ChituNetMockOptions::new(listen, &storage);
    o.time_scale = args.time_scale;
    o.journal = args.journal;
    o.command_log = args.command_log;
    o.faults = NetFaults::parse(&args.faults).map_err(|e| anyhow::anyhow!("--faults: {e}"))?;
    o.seed = args.seed;
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    let mut m = ChituNetMock::spawn(o).with_context(|| format!("--listen {listen}"))?;
    eprintln!("mock networked ChiTu board on udp://{} keeping files in {}", m.addr(), storage.display());
    while !stop.load(Ordering::Relaxed) && m.is_running() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let layers = m.journal().len();
    m.stop();
    eprintln!("mock networked ChiTu board stopped: {layers} layers exposed");
    Ok(())
}

/// `lampshade mock-printer --dialect sdcp`: a mock SDCP V3 printer on `--listen` (and discovery on
/// `--discovery-port`), with the display of `--printer`, until SIGINT or SIGTERM; `--dialect
/// sdcp-v1`: the same printer speaking V1 on the UDP address `--listen`.
fn run_sdcp(args: Args) -> anyhow::Result<()> {
    use lampshade::printer::sdcp::mock::{SdcpFaults, SdcpMock, SdcpMockOptions};
    use lampshade::printer::sdcp::Protocol;
    let v1 = args.dialect == "sdcp-v1";
    let Some(listen) = args.listen else {
        anyhow::bail!(
            "--dialect {} needs --listen ADDR:PORT (e.g. {})",
            args.dialect,
            if v1 { "127.0.0.1:3000, UDP" } else { "127.0.0.1:3030" }
        );
    };
    if v1 && args.discovery_port.is_some() {
        anyhow::bail!("--dialect sdcp-v1 answers discovery on --listen itself: leave out --discovery-port");
    }
    if !(args.time_scale > 0.0 && args.time_scale.is_finite()) {
        anyhow::bail!("--time-scale {}: must be a finite number > 0", args.time_scale);
    }
    let profiles = super::printers::profiles_with(args.config.as_deref())?;
    let p = profiles.printer(&args.printer)?;
    // Kept until the mock stops when no --storage was given.
    let scratch;
    let storage = match &args.storage {
        Some(s) => s.clone(),
        None => {
            scratch = tempfile::tempdir()?;
            scratch.path().to_path_buf()
        }
    };
    let mut o = SdcpMockOptions::new(listen, &storage);
    o.protocol = if v1 { Protocol::V1 } else { Protocol::V3 };
    o.discovery = args.discovery_port.map(|port| std::net::SocketAddr::new(listen.ip(), port));
    o.machine_name = p.name.clone();
    o.name = format!("mock-{}", args.printer);
    o.resolution = (p.resolution_px[0], p.resolution_px[1]);
    o.mainboard_id = args.mainboard_id.clone();
    o.time_scale = args.time_scale;
    o.journal = args.journal.clone();
    o.upload_log = args.upload_log.clone();
    o.faults = SdcpFaults::parse(&args.faults).map_err(|e| anyhow::anyhow!("--faults: {e}"))?;
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    let mut m = SdcpMock::spawn(o)?;
    let face = if v1 {
        format!("udp://{} (SDCP V1)", m.addr())
    } else {
        format!(
            "ws://{}/websocket{}",
            m.addr(),
            m.discovery_addr().map_or(String::new(), |d| format!(", discovery on udp {d}"))
        )
    };
    eprintln!(
        "mock SDCP printer {} ({}x{} px, mainboard {}) on {face}, files in {}",
        p.name,
        p.resolution_px[0],
        p.resolution_px[1],
        args.mainboard_id,
        storage.display()
    );
    while !stop.load(Ordering::Relaxed) && m.is_running() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let layers = m.journal().len();
    let chunks = m.chunks().len();
    m.stop();
    eprintln!(
        "mock SDCP printer stopped: {layers} layers exposed, {chunks} {} received",
        if v1 { "downloads" } else { "upload chunks" }
    );
    Ok(())
}

/// `lampshade mock-printer --dialect prusalink`: a mock Prusa SL1/SL1S behind PrusaLink's legacy
/// API on `--listen`, with the display of `--printer`, until SIGINT or SIGTERM.
fn run_prusalink(args: Args) -> anyhow::Result<()> {
    use lampshade::printer::prusalink::mock::{PrusaLinkFaults, PrusaLinkMock, PrusaLinkMockOptions};
    use lampshade::slice::format::Format;
    let Some(listen) = args.listen else {
        anyhow::bail!("--dialect prusalink needs --listen ADDR:PORT (e.g. 127.0.0.1:8080)");
    };
    if !(args.time_scale > 0.0 && args.time_scale.is_finite()) {
        anyhow::bail!("--time-scale {}: must be a finite number > 0", args.time_scale);
    }
    let profiles = super::printers::profiles_with(args.config.as_deref())?;
    let p = profiles.printer(&args.printer)?;
    // Kept until the mock stops when no --storage was given.
    let scratch;
    let storage = match &args.storage {
        Some(s) => s.clone(),
        None => {
            scratch = tempfile::tempdir()?;
            scratch.path().to_path_buf()
        }
    };
    let mut o = PrusaLinkMockOptions::new(listen, &storage);
    o.model = if p.format == Format::Sl1 { "SL1" } else { "SL1S" }.into();
    o.resolution = (p.resolution_px[0], p.resolution_px[1]);
    o.time_scale = args.time_scale;
    o.api_key = args.api_key.clone();
    o.user = args.user.clone();
    o.password = args.password.clone();
    o.journal = args.journal.clone();
    o.request_log = args.command_log.clone();
    o.faults = PrusaLinkFaults::parse(&args.faults).map_err(|e| anyhow::anyhow!("--faults: {e}"))?;
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    let mut m = PrusaLinkMock::spawn(o)?;
    let auth = match (&args.api_key, &args.password) {
        (Some(_), Some(_)) => format!("API key or Digest user {}", args.user),
        (Some(_), None) => "API key".to_string(),
        (None, Some(_)) => format!("Digest user {}", args.user),
        (None, None) => "no authentication".to_string(),
    };
    eprintln!(
        "mock PrusaLink printer {} ({}x{} px) on http://{} ({auth}), files in {}",
        p.name,
        p.resolution_px[0],
        p.resolution_px[1],
        m.addr(),
        storage.display()
    );
    while !stop.load(Ordering::Relaxed) && m.is_running() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let layers = m.journal().len();
    let requests = m.requests().len();
    m.stop();
    eprintln!("mock PrusaLink printer stopped: {layers} layers exposed, {requests} requests answered");
    Ok(())
}

/// What the mock announces for the slicer profile `key`: the same display and Z the slicer used.
pub fn mock_model(key: &str, p: &PrinterProfile) -> MockModel {
    let [px, py] = p.pitch_mm();
    // Round to 0.001 µm so a pitch like 153.36 mm / 8520 px prints as 18, not 17.999999.
    let um = |mm: f64| ((mm * 1e6).round() / 1e3) as f32;
    MockModel {
        // The key, not the display name: the `cap:` line is space-separated.
        name: key.chars().map(|c| if c.is_ascii_graphic() { c } else { '_' }).collect(),
        resolution: (p.resolution_px[0], p.resolution_px[1]),
        pitch_um: (um(px), um(py)),
        z_max_mm: p.z_max_mm as f32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lampshade::slice::profile::Profiles;

    #[test]
    fn the_mock_announces_the_slicer_profile() {
        let p = Profiles::builtin();
        for (key, prof) in &p.printers {
            let m = mock_model(key, prof);
            assert_eq!(m.name, *key);
            assert_eq!([m.resolution.0, m.resolution.1], prof.resolution_px);
            let [px, py] = prof.pitch_mm();
            assert!((m.pitch_um.0 as f64 - px * 1e3).abs() < 1e-3, "{key}: {m:?}");
            assert!((m.pitch_um.1 as f64 - py * 1e3).abs() < 1e-3, "{key}: {m:?}");
            assert_eq!(m.z_max_mm as f64, prof.z_max_mm);
        }
        let s = mock_model("saturn3-ultra", p.printer("saturn3-ultra").unwrap());
        assert_eq!(s.pitch_um, (19.0, 24.0));
    }
}
