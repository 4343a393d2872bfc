//! The Marlin host line protocol, once: every G-code client (`lampshade send`, the `direct` driver)
//! goes through [`MarlinClient`].
//!
//! One line in flight (ping-pong), each as `N<n> <cmd>*<xor>`. Handles `ok`, `Resend:` with and
//! without a following `ok`, `busy:` keep-alives (each restarts the wait), `wait`, `Error:` and lost
//! `ok`s: after a timeout the same numbered line is sent again, and Marlin's answer to a duplicate
//! (`Resend: n+1`) tells us it had been consumed, so no line runs twice. Marlin reads the next
//! line only after the one it is executing (an `M400` waits for the moves), so that answer also
//! means the command had finished.

use crate::printer::lampshade::protocol::{numbered_line, PrinterMsg};
use crate::printer::link::{self, LinkEvent, OpenError, SerialLink};
use std::collections::VecDeque;
use std::future::Future;
use std::time::Duration;
use tokio::time::Instant;

/// Lines kept for a `Resend:` that asks for an earlier one.
const HISTORY: usize = 32;

/// How a client waits and retries.
#[derive(Debug, Clone)]
pub struct MarlinOptions {
    /// Wait this long for an `ok` (each `busy:` restarts it) before sending the line again.
    pub ok_timeout: Duration,
    /// Give up on a line after this many timeouts or resend requests.
    pub max_retries: u32,
    /// Give up on a line after this many timeouts in a row (the board is silent).
    pub max_silent: u32,
    /// Give up if the board does not answer `M110` within this long.
    pub handshake_timeout: Duration,
}

impl Default for MarlinOptions {
    fn default() -> Self {
        MarlinOptions {
            ok_timeout: Duration::from_secs(2),
            max_retries: 20,
            max_silent: 20,
            handshake_timeout: Duration::from_secs(4),
        }
    }
}

/// Why a Marlin exchange stopped.
#[derive(Debug, thiserror::Error)]
pub enum MarlinError {
    /// The port could not be opened.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// Nothing answered like Marlin.
    #[error("{port}: no Marlin-style `ok` to M110 within {waited_ms} ms ({heard})")]
    NoProtocol {
        /// Port.
        port: String,
        /// How long we waited.
        waited_ms: u128,
        /// What we heard.
        heard: String,
    },
    /// The line went away.
    #[error("{port}: link lost at line {line}: {why}")]
    Lost {
        /// Port.
        port: String,
        /// Line number in flight.
        line: u32,
        /// Why.
        why: String,
    },
    /// A line could not be delivered.
    #[error("line {line} (`{cmd}`) not accepted after {retries} tries")]
    GaveUp {
        /// Line number.
        line: u32,
        /// The command.
        cmd: String,
        /// Tries.
        retries: u32,
    },
    /// The board halted or stopped itself (`Error:Printer halted`, `… stopped …`, `kill()`).
    #[error("printer halted at line {line}: {msg}")]
    Halted {
        /// Line number.
        line: u32,
        /// Its message.
        msg: String,
    },
}

/// What the board said to one command besides its `ok`.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Reply {
    /// Informational lines before the `ok` (`X:0.00 Y:0.00 Z:1.00 …`, `FIRMWARE_NAME:…`).
    pub lines: Vec<String>,
    /// `Error:` lines about the command (not about transport), in the board's words.
    pub errors: Vec<String>,
}

/// Counters of what the line protocol recovered from.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct LinkStats {
    /// Lines sent again on the board's request.
    pub resends: u32,
    /// Lost `ok`s recovered by timeout.
    pub timeouts: u32,
    /// `busy:` keep-alives seen.
    pub busy: u32,
}

/// A line transport a Marlin-style exchange runs over, with the client's own hooks.
///
/// Architecture invariant: numbering, checksums, `Resend:`, `busy:` and lost `ok`s are handled in
/// [`LineBook::exchange`] only; a client adds what its printer says besides (status reports, frames).
pub(crate) trait LineIo {
    /// Why the transport stopped (the link is gone, or a hook refused to go on).
    type Error;
    /// Send one line (a newline is added).
    fn send_line(&mut self, line: &str);
    /// The next line before `deadline`, `None` when none came.
    fn recv_line(
        &mut self,
        deadline: Instant,
    ) -> impl Future<Output = Result<Option<String>, Self::Error>> + Send;
    /// Take a line that is a report rather than an answer (a layer finished, a fault); true when taken.
    fn take_report(&mut self, _msg: &PrinterMsg) -> Result<bool, Self::Error> {
        Ok(false)
    }
    /// Runs after a wait for `ok` timed out, before the same line goes again.
    fn before_retry(&mut self, _cmd: &str) -> impl Future<Output = Result<(), Self::Error>> + Send {
        async { Ok(()) }
    }
}

/// Why a line exchange stopped.
#[derive(Debug)]
pub(crate) enum LineFailure<E> {
    /// The transport failed.
    Io(E),
    /// The line was not accepted after the allowed tries.
    GaveUp {
        /// Line number.
        line: u32,
        /// Tries.
        retries: u32,
        /// Whether the last tries all timed out (the board said nothing).
        silent: bool,
    },
    /// The board halted (`Error:Printer halted`, `kill()`).
    Halted {
        /// Line number.
        line: u32,
        /// Its message.
        msg: String,
    },
}

impl<E> From<E> for LineFailure<E> {
    fn from(e: E) -> Self {
        LineFailure::Io(e)
    }
}

/// The host side of Marlin's numbered-line protocol, independent of the transport.
#[derive(Debug)]
pub(crate) struct LineBook {
    opts: MarlinOptions,
    /// Number of the last line sent.
    last: u32,
    history: VecDeque<(u32, String)>,
    stats: LinkStats,
    /// Set after a halt that no `ok` followed: numbering is re-set before the next line.
    resync: bool,
}

impl LineBook {
    /// A book whose last line is `last` (0 right after `M110 N0`).
    pub fn new(opts: MarlinOptions, last: u32) -> LineBook {
        LineBook {
            opts,
            last,
            history: VecDeque::with_capacity(HISTORY),
            stats: LinkStats::default(),
            resync: false,
        }
    }

    /// Number of the last line sent (`N`).
    pub(crate) fn last_line(&self) -> u32 {
        self.last
    }

    /// What the protocol recovered from so far.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    /// How this book waits and retries.
    pub fn options(&self) -> &MarlinOptions {
        &self.opts
    }

    /// Send `cmd` as the next numbered line over `io` and wait up to `timeout` (restarted by each
    /// `busy:`) for its `ok` before sending it again.
    pub(crate) async fn exchange<L: LineIo>(
        &mut self,
        io: &mut L,
        cmd: &str,
        timeout: Duration,
    ) -> Result<Reply, LineFailure<L::Error>> {
        if self.resync {
            self.resync = false;
            let last = self.last;
            io.send_line(&format!("M110 N{last}"));
            let _ = self.wait_ok(io, self.opts.ok_timeout).await?;
        }
        let n = self.last + 1;
        self.last = n;
        if self.history.len() == HISTORY {
            self.history.pop_front();
        }
        self.history.push_back((n, cmd.to_string()));
        let mut cur = n;
        let mut tries = 0u32;
        let mut silent = 0u32;
        let mut reply = Reply::default();
        loop {
            let line = self.history.iter().find(|(k, _)| *k == cur).map(|(_, c)| c.clone());
            let Some(line) = line else {
                // Asked for a line we no longer hold: say where we are instead.
                io.send_line(&format!("M110 N{}", cur - 1));
                cur = n;
                continue;
            };
            io.send_line(&numbered_line(cur, &line));
            let wait = if cur == n { timeout } else { self.opts.ok_timeout };
            let next = self.wait_answer(io, cur, wait, &mut reply).await?;
            match next {
                Answer::Next(next) => {
                    silent = 0;
                    if next > cur {
                        if cur == n {
                            return Ok(reply);
                        }
                        tries = 0;
                    } else {
                        tries += 1;
                    }
                    cur = next.min(n);
                }
                Answer::Timeout => {
                    tries += 1;
                    silent += 1;
                    if silent > self.opts.max_silent {
                        return Err(LineFailure::GaveUp { line: n, retries: tries, silent: true });
                    }
                    io.before_retry(cmd).await?;
                }
            }
            if tries > self.opts.max_retries {
                return Err(LineFailure::GaveUp { line: n, retries: tries, silent: false });
            }
        }
    }

    /// Wait for the answer to line `n`: the line to send next (`n + 1` when it was consumed).
    async fn wait_answer<L: LineIo>(
        &mut self,
        io: &mut L,
        n: u32,
        timeout: Duration,
        reply: &mut Reply,
    ) -> Result<Answer, LineFailure<L::Error>> {
        let mut deadline = Instant::now() + timeout;
        let mut errors: Vec<String> = Vec::new();
        loop {
            let Some(l) = io.recv_line(deadline).await? else {
                self.stats.timeouts += 1;
                return Ok(Answer::Timeout); // lost ok: send the same line again
            };
            let msg = PrinterMsg::parse(&l);
            if io.take_report(&msg)? {
                continue;
            }
            match msg {
                PrinterMsg::Ok => {
                    reply.errors.append(&mut errors);
                    return Ok(Answer::Next(n + 1));
                }
                PrinterMsg::Resend(r) => {
                    // The error before a resend is about transport, not the command.
                    errors.clear();
                    // A following ok belongs to the resend request; give it a moment.
                    let grace = Instant::now() + Duration::from_millis(100);
                    while let Some(l) = io.recv_line(grace).await? {
                        let m = PrinterMsg::parse(&l);
                        if !io.take_report(&m)? && m == PrinterMsg::Ok {
                            break;
                        }
                    }
                    if r == n + 1 {
                        // Our line had been consumed; only its ok was lost.
                        return Ok(Answer::Next(n + 1));
                    }
                    self.stats.resends += 1;
                    if r >= 1 && r <= n {
                        return Ok(Answer::Next(r));
                    }
                    // A number we never sent: tell the board where we are.
                    io.send_line(&format!("M110 N{}", n - 1));
                    return Ok(Answer::Next(n));
                }
                PrinterMsg::Busy => {
                    self.stats.busy += 1;
                    deadline = Instant::now() + timeout;
                }
                PrinterMsg::Error(e) | PrinterMsg::Fault(e) => {
                    if is_halt(&e) {
                        // A stopped board still answers `ok`; a killed one says nothing more.
                        let grace = Instant::now() + self.opts.ok_timeout.min(Duration::from_millis(500));
                        let mut acked = false;
                        while let Some(l) = io.recv_line(grace).await? {
                            if PrinterMsg::parse(&l) == PrinterMsg::Ok {
                                acked = true;
                                break;
                            }
                        }
                        self.resync = !acked;
                        return Err(LineFailure::Halted { line: n, msg: e });
                    }
                    errors.push(e);
                }
                _ if reply.lines.len() < 64 => reply.lines.push(l),
                _ => {}
            }
        }
    }

    async fn wait_ok<L: LineIo>(
        &mut self,
        io: &mut L,
        timeout: Duration,
    ) -> Result<bool, LineFailure<L::Error>> {
        let deadline = Instant::now() + timeout;
        while let Some(l) = io.recv_line(deadline).await? {
            let m = PrinterMsg::parse(&l);
            if !io.take_report(&m)? && m == PrinterMsg::Ok {
                return Ok(true);
            }
        }
        Ok(false)
    }
}

/// What came back for one try of a line.
enum Answer {
    /// Send this line next (`n + 1`: the line was consumed).
    Next(u32),
    /// Nothing within the wait: the `ok` was lost, or the board is silent.
    Timeout,
}

/// A serial port as a [`LineIo`] for [`MarlinClient`].
struct PortIo<'a> {
    link: &'a mut SerialLink,
    port: &'a str,
    line: u32,
}

impl LineIo for PortIo<'_> {
    type Error = MarlinError;

    fn send_line(&mut self, line: &str) {
        self.link.send_line(line);
    }

    async fn recv_line(&mut self, deadline: Instant) -> Result<Option<String>, MarlinError> {
        match self.link.recv_until(deadline).await {
            None => Ok(None),
            Some(LinkEvent::Line(l)) => Ok(Some(l)),
            Some(LinkEvent::Closed(why)) => {
                Err(MarlinError::Lost { port: self.port.to_string(), line: self.line, why })
            }
        }
    }
}

/// A Marlin host-protocol connection.
pub(crate) struct MarlinClient {
    link: SerialLink,
    port: String,
    book: LineBook,
}

fn is_halt(msg: &str) -> bool {
    let lower = msg.to_lowercase();
    lower.contains("halted") || lower.contains("kill") || lower.contains("stopped")
}

impl MarlinClient {
    /// Open `port`, reset line numbers with `M110 N0` and wait for its `ok`.
    pub async fn connect(port: &str, baud: u32, opts: MarlinOptions) -> Result<MarlinClient, MarlinError> {
        let t0 = Instant::now();
        let mut link = link::open(port, baud)?;
        let hs_deadline = t0 + opts.handshake_timeout;
        let mut heard = Vec::new();
        'hs: loop {
            link.send_line("M110 N0");
            let attempt = (Instant::now() + Duration::from_millis(800)).min(hs_deadline);
            loop {
                match link.recv_until(attempt).await {
                    Some(LinkEvent::Line(l)) => {
                        if PrinterMsg::parse(&l) == PrinterMsg::Ok {
                            break 'hs;
                        }
                        if heard.len() < 4 {
                            heard.push(l.chars().take(60).collect::<String>());
                        }
                    }
                    Some(LinkEvent::Closed(why)) => {
                        return Err(MarlinError::Lost { port: port.to_string(), line: 0, why })
                    }
                    None => break,
                }
            }
            if Instant::now() >= hs_deadline {
                let heard = if heard.is_empty() {
                    "heard nothing".into()
                } else {
                    format!("heard {:?}", heard.join(" | "))
                };
                link.close().await;
                return Err(MarlinError::NoProtocol {
                    port: port.to_string(),
                    waited_ms: t0.elapsed().as_millis(),
                    heard,
                });
            }
        }
        // Let any trailing chatter (a second ok, a `start` banner) pass.
        while let Some(LinkEvent::Line(_)) =
            link.recv_until(Instant::now() + Duration::from_millis(100)).await
        {}
        Ok(MarlinClient { link, port: port.to_string(), book: LineBook::new(opts, 0) })
    }

    /// What the protocol recovered from so far.
    pub fn stats(&self) -> LinkStats {
        self.book.stats()
    }

    /// Number of the last line sent (`N`).
    pub(crate) fn last_line(&self) -> u32 {
        self.book.last_line()
    }

    /// Send `cmd` and wait for its `ok` with the usual timeout.
    pub async fn command(&mut self, cmd: &str) -> Result<Reply, MarlinError> {
        let t = self.book.options().ok_timeout;
        self.command_within(cmd, t).await
    }

    /// Send `cmd` and wait up to `timeout` (restarted by each `busy:`) for its `ok` before sending
    /// it again: long for `M400` and `G28`, whose `ok` comes when the motion is done.
    pub(crate) async fn command_within(
        &mut self,
        cmd: &str,
        timeout: Duration,
    ) -> Result<Reply, MarlinError> {
        let line = self.book.last_line() + 1;
        let mut io = PortIo { link: &mut self.link, port: &self.port, line };
        match self.book.exchange(&mut io, cmd, timeout).await {
            Ok(r) => Ok(r),
            Err(LineFailure::Io(e)) => Err(e),
            Err(LineFailure::GaveUp { line, retries, .. }) => {
                Err(MarlinError::GaveUp { line, cmd: cmd.to_string(), retries })
            }
            Err(LineFailure::Halted { line, msg }) => Err(MarlinError::Halted { line, msg }),
        }
    }

    /// Listen without sending until `deadline`: returns early with the board's words when it
    /// reports an error on its own (a halt, a thermal fault), and fails when the link is lost.
    pub(crate) async fn listen_until(&mut self, deadline: Instant) -> Result<Option<String>, MarlinError> {
        loop {
            match self.link.recv_until(deadline).await {
                None => return Ok(None),
                Some(LinkEvent::Closed(why)) => {
                    return Err(MarlinError::Lost {
                        port: self.port.clone(),
                        line: self.book.last_line(),
                        why,
                    })
                }
                Some(LinkEvent::Line(l)) => match PrinterMsg::parse(&l) {
                    PrinterMsg::Error(e) | PrinterMsg::Fault(e) => return Ok(Some(e)),
                    _ => {}
                },
            }
        }
    }

    /// Close the port (waits until the link threads released it).
    pub async fn close(mut self) {
        self.link.close().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Marlin-like board in memory that loses the `ok`s of some lines and garbles others.
    struct Board {
        last: u32,
        executed: Vec<String>,
        out: VecDeque<String>,
        drop_ok_of: Vec<u32>,
        garble: Vec<u32>,
    }

    impl LineIo for Board {
        type Error = ();

        fn send_line(&mut self, line: &str) {
            let (body, sum) = line.rsplit_once('*').unwrap();
            let (n, cmd) = body.strip_prefix('N').unwrap().split_once(' ').unwrap();
            let n: u32 = n.parse().unwrap();
            assert_eq!(numbered_line(n, cmd), format!("{body}*{sum}"), "checksum is Marlin's xor");
            if cmd.starts_with("M110") {
                self.last = cmd.trim_start_matches("M110 N").parse().unwrap_or(n);
                self.out.push_back("ok".into());
                return;
            }
            if let Some(k) = self.garble.iter().position(|&g| g == n) {
                self.garble.remove(k);
                self.out.push_back(format!("Error:checksum mismatch, Last Line: {}", self.last));
                self.out.push_back(format!("Resend: {}", self.last + 1));
                self.out.push_back("ok".into());
                return;
            }
            if n != self.last + 1 {
                self.out.push_back(format!(
                    "Error:Line Number is not Last Line Number+1, Last Line: {}",
                    self.last
                ));
                self.out.push_back(format!("Resend: {}", self.last + 1));
                self.out.push_back("ok".into());
                return;
            }
            self.last = n;
            self.executed.push(cmd.to_string());
            self.out.push_back("busy: processing".into());
            match self.drop_ok_of.iter().position(|&d| d == n) {
                Some(k) => {
                    self.drop_ok_of.remove(k);
                }
                None => self.out.push_back("ok".into()),
            }
        }

        async fn recv_line(&mut self, _deadline: Instant) -> Result<Option<String>, ()> {
            Ok(self.out.pop_front())
        }
    }

    #[tokio::test]
    async fn lost_oks_and_garbled_lines_run_every_command_exactly_once() {
        let mut board = Board {
            last: 0,
            executed: vec![],
            out: VecDeque::new(),
            drop_ok_of: vec![2, 5, 6],
            garble: vec![3, 6],
        };
        let mut book = LineBook::new(MarlinOptions::default(), 0);
        let cmds: Vec<String> = (0..8).map(|k| format!("G1 Z{k}")).collect();
        for c in &cmds {
            book.exchange(&mut board, c, Duration::from_millis(10)).await.unwrap();
        }
        assert_eq!(board.executed, cmds);
        assert_eq!(book.stats().timeouts, 3, "one timeout per lost ok");
        assert_eq!(book.stats().resends, 2, "one resend per garbled line");
    }

    #[tokio::test]
    async fn a_silent_board_gives_up_after_the_allowed_timeouts() {
        let mut board =
            Board { last: 0, executed: vec![], out: VecDeque::new(), drop_ok_of: vec![], garble: vec![] };
        board.drop_ok_of = vec![1];
        // Line 1 runs but its ok is lost; then the board says nothing at all.
        struct Mute(Board);
        impl LineIo for Mute {
            type Error = ();
            fn send_line(&mut self, line: &str) {
                if self.0.executed.is_empty() {
                    self.0.send_line(line);
                }
            }
            async fn recv_line(&mut self, _d: Instant) -> Result<Option<String>, ()> {
                Ok(self.0.out.pop_front().filter(|l| l.starts_with("busy")))
            }
        }
        let mut mute = Mute(board);
        let opts = MarlinOptions { max_silent: 3, ..MarlinOptions::default() };
        let mut book = LineBook::new(opts, 0);
        match book.exchange(&mut mute, "M400", Duration::from_millis(1)).await {
            Err(LineFailure::GaveUp { silent: true, retries, .. }) => assert_eq!(retries, 4),
            other => panic!("expected a silent give-up, got {other:?}"),
        }
        assert_eq!(mute.0.executed, vec!["M400".to_string()]);
    }

    #[test]
    fn halts_are_told_from_command_errors() {
        assert!(is_halt("Printer halted. kill() called!"));
        assert!(is_halt("Printer stopped due to errors. Fix the error and use M999 to restart."));
        assert!(!is_halt("checksum mismatch, Last Line: 3"));
        assert!(!is_halt("Unknown command"));
    }
}
