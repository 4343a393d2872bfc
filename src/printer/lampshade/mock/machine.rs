//! The mock lampshade printer's one thread: reads (throttled), parses, answers, and runs the layer
//! executor on its own clock.

use super::{GcodeEntry, MockOptions, MockStats};
use crate::printer::journal::{self, JournalEntry};
use crate::printer::lampshade::protocol::{
    parse_command_line, BoardState, Capabilities, CommandWords, Inbound, InboundParser, LayerAnnounce,
    ParsedLine, StatusReply, WordError, FRAME_ABORT, FRAME_DATA, MAX_FRAME_PAYLOAD, PROTOCOL_VERSION,
};
use crate::printer::pty::Pty;
use nix::poll::{PollFd, PollFlags, PollTimeout};
use std::collections::VecDeque;
use std::fs::File;
use std::io::Write;
use std::os::fd::AsFd;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Why the board refuses a command: the text it answers after `Error:`.
#[derive(Debug, thiserror::Error)]
enum Refusal {
    #[error("unknown command \"{0}\"")]
    Unknown(String),
    #[error(transparent)]
    Words(#[from] WordError),
    #[error("M6000 L0: a job needs at least one layer")]
    NoLayers,
    #[error("printer busy with job {job} (layer {layer} of {of}); cancel it first (M6007)")]
    Busy { job: String, layer: u32, of: u32 },
    #[error("no job: send M6000 first")]
    NoJob,
    #[error("no job")]
    NoJobToControl,
    #[error("job {job} is {state}")]
    Ended { job: String, state: BoardState },
    #[error("layer {layer} already stored; next is {next}")]
    Stored { layer: u32, next: u32 },
    #[error("layer {layer} out of order; next is {next}")]
    OutOfOrder { layer: u32, next: u32 },
    #[error("layer {layer} beyond the job's {layers} layers")]
    Beyond { layer: u32, layers: u32 },
    #[error("no free layer slot")]
    NoSlot,
    #[error("frame payload {payload} outside 1..={max}")]
    Payload { payload: u32, max: u32 },
    #[error("layer of {0} bytes is too large")]
    TooLarge(u32),
}

struct StoredLayer {
    ann: LayerAnnounce,
    crc: u32,
}

struct Job {
    id: String,
    layers: u32,
    next_rx: u32,
    last_finished: Option<u32>,
    slots: VecDeque<StoredLayer>,
    state: BoardState,
}

struct Rx {
    ann: LayerAnnounce,
    data: Vec<u8>,
    got: Vec<bool>,
    contiguous: usize,
    last_activity: Instant,
}

impl Rx {
    fn have(&self) -> u32 {
        ((self.contiguous as u64 * self.ann.frame_payload as u64).min(self.ann.size as u64)) as u32
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    LightOff,
    Expose,
    Lift,
    Retract,
}

struct Exec {
    layer: StoredLayer,
    phase: Phase,
    phase_end: Instant,
}

pub(super) struct Machine {
    o: MockOptions,
    pty: Pty,
    parser: InboundParser,
    rng: fastrand::Rng,
    boot_id: u64,
    last_line: u32,
    job: Option<Job>,
    rx: Option<Rx>,
    exec: Option<Exec>,
    starving_since: Option<Instant>,
    journal_file: Option<File>,
    stats: Arc<Mutex<MockStats>>,
    journal: Arc<Mutex<Vec<JournalEntry>>>,
    local: MockStats,
    credit: f64,
    credit_t: Instant,
    bits_to_next_error: u64,
    last_input: Instant,
    faults_fired: (bool, bool, bool),
    stall_fired: bool,
    /// While stalled: until when.
    stalled_until: Option<Instant>,
    /// A raised fault clears by itself then (`error-clear-s`).
    fault_clears_at: Option<Instant>,
    /// Whether a line has been handled yet (`slow-first-s` delays the first).
    answered_first: bool,
}

const RX_TIMEOUT: Duration = Duration::from_secs(5);
/// A frame whose bytes stop for this long before it is complete is dropped (protocol §4).
const FRAME_GAP: Duration = Duration::from_millis(500);

impl Machine {
    pub(super) fn new(
        o: MockOptions,
        pty: Pty,
        journal_file: Option<File>,
        stats: Arc<Mutex<MockStats>>,
        journal: Arc<Mutex<Vec<JournalEntry>>>,
    ) -> Self {
        let mut rng = fastrand::Rng::with_seed(o.seed);
        let boot_id = rng.u64(..);
        let parser = InboundParser::new((o.max_payload as usize).min(MAX_FRAME_PAYLOAD));
        let mut m = Machine {
            pty,
            parser,
            rng,
            boot_id,
            last_line: 0,
            job: None,
            rx: None,
            exec: None,
            starving_since: None,
            journal_file,
            stats,
            journal,
            local: MockStats::default(),
            credit: 0.0,
            credit_t: Instant::now(),
            bits_to_next_error: 0,
            last_input: Instant::now(),
            faults_fired: (false, false, false),
            stall_fired: false,
            stalled_until: None,
            fault_clears_at: None,
            answered_first: false,
            o,
        };
        m.bits_to_next_error = m.draw_error_gap();
        m
    }

    fn caps(&self) -> Capabilities {
        Capabilities {
            proto: PROTOCOL_VERSION,
            firmware: "lampshade-mock".into(),
            printer: self.o.model.name.clone(),
            resolution: self.o.model.resolution,
            pitch_um: self.o.model.pitch_um,
            z_max_mm: self.o.model.z_max_mm,
            slots: self.o.slots,
            max_payload: self.o.max_payload,
            window: self.o.window,
            boot_id: self.boot_id,
        }
    }

    pub(super) fn run(&mut self, stop: &AtomicBool) {
        self.say("start");
        let caps = self.caps().to_line();
        self.say(&caps);
        let mut buf = vec![0u8; 16384];
        while !stop.load(Ordering::Relaxed) {
            if let Some(until) = self.stalled_until {
                // A hung firmware: input piles up in the pty, nothing is answered or exposed.
                let now = Instant::now();
                if now < until {
                    std::thread::sleep((until - now).min(Duration::from_millis(20)));
                    continue;
                }
                self.stalled_until = None;
                // Its own timers stood still too: no transfer timed out, no starving counted.
                if let Some(rx) = &mut self.rx {
                    rx.last_activity = now;
                }
                self.starving_since = None;
                self.last_input = now;
            }
            if self.fault_clears_at.is_some_and(|t| Instant::now() >= t) {
                self.fault_clears_at = None;
                if let Some(j) = self.job.as_mut().filter(|j| j.state == BoardState::Fault) {
                    j.state = BoardState::Printing;
                    self.say("echo:fault cleared at the printer");
                }
            }
            self.step_exec();
            self.check_rx_timeout();
            self.publish();
            let mut timeout = Duration::from_millis(20);
            if let Some(e) = &self.exec {
                timeout = timeout.min(e.phase_end.saturating_duration_since(Instant::now()));
            }
            // Throttle: a token bucket at baud/10 bytes per second.
            let mut allowed = buf.len();
            if let Some(baud) = self.o.baud_limit {
                let rate = baud as f64 / 10.0;
                let now = Instant::now();
                self.credit = (self.credit + rate * now.duration_since(self.credit_t).as_secs_f64())
                    .min((rate * 0.02).max(64.0));
                self.credit_t = now;
                if self.credit < 1.0 {
                    let wait =
                        Duration::from_secs_f64((16.0f64.min(rate * 0.002) - self.credit).max(1.0) / rate);
                    std::thread::sleep(wait.min(timeout).max(Duration::from_micros(200)));
                    continue;
                }
                allowed = (self.credit as usize).min(buf.len());
            }
            let ready = {
                let mut fds = [PollFd::new(self.pty.master.as_fd(), PollFlags::POLLIN)];
                let ms = timeout.as_millis().min(u16::MAX as u128) as u16;
                nix::poll::poll(&mut fds, PollTimeout::from(ms)).unwrap_or(0) > 0
                    && fds[0].revents().is_some_and(|r| r.contains(PollFlags::POLLIN))
            };
            if !ready {
                if self.last_input.elapsed() > FRAME_GAP && self.parser.drop_partial_frame() {
                    self.local.frames_bad += 1;
                }
                if self.o.gcode && self.last_input.elapsed() > Duration::from_secs(1) {
                    // Marlin says `wait` when its queue ran dry.
                    self.say("wait");
                    self.last_input = Instant::now();
                }
                continue;
            }
            let n = match nix::unistd::read(&self.pty.master, &mut buf[..allowed]) {
                Ok(n) => n,
                Err(nix::errno::Errno::EAGAIN) | Err(nix::errno::Errno::EINTR) => continue,
                // EIO: no slave open right now (cannot happen while we hold it); just wait.
                Err(_) => {
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                }
            };
            if n == 0 {
                continue;
            }
            if self.o.baud_limit.is_some() {
                self.credit -= n as f64;
            }
            self.last_input = Instant::now();
            self.local.bytes_in += n as u64;
            self.inject_bit_errors(&mut buf[..n]);
            self.parser.push(&buf[..n]);
            while let Some(item) = self.parser.next_item() {
                self.handle(item);
            }
        }
        self.publish();
    }

    fn publish(&self) {
        if let Ok(mut s) = self.stats.lock() {
            *s = self.local.clone();
        }
    }

    fn draw_error_gap(&mut self) -> u64 {
        let p = self.o.faults.bit_error;
        if p <= 0.0 {
            return u64::MAX;
        }
        // Geometric gap between flipped bits.
        let u = self.rng.f64().max(1e-300);
        (u.ln() / (1.0 - p).ln()).floor() as u64
    }

    fn inject_bit_errors(&mut self, data: &mut [u8]) {
        if self.o.faults.bit_error <= 0.0 {
            return;
        }
        let mut bit = 0u64;
        let total = data.len() as u64 * 8;
        loop {
            let gap = self.bits_to_next_error;
            if bit + gap >= total {
                self.bits_to_next_error = gap - (total - bit);
                return;
            }
            bit += gap;
            data[(bit / 8) as usize] ^= 1 << (bit % 8);
            self.local.bits_flipped += 1;
            bit += 1;
            self.bits_to_next_error = self.draw_error_gap();
        }
    }

    fn say(&self, line: &str) {
        let mut b = Vec::with_capacity(line.len() + 1);
        b.extend_from_slice(line.as_bytes());
        b.push(b'\n');
        self.pty.write(&b);
    }

    fn ok(&mut self) {
        if self.o.gcode && self.rng.f64() < self.o.faults.drop_ack {
            self.local.acks_dropped += 1;
            return;
        }
        self.say("ok");
    }

    fn handle(&mut self, item: Inbound) {
        match item {
            Inbound::Line(l) => self.handle_line(&l),
            Inbound::Frame(h, payload) => match h.kind {
                FRAME_DATA => self.handle_data(h.seq, h.offset, &payload),
                FRAME_ABORT => {
                    if let Some(rx) = self.rx.take() {
                        self.say(&format!("layer_abort {}", rx.ann.index));
                    }
                    self.parser.binary = false;
                }
                _ => {}
            },
            Inbound::BadFrame(h) => {
                self.local.frames_bad += 1;
                if let Some(rx) = &self.rx {
                    let have = rx.have();
                    self.say(&format!("nak {} {}", h.seq, have));
                }
            }
        }
    }

    fn handle_line(&mut self, line: &str) {
        if !std::mem::replace(&mut self.answered_first, true) && self.o.faults.slow_first_s > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(self.o.faults.slow_first_s));
        }
        let cmd = match parse_command_line(line) {
            ParsedLine::Corrupt(_) => {
                self.request_resend("checksum mismatch", true);
                return;
            }
            ParsedLine::Plain(cmd) => {
                if let Some(w) = CommandWords::parse(cmd).filter(|w| w.code.eq_ignore_ascii_case("M110")) {
                    self.last_line = w.req('N').unwrap_or(0);
                    self.ok();
                    return;
                }
                if !self.o.gcode {
                    // The host numbers every command but M110: an unnumbered line is line noise, or
                    // what is left of a line a flipped bit split (a `*` turned into a newline). Its
                    // numbered part is already being resent; an `Error` or `ok` here would be taken
                    // as the answer to that resend, so say nothing that answers.
                    let shown: String = cmd.chars().take(40).filter(|c| !c.is_control()).collect();
                    self.say(&format!("echo:ignored unnumbered line \"{shown}\""));
                    return;
                }
                cmd.to_string()
            }
            ParsedLine::Numbered { n, cmd } => {
                if let Some(w) = CommandWords::parse(cmd).filter(|w| w.code.eq_ignore_ascii_case("M110")) {
                    // Marlin: `N<n> M110 N<k>` sets the last line to k (to n without N).
                    self.last_line = w.req('N').unwrap_or(n);
                    self.ok();
                    return;
                }
                if n != self.last_line.wrapping_add(1) {
                    self.request_resend("Line Number is not Last Line Number+1", true);
                    return;
                }
                if self.o.faults.resend > 0.0 && self.rng.f64() < self.o.faults.resend {
                    // Pretend the line arrived damaged; half the time without the trailing ok.
                    let with_ok = self.rng.bool();
                    self.request_resend("checksum mismatch", with_ok);
                    return;
                }
                self.last_line = n;
                if self.o.gcode {
                    self.journal_gcode(n, cmd);
                }
                cmd.to_string()
            }
        };
        if self.o.faults.busy > 0.0 && self.rng.f64() < self.o.faults.busy {
            self.say("echo:busy: processing");
            std::thread::sleep(Duration::from_millis(20));
            self.say("echo:busy: processing");
        }
        self.execute(&cmd);
    }

    fn request_resend(&mut self, why: &str, with_ok: bool) {
        self.local.resends_requested += 1;
        self.say(&format!("Error:{why}, Last Line: {}", self.last_line));
        self.say(&format!("Resend: {}", self.last_line.wrapping_add(1)));
        if with_ok {
            self.say("ok");
        }
    }

    fn journal_gcode(&mut self, line: u32, cmd: &str) {
        self.local.gcode_lines += 1;
        if let Some(f) = &mut self.journal_file {
            let e = GcodeEntry { line, cmd: cmd.to_string() };
            if let Ok(s) = serde_json::to_string(&e) {
                let _ = writeln!(f, "{s}");
            }
        }
    }

    fn status(&self) -> StatusReply {
        match &self.job {
            Some(j) => StatusReply {
                job: Some(j.id.clone()),
                state: j.state,
                layers: j.layers,
                last_finished: j.last_finished,
                next: j.next_rx,
                free: self.o.slots - j.slots.len() as u32,
            },
            None => StatusReply {
                job: None,
                state: BoardState::Idle,
                layers: 0,
                last_finished: None,
                next: 0,
                free: self.o.slots,
            },
        }
    }

    fn execute(&mut self, cmd: &str) {
        let Some(w) = CommandWords::parse(cmd) else {
            self.ok();
            return;
        };
        let code = w.code.to_ascii_uppercase();
        let result: Result<(), Refusal> = match code.as_str() {
            "M115" => {
                let c = self.caps().to_line();
                self.say(&c);
                Ok(())
            }
            "M105" => {
                self.say("ok T:25.0 /0.0");
                return;
            }
            "M6000" if !self.o.gcode => self.start_job(&w),
            "M6001" if !self.o.gcode => self.announce_layer(&w),
            "M6003" if !self.o.gcode => {
                let s = self.status().to_line();
                self.say(&s);
                Ok(())
            }
            "M6005" | "M6006" | "M6007" if !self.o.gcode => self.control(&code),
            c if c.starts_with('G') || c.starts_with('M') || c.starts_with('T') => {
                if self.o.gcode || matches!(c, "G28" | "G90" | "G91" | "G92" | "M17" | "M18" | "M84") {
                    Ok(())
                } else {
                    self.say(&format!("echo:Unknown command: \"{cmd}\""));
                    Ok(())
                }
            }
            _ => Err(Refusal::Unknown(cmd.to_string())),
        };
        if let Err(e) = result {
            self.say(&format!("Error:{e}"));
        }
        self.ok();
    }

    fn start_job(&mut self, w: &CommandWords<'_>) -> Result<(), Refusal> {
        let id: String = w.req('J')?;
        let layers: u32 = w.req('L')?;
        if layers == 0 {
            return Err(Refusal::NoLayers);
        }
        if let Some(j) = &self.job {
            let active = matches!(j.state, BoardState::Printing | BoardState::Paused | BoardState::Fault);
            let untouched = j.next_rx == 0 && j.last_finished.is_none();
            if active && !(j.id == id && untouched) {
                return Err(Refusal::Busy {
                    job: j.id.clone(),
                    layer: j.last_finished.map_or(0, |l| l + 1),
                    of: j.layers,
                });
            }
        }
        self.job = Some(Job {
            id,
            layers,
            next_rx: 0,
            last_finished: None,
            slots: VecDeque::new(),
            state: BoardState::Printing,
        });
        self.starving_since = None;
        Ok(())
    }

    fn announce_layer(&mut self, w: &CommandWords<'_>) -> Result<(), Refusal> {
        let ann = LayerAnnounce::from_words(w)?;
        let slots = self.o.slots as usize;
        let max_payload = self.o.max_payload;
        let j = self.job.as_mut().ok_or(Refusal::NoJob)?;
        if matches!(j.state, BoardState::Finished | BoardState::Cancelled) {
            return Err(Refusal::Ended { job: j.id.clone(), state: j.state });
        }
        if ann.index < j.next_rx {
            return Err(Refusal::Stored { layer: ann.index, next: j.next_rx });
        }
        if ann.index != j.next_rx {
            return Err(Refusal::OutOfOrder { layer: ann.index, next: j.next_rx });
        }
        if ann.index >= j.layers {
            return Err(Refusal::Beyond { layer: ann.index, layers: j.layers });
        }
        if j.slots.len() >= slots {
            return Err(Refusal::NoSlot);
        }
        if ann.frame_payload == 0 || ann.frame_payload > max_payload {
            return Err(Refusal::Payload { payload: ann.frame_payload, max: max_payload });
        }
        if ann.size > 256 << 20 {
            return Err(Refusal::TooLarge(ann.size));
        }
        let frames = (ann.size as usize).div_ceil(ann.frame_payload as usize).max(1);
        self.rx = Some(Rx {
            data: vec![0; ann.size as usize],
            got: vec![false; frames],
            contiguous: 0,
            last_activity: Instant::now(),
            ann,
        });
        self.parser.binary = true;
        if self.rx.as_ref().is_some_and(|r| r.ann.size == 0) {
            // An empty mask needs no frames.
            self.finish_rx();
        }
        Ok(())
    }

    fn control(&mut self, code: &str) -> Result<(), Refusal> {
        let j = self.job.as_mut().ok_or(Refusal::NoJobToControl)?;
        match code {
            "M6005" => {
                if j.state == BoardState::Printing {
                    j.state = BoardState::Paused;
                }
            }
            "M6006" => {
                if matches!(j.state, BoardState::Paused | BoardState::Fault) {
                    j.state = BoardState::Printing;
                }
            }
            _ => {
                if matches!(j.state, BoardState::Printing | BoardState::Paused | BoardState::Fault) {
                    j.state = BoardState::Cancelled;
                    j.slots.clear();
                    // Stop at once: the layer exposing now is abandoned (not journaled if unexposed).
                    self.exec = None;
                    self.rx = None;
                    self.parser.binary = false;
                }
            }
        }
        Ok(())
    }

    fn handle_data(&mut self, seq: u16, offset: u32, payload: &[u8]) {
        self.local.frames_ok += 1;
        let Some(rx) = &mut self.rx else { return };
        rx.last_activity = Instant::now();
        let f = rx.ann.frame_payload as usize;
        let off = offset as usize;
        let k = off / f;
        let want = f.min(rx.data.len().saturating_sub(off));
        if off % f != 0 || k >= rx.got.len() || payload.len() != want {
            let have = rx.have();
            self.say(&format!("nak {seq} {have}"));
            return;
        }
        rx.data[off..off + want].copy_from_slice(payload);
        rx.got[k] = true;
        while rx.contiguous < rx.got.len() && rx.got[rx.contiguous] {
            rx.contiguous += 1;
        }
        let have = rx.have();
        let complete = rx.contiguous == rx.got.len();
        if !complete && self.rng.f64() < self.o.faults.drop_ack {
            self.local.acks_dropped += 1;
        } else {
            self.say(&format!("ack {seq} {have}"));
        }
        if complete {
            self.finish_rx();
        }
    }

    fn finish_rx(&mut self) {
        let Some(rx) = self.rx.take() else { return };
        self.parser.binary = false;
        let crc = crc32fast::hash(&rx.data);
        if crc != rx.ann.crc {
            self.say(&format!("layer_bad {} crc={crc:08x}", rx.ann.index));
            return;
        }
        let index = rx.ann.index;
        if let Some(j) = &mut self.job {
            j.slots.push_back(StoredLayer { ann: rx.ann, crc });
            j.next_rx = index + 1;
        }
        self.say(&format!("layer_ok {index}"));
        self.step_exec();
    }

    fn check_rx_timeout(&mut self) {
        if self.rx.as_ref().is_some_and(|r| r.last_activity.elapsed() > RX_TIMEOUT) {
            let rx = self.rx.take().unwrap();
            self.parser.binary = false;
            self.say(&format!("layer_abort {}", rx.ann.index));
            self.say("Error:transfer timeout");
        }
    }

    fn scaled(&self, s: f64) -> Duration {
        Duration::from_secs_f64((s * self.o.time_scale).max(0.0))
    }

    /// Advance the layer executor as far as the clock allows.
    fn step_exec(&mut self) {
        loop {
            let now = Instant::now();
            if let Some(e) = &self.exec {
                if now < e.phase_end {
                    return;
                }
                let ann = &e.layer.ann;
                let move_s =
                    |speed: f32| if speed > 0.0 { ann.lift_mm as f64 / speed as f64 * 60.0 } else { 0.0 };
                let (next, dur) = match e.phase {
                    Phase::LightOff => (Some(Phase::Expose), ann.exposure_s as f64),
                    Phase::Expose => (Some(Phase::Lift), move_s(ann.lift_speed_mm_min)),
                    Phase::Lift => (Some(Phase::Retract), move_s(ann.retract_speed_mm_min)),
                    Phase::Retract => (None, 0.0),
                };
                let (phase, phase_end) = (e.phase, e.phase_end);
                if phase == Phase::Expose {
                    self.journal_layer();
                }
                match next {
                    Some(p) => {
                        let end = phase_end + self.scaled(dur);
                        if let Some(e) = self.exec.as_mut() {
                            e.phase = p;
                            e.phase_end = end;
                        }
                    }
                    None => self.finish_layer(),
                }
                continue;
            }
            let Some(j) = &mut self.job else { return };
            if j.state != BoardState::Printing {
                self.starving_since = None;
                return;
            }
            let Some(layer) = j.slots.pop_front() else {
                let waiting = j.last_finished.is_some() && j.last_finished.map_or(0, |l| l + 1) < j.layers;
                if waiting && self.starving_since.is_none() {
                    self.starving_since = Some(now);
                }
                return;
            };
            let ahead = j.slots.len() as u32;
            if let Some(t) = self.starving_since.take() {
                self.local.starved += 1;
                if self.o.time_scale > 0.0 {
                    let w = t.elapsed().as_secs_f64() / self.o.time_scale;
                    self.local.starved_s += w;
                    self.local.starved_max_s = self.local.starved_max_s.max(w);
                }
            }
            self.local.max_ahead = self.local.max_ahead.max(ahead);
            self.local.sum_ahead += ahead as u64;
            let index = layer.ann.index;
            let end = now + self.scaled(layer.ann.light_off_delay_s as f64);
            self.exec = Some(Exec { layer, phase: Phase::LightOff, phase_end: end });
            self.say(&format!("layer_start {index}"));
        }
    }

    fn journal_layer(&mut self) {
        let (Some(e), Some(j)) = (&self.exec, &self.job) else { return };
        let entry = JournalEntry {
            job: j.id.clone(),
            index: e.layer.ann.index,
            z: e.layer.ann.z_mm,
            exposure: e.layer.ann.exposure_s,
            crc: e.layer.crc,
        };
        journal::record(entry, self.journal_file.as_mut(), &self.journal);
        self.local.layers_executed += 1;
    }

    fn finish_layer(&mut self) {
        let Some(e) = self.exec.take() else { return };
        let index = e.layer.ann.index;
        let slots = self.o.slots;
        let Some(j) = &mut self.job else { return };
        j.last_finished = Some(index);
        let free = slots - j.slots.len() as u32 - u32::from(self.rx.is_some());
        let done = index + 1 >= j.layers;
        if done {
            j.state = BoardState::Finished;
        }
        let id = j.id.clone();
        self.say(&format!("layer_done {index} free={free}"));
        if done {
            self.say(&format!("job_done {id}"));
        }
        let f = self.o.faults.clone();
        if f.error_at == Some(index) && !self.faults_fired.2 {
            self.faults_fired.2 = true;
            if let Some(j) = &mut self.job {
                if j.state == BoardState::Printing {
                    j.state = BoardState::Fault;
                }
            }
            self.say("Error:fault resin low");
            self.fault_clears_at = f.error_clear_s.map(|s| Instant::now() + Duration::from_secs_f64(s));
        }
        if f.stall_at == Some(index) && !self.stall_fired {
            self.stall_fired = true;
            self.local.stalls += 1;
            self.stalled_until = Some(Instant::now() + Duration::from_secs_f64(f.stall_s));
        }
        if f.reboot_at == Some(index) && !self.faults_fired.1 {
            self.faults_fired.1 = true;
            self.reboot();
        } else if f.disconnect_at == Some(index) && !self.faults_fired.0 {
            self.faults_fired.0 = true;
            self.disconnect();
        }
    }

    fn reboot(&mut self) {
        self.local.reboots += 1;
        self.job = None;
        self.rx = None;
        self.exec = None;
        self.starving_since = None;
        self.parser.reset();
        self.last_line = 0;
        self.boot_id = self.rng.u64(..);
        std::thread::sleep(Duration::from_millis(20));
        self.say("start");
        let c = self.caps().to_line();
        self.say(&c);
    }

    fn disconnect(&mut self) {
        self.local.disconnects += 1;
        // The line is gone: any transfer in progress is lost, the job and slots are kept.
        self.rx = None;
        self.parser.reset();
        match Pty::open(&self.o.link) {
            Ok(p) => self.pty = p, // the old pair closes here: the host sees a hang-up
            Err(e) => tracing::error!("mock printer: cannot reopen its pty: {e}"),
        }
    }
}
