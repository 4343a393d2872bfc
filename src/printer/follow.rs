//! The one follower for file printers: check the printer, put the job's file there, start it,
//! follow its progress, take pause / resume / stop, and prove the print after a restart.
//!
//! Every *file + control* back end (`chitu-serial`, `sdcp`, …) does the same dance over a different
//! wire, so the dance lives here once and a back end is a [`Transport`]: how to reach the printer,
//! put the file there and start it, ask what it is doing, and send it a [`Control`]. A transport
//! reports what the printer says as a [`Report`]; this module turns reports into [`DriverEvent`]s
//! and [`Outcome`]s, reconnects a lost link with the shared back-off, and has every end judged by
//! [`crate::printer::ends::judge`] — while following and after a restart alike — so no two back
//! ends disagree on what finished means.

use crate::printer::driver::{
    Backoff, CancellationToken, Control, ControlReceiver, DriverError, DriverEvent, DriverKind, DriverSpec,
    ErrorKind, EventSender, JobFile, Outcome, PrinterDriver, PrinterInfo, Progress, Proof, Start,
};
use crate::printer::ends::{self, End, Plan, Seen};
use crate::printer::job_name::file_name_for;
use std::time::Duration;
use tokio::time::Instant;

/// What the follower knows of the print it follows, as a transport needs it to read a status.
#[derive(Clone, Debug, PartialEq)]
pub struct Followed {
    /// The job's file name on the printer ([`file_name_for`] the print).
    pub name: String,
    /// Layers known finished.
    pub done: u32,
    /// The printer was seen printing (or holding paused) the job.
    pub seen_printing: bool,
    /// When the host started the print (`None`: the print was met running, after a restart).
    pub started_at: Option<Instant>,
}

/// How a transport call failed.
#[derive(Debug)]
pub enum Fault {
    /// The link is lost (why, in words): the follower reconnects with back-off and asks again.
    Lost(String),
    /// A failure that ends the print with this error (the follower adds the last layer finished).
    Failed(DriverError),
}

/// What one answer of the printer says about the followed print.
#[derive(Debug)]
pub enum Report {
    /// Nothing that moves the print (a message that is no status, a reply without progress yet).
    Quiet,
    /// The printer prints the job, or holds it `paused`: `done` layers finished, when it tells.
    Printing {
        /// Layers finished (`None`: the printer does not tell yet).
        done: Option<u32>,
        /// The printer holds the print paused (by the host, its panel or an error).
        paused: bool,
    },
    /// Firmware that tells no progress: `done` layers finished by the job's layer times.
    Estimated(u32),
    /// The printer is not printing the job yet: the follower waits [`Transport::START_GRACE_S`]
    /// from the start, then gives up.
    NotStarted,
    /// The printer no longer prints the job: what it shows, for [`ends::judge`].
    Ended(Seen),
    /// The print is lost (another file or task, a reboot), in words; its file goes from the printer.
    Interrupted(String),
    /// The print cannot be followed, in words; the printer's storage is left as it is (what it
    /// prints may not be the host's).
    Abandoned(String),
    /// The printer refused the job before printing it.
    Refused(DriverError),
}

/// The printer's answer to a [`Control`] the follower sent.
#[derive(Clone, Debug, PartialEq)]
pub enum Answer {
    /// Done; in words for the log (a pause's reason, a stop's note).
    Done(String),
    /// Refused, in the printer's words (a stop is still a stop: the print is let go).
    Refused(String),
}

/// What the printer shows when a print is about to start or go on.
#[derive(Debug)]
pub struct Found<K> {
    /// It prints (or holds paused) the job's file: the print is followed, not started again.
    pub holds: bool,
    /// It no longer prints the job's file but shows it ended (a print to go on with that ended
    /// while nobody followed): what it shows, asked only for [`Start::Resume`].
    pub ended: Option<Seen>,
    /// It is busy with something else, in words: a new print is refused.
    pub busy: Option<String>,
    /// Why the print to go on with is not there, in words (for [`Start::Resume`] on a printer that
    /// does not hold it).
    pub why_not: String,
    /// An answer the printer already gave that the follower reads first when it holds the print.
    pub first: Option<K>,
}

/// What a printer shows about a print after the daemon restarted.
#[derive(Clone, Debug, PartialEq)]
pub enum Evidence {
    /// It holds the print; the last layer it finished (`None`: none yet, or it cannot tell).
    Holds(Option<u32>),
    /// It shows the print's file ended: what it shows, judged against [`Transport::plan`].
    Ended(Seen),
    /// It does not hold the print.
    Nothing,
}

/// How one family of file printers is reached: the wire under the [`Follower`].
///
/// Calls come one at a time (`&mut self`); none is raced against another except [`wait`], which
/// the follower drops when a control request or shutdown comes first, so it must lose nothing
/// when dropped (a sleep, a receive from a queue). Every call that talks to the printer has its own
/// timeout: the follower never waits on a silent printer except in `wait`.
///
/// [`wait`]: Transport::wait
#[async_trait::async_trait]
pub trait Transport: Send {
    /// What [`wait`](Transport::wait) hands to [`status`](Transport::status): a poll due, a message
    /// pushed by the printer.
    type Tick: Send;
    /// Printer seconds a printer may take from the start to its first status showing the print.
    const START_GRACE_S: f64;
    /// The first wait before reconnecting a lost link (it doubles up to 2 s).
    const FIRST_RETRY: Duration;

    /// Which back end this is.
    fn kind(&self) -> DriverKind;
    /// The printer's spec (name, time scale, reconnect time).
    fn spec(&self) -> &DriverSpec;
    /// Where the printer is, for messages (a port, `host:port`).
    fn address(&self) -> String;
    /// What the printer said it is on the last open.
    fn info(&self) -> PrinterInfo;
    /// Open the link and identify the printer (nothing when it is open).
    async fn open(&mut self) -> Result<(), DriverError>;
    /// Close the link (idempotent); [`open`](Transport::open) opens it again.
    async fn close(&mut self);
    /// Refuse a job this printer cannot print (display, format, storage), before anything is sent.
    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError>;
    /// Read what the transport needs of `job` before it is printed (its layer table).
    async fn prepare(&mut self, job: &JobFile) -> Result<(), DriverError>;
    /// The job as the end's judgement and the estimate need it: the print prepared or last proven.
    fn plan(&self) -> Plan<'_>;
    /// What the printer shows about the job's file `name` before a print of it starts or goes on
    /// from `start`.
    async fn find(&mut self, name: &str, start: Start) -> Result<Found<Self::Tick>, DriverError>;
    /// Put the job's file on the printer as `name` (old job files of the host's removed first),
    /// verify it is there whole, and start it.
    async fn put_and_start(
        &mut self,
        job: &JobFile,
        name: &str,
        events: &EventSender,
    ) -> Result<(), DriverError>;
    /// Wait until the printer has something to tell (a poll due, a message in): must lose nothing
    /// when dropped.
    async fn wait(&mut self) -> Self::Tick;
    /// Read what `tick` brought (asking the printer where it must) about the followed print `f`.
    async fn status(&mut self, tick: Self::Tick, f: &Followed, events: &EventSender)
        -> Result<Report, Fault>;
    /// After a reconnect: what the printer does now about the followed print `f`.
    async fn after_reconnect(&mut self, f: &Followed, events: &EventSender) -> Result<Report, Fault>;
    /// Send a pause, resume or stop ([`Control::Printed`] never reaches a transport).
    async fn control(&mut self, c: Control) -> Result<Answer, Fault>;
    /// Why the printer paused the print itself, in its words where it gave any.
    fn pause_reason(&mut self) -> String;
    /// Remove the host's job files of ended prints from the printer.
    async fn remove_ended(&mut self, events: &EventSender) -> Result<(), String>;
    /// What the printer shows about print `print_id` after a restart (`recorded`: the last layer
    /// the host's state says finished); [`plan`](Transport::plan) then is that print's.
    async fn evidence(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Evidence, DriverError>;
}

/// Where a followed print is.
struct Follow {
    seen: Followed,
    host_paused: bool,
    printer_paused: bool,
    /// Since the follower started following (for the progress' elapsed time and estimate).
    since: Instant,
}

impl Follow {
    fn last_finished(&self) -> Option<u32> {
        self.seen.done.checked_sub(1)
    }
}

/// What the follower does after a report.
enum Next {
    Go,
    /// The print ended on the printer: its file goes.
    End(Outcome),
    /// Let go, leaving the printer's storage as it is.
    Leave(Outcome),
}

/// A file printer driven over transport `T`: the [`PrinterDriver`] every file back end is.
pub struct Follower<T> {
    t: T,
}

impl<T: Transport> Follower<T> {
    /// A driver following prints over `transport`.
    pub fn over(transport: T) -> Follower<T> {
        Follower { t: transport }
    }

    /// The transport (its measurements, for the bench).
    pub fn transport(&self) -> &T {
        &self.t
    }

    fn err(&self, kind: ErrorKind, e: impl std::fmt::Display) -> DriverError {
        DriverError::new(&self.t.spec().name, kind, e.to_string())
    }

    fn total(&self) -> u32 {
        self.t.plan().layers
    }

    fn progress(&self, f: &Follow) -> Progress {
        let plan = self.t.plan();
        let (total, done) = (plan.layers, f.seen.done);
        let elapsed = f.since.elapsed();
        let eta = if plan.seconds.is_empty() {
            (done > 0).then(|| elapsed.mul_f64(total.saturating_sub(done) as f64 / done as f64))
        } else {
            let seconds = |from: u32, to: u32| {
                let to = (to as usize).min(plan.seconds.len());
                plan.seconds[(from as usize).min(to)..to].iter().sum::<f64>()
            };
            let (done_s, rest_s) = (seconds(0, done), seconds(done, total));
            if done_s > 0.0 {
                Some(elapsed.mul_f64(rest_s / done_s))
            } else {
                Some(Duration::from_secs_f64(rest_s * self.t.spec().time_scale.max(0.0)))
            }
        };
        Progress { layer: done, total, elapsed, eta }
    }

    /// Report every layer up to `done` finished.
    fn advance(&self, f: &mut Follow, done: u32, events: &EventSender) {
        let total = self.total();
        let done = done.min(total);
        while f.seen.done < done {
            f.seen.done += 1;
            let _ = events.send(DriverEvent::LayerFinished(self.progress(f)));
            if f.seen.done < total {
                let _ = events.send(DriverEvent::LayerStarted(f.seen.done));
            }
        }
    }

    /// The outcome of a judged end: a finish reports the layers left and how it was judged.
    fn judged(&self, f: &mut Follow, end: End, events: &EventSender) -> Outcome {
        match end {
            End::Finished { how } => {
                self.advance(f, self.total(), events);
                let _ = events.send(DriverEvent::Ended { how });
                Outcome::Finished
            }
            End::Interrupted { reason } => Outcome::Interrupted { last_finished: f.last_finished(), reason },
        }
    }

    /// The print ended on the printer: the job's file goes from it.
    async fn ended(&mut self, outcome: Outcome, events: &EventSender) -> Result<Outcome, DriverError> {
        if let Err(e) = self.t.remove_ended(events).await {
            let _ = events.send(DriverEvent::Note(format!("could not remove the ended job file: {e}")));
        }
        Ok(outcome)
    }

    async fn finish(&mut self, next: Next, events: &EventSender) -> Result<Option<Outcome>, DriverError> {
        match next {
            Next::Go => Ok(None),
            Next::End(o) => self.ended(o, events).await.map(Some),
            Next::Leave(o) => Ok(Some(o)),
        }
    }

    /// Take in one report.
    fn on_report(
        &mut self,
        f: &mut Follow,
        report: Report,
        events: &EventSender,
    ) -> Result<Next, DriverError> {
        let interrupted =
            |f: &Follow, reason: String| Outcome::Interrupted { last_finished: f.last_finished(), reason };
        Ok(match report {
            Report::Quiet => Next::Go,
            Report::Printing { done, paused } => {
                if !f.seen.seen_printing {
                    f.seen.seen_printing = true;
                    let _ = events.send(DriverEvent::LayerStarted(f.seen.done));
                }
                if let Some(done) = done {
                    self.advance(f, done, events);
                }
                if paused && !f.host_paused && !f.printer_paused {
                    f.printer_paused = true;
                    let reason = self.t.pause_reason();
                    let _ = events.send(DriverEvent::Paused { reason, printer_error: true });
                } else if !paused && (f.printer_paused || f.host_paused) {
                    // Resumed at the printer's own panel (or the host's resume took).
                    f.printer_paused = false;
                    f.host_paused = false;
                    let _ = events.send(DriverEvent::Resumed);
                }
                Next::Go
            }
            Report::Estimated(done) => {
                self.advance(f, done, events);
                if f.seen.done >= self.total() {
                    Next::End(Outcome::Finished)
                } else {
                    Next::Go
                }
            }
            Report::NotStarted => {
                let waited = f.seen.started_at.map_or(f64::INFINITY, |t| t.elapsed().as_secs_f64());
                if waited > T::START_GRACE_S * self.t.spec().time_scale.max(0.0) {
                    Next::End(interrupted(f, format!("the printer did not start printing {}", f.seen.name)))
                } else {
                    Next::Go
                }
            }
            Report::Ended(seen) => {
                let end = ends::judge(&self.t.plan(), &seen);
                Next::End(self.judged(f, end, events))
            }
            Report::Interrupted(reason) => Next::End(interrupted(f, reason)),
            Report::Abandoned(reason) => Next::Leave(interrupted(f, reason)),
            Report::Refused(e) => return Err(e.after(f.last_finished())),
        })
    }

    /// Reconnect with back-off until `reconnect_for` runs out; false when shutdown fired first.
    async fn reconnect(
        &mut self,
        reason: &str,
        f: &Follow,
        events: &EventSender,
        shutdown: &CancellationToken,
    ) -> Result<bool, DriverError> {
        self.t.close().await;
        let limit = self.t.spec().reconnect_for;
        let mut backoff = Backoff::new(T::FIRST_RETRY, limit);
        let mut last = reason.to_string();
        loop {
            backoff.announce(events, &last);
            match self.t.open().await {
                Ok(()) => {
                    let _ = events.send(DriverEvent::Reconnected);
                    return Ok(true);
                }
                Err(e) => last = e.message,
            }
            if backoff.exhausted() {
                let message = format!(
                    "link to {} lost ({reason}); no answer for {:.0} s ({last})",
                    self.t.address(),
                    limit.as_secs_f64()
                );
                return Err(self.err(ErrorKind::Link, message).after(f.last_finished()));
            }
            if !backoff.pause(shutdown).await {
                return Ok(false);
            }
        }
    }

    /// After a lost link: reconnect, then read afresh what the printer does.
    async fn recover(
        &mut self,
        why: String,
        f: &mut Follow,
        events: &EventSender,
        shutdown: &CancellationToken,
    ) -> Result<Next, DriverError> {
        let mut why = why;
        loop {
            if !self.reconnect(&why, f, events, shutdown).await? {
                return Ok(Next::Leave(Outcome::Detached { last_finished: f.last_finished() }));
            }
            match self.t.after_reconnect(&f.seen, events).await {
                Ok(r) => return self.on_report(f, r, events),
                Err(Fault::Lost(w)) => why = w,
                Err(Fault::Failed(e)) => return Err(e.after(f.last_finished())),
            }
        }
    }

    /// Send `c`; what the follower does next.
    async fn control(&mut self, c: Control, f: &mut Follow, events: &EventSender) -> Result<Next, Fault> {
        // The printer is followed to its end: the operator's word is not needed.
        if c == Control::Printed {
            return Ok(Next::Go);
        }
        let answer = self.t.control(c).await?;
        match (c, answer) {
            // Stopping a print the printer already ended is still stopped.
            (Control::Stop, Answer::Done(words) | Answer::Refused(words)) => {
                let _ = events.send(DriverEvent::Note(words));
                return Ok(Next::End(Outcome::Stopped { last_finished: f.last_finished() }));
            }
            (_, Answer::Refused(words)) => {
                let _ = events.send(DriverEvent::Note(words));
            }
            (Control::Pause, Answer::Done(reason)) => {
                f.host_paused = true;
                let _ = events.send(DriverEvent::Paused { reason, printer_error: false });
            }
            (Control::Resume, Answer::Done(_)) => {
                f.host_paused = false;
                f.printer_paused = false;
                let _ = events.send(DriverEvent::Resumed);
            }
            (Control::Printed, _) => {}
        }
        Ok(Next::Go)
    }

    async fn follow(
        &mut self,
        mut f: Follow,
        events: &EventSender,
        control: &mut ControlReceiver,
        shutdown: &CancellationToken,
    ) -> Result<Outcome, DriverError> {
        enum Ev<K> {
            Shutdown,
            Control(Option<Control>),
            Tick(K),
        }
        let mut control_open = true;
        loop {
            let ev = tokio::select! {
                biased;
                _ = shutdown.cancelled() => Ev::Shutdown,
                c = control.recv(), if control_open => Ev::Control(c),
                k = self.t.wait() => Ev::Tick(k),
            };
            let step = match ev {
                Ev::Shutdown => return Ok(Outcome::Detached { last_finished: f.last_finished() }),
                Ev::Control(None) => {
                    control_open = false;
                    continue;
                }
                Ev::Control(Some(c)) => self.control(c, &mut f, events).await,
                Ev::Tick(k) => match self.t.status(k, &f.seen, events).await {
                    Ok(r) => self.on_report(&mut f, r, events).map_err(Fault::Failed),
                    Err(e) => Err(e),
                },
            };
            let next = match step {
                Ok(next) => next,
                Err(Fault::Failed(e)) => return Err(e.after(f.last_finished())),
                Err(Fault::Lost(why)) => self.recover(why, &mut f, events, shutdown).await?,
            };
            if let Some(o) = self.finish(next, events).await? {
                return Ok(o);
            }
        }
    }
}

#[async_trait::async_trait]
impl<T: Transport> PrinterDriver for Follower<T> {
    fn name(&self) -> &str {
        &self.t.spec().name
    }

    fn kind(&self) -> DriverKind {
        self.t.kind()
    }

    async fn connect(&mut self) -> Result<PrinterInfo, DriverError> {
        self.t.open().await?;
        Ok(self.t.info())
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        self.t.check(job).await
    }

    async fn print(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        mut control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError> {
        self.t.prepare(job).await?;
        let name = file_name_for(&job.print_id, job.format.format);
        self.t.open().await?;
        let _ = events.send(DriverEvent::Connected(self.t.info()));
        let found = self.t.find(&name, start).await?;
        let total = self.total();
        let mut f = Follow {
            seen: Followed { name: name.clone(), done: 0, seen_printing: false, started_at: None },
            host_paused: false,
            printer_paused: false,
            since: Instant::now(),
        };
        if let Start::Resume { next } = start {
            if !found.holds {
                let Some(seen) = found.ended else {
                    return Ok(Outcome::Interrupted {
                        last_finished: next.checked_sub(1),
                        reason: found.why_not,
                    });
                };
                // It ended since it proved the print: judge how.
                f.seen.done = next.min(total);
                f.seen.seen_printing = true;
                let end = ends::judge(&self.t.plan(), &seen);
                let o = self.judged(&mut f, end, &events);
                return self.ended(o, &events).await;
            }
            f.seen.done = next.min(total);
        }
        if found.holds {
            let _ = events
                .send(DriverEvent::Note(format!("the printer is already printing {name}: following it")));
            if let Some(tick) = found.first {
                let next = match self.t.status(tick, &f.seen, &events).await {
                    Ok(r) => self.on_report(&mut f, r, &events)?,
                    Err(Fault::Failed(e)) => return Err(e.after(f.last_finished())),
                    Err(Fault::Lost(why)) => self.recover(why, &mut f, &events, &shutdown).await?,
                };
                if let Some(o) = self.finish(next, &events).await? {
                    return Ok(o);
                }
            }
        } else {
            if let Some(busy) = found.busy {
                return Err(self.err(ErrorKind::Refused, busy));
            }
            self.t.put_and_start(job, &name, &events).await?;
            f.seen.started_at = Some(Instant::now());
            f.since = Instant::now();
        }
        self.follow(f, &events, &mut control, &shutdown).await
    }

    async fn proof_of(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Proof, DriverError> {
        Ok(match self.t.evidence(print_id, recorded).await? {
            Evidence::Holds(layer) => Proof::Holds(layer),
            Evidence::Nothing => Proof::Nothing,
            Evidence::Ended(seen) => match ends::judge(&self.t.plan(), &seen) {
                End::Finished { how } => {
                    // Its file goes from the printer, as after a finish followed to the end.
                    let (quiet, _) = tokio::sync::mpsc::unbounded_channel();
                    let _ = self.t.remove_ended(&quiet).await;
                    Proof::Finished { how }
                }
                End::Interrupted { reason } => {
                    tracing::warn!(printer = %self.t.spec().name, "{} not proven finished: {reason}", seen.file);
                    Proof::Nothing
                }
            },
        })
    }

    async fn close(&mut self) {
        self.t.close().await;
    }
}
