//! What every ChiTu board speaks, whichever wire carries it (`chitu-serial`'s UART, `chitu-network`'s
//! UDP port): the file printers' [`Transport`] for a ChiTu board, over a [`BoardLink`] that says how
//! commands reach the board and how the job's file gets onto its storage.
//!
//! The board prints on its own clock; the host follows it by polling `M4000` and mapping its byte
//! counter through the job file's layer table ([`crate::printer::chitu_status`]). Stock firmware
//! cannot say it completed a file: once the board is idle, the end is judged
//! ([`crate::printer::ends`]) from the selected file (`M4006`), Z (`M114`) and the layer times.

use crate::printer::chitu_status::{
    parse_m4000, parse_m4002, parse_m4006, parse_z, BoardStatus, CounterSense, Counting, LayerTable,
};
use crate::printer::driver::{
    Control, DriverError, DriverEvent, DriverKind, DriverSpec, ErrorKind, EventSender, JobFile, PrinterInfo,
    Start,
};
use crate::printer::ends::{Plan, Seen, Since, Word};
use crate::printer::follow::{Answer, Evidence, Fault, Followed, Found, Report, Transport};
use std::time::{Duration, SystemTime};
use tokio::time::Instant;

/// The job files a ChiTu board opens (mariner's list; Chitubox's encrypted `.ctb` v5 is not among
/// them: printers that need it are refused by profile).
pub const READS: [crate::slice::format::Format; 3] = [
    crate::slice::format::Format::Ctb,
    crate::slice::format::Format::Cbddlp,
    crate::slice::format::Format::Photon,
];

/// How long a plain command may take to answer.
pub(crate) const REPLY_TIMEOUT: Duration = Duration::from_secs(2);
/// Status polls at real speed; scaled by the spec's time scale, so tests poll faster.
const POLL: Duration = Duration::from_secs(2);
/// Consecutive `M4000` replies without a `D:` field before the firmware is taken as broken.
const BROKEN_AFTER: u32 = 3;

/// Why a command to the board got no reply.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum LinkFault {
    /// The link is gone (hung up, or the board answers nothing any more): reconnect.
    #[error("link lost: {0}")]
    Closed(String),
    /// This command got no reply in time, while the link stands.
    #[error("{0}")]
    Timeout(String),
}

/// How commands reach one ChiTu board and how a job's file gets onto its storage.
#[async_trait::async_trait]
pub trait BoardLink: Send {
    /// Which back end this is.
    fn kind(&self) -> DriverKind;
    /// The printer's spec.
    fn spec(&self) -> &DriverSpec;
    /// Where the board is, for messages.
    fn address(&self) -> String;
    /// True while the link is open.
    fn is_open(&self) -> bool;
    /// Open the link (and greet the board as its protocol wants); `M4002` follows.
    async fn open(&mut self) -> Result<(), DriverError>;
    /// Close the link (idempotent).
    async fn close(&mut self);
    /// Send `command` and return its reply lines, the board's `ok` (or error) last.
    async fn command(&mut self, command: &str, timeout: Duration) -> Result<Vec<String>, LinkFault>;
    /// Keep an `Error…` line that came inside another command's reply as the board's own words.
    fn note_error(&mut self, line: &str);
    /// The latest `Error…` line the board sent on its own, if any.
    fn take_unsolicited_error(&mut self) -> Option<String>;
    /// What a reply to `M4002` without a version says about the link, in words.
    fn not_a_board(&self, got: &str) -> String;
    /// Refuse a job the board's storage cannot take, before anything is sent.
    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError>;
    /// Put the job's file on the board's storage as `name`, verified, and start it.
    async fn put_and_start(
        &mut self,
        job: &JobFile,
        name: &str,
        events: &EventSender,
    ) -> Result<(), DriverError>;
    /// Remove the host's job files of ended prints from the board's storage.
    async fn remove_ended(&mut self, events: &EventSender) -> Result<(), DriverError>;
    /// When the job file `name` was put on the board's storage, as far as the host knows.
    fn put_at(&self, name: &str) -> Option<SystemTime>;
    /// The layer table of the job file `name` on the board's storage, where the host can read it.
    fn stored_table(&self, name: &str) -> Option<LayerTable>;
}

/// A ChiTu board over link `L`: the transport under `chitu-serial` and `chitu-network`.
pub struct ChituBoard<L> {
    /// The wire.
    pub link: L,
    firmware: String,
    /// How this board's firmware counts bytes, once a print showed it.
    counting: Counting,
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
    /// From the start until an `M4000` first showed the board reading layer data.
    pub start_to_first_layer: Option<Duration>,
    /// Round trip of every `M4000` poll.
    pub m4000_round_trips: Vec<Duration>,
}

impl<L: BoardLink> ChituBoard<L> {
    /// A board over `link` (nothing is opened yet).
    pub fn new(link: L) -> ChituBoard<L> {
        ChituBoard {
            link,
            firmware: String::new(),
            counting: Counting::Unknown,
            table: None,
            sense: CounterSense::new_print(),
            broken: 0,
            estimating: false,
            fresh: false,
            seen_at: None,
            start_to_first_layer: None,
            m4000_round_trips: Vec::new(),
        }
    }

    fn err(&self, kind: ErrorKind, e: impl std::fmt::Display) -> DriverError {
        DriverError::new(&self.link.spec().name, kind, e.to_string())
    }

    fn time_scale(&self) -> f64 {
        self.link.spec().time_scale
    }

    fn table_len(&self) -> u64 {
        self.table.as_ref().map_or(0, |t| t.file_len)
    }

    async fn cmd(&mut self, command: &str) -> Result<Vec<String>, LinkFault> {
        if !self.link.is_open() {
            return Err(LinkFault::Closed("not connected".into()));
        }
        self.link.command(command, REPLY_TIMEOUT).await
    }

    /// The selected file (M4006; `None`: none is). A reply without M4006's quoted name is not its
    /// answer (over UDP, a late answer to an earlier command) and is asked again, a few times:
    /// taken for "nothing selected" it would judge a finished print interrupted.
    async fn selected_file(&mut self) -> Result<Option<String>, LinkFault> {
        for _ in 0..3 {
            let lines = self.cmd("M4006").await?;
            if lines.iter().any(|l| l.matches('\'').count() >= 2) {
                return Ok(lines.iter().find_map(|l| parse_m4006(l)));
            }
        }
        Ok(None)
    }

    /// The selected file (M4006) and the status (M4000; `None` when the reply has no `D:`).
    async fn board_state(&mut self) -> Result<(Option<String>, Option<BoardStatus>), LinkFault> {
        let sel = self.selected_file().await?;
        let st = self.cmd("M4000").await?;
        Ok((sel, st.iter().find_map(|l| parse_m4000(l))))
    }

    /// Printer seconds since `t`.
    fn printer_seconds_since(&self, t: Instant) -> f64 {
        t.elapsed().as_secs_f64() / self.time_scale().max(1e-9)
    }

    /// Since when the layers left are timed: the last status that showed where the print was, or
    /// else the job's arrival on the storage (the print cannot have started before it).
    fn since(&self, name: &str, seen_at: Option<(u32, Instant)>) -> Option<Since> {
        if let Some((unstarted, at)) = seen_at {
            let what = match unstarted.checked_sub(1) {
                Some(l) => format!("the last status showing layer {l} printing"),
                None => "the last status showing no layer started".into(),
            };
            return Some(Since { unstarted, ago_s: self.printer_seconds_since(at), what });
        }
        let put = self.link.put_at(name)?;
        let ago = SystemTime::now().duration_since(put).ok()?;
        Some(Since {
            unstarted: 0,
            ago_s: ago.as_secs_f64() / self.time_scale().max(1e-9),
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
    ) -> Result<Seen, LinkFault> {
        let sel = self.selected_file().await?;
        let z = self.cmd("M114").await?.iter().find_map(|l| parse_z(l));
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
}

/// The plan of a print with no layers (before a job is prepared).
fn no_plan() -> Plan<'static> {
    Plan { layers: 0, seconds: &[], top_z: None }
}

#[async_trait::async_trait]
impl<L: BoardLink> Transport for ChituBoard<L> {
    /// A poll is due.
    type Tick = ();
    const START_GRACE_S: f64 = 30.0;
    const FIRST_RETRY: Duration = Duration::from_millis(100);

    fn kind(&self) -> DriverKind {
        self.link.kind()
    }

    fn spec(&self) -> &DriverSpec {
        self.link.spec()
    }

    fn address(&self) -> String {
        self.link.address()
    }

    fn info(&self) -> PrinterInfo {
        PrinterInfo {
            model: "ChiTu board".into(),
            firmware: self.firmware.clone(),
            resolution: None,
            detail: format!("ChiTu firmware {} on {}", self.firmware, self.link.address()),
        }
    }

    /// Open the link and ask the firmware version.
    async fn open(&mut self) -> Result<(), DriverError> {
        if self.link.is_open() {
            return Ok(());
        }
        self.link.open().await?;
        let reply = self.link.command("M4002", REPLY_TIMEOUT).await;
        match reply.as_ref().ok().and_then(|r| r.iter().find_map(|l| parse_m4002(l))) {
            Some(v) => {
                self.firmware = v;
                Ok(())
            }
            None => {
                self.link.close().await;
                let got = match reply {
                    Ok(r) => format!("got `{}`", r.join(" | ")),
                    Err(e) => e.to_string(),
                };
                Err(self.err(ErrorKind::Connect, self.link.not_a_board(&got)))
            }
        }
    }

    async fn close(&mut self) {
        self.link.close().await;
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        // A ChiTu board does not report its display: the configured profile's resolution is the
        // check, before anything is sent.
        crate::printer::driver::check_configured_resolution(self.link.spec(), job)?;
        crate::printer::driver::check_file_format(self.link.spec(), &READS, job)?;
        self.link.check(job).await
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
                let seen = self.seen_end(name, done, None).await;
                Some(seen.map_err(|e| self.err(ErrorKind::Connect, e).after(done.checked_sub(1)))?)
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
        self.link.put_and_start(job, name, events).await?;
        self.fresh = true;
        Ok(())
    }

    async fn wait(&mut self) {
        let every = POLL.mul_f64(self.time_scale().clamp(0.0, 1.0)).max(Duration::from_millis(10));
        tokio::time::sleep(every).await
    }

    async fn status(&mut self, (): (), f: &Followed, events: &EventSender) -> Result<Report, Fault> {
        let polled = Instant::now();
        let reply = self.cmd("M4000").await.map_err(|e| Fault::Lost(e.to_string()))?;
        self.m4000_round_trips.push(polled.elapsed());
        if let Some(e) = error_in(&reply) {
            self.link.note_error(e);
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
                    if read > 0 && self.start_to_first_layer.is_none() {
                        self.start_to_first_layer = f.started_at.map(|t| t.elapsed());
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
        let link = |s: &Self, e: LinkFault| Fault::Failed(s.err(ErrorKind::Link, e));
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
        let reply = match self.cmd(command).await {
            Ok(r) => r,
            Err(LinkFault::Closed(why)) => return Err(Fault::Lost(why)),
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
        self.link
            .take_unsolicited_error()
            .unwrap_or_else(|| "the printer paused the print itself (it gave no reason)".into())
    }

    async fn remove_ended(&mut self, events: &EventSender) -> Result<(), String> {
        self.link.remove_ended(events).await.map_err(|e| e.to_string())
    }

    async fn evidence(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Evidence, DriverError> {
        self.open().await?;
        let (sel, st) = self.board_state().await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        let Some(name) = sel.filter(|s| crate::printer::job_name::is_file_of(print_id, s)) else {
            return Ok(Evidence::Nothing);
        };
        // The layer and the end need the file's table (as the host reads the board's copy).
        self.table = self.link.stored_table(&name);
        let (counter, total) = match (st, self.table.is_some()) {
            (Some(BoardStatus::Printing { counter, total, .. }), _) => (counter, total),
            (Some(BoardStatus::Idle), true) => {
                // Idle with the job's file selected: it finished while the daemon was down, or
                // was stopped; what it tells decides, else the print is not proven.
                let done = recorded.map_or(0, |k| k + 1);
                let seen = self.seen_end(&name, done, None).await;
                return Ok(Evidence::Ended(seen.map_err(|e| self.err(ErrorKind::Connect, e))?));
            }
            // The same, with the board's copy out of the host's reach (a board on the network):
            // the board holds the print's file, and its end is judged when the print goes on with
            // the job's own table (the follower finds it ended), from what the board tells then.
            (Some(BoardStatus::Idle), false) => return Ok(Evidence::Holds(recorded)),
            _ => return Ok(Evidence::Nothing),
        };
        let Some(table) = self.table.as_ref() else {
            // Which layer, only the job's table can say: the host's record stands until the
            // print goes on with it and the board's counter shows where it is.
            return Ok(Evidence::Holds(recorded));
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

/// The first line of a reply that says an error, if any.
pub(crate) fn error_in(reply: &[String]) -> Option<&str> {
    reply.iter().map(String::as_str).find(|l| l.contains("Error"))
}
