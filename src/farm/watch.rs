//! Watching the inbox. Filesystem events (notify) only mean "look again": a rescan is the truth, so
//! lost events, restarts and network shares (poll mode) all work. A file counts once its size and
//! mtime have not changed for the settle time; files are paired by stem, case-insensitively.

use super::intake::{completeness, Completeness, SizeCaps};
use super::spool::{Dropped, JobStage, StageError};
use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

/// What an inbox file is, by extension (case-insensitive).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileKind {
    /// PNG, JPEG, WebP, TIFF, BMP.
    Image,
    /// STL, OBJ, PLY.
    Surface,
    /// Job settings (`.toml`).
    Settings,
}

/// The kind of file `path` names, or `None` for files the farm does not use.
pub(crate) fn kind_of(path: &Path) -> Option<FileKind> {
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    match ext.as_str() {
        "png" | "jpg" | "jpeg" | "webp" | "tif" | "tiff" | "bmp" => Some(FileKind::Image),
        "stl" | "obj" | "ply" => Some(FileKind::Surface),
        "toml" => Some(FileKind::Settings),
        _ => None,
    }
}

/// Names still being written or private to an editor: dotfiles, `~*`, `*.part`, `*.tmp`,
/// `*.crdownload`, `*.swp`.
pub(crate) fn is_ignored(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    name.starts_with('.')
        || name.starts_with('~')
        || [".part", ".tmp", ".crdownload", ".swp"].iter().any(|s| lower.ends_with(s))
}

#[derive(Clone, Debug)]
struct Seen {
    size: u64,
    mtime: Option<SystemTime>,
    stable_since: Instant,
    /// The format's verdict on this size and mtime, once judged.
    verdict: Option<Completeness>,
}

/// Where one inbox file stands.
enum FileState {
    /// Changed within the settle time.
    Settling,
    /// Still, but its format says more is to come.
    Incomplete,
    /// Still and complete (or still for the pair timeout while incomplete: taken as it is).
    Ready,
    /// Refused without reading further: why.
    Refused(String),
}

/// What one rescan found.
#[derive(Debug, Default)]
pub(crate) struct ScanResult {
    /// Complete jobs to claim.
    pub ready: Vec<Dropped>,
    /// Drops that cannot become jobs (unpaired after the timeout, ambiguous, links, too large):
    /// claim and fail them.
    pub rejected: Vec<(Dropped, StageError)>,
    /// Top-level names the farm does not take, each with why ("notes.txt: not an image, …").
    pub ignored: Vec<String>,
    /// When to look again even without an event (a file about to settle, a pair about to time out).
    pub next_check: Option<Duration>,
}

/// Remembers what the inbox looked like, to tell complete files from ones still being written.
#[derive(Debug)]
pub(crate) struct Scanner {
    /// Settle time.
    pub settle: Duration,
    /// Pair timeout; also how long a still but incomplete file waits before it is taken as it is.
    pub pair_timeout: Duration,
    /// Byte caps, checked before a file is read.
    pub caps: SizeCaps,
    seen: HashMap<PathBuf, Seen>,
    waiting: HashMap<String, Instant>,
    /// Job folders the daemon cannot read, since when.
    unreadable: HashMap<PathBuf, Instant>,
}

struct Group {
    files: Vec<(PathBuf, FileKind)>,
    all_stable: bool,
    folder: Option<PathBuf>,
    display: String,
    refused: Vec<String>,
}

impl Group {
    fn new(display: &str, folder: Option<PathBuf>) -> Self {
        Self {
            files: Vec::new(),
            all_stable: true,
            folder,
            display: display.to_string(),
            refused: Vec::new(),
        }
    }
}

/// Symbolic links anywhere under `dir` (at most a few levels deep), as paths relative to `base`.
fn links_under(dir: &Path, base: &Path, depth: usize, out: &mut Vec<String>) {
    let Ok(rd) = fs::read_dir(dir) else { return };
    for e in rd.filter_map(|e| e.ok()) {
        let Ok(ft) = e.file_type() else { continue };
        let rel = e.path().strip_prefix(base).unwrap_or(&e.path()).display().to_string();
        if ft.is_symlink() {
            out.push(rel);
        } else if ft.is_dir() && depth > 0 {
            links_under(&e.path(), base, depth - 1, out);
        }
    }
}

fn link_refusal(shown: &str, path: &Path) -> String {
    let to = fs::read_link(path).map(|t| t.display().to_string()).unwrap_or_else(|_| "?".into());
    format!("{shown} is a symbolic link (to {to}); the farm reads only regular files")
}

impl Scanner {
    /// A scanner with no history.
    pub fn new(settle: Duration, pair_timeout: Duration) -> Self {
        Self {
            settle,
            pair_timeout,
            caps: SizeCaps::default(),
            seen: HashMap::new(),
            waiting: HashMap::new(),
            unreadable: HashMap::new(),
        }
    }

    /// Observe `path` (a regular file, `kind` by extension). Adds to `wake` the time until its
    /// state may change without an event.
    fn observe(
        &mut self,
        path: &Path,
        shown: &str,
        kind: Option<FileKind>,
        now: Instant,
        wake: &mut Option<Duration>,
    ) -> FileState {
        let Ok(md) = fs::symlink_metadata(path) else { return FileState::Settling };
        let (size, mtime) = (md.len(), md.modified().ok());
        let (settle, pair_timeout) = (self.settle, self.pair_timeout);
        let entry = self.seen.entry(path.to_owned()).or_insert_with(|| {
            // First sight: a file last modified longer than `settle` ago (there before a restart)
            // counts from its mtime; anything fresher starts its clock now.
            let age = mtime.and_then(|m| SystemTime::now().duration_since(m).ok()).unwrap_or_default();
            let since = if age >= settle { now.checked_sub(settle).unwrap_or(now) } else { now };
            Seen { size, mtime, stable_since: since, verdict: None }
        });
        if entry.size != size || entry.mtime != mtime {
            *entry = Seen { size, mtime, stable_since: now, verdict: None };
        }
        let waited = now.saturating_duration_since(entry.stable_since);
        let mut soon = |d: Duration| *wake = Some(wake.map_or(d, |w| w.min(d)));
        if waited < settle {
            soon(settle - waited);
            return FileState::Settling;
        }
        let Some(kind) = kind else { return FileState::Ready };
        // Sizes first: nothing over its cap is read, not even to judge it.
        if let Some(why) = self.caps.refusal(shown, kind, size) {
            return FileState::Refused(why);
        }
        let verdict = entry
            .verdict
            .get_or_insert_with(|| completeness(path, kind).unwrap_or(Completeness::Complete))
            .clone();
        match verdict {
            Completeness::Complete => FileState::Ready,
            Completeness::Incomplete(why) if waited >= pair_timeout => {
                tracing::warn!(
                    "{shown}: still incomplete after {:.0} s ({why}); taking it as it is",
                    pair_timeout.as_secs_f64()
                );
                FileState::Ready
            }
            Completeness::Incomplete(_) => {
                soon(pair_timeout - waited);
                FileState::Incomplete
            }
        }
    }

    /// Add what `observe` says about a file to its group.
    fn add(
        &mut self,
        g: &mut Group,
        path: PathBuf,
        shown: &str,
        kind: Option<FileKind>,
        now: Instant,
        wake: &mut Option<Duration>,
    ) {
        match self.observe(&path, shown, kind, now, wake) {
            FileState::Ready => {}
            FileState::Settling | FileState::Incomplete => g.all_stable = false,
            FileState::Refused(why) => g.refused.push(why),
        }
        if let Some(k) = kind {
            g.files.push((path, k));
        }
    }

    /// Rescan `inbox` at `now`.
    pub fn scan(&mut self, inbox: &Path, now: Instant) -> io::Result<ScanResult> {
        let mut wake: Option<Duration> = None;
        let mut groups: BTreeMap<String, Group> = BTreeMap::new();
        let mut present: Vec<PathBuf> = Vec::new();
        let mut ignored = Vec::new();
        let mut unreadable = Vec::new();
        let mut entries: Vec<_> = fs::read_dir(inbox)?.filter_map(|e| e.ok()).collect();
        entries.sort_by_key(|e| e.file_name());
        for e in entries {
            let name = e.file_name().to_string_lossy().into_owned();
            if is_ignored(&name) {
                ignored.push(format!("{name}: a hidden, partial or editor file"));
                continue;
            }
            let path = e.path();
            // The entry's own type: a link is never followed.
            let Ok(ft) = e.file_type() else { continue };
            if ft.is_dir() {
                let mut g = Group::new(&name, Some(path.clone()));
                let mut links = Vec::new();
                links_under(&path, inbox, 4, &mut links);
                for l in links {
                    g.refused.push(link_refusal(&l, &inbox.join(&l)));
                }
                let mut inner: Vec<_> = match fs::read_dir(&path) {
                    Ok(rd) => rd.filter_map(|e| e.ok()).collect(),
                    // Gone since it was listed: nothing to say.
                    Err(e) if e.kind() == io::ErrorKind::NotFound => continue,
                    Err(e) => {
                        unreadable.push((name, path, e));
                        continue;
                    }
                };
                inner.sort_by_key(|e| e.file_name());
                for f in inner {
                    let fname = f.file_name().to_string_lossy().into_owned();
                    let fp = f.path();
                    // Private and partial names inside a folder are not part of the job.
                    if !f.file_type().is_ok_and(|t| t.is_file()) || is_ignored(&fname) {
                        continue;
                    }
                    present.push(fp.clone());
                    // Anything still being written inside the folder holds the whole job back.
                    let shown = format!("{name}/{fname}");
                    let kind = kind_of(&fp);
                    self.add(&mut g, fp, &shown, kind, now, &mut wake);
                }
                groups.insert(format!("{}/", name.to_lowercase()), g);
            } else if ft.is_file() || ft.is_symlink() {
                let Some(kind) = kind_of(&path) else {
                    let why =
                        if ft.is_symlink() { "a symbolic link" } else { "not an image, surface or .toml" };
                    ignored.push(format!("{name}: {why}"));
                    continue;
                };
                let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
                let g = groups.entry(stem.to_lowercase()).or_insert_with(|| Group::new(&stem, None));
                if ft.is_symlink() {
                    g.refused.push(link_refusal(&name, &path));
                    g.files.push((path, kind));
                    continue;
                }
                present.push(path.clone());
                let mut g = std::mem::replace(g, Group::new(&stem, None));
                self.add(&mut g, path, &name, Some(kind), now, &mut wake);
                groups.insert(stem.to_lowercase(), g);
            } else {
                ignored.push(format!("{name}: not a regular file"));
            }
        }
        self.seen.retain(|p, _| present.contains(p));
        let mut out = ScanResult { ignored, ..ScanResult::default() };
        self.unreadable_folders(unreadable, now, &mut out, &mut wake);
        let mut still_waiting = HashMap::new();
        for (key, g) in groups {
            let drop = match &g.folder {
                Some(dir) => Dropped::Folder { stem: g.display.clone(), dir: dir.clone() },
                None => {
                    // The image first: it is the key file whose rename decides who owns the job.
                    let mut files = g.files.clone();
                    files.sort_by_key(|f| (f.1 != FileKind::Image, f.1 != FileKind::Surface));
                    Dropped::Files { stem: g.display.clone(), files: of_all(&files) }
                }
            };
            if !g.all_stable {
                if let Some(&t) = self.waiting.get(&key) {
                    still_waiting.insert(key, t); // a partner is arriving: keep the clock, never time out now
                }
                continue;
            }
            if !g.refused.is_empty() {
                let err = StageError::new(
                    JobStage::Intake,
                    g.refused.join("; "),
                    "drop regular files (not links) within the sizes [limits] allows; the inputs are kept",
                );
                out.rejected.push((drop, err));
                continue;
            }
            let of =
                |k: FileKind| g.files.iter().filter(|f| f.1 == k).map(|f| f.0.clone()).collect::<Vec<_>>();
            let (images, surfaces, settings) =
                (of(FileKind::Image), of(FileKind::Surface), of(FileKind::Settings));
            let names = |v: &[PathBuf]| {
                v.iter()
                    .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let what = if g.folder.is_some() {
                format!("job folder {}/", g.display)
            } else {
                format!("stem {:?}", g.display)
            };
            if images.len() > 1 || surfaces.len() > 1 || settings.len() > 1 {
                let err = StageError::new(
                    JobStage::Pair,
                    format!(
                        "{what} has more than one image, surface or settings file: {}",
                        names(&of_all(&g.files))
                    ),
                    "drop exactly one image, one surface (STL/OBJ/PLY) and at most one .toml per job",
                );
                out.rejected.push((drop, err));
                continue;
            }
            if let (Some(_), Some(_)) = (images.first(), surfaces.first()) {
                out.ready.push(drop);
                continue;
            }
            if g.files.is_empty() && g.folder.is_some() {
                continue; // an empty folder is someone about to copy into it
            }
            let since = *self.waiting.get(&key).unwrap_or(&now);
            let waited = now.saturating_duration_since(since);
            if waited >= self.pair_timeout {
                let missing = match (images.is_empty(), surfaces.is_empty()) {
                    (true, true) => "an image and a surface",
                    (true, false) => "an image (PNG/JPEG/WebP/TIFF/BMP)",
                    _ => "a surface (STL/OBJ/PLY)",
                };
                let err = StageError::new(
                    JobStage::Pair,
                    format!(
                        "{what} ({}) is missing {missing} after waiting {:.0} s",
                        names(&of_all(&g.files)),
                        self.pair_timeout.as_secs_f64()
                    ),
                    "drop the missing file with the same stem, or put both in one folder; then drop the job again",
                );
                out.rejected.push((drop, err));
            } else {
                let left = self.pair_timeout - waited;
                wake = Some(wake.map_or(left, |w| w.min(left)));
                still_waiting.insert(key, since);
            }
        }
        self.waiting = still_waiting;
        out.next_check = wake;
        Ok(out)
    }
}

impl Scanner {
    /// Job folders `read_dir` refused: the operator must see them. Each is listed as ignored,
    /// with why; after the pair timeout one the daemon can move (it may write the folder, so
    /// rename it) is failed with its files, one it cannot stays listed for as long as it is there.
    fn unreadable_folders(
        &mut self,
        found: Vec<(String, PathBuf, io::Error)>,
        now: Instant,
        out: &mut ScanResult,
        wake: &mut Option<Duration>,
    ) {
        let mut still = HashMap::new();
        for (name, dir, e) in found {
            let since = *self.unreadable.get(&dir).unwrap_or(&now);
            let why = lower_first(&e.to_string());
            let movable = nix::unistd::access(&dir, nix::unistd::AccessFlags::W_OK).is_ok();
            let waited = now.saturating_duration_since(since);
            if !movable {
                out.ignored.push(format!(
                    "{name}/: this job folder cannot be read by the daemon ({why}), and cannot be moved to \
                     failed/ either (that needs write permission on it): give the daemon's user access \
                     (chmod u+rwx) or remove it"
                ));
            } else if waited >= self.pair_timeout {
                let err = StageError::new(
                    JobStage::Intake,
                    format!("job folder {name}/ cannot be read by the daemon ({why})"),
                    "give the daemon's user read access to the job folder (chmod u+rwx), then drop the job \
                     again; its files are kept in inputs/",
                );
                out.rejected.push((Dropped::Folder { stem: name, dir }, err));
                continue;
            } else {
                out.ignored.push(format!(
                    "{name}/: this job folder cannot be read by the daemon ({why}); it moves to failed/ \
                     after the pair timeout ({:.0} s) unless its permissions are fixed",
                    self.pair_timeout.as_secs_f64()
                ));
                let left = self.pair_timeout - waited;
                *wake = Some(wake.map_or(left, |w| w.min(left)));
            }
            still.insert(dir, since);
        }
        self.unreadable = still;
    }
}

/// `text` with its first letter in lower case ("Permission denied (os error 13)" inside a sentence).
fn lower_first(text: &str) -> String {
    let mut c = text.chars();
    c.next().map_or_else(String::new, |f| f.to_lowercase().chain(c).collect())
}

fn of_all(files: &[(PathBuf, FileKind)]) -> Vec<PathBuf> {
    files.iter().map(|f| f.0.clone()).collect()
}

/// Filesystem events on the inbox, reduced to "look again". `None` in poll mode or where the
/// filesystem gives no events (then the poll interval alone drives rescans). Only changes count:
/// opening and reading (the daemon's own rescans among them) are not asked for, so a rescan never
/// triggers the next one.
pub(crate) fn watch_inbox(
    inbox: &Path,
    poll: bool,
    wake: Arc<tokio::sync::Notify>,
) -> Option<notify::RecommendedWatcher> {
    use notify::event::{AccessKind, AccessMode, EventKind, EventKindMask};
    use notify::{RecursiveMode, Watcher};
    if poll {
        return None;
    }
    let w2 = wake.clone();
    let handler = move |res: notify::Result<notify::Event>| {
        let change = match res {
            Ok(e) => match e.kind {
                EventKind::Access(AccessKind::Close(AccessMode::Write)) => true,
                EventKind::Access(_) => false,
                _ => true,
            },
            Err(_) => true, // an overflowed queue: look again
        };
        if change {
            w2.notify_one();
        }
    };
    let config =
        notify::Config::default().with_event_kinds(EventKindMask::CORE | EventKindMask::ACCESS_CLOSE);
    let mut watcher = match notify::RecommendedWatcher::new(handler, config) {
        Ok(w) => w,
        Err(e) => {
            tracing::warn!("no filesystem events ({e}); polling the inbox instead");
            return None;
        }
    };
    if let Err(e) = watcher.watch(inbox, RecursiveMode::Recursive) {
        tracing::warn!("cannot watch {} ({e}); polling instead", inbox.display());
        return None;
    }
    Some(watcher)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scanner() -> Scanner {
        Scanner::new(Duration::from_millis(500), Duration::from_secs(10))
    }

    #[test]
    fn ignores_partial_and_private_names() {
        for n in [".anna.jpg", "~anna.stl", "anna.jpg.part", "a.TMP", "x.crdownload", ".x.swp", "b.swp"] {
            assert!(is_ignored(n), "{n}");
        }
        assert!(!is_ignored("anna.jpg"));
        assert_eq!(kind_of(Path::new("A.JpEg")), Some(FileKind::Image));
        assert_eq!(kind_of(Path::new("a.PLY")), Some(FileKind::Surface));
        assert_eq!(kind_of(Path::new("a.txt")), None);
    }

    #[test]
    fn pairs_by_stem_only_once_settled() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path();
        fs::write(d.join("Anna.JPG"), "i").unwrap();
        fs::write(d.join("anna.stl"), "solid a\nendsolid a\n").unwrap();
        fs::write(d.join("anna.stl.part"), "s").unwrap();
        fs::write(d.join("notes.txt"), "x").unwrap();
        let mut s = scanner();
        let t0 = Instant::now();
        let r = s.scan(d, t0).unwrap();
        assert!(r.ready.is_empty(), "fresh files are not complete yet");
        let wait = r.next_check.unwrap();
        assert!(wait <= Duration::from_millis(500) && wait > Duration::from_millis(400), "{wait:?}");
        // Still growing: the clock restarts.
        fs::write(d.join("anna.stl"), "solid aa\nendsolid aa\n").unwrap();
        assert!(s.scan(d, t0 + Duration::from_millis(400)).unwrap().ready.is_empty());
        assert!(s.scan(d, t0 + Duration::from_millis(800)).unwrap().ready.is_empty());
        let r = s.scan(d, t0 + Duration::from_millis(950)).unwrap();
        assert_eq!(r.ready.len(), 1);
        let Dropped::Files { stem, files } = &r.ready[0] else { panic!() };
        assert_eq!(stem, "Anna");
        assert_eq!(files[0].file_name().unwrap(), "Anna.JPG", "the image is the key file");
        assert_eq!(files.len(), 2);
    }

    #[test]
    fn unpaired_fails_after_timeout_saying_what_is_missing() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path();
        fs::write(d.join("lonely.png"), "i").unwrap();
        let mut s = scanner();
        let t0 = Instant::now();
        assert!(s.scan(d, t0).unwrap().rejected.is_empty());
        let r = s.scan(d, t0 + Duration::from_secs(1)).unwrap();
        assert!(r.rejected.is_empty() && r.ready.is_empty());
        assert!(r.next_check.unwrap() <= Duration::from_secs(10));
        // The clock starts once the file is complete (t0 + 1 s here), not when it first appeared.
        assert!(s.scan(d, t0 + Duration::from_millis(10_600)).unwrap().rejected.is_empty());
        let r = s.scan(d, t0 + Duration::from_millis(11_100)).unwrap();
        assert_eq!(r.rejected.len(), 1);
        let e = &r.rejected[0].1;
        assert_eq!(e.stage, "pair");
        assert!(e.reason.contains("lonely.png") && e.reason.contains("missing a surface"), "{}", e.reason);
    }

    #[test]
    fn job_folder_is_one_job_and_waits_for_its_files() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path();
        let job = d.join("Lamp");
        fs::create_dir(&job).unwrap();
        fs::write(job.join("photo.webp"), "i").unwrap();
        fs::write(job.join("shade.obj"), "s").unwrap();
        fs::write(job.join("job.toml"), "copies = 1").unwrap();
        fs::write(job.join(".DS_Store"), "junk").unwrap();
        let mut s = scanner();
        let t0 = Instant::now();
        assert!(s.scan(d, t0).unwrap().ready.is_empty());
        let r = s.scan(d, t0 + Duration::from_millis(600)).unwrap();
        assert_eq!(r.ready, vec![Dropped::Folder { stem: "Lamp".into(), dir: job.clone() }]);
        // Two images in one folder is ambiguous: rejected with both names.
        fs::write(job.join("other.png"), "i").unwrap();
        let _ = s.scan(d, t0 + Duration::from_millis(700)).unwrap();
        let r = s.scan(d, t0 + Duration::from_millis(1300)).unwrap();
        assert_eq!(r.rejected.len(), 1);
        assert!(r.rejected[0].1.reason.contains("other.png"), "{}", r.rejected[0].1.reason);
    }
}
