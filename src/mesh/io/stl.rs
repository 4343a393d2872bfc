//! Binary STL parsed and welded in parallel runs (`stl_io`'s reader parses one field at a time on one
//! thread: half the time of a 2M-vertex generate); ASCII STL by hand; writing binary STL through
//! `stl_io`.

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
    let io_err = |error| MeshIoError::Io { path: path.to_path_buf(), error };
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
    // the runs are then merged in run order (a look-up per distinct position in the earlier runs'
    // tables), so ids come out in order of first use exactly as one pass would give.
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
            // A block's corners as keys and hashes first, so the table slot of a corner a few
            // ahead can be fetched from memory while this one is looked up.
            let mut keyed: Vec<([u32; 3], u64)> = Vec::with_capacity(3 * BLOCK.min(n));
            // Checked here, where the corners are at hand, and not by a pass that looks every
            // face's positions up again (a cache miss a corner on a file in random face order).
            let mut degenerate = false;
            let mut first = start;
            while first < end {
                let block = &mut buf[..50 * BLOCK.min(end - first)];
                file.read_exact_at(block, 84 + 50 * first as u64).map_err(io_err)?;
                keyed.clear();
                for (t, rec) in block.chunks_exact(50).enumerate() {
                    for k in 0..3 {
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
                        let key = CornerIndex::key(v);
                        keyed.push((key, CornerIndex::hash(key)));
                    }
                }
                const AHEAD: usize = 12;
                for (i, face) in keyed.chunks_exact(3).enumerate() {
                    for k in 0..3 {
                        if let Some(&(key, h)) = keyed.get(3 * i + k + AHEAD) {
                            corners.prefetch(key, h);
                        }
                    }
                    let [a, b, c] = [0, 1, 2].map(|k| face[k].0);
                    let at = |key: [u32; 3]| key.map(|bits| f32::from_bits(bits) as f64);
                    degenerate |= a == b || b == c || a == c || super::weld::zero_area(at(a), at(b), at(c));
                    faces.push([0, 1, 2].map(|k| corners.id(face[k].0, face[k].1, &mut positions)));
                }
                if first == start && positions.len() > faces.len() * 3 / 2 {
                    // Far more new positions than a strip-by-strip file has (about one per two
                    // faces): the faces are in no spatial order, so this run will meet nearly
                    // every position of the file. Size the table for them now, while it is small,
                    // rather than rehash millions of positions later.
                    let all = declared / 2 + 1024;
                    corners.reserve(all);
                    positions.reserve(all.saturating_sub(positions.len()));
                }
                first += block.len() / 50;
            }
            Ok((corners, positions, faces, degenerate))
        })
        .collect();
    let mut maps = Vec::with_capacity(runs);
    let mut run_positions = Vec::with_capacity(runs);
    let mut run_faces = Vec::with_capacity(runs);
    let mut degenerate = false;
    for run in welded {
        let (corners, local_positions, faces, run_degenerate) = run?;
        degenerate |= run_degenerate;
        maps.push(corners);
        run_positions.push(local_positions);
        run_faces.push(faces);
    }
    // Global ids per run's local ids. A run's position takes the id the earliest run that holds it
    // gave it; one no earlier run holds takes the next free id, in the run's order of first use.
    // The runs' indexes are read-only now, so the lookups run on every core and no global index is
    // built (a serial insert per distinct position, and the rehash of a table that doubles).
    let mut positions: Vec<[f64; 3]> = Vec::with_capacity(run_positions.iter().map(Vec::len).sum());
    let mut remaps: Vec<Vec<u32>> = Vec::with_capacity(runs);
    for (r, local) in run_positions.iter().enumerate() {
        if r == 0 {
            // The first run's ids are already global.
            positions.extend_from_slice(local);
            remaps.push((0..local.len() as u32).collect());
            continue;
        }
        // Chunks of positions, each one's slots in the earlier runs fetched a few lookups ahead.
        const AHEAD: usize = 8;
        let (earlier, earlier_remaps) = (&maps[..r], &remaps);
        let mut remap: Vec<u32> = local
            .par_chunks(1 << 12)
            .flat_map_iter(|chunk| {
                let keyed: Vec<([u32; 3], u64)> = chunk
                    .iter()
                    .map(|p| {
                        let key = CornerIndex::key(p.map(|c| c as f32));
                        (key, CornerIndex::hash(key))
                    })
                    .collect();
                (0..keyed.len()).map(move |i| {
                    if let Some(&(_, h)) = keyed.get(i + AHEAD) {
                        earlier.iter().for_each(|m| m.prefetch_slot(h));
                    }
                    let (key, h) = keyed[i];
                    earlier
                        .iter()
                        .zip(earlier_remaps)
                        .find_map(|(m, ids)| m.get(key, h).map(|l| ids[l as usize]))
                        .unwrap_or(u32::MAX)
                })
            })
            .collect();
        for (id, p) in remap.iter_mut().zip(local) {
            if *id == u32::MAX {
                *id = positions.len() as u32;
                positions.push(*p);
            }
        }
        remaps.push(remap);
    }
    drop(maps);
    let mut triangles: Vec<[u32; 3]> = Vec::with_capacity(declared);
    for (faces, remap) in run_faces.iter().zip(&remaps) {
        triangles.par_extend(faces.par_iter().map(|t| t.map(|v| remap[v as usize])));
    }
    Ok(RawMesh { positions, triangles, welded: Some(degenerate) })
}

/// One run of binary STL records welded on its own: its index, its positions in order of first use
/// (ids local to the run), its faces, and whether a face repeats a position or has zero area.
type WeldedRun = (CornerIndex, Vec<[f64; 3]>, Vec<[u32; 3]>, bool);

/// ASCII STL by hand: `stl_io`'s reader needs "solid " with a space, allocates per line and
/// reports NaN as a generic parse error; this one takes any `solid` line and names the line.
pub(super) fn read_ascii_stl(path: &Path, file: File, opts: &ReadOptions) -> Result<RawMesh, MeshIoError> {
    let io_err = |error| MeshIoError::Io { path: path.to_path_buf(), error };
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
    Ok(RawMesh { positions, triangles, welded: None })
}

/// Slots of [`CornerIndex`]'s cache: more than the distinct corners between a vertex's uses in
/// a revolve written ring by ring (one ring of 1000–2000 segments), small enough for L2.
const RECENT_BITS: u32 = 14;

/// A key no position has: all-ones bits are a NaN, which the reader refuses before asking.
const NO_KEY: [u32; 3] = [u32::MAX; 3];

/// One id per distinct position while a binary STL streams by, so the reader never holds the
/// soup (three positions per triangle: 290 MB for 4M triangles).
///
/// Triangles arrive strip by strip, so most corners repeat one seen a ring or less before: a small
/// direct-mapped cache answers those. The rest go to an open-addressed table with the keys in its
/// slots, one cache line a lookup that the caller fetches ahead ([`CornerIndex::prefetch`]): with
/// a general-purpose map the misses on a table of millions of positions were most of the read.
struct CornerIndex {
    recent: Vec<([u32; 3], u32)>,
    /// Linear probing; a slot is (key, id), empty when its key is [`NO_KEY`]; at most half full.
    slots: Vec<([u32; 3], u32)>,
    bits: u32,
    len: usize,
}

impl CornerIndex {
    /// An index that holds `capacity` positions before it grows.
    fn new(capacity: usize) -> Self {
        let bits = (2 * capacity.max(8)).next_power_of_two().trailing_zeros();
        CornerIndex {
            recent: vec![(NO_KEY, 0); 1 << RECENT_BITS],
            slots: vec![(NO_KEY, 0); 1 << bits],
            bits,
            len: 0,
        }
    }

    /// The key of `p`: + 0.0 turns -0.0 into 0.0, so both are one position.
    #[inline]
    fn key(p: [f32; 3]) -> [u32; 3] {
        p.map(|c| (c + 0.0).to_bits())
    }

    /// A well-mixed hash of `key`: the table takes its high bits, the cache its low ones.
    #[inline]
    fn hash(key: [u32; 3]) -> u64 {
        let mut h = (key[0] as u64)
            .wrapping_mul(0x9e37_79b9_7f4a_7c15)
            .wrapping_add((key[1] as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f))
            .wrapping_add((key[2] as u64).wrapping_mul(0x1656_67b1_9e37_79f9));
        h = (h ^ (h >> 29)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        h ^ (h >> 32)
    }

    #[inline]
    fn home(&self, h: u64) -> usize {
        (h >> (64 - self.bits)) as usize
    }

    #[inline]
    fn recent_slot(h: u64) -> usize {
        (h & ((1 << RECENT_BITS) - 1)) as usize
    }

    /// Ask the memory for `key`'s slot now, unless the cache will answer for it.
    #[inline]
    fn prefetch(&self, key: [u32; 3], h: u64) {
        if self.recent[Self::recent_slot(h)].0 != key {
            self.prefetch_slot(h);
        }
    }

    /// Ask the memory for the home slot of hash `h` now.
    #[inline]
    fn prefetch_slot(&self, h: u64) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            // SAFETY: SSE is part of x86_64; a prefetch only hints the cache and never faults, and
            // the address is inside the table.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(self.slots[self.home(h)..].as_ptr().cast()) };
        }
    }

    /// The slot holding `key` (hash `h`), or the empty slot where it would go: the one probe that
    /// look-ups, inserts and growing share.
    #[inline]
    fn slot_of(&self, key: [u32; 3], h: u64) -> usize {
        let mask = self.slots.len() - 1;
        let mut i = self.home(h);
        while self.slots[i].0 != key && self.slots[i].0 != NO_KEY {
            i = (i + 1) & mask;
        }
        i
    }

    /// The id of the position with `key` (hash `h`) if this index holds it.
    fn get(&self, key: [u32; 3], h: u64) -> Option<u32> {
        let (k, id) = self.slots[self.slot_of(key, h)];
        (k == key).then_some(id)
    }

    /// The id of the position with `key` (hash `h`), pushed onto `positions` when it is new.
    #[inline]
    fn id(&mut self, key: [u32; 3], h: u64, positions: &mut Vec<[f64; 3]>) -> u32 {
        let r = Self::recent_slot(h);
        let cached = self.recent[r];
        if cached.0 == key {
            return cached.1;
        }
        let i = self.slot_of(key, h);
        let id = if self.slots[i].0 == key {
            self.slots[i].1
        } else {
            let id = positions.len() as u32;
            self.slots[i] = (key, id);
            positions.push(key.map(|b| f32::from_bits(b) as f64));
            self.len += 1;
            if 2 * self.len > self.slots.len() {
                self.grow();
            }
            id
        };
        self.recent[r] = (key, id);
        id
    }

    /// Slots enough for `capacity` positions at most half full, every key placed again if that
    /// is more than there are.
    fn reserve(&mut self, capacity: usize) {
        let bits = (2 * capacity.max(8)).next_power_of_two().trailing_zeros();
        if bits > self.bits {
            self.rehash(bits);
        }
    }

    /// Twice the slots, every key placed again.
    fn grow(&mut self) {
        self.rehash(self.bits + 1);
    }

    /// `1 << bits` slots, every key placed again.
    fn rehash(&mut self, bits: u32) {
        self.bits = bits;
        let old = std::mem::replace(&mut self.slots, vec![(NO_KEY, 0); 1 << self.bits]);
        for (key, id) in old.into_iter().filter(|s| s.0 != NO_KEY) {
            let i = self.slot_of(key, Self::hash(key));
            self.slots[i] = (key, id);
        }
    }
}

/// Write a binary STL, through a temporary file renamed into place so a failed write never
/// leaves a half-written file where a good one was.
pub fn write_stl(path: &Path, mesh: &TriMesh) -> Result<(), MeshIoError> {
    let io_err = |error| MeshIoError::Io { path: path.to_path_buf(), error };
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
