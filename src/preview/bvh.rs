//! A bounding-volume hierarchy over a mesh's triangles, for casting rays through the wall.

use crate::mesh::TriMesh;
use rayon::prelude::*;

/// Leaves hold at most this many triangles.
const LEAF_SIZE: usize = 4;

#[cfg(test)]
/// Which faces a ray query accepts, by how the ray crosses them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Crossing {
    /// Any face.
    Any,
    /// Faces whose normal points against the ray (the ray enters the solid).
    Entering,
    /// Faces whose normal points along the ray (the ray leaves the solid).
    Exiting,
}

/// Where a ray met a face.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Hit {
    /// Distance along the (unit) ray direction.
    pub t: f64,
    /// Face index in the mesh the hierarchy was built on.
    pub face: u32,
    /// True when the face normal points along the ray (the ray leaves the solid there).
    pub exiting: bool,
}

/// Bounds are f32, rounded outwards: half the memory of f64 (a 1.56M-face shell's hierarchy and
/// triangles took 280 MB as f64, most of `lampshade slice`'s peak), and a box never shrinks.
#[derive(Clone, Copy, Debug)]
struct Node {
    lo: [f32; 3],
    hi: [f32; 3],
    /// Leaf: first index into `order`; inner node: index of the second child (the first is next).
    start: u32,
    /// Leaf: number of triangles; 0 for an inner node.
    count: u32,
}

/// A binned-SAH BVH; triangles are copied in leaf order so a query touches contiguous memory.
pub(crate) struct TriangleBvh {
    nodes: Vec<Node>,
    /// Face index of each triangle in leaf order.
    order: Vec<u32>,
    /// Corners of each triangle in leaf order, as f32: exact for meshes read from STL (f32 on
    /// disk); within 1e-5 mm for generated ones, far below any wall a preview measures.
    tris: Vec<[[f32; 3]; 3]>,
}

/// `x` as the largest f32 not above it.
fn down(x: f64) -> f32 {
    let f = x as f32;
    if f as f64 > x {
        f.next_down()
    } else {
        f
    }
}

/// `x` as the smallest f32 not below it.
fn up(x: f64) -> f32 {
    let f = x as f32;
    if (f as f64) < x {
        f.next_up()
    } else {
        f
    }
}

fn widen(p: [f32; 3]) -> [f64; 3] {
    p.map(f64::from)
}

impl TriangleBvh {
    /// Build over every face of `mesh` (degenerate faces are kept; rays never hit them).
    pub fn new(mesh: &TriMesh) -> Self {
        let n = mesh.face_count();
        let mut items: Vec<Item> = (0..n)
            .into_par_iter()
            .map(|f| {
                let c = mesh.corners(f);
                let (lo, hi) = mesh.face_bounds(f);
                Item {
                    lo: lo.map(down),
                    hi: hi.map(up),
                    centre: [0, 1, 2].map(|k| ((c[0][k] + c[1][k] + c[2][k]) / 3.0) as f32),
                    face: f as u32,
                }
            })
            .collect();
        // Items are partitioned in place (not through an index), so building reads memory in order.
        let nodes = if n > 0 { build_parallel(&mut items, 0, 0) } else { Vec::new() };
        let order: Vec<u32> = items.iter().map(|it| it.face).collect();
        // Gone before the triangles are copied: the two never peak together.
        drop(items);
        let tris = order.par_iter().map(|&f| mesh.corners(f as usize).map(|p| p.map(|c| c as f32))).collect();
        Self { nodes, order, tris }
    }

    #[cfg(test)]
    /// Nearest face crossed by the ray `origin + t·dir` (dir of unit length) with `t_min < t ≤ t_max`
    /// whose crossing matches `want`.
    pub(crate) fn closest_hit(
        &self,
        origin: [f64; 3],
        dir: [f64; 3],
        t_min: f64,
        t_max: f64,
        want: Crossing,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        self.traverse(origin, dir, t_min, t_max, |hit, limit| {
            let ok = match want {
                Crossing::Any => true,
                Crossing::Entering => !hit.exiting,
                Crossing::Exiting => hit.exiting,
            };
            if ok {
                best = Some(hit);
                hit.t
            } else {
                limit
            }
        });
        best
    }

    /// In one pass: the nearest face entered, and the nearest face left (exiting) beyond
    /// `exit_after`, both within `(t_min, t_max]`.
    pub(crate) fn entry_and_exit(
        &self,
        origin: [f64; 3],
        dir: [f64; 3],
        t_min: f64,
        exit_after: f64,
        t_max: f64,
    ) -> (Option<Hit>, Option<Hit>) {
        let (mut entry, mut exit): (Option<Hit>, Option<Hit>) = (None, None);
        self.traverse(origin, dir, t_min, t_max, |hit, _| {
            if !hit.exiting && entry.is_none_or(|f| hit.t < f.t) {
                entry = Some(hit);
            }
            if hit.exiting && hit.t > exit_after && exit.is_none_or(|e| hit.t < e.t) {
                exit = Some(hit);
            }
            // An entry farther than the nearest exit cannot be the wall the point is on.
            exit.map_or(t_max, |e| e.t)
        });
        (entry, exit)
    }

    /// Visit every face the ray crosses within `(t_min, limit]`, nearer boxes first; `on_hit` gets the
    /// hit and the current limit and returns the new limit (farther crossings are skipped).
    fn traverse(
        &self,
        origin: [f64; 3],
        dir: [f64; 3],
        t_min: f64,
        t_max: f64,
        mut on_hit: impl FnMut(Hit, f64) -> f64,
    ) {
        if self.nodes.is_empty() {
            return;
        }
        let inv = [1.0 / dir[0], 1.0 / dir[1], 1.0 / dir[2]];
        let mut limit = t_max;
        let Some(entry0) = slab_entry(self.nodes[0].lo, self.nodes[0].hi, origin, inv, t_min, limit) else {
            return;
        };
        // Depth is about log2(faces / LEAF_SIZE) and each level leaves at most one entry behind.
        let mut stack = [(0u32, 0.0f64); 128];
        let mut top = 1;
        stack[0] = (0, entry0);
        while top > 0 {
            top -= 1;
            let (ni, entry) = stack[top];
            if entry > limit {
                continue;
            }
            let node = &self.nodes[ni as usize];
            if node.count > 0 {
                let s = node.start as usize;
                for k in s..s + node.count as usize {
                    if let Some((t, exiting)) = ray_triangle(origin, dir, &self.tris[k].map(widen)) {
                        if t > t_min && t <= limit {
                            limit = on_hit(Hit { t, face: self.order[k], exiting }, limit);
                        }
                    }
                }
            } else {
                let (a, b) = (ni + 1, node.start);
                let ea = slab_entry(
                    self.nodes[a as usize].lo,
                    self.nodes[a as usize].hi,
                    origin,
                    inv,
                    t_min,
                    limit,
                );
                let eb = slab_entry(
                    self.nodes[b as usize].lo,
                    self.nodes[b as usize].hi,
                    origin,
                    inv,
                    t_min,
                    limit,
                );
                // Nearer child on top of the stack, so the limit shrinks early.
                match (ea, eb) {
                    (Some(x), Some(y)) if x <= y => {
                        stack[top] = (b, y);
                        stack[top + 1] = (a, x);
                        top += 2;
                    }
                    (Some(x), Some(y)) => {
                        stack[top] = (a, x);
                        stack[top + 1] = (b, y);
                        top += 2;
                    }
                    (Some(x), None) => {
                        stack[top] = (a, x);
                        top += 1;
                    }
                    (None, Some(y)) => {
                        stack[top] = (b, y);
                        top += 1;
                    }
                    (None, None) => {}
                }
            }
        }
    }
}

/// A face's bounding box and centroid, for building.
#[derive(Clone, Copy)]
struct Item {
    lo: [f32; 3],
    hi: [f32; 3],
    centre: [f32; 3],
    face: u32,
}

/// Top levels are built in parallel, each half into its own node list; below that, one list.
const PARALLEL_DEPTH: usize = 3;
/// Candidate split planes per node (binned surface-area heuristic).
const BINS: usize = 16;

/// Build the subtree over `order` (which starts at `offset` in the full order); node indices in the
/// returned list are local to it.
fn build_parallel(order: &mut [Item], offset: usize, depth: usize) -> Vec<Node> {
    if depth >= PARALLEL_DEPTH || order.len() < 4096 {
        let mut nodes = Vec::with_capacity(2 * order.len() / LEAF_SIZE + 1);
        build(order, offset, &mut nodes);
        return nodes;
    }
    let (lo, hi) = bounds(order);
    let mid = split(order);
    let (left, right) = order.split_at_mut(mid);
    let (l, r) = rayon::join(
        || build_parallel(left, offset, depth + 1),
        || build_parallel(right, offset + mid, depth + 1),
    );
    let mut nodes = Vec::with_capacity(1 + l.len() + r.len());
    nodes.push(Node { lo, hi, start: (1 + l.len()) as u32, count: 0 });
    let shift =
        |n: &Node, by: usize| if n.count == 0 { Node { start: n.start + by as u32, ..*n } } else { *n };
    nodes.extend(l.iter().map(|n| shift(n, 1)));
    nodes.extend(r.iter().map(|n| shift(n, 1 + l.len())));
    nodes
}

/// Build the subtree over `order` (starting at `offset` in the full order) depth first into `nodes`;
/// child indices are relative to the start of `nodes`.
fn build(order: &mut [Item], offset: usize, nodes: &mut Vec<Node>) {
    let (lo, hi) = bounds(order);
    let me = nodes.len();
    nodes.push(Node { lo, hi, start: offset as u32, count: order.len() as u32 });
    if order.len() <= LEAF_SIZE {
        return;
    }
    let mid = split(order);
    let (left, right) = order.split_at_mut(mid);
    build(left, offset, nodes);
    let second = nodes.len() as u32;
    build(right, offset + mid, nodes);
    nodes[me].start = second;
    nodes[me].count = 0;
}

fn bounds(order: &[Item]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for it in order {
        for k in 0..3 {
            lo[k] = lo[k].min(it.lo[k]);
            hi[k] = hi[k].max(it.hi[k]);
        }
    }
    (lo, hi)
}

fn half_area(lo: [f32; 3], hi: [f32; 3]) -> f64 {
    let d = [0, 1, 2].map(|k| (hi[k] as f64 - lo[k] as f64).max(0.0));
    d[0] * d[1] + d[1] * d[2] + d[2] * d[0]
}

/// Reorder `order` into two non-empty halves and return the size of the first: the cheapest of
/// `BINS` planes along the longest centroid axis by the surface-area heuristic, or the median.
fn split(order: &mut [Item]) -> usize {
    let mut clo = [f32::INFINITY; 3];
    let mut chi = [f32::NEG_INFINITY; 3];
    for it in order.iter() {
        let c = it.centre;
        for k in 0..3 {
            clo[k] = clo[k].min(c[k]);
            chi[k] = chi[k].max(c[k]);
        }
    }
    let axis = (0..3).max_by(|&a, &b| (chi[a] - clo[a]).total_cmp(&(chi[b] - clo[b]))).unwrap_or(0);
    let extent = chi[axis] as f64 - clo[axis] as f64;
    let mid = order.len() / 2;
    let median = |order: &mut [Item]| {
        order.select_nth_unstable_by(mid, |a, b| {
            a.centre[axis].total_cmp(&b.centre[axis]).then(a.face.cmp(&b.face))
        });
        mid
    };
    if extent.is_nan() || extent <= 0.0 {
        return median(order);
    }
    let bin_of = |it: &Item| {
        (((it.centre[axis] as f64 - clo[axis] as f64) / extent * BINS as f64) as usize).min(BINS - 1)
    };
    let mut count = [0usize; BINS];
    let mut blo = [[f32::INFINITY; 3]; BINS];
    let mut bhi = [[f32::NEG_INFINITY; 3]; BINS];
    for it in order.iter() {
        let b = bin_of(it);
        count[b] += 1;
        for k in 0..3 {
            blo[b][k] = blo[b][k].min(it.lo[k]);
            bhi[b][k] = bhi[b][k].max(it.hi[k]);
        }
    }
    // Sweep from the right to get the cost of every "bins < s | bins ≥ s" split.
    let mut right_cost = [0.0f64; BINS];
    let (mut lo, mut hi, mut n) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3], 0usize);
    for s in (1..BINS).rev() {
        for k in 0..3 {
            lo[k] = lo[k].min(blo[s][k]);
            hi[k] = hi[k].max(bhi[s][k]);
        }
        n += count[s];
        right_cost[s] = half_area(lo, hi) * n as f64;
    }
    let (mut best, mut best_cost) = (0, f64::INFINITY);
    let (mut lo, mut hi, mut n) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3], 0usize);
    for s in 1..BINS {
        for k in 0..3 {
            lo[k] = lo[k].min(blo[s - 1][k]);
            hi[k] = hi[k].max(bhi[s - 1][k]);
        }
        n += count[s - 1];
        if n == 0 || n == order.len() {
            continue;
        }
        let cost = half_area(lo, hi) * n as f64 + right_cost[s];
        if cost < best_cost {
            (best, best_cost) = (s, cost);
        }
    }
    if best == 0 {
        return median(order);
    }
    // Stable-enough partition: deterministic, as the input order is.
    let mut i = 0;
    for j in 0..order.len() {
        if bin_of(&order[j]) < best {
            order.swap(i, j);
            i += 1;
        }
    }
    i
}

/// Slab test: where the ray enters the box, if it meets it within (t_min, t_max].
fn slab_entry(lo: [f32; 3], hi: [f32; 3], o: [f64; 3], inv: [f64; 3], t_min: f64, t_max: f64) -> Option<f64> {
    let (lo, hi) = (widen(lo), widen(hi));
    let mut t0 = t_min;
    let mut t1 = t_max;
    for k in 0..3 {
        if inv[k].is_infinite() {
            // Parallel to this slab: inside it or never.
            if o[k] < lo[k] || o[k] > hi[k] {
                return None;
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
            return None;
        }
    }
    Some(t0)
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

use crate::mesh::vector::{cross, dot, sub};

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
        let (entry, exit) = bvh.entry_and_exit([0.0, 5.0, 30.0], [0.0, 0.0, -1.0], 0.0, 20.5, 100.0);
        assert!(!entry.unwrap().exiting && (entry.unwrap().t - 20.0).abs() < 0.02);
        assert!((exit.unwrap().t - 40.0).abs() < 0.02);
        // Above the cylinder: nothing.
        assert!(bvh.closest_hit([0.0, 25.0, 30.0], [0.0, 0.0, -1.0], 0.0, 100.0, Crossing::Any).is_none());
    }

    #[test]
    fn brute_force_agrees_on_random_rays() {
        let m = shapes::vase(20.0, 40.0, 100, 30);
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
            // Against every face as the hierarchy stores it (f32 corners): the same hit exactly;
            // against the f64 mesh within f32's rounding.
            let brute = |corners: &dyn Fn(usize) -> [[f64; 3]; 3]| {
                (0..m.face_count())
                    .filter_map(|f| ray_triangle(o, d, &corners(f)).map(|x| x.0))
                    .filter(|&t| t > 0.0)
                    .min_by(f64::total_cmp)
            };
            let stored = brute(&|f| m.corners(f).map(|p| p.map(|c| c as f32 as f64)));
            let exact = brute(&|f| m.corners(f));
            assert_eq!(fast.is_some(), stored.is_some());
            if let (Some(a), Some(b)) = (fast, stored) {
                assert!((a - b).abs() < 1e-9);
            }
            if let (Some(a), Some(b)) = (fast, exact) {
                assert!((a - b).abs() < 1e-4, "{a} vs {b}");
            }
        }
    }
}
