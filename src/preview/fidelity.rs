//! Image similarity: SSIM (Wang, Bovik, Sheikh & Simoncelli 2004, 11×11 Gaussian window, σ = 1.5,
//! K1 = 0.01, K2 = 0.03, dynamic range 1) and PSNR, over the pixels both images have.

/// Gaussian window radius (11 taps).
const RADIUS: usize = 5;
const SIGMA: f64 = 1.5;
const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// How alike two grey images (values 0..1) are.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Fidelity {
    /// Mean SSIM over the windows where both images are defined (1 = identical).
    pub ssim: f64,
    /// Peak signal-to-noise ratio in dB for a peak of 1 (infinite for identical images).
    pub psnr_db: f64,
    /// Share of the pixels that took part (the rest were not measured).
    pub coverage: f64,
}

/// SSIM and PSNR of `a` against `b`, both `width × height`, row-major; a `NaN` in either marks a pixel
/// as missing: PSNR skips it and SSIM skips every window touching it. `None` when no 11 × 11 window
/// is complete.
pub fn compare(a: &[f32], b: &[f32], width: usize, height: usize) -> Option<Fidelity> {
    assert_eq!(a.len(), width * height);
    assert_eq!(b.len(), width * height);
    let n = width * height;
    let valid: Vec<f64> = (0..n).map(|i| f64::from(u8::from(a[i].is_finite() && b[i].is_finite()))).collect();
    let count = valid.iter().sum::<f64>();
    if count == 0.0 || width < 2 * RADIUS + 1 || height < 2 * RADIUS + 1 {
        return None;
    }
    let x: Vec<f64> = (0..n).map(|i| if valid[i] > 0.0 { a[i] as f64 } else { 0.0 }).collect();
    let y: Vec<f64> = (0..n).map(|i| if valid[i] > 0.0 { b[i] as f64 } else { 0.0 }).collect();
    let mse = (0..n).map(|i| (x[i] - y[i]).powi(2)).sum::<f64>() / count;
    let psnr_db = if mse == 0.0 { f64::INFINITY } else { 10.0 * (1.0 / mse).log10() };

    let g = gaussian();
    let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
    let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
    let xy: Vec<f64> = x.iter().zip(&y).map(|(p, q)| p * q).collect();
    let (ow, oh) = (width - 2 * RADIUS, height - 2 * RADIUS);
    let mu_x = filter_valid(&x, width, height, &g);
    let mu_y = filter_valid(&y, width, height, &g);
    let s_xx = filter_valid(&xx, width, height, &g);
    let s_yy = filter_valid(&yy, width, height, &g);
    let s_xy = filter_valid(&xy, width, height, &g);
    // A window counts only if every pixel in it is valid: a box filter of the mask sums to 121.
    let boxk = vec![1.0; 2 * RADIUS + 1];
    let full = filter_valid(&valid, width, height, &boxk);
    let need = ((2 * RADIUS + 1) * (2 * RADIUS + 1)) as f64 - 0.5;
    let (mut sum, mut windows) = (0.0, 0usize);
    for i in 0..ow * oh {
        if full[i] < need {
            continue;
        }
        let (mx, my) = (mu_x[i], mu_y[i]);
        let vx = s_xx[i] - mx * mx;
        let vy = s_yy[i] - my * my;
        let cxy = s_xy[i] - mx * my;
        sum += ((2.0 * mx * my + C1) * (2.0 * cxy + C2)) / ((mx * mx + my * my + C1) * (vx + vy + C2));
        windows += 1;
    }
    if windows == 0 {
        return None;
    }
    Some(Fidelity { ssim: sum / windows as f64, psnr_db, coverage: count / n as f64 })
}

/// The normalised 1-D Gaussian of the SSIM window.
fn gaussian() -> Vec<f64> {
    let k: Vec<f64> = (0..=2 * RADIUS)
        .map(|i| (-((i as f64 - RADIUS as f64).powi(2)) / (2.0 * SIGMA * SIGMA)).exp())
        .collect();
    let s: f64 = k.iter().sum();
    k.into_iter().map(|v| v / s).collect()
}

/// Separable 2-D filtering with kernel `k` (odd length), keeping only outputs whose window lies fully
/// inside the image ("valid" convolution, as in the reference implementation).
fn filter_valid(src: &[f64], width: usize, height: usize, k: &[f64]) -> Vec<f64> {
    let r = k.len() / 2;
    let ow = width - 2 * r;
    let oh = height - 2 * r;
    let mut rows = vec![0.0; ow * height];
    for y in 0..height {
        let line = &src[y * width..(y + 1) * width];
        for x in 0..ow {
            rows[y * ow + x] = k.iter().enumerate().map(|(j, w)| w * line[x + j]).sum();
        }
    }
    let mut out = vec![0.0; ow * oh];
    for y in 0..oh {
        for x in 0..ow {
            out[y * ow + x] = k.iter().enumerate().map(|(j, w)| w * rows[(y + j) * ow + x]).sum();
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(w: usize, h: usize, phase: f32) -> Vec<f32> {
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                0.5 + 0.4 * ((x * 0.21 + phase).sin() * (y * 0.17).cos())
            })
            .collect()
    }

    #[test]
    fn identical_images_score_one_and_infinite_psnr() {
        let a = pattern(40, 30, 0.0);
        let f = compare(&a, &a, 40, 30).unwrap();
        assert!((f.ssim - 1.0).abs() < 1e-12);
        assert!(f.psnr_db.is_infinite());
        assert_eq!(f.coverage, 1.0);
    }

    #[test]
    fn psnr_of_a_constant_offset_matches_its_formula() {
        let a = vec![0.3f32; 400];
        let b = vec![0.4f32; 400];
        let f = compare(&a, &b, 20, 20).unwrap();
        // MSE 0.01 → 20 dB.
        assert!((f.psnr_db - 20.0).abs() < 1e-4, "{}", f.psnr_db);
        // Flat images: SSIM is the luminance term alone, (2·0.3·0.4 + C1) / (0.09 + 0.16 + C1).
        let want = (2.0 * 0.3 * 0.4 + C1) / (0.09 + 0.16 + C1);
        assert!((f.ssim - want).abs() < 1e-5, "{} vs {want}", f.ssim);
    }

    #[test]
    fn structure_change_lowers_ssim_and_missing_pixels_are_skipped() {
        let a = pattern(64, 48, 0.0);
        let b = pattern(64, 48, 2.0);
        let same = compare(&a, &a, 64, 48).unwrap().ssim;
        let diff = compare(&a, &b, 64, 48).unwrap().ssim;
        assert!(diff < same - 0.3, "{diff}");
        // Blank a block in one image: its windows drop out, the rest still scores 1.
        let mut c = a.clone();
        for y in 10..20 {
            for x in 10..20 {
                c[y * 64 + x] = f32::NAN;
            }
        }
        let f = compare(&a, &c, 64, 48).unwrap();
        assert!((f.ssim - 1.0).abs() < 1e-12);
        assert!((f.coverage - (1.0 - 100.0 / 3072.0)).abs() < 1e-9);
        assert!(compare(&a[..100], &c[..100], 10, 10).is_none());
    }
}
