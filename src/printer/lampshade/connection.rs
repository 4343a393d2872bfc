//! One open line to a lampshade printer: handshake, numbered commands with resend and lost-`ok`
//! recovery, and the windowed, selectively resent frames of a layer transfer.

use super::session::{ConnectOptions, ControlCmd, ControlReceiver, EventSender, HostError, PrintEvent};
use super::tracker::Tracker;
use crate::job::PrintLayer;
use crate::printer::lampshade::protocol::{
    encode_frame, numbered_line, Capabilities, LayerAnnounce, PrinterMsg, StatusReply, FRAME_ABORT,
    FRAME_DATA, FRAME_HEADER_LEN, FRAME_TRAILER_LEN, MAX_FRAME_PAYLOAD, PROTOCOL_VERSION,
};
use crate::printer::link::{self, LinkEvent, SerialLink};
use crate::printer::marlin::{LineBook, LineFailure, LineIo, MarlinOptions, Reply};
use std::collections::VecDeque;
use std::time::Duration;
use tokio::time::Instant;

/// Lost `ok`s in a row before a command gives up (the printer is silent).
const MAX_SILENT: u32 = 3;
/// Tries of one command (resend requests and lost `ok`s) before it gives up.
const MAX_TRIES: u32 = 10;

pub(super) struct Conn {
    pub(super) link: SerialLink,
    pub(super) baud: u32,
    /// The Marlin line numbering of commands.
    book: LineBook,
    pub(super) seq: u16,
    pub(super) caps: Capabilities,
    pub(super) hearing: Hearing,
}

/// When the printer last spoke, for telling a silent printer from a slow one.
pub(super) struct Hearing {
    /// When the printer last said anything.
    pub(super) last_heard: Instant,
    /// Whether [`PrintEvent::NotAnswering`] went out and no line came since.
    pub(super) silent_reported: bool,
}

impl Hearing {
    /// Report once that the printer has said nothing for `threshold` although we wait for it.
    fn note_silence(&mut self, tr: &Tracker, waiting_for: &str, threshold: Duration) {
        let silent = self.last_heard.elapsed();
        if !self.silent_reported && silent >= threshold {
            self.silent_reported = true;
            tr.emit(PrintEvent::NotAnswering { waiting_for: waiting_for.to_string(), silent });
        }
    }
}

fn next_seq(seq: &mut u16) -> u16 {
    *seq = seq.wrapping_add(1);
    *seq
}

/// The next line from the printer, noting that it spoke (and saying so after a silence).
async fn next_line_heard(
    link: &mut SerialLink,
    hearing: &mut Hearing,
    deadline: Instant,
    events: &EventSender,
) -> Result<Option<String>, HostError> {
    match link.recv_until(deadline).await {
        None => Ok(None),
        Some(LinkEvent::Closed(why)) => Err(HostError::Lost(why)),
        Some(LinkEvent::Line(l)) => {
            tracing::trace!(line = %l, "printer");
            if std::mem::take(&mut hearing.silent_reported) {
                let _ = events.send(PrintEvent::Answering { silent: hearing.last_heard.elapsed() });
            }
            hearing.last_heard = Instant::now();
            Ok(Some(l))
        }
    }
}

/// The serial line as the Marlin line protocol sees it, with this printer's reports and frames.
struct FramedIo<'a> {
    link: &'a mut SerialLink,
    hearing: &'a mut Hearing,
    seq: &'a mut u16,
    boot_id: u64,
    tr: &'a mut Tracker,
    /// Silence after which [`PrintEvent::NotAnswering`] goes out.
    threshold: Duration,
}

impl LineIo for FramedIo<'_> {
    type Error = HostError;

    fn send_line(&mut self, line: &str) {
        self.link.send_line(line);
    }

    async fn recv_line(&mut self, deadline: Instant) -> Result<Option<String>, HostError> {
        next_line_heard(self.link, self.hearing, deadline, &self.tr.events).await
    }

    fn take_report(&mut self, msg: &PrinterMsg) -> Result<bool, HostError> {
        if !self.tr.on_report(msg, self.boot_id) {
            return Ok(false);
        }
        if self.tr.rebooted {
            return Err(HostError::Rebooted);
        }
        Ok(true)
    }

    async fn before_retry(&mut self, cmd: &str) -> Result<(), HostError> {
        self.hearing.note_silence(self.tr, cmd, self.threshold);
        // A printer still reading a layer takes the line as frame bytes: bring it to command mode.
        let mut abort = Vec::new();
        encode_frame(&mut abort, next_seq(self.seq), FRAME_ABORT, 0, &[]);
        abort.push(b'\n');
        self.link.send(abort);
        let quiet = Duration::from_millis(100);
        while let Some(l) = self.recv_line(Instant::now() + quiet).await? {
            self.take_report(&PrinterMsg::parse(&l))?;
        }
        Ok(())
    }
}

struct Frame {
    offset: u32,
    len: u32,
    acked: bool,
    /// Seq of the latest transmission, while in flight.
    in_flight: Option<u16>,
}

/// An unnumbered line no other handshake sends: this process, this attempt, and the clock.
fn sync_marker(attempt: u32) -> String {
    let nanos =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
    format!("SYNC{}x{attempt}x{nanos}", std::process::id())
}

/// The line protocol's waits for this printer: a command's `ok` within the command timeout.
fn line_options(opts: &ConnectOptions) -> MarlinOptions {
    MarlinOptions {
        ok_timeout: opts.command_timeout,
        max_retries: MAX_TRIES,
        max_silent: MAX_SILENT,
        handshake_timeout: opts.handshake_timeout,
    }
}

impl Conn {
    pub(super) async fn open(port: &str, baud: u32, opts: &ConnectOptions) -> Result<Conn, HostError> {
        let link = link::open(port, baud)?;
        let mut c = Conn {
            link,
            baud,
            book: LineBook::new(line_options(opts), 0),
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
            hearing: Hearing { last_heard: Instant::now(), silent_reported: false },
        };
        c.handshake(port, opts).await?;
        Ok(c)
    }

    pub(super) async fn handshake(&mut self, port: &str, opts: &ConnectOptions) -> Result<(), HostError> {
        let t0 = Instant::now();
        let deadline = t0 + opts.handshake_timeout;
        let mut heard: Vec<String> = Vec::new();
        let mut attempt = 0u32;
        while Instant::now() < deadline {
            attempt += 1;
            // An abort frame first: a printer left in a layer transfer returns to command mode.
            let mut abort = Vec::new();
            encode_frame(&mut abort, 0, FRAME_ABORT, 0, &[]);
            abort.push(b'\n');
            self.link.send(abort);
            self.drain_until_echo(port, &sync_marker(attempt), &mut heard, deadline).await?;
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
                                // M115 went as line 1.
                                self.book = LineBook::new(line_options(opts), 1);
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

    /// Send the unnumbered `marker` and drop what the printer says until it echoes it back.
    ///
    /// The printer answers lines in order, so whatever comes before the echo answers lines sent
    /// before it — an earlier handshake attempt that was slow, or a host killed mid-command — and
    /// would otherwise be taken for the answers to this connection's first commands (a stale `ok`
    /// taken as `M6003`'s left its status line unread). A printer that does not echo within half a
    /// second is handshaken without the barrier.
    async fn drain_until_echo(
        &mut self,
        port: &str,
        marker: &str,
        heard: &mut Vec<String>,
        deadline: Instant,
    ) -> Result<(), HostError> {
        self.link.send_line(marker);
        let until = (Instant::now() + Duration::from_millis(500)).min(deadline);
        while let Some(ev) = self.link.recv_until(until).await {
            match ev {
                LinkEvent::Closed(why) => return Err(HostError::Lost(format!("{port}: {why}"))),
                LinkEvent::Line(l) if l.contains(marker) => return Ok(()),
                LinkEvent::Line(l) => {
                    tracing::debug!(line = %l, "dropped before the handshake");
                    if heard.len() < 4 {
                        heard.push(l.chars().take(60).collect());
                    }
                }
            }
        }
        Ok(())
    }

    pub(super) async fn next_msg(
        &mut self,
        deadline: Instant,
        events: &EventSender,
    ) -> Result<Option<PrinterMsg>, HostError> {
        let heard = next_line_heard(&mut self.link, &mut self.hearing, deadline, events).await?;
        Ok(heard.map(|l| PrinterMsg::parse(&l)))
    }

    /// Report once that the printer has said nothing for `threshold` although we wait for it.
    pub(super) fn note_silence(&mut self, tr: &Tracker, waiting_for: &str, threshold: Duration) {
        self.hearing.note_silence(tr, waiting_for, threshold);
    }

    pub(super) async fn status(
        &mut self,
        tr: &mut Tracker,
        opts: &ConnectOptions,
    ) -> Result<StatusReply, HostError> {
        let r = self.command("M6003", tr, opts).await?;
        r.lines
            .iter()
            .rev()
            .find_map(|l| if let PrinterMsg::Status(s) = PrinterMsg::parse(l) { Some(s) } else { None })
            .ok_or_else(|| HostError::NoAnswer("M6003 (no status line)".into()))
    }

    /// Send one numbered command and wait for its `ok`, through the one Marlin line protocol
    /// ([`LineBook`]: `Resend:` with or without a following `ok`, `busy:`, lost `ok`s); the printer's
    /// reports that arrive meanwhile go to the tracker, and a lost `ok` first sends an abort frame
    /// in case the printer is still reading a layer.
    pub(super) async fn command(
        &mut self,
        cmd: &str,
        tr: &mut Tracker,
        opts: &ConnectOptions,
    ) -> Result<Reply, HostError> {
        let Conn { link, book, hearing, seq, caps, .. } = self;
        let mut io =
            FramedIo { link, hearing, seq, boot_id: caps.boot_id, tr, threshold: opts.command_timeout };
        match book.exchange(&mut io, cmd, opts.command_timeout).await {
            Ok(mut r) => match r.errors.pop() {
                Some(reason) => Err(HostError::Refused { cmd: cmd.to_string(), reason }),
                None => Ok(r),
            },
            Err(LineFailure::Io(e)) => Err(e),
            Err(LineFailure::GaveUp { silent: true, .. }) => {
                let waited_ms = self.hearing.last_heard.elapsed().as_millis();
                if waited_ms >= opts.command_timeout.as_millis() {
                    Err(HostError::Silent { cmd: cmd.to_string(), waited_ms })
                } else {
                    Err(HostError::NoAnswer(cmd.to_string()))
                }
            }
            Err(LineFailure::GaveUp { retries, .. }) => {
                Err(HostError::NoAnswer(format!("{cmd} (sent {retries} times)")))
            }
            Err(LineFailure::Halted { msg, .. }) => {
                Err(HostError::Refused { cmd: cmd.to_string(), reason: msg })
            }
        }
    }

    pub(super) fn next_seq(&mut self) -> u16 {
        next_seq(&mut self.seq)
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
                    let waited_ms = self.hearing.last_heard.elapsed().as_millis();
                    if waited_ms > (MAX_SILENT + 1) as u128 * opts.command_timeout.as_millis() {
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
