//! Sections: a placed mesh cut by each layer's mid-plane gives closed, oriented contours.
//!
//! Triangles are bucketed once by the range of layers whose mid-plane they cross; a sweep over the
//! layers keeps only the active ones. A vertex exactly on a mid-plane counts as above it (symbolic
//! perturbation), so every crossed mesh edge is crossed once and contours never degenerate.
//! Each crossing point is computed from its mesh edge alone (lower vertex to upper vertex), so the
//! two triangles sharing an edge produce bit-identical points and the contour closes exactly.
//!
//! Segments are oriented so the solid lies to their left seen from +z (outer contours
//! counter-clockwise). The rasteriser needs only the oriented segment set; [`loops`] chains it into
//! polygons for checks and callers that want them.

/// A mesh edge, as (smaller vertex index) << 32 | (larger vertex index).
pub(crate) type EdgeKey = u64;

/// One oriented piece of a section contour, from the crossing of edge `from` to that of `to`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    /// Start point (x, y) in the placed mesh's plane units.
    pub a: [f64; 2],
    /// End point.
    pub b: [f64; 2],
    /// The mesh edge the segment starts on.
    pub from: EdgeKey,
    /// The mesh edge the segment ends on.
    pub to: EdgeKey,
}

/// The two vertices of an edge key.
pub(crate) fn edge_vertices(key: EdgeKey) -> [u32; 2] {
    [(key >> 32) as u32, key as u32]
}

#[inline]
fn edge_key(a: u32, b: u32) -> EdgeKey {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    ((lo as u64) << 32) | hi as u64
}

/// Which layers each triangle crosses, bucketed by its first layer.
#[derive(Clone, Debug)]
pub(crate) struct LayerBuckets {
    /// Triangles ordered by first crossed layer.
    order: Vec<u32>,
    /// `order[starts[i]..starts[i + 1]]` are the triangles whose first layer is `i`.
    starts: Vec<u32>,
    /// Last crossed layer of each triangle (indexed by triangle).
    last: Vec<u32>,
    /// First crossed layer of each triangle.
    first: Vec<u32>,
}

/// Height of layer `i`'s mid-plane for layer height `h`; the one formula used everywhere.
#[inline]
pub(crate) fn mid_plane(i: u32, h: f64) -> f64 {
    (i as f64 + 0.5) * h
}

impl LayerBuckets {
    /// Bucket `triangles` of `positions` (z in component 2) for `layers` layers of height `h`.
    pub fn new(positions: &[[f64; 3]], triangles: &[[u32; 3]], layers: u32, h: f64) -> Self {
        use rayon::prelude::*;
        // The crossed layers of each triangle in parallel (a million triangles: half the serial
        // time before slicing); counting them per layer is a cheap serial pass.
        let spans: Vec<(u32, u32)> = triangles
            .par_iter()
            .map(|tri| {
                let zs = tri.map(|v| positions[v as usize][2]);
                let (lo, hi) = (zs[0].min(zs[1]).min(zs[2]), zs[0].max(zs[1]).max(zs[2]));
                // Crossed layers: mid-plane zc with lo < zc <= hi (a vertex on the plane is above it).
                let mut i0 = ((lo / h - 0.5).floor() + 1.0).max(0.0) as i64;
                while i0 > 0 && mid_plane(i0 as u32 - 1, h) > lo {
                    i0 -= 1;
                }
                while i0 < layers as i64 && mid_plane(i0 as u32, h) <= lo {
                    i0 += 1;
                }
                let mut i1 = ((hi / h - 0.5).floor()).min(layers as f64 - 1.0) as i64;
                while i1 + 1 < layers as i64 && mid_plane((i1 + 1) as u32, h) <= hi {
                    i1 += 1;
                }
                while i1 >= 0 && mid_plane(i1 as u32, h) > hi {
                    i1 -= 1;
                }
                if i0 <= i1 && i0 < layers as i64 {
                    (i0 as u32, i1 as u32)
                } else {
                    (u32::MAX, 0)
                }
            })
            .collect();
        let (first, last): (Vec<u32>, Vec<u32>) = spans.into_iter().unzip();
        let mut counts = vec![0u32; layers as usize + 1];
        for &f in &first {
            if f != u32::MAX {
                counts[f as usize] += 1;
            }
        }
        let mut starts = vec![0u32; layers as usize + 1];
        for i in 0..layers as usize {
            starts[i + 1] = starts[i] + counts[i];
        }
        let mut fill = starts.clone();
        let mut order = vec![0u32; starts[layers as usize] as usize];
        for (t, &f) in first.iter().enumerate() {
            if f != u32::MAX {
                order[fill[f as usize] as usize] = t as u32;
                fill[f as usize] += 1;
            }
        }
        LayerBuckets { order, starts, last, first }
    }

    /// Triangles whose first crossed layer lies in `layers`.
    pub(crate) fn starting_in(&self, layers: std::ops::Range<u32>) -> &[u32] {
        &self.order[self.starts[layers.start as usize] as usize..self.starts[layers.end as usize] as usize]
    }

    /// First and last layer triangle `t` crosses (first > last if none).
    pub fn span(&self, t: u32) -> (u32, u32) {
        (self.first[t as usize], self.last[t as usize])
    }
}

/// Cut the `candidates` of `triangles` by the plane z = `zc`, appending oriented segments to `out`.
pub fn section(
    positions: &[[f64; 3]],
    triangles: &[[u32; 3]],
    candidates: impl IntoIterator<Item = u32>,
    zc: f64,
    out: &mut Vec<Segment>,
) {
    let point = |p: u32, q: u32| -> [f64; 2] {
        // From the lower vertex to the upper one, whichever triangle asks.
        let (a, b) = (positions[p as usize], positions[q as usize]);
        let (lo, hi) = if a[2] < b[2] { (a, b) } else { (b, a) };
        let t = (zc - lo[2]) / (hi[2] - lo[2]);
        [lo[0] + t * (hi[0] - lo[0]), lo[1] + t * (hi[1] - lo[1])]
    };
    for t in candidates {
        let v = triangles[t as usize];
        let up = v.map(|i| positions[i as usize][2] >= zc);
        if up[0] == up[1] && up[1] == up[2] {
            continue;
        }
        // Walking the face counter-clockwise, the contour runs from where the walk goes down
        // through the plane to where it comes back up (solid on the left seen from +z).
        let (mut down, mut rise) = ((0, 0), (0, 0));
        for k in 0..3 {
            let (p, q) = (k, (k + 1) % 3);
            if up[p] && !up[q] {
                down = (v[p], v[q]);
            } else if !up[p] && up[q] {
                rise = (v[p], v[q]);
            }
        }
        out.push(Segment {
            a: point(down.0, down.1),
            b: point(rise.0, rise.1),
            from: edge_key(down.0, down.1),
            to: edge_key(rise.0, rise.1),
        });
    }
}

#[inline]
fn mix(mut x: u64) -> u64 {
    // splitmix64 finaliser: spreads keys so a sum over an unbalanced set is not zero by accident.
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d049bb133111eb);
    x ^ (x >> 31)
}

/// Mesh edges where the contours of `segments` do not close, or `None` when every start is some
/// segment's end exactly once.
///
/// The fast path is one pass of hashed sums; only a layer that fails it is sorted to find the
/// breaks. A break comes from an open edge (a hole) or a flipped face (two contours meeting head on).
pub(crate) fn contour_breaks(segments: &[Segment]) -> Option<Vec<EdgeKey>> {
    let (mut sum, mut xor) = (0u64, 0u64);
    for s in segments {
        let (f, t) = (mix(s.from), mix(s.to));
        sum = sum.wrapping_add(f).wrapping_sub(t);
        xor ^= f ^ t;
    }
    if sum == 0 && xor == 0 {
        return None;
    }
    let mut froms: Vec<EdgeKey> = segments.iter().map(|s| s.from).collect();
    let mut tos: Vec<EdgeKey> = segments.iter().map(|s| s.to).collect();
    froms.sort_unstable();
    tos.sort_unstable();
    // Symmetric difference of the two multisets.
    let (mut i, mut j, mut breaks) = (0, 0, Vec::new());
    while i < froms.len() || j < tos.len() {
        match (froms.get(i), tos.get(j)) {
            (Some(a), Some(b)) if a == b => {
                i += 1;
                j += 1;
            }
            (Some(a), Some(b)) if a < b => {
                breaks.push(*a);
                i += 1;
            }
            (Some(_), Some(b)) => {
                breaks.push(*b);
                j += 1;
            }
            (Some(a), None) => {
                breaks.push(*a);
                i += 1;
            }
            (None, Some(b)) => {
                breaks.push(*b);
                j += 1;
            }
            (None, None) => unreachable!(),
        }
    }
    breaks.dedup();
    Some(breaks)
}

/// Chain closed segments into polygons (each a list of points, implicitly closed).
///
/// Segments that do not close are left out; check [`contour_breaks`] first.
pub fn loops(segments: &[Segment]) -> Vec<Vec<[f64; 2]>> {
    let mut by_from: Vec<(EdgeKey, usize)> = segments.iter().enumerate().map(|(i, s)| (s.from, i)).collect();
    by_from.sort_unstable();
    let next = |key: EdgeKey| by_from.binary_search_by_key(&key, |&(k, _)| k).ok().map(|p| by_from[p].1);
    let mut used = vec![false; segments.len()];
    let mut out = Vec::new();
    for start in 0..segments.len() {
        if used[start] {
            continue;
        }
        let mut poly = Vec::new();
        let mut cur = start;
        let closed = loop {
            used[cur] = true;
            poly.push(segments[cur].a);
            match next(segments[cur].to) {
                Some(n) if n == start => break true,
                Some(n) if !used[n] => cur = n,
                _ => break false,
            }
        };
        if closed {
            out.push(poly);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A closed axis-aligned box [0,1]×[0,1]×[0,h], faces counter-clockwise seen from outside.
    fn unit_box(h: f64) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let mut p = Vec::new();
        for z in [0.0, h] {
            for (x, y) in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)] {
                p.push([x, y, z]);
            }
        }
        let quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]];
        let t = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        (p, t)
    }

    fn signed_area(poly: &[[f64; 2]]) -> f64 {
        (0..poly.len())
            .map(|k| {
                let (a, b) = (poly[k], poly[(k + 1) % poly.len()]);
                a[0] * b[1] - b[0] * a[1]
            })
            .sum::<f64>()
            / 2.0
    }

    #[test]
    fn box_section_is_one_counter_clockwise_unit_square() {
        let (p, t) = unit_box(1.0);
        let b = LayerBuckets::new(&p, &t, 20, 0.05);
        // Side faces cross every layer; caps lie on no mid-plane.
        assert_eq!(b.starting_in(0..1).len(), 8);
        assert_eq!(b.span(b.starting_in(0..1)[0]), (0, 19));
        let mut segs = Vec::new();
        section(&p, &t, 0..t.len() as u32, mid_plane(7, 0.05), &mut segs);
        assert_eq!(contour_breaks(&segs), None);
        let l = loops(&segs);
        assert_eq!(l.len(), 1);
        assert!((signed_area(&l[0]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn vertices_on_the_plane_still_close() {
        // Height 0.3125 puts the top vertices exactly on layer 2's mid-plane at h = 0.125 (exact in
        // binary): they count as above it, so the sides are cut at their top edge.
        let (p, t) = unit_box(0.3125);
        let b = LayerBuckets::new(&p, &t, 3, 0.125);
        assert_eq!(b.span(b.starting_in(0..3)[0]), (0, 2));
        let mut segs = Vec::new();
        section(&p, &t, 0..t.len() as u32, mid_plane(2, 0.125), &mut segs);
        assert_eq!(contour_breaks(&segs), None);
        let l = loops(&segs);
        assert_eq!(l.len(), 1);
        assert!((signed_area(&l[0]) - 1.0).abs() < 1e-12);
        // On the bottom cap's plane everything is above: nothing to cut.
        segs.clear();
        section(&p, &t, 0..t.len() as u32, 0.0, &mut segs);
        assert!(segs.is_empty());
    }

    #[test]
    fn a_hole_or_a_flipped_face_breaks_the_contour_where_it_is() {
        let (p, mut t) = unit_box(1.0);
        let flipped = t[4];
        t[4] = [flipped[0], flipped[2], flipped[1]];
        let mut segs = Vec::new();
        section(&p, &t, 0..t.len() as u32, 0.5, &mut segs);
        let breaks = contour_breaks(&segs).expect("flipped face must break the contour");
        assert!(!breaks.is_empty());
        for k in &breaks {
            let [a, b] = edge_vertices(*k);
            assert!(flipped.contains(&a) && flipped.contains(&b), "break at an edge of the flipped face");
        }
        t.remove(4);
        segs.clear();
        section(&p, &t, 0..t.len() as u32, 0.5, &mut segs);
        assert!(contour_breaks(&segs).is_some());
    }
}
