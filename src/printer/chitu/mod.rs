//! `chitu-serial`: a ChiTu mainboard over its UART, the job file on a USB drive the host provides
//! (mariner's way, `../shared/specs/real-printers.md` §1).
//!
//! The job is copied into the directory the board sees as its USB drive, the drive re-attached,
//! the file selected with `M23` and started with `M6030`. The board prints on its own clock; the
//! host follows it ([`crate::printer::follow`]) by polling `M4000` and mapping its byte counter
//! through the job file's layer table (`.ctb`, `.cbddlp` or `.photon`: the only files the board
//! opens, [`READS`]). Stock firmware cannot say it completed a file: once the board is idle, the
//! end is judged ([`crate::printer::ends`]) from the selected file (`M4006`), Z (`M114`) and the
//! layer times.

pub mod mock;
pub mod status;
pub(crate) mod uart;

use crate::printer::drive;
use crate::printer::driver::{
    check_configured_resolution, Control, DriverError, DriverEvent, DriverKind, DriverSpec, ErrorKind,
    EventSender, JobFile, PrinterDriver, PrinterInfo, Start,
};
use crate::printer::ends::{Plan, Seen, Since, Word};
use crate::printer::follow::{Answer, Evidence, Fault, Followed, Follower, Found, Report, Transport};
use crate::printer::link::OpenError;
use status::{
    parse_m4000, parse_m4002, parse_m4006, parse_z, BoardStatus, CounterSense, Counting, LayerTable,
};
use std::path::PathBuf;
use std::time::Duration;
use tokio::time::Instant;
use uart::{error_in, Uart, UartError};

/// The job files a ChiTu board opens (mariner's list; Chitubox's encrypted `.ctb` v5 is not among
/// them: printers that need it are refused by profile).
pub const READS: [crate::slice::format::Format; 3] = [
    crate::slice::format::Format::Ctb,
    crate::slice::format::Format::Cbddlp,
    crate::slice::format::Format::Photon,
];

/// How long a plain command may take to answer.
const REPLY_TIMEOUT: Duration = Duration::from_secs(2);
/// `M6030` opens the file and homes first: the board answers slowly.
const START_TIMEOUT: Duration = Duration::from_secs(6);
/// How long a board may take to see a file after its drive was re-attached.
const REMOUNT_WAIT: Duration = Duration::from_secs(3);
/// Status polls at real speed; scaled by the spec's time scale, so tests poll faster.
const POLL: Duration = Duration::from_secs(2);
/// Consecutive `M4000` replies without a `D:` field before the firmware is taken as broken.
const BROKEN_AFTER: u32 = 3;

/// The `chitu-serial` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Ok(Box::new(ChituDriver::new(spec)))
}

/// How long the printer waited for the host, as the host measured it (for the bench).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Timings {
    /// Copying the job into the storage and verifying the copy (size and CRC-32).
    pub copy_and_verify: Option<Duration>,
    /// Re-attaching the drive, `M23` and `M6030`, until the board's `ok` to `M6030`.
    pub select_and_start: Option<Duration>,
    /// From the `ok` to `M6030` until an `M4000` first showed the board reading layer data.
    pub start_to_first_layer: Option<Duration>,
    /// Round trip of every `M4000` poll.
    pub m4000_round_trips: Vec<Duration>,
}

/// The `chitu-serial` driver: the file printers' follower over a ChiTu UART.
pub type ChituDriver = Follower<ChituSerial>;

impl Follower<ChituSerial> {
    /// A driver for `spec` (nothing is opened yet).
    pub fn new(spec: DriverSpec) -> ChituDriver {
        Follower::over(ChituSerial::new(spec))
    }

    /// What the host measured so far.
    pub fn timings(&self) -> &Timings {
        &self.transport().timings
    }
}

/// A ChiTu board on a UART plus its USB-drive storage directory: the transport under
/// [`ChituDriver`].
pub struct ChituSerial {
    spec: DriverSpec,
    uart: Option<Uart>,
    firmware: String,
    /// How this board's firmware counts bytes, once a print showed it.
    counting: Counting,
    timings: Timings,
    /// The followed (or last proven) print's layer table.
    table: Option<LayerTable>,
    /// The followed print's byte counter, as far as its samples tell.
    sense: CounterSense,
    /// Consecutive `M4000` replies without progress.
    broken: u32,
    /// The firmware was found to give no progress: layers are estimated.
    estimating: bool,
    /// The next `M4000` is the first after the host started the print.
    fresh: bool,
    /// The last status whose byte counter showed where the print was: the first layer not
    /// started then, and when.
    seen_at: Option<(u32, Instant)>,
}

/// A table for a print with no layers (before a job is prepared).
fn no_plan() -> Plan<'static> {
    Plan { layers: 0, seconds: &[], top_z: None }
}

impl ChituSerial {
    /// A transport for `spec` (nothing is opened yet).
    pub fn new(spec: DriverSpec) -> ChituSerial {
        ChituSerial {
            spec,
            uart: None,
            firmware: String::new(),
            counting: Counting::Unknown,
            timings: Timings::default(),
            table: None,
            sense: CounterSense::new_print(),
            broken: 0,
            estimating: false,
            fresh: false,
            seen_at: None,
        }
    }

    fn port(&self) -> String {
        self.spec.port.to_string_lossy().into_owned()
    }

    fn err(&self, kind: ErrorKind, e: impl std::fmt::Display) -> DriverError {
        DriverError::new(&self.spec.name, kind, e.to_string())
    }

    fn storage_dir(&self) -> Result<PathBuf, DriverError> {
        self.spec.storage.clone().ok_or_else(|| {
            self.err(ErrorKind::Storage, "no storage directory configured (`storage`, `--storage`): a ChiTu board prints from its USB drive")
        })
    }

    fn poll_interval(&self) -> Duration {
        POLL.mul_f64(self.spec.time_scale.clamp(0.0, 1.0)).max(Duration::from_millis(10))
    }

    fn table_len(&self) -> u64 {
        self.table.as_ref().map_or(0, |t| t.file_len)
    }

    async fn drop_uart(&mut self) {
        if let Some(mut u) = self.uart.take() {
            u.close().await;
        }
    }

    async fn cmd(&mut self, command: &str, timeout: Duration) -> Result<Vec<String>, UartError> {
        match self.uart.as_mut() {
            Some(u) => u.command(command, timeout).await,
            None => Err(UartError::Closed("not connected".into())),
        }
    }

    /// A command whose reply must contain `want` and no error; anything else is refused in the
    /// printer's words.
    async fn expect(
        &mut self,
        command: &str,
        want: &str,
        timeout: Duration,
    ) -> Result<Vec<String>, DriverError> {
        let reply = self.cmd(command, timeout).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        if let Some(e) = error_in(&reply) {
            return Err(self.err(ErrorKind::Refused, format!("`{command}` refused: {e}")));
        }
        if !reply.iter().any(|l| l.contains(want)) {
            return Err(self.err(
                ErrorKind::Refused,
                format!("`{command}`: expected `{want}`, the printer said `{}`", reply.join(" | ")),
            ));
        }
        Ok(reply)
    }

    /// The selected file (M4006) and the status (M4000; `None` when the reply has no `D:`).
    async fn board_state(&mut self) -> Result<(Option<String>, Option<BoardStatus>), UartError> {
        let sel = self.cmd("M4006", REPLY_TIMEOUT).await?;
        let sel = sel.iter().find_map(|l| parse_m4006(l));
        let st = self.cmd("M4000", REPLY_TIMEOUT).await?;
        Ok((sel, st.iter().find_map(|l| parse_m4000(l))))
    }

    async fn reattach(&self) -> Result<(), DriverError> {
        if let Some(cmd) = &self.spec.storage_reattach {
            drive::reattach(cmd).await.map_err(|e| self.err(ErrorKind::Storage, e))?;
        }
        Ok(())
    }

    /// Remove the files of ended prints (all ours but `keep`) and re-attach when something went.
    async fn clean_storage(&self, keep: Option<String>, events: &EventSender) -> Result<(), DriverError> {
        let dir = self.storage_dir()?;
        let removed = tokio::task::spawn_blocking(move || drive::remove_ended(&dir, keep.as_deref()))
            .await
            .map_err(|e| self.err(ErrorKind::Storage, e))?
            .map_err(|e| self.err(ErrorKind::Storage, e))?;
        if !removed.is_empty() {
            let _ =
                events.send(DriverEvent::Note(format!("removed ended job files: {}", removed.join(", "))));
            self.reattach().await?;
        }
        Ok(())
    }

    /// Printer seconds since `t`.
    fn printer_seconds_since(&self, t: Instant) -> f64 {
        t.elapsed().as_secs_f64() / self.spec.time_scale.max(1e-9)
    }

    /// Since when the layers left are timed: the last status that showed where the print was, or
    /// else the job's copy to the drive (the print cannot have started before it).
    fn since(&self, name: &str, seen_at: Option<(u32, Instant)>) -> Option<Since> {
        if let Some((unstarted, at)) = seen_at {
            let what = match unstarted.checked_sub(1) {
                Some(l) => format!("the last status showing layer {l} printing"),
                None => "the last status showing no layer started".into(),
            };
            return Some(Since { unstarted, ago_s: self.printer_seconds_since(at), what });
        }
        let copied = std::fs::metadata(self.spec.storage.as_ref()?.join(name)).ok()?.modified().ok()?;
        let ago = std::time::SystemTime::now().duration_since(copied).ok()?;
        Some(Since {
            unstarted: 0,
            ago_s: ago.as_secs_f64() / self.spec.time_scale.max(1e-9),
            what: format!("{name} was copied to the printer's drive"),
        })
    }

    /// The board no longer prints `name`: what it tells (the selected file, Z) and the layer times
    /// since `seen_at` (`done` layers known finished), for the judgement.
    async fn seen_end(
        &mut self,
        name: &str,
        done: u32,
        seen_at: Option<(u32, Instant)>,
    ) -> Result<Seen, UartError> {
        let sel = self.cmd("M4006", REPLY_TIMEOUT).await?.iter().find_map(|l| parse_m4006(l));
        let z = self.cmd("M114", REPLY_TIMEOUT).await?.iter().find_map(|l| parse_z(l));
        let layers = self.plan().layers;
        Ok(Seen {
            file: name.to_string(),
            word: Word::Silent,
            selected: Some(sel.as_deref() == Some(name)),
            z_mm: z,
            done,
            // The counter showed the last layer's data read (or the whole file).
            last_layer_read: done + 1 >= layers && seen_at.is_some(),
            since: self.since(name, seen_at),
        })
    }

    /// An `M4000` reply without progress: after [`BROKEN_AFTER`] in a row the layers are estimated
    /// from the job's layer times since the start.
    fn without_progress(&mut self, f: &Followed, reply: &[String], events: &EventSender) -> Report {
        self.broken += 1;
        if self.broken == BROKEN_AFTER && !self.estimating {
            self.estimating = true;
            let how = if f.started_at.is_some() {
                "layers are estimated from the job's layer times; pause, error and reboot cannot be seen"
            } else {
                "the print cannot be followed"
            };
            let _ = events.send(DriverEvent::Note(format!(
                "M4000 replies carry no D: byte progress (`{}`): this firmware's M400x replies are broken (as firmware 4.4.3's, mariner #453); {how}",
                reply.join(" | ")
            )));
        }
        if !self.estimating {
            return Report::Quiet;
        }
        let Some(t0) = f.started_at else {
            return Report::Abandoned(
                "the printer's M4000 reply has no progress: it cannot prove where the print is".into(),
            );
        };
        let printer_s = self.printer_seconds_since(t0);
        let Some(table) = self.table.as_ref() else { return Report::Quiet };
        let total = table.layers();
        let mut k = f.done;
        while k < total && table.seconds(0, k + 1) <= printer_s {
            k += 1;
        }
        Report::Estimated(k)
    }

    /// Copy the job to the drive, verified, and start it with `M23` / `M6030`.
    async fn copy_and_start(
        &mut self,
        job: &JobFile,
        name: &str,
        events: &EventSender,
    ) -> Result<(), DriverError> {
        let dir = self.storage_dir()?;
        self.clean_storage(None, events).await?;
        let (d, src, n) = (dir.clone(), job.path.clone(), name.to_string());
        let t0 = Instant::now();
        let dest = tokio::task::spawn_blocking(move || drive::put(&d, &src, &n))
            .await
            .map_err(|e| self.err(ErrorKind::Storage, e))?
            .map_err(|e| self.err(ErrorKind::Storage, e))?;
        self.timings.copy_and_verify = Some(t0.elapsed());
        let t0 = Instant::now();
        let _ = events.send(DriverEvent::Note(format!(
            "copied {} to {} (size and CRC-32 verified)",
            job.path.display(),
            dest.display()
        )));
        self.reattach().await?;
        let started = async {
            // A re-attached drive takes the board a moment to read again: retry while it says it
            // cannot open the file.
            let t0 = Instant::now();
            loop {
                match self.expect(&format!("M23 /{name}"), "File opened", REPLY_TIMEOUT).await {
                    Err(e) if e.kind == ErrorKind::Refused && t0.elapsed() < REMOUNT_WAIT => {
                        tokio::time::sleep(Duration::from_millis(100)).await
                    }
                    r => break r,
                }
            }?;
            self.expect(&format!("M6030 '{name}'"), "ok", START_TIMEOUT).await
        }
        .await;
        if let Err(e) = started {
            // The job stays on the host; the copy the printer would not take goes.
            let _ = self.clean_storage(None, events).await;
            return Err(e);
        }
        self.timings.select_and_start = Some(t0.elapsed());
        Ok(())
    }
}

#[async_trait::async_trait]
impl Transport for ChituSerial {
    /// A poll is due.
    type Tick = ();
    const START_GRACE_S: f64 = 30.0;
    const FIRST_RETRY: Duration = Duration::from_millis(100);

    fn kind(&self) -> DriverKind {
        DriverKind::ChituSerial
    }

    fn spec(&self) -> &DriverSpec {
        &self.spec
    }

    fn address(&self) -> String {
        self.port()
    }

    fn info(&self) -> PrinterInfo {
        PrinterInfo {
            model: "ChiTu board".into(),
            firmware: self.firmware.clone(),
            resolution: None,
            detail: format!("ChiTu firmware {} on {}", self.firmware, self.port()),
        }
    }

    /// Open the UART (a port just released by another session may be busy for a moment) and ask
    /// the firmware version.
    async fn open(&mut self) -> Result<(), DriverError> {
        if self.uart.is_some() {
            return Ok(());
        }
        let port = self.port();
        let t0 = Instant::now();
        let mut uart = loop {
            match Uart::open(&port, self.spec.baud) {
                Ok(u) => break u,
                Err(OpenError::Busy { .. }) if t0.elapsed() < Duration::from_secs(5) => {
                    tokio::time::sleep(Duration::from_millis(100)).await
                }
                Err(e) => return Err(self.err(ErrorKind::Connect, e)),
            }
        };
        let reply = uart.command("M4002", REPLY_TIMEOUT).await;
        let firmware = reply.as_ref().ok().and_then(|r| r.iter().find_map(|l| parse_m4002(l)));
        match firmware {
            Some(v) => {
                self.firmware = v;
                self.uart = Some(uart);
                Ok(())
            }
            None => {
                uart.close().await;
                let got = match reply {
                    Ok(r) => format!("got `{}`", r.join(" | ")),
                    Err(e) => e.to_string(),
                };
                Err(self.err(
                    ErrorKind::Connect,
                    format!("{port}: no ChiTu firmware version in the reply to M4002 ({got}); is this a ChiTu board's UART at {} baud?", self.spec.baud),
                ))
            }
        }
    }

    async fn close(&mut self) {
        self.drop_uart().await;
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        // A ChiTu board does not report its display: the configured profile's resolution is the
        // check, before anything is copied.
        check_configured_resolution(&self.spec, job)?;
        crate::printer::driver::check_file_format(&self.spec, &READS, job)?;
        let dir = self.storage_dir()?;
        let need = std::fs::metadata(&job.path)
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?
            .len();
        tokio::task::spawn_blocking(move || drive::check_usable(&dir, need))
            .await
            .map_err(|e| self.err(ErrorKind::Storage, e))?
            .map_err(|e| self.err(ErrorKind::Storage, e))
    }

    async fn prepare(&mut self, job: &JobFile) -> Result<(), DriverError> {
        let path = job.path.clone();
        let table = tokio::task::spawn_blocking(move || LayerTable::open(&path))
            .await
            .map_err(|e| self.err(ErrorKind::Job, e))?
            .map_err(|e| self.err(ErrorKind::Job, e))?;
        self.table = Some(table);
        Ok(())
    }

    fn plan(&self) -> Plan<'_> {
        match &self.table {
            Some(t) => t.plan(),
            None => no_plan(),
        }
    }

    async fn find(&mut self, name: &str, start: Start) -> Result<Found<()>, DriverError> {
        let (sel, st) = self.board_state().await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        // A board that already prints this very file (the daemon restarted) is followed, not restarted.
        let selected = sel.as_deref() == Some(name);
        let holds = selected && matches!(st, Some(BoardStatus::Printing { .. }));
        self.sense = if holds { CounterSense::known(self.counting) } else { CounterSense::new_print() };
        (self.broken, self.estimating, self.fresh, self.seen_at) = (0, false, false, None);
        let ended = match start {
            // It finished (or stopped) since it proved the print: what it tells, to judge which.
            Start::Resume { next } if !holds && selected && st == Some(BoardStatus::Idle) => {
                let done = next.min(self.plan().layers);
                Some(
                    self.seen_end(name, done, None)
                        .await
                        .map_err(|e| self.err(ErrorKind::Connect, e).after(done.checked_sub(1)))?,
                )
            }
            _ => None,
        };
        let busy = matches!(st, Some(BoardStatus::Printing { .. }))
            .then(|| format!("the printer is busy printing {}", sel.as_deref().unwrap_or("another file")));
        Ok(Found {
            holds,
            ended,
            busy,
            why_not: format!(
                "the printer does not hold {name} (selected: {}); stock ChiTu firmware cannot resume at a layer",
                sel.as_deref().unwrap_or("none")
            ),
            first: None,
        })
    }

    async fn put_and_start(
        &mut self,
        job: &JobFile,
        name: &str,
        events: &EventSender,
    ) -> Result<(), DriverError> {
        self.copy_and_start(job, name, events).await?;
        self.fresh = true;
        Ok(())
    }

    async fn wait(&mut self) {
        tokio::time::sleep(self.poll_interval()).await
    }

    async fn status(&mut self, (): (), f: &Followed, events: &EventSender) -> Result<Report, Fault> {
        let polled = Instant::now();
        let reply = self.cmd("M4000", REPLY_TIMEOUT).await.map_err(|e| Fault::Lost(e.to_string()))?;
        self.timings.m4000_round_trips.push(polled.elapsed());
        if let (Some(e), Some(u)) = (error_in(&reply), self.uart.as_mut()) {
            u.note_error(e);
        }
        let fresh = std::mem::take(&mut self.fresh);
        Ok(match reply.iter().find_map(|l| parse_m4000(l)) {
            None => self.without_progress(f, &reply, events),
            Some(BoardStatus::Idle) if !f.seen_printing => Report::NotStarted,
            // Stock firmware cannot say it completed the file: a board that goes idle the moment
            // its last layer ends looks like one stopped, unless what it tells says.
            Some(BoardStatus::Idle) => match self.seen_end(&f.name, f.done, self.seen_at).await {
                Ok(seen) => Report::Ended(seen),
                // The next poll finds the link lost and reconnects.
                Err(_) => Report::Quiet,
            },
            Some(BoardStatus::Printing { counter, total: size, paused }) => {
                self.broken = 0;
                if size != self.table_len() {
                    return Ok(Report::Abandoned(format!(
                        "the printer prints a file of {size} bytes, not {} ({} bytes)",
                        f.name,
                        self.table_len()
                    )));
                }
                let mut done = None;
                if let Some(read) = self.sense.bytes_read(counter, size, fresh) {
                    if read > 0 && self.timings.start_to_first_layer.is_none() {
                        if let Some(t) = f.started_at {
                            self.timings.start_to_first_layer = Some(t.elapsed());
                        }
                    }
                    self.counting = self.sense.counting();
                    done = self.table.as_ref().and_then(|t| t.layer_at(read));
                    // The board reads a layer whole before exposing it: those after it had not started.
                    self.seen_at = Some((done.map_or(0, |l| l + 1), Instant::now()));
                }
                Report::Printing { done, paused }
            }
        })
    }

    /// `Quiet` while the board still holds the job; the end judged when it is idle with the file
    /// after it was seen printing; interrupted otherwise.
    async fn after_reconnect(&mut self, f: &Followed, _: &EventSender) -> Result<Report, Fault> {
        let link = |s: &Self, e: UartError| Fault::Failed(s.err(ErrorKind::Link, e));
        let (sel, st) = match self.board_state().await {
            Ok(s) => s,
            Err(e) => return Err(link(self, e)),
        };
        let holds = sel.as_deref() == Some(f.name.as_str());
        Ok(match st {
            Some(BoardStatus::Printing { .. }) | None if holds => Report::Quiet,
            Some(BoardStatus::Idle) if holds && f.seen_printing => {
                match self.seen_end(&f.name, f.done, self.seen_at).await {
                    Ok(seen) => Report::Ended(seen),
                    Err(e) => return Err(link(self, e)),
                }
            }
            _ => Report::Interrupted(format!(
                "after the link came back the printer no longer prints {} (it is {}{}): it rebooted or lost the job",
                f.name,
                if matches!(st, Some(BoardStatus::Idle)) { "idle" } else { "printing another file" },
                sel.map_or(String::new(), |s| format!(", selected file {s}"))
            )),
        })
    }

    async fn control(&mut self, c: Control) -> Result<Answer, Fault> {
        let (command, want, done) = match c {
            Control::Pause => ("M25", "ok", "paused by the host (M25)"),
            Control::Resume => ("M24", "ok", "resumed (M24)"),
            Control::Stop => ("M33", "", "stopped on the printer (M33)"),
            Control::Printed => return Ok(Answer::Done(String::new())),
        };
        let reply = match self.cmd(command, REPLY_TIMEOUT).await {
            Ok(r) => r,
            Err(UartError::Closed(why)) => return Err(Fault::Lost(why)),
            Err(e) => return Err(Fault::Failed(self.err(ErrorKind::Refused, e))),
        };
        let refused = error_in(&reply).map(str::to_string);
        Ok(match (c, refused) {
            (Control::Stop, Some(e)) => Answer::Refused(format!("M33: {e}")),
            (Control::Stop, None) => Answer::Done(done.into()),
            (_, refused) if refused.is_some() || !reply.iter().any(|l| l.contains(want)) => Answer::Refused(
                format!("`{command}` refused: {}", refused.unwrap_or_else(|| reply.join(" | "))),
            ),
            _ => Answer::Done(done.into()),
        })
    }

    fn pause_reason(&mut self) -> String {
        self.uart
            .as_mut()
            .and_then(Uart::take_unsolicited_error)
            .unwrap_or_else(|| "the printer paused the print itself (it gave no reason)".into())
    }

    async fn remove_ended(&mut self, events: &EventSender) -> Result<(), String> {
        self.clean_storage(None, events).await.map_err(|e| e.to_string())
    }

    async fn evidence(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Evidence, DriverError> {
        self.open().await?;
        let (sel, st) = self.board_state().await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        let Some(name) = sel.filter(|s| crate::printer::job_name::is_file_of(print_id, s)) else {
            return Ok(Evidence::Nothing);
        };
        // The layer and the end need the file's table (its copy on the drive).
        self.table = self.spec.storage.as_ref().and_then(|d| LayerTable::open(&d.join(&name)).ok());
        let (counter, total) = match (st, self.table.is_some()) {
            (Some(BoardStatus::Printing { counter, total, .. }), _) => (counter, total),
            (Some(BoardStatus::Idle), true) => {
                // Idle with the job's file selected: it finished while the daemon was down, or
                // was stopped; what it tells decides, else the print is not proven.
                let done = recorded.map_or(0, |k| k + 1);
                let seen =
                    self.seen_end(&name, done, None).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
                return Ok(Evidence::Ended(seen));
            }
            _ => return Ok(Evidence::Nothing),
        };
        let Some(table) = self.table.as_ref() else {
            return Ok(Evidence::Holds(None));
        };
        if self.counting == Counting::Unknown {
            self.counting = table.counting_of(counter, total);
        }
        let read = match self.counting {
            Counting::Read => Some(counter),
            Counting::Remaining => Some(total.saturating_sub(counter)),
            Counting::Unknown => None,
        };
        let layer = read.and_then(|r| table.layer_at(r)).and_then(|l| l.checked_sub(1));
        Ok(Evidence::Holds(layer))
    }
}
