//! Wavefront OBJ: vertices and polygon faces (fanned into triangles), negative indices.

use super::{parse_error, parse_f64, Lines};
use super::{MeshIoError, RawMesh, ReadOptions};
use std::fs::File;
use std::io::BufReader;
use std::path::Path;

pub(super) fn read_obj(path: &Path, file: File, opts: &ReadOptions) -> Result<RawMesh, MeshIoError> {
    let io_err = |error| MeshIoError::Io { path: path.to_path_buf(), error };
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
    Ok(RawMesh { positions, triangles, welded: None })
}
