//! §3.5: the outer wall by Poisson reconstruction (Eq. 3.9–3.10), exact offsets (Eq. 3.11–3.12), and
//! the closed solid (rims filled, inner wall reversed).

use super::laplacian::{cotangent_weights, Pattern, System};
use super::LithoError;
use crate::mesh::vector::{cross, dot, norm, sub};
use crate::mesh::TriMesh;

/// Area-weighted unit vertex normals.
pub(crate) fn vertex_normals(mesh: &TriMesh) -> Vec<[f64; 3]> {
    let mut n = vec![[0.0; 3]; mesh.positions.len()];
    for (f, t) in mesh.triangles.iter().enumerate() {
        let [a, b, c] = mesh.corners(f);
        let fn_ = cross(sub(b, a), sub(c, a));
        for &v in t {
            for k in 0..3 {
                n[v as usize][k] += fn_[k];
            }
        }
    }
    for v in &mut n {
        let l = norm(*v);
        *v = if l > 0.0 { v.map(|c| c / l) } else { [0.0; 3] };
    }
    n
}

/// The outer wall's positions and how they were placed.
#[derive(Clone, Debug)]
pub struct OuterWall {
    /// One outer vertex per surface vertex, `thickness[i]` from it along its normal.
    pub positions: Vec<[f64; 3]>,
    /// Offset direction of each vertex (unit, or scaled so its normal component is 1).
    pub directions: Vec<[f64; 3]>,
    /// Vertices placed along the Poisson direction of Eq. 3.11 because the straight normal offset
    /// folded a face there.
    pub poisson_vertices: usize,
}

/// The reconstructed direction may lean at most this far from the normal (cos 60°): past it, the
/// 1/(e·n) stretch that keeps the wall's normal thickness would grow without bound.
const MIN_LEAN_COS: f64 = 0.5;
/// An outer face whose area (projected on the inner face's normal) shrinks below this fraction of
/// the inner face's, or turns over, counts as folded.
const FOLD_AREA_RATIO: f64 = 0.05;

/// Eq. 3.9–3.12 on the uncut `surface`, whose boundary loops are `rims`.
///
/// The wall is measured along the inner wall's normal, so each outer vertex goes `thickness[i]` along
/// its vertex normal. That straight offset can only cross itself where the surface curves tighter
/// than the wall is thick; there (the faces it would fold, and their corners) the direction is the
/// paper's Poisson one instead: offsetting each triangle along its normal keeps its gradients (a
/// translation), so the right-hand side of Eq. 3.9 is L·x0 and u = x − x0 solves L u = 0 with the rim
/// values of Eq. 3.10, a smooth field that cannot fold. Its unit direction ê (Eq. 3.11) is stretched
/// by 1/(ê·n), so even there the offset's normal component is the mapped thickness (Eq. 3.12).
/// The Laplacian is only built and factored when some face folds: a smooth shade never needs it.
pub(crate) fn outer_wall(
    surface: &TriMesh,
    thickness: &[f64],
    rims: &[&[u32]],
) -> Result<OuterWall, LithoError> {
    let n = surface.positions.len();
    let normals = vertex_normals(surface);
    let offset = |dirs: &[[f64; 3]]| -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| {
                let p = surface.positions[i];
                [0, 1, 2].map(|k| p[k] + dirs[i][k] * thickness[i])
            })
            .collect()
    };
    let mut directions = normals.clone();
    let straight = offset(&directions);
    let mut folded = vec![false; n];
    for t in &surface.triangles {
        let [a, b, c] = t.map(|v| surface.positions[v as usize]);
        let [p, q, r] = t.map(|v| straight[v as usize]);
        let inner = cross(sub(b, a), sub(c, a));
        let outer = cross(sub(q, p), sub(r, p));
        if dot(inner, outer) <= FOLD_AREA_RATIO * dot(inner, inner) {
            for &v in t {
                folded[v as usize] = true;
            }
        }
    }
    let mut poisson_vertices = 0;
    if folded.iter().any(|&f| f) {
        let mut cols = vec![vec![0.0; n]; 3];
        for rim in rims {
            for &v in *rim {
                for (k, col) in cols.iter_mut().enumerate() {
                    col[v as usize] = normals[v as usize][k] * thickness[v as usize];
                    // Eq. 3.10
                }
            }
        }
        let weights = cotangent_weights(surface);
        let pattern = Pattern::new(&weights, &surface.positions)?;
        let mut fixed = vec![false; n];
        for &v in rims.iter().flat_map(|r| r.iter()) {
            fixed[v as usize] = true;
        }
        let u = System::new(&weights, &pattern, fixed)?.solve(&cols, None);
        for i in (0..n).filter(|&i| folded[i]) {
            let e = [u[0][i], u[1][i], u[2][i]]; // Eq. 3.11
            let el = norm(e);
            let lean = if el > 1e-12 { dot(e, normals[i]) / el } else { 0.0 };
            if lean >= MIN_LEAN_COS {
                directions[i] = e.map(|c| c / el / lean);
                poisson_vertices += 1;
            }
        }
    }
    let positions = if poisson_vertices > 0 { offset(&directions) } else { straight };
    Ok(OuterWall { positions, directions, poisson_vertices })
}

/// The ray x + t·d (t ≥ 0) against triangle (a, b, c): the t of the hit, with a little slack at the
/// edges so a ray through a shared vertex or edge is not lost between two faces.
fn ray_hit(x: [f64; 3], d: [f64; 3], tri: [[f64; 3]; 3]) -> Option<f64> {
    let [a, b, c] = tri;
    let (e1, e2) = (sub(b, a), sub(c, a));
    let pv = cross(d, e2);
    let det = dot(e1, pv);
    if det.abs() < 1e-300 {
        return None;
    }
    let tv = sub(x, a);
    let u = dot(tv, pv) / det;
    let qv = cross(tv, e1);
    let v = dot(d, qv) / det;
    const SLACK: f64 = 1e-9;
    if u < -SLACK || v < -SLACK || u + v > 1.0 + SLACK {
        return None;
    }
    let t = dot(e2, qv) / det;
    (t >= 0.0).then_some(t)
}

/// How far the built wall, measured along the inner wall's normal, is from the mapped thickness.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct WallError {
    /// Inner-wall vertices measured (those more than `rim_margin_mm` from both rims).
    pub samples: usize,
    /// Samples whose normal ray found no outer wall nearby.
    pub unmeasured: usize,
    /// Measured minus target, mm: smallest.
    pub min_mm: f64,
    /// Measured minus target, mm: 1st percentile.
    pub p1_mm: f64,
    /// Measured minus target, mm: 99th percentile.
    pub p99_mm: f64,
    /// Measured minus target, mm: largest.
    pub max_mm: f64,
    /// Largest |measured − target| / target.
    pub worst_relative: f64,
    /// The build fails when `worst_relative` exceeds this (or a sample is unmeasured).
    pub bound_relative: f64,
    /// Samples closer than this to a rim are not counted (the rim strip closes the wall there).
    pub rim_margin_mm: f64,
    /// Where the worst sample is on the flat map, mm: around from the seam, up from the bottom rim.
    pub worst_at_mm: [f64; 2],
    /// The worst sample's offset leans off its normal: the straight offset folded there, because
    /// the surface bends tighter than the wall is thick.
    pub worst_leans: bool,
}

impl WallError {
    /// Where the worst sample is and, when the geometry says, why: for an error message.
    pub fn worst_place(&self) -> String {
        let [x, y] = self.worst_at_mm;
        let why = if self.worst_leans {
            ", where the surface bends tighter than the wall is thick (a crease or groove)"
        } else {
            ""
        };
        format!("{x:.1} mm around from the seam and {y:.1} mm up from the bottom rim of the flat map{why}")
    }
}

/// The wall error bound: 2 % of the mapped thickness.
pub(crate) const WALL_ERROR_BOUND: f64 = 0.02;
/// Rim margin of the wall measurement, mm.
pub(crate) const RIM_MARGIN_MM: f64 = 1.0;

/// Measure the wall of a grid band: from each inner vertex along its normal to the first outer face
/// in the grid cells around it (enough cells to reach as far as its offset leans).
pub fn wall_error(
    band: &TriMesh,
    outer: &OuterWall,
    thickness: &[f64],
    grid: &super::grid::GridSize,
) -> WallError {
    use rayon::prelude::*;
    let normals = vertex_normals(band);
    let (cols, rows) = (grid.cols, grid.rows);
    let margin_rows = (RIM_MARGIN_MM / grid.cell_mm[1]).floor() as usize + 1;
    let cell = grid.cell_mm[0].min(grid.cell_mm[1]);
    let measured: Vec<(f64, f64, [f64; 2], bool)> = (margin_rows..rows.saturating_sub(margin_rows))
        .into_par_iter()
        .flat_map_iter(|j| (0..cols).map(move |i| (i, j)))
        .map(|(i, j)| {
            let v = grid.index(i, j) as usize;
            let (x, nv, d) = (band.positions[v], normals[v], thickness[v]);
            let dir = outer.directions[v];
            let along = dot(dir, nv);
            let lateral = norm(sub(dir, nv.map(|c| c * along))) * d;
            let r = ((lateral / cell).ceil() as usize + 1).min(cols / 2).min(12);
            let mut best: Option<f64> = None;
            for jj in j.saturating_sub(r)..(j + r).min(rows - 1) {
                for di in 0..=2 * r {
                    let ii = (i + cols * 2 + di - r) % cols;
                    let f0 = 2 * (jj * cols + ii);
                    for f in [f0, f0 + 1] {
                        let tri = band.triangles[f].map(|w| outer.positions[w as usize]);
                        if let Some(t) = ray_hit(x, nv, tri) {
                            best = Some(best.map_or(t, |b: f64| b.min(t)));
                        }
                    }
                }
            }
            // An unmeasured sample is the worst there is.
            let (error, relative) = best.map_or((f64::NAN, f64::INFINITY), |t| (t - d, (t - d).abs() / d));
            (error, relative, [i as f64 * grid.cell_mm[0], j as f64 * grid.cell_mm[1]], lateral > 1e-3 * d)
        })
        .collect();
    let samples = measured.len();
    let unmeasured = measured.iter().filter(|m| m.0.is_nan()).count();
    let mut err: Vec<f64> = measured.iter().filter(|m| !m.0.is_nan()).map(|m| m.0).collect();
    let worst = measured.iter().filter(|m| !m.0.is_nan()).max_by(|a, b| a.1.total_cmp(&b.1));
    let worst_relative = worst.map_or(0.0, |m| m.1);
    let (worst_at_mm, worst_leans) =
        measured.iter().max_by(|a, b| a.1.total_cmp(&b.1)).map_or(([0.0; 2], false), |m| (m.2, m.3));
    let mut at = |p: f64| {
        if err.is_empty() {
            return 0.0;
        }
        let k = ((err.len() - 1) as f64 * p).round() as usize;
        *err.select_nth_unstable_by(k, f64::total_cmp).1
    };
    let (min_mm, p1_mm, p99_mm, max_mm) = (at(0.0), at(0.01), at(0.99), at(1.0));
    WallError {
        samples,
        unmeasured,
        min_mm,
        p1_mm,
        p99_mm,
        max_mm,
        worst_relative,
        bound_relative: WALL_ERROR_BOUND,
        rim_margin_mm: RIM_MARGIN_MM,
        worst_at_mm,
        worst_leans,
    }
}

/// The closed solid: inner wall (surface reversed, facing the axis), outer wall, and rim strips joining
/// them along every boundary edge. Vertices 0..n are the inner wall, n..2n the outer wall.
pub fn close(surface: &TriMesh, outer: &[[f64; 3]], boundary_edges: &[[u32; 2]]) -> TriMesh {
    let n = surface.positions.len() as u32;
    let mut positions = Vec::with_capacity(2 * n as usize);
    positions.extend_from_slice(&surface.positions);
    positions.extend_from_slice(outer);
    let mut triangles = Vec::with_capacity(2 * surface.triangles.len() + 2 * boundary_edges.len());
    triangles.extend(surface.triangles.iter().map(|&[a, b, c]| [a, c, b]));
    triangles.extend(surface.triangles.iter().map(|&[a, b, c]| [a + n, b + n, c + n]));
    // A boundary edge a→b of the surface is b→a on the reversed inner wall and a'→b' outside, so the
    // rim quad runs a→b and b'→a'.
    for &[a, b] in boundary_edges {
        triangles.push([a, b, b + n]);
        triangles.push([a, b + n, a + n]);
    }
    TriMesh::new(positions, triangles)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{shapes, topology};

    /// Faces of `surface` whose outer copy (vertex i at `outer[i]`) shrinks or turns over.
    fn folded_faces(surface: &TriMesh, outer: &[[f64; 3]]) -> usize {
        surface
            .triangles
            .iter()
            .filter(|t| {
                let [a, b, c] = t.map(|v| surface.positions[v as usize]);
                let [p, q, r] = t.map(|v| outer[v as usize]);
                let inner = cross(sub(b, a), sub(c, a));
                dot(inner, cross(sub(q, p), sub(r, p))) <= FOLD_AREA_RATIO * dot(inner, inner)
            })
            .count()
    }

    #[test]
    fn a_groove_tighter_than_the_wall_takes_the_poisson_direction_keeping_the_normal_thickness() {
        // A V-groove 1.5 mm deep and 3 mm wide round a cylinder, walls 2.4 mm: the straight normal
        // offset of its flanks crosses itself.
        let profile = [(40.0, 0.0), (40.0, 30.0), (38.5, 31.5), (40.0, 33.0), (40.0, 60.0)];
        let surface = shapes::revolve(&profile, 120, 8);
        let [a, b] = topology::check_lampshade(&surface).unwrap();
        let thickness = vec![2.4; surface.vertex_count()];
        let normals = vertex_normals(&surface);
        let straight: Vec<[f64; 3]> = (0..surface.vertex_count())
            .map(|i| [0, 1, 2].map(|k| surface.positions[i][k] + 2.4 * normals[i][k]))
            .collect();
        assert!(folded_faces(&surface, &straight) > 0, "the groove should fold a straight offset");
        let wall = outer_wall(&surface, &thickness, &[&a, &b]).unwrap();
        assert!(wall.poisson_vertices > 0);
        let mut turned = 0;
        for (i, (&n, &d)) in normals.iter().zip(&wall.directions).enumerate() {
            // Eq. 3.12 with the 1/(e·n) stretch: every offset's component along the normal is the wall.
            let along = dot(sub(wall.positions[i], surface.positions[i]), n);
            assert!((along - 2.4).abs() < 1e-9, "vertex {i}: {along} along the normal");
            // A turned direction leans no more than 60° from the normal.
            if norm(sub(d, n)) > 1e-12 {
                turned += 1;
                assert!(norm(d) <= 1.0 / MIN_LEAN_COS + 1e-9, "vertex {i}: stretch {}", norm(d));
            }
        }
        assert_eq!(turned, wall.poisson_vertices);
        // Not asserted: that the groove's outer wall no longer folds. With the thickness kept along
        // the normal, a groove narrower than about √2 walls folds whatever the direction (each
        // flank's copy lies in its own offset plane, and those planes cross inside the groove), so
        // generate refuses such a shade with a wall error (73 % off here, at a 0.5 mm grid).
    }
}
