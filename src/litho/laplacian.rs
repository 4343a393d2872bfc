//! Cotangent Laplacian and Dirichlet-reduced sparse Cholesky solves (faer `Llt`).
//!
//! Constrained unknowns are eliminated so the system stays symmetric positive definite; each system is
//! factored once and all its right-hand sides are solved in one multi-column solve.

use super::orient::{cross, dot, norm, sub};
use super::LithoError;
use crate::mesh::TriMesh;
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::Llt;
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Mat, Side};

/// Cotangents are clamped to this magnitude so slivers cannot dominate or overflow.
const COT_MAX: f64 = 1.0e3;
/// Edge weights are kept at least this positive: negative cotangent weights (obtuse, non-Delaunay
/// edges) would break positive definiteness and the maximum principle that keeps maps untangled.
const W_MIN: f64 = 1.0e-4;

/// Symmetric edge weights of a mesh in compressed rows: `row[i]..row[i+1]` indexes `col`/`w`.
#[derive(Clone, Debug)]
pub struct Weights {
    /// Row starts, length n + 1.
    pub row: Vec<usize>,
    /// Neighbour of each entry, ascending within a row.
    pub col: Vec<u32>,
    /// Weight of each entry (> 0).
    pub w: Vec<f64>,
}

/// Cotangent of the angle between `u` and `v`, 0 for a degenerate corner.
fn cot(u: [f64; 3], v: [f64; 3]) -> f64 {
    let c = norm(cross(u, v));
    let d = dot(u, v);
    if !(c > 1e-300) || !c.is_finite() {
        return 0.0;
    }
    (d / c).clamp(-COT_MAX, COT_MAX)
}

/// Clamped cotangent weights w_ij = (cot α + cot β) / 2 of every edge.
pub fn cotangent_weights(mesh: &TriMesh) -> Weights {
    let n = mesh.positions.len();
    // Half-edge entries (i, j, cot/2) in both directions, bucketed by row with a counting sort.
    let mut count = vec![0usize; n + 1];
    for t in &mesh.triangles {
        for &v in t {
            count[v as usize + 1] += 2;
        }
    }
    for i in 0..n {
        count[i + 1] += count[i];
    }
    let total = count[n];
    let mut fill = count.clone();
    let mut col = vec![0u32; total];
    let mut w = vec![0.0f64; total];
    for t in &mesh.triangles {
        let p = t.map(|v| mesh.positions[v as usize]);
        for k in 0..3 {
            let (i, j, o) = (t[(k + 1) % 3], t[(k + 2) % 3], k);
            let c = 0.5 * cot(sub(p[(o + 1) % 3], p[o]), sub(p[(o + 2) % 3], p[o]));
            for (a, b) in [(i, j), (j, i)] {
                let s = fill[a as usize];
                col[s] = b;
                w[s] = c;
                fill[a as usize] += 1;
            }
        }
    }
    // Sort each short row and merge duplicates (an interior edge appears once per face).
    let mut row = vec![0usize; n + 1];
    let mut out_col = Vec::with_capacity(total / 2 + n);
    let mut out_w = Vec::with_capacity(total / 2 + n);
    let mut buf: Vec<(u32, f64)> = Vec::new();
    for i in 0..n {
        buf.clear();
        buf.extend((count[i]..count[i + 1]).map(|s| (col[s], w[s])));
        buf.sort_unstable_by_key(|e| e.0);
        let mut k = 0;
        while k < buf.len() {
            let (j, mut s) = buf[k];
            k += 1;
            while k < buf.len() && buf[k].0 == j {
                s += buf[k].1;
                k += 1;
            }
            out_col.push(j);
            out_w.push(s.max(W_MIN));
        }
        row[i + 1] = out_col.len();
    }
    Weights { row, col: out_col, w: out_w }
}

/// A factored Dirichlet problem on a weighted graph Laplacian.
pub struct System<'a> {
    weights: &'a Weights,
    /// Unknown index of each vertex, `u32::MAX` if constrained.
    unknown: Vec<u32>,
    /// Vertex of each unknown.
    vertex: Vec<u32>,
    llt: Option<Llt<usize, f64>>,
}

impl<'a> System<'a> {
    /// Factor the Laplacian restricted to the vertices not in `constrained`.
    pub fn new(weights: &'a Weights, constrained: &[bool]) -> Result<Self, LithoError> {
        let n = weights.row.len() - 1;
        let mut unknown = vec![u32::MAX; n];
        let mut vertex = Vec::with_capacity(n);
        for i in 0..n {
            if !constrained[i] {
                unknown[i] = vertex.len() as u32;
                vertex.push(i as u32);
            }
        }
        let m = vertex.len();
        if m == 0 {
            return Ok(Self { weights, unknown, vertex, llt: None });
        }
        // Lower triangle, column by column: the diagonal, then neighbours with larger unknown index.
        // Unknowns are numbered in vertex order, so ascending neighbours give ascending rows.
        let mut col_ptr = Vec::with_capacity(m + 1);
        let mut row_idx = Vec::with_capacity(weights.col.len() / 2 + m);
        let mut val = Vec::with_capacity(weights.col.len() / 2 + m);
        col_ptr.push(0usize);
        for (u, &v) in vertex.iter().enumerate() {
            let (s, e) = (weights.row[v as usize], weights.row[v as usize + 1]);
            let diag: f64 = weights.w[s..e].iter().sum();
            row_idx.push(u);
            val.push(diag);
            for k in s..e {
                let j = unknown[weights.col[k] as usize];
                if j != u32::MAX && j as usize > u {
                    row_idx.push(j as usize);
                    val.push(-weights.w[k]);
                }
            }
            col_ptr.push(row_idx.len());
        }
        let sym = SymbolicSparseColMatRef::new_checked(m, m, &col_ptr, None, &row_idx);
        let mat = SparseColMatRef::new(sym, &val);
        let llt = mat
            .sp_cholesky(Side::Lower)
            .map_err(|e| LithoError::Solve(format!("sparse Cholesky failed on {m} unknowns: {e:?}")))?;
        Ok(Self { weights, unknown, vertex, llt: Some(llt) })
    }

    /// Number of unknowns.
    pub fn unknowns(&self) -> usize {
        self.vertex.len()
    }

    /// Solve L u = source for several columns at once. `values[c][i]` gives the Dirichlet value of
    /// constrained vertex i in column c (ignored elsewhere); `source[c]`, if given, is the right-hand side
    /// (divergence) per vertex. Returns every vertex's value per column.
    pub fn solve(&self, values: &[Vec<f64>], source: Option<&[Vec<f64>]>) -> Vec<Vec<f64>> {
        let nc = values.len();
        let m = self.vertex.len();
        let w = self.weights;
        let mut rhs = Mat::<f64>::zeros(m, nc);
        for (u, &v) in self.vertex.iter().enumerate() {
            let (s, e) = (w.row[v as usize], w.row[v as usize + 1]);
            for c in 0..nc {
                let mut r = source.map_or(0.0, |b| b[c][v as usize]);
                for k in s..e {
                    let j = w.col[k] as usize;
                    if self.unknown[j] == u32::MAX {
                        r += w.w[k] * values[c][j];
                    }
                }
                rhs[(u, c)] = r;
            }
        }
        if let Some(llt) = &self.llt {
            llt.solve_in_place(rhs.as_mut());
        }
        let mut out: Vec<Vec<f64>> = values.to_vec();
        for (u, &v) in self.vertex.iter().enumerate() {
            for (c, col) in out.iter_mut().enumerate() {
                col[v as usize] = rhs[(u, c)];
            }
        }
        out
    }
}
