//! `lampshade`: the project's own framed layer protocol (docs/printer-protocol.md) behind the one
//! driver interface. The host streams layers into the printer's slots; the printer exposes them on
//! its own clock and proves its last finished layer after a restart.

use crate::printer::driver::{
    check_resolution, CancellationToken, Control, ControlReceiver, DriverError, DriverEvent, DriverKind,
    DriverSpec, ErrorKind, EventSender, JobFile, Outcome, PrinterDriver, PrinterInfo, Progress, Proof, Start,
};
pub mod connection;
pub mod mock;
pub mod protocol;
pub mod session;
pub(crate) mod tracker;

use crate::printer::link::OpenError;
use session::{self as host, ConnectOptions, HostError, PrintSession};
use std::time::Duration;

/// The `lampshade` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Ok(Box::new(LampshadeDriver { spec, session: None }))
}

/// A printer speaking the framed protocol on a serial port.
pub(crate) struct LampshadeDriver {
    spec: DriverSpec,
    session: Option<PrintSession>,
}

impl LampshadeDriver {
    fn port(&self) -> String {
        self.spec.port.to_string_lossy().into_owned()
    }

    fn err(&self, kind: ErrorKind, e: impl std::fmt::Display) -> DriverError {
        DriverError::new(&self.spec.name, kind, e.to_string())
    }

    fn options(&self) -> ConnectOptions {
        ConnectOptions { reconnect_for: self.spec.reconnect_for, ..ConnectOptions::default() }
    }

    async fn session(&mut self) -> Result<&mut PrintSession, DriverError> {
        if self.session.is_none() {
            let port = self.port();
            let t0 = tokio::time::Instant::now();
            let s = loop {
                match PrintSession::connect(&port, self.spec.baud, self.options()).await {
                    Ok(s) => break s,
                    // A session just closed releases the port from its own threads: wait briefly.
                    Err(HostError::Open(OpenError::Busy { .. })) if t0.elapsed() < Duration::from_secs(5) => {
                        tokio::time::sleep(Duration::from_millis(100)).await
                    }
                    // A host that died mid-frame leaves the printer inside a partial frame until its
                    // transfer timeout (5 s of silence): stay quiet that long, then try again.
                    Err(HostError::NoProtocol { .. }) if t0.elapsed() < Duration::from_secs(15) => {
                        tokio::time::sleep(Duration::from_secs(6)).await
                    }
                    Err(e) => return Err(self.err(ErrorKind::Connect, e)),
                }
            };
            self.session = Some(s);
        }
        Ok(self.session.as_mut().expect("session just opened"))
    }

    fn info(session: &PrintSession) -> PrinterInfo {
        let c = session.capabilities();
        PrinterInfo {
            model: c.printer.clone(),
            firmware: c.firmware.clone(),
            resolution: Some(c.resolution),
            detail: c.to_line(),
        }
    }

    async fn close_session(&mut self) {
        if let Some(s) = self.session.take() {
            s.close().await;
        }
    }

    /// A print left paused by a shutdown: the host's resume does not unpause, so ask the printer.
    async fn unpause_if_paused(&mut self, print_id: &str) -> Result<(), DriverError> {
        let st = {
            let session = self.session().await?;
            session.status().await
        }
        .map_err(|e| self.err(ErrorKind::Connect, e))?;
        if st.job.as_deref() != Some(print_id) || st.state != protocol::BoardState::Paused {
            return Ok(());
        }
        let session = self.session().await?;
        session
            .command("M6006")
            .await
            .map_err(|e| self.err(ErrorKind::Refused, format!("unpausing: {e}")))?;
        Ok(())
    }
}

#[async_trait::async_trait]
impl PrinterDriver for LampshadeDriver {
    fn name(&self) -> &str {
        &self.spec.name
    }

    fn kind(&self) -> DriverKind {
        DriverKind::Lampshade
    }

    async fn connect(&mut self) -> Result<PrinterInfo, DriverError> {
        let session = self.session().await?;
        Ok(Self::info(session))
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        let info = self.connect().await?;
        check_resolution(&self.spec.name, &info, job)?;
        if let Some(want) = &self.spec.expected_model {
            if !info.model.eq_ignore_ascii_case(want) && info.model != "?" {
                return Err(self.err(
                    ErrorKind::Mismatch,
                    format!(
                        "configured as {want}, but the printer on {} says it is {}",
                        self.port(),
                        info.model
                    ),
                ));
            }
        }
        Ok(())
    }

    async fn print(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        mut control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError> {
        let source: Box<dyn crate::job::LayerSource> =
            crate::slice::format::open(&job.path).map_err(|e| self.err(ErrorKind::Job, format!("{e:#}")))?;
        let resume = matches!(start, Start::Resume { .. });
        if resume {
            self.unpause_if_paused(&job.print_id).await?;
        }
        // From layer 0 too, a printer that already holds this very print (the daemon died right
        // after starting it) is resumed from its own record, not started again.
        let holds = !resume && matches!(self.proof_of(&job.print_id, None).await, Ok(Proof::Holds(_)));
        let name = self.spec.name.clone();
        let session = self.session().await?;
        let _ = events.send(DriverEvent::Connected(Self::info(session)));
        let host_start = if resume || holds { host::Start::Resume } else { host::Start::Beginning };
        let (hctl, hctl_rx) = host::control_channel();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let mut last = match start {
            Start::Resume { next } => next.checked_sub(1),
            Start::Beginning => None,
        };
        let mut started: Option<u32> = None;
        let mut detaching = false;
        let mut paused = false;
        let mut stopping = false;
        let result = {
            let print = session.print(&job.print_id, source, host_start, tx, hctl_rx);
            tokio::pin!(print);
            loop {
                tokio::select! {
                    r = &mut print => {
                        while let Ok(e) = rx.try_recv() {
                            forward(e, &mut last, &mut started, &mut paused, &events);
                        }
                        break Some(r);
                    }
                    Some(e) = rx.recv() => forward(e, &mut last, &mut started, &mut paused, &events),
                    c = control.recv(), if !detaching => match c {
                        Some(Control::Pause) => hctl.pause(),
                        Some(Control::Resume) => hctl.resume(),
                        Some(Control::Stop) => { stopping = true; hctl.cancel() }
                        // The printer reports its own end.
                        Some(Control::Printed) | None => {}
                    },
                    _ = shutdown.cancelled(), if !detaching => {
                        // The printer pauses after the layer exposing now (and lifts).
                        hctl.pause();
                        detaching = true;
                    }
                }
                // Let go once paused and the layer that was exposing has finished.
                if detaching && paused && started.is_none_or(|s| last.is_some_and(|l| l >= s)) {
                    break None;
                }
            }
        };
        let fail = |kind, msg: String, last| DriverError::new(&name, kind, msg).after(last);
        let outcome = match result {
            None => {
                // Leave the printer paused, holding the job, for the next start to resume.
                self.close_session().await;
                return Ok(Outcome::Detached { last_finished: last });
            }
            Some(Ok(host::PrintOutcome::Finished { .. })) => match last {
                // Done means every layer reported finished, not just the host's word.
                Some(l) if l + 1 == job.layers => Ok(Outcome::Finished),
                _ => Err(fail(
                    ErrorKind::Refused,
                    format!(
                        "the printer reported {} finished after layer {last:?} of {}",
                        job.print_id, job.layers
                    ),
                    last,
                )),
            },
            Some(Ok(host::PrintOutcome::Interrupted { last_finished, reason })) => {
                Ok(Outcome::Interrupted { last_finished: last_finished.or(last), reason })
            }
            Some(Ok(host::PrintOutcome::Cancelled { last_finished })) if stopping => {
                Ok(Outcome::Stopped { last_finished: last_finished.or(last) })
            }
            Some(Ok(host::PrintOutcome::Cancelled { last_finished })) => {
                Err(fail(ErrorKind::Refused, "cancelled".into(), last_finished.or(last)))
            }
            Some(Ok(host::PrintOutcome::Failed { reason, last_finished })) => {
                Err(fail(ErrorKind::Link, reason, last_finished.or(last)))
            }
            Some(Err(HostError::ResumeRefused { job, printer })) => Ok(Outcome::Interrupted {
                last_finished: last,
                reason: format!("the printer no longer holds {job} ({printer})"),
            }),
            Some(Err(e)) => Err(fail(ErrorKind::Refused, e.to_string(), last)),
        };
        // A new connection per job: a session reused after a finished job was seen to report the
        // next job finished at once.
        self.close_session().await;
        outcome
    }

    async fn proof_of(&mut self, print_id: &str, _recorded: Option<u32>) -> Result<Proof, DriverError> {
        let st = {
            let session = self.session().await?;
            session.status().await
        }
        .map_err(|e| self.err(ErrorKind::Connect, e))?;
        tracing::info!(printer = %self.spec.name, "the printer reports: {}", st.to_line());
        // Only the printer's own record of this very print counts as proof.
        Ok(if st.job.as_deref() == Some(print_id) { Proof::Holds(st.last_finished) } else { Proof::Nothing })
    }

    async fn close(&mut self) {
        self.close_session().await;
    }
}

/// Turn the host's events into the farm's, tracking the last finished and started layer.
fn forward(
    e: host::PrintEvent,
    last: &mut Option<u32>,
    started: &mut Option<u32>,
    paused: &mut bool,
    events: &EventSender,
) {
    let out = match e {
        host::PrintEvent::LayerFinished(p) => {
            *last = Some(p.layer.saturating_sub(1));
            DriverEvent::LayerFinished(Progress {
                layer: p.layer,
                total: p.total,
                elapsed: p.elapsed,
                eta: p.eta,
            })
        }
        host::PrintEvent::LayerStarted(k) => {
            *started = Some(k);
            DriverEvent::LayerStarted(k)
        }
        host::PrintEvent::LinkCheck { message, .. } => DriverEvent::Note(message),
        host::PrintEvent::PrinterError(m) => {
            *paused = true;
            DriverEvent::Paused { reason: m, printer_error: true }
        }
        host::PrintEvent::Paused(m) => {
            *paused = true;
            if m.starts_with("printer fault") {
                return; // already said as PrinterError
            }
            DriverEvent::Paused { reason: m, printer_error: false }
        }
        host::PrintEvent::Resumed => {
            *paused = false;
            DriverEvent::Resumed
        }
        host::PrintEvent::Reconnecting { attempt, reason } => DriverEvent::LinkLost { attempt, reason },
        host::PrintEvent::Reconnected { next, last_finished } => {
            let _ = events.send(DriverEvent::Note(format!(
                "reconnected: next layer {next}, printer finished {last_finished:?}"
            )));
            DriverEvent::Reconnected
        }
        host::PrintEvent::FrameResent { layer, offset } => {
            DriverEvent::Note(format!("frame resent: layer {layer} offset {offset}"))
        }
        host::PrintEvent::NotAnswering { waiting_for, silent } => DriverEvent::Note(format!(
            "printer not answering for {:.1} s (waiting for {waiting_for})",
            silent.as_secs_f64()
        )),
        host::PrintEvent::Answering { silent } => {
            DriverEvent::Note(format!("printer answers again after {:.1} s", silent.as_secs_f64()))
        }
        host::PrintEvent::LayerSent { .. } => return,
    };
    let _ = events.send(out);
}
