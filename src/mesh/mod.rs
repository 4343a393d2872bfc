//! Indexed triangle meshes: the type, reading and writing, topology checks, refinement, renumbering
//! for locality, shapes.

pub mod intersect;
pub mod io;
pub mod refine;
pub mod reorder;
pub mod shapes;
pub(crate) mod simplify;
pub mod topology;
pub(crate) mod vector;

/// An indexed triangle mesh in millimetres, f64 positions, counter-clockwise faces.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions (x, y, z) in mm.
    pub positions: Vec<[f64; 3]>,
    /// Faces as indices into `positions`, counter-clockwise seen from the side the normal points to.
    pub triangles: Vec<[u32; 3]>,
}

impl<'a> From<&'a TriMesh> for std::borrow::Cow<'a, TriMesh> {
    fn from(m: &'a TriMesh) -> Self {
        std::borrow::Cow::Borrowed(m)
    }
}

impl From<TriMesh> for std::borrow::Cow<'_, TriMesh> {
    fn from(m: TriMesh) -> Self {
        std::borrow::Cow::Owned(m)
    }
}

impl TriMesh {
    /// A mesh from positions and faces.
    pub fn new(positions: Vec<[f64; 3]>, triangles: Vec<[u32; 3]>) -> Self {
        Self { positions, triangles }
    }

    /// Number of vertices.
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    /// Number of faces.
    pub fn face_count(&self) -> usize {
        self.triangles.len()
    }

    /// The three corner positions of face `f`.
    pub fn corners(&self, f: usize) -> [[f64; 3]; 3] {
        let [a, b, c] = self.triangles[f];
        [self.positions[a as usize], self.positions[b as usize], self.positions[c as usize]]
    }

    /// The axis-aligned bounding box (min corner, max corner) of face `f`.
    pub(crate) fn face_bounds(&self, f: usize) -> ([f64; 3], [f64; 3]) {
        let c = self.corners(f);
        let lo = [0, 1, 2].map(|k| c[0][k].min(c[1][k]).min(c[2][k]));
        let hi = [0, 1, 2].map(|k| c[0][k].max(c[1][k]).max(c[2][k]));
        (lo, hi)
    }

    /// Signed volume enclosed (positive for a closed, outward-oriented mesh).
    pub fn signed_volume(&self) -> f64 {
        (0..self.triangles.len())
            .map(|f| {
                let [a, b, c] = self.corners(f);
                (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                    + a[2] * (b[0] * c[1] - b[1] * c[0]))
                    / 6.0
            })
            .sum()
    }

    /// Area of face `f`.
    pub fn face_area(&self, f: usize) -> f64 {
        let [a, b, c] = self.corners(f);
        0.5 * vector::norm(vector::cross(vector::sub(b, a), vector::sub(c, a)))
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len()).map(|f| self.face_area(f)).sum()
    }

    /// Axis-aligned bounding box (min, max); `None` for an empty mesh.
    pub fn bounds(&self) -> Option<([f64; 3], [f64; 3])> {
        let mut it = self.positions.iter();
        let first = *it.next()?;
        Some(it.fold((first, first), |(mut lo, mut hi), p| {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
            (lo, hi)
        }))
    }
}
