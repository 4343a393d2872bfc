//! `lampshade printers`.

use anyhow::Context;
use lampshade::slice::profile::{load_profiles, Profiles, DEFAULT_MATERIAL, REFUSED_PRINTERS};
use std::path::{Path, PathBuf};

/// Arguments of `lampshade printers`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Config whose `[profiles.*]` and `[materials.*]` override and extend the built-ins.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// The built-in printer profiles and materials, overridden and extended by `config`'s
/// `[profiles.*]` and `[materials.*]` (for every subcommand that takes `--config`).
pub fn profiles_with(config: Option<&Path>) -> anyhow::Result<Profiles> {
    let text = match config {
        Some(p) => Some(std::fs::read_to_string(p).with_context(|| format!("{}: cannot read", p.display()))?),
        None => None,
    };
    load_profiles(text.as_deref()).with_context(|| match config {
        Some(p) => format!("{}", p.display()),
        None => "built-in profiles".into(),
    })
}

/// Run `lampshade printers`: list printer profiles and materials.
pub fn run(args: Args) -> anyhow::Result<()> {
    let profiles = profiles_with(args.config.as_deref())?;
    println!("Printers (key, model, display, build height, pixel, orientation, job file format):");
    for (key, p) in &profiles.printers {
        let [px, py] = p.pitch_mm();
        println!(
            "  {key:<20} {:<30} {:>5} × {:<5} px  {:>7.2} × {:<7.2} mm  z {:>5.1} mm  pixel {:.1} × {:.1} µm  {:<25}  {}",
            p.name,
            p.resolution_px[0],
            p.resolution_px[1],
            p.display_mm[0],
            p.display_mm[1],
            p.z_max_mm,
            px * 1000.0,
            py * 1000.0,
            match (p.mirror_x, p.mirror_y) {
                (false, false) => "image not mirrored",
                (true, false) => "image mirrored in x",
                (false, true) => "image mirrored in y",
                (true, true) => "image mirrored in x and y",
            },
            p.file_format()
        );
    }
    // Known by name so that asking for one says why, never sliced for (see `lampshade slice --printer`).
    println!("Refused printers (no job file is written for them; `--printer KEY` says why and what works instead):");
    for r in REFUSED_PRINTERS {
        let panel = match (r.resolution_px, r.display_mm) {
            (Some([w, h]), Some([dx, dy])) => format!("{w:>5} × {h:<5} px  {dx:>7.2} × {dy:<7.2} mm"),
            (Some([w, h]), None) => format!("{w:>5} × {h:<5} px  {:>17}", "? mm"),
            _ => format!("{:>14}  {:>17}", "? px", "? mm"),
        };
        let z = r.z_max_mm.map_or_else(|| "z     ? mm".to_string(), |z| format!("z {z:>5.1} mm"));
        println!("  {:<20} {:<30} {panel}  {z}  refused: {}", r.key, r.name, r.needs);
    }
    println!("Drivers ([[printer]] driver = …, lampshade print --driver …):");
    for k in lampshade::printer::driver::DriverKind::ALL {
        println!("  {:<18} {}", k.as_str(), k.describe());
    }
    println!("Materials (default: {DEFAULT_MATERIAL}):");
    for (key, m) in &profiles.materials {
        println!(
            "  {key:<18} {:<28} layer {:.3} mm  exposure {:.1} s  bottom {} × {:.1} s  transition {}  \
             lift {:.1} mm @ {:.0} mm/min  retract @ {:.0} mm/min  light-off {:.1} s  PWM {}",
            m.name,
            m.layer_height_mm,
            m.exposure_s,
            m.bottom_layers,
            m.bottom_exposure_s,
            m.transition_layers,
            m.lift_mm,
            m.lift_speed_mm_min,
            m.retract_speed_mm_min,
            m.light_off_delay_s,
            m.pwm
        );
    }
    Ok(())
}
