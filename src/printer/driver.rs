//! One driver interface for every printer back end.
//!
//! A back end is either *file + control* (the job file goes to the printer's storage, the printer
//! prints it on its own clock and the host follows: `chitu-serial`, `sdcp`), *direct drive* (the
//! host is the controller: it shows each mask and moves Z itself: `direct`), or the project's own
//! framed protocol (`lampshade`), or *file only* (`storage`: a printer with no link, the job file
//! on its drive and the operator's word on how the print went). The farm sees the same outcomes
//! whatever the back end.
//!
//! Architecture invariant: drivers know job files (through `slice::format`) and layers, never meshes or the drop
//! folder. Everything here is async; shutdown is a [`CancellationToken`], never a polled flag.

use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio::sync::mpsc;
pub use tokio_util::sync::CancellationToken;

/// Which back end drives a printer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DriverKind {
    /// The project's framed layer protocol over serial (firmware that adopts it; the mock).
    #[default]
    Lampshade,
    /// A ChiTu mainboard over its UART, the job file on a USB drive the host provides (mariner's way).
    ChituSerial,
    /// A networked ChiTu mainboard over UDP port 3000: the job file uploaded with `M28`.
    ChituNetwork,
    /// The host drives the printer: masks on a Linux framebuffer, Z and light by G-code to a board.
    Direct,
    /// An Elegoo network printer speaking SDCP V3: WebSocket control, HTTP upload.
    Sdcp,
    /// A printer with no link (stick-fed): the job file goes to its drive, the operator starts the
    /// print at the printer and says how it went.
    Storage,
    /// A Prusa SL1 / SL1S over PrusaLink's legacy HTTP API: multipart upload, polled status.
    Prusalink,
}

impl DriverKind {
    /// Every back end, in the order `lampshade printers` lists them.
    pub const ALL: [DriverKind; 7] = [
        DriverKind::Lampshade,
        DriverKind::ChituSerial,
        DriverKind::ChituNetwork,
        DriverKind::Direct,
        DriverKind::Sdcp,
        DriverKind::Storage,
        DriverKind::Prusalink,
    ];

    /// The name used in the config and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            DriverKind::Lampshade => "lampshade",
            DriverKind::ChituSerial => "chitu-serial",
            DriverKind::ChituNetwork => "chitu-network",
            DriverKind::Direct => "direct",
            DriverKind::Sdcp => "sdcp",
            DriverKind::Storage => "storage",
            DriverKind::Prusalink => "prusalink",
        }
    }

    /// One line on what the back end needs.
    pub fn describe(self) -> &'static str {
        match self {
            DriverKind::Lampshade => "framed layer protocol over a serial port (`port`, `baud`)",
            DriverKind::ChituSerial => {
                "ChiTu board over its UART (`port`, `baud` 115200) + USB-drive storage directory (`storage`, optional `storage_reattach`)"
            }
            DriverKind::ChituNetwork => {
                "networked ChiTu board over UDP (`address` host or host:port, port 3000 when left out); no authentication: keep it on its own segment"
            }
            DriverKind::Direct => {
                "host-driven: masks on a framebuffer (`framebuffer`), Z and light by G-code to a Marlin/Klipper board (`port`)"
            }
            DriverKind::Sdcp => {
                "Elegoo network printer, SDCP V3 (`address` host[:port], or `mainboard_id` found by discovery on `discovery_port`)"
            }
            DriverKind::Storage => {
                "no link (stick-fed): job file copied to the printer's drive (`storage`, optional `storage_reattach`); the operator starts it and reports `lampshade printed|failed ID`"
            }
            DriverKind::Prusalink => {
                "Prusa SL1/SL1S over PrusaLink (`address` host[:port], `api_key_file`, or `password_file` with `user`, default maker)"
            }
        }
    }
}

/// A driver name no back end has.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown driver `{0}` (known: lampshade, chitu-serial, chitu-network, direct, sdcp, storage, prusalink)"
)]
pub struct UnknownDriver(pub String);

impl std::str::FromStr for DriverKind {
    type Err = UnknownDriver;
    /// A name as written in the config or on the command line (`chitu` is `chitu-serial`).
    fn from_str(s: &str) -> Result<DriverKind, UnknownDriver> {
        match s.to_ascii_lowercase().as_str() {
            "lampshade" => Ok(DriverKind::Lampshade),
            "chitu-serial" | "chitu" => Ok(DriverKind::ChituSerial),
            "chitu-network" => Ok(DriverKind::ChituNetwork),
            "direct" => Ok(DriverKind::Direct),
            "sdcp" => Ok(DriverKind::Sdcp),
            "storage" => Ok(DriverKind::Storage),
            "prusalink" => Ok(DriverKind::Prusalink),
            _ => Err(UnknownDriver(s.to_string())),
        }
    }
}

impl std::fmt::Display for DriverKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A sliced job as a driver receives it: the file and what its header says.
#[derive(Clone, Debug, PartialEq)]
pub struct JobFile {
    /// Id of this print (job id plus copy), recorded by the printer where it can, so a restart can
    /// ask about exactly this print.
    pub print_id: String,
    /// The job file (any format [`crate::slice::format::open`] reads).
    pub path: PathBuf,
    /// The file's format, as its bytes say.
    pub format: crate::slice::format::FileFormat,
    /// Layers in the file.
    pub layers: u32,
    /// Display resolution the file was sliced for (x, y).
    pub resolution: (u32, u32),
    /// Machine name in the file's header.
    pub machine: String,
    /// Where a host-driven back end keeps its durable record of this print (given by the caller,
    /// who owns the place; `None`: no record, and the caller's [`Start`] is the only proof).
    pub record: Option<PathBuf>,
}

impl JobFile {
    /// Read the header of the job file at `path` (and index its layers).
    pub fn open(print_id: &str, path: &Path) -> Result<JobFile, DriverError> {
        let r = crate::slice::format::open(path)
            .map_err(|e| DriverError::new("job", ErrorKind::Job, e.to_string()))?;
        let h = r.header();
        Ok(JobFile {
            print_id: print_id.to_string(),
            path: path.to_path_buf(),
            format: h.format,
            layers: r.layer_count(),
            resolution: (h.resolution_px[0], h.resolution_px[1]),
            machine: h.printer_name.clone(),
            record: None,
        })
    }

    /// The same job, its print's record kept at `path`.
    pub fn with_record(mut self, path: impl Into<PathBuf>) -> JobFile {
        self.record = Some(path.into());
        self
    }
}

/// What a printer says it is when a driver connects.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct PrinterInfo {
    /// Model or machine name, as far as the printer tells it.
    pub model: String,
    /// Firmware version.
    pub firmware: String,
    /// Display resolution (x, y), when the printer or its config tells it.
    pub resolution: Option<(u32, u32)>,
    /// Anything else worth a log line.
    pub detail: String,
}

/// Where a print starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Start {
    /// A new print from layer 0 (the printer must not be mid-job).
    Beginning,
    /// Go on with a print the printer holds (or, for direct drive, the host's proven record):
    /// `next` is the first layer not proven finished.
    Resume {
        /// First layer to print.
        next: u32,
    },
}

/// Progress after a finished layer.
#[derive(Clone, Debug, PartialEq)]
pub struct Progress {
    /// Layers finished (k of N, 1-based: layer index k-1 just finished).
    pub layer: u32,
    /// Layers in the job.
    pub total: u32,
    /// Since this driver started following the print.
    pub elapsed: Duration,
    /// Estimated time left.
    pub eta: Option<Duration>,
}

impl Progress {
    /// Index of the layer that just finished.
    pub fn index(&self) -> u32 {
        self.layer.saturating_sub(1)
    }
}

/// What a print reports while it runs.
#[derive(Clone, Debug, PartialEq)]
pub enum DriverEvent {
    /// Connected; what the printer said it is.
    Connected(PrinterInfo),
    /// A layer started exposing.
    LayerStarted(u32),
    /// A layer is exposed and lifted.
    LayerFinished(Progress),
    /// The print is paused: by request, or by the printer (`printer_error`, in its own words).
    Paused {
        /// Why, in the printer's words where it said something.
        reason: String,
        /// True when the printer paused itself on an error.
        printer_error: bool,
    },
    /// The print goes on after a pause.
    Resumed,
    /// The link was lost; the driver reconnects with back-off.
    LinkLost {
        /// Attempt number.
        attempt: u32,
        /// Why.
        reason: String,
    },
    /// The link is back; the driver follows the print again.
    Reconnected,
    /// Something worth a log line (resends, slow link, storage copy).
    Note(String),
    /// The job file is on the printer's drive at `path`, verified: the print waits for the operator
    /// to start it at the printer and to say how it went ([`Control::Printed`] or [`Control::Stop`]).
    AtPrinter {
        /// Where the file is, as the host sees the drive.
        path: PathBuf,
    },
    /// The printer no longer prints the job and the driver judged it finished (the
    /// [`Outcome::Finished`] follows); how it was judged, for the job's record.
    Ended {
        /// The evidence, in words.
        how: String,
    },
}

/// A request to a running print.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Control {
    /// Pause after the layer exposing now.
    Pause,
    /// Resume (also after a printer error has been cleared).
    Resume,
    /// Stop the print on the printer (operator cancel; at a printer with no link: it failed there).
    Stop,
    /// The operator says the print came out (a printer with no link cannot tell; other back ends
    /// follow their printer and ignore it).
    Printed,
}

/// How a print ended without a driver error.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// Every layer finished.
    Finished,
    /// Shutdown: the driver let go; the printer holds the print (paused after a layer, or printing
    /// on its own) for the next start to prove and go on with.
    Detached {
        /// Last layer known finished.
        last_finished: Option<u32>,
    },
    /// Stopped through [`Control::Stop`].
    Stopped {
        /// Last layer finished.
        last_finished: Option<u32>,
    },
    /// The printer cannot prove where it is (rebooted, lost the job): never continued blind.
    Interrupted {
        /// Last layer known finished.
        last_finished: Option<u32>,
        /// What happened.
        reason: String,
    },
}

/// What kind of failure a [`DriverError`] is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    /// The printer could not be reached or did not answer like the back end expects.
    Connect,
    /// The printer is not the one the job was sliced for (model, resolution).
    Mismatch,
    /// The job file could not be put where the printer reads it (missing, full, read-only).
    Storage,
    /// The framebuffer is missing or unusable.
    Display,
    /// The link was lost and reconnecting gave up.
    Link,
    /// The printer refused a command.
    Refused,
    /// The job file cannot be read.
    Job,
}

/// A driver failure, naming the printer and the problem.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{printer}: {message}")]
pub struct DriverError {
    /// Configured printer name (or the port when there is none).
    pub printer: String,
    /// What kind of failure.
    pub kind: ErrorKind,
    /// What went wrong, in words.
    pub message: String,
    /// Last layer finished before it did.
    pub last_finished: Option<u32>,
}

impl DriverError {
    /// A failure of `printer` with no layer finished.
    pub fn new(printer: impl Into<String>, kind: ErrorKind, message: impl Into<String>) -> DriverError {
        DriverError { printer: printer.into(), kind, message: message.into(), last_finished: None }
    }

    /// The same, with the last layer finished.
    pub fn after(mut self, last_finished: Option<u32>) -> DriverError {
        self.last_finished = last_finished;
        self
    }
}

/// What a printer proves about a print after the daemon restarted.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Proof {
    /// It holds the print; the last layer it finished (`None`: none yet).
    Holds(Option<u32>),
    /// The print finished while the daemon was down (judged by [`crate::printer::ends::judge`]).
    Finished {
        /// How the end was judged, for the job's record.
        how: String,
    },
    /// It does not hold the print (another job, rebooted since, unknown).
    Nothing,
}

/// Where drivers send events; unbounded so a link never waits on a slow listener.
pub type EventSender = mpsc::UnboundedSender<DriverEvent>;
/// Where a running print takes requests from.
pub type ControlReceiver = mpsc::UnboundedReceiver<Control>;

/// A control sender and the receiver to pass to [`PrinterDriver::print`].
pub fn control_channel() -> (mpsc::UnboundedSender<Control>, ControlReceiver) {
    mpsc::unbounded_channel()
}

/// The reconnect schedule every back end (and the lampshade session under its driver) follows after
/// a lost link: each attempt announced (as [`DriverEvent::LinkLost`]), waits doubling from the first
/// up to 2 s, given up after the spec's `reconnect_for`.
#[derive(Debug)]
pub(crate) struct Backoff {
    since: tokio::time::Instant,
    wait: Duration,
    limit: Duration,
    attempt: u32,
}

impl Backoff {
    /// A schedule starting now, first waiting `first`, for at most `limit`.
    pub fn new(first: Duration, limit: Duration) -> Backoff {
        Backoff { since: tokio::time::Instant::now(), wait: first, limit, attempt: 0 }
    }

    /// Count the next attempt; its number, from 1.
    pub(crate) fn next_attempt(&mut self) -> u32 {
        self.attempt += 1;
        self.attempt
    }

    /// Count the next attempt and tell the farm why the link is down.
    pub(crate) fn announce(&mut self, events: &EventSender, reason: &str) {
        let attempt = self.next_attempt();
        let _ = events.send(DriverEvent::LinkLost { attempt, reason: reason.to_string() });
    }

    /// True once the time for reconnecting has run out.
    pub(crate) fn exhausted(&self) -> bool {
        self.since.elapsed() >= self.limit
    }

    /// Wait before the next attempt; false when `shutdown` fired first.
    pub async fn pause(&mut self, shutdown: &CancellationToken) -> bool {
        tokio::select! {
            _ = shutdown.cancelled() => false,
            _ = self.wait() => true,
        }
    }

    /// Wait before the next attempt, where the caller's own cancellation covers shutdown.
    pub async fn wait(&mut self) {
        tokio::time::sleep(self.wait).await;
        self.wait = (self.wait * 2).min(Duration::from_secs(2));
    }
}

/// Refuse a job sliced for another display, naming both resolutions.
pub(crate) fn check_resolution(printer: &str, info: &PrinterInfo, job: &JobFile) -> Result<(), DriverError> {
    match info.resolution {
        Some(r) if r != job.resolution => Err(DriverError::new(
            printer,
            ErrorKind::Mismatch,
            format!(
                "{} is sliced for {}x{} px but the printer ({}) has {}x{} px",
                job.path.display(),
                job.resolution.0,
                job.resolution.1,
                if info.model.is_empty() { "unknown model" } else { &info.model },
                r.0,
                r.1
            ),
        )),
        _ => Ok(()),
    }
}

/// Refuse a job sliced for another display than the one `spec` is configured with (for back ends
/// whose printer cannot tell its own: ChiTu boards, G-code boards).
pub(crate) fn check_configured_resolution(spec: &DriverSpec, job: &JobFile) -> Result<(), DriverError> {
    let configured = PrinterInfo {
        model: spec.expected_model.clone().unwrap_or_else(|| "configured profile".into()),
        resolution: spec.expected_resolution,
        ..PrinterInfo::default()
    };
    check_resolution(&spec.name, &configured, job)
}

/// Refuse a job file the printer cannot open: one not in the format its profile names, or in none of
/// the formats this back end's printers read (`reads`; empty: any).
pub(crate) fn check_file_format(
    spec: &DriverSpec,
    reads: &[crate::slice::format::Format],
    job: &JobFile,
) -> Result<(), DriverError> {
    let got = job.format.format;
    let refuse = |why: String| {
        Err(DriverError::new(
            &spec.name,
            ErrorKind::Mismatch,
            format!("{} is a {got} file: {why}", job.path.display()),
        ))
    };
    if let Some(want) = spec.expected_format.filter(|&w| w != got) {
        return refuse(format!(
            "the printer's profile says it opens {want} files; slice the job for this printer"
        ));
    }
    if !reads.is_empty() && !reads.contains(&got) {
        let names: Vec<String> = reads.iter().map(|f| f.to_string()).collect();
        return refuse(format!("{} printers open only {}", spec.kind, names.join(", ")));
    }
    Ok(())
}

/// One printer as the farm and `lampshade print` drive it, whatever the back end.
#[async_trait::async_trait]
pub trait PrinterDriver: Send {
    /// The printer's configured name (used in every error).
    fn name(&self) -> &str;

    /// Which back end this is.
    fn kind(&self) -> DriverKind;

    /// Open the link and identify the printer.
    async fn connect(&mut self) -> Result<PrinterInfo, DriverError>;

    /// Refuse a job this printer cannot print (model, resolution, storage), before anything is sent.
    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError>;

    /// Print `job`, reporting on `events`, obeying `control`, letting go when `shutdown` fires
    /// ([`Outcome::Detached`]). A printer error pauses the print (an event) and waits for it to clear
    /// or for [`Control::Resume`] / [`Control::Stop`]; a lost link is reconnected with back-off.
    async fn print(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError>;

    /// What the printer proves about print `print_id` after a restart; `recorded` is the last
    /// layer the host's own state says finished (the proof for a host-driven printer).
    async fn proof_of(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Proof, DriverError>;

    /// Close the link and release the port (idempotent).
    async fn close(&mut self);
}

/// Everything a back end needs to reach one printer; the farm fills it from `[[printer]]`, the
/// command line from its flags.
#[derive(Clone, Debug, PartialEq)]
pub struct DriverSpec {
    /// Printer name, for errors and logs.
    pub name: String,
    /// Which back end.
    pub kind: DriverKind,
    /// Serial port: the framed link, the ChiTu UART, or the direct-drive motion board (empty for `sdcp`).
    pub port: PathBuf,
    /// `sdcp`, `chitu-network`: the printer's address, `host` or `host:port` (port 3030 for sdcp,
    /// 3000 for chitu-network when left out); `prusalink`: its web address (port 80 when left out).
    pub address: Option<String>,
    /// `prusalink`: the file holding the printer's API key (first line).
    pub api_key_file: Option<PathBuf>,
    /// `prusalink`: the file holding the printer's HTTP Digest password (first line).
    pub password_file: Option<PathBuf>,
    /// `prusalink`: the HTTP Digest user (`maker` when left out).
    pub user: Option<String>,
    /// `sdcp`: the printer's mainboard id (checked on connect; found by discovery without `address`).
    pub mainboard_id: Option<String>,
    /// `sdcp`: where discovery probes go (the limited broadcast, port 3000, by default).
    pub discovery: std::net::SocketAddr,
    /// `sdcp`: the version (read from the printer when not set) and V1's broker and file server.
    pub sdcp: crate::printer::sdcp::SdcpOptions,
    /// Line rate.
    pub baud: u32,
    /// `chitu-serial`, `storage`: the directory the printer sees as its drive.
    pub storage: Option<PathBuf>,
    /// `chitu-serial`, `storage`: shell command run after the storage changed (re-attach the gadget).
    pub storage_reattach: Option<String>,
    /// `direct`: the framebuffer device (or a file standing in for one).
    pub framebuffer: Option<PathBuf>,
    /// `direct`: framebuffer geometry `WxHxBPP` when it cannot be read from the device.
    pub fb_geometry: Option<String>,
    /// `direct`: G-code that turns the UV light on.
    pub light_on: String,
    /// `direct`: G-code that turns the UV light off.
    pub light_off: String,
    /// `direct`: multiplies the host's exposure and wait clock (1 = real time; tests run faster).
    pub time_scale: f64,
    /// The model the printer must report, when known (profile key or machine name).
    pub expected_model: Option<String>,
    /// The display the printer must have, when known.
    pub expected_resolution: Option<(u32, u32)>,
    /// The file format the printer's profile says it opens (`None`: not configured, any format the
    /// back end can send).
    pub expected_format: Option<crate::slice::format::Format>,
    /// Keep reconnecting a lost link this long before giving up.
    pub reconnect_for: Duration,
}

impl DriverSpec {
    /// A spec for `kind` on `port` with every optional field at its default.
    pub fn new(name: impl Into<String>, kind: DriverKind, port: impl Into<PathBuf>) -> DriverSpec {
        DriverSpec {
            name: name.into(),
            kind,
            port: port.into(),
            address: None,
            api_key_file: None,
            password_file: None,
            user: None,
            mainboard_id: None,
            discovery: std::net::SocketAddr::new(
                std::net::Ipv4Addr::BROADCAST.into(),
                crate::printer::sdcp::protocol::DISCOVERY_PORT,
            ),
            sdcp: crate::printer::sdcp::SdcpOptions::default(),
            baud: 115_200,
            storage: None,
            storage_reattach: None,
            framebuffer: None,
            fb_geometry: None,
            light_on: "M106 S255".into(),
            light_off: "M107".into(),
            time_scale: 1.0,
            expected_model: None,
            expected_resolution: None,
            expected_format: None,
            reconnect_for: Duration::from_secs(30),
        }
    }
}
