//! [`PrinterLink`] over a serial line, through `crate::printer::host`.

use super::config::PrinterConfig;
use super::printers::{LinkFactory, PrintEvent, PrintFailure, PrintJob, PrintOutcome, PrinterLink, Proof};
use crate::printer::host::{self, ConnectOptions, PrintSession, Start};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// A printer on a serial port. Calls block on the daemon's runtime (they run on blocking threads).
pub struct SerialPrinterLink {
    printer: PrinterConfig,
    rt: tokio::runtime::Handle,
    session: Option<PrintSession>,
}

impl SerialPrinterLink {
    fn port(&self) -> String {
        self.printer.port.to_string_lossy().into_owned()
    }

    fn session(&mut self) -> Result<&mut PrintSession, PrintFailure> {
        if self.session.is_none() {
            let port = self.port();
            // A session just dropped releases the port from its own threads: wait briefly for it.
            let t0 = std::time::Instant::now();
            let s = loop {
                match self.rt.block_on(PrintSession::connect(
                    &port,
                    self.printer.baud,
                    ConnectOptions::default(),
                )) {
                    Ok(s) => break s,
                    Err(host::HostError::Open(crate::printer::link::OpenError::Busy { .. }))
                        if t0.elapsed() < Duration::from_secs(5) =>
                    {
                        std::thread::sleep(Duration::from_millis(100))
                    }
                    // A host that died mid-frame (daemon killed) leaves the printer inside a
                    // partial frame until its transfer timeout (5 s of silence); stay quiet that
                    // long, then try again.
                    Err(host::HostError::NoProtocol { .. }) if t0.elapsed() < Duration::from_secs(15) => {
                        std::thread::sleep(Duration::from_secs(6))
                    }
                    Err(e) => return Err(PrintFailure { reason: e.to_string(), last_finished: None }),
                }
            };
            self.session = Some(s);
        }
        Ok(self.session.as_mut().expect("session"))
    }
}

impl SerialPrinterLink {
    /// Close the session, waiting until the (exclusively held) port is released.
    fn close_session(&mut self) {
        if let Some(s) = self.session.take() {
            self.rt.block_on(s.close());
        }
    }

    /// A print stopped for shutdown left the printer paused holding the job; the host's resume does
    /// not unpause, so send `M6006` (resume) as a plain command first.
    fn unpause_if_paused(&mut self, print_id: &str) -> Result<(), PrintFailure> {
        let rt = self.rt.clone();
        let session = self.session()?;
        let st = rt
            .block_on(session.status())
            .map_err(|e| PrintFailure { reason: e.to_string(), last_finished: None })?;
        if st.job.as_deref() != Some(print_id) || st.state != "paused" {
            return Ok(());
        }
        self.close_session(); // the port is exclusive: close it for the command sender
        let port = self.port();
        let opts = crate::printer::gcode::SendOptions::default();
        rt.block_on(crate::printer::gcode::send_gcode(
            &port,
            self.printer.baud,
            &["M6006".to_string()],
            &opts,
            |_, _| {},
        ))
        .map_err(|e| PrintFailure { reason: format!("unpausing: {e}"), last_finished: st.last_finished })?;
        Ok(())
    }
}

impl PrinterLink for SerialPrinterLink {
    fn print(
        &mut self,
        job: &PrintJob,
        from: u32,
        events: &mut dyn FnMut(PrintEvent),
        stop: &AtomicBool,
    ) -> Result<PrintOutcome, PrintFailure> {
        let source = crate::slice::format::goo::open_job(&job.goo)
            .map_err(|e| PrintFailure { reason: format!("{e:#}"), last_finished: None })?;
        let rt = self.rt.clone();
        let port = self.port();
        if from > 0 {
            self.unpause_if_paused(&job.print_id)?;
        }
        // From layer 0 too, a printer that already holds this very print (the daemon died right
        // after starting it) is resumed from its own record, not started again.
        let holds = from == 0 && matches!(self.proof_of(&job.print_id), Ok(Proof::Holds(_)));
        let session = self.session()?;
        events(PrintEvent::Connected(format!("{port}: {}", session.capabilities().to_line())));
        let start = if from > 0 || holds { Start::Resume } else { Start::Beginning };
        let (control, control_rx) = host::control_channel();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let mut last = from.checked_sub(1);
        let result = rt.block_on(async {
            let print = session.print(&job.print_id, source, start, tx, control_rx);
            tokio::pin!(print);
            let mut started: Option<u32> = None;
            let mut pausing = false;
            let mut paused = false;
            let mut tick = tokio::time::interval(Duration::from_millis(100));
            loop {
                tokio::select! {
                    r = &mut print => {
                        while let Ok(e) = rx.try_recv() {
                            forward(e, &mut last, &mut started, events);
                        }
                        return Some(r);
                    }
                    Some(e) = rx.recv() => {
                        if matches!(e, host::PrintEvent::Paused(_)) && pausing {
                            paused = true;
                        }
                        forward(e, &mut last, &mut started, events);
                    }
                    _ = tick.tick() => {
                        if !pausing && stop.load(Ordering::SeqCst) {
                            // The printer pauses after the layer exposing now (and lifts).
                            control.pause();
                            pausing = true;
                        }
                    }
                }
                // Stopped once paused and the layer that was exposing has finished.
                if paused && started.is_none_or(|s| last.is_some_and(|l| l >= s)) {
                    return None;
                }
            }
        });
        match result {
            None => {
                // Leave the printer paused, holding the job, for the next start to resume.
                self.close_session();
                Ok(PrintOutcome::Stopped { last_finished: last })
            }
            Some(Ok(host::PrintOutcome::Finished { .. })) => {
                // A new connection per job: a session reused after a finished job was seen to
                // report the next job finished at once.
                self.close_session();
                // Done means every layer reported finished, not just the host's word.
                match last {
                    Some(l) if l + 1 == job.layers => Ok(PrintOutcome::Finished),
                    _ => Err(PrintFailure {
                        reason: format!(
                            "the printer reported {} finished after layer {last:?} of {}",
                            job.print_id, job.layers
                        ),
                        last_finished: last,
                    }),
                }
            }
            Some(Ok(host::PrintOutcome::Interrupted { last_finished, reason })) => {
                self.close_session();
                Ok(PrintOutcome::Interrupted { last_finished: last_finished.or(last), reason })
            }
            Some(Ok(host::PrintOutcome::Cancelled { last_finished })) => {
                Err(PrintFailure { reason: "cancelled".into(), last_finished: last_finished.or(last) })
            }
            Some(Ok(host::PrintOutcome::Failed { reason, last_finished })) => {
                self.close_session();
                Err(PrintFailure { reason, last_finished: last_finished.or(last) })
            }
            Some(Err(host::HostError::ResumeRefused { job, printer })) => {
                self.close_session();
                Ok(PrintOutcome::Interrupted {
                    last_finished: last,
                    reason: format!("the printer no longer holds {job} ({printer})"),
                })
            }
            Some(Err(e)) => {
                self.close_session();
                Err(PrintFailure { reason: e.to_string(), last_finished: last })
            }
        }
    }

    fn proof_of(&mut self, print_id: &str) -> Result<Proof, PrintFailure> {
        let rt = self.rt.clone();
        let session = self.session()?;
        let st = rt
            .block_on(session.status())
            .map_err(|e| PrintFailure { reason: e.to_string(), last_finished: None })?;
        tracing::info!(printer = %self.printer.name, "after restart the printer reports: {}", st.to_line());
        // Only the printer's own record of this very print counts as proof.
        Ok(if st.job.as_deref() == Some(print_id) { Proof::Holds(st.last_finished) } else { Proof::Nothing })
    }
}

fn forward(
    e: host::PrintEvent,
    last: &mut Option<u32>,
    started: &mut Option<u32>,
    events: &mut dyn FnMut(PrintEvent),
) {
    match e {
        host::PrintEvent::LayerFinished(p) => {
            let k = p.layer.saturating_sub(1);
            *last = Some(k);
            events(PrintEvent::LayerFinished(k));
        }
        host::PrintEvent::LayerStarted(k) => {
            *started = Some(k);
            events(PrintEvent::LayerStarted(k));
        }
        host::PrintEvent::LinkCheck { message, .. } => events(PrintEvent::Note(message)),
        host::PrintEvent::PrinterError(m) => events(PrintEvent::Note(format!("printer error: {m}"))),
        host::PrintEvent::Paused(m) => events(PrintEvent::Note(format!("paused: {m}"))),
        host::PrintEvent::Resumed => events(PrintEvent::Note("resumed".into())),
        host::PrintEvent::Reconnecting { attempt, reason } => {
            events(PrintEvent::Note(format!("reconnecting (attempt {attempt}): {reason}")))
        }
        host::PrintEvent::Reconnected { next, last_finished } => events(PrintEvent::Note(format!(
            "reconnected: next layer {next}, printer finished {last_finished:?}"
        ))),
        host::PrintEvent::FrameResent { layer, offset } => {
            events(PrintEvent::Note(format!("frame resent: layer {layer} offset {offset}")))
        }
        host::PrintEvent::NotAnswering { waiting_for, silent } => events(PrintEvent::Note(format!(
            "printer not answering for {:.1} s (waiting for {waiting_for})",
            silent.as_secs_f64()
        ))),
        host::PrintEvent::Answering { silent } => {
            events(PrintEvent::Note(format!("printer answers again after {:.1} s", silent.as_secs_f64())))
        }
        host::PrintEvent::LayerSent { .. } => {}
    }
}

/// Links for configured printers over their serial ports, driven on the current runtime.
pub fn serial_links() -> LinkFactory {
    Arc::new(|p: &PrinterConfig| {
        Box::new(SerialPrinterLink {
            printer: p.clone(),
            rt: tokio::runtime::Handle::current(),
            session: None,
        }) as Box<dyn PrinterLink>
    })
}
