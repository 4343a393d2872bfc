//! Colour maps for the flat pictures: a perceptual sequential map for thickness and a diverging map
//! for area distortion (blue shrunk, white true, red stretched).

/// Viridis, sampled at 9 points (matplotlib's values), linearly interpolated.
const VIRIDIS: [[f32; 3]; 9] = [
    [68.0, 1.0, 84.0],
    [71.0, 44.0, 122.0],
    [59.0, 81.0, 139.0],
    [44.0, 113.0, 142.0],
    [33.0, 144.0, 141.0],
    [39.0, 173.0, 129.0],
    [92.0, 200.0, 99.0],
    [170.0, 220.0, 50.0],
    [253.0, 231.0, 37.0],
];

/// Blue – white – red (ColorBrewer RdBu, reversed), 7 points.
const DIVERGING: [[f32; 3]; 7] = [
    [33.0, 102.0, 172.0],
    [103.0, 169.0, 207.0],
    [209.0, 229.0, 240.0],
    [247.0, 247.0, 247.0],
    [253.0, 219.0, 199.0],
    [239.0, 138.0, 98.0],
    [178.0, 24.0, 43.0],
];

fn lookup(table: &[[f32; 3]], t: f32) -> [u8; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let x = t * (table.len() - 1) as f32;
    let i = (x.floor() as usize).min(table.len() - 2);
    let f = x - i as f32;
    let (a, b) = (table[i], table[i + 1]);
    [0, 1, 2].map(|k| (a[k] + (b[k] - a[k]) * f).round() as u8)
}

/// Sequential colour for `t` in 0..1 (dark purple → yellow).
pub(crate) fn sequential(t: f32) -> [u8; 3] {
    lookup(&VIRIDIS, t)
}

/// Diverging colour for `t` in −1..1 (blue → white at 0 → red).
pub(crate) fn diverging(t: f32) -> [u8; 3] {
    lookup(&DIVERGING, (t + 1.0) / 2.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_hit_their_ends_and_are_monotone_in_lightness() {
        assert_eq!(sequential(0.0), [68, 1, 84]);
        assert_eq!(sequential(1.0), [253, 231, 37]);
        assert_eq!(diverging(0.0), [247, 247, 247]);
        assert_eq!(diverging(-1.0), [33, 102, 172]);
        assert_eq!(diverging(5.0), [178, 24, 43]);
        let luma = |c: [u8; 3]| 0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32;
        let mut last = -1.0;
        for k in 0..=50 {
            let l = luma(sequential(k as f32 / 50.0));
            assert!(l >= last - 0.5, "viridis lightness drops at {k}");
            last = l;
        }
    }
}
