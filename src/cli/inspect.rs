//! `lampshade inspect`: what a printer would see in a job file of any format the project reads —
//! its header, its previews, every layer decoded and checked — and one layer as a PNG.

use anyhow::Context;
use lampshade::slice::format::png::write_layer_png;
use std::path::PathBuf;

/// Arguments of `lampshade inspect`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The job file (.goo, .ctb, .cbddlp, .photon, .pwmx …, .sl1, .sl1s).
    pub file: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write this layer (0-based) as an 8-bit grey PNG to --png.
    #[arg(long, requires = "png")]
    pub layer: Option<u32>,
    /// Where --layer's PNG goes.
    #[arg(long, requires = "layer")]
    pub png: Option<PathBuf>,
}

/// Run `lampshade inspect`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut r = lampshade::slice::format::open(&args.file)?;
    let h = r.header().clone();
    let previews = r.previews()?;
    // Strict: every layer is decoded and must cover exactly the display.
    let pixels = h.resolution_px[0] as u64 * h.resolution_px[1] as u64;
    let pitch = [
        h.display_mm[0] as f64 / h.resolution_px[0] as f64,
        h.display_mm[1] as f64 / h.resolution_px[1] as f64,
    ];
    let mut lit_mm2 = Vec::with_capacity(r.layer_count() as usize);
    let mut seconds = 0.0;
    for i in 0..r.layer_count() {
        let l = r.layer(i).with_context(|| args.file.display().to_string())?;
        let mut lit = 0u64;
        let covered = lampshade::slice::format::goo::decode_runs(&l.mask, |g, n| lit += g as u64 * n as u64)
            .map_err(|e| anyhow::anyhow!("{}: layer {i}: {e}", args.file.display()))?;
        if covered != pixels {
            anyhow::bail!(
                "{}: layer {i} covers {covered} pixels, the display has {pixels}",
                args.file.display()
            );
        }
        seconds += l.seconds();
        lit_mm2.push(lit as f64 / 255.0 * pitch[0] * pitch[1]);
    }
    if let (Some(k), Some(png)) = (args.layer, &args.png) {
        if k >= r.layer_count() {
            anyhow::bail!("{}: no layer {k} (the file has {})", args.file.display(), r.layer_count());
        }
        let l = r.layer(k).with_context(|| args.file.display().to_string())?;
        write_layer_png(png, h.resolution_px[0], h.resolution_px[1], &l.mask)?;
    }
    let volume_from_layers: f64 = lit_mm2.iter().sum::<f64>() * h.layer_height_mm as f64;
    if args.json {
        let v = serde_json::json!({
            "file": args.file,
            "header": h,
            "format": h.format.to_string(),
            "layers": r.layer_count(),
            "previews": previews.iter().map(|p| [p.width(), p.height()]).collect::<Vec<_>>(),
            "layer_seconds_total": seconds,
            "lit_area_mm2": lit_mm2,
            "volume_from_layers_mm3": volume_from_layers,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let s = &h.settings;
    println!("{}: {} file", args.file.display(), h.format);
    println!(
        "  printer     {} ({}x{} px, {:.2} x {:.2} mm, z {:.0} mm)",
        h.printer_name, h.resolution_px[0], h.resolution_px[1], h.display_mm[0], h.display_mm[1], h.z_max_mm
    );
    println!("  mirror      x {}, y {}", h.mirror_x, h.mirror_y);
    println!("  layers      {} at {:.3} mm, anti-aliasing {}", r.layer_count(), h.layer_height_mm, h.aa);
    println!(
        "  exposure    {:.2} s ({} bottom layers at {:.2} s, {} transition)",
        s.exposure_s, s.bottom_layers, s.bottom_exposure_s, s.transition_layers
    );
    println!("  motion      lift {:.1} mm at {:.0} mm/min (bottom {:.1} at {:.0}), retract {:.0} mm/min (bottom {:.0}), light off {:.1} s (bottom {:.1})", s.lift_mm, s.lift_speed_mm_min, s.bottom_lift_mm, s.bottom_lift_speed_mm_min, s.retract_speed_mm_min, s.bottom_retract_speed_mm_min, s.light_off_s, s.bottom_light_off_s);
    println!("  light       PWM {} (bottom {})", s.pwm, s.bottom_pwm);
    println!("  print time  {:.0} s in the header, {:.0} s from the layers", h.print_time_s, seconds);
    println!(
        "  resin       {:.2} ml in the header, {:.2} ml from the layers",
        h.volume_mm3 / 1000.0,
        volume_from_layers / 1000.0
    );
    let sizes: Vec<String> = previews.iter().map(|p| format!("{}x{}", p.width(), p.height())).collect();
    println!("  previews    {}", if sizes.is_empty() { "none".into() } else { sizes.join(", ") });
    println!("  checked     every layer decodes to {}x{} pixels", h.resolution_px[0], h.resolution_px[1]);
    Ok(())
}
