//! Closed solids built in code: solids of revolution about +y (a ring, a lithophane-like lampshade
//! shell) and blocks made of voxels (boxes, lettering for orientation tests).
//!
//! Tests and benchmarks slice these instead of files, so they do not depend on mesh I/O. A fixture,
//! not the product: integration tests reach it as `common::solids`, benches and the library's unit
//! tests include this file by `#[path]`.

#![allow(dead_code)] // each includer uses its own part

use lampshade::mesh::shapes::{at, ring_loop};
use lampshade::mesh::TriMesh;
use std::collections::{HashMap, HashSet};
use std::f64::consts::{PI, TAU};

/// A closed ring (thick-walled tube): outer radius `r_outer`, wall `wall`, height `height`, base
/// at y = 0, axis +y.
pub fn closed_ring(r_outer: f64, wall: f64, height: f64, segments: usize) -> TriMesh {
    let ri = r_outer - wall;
    let profile = [(r_outer, 0.0), (r_outer, height), (ri, height), (ri, 0.0)];
    let angle = |j: usize| TAU * j as f64 / segments as f64;
    ring_loop(4, segments, |i, j| at(profile[i].0, profile[i].1, angle(j)))
}

/// A lithophane-like lampshade shell: an inner wall bulging from 45 to 53 mm radius over `height`,
/// an outer wall 1.0–2.4 mm outside it with a photo-like thickness pattern, and flat rim caps.
///
/// Faces: `4 * rows * segments + 4 * segments`.
pub fn lampshade_shell(height: f64, rows: usize, segments: usize) -> TriMesh {
    let inner = |y: f64| 45.0 + 8.0 * (PI * y / height).sin();
    // Smooth "photo" content plus fine texture, mapped to 1.0..=2.4 mm.
    let thickness = |y: f64, a: f64| {
        let v = y / height;
        let s = 0.45 * (3.0 * a + 5.0 * v).sin() * (7.0 * v).cos()
            + 0.30 * (11.0 * a - 17.0 * v).sin()
            + 0.15 * (41.0 * a + 29.0 * v).cos()
            + 0.10 * (97.0 * a).sin() * (83.0 * v).sin();
        1.7 + 0.7 * s.clamp(-1.0, 1.0)
    };
    // Rings 0..=rows go up the outside, rows+1..=2*rows+1 come down the inside.
    let rings = 2 * (rows + 1);
    ring_loop(rings, segments, |i, j| {
        let a = TAU * j as f64 / segments as f64;
        if i <= rows {
            let y = height * i as f64 / rows as f64;
            at(inner(y) + thickness(y, a), y, a)
        } else {
            let y = height * (rings - 1 - i) as f64 / rows as f64;
            at(inner(y), y, a)
        }
    })
}

/// The closed, outward-facing surface of a set of voxels: cell `[i, j, k]` spans
/// `[i, i + 1] × [j, j + 1] × [k, k + 1]` times `voxel_mm` in the mesh's (x, y, z). Only faces
/// between a filled and an empty cell are kept and corners are shared, so face-connected cells
/// that never touch along an edge alone make a closed 2-manifold.
pub fn voxels(cells: &[[i32; 3]], voxel_mm: [f64; 3]) -> TriMesh {
    let filled: HashSet<[i32; 3]> = cells.iter().copied().collect();
    let mut index: HashMap<[i32; 3], u32> = HashMap::new();
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    let mut corner = |c: [i32; 3]| {
        *index.entry(c).or_insert_with(|| {
            positions.push([0, 1, 2].map(|k| c[k] as f64 * voxel_mm[k]));
            (positions.len() - 1) as u32
        })
    };
    let mut sorted: Vec<[i32; 3]> = filled.iter().copied().collect();
    sorted.sort_unstable();
    for c in sorted {
        for d in 0..3 {
            let (u, v) = ((d + 1) % 3, (d + 2) % 3);
            for side in [1, -1] {
                let mut n = c;
                n[d] += side;
                if filled.contains(&n) {
                    continue;
                }
                // Corners 0, e_u, e_u + e_v, e_v of the face plane: e_u × e_v = e_d points out on +.
                let mut base = c;
                base[d] += (side + 1) / 2;
                let step = |du: i32, dv: i32| {
                    let mut p = base;
                    p[u] += du;
                    p[v] += dv;
                    p
                };
                let mut q = [step(0, 0), step(1, 0), step(1, 1), step(0, 1)].map(&mut corner);
                if side < 0 {
                    q.reverse();
                }
                triangles.push([q[0], q[1], q[2]]);
                triangles.push([q[0], q[2], q[3]]);
            }
        }
    }
    TriMesh::new(positions, triangles)
}

/// A closed box from the origin to `size_mm`.
pub fn block(size_mm: [f64; 3]) -> TriMesh {
    voxels(&[[0, 0, 0]], size_mm)
}
