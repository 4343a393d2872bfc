//! §3.3.1: open the band along a vertical seam at the back (−z), duplicating the seam's vertices.
//!
//! The paper removes the one-ring around the cutting line; duplicating instead keeps every triangle.

use super::orient::axis_point;
use super::LithoError;
use crate::mesh::{topology, TriMesh};
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashSet};

/// The band opened into a disc whose boundary is bottom, right seam, top, left seam.
#[derive(Clone, Debug)]
pub struct Cut {
    /// The opened surface: the input's vertices, then one copy per seam vertex.
    pub mesh: TriMesh,
    /// Vertex of the uncut surface for each vertex of `mesh`.
    pub original: Vec<u32>,
    /// Left seam (the seam's −x side, which unrolls to the flat map's left), bottom to top.
    pub left: Vec<u32>,
    /// Right seam (copies, +x side), bottom to top.
    pub right: Vec<u32>,
    /// Bottom boundary from the left corner to the right corner.
    pub bottom: Vec<u32>,
    /// Top boundary from the left corner to the right corner.
    pub top: Vec<u32>,
}

/// How far a point is from the back meridian: 0 at the back (−z), 2 at the front.
fn off_back(p: [f64; 3], c0: [f64; 3], c1: [f64; 3]) -> f64 {
    let a = axis_point(c0, c1, p[1]);
    let (rx, rz) = (p[0] - a[0], p[2] - a[2]);
    let r = (rx * rx + rz * rz).sqrt();
    if r > 1e-12 {
        1.0 + rz / r
    } else {
        1.0
    }
}

/// Loop centroids (bottom, top).
pub(crate) fn loop_centroids(mesh: &TriMesh, bottom: &[u32], top: &[u32]) -> ([f64; 3], [f64; 3]) {
    (super::orient::centroid(mesh, bottom), super::orient::centroid(mesh, top))
}

/// Vertex → incident faces, compressed.
pub(crate) fn vertex_faces(mesh: &TriMesh) -> (Vec<usize>, Vec<u32>) {
    let n = mesh.positions.len();
    let mut start = vec![0usize; n + 1];
    for t in &mesh.triangles {
        for &v in t {
            start[v as usize + 1] += 1;
        }
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut faces = vec![0u32; start[n]];
    for (f, t) in mesh.triangles.iter().enumerate() {
        for &v in t {
            faces[fill[v as usize]] = f as u32;
            fill[v as usize] += 1;
        }
    }
    (start, faces)
}

/// A path of edges from the bottom loop to the top loop hugging the back meridian (Dijkstra, edge cost
/// = length × (1 + 20 · distance from the back)); it touches the loops only at its two ends.
pub fn seam_path(mesh: &TriMesh, bottom: &[u32], top: &[u32]) -> Result<Vec<u32>, LithoError> {
    let (c0, c1) = loop_centroids(mesh, bottom, top);
    let n = mesh.positions.len();
    let back = |v: u32| off_back(mesh.positions[v as usize], c0, c1);
    let pick = |lp: &[u32]| lp.iter().copied().min_by(|&a, &b| back(a).total_cmp(&back(b)));
    let (Some(src), Some(dst)) = (pick(bottom), pick(top)) else {
        return Err(LithoError::Seam("a boundary loop is empty".into()));
    };
    let mut on_boundary = vec![false; n];
    for &v in bottom.iter().chain(top) {
        on_boundary[v as usize] = true;
    }
    let (start, faces) = vertex_faces(mesh);
    let mut dist = vec![f64::INFINITY; n];
    let mut prev = vec![u32::MAX; n];
    let mut heap = BinaryHeap::new();
    dist[src as usize] = 0.0;
    // Distances as ordered bits: non-negative f64 order equals their bit patterns' order.
    heap.push(Reverse((0u64, src)));
    while let Some(Reverse((d, v))) = heap.pop() {
        let d = f64::from_bits(d);
        if d > dist[v as usize] {
            continue;
        }
        if v == dst {
            break;
        }
        if on_boundary[v as usize] && v != src {
            continue;
        }
        let pv = mesh.positions[v as usize];
        for &f in &faces[start[v as usize]..start[v as usize + 1]] {
            for &w in &mesh.triangles[f as usize] {
                if w == v || (on_boundary[w as usize] && w != dst) {
                    continue;
                }
                let pw = mesh.positions[w as usize];
                let len =
                    ((pw[0] - pv[0]).powi(2) + (pw[1] - pv[1]).powi(2) + (pw[2] - pv[2]).powi(2)).sqrt();
                let mid = [(pv[0] + pw[0]) / 2.0, (pv[1] + pw[1]) / 2.0, (pv[2] + pw[2]) / 2.0];
                let nd = d + len * (1.0 + 20.0 * off_back(mid, c0, c1));
                if nd < dist[w as usize] {
                    dist[w as usize] = nd;
                    prev[w as usize] = v;
                    heap.push(Reverse((nd.to_bits(), w)));
                }
            }
        }
    }
    if !dist[dst as usize].is_finite() {
        return Err(LithoError::Seam("no path of edges joins the bottom loop to the top loop".into()));
    }
    let mut path = vec![dst];
    let mut v = dst;
    while v != src {
        v = prev[v as usize];
        path.push(v);
    }
    path.reverse();
    Ok(path)
}

/// Open `mesh` along `path` (bottom to top), giving the faces on the path's +x side the copies.
pub fn cut_along(mesh: &TriMesh, path: &[u32]) -> Result<Cut, LithoError> {
    let n = mesh.positions.len();
    let k = path.len();
    if k < 2 {
        return Err(LithoError::Seam("the seam needs at least one edge".into()));
    }
    let key = |a: u32, b: u32| if a < b { (a, b) } else { (b, a) };
    let cut_edges: HashSet<(u32, u32)> = path.windows(2).map(|w| key(w[0], w[1])).collect();
    let (start, faces) = vertex_faces(mesh);
    let mut triangles = mesh.triangles.clone();
    let mut positions = mesh.positions.clone();
    let mut original: Vec<u32> = (0..n as u32).collect();
    let mut right = Vec::with_capacity(k);
    for (i, &v) in path.iter().enumerate() {
        let fan = &faces[start[v as usize]..start[v as usize + 1]];
        // Union faces of the fan across their shared non-seam edges at v.
        let mut parent: Vec<usize> = (0..fan.len()).collect();
        fn find(p: &mut [usize], mut x: usize) -> usize {
            while p[x] != x {
                p[x] = p[p[x]];
                x = p[x];
            }
            x
        }
        let mut by_neighbour: Vec<(u32, usize)> = Vec::with_capacity(fan.len() * 2);
        for (a, &f) in fan.iter().enumerate() {
            for &w in &mesh.triangles[f as usize] {
                if w != v && !cut_edges.contains(&key(v, w)) {
                    by_neighbour.push((w, a));
                }
            }
        }
        by_neighbour.sort_unstable();
        for pair in by_neighbour.windows(2) {
            if pair[0].0 == pair[1].0 {
                let (x, y) = (find(&mut parent, pair[0].1), find(&mut parent, pair[1].1));
                parent[x] = y;
            }
        }
        let roots: HashSet<usize> = (0..fan.len()).map(|a| find(&mut parent, a)).collect();
        if roots.len() != 2 {
            return Err(LithoError::Seam(format!(
                "the seam splits the faces around vertex {v} into {} groups instead of 2",
                roots.len()
            )));
        }
        // The +x side holds the face traversing the seam upward (faces are CCW seen from outside).
        let (a, b) = if i + 1 < k { (v, path[i + 1]) } else { (path[i - 1], v) };
        let Some(side) = fan.iter().position(|&f| {
            let t = mesh.triangles[f as usize];
            (0..3).any(|c| t[c] == a && t[(c + 1) % 3] == b)
        }) else {
            return Err(LithoError::Seam(format!("no face runs along the seam at vertex {v}")));
        };
        let side_root = find(&mut parent, side);
        let copy = positions.len() as u32;
        positions.push(mesh.positions[v as usize]);
        original.push(v);
        right.push(copy);
        for (a, &f) in fan.iter().enumerate() {
            if find(&mut parent, a) == side_root {
                for c in &mut triangles[f as usize] {
                    if *c == v {
                        *c = copy;
                    }
                }
            }
        }
    }
    let cut = TriMesh::new(positions, triangles);
    let loops =
        topology::boundary_loops(&cut).map_err(|e| LithoError::Seam(format!("after cutting: {e}")))?;
    if loops.len() != 1 {
        return Err(LithoError::Seam(format!("cutting left {} boundary loops instead of 1", loops.len())));
    }
    let lp = &loops[0];
    let (bl, br, tr, tl) = (path[0], right[0], right[k - 1], path[k - 1]);
    let at = |v: u32| lp.iter().position(|&x| x == v);
    let (Some(ibl), Some(ibr), Some(itr), Some(itl)) = (at(bl), at(br), at(tr), at(tl)) else {
        return Err(LithoError::Seam("a seam end is not on the boundary after cutting".into()));
    };
    // Walk the loop from the bottom-left corner; face orientation gives bottom, right, top, left.
    let m = lp.len();
    let rel = |i: usize| (i + m - ibl) % m;
    if !(rel(ibr) < rel(itr) && rel(itr) < rel(itl)) {
        return Err(LithoError::Seam("the opened boundary is not ordered bottom, right, top, left".into()));
    }
    let walk = |from: usize, to: usize| -> Vec<u32> {
        let mut out = Vec::new();
        let mut i = from;
        loop {
            out.push(lp[i]);
            if i == to {
                break;
            }
            i = (i + 1) % m;
        }
        out
    };
    let bottom = walk(ibl, ibr);
    let mut top = walk(itr, itl);
    top.reverse();
    let right_walk = walk(ibr, itr);
    let mut left_walk = walk(itl, ibl);
    left_walk.reverse();
    if right_walk != right || left_walk != path {
        return Err(LithoError::Seam("the opened seam sides do not follow the seam path".into()));
    }
    Ok(Cut { mesh: cut, original, left: path.to_vec(), right, bottom, top })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    #[test]
    fn cylinder_opens_at_the_back_into_a_disc() {
        let m = shapes::cylinder(10.0, 20.0, 16, 4);
        let [a, b] = topology::check_lampshade(&m).unwrap();
        let (bottom, top) = if m.positions[a[0] as usize][1] < 1.0 { (a, b) } else { (b, a) };
        let path = seam_path(&m, &bottom, &top).unwrap();
        assert_eq!(path.len(), 5);
        for &v in &path {
            let p = m.positions[v as usize];
            assert!(p[2] < -9.99 && p[0].abs() < 1e-9, "seam vertex {p:?} is not at the back");
        }
        let cut = cut_along(&m, &path).unwrap();
        assert_eq!(cut.mesh.face_count(), m.face_count());
        assert_eq!(cut.mesh.vertex_count(), m.vertex_count() + 5);
        assert_eq!(topology::euler_characteristic(&cut.mesh), 1);
        assert_eq!(cut.bottom.len(), 17);
        assert_eq!(cut.top.len(), 17);
        // Left corner's neighbour along the bottom lies on the −x side.
        assert!(cut.mesh.positions[cut.bottom[1] as usize][0] < 0.0);
    }
}
