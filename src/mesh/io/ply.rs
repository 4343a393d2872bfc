//! PLY, ASCII and binary (either byte order): the vertex and face elements.

use super::{parse_error, parse_f64, Lines};
use super::{MeshIoError, RawMesh, ReadOptions};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::Path;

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

pub(super) fn read_ply(path: &Path, file: File, opts: &ReadOptions) -> Result<RawMesh, MeshIoError> {
    let io_err = |error| MeshIoError::Io { path: path.to_path_buf(), error };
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
    Ok(RawMesh { positions, triangles, welded: None })
}
