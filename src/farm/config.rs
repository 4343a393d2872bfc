//! `lampshade.toml`: the daemon's settings, parsed strictly (unknown keys and bad values are errors
//! with line and column), and per-job settings (`<stem>.toml` / `job.toml`).

use serde::{Deserialize, Deserializer, Serialize};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Why a config or job-settings file was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: {error}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error (in the message, so not a `source` that a report would print again).
        error: std::io::Error,
    },
    /// A syntax error, unknown key or bad value at a place in the file.
    #[error("{path}:{line}:{column}: {message}")]
    At {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What is wrong there.
        message: String,
    },
    /// A problem not tied to one place (e.g. two printers with one name).
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// A printer's keys that do not fit its driver.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub(crate) enum KeyError {
    /// A network printer given a serial port.
    #[error("printer {0:?}: a network printer (sdcp, chitu-network) is reached by `address`, not `port`")]
    PortOnNetwork(String),
    /// A network printer with no way to reach it.
    #[error(
        "printer {0:?}: driver \"sdcp\" needs `address` (host or host:port) or `mainboard_id` (found by `lampshade discover`); \"chitu-network\" needs `address`"
    )]
    NoAddress(String),
    /// An address that is not a host or host:port.
    #[error("printer {printer:?}: address {address:?} is not a host or host:port")]
    BadAddress {
        /// The printer's name.
        printer: String,
        /// The address as written.
        address: String,
    },
    /// A PrusaLink printer's keys do not fit it.
    #[error("printer {printer:?}: driver \"prusalink\" {why}")]
    Prusalink {
        /// The printer's name.
        printer: String,
        /// What is wrong.
        why: &'static str,
    },
    /// A printer with no link given a serial port.
    #[error(
        "printer {0:?}: a printer with no link (driver \"storage\") is reached by `storage`, not `port`"
    )]
    PortOnStorage(String),
    /// A printer with no link without its drive.
    #[error(
        "printer {0:?}: driver \"storage\" needs `storage` (the directory the printer reads job files from)"
    )]
    NoStorage(String),
    /// A serial back end without its port.
    #[error("printer {printer:?}: driver \"{driver}\" needs `port` (its serial port)")]
    NoPort {
        /// The printer's name.
        printer: String,
        /// Its driver.
        driver: crate::printer::driver::DriverKind,
    },
    /// Network keys on a serial back end.
    #[error(
        "printer {printer:?}: `address`, `mainboard_id`, `protocol` and the discovery keys are for driver \"sdcp\" (`address`, `api_key_file`, `password_file` and `user` for \"prusalink\"), not \"{driver}\""
    )]
    NetworkKeys {
        /// The printer's name.
        printer: String,
        /// Its driver.
        driver: crate::printer::driver::DriverKind,
    },
}

/// 1-based (line, column) of byte offset `at` in `text`.
pub(crate) fn line_column(text: &str, at: usize) -> (usize, usize) {
    let at = at.min(text.len());
    let before = &text[..at];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

fn error_at(path: &Path, text: &str, span: Option<Range<usize>>, message: String) -> ConfigError {
    match span {
        Some(s) => {
            let (line, column) = line_column(text, s.start);
            ConfigError::At { path: path.to_owned(), line, column, message }
        }
        None => ConfigError::Invalid { path: path.to_owned(), message },
    }
}

/// Parse TOML text into `T`, turning toml's errors into ones with line and column.
fn parse_toml<T: serde::de::DeserializeOwned>(path: &Path, text: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| {
        let mut message = e.message().trim().to_string();
        // toml says "floating-point number overflowed" for 1e400: name the number and the problem.
        if let Some(span) = e.span().filter(|_| message.ends_with("number overflowed")) {
            let kind = if message.starts_with("integer") { "a 64-bit integer" } else { "a 64-bit float" };
            let number = text.get(span).unwrap_or("").trim();
            message = format!("{number} is out of range (beyond {kind})");
        }
        error_at(path, text, e.span(), message)
    })
}

/// Whole daemon configuration.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Drop folder and timing.
    pub spool: SpoolConfig,
    /// Defaults for lithophane generation.
    #[serde(default)]
    pub generate: GenerateDefaults,
    /// Size and resource limits.
    #[serde(default)]
    pub limits: Limits,
    /// Where status is served.
    #[serde(default)]
    pub status: StatusConfig,
    /// The web page and REST API.
    #[serde(default)]
    pub http: HttpConfig,
    /// The shared job queue of a farm of several hosts (`[queue]`): off unless `url` or `url_file`.
    #[serde(default)]
    pub queue: QueueConfig,
    /// What happens when a printer fails mid-job.
    #[serde(default)]
    pub on_printer_failure: FailurePolicy,
    /// Seconds SIGTERM may take (keep below the unit's `TimeoutStopSec`).
    #[serde(default = "default_stop_timeout", deserialize_with = "positive_secs")]
    pub stop_timeout_secs: f64,
    /// SDCP V1 printers' broker and file server (`[sdcp]`).
    #[serde(default)]
    pub sdcp: SdcpConfig,
    /// The printers this host drives.
    #[serde(default, rename = "printer")]
    pub printers: Vec<PrinterConfig>,
    /// Material overrides/additions, by name; passed through to the slicer's profiles.
    #[serde(default)]
    pub materials: toml::Table,
    /// Printer-profile overrides/additions, by name; passed through to the slicer's profiles.
    #[serde(default)]
    pub profiles: toml::Table,
}

/// `[sdcp]`: what SDCP V1 printers (MQTT clients that download their jobs) meet on this host.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SdcpConfig {
    /// `embedded` (started by the daemon on `broker_listen`) or `mqtt://host:port` of a broker
    /// running on this host (a V1 printer connects to the host that told it the port).
    #[serde(default = "default_broker")]
    pub broker: String,
    /// Where the embedded broker listens.
    #[serde(default = "default_broker_listen")]
    pub broker_listen: std::net::SocketAddr,
    /// Where the file server listens that printers download jobs from (printers must reach it).
    #[serde(default = "default_serve")]
    pub serve: std::net::SocketAddr,
}

impl Default for SdcpConfig {
    fn default() -> SdcpConfig {
        SdcpConfig {
            broker: default_broker(),
            broker_listen: default_broker_listen(),
            serve: default_serve(),
        }
    }
}

fn default_broker() -> String {
    "embedded".into()
}

fn default_broker_listen() -> std::net::SocketAddr {
    std::net::SocketAddr::new(
        std::net::Ipv4Addr::UNSPECIFIED.into(),
        crate::printer::sdcp::broker::DEFAULT_PORT,
    )
}

fn default_serve() -> std::net::SocketAddr {
    crate::printer::sdcp::DEFAULT_SERVE
}

impl SdcpConfig {
    /// The driver's settings for a printer of `protocol`.
    pub(crate) fn options(
        &self,
        protocol: Option<crate::printer::sdcp::Protocol>,
    ) -> Result<crate::printer::sdcp::SdcpOptions, crate::printer::sdcp::broker::BrokerError> {
        Ok(crate::printer::sdcp::SdcpOptions {
            protocol,
            broker: crate::printer::sdcp::broker::BrokerConfig::parse(&self.broker, self.broker_listen)?,
            serve: self.serve,
        })
    }
}

/// The drop folder and its timing.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SpoolConfig {
    /// Root holding inbox/, work/, done/, failed/.
    pub root: PathBuf,
    /// A file is complete when its size and mtime are unchanged this long.
    #[serde(default = "default_settle", deserialize_with = "positive_secs")]
    pub settle_secs: f64,
    /// An image or surface without its partner fails after this long.
    #[serde(default = "default_pair_timeout", deserialize_with = "positive_secs")]
    pub pair_timeout_secs: f64,
    /// Poll the folder instead of using filesystem events (network shares).
    #[serde(default)]
    pub poll: bool,
    /// Rescan interval: the only trigger in poll mode, a safety net otherwise.
    #[serde(default = "default_poll_interval", deserialize_with = "positive_secs")]
    pub poll_interval_secs: f64,
}

impl SpoolConfig {
    /// Settle time.
    pub fn settle(&self) -> Duration {
        Duration::from_secs_f64(self.settle_secs)
    }
    /// Pair timeout.
    pub(crate) fn pair_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.pair_timeout_secs)
    }
    /// Poll interval.
    pub(crate) fn poll_interval(&self) -> Duration {
        Duration::from_secs_f64(self.poll_interval_secs)
    }
}

/// Grey-to-thickness curve names as written in TOML.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum CurveName {
    /// Thickness linear in grey (paper Eq. 3.8).
    Linear,
    /// Transmitted light linear in brightness.
    BeerLambert,
}

/// Generation defaults, overridable per job.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GenerateDefaults {
    /// Thinnest wall, mm.
    #[serde(deserialize_with = "positive_mm")]
    pub tmin: f64,
    /// Thickest wall, mm.
    #[serde(deserialize_with = "positive_mm")]
    pub tmax: f64,
    /// Grey-to-thickness curve.
    pub curve: CurveName,
    /// Fraction of light 1 mm of resin lets through (beer-lambert only), in (0, 1).
    #[serde(deserialize_with = "unit_fraction")]
    pub transmission_per_mm: f64,
    /// Vertex spacing in mm; absent = one vertex per mapped pixel, no closer than `min_spacing_mm`.
    #[serde(default, deserialize_with = "optional_positive_mm")]
    pub spacing_mm: Option<f64>,
    /// Floor of the vertex spacing in mm (finer photos are area-averaged down to it).
    #[serde(default = "default_min_spacing_mm", deserialize_with = "positive_mm")]
    pub min_spacing_mm: f64,
    /// The flat map: `paper` (Eq. 3.1–3.5) or `conformal` (angle-preserving).
    #[serde(default)]
    pub flatten: crate::litho::Flattening,
}

fn default_min_spacing_mm() -> f64 {
    crate::litho::DEFAULT_MIN_SPACING_MM
}

impl Default for GenerateDefaults {
    fn default() -> Self {
        Self {
            tmin: crate::litho::DEFAULT_TMIN_MM,
            tmax: crate::litho::DEFAULT_TMAX_MM,
            curve: CurveName::Linear,
            transmission_per_mm: crate::litho::DEFAULT_TRANSMISSION_PER_MM,
            spacing_mm: None,
            min_spacing_mm: default_min_spacing_mm(),
            flatten: crate::litho::Flattening::Paper,
        }
    }
}

/// Size and resource limits.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Refuse surfaces (after refinement) with more triangles.
    #[serde(deserialize_with = "positive_usize")]
    pub max_triangles: usize,
    /// Refuse images with more pixels.
    #[serde(deserialize_with = "positive_u64")]
    pub max_pixels: u64,
    /// Generate/slice jobs running at once (at most).
    #[serde(deserialize_with = "positive_usize")]
    pub workers: usize,
    /// Memory the worker pool may use, MiB; jobs start only while their estimate fits.
    #[serde(deserialize_with = "positive_u64")]
    pub memory_budget_mb: u64,
    /// Thinnest wall a job may ask for, mm.
    #[serde(deserialize_with = "positive_mm")]
    pub min_wall_mm: f64,
    /// Thickest wall a job may ask for, mm.
    #[serde(deserialize_with = "positive_mm")]
    pub max_wall_mm: f64,
    /// Most copies one job may ask for.
    #[serde(deserialize_with = "positive_u32")]
    pub max_copies: u32,
    /// Largest job-settings file (`<stem>.toml`, `job.toml`), bytes.
    #[serde(deserialize_with = "positive_u64")]
    pub max_settings_bytes: u64,
    /// Largest surface file, bytes; absent = a binary STL of `max_triangles` (84 + 50·n).
    pub max_surface_bytes: Option<u64>,
    /// Largest image file, bytes (pixels are capped by `max_pixels` as well).
    #[serde(deserialize_with = "positive_u64")]
    pub max_image_bytes: u64,
    /// A job is admitted to generation only while the spool's disk has this much free, MiB (0: never
    /// wait).
    pub min_free_mb: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_triangles: 4_000_000,
            max_pixels: 50_000_000,
            workers: 2,
            memory_budget_mb: 2048,
            min_wall_mm: 0.5,
            max_wall_mm: 6.0,
            max_copies: 20,
            max_settings_bytes: 8192,
            max_surface_bytes: None,
            max_image_bytes: 256 << 20,
            min_free_mb: 256,
        }
    }
}

/// Where `lampshade status` finds the daemon's state.
#[derive(Clone, Debug, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StatusConfig {
    /// status.json, rewritten atomically on every change.
    pub file: Option<PathBuf>,
    /// A unix socket answering each connection with the status JSON.
    pub socket: Option<PathBuf>,
}

/// The web page and REST API (`[http]`): off unless `listen` is set.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct HttpConfig {
    /// Address and port to listen on, e.g. `127.0.0.1:8420`; absent, no HTTP server runs.
    pub listen: Option<std::net::SocketAddr>,
    /// File holding the bearer token (absent: systemd's `$CREDENTIALS_DIRECTORY/http-token`, if any).
    pub token_file: Option<PathBuf>,
    /// Seconds a client may take to send a request's headers, and may stay idle between requests.
    #[serde(default = "default_header_timeout", deserialize_with = "positive_secs")]
    pub header_timeout_secs: f64,
    /// The longest pause inside a request body (an upload), seconds.
    #[serde(default = "default_body_timeout", deserialize_with = "positive_secs")]
    pub body_timeout_secs: f64,
    /// Connections at once, event streams included (fewer if the daemon runs short of descriptors).
    #[serde(default = "default_max_connections", deserialize_with = "positive_usize")]
    pub max_connections: usize,
    /// Connections at once from one client address (behind a reverse proxy: all of them).
    #[serde(default = "default_max_connections_per_address", deserialize_with = "positive_usize")]
    pub max_connections_per_address: usize,
}

impl Default for HttpConfig {
    fn default() -> Self {
        HttpConfig {
            listen: None,
            token_file: None,
            header_timeout_secs: default_header_timeout(),
            body_timeout_secs: default_body_timeout(),
            max_connections: default_max_connections(),
            max_connections_per_address: default_max_connections_per_address(),
        }
    }
}

impl HttpConfig {
    /// `header_timeout_secs` as a duration.
    pub fn header_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.header_timeout_secs)
    }

    /// `body_timeout_secs` as a duration.
    pub fn body_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.body_timeout_secs)
    }
}

fn default_header_timeout() -> f64 {
    10.0
}
fn default_body_timeout() -> f64 {
    30.0
}
fn default_max_connections() -> usize {
    1024
}
fn default_max_connections_per_address() -> usize {
    512
}

/// Where a farm's hosts share their jobs (`[queue]`). Absent, the daemon keeps its own spool queue.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct QueueConfig {
    /// `postgres://user@host:port/db`; kept out of the config by `url_file` or systemd's
    /// `LoadCredential=queue-url`.
    pub url: Option<String>,
    /// File holding the URL (absent: `$CREDENTIALS_DIRECTORY/queue-url`, if that exists).
    pub url_file: Option<PathBuf>,
    /// The database schema the farm's tables live in (several farms may share one database).
    #[serde(default = "default_queue_schema")]
    pub schema: String,
    /// This host's name in the queue (absent: the machine's host name).
    pub host: Option<String>,
    /// How long a claim holds without a renewal; a host renews every third of it.
    #[serde(default = "default_lease", deserialize_with = "positive_secs")]
    pub lease_secs: f64,
}

impl Default for QueueConfig {
    fn default() -> Self {
        QueueConfig {
            url: None,
            url_file: None,
            schema: default_queue_schema(),
            host: None,
            lease_secs: default_lease(),
        }
    }
}

fn default_queue_schema() -> String {
    "lampshade".into()
}

fn default_lease() -> f64 {
    15.0
}

impl QueueConfig {
    /// The database URL: `url`, else the contents of `url_file`, else systemd's credential; `None`
    /// when the farm runs on its own spool queue.
    pub(crate) fn resolved_url(&self) -> Result<Option<String>, ConfigError> {
        if let Some(u) = &self.url {
            return Ok(Some(u.clone()));
        }
        let path = match &self.url_file {
            Some(p) => p.clone(),
            None => match std::env::var_os("CREDENTIALS_DIRECTORY") {
                Some(d) if Path::new(&d).join("queue-url").exists() => Path::new(&d).join("queue-url"),
                _ => return Ok(None),
            },
        };
        let text = std::fs::read_to_string(&path).map_err(|error| ConfigError::Read { path, error })?;
        Ok(Some(text.trim().to_string()))
    }

    /// This host's name in the queue.
    pub(crate) fn host_name(&self) -> String {
        self.host.clone().unwrap_or_else(|| {
            nix::unistd::gethostname()
                .ok()
                .and_then(|h| h.into_string().ok())
                .unwrap_or_else(|| "host".into())
        })
    }
}

/// What a failed print does with its job.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FailurePolicy {
    /// Put the job back in the queue for the next printer that fits.
    #[default]
    Requeue,
    /// Move the job to failed/.
    Fail,
}

/// One printer on this host.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PrinterConfig {
    /// Name used in job settings and status.
    pub name: String,
    /// Back end: `lampshade` (framed protocol, default), `chitu-serial`, `direct`, `sdcp`, `prusalink`
    /// or `storage`.
    #[serde(default)]
    pub driver: crate::printer::driver::DriverKind,
    /// Serial port: the printer's link, a ChiTu board's UART, or a direct-drive motion board
    /// (a udev symlink such as /dev/lampshade-saturn-1 is best). Every driver but `sdcp` and
    /// `storage` needs it.
    #[serde(default)]
    pub port: Option<PathBuf>,
    /// `sdcp`: the printer's address, `host` or `host:port` (port 3030 when left out);
    /// `prusalink`: its web address, `host` or `host:port` (port 80 when left out).
    #[serde(default)]
    pub address: Option<String>,
    /// `prusalink`: file whose first line is the printer's API key (X-Api-Key).
    #[serde(default)]
    pub api_key_file: Option<PathBuf>,
    /// `prusalink`: file whose first line is the printer's HTTP Digest password.
    #[serde(default)]
    pub password_file: Option<PathBuf>,
    /// `prusalink`: the HTTP Digest user (default `maker`, PrusaLink's).
    #[serde(default)]
    pub user: Option<String>,
    /// `sdcp`: the printer's mainboard id; without `address` the printer is found by discovery.
    #[serde(default)]
    pub mainboard_id: Option<String>,
    /// `sdcp`: the version, `v1` or `v3` (read from the printer's discovery answer when left out).
    #[serde(default, deserialize_with = "sdcp_protocol")]
    pub protocol: Option<crate::printer::sdcp::Protocol>,
    /// `[sdcp]`, copied here when the config is read (what a V1 printer's driver needs).
    #[serde(skip)]
    pub sdcp: SdcpConfig,
    /// `sdcp`: the UDP port discovery probes go to (default 3000).
    #[serde(default)]
    pub discovery_port: Option<u16>,
    /// `sdcp`: where discovery probes go (default the local segment's broadcast, 255.255.255.255).
    #[serde(default)]
    pub discovery_address: Option<std::net::IpAddr>,
    /// `chitu-serial`, `storage`: the directory the printer sees as its drive.
    #[serde(default)]
    pub storage: Option<PathBuf>,
    /// `chitu-serial`, `storage`: command run (by `sh -c`) after the storage changed, e.g. re-binding
    /// the gadget.
    #[serde(default)]
    pub storage_reattach: Option<String>,
    /// `direct`: the framebuffer the masks are shown on (`/dev/fb0`).
    #[serde(default)]
    pub framebuffer: Option<PathBuf>,
    /// `direct`: framebuffer geometry `WxHxBPP`, only for a file standing in for a device.
    #[serde(default)]
    pub fb_geometry: Option<String>,
    /// `direct`: G-code that turns the UV light on (default `M106 S255`).
    #[serde(default)]
    pub light_on: Option<String>,
    /// `direct`: G-code that turns the UV light off (default `M107`).
    #[serde(default)]
    pub light_off: Option<String>,
    /// `direct`: multiplies the host's exposure clock (1 = real time; the demo and tests run faster).
    #[serde(default = "one")]
    pub time_scale: f64,
    /// Line rate.
    #[serde(default = "default_baud", deserialize_with = "positive_u32")]
    pub baud: u32,
    /// Printer profile name (built-in or from `[profiles]`).
    pub profile: String,
    /// Resin loaded.
    pub material: String,
    /// Per-printer profile overrides (fields of a `[profiles.*]` entry), applied to this printer only.
    #[serde(default)]
    pub overrides: toml::Table,
}

impl PrinterConfig {
    /// What reaches the printer, for status lines and logs: its serial port, network address, or
    /// (no link) its drive.
    pub(crate) fn endpoint(&self) -> PathBuf {
        match (&self.port, &self.address, &self.mainboard_id) {
            (Some(p), _, _) => p.clone(),
            (None, Some(a), _) if self.driver == crate::printer::driver::DriverKind::ChituNetwork => {
                PathBuf::from(crate::printer::chitu_network::board_address(a))
            }
            (None, Some(a), _) if self.driver == crate::printer::driver::DriverKind::Prusalink => {
                PathBuf::from(crate::printer::prusalink::client::base_url(a))
            }
            (None, Some(a), _) => PathBuf::from(crate::printer::sdcp::server_of(a)),
            (None, None, Some(m)) => PathBuf::from(format!("mainboard {m}")),
            (None, None, None) => self.storage.clone().unwrap_or_default(),
        }
    }

    /// Whether the keys fit the driver: what it needs is there, what belongs to another is not.
    pub(crate) fn check_keys(&self) -> Result<(), KeyError> {
        use crate::printer::driver::DriverKind;
        let name = || self.name.clone();
        let network = self.address.is_some()
            || self.mainboard_id.is_some()
            || self.discovery_port.is_some()
            || self.discovery_address.is_some();
        if self.protocol.is_some() && self.driver != DriverKind::Sdcp {
            return Err(KeyError::NetworkKeys { printer: name(), driver: self.driver });
        }
        let prusalink_keys =
            self.api_key_file.is_some() || self.password_file.is_some() || self.user.is_some();
        if prusalink_keys && self.driver != DriverKind::Prusalink {
            return Err(KeyError::NetworkKeys { printer: name(), driver: self.driver });
        }
        match self.driver {
            DriverKind::Prusalink => {
                let why = |why| Err(KeyError::Prusalink { printer: name(), why });
                if self.port.is_some() {
                    return why("is reached by `address`, not `port`");
                }
                if self.mainboard_id.is_some()
                    || self.discovery_port.is_some()
                    || self.discovery_address.is_some()
                {
                    return why("is reached by `address`; `mainboard_id` and discovery are sdcp's");
                }
                let Some(a) = &self.address else {
                    return why("needs `address` (host or host:port of the printer's PrusaLink)");
                };
                if a.trim().is_empty() || a.contains(' ') {
                    return Err(KeyError::BadAddress { printer: name(), address: a.clone() });
                }
                match (&self.api_key_file, &self.password_file) {
                    (None, None) => {
                        return why(
                            "needs `api_key_file` (the printer's API key) or `password_file` (its Digest password, for `user`)",
                        )
                    }
                    (Some(_), Some(_)) => return why("takes `api_key_file` or `password_file`, not both"),
                    (Some(_), None) if self.user.is_some() => {
                        return why("`user` goes with `password_file` (HTTP Digest), not `api_key_file`")
                    }
                    _ => {}
                }
            }
            DriverKind::Sdcp => {
                if self.port.is_some() {
                    return Err(KeyError::PortOnNetwork(name()));
                }
                if self.address.is_none() && self.mainboard_id.is_none() {
                    return Err(KeyError::NoAddress(name()));
                }
                if let Some(a) = &self.address {
                    if a.trim().is_empty() || a.contains(['/', ' ']) {
                        return Err(KeyError::BadAddress { printer: name(), address: a.clone() });
                    }
                }
            }
            DriverKind::ChituNetwork => {
                if self.port.is_some() {
                    return Err(KeyError::PortOnNetwork(name()));
                }
                if self.mainboard_id.is_some()
                    || self.discovery_port.is_some()
                    || self.discovery_address.is_some()
                {
                    return Err(KeyError::NetworkKeys { printer: name(), driver: self.driver });
                }
                match &self.address {
                    None => return Err(KeyError::NoAddress(name())),
                    Some(a) if a.trim().is_empty() || a.contains(['/', ' ']) => {
                        return Err(KeyError::BadAddress { printer: name(), address: a.clone() })
                    }
                    Some(_) => {}
                }
            }
            DriverKind::Storage => {
                if self.port.is_some() {
                    return Err(KeyError::PortOnStorage(name()));
                }
                if self.storage.as_ref().is_none_or(|p| p.as_os_str().is_empty()) {
                    return Err(KeyError::NoStorage(name()));
                }
                if network {
                    return Err(KeyError::NetworkKeys { printer: name(), driver: self.driver });
                }
            }
            driver => {
                if self.port.as_ref().is_none_or(|p| p.as_os_str().is_empty()) {
                    return Err(KeyError::NoPort { printer: name(), driver });
                }
                if network {
                    return Err(KeyError::NetworkKeys { printer: name(), driver });
                }
            }
        }
        Ok(())
    }

    /// The profile key jobs for this printer are sliced with: the profile itself, or, when this
    /// printer overrides it, a profile of its own named after the printer.
    pub(crate) fn slice_profile(&self) -> String {
        if self.overrides.is_empty() {
            self.profile.clone()
        } else {
            format!("{}@{}", self.profile, self.name)
        }
    }
}

fn one() -> f64 {
    1.0
}
fn default_stop_timeout() -> f64 {
    60.0
}
fn default_settle() -> f64 {
    2.0
}
fn default_pair_timeout() -> f64 {
    600.0
}
fn default_poll_interval() -> f64 {
    5.0
}
fn default_baud() -> u32 {
    115_200
}

fn positive_secs<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if !(v.is_finite() && v > 0.0 && v < 1.0e7) {
        return Err(serde::de::Error::custom(format!("{v} is not a positive number of seconds")));
    }
    Ok(v)
}
fn positive_mm<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if !(v.is_finite() && v > 0.0 && v <= 100.0) {
        return Err(serde::de::Error::custom(format!("{v} mm is out of range (0, 100]")));
    }
    Ok(v)
}
fn optional_positive_mm<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    positive_mm(d).map(Some)
}
fn unit_fraction<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if !(v > 0.0 && v < 1.0) {
        return Err(serde::de::Error::custom(format!("{v} is not a fraction in (0, 1)")));
    }
    Ok(v)
}
fn positive_usize<'de, D: Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
    let v = i64::deserialize(d)?;
    if v <= 0 {
        return Err(serde::de::Error::custom(format!("{v} must be at least 1")));
    }
    Ok(v as usize)
}
fn positive_u64<'de, D: Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
    positive_usize(d).map(|v| v as u64)
}
fn sdcp_protocol<'de, D: Deserializer<'de>>(
    d: D,
) -> Result<Option<crate::printer::sdcp::Protocol>, D::Error> {
    let s = String::deserialize(d)?;
    s.parse().map(Some).map_err(serde::de::Error::custom)
}

fn positive_u32<'de, D: Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    let v = positive_usize(d)?;
    u32::try_from(v).map_err(|_| serde::de::Error::custom(format!("{v} is too large")))
}

impl Config {
    /// Read and check a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|error| ConfigError::Read { path: path.into(), error })?;
        Self::parse(path, &text)
    }

    /// Parse and check config text (`path` only names it in errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let mut cfg: Config = parse_toml(path, text)?;
        let locate = |needle: &str| text.find(needle).map(|s| s..s + needle.len());
        let g = &cfg.generate;
        if g.tmin >= g.tmax {
            return Err(error_at(
                path,
                text,
                locate("tmax"),
                format!("generate.tmax ({}) must be greater than generate.tmin ({})", g.tmax, g.tmin),
            ));
        }
        let l = &cfg.limits;
        if l.min_wall_mm >= l.max_wall_mm {
            return Err(error_at(
                path,
                text,
                locate("max_wall_mm"),
                format!(
                    "limits.max_wall_mm ({}) must exceed limits.min_wall_mm ({})",
                    l.max_wall_mm, l.min_wall_mm
                ),
            ));
        }
        if g.tmin < l.min_wall_mm || g.tmax > l.max_wall_mm {
            return Err(error_at(
                path,
                text,
                locate("tmin"),
                format!(
                    "generate.tmin..tmax ({}..{}) lies outside limits {}..{} mm",
                    g.tmin, g.tmax, l.min_wall_mm, l.max_wall_mm
                ),
            ));
        }
        let q = &cfg.queue.schema;
        let plain = q.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
        if q.is_empty() || q.len() > 48 || !plain || q.starts_with(|c: char| c.is_ascii_digit()) {
            return Err(error_at(
                path,
                text,
                locate("schema"),
                format!("queue.schema {q:?} must be lower-case letters, digits and '_', not starting with a digit"),
            ));
        }
        let mut names = std::collections::HashSet::new();
        for p in &cfg.printers {
            if p.name.is_empty() || p.name.contains(['/', ' ']) {
                return Err(error_at(
                    path,
                    text,
                    locate(&format!("\"{}\"", p.name)),
                    format!("printer name {:?} must be non-empty without spaces or '/'", p.name),
                ));
            }
            if let Err(e) = p.check_keys() {
                return Err(error_at(path, text, locate(&format!("\"{}\"", p.name)), e.to_string()));
            }
            if !names.insert(p.name.to_lowercase()) {
                return Err(error_at(
                    path,
                    text,
                    text.rfind(&format!("\"{}\"", p.name)).map(|s| s..s + 1),
                    format!("two printers are named {:?}", p.name),
                ));
            }
        }
        if let Err(e) = cfg.sdcp.options(None) {
            return Err(error_at(path, text, locate("broker"), format!("sdcp.{e}")));
        }
        for p in &mut cfg.printers {
            p.sdcp = cfg.sdcp.clone();
        }
        Ok(cfg)
    }

    /// The printer named `name` (case-insensitive).
    pub fn printer(&self, name: &str) -> Option<&PrinterConfig> {
        self.printers.iter().find(|p| p.name.eq_ignore_ascii_case(name))
    }
}

/// Where each printer's `profile` and `material` are written (the rest of the file is ignored).
#[derive(Deserialize)]
struct PrinterSpans {
    profile: toml::Spanned<String>,
    material: toml::Spanned<String>,
}

/// The printers' [`PrinterSpans`], in order.
#[derive(Deserialize)]
struct Spans {
    #[serde(default)]
    printer: Vec<PrinterSpans>,
}

/// `message` about the `key` (`profile` or `material`) of the config's printer number `index`,
/// placed at its line and column in the config file at `path` (re-read; without them if it cannot
/// be).
pub fn at_printer_key(path: &Path, index: usize, key: &str, message: String) -> ConfigError {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let spans: Option<Spans> = toml::from_str(&text).ok();
    let span = spans.and_then(|s| s.printer.into_iter().nth(index)).and_then(|p| match key {
        "profile" => Some(p.profile.span()),
        "material" => Some(p.material.span()),
        _ => None,
    });
    error_at(path, &text, span, message)
}

/// Per-job settings from `<stem>.toml` or `job.toml`; every field optional.
#[derive(Clone, Debug, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct JobSettings {
    /// Thinnest wall, mm.
    pub tmin: Option<f64>,
    /// Thickest wall, mm.
    pub tmax: Option<f64>,
    /// Grey-to-thickness curve.
    pub curve: Option<CurveName>,
    /// The flat map (`paper` or `conformal`).
    pub flatten: Option<crate::litho::Flattening>,
    /// Socket fitting: `none`, `e27`, `e14`, `gu10` or `ring:D` (bore D mm).
    pub fitting: Option<String>,
    /// The rim the fitting joins (`top` or `bottom`); it goes on the build plate.
    pub fitting_rim: Option<crate::litho::fitting::Rim>,
    /// Number of the fitting's spokes.
    pub spokes: Option<u32>,
    /// Width of the fitting's spokes, mm.
    pub spoke_width_mm: Option<f64>,
    /// Width of a flat foot ring on the rim without the fitting, mm.
    pub brim_mm: Option<f64>,
    /// Tone, fit and border of the photo.
    pub image: Option<crate::litho::mapping::ImageControls>,
    /// Print on this printer only.
    pub printer: Option<String>,
    /// Print in this material only.
    pub material: Option<String>,
    /// How many prints.
    pub copies: Option<u32>,
}

/// Job settings resolved against the defaults and checked against the limits and printers.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
pub struct ResolvedJob {
    /// Thinnest wall, mm.
    pub tmin: f64,
    /// Thickest wall, mm.
    pub tmax: f64,
    /// Grey-to-thickness curve.
    pub curve: CurveName,
    /// Beer–Lambert transmission per mm.
    pub transmission_per_mm: f64,
    /// Vertex spacing, mm.
    pub spacing_mm: Option<f64>,
    /// Floor of the vertex spacing, mm.
    pub min_spacing_mm: f64,
    /// The flat map.
    #[serde(default)]
    pub flatten: crate::litho::Flattening,
    /// The socket fitting, if any.
    #[serde(default)]
    pub fitting: Option<crate::litho::fitting::FittingSpec>,
    /// The foot ring, if any.
    #[serde(default)]
    pub brim: Option<crate::litho::fitting::BrimSpec>,
    /// Tone, fit and border of the photo.
    #[serde(default)]
    pub image: crate::litho::mapping::ImageControls,
    /// Required printer, if any.
    pub printer: Option<String>,
    /// Required material, if any.
    pub material: Option<String>,
    /// Number of prints.
    pub copies: u32,
}

impl ResolvedJob {
    /// Whether `printer` may print this job (name and material).
    pub fn fits(&self, printer: &PrinterConfig) -> bool {
        self.printer.as_ref().is_none_or(|n| n.eq_ignore_ascii_case(&printer.name))
            && self.material.as_ref().is_none_or(|m| m.eq_ignore_ascii_case(&printer.material))
    }

    /// The generation parameters for the lithophane stage.
    pub(crate) fn litho_params(&self, limits: &Limits) -> crate::litho::Params {
        crate::litho::Params {
            tmin: self.tmin,
            tmax: self.tmax,
            curve: match self.curve {
                CurveName::Linear => crate::litho::Curve::Linear,
                CurveName::BeerLambert => {
                    crate::litho::Curve::BeerLambert { transmission_per_mm: self.transmission_per_mm }
                }
            },
            spacing_mm: self.spacing_mm,
            min_spacing_mm: self.min_spacing_mm,
            max_triangles: limits.max_triangles,
            flatten: self.flatten,
            fitting: self.fitting,
            brim: self.brim,
            image: self.image,
            ..Default::default()
        }
    }

    /// The shade's rim that goes on the build plate (`litho::plate_rim`).
    pub fn plate_rim(&self) -> crate::litho::fitting::Rim {
        crate::litho::plate_rim(&crate::litho::Params {
            fitting: self.fitting,
            brim: self.brim,
            ..Default::default()
        })
    }
}

impl JobSettings {
    /// Parse a job-settings file's text (`path` names it in errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        parse_toml(path, text)
    }

    /// Merge with the config's defaults and check limits, printer and material.
    pub(crate) fn resolve(&self, cfg: &Config, path: &Path, text: &str) -> Result<ResolvedJob, ConfigError> {
        let g = &cfg.generate;
        let l = &cfg.limits;
        let at = |key: &str, message: String| {
            let span = text.find(key).map(|s| s..s + key.len());
            error_at(path, text, span, message)
        };
        let tmin = self.tmin.unwrap_or(g.tmin);
        let tmax = self.tmax.unwrap_or(g.tmax);
        for (key, v) in [("tmin", tmin), ("tmax", tmax)] {
            if !(v.is_finite() && v >= l.min_wall_mm && v <= l.max_wall_mm) {
                return Err(at(
                    key,
                    format!("{key} = {v} mm is outside {}..{} mm", l.min_wall_mm, l.max_wall_mm),
                ));
            }
        }
        if tmin >= tmax {
            return Err(at("tmax", format!("tmax ({tmax}) must be greater than tmin ({tmin})")));
        }
        let copies = self.copies.unwrap_or(1);
        if copies == 0 || copies > l.max_copies {
            return Err(at("copies", format!("copies = {copies} is outside 1..={}", l.max_copies)));
        }
        if let Some(name) = &self.printer {
            let Some(p) = cfg.printer(name) else {
                let known: Vec<&str> = cfg.printers.iter().map(|p| p.name.as_str()).collect();
                return Err(at("printer", format!("no printer {name:?} (have: {})", known.join(", "))));
            };
            if let Some(m) = &self.material {
                if !m.eq_ignore_ascii_case(&p.material) {
                    return Err(at(
                        "material",
                        format!("printer {:?} holds {:?}, not {m:?}", p.name, p.material),
                    ));
                }
            }
        } else if let Some(m) = &self.material {
            if !cfg.printers.iter().any(|p| p.material.eq_ignore_ascii_case(m)) {
                let known: Vec<&str> = cfg.printers.iter().map(|p| p.material.as_str()).collect();
                return Err(at(
                    "material",
                    format!("no printer holds material {m:?} (loaded: {})", known.join(", ")),
                ));
            }
        }
        let fitting = match self.fitting.as_deref() {
            None | Some("none") => None,
            Some(name) => {
                let socket: crate::litho::fitting::Socket =
                    name.parse().map_err(|m: crate::litho::SettingError| at("fitting", m.0))?;
                let mut spec = crate::litho::fitting::FittingSpec::new(socket);
                spec.rim = self.fitting_rim.unwrap_or(spec.rim);
                spec.spokes = self.spokes.unwrap_or(spec.spokes);
                spec.spoke_width_mm = self.spoke_width_mm.unwrap_or(spec.spoke_width_mm);
                spec.validate().map_err(|m| at("fitting", m.0))?;
                Some(spec)
            }
        };
        let brim = self.brim_mm.map(|width_mm| crate::litho::fitting::BrimSpec {
            width_mm,
            thickness_mm: crate::litho::fitting::DEFAULT_BRIM_THICKNESS_MM,
            rim: fitting.map_or(crate::litho::fitting::Rim::Bottom, |f| f.rim.opposite()),
        });
        if let Some(b) = &brim {
            b.validate().map_err(|m| at("brim_mm", m.0))?;
        }
        let image = self.image.unwrap_or_default();
        image.validate().map_err(|m| at("image", m.0))?;
        Ok(ResolvedJob {
            fitting,
            brim,
            image,
            tmin,
            tmax,
            curve: self.curve.unwrap_or(g.curve),
            transmission_per_mm: g.transmission_per_mm,
            spacing_mm: g.spacing_mm,
            min_spacing_mm: g.min_spacing_mm,
            flatten: self.flatten.unwrap_or(g.flatten),
            printer: self.printer.clone(),
            material: self.material.clone(),
            copies,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIN: &str = "[spool]\nroot = \"/tmp/x\"\n";

    #[test]
    fn example_config_parses_with_every_section() {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/lampshade.toml"));
        let cfg = Config::load(path).unwrap();
        assert!(!cfg.printers.is_empty());
        assert!(cfg.status.file.is_some() && cfg.status.socket.is_some());
        assert!(!cfg.materials.is_empty() && !cfg.profiles.is_empty());
        assert!(!cfg.printers[0].overrides.is_empty());
    }

    #[test]
    fn a_number_beyond_its_type_is_out_of_range_at_its_place() {
        let e = JobSettings::parse(Path::new("j.toml"), "[image]\ngamma = 1e400\n").unwrap_err().to_string();
        assert_eq!(e, "j.toml:2:9: 1e400 is out of range (beyond a 64-bit float)");
    }

    #[test]
    fn http_defaults_cap_connections_and_time_out_slow_clients() {
        let h = Config::parse(Path::new("l.toml"), MIN).unwrap().http;
        assert_eq!((h.max_connections, h.max_connections_per_address), (1024, 512));
        assert_eq!(
            (h.header_timeout(), h.body_timeout()),
            (Duration::from_secs(10), Duration::from_secs(30))
        );
        let e = Config::parse(Path::new("l.toml"), &format!("{MIN}[http]\nmax_connections = 0\n"));
        assert!(e.unwrap_err().to_string().starts_with("l.toml:4:19:"));
    }

    #[test]
    fn unknown_key_names_line_and_column() {
        let text = format!("{MIN}settle_secs = 1\n\n[limits]\n  workerz = 3\n");
        let e = Config::parse(Path::new("l.toml"), &text).unwrap_err().to_string();
        assert!(e.starts_with("l.toml:6:3:"), "{e}");
        assert!(e.contains("workerz"), "{e}");
    }

    #[test]
    fn bad_value_names_line_and_column() {
        let text = format!("{MIN}settle_secs = -1\n");
        let e = Config::parse(Path::new("l.toml"), &text).unwrap_err().to_string();
        assert!(e.starts_with("l.toml:3:15:"), "{e}");
        assert!(e.contains("positive"), "{e}");
        let text = format!(
            "{MIN}[generate]\ntmin = 2.0\ntmax = 1.0\ncurve = \"linear\"\ntransmission_per_mm = 0.5\n"
        );
        let e = Config::parse(Path::new("l.toml"), &text).unwrap_err().to_string();
        assert!(e.starts_with("l.toml:5:1:"), "{e}");
        let text = format!("{MIN}on_printer_failure = \"explode\"\n");
        assert!(Config::parse(Path::new("l.toml"), &text).unwrap_err().to_string().starts_with("l.toml:3:"));
    }

    #[test]
    fn the_queue_url_comes_from_the_config_or_its_file_and_the_schema_is_a_plain_name() {
        let cfg = Config::parse(Path::new("l.toml"), MIN).unwrap();
        assert_eq!(cfg.queue.schema, "lampshade");
        assert_eq!(cfg.queue.lease_secs, 15.0);
        let t = tempfile::tempdir().unwrap();
        let file = t.path().join("queue-url");
        std::fs::write(&file, "postgres://farm@db/lampshade\n").unwrap();
        let text = format!("{MIN}[queue]\nurl_file = {file:?}\nhost = \"h1\"\n");
        let cfg = Config::parse(Path::new("l.toml"), &text).unwrap();
        assert_eq!(cfg.queue.resolved_url().unwrap().as_deref(), Some("postgres://farm@db/lampshade"));
        assert_eq!(cfg.queue.host_name(), "h1");
        let text = format!("{MIN}[queue]\nurl = \"postgres://x@y/z\"\nurl_file = \"/nonexistent\"\n");
        let cfg = Config::parse(Path::new("l.toml"), &text).unwrap();
        assert_eq!(cfg.queue.resolved_url().unwrap().as_deref(), Some("postgres://x@y/z"), "url wins");
        let text = format!("{MIN}[queue]\nurl_file = \"/nonexistent/queue-url\"\n");
        let e = Config::parse(Path::new("l.toml"), &text).unwrap().queue.resolved_url().unwrap_err();
        assert!(e.to_string().contains("/nonexistent/queue-url"), "{e}");
        for bad in ["Farm", "a;drop", "1x", ""] {
            let text = format!("{MIN}[queue]\nschema = {bad:?}\n");
            let e = Config::parse(Path::new("l.toml"), &text).unwrap_err().to_string();
            assert!(e.contains("queue.schema"), "{bad}: {e}");
        }
        let text = format!("{MIN}[queue]\nlease_secs = 0\n");
        assert!(Config::parse(Path::new("l.toml"), &text).is_err());
    }

    #[test]
    fn sdcp_v1_printers_take_a_protocol_and_the_sdcp_section() {
        use crate::printer::sdcp::{broker::BrokerConfig, Protocol};
        let p = "[[printer]]\nname = \"s3u\"\ndriver = \"sdcp\"\nprotocol = \"v1\"\naddress = \"192.0.2.11\"\nprofile = \"p\"\nmaterial = \"m\"\n";
        let text = format!("{MIN}[sdcp]\nbroker = \"mqtt://127.0.0.1:1884\"\nserve = \"0.0.0.0:9090\"\n{p}");
        let cfg = Config::parse(Path::new("l.toml"), &text).unwrap();
        let o = cfg.printers[0].sdcp.options(cfg.printers[0].protocol).unwrap();
        assert_eq!(o.protocol, Some(Protocol::V1));
        assert_eq!(o.broker, BrokerConfig::External { host: "127.0.0.1".into(), port: 1884 });
        assert_eq!(o.serve, "0.0.0.0:9090".parse().unwrap());
        let text = format!("{MIN}{p}");
        let o = Config::parse(Path::new("l.toml"), &text).unwrap().printers[0].sdcp.options(None).unwrap();
        assert_eq!(o.broker, BrokerConfig::Embedded("0.0.0.0:1883".parse().unwrap()), "embedded by default");
        let e = Config::parse(Path::new("l.toml"), &format!("{MIN}[sdcp]\nbroker = \"tcp://h\"\n{p}"))
            .unwrap_err();
        assert!(e.to_string().contains("sdcp.broker"), "{e}");
        let e = Config::parse(Path::new("l.toml"), &format!("{MIN}{}", p.replace("v1", "v2"))).unwrap_err();
        assert!(e.to_string().contains("v2"), "{e}");
        let serial = "[[printer]]\nname = \"a\"\nport = \"/dev/x\"\nprotocol = \"v1\"\nprofile = \"p\"\nmaterial = \"m\"\n";
        let e = Config::parse(Path::new("l.toml"), &format!("{MIN}{serial}")).unwrap_err();
        assert!(e.to_string().contains("`protocol`"), "{e}");
    }

    #[test]
    fn duplicate_printer_names_are_refused() {
        let p = "[[printer]]\nname = \"a\"\nport = \"/dev/x\"\nprofile = \"p\"\nmaterial = \"m\"\n";
        let text = format!("{MIN}{p}{p}");
        let e = Config::parse(Path::new("l.toml"), &text).unwrap_err().to_string();
        assert!(e.contains("two printers"), "{e}");
    }

    #[test]
    fn each_driver_takes_its_own_keys() {
        let parse = |keys: &str| {
            let text = format!("{MIN}[[printer]]\nname = \"a\"\n{keys}profile = \"p\"\nmaterial = \"m\"\n");
            Config::parse(Path::new("l.toml"), &text).map_err(|e| e.to_string())
        };
        let c = parse("driver = \"sdcp\"\naddress = \"192.0.2.10\"\n").unwrap();
        assert_eq!(c.printers[0].endpoint(), PathBuf::from("192.0.2.10:3030"));
        let c =
            parse("driver = \"sdcp\"\nmainboard_id = \"000000000001d354\"\ndiscovery_port = 3001\n").unwrap();
        assert_eq!(c.printers[0].discovery_port, Some(3001));
        let e = parse("driver = \"sdcp\"\n").unwrap_err();
        assert!(e.contains("needs `address`") && e.starts_with("l.toml:4:"), "{e}");
        let e = parse("driver = \"sdcp\"\naddress = \"h\"\nport = \"/dev/x\"\n").unwrap_err();
        assert!(e.contains("not `port`"), "{e}");
        let e = parse("driver = \"chitu-serial\"\n").unwrap_err();
        assert!(e.contains("needs `port`"), "{e}");
        let e = parse("port = \"/dev/x\"\naddress = \"h\"\n").unwrap_err();
        assert!(e.contains("for driver \"sdcp\""), "{e}");
        assert_eq!(parse("port = \"/dev/x\"\n").unwrap().printers[0].endpoint(), PathBuf::from("/dev/x"));
        let c = parse("driver = \"chitu-network\"\naddress = \"192.0.2.50\"\n").unwrap();
        assert_eq!(c.printers[0].endpoint(), PathBuf::from("192.0.2.50:3000"));
        let e = parse("driver = \"chitu-network\"\n").unwrap_err();
        assert!(e.contains("\"chitu-network\" needs `address`"), "{e}");
        let e = parse("driver = \"chitu-network\"\naddress = \"h\"\nport = \"/dev/x\"\n").unwrap_err();
        assert!(e.contains("not `port`"), "{e}");
        let c = parse("driver = \"storage\"\nstorage = \"/srv/photon\"\n").unwrap();
        assert_eq!(c.printers[0].endpoint(), PathBuf::from("/srv/photon"));
        let e = parse("driver = \"storage\"\n").unwrap_err();
        assert!(e.contains("needs `storage`"), "{e}");
        let e = parse("driver = \"storage\"\nstorage = \"/srv/p\"\nport = \"/dev/x\"\n").unwrap_err();
        assert!(e.contains("not `port`"), "{e}");
    }

    #[test]
    fn a_prusalink_printer_takes_an_address_and_one_credential() {
        let parse = |keys: &str| {
            let text = format!("{MIN}[[printer]]\nname = \"a\"\ndriver = \"prusalink\"\n{keys}profile = \"p\"\nmaterial = \"m\"\n");
            Config::parse(Path::new("l.toml"), &text).map_err(|e| e.to_string())
        };
        let c = parse("address = \"192.0.2.20\"\napi_key_file = \"/etc/k\"\n").unwrap();
        assert_eq!(c.printers[0].endpoint(), PathBuf::from("http://192.0.2.20:80"));
        let c = parse("address = \"h:8080\"\npassword_file = \"/etc/p\"\nuser = \"maker\"\n").unwrap();
        assert_eq!(c.printers[0].user.as_deref(), Some("maker"));
        for (keys, want) in [
            ("api_key_file = \"/k\"\n", "needs `address`"),
            ("address = \"h\"\n", "needs `api_key_file`"),
            ("address = \"h\"\napi_key_file = \"/k\"\npassword_file = \"/p\"\n", "not both"),
            ("address = \"h\"\napi_key_file = \"/k\"\nuser = \"u\"\n", "`user` goes with `password_file`"),
            ("address = \"h\"\napi_key_file = \"/k\"\nport = \"/dev/x\"\n", "not `port`"),
            ("address = \"h\"\napi_key_file = \"/k\"\nmainboard_id = \"1\"\n", "sdcp's"),
        ] {
            let e = parse(keys).unwrap_err();
            assert!(e.contains(want), "{keys}: {e}");
        }
        // The credentials belong to prusalink only.
        let text = format!("{MIN}[[printer]]\nname = \"a\"\nport = \"/dev/x\"\napi_key_file = \"/k\"\nprofile = \"p\"\nmaterial = \"m\"\n");
        let e = Config::parse(Path::new("l.toml"), &text).unwrap_err().to_string();
        assert!(e.contains("for \"prusalink\""), "{e}");
    }

    #[test]
    fn job_settings_resolve_within_limits() {
        let p = "[[printer]]\nname = \"a\"\nport = \"/dev/x\"\nprofile = \"p\"\nmaterial = \"clear\"\n";
        let cfg = Config::parse(Path::new("l.toml"), &format!("{MIN}{p}")).unwrap();
        let ok = "tmin = 0.8\ncopies = 2\nprinter = \"A\"\n";
        let r = JobSettings::parse(Path::new("j.toml"), ok)
            .unwrap()
            .resolve(&cfg, Path::new("j.toml"), ok)
            .unwrap();
        assert_eq!((r.tmin, r.tmax, r.copies), (0.8, 2.4, 2));
        assert!(r.fits(&cfg.printers[0]));
        for (bad, want) in [
            ("tmax = 60.0\n", "j.toml:1:1: tmax = 60"),
            ("copies = 99\n", "j.toml:1:1: copies = 99"),
            ("printer = \"zz\"\n", "no printer \"zz\""),
            ("material = \"gold\"\n", "no printer holds material"),
            ("tmin = 2.0\ntmax = 1.5\n", "j.toml:2:1"),
        ] {
            let e = JobSettings::parse(Path::new("j.toml"), bad)
                .and_then(|s| s.resolve(&cfg, Path::new("j.toml"), bad))
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{bad:?}: {e}");
        }
        let e = JobSettings::parse(Path::new("j.toml"), "colour = 1\n").unwrap_err().to_string();
        assert!(e.starts_with("j.toml:1:1:") && e.contains("colour"), "{e}");
    }

    #[test]
    fn flattening_comes_from_the_job_then_the_config() {
        use crate::litho::Flattening;
        let p = "[[printer]]\nname = \"a\"\nport = \"/dev/x\"\nprofile = \"p\"\nmaterial = \"clear\"\n";
        let resolve = |cfg: &Config, job: &str| {
            let r =
                JobSettings::parse(Path::new("j.toml"), job).unwrap().resolve(cfg, Path::new("j.toml"), job);
            r.unwrap().litho_params(&cfg.limits).flatten
        };
        let plain = Config::parse(Path::new("l.toml"), &format!("{MIN}{p}")).unwrap();
        assert_eq!(resolve(&plain, ""), Flattening::Paper);
        assert_eq!(resolve(&plain, "flatten = \"conformal\"\n"), Flattening::Conformal);
        let text = format!("{MIN}[generate]\ntmin = 1.0\ntmax = 2.4\ncurve = \"linear\"\ntransmission_per_mm = 0.5\nflatten = \"conformal\"\n{p}");
        let conformal = Config::parse(Path::new("l.toml"), &text).unwrap();
        assert_eq!(resolve(&conformal, ""), Flattening::Conformal);
        assert_eq!(resolve(&conformal, "flatten = \"paper\"\n"), Flattening::Paper);
        let e = JobSettings::parse(Path::new("j.toml"), "flatten = \"sideways\"\n").unwrap_err().to_string();
        assert!(e.starts_with("j.toml:1:") && e.contains("sideways"), "{e}");
    }

    #[test]
    fn a_job_asks_for_a_fitting_a_brim_and_image_controls() {
        use crate::litho::fitting::{Rim, Socket};
        let p = "[[printer]]\nname = \"a\"\nport = \"/dev/x\"\nprofile = \"p\"\nmaterial = \"clear\"\n";
        let cfg = Config::parse(Path::new("l.toml"), &format!("{MIN}{p}")).unwrap();
        let resolve = |job: &str| {
            JobSettings::parse(Path::new("j.toml"), job)
                .and_then(|s| s.resolve(&cfg, Path::new("j.toml"), job))
                .map_err(|e| e.to_string())
        };
        let plain = resolve("").unwrap();
        assert_eq!((plain.fitting, plain.brim, plain.plate_rim()), (None, None, Rim::Bottom));
        let job = "fitting = \"e14\"\nspokes = 4\nbrim_mm = 6.0\n[image]\nnegative = true\ngamma = 1.8\nfit = \"contain\"\n";
        let r = resolve(job).unwrap();
        let f = r.fitting.unwrap();
        assert_eq!((f.socket, f.bore_mm, f.spokes, f.rim), (Socket::E14, 28.0, 4, Rim::Top));
        let b = r.brim.unwrap();
        assert_eq!((b.width_mm, b.rim), (6.0, Rim::Bottom));
        assert_eq!(r.plate_rim(), Rim::Top);
        assert!(r.image.negative && r.image.gamma == 1.8);
        assert_eq!(r.image.fit, crate::litho::mapping::Fit::Contain);
        let params = r.litho_params(&cfg.limits);
        assert_eq!((params.fitting, params.brim, params.image), (r.fitting, r.brim, r.image));
        let bottom = resolve("fitting = \"ring:30\"\nfitting_rim = \"bottom\"\n").unwrap();
        assert_eq!((bottom.plate_rim(), bottom.fitting.unwrap().bore_mm), (Rim::Bottom, 30.0));
        // Mistakes name the file, the line and the key.
        let e = resolve("copies = 1\nfitting = \"e26\"\n").unwrap_err();
        assert!(e.starts_with("j.toml:2:") && e.contains("e26"), "{e}");
        let e = resolve("fitting = \"e27\"\nspokes = 40\n").unwrap_err();
        assert!(e.contains("1 to 12 spokes"), "{e}");
        let e = resolve("[image]\ngamma = -1.0\n").unwrap_err();
        assert!(e.contains("gamma"), "{e}");
        let e = resolve("[image]\nsaturation = 2.0\n").unwrap_err();
        assert!(e.starts_with("j.toml:2:") && e.contains("saturation"), "{e}");
    }
}
