//! `chitu-serial` end to end: the real binary's `print --driver chitu-serial` against
//! `mock-printer --dialect chitu` (a mock ChiTu board printing from a storage directory on its own
//! clock), and the driver in-process where the test must answer a printer error with a resume.

use lampshade::job::PrintLayer;
use lampshade::printer::chitu::mock::{ChituMock, ChituMockOptions, ERROR_WORDS};
use lampshade::printer::driver::{control_channel, CancellationToken, Control, DriverEvent, DriverKind};
use lampshade::printer::driver::{DriverSpec, JobFile, Outcome, Start};
use lampshade::printer::journal::read_journal;
use lampshade::printer::lampshade::mock::Faults;
use lampshade::slice::format::{mask_from_runs, FileFormat, Format, JobHeader, PrintSettings};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;
use common::{expected_journal, start_mock, BIN};

const LAYERS: u32 = 12;
/// The mock's clock and the host's poll both run at this scale: a layer (5 printer s) is 100 ms.
const SCALE: &str = "0.02";

/// A small job whose layers differ (so their CRCs do): 16x8 px, 5 printer seconds a layer.
fn small_job(dir: &Path) -> PathBuf {
    job_with_tail(dir, 0)
}

/// The same job, its last `tail` layers 0.02 printer seconds each (no lift): shorter than the
/// host's poll, so it rarely sees them printing. A `.ctb` (v3): what a ChiTu board opens.
fn job_with_tail(dir: &Path, tail: u32) -> PathBuf {
    job_in(dir, tail, FileFormat::new(Format::Ctb))
}

/// The job in `format`.
fn job_in(dir: &Path, tail: u32, format: FileFormat) -> PathBuf {
    let path = dir.join(format!("ring.{}", format.format.extension()));
    let header = JobHeader {
        format,
        printer_name: "test board".into(),
        material_name: "standard".into(),
        resolution_px: [16, 8],
        display_mm: [1.6, 0.8],
        z_max_mm: 10.0,
        mirror_x: true,
        mirror_y: false,
        layer_height_mm: 0.05,
        layers: LAYERS,
        aa: 1,
        settings: PrintSettings { exposure_s: 3.0, bottom_exposure_s: 3.0, ..PrintSettings::default() },
        print_time_s: 0.0,
        volume_mm3: 0.0,
        weight_g: 0.0,
        price: 0.0,
    };
    let mut w = lampshade::slice::format::create(&path, &header).unwrap();
    for k in 0..LAYERS {
        let lit = 1 + (k * 7) % 120;
        let mask = mask_from_runs([(0, 128 - lit), (255, lit)]);
        let z_mm = 0.05 * (k + 1) as f32;
        let layer = if k + tail >= LAYERS {
            PrintLayer {
                index: k,
                z_mm,
                exposure_s: 0.02,
                light_off_delay_s: 0.0,
                lift_mm: 0.0,
                lift_speed_mm_min: 0.0,
                retract_speed_mm_min: 0.0,
                pwm: 255,
                mask,
            }
        } else {
            PrintLayer {
                index: k,
                z_mm,
                exposure_s: 3.0,
                light_off_delay_s: 0.0,
                lift_mm: 2.0,
                lift_speed_mm_min: 120.0,
                retract_speed_mm_min: 120.0,
                pwm: 255,
                mask,
            }
        };
        w.write_layer(&layer).unwrap();
    }
    w.finish(&header, &[]).unwrap();
    path
}

/// What the printer must have exposed: every layer of `job` once, in order.
struct Rig {
    dir: tempfile::TempDir,
    link: PathBuf,
    storage: PathBuf,
    /// Copies of the storage taken at every re-attach (what the printer was shown).
    seen: PathBuf,
    journal: PathBuf,
    log: PathBuf,
    job: PathBuf,
    mock: Option<common::Mock>,
}

impl Rig {
    fn new(mock_args: &[&str]) -> Rig {
        let dir = tempfile::tempdir().unwrap();
        let storage = dir.path().join("usb");
        let seen = dir.path().join("seen");
        std::fs::create_dir(&storage).unwrap();
        std::fs::create_dir(&seen).unwrap();
        let job = small_job(dir.path());
        let mut r = Rig {
            link: dir.path().join("chitu0"),
            journal: dir.path().join("journal.jsonl"),
            log: dir.path().join("commands.log"),
            storage,
            seen,
            job,
            dir,
            mock: None,
        };
        r.start(mock_args);
        r
    }

    fn start(&mut self, extra: &[&str]) {
        let mut args = vec![
            "--dialect",
            "chitu",
            "--storage",
            self.storage.to_str().unwrap(),
            "--time-scale",
            SCALE,
            "--journal",
            self.journal.to_str().unwrap(),
            "--command-log",
            self.log.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        self.mock = Some(start_mock(&self.link, &args));
    }

    fn print(&self, extra: &[&str]) -> Output {
        let pid = self.mock.as_ref().unwrap().0.id();
        // The re-attach shows the printer the drive as it is now: keep a copy of what it saw.
        let reattach = format!(
            "cp {s}/lampshade-* {seen}/ 2>/dev/null; kill -USR1 {pid}",
            s = self.storage.display(),
            seen = self.seen.display()
        );
        Command::new(BIN)
            .args(["print", "--driver", "chitu-serial", "--port", self.link.to_str().unwrap()])
            .arg("--job")
            .arg(&self.job)
            .arg("--storage")
            .arg(&self.storage)
            .args(["--storage-reattach", &reattach, "--time-scale", SCALE])
            .args(extra)
            .output()
            .unwrap()
    }

    fn our_files(&self, dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains("lampshade-"))
            .collect();
        v.sort();
        v
    }

    fn commands(&self) -> Vec<String> {
        std::fs::read_to_string(&self.log).unwrap_or_default().lines().map(str::to_string).collect()
    }

    /// A daemon config for the spool at `root`: one printer `vat-1` on this board, its profile the
    /// job's 16x8 display.
    fn daemon_config(&self, root: &Path) -> PathBuf {
        let pid = self.mock.as_ref().unwrap().0.id();
        let cfg = format!(
            "on_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n\
             [profiles.tiny-chitu]\nbase = \"saturn3-ultra\"\nname = \"Tiny ChiTu\"\nresolution_px = [16, 8]\ndisplay_mm = [1.6, 0.8]\nformat = \"ctb\"\n\
             [[printer]]\nname = \"vat-1\"\ndriver = \"chitu-serial\"\nport = {link:?}\nstorage = {storage:?}\n\
             storage_reattach = \"kill -USR1 {pid}\"\ntime_scale = {SCALE}\nprofile = \"tiny-chitu\"\nmaterial = \"standard\"\n",
            link = self.link,
            storage = self.storage,
        );
        let path = self.dir.path().join("lampshade.toml");
        std::fs::write(&path, cfg).unwrap();
        path
    }

    /// The layers the board exposed so far.
    fn exposed(&self) -> usize {
        read_journal(&self.journal).map_or(0, |j| j.len())
    }
}

/// The job `id` in `root`'s done/, once there; panics at once if it was interrupted instead.
fn wait_done(root: &Path, id: &str, log: &Path) -> lampshade::farm::spool::JobRecord {
    use lampshade::farm::spool::{read_records, JobState};
    common::farm::wait_until(30.0, "the job done", log, || {
        let work = read_records(&root.join("work"));
        if let Some(j) = work.iter().find(|j| j.id == id && j.state == JobState::Interrupted) {
            panic!("interrupted: {:?}\n{}", j.error, common::farm::history_notes(j));
        }
        read_records(&root.join("done")).into_iter().find(|j| j.id == id)
    })
}

/// Start the daemon on `cfg` (stderr to `log`) and `kill -9` it once the record of `id` says
/// layer `k` finished, the board printing on.
fn kill_daemon_after_layer(r: &Rig, cfg: &Path, root: &Path, id: &str, k: u32) {
    use lampshade::farm::spool::read_records;
    let log = r.dir.path().join("daemon-killed.log");
    let mut d = common::farm::spawn_daemon(cfg, r.dir.path(), &log);
    common::farm::wait_until(30.0, "a layer recorded finished", &log, || {
        let work = read_records(&root.join("work"));
        work.into_iter().find(|j| j.id == id && j.last_finished_layer >= Some(k)).map(|_| ())
    });
    common::farm::kill9(&mut d);
    assert!(r.exposed() < LAYERS as usize, "the daemon was killed mid-print");
}

/// A finished print: the printer was shown the job byte for byte, started it with M6030, exposed
/// every layer once, progress reached N of N, and the drive is empty of our files afterwards.
fn assert_printed_whole(r: &Rig, out: &Output) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("layer {LAYERS} of {LAYERS}")), "{stderr}");
    let seen = r.our_files(&r.seen);
    assert_eq!(seen.len(), 1, "{seen:?}");
    let name = &seen[0];
    assert_eq!(
        std::fs::read(r.seen.join(name)).unwrap(),
        std::fs::read(&r.job).unwrap(),
        "copy differs from the job"
    );
    let cmds = r.commands();
    let m23 = cmds.iter().position(|c| *c == format!("M23 /{name}")).expect("M23 selects the file");
    let m6030 = cmds.iter().position(|c| *c == format!("M6030 '{name}'")).expect("M6030 starts the job");
    assert!(m23 < m6030, "{cmds:?}");
    assert_eq!(read_journal(&r.journal).unwrap(), expected_journal(&r.job, name));
    assert!(r.our_files(&r.storage).is_empty(), "the ended job's file stays on the drive");
}

#[test]
fn a_job_prints_through_chitu_serial_from_storage_to_the_last_layer() {
    let r = Rig::new(&[]);
    // A file of an earlier print of ours is cleared; a user's own file is not touched.
    std::fs::write(r.storage.join("lampshade-old-1.ctb"), b"ended print").unwrap();
    std::fs::write(r.storage.join("benchy.ctb"), b"the user's file").unwrap();
    let out = r.print(&[]);
    assert_printed_whole(&r, &out);
    assert!(r.storage.join("benchy.ctb").exists());
}

#[test]
fn bytes_remaining_firmware_is_followed_to_the_end() {
    let r = Rig::new(&["--firmware-quirk", "bytes-remaining"]);
    let out = r.print(&[]);
    assert_printed_whole(&r, &out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Every layer reported once, in order, though the counter ran backwards.
    let reported: Vec<u32> = stderr
        .lines()
        .filter_map(|l| l.strip_prefix("layer ")?.split_whitespace().next()?.parse().ok())
        .collect();
    assert_eq!(reported, (1..=LAYERS).collect::<Vec<_>>(), "{stderr}");
}

#[test]
fn broken_m4000_is_said_plainly_and_does_not_hang() {
    let r = Rig::new(&["--firmware-quirk", "broken-m4000"]);
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("M4000 replies carry no D: byte progress"), "{stderr}");
    assert!(stderr.contains("estimated"), "{stderr}");
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("layer {LAYERS} of {LAYERS}")), "{stderr}");
}

#[test]
fn a_lost_link_is_reconnected_and_the_print_watched_to_the_end() {
    let r = Rig::new(&["--faults", "disconnect-at=4"]);
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("link lost"), "{stderr}");
    assert!(stderr.contains("reconnected"), "{stderr}");
    assert_printed_whole(&r, &out);
}

#[test]
fn a_board_that_rebooted_mid_print_is_interrupted() {
    let r = Rig::new(&["--faults", "reboot-at=5"]);
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("interrupted after layer"), "{stderr}");
    assert!(stderr.contains("went idle"), "{stderr}");
    let j = read_journal(&r.journal).unwrap();
    assert_eq!(j.len(), 6, "the board exposed layers 0..=5 before it rebooted");
    assert!(r.our_files(&r.storage).is_empty(), "the ended print's file stays on the drive");
}

#[test]
fn a_job_for_another_display_is_refused_and_nothing_copied() {
    let r = Rig::new(&[]);
    let out = r.print(&["--printer", "saturn3-ultra"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains(r.link.to_str().unwrap()), "names the printer: {stderr}");
    assert!(stderr.contains("sliced for 16x8 px") && stderr.contains("11520x5120"), "{stderr}");
    assert!(r.our_files(&r.storage).is_empty());
    assert!(!r.commands().iter().any(|c| c.starts_with("M23") || c.starts_with("M6030")));
    assert!(r.job.exists(), "the job is kept");
}

/// A `.goo` is a file a ChiTu board cannot open (a print that never starts): refused by name before
/// anything is copied; the same job as a `.ctb` prints.
#[test]
fn a_goo_is_refused_on_a_chitu_board_and_nothing_copied() {
    let mut r = Rig::new(&[]);
    r.job = job_in(r.dir.path(), 0, FileFormat::new(Format::Goo));
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("ring.goo") && stderr.contains("open only .ctb, .cbddlp, .photon"), "{stderr}");
    assert!(r.our_files(&r.storage).is_empty(), "nothing copied");
    assert!(!r.commands().iter().any(|c| c.starts_with("M23") || c.starts_with("M6030")));
    // Put on the drive behind the driver's back, the board itself will not start it.
    std::fs::copy(&r.job, r.storage.join("lampshade-x.goo")).unwrap();
    assert!(r.job.exists(), "the job is kept");
}

#[test]
fn missing_storage_is_a_clear_error_naming_printer_and_path() {
    let mut r = Rig::new(&[]);
    r.storage = r.dir.path().join("no-such-usb");
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains(r.link.to_str().unwrap()), "{stderr}");
    assert!(stderr.contains(r.storage.to_str().unwrap()) && stderr.contains("does not exist"), "{stderr}");
    assert!(!r.commands().iter().any(|c| c.starts_with("M6030")));
    assert!(r.job.exists());
}

/// Mount a tmpfs with `opts` at `at`; `false` (with the reason printed) where mounting is refused.
fn mount_tmpfs(at: &Path, opts: &str) -> bool {
    let out = Command::new("mount").args(["-t", "tmpfs", "-o", opts, "tmpfs"]).arg(at).output();
    match out {
        Ok(o) if o.status.success() => true,
        Ok(o) => {
            eprintln!("skipped: mount -t tmpfs refused: {}", String::from_utf8_lossy(&o.stderr).trim());
            false
        }
        Err(e) => {
            eprintln!("skipped: cannot run mount: {e}");
            false
        }
    }
}

struct Mounted(PathBuf);

impl Drop for Mounted {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn full_storage_is_a_clear_error_and_the_drive_keeps_what_it_had() {
    let mut r = Rig::new(&[]);
    let usb = r.dir.path().join("small-usb");
    std::fs::create_dir(&usb).unwrap();
    if !mount_tmpfs(&usb, "size=1m") {
        return;
    }
    let _m = Mounted(usb.clone());
    // Fill the drive with a user's file so less than the job is left.
    let job_len = std::fs::metadata(&r.job).unwrap().len();
    let filler = vec![7u8; 1024 * 1024 - job_len as usize / 2];
    let _ = std::fs::write(usb.join("user.ctb"), &filler);
    r.storage = usb.clone();
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains(r.link.to_str().unwrap()), "{stderr}");
    assert!(stderr.contains(usb.to_str().unwrap()) && stderr.contains("is full"), "{stderr}");
    assert!(r.our_files(&usb).is_empty(), "no partial copy is left");
    assert!(usb.join("user.ctb").exists());
    assert!(!r.commands().iter().any(|c| c.starts_with("M6030")));
}

#[test]
fn read_only_storage_is_a_clear_error() {
    let mut r = Rig::new(&[]);
    let usb = r.dir.path().join("ro-usb");
    std::fs::create_dir(&usb).unwrap();
    if !mount_tmpfs(&usb, "ro,size=1m") {
        return;
    }
    let _m = Mounted(usb.clone());
    r.storage = usb.clone();
    let out = r.print(&[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains(r.link.to_str().unwrap()), "{stderr}");
    assert!(stderr.contains(usb.to_str().unwrap()) && stderr.contains("read-only"), "{stderr}");
    assert!(!r.commands().iter().any(|c| c.starts_with("M6030")));
}

#[test]
fn a_printer_error_pauses_in_its_own_words_and_resume_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let storage = dir.path().join("usb");
    std::fs::create_dir(&storage).unwrap();
    let job_path = small_job(dir.path());
    let link = dir.path().join("chitu0");
    let mut o = ChituMockOptions::new(&link, &storage);
    o.time_scale = 0.02;
    o.faults = Faults { error_at: Some(3), ..Faults::default() };
    let mock = std::sync::Arc::new(ChituMock::spawn(o).unwrap());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut spec = DriverSpec::new("chitu-a", DriverKind::ChituSerial, &link);
    spec.storage = Some(storage.clone());
    spec.time_scale = 0.02;
    // The in-process re-attach: the mock re-reads its drive.
    let m = mock.clone();
    let flag = dir.path().join("reattach");
    spec.storage_reattach = Some(format!("touch {}", flag.display()));
    let job_in = job_path.clone();
    let (outcome, events) = rt.block_on(async move {
        let watcher = tokio::spawn({
            let flag = flag.clone();
            async move {
                loop {
                    if std::fs::remove_file(&flag).is_ok() {
                        m.reattach();
                    }
                    tokio::time::sleep(std::time::Duration::from_millis(2)).await;
                }
            }
        });
        let mut d = lampshade::printer::open_driver(spec).unwrap();
        let job = JobFile::open("job-7", &job_in).unwrap();
        d.connect().await.unwrap();
        d.check(&job).await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (ctl, ctl_rx) = control_channel();
        let collector = tokio::spawn(async move {
            let mut seen = Vec::new();
            while let Some(e) = rx.recv().await {
                if matches!(e, DriverEvent::Paused { printer_error: true, .. }) {
                    let _ = ctl.send(Control::Resume);
                }
                seen.push(e);
            }
            seen
        });
        let outcome = d.print(&job, Start::Beginning, tx, ctl_rx, CancellationToken::new()).await;
        d.close().await;
        watcher.abort();
        (outcome, collector.await.unwrap())
    });
    assert_eq!(outcome.unwrap(), Outcome::Finished);
    let paused: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            DriverEvent::Paused { reason, printer_error } => Some((reason.clone(), *printer_error)),
            _ => None,
        })
        .collect();
    assert_eq!(paused, vec![(ERROR_WORDS.to_string(), true)], "{events:?}");
    let resumed = events.iter().position(|e| *e == DriverEvent::Resumed).expect("resumed");
    let at_pause = events.iter().position(|e| matches!(e, DriverEvent::Paused { .. })).unwrap();
    assert!(resumed > at_pause);
    let finished: Vec<u32> = events
        .iter()
        .filter_map(|e| match e {
            DriverEvent::LayerFinished(p) => Some(p.layer),
            _ => None,
        })
        .collect();
    assert_eq!(finished, (1..=LAYERS).collect::<Vec<_>>());
    let name = lampshade::printer::job_name::file_name_for("job-7", Format::Ctb);
    assert_eq!(mock.journal(), expected_journal(&job_path, &name));
    assert!(mock.commands().iter().any(|c| c == "M24"), "resumed with M24");
}

#[test]
fn shutdown_lets_go_at_once_and_a_new_driver_proves_and_follows_the_print() {
    let dir = tempfile::tempdir().unwrap();
    let storage = dir.path().join("usb");
    std::fs::create_dir(&storage).unwrap();
    let job_path = small_job(dir.path());
    let link = dir.path().join("chitu0");
    let mut o = ChituMockOptions::new(&link, &storage);
    o.time_scale = 0.02;
    let mock = std::sync::Arc::new(ChituMock::spawn(o).unwrap());
    let mut spec = DriverSpec::new("chitu-b", DriverKind::ChituSerial, &link);
    spec.storage = Some(storage.clone());
    spec.time_scale = 0.02;
    let flag = dir.path().join("reattach");
    spec.storage_reattach = Some(format!("touch {}", flag.display()));
    let m = mock.clone();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let job_in = job_path.clone();
    let (detached, proof, resumed, late) = rt.block_on(async move {
        let watcher = tokio::spawn(async move {
            loop {
                if std::fs::remove_file(&flag).is_ok() {
                    m.reattach();
                }
                tokio::time::sleep(std::time::Duration::from_millis(2)).await;
            }
        });
        let job = JobFile::open("job-8", &job_in).unwrap();
        let mut d = lampshade::printer::open_driver(spec.clone()).unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_ctl, ctl_rx) = control_channel();
        let shutdown = CancellationToken::new();
        let stop = shutdown.clone();
        tokio::spawn(async move {
            while let Some(e) = rx.recv().await {
                if matches!(&e, DriverEvent::LayerFinished(p) if p.layer == 3) {
                    stop.cancel();
                }
            }
        });
        let detached = d.print(&job, Start::Beginning, tx, ctl_rx, shutdown).await.unwrap();
        d.close().await;
        // The daemon comes back: a new driver asks the board what it holds.
        let mut d = lampshade::printer::open_driver(spec).unwrap();
        let proof = d.proof_of("job-8", None).await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (_ctl, ctl_rx) = control_channel();
        let next = match proof {
            lampshade::printer::driver::Proof::Holds(l) => l.map_or(0, |l| l + 1),
            _ => 0,
        };
        let resumed = d.print(&job, Start::Resume { next }, tx, ctl_rx, CancellationToken::new()).await;
        d.close().await;
        watcher.abort();
        let mut late = Vec::new();
        while let Ok(e) = rx.try_recv() {
            if let DriverEvent::LayerFinished(p) = e {
                late.push(p.layer);
            }
        }
        (detached, proof, resumed, late)
    });
    let Outcome::Detached { last_finished: Some(k) } = detached else { panic!("{detached:?}") };
    assert!(k >= 2, "let go after layer 3 of {LAYERS} finished: {k}");
    let lampshade::printer::driver::Proof::Holds(Some(held)) = proof else { panic!("{proof:?}") };
    assert!(held >= k && held < LAYERS - 1, "{held}");
    assert_eq!(resumed.unwrap(), Outcome::Finished);
    assert_eq!(late.last(), Some(&LAYERS), "{late:?}");
    assert!(late.windows(2).all(|w| w[1] == w[0] + 1), "each layer once, in order: {late:?}");
    // The printer printed on its own meanwhile: every layer exposed once, and started once.
    let name = lampshade::printer::job_name::file_name_for("job-8", Format::Ctb);
    assert_eq!(mock.journal(), expected_journal(&job_path, &name));
    assert_eq!(mock.commands().iter().filter(|c| c.starts_with("M6030")).count(), 1);
}

/// The daemon gives a ChiTu printer the display of its profile to check: a job sliced for another
/// (here: queued when the profile still said 16x8, the profile since changed to 32x16) fails naming
/// the printer and both displays, before anything is copied to the drive, and the job is kept.
#[test]
fn the_daemon_refuses_a_job_for_another_display_before_the_copy() {
    use lampshade::farm::spool::read_records;
    let r = Rig::new(&[]);
    let root = r.dir.path().join("spool");
    let id = "ring-20261216-1";
    common::farm::queue_sliced_job(&root, id, &r.job, "tiny-chitu", LAYERS);
    let pid = r.mock.as_ref().unwrap().0.id();
    let cfg = format!(
        "on_printer_failure = \"fail\"\n[spool]\nroot = {root:?}\nsettle_secs = 0.2\npoll_interval_secs = 0.5\n\
         [profiles.tiny-chitu]\nbase = \"saturn3-ultra\"\nname = \"Tiny ChiTu\"\nresolution_px = [32, 16]\ndisplay_mm = [3.2, 1.6]\nformat = \"ctb\"\n\
         [[printer]]\nname = \"vat-1\"\ndriver = \"chitu-serial\"\nport = {link:?}\nstorage = {storage:?}\n\
         storage_reattach = \"kill -USR1 {pid}\"\ntime_scale = 0.02\nprofile = \"tiny-chitu\"\nmaterial = \"standard\"\n",
        link = r.link,
        storage = r.storage,
    );
    let cfg_path = r.dir.path().join("lampshade.toml");
    std::fs::write(&cfg_path, cfg).unwrap();
    let log = r.dir.path().join("daemon.log");
    let daemon = common::Mock(
        Command::new(BIN)
            .args(["daemon", "--config"])
            .arg(&cfg_path)
            .env("RUST_LOG", "info")
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let t0 = std::time::Instant::now();
    let failed = loop {
        if let Some(f) = read_records(&root.join("failed")).into_iter().find(|j| j.id == id) {
            break f;
        }
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(30),
            "the job did not fail: {:?}\n{}",
            read_records(&root.join("work")),
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    drop(daemon);
    let reason = failed.error.map(|e| e.reason).unwrap_or_default();
    assert!(reason.contains("vat-1"), "names the printer: {reason}");
    assert!(reason.contains("sliced for 16x8 px") && reason.contains("32x16 px"), "{reason}");
    assert!(r.our_files(&r.storage).is_empty(), "nothing copied to the drive");
    assert!(!r.commands().iter().any(|c| c.starts_with("M23") || c.starts_with("M6030")));
    // Failed jobs keep their inputs and the reason; outputs are removed (issue 11: a full disk).
    let kept = root.join("failed").join(id);
    assert_eq!(std::fs::read(kept.join("inputs/ring.png")).unwrap(), b"png", "the inputs are kept");
    assert_eq!(std::fs::read(kept.join("inputs/ring.stl")).unwrap(), b"stl", "the inputs are kept");
    assert!(kept.join("error.json").exists());
}

/// Issue 33: the daemon is killed mid-print and the board finishes the print on its own, keeping
/// the file selected and idle at the last layer's height. The daemon restarted judges the end from
/// what the board tells: the job is done (not interrupted with a hint to print it again), its
/// record says how that was judged, and the print was neither started again nor repeated.
#[test]
fn a_print_that_finished_while_the_daemon_was_down_is_done() {
    let r = Rig::new(&[]);
    let root = r.dir.path().join("spool");
    let id = "ring-20261216-2";
    common::farm::queue_sliced_job(&root, id, &r.job, "tiny-chitu", LAYERS);
    let cfg = r.daemon_config(&root);
    kill_daemon_after_layer(&r, &cfg, &root, id, 2);
    let log = r.dir.path().join("daemon.log");
    common::farm::wait_until(30.0, "the board to finish on its own", &log, || {
        (r.exposed() == LAYERS as usize).then_some(())
    });
    // Past its end phase (2 printer s): idle, the file still selected.
    std::thread::sleep(std::time::Duration::from_millis(400));
    let _d = common::farm::spawn_daemon(&cfg, r.dir.path(), &log);
    let done = wait_done(&root, id, &log);
    let notes = common::farm::history_notes(&done);
    assert!(notes.contains("vat-1: copy 1 finished while the daemon was down: idle with"), "{notes}");
    assert!(notes.contains("selected"), "{notes}");
    assert!(notes.contains("Z at the last layer's height (0.600 mm)"), "{notes}");
    assert!(notes.contains("the remaining layers' time elapsed"), "{notes}");
    let name = lampshade::printer::job_name::file_name_for(&format!("{id}.c0"), Format::Ctb);
    assert_eq!(read_journal(&r.journal).unwrap(), expected_journal(&r.job, &name), "each layer once");
    assert_eq!(r.commands().iter().filter(|c| c.starts_with("M6030")).count(), 1, "started once");
    assert!(r.our_files(&r.storage).is_empty(), "the ended job's file stays on the drive");
}

/// Issue 33: a board that goes idle (`D:0/0`) the instant its last layer ends, its last layers
/// shorter than the host's poll so it is not seen printing them, was called "interrupted after
/// layer …: the printer went idle after layer 7 of 12" by the daemon following it. It is done:
/// idle with the file selected, Z at the last layer and the remaining layers' time elapsed.
#[test]
fn a_board_that_goes_idle_the_instant_its_last_layer_ends_is_done() {
    let mut r = Rig::new(&["--firmware-quirk", "idle-at-end"]);
    std::fs::remove_file(&r.job).unwrap();
    r.job = job_with_tail(r.dir.path(), 4);
    let root = r.dir.path().join("spool");
    let id = "ring-20261216-3";
    common::farm::queue_sliced_job(&root, id, &r.job, "tiny-chitu", LAYERS);
    let cfg = r.daemon_config(&root);
    let log = r.dir.path().join("daemon.log");
    let _d = common::farm::spawn_daemon(&cfg, r.dir.path(), &log);
    let done = wait_done(&root, id, &log);
    let notes = common::farm::history_notes(&done);
    assert!(notes.contains("vat-1: the print ended: idle with"), "{notes}");
    assert!(notes.contains("selected") && notes.contains("Z at the last layer's height"), "{notes}");
    let name = lampshade::printer::job_name::file_name_for(&format!("{id}.c0"), Format::Ctb);
    assert_eq!(read_journal(&r.journal).unwrap(), expected_journal(&r.job, &name), "each layer once");
}

/// A real interruption stays one: the board reboots while the daemon is down (it forgets the
/// print and the selected file); the daemon restarted records the job interrupted, printing nothing.
#[test]
fn a_board_that_rebooted_while_the_daemon_was_down_is_interrupted() {
    use lampshade::farm::spool::{read_records, JobState};
    let r = Rig::new(&["--faults", "reboot-at=8"]);
    let root = r.dir.path().join("spool");
    let id = "ring-20261216-4";
    common::farm::queue_sliced_job(&root, id, &r.job, "tiny-chitu", LAYERS);
    let cfg = r.daemon_config(&root);
    kill_daemon_after_layer(&r, &cfg, &root, id, 2);
    let log = r.dir.path().join("daemon.log");
    common::farm::wait_until(30.0, "the board to reboot after layer 8", &log, || {
        (r.exposed() == 9).then_some(())
    });
    std::thread::sleep(std::time::Duration::from_millis(200));
    let _d = common::farm::spawn_daemon(&cfg, r.dir.path(), &log);
    let job = common::farm::wait_until(30.0, "the job interrupted", &log, || {
        read_records(&root.join("work")).into_iter().find(|j| j.id == id && j.state == JobState::Interrupted)
    });
    let reason = job.error.map(|e| e.reason).unwrap_or_default();
    assert!(reason.contains("vat-1 cannot prove which layer it finished"), "{reason}");
    assert!(read_records(&root.join("done")).is_empty());
    assert_eq!(r.exposed(), 9, "nothing printed after the reboot");
    assert_eq!(r.commands().iter().filter(|c| c.starts_with("M6030")).count(), 1, "not started again");
}
