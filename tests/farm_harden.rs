//! The daemon against a hostile drop folder, a full disk and a second daemon (issue 11), through
//! the real binary. No printer is reachable here: a job that gets as far as the queue then fails
//! its print attempts, so "sliced" is read from its history.

mod common;

use common::farm::{spawn_daemon, spawn_daemon_with, wait_ready, Proc, Tmpfs};
use common::BIN;
use lampshade::farm::spool::{read_records, JobRecord, JobState, StageError};
use std::fs;
use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

struct Rig {
    t: tempfile::TempDir,
    root: PathBuf,
    cfg: PathBuf,
    notify: UnixDatagram,
}

impl Rig {
    /// A config on `root` (default: a spool in the temp dir) with one unreachable printer.
    fn new(root: Option<PathBuf>, extra_spool: &str, extra_limits: &str) -> Rig {
        let t = tempfile::tempdir().unwrap();
        let root = root.unwrap_or_else(|| t.path().join("spool"));
        let pair = if extra_spool.contains("pair_timeout_secs") { "" } else { "pair_timeout_secs = 3.0\n" };
        let cfg = format!(
            "[spool]\nroot = {root:?}\nsettle_secs = 0.2\n{pair}poll_interval_secs = 5.0\n{extra_spool}\n\
             [generate]\ntmin = 0.8\ntmax = 2.0\ncurve = \"linear\"\ntransmission_per_mm = 0.5\nspacing_mm = 1.0\n\
             [limits]\nworkers = 1\n{extra_limits}\n[status]\nfile = {:?}\nsocket = {:?}\n\
             [[printer]]\nname = \"p0\"\nport = {:?}\nprofile = \"generic-4k\"\nmaterial = \"standard\"\n",
            t.path().join("status.json"),
            t.path().join("status.sock"),
            t.path().join("no-such-printer"),
        );
        let cfg_path = t.path().join("lampshade.toml");
        fs::write(&cfg_path, cfg).unwrap();
        let notify = UnixDatagram::bind(t.path().join("notify.sock")).unwrap();
        notify.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
        fs::create_dir_all(t.path().join("stage")).unwrap();
        Rig { t, root, cfg: cfg_path, notify }
    }

    fn log_path(&self) -> PathBuf {
        self.t.path().join("daemon.log")
    }

    fn socket(&self) -> PathBuf {
        self.t.path().join("status.sock")
    }

    /// Start the daemon and wait for READY=1.
    fn start(&self) -> Proc {
        self.start_with(|_| {})
    }

    /// [`Rig::start`], with `prepare` given the daemon's command first.
    fn start_with(&self, prepare: impl FnOnce(&mut Command)) -> Proc {
        let d = spawn_daemon_with(&self.cfg, self.t.path(), &self.log_path(), prepare);
        wait_ready(&self.notify, &self.log_path());
        d
    }

    fn log(&self) -> String {
        fs::read_to_string(self.log_path()).unwrap_or_default()
    }

    fn inbox(&self) -> PathBuf {
        self.root.join("inbox")
    }

    fn stage(&self) -> PathBuf {
        self.t.path().join("stage")
    }

    fn records(&self, sub: &str) -> Vec<JobRecord> {
        read_records(&self.root.join(sub))
    }

    fn error_of(&self, stem: &str) -> StageError {
        let r = self.records("failed").into_iter().find(|r| r.stem == stem).unwrap();
        serde_json::from_slice(&fs::read(self.root.join("failed").join(&r.id).join("error.json")).unwrap())
            .unwrap()
    }

    fn wait_for(&self, what: &str, secs: f64, cond: impl Fn(&Rig) -> bool) {
        let t0 = Instant::now();
        while !cond(self) {
            if t0.elapsed().as_secs_f64() > secs {
                panic!(
                    "timed out waiting for {what}\nwork: {:#?}\nfailed: {:#?}\nlog:\n{}",
                    self.records("work"),
                    self.records("failed"),
                    self.log()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Whether the job dropped as `stem` was generated and sliced (reached the queue), wherever it is now.
    fn reached_queue(&self, stem: &str) -> bool {
        ["work", "failed", "done"]
            .iter()
            .flat_map(|d| self.records(d))
            .any(|r| r.stem == stem && r.history.iter().any(|t| t.state == JobState::Queued))
    }

    fn status(&self) -> serde_json::Value {
        let out =
            Command::new(BIN).args(["status", "--json", "--socket"]).arg(self.socket()).output().unwrap();
        assert!(out.status.success(), "status: {}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    }
}

fn png_bytes() -> Vec<u8> {
    let img = image::GrayImage::from_fn(40, 30, |x, y| image::Luma([((x * 6 + y * 2) % 256) as u8]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn stl_bytes(stage: &Path) -> Vec<u8> {
    let p = stage.join("shade-source.stl");
    lampshade::mesh::io::write_stl(&p, &lampshade::mesh::shapes::cylinder(15.0, 6.0, 32, 4)).unwrap();
    fs::read(p).unwrap()
}

/// Write files outside the inbox, then move them in (each complete at once).
fn drop_files(rig: &Rig, files: &[(&str, &[u8])]) {
    fs::create_dir_all(rig.inbox()).unwrap();
    for (name, bytes) in files {
        let p = rig.stage().join(name);
        fs::write(&p, bytes).unwrap();
        fs::rename(&p, rig.inbox().join(name)).unwrap();
    }
}

fn vm_hwm_mb(pid: u32) -> u64 {
    let s = fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = s.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() / 1024
}

#[test]
fn links_are_refused_and_ignored_names_reported_once() {
    let rig = Rig::new(None, "", "");
    let _d = rig.start();
    let outside = rig.t.path().join("outside.png");
    fs::write(&outside, png_bytes()).unwrap();
    // A job folder whose image is a link to a file outside the spool.
    let job = rig.stage().join("lamp");
    fs::create_dir_all(&job).unwrap();
    std::os::unix::fs::symlink(&outside, job.join("img.png")).unwrap();
    fs::write(job.join("shade.stl"), stl_bytes(&rig.stage())).unwrap();
    fs::rename(&job, rig.inbox().join("lamp")).unwrap();
    // A top-level link with a job's name, and names the farm does not take.
    std::os::unix::fs::symlink("/etc/passwd", rig.inbox().join("passwd.toml")).unwrap();
    std::os::unix::fs::symlink(&outside, rig.inbox().join("elsewhere")).unwrap();
    drop_files(&rig, &[(".hidden.png", &png_bytes()), ("notes.txt", b"hello")]);
    rig.wait_for("the folder job failed", 20.0, |r| r.records("failed").iter().any(|j| j.stem == "lamp"));
    let e = rig.error_of("lamp");
    assert!(e.reason.contains("img.png") && e.reason.contains("symbolic link"), "{e:?}");
    let r = rig.records("failed").into_iter().find(|r| r.stem == "lamp").unwrap();
    let kept = rig.root.join("failed").join(&r.id).join("inputs/img.png");
    assert!(
        fs::symlink_metadata(&kept).unwrap().file_type().is_symlink(),
        "the link is kept, not its target"
    );
    rig.wait_for("the linked toml refused", 20.0, |r| r.records("failed").iter().any(|j| j.stem == "passwd"));
    assert!(rig.error_of("passwd").reason.contains("symbolic link"), "{:?}", rig.error_of("passwd"));
    // Several rescans later (a new drop makes one), each ignored name was reported exactly once.
    drop_files(&rig, &[("other.txt", b"x")]);
    rig.wait_for("ignored names in status", 20.0, |r| {
        let s = r.status();
        let names: Vec<String> =
            s["ignored"].as_array().into_iter().flatten().map(|v| v.to_string()).collect();
        [".hidden.png", "notes.txt", "elsewhere", "other.txt"]
            .iter()
            .all(|n| names.iter().any(|l| l.contains(n)))
    });
    let log = rig.log();
    for n in [".hidden.png", "notes.txt", "elsewhere"] {
        let k = log.lines().filter(|l| l.contains("ignored") && l.contains(n)).count();
        assert_eq!(k, 1, "{n} reported once:\n{log}");
    }
}

#[test]
fn huge_inputs_are_refused_by_size_without_reading_them() {
    let rig = Rig::new(None, "", "");
    let d = rig.start();
    let stl = stl_bytes(&rig.stage());
    let sparse = |name: &str| {
        let p = rig.stage().join(name);
        fs::File::create(&p).unwrap().set_len(2 << 30).unwrap();
        fs::rename(&p, rig.inbox().join(name)).unwrap();
    };
    drop_files(&rig, &[("big.png", &png_bytes())]);
    sparse("big.stl");
    drop_files(&rig, &[("bigt.png", &png_bytes()), ("bigt.stl", &stl)]);
    sparse("bigt.toml");
    rig.wait_for("both refused", 15.0, |r| r.records("failed").len() == 2);
    let e = rig.error_of("big");
    assert!(e.reason.contains("big.stl") && e.reason.contains("max_surface_bytes"), "{e:?}");
    let e = rig.error_of("bigt");
    assert!(e.reason.contains("bigt.toml") && e.reason.contains("max_settings_bytes"), "{e:?}");
    let hwm = vm_hwm_mb(d.0.id());
    assert!(hwm < 400, "the daemon's peak memory was {hwm} MB: it read the files");
}

#[test]
fn an_idle_inbox_is_not_rescanned_busily() {
    use notify::{EventKind, RecursiveMode, Watcher};
    let rig = Rig::new(None, "pair_timeout_secs = 600\n", "");
    let _d = rig.start();
    // A few unpaired files waiting for their partners (the pair timeout is far away).
    let unpaired: Vec<(String, Vec<u8>)> = (0..5).map(|k| (format!("u{k}.png"), png_bytes())).collect();
    let files: Vec<(&str, &[u8])> = unpaired.iter().map(|(n, b)| (n.as_str(), b.as_slice())).collect();
    drop_files(&rig, &files);
    std::thread::sleep(Duration::from_millis(500)); // let the drop settle
    let (tx, rx) = std::sync::mpsc::channel();
    let mut w = notify::recommended_watcher(move |e: notify::Result<notify::Event>| {
        if let Ok(e) = e {
            let _ = tx.send(e);
        }
    })
    .unwrap();
    w.watch(&rig.inbox(), RecursiveMode::NonRecursive).unwrap();
    std::thread::sleep(Duration::from_secs(3));
    drop(w);
    let opens = rx
        .try_iter()
        .filter(|e| matches!(e.kind, EventKind::Access(notify::event::AccessKind::Open(_))))
        .filter(|e| e.paths.iter().any(|p| p == &rig.inbox()))
        .count();
    // The poll interval is 5 s: an idle inbox is read at most once in 3 s (plus one for slack).
    assert!(opens <= 2, "inbox opened {opens} times in 3 s");
}

#[test]
fn a_full_disk_fails_the_job_with_its_inputs_and_a_clear_hint() {
    let t = tempfile::tempdir().unwrap();
    let Some(fs_) = Tmpfs::mount(&t.path().join("spool"), "4m") else { return };
    let rig = Rig::new(Some(fs_.0.clone()), "", "min_free_mb = 0\n");
    let _d = rig.start();
    let (png, stl) = (png_bytes(), stl_bytes(&rig.stage()));
    fs::create_dir_all(rig.inbox()).unwrap();
    // Inputs written on the spool's disk first, then the disk filled: generation has no room.
    let staged = fs_.0.join("staged");
    fs::create_dir_all(&staged).unwrap();
    fs::write(staged.join("full.png"), &png).unwrap();
    fs::write(staged.join("full.stl"), &stl).unwrap();
    let _ballast = fs_.fill(48 << 10);
    fs::rename(staged.join("full.png"), rig.inbox().join("full.png")).unwrap();
    fs::rename(staged.join("full.stl"), rig.inbox().join("full.stl")).unwrap();
    rig.wait_for("the job failed", 30.0, |r| r.records("failed").len() == 1);
    let e = rig.error_of("full");
    assert!(e.hint.contains("no space left on"), "{e:?}");
    let r = &rig.records("failed")[0];
    let dir = rig.root.join("failed").join(&r.id);
    let mut left: Vec<String> =
        fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    left.sort();
    assert_eq!(left, ["error.json", "inputs", "print.log", "state.json"], "only inputs and the reasons stay");
    assert_eq!(fs::read(dir.join("inputs/full.stl")).unwrap(), stl, "inputs untouched");
    assert!(rig.records("work").is_empty());
}

#[test]
fn low_free_space_holds_jobs_back_until_space_is_freed() {
    let t = tempfile::tempdir().unwrap();
    let Some(fs_) = Tmpfs::mount(&t.path().join("spool"), "8m") else { return };
    let rig = Rig::new(Some(fs_.0.clone()), "", "min_free_mb = 2\n");
    let _d = rig.start();
    // Staged on the spool's own disk (a rename cannot cross filesystems), then the disk filled.
    let staged = fs_.0.join("staged");
    fs::create_dir_all(&staged).unwrap();
    fs::create_dir_all(rig.inbox()).unwrap();
    fs::write(staged.join("later.png"), png_bytes()).unwrap();
    fs::write(staged.join("later.stl"), stl_bytes(&rig.stage())).unwrap();
    let ballast = fs_.fill(1 << 20);
    for n in ["later.png", "later.stl"] {
        fs::rename(staged.join(n), rig.inbox().join(n)).unwrap();
    }
    rig.wait_for("claimed", 15.0, |r| !r.records("work").is_empty());
    rig.wait_for("a disk warning in status", 15.0, |r| {
        r.status()["disk"].as_str().is_some_and(|s| s.contains("min_free_mb"))
    });
    assert_eq!(rig.records("work")[0].state, JobState::Claimed, "not admitted while space is low");
    fs::remove_file(ballast).unwrap();
    rig.wait_for("sliced once space was freed", 60.0, |r| r.reached_queue("later"));
    assert!(rig.status()["disk"].is_null());
}

#[test]
fn a_second_daemon_refuses_the_spool_and_leaves_the_first_ones_socket() {
    let rig = Rig::new(None, "", "");
    let first = rig.start();
    let mut second = spawn_daemon(&rig.cfg, rig.t.path(), &rig.t.path().join("second.log"));
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = second.0.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(15), "the second daemon did not refuse to start");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(!status.success());
    let err = fs::read_to_string(rig.t.path().join("second.log")).unwrap();
    assert!(err.contains(&format!("pid {}", first.0.id())), "{err}");
    assert_eq!(rig.status()["pid"].as_u64(), Some(first.0.id() as u64), "the first one still answers");
}

#[test]
fn leftovers_of_a_kill_are_cleaned_and_errors_name_where_the_job_is() {
    let rig = Rig::new(None, "", "");
    // What a kill -9 mid-write leaves: a job in work/ with a half-written state temp file.
    let dir = rig.root.join("work/wreck-1-1");
    fs::create_dir_all(dir.join("inputs")).unwrap();
    fs::write(dir.join("inputs/wreck.png"), png_bytes()).unwrap();
    fs::write(dir.join("inputs/wreck.stl"), b"solid wreck\nendsolid wreck\n").unwrap();
    fs::write(dir.join(".state.json.99999.tmp"), b"{\"id\": \"wre").unwrap();
    let _d = rig.start();
    rig.wait_for("the wreck failed", 20.0, |r| r.records("failed").len() == 1);
    let out = rig.root.join("failed/wreck-1-1");
    let names: Vec<String> =
        fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert!(!names.iter().any(|n| n.ends_with(".tmp")), "{names:?}");
    let e = rig.error_of("wreck");
    assert!(e.reason.contains("failed/wreck-1-1/inputs/wreck.stl"), "{e:?}");
    assert!(!e.reason.contains("/work/") && !e.hint.contains("/work/"), "{e:?}");
    // The socket's mode is explicit, and a user outside its group is told which group may read it.
    let mode = fs::metadata(rig.socket()).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o660);
    fs::set_permissions(rig.t.path(), fs::Permissions::from_mode(0o755)).unwrap();
    let out = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", BIN, "status", "--socket"])
        .arg(rig.socket())
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("permission denied") && err.contains("group root"), "{err}");
}

#[test]
fn half_written_files_wait_however_long_the_writer_pauses() {
    let rig = Rig::new(None, "", "");
    let _d = rig.start();
    let stl = stl_bytes(&rig.stage());
    let png = png_bytes();
    fs::create_dir_all(rig.inbox()).unwrap();
    let taken =
        |r: &Rig| r.records("work").iter().chain(r.records("failed").iter()).any(|j| j.stem == "slow");
    // Each pause is 2.5 settle times long: stillness alone would take the file half written.
    // (Only a pause past the 3 s pair timeout, 6 times this one, would take it as it is.)
    let pause = Duration::from_millis(500);
    let mut img = fs::File::create(rig.inbox().join("slow.png")).unwrap();
    img.write_all(&png[..png.len() / 2]).unwrap();
    let mut f = fs::File::create(rig.inbox().join("slow.stl")).unwrap();
    let parts = [0, 84, 84 + 50 * 10, stl.len() - 50];
    for w in parts.windows(2) {
        f.write_all(&stl[w[0]..w[1]]).unwrap();
        std::thread::sleep(pause);
        assert!(!taken(&rig), "claimed while still being written");
    }
    img.write_all(&png[png.len() / 2..]).unwrap();
    std::thread::sleep(pause);
    assert!(!taken(&rig), "claimed before the surface was complete");
    f.write_all(&stl[stl.len() - 50..]).unwrap();
    drop(f);
    rig.wait_for("generated and sliced once complete", 30.0, |r| r.reached_queue("slow"));
}

#[test]
fn a_full_disk_while_slicing_names_the_file_being_written() {
    // The outputs' sizes, from the same pair on an ordinary disk.
    let probe = Rig::new(None, "", "");
    let (png, stl) = (png_bytes(), stl_bytes(&probe.stage()));
    let sizes = {
        let _d = probe.start();
        drop_files(&probe, &[("full.png", &png), ("full.stl", &stl)]);
        let goo = |r: &Rig| {
            r.records("work").iter().find_map(|j| {
                let d = r.root.join("work").join(&j.id);
                d.join("job.goo").exists().then_some(d)
            })
        };
        probe.wait_for("the probe sliced", 60.0, |r| goo(r).is_some());
        let dir = goo(&probe).unwrap();
        let size = |n: &str| fs::metadata(dir.join(n)).map_or(0, |m| m.len());
        (size("lampshade.stl") + size("preview.png") + size("generate.json"), size("job.goo"))
    };
    let (generated, goo) = sizes;
    assert!(goo > 200 << 10, "the probe's job.goo is only {goo} bytes: too small to fill the disk part way");
    let t = tempfile::tempdir().unwrap();
    let mb = (generated + goo) / (1 << 20) + 8;
    let Some(fs_) = Tmpfs::mount(&t.path().join("spool"), &format!("{mb}m")) else { return };
    let rig = Rig::new(Some(fs_.0.clone()), "", "min_free_mb = 0\n");
    let _d = rig.start();
    fs::create_dir_all(rig.inbox()).unwrap();
    let staged = fs_.0.join("staged");
    fs::create_dir_all(&staged).unwrap();
    fs::write(staged.join("full.png"), &png).unwrap();
    fs::write(staged.join("full.stl"), &stl).unwrap();
    // Room for what generation writes (and the records), not for the sliced file.
    let _ballast = fs_.fill(generated + goo / 2 + (256 << 10));
    fs::rename(staged.join("full.png"), rig.inbox().join("full.png")).unwrap();
    fs::rename(staged.join("full.stl"), rig.inbox().join("full.stl")).unwrap();
    rig.wait_for("the job failed", 60.0, |r| r.records("failed").len() == 1);
    let e = rig.error_of("full");
    assert!(e.reason.contains("job.goo"), "the slice stage ran out of room: {e:?}");
    assert!(!e.reason.contains(".part.part"), "{e:?}");
    assert_eq!(e.reason.matches("os error 28").count(), 1, "{e:?}");
    assert!(e.hint.contains("no space left on"), "{e:?}");
}

#[test]
fn config_and_token_errors_say_where_and_say_it_once() {
    let t = tempfile::tempdir().unwrap();
    let run = |cfg: &Path| {
        let out = Command::new(BIN).args(["daemon", "--config"]).arg(cfg).output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let missing = t.path().join("missing.toml");
    let err = run(&missing);
    assert!(err.contains("missing.toml") && err.matches("os error 2").count() == 1, "{err}");
    let spool = t.path().join("spool");
    let token = format!(
        "[spool]\nroot = {spool:?}\n[http]\nlisten = \"127.0.0.1:0\"\ntoken_file = {:?}\n",
        t.path().join("no-token")
    );
    fs::write(t.path().join("token.toml"), token).unwrap();
    let err = run(&t.path().join("token.toml"));
    assert!(err.contains("no-token") && err.matches("os error 2").count() == 1, "{err}");
    let text = format!(
        "[spool]\nroot = {spool:?}\n\n[[printer]]\nname = \"p0\"\nport = \"/dev/null\"\n\
         profile = \"no-such-printer\"\nmaterial = \"standard\"\n"
    );
    fs::write(t.path().join("profile.toml"), text).unwrap();
    let err = run(&t.path().join("profile.toml"));
    assert!(err.contains("profile.toml:7:11"), "line and column of the name: {err}");
    assert_eq!(err.matches("no-such-printer").count(), 1, "{err}");
}

/// Every path under `dir` (itself included) given to `uid`:`gid`.
fn chown_all(dir: &Path, uid: u32, gid: u32) {
    let (u, g) = (Some(nix::unistd::Uid::from_raw(uid)), Some(nix::unistd::Gid::from_raw(gid)));
    nix::unistd::fchownat(nix::fcntl::AT_FDCWD, dir, u, g, nix::fcntl::AtFlags::AT_SYMLINK_NOFOLLOW).unwrap();
    if fs::symlink_metadata(dir).unwrap().is_dir() {
        for e in fs::read_dir(dir).unwrap() {
            chown_all(&e.unwrap().path(), uid, gid);
        }
    }
}

/// Puts a folder's mode back when the test ends, so its temp dir can be removed.
struct ModeBack(PathBuf);
impl Drop for ModeBack {
    fn drop(&mut self) {
        let _ = fs::set_permissions(&self.0, fs::Permissions::from_mode(0o755));
    }
}

#[test]
fn an_unreadable_job_folder_is_reported_and_failed_once_it_can_be_moved() {
    let rig = Rig::new(None, "pair_timeout_secs = 2.0\n", "");
    // Root reads a folder of mode 000 anyway: run the daemon as `nobody`, on a spool it owns.
    let nobody = nix::unistd::getuid().is_root().then_some(65534u32);
    fs::create_dir_all(rig.inbox()).unwrap();
    let (png, stl) = (png_bytes(), stl_bytes(&rig.stage()));
    let mut back = Vec::new();
    for name in ["locked", "wonly"] {
        let dir = rig.stage().join(name);
        fs::create_dir_all(&dir).unwrap();
        fs::write(dir.join("img.png"), &png).unwrap();
        fs::write(dir.join("shade.stl"), &stl).unwrap();
        back.push(ModeBack(rig.inbox().join(name)));
    }
    if let Some(uid) = nobody {
        fs::set_permissions(rig.t.path(), fs::Permissions::from_mode(0o755)).unwrap();
        chown_all(rig.t.path(), uid, uid);
    }
    // Moved in complete, then closed to the daemon: "locked" cannot be read nor moved (renaming a
    // folder to another parent writes its `..`), "wonly" cannot be read but can be moved.
    for (name, mode) in [("locked", 0o000), ("wonly", 0o300)] {
        fs::rename(rig.stage().join(name), rig.inbox().join(name)).unwrap();
        fs::set_permissions(rig.inbox().join(name), fs::Permissions::from_mode(mode)).unwrap();
    }
    let _d = rig.start_with(|c| {
        if let Some(uid) = nobody {
            use std::os::unix::process::CommandExt;
            c.uid(uid).gid(uid);
        }
    });
    // READY=1 may come just before the status socket is bound: wait for it first.
    rig.wait_for("the status socket", 10.0, |r| r.socket().exists());
    let listed = |r: &Rig, name: &str| -> Option<String> {
        r.status()["ignored"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|v| v.as_str())
            .find(|l| l.starts_with(&format!("{name}/")))
            .map(str::to_string)
    };
    rig.wait_for("the unreadable folders listed as ignored", 10.0, |r| {
        listed(r, "locked").is_some() || r.records("failed").iter().any(|j| j.stem == "wonly")
    });
    rig.wait_for("the movable one failed", 20.0, |r| r.records("failed").iter().any(|j| j.stem == "wonly"));
    let e = rig.error_of("wonly");
    assert!(e.reason.contains("wonly/") && e.reason.contains("cannot be read"), "{e:?}");
    assert!(!rig.inbox().join("wonly").exists());
    // Several pair timeouts later, the other one is still there and still reported, logged once.
    std::thread::sleep(Duration::from_secs(6));
    let why = listed(&rig, "locked").expect("locked/ in the status's ignored list");
    assert!(why.contains("cannot be read") && why.contains("permission denied"), "{why}");
    assert!(why.contains("cannot be moved to failed/"), "{why}");
    assert!(rig.inbox().join("locked").exists());
    let log = rig.log();
    assert_eq!(log.lines().filter(|l| l.contains("locked/")).count(), 1, "logged once:\n{log}");
    // Nothing half-claimed is left behind in work/.
    let work: Vec<_> = fs::read_dir(rig.root.join("work")).unwrap().map(|e| e.unwrap().path()).collect();
    assert!(work.is_empty(), "{work:?}\n{log}");
    drop(back);
}

#[test]
fn the_daemon_raises_its_open_file_limit_to_the_hard_one() {
    let rig = Rig::new(None, "", "");
    let d = rig.start_with(|c| common::farm::limit_open_files(c, 1024, 4096));
    assert_eq!(common::farm::open_files_limit(d.0.id()), (4096, 4096));
}
