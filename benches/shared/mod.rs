//! Inputs and clocks the benches share (a folder with `mod.rs`, so cargo does not take it for a bench).

use lampshade::litho::image::GrayImage;

/// A synthetic photo: a bright face-like blob over stripes, so every grey level is used.
pub fn photo(w: u32, h: u32) -> GrayImage {
    let mut pixels = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f32 / w as f32 - 0.5, y as f32 / h as f32 - 0.4);
            let face = (-(u * u + v * v) * 10.0).exp();
            let stripes = 0.5 + 0.5 * ((x as f32) * 0.07).sin() * ((y as f32) * 0.05).cos();
            pixels.push((0.7 * face + 0.3 * stripes).clamp(0.0, 1.0));
        }
    }
    GrayImage { width: w, height: h, pixels }
}

/// CPU seconds used by the whole process so far (user + system, all threads).
pub fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    // Fields 14 and 15 of stat (utime, stime) sit at 11 and 12 after the name; 100 ticks per second.
    let tick = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(f64::NAN);
    (tick(11) + tick(12)) / 100.0
}
