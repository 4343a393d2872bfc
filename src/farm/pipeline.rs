//! What the farm asks of the stages: turn a job's inputs into `lampshade.stl`, then into the job file
//! (`job.<ext>`, in the format of the printer profile it is sliced for). The scheduler only knows this trait; [`RealPipeline`] calls litho and slice.

use super::config::{Limits, ResolvedJob};
use super::spool::{JobStage, StageError};
use crate::mesh::TriMesh;
use std::path::Path;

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
    /// Where to write a preview picture, if wanted.
    pub preview_out: Option<&'a Path>,
    /// The printer profile and material the job will most likely be sliced for (for the caption).
    pub first_target: Option<&'a SliceTarget>,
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
    /// Number of layers in the job file.
    pub layers: u32,
    /// Estimated print time, seconds (for ETA before the first layer).
    pub print_time_s: f64,
}

/// Whether a job's part fits one slice target's build volume.
#[derive(Clone, Debug, PartialEq)]
pub enum TargetFit {
    /// It fits, turned this many degrees (0 or 90) about the vertical axis.
    Fits {
        /// 0 or 90.
        turn_deg: u32,
    },
    /// It does not fit in either turn.
    TooLarge {
        /// The target's build volume (x, y, z), mm.
        build_mm: [f64; 3],
        /// Part and build sizes and the overflow per axis, in words.
        reason: String,
    },
}

/// The generate and slice stages as the farm sees them.
pub trait JobPipeline: Send + Sync + 'static {
    /// Make the closed lampshade from a surface and a photo.
    fn generate(&self, req: &GenerateRequest<'_>) -> Result<(), StageError>;
    /// Whether the part in `stl` fits each of `targets` (same order). The default says every one
    /// does, for pipelines whose slice stage checks the size itself.
    fn fit(&self, _stl: &Path, targets: &[SliceTarget]) -> Result<Vec<TargetFit>, StageError> {
        Ok(targets.iter().map(|_| TargetFit::Fits { turn_deg: 0 }).collect())
    }
    /// The file format `target`'s printer opens (the job file's extension). The default is `.goo`,
    /// for pipelines without profiles.
    fn file_format(&self, _target: &SliceTarget) -> crate::slice::format::Format {
        crate::slice::format::Format::Goo
    }
    /// Slice `stl` for `target` into `out` (atomically, in `target`'s format), with a report at
    /// `report_out`: the job's plate rim on the build plate, its optics in the previews.
    fn slice(
        &self,
        stl: &Path,
        job: &super::config::ResolvedJob,
        target: &SliceTarget,
        out: &Path,
        report_out: &Path,
    ) -> Result<Sliced, StageError>;
    /// Rough peak memory of generating and slicing these inputs, MiB (gates the worker pool).
    fn memory_estimate_mb(&self, image: &Path, surface: &Path) -> u64 {
        estimate_from_inputs(image, surface)
    }
}

/// Memory estimate from the image's pixel count and the input files' sizes: the refined mesh has
/// about one vertex per mapped pixel, and the solver and shell need a few hundred bytes per vertex;
/// the surface is held as read (about 20 bytes per file byte) and the image file once while decoded.
pub(crate) fn estimate_from_inputs(image: &Path, surface: &Path) -> u64 {
    let pixels = ::image::image_dimensions(image).map_or(4_000_000, |(w, h)| w as u64 * h as u64);
    let surface_bytes = std::fs::metadata(surface).map_or(0, |m| m.len());
    let image_bytes = std::fs::metadata(image).map_or(0, |m| m.len());
    64 + (pixels * 600 + surface_bytes * 20 + image_bytes) / (1 << 20)
}

/// Why the config's profiles and materials cannot slice its printers' jobs.
#[derive(Debug, thiserror::Error)]
pub enum ProfileSetupError {
    /// The tables, gathered into one document, do not encode as TOML.
    #[error("[profiles]/[materials]: {0}")]
    Encode(#[from] toml::ser::Error),
    /// The `[profiles]` / `[materials]` tables are wrong.
    #[error("[profiles]/[materials]: {0}")]
    Tables(crate::slice::profile::ProfileError),
    /// A printer names a profile or material that is not there.
    #[error("printer {printer:?}: {error}")]
    Printer {
        /// The printer's name.
        printer: String,
        /// Its place among the config's `[[printer]]` tables.
        index: usize,
        /// The key naming what is missing: `profile` or `material`.
        key: &'static str,
        /// What is missing (in the message, so not a `source` that a report would print again).
        error: Box<crate::slice::profile::ProfileError>,
    },
}

impl ProfileSetupError {
    /// This error as one of the config file at `path`: a printer's unknown profile or material
    /// at its line and column.
    pub fn in_config(self, path: &Path) -> super::config::ConfigError {
        match self {
            ProfileSetupError::Printer { index, key, .. } => {
                super::config::at_printer_key(path, index, key, self.to_string())
            }
            other => {
                super::config::ConfigError::Invalid { path: path.to_owned(), message: other.to_string() }
            }
        }
    }
}

/// The real stages: `mesh::io`, `litho::image`, `litho::generate`, `slice`, `preview`.
#[derive(Clone, Debug)]
pub struct RealPipeline {
    profiles: crate::slice::profile::Profiles,
    /// Anti-aliasing levels per edge pixel.
    pub aa: u8,
}

impl RealPipeline {
    /// Built-in printer profiles and materials, overridden by the config's `[profiles]`,
    /// `[materials]` and each printer's `overrides` (which become a profile `profile@printer`).
    pub fn new(cfg: &super::config::Config) -> Result<Self, ProfileSetupError> {
        let load = |profiles: toml::Table| {
            let mut doc = toml::Table::new();
            doc.insert("profiles".into(), toml::Value::Table(profiles));
            doc.insert("materials".into(), toml::Value::Table(cfg.materials.clone()));
            let text = toml::to_string(&doc)?;
            crate::slice::profile::load_profiles(Some(&text)).map_err(ProfileSetupError::Tables)
        };
        // The names first, without the printers' overrides: an unknown one is the printer's
        // mistake (not an override's missing base).
        let named = load(cfg.profiles.clone())?;
        for (index, p) in cfg.printers.iter().enumerate() {
            let on = |key, error| ProfileSetupError::Printer {
                printer: p.name.clone(),
                index,
                key,
                error: Box::new(error),
            };
            named.printer(&p.profile).map_err(|e| on("profile", e))?;
            named.material(&p.material).map_err(|e| on("material", e))?;
        }
        let mut profiles = cfg.profiles.clone();
        for p in cfg.printers.iter().filter(|p| !p.overrides.is_empty()) {
            let mut t = p.overrides.clone();
            t.insert("base".into(), toml::Value::String(p.profile.clone()));
            profiles.insert(p.slice_profile(), toml::Value::Table(t));
        }
        Ok(Self { profiles: load(profiles)?, aa: 16 })
    }

    /// The printer profiles and materials jobs are sliced with.
    pub fn profiles(&self) -> &crate::slice::profile::Profiles {
        &self.profiles
    }
}

/// The previews of a closed shade standing upright (axis +y, front +z) at `sizes`, lit from inside
/// through `optics`: `preview` renders, the slicer writes. The one thumbnail path of the daemon,
/// `lampshade slice` and the slice bench.
pub fn file_thumbnails(
    mesh: &TriMesh,
    optics: &crate::preview::Optics,
    sizes: &[(u32, u32)],
) -> Vec<::image::RgbImage> {
    crate::preview::file_previews(mesh, optics, sizes)
}

fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| path.display().to_string())
}

fn spool_err(path: &Path, e: impl std::fmt::Display) -> StageError {
    StageError::new(JobStage::Spool, format!("{}: {e}", path.display()), "check the spool's disk")
}

impl JobPipeline for RealPipeline {
    fn generate(&self, req: &GenerateRequest<'_>) -> Result<(), StageError> {
        let surface = crate::mesh::io::read_mesh(req.surface).map_err(|e| {
            StageError::new(
                JobStage::ReadSurface,
                e.to_string(),
                "export the shade as STL, OBJ or PLY in millimetres",
            )
        })?;
        let image = crate::litho::image::load_gray(req.image, req.limits.max_pixels).map_err(|e| {
            StageError::new(
                JobStage::ReadImage,
                e.to_string(),
                "use a PNG, JPEG, WebP, TIFF or BMP photo within limits.max_pixels",
            )
        })?;
        let params = req.settings.litho_params(req.limits);
        // By value: generation turns the surface in place instead of copying it.
        let litho = crate::litho::generate_with(surface, &image, &params, &mut |_| {}).map_err(|e| {
            StageError::new(
                JobStage::Generate,
                format!("{}: {e}", req.surface.display()),
                "the surface must be an open shade (a top and a bottom rim); settings must be in range",
            )
        })?;
        // Each writer below writes a temp file of its own and renames it into place: a crash leaves
        // no half-written output that a restart would take for a finished one.
        crate::mesh::io::write_stl(req.stl_out, &litho.mesh).map_err(|e| spool_err(req.stl_out, e))?;
        // The preview sheet (issue 6) measures the finished wall.
        let optics = crate::preview::Optics {
            tmin: req.settings.tmin,
            tmax: req.settings.tmax,
            transmission_per_mm: req.settings.transmission_per_mm,
        };
        let labels = crate::preview::Labels {
            mesh: "lampshade.stl".into(),
            surface: file_name(req.surface),
            image: Some(file_name(req.image)),
            printer: req.first_target.map(|t| t.profile.clone()).or_else(|| req.settings.printer.clone()),
            material: req.first_target.map(|t| t.material.clone()).or_else(|| req.settings.material.clone()),
        };
        let preview = crate::preview::preview_lithophane(&litho, Some(&image), optics, &labels);
        if let Some(png) = req.preview_out {
            preview.write_png(png).map_err(|e| spool_err(png, e))?;
        }
        let mut report = serde_json::to_value(&litho.report).unwrap_or_default();
        if let Some(obj) = report.as_object_mut() {
            obj.insert("fidelity".into(), serde_json::to_value(preview.fidelity).unwrap_or_default());
            if let Some(s) = preview.unmeasured_summary() {
                obj.insert("preview_warning".into(), s.into());
            }
        }
        let bytes = serde_json::to_vec_pretty(&report).unwrap_or_default();
        std::fs::write(req.report_out, bytes).map_err(|e| spool_err(req.report_out, e))?;
        Ok(())
    }

    fn fit(&self, stl: &Path, targets: &[SliceTarget]) -> Result<Vec<TargetFit>, StageError> {
        let hint = "scale the shade to the printer's build volume, or fix the mesh problem named";
        let mut mesh = crate::mesh::io::read_mesh(stl)
            .map_err(|e| StageError::new(JobStage::Slice, e.to_string(), hint))?;
        crate::slice::upright::stand_upright(&mut mesh);
        let Some((lo, hi)) = mesh.bounds() else {
            return Err(StageError::new(
                JobStage::Slice,
                format!("{}: the mesh is empty", stl.display()),
                hint,
            ));
        };
        // The slicer's plate frame before any turn: mesh (x, −z, y).
        let size = [hi[0] - lo[0], hi[2] - lo[2], hi[1] - lo[1]];
        targets
            .iter()
            .map(|t| {
                let p = self
                    .profiles
                    .printer(&t.profile)
                    .map_err(|e| StageError::new(JobStage::Slice, e.to_string(), hint))?;
                let build = [p.display_mm[0], p.display_mm[1], p.z_max_mm];
                Ok(match crate::slice::plate_fit(size, build) {
                    Ok(turn) => TargetFit::Fits { turn_deg: turn.degrees() },
                    Err((turn, size, overflow)) => TargetFit::TooLarge {
                        build_mm: build,
                        reason: crate::slice::SliceError::TooLarge {
                            printer: p.name.clone(),
                            size,
                            turn,
                            build,
                            overflow,
                        }
                        .to_string(),
                    },
                })
            })
            .collect()
    }

    fn file_format(&self, target: &SliceTarget) -> crate::slice::format::Format {
        self.profiles.printer(&target.profile).map_or(crate::slice::format::Format::Goo, |p| p.format)
    }

    fn slice(
        &self,
        stl: &Path,
        job: &super::config::ResolvedJob,
        target: &SliceTarget,
        out: &Path,
        report_out: &Path,
    ) -> Result<Sliced, StageError> {
        let plate = job.plate_rim();
        let hint = "scale the shade to the printer's build volume, or fix the mesh problem named";
        let printer = self
            .profiles
            .printer(&target.profile)
            .map_err(|e| StageError::new(JobStage::Slice, e.to_string(), hint))?;
        let material = self
            .profiles
            .material(&target.material)
            .map_err(|e| StageError::new(JobStage::Slice, e.to_string(), hint))?;
        let mut mesh = crate::mesh::io::read_mesh(stl)
            .map_err(|e| StageError::new(JobStage::Slice, e.to_string(), hint))?;
        // `lampshade.stl` keeps the input's frame; a CAD shade standing on z is printed upright too,
        // and a fitting's rim goes on the plate. The previews show it standing as a lamp.
        crate::slice::upright::stand_upright(&mut mesh);
        let printed = (plate == crate::litho::fitting::Rim::Top).then(|| {
            let mut m = mesh.clone();
            crate::slice::upright::turn_over(&mut m);
            m
        });
        let optics = crate::preview::Optics {
            tmin: job.tmin,
            tmax: job.tmax,
            transmission_per_mm: job.transmission_per_mm,
        };
        let h = material.layer_height_mm;
        let t0 = std::time::Instant::now();
        let opts = crate::slice::SliceOptions { layer_height_mm: Some(h), aa: self.aa };
        // The writer renames its own `job.<ext>.part` into place once whole.
        let s = crate::slice::slice_to_file(
            printed.as_ref().unwrap_or(&mesh),
            printer,
            &target.material,
            material,
            &opts,
            |sizes| file_thumbnails(&mesh, &optics, sizes),
            out,
            |_| Ok(()),
        )
        .map_err(|e| StageError::new(JobStage::Slice, format!("{}: {e}", stl.display()), hint))?;
        let report = serde_json::json!({
            "profile": target.profile,
            "material": target.material,
            "layers": s.layers,
            "layer_height_mm": s.layer_height_mm,
            "size_mm": s.size_mm,
            "turn_deg": s.turn.degrees(),
            "plate_rim": plate,
            "print_time_s": s.print_time_s,
            "resin_volume_mm3": s.resin_volume_mm3,
            "resin_weight_g": s.resin_weight_g,
            "mask_bytes": s.mask_bytes,
            "seconds": t0.elapsed().as_secs_f64(),
        });
        std::fs::write(report_out, serde_json::to_vec_pretty(&report).unwrap_or_default())
            .map_err(|e| spool_err(report_out, e))?;
        Ok(Sliced { layers: s.layers, print_time_s: s.print_time_s })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn example_config_profiles_materials_and_overrides_resolve() {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/lampshade.toml"));
        let cfg = crate::farm::config::Config::load(path).unwrap();
        let p = RealPipeline::new(&cfg).unwrap();
        let saturn = &cfg.printers[0];
        assert_eq!(saturn.slice_profile(), "saturn3-ultra@saturn-1");
        assert_eq!(p.profiles.printer(&saturn.slice_profile()).unwrap().z_max_mm, 240.0);
        assert_eq!(p.profiles.printer("mars4-ultra").unwrap().z_max_mm, 160.0);
        assert_eq!(p.profiles.material("clear").unwrap().exposure_s, 2.8);
        let mut bad = cfg.clone();
        bad.printers[1].material = "unobtainium".into();
        assert!(RealPipeline::new(&bad).unwrap_err().to_string().contains("mars-1"));
    }
}
