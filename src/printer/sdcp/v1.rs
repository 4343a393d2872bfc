//! SDCP V1's wire (Saturn 3 Ultra, Mars 4 Ultra, Saturn 2, Mars 3): the printer is a client. The
//! host asks it what it is by UDP (`M99999` → attributes and status), tells it the broker's port
//! (`M66666 <port>`, it connects to the sender), and talks to it on its MQTT topics (the same
//! JSON bodies as V3's, [`super::link::Link::mqtt`]). A job goes by Cmd 256: the printer
//! downloads it from the host's [`super::file_server`] and checks its MD5.

use super::file_server::FileServer;
use super::link::{Link, LinkError};
use super::protocol::{self, ack_of, transfer, Attributes, Cmd, FileTransferInfo, Incoming, Status};
use serde_json::json;
use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;
use tokio::net::UdpSocket;
use tokio::time::Instant;

/// What the printer tells by UDP.
pub(crate) const SUMMON: &str = "M66666";

/// `host` or `host:port` → `host:port` of a V1 printer's UDP port (3000 when left out).
pub(crate) fn printer_of(address: &str) -> String {
    let a = address.trim();
    if a.parse::<SocketAddr>().is_ok() {
        return a.to_string();
    }
    if let Ok(ip) = a.parse::<std::net::IpAddr>() {
        return SocketAddr::new(ip, protocol::DISCOVERY_PORT).to_string();
    }
    match a.rsplit_once(':') {
        Some((_, p)) if p.parse::<u16>().is_ok() => a.to_string(),
        _ => format!("{a}:{}", protocol::DISCOVERY_PORT),
    }
}

/// Resolve `host:port` to one address.
pub(crate) async fn resolve(printer: &str) -> Result<SocketAddr, String> {
    tokio::net::lookup_host(printer)
        .await
        .map_err(|e| format!("{printer}: {e}"))?
        .next()
        .ok_or_else(|| format!("{printer}: no address"))
}

async fn socket_for(to: SocketAddr) -> std::io::Result<UdpSocket> {
    UdpSocket::bind(if to.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" }).await
}

/// Ask the printer at `to` what it is (`M99999`, sent again while unanswered) within `timeout`:
/// a V1 printer answers its attributes and status, a V3 one less (then `None` attributes).
pub(crate) async fn ask(
    to: SocketAddr,
    timeout: Duration,
) -> Result<(protocol::DiscoveryData, Option<Attributes>, Option<Status>), String> {
    let sock = socket_for(to).await.map_err(|e| format!("discovery to {to}: {e}"))?;
    let deadline = Instant::now() + timeout;
    let mut buf = vec![0u8; 8192];
    loop {
        sock.send_to(protocol::DISCOVERY_PROBE.as_bytes(), to)
            .await
            .map_err(|e| format!("discovery to {to}: {e}"))?;
        let wait = (Instant::now() + timeout / 4).min(deadline);
        while let Ok(Ok((n, _))) = tokio::time::timeout_at(wait, sock.recv_from(&mut buf)).await {
            if let Some((d, a)) = protocol::parse_discovery(&buf[..n]) {
                let status = serde_json::from_slice::<serde_json::Value>(&buf[..n])
                    .ok()
                    .and_then(|v| v.get("Data")?.get("Status").cloned())
                    .and_then(|s| serde_json::from_value::<Status>(s).ok());
                return Ok((d, a, status));
            }
        }
        if Instant::now() >= deadline {
            return Err(format!("no answer to M99999 from {to} within {:.1} s", timeout.as_secs_f64()));
        }
    }
}

/// Tell the printer at `to` to join the broker on `port` of the host that sends this.
pub(crate) async fn summon(to: SocketAddr, port: u16) -> Result<(), String> {
    let sock = socket_for(to).await.map_err(|e| format!("{SUMMON} to {to}: {e}"))?;
    sock.send_to(format!("{SUMMON} {port}").as_bytes(), to)
        .await
        .map_err(|e| format!("{SUMMON} to {to}: {e}"))?;
    Ok(())
}

/// Join the broker and have the printer `mainboard` at `to` join it too: the session once the
/// printer answers a status request on it (within `timeout`).
pub(crate) async fn connect(
    broker: (&str, u16),
    to: SocketAddr,
    mainboard: &str,
    timeout: Duration,
) -> Result<Link, LinkError> {
    let mut link = Link::mqtt(broker.0, broker.1, mainboard, timeout).await?;
    let deadline = Instant::now() + timeout;
    let mut last = String::new();
    while Instant::now() < deadline {
        if let Err(e) = summon(to, broker.1).await {
            last = e;
        }
        // A printer already on the broker answers at once; one told just now takes a moment.
        match link.request(Cmd::Status, json!({}), Duration::from_millis(500)).await {
            Ok(_) => return Ok(link),
            Err(LinkError::Timeout { .. }) => {}
            Err(e) => {
                link.close().await;
                return Err(e);
            }
        }
    }
    link.close().await;
    Err(LinkError::Connect {
        url: format!("mqtt://{}:{}", broker.0, broker.1),
        detail: format!(
            "the printer {mainboard} at {to} did not join the broker within {:.0} s of {SUMMON} {}{}",
            timeout.as_secs_f64(),
            broker.1,
            if last.is_empty() { String::new() } else { format!(" ({last})") }
        ),
    })
}

/// How a download the printer was asked to make ended.
#[derive(Debug)]
pub(crate) enum Fetched {
    /// Downloaded and checked.
    Done,
    /// The printer's check failed (its words).
    Failed(String),
    /// Refused or broken off (its words).
    Error(String),
}

/// The largest silence allowed in a download before it counts as stalled.
const STALL: Duration = Duration::from_secs(30);

/// Offer `file` as `name` on `server` and have the printer download it (Cmd 256): how it ended.
/// `before` is what the printer showed of downloads before, so an old end is not taken for this one.
pub(crate) async fn download(
    link: &mut Link,
    server: &FileServer,
    file: &Path,
    name: &str,
    md5: &str,
    before: &FileTransferInfo,
    reply_timeout: Duration,
) -> Result<Fetched, LinkError> {
    let size = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
    let offer = server
        .offer(file, name)
        .map_err(|e| LinkError::Closed(format!("cannot offer {}: {e}", file.display())))?;
    let data = json!({
        "Check": 1,
        "CleanCache": 1,
        "Compress": 0,
        "FileSize": size,
        "Filename": name,
        "MD5": md5,
        "URL": offer.url(),
    });
    let ack = link.request(Cmd::Download, data, reply_timeout).await?;
    match ack_of(&ack) {
        Some(0) => {}
        a => {
            let a = a.unwrap_or(u64::MAX);
            return Ok(Fetched::Error(format!(
                "Cmd 256 refused: Ack {a} ({})",
                protocol::print_ack_words(a)
            )));
        }
    }
    let mut seen_transfer = false;
    let mut last_news = Instant::now();
    loop {
        let m = tokio::time::timeout(reply_timeout, link.next()).await;
        let s = match m {
            Ok(Ok(Incoming::Status(s))) => s,
            Ok(Ok(_)) => continue,
            Ok(Err(e)) => return Err(e),
            Err(_) => {
                if last_news.elapsed() > STALL {
                    return Ok(Fetched::Error(format!(
                        "the printer told nothing of its download of {name} for {:.0} s",
                        STALL.as_secs_f64()
                    )));
                }
                // A push may be lost: ask.
                link.send(Cmd::Status, json!({})).await?;
                continue;
            }
        };
        let t = &s.file_transfer_info;
        if t.filename != name && !t.filename.ends_with(&format!("/{name}")) {
            continue;
        }
        let transferring = s.current_status.contains(&protocol::machine::FILE_TRANSFERRING);
        if transferring || t.status == transfer::NONE {
            seen_transfer = true;
            last_news = Instant::now();
            continue;
        }
        if !seen_transfer && t == before {
            continue;
        }
        return Ok(match t.status {
            transfer::DONE => Fetched::Done,
            transfer::FAILED => Fetched::Failed(format!(
                "the printer's check of the download failed (FileTransferInfo Status 3 after {} of {} bytes: MD5 or size mismatch)",
                t.download_offset, t.file_total_size
            )),
            n => Fetched::Error(format!("the printer ended the download with FileTransferInfo Status {n}")),
        });
    }
}
