//! `lampshade mock-printer`: a mock resin printer behind a pseudo-terminal.

use crate::printer::mock::{mock_model, Faults, MockOptions, MockPrinter, MOCK_MODELS};
use anyhow::Context;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Arguments of `lampshade mock-printer`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Where to place the symlink to the pty the host opens (e.g. /tmp/printer0).
    #[arg(long)]
    pub link: PathBuf,
    /// Printer model to announce (saturn3-ultra, mars4-ultra, photon-mono-m5s, generic-4k).
    #[arg(long, default_value = "saturn3-ultra")]
    pub printer: String,
    /// Multiply every motion and exposure time by this (1 = real speed, 0 = instant).
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f64,
    /// Append one JSON line per executed layer (or G-code line) to this file.
    #[arg(long)]
    pub journal: Option<PathBuf>,
    /// Throttle the line to this baud rate (10 bits per byte).
    #[arg(long)]
    pub baud_limit: Option<u32>,
    /// Faults: bit-error=P,drop-ack=P,busy=P,resend=P,disconnect-at=K,reboot-at=K,error-at=K.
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
}

/// Run `lampshade mock-printer` until SIGINT or SIGTERM.
pub fn run(args: Args) -> anyhow::Result<()> {
    let model = mock_model(&args.printer).with_context(|| {
        let names: Vec<_> = MOCK_MODELS.iter().map(|m| m.name).collect();
        format!("unknown printer `{}` (known: {})", args.printer, names.join(", "))
    })?;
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
    let mut o = MockOptions::new(&args.link);
    o.model = model;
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
    let target = std::fs::read_link(&args.link).map(|p| p.display().to_string()).unwrap_or_default();
    eprintln!(
        "mock printer {} ({}x{} px, {} µm) on {} → {target}",
        model.name,
        model.resolution.0,
        model.resolution.1,
        model.pitch_um,
        args.link.display()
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
