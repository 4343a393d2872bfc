//! Binary STL parsed and welded in parallel runs (`stl_io`'s reader parses one field at a time on one
//! thread: half the time of a 2M-vertex generate); ASCII STL by hand; writing binary STL through
//! `stl_io`.

use super::weld::PositionMap;
use super::{parse_error, parse_f64, Format, Lines};
use super::{MeshIoError, RawMesh, ReadOptions};
use crate::mesh::TriMesh;
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::Path;

pub(super) fn read_stl(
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
    let declared = capacity;
    // Binary STL is fixed 50-byte records: each core parses and welds its own run of triangles, and
    // the runs' positions are then merged into one table in run order (about one lookup per
    // distinct position), so ids come out in order of first use exactly as one pass would give.
    // Each run reads its records in blocks into one small buffer (positioned reads), not through a
    // memory map: a mapped file that its owner truncates or rewrites meanwhile would kill the daemon
    // (SIGBUS); a read fails with the file's name instead.
    const BLOCK: usize = 1 << 14; // records a read
    let runs = rayon::current_num_threads().clamp(1, 16).min(declared.max(1));
    let per = declared.div_ceil(runs).max(1);
    let welded: Vec<Result<WeldedRun, MeshIoError>> = (0..runs)
        .into_par_iter()
        .map(|r| {
            let (start, end) = (r * per, ((r + 1) * per).min(declared));
            let n = end.saturating_sub(start);
            let mut corners = CornerIndex::new(n / 2 + 16);
            let mut positions = Vec::with_capacity(n / 2 + 16);
            let mut faces = Vec::with_capacity(n);
            let mut buf = vec![0u8; 50 * BLOCK.min(n)];
            let mut first = start;
            while first < end {
                let block = &mut buf[..50 * BLOCK.min(end - first)];
                file.read_exact_at(block, 84 + 50 * first as u64).map_err(io_err)?;
                for (t, rec) in block.chunks_exact(50).enumerate() {
                    let mut face = [0u32; 3];
                    for (k, id) in face.iter_mut().enumerate() {
                        // Record: normal (12 bytes), three corners (12 bytes each), attribute (2 bytes).
                        let at = 12 + 12 * k;
                        let v: [f32; 3] = [0, 1, 2].map(|c| {
                            let b = &rec[at + 4 * c..at + 4 * c + 4];
                            f32::from_le_bytes([b[0], b[1], b[2], b[3]])
                        });
                        if !v.iter().all(|c| c.is_finite()) {
                            let at = format!("triangle {}", first + t);
                            return Err(MeshIoError::NotFinite { path: path.to_path_buf(), at });
                        }
                        *id = corners.id(v, &mut positions);
                    }
                    faces.push(face);
                }
                first += block.len() / 50;
            }
            Ok((corners, positions, faces))
        })
        .collect();
    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::with_capacity(declared);
    let mut global: Option<CornerIndex> = None;
    for run in welded {
        let (corners, local_positions, faces) = run?;
        match &mut global {
            None => {
                // The first run's ids are already global.
                positions = local_positions;
                triangles.extend_from_slice(&faces);
                global = Some(corners);
            }
            Some(g) => {
                let remap: Vec<u32> =
                    local_positions.iter().map(|p| g.id(p.map(|c| c as f32), &mut positions)).collect();
                triangles.par_extend(faces.par_iter().map(|t| t.map(|v| remap[v as usize])));
            }
        }
    }
    Ok(RawMesh { positions, triangles, distinct: true })
}

/// One run of binary STL records welded on its own: its index, its positions in order of first use
/// (ids local to the run) and its faces.
type WeldedRun = (CornerIndex, Vec<[f64; 3]>, Vec<[u32; 3]>);

/// ASCII STL by hand: `stl_io`'s reader needs "solid " with a space, allocates per line and
/// reports NaN as a generic parse error; this one takes any `solid` line and names the line.
pub(super) fn read_ascii_stl(path: &Path, file: File, opts: &ReadOptions) -> Result<RawMesh, MeshIoError> {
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
    Ok(RawMesh { positions, triangles, distinct: false })
}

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
