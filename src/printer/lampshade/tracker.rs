//! What the host knows of a running job, from the printer's reports: which layers are sent, started
//! and finished, faults, reboots, and the ETA from the printer's own layer times.

use super::session::{ControlCmd, EventSender, PrintEvent, Progress};
use crate::printer::lampshade::protocol::{BoardState, PrinterMsg, StatusReply};
use std::collections::VecDeque;
use std::time::Duration;
use tokio::sync::mpsc;

/// Job state as the reports tell it.
pub(super) struct Tracker {
    pub(super) total: u32,
    pub(super) next_to_send: u32,
    pub(super) started: u32,
    pub(super) last_finished: Option<u32>,
    pub(super) fault: Option<String>,
    pub(super) rebooted: bool,
    pub(super) job_done: bool,
    pub(super) t0: std::time::Instant,
    pub(super) finished_this_session: u32,
    pub(super) first_finish: Option<std::time::Instant>,
    /// Printer seconds of each layer (0 until sent), for the ETA.
    pub(super) layer_s: Vec<f64>,
    /// Printer seconds of the layers finished after `first_finish`.
    pub(super) nominal_since_first: f64,
    pub(super) bytes_sent: u64,
    pub(super) link_busy: Duration,
    pub(super) events: EventSender,
    pub(super) pending: VecDeque<ControlCmd>,
}

impl Tracker {
    pub(super) fn emit(&self, e: PrintEvent) {
        let _ = self.events.send(e);
    }

    /// Update from an unsolicited report; returns false for messages meant for the waiter.
    pub(super) fn on_report(&mut self, msg: &PrinterMsg, boot_id: u64) -> bool {
        match msg {
            PrinterMsg::LayerStart(k) => {
                self.started = self.started.max(k + 1);
                self.emit(PrintEvent::LayerStarted(*k));
            }
            PrinterMsg::LayerDone { index, .. } => {
                if self.last_finished.is_none_or(|l| *index > l) {
                    self.last_finished = Some(*index);
                    self.started = self.started.max(index + 1);
                    self.finished_this_session += 1;
                    let now = std::time::Instant::now();
                    if self.first_finish.is_some() {
                        self.nominal_since_first += self.layer_s.get(*index as usize).copied().unwrap_or(0.0);
                    }
                    let first = *self.first_finish.get_or_insert(now);
                    let done = index + 1;
                    let eta = self.eta(*index, now.duration_since(first));
                    let busy = self.link_busy.as_secs_f64();
                    self.emit(PrintEvent::LayerFinished(Progress {
                        layer: done,
                        total: self.total,
                        percent: 100.0 * done as f64 / self.total.max(1) as f64,
                        elapsed: self.t0.elapsed(),
                        eta,
                        throughput_bps: if busy > 0.0 { self.bytes_sent as f64 / busy } else { 0.0 },
                        ahead: self.next_to_send.saturating_sub(self.started),
                    }));
                }
            }
            PrinterMsg::JobDone(_) => self.job_done = true,
            PrinterMsg::Fault(reason) => {
                self.fault = Some(reason.clone());
                self.emit(PrintEvent::PrinterError(reason.clone()));
                self.emit(PrintEvent::Paused(format!("printer fault: {reason}")));
            }
            // The `layer_abort` before it already sent the layer again; taken for a reply, it
            // would fail that announcement (a host stopped past the timeout failed its job so).
            PrinterMsg::TransferTimeout => {
                tracing::warn!(
                    "the printer dropped a layer half-sent: transfer timeout (the host was silent 5 s)"
                )
            }
            PrinterMsg::Start => self.rebooted = true,
            PrinterMsg::Caps(c) if c.boot_id != boot_id => self.rebooted = true,
            _ => return false,
        }
        true
    }

    /// Time left after layer `done_index` finished, `wall` after the first finish this session.
    ///
    /// The printer's own layer times (bottom layers are several times longer) scaled by how fast
    /// it really went (a time-scaled mock, waits for data); layers not yet read count as the last
    /// one sent (after the bottom and transition layers, a job's layers take the same time).
    pub(super) fn eta(&self, done_index: u32, wall: Duration) -> Option<Duration> {
        if self.finished_this_session < 2 {
            return None;
        }
        let remaining = self.total.saturating_sub(done_index + 1) as f64;
        if self.nominal_since_first <= 0.0 {
            // No layer times known (all finished layers were sent by an earlier session).
            let per = wall.as_secs_f64() / (self.finished_this_session - 1) as f64;
            return Some(Duration::from_secs_f64(per * remaining));
        }
        let last_known = self.layer_s[..self.next_to_send.min(self.total) as usize]
            .iter()
            .rev()
            .find(|&&s| s > 0.0)
            .copied()
            .unwrap_or(0.0);
        let left: f64 = self.layer_s[(done_index + 1).min(self.total) as usize..]
            .iter()
            .map(|&s| if s > 0.0 { s } else { last_known })
            .sum();
        let rate = wall.as_secs_f64() / self.nominal_since_first;
        Some(Duration::from_secs_f64((left * rate).max(0.0)))
    }

    pub(super) fn sync(&mut self, st: &StatusReply, slots: u32) {
        self.next_to_send = st.next;
        self.last_finished = st.last_finished;
        // Stored layers not yet started occupy slots.
        let stored = slots.saturating_sub(st.free);
        self.started = st.next.saturating_sub(stored);
        if st.state == BoardState::Fault && self.fault.is_none() {
            self.fault = Some("printer reports a fault".into());
        }
        if st.state == BoardState::Finished {
            self.job_done = true;
        }
    }
}

impl Tracker {
    pub(super) fn new(total: u32, events: EventSender) -> Self {
        Tracker {
            total,
            next_to_send: 0,
            started: 0,
            last_finished: None,
            fault: None,
            rebooted: false,
            job_done: false,
            t0: std::time::Instant::now(),
            finished_this_session: 0,
            first_finish: None,
            layer_s: vec![0.0; total as usize],
            nominal_since_first: 0.0,
            bytes_sent: 0,
            link_busy: Duration::ZERO,
            events,
            pending: VecDeque::new(),
        }
    }

    pub(super) fn detached() -> Self {
        let (tx, _rx) = mpsc::unbounded_channel();
        Tracker::new(0, tx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    pub(super) fn eta_weighs_the_remaining_layers_by_their_own_times() {
        // 2 bottom layers of 40 s, then 8 normal ones of 10 s; the printer runs at 1/100 speed.
        let (tx, _rx) = mpsc::unbounded_channel();
        let mut tr = Tracker::new(10, tx);
        tr.layer_s[..2].fill(40.0);
        tr.layer_s[2..4].fill(10.0);
        tr.next_to_send = 4;
        let boot = 0;
        tr.on_report(&PrinterMsg::LayerDone { index: 0, free: 3 }, boot);
        tr.on_report(&PrinterMsg::LayerDone { index: 1, free: 3 }, boot);
        // After layer 1 (40 s nominal) in 0.4 s wall: 8 layers of 10 s left (unsent ones count as
        // the last sent), so 80 s nominal = 0.8 s wall, not 8 × 0.4 s.
        let eta = tr.eta(1, Duration::from_millis(400)).unwrap().as_secs_f64();
        assert!((eta - 0.8).abs() < 1e-9, "{eta}");
    }
}
