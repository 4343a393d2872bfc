//! `chitu-network`: a ChiTu board on the network (original Mars with Ethernet, Saturn, Photon/EPAX
//! variants), reached over UDP port 3000 (`../shared/specs/printer-formats.md` §3).
//!
//! `M4001` greets the board first (it answers nothing before it), the job goes up with `M28`, data
//! datagrams of 0x500 bytes each carrying its file offset, `M29`; the board's `M20` list proves the
//! file arrived whole (its size), `M6030 ':name'` starts it, and from there the board is followed as
//! every ChiTu board is ([`crate::printer::chitu_board`], on the file printers' follower). Old job
//! files of the host's are deleted with `M30`. ChiTu UDP has no authentication: keep such printers on
//! their own network segment.

pub mod mock;
pub(crate) mod udp;

use crate::printer::chitu_board::{BoardLink, ChituBoard, LinkFault};
use crate::printer::chitu_status::LayerTable;
use crate::printer::driver::{
    DriverError, DriverEvent, DriverKind, DriverSpec, ErrorKind, EventSender, JobFile, PrinterDriver,
};
use crate::printer::follow::Follower;
use crate::printer::job_name::is_ours;
use std::collections::HashMap;
use std::net::SocketAddr;
use std::time::{Duration, SystemTime};
use tokio::time::Instant;
use udp::{ChunkReply, Udp, UdpError, CHUNK, PORT};

/// One try's wait for a reply at real speed (scaled by the spec's time scale down to a quarter, so
/// loopback tests lose less time to a dropped datagram yet a loaded host still answers in time).
const TRY: Duration = Duration::from_millis(400);
/// Tries of one command before the board counts as gone.
const TRIES: u32 = 6;
/// `M6030` opens the file and homes first: the board answers slowly.
const START_TIMEOUT: Duration = Duration::from_secs(6);
/// Whole uploads tried before the board's list proves the file arrived.
const UPLOADS: u32 = 3;
/// Timeouts in a row on one data datagram before the upload fails.
const CHUNK_TRIES: u32 = 10;

/// The `chitu-network` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Ok(Box::new(ChituNetworkDriver::new(spec)))
}

/// The `chitu-network` driver: the file printers' follower over a ChiTu board's UDP port.
pub type ChituNetworkDriver = Follower<ChituBoard<UdpBoard>>;

impl Follower<ChituBoard<UdpBoard>> {
    /// A driver for `spec` (nothing is opened yet).
    pub fn new(spec: DriverSpec) -> ChituNetworkDriver {
        Follower::over(ChituBoard::new(UdpBoard {
            spec,
            udp: None,
            encoding: String::new(),
            put: HashMap::new(),
            last_upload: None,
        }))
    }

    /// The last upload, as the host measured it.
    pub fn last_upload(&self) -> Option<&Upload> {
        self.transport().link.last_upload.as_ref()
    }
}

/// `host` or `host:port` → `host:port` (port 3000 when left out; IPv6 in brackets).
pub fn board_address(address: &str) -> String {
    let a = address.trim();
    if a.parse::<SocketAddr>().is_ok() {
        return a.to_string();
    }
    if let Ok(ip) = a.parse::<std::net::IpAddr>() {
        return SocketAddr::new(ip, PORT).to_string();
    }
    match a.rsplit_once(':') {
        Some((_, p)) if p.parse::<u16>().is_ok() => a.to_string(),
        _ => format!("{a}:{PORT}"),
    }
}

/// What one upload took.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Upload {
    /// Bytes of the file.
    pub bytes: u64,
    /// Data datagrams sent, re-sends included.
    pub datagrams: u64,
    /// Data datagrams sent again after a timeout.
    pub timeouts: u64,
    /// `resend` answers followed.
    pub resends: u64,
    /// Whole uploads made (more than one when the board's list did not prove the first).
    pub attempts: u32,
    /// From `M28` to the list's proof.
    pub took: Duration,
}

/// A networked ChiTu board's UDP port: the link under [`ChituNetworkDriver`].
pub struct UdpBoard {
    spec: DriverSpec,
    udp: Option<Udp>,
    /// The board's file-name encoding (`M4001`'s `U:`); the host's names are ASCII, which every
    /// encoding a board names keeps as it is.
    encoding: String,
    /// When each job file was put on the board (for the judgement of an end by layer times).
    put: HashMap<String, SystemTime>,
    last_upload: Option<Upload>,
}

impl UdpBoard {
    fn err(&self, kind: ErrorKind, e: impl std::fmt::Display) -> DriverError {
        DriverError::new(&self.spec.name, kind, e.to_string())
    }

    fn target(&self) -> String {
        board_address(self.spec.address.as_deref().unwrap_or_default())
    }

    /// One try's wait, scaled for tests.
    fn try_wait(&self) -> Duration {
        TRY.mul_f64(self.spec.time_scale.clamp(0.25, 1.0))
    }

    async fn cmd(&mut self, command: &str, timeout: Duration, tries: u32) -> Result<Vec<String>, LinkFault> {
        let Some(u) = self.udp.as_mut() else { return Err(LinkFault::Closed("not connected".into())) };
        // A board that answers nothing after every try is as gone as a hung-up line.
        u.command(command, timeout, tries).await.map_err(|e| LinkFault::Closed(e.to_string()))
    }

    /// A command whose reply must end in `ok`: the board's words otherwise.
    async fn ok(&mut self, command: &str) -> Result<Vec<String>, DriverError> {
        let t = self.try_wait();
        let reply = self.cmd(command, t, TRIES).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        match reply.last() {
            Some(l) if l.starts_with("ok") => Ok(reply),
            _ => Err(self.err(ErrorKind::Refused, format!("`{command}` refused: {}", reply.join(" | ")))),
        }
    }

    /// The board's files (name → size), from `M20`; a list that lost a line on the way is asked again.
    async fn list(&mut self) -> Result<Vec<(String, u64)>, DriverError> {
        let mut last = String::new();
        for _ in 0..TRIES {
            let reply = self.ok("M20 '/'").await?;
            let begin = reply.iter().position(|l| l == "Begin file list");
            let end = reply.iter().position(|l| l == "End file list");
            if begin.is_none() || end.is_none() {
                last = reply.join(" | ");
                continue;
            }
            // A reordered datagram can put an entry before `Begin file list` or after `End file
            // list`: every line of the reply that is neither a marker nor a terminal line (only
            // the list has such lines) is an entry.
            return Ok(reply
                .iter()
                .filter(|l| *l != "Begin file list" && *l != "End file list")
                .filter(|l| !l.starts_with("->") && !l.starts_with("ok") && !l.starts_with("Error"))
                .filter_map(|l| {
                    let (name, size) = l.rsplit_once(' ')?;
                    Some((name.trim_start_matches('/').to_string(), size.trim().parse().ok()?))
                })
                .collect());
        }
        Err(self.err(ErrorKind::Connect, format!("M20: no whole file list from the board (last: `{last}`)")))
    }

    /// Delete every job file of the host's on the board but `keep`.
    async fn clean(&mut self, keep: Option<&str>, events: &EventSender) -> Result<(), DriverError> {
        let ours: Vec<String> = self
            .list()
            .await?
            .into_iter()
            .map(|(n, _)| n)
            .filter(|n| is_ours(n) && Some(n.as_str()) != keep)
            .collect();
        if ours.is_empty() {
            return Ok(());
        }
        for name in &ours {
            // Deleting twice (a lost `ok`) finds the file gone: that is what was wanted.
            let t = self.try_wait();
            self.cmd(&format!("M30 {name}"), t, TRIES).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
            self.put.remove(name);
        }
        let _ = events.send(DriverEvent::Note(format!(
            "removed ended job files from the printer: {}",
            ours.join(", ")
        )));
        Ok(())
    }

    /// Send `data` as `name` once: `M28`, the data datagrams in order (each re-sent at its own
    /// offset after a timeout, the upload going on from where a `resend` says), `M29`.
    async fn send_file(&mut self, data: &[u8], name: &str, up: &mut Upload) -> Result<(), DriverError> {
        let t = self.try_wait();
        let opened = self.ok(&format!("M28 {name}")).await;
        opened?;
        let mut offset = 0usize;
        let mut silent = 0u32;
        // A board that keeps asking for data it had is broken: bounded like the timeouts.
        let resend_limit = 16 + (data.len() / CHUNK) as u64;
        let mut resends = 0u64;
        while offset < data.len() {
            let end = (offset + CHUNK).min(data.len());
            up.datagrams += 1;
            let Some(u) = self.udp.as_mut() else { return Err(self.err(ErrorKind::Link, "not connected")) };
            let peer = u.peer();
            // The offset always names where these very bytes lie in the file: a datagram is never
            // written at another offset than its own.
            let reply = u.chunk(&data[offset..end], offset as u32, t).await;
            match reply.map_err(|e| self.err(ErrorKind::Link, e))? {
                Some(ChunkReply::Ok) => {
                    offset = end;
                    silent = 0;
                }
                Some(ChunkReply::Resend(at)) if (at as usize) <= data.len() => {
                    resends += 1;
                    up.resends += 1;
                    if resends > resend_limit {
                        return Err(self.err(ErrorKind::Storage, format!("the board asked {resends} times to resend (last from {at}): upload of {name} given up")));
                    }
                    offset = at as usize;
                }
                Some(ChunkReply::Resend(at)) => {
                    return Err(self.err(
                        ErrorKind::Storage,
                        format!(
                            "the board asks to resend from {at}, past the end of {name} ({} bytes)",
                            data.len()
                        ),
                    ))
                }
                Some(ChunkReply::Error(words)) => {
                    return Err(self.err(
                        ErrorKind::Storage,
                        format!("the board could not write {name} at {offset}: {words}"),
                    ))
                }
                None => {
                    silent += 1;
                    up.timeouts += 1;
                    if silent >= CHUNK_TRIES {
                        let e = UdpError::Timeout {
                            command: format!("data at {offset}"),
                            peer,
                            tries: silent,
                            seconds: t.as_secs_f64(),
                        };
                        return Err(self.err(ErrorKind::Link, e));
                    }
                }
            }
        }
        self.ok("M29").await.map(|_| ())
    }

    /// Upload the job as `name` until the board's list shows it whole (at most [`UPLOADS`] times).
    async fn upload(&mut self, job: &JobFile, name: &str, events: &EventSender) -> Result<(), DriverError> {
        let path = job.path.clone();
        let data = tokio::task::spawn_blocking(move || std::fs::read(&path))
            .await
            .map_err(|e| self.err(ErrorKind::Job, e))?
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?;
        if u32::try_from(data.len()).is_err() {
            return Err(self.err(
                ErrorKind::Job,
                format!("{} is over 4 GiB: the board's offsets are 32-bit", job.path.display()),
            ));
        }
        let t0 = Instant::now();
        let mut up = Upload { bytes: data.len() as u64, ..Upload::default() };
        let mut listed = Vec::new();
        while up.attempts < UPLOADS {
            up.attempts += 1;
            match self.send_file(&data, name, &mut up).await {
                Ok(()) => {}
                // The board refused a datagram (its file not open: an `M28` lost on the way and
                // another reply taken for its `ok`): the file goes again whole.
                Err(e) if e.kind == ErrorKind::Storage && up.attempts < UPLOADS => {
                    let _ = events.send(DriverEvent::Note(format!(
                        "upload {} of {name} failed ({e}): sending it again",
                        up.attempts
                    )));
                    continue;
                }
                Err(e) => return Err(e),
            }
            // A list that lost our entry on the way is asked again before the file goes again.
            let whole = |l: &[(String, u64)]| l.iter().any(|(n, s)| n == name && *s == data.len() as u64);
            for _ in 0..3 {
                listed = self.list().await?;
                if whole(&listed) || listed.iter().any(|(n, _)| n == name) {
                    break;
                }
            }
            if whole(&listed) {
                up.took = t0.elapsed();
                let _ = events.send(DriverEvent::Note(format!(
                    "uploaded {} as {name} ({:.1} MB in {} datagrams, {} re-sent after a timeout, {} resends asked, {:.1} MB/s; the board lists it whole)",
                    job.path.display(),
                    up.bytes as f64 / 1e6,
                    up.datagrams,
                    up.timeouts,
                    up.resends,
                    up.bytes as f64 / 1e6 / up.took.as_secs_f64().max(1e-6)
                )));
                self.put.insert(name.to_string(), SystemTime::now());
                self.last_upload = Some(up);
                return Ok(());
            }
            let _ = events.send(DriverEvent::Note(format!(
                "the board does not list {name} with {} bytes after upload {} ({listed:?}): sending it again",
                data.len(),
                up.attempts
            )));
        }
        Err(self.err(
            ErrorKind::Storage,
            format!("the board does not list {name} whole after {UPLOADS} uploads ({listed:?})"),
        ))
    }
}

#[async_trait::async_trait]
impl BoardLink for UdpBoard {
    fn kind(&self) -> DriverKind {
        DriverKind::ChituNetwork
    }

    fn spec(&self) -> &DriverSpec {
        &self.spec
    }

    fn address(&self) -> String {
        format!("udp://{}", self.target())
    }

    fn is_open(&self) -> bool {
        self.udp.is_some()
    }

    /// Bind a socket for the board and greet it with `M4001` (it answers nothing before that).
    async fn open(&mut self) -> Result<(), DriverError> {
        if self.spec.address.as_deref().is_none_or(|a| a.trim().is_empty()) {
            return Err(
                self.err(ErrorKind::Connect, "a chitu-network printer needs `address` (host or host:port)")
            );
        }
        let target = self.target();
        let peer = tokio::net::lookup_host(&target)
            .await
            .ok()
            .and_then(|mut a| a.next())
            .ok_or_else(|| self.err(ErrorKind::Connect, format!("{target}: no such host")))?;
        self.udp = Some(Udp::open(peer).await.map_err(|e| self.err(ErrorKind::Connect, e))?);
        let t = self.try_wait();
        match self.cmd("M4001", t, TRIES).await {
            Ok(reply) => {
                let u = reply.iter().find_map(|l| l.split_whitespace().find_map(|w| w.strip_prefix("U:")));
                self.encoding = u.unwrap_or("").trim_matches('\'').to_string();
                Ok(())
            }
            Err(e) => {
                self.udp = None;
                Err(self
                    .err(ErrorKind::Connect, format!("{e}: is a networked ChiTu board at {target} (UDP)?")))
            }
        }
    }

    async fn close(&mut self) {
        self.udp = None;
    }

    async fn command(&mut self, command: &str, timeout: Duration) -> Result<Vec<String>, LinkFault> {
        // The caller's timeout covers all tries; each try waits its share.
        let t = self.try_wait().min(timeout);
        self.cmd(command, t, TRIES).await
    }

    /// An `Error…` line that ended another command's exchange (the board said it on its own
    /// while a reply was awaited) is the board's own words, for the pause that follows.
    fn note_error(&mut self, line: &str) {
        if let Some(u) = self.udp.as_mut() {
            u.note_error(line);
        }
    }

    fn take_unsolicited_error(&mut self) -> Option<String> {
        self.udp.as_mut().and_then(Udp::take_unsolicited_error)
    }

    fn not_a_board(&self, got: &str) -> String {
        format!(
            "{}: no ChiTu firmware version in the reply to M4002 ({got}); is this a networked ChiTu board?",
            self.address()
        )
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        std::fs::metadata(&job.path)
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?;
        Ok(())
    }

    async fn put_and_start(
        &mut self,
        job: &JobFile,
        name: &str,
        events: &EventSender,
    ) -> Result<(), DriverError> {
        self.clean(None, events).await?;
        self.upload(job, name, events).await?;
        let command = format!("M6030 ':{name}'");
        let t = START_TIMEOUT.mul_f64(self.spec.time_scale.clamp(0.05, 1.0)).max(self.try_wait());
        let reply = self.cmd(&command, t, 2).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        let started = match reply.last() {
            Some(l) if l.starts_with("ok") => true,
            // A second try of a start whose `ok` was lost finds the board printing: our file is it.
            Some(l) if l.contains("printing") => {
                let sel = self.cmd("M4006", self.try_wait(), TRIES).await.unwrap_or_default();
                sel.iter().any(|l| l.contains(name))
            }
            _ => false,
        };
        if !started {
            let e = self.err(ErrorKind::Refused, format!("`{command}` refused: {}", reply.join(" | ")));
            let _ = self.clean(None, events).await;
            return Err(e);
        }
        Ok(())
    }

    async fn remove_ended(&mut self, events: &EventSender) -> Result<(), DriverError> {
        self.clean(None, events).await
    }

    fn put_at(&self, name: &str) -> Option<SystemTime> {
        self.put.get(name).copied()
    }

    fn stored_table(&self, _: &str) -> Option<LayerTable> {
        // The host cannot read the board's copy; it knows the layers only of a print it sent.
        None
    }
}
