//! §3.4: fit the image over the flat rectangle (Eq. 3.6–3.7) and turn grey into thickness (Eq. 3.8).

use super::image::GrayImage;
use super::{Curve, LithoError, Params, SettingError};

/// How the photo is fitted over the flat rectangle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fit {
    /// Eq. 3.6: the photo covers the rectangle, cropped on the longer side.
    #[default]
    Cover,
    /// The whole photo shows, a plain margin beside it on the shorter side.
    Contain,
}

setting_words!(Fit, "fit", { Cover => "cover", Contain => "contain" });

/// The thickness of plain wall (the border, a contained photo's margin).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Plain {
    /// `tmax`: dark under the lamp, a frame.
    #[default]
    Thick,
    /// `tmin`: bright.
    Thin,
}

setting_words!(Plain, "plain wall", { Thick => "thick", Thin => "thin" });

/// What users set on the photo: tone (applied to brightness before Eq. 3.8 or Beer–Lambert), fit
/// and a plain band at the rims.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImageControls {
    /// Swap bright and dark.
    pub negative: bool,
    /// Brightness s becomes s^gamma (after contrast): above 1 darkens the mid-tones.
    pub gamma: f64,
    /// Brightness s becomes ½ + contrast · (s − ½), clamped to 0..1.
    pub contrast: f64,
    /// A plain band this many mm wide (on the flat map) along both rims.
    pub border_mm: f64,
    /// The border's and a contained photo's margin thickness.
    pub plain: Plain,
    /// Cover (crop) or contain (margin).
    pub fit: Fit,
}

impl Default for ImageControls {
    fn default() -> Self {
        Self {
            negative: false,
            gamma: 1.0,
            contrast: 1.0,
            border_mm: 0.0,
            plain: Plain::Thick,
            fit: Fit::Cover,
        }
    }
}

impl ImageControls {
    /// Check the numbers are usable.
    pub fn validate(&self) -> Result<(), SettingError> {
        let bad = |m: String| Err(SettingError(m));
        if !(self.gamma.is_finite() && self.gamma > 0.0) {
            return bad(format!("gamma must be a positive number, got {}", self.gamma));
        }
        if !(self.contrast.is_finite() && self.contrast >= 0.0) {
            return bad(format!("contrast must be a number of at least 0, got {}", self.contrast));
        }
        if !(self.border_mm.is_finite() && self.border_mm >= 0.0) {
            return bad(format!("the border must be a number of mm of at least 0, got {}", self.border_mm));
        }
        Ok(())
    }

    /// Brightness `s` (0 dark ..= 1 bright) after contrast, gamma and negative, in that order.
    pub fn tone(&self, s: f64) -> f64 {
        let s = (0.5 + self.contrast * (s - 0.5)).clamp(0.0, 1.0).powf(self.gamma);
        if self.negative {
            1.0 - s
        } else {
            s
        }
    }
}

/// Fit of a `width` × `height` image over a flat rectangle, centred (Eq. 3.6–3.7).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Cover {
    /// Pixels per millimetre: α = min(W / L, H / D) (Eq. 3.6) when the image covers the rectangle,
    /// max(W / L, H / D) when it is contained in it.
    pub alpha: f64,
    /// Image width W in pixels.
    pub width: u32,
    /// Image height H in pixels.
    pub height: u32,
    /// Cover or contain.
    pub fit: Fit,
}

impl Cover {
    /// Eq. 3.6 for an image over a rectangle of `size_mm` = (L, D).
    pub fn fit(width: u32, height: u32, size_mm: [f64; 2]) -> Self {
        Self::fit_as(Fit::Cover, width, height, size_mm)
    }

    /// Eq. 3.6, or its contain counterpart, for an image over a rectangle of `size_mm` = (L, D).
    pub(crate) fn fit_as(fit: Fit, width: u32, height: u32, size_mm: [f64; 2]) -> Self {
        let (a, b) = (width as f64 / size_mm[0], height as f64 / size_mm[1]);
        let alpha = match fit {
            Fit::Cover => a.min(b),
            Fit::Contain => a.max(b),
        };
        Self { alpha, width, height, fit }
    }

    /// Whether continuous pixel coordinates `px` fall on the image (a covered rectangle always does).
    pub fn holds(&self, px: [f64; 2]) -> bool {
        self.fit == Fit::Cover
            || (px[0] >= 0.0 && px[0] <= self.width as f64 && px[1] >= 0.0 && px[1] <= self.height as f64)
    }

    /// Eq. 3.7 without the rounding: continuous pixel coordinates (column, row) of a flat point,
    /// where pixel (i, j) spans [i, i + 1) × [j, j + 1). Flat +y is up, so it maps to smaller rows.
    pub fn pixel(&self, flat: [f64; 2]) -> [f64; 2] {
        [flat[0] * self.alpha + self.width as f64 / 2.0, self.height as f64 / 2.0 - flat[1] * self.alpha]
    }

    /// Size of one mapped pixel on the surface, in mm.
    pub fn pixel_mm(&self) -> f64 {
        1.0 / self.alpha
    }
}

/// Bilinear sample of `image` at continuous pixel coordinates (pixel centres at i + 0.5), clamped at
/// the edges.
pub fn sample_bilinear(image: &GrayImage, at: [f64; 2]) -> f64 {
    let (w, h) = (image.width as usize, image.height as usize);
    let x = (at[0] - 0.5).clamp(0.0, (w - 1) as f64);
    let y = (at[1] - 0.5).clamp(0.0, (h - 1) as f64);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let g = |x: usize, y: usize| image.pixels[y * w + x] as f64;
    let top = g(x0, y0) * (1.0 - fx) + g(x1, y0) * fx;
    let bottom = g(x0, y1) * (1.0 - fx) + g(x1, y1) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// Summed-area table of a grey image: box means over any pixel-space rectangle in O(1).
///
/// The table is bilinear between its knots, which is exact for an image constant on each pixel, so a
/// box with fractional corners gets its exact area average.
pub(crate) struct AreaMean {
    width: usize,
    height: usize,
    /// (width + 1) × (height + 1) prefix sums, row-major.
    sums: Vec<f64>,
}

impl AreaMean {
    /// The table of `image`.
    pub fn new(image: &GrayImage) -> Self {
        let (w, h) = (image.width as usize, image.height as usize);
        let mut sums = vec![0.0f64; (w + 1) * (h + 1)];
        for y in 0..h {
            let mut row = 0.0;
            for x in 0..w {
                row += image.pixels[y * w + x] as f64;
                sums[(y + 1) * (w + 1) + x + 1] = sums[y * (w + 1) + x + 1] + row;
            }
        }
        Self { width: w, height: h, sums }
    }

    /// Integral of the image over [0, x] × [0, y] (pixel units, clamped to the image).
    fn integral(&self, x: f64, y: f64) -> f64 {
        let x = x.clamp(0.0, self.width as f64);
        let y = y.clamp(0.0, self.height as f64);
        let (x0, y0) = (
            (x.floor() as usize).min(self.width.saturating_sub(1)),
            (y.floor() as usize).min(self.height.saturating_sub(1)),
        );
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let s = |i: usize, j: usize| self.sums[j * (self.width + 1) + i];
        let top = s(x0, y0) * (1.0 - fx) + s(x0 + 1, y0) * fx;
        let bottom = s(x0, y0 + 1) * (1.0 - fx) + s(x0 + 1, y0 + 1) * fx;
        top * (1.0 - fy) + bottom * fy
    }

    /// Mean grey over the box centred at `at` (pixel coordinates) with sides `size` pixels, the part
    /// outside the image moved inside (a box is never averaged with nothing).
    pub(crate) fn box_mean(&self, at: [f64; 2], size: [f64; 2]) -> f64 {
        let (w, h) = (self.width as f64, self.height as f64);
        let sx = size[0].clamp(1e-9, w);
        let sy = size[1].clamp(1e-9, h);
        let x0 = (at[0] - sx / 2.0).clamp(0.0, w - sx);
        let y0 = (at[1] - sy / 2.0).clamp(0.0, h - sy);
        let (x1, y1) = (x0 + sx, y0 + sy);
        let sum =
            self.integral(x1, y1) - self.integral(x0, y1) - self.integral(x1, y0) + self.integral(x0, y0);
        sum / (sx * sy)
    }
}

/// Grey → thickness with the image's grey range (`gmin`, `gmax`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct ThicknessCurve {
    tmin: f64,
    tmax: f64,
    gmin: f64,
    gmax: f64,
    curve: Curve,
    controls: ImageControls,
}

impl ThicknessCurve {
    /// The curve for `params` over an image whose grey spans `gmin..=gmax`.
    pub fn new(params: &Params, gmin: f64, gmax: f64) -> Self {
        Self { tmin: params.tmin, tmax: params.tmax, gmin, gmax, curve: params.curve, controls: params.image }
    }

    /// The thickness of plain wall.
    pub fn plain(&self, plain: Plain) -> f64 {
        match plain {
            Plain::Thick => self.tmax,
            Plain::Thin => self.tmin,
        }
    }

    /// Wall thickness in mm for grey `g`: bright is thin.
    pub fn thickness(&self, g: f64) -> f64 {
        let range = self.gmax - self.gmin;
        // Brightness s in 0..1 (a flat image is all bright: thinnest wall), then the user's tone.
        let s = if range > 1e-12 { ((g - self.gmin) / range).clamp(0.0, 1.0) } else { 1.0 };
        let s = self.controls.tone(s);
        match self.curve {
            // Eq. 3.8: d = Tmin + (Tmax − Tmin)(Gmax − G)/(Gmax − Gmin).
            Curve::Linear => self.tmin + (self.tmax - self.tmin) * (1.0 - s),
            // Light through d mm is T^d; make it linear in brightness between T^Tmax and T^Tmin.
            Curve::BeerLambert { transmission_per_mm: t } => {
                let dark = t.powf(self.tmax);
                let bright = t.powf(self.tmin);
                let light = dark + s * (bright - dark);
                (light.ln() / t.ln()).clamp(self.tmin, self.tmax)
            }
        }
    }
}

/// Check the image is usable and return its grey range (Gmin, Gmax).
pub fn grey_range(image: &GrayImage) -> Result<(f64, f64), LithoError> {
    let n = image.width as usize * image.height as usize;
    if n == 0 || image.pixels.len() != n {
        return Err(LithoError::InvalidImage(format!(
            "image is {} × {} but holds {} grey values",
            image.width,
            image.height,
            image.pixels.len()
        )));
    }
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for &p in &image.pixels {
        if !p.is_finite() {
            return Err(LithoError::InvalidImage("image holds a non-finite grey value".into()));
        }
        lo = lo.min(p as f64);
        hi = hi.max(p as f64);
    }
    Ok((lo, hi))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cover_fit_centres_and_covers() {
        let c = Cover::fit(500, 800, [400.0, 200.0]);
        assert_eq!(c.alpha, 1.25);
        assert_eq!(c.pixel([0.0, 0.0]), [250.0, 400.0]);
        // Left and right edges land on the image's edges, top/bottom inside it (cropped).
        assert_eq!(c.pixel([-200.0, 0.0])[0], 0.0);
        assert_eq!(c.pixel([200.0, 0.0])[0], 500.0);
        assert_eq!(c.pixel([0.0, 100.0])[1], 275.0);
    }

    #[test]
    fn bilinear_interpolates_between_pixel_centres() {
        let img = GrayImage { width: 2, height: 1, pixels: vec![0.0, 1.0] };
        assert_eq!(sample_bilinear(&img, [0.5, 0.5]), 0.0);
        assert_eq!(sample_bilinear(&img, [1.0, 0.5]), 0.5);
        assert_eq!(sample_bilinear(&img, [1.25, 0.5]), 0.75);
        assert_eq!(sample_bilinear(&img, [9.0, 0.5]), 1.0);
    }

    #[test]
    fn area_mean_is_the_exact_box_average() {
        let img = GrayImage { width: 4, height: 2, pixels: vec![0.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0] };
        let a = AreaMean::new(&img);
        // One whole pixel, then half of two pixels side by side, then everything.
        assert!((a.box_mean([1.5, 0.5], [1.0, 1.0]) - 1.0).abs() < 1e-12);
        assert!((a.box_mean([1.0, 0.5], [1.0, 1.0]) - 0.5).abs() < 1e-12);
        assert!((a.box_mean([2.0, 1.0], [4.0, 2.0]) - 0.5).abs() < 1e-12);
        // A box hanging over the left edge is moved inside: the left 2 × 2 block.
        assert!((a.box_mean([0.0, 1.0], [2.0, 2.0]) - 0.75).abs() < 1e-12);
    }

    #[test]
    fn beer_lambert_light_is_linear_in_brightness() {
        let t = 0.6;
        let p = Params { curve: Curve::BeerLambert { transmission_per_mm: t }, ..Params::default() };
        let c = ThicknessCurve::new(&p, 0.0, 1.0);
        assert!((c.thickness(1.0) - p.tmin).abs() < 1e-12);
        assert!((c.thickness(0.0) - p.tmax).abs() < 1e-12);
        let light = |g: f64| t.powf(c.thickness(g));
        let (l0, l1) = (light(0.0), light(1.0));
        for g in [0.1, 0.35, 0.5, 0.8] {
            assert!((light(g) - (l0 + g * (l1 - l0))).abs() < 1e-12);
        }
        let lin = ThicknessCurve::new(&Params::default(), 0.2, 0.6);
        assert!((lin.thickness(0.4) - 1.7).abs() < 1e-12);
    }
}
