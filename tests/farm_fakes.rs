//! The farm's state machine, claiming, recovery and scheduling, driven in-process with a fake
//! pipeline and fake printers (the real stages are exercised by the binary tests).

use lampshade::farm::config::Config;
use lampshade::farm::pipeline::{GenerateRequest, JobPipeline, SliceTarget, Sliced};
use lampshade::farm::printers::{
    CancellationToken, ControlReceiver, DriverError, DriverEvent, DriverFactory, DriverKind, ErrorKind,
    EventSender, JobFile, Outcome, PrinterDriver, PrinterInfo, Progress, Proof, Start,
};
use lampshade::farm::scheduler::{Control, Farm};
use lampshade::farm::spool::{read_records, JobRecord, JobStage, JobState, StageError};
use lampshade::slice::format::goo::{GooHeader, GooWriter, LayerDef, RleEncoder};
use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const LAYERS: u32 = 12;

/// Copies the surface to the STL; a surface whose text contains "broken" fails to read.
struct FakePipeline;

impl JobPipeline for FakePipeline {
    fn generate(&self, req: &GenerateRequest<'_>) -> Result<(), StageError> {
        let text = fs::read_to_string(req.surface).unwrap_or_default();
        if text.contains("broken") {
            return Err(StageError::new(
                JobStage::ReadSurface,
                format!("{}: truncated", req.surface.display()),
                "re-export",
            ));
        }
        fs::write(req.stl_out, format!("stl of {text} tmin {}", req.settings.tmin)).unwrap();
        fs::write(req.report_out, "{}").unwrap();
        Ok(())
    }
    fn slice(
        &self,
        stl: &Path,
        _job: &lampshade::farm::config::ResolvedJob,
        t: &SliceTarget,
        goo: &Path,
        _r: &Path,
    ) -> Result<Sliced, StageError> {
        assert!(fs::read_to_string(stl).unwrap().starts_with("stl of"));
        // A real (tiny) .goo: the printer side reads its header like any job file.
        let header = GooHeader {
            printer_name: format!("goo for {}", t.profile),
            x_resolution: 8,
            y_resolution: 4,
            ..GooHeader::default()
        };
        let mut w = GooWriter::create(goo, header.clone()).unwrap();
        for k in 0..LAYERS {
            let mut e = RleEncoder::new();
            e.run(0, 32);
            w.write_layer(&LayerDef { z_mm: 0.05 * (k + 1) as f32, ..LayerDef::default() }, &e.finish())
                .unwrap();
        }
        w.finish(header).unwrap();
        Ok(Sliced { layers: LAYERS, print_time_s: 1.0 })
    }
    fn memory_estimate_mb(&self, _: &Path, _: &Path) -> u64 {
        10
    }
}

/// What every fake printer executed: (printer, print id, layer).
type Journal = Arc<Mutex<Vec<(String, String, u32)>>>;

/// What each fake printer remembers across daemon restarts: (print id, last finished layer).
type PrinterMemory = Arc<Mutex<HashMap<String, (String, Option<u32>)>>>;

/// A printer that "exposes" a layer every few ms and remembers its last job across daemon restarts.
struct FakePrinter {
    name: String,
    journal: Journal,
    memory: PrinterMemory,
    proves: bool,
    fail_first: Arc<AtomicBool>,
    /// Asks for proof this many times fail as a printer still booting does, before it answers.
    silent_proofs: Arc<AtomicU32>,
}

#[async_trait::async_trait]
impl PrinterDriver for FakePrinter {
    fn name(&self) -> &str {
        &self.name
    }
    fn kind(&self) -> DriverKind {
        DriverKind::Lampshade
    }
    async fn connect(&mut self) -> Result<PrinterInfo, DriverError> {
        Ok(PrinterInfo::default())
    }
    async fn check(&mut self, _job: &JobFile) -> Result<(), DriverError> {
        Ok(())
    }
    async fn print(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        _control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError> {
        assert!(job.machine.starts_with("goo for"), "{job:?}");
        let from = match start {
            Start::Beginning => 0,
            Start::Resume { next } => next,
        };
        let mut last = from.checked_sub(1);
        for k in from..job.layers {
            if shutdown.is_cancelled() {
                return Ok(Outcome::Detached { last_finished: last });
            }
            if k == 3 && self.fail_first.swap(false, Ordering::SeqCst) {
                return Err(DriverError::new(&self.name, ErrorKind::Link, "resin low").after(last));
            }
            tokio::time::sleep(Duration::from_millis(15)).await;
            self.journal.lock().unwrap().push((self.name.clone(), job.print_id.clone(), k));
            self.memory.lock().unwrap().insert(self.name.clone(), (job.print_id.clone(), Some(k)));
            last = Some(k);
            let _ = events.send(DriverEvent::LayerFinished(Progress {
                layer: k + 1,
                total: job.layers,
                elapsed: Duration::ZERO,
                eta: None,
            }));
        }
        Ok(Outcome::Finished)
    }
    async fn proof_of(&mut self, print_id: &str, _recorded: Option<u32>) -> Result<Proof, DriverError> {
        if self.silent_proofs.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1)).is_ok() {
            return Err(DriverError::new(
                &self.name,
                ErrorKind::Connect,
                "no answer to `M6003` after re-syncing",
            ));
        }
        let m = self.memory.lock().unwrap();
        Ok(match m.get(&self.name) {
            Some((id, last)) if self.proves && id == print_id => Proof::Holds(*last),
            _ => Proof::Nothing,
        })
    }
    async fn close(&mut self) {}
}

struct Rig {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    cfg: Config,
    journal: Journal,
    memory: PrinterMemory,
    fail_first: Arc<AtomicBool>,
    silent_proofs: Arc<AtomicU32>,
}

impl Rig {
    fn new(printers: &[&str], extra: &str) -> Rig {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("spool");
        let mut text = format!(
            "on_printer_failure = \"requeue\"\n{extra}\n[spool]\nroot = {:?}\nsettle_secs = 0.2\npair_timeout_secs = 3.0\npoll_interval_secs = 0.5\n[status]\nfile = {:?}\n",
            root,
            tmp.path().join("status.json")
        );
        for p in printers {
            text += &format!("[[printer]]\nname = \"{p}\"\nport = \"/dev/null\"\nprofile = \"fake\"\nmaterial = \"standard\"\n");
        }
        let cfg = Config::parse(Path::new("test.toml"), &text).unwrap();
        Rig {
            _tmp: tmp,
            root,
            cfg,
            journal: Journal::default(),
            memory: Default::default(),
            fail_first: Arc::new(AtomicBool::new(false)),
            silent_proofs: Arc::new(AtomicU32::new(0)),
        }
    }

    /// Start a daemon; `proves` says whether its printers can prove their last layer.
    fn start(
        &self,
        proves: bool,
    ) -> (tokio::sync::mpsc::UnboundedSender<Control>, std::thread::JoinHandle<()>) {
        let (journal, memory, fail) = (self.journal.clone(), self.memory.clone(), self.fail_first.clone());
        let silent = self.silent_proofs.clone();
        let links: DriverFactory = Arc::new(move |p| {
            Ok(Box::new(FakePrinter {
                name: p.name.clone(),
                journal: journal.clone(),
                memory: memory.clone(),
                proves,
                fail_first: fail.clone(),
                silent_proofs: silent.clone(),
            }) as Box<dyn PrinterDriver>)
        });
        let farm = Farm::new(self.cfg.clone(), None, Arc::new(FakePipeline), links).unwrap();
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        let h = std::thread::spawn(move || {
            let rt =
                tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
            rt.block_on(farm.run(rx)).unwrap();
            rt.shutdown_timeout(Duration::from_millis(100));
        });
        (tx, h)
    }

    fn drop_pair(&self, stem: &str, surface: &str) {
        let inbox = self.root.join("inbox");
        fs::create_dir_all(&inbox).unwrap();
        fs::write(inbox.join(format!("{stem}.png")), "png").unwrap();
        // Whole by its format (ASCII STL ends with endsolid), so only stillness holds it back.
        fs::write(inbox.join(format!("{stem}.stl")), format!("{surface}\nendsolid\n")).unwrap();
    }

    fn records(&self, sub: &str) -> Vec<JobRecord> {
        read_records(&self.root.join(sub))
    }

    fn wait_for(&self, what: &str, secs: f64, cond: impl Fn(&Rig) -> bool) {
        let t0 = Instant::now();
        while !cond(self) {
            assert!(
                t0.elapsed().as_secs_f64() < secs,
                "timed out waiting for {what}; work: {:#?}",
                self.records("work")
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Layers executed per print id.
    fn layers_by_print(&self) -> HashMap<String, Vec<u32>> {
        let mut m: HashMap<String, Vec<u32>> = HashMap::new();
        for (_, id, k) in self.journal.lock().unwrap().iter() {
            m.entry(id.clone()).or_default().push(*k);
        }
        m
    }
}

#[test]
fn three_pairs_print_and_a_broken_one_fails_on_two_printers() {
    let rig = Rig::new(&["p1", "p2"], "");
    let (tx, h) = rig.start(true);
    for s in ["a", "b", "c"] {
        rig.drop_pair(s, "solid ok");
    }
    rig.drop_pair("bad", "solid broken");
    rig.wait_for("3 done + 1 failed", 20.0, |r| {
        r.records("done").len() == 3 && r.records("failed").len() == 1
    });
    let failed = &rig.records("failed")[0];
    assert_eq!(failed.stem, "bad");
    let dir = rig.root.join("failed").join(&failed.id);
    let e: StageError = serde_json::from_slice(&fs::read(dir.join("error.json")).unwrap()).unwrap();
    assert_eq!(e.stage, "read-surface");
    assert_eq!(
        fs::read_to_string(dir.join("inputs/bad.stl")).unwrap(),
        "solid broken\nendsolid\n",
        "inputs untouched"
    );
    for r in rig.records("done") {
        let d = rig.root.join("done").join(&r.id);
        for f in ["inputs", "lampshade.stl", "job.goo", "report.json", "print.log", "state.json"] {
            assert!(d.join(f).exists(), "{}: missing {f}", r.id);
        }
        assert_eq!(r.state, JobState::Done);
    }
    let by = rig.layers_by_print();
    assert_eq!(by.len(), 3);
    for (id, layers) in &by {
        assert_eq!(layers, &(0..LAYERS).collect::<Vec<_>>(), "{id}: every layer exactly once, in order");
    }
    let printers: std::collections::HashSet<String> =
        rig.journal.lock().unwrap().iter().map(|j| j.0.clone()).collect();
    assert_eq!(printers.len(), 2, "both printers took jobs from the shared queue");
    assert!(fs::read_dir(rig.root.join("inbox")).unwrap().next().is_none());
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
    let status: lampshade::farm::status::FarmStatus =
        serde_json::from_slice(&fs::read(rig._tmp.path().join("status.json")).unwrap()).unwrap();
    assert_eq!((status.done, status.failed), (3, 1));
}

#[test]
fn unpaired_image_fails_after_timeout_and_slow_copies_wait() {
    let rig = Rig::new(&["p1"], "");
    let (tx, h) = rig.start(true);
    let inbox = rig.root.join("inbox");
    fs::create_dir_all(&inbox).unwrap();
    fs::write(inbox.join("alone.jpg"), "jpg").unwrap();
    // A binary STL copied in slowly, with pauses 2.5 times the 0.2 s settle time: it is incomplete
    // by its format (fewer triangles than its header promises) until the last byte. (Only a pause
    // past the 3 s pair timeout, 6 times these, would take it as it is.)
    fs::write(inbox.join("slow.png"), "png").unwrap();
    let mut stl = vec![0u8; 80];
    stl.extend(4u32.to_le_bytes());
    stl.extend([1u8; 200]);
    let t0 = Instant::now();
    let mut f = fs::File::create(inbox.join("slow.stl")).unwrap();
    for part in [&stl[..40], &stl[40..84], &stl[84..134], &stl[134..283]] {
        use std::io::Write;
        f.write_all(part).unwrap();
        std::thread::sleep(Duration::from_millis(500));
        assert!(
            rig.records("work").is_empty() && rig.records("done").is_empty(),
            "claimed while still being written"
        );
    }
    {
        use std::io::Write;
        f.write_all(&stl[283..]).unwrap();
    }
    drop(f);
    let written = t0.elapsed();
    rig.wait_for("slow pair printed", 10.0, |r| r.records("done").len() == 1);
    assert!(written > Duration::from_secs(1));
    assert_eq!(rig.records("done")[0].stem, "slow");
    rig.wait_for("unpaired failed", 10.0, |r| r.records("failed").len() == 1);
    let f = &rig.records("failed")[0];
    let e: StageError =
        serde_json::from_slice(&fs::read(rig.root.join("failed").join(&f.id).join("error.json")).unwrap())
            .unwrap();
    assert_eq!(e.stage, "pair");
    assert!(e.reason.contains("alone.jpg") && e.reason.contains("missing a surface"), "{}", e.reason);
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
}

#[test]
fn stop_mid_print_then_restart_resumes_only_where_the_printer_proves() {
    let rig = Rig::new(&["p1"], "");
    let (tx, h) = rig.start(true);
    rig.drop_pair("one", "solid ok");
    rig.wait_for("a few layers", 10.0, |r| r.journal.lock().unwrap().len() >= 4);
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
    let w = rig.records("work");
    assert_eq!(w.len(), 1);
    assert_eq!(w[0].state, JobState::Printing);
    let stopped_at = w[0].last_finished_layer.unwrap();
    assert!(stopped_at < LAYERS - 1);
    // Restart: the printer proves where it stopped, so the job resumes after that layer.
    let (tx, h) = rig.start(true);
    rig.wait_for("done after resume", 10.0, |r| r.records("done").len() == 1);
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
    let by = rig.layers_by_print();
    assert_eq!(by.len(), 1);
    let layers = by.values().next().unwrap();
    assert_eq!(layers, &(0..LAYERS).collect::<Vec<_>>(), "no layer twice, none skipped");
}

#[test]
fn a_printer_that_does_not_answer_at_restart_is_asked_again_not_interrupted() {
    let rig = Rig::new(&["p1"], "");
    let (tx, h) = rig.start(true);
    rig.drop_pair("one", "solid ok");
    rig.wait_for("a few layers", 10.0, |r| r.journal.lock().unwrap().len() >= 4);
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
    // After the restart the printer fails the first three asks (a board still booting, a line
    // still settling): not being able to ask is not an answer, so the job is not interrupted.
    rig.silent_proofs.store(3, Ordering::SeqCst);
    let (tx, h) = rig.start(true);
    rig.wait_for("done after asking again", 20.0, |r| r.records("done").len() == 1);
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
    assert_eq!(rig.silent_proofs.load(Ordering::SeqCst), 0, "every failing ask was made");
    let done = &rig.records("done")[0];
    assert!(
        done.history.iter().all(|t| t.state != JobState::Interrupted),
        "{:?}",
        done.history.iter().map(|t| (t.state, t.note.as_str())).collect::<Vec<_>>()
    );
    let by = rig.layers_by_print();
    assert_eq!(by.values().next().unwrap(), &(0..LAYERS).collect::<Vec<_>>(), "no layer twice, none skipped");
}

#[test]
fn unprovable_print_is_interrupted_until_the_operator_retries() {
    let rig = Rig::new(&["p1"], "");
    let (tx, h) = rig.start(false);
    rig.drop_pair("one", "solid ok");
    rig.wait_for("a few layers", 10.0, |r| r.journal.lock().unwrap().len() >= 3);
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
    let before = rig.journal.lock().unwrap().len();
    let (tx, h) = rig.start(false);
    rig.wait_for("interrupted", 10.0, |r| {
        r.records("work").first().is_some_and(|j| j.state == JobState::Interrupted)
    });
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(rig.journal.lock().unwrap().len(), before, "an unprovable job is never continued blind");
    let id = rig.records("work")[0].id.clone();
    fs::write(rig.root.join("work").join(&id).join("retry"), "").unwrap();
    rig.wait_for("done after retry", 10.0, |r| r.records("done").len() == 1);
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
    let done = &rig.records("done")[0];
    assert_eq!(done.attempts, 2);
}

#[test]
fn printer_failure_requeues_and_copies_print_separately() {
    let rig = Rig::new(&["p1"], "");
    rig.fail_first.store(true, Ordering::SeqCst);
    let inbox = rig.root.join("inbox");
    fs::create_dir_all(&inbox).unwrap();
    fs::write(inbox.join("two.toml"), "copies = 2\ntmin = 0.8\n").unwrap();
    rig.drop_pair("two", "solid ok");
    let (tx, h) = rig.start(true);
    rig.wait_for("done", 15.0, |r| r.records("done").len() == 1);
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
    let done = &rig.records("done")[0];
    assert_eq!(done.copies_done, 2);
    assert_eq!(done.settings.as_ref().unwrap().tmin, 0.8);
    let stl = fs::read_to_string(rig.root.join("done").join(&done.id).join("lampshade.stl")).unwrap();
    assert!(stl.ends_with("tmin 0.8"), "job settings reach generation: {stl}");
    let by = rig.layers_by_print();
    assert_eq!(by.len(), 2, "{by:?}");
    let c0 = &by[&format!("{}.c0", done.id)];
    assert_eq!(c0[..3], [0, 1, 2], "the failed attempt exposed 3 layers");
    assert_eq!(c0[3..], (0..LAYERS).collect::<Vec<_>>()[..], "requeued from layer 0 after the failure");
    assert_eq!(by[&format!("{}.c1", done.id)], (0..LAYERS).collect::<Vec<_>>());
}

#[test]
fn bad_job_settings_fail_with_line_and_column() {
    let rig = Rig::new(&["p1"], "");
    let inbox = rig.root.join("inbox");
    fs::create_dir_all(&inbox).unwrap();
    fs::write(inbox.join("x.toml"), "copies = 1\ntmax = 99\n").unwrap();
    rig.drop_pair("x", "solid ok");
    let (tx, h) = rig.start(true);
    rig.wait_for("failed", 10.0, |r| r.records("failed").len() == 1);
    tx.send(Control::Stop).unwrap();
    h.join().unwrap();
    let f = &rig.records("failed")[0];
    let e = f.error.as_ref().unwrap();
    assert_eq!(e.stage, "settings");
    assert!(e.reason.starts_with("x.toml:2:1: tmax = 99"), "{}", e.reason);
}
