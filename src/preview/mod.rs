//! Previews of the lit lampshade and the fidelity score (issue 6).
//!
//! Everything is drawn in software, deterministically: the closed mesh rendered from the front and from
//! the back seam lit from inside ([`render`]), the wall thickness measured on the final mesh by casting
//! rays ([`thickness`]), the unrolled wall as the light will show it beside the target image after the
//! cover-fit crop ([`flatmap`]), SSIM and PSNR between the two ([`fidelity`]), all laid out on one sheet
//! ([`sheet`]); the same front render fills the job files' preview images ([`thumbnail`]).

pub(crate) mod colormap;
pub mod fidelity;
pub mod flatmap;
pub(crate) mod font;
pub(crate) mod grid;
pub(crate) mod raster;
pub mod render;
pub mod sheet;
pub mod thickness;
pub mod thumbnail;

pub use fidelity::Fidelity;
pub use sheet::{
    build_preview, ComparedMap, Labels, MapToCompare, Preview, SheetInput, SHEET_HEIGHT, SHEET_WIDTH,
};
pub use thumbnail::{file_previews, file_previews_with_light};

/// The preview of a lampshade just generated: its refined inner surface and flat map come from the
/// pipeline, the views are taken in the paper's frame (axis +y, front +z) whatever the input's axis.
pub fn preview_lithophane(
    lith: &crate::litho::Lithophane,
    image: Option<&crate::litho::image::GrayImage>,
    optics: Optics,
    labels: &Labels,
) -> Preview {
    let (mesh, inner) = (in_paper_frame(lith, &lith.mesh), in_paper_frame(lith, &lith.inner));
    build_preview(&SheetInput {
        mesh: &mesh,
        inner: &inner,
        flat: &lith.flat,
        rect: Some(flatmap::FlatRect { size: lith.flat_size, centre: [0.0, 0.0] }),
        image,
        controls: lith.report.image_controls,
        fitting_from: Some(2 * lith.report.vertices_wall),
        optics,
        labels,
        compare: &[],
    })
}

/// `m` (the lithophane's solid or inner surface) turned into the paper's frame, as the previews see
/// it: render or fill `.goo` previews from this mesh.
pub(crate) fn in_paper_frame(
    lith: &crate::litho::Lithophane,
    m: &crate::mesh::TriMesh,
) -> crate::mesh::TriMesh {
    crate::mesh::TriMesh::new(m.positions.iter().map(|&p| lith.turn.apply(p)).collect(), m.triangles.clone())
}

/// How the wall material passes light: Beer–Lambert, a fraction `transmission_per_mm` per mm, and the
/// thickness range the lampshade was made for.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Optics {
    /// Thinnest wall in mm (brightest pixel).
    pub tmin: f64,
    /// Thickest wall in mm (darkest pixel).
    pub tmax: f64,
    /// Fraction of light one millimetre lets through, in (0, 1).
    pub transmission_per_mm: f64,
}

impl Default for Optics {
    fn default() -> Self {
        use crate::litho::{DEFAULT_TMAX_MM, DEFAULT_TMIN_MM, DEFAULT_TRANSMISSION_PER_MM};
        Self {
            tmin: DEFAULT_TMIN_MM,
            tmax: DEFAULT_TMAX_MM,
            transmission_per_mm: DEFAULT_TRANSMISSION_PER_MM,
        }
    }
}

impl Optics {
    /// Light a wall of `d` mm lets through: T^d.
    pub fn light(&self, d: f64) -> f64 {
        self.transmission_per_mm.powf(d)
    }

    /// Light relative to the thinnest wall's: T^d / T^tmin (1 at tmin; what the renders show).
    pub(crate) fn relative_light(&self, d: f64) -> f64 {
        self.transmission_per_mm.powf(d - self.tmin)
    }

    /// Light normalised between the light through Tmax (0) and through Tmin (1): what the score
    /// compares with the target image.
    pub fn normalised_light(&self, d: f64) -> f64 {
        let (lo, hi) = (self.light(self.tmax), self.light(self.tmin));
        (self.light(d) - lo) / (hi - lo)
    }

    /// The wall thickness whose normalised light is `g` (inverse of [`Optics::normalised_light`]).
    pub fn thickness_for_light(&self, g: f64) -> f64 {
        let (lo, hi) = (self.light(self.tmax), self.light(self.tmin));
        (lo + g * (hi - lo)).ln() / self.transmission_per_mm.ln()
    }

    /// Check the numbers make sense (0 < tmin < tmax, 0 < T < 1).
    pub fn validate(&self) -> Result<(), crate::litho::SettingError> {
        use crate::litho::SettingError;
        if !(self.tmin > 0.0 && self.tmax > self.tmin && self.tmax.is_finite()) {
            return Err(SettingError(format!(
                "need 0 < tmin < tmax, got tmin {} tmax {}",
                self.tmin, self.tmax
            )));
        }
        if !(self.transmission_per_mm > 0.0 && self.transmission_per_mm < 1.0) {
            return Err(SettingError(format!(
                "transmission per mm must be in (0, 1), got {}",
                self.transmission_per_mm
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalised_light_spans_zero_to_one_and_inverts() {
        let o = Optics::default();
        assert!((o.normalised_light(o.tmin) - 1.0).abs() < 1e-12);
        assert!(o.normalised_light(o.tmax).abs() < 1e-12);
        assert!((o.relative_light(o.tmin) - 1.0).abs() < 1e-12);
        for g in [0.0, 0.25, 0.5, 0.9, 1.0] {
            assert!((o.normalised_light(o.thickness_for_light(g)) - g).abs() < 1e-12);
        }
        assert!(Optics { tmin: 2.0, tmax: 1.0, ..o }.validate().is_err());
        assert!(Optics { transmission_per_mm: 1.0, ..o }.validate().is_err());
    }
}
