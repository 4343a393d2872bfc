//! Stand a lampshade upright: find its axis and turn it onto +y, the axis the slicer prints along z.
//!
//! `generate` writes the shell in the input's frame, and CAD exports usually stand on +z. A shade's
//! axis is the one direction in which a line through the middle of its bounding box goes through the
//! hole without meeting the wall; every line across the axis through the middle crosses the wall.

use crate::mesh::TriMesh;

/// A principal axis of the mesh's frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    /// x.
    X,
    /// y (the slicer's up).
    Y,
    /// z.
    Z,
}

impl Axis {
    fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }
}

/// The axis of the shade's hole: the first of y, z, x along which the line through the bounding box's
/// middle meets no triangle. `None` if every such line meets the wall (not a lampshade-like part).
pub(crate) fn hole_axis(mesh: &TriMesh) -> Option<Axis> {
    let (lo, hi) = mesh.bounds()?;
    let mid = [0, 1, 2].map(|k| (lo[k] + hi[k]) / 2.0);
    [Axis::Y, Axis::Z, Axis::X].into_iter().find(|&a| !line_meets_mesh(mesh, a.index(), mid))
}

/// Whether the line through `p` along axis `k` meets any triangle (in projection onto the other two).
fn line_meets_mesh(mesh: &TriMesh, k: usize, p: [f64; 3]) -> bool {
    let (u, v) = ((k + 1) % 3, (k + 2) % 3);
    let q = [p[u], p[v]];
    mesh.triangles.iter().any(|t| {
        let c = t.map(|i| {
            let x = mesh.positions[i as usize];
            [x[u], x[v]]
        });
        point_in_triangle(q, c)
    })
}

fn point_in_triangle(q: [f64; 2], c: [[f64; 2]; 3]) -> bool {
    let side = |a: [f64; 2], b: [f64; 2]| (b[0] - a[0]) * (q[1] - a[1]) - (b[1] - a[1]) * (q[0] - a[0]);
    let (d0, d1, d2) = (side(c[0], c[1]), side(c[1], c[2]), side(c[2], c[0]));
    let neg = d0 < 0.0 || d1 < 0.0 || d2 < 0.0;
    let pos = d0 > 0.0 || d1 > 0.0 || d2 > 0.0;
    !(neg && pos)
}

/// Turn `mesh` so that its hole axis is +y (proper rotations only, so faces keep their orientation)
/// and say what was done; a mesh already along y, or with no clear axis, is left as it is.
pub fn stand_upright(mesh: &mut TriMesh) -> Option<&'static str> {
    type Turn = fn([f64; 3]) -> [f64; 3];
    let (turn, note): (Turn, _) = match hole_axis(mesh)? {
        Axis::Y => return None,
        // The inverse of litho's z-to-y turn, so a CAD shade prints with its +z top up.
        Axis::Z => (|p| [p[0], p[2], -p[1]], "turned the part's +z axis to the printer's z"),
        Axis::X => (|p| [-p[1], p[0], p[2]], "turned the part's +x axis to the printer's z"),
    };
    for p in &mut mesh.positions {
        *p = turn(*p);
    }
    Some(note)
}

/// Half a turn about x (a proper rotation): the upright part's top goes down onto the plate.
pub(crate) fn turn_over(mesh: &mut TriMesh) {
    for p in &mut mesh.positions {
        *p = [p[0], -p[1], -p[2]];
    }
}

/// [`stand_upright`], then [`turn_over`] when the shade's top rim goes on the plate: a fitting's
/// flat spider is then the first layers. Says what was done.
pub fn stand_for_print(mesh: &mut TriMesh, plate: crate::litho::fitting::Rim) -> Option<String> {
    let upright = stand_upright(mesh);
    if plate == crate::litho::fitting::Rim::Bottom {
        return upright.map(String::from);
    }
    turn_over(mesh);
    Some(match upright {
        Some(u) => format!("{u}, then turned over to print from the top rim"),
        None => "turned over to print from the top rim".into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    /// A closed ring (two cylinders joined at the rims) about +y.
    fn ring() -> TriMesh {
        let inner = shapes::cylinder(20.0, 30.0, 32, 2);
        let outer = shapes::cylinder(22.0, 30.0, 32, 2);
        let n = inner.positions.len() as u32;
        // Open rims do not matter for the axis.
        TriMesh::new(
            inner.positions.iter().chain(&outer.positions).copied().collect(),
            inner.triangles.iter().copied().chain(outer.triangles.iter().map(|t| t.map(|i| i + n))).collect(),
        )
    }

    #[test]
    fn a_ring_standing_on_z_is_turned_to_y_with_its_top_up() {
        let mut m = ring();
        let top_y = m.bounds().unwrap().1[1];
        // Stand it on z as CAD does: (x, y, z) -> (x, -z, y).
        for p in &mut m.positions {
            *p = [p[0], -p[2], p[1]];
        }
        assert_eq!(hole_axis(&m), Some(Axis::Z));
        let vol = m.signed_volume();
        assert!(stand_upright(&mut m).is_some());
        assert_eq!(hole_axis(&m), Some(Axis::Y));
        assert!((m.bounds().unwrap().1[1] - top_y).abs() < 1e-9, "the top went down");
        assert!((m.signed_volume() - vol).abs() < 1e-6 * vol.abs().max(1.0), "orientation changed");
        let mut again = m.clone();
        assert_eq!(stand_upright(&mut again), None);
        assert_eq!(again.positions, m.positions);
    }

    #[test]
    fn a_ring_lying_on_x_is_turned_to_y() {
        let mut m = ring();
        for p in &mut m.positions {
            *p = [p[1], -p[0], p[2]];
        }
        assert_eq!(hole_axis(&m), Some(Axis::X));
        stand_upright(&mut m);
        assert_eq!(hole_axis(&m), Some(Axis::Y));
    }

    #[test]
    fn a_solid_block_has_no_hole_axis() {
        let m = shapes::sphere_zone(20.0, -15.0, 15.0, 32, 16);
        // An open sphere zone has its hole along y; closing it with a lid leaves none.
        assert_eq!(hole_axis(&m), Some(Axis::Y));
        let mut lid = m.clone();
        let (lo, hi) = lid.bounds().unwrap();
        let c = lid.positions.len() as u32;
        lid.positions.push([(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0]);
        lid.positions.push([lo[0] - 1.0, lo[1], lo[2] - 1.0]);
        lid.positions.push([hi[0] + 1.0, lo[1], lo[2] - 1.0]);
        lid.positions.push([0.0, lo[1], hi[2] + 1.0]);
        lid.triangles.push([c + 1, c + 2, c + 3]);
        // The big flat triangle under the zone blocks the y line; lines along z and x cross the wall.
        assert_eq!(hole_axis(&lid), None);
    }
}
