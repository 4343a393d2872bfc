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
//! Only per-row edge pieces are stored (one per edge and row crossed) plus one dense scratch row,
//! never a full-resolution bitmap; spans between edge pixels are emitted as runs.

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

/// The part of one edge inside one pixel-row strip: x from `xl` to `xr` (xl ≤ xr), signed height `dy`.
#[derive(Clone, Copy, Debug)]
struct Piece {
    xl: f64,
    xr: f64,
    dy: f64,
}

/// Accumulates oriented edges of one layer and emits its pixels as runs.
///
/// Edges are stored as per-row pieces (one per edge and row crossed); at emission each row's pieces
/// are deposited as cells into a dense scratch row, whose touched column spans are swept in order.
#[derive(Debug)]
pub struct Rasteriser {
    width: u32,
    height: u32,
    rows: Vec<Vec<Piece>>,
    /// Dense per-column (area, cover) scratch for the row being emitted; all zero between rows.
    cells: Vec<[f32; 2]>,
    /// Column spans (first << 32 | last) of the row being emitted.
    spans: Vec<u64>,
}

impl Rasteriser {
    /// An empty layer of `width` × `height` pixels.
    pub fn new(width: u32, height: u32) -> Self {
        Rasteriser {
            width,
            height,
            rows: (0..height).map(|_| Vec::new()).collect(),
            cells: vec![[0.0; 2]; width as usize],
            spans: Vec::new(),
        }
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
        // Horizontal edges carry no cover; the comparisons also drop NaNs.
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
        // Edges left of the display still cover what lies right of them; right of it, nothing.
        let w = self.width as f64;
        let dxdy = (xb - xa) / (yb - ya);
        let r0 = ya.max(0.0) as usize;
        let r1 = (yb.min(h).ceil() as usize).min(self.height as usize);
        for r in r0..r1 {
            let sy0 = ya.max(r as f64);
            let sy1 = yb.min((r + 1) as f64);
            if sy1 <= sy0 {
                continue;
            }
            let sx0 = (xa + (sy0 - ya) * dxdy).clamp(0.0, w);
            let sx1 = (xa + (sy1 - ya) * dxdy).clamp(0.0, w);
            let (xl, xr) = if sx0 <= sx1 { (sx0, sx1) } else { (sx1, sx0) };
            self.rows[r].push(Piece { xl, xr, dy: sign * (sy1 - sy0) });
        }
    }

    /// Emit the whole image as runs `(grey, length)`, top row first, and clear for the next layer.
    pub fn drain_runs(&mut self, q: &Quantiser, mut run: impl FnMut(u8, u32)) {
        let w = self.width;
        let last = w as usize - 1;
        let cells = &mut self.cells;
        let mut empty: u32 = 0;
        for pieces in &mut self.rows {
            if pieces.is_empty() {
                empty += w;
                continue;
            }
            if empty > 0 {
                run(0, empty);
                empty = 0;
            }
            // Deposit every piece (order does not matter for sums), then sweep the column spans
            // they touch in order: sorting packed integer spans is cheaper than sorting pieces.
            let spans = &mut self.spans;
            spans.clear();
            for &p in pieces.iter() {
                let (cl, cr) = deposit(cells, p, last);
                spans.push(((cl as u64) << 32) | cr as u64);
            }
            spans.sort_unstable();
            let mut acc = 0f32;
            let mut pos = 0usize;
            let mut i = 0;
            while i < spans.len() {
                // A cluster: spans whose columns touch or overlap.
                let c0 = (spans[i] >> 32) as usize;
                let mut c1 = c0;
                while i < spans.len() && (spans[i] >> 32) as usize <= c1 {
                    c1 = c1.max(spans[i] as u32 as usize);
                    i += 1;
                }
                if c0 > pos {
                    run(q.grey(acc), (c0 - pos) as u32);
                }
                for cell in &mut cells[c0..=c1] {
                    let [area, cover] = *cell;
                    run(q.grey(acc + area), 1);
                    acc += cover;
                    *cell = [0.0; 2];
                }
                pos = c1 + 1;
            }
            if pos < w as usize {
                run(q.grey(acc), (w as usize - pos) as u32);
            }
            pieces.clear();
        }
        if empty > 0 {
            run(0, empty);
        }
    }
}

/// Deposit a piece's cover and area into the cells (columns) it spans.
///
/// A cell's cover is the signed height of the piece within it; its area is that height times the
/// part of the cell right of the piece (the piece is straight, so its mean x decides).
/// Returns the first and last column touched.
#[inline]
fn deposit(cells: &mut [[f32; 2]], p: Piece, last: usize) -> (usize, usize) {
    let cl = (p.xl as usize).min(last);
    let cr = (p.xr as usize).min(last);
    if cl == cr {
        let area = p.dy * ((cl + 1) as f64 - 0.5 * (p.xl + p.xr));
        let c = &mut cells[cl];
        c[0] += area as f32;
        c[1] += p.dy as f32;
        return (cl, cr);
    }
    // The piece's dy splits over columns in proportion to its x extent in each.
    let per_x = p.dy / (p.xr - p.xl);
    for (k, c) in cells[cl..=cr].iter_mut().enumerate() {
        let x = (cl + k) as f64;
        let a = p.xl.max(x);
        let b = p.xr.min(x + 1.0);
        let d = (b - a) * per_x;
        c[0] += (d * (x + 1.0 - 0.5 * (a + b))) as f32;
        c[1] += d as f32;
    }
    (cl, cr)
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
