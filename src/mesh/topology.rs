//! Edge topology: boundary loops, manifoldness, orientation checks.
//!
//! Owner: lithophane work (issue 2). The signatures here are what the rest of the crate calls.

use super::TriMesh;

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

/// Classify every edge of `mesh`.
pub fn edge_report(mesh: &TriMesh) -> EdgeReport {
    let _ = mesh;
    todo!("edge_report lands with the lithophane work")
}
