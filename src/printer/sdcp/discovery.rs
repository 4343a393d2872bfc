//! Finding SDCP printers: `M99999` by UDP to the discovery port (broadcast on a LAN; a loopback
//! address and port for a mock), every JSON answer a printer, V1 and V3 alike.

use super::protocol::{parse_discovery, Attributes, DiscoveryData, DISCOVERY_PROBE};
use std::net::{IpAddr, SocketAddr};
use std::time::Duration;
use tokio::net::UdpSocket;
use tokio::time::Instant;

/// A printer that answered.
#[derive(Clone, Debug, PartialEq)]
pub struct Found {
    /// Where the answer came from.
    pub from: SocketAddr,
    /// What it said.
    pub data: DiscoveryData,
    /// A V1 printer's attributes (its display among them), which its answer carries whole.
    pub attributes: Option<Attributes>,
}

impl Found {
    /// True for a printer speaking SDCP V1 (MQTT, `ProtocolVersion` `V1.x`).
    pub fn is_v1(&self) -> bool {
        super::protocol::is_v1(&self.data.protocol_version)
    }

    /// The address to reach it at: the one it names, else (none, or a wildcard such as
    /// 0.0.0.0) the one it answered from.
    pub fn ip(&self) -> IpAddr {
        match self.data.mainboard_ip.parse::<IpAddr>() {
            Ok(ip) if !ip.is_unspecified() => ip,
            _ => self.from.ip(),
        }
    }
}

/// Why discovery could not run.
#[derive(Debug, thiserror::Error)]
pub enum DiscoveryError {
    /// The socket could not be made or the probe not sent.
    #[error("discovery to {to}: {source}")]
    Io {
        /// Where the probe went.
        to: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Send the probe to `to` and collect answers for `timeout` (stop early at the first answer of
/// `mainboard_id`, when given). Answers that are not SDCP JSON are skipped.
pub async fn discover(
    to: SocketAddr,
    timeout: Duration,
    mainboard_id: Option<&str>,
) -> Result<Vec<Found>, DiscoveryError> {
    let io = |source| DiscoveryError::Io { to, source };
    let bind: SocketAddr = if to.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" }.parse().expect("literal");
    let sock = UdpSocket::bind(bind).await.map_err(io)?;
    sock.set_broadcast(true).map_err(io)?;
    let deadline = Instant::now() + timeout;
    let mut found: Vec<Found> = Vec::new();
    let mut buf = vec![0u8; 8192];
    // UDP may lose the probe: send it again a few times within the window.
    let mut next_probe = Instant::now();
    let mut probes = 0;
    loop {
        if probes < 3 && Instant::now() >= next_probe {
            sock.send_to(DISCOVERY_PROBE.as_bytes(), to).await.map_err(io)?;
            probes += 1;
            next_probe = Instant::now() + timeout / 4;
        }
        let wait = if probes < 3 { deadline.min(next_probe) } else { deadline };
        let got = tokio::time::timeout_at(wait, sock.recv_from(&mut buf)).await;
        if let Ok(Ok((n, from))) = got {
            if let Some((data, attributes)) = parse_discovery(&buf[..n]) {
                if !found.iter().any(|f| f.data.mainboard_id == data.mainboard_id) {
                    let hit = mainboard_id.is_some_and(|m| m.eq_ignore_ascii_case(&data.mainboard_id));
                    found.push(Found { from, data, attributes });
                    if hit {
                        break;
                    }
                }
            }
        }
        if Instant::now() >= deadline {
            break;
        }
    }
    Ok(found)
}
