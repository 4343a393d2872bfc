//! A daemon on its own spool with mock printers as separate processes (so they outlive a `kill -9`
//! of the daemon), a fake NOTIFY_SOCKET and the journal checks the farm tests share.

use super::BIN;
use lampshade::farm::spool::{read_records, JobRecord};
use std::fs;
use std::io::Write;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

/// A child process killed when dropped.
pub struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Run `lampshade daemon --config CFG`, its NOTIFY_SOCKET `notify.sock` in `dir`, stderr to `log`.
pub fn spawn_daemon(cfg: &Path, dir: &Path, log: &Path) -> Proc {
    spawn_daemon_with(cfg, dir, log, |_| {})
}

/// [`spawn_daemon`], with `prepare` given the command first (a descriptor limit, another user).
pub fn spawn_daemon_with(cfg: &Path, dir: &Path, log: &Path, prepare: impl FnOnce(&mut Command)) -> Proc {
    let mut cmd = Command::new(BIN);
    cmd.args(["daemon", "--config"])
        .arg(cfg)
        .env("NOTIFY_SOCKET", dir.join("notify.sock"))
        .env("RUST_LOG", "info")
        .stderr(fs::File::create(log).unwrap());
    prepare(&mut cmd);
    // Wrapped in `Proc` at once: its Drop kills and waits, also when an assert fails.
    Proc(cmd.spawn().unwrap())
}

/// Give the child `soft` and `hard` as its open-file limits, set between fork and exec.
pub fn limit_open_files(cmd: &mut Command, soft: u64, hard: u64) {
    use std::os::unix::process::CommandExt;
    let set = move || {
        nix::sys::resource::setrlimit(nix::sys::resource::Resource::RLIMIT_NOFILE, soft, hard)
            .map_err(std::io::Error::from)
    };
    // SAFETY: setrlimit is async-signal-safe and the closure allocates nothing.
    unsafe { cmd.pre_exec(set) };
}

/// Raise this process's soft open-file limit to its hard one (tests that hold many sockets).
pub fn raise_own_open_files() {
    use nix::sys::resource::{getrlimit, setrlimit, Resource};
    let (_, hard) = getrlimit(Resource::RLIMIT_NOFILE).unwrap();
    setrlimit(Resource::RLIMIT_NOFILE, hard, hard).unwrap();
}

/// The open-file limits (soft, hard) of process `pid`, from `/proc/PID/limits`.
pub fn open_files_limit(pid: u32) -> (u64, u64) {
    let text = fs::read_to_string(format!("/proc/{pid}/limits")).unwrap();
    let line = text.lines().find(|l| l.starts_with("Max open files")).unwrap();
    let v: Vec<u64> = line.split_whitespace().filter_map(|w| w.parse().ok()).collect();
    (v[0], v[1])
}

/// How many descriptors process `pid` has open.
pub fn open_files(pid: u32) -> usize {
    fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count())
}

/// Wait (15 s at most) for a daemon's READY=1 on `notify`; the panic shows `log`.
pub fn wait_ready(notify: &UnixDatagram, log: &Path) {
    let t0 = Instant::now();
    let mut buf = [0u8; 4096];
    loop {
        if let Ok(n) = notify.recv(&mut buf) {
            if String::from_utf8_lossy(&buf[..n]).contains("READY=1") {
                return;
            }
        }
        let so_far = fs::read_to_string(log).unwrap_or_default();
        assert!(t0.elapsed() < Duration::from_secs(15), "daemon never sent READY=1: {so_far}");
    }
}

/// `kill -9` a process and reap it.
pub fn kill9(p: &mut Proc) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(p.0.id() as i32), nix::sys::signal::Signal::SIGKILL)
        .unwrap();
    let _ = p.0.wait();
}

/// What a farm rig is made of.
pub struct FarmOptions<'a> {
    /// Mock printers (generic-4k lampshade protocol), named p0, p1, ….
    pub printers: usize,
    /// `--faults` for every mock printer.
    pub faults: &'a str,
    /// The mocks' clock speed-up.
    pub time_scale: f64,
    /// Where the spool lives (default: `spool/` in the rig's temp dir).
    pub root: Option<PathBuf>,
    /// Generation workers.
    pub workers: usize,
    /// Lines added to the `[limits]` table.
    pub limits: &'a str,
}

impl Default for FarmOptions<'_> {
    fn default() -> Self {
        FarmOptions { printers: 1, faults: "", time_scale: 0.01, root: None, workers: 2, limits: "" }
    }
}

/// A spool, its config and its mock printers.
pub struct FarmRig {
    /// Holds everything but a custom spool root.
    pub t: tempfile::TempDir,
    /// The spool.
    pub root: PathBuf,
    /// The config file.
    pub cfg: PathBuf,
    /// Each mock printer and its journal.
    pub mocks: Vec<(Proc, PathBuf)>,
    notify: UnixDatagram,
}

/// One journal line: (printer, job, index, z, exposure, crc).
pub type JournalLine = (usize, String, u32, f64, f64, u32);

impl FarmRig {
    /// Start the mock printers and write a config naming them.
    pub fn new(o: FarmOptions) -> FarmRig {
        let t = tempfile::tempdir().unwrap();
        let root = o.root.unwrap_or_else(|| t.path().join("spool"));
        let mut cfg = format!(
            "stop_timeout_secs = 10\non_printer_failure = \"fail\"\n\
             [spool]\nroot = {root:?}\nsettle_secs = 0.3\npair_timeout_secs = 2.0\npoll_interval_secs = 0.5\n\
             [generate]\ntmin = 0.8\ntmax = 2.0\ncurve = \"linear\"\ntransmission_per_mm = 0.5\nspacing_mm = 1.0\n\
             [limits]\nworkers = {}\n{}\n[status]\nfile = {:?}\nsocket = {:?}\n\
             [materials.fast]\nbase = \"standard\"\nlayer_height_mm = 0.1\nbottom_layers = 1\ntransition_layers = 0\n",
            o.workers,
            o.limits,
            t.path().join("status.json"),
            t.path().join("status.sock"),
        );
        let mut mocks = Vec::new();
        for k in 0..o.printers {
            let link = t.path().join(format!("printer{k}"));
            let journal = t.path().join(format!("journal{k}.jsonl"));
            let mut cmd = Command::new(BIN);
            cmd.args(["mock-printer", "--printer", "generic-4k", "--time-scale", &o.time_scale.to_string()]);
            if !o.faults.is_empty() {
                cmd.args(["--faults", o.faults]);
            }
            // Its log beside the journal: a failing farm test shows what each printer said.
            let log = fs::File::create(t.path().join(format!("mock{k}.log"))).unwrap();
            let child = cmd.arg("--link").arg(&link).arg("--journal").arg(&journal).stderr(log);
            let child = Proc(child.spawn().unwrap());
            let t0 = Instant::now();
            while !link.exists() {
                assert!(t0.elapsed() < Duration::from_secs(10), "mock printer {k} did not start");
                std::thread::sleep(Duration::from_millis(20));
            }
            cfg += &format!(
                "[[printer]]\nname = \"p{k}\"\nport = {link:?}\nprofile = \"generic-4k\"\nmaterial = \"fast\"\n"
            );
            mocks.push((child, journal));
        }
        let cfg_path = t.path().join("lampshade.toml");
        fs::write(&cfg_path, cfg).unwrap();
        let notify = UnixDatagram::bind(t.path().join("notify.sock")).unwrap();
        notify.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
        // Beside the inbox, on its filesystem: pairs are renamed in complete.
        fs::create_dir_all(root.join("staging")).unwrap();
        FarmRig { t, root, cfg: cfg_path, mocks, notify }
    }

    /// The daemon's log (stderr), rewritten at each start.
    pub fn log_path(&self) -> PathBuf {
        self.t.path().join("daemon.log")
    }

    /// What the daemon logged since its last start.
    pub fn log(&self) -> String {
        fs::read_to_string(self.log_path()).unwrap_or_default()
    }

    /// What the daemon logged before its last start (each earlier run in turn), and what each mock
    /// printer logged: for a failing test's message.
    pub fn earlier_logs(&self) -> String {
        let mut out = fs::read_to_string(self.t.path().join("daemon.earlier.log")).unwrap_or_default();
        for k in 0..self.mocks.len() {
            let m = fs::read_to_string(self.t.path().join(format!("mock{k}.log"))).unwrap_or_default();
            out += &format!("--- mock printer p{k}:\n{m}");
        }
        out
    }

    /// Start the daemon and wait for READY=1.
    pub fn start(&self) -> Proc {
        self.start_with(|_| {})
    }

    /// [`FarmRig::start`], with `prepare` given the daemon's command first.
    pub fn start_with(&self, prepare: impl FnOnce(&mut Command)) -> Proc {
        // The log is rewritten at each start: keep what the last run said.
        if let Ok(old) = fs::read(self.log_path()) {
            let mut f = fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(self.t.path().join("daemon.earlier.log"))
                .unwrap();
            f.write_all(&old).unwrap();
            f.write_all(b"--- (restarted)\n").unwrap();
        }
        let d = spawn_daemon_with(&self.cfg, self.t.path(), &self.log_path(), prepare);
        wait_ready(&self.notify, &self.log_path());
        d
    }

    /// Write a pair outside the inbox, then move it in (complete at once); `broken` writes a
    /// truncated STL.
    pub fn drop_pair(&self, stem: &str, height_mm: f64, broken: bool) {
        let stage = self.root.join("staging");
        let stl = stage.join(format!("{stem}.stl"));
        if broken {
            fs::write(&stl, b"solid broken\nfacet normal 0 0 1\nouter loop\nvertex 0 0").unwrap();
        } else {
            let shade = lampshade::mesh::shapes::cylinder(15.0, height_mm, 32, 4);
            lampshade::mesh::io::write_stl(&stl, &shade).unwrap();
        }
        let png = stage.join(format!("{stem}.png"));
        image::GrayImage::from_fn(40, 30, |x, y| image::Luma([((x * 6 + y * 2) % 256) as u8]))
            .save(&png)
            .unwrap();
        let inbox = self.root.join("inbox");
        fs::create_dir_all(&inbox).unwrap();
        fs::rename(&png, inbox.join(format!("{stem}.png"))).unwrap();
        fs::rename(&stl, inbox.join(format!("{stem}.stl"))).unwrap();
    }

    /// Job records in `work`, `done` or `failed`.
    pub fn records(&self, sub: &str) -> Vec<JobRecord> {
        read_records(&self.root.join(sub))
    }

    /// The status file the daemon writes (`Null` before the first).
    pub fn status(&self) -> serde_json::Value {
        fs::read(self.t.path().join("status.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or(serde_json::Value::Null)
    }

    /// Poll `cond` every 50 ms; after `secs` panic with the spool and the log.
    pub fn wait_for(&self, what: &str, secs: f64, cond: impl Fn(&FarmRig) -> bool) {
        let t0 = Instant::now();
        while !cond(self) {
            if t0.elapsed().as_secs_f64() > secs {
                panic!(
                    "timed out waiting for {what}\nwork: {:#?}\nfailed: {:#?}\nstatus: {}\nlog:\n{}",
                    self.records("work"),
                    self.records("failed"),
                    self.status(),
                    self.log()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Run `lampshade ARGS --config CFG` (the operator's commands).
    pub fn job(&self, args: &[&str]) -> Output {
        Command::new(BIN).args(args).arg("--config").arg(&self.cfg).output().unwrap()
    }

    /// Every journal line of every mock printer.
    pub fn journal(&self) -> Vec<JournalLine> {
        let mut v = Vec::new();
        for (k, (_, path)) in self.mocks.iter().enumerate() {
            for line in fs::read_to_string(path).unwrap_or_default().lines() {
                let j: serde_json::Value = serde_json::from_str(line).unwrap();
                v.push((
                    k,
                    j["job"].as_str().unwrap().to_string(),
                    j["index"].as_u64().unwrap() as u32,
                    j["z"].as_f64().unwrap(),
                    j["exposure"].as_f64().unwrap(),
                    j["crc"].as_u64().unwrap() as u32,
                ));
            }
        }
        v
    }

    /// Layer indices the printers executed for job `id`, in order.
    pub fn printed(&self, id: &str) -> Vec<u32> {
        self.journal().into_iter().filter(|j| j.1.starts_with(id)).map(|j| j.2).collect()
    }

    /// Check a done job's journal against its sliced file, layer for layer, exactly once each.
    pub fn assert_printed_once(&self, r: &JobRecord) {
        let file = self.root.join("done").join(&r.id).join(r.job_file_name());
        assert_journal_matches(&self.journal(), &file, &r.id);
    }
}

/// The journal lines of job `id` are the layers of the job file `goo` (any format), in order, each
/// exactly once.
pub fn assert_journal_matches(journal: &[JournalLine], goo: &Path, id: &str) {
    let mut src = lampshade::slice::format::open(goo).unwrap();
    let mine: Vec<_> = journal.iter().filter(|j| j.1.starts_with(id)).collect();
    let indices: Vec<u32> = mine.iter().map(|j| j.2).collect();
    assert_eq!(indices, (0..src.layer_count()).collect::<Vec<_>>(), "{id}: each layer once, in order");
    for (j, k) in mine.iter().zip(0..) {
        let l = src.layer(k).unwrap();
        assert!((j.3 - l.z_mm as f64).abs() < 1e-4, "{id}: z of layer {k}");
        assert!((j.4 - l.exposure_s as f64).abs() < 1e-4, "{id}: exposure of layer {k}");
        assert_eq!(j.5, crc32fast::hash(&l.mask), "{id}: mask of layer {k}");
    }
}

/// A small tmpfs for the spool, unmounted on drop; `None` (with the reason printed) where mounting
/// is not allowed.
pub struct Tmpfs(pub PathBuf);
impl Tmpfs {
    pub fn mount(at: &Path, size: &str) -> Option<Tmpfs> {
        fs::create_dir_all(at).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output()
            .ok()?;
        if !out.status.success() {
            eprintln!("skipped: cannot mount a tmpfs here: {}", String::from_utf8_lossy(&out.stderr));
            return None;
        }
        Some(Tmpfs(at.to_owned()))
    }
    /// Bytes free on it.
    pub fn free_bytes(&self) -> u64 {
        let s = nix::sys::statvfs::statvfs(&self.0).unwrap();
        s.blocks_available() as u64 * s.fragment_size() as u64
    }
    /// Fill the filesystem until `leave` bytes are free.
    pub fn fill(&self, leave: u64) -> PathBuf {
        let p = self.0.join("ballast");
        let n = self.free_bytes().saturating_sub(leave);
        let mut f = fs::File::create(&p).unwrap();
        let chunk = vec![1u8; 1 << 16];
        let mut left = n;
        while left > 0 {
            let k = left.min(chunk.len() as u64) as usize;
            if f.write_all(&chunk[..k]).is_err() {
                break;
            }
            left -= k as u64;
        }
        p
    }
}
impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// A job as the daemon leaves it once sliced and queued: `<root>/work/<id>/` with the user's
/// `ring.png` / `ring.stl` (their content does not matter once sliced), `job.goo` copied from `goo`
/// and a `queued` record for `profile`, material `standard`, `layers` layers.
pub fn queue_sliced_job(root: &Path, id: &str, goo: &Path, profile: &str, layers: u32) {
    use lampshade::farm::config::{CurveName, ResolvedJob};
    use lampshade::farm::spool::{Inputs, JobState};
    let job_dir = root.join("work").join(id);
    fs::create_dir_all(job_dir.join("inputs")).unwrap();
    // The spool keeps the job file under its format's extension, as the farm slices it.
    let name = format!("job.{}", goo.extension().and_then(|e| e.to_str()).unwrap_or("goo"));
    fs::copy(goo, job_dir.join(&name)).unwrap();
    fs::write(job_dir.join("inputs/ring.png"), b"png").unwrap();
    fs::write(job_dir.join("inputs/ring.stl"), b"stl").unwrap();
    let record = JobRecord {
        id: id.into(),
        stem: "ring".into(),
        state: JobState::Queued,
        inputs: Inputs { image: Some("ring.png".into()), surface: Some("ring.stl".into()), settings: None },
        settings: Some(ResolvedJob {
            tmin: 0.8,
            tmax: 2.0,
            curve: CurveName::Linear,
            transmission_per_mm: 0.5,
            spacing_mm: Some(1.0),
            min_spacing_mm: 0.2,
            flatten: Default::default(),
            fitting: None,
            brim: None,
            image: Default::default(),
            printer: None,
            material: None,
            copies: 1,
        }),
        profile: Some(profile.into()),
        material: Some("standard".into()),
        job_file: Some(name),
        layers: Some(layers),
        printer: None,
        last_finished_layer: None,
        copies_done: 0,
        attempts: 0,
        error: None,
        history: Vec::new(),
    };
    fs::write(job_dir.join("state.json"), serde_json::to_vec_pretty(&record).unwrap()).unwrap();
}

/// Poll `cond` every 50 ms until it gives a value; after `secs` panic naming `what`, with `log`.
pub fn wait_until<T>(secs: f64, what: &str, log: &Path, mut cond: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = cond() {
            return v;
        }
        assert!(
            t0.elapsed().as_secs_f64() < secs,
            "timed out waiting for {what}\n{}",
            fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The notes of a record's history, one string (for asserting what it says).
pub fn history_notes(r: &JobRecord) -> String {
    r.history.iter().map(|t| format!("{:?}: {}\n", t.state, t.note)).collect()
}
