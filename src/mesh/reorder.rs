//! Renumbering a mesh so that vertices near in space are near in memory.
//!
//! A CAD revolve or a grid written row by row numbers its vertices locally, and every pass over its
//! faces reads memory in order. An exporter that keeps edit order (or a shuffled file) does not:
//! then each face's vertices are millions of ids apart, and the topology check, the orientation and
//! the simplification each miss the cache on every corner (a 2M-vertex vase in random face order
//! checked in 0.74 s instead of 0.24 s).

use super::TriMesh;
use rayon::prelude::*;

/// A mesh renumbered for locality, with the way back to the input's vertex ids.
#[derive(Clone, Debug)]
pub struct Reordered {
    /// Vertices in Morton order of their positions; faces ordered by their smallest vertex.
    pub mesh: TriMesh,
    /// Input id of each vertex.
    pub vertex_from: Vec<u32>,
}

/// Faces sampled to tell a scattered numbering from a local one.
const SAMPLE: usize = 4096;
/// A numbering is scattered when the median face spans more than this share of the ids.
const SCATTERED_SPAN: usize = 64;
/// Bits of each quantised coordinate in the Morton code: 2048 cells a side (0.06 mm on a 130 mm
/// shade) is plenty for locality, and the code and a 31-bit vertex id fit one u64 to sort.
const AXIS_BITS: u32 = 11;

/// `mesh` renumbered for locality, or `None` when its numbering is already local (the median face
/// spans less than 1/64 of the ids), when it is small, or when a face names a missing vertex or
/// repeats one (the topology check reports those in the input's own face numbers).
pub fn local_order(mesh: &TriMesh) -> Option<Reordered> {
    let (n, nf) = (mesh.positions.len(), mesh.triangles.len());
    let bad =
        |t: &[u32; 3]| t.iter().any(|&v| v as usize >= n) || t[0] == t[1] || t[1] == t[2] || t[0] == t[2];
    if nf < SAMPLE || n >= 1 << 31 || mesh.triangles.par_iter().any(bad) {
        return None;
    }
    let mut spans: Vec<u32> = (0..SAMPLE)
        .map(|k| {
            let t = mesh.triangles[k * nf / SAMPLE];
            t.iter().max().unwrap_or(&0) - t.iter().min().unwrap_or(&0)
        })
        .collect();
    let median = *spans.select_nth_unstable(SAMPLE / 2).1 as usize;
    if median * SCATTERED_SPAN < n {
        return None;
    }
    let (lo, hi) = mesh.bounds()?;
    let top = ((1u64 << AXIS_BITS) - 1) as f64;
    let scale = [0, 1, 2].map(|k| if hi[k] > lo[k] { top / (hi[k] - lo[k]) } else { 0.0 });
    // Non-finite coordinates quantise to 0 here; the topology check refuses them afterwards.
    let quantise = |p: &[f64; 3], k: usize| ((p[k] - lo[k]) * scale[k]).clamp(0.0, top) as u64;
    let mut keyed: Vec<u64> = mesh
        .positions
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let code = spread_bits(quantise(p, 0))
                | spread_bits(quantise(p, 1)) << 1
                | spread_bits(quantise(p, 2)) << 2;
            code << 31 | i as u64
        })
        .collect();
    keyed.par_sort_unstable();
    let id_mask = (1u64 << 31) - 1;
    let vertex_from: Vec<u32> = keyed.into_par_iter().map(|k| (k & id_mask) as u32).collect();
    let mut new_id = vec![0u32; n];
    for (new, &old) in vertex_from.iter().enumerate() {
        new_id[old as usize] = new as u32;
    }
    let positions: Vec<[f64; 3]> = vertex_from.par_iter().map(|&v| mesh.positions[v as usize]).collect();
    // Faces renumbered as they are read, then sorted with their smallest vertex as the key.
    let mut triangles: Vec<[u32; 3]> =
        mesh.triangles.par_iter().map(|t| t.map(|v| new_id[v as usize])).collect();
    triangles.par_sort_unstable_by_key(|t| t[0].min(t[1]).min(t[2]));
    Some(Reordered { mesh: TriMesh::new(positions, triangles), vertex_from })
}

/// The low 21 bits of `x` moved to every third bit (bit i to bit 3i), for a Morton code.
fn spread_bits(x: u64) -> u64 {
    let mut x = x & 0x1f_ffff;
    x = (x | x << 32) & 0x001f_0000_0000_ffff;
    x = (x | x << 16) & 0x001f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{shapes, topology};

    #[test]
    fn spread_bits_puts_bit_i_at_bit_3i() {
        for i in 0..21 {
            assert_eq!(spread_bits(1 << i), 1 << (3 * i), "bit {i}");
        }
        assert_eq!(spread_bits(u64::MAX), 0x1249_2492_4924_9249);
    }

    #[test]
    fn a_shuffled_band_is_renumbered_into_the_same_surface_with_local_faces() {
        let m = shapes::cylinder(40.0, 60.0, 200, 100);
        assert!(local_order(&m).is_none(), "a revolve written ring by ring is already local");
        // Shuffle faces and vertex ids, as an exporter keeping edit order might write them.
        let mut rng = fastrand::Rng::with_seed(4);
        let mut perm: Vec<u32> = (0..m.vertex_count() as u32).collect();
        rng.shuffle(&mut perm);
        let mut positions = vec![[0.0; 3]; m.vertex_count()];
        for (old, &new) in perm.iter().enumerate() {
            positions[new as usize] = m.positions[old];
        }
        let mut triangles: Vec<[u32; 3]> = m.triangles.iter().map(|t| t.map(|v| perm[v as usize])).collect();
        rng.shuffle(&mut triangles);
        let shuffled = TriMesh::new(positions, triangles);
        let r = local_order(&shuffled).expect("a shuffled mesh is renumbered");
        // The same faces (as vertex triples, starting corner kept) over the same positions.
        let key = |t: [u32; 3], p: &[[f64; 3]]| t.map(|v| p[v as usize].map(f64::to_bits));
        let mut before: Vec<_> = shuffled.triangles.iter().map(|&t| key(t, &shuffled.positions)).collect();
        let mut after: Vec<_> = r.mesh.triangles.iter().map(|&t| key(t, &r.mesh.positions)).collect();
        before.sort_unstable();
        after.sort_unstable();
        assert!(before == after, "the faces changed");
        for (v, &from) in r.vertex_from.iter().enumerate() {
            assert_eq!(r.mesh.positions[v], shuffled.positions[from as usize]);
        }
        // Local now: the median face spans a small share of the ids.
        assert!(local_order(&r.mesh).is_none());
        assert_eq!(topology::check_lampshade(&r.mesh).map(|l| l.map(|l| l.len())), Ok([200, 200]));
    }
}
