//! Edge topology: boundary loops, manifoldness, orientation checks.
//!
//! Owner: lithophane work (issue 2). The signatures here are what the rest of the crate calls.

use super::TriMesh;
use rayon::prelude::*;

/// Where a mesh's edges are not those of a clean oriented 2-manifold.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EdgeReport {
    /// Edges (a, b) used by exactly one face.
    pub boundary_edges: Vec<[u32; 2]>,
    /// Edges used by more than two faces.
    pub nonmanifold_edges: Vec<[u32; 2]>,
    /// Edges whose two faces traverse them in the same direction (a flipped face).
    pub misoriented_edges: Vec<[u32; 2]>,
}

impl EdgeReport {
    /// True when every edge is shared by exactly two consistently oriented faces.
    pub fn is_closed_manifold(&self) -> bool {
        self.boundary_edges.is_empty()
            && self.nonmanifold_edges.is_empty()
            && self.misoriented_edges.is_empty()
    }
}

/// Each face's half-edges filed under their smaller vertex: `uses[row[v]..row[v + 1]]` are the
/// edges from v to a larger vertex, each as `(larger << 1) | forward` (forward: the face goes from
/// the smaller vertex to the larger), sorted, so the uses of one undirected edge are adjacent.
///
/// A counting sort by the smaller vertex, then each row's few entries sorted, block by block on
/// every core: two passes over the faces instead of a comparison sort of 3F keys, and four bytes a
/// use (a 4M-triangle surface has 12M uses). Vertex ids are below 2^31: a mesh with more vertices
/// would not fit in memory.
fn edges_by_vertex<T: Send>(mesh: &TriMesh, per_block: impl Fn(usize, &[u32], &[u32]) -> T + Sync) -> Vec<T> {
    // Sized by the indices themselves: a malformed face must not make the check panic.
    let n = mesh.triangles.iter().flatten().map(|&v| v as usize + 1).max().unwrap_or(0);
    let mut row = vec![0u32; n + 1];
    for t in &mesh.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            row[a.min(b) as usize + 1] += 1;
        }
    }
    for v in 0..n {
        row[v + 1] += row[v];
    }
    let mut fill = row.clone();
    let mut uses = vec![0u32; mesh.triangles.len() * 3];
    for t in &mesh.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            let at = &mut fill[a.min(b) as usize];
            uses[*at as usize] = (a.max(b) << 1) | (a < b) as u32;
            *at += 1;
        }
    }
    drop(fill);
    // The rows are disjoint: cut them into blocks of vertices, one task per block.
    const BLOCK: usize = 1 << 14;
    let mut blocks: Vec<(usize, &mut [u32])> = Vec::with_capacity(n / BLOCK + 1);
    let mut rest: &mut [u32] = &mut uses;
    for v0 in (0..n).step_by(BLOCK) {
        let v1 = (v0 + BLOCK).min(n);
        let (block, tail) = rest.split_at_mut((row[v1] - row[v0]) as usize);
        blocks.push((v0, block));
        rest = tail;
    }
    blocks
        .into_par_iter()
        .map(|(v0, block)| {
            let v1 = (v0 + BLOCK).min(n);
            let base = row[v0] as usize;
            let rows: Vec<u32> = row[v0..=v1].iter().map(|&r| r - base as u32).collect();
            for v in 0..v1 - v0 {
                block[rows[v] as usize..rows[v + 1] as usize].sort_unstable();
            }
            per_block(v0, &rows, block)
        })
        .collect()
}

/// Call `each(lo, hi, uses)` for every undirected edge of a block from [`edges_by_vertex`].
fn for_each_edge(v0: usize, rows: &[u32], block: &[u32], mut each: impl FnMut(u32, u32, &[u32])) {
    for v in 0..rows.len() - 1 {
        let r = &block[rows[v] as usize..rows[v + 1] as usize];
        let mut i = 0;
        while i < r.len() {
            let mut j = i + 1;
            while j < r.len() && r[j] >> 1 == r[i] >> 1 {
                j += 1;
            }
            each((v0 + v) as u32, r[i] >> 1, &r[i..j]);
            i = j;
        }
    }
}

/// Classify every edge of `mesh`.
pub fn edge_report(mesh: &TriMesh) -> EdgeReport {
    let blocks = edges_by_vertex(mesh, |v0, rows, block| {
        let mut report = EdgeReport::default();
        for_each_edge(v0, rows, block, |lo, hi, uses| match uses.len() {
            1 => report.boundary_edges.push(if uses[0] & 1 == 1 { [lo, hi] } else { [hi, lo] }),
            2 => {
                if uses[0] & 1 == uses[1] & 1 {
                    report.misoriented_edges.push([lo, hi]);
                }
            }
            _ => report.nonmanifold_edges.push([lo, hi]),
        });
        report
    });
    // Blocks in vertex order: the edges come out ordered by (smaller, larger) vertex.
    let mut report = EdgeReport::default();
    for b in blocks {
        report.boundary_edges.extend(b.boundary_edges);
        report.nonmanifold_edges.extend(b.nonmanifold_edges);
        report.misoriented_edges.extend(b.misoriented_edges);
    }
    report
}

/// Number of distinct undirected edges.
pub(crate) fn edge_count(mesh: &TriMesh) -> usize {
    edges_by_vertex(mesh, |v0, rows, block| {
        let mut n = 0;
        for_each_edge(v0, rows, block, |_, _, _| n += 1);
        n
    })
    .into_iter()
    .sum()
}

/// Vertices some face uses.
fn used_vertices(mesh: &TriMesh) -> i64 {
    let mut used = vec![false; mesh.positions.len()];
    for t in &mesh.triangles {
        for &v in t {
            if let Some(u) = used.get_mut(v as usize) {
                *u = true;
            }
        }
    }
    used.iter().filter(|&&u| u).count() as i64
}

/// Euler characteristic from an [`EdgeReport`] of the same mesh, without another pass over the edges
/// (exact when no edge is non-manifold: then E = (3F + boundary edges) / 2).
pub(crate) fn euler_with_report(mesh: &TriMesh, report: &EdgeReport) -> i64 {
    if !report.nonmanifold_edges.is_empty() {
        return euler_characteristic(mesh);
    }
    let e = (3 * mesh.triangles.len() + report.boundary_edges.len()) as i64 / 2;
    used_vertices(mesh) - e + mesh.triangles.len() as i64
}

/// Euler characteristic V − E + F, counting only vertices some face uses.
pub fn euler_characteristic(mesh: &TriMesh) -> i64 {
    let mut used = vec![false; mesh.positions.len()];
    for t in &mesh.triangles {
        for &v in t {
            if let Some(u) = used.get_mut(v as usize) {
                *u = true;
            }
        }
    }
    let v = used.iter().filter(|&&u| u).count() as i64;
    v - edge_count(mesh) as i64 + mesh.triangles.len() as i64
}

/// Number of edge-connected components of faces.
pub fn face_components(mesh: &TriMesh) -> usize {
    // Union–find over vertices: faces sharing a vertex of one component are connected through it,
    // which equals edge-connectivity on a manifold without pinched vertices (checked separately).
    let n = mesh.positions.len();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            p[x as usize] = p[p[x as usize] as usize];
            x = p[x as usize];
        }
        x
    }
    for t in &mesh.triangles {
        let r0 = find(&mut parent, t[0]);
        for &v in &t[1..] {
            let r = find(&mut parent, v);
            if r != r0 {
                parent[r as usize] = r0;
            }
        }
    }
    // One root per component among the vertices faces use (a flag per vertex, not a hash set).
    let mut used = vec![false; n];
    for t in &mesh.triangles {
        for &v in t {
            used[v as usize] = true;
        }
    }
    (0..n as u32).filter(|&v| used[v as usize] && find(&mut parent, v) == v).count()
}

/// Boundary loops in order, each following the faces' orientation (a face's boundary edge a→b is
/// followed by the boundary edge leaving b). Errors on a vertex where two boundary loops touch.
pub(crate) fn boundary_loops(mesh: &TriMesh) -> Result<Vec<Vec<u32>>, TopologyError> {
    let report = edge_report(mesh);
    loops_from_edges(&report.boundary_edges)
}

fn loops_from_edges(edges: &[[u32; 2]]) -> Result<Vec<Vec<u32>>, TopologyError> {
    let mut next: std::collections::HashMap<u32, u32> = std::collections::HashMap::with_capacity(edges.len());
    for &[a, b] in edges {
        if next.insert(a, b).is_some() {
            return Err(TopologyError::PinchedVertex { vertex: a });
        }
    }
    let mut starts: Vec<u32> = next.keys().copied().collect();
    starts.sort_unstable();
    let mut seen: std::collections::HashSet<u32> = std::collections::HashSet::with_capacity(edges.len());
    let mut loops = Vec::new();
    for s in starts {
        if seen.contains(&s) {
            continue;
        }
        let mut lp = vec![s];
        seen.insert(s);
        let mut v = s;
        loop {
            let Some(&w) = next.get(&v) else {
                // An edge ends at a vertex no boundary edge leaves: orientation is broken there.
                return Err(TopologyError::PinchedVertex { vertex: v });
            };
            if w == s {
                break;
            }
            if !seen.insert(w) {
                return Err(TopologyError::PinchedVertex { vertex: w });
            }
            lp.push(w);
            v = w;
        }
        loops.push(lp);
    }
    Ok(loops)
}

/// Why a surface is not an open lampshade band.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum TopologyError {
    /// No faces at all.
    #[error("the surface has no triangles")]
    Empty,
    /// A coordinate is NaN or infinite.
    #[error("vertex {vertex} has a non-finite coordinate")]
    NonFinite {
        /// The offending vertex.
        vertex: usize,
    },
    /// A face refers to a vertex that does not exist or repeats a vertex.
    #[error("face {face} refers to a missing or repeated vertex")]
    BadFace {
        /// The offending face.
        face: usize,
    },
    /// Edges shared by three or more faces.
    #[error(
        "{count} edge(s) shared by more than two triangles (e.g. between vertices {} and {}); a lampshade \
         surface must be a 2-manifold",
        example[0],
        example[1]
    )]
    NonManifoldEdges {
        /// How many such edges.
        count: usize,
        /// One of them.
        example: [u32; 2],
    },
    /// Neighbouring faces with opposite orientation.
    #[error(
        "{count} edge(s) where neighbouring triangles are oriented inconsistently (e.g. between vertices {} \
         and {}); the surface must be an oriented 2-manifold",
        example[0],
        example[1]
    )]
    Misoriented {
        /// How many such edges.
        count: usize,
        /// One of them.
        example: [u32; 2],
    },
    /// Boundary loops touch at a vertex (a bow-tie).
    #[error("boundary loops touch at vertex {vertex}; the surface is not a 2-manifold there")]
    PinchedVertex {
        /// The offending vertex.
        vertex: u32,
    },
    /// Not exactly two boundary loops.
    #[error("{}", loop_count_message(*found))]
    BoundaryLoops {
        /// How many loops were found.
        found: usize,
    },
    /// More than one piece.
    #[error("the surface has {components} separate pieces; a lampshade surface must be one piece")]
    Disconnected {
        /// Number of pieces.
        components: usize,
    },
    /// Two loops but not a band (handles or pinched vertices).
    #[error(
        "Euler characteristic is {euler}, expected 0 for a band between two loops; the surface has handles \
         or pinched vertices"
    )]
    NotABand {
        /// V − E + F.
        euler: i64,
    },
}

impl TopologyError {
    /// The same error told in another numbering's vertex ids: `vertex_from[v]` is the id vertex v
    /// had there (see [`super::reorder`], which keeps faces that name bad vertices unrenumbered).
    pub fn renumbered(self, vertex_from: &[u32]) -> TopologyError {
        let v = |x: u32| vertex_from.get(x as usize).copied().unwrap_or(x);
        match self {
            TopologyError::NonFinite { vertex } => {
                TopologyError::NonFinite { vertex: v(vertex as u32) as usize }
            }
            TopologyError::NonManifoldEdges { count, example } => {
                TopologyError::NonManifoldEdges { count, example: example.map(v) }
            }
            TopologyError::Misoriented { count, example } => {
                TopologyError::Misoriented { count, example: example.map(v) }
            }
            TopologyError::PinchedVertex { vertex } => TopologyError::PinchedVertex { vertex: v(vertex) },
            other => other,
        }
    }
}

fn loop_count_message(found: usize) -> String {
    let what = match found {
        0 => "no boundary loop found (the mesh is closed)".to_string(),
        1 => "1 boundary loop found".to_string(),
        n => format!("{n} boundary loops found"),
    };
    format!("{what}; a lampshade surface needs an open top and bottom (exactly two boundary loops)")
}

/// Check that `mesh` is a lampshade band: finite, one piece, an oriented 2-manifold with exactly two
/// boundary loops and Euler characteristic 0. Returns the two loops (in face orientation).
pub fn check_lampshade(mesh: &TriMesh) -> Result<[Vec<u32>; 2], TopologyError> {
    if mesh.triangles.is_empty() {
        return Err(TopologyError::Empty);
    }
    if let Some(vertex) = mesh.positions.par_iter().position_first(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(TopologyError::NonFinite { vertex });
    }
    let n = mesh.positions.len() as u32;
    if let Some(face) = mesh
        .triangles
        .par_iter()
        .position_first(|t| t.iter().any(|&v| v >= n) || t[0] == t[1] || t[1] == t[2] || t[0] == t[2])
    {
        return Err(TopologyError::BadFace { face });
    }
    // Independent passes over 4M faces: one per core.
    let (report, components) = rayon::join(|| edge_report(mesh), || face_components(mesh));
    if let Some(&example) = report.nonmanifold_edges.first() {
        return Err(TopologyError::NonManifoldEdges { count: report.nonmanifold_edges.len(), example });
    }
    if let Some(&example) = report.misoriented_edges.first() {
        return Err(TopologyError::Misoriented { count: report.misoriented_edges.len(), example });
    }
    let mut loops = loops_from_edges(&report.boundary_edges)?;
    if loops.len() != 2 {
        return Err(TopologyError::BoundaryLoops { found: loops.len() });
    }
    if components != 1 {
        return Err(TopologyError::Disconnected { components });
    }
    let euler = euler_with_report(mesh, &report);
    if euler != 0 {
        return Err(TopologyError::NotABand { euler });
    }
    let b = loops.pop().unwrap_or_default();
    let a = loops.pop().unwrap_or_default();
    Ok([a, b])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    #[test]
    fn cylinder_is_a_band_with_two_ordered_loops() {
        let m = shapes::cylinder(10.0, 20.0, 24, 3);
        let [a, b] = check_lampshade(&m).unwrap();
        assert_eq!(a.len(), 24);
        assert_eq!(b.len(), 24);
        assert_eq!(euler_characteristic(&m), 0);
        // Consecutive loop vertices are joined by boundary edges.
        let r = edge_report(&m);
        for lp in [&a, &b] {
            for k in 0..lp.len() {
                let e = [lp[k], lp[(k + 1) % lp.len()]];
                assert!(r.boundary_edges.contains(&e), "{e:?} is not a boundary edge");
            }
        }
    }

    #[test]
    fn flipped_face_and_extra_face_are_reported() {
        let mut m = shapes::cylinder(10.0, 20.0, 12, 2);
        m.triangles[5].swap(1, 2);
        let r = edge_report(&m);
        assert!(!r.misoriented_edges.is_empty());
        assert!(matches!(check_lampshade(&m), Err(TopologyError::Misoriented { .. })));

        let mut m = shapes::cylinder(10.0, 20.0, 12, 2);
        let [a, b, _] = m.triangles[7];
        m.positions.push([0.0, 50.0, 0.0]);
        m.triangles.push([a, b, m.positions.len() as u32 - 1]);
        let err = check_lampshade(&m).unwrap_err();
        assert!(matches!(err, TopologyError::NonManifoldEdges { count: 1, .. }), "{err}");
    }

    #[test]
    fn loop_count_errors_name_the_problem() {
        // A cylinder with its top fan-closed has one loop.
        let mut m = shapes::cylinder(10.0, 20.0, 12, 2);
        let top: Vec<u32> = (24..36).collect();
        m.positions.push([0.0, 20.0, 0.0]);
        let c = m.positions.len() as u32 - 1;
        for k in 0..12 {
            m.triangles.push([top[k], top[(k + 1) % 12], c]);
        }
        let err = check_lampshade(&m).unwrap_err();
        assert_eq!(err, TopologyError::BoundaryLoops { found: 1 });
        assert!(err.to_string().starts_with("1 boundary loop found; a lampshade surface needs an open top"));
    }

    #[test]
    fn nan_and_empty_are_errors() {
        let mut m = shapes::cylinder(10.0, 20.0, 12, 2);
        m.positions[3][1] = f64::NAN;
        assert_eq!(check_lampshade(&m), Err(TopologyError::NonFinite { vertex: 3 }));
        assert_eq!(check_lampshade(&TriMesh::default()), Err(TopologyError::Empty));
    }
}
