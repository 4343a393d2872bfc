//! `lampshade print`: stream a sliced job to a printer.

use lampshade::printer::driver::{self, DriverEvent, DriverKind, DriverSpec, JobFile, Outcome};
use lampshade::printer::lampshade::session::{
    control_channel, ConnectOptions, PrintEvent, PrintOutcome, PrintSession, Start,
};
use std::path::PathBuf;
use std::time::Duration;

/// Arguments of `lampshade print`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Serial port of the printer (/dev/ttyACM0, /dev/ttyUSB0, a mock printer's link); not for sdcp.
    #[arg(long, default_value = "")]
    pub port: String,
    /// sdcp, chitu-network: the printer's address, host or host:port (port 3030 for sdcp V3, 3000
    /// for sdcp V1 and chitu-network when left out); prusalink: its web address (port 80 when left out).
    #[arg(long)]
    pub address: Option<String>,
    /// prusalink: file whose first line is the printer's API key.
    #[arg(long)]
    pub api_key_file: Option<PathBuf>,
    /// prusalink: file whose first line is the printer's HTTP Digest password (for --user).
    #[arg(long)]
    pub password_file: Option<PathBuf>,
    /// prusalink: the HTTP Digest user (maker when left out).
    #[arg(long)]
    pub user: Option<String>,
    /// sdcp: the printer's mainboard id (checked; found by discovery when there is no --address).
    #[arg(long)]
    pub mainboard_id: Option<String>,
    /// sdcp: the version, v1 or v3 (read from the printer's discovery answer when left out).
    #[arg(long)]
    pub protocol: Option<lampshade::printer::sdcp::Protocol>,
    /// sdcp v1: the MQTT broker the printer joins: embedded (started here, on --broker-listen) or
    /// mqtt://HOST:PORT of one running on this host.
    #[arg(long, default_value = "embedded")]
    pub broker: String,
    /// sdcp v1: where the embedded broker listens (port 0: any free port).
    #[arg(long, default_value = "0.0.0.0:1883")]
    pub broker_listen: std::net::SocketAddr,
    /// sdcp v1: where the file server the printer downloads the job from listens (port 0: any).
    #[arg(long, default_value = "0.0.0.0:8081")]
    pub serve: std::net::SocketAddr,
    /// sdcp: the UDP port discovery probes go to.
    #[arg(long, default_value_t = lampshade::printer::sdcp::protocol::DISCOVERY_PORT)]
    pub discovery_port: u16,
    /// sdcp: where discovery probes go (the local segment's broadcast by default).
    #[arg(long, default_value = "255.255.255.255")]
    pub discovery_address: std::net::IpAddr,
    /// The sliced job (.goo).
    #[arg(long)]
    pub job: PathBuf,
    /// Line rate (UART); also used to check the link keeps up with the printer.
    #[arg(long, default_value_t = 115200)]
    pub baud: u32,
    /// Continue the job the printer holds from the layer it reports it needs next.
    #[arg(long)]
    pub resume: bool,
    /// Back end: lampshade (framed protocol), chitu-serial (ChiTu UART + USB storage), direct
    /// (framebuffer + G-code board), sdcp (Elegoo network printer), prusalink (Prusa SL1/SL1S).
    /// See `lampshade printers`.
    #[arg(long, default_value = "lampshade")]
    pub driver: DriverKind,
    /// chitu-serial: the directory the printer sees as its USB drive.
    #[arg(long)]
    pub storage: Option<PathBuf>,
    /// chitu-serial: command run (sh -c) after the storage changed, e.g. re-binding the gadget.
    #[arg(long)]
    pub storage_reattach: Option<String>,
    /// direct: the framebuffer (/dev/fb0, or a file standing in for one).
    #[arg(long)]
    pub framebuffer: Option<PathBuf>,
    /// direct: framebuffer geometry WxHxBPP (read from the device; needed for a plain file).
    #[arg(long)]
    pub fb_geometry: Option<String>,
    /// direct: keep the print's light record in this file (fsynced before each light-on and after
    /// each light-off); with --resume the print goes on after the last layer it proves finished,
    /// and stops, interrupted, if a layer may have been lit when the last run died.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// direct: multiply the host's exposure clock (1 = real time; tests run faster).
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f64,
    /// Printer profile the printer must match (resolution), for back ends that cannot report it.
    #[arg(long)]
    pub printer: Option<String>,
    /// Config whose `[profiles.*]` extend the built-in printer profiles (for --printer).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Run `lampshade print`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.driver == DriverKind::Storage {
        // Nothing but the operator can say how such a print went: that takes the daemon's job record.
        anyhow::bail!(
            "--driver storage: a printer with no link is printed through the daemon ([[printer]] driver = \"storage\"), \
             which copies each job to its drive and waits for `lampshade printed|failed ID`"
        );
    }
    if args.driver == DriverKind::Sdcp {
        if args.address.is_none() && args.mainboard_id.is_none() {
            anyhow::bail!("--driver sdcp needs --address HOST[:PORT] or --mainboard-id ID");
        }
    } else if args.driver == DriverKind::ChituNetwork {
        if args.address.is_none() {
            anyhow::bail!("--driver chitu-network needs --address HOST[:PORT] (UDP port 3000 when left out)");
        }
    } else if args.driver == DriverKind::Prusalink {
        if args.address.is_none() {
            anyhow::bail!("--driver prusalink needs --address HOST[:PORT] (the printer's PrusaLink)");
        }
        if args.api_key_file.is_some() == args.password_file.is_some() {
            anyhow::bail!("--driver prusalink needs --api-key-file FILE or --password-file FILE (with --user), one of them");
        }
    } else if args.port.is_empty() {
        anyhow::bail!("--driver {} needs --port (the printer's serial port)", args.driver);
    }
    if args.driver != DriverKind::Lampshade {
        return run_driver(args);
    }
    let reader = lampshade::slice::format::open(&args.job)?;
    let job_res = (reader.header().resolution_px[0], reader.header().resolution_px[1]);
    let job: Box<dyn lampshade::job::LayerSource> = reader;
    let job_id = job_id_for(&args.job);
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let mut session = PrintSession::connect(&args.port, args.baud, ConnectOptions::default()).await?;
        let c = session.capabilities().clone();
        eprintln!(
            "printer {} ({}) on {}: {}x{} px at {}x{} µm, {} layer slots, {} B frames",
            c.printer,
            c.firmware,
            args.port,
            c.resolution.0,
            c.resolution.1,
            c.pitch_um.0,
            c.pitch_um.1,
            c.slots,
            c.max_payload
        );
        // A mask for another display would print garbage: refuse before sending anything.
        if c.resolution != job_res {
            session.close().await;
            anyhow::bail!(
                "{}: sliced for a {}x{} display, but the printer on {} has {}x{} (printer {}); slice it for this printer",
                args.job.display(),
                job_res.0,
                job_res.1,
                args.port,
                c.resolution.0,
                c.resolution.1,
                c.printer
            );
        }
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (control, control_rx) = control_channel();
        let ctrl = control.clone();
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                eprintln!("cancelling…");
                ctrl.cancel();
            }
        });
        let printer = tokio::spawn(async move {
            while let Some(e) = rx.recv().await {
                report(&e);
            }
        });
        let start = if args.resume { Start::Resume } else { Start::Beginning };
        let outcome = session.print(&job_id, job, start, tx, control_rx).await;
        drop(control);
        let _ = printer.await;
        match outcome? {
            PrintOutcome::Finished { layers } => {
                eprintln!("finished: {layers} layers");
                Ok(())
            }
            PrintOutcome::Interrupted { last_finished, reason } => {
                anyhow::bail!("interrupted after layer {}: {reason}", fmt_layer(last_finished))
            }
            PrintOutcome::Cancelled { last_finished } => {
                anyhow::bail!("cancelled after layer {}", fmt_layer(last_finished))
            }
            PrintOutcome::Failed { reason, last_finished } => {
                anyhow::bail!("failed after layer {}: {reason}", fmt_layer(last_finished))
            }
        }
    })
}

/// The job id the printer keeps: the file name (without spaces) and its size, so a resume
/// refuses a different file under the same name.
fn job_id_for(path: &std::path::Path) -> String {
    let stem = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "job".into());
    let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let stem: String = stem
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' })
        .collect();
    format!("{stem}-{size:x}")
}

fn fmt_layer(l: Option<u32>) -> String {
    l.map_or("none".into(), |l| l.to_string())
}

fn fmt_dur(d: Duration) -> String {
    let s = d.as_secs();
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

fn report(e: &PrintEvent) {
    match e {
        PrintEvent::LinkCheck { message, too_slow, .. } => {
            if *too_slow {
                eprintln!("warning: {message}");
            } else {
                eprintln!("{message}");
            }
        }
        PrintEvent::LayerFinished(p) => eprintln!(
            "layer {} of {} ({:.1} %), elapsed {}, ETA {}, link {:.1} KB/s, {} ahead",
            p.layer,
            p.total,
            p.percent,
            fmt_dur(p.elapsed),
            p.eta.map_or("?".into(), fmt_dur),
            p.throughput_bps / 1e3,
            p.ahead
        ),
        PrintEvent::Paused(why) => eprintln!("paused: {why}"),
        PrintEvent::Resumed => eprintln!("resumed"),
        PrintEvent::PrinterError(why) => eprintln!("printer error: {why}"),
        PrintEvent::Reconnecting { attempt, reason } => {
            eprintln!("link lost ({reason}); reconnect attempt {attempt}")
        }
        PrintEvent::Reconnected { next, last_finished } => {
            eprintln!(
                "reconnected: printer finished layer {}, sending from layer {next}",
                fmt_layer(*last_finished)
            )
        }
        PrintEvent::NotAnswering { waiting_for, silent } => {
            eprintln!("printer not answering for {:.1} s (waiting for {waiting_for})", silent.as_secs_f64())
        }
        PrintEvent::Answering { silent } => {
            eprintln!("printer answering again after {:.1} s of silence", silent.as_secs_f64())
        }
        PrintEvent::LayerSent { .. } | PrintEvent::LayerStarted(_) | PrintEvent::FrameResent { .. } => {}
    }
}

/// `lampshade print --driver …` through the one driver interface: connect, check, print.
fn run_driver(args: Args) -> anyhow::Result<()> {
    if !(args.time_scale > 0.0 && args.time_scale.is_finite()) {
        anyhow::bail!("--time-scale {}: must be a finite number > 0", args.time_scale);
    }
    // The printer is named by what reaches it: its port, or its network address.
    let name = match (&args.address, &args.mainboard_id) {
        _ if !args.port.is_empty() => args.port.clone(),
        (Some(a), _) => a.clone(),
        (None, Some(m)) => format!("mainboard {m}"),
        (None, None) => String::new(),
    };
    let mut spec = DriverSpec::new(&name, args.driver, &args.port);
    spec.address = args.address.clone();
    spec.api_key_file = args.api_key_file.clone();
    spec.password_file = args.password_file.clone();
    spec.user = args.user.clone();
    spec.mainboard_id = args.mainboard_id.clone();
    spec.discovery = std::net::SocketAddr::new(args.discovery_address, args.discovery_port);
    spec.sdcp.protocol = args.protocol;
    spec.sdcp.broker =
        lampshade::printer::sdcp::broker::BrokerConfig::parse(&args.broker, args.broker_listen)
            .map_err(|e| anyhow::anyhow!("--broker: {e}"))?;
    spec.sdcp.serve = args.serve;
    spec.baud = args.baud;
    spec.storage = args.storage.clone();
    spec.storage_reattach = args.storage_reattach.clone();
    spec.framebuffer = args.framebuffer.clone();
    spec.fb_geometry = args.fb_geometry.clone();
    spec.time_scale = args.time_scale;
    if let Some(key) = &args.printer {
        let profiles = super::printers::profiles_with(args.config.as_deref())?;
        let p = profiles.printer(key)?;
        spec.expected_model = Some(key.clone());
        spec.expected_resolution = Some((p.resolution_px[0], p.resolution_px[1]));
        spec.expected_format = Some(p.format);
    }
    if args.driver == DriverKind::Direct && args.resume && args.record.is_none() {
        // The host is the controller: without its record nothing proves where the print is.
        anyhow::bail!("--driver direct --resume needs --record FILE, the record the first run kept");
    }
    let mut job = JobFile::open(&job_id_for(&args.job), &args.job)?;
    if let Some(record) = &args.record {
        job = job.with_record(record);
    }
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let mut d = lampshade::printer::open_driver(spec)?;
        let info = d.connect().await?;
        eprintln!(
            "{} printer {} (firmware {}) on {}{}",
            d.kind(),
            if info.model.is_empty() { "?" } else { &info.model },
            if info.firmware.is_empty() { "?" } else { &info.firmware },
            d.name(),
            info.resolution.map_or(String::new(), |(x, y)| format!(": {x}x{y} px"))
        );
        // A job for another printer would print garbage: refuse before anything is sent.
        if let Err(e) = d.check(&job).await {
            d.close().await;
            return Err(e.into());
        }
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (control, control_rx) = driver::control_channel();
        let shutdown = driver::CancellationToken::new();
        let ctrl = control.clone();
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                eprintln!("stopping the print…");
                let _ = ctrl.send(driver::Control::Stop);
            }
        });
        let reporter = tokio::spawn(async move {
            while let Some(e) = rx.recv().await {
                report_driver(&e);
            }
        });
        let start = if args.resume { driver::Start::Resume { next: 0 } } else { driver::Start::Beginning };
        let outcome = d.print(&job, start, tx, control_rx, shutdown).await;
        drop(control);
        d.close().await;
        let _ = reporter.await;
        match outcome? {
            Outcome::Finished => {
                eprintln!("finished: {} layers", job.layers);
                Ok(())
            }
            Outcome::Detached { last_finished } => {
                anyhow::bail!("let go of the print after layer {}", fmt_layer(last_finished))
            }
            Outcome::Stopped { last_finished } => {
                anyhow::bail!("stopped after layer {}", fmt_layer(last_finished))
            }
            Outcome::Interrupted { last_finished, reason } => {
                anyhow::bail!("interrupted after layer {}: {reason}", fmt_layer(last_finished))
            }
        }
    })
}

fn report_driver(e: &DriverEvent) {
    match e {
        DriverEvent::LayerFinished(p) => eprintln!(
            "layer {} of {} ({:.1} %), elapsed {}, ETA {}",
            p.layer,
            p.total,
            100.0 * p.layer as f64 / p.total.max(1) as f64,
            fmt_dur(p.elapsed),
            p.eta.map_or("?".into(), fmt_dur)
        ),
        DriverEvent::Paused { reason, printer_error: true } => eprintln!("printer error, paused: {reason}"),
        DriverEvent::Paused { reason, .. } => eprintln!("paused: {reason}"),
        DriverEvent::Resumed => eprintln!("resumed"),
        DriverEvent::LinkLost { attempt, reason } => {
            eprintln!("link lost ({reason}); reconnect attempt {attempt}")
        }
        DriverEvent::Reconnected => eprintln!("reconnected"),
        DriverEvent::Note(what) => eprintln!("{what}"),
        DriverEvent::Ended { how } => eprintln!("the print ended: {how}"),
        DriverEvent::AtPrinter { path } => {
            eprintln!("the job file is on the printer's drive: {}", path.display())
        }
        DriverEvent::Connected(_) | DriverEvent::LayerStarted(_) => {}
    }
}
