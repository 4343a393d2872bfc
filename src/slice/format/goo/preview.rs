//! The header's two preview images (spec V1.2 fields 11 and 13): one type per fixed size, so an
//! image of the wrong size cannot reach the writer.

/// A `SIDE` × `SIDE` preview image as RGB565 pixels (red 5 bits, green 6, blue 5), rows top first.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GooPreview<const SIDE: usize>(Vec<u16>);

impl<const SIDE: usize> GooPreview<SIDE> {
    /// The image from its pixels; `None` unless there are exactly `SIDE` × `SIDE`.
    pub fn new(pixels: Vec<u16>) -> Option<Self> {
        (pixels.len() == SIDE * SIDE).then_some(Self(pixels))
    }

    /// The pixels, rows top first.
    pub fn pixels(&self) -> &[u16] {
        &self.0
    }
}

/// The small preview, 116 × 116.
pub type SmallPreview = GooPreview<{ super::SMALL_PREVIEW }>;
/// The big preview, 290 × 290.
pub type BigPreview = GooPreview<{ super::BIG_PREVIEW }>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_an_image_of_its_size_is_taken() {
        assert!(SmallPreview::new(vec![7; 116 * 116]).is_some_and(|p| p.pixels().len() == 13_456));
        assert!(SmallPreview::new(vec![0; 290 * 290]).is_none());
        assert!(BigPreview::new(vec![0; 290 * 290 - 1]).is_none());
    }
}
