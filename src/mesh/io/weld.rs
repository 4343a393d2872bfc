//! Welding: one vertex per position (or per cluster within a tolerance), degenerate faces dropped.

use crate::mesh::TriMesh;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// A fast hasher for position keys (three u64 bit patterns); SipHash is needlessly slow here.
#[derive(Default)]
pub(super) struct PositionHasher(u64);

impl Hasher for PositionHasher {
    fn finish(&self) -> u64 {
        // splitmix64's finaliser: f32-derived f64 keys have all-zero low mantissa bits, and the
        // table indexes by low bits, so they must be mixed down from the high ones.
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut b = [0u8; 8];
            b[..chunk.len()].copy_from_slice(chunk);
            self.write_u64(u64::from_le_bytes(b));
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

pub(super) type PositionMap<K> = HashMap<K, u32, BuildHasherDefault<PositionHasher>>;

/// Merge vertices at equal positions (and, with `tolerance`, closer than it), then drop faces that
/// repeat a vertex or have zero area, and drop unreferenced vertices. Face orientation is kept.
pub fn weld(positions: &[[f64; 3]], triangles: &[[u32; 3]], tolerance: Option<f64>) -> TriMesh {
    // Canonical id per input vertex: the first vertex seen at that position.
    let mut canon: Vec<u32> = Vec::with_capacity(positions.len());
    let mut exact: PositionMap<[u64; 3]> = PositionMap::default();
    // A manifold triangle soup has about one distinct position per six corners.
    exact.reserve(positions.len() / 5);
    // + 0.0 turns -0.0 into 0.0 so both hash alike.
    let key = |p: &[f64; 3]| [(p[0] + 0.0).to_bits(), (p[1] + 0.0).to_bits(), (p[2] + 0.0).to_bits()];
    for (i, p) in positions.iter().enumerate() {
        let id = *exact.entry(key(p)).or_insert(i as u32);
        canon.push(id);
    }
    if let Some(tol) = tolerance.filter(|t| *t > 0.0) {
        // Grid of cell `tol`: a vertex merges into the first earlier representative within `tol`
        // in its own or a neighbouring cell.
        let mut grid: PositionMap<[i64; 3]> = PositionMap::default();
        let cell = |p: &[f64; 3]| {
            [(p[0] / tol).floor() as i64, (p[1] / tol).floor() as i64, (p[2] / tol).floor() as i64]
        };
        let mut reps: Vec<Vec<u32>> = Vec::new();
        for i in 0..positions.len() {
            if canon[i] != i as u32 {
                canon[i] = canon[canon[i] as usize];
                continue;
            }
            let p = positions[i];
            let c = cell(&p);
            let mut found = None;
            'search: for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        if let Some(&slot) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                            for &r in &reps[slot as usize] {
                                let q = positions[r as usize];
                                let d2 =
                                    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                                if d2 <= tol * tol {
                                    found = Some(r);
                                    break 'search;
                                }
                            }
                        }
                    }
                }
            }
            match found {
                Some(r) => canon[i] = r,
                None => {
                    let slot = *grid.entry(c).or_insert_with(|| {
                        reps.push(Vec::new());
                        (reps.len() - 1) as u32
                    });
                    reps[slot as usize].push(i as u32);
                }
            }
        }
    }
    compact_with(positions, triangles, &canon)
}

/// Drop faces that repeat a vertex or have zero area, and unreferenced vertices, of a mesh whose
/// positions are already distinct. Face orientation is kept.
pub(crate) fn compact(positions: &[[f64; 3]], triangles: &[[u32; 3]]) -> TriMesh {
    let identity: Vec<u32> = (0..positions.len() as u32).collect();
    compact_with(positions, triangles, &identity)
}

/// Faces through `canon` (each vertex's representative), degenerate ones dropped, vertices
/// renumbered in order of first use.
fn compact_with(positions: &[[f64; 3]], triangles: &[[u32; 3]], canon: &[u32]) -> TriMesh {
    let mut new_index = vec![u32::MAX; positions.len()];
    let mut out_positions = Vec::with_capacity(positions.len() / 4);
    let mut out_triangles = Vec::with_capacity(triangles.len());
    for t in triangles {
        let [a, b, c] = t.map(|v| canon[v as usize]);
        if a == b
            || b == c
            || a == c
            || zero_area(positions[a as usize], positions[b as usize], positions[c as usize])
        {
            continue;
        }
        let mut face = [0u32; 3];
        for (k, v) in [a, b, c].into_iter().enumerate() {
            if new_index[v as usize] == u32::MAX {
                new_index[v as usize] = out_positions.len() as u32;
                out_positions.push(positions[v as usize]);
            }
            face[k] = new_index[v as usize];
        }
        out_triangles.push(face);
    }
    out_positions.shrink_to_fit();
    TriMesh::new(out_positions, out_triangles)
}

/// A face whose area is zero up to rounding, relative to its size.
pub(super) fn zero_area(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> bool {
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
    let n2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2];
    let scale = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    // |u × v|² = |u|²|v|² sin²θ: zero area when sin θ is below ~1e-12 (f32 input noise is ~1e-7).
    n2 <= scale * 1e-24
}
