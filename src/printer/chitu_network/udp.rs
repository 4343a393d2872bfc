//! A networked ChiTu board's UDP port: one command per datagram (NUL-terminated), one reply line
//! per datagram, a command's reply ending in its `ok …`, `Error…` or `resend …` line.
//!
//! Datagrams are lost and reordered on a busy LAN and the protocol numbers nothing, so every
//! exchange has a timeout and a bounded number of tries, and lines left over from an earlier
//! exchange (a late reply to a try that timed out) are drained before the next one is sent.

use std::net::SocketAddr;
use std::time::Duration;
use tokio::net::UdpSocket;
use tokio::time::Instant;

/// The board's UDP port.
pub const PORT: u16 = 3000;
/// Bytes of file data in one upload datagram (the protocol's recommended 256 × 5).
pub const CHUNK: usize = 0x500;
/// The byte that ends every upload datagram.
pub const CHUNK_END: u8 = 0x83;

/// Why a command got no usable reply.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub(crate) enum UdpError {
    /// The socket failed.
    #[error("UDP to {peer}: {what}")]
    Socket {
        /// The board.
        peer: SocketAddr,
        /// The OS error.
        what: String,
    },
    /// No reply line ended the exchange within the time allowed, in any try.
    #[error("no reply to `{command}` from {peer} in {tries} tries of {seconds:.1} s")]
    Timeout {
        /// The command (or the chunk, by its offset).
        command: String,
        /// The board.
        peer: SocketAddr,
        /// Tries made.
        tries: u32,
        /// The time allowed each.
        seconds: f64,
    },
}

/// What the board answered to an upload datagram.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum ChunkReply {
    /// Written.
    Ok,
    /// Send again from this file offset (`resend N` or `resend N,…`).
    Resend(u64),
    /// The board could not write (`Error:…`), in its words.
    Error(String),
}

/// The offset in a `resend N` / `resend N,offset error:M` line.
pub(crate) fn parse_resend(line: &str) -> Option<u64> {
    let rest = line.trim().strip_prefix("resend")?.trim_start();
    let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
    digits.parse().ok()
}

/// An upload datagram: `data`, its file offset (u32, little-endian), the XOR of everything before
/// it, and [`CHUNK_END`].
pub fn chunk_datagram(data: &[u8], offset: u32) -> Vec<u8> {
    let mut d = Vec::with_capacity(data.len() + 6);
    d.extend_from_slice(data);
    d.extend_from_slice(&offset.to_le_bytes());
    let x = d.iter().fold(0u8, |a, b| a ^ b);
    d.push(x);
    d.push(CHUNK_END);
    d
}

/// The data and offset of an upload datagram whose check byte and end byte are right.
pub fn parse_chunk(d: &[u8]) -> Option<(&[u8], u32)> {
    if d.len() < 6 || d[d.len() - 1] != CHUNK_END {
        return None;
    }
    let (body, tail) = d.split_at(d.len() - 2);
    if body.iter().fold(0u8, |a, b| a ^ b) != tail[0] {
        return None;
    }
    let (data, off) = body.split_at(body.len() - 4);
    Some((data, u32::from_le_bytes(off.try_into().ok()?)))
}

/// A UDP "connection" to one board.
pub(crate) struct Udp {
    sock: UdpSocket,
    peer: SocketAddr,
    /// `Error…` lines the board sent outside an exchange, oldest first.
    unsolicited: Vec<String>,
}

fn terminal(line: &str) -> bool {
    line.starts_with("ok") || line.starts_with("Error") || line.starts_with("resend")
}

impl Udp {
    /// A socket bound to an ephemeral port and connected to `peer` (only its datagrams are read).
    pub async fn open(peer: SocketAddr) -> Result<Udp, UdpError> {
        let local: SocketAddr = if peer.is_ipv4() {
            (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
        } else {
            (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
        };
        let fail = |e: std::io::Error| UdpError::Socket { peer, what: e.to_string() };
        let sock = UdpSocket::bind(local).await.map_err(fail)?;
        sock.connect(peer).await.map_err(fail)?;
        Ok(Udp { sock, peer, unsolicited: Vec::new() })
    }

    /// Read what is queued and belongs to no exchange; keep what says an error.
    fn drain(&mut self) {
        let mut buf = [0u8; 2048];
        while let Ok(n) = self.sock.try_recv(&mut buf) {
            let line = String::from_utf8_lossy(&buf[..n]).trim_matches(['\0', '\r', '\n', ' ']).to_string();
            if line.contains("Error") {
                self.unsolicited.push(line);
            }
        }
    }

    /// One try: send `payload`, collect lines until a terminal one or `timeout`.
    async fn exchange(&mut self, payload: &[u8], timeout: Duration) -> Result<Option<Vec<String>>, UdpError> {
        self.drain();
        let peer = self.peer;
        self.sock.send(payload).await.map_err(|e| UdpError::Socket { peer, what: e.to_string() })?;
        let deadline = Instant::now() + timeout;
        let mut lines = Vec::new();
        let mut buf = vec![0u8; 4096];
        loop {
            let n = match tokio::time::timeout_at(deadline, self.sock.recv(&mut buf)).await {
                Err(_) => return Ok(None),
                // ICMP port unreachable: nobody listens there (yet); as good as silence.
                Ok(Err(e)) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
                    tokio::time::sleep_until(deadline).await;
                    return Ok(None);
                }
                Ok(Err(e)) => return Err(UdpError::Socket { peer, what: e.to_string() }),
                Ok(Ok(n)) => n,
            };
            let line = String::from_utf8_lossy(&buf[..n]).trim_matches(['\0', '\r', '\n', ' ']).to_string();
            if line.is_empty() {
                continue;
            }
            let done = terminal(&line);
            lines.push(line);
            if done {
                return Ok(Some(lines));
            }
        }
    }

    /// Send `command` (tries at most `tries` times, `timeout` each) and return its reply lines,
    /// the terminal one last. Only for commands the board may get twice without harm.
    pub async fn command(
        &mut self,
        command: &str,
        timeout: Duration,
        tries: u32,
    ) -> Result<Vec<String>, UdpError> {
        let mut payload = command.as_bytes().to_vec();
        payload.push(0);
        for _ in 0..tries.max(1) {
            if let Some(lines) = self.exchange(&payload, timeout).await? {
                return Ok(lines);
            }
        }
        Err(UdpError::Timeout {
            command: command.to_string(),
            peer: self.peer,
            tries: tries.max(1),
            seconds: timeout.as_secs_f64(),
        })
    }

    /// Send the upload datagram for `data` at file `offset` and read the board's answer (one try:
    /// the caller decides what to send after a timeout).
    pub async fn chunk(
        &mut self,
        data: &[u8],
        offset: u32,
        timeout: Duration,
    ) -> Result<Option<ChunkReply>, UdpError> {
        let lines = self.exchange(&chunk_datagram(data, offset), timeout).await?;
        Ok(lines.and_then(|l| l.last().cloned()).map(|last| {
            if let Some(at) = parse_resend(&last) {
                ChunkReply::Resend(at)
            } else if last.starts_with("Error") {
                ChunkReply::Error(last)
            } else {
                ChunkReply::Ok
            }
        }))
    }

    /// The latest `Error…` line the board sent on its own since the last call, if any.
    pub fn take_unsolicited_error(&mut self) -> Option<String> {
        self.drain();
        let last = self.unsolicited.pop();
        self.unsolicited.clear();
        last
    }

    /// Keep `line`, an `Error…` the board said on its own, as if it came outside an exchange.
    pub fn note_error(&mut self, line: &str) {
        self.unsolicited.push(line.to_string());
    }

    /// Where the board is.
    pub fn peer(&self) -> SocketAddr {
        self.peer
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_resend_forms_and_a_chunk_round_trip() {
        assert_eq!(parse_resend("resend 32432"), Some(32432));
        assert_eq!(parse_resend("resend 1280,offset error:2560"), Some(1280));
        assert_eq!(parse_resend("ok"), None);
        let d = chunk_datagram(b"hello", 0x0102_0304);
        assert_eq!(&d[5..9], &[4, 3, 2, 1], "the offset is little-endian");
        assert_eq!(*d.last().unwrap(), CHUNK_END);
        assert_eq!(parse_chunk(&d), Some((&b"hello"[..], 0x0102_0304)));
        let mut bad = d.clone();
        bad[0] ^= 1;
        assert_eq!(parse_chunk(&bad), None, "a flipped bit fails the XOR check");
    }
}
