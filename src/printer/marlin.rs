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
    /// Give up if the board does not answer `M110` within this long.
    pub handshake_timeout: Duration,
}

impl Default for MarlinOptions {
    fn default() -> Self {
        MarlinOptions {
            ok_timeout: Duration::from_secs(2),
            max_retries: 20,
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

impl MarlinError {
    /// True when the link itself is gone (reconnecting may help).
    pub fn is_link_lost(&self) -> bool {
        matches!(self, MarlinError::Lost { .. } | MarlinError::Open(_))
    }
}

/// What the board said to one command besides its `ok`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reply {
    /// Informational lines before the `ok` (`X:0.00 Y:0.00 Z:1.00 …`, `FIRMWARE_NAME:…`).
    pub lines: Vec<String>,
    /// `Error:` lines about the command (not about transport), in the board's words.
    pub errors: Vec<String>,
}

/// Counters of what the line protocol recovered from.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LinkStats {
    /// Lines sent again on the board's request.
    pub resends: u32,
    /// Lost `ok`s recovered by timeout.
    pub timeouts: u32,
    /// `busy:` keep-alives seen.
    pub busy: u32,
}

/// A Marlin host-protocol connection.
pub struct MarlinClient {
    link: SerialLink,
    port: String,
    opts: MarlinOptions,
    /// Number of the last line sent.
    last: u32,
    history: VecDeque<(u32, String)>,
    stats: LinkStats,
    /// Set after a halt that no `ok` followed: numbering is re-set before the next line.
    resync: bool,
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
        Ok(MarlinClient {
            link,
            port: port.to_string(),
            opts,
            last: 0,
            history: VecDeque::with_capacity(HISTORY),
            stats: LinkStats::default(),
            resync: false,
        })
    }

    /// The port this client talks on.
    pub fn port(&self) -> &str {
        &self.port
    }

    /// What the protocol recovered from so far.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    /// Number of the last line sent (`N`).
    pub fn last_line(&self) -> u32 {
        self.last
    }

    fn lost(&self, line: u32, why: String) -> MarlinError {
        MarlinError::Lost { port: self.port.clone(), line, why }
    }

    /// Send `cmd` and wait for its `ok` with the usual timeout.
    pub async fn command(&mut self, cmd: &str) -> Result<Reply, MarlinError> {
        let t = self.opts.ok_timeout;
        self.command_within(cmd, t).await
    }

    /// Send `cmd` and wait up to `timeout` (restarted by each `busy:`) for its `ok` before sending
    /// it again: long for `M400` and `G28`, whose `ok` comes when the motion is done.
    pub async fn command_within(&mut self, cmd: &str, timeout: Duration) -> Result<Reply, MarlinError> {
        if self.resync {
            self.resync = false;
            let last = self.last;
            self.link.send_line(&format!("M110 N{last}"));
            let _ = self.wait_ok(last, self.opts.ok_timeout).await?;
        }
        let n = self.last + 1;
        self.last = n;
        if self.history.len() == HISTORY {
            self.history.pop_front();
        }
        self.history.push_back((n, cmd.to_string()));
        let mut cur = n;
        let mut tries = 0u32;
        let mut reply = Reply::default();
        loop {
            let line = self.history.iter().find(|(k, _)| *k == cur).map(|(_, c)| c.clone());
            let Some(line) = line else {
                // Asked for a line we no longer hold: say where we are instead.
                self.link.send_line(&format!("M110 N{}", cur - 1));
                cur = n;
                continue;
            };
            self.link.send_line(&numbered_line(cur, &line));
            let wait = if cur == n { timeout } else { self.opts.ok_timeout };
            let next = self.wait_answer(cur, wait, &mut reply).await?;
            if next > cur {
                if cur == n {
                    return Ok(reply);
                }
                tries = 0;
            } else {
                tries += 1;
                if tries > self.opts.max_retries {
                    return Err(MarlinError::GaveUp { line: n, cmd: cmd.to_string(), retries: tries });
                }
            }
            cur = next.min(n);
        }
    }

    /// Wait for the answer to line `n`; the line to send next (`n + 1` when it was consumed).
    async fn wait_answer(
        &mut self,
        n: u32,
        timeout: Duration,
        reply: &mut Reply,
    ) -> Result<u32, MarlinError> {
        let mut deadline = Instant::now() + timeout;
        let mut errors: Vec<String> = Vec::new();
        loop {
            let msg = match self.link.recv_until(deadline).await {
                None => {
                    self.stats.timeouts += 1;
                    return Ok(n); // lost ok: send the same line again
                }
                Some(LinkEvent::Closed(why)) => return Err(self.lost(n, why)),
                Some(LinkEvent::Line(l)) => (PrinterMsg::parse(&l), l),
            };
            match msg {
                (PrinterMsg::Ok, _) => {
                    reply.errors.append(&mut errors);
                    return Ok(n + 1);
                }
                (PrinterMsg::Resend(r), _) => {
                    // The error before a resend is about transport, not the command.
                    errors.clear();
                    // A following ok belongs to the resend request; give it a moment.
                    let grace = Instant::now() + Duration::from_millis(100);
                    loop {
                        match self.link.recv_until(grace).await {
                            Some(LinkEvent::Line(l)) if PrinterMsg::parse(&l) == PrinterMsg::Ok => break,
                            Some(LinkEvent::Line(_)) => {}
                            Some(LinkEvent::Closed(why)) => return Err(self.lost(n, why)),
                            None => break,
                        }
                    }
                    if r == n + 1 {
                        // Our line had been consumed; only its ok was lost.
                        return Ok(n + 1);
                    }
                    self.stats.resends += 1;
                    if r >= 1 && r <= n {
                        return Ok(r);
                    }
                    // A number we never sent: tell the board where we are.
                    self.link.send_line(&format!("M110 N{}", n - 1));
                    return Ok(n);
                }
                (PrinterMsg::Busy, _) => {
                    self.stats.busy += 1;
                    deadline = Instant::now() + timeout;
                }
                (PrinterMsg::Error(e), _) | (PrinterMsg::Fault(e), _) => {
                    if is_halt(&e) {
                        // A stopped board still answers `ok`; a killed one says nothing more.
                        let grace = Instant::now() + self.opts.ok_timeout.min(Duration::from_millis(500));
                        let mut acked = false;
                        while let Some(ev) = self.link.recv_until(grace).await {
                            match ev {
                                LinkEvent::Line(l) if PrinterMsg::parse(&l) == PrinterMsg::Ok => {
                                    acked = true;
                                    break;
                                }
                                LinkEvent::Line(_) => {}
                                LinkEvent::Closed(why) => return Err(self.lost(n, why)),
                            }
                        }
                        self.resync = !acked;
                        return Err(MarlinError::Halted { line: n, msg: e });
                    }
                    errors.push(e);
                }
                (PrinterMsg::Other(_), l) | (PrinterMsg::Echo(_), l) if reply.lines.len() < 64 => {
                    reply.lines.push(l);
                }
                _ => {}
            }
        }
    }

    async fn wait_ok(&mut self, n: u32, timeout: Duration) -> Result<bool, MarlinError> {
        let deadline = Instant::now() + timeout;
        loop {
            match self.link.recv_until(deadline).await {
                None => return Ok(false),
                Some(LinkEvent::Closed(why)) => return Err(self.lost(n, why)),
                Some(LinkEvent::Line(l)) if PrinterMsg::parse(&l) == PrinterMsg::Ok => return Ok(true),
                Some(LinkEvent::Line(_)) => {}
            }
        }
    }

    /// Listen without sending until `deadline`: returns early with the board's words when it
    /// reports an error on its own (a halt, a thermal fault), and fails when the link is lost.
    pub async fn listen_until(&mut self, deadline: Instant) -> Result<Option<String>, MarlinError> {
        loop {
            match self.link.recv_until(deadline).await {
                None => return Ok(None),
                Some(LinkEvent::Closed(why)) => return Err(self.lost(self.last, why)),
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

    #[test]
    fn halts_are_told_from_command_errors() {
        assert!(is_halt("Printer halted. kill() called!"));
        assert!(is_halt("Printer stopped due to errors. Fix the error and use M999 to restart."));
        assert!(!is_halt("checksum mismatch, Last Line: 3"));
        assert!(!is_halt("Unknown command"));
    }
}
