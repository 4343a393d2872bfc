//! §3.5: the outer wall by Poisson reconstruction (Eq. 3.9–3.10), exact offsets (Eq. 3.11–3.12), and
//! the closed solid (rims filled, inner wall reversed).

use super::cut::vertex_faces;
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
/// Rings of neighbours the first Poisson patch takes around the folded faces; a patch whose wall
/// still folds is grown to four times as many rings.
const POISSON_RINGS: usize = 8;

/// Whether face `t`'s outer copy (corners in `outer`) folds against its inner face.
fn folds(surface: &TriMesh, outer: &[[f64; 3]], t: [u32; 3]) -> bool {
    let [a, b, c] = t.map(|v| surface.positions[v as usize]);
    let [p, q, r] = t.map(|v| outer[v as usize]);
    let inner = cross(sub(b, a), sub(c, a));
    let outer = cross(sub(q, p), sub(r, p));
    dot(inner, outer) <= FOLD_AREA_RATIO * dot(inner, inner)
}

/// `seeds` and every vertex within `rings` face rings of them, as flags and a count; `around` is
/// [`vertex_faces`] of `mesh`.
fn patch(mesh: &TriMesh, around: &(Vec<usize>, Vec<u32>), seeds: &[u32], rings: usize) -> (Vec<bool>, usize) {
    let (start, faces) = around;
    let mut inside = vec![false; mesh.vertex_count()];
    let mut frontier: Vec<u32> = seeds.to_vec();
    for &v in seeds {
        inside[v as usize] = true;
    }
    let mut count = seeds.len();
    for _ in 0..rings {
        let mut next = Vec::new();
        for &v in &frontier {
            for &f in &faces[start[v as usize]..start[v as usize + 1]] {
                for w in mesh.triangles[f as usize] {
                    if !inside[w as usize] {
                        inside[w as usize] = true;
                        next.push(w);
                    }
                }
            }
        }
        count += next.len();
        if next.is_empty() {
            break;
        }
        frontier = next;
    }
    (inside, count)
}

/// Eq. 3.9–3.11 on the vertices flagged `free` of the faces `faces` of `surface`: u harmonic with
/// every other vertex of those faces held at `fixed_value`. Returns (vertex, unit direction ê).
fn poisson_directions(
    surface: &TriMesh,
    faces: &[usize],
    free: &[bool],
    fixed_value: impl Fn(usize) -> [f64; 3],
) -> Result<Vec<(usize, [f64; 3])>, LithoError> {
    let mut local = vec![u32::MAX; surface.vertex_count()];
    let mut global: Vec<usize> = Vec::new();
    let triangles: Vec<[u32; 3]> = faces
        .iter()
        .map(|&f| {
            surface.triangles[f].map(|v| {
                if local[v as usize] == u32::MAX {
                    local[v as usize] = global.len() as u32;
                    global.push(v as usize);
                }
                local[v as usize]
            })
        })
        .collect();
    let patch = TriMesh::new(global.iter().map(|&v| surface.positions[v]).collect(), triangles);
    // Every face of a free vertex is in `faces`, so its row of the patch's Laplacian is the band's.
    let fixed: Vec<bool> = global.iter().map(|&v| !free[v]).collect();
    let mut cols = vec![vec![0.0; global.len()]; 3];
    for (i, &v) in global.iter().enumerate() {
        if fixed[i] {
            let x = fixed_value(v);
            for k in 0..3 {
                cols[k][i] = x[k];
            }
        }
    }
    let weights = cotangent_weights(&patch);
    let pattern = Pattern::new(&weights, &patch.positions)?;
    let u = System::new(&weights, &pattern, fixed.clone())?.solve(&cols, None);
    Ok((0..global.len())
        .filter(|&i| !fixed[i])
        .map(|i| (global[i], [u[0][i], u[1][i], u[2][i]])) // Eq. 3.11
        .collect())
}

/// Eq. 3.9–3.12 on the uncut `surface`, whose boundary loops are `rims`.
///
/// The wall is measured along the inner wall's normal, so each outer vertex goes `thickness[i]` along
/// its vertex normal. That straight offset can only cross itself where the surface curves tighter
/// than the wall is thick; there the direction is the paper's Poisson one instead: offsetting each
/// triangle along its normal keeps its gradients (a translation), so the right-hand side of Eq. 3.9
/// is L·x0 and u = x − x0 solves L u = 0 with the rim values of Eq. 3.10, a smooth field that cannot
/// fold. It is solved on a patch a few rings around the folded faces, whose border holds the straight
/// offsets as boundary values beside the rims' where the patch reaches one, and the folded faces'
/// corners take its direction. The patch grows fourfold while that lessens the faces still folded,
/// and past a quarter of the band the solve spans the whole band, as the paper's does; faces no
/// direction unfolds (a groove narrower than the wall, a crease the grid's lift left at a rim) stop
/// the growth instead of paying for it. So a 12 MP photo's million-vertex wall with a few folds
/// costs a patch's solve, not the band's factorisation. The unit direction ê (Eq. 3.11) is stretched
/// by 1/(ê·n), so even there the offset's normal component is the mapped thickness (Eq. 3.12).
pub(crate) fn outer_wall(
    surface: &TriMesh,
    thickness: &[f64],
    rims: &[&[u32]],
) -> Result<OuterWall, LithoError> {
    let n = surface.positions.len();
    let normals = vertex_normals(surface);
    let offset = |i: usize, dir: [f64; 3]| {
        let p = surface.positions[i];
        [0, 1, 2].map(|k| p[k] + dir[k] * thickness[i])
    };
    let mut directions = normals.clone();
    let mut positions: Vec<[f64; 3]> = (0..n).map(|i| offset(i, normals[i])).collect();
    let mut seeds = Vec::new();
    let mut seeded = vec![false; n];
    for t in surface.triangles.iter().filter(|&&t| folds(surface, &positions, t)) {
        for v in t.iter().filter(|&&v| !std::mem::replace(&mut seeded[v as usize], true)) {
            seeds.push(*v);
        }
    }
    if seeds.is_empty() {
        return Ok(OuterWall { positions, directions, poisson_vertices: 0 });
    }
    let mut on_rim = vec![false; n];
    for &v in rims.iter().flat_map(|r| r.iter()) {
        on_rim[v as usize] = true;
    }
    let straight = |v: usize| normals[v].map(|c| c * thickness[v]); // Eq. 3.10 at the rims
    let around = vertex_faces(surface);
    let mut rings = POISSON_RINGS;
    let mut before = usize::MAX;
    loop {
        let (inside, count) = patch(surface, &around, &seeds, rings);
        let whole = 4 * count > n;
        let free: Vec<bool> = if whole {
            on_rim.iter().map(|&r| !r).collect()
        } else {
            (0..n).map(|v| inside[v] && !on_rim[v]).collect()
        };
        let faces: Vec<usize> = if whole {
            (0..surface.face_count()).collect()
        } else {
            (0..surface.face_count())
                .filter(|&f| surface.triangles[f].iter().any(|&v| free[v as usize]))
                .collect()
        };
        for (v, e) in poisson_directions(surface, &faces, &free, straight)? {
            if !seeded[v] {
                continue;
            }
            let el = norm(e);
            let lean = if el > 1e-12 { dot(e, normals[v]) / el } else { 0.0 };
            directions[v] = if lean >= MIN_LEAN_COS { e.map(|c| c / el / lean) } else { normals[v] };
            positions[v] = offset(v, directions[v]);
        }
        let still_folds = faces.iter().filter(|&&f| folds(surface, &positions, surface.triangles[f])).count();
        if whole || still_folds == 0 || still_folds >= before {
            break;
        }
        before = still_folds;
        rings *= 4;
    }
    let poisson_vertices = (0..n).filter(|&v| directions[v] != normals[v]).count();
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

    #[test]
    fn a_dent_folds_the_straight_wall_and_a_patch_around_it_unfolds_it() {
        // A cylinder 0.5 mm a vertex, one vertex pushed 1 mm in: its neighbours' normals tilt toward
        // it and their 2.4 mm offsets cross. The fold is local, so the fix must be too.
        let mut surface = shapes::cylinder(40.0, 40.0, 500, 80);
        let dent = (0..surface.vertex_count())
            .min_by(|&a, &b| {
                let d = |v: usize| norm(sub(surface.positions[v], [0.0, 20.0, 40.0]));
                d(a).total_cmp(&d(b))
            })
            .unwrap();
        surface.positions[dent][2] -= 1.0;
        let [a, b] = topology::check_lampshade(&surface).unwrap();
        let n = surface.vertex_count();
        let thickness = vec![2.4; n];
        let normals = vertex_normals(&surface);
        let straight: Vec<[f64; 3]> =
            (0..n).map(|i| [0, 1, 2].map(|k| surface.positions[i][k] + 2.4 * normals[i][k])).collect();
        assert!(folded_faces(&surface, &straight) > 0, "the dent should fold a straight offset");
        let wall = outer_wall(&surface, &thickness, &[&a, &b]).unwrap();
        assert_eq!(folded_faces(&surface, &wall.positions), 0);
        // A patch of a few rings turned, not the band: every other vertex keeps its normal exactly.
        assert!(
            wall.poisson_vertices > 0 && wall.poisson_vertices < n / 100,
            "{} of {n}",
            wall.poisson_vertices
        );
        for (i, &d) in wall.directions.iter().enumerate() {
            let along = dot(sub(wall.positions[i], surface.positions[i]), normals[i]);
            assert!((along - 2.4).abs() < 1e-9, "vertex {i}: {along} along the normal");
            if norm(sub(surface.positions[i], surface.positions[dent])) > 10.0 {
                assert_eq!(d, normals[i], "vertex {i}, far from the dent, was turned");
            }
        }
    }
}
