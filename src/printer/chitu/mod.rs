//! `chitu-serial`: a ChiTu mainboard over its UART, the job file on a USB drive the host provides
//! (mariner's way, `../shared/specs/real-printers.md` §1).
//!
//! The job is copied into the directory the board sees as its USB drive, the drive re-attached,
//! the file selected with `M23` and started with `M6030`. The board prints on its own clock; the
//! host follows it by polling `M4000` and mapping its byte counter through the job file's layer table
//! (`.ctb`, `.cbddlp` or `.photon`: the only files the board opens, [`READS`]).
//! Stock firmware cannot say it completed a file: once the board is idle, the end is judged
//! ([`crate::printer::ends`]) from the selected file (`M4006`), Z (`M114`) and the layer times.

pub mod mock;
pub mod status;
pub(crate) mod uart;

use crate::printer::drive;
use crate::printer::driver::{
    check_configured_resolution, Backoff, CancellationToken, Control, ControlReceiver, DriverError,
    DriverEvent, DriverKind, DriverSpec, ErrorKind, EventSender, JobFile, Outcome, PrinterDriver,
    PrinterInfo, Progress, Proof, Start,
};
use crate::printer::ends::{self, End, Seen, Since, Word};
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
/// How long (printer seconds) a board may stay idle after `M6030` before it counts as not started.
const START_GRACE_S: f64 = 30.0;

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

/// A ChiTu board on a UART plus its USB-drive storage directory.
pub struct ChituDriver {
    spec: DriverSpec,
    uart: Option<Uart>,
    firmware: String,
    /// How this board's firmware counts bytes, once a print showed it.
    counting: Counting,
    timings: Timings,
}

/// Where a followed print is.
struct Follow {
    name: String,
    table: LayerTable,
    sense: CounterSense,
    /// Layers finished (reported).
    done: u32,
    seen_printing: bool,
    host_paused: bool,
    printer_paused: bool,
    broken: u32,
    /// When the host sent `M6030` (for the estimate when `M4000` is broken).
    started_at: Option<Instant>,
    since: Instant,
    fresh: bool,
    /// The last status whose byte counter showed where the print was: the first layer not
    /// started then, and when.
    seen_at: Option<(u32, Instant)>,
}

impl Follow {
    fn last_finished(&self) -> Option<u32> {
        self.done.checked_sub(1)
    }
}

impl ChituDriver {
    /// A driver for `spec` (nothing is opened yet).
    pub fn new(spec: DriverSpec) -> ChituDriver {
        ChituDriver {
            spec,
            uart: None,
            firmware: String::new(),
            counting: Counting::Unknown,
            timings: Timings::default(),
        }
    }

    /// What the host measured so far.
    pub fn timings(&self) -> &Timings {
        &self.timings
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

    fn progress(&self, f: &Follow) -> Progress {
        let total = f.table.layers();
        let elapsed = f.since.elapsed();
        let done_s = f.table.seconds(0, f.done);
        let rest_s = f.table.seconds(f.done, total);
        let eta = if done_s > 0.0 {
            Some(elapsed.mul_f64(rest_s / done_s))
        } else {
            Some(Duration::from_secs_f64(rest_s * self.spec.time_scale.max(0.0)))
        };
        Progress { layer: f.done, total, elapsed, eta }
    }

    /// Report every layer up to `done` finished.
    fn advance(&self, f: &mut Follow, done: u32, events: &EventSender) {
        let done = done.min(f.table.layers());
        while f.done < done {
            f.done += 1;
            let _ = events.send(DriverEvent::LayerFinished(self.progress(f)));
            if f.done < f.table.layers() {
                let _ = events.send(DriverEvent::LayerStarted(f.done));
            }
        }
    }

    /// The print ended on the printer: the job file goes from the drive.
    async fn ended(&mut self, outcome: Outcome, events: &EventSender) -> Result<Outcome, DriverError> {
        if let Err(e) = self.clean_storage(None, events).await {
            let _ = events.send(DriverEvent::Note(format!("could not remove the ended job file: {e}")));
        }
        Ok(outcome)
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

    /// The board no longer prints `name`: judge the end from what it tells (the selected file, Z)
    /// and the layer times since `seen_at` (`done` layers known finished).
    async fn judge_end(
        &mut self,
        name: &str,
        table: &LayerTable,
        done: u32,
        seen_at: Option<(u32, Instant)>,
    ) -> Result<End, UartError> {
        let sel = self.cmd("M4006", REPLY_TIMEOUT).await?.iter().find_map(|l| parse_m4006(l));
        let z = self.cmd("M114", REPLY_TIMEOUT).await?.iter().find_map(|l| parse_z(l));
        let seen = Seen {
            file: name.to_string(),
            word: Word::Silent,
            selected: Some(sel.as_deref() == Some(name)),
            z_mm: z,
            done,
            // The counter showed the last layer's data read (or the whole file).
            last_layer_read: done + 1 >= table.layers() && seen_at.is_some(),
            since: self.since(name, seen_at),
        };
        Ok(ends::judge(&table.plan(), &seen))
    }

    /// The outcome of a judged end: a finish reports the layers left and how it was judged.
    fn judged(&self, f: &mut Follow, end: End, events: &EventSender) -> Outcome {
        match end {
            End::Finished { how } => {
                self.advance(f, f.table.layers(), events);
                let _ = events.send(DriverEvent::Ended { how });
                Outcome::Finished
            }
            End::Interrupted { reason } => Outcome::Interrupted { last_finished: f.last_finished(), reason },
        }
    }

    /// Reconnect with back-off until `reconnect_for` runs out; `None` when shutdown fired first.
    async fn reconnect(
        &mut self,
        reason: String,
        f: &Follow,
        events: &EventSender,
        shutdown: &CancellationToken,
    ) -> Result<Option<()>, DriverError> {
        self.drop_uart().await;
        let mut backoff = Backoff::new(Duration::from_millis(100), self.spec.reconnect_for);
        let mut last = reason.clone();
        loop {
            backoff.announce(events, &last);
            match self.open().await {
                Ok(()) => {
                    let _ = events.send(DriverEvent::Reconnected);
                    return Ok(Some(()));
                }
                Err(e) => last = e.message,
            }
            if backoff.exhausted() {
                return Err(self
                    .err(
                        ErrorKind::Link,
                        format!(
                            "link to {} lost ({reason}); no answer for {:.0} s ({last})",
                            self.port(),
                            self.spec.reconnect_for.as_secs_f64()
                        ),
                    )
                    .after(f.last_finished()));
            }
            if !backoff.pause(shutdown).await {
                return Ok(None);
            }
        }
    }

    async fn follow(
        &mut self,
        mut f: Follow,
        events: &EventSender,
        control: &mut ControlReceiver,
        shutdown: &CancellationToken,
    ) -> Result<Outcome, DriverError> {
        let total = f.table.layers();
        let mut control_open = true;
        let mut estimating = false;
        loop {
            let ctl = tokio::select! {
                biased;
                _ = shutdown.cancelled() => return Ok(Outcome::Detached { last_finished: f.last_finished() }),
                c = control.recv(), if control_open => match c {
                    Some(c) => Some(c),
                    None => { control_open = false; None }
                },
                _ = tokio::time::sleep(self.poll_interval()) => None,
            };
            if let Some(c) = ctl {
                let (command, want) = match c {
                    Control::Pause => ("M25", "ok"),
                    Control::Resume => ("M24", "ok"),
                    Control::Stop => ("M33", ""),
                    // The board is followed to its end: the operator's word is not needed.
                    Control::Printed => continue,
                };
                match self.cmd(command, REPLY_TIMEOUT).await {
                    Err(UartError::Closed(why)) => {
                        if self.reconnect(why, &f, events, shutdown).await?.is_none() {
                            return Ok(Outcome::Detached { last_finished: f.last_finished() });
                        }
                        if let Some(o) = self.after_reconnect(&mut f, events).await? {
                            return self.ended(o, events).await;
                        }
                        continue;
                    }
                    Err(e) => return Err(self.err(ErrorKind::Refused, e).after(f.last_finished())),
                    Ok(reply) => {
                        let refused = error_in(&reply).map(str::to_string);
                        match c {
                            // Stopping a print the board already ended is still stopped.
                            Control::Stop => {
                                let _ = events.send(DriverEvent::Note(match &refused {
                                    Some(e) => format!("M33: {e}"),
                                    None => "stopped on the printer (M33)".into(),
                                }));
                                return self
                                    .ended(Outcome::Stopped { last_finished: f.last_finished() }, events)
                                    .await;
                            }
                            _ if refused.is_some() || !reply.iter().any(|l| l.contains(want)) => {
                                let _ = events.send(DriverEvent::Note(format!(
                                    "`{command}` refused: {}",
                                    refused.unwrap_or_else(|| reply.join(" | "))
                                )));
                            }
                            Control::Pause => {
                                f.host_paused = true;
                                let _ = events.send(DriverEvent::Paused {
                                    reason: "paused by the host (M25)".into(),
                                    printer_error: false,
                                });
                            }
                            Control::Resume => {
                                f.host_paused = false;
                                f.printer_paused = false;
                                let _ = events.send(DriverEvent::Resumed);
                            }
                            Control::Printed => {}
                        }
                    }
                }
                continue;
            }

            let polled = Instant::now();
            let reply = match self.cmd("M4000", REPLY_TIMEOUT).await {
                Ok(r) => {
                    self.timings.m4000_round_trips.push(polled.elapsed());
                    r
                }
                Err(e) => {
                    let why = e.to_string();
                    if self.reconnect(why, &f, events, shutdown).await?.is_none() {
                        return Ok(Outcome::Detached { last_finished: f.last_finished() });
                    }
                    if let Some(o) = self.after_reconnect(&mut f, events).await? {
                        return self.ended(o, events).await;
                    }
                    continue;
                }
            };
            if let (Some(e), Some(u)) = (error_in(&reply), self.uart.as_mut()) {
                u.note_error(e);
            }
            let fresh = std::mem::take(&mut f.fresh);
            match reply.iter().find_map(|l| parse_m4000(l)) {
                None => {
                    f.broken += 1;
                    if f.broken == BROKEN_AFTER && !estimating {
                        estimating = true;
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
                    if estimating {
                        let Some(t0) = f.started_at else {
                            return Ok(Outcome::Interrupted {
                                last_finished: f.last_finished(),
                                reason: "the printer's M4000 reply has no progress: it cannot prove where the print is".into(),
                            });
                        };
                        let printer_s = t0.elapsed().as_secs_f64() / self.spec.time_scale.max(1e-9);
                        let mut k = f.done;
                        while k < total && f.table.seconds(0, k + 1) <= printer_s {
                            k += 1;
                        }
                        self.advance(&mut f, k, events);
                        if f.done == total {
                            return self.ended(Outcome::Finished, events).await;
                        }
                    }
                }
                Some(BoardStatus::Idle) => {
                    let waited = f.started_at.map_or(f64::INFINITY, |t| t.elapsed().as_secs_f64());
                    if !f.seen_printing {
                        if waited < START_GRACE_S * self.spec.time_scale.max(0.0) {
                            continue;
                        }
                        let reason = "the printer did not start printing".to_string();
                        return self
                            .ended(Outcome::Interrupted { last_finished: f.last_finished(), reason }, events)
                            .await;
                    }
                    // Stock firmware cannot say it completed the file: a board that goes idle the
                    // moment its last layer ends looks like one stopped, unless what it tells says.
                    match self.judge_end(&f.name, &f.table, f.done, f.seen_at).await {
                        Ok(end) => {
                            let o = self.judged(&mut f, end, events);
                            return self.ended(o, events).await;
                        }
                        // The next poll finds the link lost and reconnects.
                        Err(_) => continue,
                    }
                }
                Some(BoardStatus::Printing { counter, total: size, paused }) => {
                    f.broken = 0;
                    if size != f.table.file_len {
                        return Ok(Outcome::Interrupted {
                            last_finished: f.last_finished(),
                            reason: format!(
                                "the printer prints a file of {size} bytes, not {} ({} bytes)",
                                f.name, f.table.file_len
                            ),
                        });
                    }
                    if !f.seen_printing {
                        f.seen_printing = true;
                        let _ = events.send(DriverEvent::LayerStarted(f.done));
                    }
                    if let Some(read) = f.sense.bytes_read(counter, size, fresh) {
                        if read > 0 && self.timings.start_to_first_layer.is_none() {
                            if let Some(t) = f.started_at {
                                self.timings.start_to_first_layer = Some(t.elapsed());
                            }
                        }
                        self.counting = f.sense.counting();
                        let layer = f.table.layer_at(read);
                        if let Some(layer) = layer {
                            self.advance(&mut f, layer, events);
                        }
                        // The board reads a layer whole before exposing it: those after it had not started.
                        f.seen_at = Some((layer.map_or(0, |l| l + 1), Instant::now()));
                    }
                    if paused && !f.host_paused && !f.printer_paused {
                        f.printer_paused = true;
                        let reason =
                            self.uart.as_mut().and_then(Uart::take_unsolicited_error).unwrap_or_else(|| {
                                "the printer paused the print itself (it gave no reason)".into()
                            });
                        let _ = events.send(DriverEvent::Paused { reason, printer_error: true });
                    } else if !paused && (f.printer_paused || f.host_paused) {
                        // Resumed at the printer's own panel.
                        f.printer_paused = false;
                        f.host_paused = false;
                        let _ = events.send(DriverEvent::Resumed);
                    }
                }
            }
        }
    }

    /// After a reconnect: `Some` when the board no longer prints the job (judged finished when it
    /// is idle with the file and what it tells says so, interrupted otherwise).
    async fn after_reconnect(
        &mut self,
        f: &mut Follow,
        events: &EventSender,
    ) -> Result<Option<Outcome>, DriverError> {
        let (sel, st) = match self.board_state().await {
            Ok(s) => s,
            Err(e) => return Err(self.err(ErrorKind::Link, e).after(f.last_finished())),
        };
        let holds = sel.as_deref() == Some(f.name.as_str());
        match st {
            Some(BoardStatus::Printing { .. }) if holds => Ok(None),
            None if holds => Ok(None),
            Some(BoardStatus::Idle) if holds && f.seen_printing => {
                let end = self
                    .judge_end(&f.name, &f.table, f.done, f.seen_at)
                    .await
                    .map_err(|e| self.err(ErrorKind::Link, e).after(f.last_finished()))?;
                Ok(Some(self.judged(f, end, events)))
            }
            _ => Ok(Some(Outcome::Interrupted {
                last_finished: f.last_finished(),
                reason: format!(
                    "after the link came back the printer no longer prints {} (it is {}{}): it rebooted or lost the job",
                    f.name,
                    if matches!(st, Some(BoardStatus::Idle)) { "idle" } else { "printing another file" },
                    sel.map_or(String::new(), |s| format!(", selected file {s}"))
                ),
            })),
        }
    }
}

#[async_trait::async_trait]
impl PrinterDriver for ChituDriver {
    fn name(&self) -> &str {
        &self.spec.name
    }

    fn kind(&self) -> DriverKind {
        DriverKind::ChituSerial
    }

    async fn connect(&mut self) -> Result<PrinterInfo, DriverError> {
        self.open().await?;
        Ok(self.info())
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

    async fn print(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        mut control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError> {
        let path = job.path.clone();
        let table = tokio::task::spawn_blocking(move || LayerTable::open(&path))
            .await
            .map_err(|e| self.err(ErrorKind::Job, e))?
            .map_err(|e| self.err(ErrorKind::Job, e))?;
        let name = crate::printer::job_name::file_name_for(&job.print_id, job.format.format);
        self.open().await?;
        let _ = events.send(DriverEvent::Connected(self.info()));
        let (sel, st) = self.board_state().await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        // A board that already prints this very file (the daemon restarted) is followed, not restarted.
        let holds = sel.as_deref() == Some(name.as_str()) && matches!(st, Some(BoardStatus::Printing { .. }));
        let mut f = Follow {
            name: name.clone(),
            table,
            sense: if holds { CounterSense::known(self.counting) } else { CounterSense::new_print() },
            done: 0,
            seen_printing: false,
            host_paused: false,
            printer_paused: false,
            broken: 0,
            started_at: None,
            since: Instant::now(),
            fresh: false,
            seen_at: None,
        };
        if let Start::Resume { next } = start {
            if !holds && sel.as_deref() == Some(name.as_str()) && st == Some(BoardStatus::Idle) {
                // It finished (or stopped) since it proved the print: judge which.
                f.done = next.min(f.table.layers());
                f.seen_printing = true;
                let end = self
                    .judge_end(&name, &f.table, f.done, None)
                    .await
                    .map_err(|e| self.err(ErrorKind::Connect, e).after(f.last_finished()))?;
                let o = self.judged(&mut f, end, &events);
                return self.ended(o, &events).await;
            }
            if !holds {
                return Ok(Outcome::Interrupted {
                    last_finished: next.checked_sub(1),
                    reason: format!(
                        "the printer does not hold {name} (selected: {}); stock ChiTu firmware cannot resume at a layer",
                        sel.as_deref().unwrap_or("none")
                    ),
                });
            }
            f.done = next;
        }
        if !holds {
            if let Some(BoardStatus::Printing { .. }) = st {
                return Err(self.err(
                    ErrorKind::Refused,
                    format!("the printer is busy printing {}", sel.as_deref().unwrap_or("another file")),
                ));
            }
            self.copy_and_start(job, &name, &events).await?;
            f.started_at = Some(Instant::now());
            f.since = Instant::now();
            f.fresh = true;
        } else {
            let _ = events
                .send(DriverEvent::Note(format!("the printer is already printing {name}: following it")));
        }
        self.follow(f, &events, &mut control, &shutdown).await
    }

    async fn proof_of(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Proof, DriverError> {
        self.open().await?;
        let (sel, st) = self.board_state().await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        let Some(name) = sel.filter(|s| crate::printer::job_name::is_file_of(print_id, s)) else {
            return Ok(Proof::Nothing);
        };
        // The layer and the end need the file's table (its copy on the drive).
        let table = self.spec.storage.as_ref().and_then(|d| LayerTable::open(&d.join(&name)).ok());
        let (counter, total) = match (st, table.as_ref()) {
            (Some(BoardStatus::Printing { counter, total, .. }), _) => (counter, total),
            (Some(BoardStatus::Idle), Some(table)) => {
                // Idle with the job's file selected: it finished while the daemon was down, or
                // was stopped; what it tells decides, else the print is not proven.
                let done = recorded.map_or(0, |k| k + 1);
                let end = self
                    .judge_end(&name, table, done, None)
                    .await
                    .map_err(|e| self.err(ErrorKind::Connect, e))?;
                return Ok(match end {
                    End::Finished { how } => {
                        // Its file goes from the drive, as after a finish followed to the end.
                        let (quiet, _) = tokio::sync::mpsc::unbounded_channel();
                        let _ = self.clean_storage(None, &quiet).await;
                        Proof::Finished { how }
                    }
                    End::Interrupted { reason } => {
                        tracing::warn!(printer = %self.spec.name, "{name} not proven finished: {reason}");
                        Proof::Nothing
                    }
                });
            }
            _ => return Ok(Proof::Nothing),
        };
        let Some(table) = table else {
            return Ok(Proof::Holds(None));
        };
        if self.counting == Counting::Unknown {
            self.counting = table.counting_of(counter, total);
        }
        let counting = self.counting;
        let read = match counting {
            Counting::Read => Some(counter),
            Counting::Remaining => Some(total.saturating_sub(counter)),
            Counting::Unknown => None,
        };
        let layer = read.and_then(|r| table.layer_at(r)).and_then(|l| l.checked_sub(1));
        Ok(Proof::Holds(layer))
    }

    async fn close(&mut self) {
        self.drop_uart().await;
    }
}
