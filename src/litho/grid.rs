//! The output's own tessellation: a regular grid over the flat rectangle, each point lifted onto the
//! surface through the flat triangle it falls in (barycentric coordinates), so every grid point lies
//! on an input face. The rims are the grid's first and last rows, the seam its wrap (column 0 is the
//! left seam, and the last column joins back to it), and every vertex sits on one mapped cell.

use super::LithoError;
use crate::mesh::TriMesh;

/// A regular grid of `cols` × `rows` vertices over the flat rectangle (columns wrap around).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct GridSize {
    /// Vertices around (the seam column is not repeated).
    pub cols: usize,
    /// Vertices from the bottom rim to the top rim, both included.
    pub rows: usize,
    /// Flat cell size (dx, dy) in mm.
    pub cell_mm: [f64; 2],
}

impl GridSize {
    /// The grid closest to `spacing` mm over a `size` = (L, D) rectangle.
    pub(crate) fn for_spacing(size: [f64; 2], spacing: f64) -> Self {
        let cols = ((size[0] / spacing).round() as usize).max(3);
        let cells_up = ((size[1] / spacing).round() as usize).max(1);
        Self { cols, rows: cells_up + 1, cell_mm: [size[0] / cols as f64, size[1] / cells_up as f64] }
    }

    /// Vertices of one wall.
    pub fn vertices(&self) -> usize {
        self.cols * self.rows
    }

    /// Triangles of one wall.
    pub fn triangles(&self) -> usize {
        2 * self.cols * (self.rows - 1)
    }

    /// Vertex index of column `i` (any integer, wrapped) in row `j`.
    pub fn index(&self, i: usize, j: usize) -> u32 {
        (j * self.cols + i % self.cols) as u32
    }

    /// Flat position of grid point (i, j) on a rectangle of `size`, centred at the origin.
    pub fn flat(&self, size: [f64; 2], i: usize, j: usize) -> [f64; 2] {
        [-size[0] / 2.0 + i as f64 * self.cell_mm[0], -size[1] / 2.0 + j as f64 * self.cell_mm[1]]
    }
}

/// The grid lifted onto the surface.
#[derive(Clone, Debug)]
pub struct Lifted {
    /// The closed band: `cols × rows` vertices on the surface, two triangles per cell.
    pub mesh: TriMesh,
    /// Bottom rim (row 0), in the faces' direction.
    pub bottom: Vec<u32>,
    /// Top rim (last row), in the faces' direction.
    pub top: Vec<u32>,
}

/// Lift every point of `grid` through the flat map `uv` of the cut surface `cut` (flat rectangle of
/// `size`, centred). A point on an edge takes the face that holds it most firmly, so rounding cannot
/// leave a hole; one outside every face (a folded map) is an error naming how many.
pub fn lift(cut: &TriMesh, uv: &[[f64; 2]], size: [f64; 2], grid: &GridSize) -> Result<Lifted, LithoError> {
    let (cols, rows) = (grid.cols, grid.rows);
    let mut best_face = vec![u32::MAX; cols * rows];
    let mut best_bary = vec![[0.0f64; 3]; cols * rows];
    let mut score = vec![f64::NEG_INFINITY; cols * rows];
    let [dx, dy] = grid.cell_mm;
    let (x0, y0) = (-size[0] / 2.0, -size[1] / 2.0);
    // Points within this many barycentric units outside a face still count as in it.
    const SLACK: f64 = 1e-7;
    let width = size[0];
    for (f, t) in cut.triangles.iter().enumerate() {
        let [a0, b0, c0] = t.map(|v| uv[v as usize]);
        let det = (b0[0] - a0[0]) * (c0[1] - a0[1]) - (b0[1] - a0[1]) * (c0[0] - a0[0]);
        if det.abs() <= 1e-300 || !det.is_finite() {
            continue;
        }
        let lo0 = a0[0].min(b0[0]).min(c0[0]);
        let hi0 = a0[0].max(b0[0]).max(c0[0]);
        // A seam that is a curve (the conformal map) leaves faces past the rectangle's sides: the
        // part beyond one side covers grid points at the other, one width away.
        let shifts =
            [0.0, if hi0 > x0 + width { -width } else { f64::NAN }, if lo0 < x0 { width } else { f64::NAN }];
        for shift in shifts.into_iter().filter(|s| !s.is_nan()) {
            let [a, b, c] = [a0, b0, c0].map(|p| [p[0] + shift, p[1]]);
            let lo = [a[0].min(b[0]).min(c[0]), a[1].min(b[1]).min(c[1])];
            let hi = [a[0].max(b[0]).max(c[0]), a[1].max(b[1]).max(c[1])];
            let i0 = (((lo[0] - x0) / dx - 1e-6).ceil().max(0.0)) as usize;
            let i1 = (((hi[0] - x0) / dx + 1e-6).floor()).min((cols - 1) as f64);
            let j0 = (((lo[1] - y0) / dy - 1e-6).ceil().max(0.0)) as usize;
            let j1 = (((hi[1] - y0) / dy + 1e-6).floor()).min((rows - 1) as f64);
            if i1 < 0.0 || j1 < 0.0 || hi[0] < x0 {
                continue;
            }
            for j in j0..=j1 as usize {
                for i in i0..=i1 as usize {
                    let p = grid.flat(size, i, j);
                    let l1 = ((p[0] - a[0]) * (c[1] - a[1]) - (p[1] - a[1]) * (c[0] - a[0])) / det;
                    let l2 = ((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])) / det;
                    let l0 = 1.0 - l1 - l2;
                    let s = l0.min(l1).min(l2);
                    let k = j * cols + i;
                    if s >= -SLACK && s > score[k] {
                        score[k] = s;
                        best_face[k] = f as u32;
                        best_bary[k] = [l0, l1, l2];
                    }
                }
            }
        }
    }
    let missing = best_face.iter().filter(|&&f| f == u32::MAX).count();
    if missing > 0 {
        return Err(LithoError::Other(format!(
            "{missing} of {} grid points fall outside the flat map (it folds or leaves the rectangle)",
            cols * rows
        )));
    }
    let positions: Vec<[f64; 3]> = (0..cols * rows)
        .map(|k| {
            // Clamped and renormalised, so the point lies on the face itself.
            let l = best_bary[k].map(|x| x.max(0.0));
            let s = l[0] + l[1] + l[2];
            let t = cut.triangles[best_face[k] as usize];
            let p = t.map(|v| cut.positions[v as usize]);
            [0, 1, 2].map(|d| (l[0] * p[0][d] + l[1] * p[1][d] + l[2] * p[2][d]) / s)
        })
        .collect();
    let dist2 = |u: u32, v: u32| {
        let (p, q) = (positions[u as usize], positions[v as usize]);
        (0..3).map(|d| (p[d] - q[d]).powi(2)).sum::<f64>()
    };
    let mut triangles = Vec::with_capacity(grid.triangles());
    for j in 0..rows - 1 {
        for i in 0..cols {
            let (v00, v10) = (grid.index(i, j), grid.index(i + 1, j));
            let (v01, v11) = (grid.index(i, j + 1), grid.index(i + 1, j + 1));
            // Counter-clockwise in the flat map is outward on the surface; split along the shorter
            // diagonal so a sheared cell does not become two needles.
            if dist2(v00, v11) <= dist2(v10, v01) {
                triangles.push([v00, v10, v11]);
                triangles.push([v00, v11, v01]);
            } else {
                triangles.push([v00, v10, v01]);
                triangles.push([v10, v11, v01]);
            }
        }
    }
    let bottom = (0..cols).map(|i| grid.index(i, 0)).collect();
    let top = (0..cols).rev().map(|i| grid.index(i, rows - 1)).collect();
    Ok(Lifted { mesh: TriMesh::new(positions, triangles), bottom, top })
}

/// The lifted band opened at the seam for the preview: column 0 repeated as a last column at the
/// right edge. Returns the opened mesh, its flat coordinates and each vertex's band vertex.
pub fn opened(band: &TriMesh, size: [f64; 2], grid: &GridSize) -> (TriMesh, Vec<[f64; 2]>, Vec<u32>) {
    let (cols, rows) = (grid.cols, grid.rows);
    let w = cols + 1;
    let at = |i: usize, j: usize| (j * w + i) as u32;
    let mut positions = Vec::with_capacity(w * rows);
    let mut flat = Vec::with_capacity(w * rows);
    let mut original = Vec::with_capacity(w * rows);
    for j in 0..rows {
        for i in 0..w {
            let v = grid.index(i, j);
            positions.push(band.positions[v as usize]);
            flat.push(grid.flat(size, i, j));
            original.push(v);
        }
    }
    // Same faces as the band, with the wrap column's copies on the right.
    let triangles = band
        .triangles
        .iter()
        .enumerate()
        .map(|(f, t)| {
            let cell = f / 2;
            let (j, i) = (cell / cols, cell % cols);
            t.map(|v| {
                let (vj, vi) = (v as usize / cols, v as usize % cols);
                let vi = if i == cols - 1 && vi == 0 { cols } else { vi };
                debug_assert!(vj == j || vj == j + 1);
                at(vi, vj)
            })
        })
        .collect();
    (TriMesh::new(positions, triangles), flat, original)
}
