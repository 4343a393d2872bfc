//! Stream a plain G-code file over the Marlin host protocol (`lampshade send`).
//!
//! One line in flight (ping-pong), each as `N<n> <cmd>*<xor>`. Handles `ok`, `Resend:` with and
//! without a following `ok`, `busy:` keep-alives, `wait`, `Error:` and lost `ok`s: after a
//! timeout the same numbered line is sent again, and Marlin's answer to a duplicate
//! (`Resend: n+1`) tells us it had been consumed, so no line runs twice.

use crate::printer::lampshade::protocol::{numbered_line, PrinterMsg};
use crate::printer::link::{self, LinkEvent, OpenError};
use std::time::Duration;
use tokio::time::Instant;

/// How `send` behaves.
#[derive(Debug, Clone)]
pub struct SendOptions {
    /// Wait this long for an `ok` (each `busy:` restarts it) before sending the line again.
    pub ok_timeout: Duration,
    /// Give up on a line after this many timeouts or resend requests.
    pub max_retries: u32,
    /// Give up if the printer does not answer `M110` within this long.
    pub handshake_timeout: Duration,
}

impl Default for SendOptions {
    fn default() -> Self {
        SendOptions {
            ok_timeout: Duration::from_secs(2),
            max_retries: 20,
            handshake_timeout: Duration::from_secs(4),
        }
    }
}

/// Why sending stopped.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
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
    /// The printer halted.
    #[error("printer halted at line {line}: {msg}")]
    Halted {
        /// Line number.
        line: u32,
        /// Its message.
        msg: String,
    },
}

/// What a finished send did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SendReport {
    /// Command lines delivered.
    pub lines: u32,
    /// Lines sent again on the printer's request.
    pub resends: u32,
    /// Lost `ok`s recovered by timeout.
    pub timeouts: u32,
    /// `busy:` keep-alives seen.
    pub busy: u32,
    /// `Error:` messages the printer sent about commands (not about transport).
    pub command_errors: Vec<String>,
    /// Wall time.
    pub elapsed: Duration,
}

/// The commands of a G-code text: comments and blank lines dropped, whitespace trimmed.
pub fn gcode_commands(text: &str) -> Vec<String> {
    text.lines()
        .map(|l| l.split(';').next().unwrap_or("").trim())
        .filter(|l| !l.is_empty())
        .map(|l| {
            // A file that already carries line numbers or checksums gets fresh ones from us.
            let l = l.split('*').next().unwrap_or(l).trim();
            match l.strip_prefix('N') {
                Some(rest) if rest.starts_with(|c: char| c.is_ascii_digit()) => {
                    rest.trim_start_matches(|c: char| c.is_ascii_digit()).trim().to_string()
                }
                _ => l.to_string(),
            }
        })
        .filter(|l| !l.is_empty())
        .collect()
}

/// Send `commands` to the printer at `port`; `progress(done, total)` is called after each line.
pub async fn send_gcode(
    port: &str,
    baud: u32,
    commands: &[String],
    opts: &SendOptions,
    mut progress: impl FnMut(u32, u32),
) -> Result<SendReport, SendError> {
    let t0 = Instant::now();
    let mut link = link::open(port, baud)?;
    let lost = |line: u32, why: String| SendError::Lost { port: port.to_string(), line, why };
    // Handshake: reset line numbers, expect an ok.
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
                Some(LinkEvent::Closed(why)) => return Err(lost(0, why)),
                None => break,
            }
        }
        if Instant::now() >= hs_deadline {
            let heard = if heard.is_empty() {
                "heard nothing".into()
            } else {
                format!("heard {:?}", heard.join(" | "))
            };
            return Err(SendError::NoProtocol {
                port: port.to_string(),
                waited_ms: t0.elapsed().as_millis(),
                heard,
            });
        }
    }
    // Let any trailing chatter (a second ok, `start` banner) pass.
    while let Some(LinkEvent::Line(_)) = link.recv_until(Instant::now() + Duration::from_millis(100)).await {}

    let total = commands.len() as u32;
    let mut report = SendReport::default();
    let mut n: u32 = 1; // line number == index + 1
    let mut tries = 0u32;
    let mut errors: Vec<String> = Vec::new();
    while n <= total {
        let cmd = &commands[(n - 1) as usize];
        link.send_line(&numbered_line(n, cmd));
        let mut deadline = Instant::now() + opts.ok_timeout;
        let next = loop {
            let ev = link.recv_until(deadline).await;
            let msg = match ev {
                None => {
                    report.timeouts += 1;
                    break n; // lost ok: send the same line again
                }
                Some(LinkEvent::Closed(why)) => return Err(lost(n, why)),
                Some(LinkEvent::Line(l)) => PrinterMsg::parse(&l),
            };
            match msg {
                PrinterMsg::Ok => {
                    report.command_errors.append(&mut errors);
                    break n + 1;
                }
                PrinterMsg::Resend(r) => {
                    errors.clear();
                    // A following ok belongs to the resend request; give it a moment.
                    let grace = Instant::now() + Duration::from_millis(100);
                    loop {
                        match link.recv_until(grace).await {
                            Some(LinkEvent::Line(l)) if PrinterMsg::parse(&l) == PrinterMsg::Ok => break,
                            Some(LinkEvent::Line(_)) => {}
                            Some(LinkEvent::Closed(why)) => return Err(lost(n, why)),
                            None => break,
                        }
                    }
                    if r == n + 1 {
                        // Our line had been consumed; only its ok was lost.
                        break n + 1;
                    }
                    report.resends += 1;
                    if (1..=n).contains(&r) {
                        break r;
                    }
                    // A number we never sent: tell the printer where we are.
                    link.send_line(&format!("M110 N{}", n - 1));
                    break n;
                }
                PrinterMsg::Busy => {
                    report.busy += 1;
                    deadline = Instant::now() + opts.ok_timeout;
                }
                PrinterMsg::Error(e) => {
                    let lower = e.to_lowercase();
                    if lower.contains("halted") || lower.contains("kill") || lower.contains("stopped") {
                        return Err(SendError::Halted { line: n, msg: e });
                    }
                    errors.push(format!("line {n}: {e}"));
                }
                _ => {}
            }
        };
        if next > n {
            report.lines += next - n;
            tries = 0;
            progress(next - 1, total);
        } else {
            tries += 1;
            if tries > opts.max_retries {
                return Err(SendError::GaveUp { line: n, cmd: cmd.clone(), retries: tries });
            }
        }
        n = next;
    }
    report.elapsed = t0.elapsed();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_lose_comments_numbers_and_checksums() {
        let c = gcode_commands("; header\nG28 ; home\n\nN5 G1 Z5*44\nM106 S255\n   \n");
        assert_eq!(c, vec!["G28", "G1 Z5", "M106 S255"]);
    }
}
