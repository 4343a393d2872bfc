//! Exact-area anti-aliased rasteriser: oriented edges in, runs of grey pixels out, row by row.
//!
//! This is a signed-area accumulation rasteriser in the style of font rasterisers (FreeType's
//! "gray" raster, font-rs). Every edge is clipped to each pixel-row strip it crosses and split at
//! pixel columns; each piece deposits into its cell (column) a *cover* (its signed height dy) and an
//! *area* (dy times the part of the cell to the piece's right). The signed coverage of a pixel is its
//! own cell's area plus the covers of every cell to its left in the row: the exact integral of the
//! winding number over the pixel square. Nothing is sampled, so a 2 µm wall step moves the edge
//! grey by exactly its share of the pixel.
//!
//! Fill rule: the grey is `min(|coverage|, 1)`. For sections of a closed, consistently oriented
//! 2-manifold the contours never overlap, so the winding number is 0 or ±1 everywhere and this is
//! exactly the non-zero rule (with exact area where an edge crosses a pixel). Overlapping contours of
//! self-intersecting meshes would be under-counted where windings of opposite sign meet inside one
//! pixel; such meshes are rejected before slicing.
//!
//! Only cells are stored (a few per edge crossing), never a full-resolution bitmap: a layer of an
//! 11520 × 5120 display holds tens of thousands of cells, and spans between cells are emitted as runs.

/// Coverage → grey, quantised to `aa` steps (1 = threshold at one half, no anti-aliasing).
#[derive(Clone, Debug)]
pub struct Quantiser {
    steps: f32,
    grey: Vec<u8>,
}

impl Quantiser {
    /// A quantiser with `aa` steps between empty and full (1..=255).
    pub fn new(aa: u8) -> Self {
        let aa = aa.max(1);
        let grey = (0..=aa as u32).map(|k| ((255 * k + aa as u32 / 2) / aa as u32) as u8).collect();
        Quantiser { steps: aa as f32, grey }
    }

    /// The grey (0..=255) for a signed coverage.
    #[inline]
    pub fn grey(&self, coverage: f32) -> u8 {
        let c = coverage.abs().min(1.0);
        self.grey[(c * self.steps + 0.5) as usize]
    }
}

#[derive(Clone, Copy, Debug)]
struct Cell {
    x: u32,
    cover: f32,
    area: f32,
}

/// Accumulates oriented edges of one layer and emits its pixels as runs.
#[derive(Debug)]
pub struct Rasteriser {
    width: u32,
    height: u32,
    rows: Vec<Vec<Cell>>,
}

impl Rasteriser {
    /// An empty layer of `width` × `height` pixels.
    pub fn new(width: u32, height: u32) -> Self {
        Rasteriser { width, height, rows: (0..height).map(|_| Vec::new()).collect() }
    }

    /// Image width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Add the oriented edge from (x0, y0) to (x1, y1), in pixel units (x right, y = row down).
    pub fn add_line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64) {
        // Horizontal edges carry no cover; `!(a < b)` style tests also drop NaNs.
        let (sign, xa, ya, xb, yb) = if y0 < y1 {
            (1.0, x0, y0, x1, y1)
        } else if y1 < y0 {
            (-1.0, x1, y1, x0, y0)
        } else {
            return;
        };
        let h = self.height as f64;
        if !(yb > 0.0 && ya < h) {
            return;
        }
        let dxdy = (xb - xa) / (yb - ya);
        let r0 = ya.max(0.0) as usize;
        let r1 = (yb.min(h).ceil() as usize).min(self.height as usize);
        for r in r0..r1 {
            let sy0 = ya.max(r as f64);
            let sy1 = yb.min((r + 1) as f64);
            if sy1 <= sy0 {
                continue;
            }
            let sx0 = xa + (sy0 - ya) * dxdy;
            let sx1 = xa + (sy1 - ya) * dxdy;
            self.add_piece(r, sx0, sx1, sign * (sy1 - sy0));
        }
    }

    /// Deposit a piece inside row strip `r` spanning x from `xa` to `xb` with signed height `dy`.
    #[inline]
    fn add_piece(&mut self, r: usize, xa: f64, xb: f64, dy: f64) {
        let w = self.width as f64;
        let (xl, xr) = if xa <= xb { (xa, xb) } else { (xb, xa) };
        // Edges left of the display still cover what lies right of them; right of it, nothing.
        let (xl, xr) = (xl.clamp(0.0, w), xr.clamp(0.0, w));
        let last = self.width as i64 - 1;
        let cl = (xl as i64).min(last);
        let cr = (xr as i64).min(last);
        let row = &mut self.rows[r];
        if cl == cr {
            let area = dy * ((cl + 1) as f64 - 0.5 * (xl + xr));
            row.push(Cell { x: cl as u32, cover: dy as f32, area: area as f32 });
            return;
        }
        // The piece's dy splits over columns in proportion to its x extent in each.
        let per_x = dy / (xr - xl);
        for c in cl..=cr {
            let a = xl.max(c as f64);
            let b = xr.min((c + 1) as f64);
            let d = (b - a) * per_x;
            let area = d * ((c + 1) as f64 - 0.5 * (a + b));
            row.push(Cell { x: c as u32, cover: d as f32, area: area as f32 });
        }
    }

    /// Emit the whole image as runs `(grey, length)`, top row first, and clear for the next layer.
    pub fn drain_runs(&mut self, q: &Quantiser, mut run: impl FnMut(u8, u32)) {
        let w = self.width;
        let mut empty: u32 = 0;
        for cells in &mut self.rows {
            if cells.is_empty() {
                empty += w;
                continue;
            }
            if empty > 0 {
                run(0, empty);
                empty = 0;
            }
            cells.sort_unstable_by_key(|c| c.x);
            let mut acc = 0f32;
            let mut pos = 0u32;
            let mut i = 0;
            while i < cells.len() {
                let x = cells[i].x;
                let (mut area, mut cover) = (0f32, 0f32);
                while i < cells.len() && cells[i].x == x {
                    area += cells[i].area;
                    cover += cells[i].cover;
                    i += 1;
                }
                if x > pos {
                    run(q.grey(acc), x - pos);
                }
                run(q.grey(acc + area), 1);
                acc += cover;
                pos = x + 1;
            }
            if pos < w {
                run(q.grey(acc), w - pos);
            }
            cells.clear();
        }
        if empty > 0 {
            run(0, empty);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rasterise a closed polygon and return the image as a dense grid of coverage 0..=1.
    fn render(poly: &[[f64; 2]], w: u32, h: u32, aa: u8) -> Vec<f64> {
        let mut r = Rasteriser::new(w, h);
        for k in 0..poly.len() {
            let (a, b) = (poly[k], poly[(k + 1) % poly.len()]);
            r.add_line(a[0], a[1], b[0], b[1]);
        }
        let mut img = Vec::new();
        r.drain_runs(&Quantiser::new(aa), |g, n| {
            img.extend(std::iter::repeat_n(g as f64 / 255.0, n as usize))
        });
        assert_eq!(img.len(), (w * h) as usize);
        img
    }

    #[test]
    fn pixel_aligned_square_is_exact_and_either_orientation_fills() {
        let sq = [[2.0, 1.0], [5.0, 1.0], [5.0, 3.0], [2.0, 3.0]];
        for poly in [sq.to_vec(), sq.iter().rev().copied().collect()] {
            let img = render(&poly, 8, 4, 16);
            for y in 0..4 {
                for x in 0..8 {
                    let inside = (2..5).contains(&x) && (1..3).contains(&y);
                    assert_eq!(img[y * 8 + x], if inside { 1.0 } else { 0.0 }, "pixel {x},{y}");
                }
            }
        }
    }

    #[test]
    fn edge_pixels_carry_their_exact_area() {
        // A triangle with a sloped edge: each pixel's grey is its area fraction, to one 1/255 step.
        let tri = [[0.5, 0.25], [7.25, 0.25], [0.5, 5.75]];
        let img = render(&tri, 8, 6, 255);
        let area: f64 = img.iter().sum();
        let exact = 0.5 * 6.75 * 5.5;
        assert!((area - exact).abs() < 0.5 * 48.0 / 255.0, "{area} vs {exact}");
        // Pixel (1, 1) lies fully inside; pixel (0, 0) is covered 0.5 × 0.75.
        assert_eq!(img[8 + 1], 1.0);
        assert!((img[0] - 0.375).abs() <= 0.5 / 255.0 + 1e-9, "{}", img[0]);
    }

    #[test]
    fn holes_cancel_and_aa_one_thresholds() {
        // Outer square counter-clockwise, inner square clockwise: a frame.
        let mut r = Rasteriser::new(10, 10);
        let outer = [[1.0, 1.0], [9.0, 1.0], [9.0, 9.0], [1.0, 9.0]];
        let inner = [[3.0, 3.0], [3.0, 7.0], [7.0, 7.0], [7.0, 3.0]];
        for p in [&outer, &inner] {
            for k in 0..4 {
                let (a, b) = (p[k], p[(k + 1) % 4]);
                r.add_line(a[0], a[1], b[0], b[1]);
            }
        }
        let mut lit = 0u64;
        r.drain_runs(&Quantiser::new(1), |g, n| {
            assert!(g == 0 || g == 255);
            if g == 255 {
                lit += n as u64
            }
        });
        assert_eq!(lit, 64 - 16);
        let q = Quantiser::new(1);
        assert_eq!((q.grey(0.49), q.grey(0.5), q.grey(-1.0)), (0, 255, 255));
        let q = Quantiser::new(16);
        assert_eq!((q.grey(1.0 / 16.0), q.grey(0.5), q.grey(1.0)), (16, 128, 255));
    }
}
