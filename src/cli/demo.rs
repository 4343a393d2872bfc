//! `lampshade demo`: the whole farm in one command. A temporary spool, a mock printer on a pty, the
//! sample photo and a generated shade dropped into the inbox; the daemon claims, generates, slices
//! and prints it, then says where everything is.

use crate::cli::mock_printer::mock_model;
use anyhow::Context;
use lampshade::farm::config::Config;
use lampshade::farm::pipeline::RealPipeline;
use lampshade::farm::printers::real_drivers;
use lampshade::farm::scheduler::{Control, Farm};
use lampshade::farm::spool::{read_records, JobState};
use lampshade::printer::chitu::mock::{ChituMock, ChituMockOptions};
use lampshade::printer::direct::framebuffer::FbGeometry;
use lampshade::printer::direct::mock::{BoardOptions, MockBoard};
use lampshade::printer::lampshade::mock::{MockOptions, MockPrinter};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The printer profile the demo's mock printer and slicer use.
const DEMO_PRINTER: &str = "saturn3-ultra";

/// The profile for `--driver chitu`: a ChiTu-board printer, which opens `.ctb` (not `.goo`).
const DEMO_CHITU_PRINTER: &str = "mars2-pro";

/// The profile for `--driver direct`: a 4K panel, since the host writes every mask to the
/// (file-backed) framebuffer itself and a 12K frame is 59 MB a layer.
const DEMO_DIRECT_PRINTER: &str = "generic-4k";

/// The sample photo (public domain, see assets/README.md).
const SAMPLE_PHOTO: &[u8] = include_bytes!("../../assets/astronaut.jpg");

/// Arguments of `lampshade demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Where to make the spool (default: a new temporary directory, kept afterwards).
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Mock printer time scale (1 = real speed).
    #[arg(long, default_value_t = 0.001)]
    pub time_scale: f64,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 300)]
    pub timeout: u64,
    /// Which kind of printer to mock: lampshade (framed protocol), chitu (a ChiTu board printing
    /// from its USB drive) or direct (a Marlin board behind a file-backed 12K framebuffer).
    #[arg(long, default_value = "lampshade", value_parser = ["lampshade", "chitu", "direct"])]
    pub driver: String,
}

/// The demo's mock printer, whichever back end it stands for.
enum DemoPrinter {
    Lampshade(MockPrinter),
    Chitu(ChituMock, Arc<std::sync::atomic::AtomicBool>),
    Direct(MockBoard),
}

impl DemoPrinter {
    fn layers_executed(&self) -> usize {
        match self {
            DemoPrinter::Lampshade(m) => m.journal().len(),
            DemoPrinter::Chitu(m, _) => m.journal().len(),
            DemoPrinter::Direct(m) => m.journal().len(),
        }
    }

    fn stop(&mut self) {
        match self {
            DemoPrinter::Lampshade(m) => m.stop(),
            DemoPrinter::Chitu(m, watching) => {
                watching.store(false, std::sync::atomic::Ordering::Relaxed);
                m.stop()
            }
            DemoPrinter::Direct(m) => m.stop(),
        }
    }
}

/// Run `lampshade demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let dir = match args.dir {
        Some(d) => {
            std::fs::create_dir_all(&d).with_context(|| format!("{}: cannot create", d.display()))?;
            d
        }
        None => tempfile::Builder::new().prefix("lampshade-demo-").tempdir()?.keep(),
    };
    let root = dir.join("spool");
    let link = dir.join("printer0");
    let journal = dir.join("printer0-journal.jsonl");
    let profiles = lampshade::slice::profile::Profiles::builtin();
    let demo_printer = match args.driver.as_str() {
        "direct" => DEMO_DIRECT_PRINTER,
        "chitu" => DEMO_CHITU_PRINTER,
        _ => DEMO_PRINTER,
    };
    let model = mock_model(demo_printer, profiles.printer(demo_printer)?);
    // The `[[printer]]` entry naming the mock, by back end.
    let (mut printer, printer_cfg) = match args.driver.as_str() {
        "chitu" => {
            let storage = dir.join("usb");
            std::fs::create_dir_all(&storage)?;
            let mut o = ChituMockOptions::new(&link, &storage);
            o.time_scale = args.time_scale;
            o.journal = Some(journal.clone());
            let m = ChituMock::spawn(o).context("starting the mock ChiTu board")?;
            // The board re-reads its drive when re-attached: the driver's `storage_reattach` asks
            // for it with a marker file, as a real host would re-bind the mass-storage gadget.
            let marker = dir.join("reattach-request");
            let watching = Arc::new(std::sync::atomic::AtomicBool::new(true));
            let (w, mk, reattach) = (watching.clone(), marker.clone(), m.reattach_handle());
            std::thread::spawn(move || {
                while w.load(std::sync::atomic::Ordering::Relaxed) {
                    if std::fs::remove_file(&mk).is_ok() {
                        reattach();
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            });
            let cfg = format!(
                "driver = \"chitu-serial\"\nport = {link:?}\nbaud = 115200\nstorage = {storage:?}\nstorage_reattach = \"touch {}\"\ntime_scale = {}\n",
                marker.display(),
                args.time_scale
            );
            (DemoPrinter::Chitu(m, watching), cfg)
        }
        "direct" => {
            let fb = dir.join("fb0");
            let geometry = format!("{}x{}x24", model.resolution.0 / 3, model.resolution.1);
            let mut o = BoardOptions::new(&link);
            o.time_scale = args.time_scale;
            o.journal = Some(journal.clone());
            o.framebuffer = Some(fb.clone());
            o.fb_geometry = Some(FbGeometry::parse(&geometry).map_err(|e| anyhow::anyhow!("{e}"))?);
            o.panel = model.resolution;
            let m = MockBoard::spawn(o).context("starting the mock direct-drive board")?;
            let cfg = format!(
                "driver = \"direct\"\nport = {link:?}\nbaud = 250000\nframebuffer = {fb:?}\nfb_geometry = \"{geometry}\"\ntime_scale = {}\n",
                args.time_scale
            );
            (DemoPrinter::Direct(m), cfg)
        }
        _ => {
            let mut opts = MockOptions::new(&link);
            opts.model = model.clone();
            opts.time_scale = args.time_scale;
            opts.journal = Some(journal.clone());
            let m = MockPrinter::spawn(opts).context("starting the mock printer")?;
            (DemoPrinter::Lampshade(m), format!("port = {link:?}\nbaud = 921600\n"))
        }
    };
    println!(
        "mock {} printer ({demo_printer}, time scale {}) on {}",
        args.driver,
        args.time_scale,
        link.display()
    );

    let cfg_path = dir.join("lampshade.toml");
    let cfg_text = format!(
        "# Written by `lampshade demo`; `lampshade daemon --config {cfg}` runs the same farm.\n\
         stop_timeout_secs = 20\n\
         [spool]\nroot = {root:?}\nsettle_secs = 0.5\npair_timeout_secs = 60\npoll_interval_secs = 2\n\
         [generate]\ntmin = 0.8\ntmax = 2.2\ncurve = \"linear\"\ntransmission_per_mm = 0.5\n\
         [limits]\nworkers = 2\n\
         [status]\nfile = {status:?}\n\
         \
         [[printer]]\nname = \"mock-0\"\nprofile = \"{demo_printer}\"\nmaterial = \"standard\"\n{printer_cfg}",
        cfg = cfg_path.display(),
        status = dir.join("status.json"),
    );
    std::fs::write(&cfg_path, &cfg_text)?;
    let cfg = Config::parse(&cfg_path, &cfg_text)?;
    let pipeline = RealPipeline::new(&cfg)?;
    let drivers = real_drivers(pipeline.profiles().clone());

    // The sample pair, written beside the inbox and moved in, as a user's file manager would.
    let stage = dir.join("staging");
    std::fs::create_dir_all(&stage)?;
    std::fs::write(stage.join("astronaut.jpg"), SAMPLE_PHOTO)?;
    // A real size: 90 mm across, 80 mm tall, 0.05 mm layers on a 12K printer; 72 mm across on the
    // Mars 2 Pro, whose plate is 82.62 mm wide.
    let (r0, r1, h) = if args.driver == "chitu" { (36.0, 28.0, 70.0) } else { (45.0, 35.0, 80.0) };
    let shade = lampshade::mesh::shapes::cone(r0, r1, h, 256, 80);
    lampshade::mesh::io::write_stl(&stage.join("astronaut.stl"), &shade)?;

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let result = rt.block_on(async {
        let farm = Farm::new(cfg, Some(cfg_path.clone()), Arc::new(pipeline), drivers)?;
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        let inbox = farm.spool().inbox.clone();
        let done_dir = farm.spool().done.clone();
        let failed_dir = farm.spool().failed.clone();
        let running = tokio::spawn(farm.clone().run(rx));
        tokio::time::sleep(Duration::from_millis(200)).await;
        std::fs::rename(stage.join("astronaut.jpg"), inbox.join("astronaut.jpg"))?;
        std::fs::rename(stage.join("astronaut.stl"), inbox.join("astronaut.stl"))?;
        println!("dropped astronaut.jpg + astronaut.stl into {}", inbox.display());
        let mut last = String::new();
        let outcome = loop {
            if let Some(r) = read_records(&done_dir).into_iter().next() {
                break Ok(r);
            }
            if let Some(r) = read_records(&failed_dir).into_iter().next() {
                break Err(anyhow::anyhow!("the demo job failed: {:?}", r.error));
            }
            if t0.elapsed() > Duration::from_secs(args.timeout) {
                break Err(anyhow::anyhow!("the demo did not finish within {} s", args.timeout));
            }
            // One line per stage, and one per tenth of the print.
            let s = farm.status.snapshot();
            let line = match (s.queue.first(), s.printers.first()) {
                (_, Some(p)) if p.job.is_some() && p.layers.is_some() => {
                    let (k, n) = (p.layer.map_or(0, |l| l + 1), p.layers.unwrap_or(0));
                    (
                        format!("printing {}", 10 * k / n.max(1)),
                        format!("printing on {}: layer {k}/{n}", p.name),
                    )
                }
                (Some(q), _) => {
                    let st = q.state.as_str();
                    (st.to_string(), format!("{}: {st}", q.id))
                }
                _ => ("waiting".into(), "waiting for the pair to settle".into()),
            };
            if line.0 != last {
                println!("  [{:5.1} s] {}", t0.elapsed().as_secs_f64(), line.1);
                last = line.0;
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        };
        let _ = tx.send(Control::Stop);
        let _ = running.await;
        outcome
    });
    rt.shutdown_timeout(Duration::from_millis(200));
    let rec = result?;
    anyhow::ensure!(rec.state == JobState::Done, "job ended {:?}", rec.state);
    let out = root.join("done").join(&rec.id);
    let executed = printer.layers_executed();
    printer.stop();
    println!("printed {} layers on the mock printer in {:.1} s in all", executed, t0.elapsed().as_secs_f64());
    println!("outputs in {}:", out.display());
    let mut names: Vec<_> = std::fs::read_dir(&out)?.filter_map(|e| e.ok()).map(|e| e.file_name()).collect();
    names.sort();
    for n in names {
        println!("  {}", n.to_string_lossy());
    }
    println!("printer journal: {}", journal.display());
    Ok(())
}
