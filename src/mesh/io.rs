//! Reading surfaces (STL binary/ASCII, OBJ, PLY) and writing binary STL.
//!
//! Binary STL goes through `stl_io`; ASCII STL, OBJ and PLY have small readers here. Every reader
//! streams through a `BufReader` into flat corner or index arrays, then one pass
//! welds equal positions (STL carries no connectivity), drops degenerate and zero-area faces and
//! compacts the vertex list. Errors name the file.

use super::TriMesh;
use std::collections::HashMap;
use std::fs::File;
use std::hash::{BuildHasherDefault, Hasher};
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Why a mesh file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum MeshIoError {
    /// The file could not be opened, read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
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
    let io_err = |source| MeshIoError::Io { path: path.to_path_buf(), source };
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
}

/// Hides a leading "solid" in a binary STL header so `stl_io` does not take it for ASCII.
struct MaskedHeader<R> {
    inner: R,
    pos: u64,
}

impl<R: Read> Read for MaskedHeader<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        let masked = (80u64.saturating_sub(self.pos) as usize).min(n);
        buf[..masked].fill(0);
        self.pos += n as u64;
        Ok(n)
    }
}

impl<R: Seek> Seek for MaskedHeader<R> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(to)?;
        Ok(self.pos)
    }
}

fn read_stl(
    path: &Path,
    file: File,
    format: Format,
    size: u64,
    opts: &ReadOptions,
) -> Result<RawMesh, MeshIoError> {
    let io_err = |source| MeshIoError::Io { path: path.to_path_buf(), source };
    let mut capacity = 0usize;
    if format == Format::BinaryStl {
        if size < 84 {
            return Err(MeshIoError::Parse {
                path: path.to_path_buf(),
                format: "STL",
                at: format!("byte {size}"),
                reason: "binary STL needs an 84-byte header".into(),
            });
        }
        let mut count = [0u8; 4];
        let mut f = &file;
        f.seek(SeekFrom::Start(80)).map_err(io_err)?;
        f.read_exact(&mut count).map_err(io_err)?;
        f.seek(SeekFrom::Start(0)).map_err(io_err)?;
        let declared = u32::from_le_bytes(count) as u64;
        let held = (size - 84) / 50;
        if held < declared {
            return Err(MeshIoError::Truncated { path: path.to_path_buf(), declared, held });
        }
        if declared > opts.max_triangles {
            return Err(MeshIoError::TooLarge {
                path: path.to_path_buf(),
                count: declared,
                limit: opts.max_triangles,
            });
        }
        if held > declared {
            tracing::warn!(
                "{}: {} bytes after the last triangle ignored",
                path.display(),
                size - 84 - 50 * declared
            );
        }
        capacity = declared as usize;
    }
    if format == Format::AsciiStl {
        return read_ascii_stl(path, file, opts);
    }
    let mut reader = MaskedHeader { inner: BufReader::with_capacity(1 << 16, file), pos: 0 };
    let mut iter = stl_io::create_stl_reader(&mut reader).map_err(|e| stl_error(path, e, 0))?;
    // A closed or open triangle soup has about one distinct position per six corners.
    let mut positions = Vec::with_capacity(capacity / 2 + 16);
    let mut triangles = Vec::with_capacity(capacity);
    let mut corners = CornerIndex::new(capacity / 2 + 16);
    for (t, tri) in iter.by_ref().enumerate() {
        let tri = tri.map_err(|e| stl_error(path, e, t))?;
        let mut face = [0u32; 3];
        for (k, v) in tri.vertices.iter().enumerate() {
            if !v.0.iter().all(|c| c.is_finite()) {
                return Err(MeshIoError::NotFinite { path: path.to_path_buf(), at: format!("triangle {t}") });
            }
            face[k] = corners.id(v.0, &mut positions);
        }
        triangles.push(face);
        if triangles.len() as u64 > opts.max_triangles {
            return Err(MeshIoError::TooLarge {
                path: path.to_path_buf(),
                count: triangles.len() as u64,
                limit: opts.max_triangles,
            });
        }
    }
    Ok(RawMesh { positions, triangles })
}

/// ASCII STL by hand: `stl_io`'s reader needs "solid " with a space, allocates per line and
/// reports NaN as a generic parse error; this one takes any `solid` line and names the line.
fn read_ascii_stl(path: &Path, file: File, opts: &ReadOptions) -> Result<RawMesh, MeshIoError> {
    let io_err = |source| MeshIoError::Io { path: path.to_path_buf(), source };
    let mut lines = Lines::new(BufReader::with_capacity(1 << 16, file));
    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let mut in_loop = 0usize; // vertices seen in the current loop
    while let Some((n, line)) = lines.next_line().map_err(io_err)? {
        let mut toks = line.split_ascii_whitespace();
        match toks.next() {
            Some("vertex") => {
                let (x, y, z) = (parse_f64(toks.next()), parse_f64(toks.next()), parse_f64(toks.next()));
                let (Some(x), Some(y), Some(z)) = (x, y, z) else {
                    return Err(parse_error(path, "STL", n, "a vertex needs three numbers"));
                };
                if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                    return Err(MeshIoError::NotFinite { path: path.to_path_buf(), at: format!("line {n}") });
                }
                positions.push([x, y, z]);
                in_loop += 1;
            }
            Some("endloop") => {
                if in_loop != 3 {
                    return Err(parse_error(
                        path,
                        "STL",
                        n,
                        format!("a facet needs 3 vertices, found {in_loop}"),
                    ));
                }
                let b = (positions.len() - 3) as u32;
                triangles.push([b, b + 1, b + 2]);
                in_loop = 0;
                if triangles.len() as u64 > opts.max_triangles {
                    return Err(MeshIoError::TooLarge {
                        path: path.to_path_buf(),
                        count: triangles.len() as u64,
                        limit: opts.max_triangles,
                    });
                }
            }
            _ => {}
        }
    }
    if in_loop != 0 {
        return Err(parse_error(path, "STL", lines.number, "file ends inside a facet (truncated?)"));
    }
    Ok(RawMesh { positions, triangles })
}

fn stl_error(path: &Path, e: std::io::Error, triangle: usize) -> MeshIoError {
    MeshIoError::Parse {
        path: path.to_path_buf(),
        format: "STL",
        at: format!("triangle {triangle}"),
        reason: e.to_string(),
    }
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

fn read_obj(path: &Path, file: File, opts: &ReadOptions) -> Result<RawMesh, MeshIoError> {
    let io_err = |source| MeshIoError::Io { path: path.to_path_buf(), source };
    let mut lines = Lines::new(BufReader::with_capacity(1 << 16, file));
    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let mut polygon: Vec<u32> = Vec::with_capacity(8);
    while let Some((n, line)) = lines.next_line().map_err(io_err)? {
        let mut toks = line.split_ascii_whitespace();
        match toks.next() {
            Some("v") => {
                let (x, y, z) = (parse_f64(toks.next()), parse_f64(toks.next()), parse_f64(toks.next()));
                let (Some(x), Some(y), Some(z)) = (x, y, z) else {
                    return Err(parse_error(path, "OBJ", n, "a vertex needs three numbers"));
                };
                if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                    return Err(MeshIoError::NotFinite { path: path.to_path_buf(), at: format!("line {n}") });
                }
                positions.push([x, y, z]);
            }
            Some("f") => {
                polygon.clear();
                for tok in toks {
                    let idx = tok.split('/').next().unwrap_or("");
                    let i: i64 =
                        idx.parse().map_err(|_| parse_error(path, "OBJ", n, format!("bad index {tok:?}")))?;
                    // OBJ indices are 1-based; negative ones count back from the latest vertex.
                    let k = if i > 0 { i - 1 } else { positions.len() as i64 + i };
                    if i == 0 || k < 0 || k >= positions.len() as i64 {
                        return Err(parse_error(path, "OBJ", n, format!("index {i} out of range")));
                    }
                    polygon.push(k as u32);
                }
                if polygon.len() < 3 {
                    return Err(parse_error(path, "OBJ", n, "a face needs at least three vertices"));
                }
                for k in 1..polygon.len() - 1 {
                    triangles.push([polygon[0], polygon[k], polygon[k + 1]]);
                }
                if triangles.len() as u64 > opts.max_triangles {
                    return Err(MeshIoError::TooLarge {
                        path: path.to_path_buf(),
                        count: triangles.len() as u64,
                        limit: opts.max_triangles,
                    });
                }
            }
            _ => {}
        }
    }
    Ok(RawMesh { positions, triangles })
}

/// A PLY scalar type.
#[derive(Clone, Copy, Debug)]
enum PlyType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl PlyType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    /// Decode one value from `b` (exactly `size()` bytes).
    fn decode(self, b: &[u8], big_endian: bool) -> f64 {
        macro_rules! num {
            ($t:ty) => {{
                let a = b.try_into().unwrap();
                (if big_endian { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }) as f64
            }};
        }
        match self {
            Self::I8 => b[0] as i8 as f64,
            Self::U8 => b[0] as f64,
            Self::I16 => num!(i16),
            Self::U16 => num!(u16),
            Self::I32 => num!(i32),
            Self::U32 => num!(u32),
            Self::F32 => num!(f32),
            Self::F64 => num!(f64),
        }
    }
}

/// One property of a PLY element.
#[derive(Debug)]
enum PlyProperty {
    Scalar { name: String, ty: PlyType },
    List { name: String, count: PlyType, item: PlyType },
}

/// One element block of a PLY header.
#[derive(Debug)]
struct PlyElement {
    name: String,
    count: u64,
    properties: Vec<PlyProperty>,
}

fn read_ply(path: &Path, file: File, opts: &ReadOptions) -> Result<RawMesh, MeshIoError> {
    let io_err = |source| MeshIoError::Io { path: path.to_path_buf(), source };
    let mut lines = Lines::new(BufReader::with_capacity(1 << 16, file));
    let mut format = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    loop {
        let Some((n, line)) = lines.next_line().map_err(io_err)? else {
            return Err(parse_error(path, "PLY", lines.number, "header has no end_header"));
        };
        let toks: Vec<&str> = line.split_ascii_whitespace().collect();
        match toks.as_slice() {
            ["ply"] if n == 1 => {}
            ["format", f, _] => format = Some(f.to_string()),
            ["element", name, count] => {
                let count = count.parse().map_err(|_| parse_error(path, "PLY", n, "bad element count"))?;
                elements.push(PlyElement { name: name.to_string(), count, properties: Vec::new() });
            }
            ["property", "list", c, i, name] => {
                let (Some(count), Some(item)) = (PlyType::parse(c), PlyType::parse(i)) else {
                    return Err(parse_error(path, "PLY", n, "unknown list type"));
                };
                let el = elements
                    .last_mut()
                    .ok_or_else(|| parse_error(path, "PLY", n, "property before element"))?;
                el.properties.push(PlyProperty::List { name: name.to_string(), count, item });
            }
            ["property", t, name] => {
                let ty = PlyType::parse(t)
                    .ok_or_else(|| parse_error(path, "PLY", n, format!("unknown type {t}")))?;
                let el = elements
                    .last_mut()
                    .ok_or_else(|| parse_error(path, "PLY", n, "property before element"))?;
                el.properties.push(PlyProperty::Scalar { name: name.to_string(), ty });
            }
            ["end_header"] => break,
            ["comment", ..] | ["obj_info", ..] | [] => {}
            _ => return Err(parse_error(path, "PLY", n, format!("unexpected header line {line:?}"))),
        }
    }
    let big_endian = match format.as_deref() {
        Some("ascii") => None,
        Some("binary_little_endian") => Some(false),
        Some("binary_big_endian") => Some(true),
        other => return Err(parse_error(path, "PLY", lines.number, format!("unknown format {other:?}"))),
    };
    let faces_declared: u64 = elements.iter().filter(|e| e.name == "face").map(|e| e.count).sum();
    if faces_declared > opts.max_triangles {
        return Err(MeshIoError::TooLarge {
            path: path.to_path_buf(),
            count: faces_declared,
            limit: opts.max_triangles,
        });
    }
    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let mut polygon: Vec<u32> = Vec::with_capacity(8);
    let mut values: Vec<f64> = Vec::with_capacity(16);
    let mut reader = lines.reader;
    let mut line_no = lines.number;
    let mut text = Lines::new(&mut reader);
    for el in &elements {
        let xyz: Option<[usize; 3]> = (el.name == "vertex")
            .then(|| {
                let find = |want: &str| {
                    el.properties
                        .iter()
                        .position(|p| matches!(p, PlyProperty::Scalar { name, .. } if name == want))
                };
                [find("x"), find("y"), find("z")]
            })
            .map(|f| match f {
                [Some(x), Some(y), Some(z)] => Ok([x, y, z]),
                _ => Err(parse_error(path, "PLY", line_no, "vertex element lacks x, y or z")),
            })
            .transpose()?;
        let face_list = (el.name == "face").then(|| {
            el.properties.iter().position(|p| matches!(p, PlyProperty::List { name, .. } if name == "vertex_indices" || name == "vertex_index"))
        });
        if let Some(None) = face_list {
            return Err(parse_error(path, "PLY", line_no, "face element lacks vertex_indices"));
        }
        if xyz.is_some() {
            positions.reserve(el.count.min(1 << 26) as usize);
        }
        for item in 0..el.count {
            // `values` holds scalars in order; a list contributes its items, and `list_at` records where.
            values.clear();
            let mut list_span = (0usize, 0usize);
            match big_endian {
                None => {
                    let Some((k, line)) = text.next_line().map_err(io_err)? else {
                        return Err(parse_error(
                            path,
                            "PLY",
                            line_no + text.number,
                            format!("file ends inside {} {item}", el.name),
                        ));
                    };
                    let mut toks = line.split_ascii_whitespace();
                    let bad = || parse_error(path, "PLY", line_no + k, format!("bad {} {item}", el.name));
                    for (k, p) in el.properties.iter().enumerate() {
                        match p {
                            PlyProperty::Scalar { .. } => {
                                values.push(parse_f64(toks.next()).ok_or_else(bad)?)
                            }
                            PlyProperty::List { .. } => {
                                let c = parse_f64(toks.next()).ok_or_else(bad)? as usize;
                                let start = values.len();
                                for _ in 0..c {
                                    values.push(parse_f64(toks.next()).ok_or_else(bad)?);
                                }
                                if face_list == Some(Some(k)) {
                                    list_span = (start, values.len());
                                }
                            }
                        }
                    }
                }
                Some(be) => {
                    let mut b = [0u8; 8];
                    let eof = |e: std::io::Error| {
                        if e.kind() == std::io::ErrorKind::UnexpectedEof {
                            MeshIoError::Parse {
                                path: path.to_path_buf(),
                                format: "PLY",
                                at: format!("{} {item}", el.name),
                                reason: "truncated: file ends early".into(),
                            }
                        } else {
                            io_err(e)
                        }
                    };
                    for (k, p) in el.properties.iter().enumerate() {
                        match p {
                            PlyProperty::Scalar { ty, .. } => {
                                text.reader.read_exact(&mut b[..ty.size()]).map_err(eof)?;
                                values.push(ty.decode(&b[..ty.size()], be));
                            }
                            PlyProperty::List { count, item: it, .. } => {
                                text.reader.read_exact(&mut b[..count.size()]).map_err(eof)?;
                                let c = count.decode(&b[..count.size()], be) as usize;
                                let start = values.len();
                                for _ in 0..c {
                                    text.reader.read_exact(&mut b[..it.size()]).map_err(eof)?;
                                    values.push(it.decode(&b[..it.size()], be));
                                }
                                if face_list == Some(Some(k)) {
                                    list_span = (start, values.len());
                                }
                            }
                        }
                    }
                }
            }
            if let Some([x, y, z]) = xyz {
                // Scalars come before any list in a vertex element in practice; index by position.
                let p = [values[x], values[y], values[z]];
                if !p.iter().all(|c| c.is_finite()) {
                    return Err(MeshIoError::NotFinite {
                        path: path.to_path_buf(),
                        at: format!("vertex {item}"),
                    });
                }
                positions.push(p);
            }
            if face_list.is_some() {
                polygon.clear();
                for &v in &values[list_span.0..list_span.1] {
                    if v < 0.0 || v >= positions.len() as f64 {
                        return Err(MeshIoError::Parse {
                            path: path.to_path_buf(),
                            format: "PLY",
                            at: format!("face {item}"),
                            reason: format!("vertex index {v} out of range"),
                        });
                    }
                    polygon.push(v as u32);
                }
                if polygon.len() >= 3 {
                    for k in 1..polygon.len() - 1 {
                        triangles.push([polygon[0], polygon[k], polygon[k + 1]]);
                    }
                }
            }
        }
        line_no += text.number;
        text.number = 0;
    }
    Ok(RawMesh { positions, triangles })
}

/// A fast hasher for position keys (three u64 bit patterns); SipHash is needlessly slow here.
#[derive(Default)]
struct PositionHasher(u64);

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

type PositionMap<K> = HashMap<K, u32, BuildHasherDefault<PositionHasher>>;

/// Slots of [`CornerIndex`]'s cache: more than the distinct corners between a vertex's uses in
/// a revolve written ring by ring (one ring of 1000–2000 segments), small enough for L2.
const RECENT_SLOTS: usize = 1 << 14;

/// One id per distinct position while a binary STL streams by, so the reader never holds the
/// soup (three positions per triangle: 290 MB for 4M triangles).
///
/// Triangles arrive strip by strip, so most corners repeat one seen a ring or less before: a small
/// direct-mapped cache answers those, and only the rest go to the map.
struct CornerIndex {
    recent: Vec<([u32; 3], u32)>,
    map: PositionMap<[u32; 3]>,
}

impl CornerIndex {
    fn new(capacity: usize) -> Self {
        let mut map = PositionMap::default();
        map.reserve(capacity);
        // All-ones bits are a NaN, which the reader refuses before asking: never a real key.
        CornerIndex { recent: vec![([u32::MAX; 3], 0); RECENT_SLOTS], map }
    }

    /// The id of `p` (pushed onto `positions` when it is new).
    #[inline]
    fn id(&mut self, p: [f32; 3], positions: &mut Vec<[f64; 3]>) -> u32 {
        // + 0.0 turns -0.0 into 0.0, so both are one position.
        let key = p.map(|c| (c + 0.0).to_bits());
        let h = (key[0] as u64)
            .wrapping_mul(0x9e37_79b9_7f4a_7c15)
            .wrapping_add((key[1] as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f))
            .wrapping_add((key[2] as u64).wrapping_mul(0x1656_67b1_9e37_79f9));
        let slot = (h >> (64 - RECENT_SLOTS.trailing_zeros())) as usize;
        let cached = self.recent[slot];
        if cached.0 == key {
            return cached.1;
        }
        let next = positions.len() as u32;
        let id = *self.map.entry(key).or_insert(next);
        if id == next {
            positions.push(p.map(|c| c as f64));
        }
        self.recent[slot] = (key, id);
        id
    }
}

/// Weld, drop degenerate faces, compact, and check that something is left.
fn finish(path: &Path, raw: RawMesh, opts: &ReadOptions) -> Result<TriMesh, MeshIoError> {
    let before = raw.triangles.len();
    let mesh = weld(&raw.positions, &raw.triangles, opts.weld_tolerance);
    if mesh.triangles.is_empty() {
        return Err(MeshIoError::NoFaces { path: path.to_path_buf(), dropped: before });
    }
    if mesh.triangles.len() < before {
        tracing::info!("{}: dropped {} degenerate faces", path.display(), before - mesh.triangles.len());
    }
    Ok(mesh)
}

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
fn zero_area(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> bool {
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
    let n2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2];
    let scale = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    // |u × v|² = |u|²|v|² sin²θ: zero area when sin θ is below ~1e-12 (f32 input noise is ~1e-7).
    n2 <= scale * 1e-24
}

/// Write a binary STL, through a temporary file renamed into place so a failed write never
/// leaves a half-written file where a good one was.
pub fn write_stl(path: &Path, mesh: &TriMesh) -> Result<(), MeshIoError> {
    let io_err = |source| MeshIoError::Io { path: path.to_path_buf(), source };
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut tmp =
        tempfile::Builder::new().prefix(".lampshade-").suffix(".stl.tmp").tempfile_in(dir).map_err(io_err)?;
    {
        let triangles = mesh.triangles.iter().map(|t| {
            let [a, b, c] = t.map(|v| mesh.positions[v as usize]);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(f64::MIN_POSITIVE);
            let f = |p: [f64; 3]| [p[0] as f32, p[1] as f32, p[2] as f32];
            stl_io::Triangle {
                normal: stl_io::Normal::new(f([n[0] / len, n[1] / len, n[2] / len])),
                vertices: [stl_io::Vertex::new(f(a)), stl_io::Vertex::new(f(b)), stl_io::Vertex::new(f(c))],
            }
        });
        stl_io::write_stl(tmp.as_file_mut(), triangles).map_err(io_err)?;
        tmp.as_file_mut().flush().map_err(io_err)?;
        tmp.as_file().sync_all().map_err(io_err)?;
    }
    tmp.persist(path).map_err(|e| io_err(e.error))?;
    Ok(())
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
