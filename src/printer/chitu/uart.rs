//! The ChiTu board's UART: one `\r\n`-terminated command at a time, text replies ending in an `ok`
//! line (`Error…` lines before it say what went wrong).

use crate::printer::link::{self, LinkEvent, OpenError, SerialLink};
use std::time::Duration;

/// Why a command got no reply.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub(crate) enum UartError {
    /// The link hung up or failed.
    #[error("link lost: {0}")]
    Closed(String),
    /// No `ok` line within the time allowed.
    #[error("no reply to `{command}` within {seconds:.1} s{}", if .partial.is_empty() { String::new() } else { format!(" (got: {})", .partial.join(" | ")) })]
    Timeout {
        /// The command.
        command: String,
        /// The time allowed.
        seconds: f64,
        /// Lines received before the time ran out.
        partial: Vec<String>,
    },
}

/// An open UART to a ChiTu board.
pub(crate) struct Uart {
    link: SerialLink,
    /// `Error…` lines the board sent on its own (between commands), oldest first.
    unsolicited: Vec<String>,
}

impl Uart {
    /// Open `port` exclusively at `baud`.
    pub fn open(port: &str, baud: u32) -> Result<Uart, OpenError> {
        Ok(Uart { link: link::open(port, baud)?, unsolicited: Vec::new() })
    }

    /// Send `command` and collect the reply lines up to and including the first `ok` line.
    pub async fn command(&mut self, command: &str, timeout: Duration) -> Result<Vec<String>, UartError> {
        // Lines that arrived between commands are not this command's reply (the board sends
        // periodic `ok`s on its own); keep what says an error.
        while let Some(ev) = self.link.try_recv() {
            match ev {
                LinkEvent::Line(l) if l.contains("Error") => self.unsolicited.push(l),
                LinkEvent::Line(_) => {}
                LinkEvent::Closed(why) => return Err(UartError::Closed(why)),
            }
        }
        if self.link.is_closed() {
            return Err(UartError::Closed("link closed".into()));
        }
        let mut bytes = command.as_bytes().to_vec();
        bytes.extend_from_slice(b"\r\n");
        self.link.send(bytes);
        let deadline = tokio::time::Instant::now() + timeout;
        let mut lines = Vec::new();
        loop {
            match self.link.recv_until(deadline).await {
                Some(LinkEvent::Line(l)) => {
                    let done = l.starts_with("ok");
                    lines.push(l);
                    if done {
                        return Ok(lines);
                    }
                }
                Some(LinkEvent::Closed(why)) => return Err(UartError::Closed(why)),
                None => {
                    return Err(UartError::Timeout {
                        command: command.to_string(),
                        seconds: timeout.as_secs_f64(),
                        partial: lines,
                    })
                }
            }
        }
    }

    /// Keep an `Error…` line that came inside another command's reply as the board's own words.
    pub(crate) fn note_error(&mut self, line: &str) {
        self.unsolicited.push(line.to_string());
    }

    /// The latest `Error…` line the board sent on its own since the last call, if any.
    pub(crate) fn take_unsolicited_error(&mut self) -> Option<String> {
        let last = self.unsolicited.pop();
        self.unsolicited.clear();
        last
    }

    /// Close the link and wait until the port is released.
    pub async fn close(&mut self) {
        self.link.close().await;
    }
}
