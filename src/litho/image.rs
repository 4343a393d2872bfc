//! Loading the target photo as a grey image (paper §3.4 grey coefficients), with size limits.
//!
//! Owner: image loading work (issue 2).

/// A grey image, row-major from the top row, values in 0..=1 (0 black, 1 white).
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height` grey values, row 0 at the top.
    pub pixels: Vec<f32>,
}

impl GrayImage {
    /// Grey value at column `x`, row `y`.
    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.pixels[(y as usize) * (self.width as usize) + x as usize]
    }
}
