//! `lampshade generate`: an open lampshade surface and a photo become a closed, printable STL.

use anyhow::{bail, Context};
use lampshade::litho::{self, image, Curve, LithoError, Params};
use lampshade::mesh::io::{self, ReadOptions};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Grey-to-thickness curve on the command line.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum CurveArg {
    /// Eq. 3.8: thickness linear in grey.
    Linear,
    /// Light let through linear in brightness (needs --transmission-per-mm).
    BeerLambert,
}

/// Arguments of `lampshade generate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Open lampshade surface: STL (binary or ASCII), OBJ or PLY, in mm.
    #[arg(long)]
    pub surface: PathBuf,
    /// Photo: PNG, JPEG, WebP, TIFF or BMP.
    #[arg(long)]
    pub image: PathBuf,
    /// Output binary STL of the closed lithophane.
    #[arg(long)]
    pub out: PathBuf,
    /// Minimum wall thickness in mm (brightest pixel).
    #[arg(long, default_value_t = litho::DEFAULT_TMIN_MM)]
    pub tmin: f64,
    /// Maximum wall thickness in mm (darkest pixel).
    #[arg(long, default_value_t = litho::DEFAULT_TMAX_MM)]
    pub tmax: f64,
    /// Grey-to-thickness curve.
    #[arg(long, value_enum, default_value = "linear")]
    pub curve: CurveArg,
    /// Fraction of light 1 mm of the material lets through, in (0, 1) (for beer-lambert).
    #[arg(long)]
    pub transmission_per_mm: Option<f64>,
    /// Target vertex spacing in mm (default: one vertex per mapped image pixel, no closer than
    /// --min-spacing).
    #[arg(long)]
    pub spacing: Option<f64>,
    /// Floor of the vertex spacing in mm: a photo with more pixels is area-averaged down to it.
    #[arg(long, default_value_t = litho::DEFAULT_MIN_SPACING_MM)]
    pub min_spacing: f64,
    /// Flat map: `paper` (Eq. 3.1–3.5) or `conformal` (angle-preserving: the photo keeps its shape
    /// and changes scale with the radius).
    #[arg(long, default_value_t = litho::Flattening::Paper)]
    pub flatten: litho::Flattening,
    /// Refuse surfaces (as read, and output walls) with more triangles than this.
    #[arg(long, default_value_t = 4_000_000)]
    pub max_triangles: usize,
    /// Refuse images with more pixels than this (checked from the header, before decoding).
    #[arg(long, default_value_t = 100_000_000)]
    pub max_pixels: u64,
    /// Also weld surface vertices closer than this many mm (exact duplicates always weld).
    #[arg(long)]
    pub weld_tolerance: Option<f64>,
    /// Write a JSON report here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Write a preview sheet (PNG): the shade lit from inside, the unrolled wall, the maps, the score.
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Socket fitting joined to a rim by spokes: none, e27 (42 mm bore), e14 (28 mm), gu10 (25 mm)
    /// or ring:D (a D mm bore). Slice the result with `--plate-rim` set to the fitting's rim.
    #[arg(long, default_value = "none")]
    pub fitting: String,
    /// The rim the fitting joins.
    #[arg(long, default_value_t = litho::fitting::Rim::Top)]
    pub fitting_rim: litho::fitting::Rim,
    /// Number of the fitting's spokes (1 to 12).
    #[arg(long, default_value_t = litho::fitting::DEFAULT_SPOKES)]
    pub spokes: u32,
    /// Width of the fitting's spokes, mm.
    #[arg(long, default_value_t = litho::fitting::DEFAULT_SPOKE_WIDTH_MM)]
    pub spoke_width: f64,
    /// A flat foot ring this many mm wide on the rim without the fitting (the bottom if none).
    #[arg(long)]
    pub brim: Option<f64>,
    /// A plain band this many mm wide along both rims.
    #[arg(long, default_value_t = 0.0)]
    pub border: f64,
    /// Plain wall (the border, a contained photo's margin): thick (tmax, dark) or thin (tmin, bright).
    #[arg(long, default_value_t = litho::mapping::Plain::Thick)]
    pub plain: litho::mapping::Plain,
    /// Swap bright and dark.
    #[arg(long)]
    pub negative: bool,
    /// Brightness s becomes s^G (after --contrast): above 1 darkens the mid-tones.
    #[arg(long, default_value_t = 1.0)]
    pub gamma: f64,
    /// Brightness s becomes 0.5 + C (s - 0.5), clamped.
    #[arg(long, default_value_t = 1.0)]
    pub contrast: f64,
    /// cover: the photo fills the wall, cropped; contain: all of it shows, a plain margin beside it.
    #[arg(long, default_value_t = litho::mapping::Fit::Cover)]
    pub fit: litho::mapping::Fit,
}

/// What `generate` measured, written with `--report`: the pipeline's report plus file names and
/// the read and write times.
#[derive(Debug, serde::Serialize)]
pub struct Report {
    /// The surface file read.
    pub surface: PathBuf,
    /// The image file read.
    pub image: PathBuf,
    /// The STL written.
    pub out: PathBuf,
    /// Image size in pixels.
    pub image_size: [u32; 2],
    /// Seconds reading the surface.
    pub read_surface_seconds: f64,
    /// Seconds reading and converting the image.
    pub read_image_seconds: f64,
    /// Seconds writing the STL.
    pub write_seconds: f64,
    /// Counts, distortion, thickness range, warnings and seconds per pipeline stage.
    #[serde(flatten)]
    pub litho: litho::GenerateReport,
    /// SSIM/PSNR of the light through the measured wall against the photo (with `--preview`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fidelity: Option<lampshade::preview::Fidelity>,
    /// Seconds measuring and drawing the preview (with `--preview`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preview_seconds: Option<f64>,
}

/// Run `lampshade generate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let params = params_from(&args)?;
    refuse_overwriting_inputs(&args)?;
    let mut progress = Progress::new(std::io::stderr().is_terminal());

    progress.stage("read surface");
    let t = Instant::now();
    let opts = ReadOptions { weld_tolerance: args.weld_tolerance, max_triangles: args.max_triangles as u64 };
    let surface = io::read_mesh_with(&args.surface, &opts)?;
    let read_surface_seconds = t.elapsed().as_secs_f64();

    progress.stage("read image");
    let t = Instant::now();
    let photo = image::load_gray(&args.image, args.max_pixels)?;
    let read_image_seconds = t.elapsed().as_secs_f64();

    let lithophane = litho::generate_with(surface, &photo, &params, &mut |s| progress.stage(s.name()))
        .map_err(|e| {
            // Name the file the problem is in. Formatted once here, so a wrapped source error is
            // not printed twice by the error chain.
            match e {
                LithoError::InvalidParams(_) => anyhow::anyhow!("{e}"),
                LithoError::InvalidImage(_) => anyhow::anyhow!("{}: {e}", args.image.display()),
                _ => anyhow::anyhow!("{}: {e}", args.surface.display()),
            }
        })?;

    progress.stage("write");
    let t = Instant::now();
    io::write_stl(&args.out, &lithophane.mesh)?;
    let write_seconds = t.elapsed().as_secs_f64();

    let mut fidelity = None;
    let mut preview_seconds = None;
    if let Some(path) = &args.preview {
        progress.stage("preview");
        let t = Instant::now();
        let optics = lampshade::preview::Optics {
            tmin: args.tmin,
            tmax: args.tmax,
            transmission_per_mm: args
                .transmission_per_mm
                .unwrap_or(lampshade::preview::Optics::default().transmission_per_mm),
        };
        let labels = lampshade::preview::Labels {
            mesh: file_name(&args.out),
            surface: file_name(&args.surface),
            image: Some(file_name(&args.image)),
            printer: None,
            material: None,
        };
        let p = lampshade::preview::preview_lithophane(&lithophane, Some(&photo), optics, &labels);
        p.write_png(path).with_context(|| format!("{}: cannot write the preview", path.display()))?;
        if let Some(s) = p.unmeasured_summary() {
            eprintln!("warning: preview: {s}");
        }
        fidelity = p.fidelity;
        preview_seconds = Some(t.elapsed().as_secs_f64());
    }
    progress.finish();

    let report = Report {
        surface: args.surface.clone(),
        image: args.image.clone(),
        out: args.out.clone(),
        image_size: [photo.width, photo.height],
        read_surface_seconds,
        read_image_seconds,
        write_seconds,
        litho: lithophane.report,
        fidelity,
        preview_seconds,
    };
    if let Some(path) = &args.report {
        write_json(path, &report)?;
    }
    for w in &report.litho.warnings {
        eprintln!("warning: {w}");
    }
    let total: f64 = report.litho.stage_seconds.iter().map(|s| s.seconds).sum::<f64>()
        + read_surface_seconds
        + read_image_seconds
        + write_seconds;
    let w = &report.litho.wall_error;
    eprintln!(
        "{}: {} triangles ({} read from {}; grid {} × {} at {:.3} mm), wall error {:+.3}..{:+.3} mm \
         (worst {:.2} %, bound {:.0} %), {:.2} s",
        args.out.display(),
        report.litho.faces_out,
        report.litho.faces_in,
        args.surface.display(),
        report.litho.grid.cols,
        report.litho.grid.rows,
        report.litho.spacing_mm,
        w.min_mm,
        w.max_mm,
        w.worst_relative * 100.0,
        w.bound_relative * 100.0,
        total
    );
    if let Some(f) = &report.fidelity {
        eprintln!("ssim {:.2} psnr {:.1} dB", f.ssim, f.psnr_db);
    }
    Ok(())
}

/// The last component of `path`, for captions.
fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| path.display().to_string())
}

/// Generation settings from the command line, checked.
fn params_from(args: &Args) -> anyhow::Result<Params> {
    let curve = match (args.curve, args.transmission_per_mm) {
        (CurveArg::Linear, None) => Curve::Linear,
        (CurveArg::Linear, Some(_)) => bail!("--transmission-per-mm only applies to --curve beer-lambert"),
        (CurveArg::BeerLambert, Some(t)) if t > 0.0 && t < 1.0 => {
            Curve::BeerLambert { transmission_per_mm: t }
        }
        (CurveArg::BeerLambert, Some(t)) => bail!("--transmission-per-mm must be between 0 and 1, got {t}"),
        (CurveArg::BeerLambert, None) => {
            bail!("--curve beer-lambert needs --transmission-per-mm (the fraction 1 mm of the material lets through)")
        }
    };
    if !(args.tmin.is_finite() && args.tmax.is_finite() && args.tmin > 0.0 && args.tmax > args.tmin) {
        bail!("thickness needs 0 < --tmin < --tmax, got --tmin {} --tmax {}", args.tmin, args.tmax);
    }
    if let Some(s) = args.spacing {
        if !(s.is_finite() && s > 0.0) {
            bail!("--spacing must be a positive length in mm, got {s}");
        }
    }
    if !(args.min_spacing.is_finite() && args.min_spacing > 0.0) {
        bail!("--min-spacing must be a positive length in mm, got {}", args.min_spacing);
    }
    let fitting = match args.fitting.as_str() {
        "none" => None,
        name => {
            let socket: litho::fitting::Socket =
                name.parse().map_err(|m: litho::SettingError| anyhow::anyhow!("--fitting: {m}"))?;
            let spec = litho::fitting::FittingSpec {
                rim: args.fitting_rim,
                spokes: args.spokes,
                spoke_width_mm: args.spoke_width,
                ..litho::fitting::FittingSpec::new(socket)
            };
            spec.validate().map_err(|m| anyhow::anyhow!("--fitting {name}: {m}"))?;
            Some(spec)
        }
    };
    let brim = args.brim.map(|width_mm| litho::fitting::BrimSpec {
        width_mm,
        thickness_mm: litho::fitting::DEFAULT_BRIM_THICKNESS_MM,
        rim: fitting.map_or(litho::fitting::Rim::Bottom, |f| f.rim.opposite()),
    });
    if let Some(b) = &brim {
        b.validate().map_err(|m| anyhow::anyhow!("--brim: {m}"))?;
    }
    let image = litho::mapping::ImageControls {
        negative: args.negative,
        gamma: args.gamma,
        contrast: args.contrast,
        border_mm: args.border,
        plain: args.plain,
        fit: args.fit,
    };
    image.validate().map_err(|m| anyhow::anyhow!("{m}"))?;
    // `..Default` keeps fields this CLI does not set (they grow with the pipeline).
    let params = Params {
        fitting,
        brim,
        image,
        tmin: args.tmin,
        tmax: args.tmax,
        curve,
        spacing_mm: args.spacing,
        min_spacing_mm: args.min_spacing,
        max_triangles: args.max_triangles,
        flatten: args.flatten,
        ..Params::default()
    };
    Ok(params)
}

/// Never write the result (or the report) over an input file.
fn refuse_overwriting_inputs(args: &Args) -> anyhow::Result<()> {
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    };
    for input in [&args.surface, &args.image] {
        for output in std::iter::once(&args.out).chain(args.report.as_ref()).chain(args.preview.as_ref()) {
            if same(input, output) {
                bail!("{}: refusing to overwrite an input file with an output", output.display());
            }
        }
    }
    Ok(())
}

/// Write JSON through a temporary file renamed into place.
fn write_json(path: &Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut tmp = tempfile::NamedTempFile::new_in(dir).with_context(|| path.display().to_string())?;
    serde_json::to_writer_pretty(&mut tmp, value).with_context(|| path.display().to_string())?;
    tmp.persist(path).map_err(|e| e.error).with_context(|| path.display().to_string())?;
    Ok(())
}

/// One spinner per stage on a terminal; silent otherwise (logs and pipes stay clean).
struct Progress {
    enabled: bool,
    current: Option<(indicatif::ProgressBar, Instant)>,
}

impl Progress {
    fn new(enabled: bool) -> Self {
        Self { enabled, current: None }
    }

    /// Close the running stage (showing its time) and start `name`.
    fn stage(&mut self, name: &str) {
        self.finish();
        if !self.enabled {
            return;
        }
        let bar = indicatif::ProgressBar::new_spinner();
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {msg} {elapsed}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
        );
        bar.set_message(name.to_string());
        bar.enable_steady_tick(Duration::from_millis(100));
        self.current = Some((bar, Instant::now()));
    }

    fn finish(&mut self) {
        if let Some((bar, start)) = self.current.take() {
            let msg = format!("{} {:.2} s", bar.message(), start.elapsed().as_secs_f64());
            bar.set_style(
                indicatif::ProgressStyle::with_template("✓ {msg}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
            );
            bar.finish_with_message(msg);
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        // On an error the spinner must not keep drawing over the message.
        if let Some((bar, _)) = self.current.take() {
            bar.finish_and_clear();
        }
    }
}
