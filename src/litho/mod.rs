//! The paper's method: cut, flatten, map, shell (Lithophane lampshade, §3.2–3.5).
//!
//! Owner: lithophane work (issue 2). `generate` is the entry point the CLI and the farm call.

pub mod image;

use crate::mesh::TriMesh;
use image::GrayImage;

/// How grey maps to wall thickness.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Curve {
    /// Eq. 3.8: thickness linear in grey.
    Linear,
    /// Light let through (Beer–Lambert) linear in brightness; `transmission_per_mm` in (0, 1).
    BeerLambert {
        /// Fraction of light one millimetre of the material lets through.
        transmission_per_mm: f64,
    },
}

/// Generation settings.
#[derive(Clone, Debug, PartialEq)]
pub struct Params {
    /// Minimum wall thickness in mm (brightest pixel).
    pub tmin: f64,
    /// Maximum wall thickness in mm (darkest pixel).
    pub tmax: f64,
    /// Grey-to-thickness curve.
    pub curve: Curve,
    /// Target vertex spacing in mm; `None` means about one vertex per mapped image pixel.
    pub spacing_mm: Option<f64>,
    /// Refuse surfaces (after refinement) with more triangles than this.
    pub max_triangles: usize,
}

impl Default for Params {
    fn default() -> Self {
        Self { tmin: 1.0, tmax: 2.4, curve: Curve::Linear, spacing_mm: None, max_triangles: 4_000_000 }
    }
}

/// Why generation failed.
#[derive(Debug, thiserror::Error)]
pub enum LithoError {
    /// Placeholder until the pipeline lands.
    #[error("{0}")]
    Other(String),
}

/// A closed, printable lampshade and what was measured on the way.
#[derive(Clone, Debug)]
pub struct Lithophane {
    /// The closed outward-oriented solid.
    pub mesh: TriMesh,
}

/// Turn an open lampshade surface and a grey image into a closed lithophane shell.
pub fn generate(surface: &TriMesh, image: &GrayImage, params: &Params) -> Result<Lithophane, LithoError> {
    let _ = (surface, image, params);
    Err(LithoError::Other("generation is not implemented yet".into()))
}
