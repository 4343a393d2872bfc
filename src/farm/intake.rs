//! What an inbox file must be before the farm takes it: a regular file (never a symbolic link),
//! within its size cap, and complete by its own format, not only still. A network copy that stalls
//! for longer than the settle time leaves a file that is still but incomplete: it waits.

use super::config::{Config, JobSettings, Limits};
use super::watch::FileKind;
use std::fs::{File, OpenOptions};
use std::io::{self, BufRead, BufReader, Read, Seek, SeekFrom};
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;

/// Whether a still file is whole.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum Completeness {
    /// Whole by its format (or a format the farm cannot judge: then stillness decides).
    Complete,
    /// Its format says more is to come: why.
    Incomplete(String),
}

/// The byte caps inbox files are held to, from `[limits]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SizeCaps {
    /// `<stem>.toml` / `job.toml`.
    pub settings: u64,
    /// STL/OBJ/PLY.
    pub surface: u64,
    /// The photo.
    pub image: u64,
}

impl SizeCaps {
    /// The caps `limits` sets: a surface may hold at most `max_triangles` binary-STL triangles
    /// (84 + 50·n bytes) unless `max_surface_bytes` says otherwise.
    pub(crate) fn from_limits(l: &Limits) -> Self {
        Self {
            settings: l.max_settings_bytes,
            surface: l.max_surface_bytes.unwrap_or(84 + 50 * l.max_triangles as u64),
            image: l.max_image_bytes,
        }
    }

    /// The cap for a kind of file, and the setting that sets it.
    pub fn of(&self, kind: FileKind) -> (u64, &'static str) {
        match kind {
            FileKind::Settings => (self.settings, "limits.max_settings_bytes"),
            FileKind::Surface => (self.surface, "limits.max_surface_bytes"),
            FileKind::Image => (self.image, "limits.max_image_bytes"),
        }
    }

    /// Why a file of `len` bytes is refused, if it is.
    pub(crate) fn refusal(&self, name: &str, kind: FileKind, len: u64) -> Option<String> {
        let (cap, key) = self.of(kind);
        (len > cap).then(|| format!("{name} is {len} bytes, over {key} ({cap} bytes); it was not read"))
    }
}

impl Default for SizeCaps {
    fn default() -> Self {
        Self::from_limits(&Limits::default())
    }
}

/// Open `path` for reading without following a symbolic link (`O_NOFOLLOW`): a link is refused
/// with an error, so nothing outside the spool is ever read through one.
pub(crate) fn open_no_follow(path: &Path) -> io::Result<File> {
    let f = OpenOptions::new().read(true).custom_flags(nix::libc::O_NOFOLLOW).open(path)?;
    if !f.metadata()?.is_file() {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, "not a regular file"));
    }
    Ok(f)
}

/// Read a whole small file, refusing links and anything over `cap` bytes before reading it.
pub(crate) fn read_capped(path: &Path, cap: u64, key: &str) -> io::Result<Vec<u8>> {
    let f = open_no_follow(path)?;
    let len = f.metadata()?.len();
    if len > cap {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("{len} bytes, over {key} ({cap} bytes); it was not read"),
        ));
    }
    let mut buf = Vec::with_capacity(len as usize);
    f.take(cap + 1).read_to_end(&mut buf)?;
    Ok(buf)
}

/// Judge whether the still file at `path` (a `kind` by extension) is complete by its format.
/// Reads only its first and last bytes, except OBJ/PLY/TOML, which are parsed through to the end
/// without being kept (callers judge a file once per size and mtime).
pub(crate) fn completeness(path: &Path, kind: FileKind) -> io::Result<Completeness> {
    let mut f = open_no_follow(path)?;
    let len = f.metadata()?.len();
    if len == 0 {
        return Ok(Completeness::Incomplete("empty".into()));
    }
    let head = read_at(&mut f, 0, 512)?;
    let tail = read_at(&mut f, len.saturating_sub(512), 512)?;
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    Ok(match kind {
        FileKind::Image => image_completeness(&head, &tail, len),
        FileKind::Settings => toml_completeness(&mut f, len)?,
        FileKind::Surface if head.starts_with(b"ply\n") || head.starts_with(b"ply\r\n") => {
            f.seek(SeekFrom::Start(0))?;
            ply_completeness(BufReader::new(f))?
        }
        FileKind::Surface if ext == "obj" => {
            f.seek(SeekFrom::Start(0))?;
            obj_completeness(BufReader::new(f))?
        }
        FileKind::Surface => stl_completeness(&head, &tail, len),
    })
}

/// Why a file that arrived whole (an upload over HTTP) cannot be a job's input, if it cannot.
///
/// The drop folder's own checks: its size cap, its format's completeness (here "more is to come"
/// means cut off, since nothing more will come), the image's content and header as the generator
/// reads them, and settings as the job would resolve them. `shown` names the file in the reason.
pub(crate) fn refusal_of_whole(path: &Path, shown: &str, kind: FileKind, cfg: &Config) -> Option<String> {
    let caps = SizeCaps::from_limits(&cfg.limits);
    let len = match std::fs::symlink_metadata(path) {
        Ok(m) => m.len(),
        Err(e) => return Some(format!("{shown}: {e}")),
    };
    if let Some(why) = caps.refusal(shown, kind, len) {
        return Some(why);
    }
    match completeness(path, kind) {
        Ok(Completeness::Complete) => {}
        Ok(Completeness::Incomplete(why)) => return Some(format!("{shown}: incomplete or truncated: {why}")),
        Err(e) => return Some(format!("{shown}: {e}")),
    }
    match kind {
        FileKind::Image => crate::litho::image::check_header(path, cfg.limits.max_pixels)
            .err()
            .map(|e| format!("{shown}: {}", strip_path(&e.to_string(), path))),
        FileKind::Surface => None,
        FileKind::Settings => {
            let bytes = match read_capped(path, caps.settings, "limits.max_settings_bytes") {
                Ok(b) => b,
                Err(e) => return Some(format!("{shown}: {e}")),
            };
            let Ok(text) = String::from_utf8(bytes) else { return Some(format!("{shown}: not UTF-8 text")) };
            let name = Path::new(shown);
            JobSettings::parse(name, &text)
                .and_then(|s| s.resolve(cfg, name, &text))
                .err()
                .map(|e| e.to_string())
        }
    }
}

/// An error's text without the leading `path: ` its reader put there (the caller names the file).
fn strip_path(text: &str, path: &Path) -> String {
    let prefix = format!("{}: ", path.display());
    text.strip_prefix(&prefix).unwrap_or(text).to_string()
}

fn read_at(f: &mut File, at: u64, n: usize) -> io::Result<Vec<u8>> {
    f.seek(SeekFrom::Start(at))?;
    let mut buf = Vec::with_capacity(n);
    f.take(n as u64).read_to_end(&mut buf)?;
    Ok(buf)
}

fn incomplete(why: impl Into<String>) -> Completeness {
    Completeness::Incomplete(why.into())
}

/// PNG ends with its IEND chunk, JPEG with EOI; WebP (RIFF) and BMP give their size in the header.
fn image_completeness(head: &[u8], tail: &[u8], len: u64) -> Completeness {
    const PNG: &[u8] = b"\x89PNG\r\n\x1a\n";
    const IEND: &[u8] = b"\0\0\0\0IEND\xae\x42\x60\x82";
    let n = head.len().min(PNG.len());
    if head[..n] == PNG[..n] {
        return if tail.ends_with(IEND) {
            Completeness::Complete
        } else {
            incomplete("PNG without its IEND chunk")
        };
    }
    const SOI: &[u8] = &[0xFF, 0xD8];
    let n = head.len().min(SOI.len());
    if head[..n] == SOI[..n] {
        // Some writers pad after EOI; zeros and whitespace after it do not count.
        let end = tail.iter().rposition(|&b| b != 0 && !b.is_ascii_whitespace()).map_or(0, |k| k + 1);
        return if tail[..end].ends_with(&[0xFF, 0xD9]) {
            Completeness::Complete
        } else {
            incomplete("JPEG without its end-of-image marker")
        };
    }
    if head.len() >= 12 && head.starts_with(b"RIFF") && &head[8..12] == b"WEBP" {
        let size = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as u64 + 8;
        return if len >= size {
            Completeness::Complete
        } else {
            incomplete(format!("WebP of {len} of {size} bytes"))
        };
    }
    if head.len() >= 6 && head.starts_with(b"BM") {
        let size = u32::from_le_bytes([head[2], head[3], head[4], head[5]]) as u64;
        return if len >= size {
            Completeness::Complete
        } else {
            incomplete(format!("BMP of {len} of {size} bytes"))
        };
    }
    Completeness::Complete
}

/// A binary STL is 84 + 50·n bytes; an ASCII one ends with `endsolid`.
fn stl_completeness(head: &[u8], tail: &[u8], len: u64) -> Completeness {
    let declared =
        (head.len() >= 84).then(|| u32::from_le_bytes([head[80], head[81], head[82], head[83]]) as u64);
    if declared.is_some_and(|n| len == 84 + 50 * n) {
        return Completeness::Complete;
    }
    let ascii = String::from_utf8_lossy(head).trim_start().to_ascii_lowercase().starts_with("solid");
    if ascii {
        let t = String::from_utf8_lossy(tail).to_ascii_lowercase();
        let last = t.trim_end().rsplit('\n').next().unwrap_or("").trim_start().to_string();
        return if last.starts_with("endsolid") {
            Completeness::Complete
        } else {
            incomplete("ASCII STL without endsolid")
        };
    }
    match declared {
        None => incomplete(format!("binary STL of {len} bytes, shorter than its 84-byte header")),
        Some(n) if len < 84 + 50 * n => incomplete(format!(
            "binary STL of {len} bytes; its header promises {n} triangles ({} bytes)",
            84 + 50 * n
        )),
        // Longer than promised: whole, and the reader says what is wrong with it.
        Some(_) => Completeness::Complete,
    }
}

/// TOML that fails to parse at its very end was cut off; an error earlier on is the file's own.
fn toml_completeness(f: &mut File, len: u64) -> io::Result<Completeness> {
    let bytes = read_at(f, 0, len as usize)?;
    let Ok(text) = String::from_utf8(bytes) else { return Ok(Completeness::Complete) };
    // The syntax alone: a value out of range (`gamma = 1e400`) on the last line is whole, and is
    // refused as out of range when the settings are read.
    Ok(match toml::de::DeTable::parse(&text) {
        Ok(_) => Completeness::Complete,
        Err(e) if e.span().is_some_and(|s| s.end >= text.trim_end().len()) => {
            incomplete("TOML cut off inside its last statement")
        }
        Err(_) => Completeness::Complete,
    })
}

/// OBJ has no end marker: every line must be a whole statement, and faces may only name vertices
/// already given. A last line without its newline that does not parse was cut off.
fn obj_completeness(r: impl BufRead) -> io::Result<Completeness> {
    let mut vertices = 0u64;
    let mut lines = r.split(b'\n').peekable();
    while let Some(line) = lines.next() {
        let line = line?;
        let last = lines.peek().is_none();
        let text = String::from_utf8_lossy(&line);
        let mut words = text.split_whitespace();
        let whole = match words.next() {
            Some("v") => {
                let ok = words.clone().count() >= 3 && words.all(|w| w.parse::<f64>().is_ok());
                vertices += ok as u64;
                ok
            }
            Some("f") => {
                words.clone().count() >= 3
                    && words.all(|w| {
                        w.split('/')
                            .next()
                            .and_then(|i| i.parse::<i64>().ok())
                            .is_some_and(|i| i != 0 && i.unsigned_abs() <= vertices)
                    })
            }
            _ => true,
        };
        if !whole && last {
            return Ok(incomplete("OBJ cut off inside its last line"));
        }
    }
    Ok(Completeness::Complete)
}

fn ply_scalar_size(t: &str) -> Option<u64> {
    Some(match t {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

/// PLY: its header says how many of each element follow; read them through to the end.
fn ply_completeness(mut r: impl BufRead) -> io::Result<Completeness> {
    // (count, properties: (list count type size or 0, item size))
    let mut elements: Vec<(u64, Vec<(u64, u64)>)> = Vec::new();
    let mut format = String::new();
    loop {
        let mut line = String::new();
        if r.read_line(&mut line)? == 0 {
            return Ok(incomplete("PLY header without end_header"));
        }
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            ["format", f, ..] => format = f.to_string(),
            ["element", _, n] => elements.push((n.parse().unwrap_or(0), Vec::new())),
            ["property", "list", c, i, _] => {
                if let (Some(e), Some(c), Some(i)) =
                    (elements.last_mut(), ply_scalar_size(c), ply_scalar_size(i))
                {
                    e.1.push((c, i));
                }
            }
            ["property", t, _] => {
                if let (Some(e), Some(s)) = (elements.last_mut(), ply_scalar_size(t)) {
                    e.1.push((0, s));
                }
            }
            ["end_header"] => break,
            _ => {}
        }
    }
    let wanted: u64 = elements.iter().map(|e| e.0).sum();
    if format == "ascii" {
        let mut have = 0u64;
        let mut line = Vec::new();
        loop {
            line.clear();
            if r.read_until(b'\n', &mut line)? == 0 {
                break;
            }
            have += !line.trim_ascii().is_empty() as u64;
        }
        return Ok(if have >= wanted {
            Completeness::Complete
        } else {
            incomplete(format!("PLY with {have} of {wanted} element lines"))
        });
    }
    let big = format == "binary_big_endian";
    for (count, props) in &elements {
        for _ in 0..*count {
            for &(list, item) in props {
                let n = if list == 0 {
                    1
                } else {
                    let mut b = [0u8; 8];
                    if r.read(&mut b[..list as usize])? < list as usize {
                        return Ok(incomplete("PLY cut off inside its elements"));
                    }
                    let v = &b[..list as usize];
                    let mut x = 0u64;
                    for k in 0..v.len() {
                        let byte = if big { v[k] } else { v[v.len() - 1 - k] };
                        x = (x << 8) | byte as u64;
                    }
                    x
                };
                let skip = n * item;
                if io::copy(&mut (&mut r).take(skip), &mut io::sink())? < skip {
                    return Ok(incomplete("PLY cut off inside its elements"));
                }
            }
        }
    }
    Ok(Completeness::Complete)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn judge(name: &str, bytes: &[u8], kind: FileKind) -> Completeness {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        completeness(&p, kind).unwrap()
    }

    #[test]
    fn a_value_out_of_range_on_the_last_line_is_whole() {
        let text = b"[image]\ngamma = 1e400\n";
        assert_eq!(judge("j.toml", text, FileKind::Settings), Completeness::Complete);
        assert!(judge("j.toml", b"[image]\ngamma = 1.", FileKind::Settings) != Completeness::Complete);
    }

    #[test]
    fn every_prefix_of_a_whole_file_is_incomplete() {
        let mut png = std::io::Cursor::new(Vec::new());
        image::GrayImage::new(9, 7).write_to(&mut png, image::ImageFormat::Png).unwrap();
        let mut jpg = std::io::Cursor::new(Vec::new());
        image::RgbImage::new(9, 7).write_to(&mut jpg, image::ImageFormat::Jpeg).unwrap();
        let mut stl = vec![0u8; 80];
        stl.extend(3u32.to_le_bytes());
        stl.extend([7u8; 150]);
        let ascii = b"solid a\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid a\n";
        let obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
        let ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";
        let mut ply = ply.to_vec();
        ply.extend([0u8; 36]);
        ply.push(3);
        ply.extend([0, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]);
        let toml = b"copies = 2\ntmin = 0.8\nmaterial = \"clear\"\n";
        let cases: [(&str, &[u8], FileKind); 7] = [
            ("a.png", png.get_ref(), FileKind::Image),
            ("a.jpg", jpg.get_ref(), FileKind::Image),
            ("a.stl", &stl, FileKind::Surface),
            ("b.stl", ascii, FileKind::Surface),
            ("a.obj", obj, FileKind::Surface),
            ("a.ply", &ply, FileKind::Surface),
            ("a.toml", toml, FileKind::Settings),
        ];
        for (name, bytes, kind) in cases {
            assert_eq!(judge(name, bytes, kind), Completeness::Complete, "{name} whole");
            // Cut points where a text format's remainder would still parse are not incomplete by
            // format (stillness covers them): check the cuts a stalled copy typically leaves.
            let cuts: Vec<usize> = match name {
                "a.obj" => vec![20, bytes.len() - 3],
                "a.toml" => vec![5, 15, bytes.len() - 4],
                // "…endsolid" without its name is a whole ASCII STL.
                "b.stl" => (1..bytes.len() - 3).collect(),
                _ => (1..bytes.len()).collect(),
            };
            for cut in cuts {
                assert!(
                    matches!(judge(name, &bytes[..cut], kind), Completeness::Incomplete(_)),
                    "{name} cut at {cut} of {}",
                    bytes.len()
                );
            }
        }
    }

    #[test]
    fn files_that_are_not_their_format_are_left_to_the_reader() {
        // Whole but wrong: the reader names the problem; waiting would only delay that.
        assert_eq!(judge("a.png", b"not a png", FileKind::Image), Completeness::Complete);
        assert_eq!(judge("a.toml", b"tmax = = 3\ncopies = 1\n", FileKind::Settings), Completeness::Complete);
        let mut long = vec![0u8; 80];
        long.extend(1u32.to_le_bytes());
        long.extend([0u8; 120]);
        assert_eq!(judge("a.stl", &long, FileKind::Surface), Completeness::Complete);
    }

    #[test]
    fn links_are_not_followed_and_caps_apply_before_reading() {
        let t = tempfile::tempdir().unwrap();
        let real = t.path().join("real.toml");
        std::fs::write(&real, "copies = 1\n").unwrap();
        let link = t.path().join("link.toml");
        std::os::unix::fs::symlink(&real, &link).unwrap();
        assert!(open_no_follow(&link).is_err());
        assert!(completeness(&link, FileKind::Settings).is_err());
        let big = t.path().join("big.toml");
        std::fs::File::create(&big).unwrap().set_len(1 << 30).unwrap();
        let e = read_capped(&big, 8192, "limits.max_settings_bytes").unwrap_err().to_string();
        assert!(e.contains("max_settings_bytes"), "{e}");
        let caps = SizeCaps::default();
        assert_eq!(caps.surface, 84 + 50 * 4_000_000);
        assert!(caps.refusal("x.stl", FileKind::Surface, 2 << 30).unwrap().contains("max_surface_bytes"));
        assert!(caps.refusal("x.stl", FileKind::Surface, 1 << 20).is_none());
    }
}
