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
//! Only edge pieces are stored (one per edge and row crossed) plus one dense scratch row,
//! never a full-resolution bitmap; spans between edge pixels are emitted as runs.

/// Coverage → grey, quantised to `aa` steps (1 = threshold at one half, no anti-aliasing).
#[derive(Clone, Debug)]
pub(crate) struct Quantiser {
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
        // Via i32: x86 converts floats to signed integers in one instruction, to usize in several.
        self.grey[(c * self.steps + 0.5) as i32 as usize]
    }
}

/// The part of one edge inside pixel-row strip `row`: x from `xl` to `xr` (xl ≤ xr), signed
/// height `dy`. f32 keeps a layer's pieces compact (x to ~0.001 px at 11520 px, far below what
/// 8-bit greys resolve).
#[derive(Clone, Copy, Debug, Default)]
struct Piece {
    row: u32,
    xl: f32,
    xr: f32,
    dy: f32,
}

/// Accumulates oriented edges of one layer and emits its pixels as runs.
///
/// Edges are stored as pieces (one per edge and row crossed) in one flat buffer, counting-sorted
/// by row at emission; each row's pieces are deposited as cells into a dense scratch row, whose
/// touched column spans are swept in order.
#[derive(Debug)]
pub(crate) struct Rasteriser {
    width: u32,
    height: u32,
    pieces: Vec<Piece>,
    /// `pieces` grouped by row (scratch for the counting sort).
    by_row: Vec<Piece>,
    /// Start of each row's pieces in `by_row` (height + 1 entries).
    row_start: Vec<u32>,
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
            pieces: Vec::new(),
            by_row: Vec::new(),
            row_start: vec![0; height as usize + 1],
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
    pub(crate) fn add_line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64) {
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
            self.pieces.push(Piece {
                row: r as u32,
                xl: xl as f32,
                xr: xr as f32,
                dy: (sign * (sy1 - sy0)) as f32,
            });
        }
    }

    /// Emit the whole image as runs `(grey, length)`, top row first, and clear for the next layer.
    pub(crate) fn drain_runs(&mut self, q: &Quantiser, mut run: impl FnMut(u8, u32)) {
        let w = self.width;
        let last = w as usize - 1;
        // Counting sort by row: two sequential passes over a compact buffer.
        let start = &mut self.row_start;
        start.fill(0);
        for p in &self.pieces {
            start[p.row as usize + 1] += 1;
        }
        for r in 0..self.height as usize {
            start[r + 1] += start[r];
        }
        self.by_row.resize(self.pieces.len(), Piece::default());
        for p in &self.pieces {
            let at = &mut start[p.row as usize];
            self.by_row[*at as usize] = *p;
            *at += 1;
        }
        // `start[r]` now holds the end of row r, which is where row r + 1 begins.
        let cells = &mut self.cells;
        // Greys are coalesced here: equal neighbours (inside a wall, across empty rows) leave as one run.
        let mut pending = (0u8, 0u32);
        let mut emit = |g: u8, n: u32| {
            if g == pending.0 {
                pending.1 += n;
            } else {
                if pending.1 > 0 {
                    run(pending.0, pending.1);
                }
                pending = (g, n);
            }
        };
        let mut begin = 0usize;
        for &end in &start[..self.height as usize] {
            let end = end as usize;
            let pieces = &self.by_row[begin..end];
            begin = end;
            if pieces.is_empty() {
                emit(0, w);
                continue;
            }
            // Deposit every piece (order does not matter for sums), then sweep the column spans
            // they touch in order: sorting packed integer spans is cheaper than sorting pieces.
            let spans = &mut self.spans;
            spans.clear();
            for &p in pieces {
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
                    emit(q.grey(acc), (c0 - pos) as u32);
                }
                for cell in &mut cells[c0..=c1] {
                    let [area, cover] = *cell;
                    emit(q.grey(acc + area), 1);
                    acc += cover;
                    *cell = [0.0; 2];
                }
                pos = c1 + 1;
            }
            if pos < w as usize {
                emit(q.grey(acc), (w as usize - pos) as u32);
            }
        }
        if pending.1 > 0 {
            run(pending.0, pending.1);
        }
        self.pieces.clear();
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
    // Relative to the first column: exact in f32 (nearby floats subtract exactly), and small, so
    // the per-cell products keep their precision far out on a wide display.
    let base = cl as f32;
    let (xl, xr, dy) = (p.xl - base, p.xr - base, p.dy);
    if cl == cr {
        let c = &mut cells[cl];
        c[0] += dy * (1.0 - 0.5 * (xl + xr));
        c[1] += dy;
        return (cl, cr);
    }
    // The piece's dy splits over columns in proportion to its x extent in each.
    let per_x = dy / (xr - xl);
    for (k, c) in cells[cl..=cr].iter_mut().enumerate() {
        let x = k as f32;
        let a = xl.max(x);
        let b = xr.min(x + 1.0);
        let d = (b - a) * per_x;
        c[0] += d * (x + 1.0 - 0.5 * (a + b));
        c[1] += d;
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

    /// Exact area of `poly` (any orientation, simple) inside the unit pixel at (x, y).
    fn pixel_area(poly: &[[f64; 2]], x: f64, y: f64) -> f64 {
        // Sutherland–Hodgman against the pixel's four half-planes; exact for a convex clip window.
        let mut pts = poly.to_vec();
        for (axis, bound, keep_below) in
            [(0, x, false), (0, x + 1.0, true), (1, y, false), (1, y + 1.0, true)]
        {
            let inside = |p: &[f64; 2]| if keep_below { p[axis] <= bound } else { p[axis] >= bound };
            let mut out = Vec::new();
            for k in 0..pts.len() {
                let (a, b) = (pts[k], pts[(k + 1) % pts.len()]);
                let (ia, ib) = (inside(&a), inside(&b));
                if ia {
                    out.push(a);
                }
                if ia != ib {
                    let t = (bound - a[axis]) / (b[axis] - a[axis]);
                    out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]);
                }
            }
            pts = out;
            if pts.is_empty() {
                return 0.0;
            }
        }
        let twice: f64 = (0..pts.len())
            .map(|k| {
                let (a, b) = (pts[k], pts[(k + 1) % pts.len()]);
                a[0] * b[1] - b[0] * a[1]
            })
            .sum();
        (twice / 2.0).abs()
    }

    /// A random star-shaped polygon about `c` with radii in `r0..r1`, counter-clockwise if `ccw`.
    fn star(rng: &mut fastrand::Rng, c: [f64; 2], r0: f64, r1: f64, n: usize, ccw: bool) -> Vec<[f64; 2]> {
        let mut p: Vec<[f64; 2]> = (0..n)
            .map(|k| {
                let a = std::f64::consts::TAU * (k as f64 + 0.8 * rng.f64()) / n as f64;
                let r = r0 + (r1 - r0) * rng.f64();
                [c[0] + r * a.cos(), c[1] + r * a.sin()]
            })
            .collect();
        if !ccw {
            p.reverse();
        }
        p
    }

    #[test]
    fn random_polygons_with_holes_get_each_pixels_exact_area() {
        // Random contours (an outer star and a reversed inner star: a ring with ragged walls, as
        // sections of a lithophane are) against the exact clipped area of every pixel. Grey runs
        // are decoded back to pixels, so however runs are coalesced each pixel must carry its area.
        let mut rng = fastrand::Rng::with_seed(16);
        let (w, h) = (64u32, 48u32);
        for case in 0..40 {
            let c = [32.0 + 4.0 * rng.f64() - 2.0, 24.0 + 4.0 * rng.f64() - 2.0];
            let n = 5 + rng.usize(..60);
            let outer = star(&mut rng, c, 14.0, 23.0, n, case % 2 == 0);
            let inner = star(&mut rng, c, 4.0, 11.0, n / 2 + 3, case % 2 == 1);
            let mut r = Rasteriser::new(w, h);
            for poly in [&outer, &inner] {
                for k in 0..poly.len() {
                    let (a, b) = (poly[k], poly[(k + 1) % poly.len()]);
                    r.add_line(a[0], a[1], b[0], b[1]);
                }
            }
            let mut img = Vec::new();
            r.drain_runs(&Quantiser::new(255), |g, n| {
                assert!(n > 0);
                img.extend(std::iter::repeat_n(g, n as usize))
            });
            assert_eq!(img.len(), (w * h) as usize);
            for y in 0..h {
                for x in 0..w {
                    let exact =
                        pixel_area(&outer, x as f64, y as f64) - pixel_area(&inner, x as f64, y as f64);
                    let got = img[(y * w + x) as usize] as f64 / 255.0;
                    // One grey step of rounding plus f32 accumulation.
                    assert!(
                        (got - exact).abs() <= 0.5 / 255.0 + 2e-4,
                        "case {case} pixel {x},{y}: {got} vs {exact}"
                    );
                }
            }
        }
    }
}
