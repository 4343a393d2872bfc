//! Cotangent Laplacian and Dirichlet-reduced sparse Cholesky solves (faer `Llt`).
//!
//! Constrained unknowns are eliminated so the system stays symmetric positive definite; each system is
//! factored once and all its right-hand sides are solved in one multi-column solve.

use super::LithoError;
use crate::mesh::vector::{cross, dot, norm, sub};
use crate::mesh::TriMesh;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::perm::PermRef;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, Mat, Par, Side};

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

impl Weights {
    /// The weight of edge i–j, 0 where they are not neighbours.
    pub fn between(&self, i: u32, j: u32) -> f64 {
        let (r0, r1) = (self.row[i as usize], self.row[i as usize + 1]);
        self.col[r0..r1].binary_search(&j).map_or(0.0, |k| self.w[r0 + k])
    }
}

/// Cotangent of the angle between `u` and `v`, 0 for a degenerate corner.
fn cot(u: [f64; 3], v: [f64; 3]) -> f64 {
    let c = norm(cross(u, v));
    let d = dot(u, v);
    if !c.is_finite() || c <= 1e-300 {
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

/// The symbolic Cholesky analysis of a mesh Laplacian's pattern, shared by every system on that mesh.
pub struct Pattern {
    symbolic: SymbolicCholesky<usize>,
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    /// Entry of `weights` behind each stored off-diagonal value (`usize::MAX` for the diagonal).
    source: Vec<usize>,
}

/// Fill-reducing order of the vertices by geometric nested dissection: split at the median of the
/// widest coordinate, number each half recursively, the separator (the near side's vertices touching
/// the far side) last. Mesh graphs are near-planar, so separators are O(√n) and fill stays low.
fn nested_dissection(weights: &Weights, positions: &[[f64; 3]]) -> Vec<usize> {
    let m = positions.len();
    let mut ids: Vec<u32> = (0..m as u32).collect();
    let mut order = Vec::with_capacity(m);
    let mut tag = vec![0u32; m];
    let mut counter = 0u32;
    enum Job {
        Split(usize, usize),
        Emit(Vec<u32>),
    }
    let mut jobs = vec![Job::Split(0, m)];
    while let Some(job) = jobs.pop() {
        let (s, e) = match job {
            Job::Emit(sep) => {
                order.extend(sep.iter().map(|&u| u as usize));
                continue;
            }
            Job::Split(s, e) => (s, e),
        };
        let part = &mut ids[s..e];
        if part.len() <= 64 {
            order.extend(part.iter().map(|&u| u as usize));
            continue;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for &u in part.iter() {
            let p = positions[u as usize];
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let axis = (0..3).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).unwrap_or(0);
        let mid = part.len() / 2;
        part.select_nth_unstable_by(mid, |&a, &b| {
            positions[a as usize][axis].total_cmp(&positions[b as usize][axis])
        });
        counter += 1;
        for &u in &part[mid..] {
            tag[u as usize] = counter;
        }
        let (left, _) = part.split_at_mut(mid);
        let mut sep = Vec::new();
        let mut keep = 0;
        for i in 0..left.len() {
            let u = left[i] as usize;
            if (weights.row[u]..weights.row[u + 1]).any(|k| tag[weights.col[k] as usize] == counter) {
                sep.push(left[i]);
            } else {
                left[keep] = left[i];
                keep += 1;
            }
        }
        jobs.push(Job::Emit(sep));
        jobs.push(Job::Split(s + mid, e));
        jobs.push(Job::Split(s, s + keep));
    }
    order
}

impl Pattern {
    /// Order and analyse the Laplacian pattern of a mesh with these `weights` and vertex `positions`.
    pub fn new(weights: &Weights, positions: &[[f64; 3]]) -> Result<Self, LithoError> {
        let n = weights.row.len() - 1;
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::with_capacity(weights.col.len() / 2 + n);
        let mut source = Vec::with_capacity(weights.col.len() / 2 + n);
        col_ptr.push(0usize);
        // Lower triangle column by column: the diagonal, then larger neighbours (rows ascend).
        for v in 0..n {
            row_idx.push(v);
            source.push(usize::MAX);
            for k in weights.row[v]..weights.row[v + 1] {
                let j = weights.col[k] as usize;
                if j > v {
                    row_idx.push(j);
                    source.push(k);
                }
            }
            col_ptr.push(row_idx.len());
        }
        let fwd = nested_dissection(weights, positions);
        let mut inv = vec![0usize; n];
        for (k, &u) in fwd.iter().enumerate() {
            inv[u] = k;
        }
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
        let perm = PermRef::new_checked(&fwd, &inv, n);
        let symbolic = factorize_symbolic_cholesky(
            sym,
            Side::Lower,
            SymmetricOrdering::Custom(perm),
            Default::default(),
        )
        .map_err(|e| LithoError::Solve(format!("sparse Cholesky analysis failed on {n} unknowns: {e:?}")))?;
        Ok(Self { symbolic, col_ptr, row_idx, source })
    }
}

/// A factored Dirichlet problem on a weighted graph Laplacian.
pub struct System<'a> {
    weights: &'a Weights,
    pattern: &'a Pattern,
    constrained: Vec<bool>,
    values: Vec<f64>,
}

impl<'a> System<'a> {
    /// Factor the Laplacian with the vertices in `constrained` eliminated.
    pub fn new(
        weights: &'a Weights,
        pattern: &'a Pattern,
        constrained: Vec<bool>,
    ) -> Result<Self, LithoError> {
        let n = weights.row.len() - 1;
        let mut val = Vec::with_capacity(pattern.row_idx.len());
        for v in 0..n {
            for e in pattern.col_ptr[v]..pattern.col_ptr[v + 1] {
                let i = pattern.row_idx[e];
                val.push(if i == v {
                    if constrained[v] {
                        1.0
                    } else {
                        weights.w[weights.row[v]..weights.row[v + 1]].iter().sum()
                    }
                } else if constrained[v] || constrained[i] {
                    0.0
                } else {
                    -weights.w[pattern.source[e]]
                });
            }
        }
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &pattern.col_ptr, None, &pattern.row_idx);
        let mat = SparseColMatRef::new(sym, &val);
        let fail = |what: &str| LithoError::Solve(format!("sparse Cholesky {what} failed on {n} unknowns"));
        let symbolic = &pattern.symbolic;
        let mut values = vec![0.0f64; symbolic.len_val()];
        let mut mem =
            MemBuffer::try_new(symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()))
                .map_err(|_| fail("workspace allocation"))?;
        symbolic
            .factorize_numeric_llt(
                &mut values,
                mat,
                Side::Lower,
                Default::default(),
                Par::Seq,
                MemStack::new(&mut mem),
                Default::default(),
            )
            .map_err(|_| fail("factorisation (matrix not positive definite)"))?;
        Ok(Self { weights, pattern, constrained, values })
    }

    /// Which vertices are eliminated (held at their values).
    pub(crate) fn constrained(&self) -> &[bool] {
        &self.constrained
    }

    /// Solve with full right-hand sides: constrained rows hold their values, free rows the source plus
    /// the couplings to constrained neighbours. Returns every vertex's value per column.
    pub(crate) fn solve_rhs(&self, rhs: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
        let n = self.constrained.len();
        let nc = rhs.len();
        let mut mat = Mat::<f64>::zeros(n, nc);
        for (c, col) in rhs.iter().enumerate() {
            for (i, &x) in col.iter().enumerate() {
                mat[(i, c)] = x;
            }
        }
        let symbolic = &self.pattern.symbolic;
        let mut mem = MemBuffer::new(symbolic.solve_in_place_scratch::<f64>(nc, Par::Seq));
        LltRef::new(symbolic, &self.values).solve_in_place_with_conj(
            Conj::No,
            mat.as_mut(),
            Par::Seq,
            MemStack::new(&mut mem),
        );
        let mut out = rhs;
        for (c, col) in out.iter_mut().enumerate() {
            for (i, x) in col.iter_mut().enumerate() {
                *x = mat[(i, c)];
            }
        }
        out
    }

    /// Solve L u = source for several columns at once. `values[c][i]` gives the Dirichlet value of
    /// constrained vertex i in column c (ignored elsewhere); `source[c]`, if given, is the right-hand side
    /// (divergence) per vertex. Returns every vertex's value per column.
    pub(crate) fn solve(&self, values: &[Vec<f64>], source: Option<&[Vec<f64>]>) -> Vec<Vec<f64>> {
        let rhs = dirichlet_rhs(self.weights, &self.constrained, values, source);
        self.solve_rhs(rhs)
    }
}

/// Right-hand sides for [`System::solve_rhs`] from Dirichlet values and sources, coupling through
/// `weights` (which may belong to a mesh with extra vertices, e.g. the cut band's seam copies: only the
/// first `constrained.len()` rows are formed).
pub(crate) fn dirichlet_rhs(
    weights: &Weights,
    constrained: &[bool],
    values: &[Vec<f64>],
    source: Option<&[Vec<f64>]>,
) -> Vec<Vec<f64>> {
    let n = constrained.len();
    let mut fixed_value_rows = Vec::with_capacity(values.len());
    for (c, val) in values.iter().enumerate() {
        let mut rhs = vec![0.0; n];
        for i in 0..n {
            rhs[i] = if constrained[i] {
                val[i]
            } else {
                let mut r = source.map_or(0.0, |b| b[c][i]);
                for k in weights.row[i]..weights.row[i + 1] {
                    let j = weights.col[k] as usize;
                    if j >= n || constrained[j] {
                        r += weights.w[k] * val[j];
                    }
                }
                r
            };
        }
        fixed_value_rows.push(rhs);
    }
    fixed_value_rows
}
