//! §3.3.2–3.3.3: flatten the opened band onto a rectangle (Eq. 3.1–3.5) and measure the distortion.

use super::cut::Cut;
use super::laplacian::{dirichlet_rhs, Pattern, System, Weights};
use super::orient::axis_point;
use super::LithoError;
use crate::mesh::vector::{cross, dot, norm, sub};
use crate::mesh::TriMesh;

/// min, 5th percentile, median, 95th percentile and max of a sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Stats {
    /// Smallest value.
    pub min: f64,
    /// 5th percentile.
    pub p5: f64,
    /// Median.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
    /// Largest value.
    pub max: f64,
}

impl Stats {
    /// Stats of `values` (NaNs dropped); all zero when empty.
    pub fn of(mut values: Vec<f64>) -> Self {
        values.retain(|v| v.is_finite());
        if values.is_empty() {
            return Self::default();
        }
        let last = values.len() - 1;
        // Selection, not a sort: five order statistics of 10⁶ values in linear time.
        let mut at = |p: f64| {
            let k = (last as f64 * p).round() as usize;
            *values.select_nth_unstable_by(k, f64::total_cmp).1
        };
        let (min, p5, median, p95, max) = (at(0.0), at(0.05), at(0.5), at(0.95), at(1.0));
        Self { min, p5, median, p95, max }
    }
}

/// How much the flat map stretches each triangle.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Distortion {
    /// Flat area / surface area per triangle (1 = area kept).
    pub area_ratio: Stats,
    /// Larger singular value σ1 of each triangle's map.
    pub sigma1: Stats,
    /// Smaller singular value σ2.
    pub sigma2: Stats,
    /// σ1 / σ2 (1 = no shear or anisotropic stretch).
    pub sigma_ratio: Stats,
}

/// The flat map of a cut band.
#[derive(Clone, Debug)]
pub struct Flat {
    /// 2-D coordinates per cut-mesh vertex; the rectangle is centred at the origin, +x right, +y up.
    pub uv: Vec<[f64; 2]>,
    /// Rectangle size (L, D) in mm.
    pub size: [f64; 2],
    /// Triangles whose flat image is inverted or degenerate (0 after a successful flatten).
    pub flipped: usize,
    /// Whether the periodic fallback ([`periodic_map`]) was used because the paper's map inverted triangles.
    pub fallback: bool,
    /// Distortion statistics.
    pub distortion: Distortion,
}

fn chord(mesh: &TriMesh, chain: &[u32], axes: [usize; 2]) -> f64 {
    chain
        .windows(2)
        .map(|w| {
            let (a, b) = (mesh.positions[w[0] as usize], mesh.positions[w[1] as usize]);
            ((b[axes[0]] - a[axes[0]]).powi(2) + (b[axes[1]] - a[axes[1]]).powi(2)).sqrt()
        })
        .sum()
}

/// Eq. 3.2 (S_a, S_b: top and bottom lengths in x–z) and Eq. 3.4 (S_l, S_r: seam lengths in y–z).
pub(crate) fn boundary_lengths(cut: &Cut) -> [f64; 4] {
    let m = &cut.mesh;
    [
        chord(m, &cut.top, [0, 2]),
        chord(m, &cut.bottom, [0, 2]),
        chord(m, &cut.left, [1, 2]),
        chord(m, &cut.right, [1, 2]),
    ]
}

/// Signed area of a flat triangle.
fn flat_area(uv: &[[f64; 2]], t: [u32; 3]) -> f64 {
    let [a, b, c] = t.map(|v| uv[v as usize]);
    0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
}

/// Count flat triangles with non-positive area (the map keeps counter-clockwise faces CCW).
pub fn flipped_count(mesh: &TriMesh, uv: &[[f64; 2]]) -> usize {
    mesh.triangles.iter().filter(|&&t| flat_area(uv, t).is_nan() || flat_area(uv, t) <= 0.0).count()
}

/// Per-triangle area ratio and singular values of the surface → flat map.
pub fn distortion(mesh: &TriMesh, uv: &[[f64; 2]]) -> Distortion {
    let mut area = Vec::with_capacity(mesh.triangles.len());
    let mut s1 = Vec::with_capacity(mesh.triangles.len());
    let mut s2 = Vec::with_capacity(mesh.triangles.len());
    let mut ratio = Vec::with_capacity(mesh.triangles.len());
    for [det, a, b] in (0..mesh.face_count()).filter_map(|f| face_stretch(mesh, uv, f)) {
        area.push(det);
        s1.push(a);
        s2.push(b);
        ratio.push(if b > 0.0 { a / b } else { f64::INFINITY });
    }
    Distortion {
        area_ratio: Stats::of(area),
        sigma1: Stats::of(s1),
        sigma2: Stats::of(s2),
        sigma_ratio: Stats::of(ratio),
    }
}

/// σ1/σ2 of each triangle's surface → flat map (1 = shape kept), `NaN` for a degenerate triangle.
pub(crate) fn sigma_ratios(mesh: &TriMesh, uv: &[[f64; 2]]) -> Vec<f64> {
    (0..mesh.face_count())
        .map(|f| match face_stretch(mesh, uv, f) {
            Some([_, a, b]) if b > 0.0 => a / b,
            Some(_) => f64::INFINITY,
            None => f64::NAN,
        })
        .collect()
}

/// Face `f`'s Jacobian determinant (flat / surface area) and singular values σ1 ≥ σ2; `None` for a
/// degenerate triangle.
fn face_stretch(mesh: &TriMesh, uv: &[[f64; 2]], f: usize) -> Option<[f64; 3]> {
    let t = mesh.triangles[f];
    let [p0, p1, p2] = mesh.corners(f);
    let e1 = sub(p1, p0);
    let l1 = norm(e1);
    let n = cross(e1, sub(p2, p0));
    let a3 = norm(n);
    if !(l1 > 0.0 && a3 > 1e-300) {
        return None;
    }
    // Local orthonormal frame of the triangle: q1 = (l1, 0), q2 = (qx, qy).
    let ex = e1.map(|c| c / l1);
    let ey = cross(n.map(|c| c / a3), ex);
    let d2 = sub(p2, p0);
    let (qx, qy) = (dot(d2, ex), dot(d2, ey));
    let [f0, f1, f2] = t.map(|v| uv[v as usize]);
    let (u1, u2) = ([f1[0] - f0[0], f1[1] - f0[1]], [f2[0] - f0[0], f2[1] - f0[1]]);
    // J = F Q⁻¹ with Q = [[l1, qx], [0, qy]].
    let j00 = u1[0] / l1;
    let j10 = u1[1] / l1;
    let j01 = (u2[0] - j00 * qx) / qy;
    let j11 = (u2[1] - j10 * qx) / qy;
    let det = j00 * j11 - j01 * j10;
    let fro = j00 * j00 + j01 * j01 + j10 * j10 + j11 * j11;
    let disc = ((fro * fro - 4.0 * det * det).max(0.0)).sqrt();
    let a = ((fro + disc) / 2.0).sqrt();
    let b = ((fro - disc).max(0.0) / 2.0).sqrt();
    Some([det, a, b])
}

/// Eq. 3.1: the divergence b of the per-triangle "unrolled x" field. Each triangle, turned upright to
/// face the viewer, has x increasing along its horizontal tangent t = normalize(P(y × r)) (r from the
/// axis, P the projection onto the triangle); b_i = Σ_t A_t ∇φ_i · t.
fn x_divergence(mesh: &TriMesh, c0: [f64; 3], c1: [f64; 3]) -> Vec<f64> {
    let mut b = vec![0.0; mesh.positions.len()];
    for (f, t) in mesh.triangles.iter().enumerate() {
        let p = mesh.corners(f);
        let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
        let a2 = norm(n);
        if a2.is_nan() || a2 <= 1e-300 {
            continue;
        }
        let nh = n.map(|c| c / a2);
        let m = [0, 1, 2].map(|k| (p[0][k] + p[1][k] + p[2][k]) / 3.0);
        let ap = axis_point(c0, c1, m[1]);
        let r = [m[0] - ap[0], 0.0, m[2] - ap[2]];
        // y × r, the direction of increasing angle (+x at the front).
        let tang = [r[2], 0.0, -r[0]];
        let mut g = sub(tang, nh.map(|c| c * dot(tang, nh)));
        let gl = norm(g);
        if gl.is_nan() || gl <= 1e-12 * norm(tang).max(1e-300) {
            continue;
        }
        g = g.map(|c| c / gl);
        for k in 0..3 {
            // A ∇φ_k = ½ n̂ × (p_{k+2} − p_{k+1}).
            let e = sub(p[(k + 2) % 3], p[(k + 1) % 3]);
            b[t[k] as usize] += 0.5 * dot(cross(nh, e), g);
        }
    }
    b
}

fn arg_best(mesh: &TriMesh, chain: &[u32], key: impl Fn([f64; 3]) -> f64) -> u32 {
    // Interior of the chain only: its ends are seam corners, fixed already.
    let inner = if chain.len() > 2 { &chain[1..chain.len() - 1] } else { chain };
    inner
        .iter()
        .copied()
        .max_by(|&a, &b| key(mesh.positions[a as usize]).total_cmp(&key(mesh.positions[b as usize])))
        .unwrap_or(chain[0])
}

/// Flatten `cut` (paper frame). `surface_weights` and `pattern` are the uncut surface's Laplacian
/// weights and analysed pattern. Both systems live on the uncut band: Eq. 3.1 with the seam vertices
/// fixed (the cut mesh's couplings give each side its own value), and Eq. 3.3 with the loops fixed, so
/// the two copies of a seam vertex get one height. The loop-fixed system is returned for callers that
/// solve on it again.
pub fn flatten<'w>(
    cut: &Cut,
    surface: &TriMesh,
    surface_weights: &'w Weights,
    pattern: &'w Pattern,
    surface_bottom: &[u32],
    surface_top: &[u32],
) -> Result<(Flat, System<'w>), LithoError> {
    let m = &cut.mesh;
    let n = m.positions.len();
    let [sa, sb, sl, sr] = boundary_lengths(cut);
    let half_l = (sa + sb) / 4.0;
    let half_d = (sl + sr) / 4.0;
    if !(half_l > 0.0 && half_d > 0.0) {
        return Err(LithoError::Degenerate("the surface has zero width or height".into()));
    }
    let (c0, c1) = super::cut::loop_centroids(surface, surface_bottom, surface_top);

    // Eq. 3.1 with the seam sides and p5..p10 fixed (§3.3.2).
    let mut fixed = vec![false; n];
    let mut xval = vec![0.0; n];
    for &v in &cut.left {
        fixed[v as usize] = true;
        xval[v as usize] = -half_l;
    }
    for &v in &cut.right {
        fixed[v as usize] = true;
        xval[v as usize] = half_l;
    }
    // p5..p10: the loop vertices leftmost (−x), rightmost (+x) and at the front (+z) as seen from the
    // axis, i.e. by direction rather than raw coordinate, so a lobed rim cannot pull them off their
    // quarter of the circumference.
    let toward = |dir: [f64; 2]| {
        move |p: [f64; 3]| {
            let a = axis_point(c0, c1, p[1]);
            let (rx, rz) = (p[0] - a[0], p[2] - a[2]);
            (rx * dir[0] + rz * dir[1]) / (rx * rx + rz * rz).sqrt().max(1e-300)
        }
    };
    let p5 = arg_best(m, &cut.top, toward([-1.0, 0.0]));
    let p6 = arg_best(m, &cut.top, toward([1.0, 0.0]));
    let p7 = arg_best(m, &cut.bottom, toward([1.0, 0.0]));
    let p8 = arg_best(m, &cut.bottom, toward([-1.0, 0.0]));
    let p9 = arg_best(m, &cut.top, toward([0.0, 1.0]));
    let p10 = arg_best(m, &cut.bottom, toward([0.0, 1.0]));
    for (v, x) in [
        (p5, -half_l / 2.0),
        (p8, -half_l / 2.0),
        (p6, half_l / 2.0),
        (p7, half_l / 2.0),
        (p9, 0.0),
        (p10, 0.0),
    ] {
        if !fixed[v as usize] {
            fixed[v as usize] = true;
            xval[v as usize] = x;
        }
    }
    let b = x_divergence(m, c0, c1);
    let ns = surface.positions.len();
    let mut rims = vec![false; ns];
    for &v in surface_bottom.iter().chain(surface_top) {
        rims[v as usize] = true;
    }
    // Copies come after the surface's vertices, so the first ns flags are the seam + p5..p10 set.
    let x_fixed: Vec<bool> = fixed[..ns].to_vec();
    let mut rhs =
        dirichlet_rhs(surface_weights, &x_fixed, &[xval.clone()], Some(&[b])).pop().unwrap_or_default();
    // The uncut couplings gave every seam neighbour the left value −L/2; a neighbour that the cut
    // attached to the copy sees +L/2 instead. Each free vertex touches only one of the two.
    for (i, o, c) in edges_to_seam_copies(cut, ns) {
        if !x_fixed[i as usize] {
            rhs[i as usize] += surface_weights.between(i, o) * (xval[c as usize] - xval[o as usize]);
        }
    }
    let rhs = vec![rhs];
    // Two independent factorisations of one pattern: one per core.
    let (xs, surface_system) = rayon::join(
        || System::new(surface_weights, pattern, x_fixed),
        || System::new(surface_weights, pattern, rims),
    );
    let (xs, surface_system) = (xs?, surface_system?);
    let mut x = xs.solve_rhs(rhs).pop().unwrap_or_default();
    drop(xs);
    x.extend_from_slice(&xval[ns..]);

    // Eq. 3.3–3.5: Δy harmonic, top at +D/2 and bottom at −D/2.
    let mut dy = vec![0.0; ns];
    for &v in surface_top {
        dy[v as usize] = half_d - surface.positions[v as usize][1];
    }
    for &v in surface_bottom {
        dy[v as usize] = -half_d - surface.positions[v as usize][1];
    }
    let dy = surface_system.solve(&[dy], None).pop().unwrap_or_default();
    let uv: Vec<[f64; 2]> = (0..n)
        .map(|c| {
            let o = cut.original[c] as usize;
            [x[c], surface.positions[o][1] + dy[o]]
        })
        .collect();
    let flipped = flipped_count(m, &uv);
    let size = [2.0 * half_l, 2.0 * half_d];
    if flipped == 0 && uv.iter().all(|p| p[0].is_finite() && p[1].is_finite()) {
        let distortion = distortion(m, &uv);
        return Ok((Flat { uv, size, flipped, fallback: false, distortion }, surface_system));
    }
    let uv = periodic_map(cut, surface_weights, &surface_system, half_l, half_d);
    let flipped = flipped_count(m, &uv);
    let distortion = distortion(m, &uv);
    Ok((Flat { uv, size, flipped, fallback: true, distortion }, surface_system))
}

/// x and y of the rims' vertices (cut-mesh indices) on the rectangle's bottom and top, by chord
/// length from the left corner to the right; 0 elsewhere.
fn rims_on_rectangle(cut: &Cut, half_l: f64, half_d: f64) -> (Vec<f64>, Vec<f64>) {
    let m = &cut.mesh;
    let n = m.positions.len();
    let mut xv = vec![0.0; n];
    let mut yv = vec![0.0; n];
    for (chain, y) in [(&cut.bottom, -half_d), (&cut.top, half_d)] {
        let len: Vec<f64> = std::iter::once(0.0)
            .chain(chain.windows(2).scan(0.0, |s, w| {
                *s += norm(sub(m.positions[w[1] as usize], m.positions[w[0] as usize]));
                Some(*s)
            }))
            .collect();
        let total = len.last().copied().unwrap_or(0.0).max(1e-300);
        for (i, &v) in chain.iter().enumerate() {
            xv[v as usize] = -half_l + 2.0 * half_l * len[i] / total;
            yv[v as usize] = y;
        }
    }
    (xv, yv)
}

/// Fallback when the paper's map folds: the rims pinned to the rectangle's bottom and top by chord
/// length, the seam left free with a jump of one width L across it, positive weights inside. This is
/// a periodic Tutte map of the band onto the L × D cylinder, which cannot fold (Gortler, Gotsman and
/// Thurston 2006, discrete one-forms); its seam is a curve, as the conformal map's is, and
/// [`super::grid::lift`] wraps across it. `rims_system` is the surface's Laplacian with the rims
/// fixed, Eq. 3.3's system, already factored: the fallback costs a solve, not a factorisation.
pub fn periodic_map(
    cut: &Cut,
    surface_weights: &Weights,
    rims_system: &System,
    half_l: f64,
    half_d: f64,
) -> Vec<[f64; 2]> {
    let ns = surface_weights.row.len() - 1;
    let (xv, yv) = rims_on_rectangle(cut, half_l, half_d);
    let rims = rims_system.constrained();
    let mut rhs = dirichlet_rhs(surface_weights, rims, &[xv, yv], None);
    // x jumps by L from a seam vertex o to its copy: a vertex p the cut attached to the copy sees o
    // at x_o + L, so the edge moves w·L to p's row and −w·L to o's (the same edge seen from o).
    let width = 2.0 * half_l;
    for (p, o, _) in edges_to_seam_copies(cut, ns) {
        let w = surface_weights.between(p, o);
        if !rims[p as usize] {
            rhs[0][p as usize] += w * width;
        }
        if !rims[o as usize] {
            rhs[0][o as usize] -= w * width;
        }
    }
    let sol = rims_system.solve_rhs(rhs);
    (0..cut.mesh.positions.len())
        .map(|c| {
            let o = cut.original[c] as usize;
            let jump = if c >= ns { width } else { 0.0 };
            [sol[0][o] + jump, sol[1][o]]
        })
        .collect()
}

/// Which flat map the band gets.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Flattening {
    /// The paper's map (Eq. 3.1–3.5): x unrolled around the axis, y moved harmonically onto the rims.
    #[default]
    Paper,
    /// Angle-preserving: the photo keeps its shape and changes scale with the radius.
    Conformal,
}

setting_words!(Flattening, "flattening", { Paper => "paper", Conformal => "conformal" });

/// The flat map `how` of the cut band: the paper's (Eq. 3.1–3.5, [`flatten`]) or [`conformal`].
pub fn flat_map(
    how: Flattening,
    cut: &Cut,
    surface: &TriMesh,
    surface_weights: &Weights,
    pattern: &Pattern,
    surface_bottom: &[u32],
    surface_top: &[u32],
) -> Result<Flat, LithoError> {
    match how {
        Flattening::Paper => {
            flatten(cut, surface, surface_weights, pattern, surface_bottom, surface_top).map(|(flat, _)| flat)
        }
        Flattening::Conformal => {
            conformal(cut, surface, surface_weights, pattern, surface_bottom, surface_top)
        }
    }
}

/// Each edge the cut moved onto a seam copy, once: (p, o, c) with p a surface vertex beside the seam
/// and c the copy of seam vertex o that p's faces now use. Both maps put the seam's jump on these.
fn edges_to_seam_copies(cut: &Cut, ns: usize) -> Vec<(u32, u32, u32)> {
    let mut seen = std::collections::HashSet::new();
    let mut edges = Vec::new();
    for t in &cut.mesh.triangles {
        for &c in t.iter().filter(|&&c| c as usize >= ns) {
            let o = cut.original[c as usize];
            for &p in t.iter().filter(|&&p| (p as usize) < ns && p != o) {
                if seen.insert((p, o)) {
                    edges.push((p, o, c));
                }
            }
        }
    }
    edges
}

/// The angle-preserving flat map of the band (`--flatten conformal`).
///
/// v is harmonic with the bottom rim at 0 and the top rim at 1; u is its harmonic conjugate: harmonic
/// with free (Neumann) rims and a jump of the period P across the seam, where P is v's discrete flux
/// from one rim to the other — the only period for which |∇u| = |∇v| (Cauchy–Riemann). The band is then
/// conformally a P × 1 rectangle, scaled by s = √(A/P) to keep the surface's area A. The rims are the
/// rectangle's bottom and top; the seam becomes a curve whose two sides lie exactly one width apart,
/// so the grid wraps across it ([`super::grid::lift`] looks a width to either side).
pub fn conformal(
    cut: &Cut,
    surface: &TriMesh,
    surface_weights: &Weights,
    pattern: &Pattern,
    surface_bottom: &[u32],
    surface_top: &[u32],
) -> Result<Flat, LithoError> {
    let m = &cut.mesh;
    let ns = surface.positions.len();
    let mut rims = vec![false; ns];
    let mut v_rim = vec![0.0; ns];
    for &i in surface_bottom {
        rims[i as usize] = true;
    }
    for &i in surface_top {
        rims[i as usize] = true;
        v_rim[i as usize] = 1.0;
    }
    let (v, u_system) = rayon::join(
        || {
            System::new(surface_weights, pattern, rims)
                .map(|s| s.solve(&[v_rim], None).pop().unwrap_or_default())
        },
        || {
            // One pinned vertex fixes u's constant; the rest is free (Neumann rims).
            let mut pin = vec![false; ns];
            pin[surface_bottom[0] as usize] = true;
            System::new(surface_weights, pattern, pin)
        },
    );
    let (v, u_system) = (v?, u_system?);
    let w = surface_weights;
    // The flux of ∇v through the bottom rim: Σ over rim vertices of the pull of their neighbours.
    let flux = |rim: &[u32], at: f64| -> f64 {
        rim.iter()
            .map(|&i| {
                let (r0, r1) = (w.row[i as usize], w.row[i as usize + 1]);
                (r0..r1).map(|k| w.w[k] * (v[w.col[k] as usize] - at)).sum::<f64>()
            })
            .sum()
    };
    let (p_bottom, p_top) = (flux(surface_bottom, 0.0), -flux(surface_top, 1.0));
    let period = 0.5 * (p_bottom + p_top);
    if !(period.is_finite() && period > 0.0) {
        return Err(LithoError::Degenerate(format!("the band's conformal period is {period}")));
    }
    // u jumps by P from a seam vertex to its copy: each edge from a free vertex p to a copy of o
    // moves w·P to the right-hand side of p, and −w·P to that of o (the same edge seen from o).
    let mut rhs = vec![0.0; ns];
    for (p, o, _) in edges_to_seam_copies(cut, ns) {
        let wpo = surface_weights.between(p, o);
        rhs[p as usize] += wpo * period;
        rhs[o as usize] -= wpo * period;
    }
    rhs[surface_bottom[0] as usize] = 0.0;
    let u = u_system.solve_rhs(vec![rhs]).pop().unwrap_or_default();
    let s = (surface.area() / period).sqrt();
    let left_mean = cut.left.iter().map(|&i| u[cut.original[i as usize] as usize]).sum::<f64>()
        / cut.left.len().max(1) as f64;
    let half_w = 0.5 * s * period;
    let uv: Vec<[f64; 2]> = (0..m.positions.len())
        .map(|c| {
            let o = cut.original[c] as usize;
            let jump = if c >= ns { period } else { 0.0 };
            [s * (u[o] + jump - left_mean) - half_w, s * (v[o] - 0.5)]
        })
        .collect();
    let flipped = flipped_count(m, &uv);
    let distortion = distortion(m, &uv);
    Ok(Flat { uv, size: [2.0 * half_w, s], flipped, fallback: false, distortion })
}
