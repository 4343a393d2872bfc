//! A bounding-volume hierarchy over a mesh's triangles, for casting rays through the wall.

use crate::mesh::TriMesh;

/// Leaves hold at most this many triangles.
const LEAF_SIZE: usize = 4;

/// Which faces a ray query accepts, by how the ray crosses them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Crossing {
    /// Any face.
    Any,
    /// Faces whose normal points against the ray (the ray enters the solid).
    Entering,
    /// Faces whose normal points along the ray (the ray leaves the solid).
    Exiting,
}

/// Where a ray met a face.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray direction.
    pub t: f64,
    /// Face index in the mesh the hierarchy was built on.
    pub face: u32,
    /// True when the face normal points along the ray (the ray leaves the solid there).
    pub exiting: bool,
}

#[derive(Clone, Copy, Debug)]
struct Node {
    lo: [f64; 3],
    hi: [f64; 3],
    /// Leaf: first index into `order`; inner node: index of the second child (the first is next).
    start: u32,
    /// Leaf: number of triangles; 0 for an inner node.
    count: u32,
}

/// A median-split BVH; triangles are copied in leaf order so a query touches contiguous memory.
pub struct TriangleBvh {
    nodes: Vec<Node>,
    /// Face index of each triangle in leaf order.
    order: Vec<u32>,
    /// Corners of each triangle in leaf order.
    tris: Vec<[[f64; 3]; 3]>,
}

impl TriangleBvh {
    /// Build over every face of `mesh` (degenerate faces are kept; rays never hit them).
    pub fn new(mesh: &TriMesh) -> Self {
        let n = mesh.face_count();
        let mut order: Vec<u32> = (0..n as u32).collect();
        let centroids: Vec<[f64; 3]> = (0..n)
            .map(|f| {
                let [a, b, c] = mesh.corners(f);
                [(a[0] + b[0] + c[0]) / 3.0, (a[1] + b[1] + c[1]) / 3.0, (a[2] + b[2] + c[2]) / 3.0]
            })
            .collect();
        let mut nodes = Vec::with_capacity(2 * n / LEAF_SIZE + 1);
        if n > 0 {
            build(mesh, &centroids, &mut order, 0, &mut nodes);
        }
        let tris = order.iter().map(|&f| mesh.corners(f as usize)).collect();
        Self { nodes, order, tris }
    }

    /// Nearest face crossed by the ray `origin + t·dir` (dir of unit length) with `t_min < t ≤ t_max`
    /// whose crossing matches `want`.
    pub fn closest_hit(&self, origin: [f64; 3], dir: [f64; 3], t_min: f64, t_max: f64, want: Crossing) -> Option<Hit> {
        if self.nodes.is_empty() {
            return None;
        }
        let inv = [1.0 / dir[0], 1.0 / dir[1], 1.0 / dir[2]];
        let mut best: Option<Hit> = None;
        let mut limit = t_max;
        let mut stack: Vec<u32> = Vec::with_capacity(64);
        stack.push(0);
        while let Some(ni) = stack.pop() {
            let node = &self.nodes[ni as usize];
            if !slab_hit(&node.lo, &node.hi, origin, inv, t_min, limit) {
                continue;
            }
            if node.count > 0 {
                let s = node.start as usize;
                for k in s..s + node.count as usize {
                    if let Some((t, exiting)) = ray_triangle(origin, dir, &self.tris[k]) {
                        let ok = match want {
                            Crossing::Any => true,
                            Crossing::Entering => !exiting,
                            Crossing::Exiting => exiting,
                        };
                        if ok && t > t_min && t <= limit {
                            limit = t;
                            best = Some(Hit { t, face: self.order[k], exiting });
                        }
                    }
                }
            } else {
                stack.push(node.start);
                stack.push(ni + 1);
            }
        }
        best
    }
}

/// Build the subtree over `order[offset..offset + len]` (len = order.len() here), depth first.
fn build(mesh: &TriMesh, centroids: &[[f64; 3]], order: &mut [u32], offset: usize, nodes: &mut Vec<Node>) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut clo = [f64::INFINITY; 3];
    let mut chi = [f64::NEG_INFINITY; 3];
    for &f in order.iter() {
        for p in mesh.corners(f as usize) {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let c = centroids[f as usize];
        for k in 0..3 {
            clo[k] = clo[k].min(c[k]);
            chi[k] = chi[k].max(c[k]);
        }
    }
    let me = nodes.len();
    nodes.push(Node { lo, hi, start: offset as u32, count: order.len() as u32 });
    if order.len() <= LEAF_SIZE {
        return;
    }
    let axis = (0..3).max_by(|&a, &b| (chi[a] - clo[a]).total_cmp(&(chi[b] - clo[b]))).unwrap_or(0);
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis]).then(a.cmp(&b))
    });
    let (left, right) = order.split_at_mut(mid);
    build(mesh, centroids, left, offset, nodes);
    let second = nodes.len() as u32;
    build(mesh, centroids, right, offset + mid, nodes);
    nodes[me].start = second;
    nodes[me].count = 0;
}

/// Slab test: does the ray meet the box within (t_min, t_max]?
fn slab_hit(lo: &[f64; 3], hi: &[f64; 3], o: [f64; 3], inv: [f64; 3], t_min: f64, t_max: f64) -> bool {
    let mut t0 = t_min;
    let mut t1 = t_max;
    for k in 0..3 {
        if inv[k].is_infinite() {
            // Parallel to this slab: inside it or never.
            if o[k] < lo[k] || o[k] > hi[k] {
                return false;
            }
            continue;
        }
        let a = (lo[k] - o[k]) * inv[k];
        let b = (hi[k] - o[k]) * inv[k];
        let (a, b) = if a < b { (a, b) } else { (b, a) };
        if a > t0 {
            t0 = a;
        }
        if b < t1 {
            t1 = b;
        }
        if t0 > t1 + 1e-9 {
            return false;
        }
    }
    true
}

/// Möller–Trumbore with slightly inclusive edges, so a ray through a shared edge or a vertex (common
/// at rims and with f32-rounded STL coordinates) is not lost between two faces.
fn ray_triangle(o: [f64; 3], d: [f64; 3], t: &[[f64; 3]; 3]) -> Option<(f64, bool)> {
    const EDGE: f64 = 1e-6;
    let e1 = sub(t[1], t[0]);
    let e2 = sub(t[2], t[0]);
    let p = cross(d, e2);
    let det = dot(e1, p);
    let scale = dot(e1, e1).max(dot(e2, e2));
    if det.abs() <= 1e-12 * scale {
        return None;
    }
    let inv = 1.0 / det;
    let s = sub(o, t[0]);
    let u = dot(s, p) * inv;
    if !(-EDGE..=1.0 + EDGE).contains(&u) {
        return None;
    }
    let q = cross(s, e1);
    let v = dot(d, q) * inv;
    if v < -EDGE || u + v > 1.0 + EDGE {
        return None;
    }
    let dist = dot(e2, q) * inv;
    // det = e1·(d×e2) = −d·(e1×e2): negative when the face normal points along the ray.
    Some((dist, det < 0.0))
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    #[test]
    fn ray_from_axis_hits_cylinder_at_radius_and_reports_crossing() {
        let m = shapes::cylinder(10.0, 20.0, 64, 8);
        let bvh = TriangleBvh::new(&m);
        // From the axis outward: the outward-facing wall is crossed leaving (normal along the ray).
        let h = bvh.closest_hit([0.0, 7.3, 0.0], [1.0, 0.0, 0.0], 0.0, 100.0, Crossing::Any).unwrap();
        assert!(h.exiting);
        assert!((h.t - 10.0).abs() < 0.02, "t = {}", h.t);
        assert!(bvh.closest_hit([0.0, 7.3, 0.0], [1.0, 0.0, 0.0], 0.0, 100.0, Crossing::Entering).is_none());
        // From outside inward: first crossing enters.
        let h = bvh.closest_hit([0.0, 5.0, 30.0], [0.0, 0.0, -1.0], 0.0, 100.0, Crossing::Any).unwrap();
        assert!(!h.exiting && (h.t - 20.0).abs() < 0.02);
        let far = bvh.closest_hit([0.0, 5.0, 30.0], [0.0, 0.0, -1.0], 0.0, 100.0, Crossing::Exiting).unwrap();
        assert!((far.t - 40.0).abs() < 0.02);
        // Above the cylinder: nothing.
        assert!(bvh.closest_hit([0.0, 25.0, 30.0], [0.0, 0.0, -1.0], 0.0, 100.0, Crossing::Any).is_none());
    }

    #[test]
    fn brute_force_agrees_on_random_rays() {
        let m = shapes::vase(20.0, 40.0, 40, 30);
        let bvh = TriangleBvh::new(&m);
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        for _ in 0..300 {
            let o = [rnd() * 40.0, 20.0 + rnd() * 30.0, rnd() * 40.0];
            let d = [rnd(), rnd(), rnd()];
            let n = dot(d, d).sqrt();
            let d = [d[0] / n, d[1] / n, d[2] / n];
            let fast = bvh.closest_hit(o, d, 0.0, 1e9, Crossing::Any).map(|h| h.t);
            let slow = (0..m.face_count())
                .filter_map(|f| ray_triangle(o, d, &m.corners(f)).map(|x| x.0))
                .filter(|&t| t > 0.0)
                .min_by(f64::total_cmp);
            assert_eq!(fast.is_some(), slow.is_some());
            if let (Some(a), Some(b)) = (fast, slow) {
                assert!((a - b).abs() < 1e-9);
            }
        }
    }
}
