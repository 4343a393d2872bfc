//! Reading surfaces (STL binary/ASCII, OBJ, PLY) and writing binary STL.
//!
//! Binary STL is parsed from a memory map and welded as it is parsed, one run of records per core
//! ([`stl`]); ASCII STL, OBJ ([`obj`]) and PLY ([`ply`]) have small readers here that stream through a
//! `BufReader` into flat corner or index arrays. Then one pass ([`weld`]) welds equal positions (STL
//! carries no connectivity), drops degenerate and zero-area faces and compacts the vertex list.
//! Errors name the file.

mod obj;
mod ply;
mod stl;
mod weld;

use obj::read_obj;
use ply::read_ply;
use stl::read_stl;
pub use stl::write_stl;
pub use weld::weld;

use super::TriMesh;
use std::fs::File;
use std::io::{BufRead, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Why a mesh file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum MeshIoError {
    /// The file could not be opened, read or written.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        error: std::io::Error,
    },
    /// The file has no bytes.
    #[error("{}: empty file", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// A binary STL shorter than its header's triangle count needs.
    #[error("{}: truncated: header says {declared} triangles, file holds {held}", path.display())]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Triangle count in the header.
        declared: u64,
        /// Whole triangles present.
        held: u64,
    },
    /// A coordinate is NaN or infinite.
    #[error("{}: non-finite coordinate (NaN or infinity) at {at}", path.display())]
    NotFinite {
        /// The file.
        path: PathBuf,
        /// Where: "triangle 12", "vertex 7", "line 30".
        at: String,
    },
    /// After dropping degenerate faces nothing is left.
    #[error("{}: no faces ({dropped} degenerate or zero-area faces dropped)", path.display())]
    NoFaces {
        /// The file.
        path: PathBuf,
        /// How many faces were dropped as degenerate.
        dropped: usize,
    },
    /// More triangles than the configured limit.
    #[error("{}: {count} triangles, more than the limit of {limit}", path.display())]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Triangles in the file (or declared by its header).
        count: u64,
        /// The limit.
        limit: u64,
    },
    /// The content does not follow its format.
    #[error("{}: {format} parse error at {at}: {reason}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// "STL", "OBJ" or "PLY".
        format: &'static str,
        /// Where: "line 12", "byte 4000".
        at: String,
        /// What is wrong.
        reason: String,
    },
    /// Neither the extension nor the content says STL, OBJ or PLY.
    #[error("{}: not a mesh file (expected STL, OBJ or PLY)", path.display())]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
}

/// How to read a mesh file.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReadOptions {
    /// Also merge vertices closer than this many mm (exact-position welding always happens).
    pub weld_tolerance: Option<f64>,
    /// Refuse files with more triangles than this (checked from headers before reading when possible).
    pub max_triangles: u64,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self { weld_tolerance: None, max_triangles: 20_000_000 }
    }
}

/// Read a surface from STL, OBJ or PLY (chosen by content and extension), vertices welded.
pub fn read_mesh(path: &Path) -> Result<TriMesh, MeshIoError> {
    read_mesh_with(path, &ReadOptions::default())
}

/// The file formats `read_mesh` understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    BinaryStl,
    AsciiStl,
    Obj,
    Ply,
}

/// Read a surface with explicit options (weld tolerance, triangle limit).
pub fn read_mesh_with(path: &Path, opts: &ReadOptions) -> Result<TriMesh, MeshIoError> {
    let io_err = |error| MeshIoError::Io { path: path.to_path_buf(), error };
    let mut file = File::open(path).map_err(io_err)?;
    let size = file.metadata().map_err(io_err)?.len();
    if size == 0 {
        return Err(MeshIoError::Empty { path: path.to_path_buf() });
    }
    let mut head = [0u8; 512];
    let n = read_up_to(&mut file, &mut head).map_err(io_err)?;
    let head = &head[..n];
    file.seek(SeekFrom::Start(0)).map_err(io_err)?;
    let format = detect_format(path, head, size)?;
    let raw = match format {
        Format::BinaryStl | Format::AsciiStl => read_stl(path, file, format, size, opts)?,
        Format::Obj => read_obj(path, file, opts)?,
        Format::Ply => read_ply(path, file, opts)?,
    };
    finish(path, raw, opts)
}

/// Fill `buf` as far as the file allows.
fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

fn extension_lower(path: &Path) -> String {
    path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase()
}

/// Content first (signatures that cannot be mistaken), then the extension.
fn detect_format(path: &Path, head: &[u8], size: u64) -> Result<Format, MeshIoError> {
    let ext = extension_lower(path);
    if head.starts_with(b"ply\n") || head.starts_with(b"ply\r\n") {
        return Ok(Format::Ply);
    }
    let binary_count =
        (head.len() >= 84).then(|| u32::from_le_bytes([head[80], head[81], head[82], head[83]]));
    // Many binary STLs start their header with "solid" too: an exact size match settles it.
    if let Some(n) = binary_count {
        if size == 84 + 50 * n as u64 {
            return Ok(Format::BinaryStl);
        }
    }
    let text = head.iter().all(|&b| b.is_ascii_graphic() || b.is_ascii_whitespace());
    let lower = String::from_utf8_lossy(head).to_ascii_lowercase();
    if lower.trim_start().starts_with("solid") && (text || lower.contains("facet")) {
        return Ok(Format::AsciiStl);
    }
    match ext.as_str() {
        "stl" => Ok(Format::BinaryStl), // the size check in the reader gives the precise error
        "obj" => Ok(Format::Obj),
        "ply" => Ok(Format::Ply),
        _ if text && lower.lines().any(|l| l.starts_with("v ") || l.starts_with("f ")) => Ok(Format::Obj),
        _ => Err(MeshIoError::UnknownFormat { path: path.to_path_buf() }),
    }
}

/// Faces as read, before welding: either per-corner positions (STL) or indexed.
struct RawMesh {
    positions: Vec<[f64; 3]>,
    triangles: Vec<[u32; 3]>,
    /// `Some` when the reader welded exact duplicates as it read (every position occurs once),
    /// holding whether some face repeats a position or has zero area.
    welded: Option<bool>,
}

/// Reads lines into one reused buffer (no allocation per line).
struct Lines<R> {
    reader: R,
    buf: Vec<u8>,
    number: usize,
}

impl<R: BufRead> Lines<R> {
    fn new(reader: R) -> Self {
        Self { reader, buf: Vec::with_capacity(256), number: 0 }
    }

    /// The next line (its 1-based number and text without the line end), `None` at the end.
    fn next_line(&mut self) -> std::io::Result<Option<(usize, &str)>> {
        self.buf.clear();
        if self.reader.read_until(b'\n', &mut self.buf)? == 0 {
            return Ok(None);
        }
        self.number += 1;
        while matches!(self.buf.last(), Some(b'\n' | b'\r')) {
            self.buf.pop();
        }
        // Non-UTF-8 bytes only matter inside tokens we parse; replace them with '?' in place.
        for b in &mut self.buf {
            if *b >= 0x80 {
                *b = b'?';
            }
        }
        Ok(Some((self.number, std::str::from_utf8(&self.buf).unwrap_or(""))))
    }
}

fn parse_error(path: &Path, format: &'static str, line: usize, reason: impl Into<String>) -> MeshIoError {
    MeshIoError::Parse { path: path.to_path_buf(), format, at: format!("line {line}"), reason: reason.into() }
}

fn parse_f64(tok: Option<&str>) -> Option<f64> {
    tok?.parse::<f64>().ok()
}

/// Weld, drop degenerate faces, compact, and check that something is left.
fn finish(path: &Path, raw: RawMesh, opts: &ReadOptions) -> Result<TriMesh, MeshIoError> {
    let before = raw.triangles.len();
    // Exact duplicates welded while reading need no second pass over a position table.
    let mesh = match opts.weld_tolerance {
        // Nothing to drop (the usual case): the arrays are the mesh already, in first-use order.
        None if raw.welded == Some(false) => TriMesh::new(raw.positions, raw.triangles),
        None if raw.welded.is_some() => weld::compact(&raw.positions, &raw.triangles),
        tol => weld(&raw.positions, &raw.triangles, tol),
    };
    if mesh.triangles.is_empty() {
        return Err(MeshIoError::NoFaces { path: path.to_path_buf(), dropped: before });
    }
    if mesh.triangles.len() < before {
        tracing::info!("{}: dropped {} degenerate faces", path.display(), before - mesh.triangles.len());
    }
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;

    fn dir() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    /// Write `mesh` as ASCII STL (for tests: the crate only writes binary).
    fn write_ascii_stl(path: &Path, mesh: &TriMesh) {
        let mut s = String::from("solid test\n");
        for f in 0..mesh.face_count() {
            s.push_str(" facet normal 0 0 0\n  outer loop\n");
            for p in mesh.corners(f) {
                s.push_str(&format!("   vertex {} {} {}\n", p[0] as f32, p[1] as f32, p[2] as f32));
            }
            s.push_str("  endloop\n endfacet\n");
        }
        s.push_str("endsolid test\n");
        std::fs::write(path, s).unwrap();
    }

    /// Compare meshes up to f32 rounding, same faces in the same order with the same orientation.
    fn assert_same_faces(a: &TriMesh, b: &TriMesh) {
        assert_eq!(a.face_count(), b.face_count());
        for f in 0..a.face_count() {
            for (p, q) in a.corners(f).iter().zip(b.corners(f).iter()) {
                for k in 0..3 {
                    assert!((p[k] - q[k]).abs() < 1e-4, "face {f}: {p:?} vs {q:?}");
                }
            }
        }
    }

    #[test]
    fn binary_and_ascii_stl_round_trip_and_weld() {
        let d = dir();
        let m = shapes::cylinder(10.0, 20.0, 24, 3);
        let bin = d.path().join("c.STL");
        write_stl(&bin, &m).unwrap();
        assert_eq!(std::fs::metadata(&bin).unwrap().len(), 84 + 50 * m.face_count() as u64);
        let asc = d.path().join("c_ascii.stl");
        write_ascii_stl(&asc, &m);
        let from_bin = read_mesh(&bin).unwrap();
        let from_asc = read_mesh(&asc).unwrap();
        // Welding restores the shared vertices the STL triangle soup lost.
        assert_eq!(from_bin.vertex_count(), m.vertex_count());
        assert_eq!(from_asc.vertex_count(), m.vertex_count());
        assert_same_faces(&from_bin, &m);
        assert_same_faces(&from_asc, &m);
        assert_eq!(from_bin.triangles, from_asc.triangles);
    }

    #[test]
    fn binary_stl_of_disjoint_triangles_keeps_every_corner_in_first_use_order() {
        // Three new positions a triangle: six times the reader's estimate, so its index must grow,
        // and the runs the cores read share nothing, so each run's ids follow the previous run's.
        let n = 5000u32;
        let positions: Vec<[f64; 3]> = (0..3 * n)
            .map(|i| [(i / 3) as f64, (i % 3 == 1) as u8 as f64, (i % 3 == 2) as u8 as f64])
            .collect();
        let faces: Vec<[u32; 3]> = (0..n).map(|f| [3 * f, 3 * f + 1, 3 * f + 2]).collect();
        let soup = TriMesh::new(positions, faces);
        let d = dir();
        let path = d.path().join("soup.stl");
        write_stl(&path, &soup).unwrap();
        let back = read_mesh(&path).unwrap();
        assert_eq!(back.vertex_count(), soup.vertex_count());
        assert_eq!(back.triangles, soup.triangles, "ids in order of first use");
        assert_same_faces(&back, &soup);
    }

    #[test]
    fn binary_stl_corners_far_apart_and_signed_zeros_are_one_vertex() {
        // Faces shuffled: a vertex's uses lie far beyond the reader's cache of recent corners.
        let m = shapes::cylinder(10.0, 20.0, 3000, 10);
        let mut faces = m.triangles.clone();
        let mut rng = fastrand::Rng::with_seed(7);
        rng.shuffle(&mut faces);
        let shuffled = TriMesh::new(m.positions.clone(), faces);
        let d = dir();
        let path = d.path().join("shuffled.stl");
        write_stl(&path, &shuffled).unwrap();
        let back = read_mesh(&path).unwrap();
        assert_eq!(back.vertex_count(), m.vertex_count());
        assert_same_faces(&back, &shuffled);
        // A quad whose shared corner is written once as 0.0 and once as -0.0.
        let quad = TriMesh::new(
            vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [-0.0, 1.0, -0.0], [0.0, 1.0, 0.0]],
            vec![[0, 1, 2], [0, 2, 3], [4, 2, 0]],
        );
        let path = d.path().join("zeros.stl");
        write_stl(&path, &quad).unwrap();
        let back = read_mesh(&path).unwrap();
        assert_eq!(back.vertex_count(), 4, "0.0 and -0.0 are one position");
    }

    #[test]
    fn binary_stl_drops_degenerate_faces_found_while_reading() {
        // In both of two runs: a face that repeats a corner and one whose corners are collinear.
        let m = shapes::cylinder(10.0, 20.0, 3000, 10);
        let n = m.vertex_count() as u32;
        let mut positions = m.positions.clone();
        positions.push([30.0, 0.0, 0.0]);
        positions.push([30.0, 1.0, 0.0]);
        positions.push([30.0, 2.0, 0.0]);
        let mut faces = m.triangles.clone();
        for (at, bad) in [(10, [0, 0, 1]), (20_000, [n, n + 1, n + 2]), (50_000, [5, 6, 5])] {
            faces.insert(at, bad);
        }
        let d = dir();
        let path = d.path().join("with_slivers.stl");
        write_stl(&path, &TriMesh::new(positions, faces)).unwrap();
        let back = read_mesh(&path).unwrap();
        assert_eq!(back.face_count(), m.face_count(), "the three degenerate faces are dropped");
        assert_eq!(back.vertex_count(), m.vertex_count(), "and the positions only they used");
        assert_same_faces(&back, &m);
    }

    #[test]
    fn ascii_stl_edge_cases() {
        let d = dir();
        let facet = |z: &str| {
            format!("facet normal 0 0 1\n outer loop\n  vertex 0 0 0\n  vertex 1 0 {z}\n  vertex 0 1 0\n endloop\nendfacet\n")
        };
        // A bare "solid" line (no name) and CRLF line ends are common in exports.
        let p = d.path().join("bare.stl");
        std::fs::write(&p, format!("solid\r\n{}endsolid\r\n", facet("0")).replace('\n', "\r\n")).unwrap();
        assert_eq!(read_mesh(&p).unwrap().face_count(), 1);
        std::fs::write(&p, format!("solid x\n{}{}endsolid x\n", facet("0"), facet("-inf"))).unwrap();
        let e = read_mesh(&p).unwrap_err();
        assert!(matches!(e, MeshIoError::NotFinite { ref at, .. } if at == "line 12"), "{e}");
        std::fs::write(&p, "solid x\nfacet normal 0 0 1\n outer loop\n  vertex 0 0 0\n").unwrap();
        assert!(read_mesh(&p).unwrap_err().to_string().contains("truncated"));
    }

    #[test]
    fn binary_stl_with_solid_header_is_still_binary() {
        let d = dir();
        let m = shapes::cone(10.0, 5.0, 8.0, 12, 2);
        let p = d.path().join("solid.stl");
        write_stl(&p, &m).unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        bytes[..12].copy_from_slice(b"solid export");
        std::fs::write(&p, &bytes).unwrap();
        assert_eq!(read_mesh(&p).unwrap().face_count(), m.face_count());
    }

    #[test]
    fn truncated_binary_stl_says_how_many() {
        let d = dir();
        let m = shapes::cylinder(10.0, 20.0, 10, 1);
        let p = d.path().join("t.stl");
        write_stl(&p, &m).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..84 + 50 * 7 + 20]).unwrap();
        let e = read_mesh(&p).unwrap_err().to_string();
        assert!(e.contains("truncated: header says 20 triangles, file holds 7"), "{e}");
        assert!(e.contains("t.stl"), "{e}");
    }

    #[test]
    fn nan_empty_and_no_faces_are_typed_errors() {
        let d = dir();
        let nan = d.path().join("nan.obj");
        std::fs::write(&nan, "v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n").unwrap();
        assert!(matches!(read_mesh(&nan), Err(MeshIoError::NotFinite { .. })));
        let empty = d.path().join("empty.stl");
        std::fs::write(&empty, "").unwrap();
        assert!(matches!(read_mesh(&empty), Err(MeshIoError::Empty { .. })));
        let flat = d.path().join("flat.obj");
        std::fs::write(&flat, "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 1 2\n").unwrap();
        assert!(matches!(read_mesh(&flat), Err(MeshIoError::NoFaces { dropped: 2, .. })));
        let text = d.path().join("notes.txt");
        std::fs::write(&text, "hello\n").unwrap();
        assert!(matches!(read_mesh(&text), Err(MeshIoError::UnknownFormat { .. })));
        // Binary STL with a NaN coordinate.
        let m = shapes::cylinder(10.0, 20.0, 6, 1);
        let p = d.path().join("nan.stl");
        write_stl(&p, &m).unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        let at = 84 + 50 * 3 + 12;
        bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        let e = read_mesh(&p).unwrap_err();
        assert!(matches!(e, MeshIoError::NotFinite { ref at, .. } if at == "triangle 3"), "{e}");
    }

    #[test]
    fn obj_with_polygons_and_negative_indices() {
        let d = dir();
        let p = d.path().join("quad.OBJ");
        std::fs::write(
            &p,
            "# quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1 4//1\nf -4 -2 -1\n",
        )
        .unwrap();
        let m = read_mesh(&p).unwrap();
        assert_eq!(m.vertex_count(), 4);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [0, 2, 3]]);
    }

    #[test]
    fn ply_ascii_and_binary_match_the_source_mesh() {
        let d = dir();
        let m = shapes::vase(20.0, 30.0, 16, 6);
        // ASCII PLY with an extra property and an extra element to skip.
        let mut s = format!(
            "ply\nformat ascii 1.0\ncomment test\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nelement face {}\nproperty list uchar int vertex_indices\nelement edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n",
            m.vertex_count(),
            m.face_count()
        );
        for p in &m.positions {
            s.push_str(&format!("{} {} {} 7\n", p[0], p[1], p[2]));
        }
        for t in &m.triangles {
            s.push_str(&format!("3 {} {} {}\n", t[0], t[1], t[2]));
        }
        s.push_str("0 1\n");
        let asc = d.path().join("v.ply");
        std::fs::write(&asc, s).unwrap();
        let a = read_mesh(&asc).unwrap();
        assert_eq!(a.vertex_count(), m.vertex_count());
        assert_same_faces(&a, &m);
        // Binary little-endian, doubles and a uint index list.
        let mut b = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nelement face {}\nproperty list uchar uint vertex_indices\nend_header\n",
            m.vertex_count(),
            m.face_count()
        )
        .into_bytes();
        for p in &m.positions {
            for c in p {
                b.extend_from_slice(&c.to_le_bytes());
            }
        }
        for t in &m.triangles {
            b.push(3);
            for v in t {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        let bin = d.path().join("v_bin.PLY");
        std::fs::write(&bin, &b).unwrap();
        let r = read_mesh(&bin).unwrap();
        assert_eq!(r.vertex_count(), m.vertex_count());
        assert_same_faces(&r, &m);
        assert_eq!(r, a, "ASCII and binary PLY of one mesh read alike");
        // Truncated binary PLY is an error, not a panic.
        std::fs::write(&bin, &b[..b.len() - 5]).unwrap();
        let e = read_mesh(&bin).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
    }

    #[test]
    fn tolerance_welding_merges_near_duplicates_only() {
        let pos = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0 + 1e-5, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [-0.0, 1.0, 0.0],
        ];
        let tris = vec![[0, 1, 2], [3, 4, 5]];
        let exact = weld(&pos, &tris, None);
        assert_eq!(exact.vertex_count(), 5, "-0.0 and 0.0 weld exactly; 1e-5 apart does not");
        let tol = weld(&pos, &tris, Some(1e-4));
        assert_eq!(tol.vertex_count(), 4);
        assert_eq!(tol.triangles, vec![[0, 1, 2], [1, 3, 2]]);
    }

    #[test]
    fn triangle_limit_is_checked_from_the_header() {
        let d = dir();
        let m = shapes::cylinder(10.0, 20.0, 10, 2);
        let p = d.path().join("big.stl");
        write_stl(&p, &m).unwrap();
        let opts = ReadOptions { max_triangles: 10, ..Default::default() };
        assert!(matches!(read_mesh_with(&p, &opts), Err(MeshIoError::TooLarge { count: 40, limit: 10, .. })));
    }
}
