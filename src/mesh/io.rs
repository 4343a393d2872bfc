//! Reading surfaces (STL binary/ASCII, OBJ, PLY) and writing binary STL.
//!
//! Owner: mesh I/O work (issue 2). Signatures below are what the rest of the crate calls.

use super::TriMesh;
use std::path::Path;

/// Why a mesh file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum MeshIoError {
    /// Placeholder until the readers land.
    #[error("{0}")]
    Other(String),
}

/// Read a surface from STL, OBJ or PLY (chosen by content and extension), vertices welded.
pub fn read_mesh(path: &Path) -> Result<TriMesh, MeshIoError> {
    Err(MeshIoError::Other(format!("{}: mesh reading is not implemented yet", path.display())))
}

/// Write a binary STL.
pub fn write_stl(path: &Path, mesh: &TriMesh) -> Result<(), MeshIoError> {
    let _ = mesh;
    Err(MeshIoError::Other(format!("{}: STL writing is not implemented yet", path.display())))
}
