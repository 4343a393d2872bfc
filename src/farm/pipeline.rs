//! What the farm asks of the stages: turn a job's inputs into `lampshade.stl`, then into `job.goo` for
//! one printer profile. The scheduler only knows this trait; [`RealPipeline`] calls litho and slice.

use super::config::{Limits, ResolvedJob};
use super::spool::StageError;
use std::path::{Path, PathBuf};

/// One generation request.
#[derive(Clone, Debug)]
pub struct GenerateRequest<'a> {
    /// The photo.
    pub image: &'a Path,
    /// The open surface.
    pub surface: &'a Path,
    /// Resolved settings.
    pub settings: &'a ResolvedJob,
    /// Size limits.
    pub limits: &'a Limits,
    /// Where to write `lampshade.stl` (atomically: it exists only when complete).
    pub stl_out: &'a Path,
    /// Where to write the generation report (JSON).
    pub report_out: &'a Path,
}

/// A printer profile and material to slice for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SliceTarget {
    /// Printer profile key (`profile@printer` for a printer with its own overrides).
    pub profile: String,
    /// Material key.
    pub material: String,
}

/// What slicing produced.
#[derive(Clone, Debug, PartialEq)]
pub struct Sliced {
    /// Number of layers in `job.goo`.
    pub layers: u32,
    /// Estimated print time, seconds (for ETA before the first layer).
    pub print_time_s: f64,
}

/// The generate and slice stages as the farm sees them.
pub trait JobPipeline: Send + Sync + 'static {
    /// Make the closed lampshade from a surface and a photo.
    fn generate(&self, req: &GenerateRequest<'_>) -> Result<(), StageError>;
    /// Slice `stl` for `target` into `goo_out` (atomically), with a report at `report_out`.
    fn slice(
        &self,
        stl: &Path,
        target: &SliceTarget,
        goo_out: &Path,
        report_out: &Path,
    ) -> Result<Sliced, StageError>;
    /// Render a preview picture of `stl` to `png_out`, if this pipeline can.
    fn preview(&self, _stl: &Path, _image: &Path, _png_out: &Path) -> Result<bool, StageError> {
        Ok(false)
    }
    /// Rough peak memory of generating and slicing these inputs, MiB (gates the worker pool).
    fn memory_estimate_mb(&self, image: &Path, surface: &Path) -> u64 {
        estimate_from_inputs(image, surface)
    }
}

/// Memory estimate from the image's pixel count and the surface file's size: the refined mesh has
/// about one vertex per mapped pixel, and the solver and shell need a few hundred bytes per vertex.
pub fn estimate_from_inputs(image: &Path, surface: &Path) -> u64 {
    let pixels = ::image::image_dimensions(image).map_or(4_000_000, |(w, h)| w as u64 * h as u64);
    let surface_bytes = std::fs::metadata(surface).map_or(0, |m| m.len());
    64 + (pixels * 600 + surface_bytes * 20) / (1 << 20)
}

/// Write to a temp name next to `path` via `write`, then rename into place: a crash leaves no
/// half-written output that a restart would mistake for a finished one.
pub fn write_then_rename(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), StageError>,
) -> Result<(), StageError> {
    let tmp: PathBuf =
        path.with_extension(format!("{}.part", path.extension().and_then(|e| e.to_str()).unwrap_or("out")));
    write(&tmp)?;
    std::fs::rename(&tmp, path)
        .map_err(|e| StageError::new("spool", format!("{}: {e}", path.display()), "check the spool's disk"))
}

/// The real stages: `mesh::io`, `litho::image`, `litho::generate`, `slice`, `preview`.
#[derive(Clone, Debug, Default)]
pub struct RealPipeline {
    /// The config file's text, for `[profiles]` and `[materials]` overrides.
    pub config_text: Option<String>,
}

impl JobPipeline for RealPipeline {
    fn generate(&self, req: &GenerateRequest<'_>) -> Result<(), StageError> {
        let t0 = std::time::Instant::now();
        let surface = crate::mesh::io::read_mesh(req.surface).map_err(|e| {
            StageError::new(
                "read-surface",
                e.to_string(),
                "export the shade as STL, OBJ or PLY in millimetres",
            )
        })?;
        let image = load_image(req.image, req.limits.max_pixels).map_err(|e| {
            StageError::new(
                "read-image",
                e,
                "use a PNG, JPEG, WebP, TIFF or BMP photo within limits.max_pixels",
            )
        })?;
        let params = req.settings.litho_params(req.limits);
        let litho = crate::litho::generate(&surface, &image, &params).map_err(|e| {
            StageError::new(
                "generate",
                e.to_string(),
                "check the surface is an open shade with a top and bottom rim",
            )
        })?;
        write_then_rename(req.stl_out, |tmp| {
            crate::mesh::io::write_stl(tmp, &litho.mesh)
                .map_err(|e| StageError::new("generate", e.to_string(), "check the spool's disk"))
        })?;
        let report = serde_json::json!({
            "surface": req.surface.file_name().map(|n| n.to_string_lossy()),
            "image": req.image.file_name().map(|n| n.to_string_lossy()),
            "vertices_in": surface.vertex_count(),
            "faces_in": surface.face_count(),
            "vertices_out": litho.mesh.vertex_count(),
            "faces_out": litho.mesh.face_count(),
            "tmin": req.settings.tmin,
            "tmax": req.settings.tmax,
            "seconds": t0.elapsed().as_secs_f64(),
        });
        std::fs::write(req.report_out, serde_json::to_vec_pretty(&report).unwrap_or_default()).map_err(|e| {
            StageError::new("spool", format!("{}: {e}", req.report_out.display()), "check the spool's disk")
        })
    }

    fn slice(
        &self,
        stl: &Path,
        target: &SliceTarget,
        goo_out: &Path,
        report_out: &Path,
    ) -> Result<Sliced, StageError> {
        let _ = (stl, goo_out, report_out);
        Err(StageError::new(
            "slice",
            format!("slicing for {}/{} is not wired in this build yet", target.profile, target.material),
            "this build lacks the slicer",
        ))
    }
}

/// The photo as a grey image (until `litho::image::load_gray` is merged in, this build cannot).
fn load_image(path: &Path, max_pixels: u64) -> Result<crate::litho::image::GrayImage, String> {
    let _ = max_pixels;
    Err(format!("{}: image loading is not wired in this build yet", path.display()))
}
