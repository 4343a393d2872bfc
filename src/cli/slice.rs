//! `lampshade slice`: a closed mesh becomes a job file in the printer's format (and optionally layer PNGs and a report).

use anyhow::Context;
use lampshade::slice::format::png::write_layer_png;
use lampshade::slice::pipeline::{slice_file, SliceFile};
use lampshade::slice::profile::DEFAULT_MATERIAL;
use lampshade::slice::{SliceError, SliceOptions};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `lampshade slice`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Closed mesh to slice (STL, OBJ or PLY); the axis through its hole (y, z or x) goes along the printer's z.
    #[arg(long)]
    pub mesh: PathBuf,
    /// Printer profile key (see `lampshade printers`).
    #[arg(long)]
    pub printer: String,
    /// Material key.
    #[arg(long, default_value = DEFAULT_MATERIAL)]
    pub material: String,
    /// The job file to write; its extension must be the printer's format (`.goo`, `.ctb`, …).
    #[arg(long)]
    pub out: PathBuf,
    /// Layer height in mm (default: the material's).
    #[arg(long)]
    pub layer_height: Option<f64>,
    /// Anti-aliasing steps per edge pixel, 1 (none) to 16.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u8).range(1..=16))]
    pub aa: u8,
    /// Also write every layer as an 8-bit grey PNG into this folder.
    #[arg(long)]
    pub png_dir: Option<PathBuf>,
    /// Write a JSON report (layers, time and resin estimates, per-layer lit area, memory, seconds).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Config whose `[profiles.*]` and `[materials.*]` override and extend the built-ins.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The shade's rim that goes on the plate: `top` for a shade made with a fitting on its top rim
    /// (the spider prints first), else `bottom`.
    #[arg(long, default_value_t = lampshade::litho::fitting::Rim::Bottom)]
    pub plate_rim: lampshade::litho::fitting::Rim,
}

/// Run `lampshade slice`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let started = Instant::now();
    let profiles = super::printers::profiles_with(args.config.as_deref())?;
    let printer = profiles.printer(&args.printer)?;
    let material = profiles.material(&args.material)?;
    let h = args.layer_height.unwrap_or(material.layer_height_mm);
    let wanted = printer.format;
    match lampshade::slice::format::Format::from_path(&args.out) {
        Some(f) if f == wanted => {}
        named => anyhow::bail!(
            "{}: {} ({}) opens {wanted} files, not {}; name the output *.{}",
            args.out.display(),
            printer.name,
            args.printer,
            named.map_or_else(|| "files without a job extension".to_string(), |f| f.to_string()),
            wanted.extension()
        ),
    }

    if let Some(dir) = &args.png_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    }
    let [w, hp] = printer.resolution_px;
    let job = SliceFile {
        mesh: &args.mesh,
        printer,
        material_key: &args.material,
        material,
        opts: SliceOptions { layer_height_mm: Some(h), aa: args.aa },
        out: &args.out,
        plate: args.plate_rim,
        render: &|m, sizes| {
            lampshade::farm::pipeline::file_thumbnails(m, &lampshade::preview::Optics::default(), sizes)
        },
    };
    let run = slice_file(&job, |l| {
        if let Some(dir) = &args.png_dir {
            write_layer_png(&dir.join(format!("layer_{:05}.png", l.layer.index)), w, hp, &l.layer.mask)?;
        }
        if l.layer.index % 500 == 0 {
            tracing::debug!(layer = l.layer.index, "sliced");
        }
        Ok(())
    })
    .map_err(|e| match e {
        // Read errors name the file already.
        SliceError::Read(_) => anyhow::Error::from(e),
        e => anyhow::Error::from(e).context(args.mesh.display().to_string()),
    })?;
    if let Some(note) = run.upright {
        eprintln!("{}: {note}", args.mesh.display());
    }
    let summary = &run.summary;
    if summary.turn != lampshade::slice::PlateTurn::None {
        eprintln!(
            "{}: turned {}° about the printer's z to fit {}'s plate",
            args.mesh.display(),
            summary.turn.degrees(),
            printer.name
        );
    }
    let seconds = started.elapsed().as_secs_f64();
    let peak = peak_memory_bytes();
    tracing::info!(
        layers = summary.layers,
        print_time_s = summary.print_time_s.round(),
        resin_ml = format!("{:.1}", summary.resin_volume_mm3 / 1000.0),
        seconds = format!("{seconds:.2}"),
        "wrote {}",
        args.out.display()
    );
    if let Some(path) = &args.report {
        let report = serde_json::json!({
            "mesh": args.mesh,
            "out": args.out,
            "format": printer.file_format().to_string(),
            "printer": args.printer,
            "material": args.material,
            "layer_height_mm": h,
            "aa": args.aa,
            "layers": summary.layers,
            "size_mm": summary.size_mm,
            "turn_deg": summary.turn.degrees(),
            "print_time_s": summary.print_time_s,
            "resin_volume_mm3": summary.resin_volume_mm3,
            "resin_weight_g": summary.resin_weight_g,
            "resin_price": summary.resin_price,
            "mask_bytes": summary.mask_bytes,
            "lit_area_mm2": summary.lit_area_mm2,
            "peak_memory_bytes": peak,
            "seconds": seconds,
            "stage_seconds": run.stage_seconds,
        });
        write_atomically(path, &serde_json::to_vec_pretty(&report)?)?;
    }
    Ok(())
}

/// Peak resident memory of this process (VmHWM), bytes.
fn peak_memory_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb = s.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().trim_end_matches("kB").trim();
    kb.parse::<u64>().ok().map(|k| k * 1024)
}

/// Write `bytes` to `path` via a temporary file and a rename, so a reader never sees half a file.
fn write_atomically(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut tmp =
        tempfile::NamedTempFile::new_in(dir).with_context(|| format!("{}: cannot write", dir.display()))?;
    std::io::Write::write_all(&mut tmp, bytes)
        .with_context(|| format!("{}: cannot write", path.display()))?;
    tmp.persist(path).with_context(|| format!("{}: cannot write", path.display()))?;
    Ok(())
}
