//! One open line to a lampshade printer: handshake, numbered commands with resend and lost-`ok`
//! recovery, and the windowed, selectively resent frames of a layer transfer.

use super::session::{ConnectOptions, ControlCmd, ControlReceiver, EventSender, HostError, PrintEvent};
use super::tracker::Tracker;
use crate::printer::job::PrintLayer;
use crate::printer::lampshade::protocol::{
    encode_frame, numbered_line, Capabilities, LayerAnnounce, PrinterMsg, PrinterStatus, FRAME_ABORT,
    FRAME_DATA, FRAME_HEADER_LEN, FRAME_TRAILER_LEN, MAX_FRAME_PAYLOAD, PROTOCOL_VERSION,
};
use crate::printer::link::{self, LinkEvent, SerialLink};
use std::collections::VecDeque;
use std::time::Duration;
use tokio::time::Instant;

/// What a command got back.
#[derive(Debug, Default)]
pub(super) struct Reply {
    pub(super) lines: Vec<PrinterMsg>,
}

pub(super) struct Conn {
    pub(super) link: SerialLink,
    pub(super) baud: u32,
    pub(super) next_line: u32,
    pub(super) seq: u16,
    pub(super) caps: Capabilities,
    /// When the printer last said anything.
    pub(super) last_heard: Instant,
    /// Whether [`PrintEvent::NotAnswering`] went out and no line came since.
    pub(super) silent_reported: bool,
}

struct Frame {
    offset: u32,
    len: u32,
    acked: bool,
    /// Seq of the latest transmission, while in flight.
    in_flight: Option<u16>,
}

impl Conn {
    pub(super) async fn open(port: &str, baud: u32, opts: &ConnectOptions) -> Result<Conn, HostError> {
        let link = link::open(port, baud)?;
        let mut c = Conn {
            link,
            baud,
            next_line: 1,
            seq: 0,
            caps: Capabilities {
                proto: 0,
                firmware: String::new(),
                printer: String::new(),
                resolution: (0, 0),
                pitch_um: (0.0, 0.0),
                z_max_mm: 0.0,
                slots: 0,
                max_payload: 0,
                window: 0,
                boot_id: 0,
            },
            last_heard: Instant::now(),
            silent_reported: false,
        };
        c.handshake(port, opts).await?;
        Ok(c)
    }

    pub(super) async fn handshake(&mut self, port: &str, opts: &ConnectOptions) -> Result<(), HostError> {
        let t0 = Instant::now();
        let deadline = t0 + opts.handshake_timeout;
        let mut heard: Vec<String> = Vec::new();
        while Instant::now() < deadline {
            // An abort frame first: a printer left in a layer transfer returns to command mode.
            let mut abort = Vec::new();
            encode_frame(&mut abort, 0, FRAME_ABORT, 0, &[]);
            abort.push(b'\n');
            self.link.send(abort);
            self.link.send_line("M110 N0");
            self.link.send_line(&numbered_line(1, "M115"));
            let attempt_end = (Instant::now() + Duration::from_millis(1000)).min(deadline);
            let mut caps: Option<Capabilities> = None;
            loop {
                let ev = self.link.recv_until(attempt_end).await;
                match ev {
                    None => break,
                    Some(LinkEvent::Closed(why)) => return Err(HostError::Lost(format!("{port}: {why}"))),
                    Some(LinkEvent::Line(l)) => {
                        if heard.len() < 4 {
                            heard.push(l.chars().take(60).collect());
                        }
                        match PrinterMsg::parse(&l) {
                            PrinterMsg::Caps(c) => caps = Some(c),
                            PrinterMsg::Ok if caps.is_some() => {
                                let c = caps.take().unwrap();
                                if c.proto != PROTOCOL_VERSION {
                                    return Err(HostError::Version { port: port.to_string(), got: c.proto });
                                }
                                self.caps = c;
                                self.next_line = 2;
                                return Ok(());
                            }
                            _ => {}
                        }
                    }
                }
            }
        }
        let heard = if heard.is_empty() {
            "heard nothing".to_string()
        } else {
            format!("heard {:?}", heard.join(" | "))
        };
        Err(HostError::NoProtocol { port: port.to_string(), waited_ms: t0.elapsed().as_millis(), heard })
    }

    pub(super) async fn next_msg(
        &mut self,
        deadline: Instant,
        events: &EventSender,
    ) -> Result<Option<PrinterMsg>, HostError> {
        match self.link.recv_until(deadline).await {
            None => Ok(None),
            Some(LinkEvent::Closed(why)) => Err(HostError::Lost(why)),
            Some(LinkEvent::Line(l)) => {
                tracing::trace!(line = %l, "printer");
                if std::mem::take(&mut self.silent_reported) {
                    let _ = events.send(PrintEvent::Answering { silent: self.last_heard.elapsed() });
                }
                self.last_heard = Instant::now();
                Ok(Some(PrinterMsg::parse(&l)))
            }
        }
    }

    /// Report once that the printer has said nothing for `threshold` although we wait for it.
    pub(super) fn note_silence(&mut self, tr: &Tracker, waiting_for: &str, threshold: Duration) {
        let silent = self.last_heard.elapsed();
        if !self.silent_reported && silent >= threshold {
            self.silent_reported = true;
            tr.emit(PrintEvent::NotAnswering { waiting_for: waiting_for.to_string(), silent });
        }
    }

    pub(super) async fn status(
        &mut self,
        tr: &mut Tracker,
        opts: &ConnectOptions,
    ) -> Result<PrinterStatus, HostError> {
        let r = self.command("M6003", tr, opts).await?;
        r.lines
            .into_iter()
            .rev()
            .find_map(|m| if let PrinterMsg::Status(s) = m { Some(s) } else { None })
            .ok_or_else(|| HostError::NoAnswer("M6003 (no status line)".into()))
    }

    /// Send one numbered command and wait for its `ok`, handling `Resend:` (with or without a
    /// following `ok`), `busy:`, and lost `ok`s (timeout → abort frame, `M110`, resend).
    pub(super) async fn command(
        &mut self,
        cmd: &str,
        tr: &mut Tracker,
        opts: &ConnectOptions,
    ) -> Result<Reply, HostError> {
        let n = self.next_line;
        let mut reply = Reply::default();
        let mut errors: Vec<String> = Vec::new();
        let mut timeouts = 0;
        let mut resends = 0;
        self.link.send_line(&numbered_line(n, cmd));
        let mut deadline = Instant::now() + opts.command_timeout;
        loop {
            let Some(m) = self.next_msg(deadline, &tr.events).await? else {
                timeouts += 1;
                self.note_silence(tr, cmd, opts.command_timeout);
                if timeouts > 3 {
                    let waited_ms = self.last_heard.elapsed().as_millis();
                    if waited_ms >= opts.command_timeout.as_millis() {
                        return Err(HostError::Silent { cmd: cmd.to_string(), waited_ms });
                    }
                    return Err(HostError::NoAnswer(cmd.to_string()));
                }
                // Lost ok: bring the printer back to command mode at our line number and resend.
                let mut abort = Vec::new();
                encode_frame(&mut abort, self.next_seq(), FRAME_ABORT, 0, &[]);
                abort.push(b'\n');
                self.link.send(abort);
                self.link.send_line(&format!("M110 N{}", n - 1));
                tokio::time::sleep(Duration::from_millis(50)).await;
                self.drain_until_quiet(tr, Duration::from_millis(100)).await?;
                errors.clear();
                self.link.send_line(&numbered_line(n, cmd));
                deadline = Instant::now() + opts.command_timeout;
                continue;
            };
            if tr.on_report(&m, self.caps.boot_id) {
                if tr.rebooted {
                    return Err(HostError::Rebooted);
                }
                continue;
            }
            match m {
                PrinterMsg::Ok => {
                    self.next_line = n + 1;
                    if let Some(e) = errors.pop() {
                        return Err(HostError::Refused { cmd: cmd.to_string(), reason: e });
                    }
                    return Ok(reply);
                }
                PrinterMsg::Resend(r) if r == n + 1 => {
                    // Our line was already consumed (its ok was lost); a trailing ok may follow.
                    self.swallow_ok(tr, Duration::from_millis(100)).await?;
                    self.next_line = n + 1;
                    return Ok(reply);
                }
                PrinterMsg::Resend(r) => {
                    resends += 1;
                    if resends > 10 {
                        return Err(HostError::NoAnswer(format!("{cmd} (resent 10 times)")));
                    }
                    errors.clear();
                    self.swallow_ok(tr, Duration::from_millis(100)).await?;
                    if r != n {
                        // The printer expects another number: tell it ours.
                        self.link.send_line(&format!("M110 N{}", n - 1));
                        self.swallow_ok(tr, Duration::from_millis(200)).await?;
                    }
                    self.link.send_line(&numbered_line(n, cmd));
                    deadline = Instant::now() + opts.command_timeout;
                }
                PrinterMsg::Busy => deadline = Instant::now() + opts.command_timeout,
                PrinterMsg::Error(e) => errors.push(e),
                other => reply.lines.push(other),
            }
        }
    }

    /// Wait up to `grace` for an `ok` that belongs to a resend request.
    pub(super) async fn swallow_ok(&mut self, tr: &mut Tracker, grace: Duration) -> Result<(), HostError> {
        let deadline = Instant::now() + grace;
        while let Some(m) = self.next_msg(deadline, &tr.events).await? {
            if tr.on_report(&m, self.caps.boot_id) {
                continue;
            }
            if m == PrinterMsg::Ok {
                return Ok(());
            }
        }
        Ok(())
    }

    pub(super) async fn drain_until_quiet(
        &mut self,
        tr: &mut Tracker,
        quiet: Duration,
    ) -> Result<(), HostError> {
        while let Some(m) = self.next_msg(Instant::now() + quiet, &tr.events).await? {
            tr.on_report(&m, self.caps.boot_id);
        }
        Ok(())
    }

    pub(super) fn next_seq(&mut self) -> u16 {
        self.seq = self.seq.wrapping_add(1);
        self.seq
    }

    /// Announce a layer and stream its frames with a window, selective resend and a backstop
    /// timer, until the printer verifies it (`layer_ok`).
    pub(super) async fn send_layer(
        &mut self,
        layer: &PrintLayer,
        tr: &mut Tracker,
        control: &mut ControlReceiver,
        opts: &ConnectOptions,
    ) -> Result<(), HostError> {
        let payload = opts.frame_payload.min(self.caps.max_payload).clamp(64, MAX_FRAME_PAYLOAD as u32);
        let window = opts.window.min(self.caps.window).max(1) as usize;
        let mask = &layer.mask;
        let ann = LayerAnnounce {
            index: layer.index,
            size: mask.len() as u32,
            frame_payload: payload,
            crc: crc32fast::hash(mask),
            z_mm: layer.z_mm,
            exposure_s: layer.exposure_s,
            light_off_delay_s: layer.light_off_delay_s,
            lift_mm: layer.lift_mm,
            lift_speed_mm_min: layer.lift_speed_mm_min,
            retract_speed_mm_min: layer.retract_speed_mm_min,
            pwm: layer.pwm,
        };
        let frame_time = Duration::from_secs_f64(
            (payload as usize + FRAME_HEADER_LEN + FRAME_TRAILER_LEN) as f64 * 10.0
                / self.baud.max(300) as f64,
        );
        let backstop = frame_time * (window as u32 + 2) + Duration::from_millis(500);
        let mut attempts = 0;
        'layer: loop {
            attempts += 1;
            if attempts > 3 {
                return Err(HostError::NoAnswer(format!(
                    "layer {} failed verification 3 times",
                    layer.index
                )));
            }
            match self.command(&ann.to_command(), tr, opts).await {
                Ok(_) => {}
                Err(HostError::Refused { reason, .. }) if reason.contains("already stored") => return Ok(()),
                Err(e) => return Err(e),
            }
            let mut frames: Vec<Frame> = (0..mask.len().div_ceil(payload as usize))
                .map(|k| {
                    let off = k * payload as usize;
                    Frame {
                        offset: off as u32,
                        len: (mask.len() - off).min(payload as usize) as u32,
                        acked: false,
                        in_flight: None,
                    }
                })
                .collect();
            // (seq, frame index, sent at) in send order.
            let mut flight: VecDeque<(u16, usize, Instant)> = VecDeque::new();
            let mut resend: VecDeque<usize> = VecDeque::new();
            let mut next_new = 0usize;
            let mut buf = Vec::with_capacity(window * (payload as usize + 32));
            loop {
                if let Ok(c) = control.try_recv() {
                    if c == ControlCmd::Cancel {
                        let mut abort = Vec::new();
                        encode_frame(&mut abort, self.next_seq(), FRAME_ABORT, 0, &[]);
                        self.link.send(abort);
                        return Err(HostError::Cancelled);
                    }
                    tr.pending.push_back(c);
                }
                // Fill the window: resends first, then new frames.
                buf.clear();
                while flight.len() < window {
                    let k = match resend.pop_front() {
                        Some(k) if !frames[k].acked => k,
                        Some(_) => continue,
                        None if next_new < frames.len() => {
                            next_new += 1;
                            next_new - 1
                        }
                        None => break,
                    };
                    let seq = self.next_seq();
                    let f = &mut frames[k];
                    f.in_flight = Some(seq);
                    let (o, l) = (f.offset as usize, f.len as usize);
                    encode_frame(&mut buf, seq, FRAME_DATA, f.offset, &mask[o..o + l]);
                    flight.push_back((seq, k, Instant::now()));
                }
                if !buf.is_empty() {
                    self.link.send(std::mem::take(&mut buf));
                }
                let deadline = flight.front().map_or(Instant::now() + backstop, |(_, _, t)| *t + backstop);
                let Some(m) = self.next_msg(deadline, &tr.events).await? else {
                    let waiting_for = format!("acks for layer {}", layer.index);
                    self.note_silence(tr, &waiting_for, opts.command_timeout);
                    // As long as a command would wait for its ok through all its re-syncs.
                    let waited_ms = self.last_heard.elapsed().as_millis();
                    if waited_ms > 4 * opts.command_timeout.as_millis() {
                        return Err(HostError::Silent { cmd: waiting_for, waited_ms });
                    }
                    // Backstop: the oldest frame (or its ack) vanished; resend it.
                    if let Some((_, k, _)) = flight.pop_front() {
                        frames[k].in_flight = None;
                        if !frames[k].acked {
                            tr.emit(PrintEvent::FrameResent { layer: layer.index, offset: frames[k].offset });
                            resend.push_back(k);
                        }
                    }
                    continue;
                };
                if tr.on_report(&m, self.caps.boot_id) {
                    if tr.rebooted {
                        return Err(HostError::Rebooted);
                    }
                    continue;
                }
                match m {
                    PrinterMsg::Ack { seq, have } | PrinterMsg::Nak { seq, have } => {
                        let is_ack = matches!(m, PrinterMsg::Ack { .. });
                        for f in frames.iter_mut() {
                            if f.offset + f.len <= have {
                                f.acked = true;
                            }
                        }
                        let Some(pos) = flight.iter().position(|(s, _, _)| *s == seq) else { continue };
                        let (_, k, _) = flight.remove(pos).unwrap();
                        frames[k].in_flight = None;
                        if is_ack {
                            frames[k].acked = true;
                        } else if !frames[k].acked {
                            tr.emit(PrintEvent::FrameResent { layer: layer.index, offset: frames[k].offset });
                            resend.push_back(k);
                        }
                        // The line keeps order: frames sent before this one and still unanswered are lost.
                        for (_, k2, _) in flight.drain(..pos) {
                            frames[k2].in_flight = None;
                            if !frames[k2].acked {
                                tr.emit(PrintEvent::FrameResent {
                                    layer: layer.index,
                                    offset: frames[k2].offset,
                                });
                                resend.push_back(k2);
                            }
                        }
                        flight.retain(|(_, k, _)| !frames[*k].acked);
                    }
                    PrinterMsg::LayerOk(k) if k == layer.index => return Ok(()),
                    PrinterMsg::LayerBad(k, why) if k == layer.index => {
                        tracing::warn!(layer = k, %why, "layer failed its CRC; sending it again");
                        continue 'layer;
                    }
                    PrinterMsg::LayerAbort(k) if k == layer.index => continue 'layer,
                    PrinterMsg::Error(e) => tracing::debug!(%e, "printer error during transfer"),
                    _ => {}
                }
            }
        }
    }
}
