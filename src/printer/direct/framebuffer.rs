//! The printer's LCD as a Linux framebuffer (`/dev/fbN`, or a regular file standing in for one):
//! its geometry, how panel pixels pack into framebuffer pixels, and writing a `.goo` mask into it.
//!
//! Geometry comes from the `FBIOGET_VSCREENINFO` / `FBIOGET_FSCREENINFO` ioctls, else from
//! `/sys/class/graphics/fbN/{virtual_size,bits_per_pixel,stride}`, else from a `WxHxBPP` given by
//! hand (required for a plain file).
//!
//! Showing a mask writes only the bytes that differ from the frame on the screen
//! ([`changed_spans`]), into a shared mapping of the device (fbdev's usual way; a file stand-in is
//! mapped the same). Where mapping fails, each span is one `pwrite` (spans close together merged:
//! a system call costs as much as copying kilobytes).

use crate::slice::format::goo::{decode_runs, RleError};
use memmap2::{MmapMut, MmapOptions};
use std::fs::File;
use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

/// Granularity of the comparison: a changed byte marks its 64-byte chunk changed.
const CHUNK: usize = 64;
/// Changed chunks this close are one span (copying the gap is cheaper than a second span).
const MERGE_GAP: usize = 256;
/// Without a mapping, spans this close are one `pwrite`.
const PWRITE_GAP: usize = 64 * 1024;

/// Byte ranges of two equally long frames (rows of `stride` bytes) where `new` differs from
/// `old`, ascending, at [`CHUNK`] granularity; ranges closer than [`MERGE_GAP`] are joined.
pub(crate) fn changed_spans(old: &[u8], new: &[u8], stride: usize, out: &mut Vec<Range<usize>>) {
    assert_eq!(old.len(), new.len(), "frames of different sizes");
    out.clear();
    let stride = stride.max(1);
    for row in (0..new.len()).step_by(stride) {
        let end = (row + stride).min(new.len());
        // Most rows of consecutive layers are equal: one comparison skips them.
        if old[row..end] == new[row..end] {
            continue;
        }
        for at in (row..end).step_by(CHUNK) {
            let to = (at + CHUNK).min(end);
            if old[at..to] != new[at..to] {
                push_span(out, at..to, MERGE_GAP);
            }
        }
    }
}

/// Byte ranges of `frame` (rows of `stride` bytes) that are not black, as [`changed_spans`]
/// against an all-zero frame.
pub(crate) fn lit_spans(frame: &[u8], stride: usize, out: &mut Vec<Range<usize>>) {
    out.clear();
    let stride = stride.max(1);
    for row in (0..frame.len()).step_by(stride) {
        let end = (row + stride).min(frame.len());
        if frame[row..end].iter().all(|&b| b == 0) {
            continue;
        }
        for at in (row..end).step_by(CHUNK) {
            let to = (at + CHUNK).min(end);
            if frame[at..to].iter().any(|&b| b != 0) {
                push_span(out, at..to, MERGE_GAP);
            }
        }
    }
}

/// Append `r` (after every span in `out`), joining it to the last span when the gap is below `gap`.
fn push_span(out: &mut Vec<Range<usize>>, r: Range<usize>, gap: usize) {
    match out.last_mut() {
        Some(last) if r.start <= last.end + gap => last.end = last.end.max(r.end),
        _ => out.push(r),
    }
}

/// Size and pixel layout of a framebuffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FbGeometry {
    /// Framebuffer pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bits per framebuffer pixel: 8, 16, 24 or 32.
    pub bpp: u32,
    /// Bytes per row (at least `width * bpp / 8`).
    pub stride: u32,
    /// Bit offsets of red, green and blue within a pixel (little-endian), as the driver reports
    /// them; a file-backed framebuffer takes the common layout (16, 8, 0: `BGR` bytes in memory).
    pub rgb_offsets: [u32; 3],
}

/// Why a framebuffer geometry, or a job's panel on it, cannot be used.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum GeometryError {
    /// A `WxHxBPP` text that does not say one.
    #[error("framebuffer geometry `{text}`: {why}")]
    Unparsable {
        /// The text as given.
        text: String,
        /// What is wrong with it.
        why: String,
    },
    /// A pixel format the driver cannot write.
    #[error("{0} bits per pixel is not supported (8, 16, 24 or 32)")]
    Bpp(u32),
    /// No rows or columns, or absurdly many.
    #[error("{0}x{1} is not a usable size")]
    Size(u32, u32),
    /// Rows shorter than their pixels.
    #[error("a row of {stride} bytes cannot hold {width} pixels of {bpp} bits")]
    Stride {
        /// Bytes per row.
        stride: u32,
        /// Pixels per row.
        width: u32,
        /// Bits per pixel.
        bpp: u32,
    },
    /// The job's rows hold neither one nor three panel pixels per framebuffer pixel.
    #[error(
        "{fb} ({panel} panel pixels per row at most) is {relation} the job's {job_w}x{job_h} px: neither one \
         nor three panel pixels per framebuffer pixel"
    )]
    Width {
        /// The framebuffer, `WxHxBPP`.
        fb: String,
        /// Panel pixels a row can show.
        panel: u32,
        /// "smaller than" or "does not match".
        relation: &'static str,
        /// The job's columns.
        job_w: u32,
        /// The job's rows.
        job_h: u32,
    },
    /// Fewer framebuffer rows than the job has.
    #[error("{fb} is smaller than the job's {job_w}x{job_h} px: {rows} rows, {job_h} needed")]
    Height {
        /// The framebuffer, `WxHxBPP`.
        fb: String,
        /// Its rows.
        rows: u32,
        /// The job's columns.
        job_w: u32,
        /// The job's rows.
        job_h: u32,
    },
}

impl FbGeometry {
    /// `WxHxBPP` with the common channel layout and rows packed without padding.
    pub fn parse(s: &str) -> Result<FbGeometry, GeometryError> {
        let bad = |why: String| GeometryError::Unparsable { text: s.to_string(), why };
        let parts: Vec<&str> = s.trim().split(['x', 'X']).collect();
        let [w, h, b] = parts.as_slice() else {
            return Err(bad("expected WxHxBPP, e.g. 3840x5120x24".into()));
        };
        let num = |v: &str, what: &str| {
            v.trim()
                .parse::<u32>()
                .ok()
                .filter(|&n| n > 0)
                .ok_or_else(|| bad(format!("{what} `{v}` is not a positive whole number")))
        };
        let (width, height, bpp) = (num(w, "width")?, num(h, "height")?, num(b, "bits per pixel")?);
        FbGeometry::new(width, height, bpp, width * bpp.div_ceil(8)).map_err(|e| bad(e.to_string()))
    }

    /// A geometry with the common channel layout; refuses pixel formats the driver cannot write.
    pub fn new(width: u32, height: u32, bpp: u32, stride: u32) -> Result<FbGeometry, GeometryError> {
        if ![8, 16, 24, 32].contains(&bpp) {
            return Err(GeometryError::Bpp(bpp));
        }
        if width == 0 || height == 0 || width > 65_536 || height > 65_536 {
            return Err(GeometryError::Size(width, height));
        }
        if stride < width * (bpp / 8) {
            return Err(GeometryError::Stride { stride, width, bpp });
        }
        let rgb_offsets = if bpp == 16 { [11, 5, 0] } else { [16, 8, 0] };
        Ok(FbGeometry { width, height, bpp, stride, rgb_offsets })
    }

    /// Bytes of one whole frame.
    pub(crate) fn frame_len(&self) -> usize {
        self.stride as usize * self.height as usize
    }

    /// `WxHxBPP`.
    pub fn describe(&self) -> String {
        format!("{}x{}x{}", self.width, self.height, self.bpp)
    }
}

/// How a job's panel pixels go into framebuffer pixels.
///
/// Decided from the job's resolution against the framebuffer's geometry: a framebuffer as wide as
/// the job holds one panel pixel per framebuffer pixel, its grey in every colour channel (8-bit:
/// the byte; RGB565: 5/6/5 bits of it; 24/32-bit: R = G = B). A 24- or 32-bit framebuffer a third
/// as wide as the job is a mono panel driven through an RGB interface: each framebuffer pixel holds
/// three neighbouring panel pixels, left to right in its red, green and blue channels (the panel's
/// sub-pixel stripe order), so an 11520-wide mono panel appears as a 3840-wide 24-bit framebuffer.
/// The framebuffer may have more rows than the job (they stay black), never fewer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Packing {
    /// One panel pixel per framebuffer pixel.
    Grey,
    /// Three panel pixels per framebuffer pixel (R, G, B left to right).
    Mono3,
}

impl Packing {
    /// The packing of a `job` (x, y) panel on `g`, or why the framebuffer cannot show it.
    pub(crate) fn for_job(job: (u32, u32), g: &FbGeometry) -> Result<Packing, GeometryError> {
        let (job_w, job_h) = job;
        let packing = if job_w == g.width {
            Packing::Grey
        } else if g.bpp >= 24 && job_w == 3 * g.width {
            Packing::Mono3
        } else {
            let panel = if g.bpp >= 24 { 3 * g.width } else { g.width };
            let relation = if job_w > panel { "smaller than" } else { "does not match" };
            return Err(GeometryError::Width { fb: g.describe(), panel, relation, job_w, job_h });
        };
        if job_h > g.height {
            return Err(GeometryError::Height { fb: g.describe(), rows: g.height, job_w, job_h });
        }
        Ok(packing)
    }
}

/// A byte position of channel `bit_offset` in a pixel of `bpp` bits (little-endian).
fn channel_byte(bit_offset: u32) -> usize {
    (bit_offset / 8) as usize
}

/// Grey `v` as an RGB565 pixel (little-endian bytes), each channel its top bits.
fn rgb565(v: u8, off: [u32; 3]) -> [u8; 2] {
    let px = ((v as u16 >> 3) << off[0]) | ((v as u16 >> 2) << off[1]) | ((v as u16 >> 3) << off[2]);
    px.to_le_bytes()
}

/// Writes `.goo` masks into a frame laid out as the framebuffer wants it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct FrameLayout {
    /// Framebuffer geometry.
    pub geometry: FbGeometry,
    /// Panel pixels (x, y) of the job.
    pub panel: (u32, u32),
    /// How panel pixels pack.
    pub packing: Packing,
}

impl FrameLayout {
    /// The layout of a `panel`-sized job on `geometry`, or why it cannot be shown.
    pub fn new(panel: (u32, u32), geometry: FbGeometry) -> Result<FrameLayout, GeometryError> {
        Ok(FrameLayout { geometry, panel, packing: Packing::for_job(panel, &geometry)? })
    }

    /// Fill panel pixels `x0..x1` of row `y` with grey `v`.
    fn fill(&self, frame: &mut [u8], y: u32, x0: u32, x1: u32, v: u8) {
        let g = &self.geometry;
        let row = &mut frame[y as usize * g.stride as usize..][..g.stride as usize];
        let bytes = (g.bpp / 8) as usize;
        let (x0, x1) = (x0 as usize, x1 as usize);
        match (self.packing, g.bpp) {
            (Packing::Grey, 8) => row[x0..x1].fill(v),
            (Packing::Grey, 16) => {
                let p = rgb565(v, g.rgb_offsets);
                for px in row[2 * x0..2 * x1].chunks_exact_mut(2) {
                    px.copy_from_slice(&p);
                }
            }
            // R = G = B and 24-bit pixels have no other byte: one fill.
            (Packing::Grey, 24) => row[3 * x0..3 * x1].fill(v),
            (Packing::Grey, _) => {
                for px in row[4 * x0..4 * x1].chunks_exact_mut(4) {
                    for &o in &g.rgb_offsets {
                        px[channel_byte(o)] = v;
                    }
                }
            }
            (Packing::Mono3, _) => {
                let at = |x: usize| (x / 3) * bytes + channel_byte(g.rgb_offsets[x % 3]);
                if bytes == 3 {
                    // Whole pixels in the middle are one fill whatever the channel order.
                    let first_full = x0.div_ceil(3);
                    let end_full = (x1 / 3).max(first_full);
                    for x in x0..(3 * first_full).min(x1) {
                        row[at(x)] = v;
                    }
                    if end_full > first_full {
                        row[3 * first_full..3 * end_full].fill(v);
                    }
                    for x in (3 * end_full).max(x0)..x1 {
                        row[at(x)] = v;
                    }
                } else {
                    for x in x0..x1 {
                        row[at(x)] = v;
                    }
                }
            }
        }
    }

    /// Decode a layer's `.goo` image data straight into `frame` (every panel pixel is written).
    pub(crate) fn write_mask(&self, rle: &[u8], frame: &mut [u8]) -> Result<(), RleError> {
        debug_assert_eq!(frame.len(), self.geometry.frame_len());
        let w = self.panel.0;
        let total = self.panel.0 as u64 * self.panel.1 as u64;
        let (mut x, mut y) = (0u32, 0u32);
        let mut done = 0u64;
        decode_runs(rle, |v, len| {
            let mut left = (len as u64).min(total - done) as u32;
            done += left as u64;
            while left > 0 {
                let n = left.min(w - x);
                self.fill(frame, y, x, x + n, v);
                x += n;
                left -= n;
                if x == w {
                    x = 0;
                    y += 1;
                }
            }
        })?;
        Ok(())
    }

    /// The 8-bit panel pixels a frame shows, row-major (what the panel's mask is): the inverse of
    /// [`FrameLayout::write_mask`] (RGB565 keeps 6 bits of grey: its green channel).
    pub(crate) fn panel_pixels(&self, frame: &[u8], out: &mut Vec<u8>) {
        let g = &self.geometry;
        let (pw, ph) = self.panel;
        out.clear();
        out.reserve(pw as usize * ph as usize);
        let bytes = (g.bpp / 8) as usize;
        for y in 0..ph as usize {
            let row = &frame[y * g.stride as usize..][..g.stride as usize];
            match (self.packing, g.bpp) {
                (Packing::Grey, 8) => out.extend_from_slice(&row[..pw as usize]),
                (Packing::Grey, 16) => out.extend(row[..2 * pw as usize].chunks_exact(2).map(|p| {
                    let g6 = (u16::from_le_bytes([p[0], p[1]]) >> g.rgb_offsets[1]) as u8 & 0x3f;
                    (g6 << 2) | (g6 >> 4)
                })),
                (Packing::Grey, _) => out.extend(
                    row[..bytes * pw as usize].chunks_exact(bytes).map(|p| p[channel_byte(g.rgb_offsets[1])]),
                ),
                (Packing::Mono3, _) => out.extend(
                    (0..pw as usize).map(|x| row[(x / 3) * bytes + channel_byte(g.rgb_offsets[x % 3])]),
                ),
            }
        }
    }
}

/// Why a framebuffer cannot be used (the driver turns it into a `Display` error naming the printer).
#[derive(Debug, thiserror::Error)]
pub(crate) enum FbError {
    /// The device or file is not there.
    #[error("framebuffer {0} does not exist")]
    Missing(PathBuf),
    /// It cannot be opened or written.
    #[error("framebuffer {path}: {detail}")]
    Io {
        /// Device or file.
        path: PathBuf,
        /// OS detail.
        detail: String,
    },
    /// Its geometry is unknown or unusable.
    #[error("framebuffer {path}: {detail}")]
    Geometry {
        /// Device or file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
}

/// `struct fb_bitfield` of linux/fb.h.
#[repr(C)]
#[derive(Default, Clone, Copy)]
struct FbBitfield {
    offset: u32,
    length: u32,
    msb_right: u32,
}

/// `struct fb_var_screeninfo` of linux/fb.h.
#[repr(C)]
#[derive(Default, Clone, Copy)]
struct FbVarScreeninfo {
    xres: u32,
    yres: u32,
    xres_virtual: u32,
    yres_virtual: u32,
    xoffset: u32,
    yoffset: u32,
    bits_per_pixel: u32,
    grayscale: u32,
    red: FbBitfield,
    green: FbBitfield,
    blue: FbBitfield,
    transp: FbBitfield,
    nonstd: u32,
    activate: u32,
    height: u32,
    width: u32,
    accel_flags: u32,
    timing: [u32; 13],
    reserved: [u32; 4],
}

/// `struct fb_fix_screeninfo` of linux/fb.h.
#[repr(C)]
#[derive(Clone, Copy)]
struct FbFixScreeninfo {
    id: [u8; 16],
    smem_start: std::ffi::c_ulong,
    smem_len: u32,
    kind: u32,
    type_aux: u32,
    visual: u32,
    xpanstep: u16,
    ypanstep: u16,
    ywrapstep: u16,
    line_length: u32,
    mmio_start: std::ffi::c_ulong,
    mmio_len: u32,
    accel: u32,
    capabilities: u16,
    reserved: [u16; 2],
}

nix::ioctl_read_bad!(fbioget_vscreeninfo, 0x4600, FbVarScreeninfo);
nix::ioctl_read_bad!(fbioget_fscreeninfo, 0x4602, FbFixScreeninfo);

/// Geometry from the framebuffer ioctls; `None` when `file` is no framebuffer device.
fn geometry_from_ioctl(file: &File) -> Option<FbGeometry> {
    use std::os::fd::AsRawFd;
    let mut var = FbVarScreeninfo::default();
    // SAFETY: both structs match linux/fb.h; the kernel fills them or returns an error.
    let mut fix: FbFixScreeninfo = unsafe { std::mem::zeroed() };
    unsafe {
        fbioget_vscreeninfo(file.as_raw_fd(), &mut var).ok()?;
        fbioget_fscreeninfo(file.as_raw_fd(), &mut fix).ok()?;
    }
    let mut g = FbGeometry::new(var.xres, var.yres, var.bits_per_pixel, fix.line_length).ok()?;
    if var.bits_per_pixel >= 16 {
        g.rgb_offsets = [var.red.offset, var.green.offset, var.blue.offset];
    }
    Some(g)
}

/// Geometry from `<sysfs>/fbN/{virtual_size,bits_per_pixel,stride}` for a device named `fbN`.
fn geometry_from_sysfs(sysfs: &Path, device: &Path) -> Option<FbGeometry> {
    let name = device.file_name()?.to_str()?;
    if !name.starts_with("fb") {
        return None;
    }
    let dir = sysfs.join(name);
    let read = |f: &str| std::fs::read_to_string(dir.join(f)).ok().map(|s| s.trim().to_string());
    let size = read("virtual_size")?;
    let (w, h) = size.split_once(',')?;
    let (w, h): (u32, u32) = (w.trim().parse().ok()?, h.trim().parse().ok()?);
    let bpp: u32 = read("bits_per_pixel")?.parse().ok()?;
    let stride = read("stride").and_then(|s| s.parse().ok()).unwrap_or(w * bpp.div_ceil(8));
    FbGeometry::new(w, h, bpp, stride).ok()
}

/// An open framebuffer.
pub(crate) struct Framebuffer {
    file: File,
    path: PathBuf,
    geometry: FbGeometry,
    zeros: Vec<u8>,
    /// The frame mapped for writing, once a write tried to map it (`Some(None)`: it cannot be
    /// mapped, writes go by `pwrite`).
    map: Option<Option<MmapMut>>,
}

impl Framebuffer {
    /// Open `path` and learn its geometry (ioctls, then sysfs, then `hint` as `WxHxBPP`).
    pub fn open(path: &Path, hint: Option<&str>) -> Result<Framebuffer, FbError> {
        Self::open_with_sysfs(path, hint, Path::new("/sys/class/graphics"))
    }

    fn open_with_sysfs(path: &Path, hint: Option<&str>, sysfs: &Path) -> Result<Framebuffer, FbError> {
        if std::fs::metadata(path).is_err() {
            return Err(FbError::Missing(path.to_path_buf()));
        }
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .map_err(|e| FbError::Io { path: path.to_path_buf(), detail: format!("cannot open: {e}") })?;
        let geometry = match geometry_from_ioctl(&file).or_else(|| geometry_from_sysfs(sysfs, path)) {
            Some(g) => g,
            None => match hint {
                Some(h) => FbGeometry::parse(h)
                    .map_err(|e| FbError::Geometry { path: path.to_path_buf(), detail: e.to_string() })?,
                None => {
                    return Err(FbError::Geometry {
                        path: path.to_path_buf(),
                        detail: "geometry unreadable (no framebuffer ioctl, no sysfs entry); give it as \
                                 WxHxBPP (fb_geometry / --fb-geometry)"
                            .into(),
                    })
                }
            },
        };
        Ok(Framebuffer { file, path: path.to_path_buf(), geometry, zeros: Vec::new(), map: None })
    }

    /// Its geometry.
    pub fn geometry(&self) -> FbGeometry {
        self.geometry
    }

    #[cfg(test)]
    /// Whether writes go through a mapping (after the first write; `false` before it).
    pub(crate) fn is_mapped(&self) -> bool {
        matches!(self.map, Some(Some(_)))
    }

    fn io(&self, e: std::io::Error) -> FbError {
        FbError::Io { path: self.path.clone(), detail: e.to_string() }
    }

    /// The shared mapping of one frame, made on first use; `None` when the device cannot be mapped.
    fn mapping(&mut self) -> Option<&mut MmapMut> {
        if self.map.is_none() {
            let len = self.geometry.frame_len();
            // A file standing in for a device must hold a whole frame, or touching the mapping
            // past its end faults; a device's length reads as 0 and is left alone.
            let grown = match self.file.metadata() {
                Ok(m) if m.is_file() && m.len() < len as u64 => self.file.set_len(len as u64).is_ok(),
                Ok(_) => true,
                Err(_) => false,
            };
            // SAFETY: the mapping covers one frame of a framebuffer device (fixed size) or of a
            // file stand-in grown to a frame above; only this process writes it, readers (the
            // panel, a mock board) only read, and nothing here truncates it while mapped.
            let map =
                grown.then(|| unsafe { MmapOptions::new().len(len).map_mut(&self.file) }.ok()).flatten();
            if map.is_none() {
                tracing::debug!("framebuffer {}: not mappable, writing with pwrite", self.path.display());
            }
            self.map = Some(map);
        }
        self.map.as_mut().and_then(|m| m.as_mut())
    }

    /// Put the bytes `spans` of `frame` (a whole frame) on the screen; the rest stays as it is.
    pub(crate) fn write_spans(&mut self, frame: &[u8], spans: &[Range<usize>]) -> Result<(), FbError> {
        debug_assert_eq!(frame.len(), self.geometry.frame_len());
        if let Some(map) = self.mapping() {
            for s in spans {
                map[s.clone()].copy_from_slice(&frame[s.clone()]);
            }
            return Ok(());
        }
        let mut merged: Vec<Range<usize>> = Vec::with_capacity(spans.len());
        for s in spans {
            push_span(&mut merged, s.clone(), PWRITE_GAP);
        }
        for s in merged {
            self.file.write_all_at(&frame[s.clone()], s.start as u64).map_err(|e| self.io(e))?;
        }
        Ok(())
    }

    /// Black out the bytes `spans` of the screen.
    pub(crate) fn zero_spans(&mut self, spans: &[Range<usize>]) -> Result<(), FbError> {
        if let Some(map) = self.mapping() {
            for s in spans {
                map[s.clone()].fill(0);
            }
            return Ok(());
        }
        const ZEROS: usize = 1 << 20;
        if self.zeros.is_empty() {
            self.zeros = vec![0; ZEROS];
        }
        // Not merged across gaps, unlike `write_spans`: a gap's bytes are not ours to zero.
        for s in spans.iter().cloned() {
            let mut at = s.start;
            while at < s.end {
                let n = ZEROS.min(s.end - at);
                self.file.write_all_at(&self.zeros[..n], at as u64).map_err(|e| self.io(e))?;
                at += n;
            }
        }
        Ok(())
    }

    #[cfg(test)]
    /// Put a whole frame on the screen.
    pub fn show(&mut self, frame: &[u8]) -> Result<(), FbError> {
        let all = 0..self.geometry.frame_len();
        self.write_spans(frame, &[all])
    }

    /// Black screen.
    pub(crate) fn blank(&mut self) -> Result<(), FbError> {
        let all = 0..self.geometry.frame_len();
        self.zero_spans(&[all])
    }

    /// Read the frame on the screen into `frame` (sized to the geometry).
    pub fn read(&self, frame: &mut Vec<u8>) -> Result<(), FbError> {
        frame.resize(self.geometry.frame_len(), 0);
        let mut at = 0;
        while at < frame.len() {
            match self.file.read_at(&mut frame[at..], at as u64) {
                Ok(0) => {
                    // A short file reads as black past its end.
                    frame[at..].fill(0);
                    break;
                }
                Ok(n) => at += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io(e)),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slice::format::goo::RleEncoder;

    /// A 6x2 mask: row 0 = 0,10,20,30,40,50; row 1 = 255 ×6.
    fn mask() -> (Vec<u8>, Vec<u8>) {
        let px: Vec<u8> = vec![0, 10, 20, 30, 40, 50, 255, 255, 255, 255, 255, 255];
        let mut e = RleEncoder::new();
        for &p in &px {
            e.run(p, 1);
        }
        (e.finish(), px)
    }

    fn layout(panel: (u32, u32), g: &str) -> FrameLayout {
        FrameLayout::new(panel, FbGeometry::parse(g).unwrap()).unwrap()
    }

    fn frame(l: &FrameLayout, rle: &[u8]) -> Vec<u8> {
        let mut f = vec![0xAA; l.geometry.frame_len()];
        l.write_mask(rle, &mut f).unwrap();
        f
    }

    #[test]
    fn eight_bit_grey_is_the_mask_itself() {
        let (rle, px) = mask();
        let l = layout((6, 2), "6x2x8");
        let f = frame(&l, &rle);
        assert_eq!(f, px);
        let mut back = Vec::new();
        l.panel_pixels(&f, &mut back);
        assert_eq!(back, px);
    }

    #[test]
    fn rgb565_keeps_the_top_bits_of_grey_in_every_channel() {
        let (rle, px) = mask();
        let l = layout((6, 2), "6x2x16");
        let f = frame(&l, &rle);
        // 10 = 0b00001010: R = B = 1 (5 bits), G = 2 (6 bits) → 0b00001_000010_00001.
        // R = B = 1 at bits 11 and 0, G = 2 at bit 5.
        assert_eq!(u16::from_le_bytes([f[2], f[3]]), (1 << 11) | (2 << 5) | 1);
        assert_eq!(u16::from_le_bytes([f[12], f[13]]), 0xffff);
        assert_eq!(&f[0..2], &[0, 0]);
        let mut back = Vec::new();
        l.panel_pixels(&f, &mut back);
        // 6 bits of grey survive: each value within 4 of the original.
        for (a, b) in back.iter().zip(&px) {
            assert!((*a as i32 - *b as i32).abs() <= 4, "{back:?} vs {px:?}");
        }
    }

    #[test]
    fn mono_panel_packs_three_pixels_per_24_bit_pixel_red_first() {
        let (rle, px) = mask();
        let l = layout((6, 2), "2x2x24");
        assert_eq!(l.packing, Packing::Mono3);
        let f = frame(&l, &rle);
        // BGR bytes in memory (red at bit 16): panel pixels 0,1,2 → bytes B=20, G=10, R=0.
        assert_eq!(&f[..6], &[20, 10, 0, 50, 40, 30]);
        assert_eq!(&f[6..], &[255; 6]);
        let mut back = Vec::new();
        l.panel_pixels(&f, &mut back);
        assert_eq!(back, px);
    }

    #[test]
    fn runs_across_pixel_boundaries_fill_the_right_sub_pixels() {
        // 12 wide: runs of 1, 4, 5, 2 cut the triplets at every phase.
        let mut e = RleEncoder::new();
        let mut px = Vec::new();
        for (v, n) in [(7u8, 1u32), (100, 4), (0, 5), (200, 2)] {
            e.run(v, n);
            px.extend(std::iter::repeat_n(v, n as usize));
        }
        let rle = e.finish();
        let l = layout((12, 1), "4x1x24");
        let f = frame(&l, &rle);
        let mut back = Vec::new();
        l.panel_pixels(&f, &mut back);
        assert_eq!(back, px);
        assert_eq!(&f[..3], &[100, 100, 7]);
    }

    #[test]
    fn thirty_two_bit_grey_and_mono_leave_the_fourth_byte_alone() {
        let (rle, px) = mask();
        let l = layout((6, 2), "6x2x32");
        let f = frame(&l, &rle);
        assert_eq!(&f[4..8], &[10, 10, 10, 0xAA]);
        let mut back = Vec::new();
        l.panel_pixels(&f, &mut back);
        assert_eq!(back, px);
        let l = layout((6, 2), "2x2x32");
        assert_eq!(l.packing, Packing::Mono3);
        let f = frame(&l, &rle);
        assert_eq!(&f[..8], &[20, 10, 0, 0xAA, 50, 40, 30, 0xAA]);
        l.panel_pixels(&f, &mut back);
        assert_eq!(back, px);
    }

    #[test]
    fn a_framebuffer_too_small_or_of_another_shape_is_refused() {
        let g = FbGeometry::parse("3840x5120x24").unwrap();
        assert_eq!(Packing::for_job((11520, 5120), &g), Ok(Packing::Mono3));
        assert_eq!(Packing::for_job((3840, 5120), &g), Ok(Packing::Grey));
        let e = Packing::for_job((11520, 5200), &g).unwrap_err().to_string();
        assert!(e.contains("smaller"), "{e}");
        let e = Packing::for_job((12000, 5120), &g).unwrap_err().to_string();
        assert!(e.contains("smaller"), "{e}");
        let g8 = FbGeometry::parse("3840x5120x8").unwrap();
        assert!(Packing::for_job((11520, 5120), &g8).unwrap_err().to_string().contains("smaller"));
        assert!(FbGeometry::parse("3840x5120").is_err());
        assert!(FbGeometry::parse("3840x5120x12").is_err());
    }

    /// Two frames of `rows` rows of `stride` bytes differing at the byte offsets `at`.
    fn frames_differing_at(stride: usize, rows: usize, at: &[usize]) -> (Vec<u8>, Vec<u8>) {
        let old: Vec<u8> = (0..stride * rows).map(|i| (i * 7 % 251) as u8).collect();
        let mut new = old.clone();
        for &i in at {
            new[i] ^= 0x5a;
        }
        (old, new)
    }

    #[test]
    fn changed_spans_cover_every_change_and_little_else() {
        let (stride, rows) = (1000, 40);
        let mut rng = fastrand::Rng::with_seed(7);
        for round in 0..50 {
            let mut at: Vec<usize> = (0..rng.usize(0..30)).map(|_| rng.usize(0..stride * rows)).collect();
            at.sort_unstable();
            at.dedup();
            let (old, new) = frames_differing_at(stride, rows, &at);
            let mut spans = Vec::new();
            changed_spans(&old, &new, stride, &mut spans);
            // Applying the spans to the old frame gives the new one.
            let mut applied = old.clone();
            for s in &spans {
                applied[s.clone()].copy_from_slice(&new[s.clone()]);
            }
            assert_eq!(applied, new, "round {round}");
            // Ascending, disjoint, and each span holds a change near both of its ends.
            for w in spans.windows(2) {
                assert!(w[0].end + MERGE_GAP < w[1].start, "{spans:?}");
            }
            for s in &spans {
                let changed: Vec<usize> = at.iter().copied().filter(|i| s.contains(i)).collect();
                let (lo, hi) = (changed.iter().min().unwrap(), changed.iter().max().unwrap());
                assert!(lo - s.start < CHUNK && s.end - hi <= CHUNK, "{s:?} around {changed:?}");
            }
            let written: usize = spans.iter().map(|s| s.len()).sum();
            assert!(written <= at.len() * (CHUNK + MERGE_GAP), "{written} bytes for {} changes", at.len());
        }
        let (old, _) = frames_differing_at(stride, rows, &[]);
        // Left over from a previous frame: cleared, not appended to.
        let mut spans = Vec::new();
        spans.push(0..1);
        changed_spans(&old, &old, stride, &mut spans);
        assert!(spans.is_empty(), "equal frames change nothing");
    }

    #[test]
    fn lit_spans_are_the_changes_from_black() {
        let mut frame = vec![0u8; 64 * 30];
        for i in [5, 700, 701, 1900] {
            frame[i] = 9;
        }
        let mut lit = Vec::new();
        lit_spans(&frame, 64, &mut lit);
        let mut by_diff = Vec::new();
        changed_spans(&vec![0u8; frame.len()], &frame, 64, &mut by_diff);
        assert_eq!(lit, by_diff);
        assert!(!lit.is_empty() && lit.iter().all(|s| frame[s.clone()].iter().any(|&b| b != 0)));
    }

    #[test]
    fn spans_written_through_the_mapping_or_pwrite_reach_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fb");
        // Shorter than a frame: the mapping grows the stand-in to a whole frame.
        std::fs::write(&path, [1u8; 10]).unwrap();
        let mut fb = Framebuffer::open(&path, Some("16x8x24")).unwrap();
        let len = fb.geometry().frame_len();
        let (old, new) = frames_differing_at(48, 8, &[3, 100, 383]);
        fb.show(&old).unwrap();
        assert!(fb.is_mapped(), "a regular file maps");
        let mut spans = Vec::new();
        changed_spans(&old, &new, 48, &mut spans);
        fb.write_spans(&new, &spans).unwrap();
        let mut back = Vec::new();
        fb.read(&mut back).unwrap();
        assert_eq!(back, new);
        assert_eq!(std::fs::metadata(&path).unwrap().len(), len as u64);
        // Without a mapping: the same through pwrite.
        fb.map = Some(None);
        fb.write_spans(&old, &spans).unwrap();
        fb.read(&mut back).unwrap();
        assert_eq!(back, old);
        fb.zero_spans(&[10..20, 300..330]).unwrap();
        fb.read(&mut back).unwrap();
        let mut want = old.clone();
        want[10..20].fill(0);
        want[300..330].fill(0);
        assert_eq!(back, want);
    }

    #[test]
    fn geometry_falls_back_to_sysfs_then_to_the_hint() {
        let dir = tempfile::tempdir().unwrap();
        let dev = dir.path().join("fb7");
        std::fs::write(&dev, b"").unwrap();
        let sys = dir.path().join("sys");
        std::fs::create_dir_all(sys.join("fb7")).unwrap();
        std::fs::write(sys.join("fb7/virtual_size"), "3840,5120\n").unwrap();
        std::fs::write(sys.join("fb7/bits_per_pixel"), "24\n").unwrap();
        std::fs::write(sys.join("fb7/stride"), "11520\n").unwrap();
        let fb = Framebuffer::open_with_sysfs(&dev, Some("10x10x8"), &sys).unwrap();
        assert_eq!(fb.geometry().describe(), "3840x5120x24");
        let plain = dir.path().join("plain");
        std::fs::write(&plain, b"").unwrap();
        let fb = Framebuffer::open_with_sysfs(&plain, Some("10x10x8"), &sys).unwrap();
        assert_eq!(fb.geometry().describe(), "10x10x8");
        let e = Framebuffer::open_with_sysfs(&plain, None, &sys).err().unwrap();
        assert!(e.to_string().contains("WxHxBPP"), "{e}");
        let e = Framebuffer::open_with_sysfs(&dir.path().join("none"), None, &sys).err().unwrap();
        assert!(matches!(e, FbError::Missing(_)));
    }
}
