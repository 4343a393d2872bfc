//! The mock printer's SDCP V1 face: one UDP port answers `M99999` (attributes and status) and
//! takes `M66666 <port>`, on which the printer joins the MQTT broker at the sender's address as a
//! client named by its mainboard id; requests come on `/sdcp/request/<id>`, its answers and pushes
//! go out in V1's envelope. Cmd 256 makes it download the file from the URL it is given (the
//! host's placeholder `${ipaddr}` read as the broker's address) and check its size, MD5 and
//! display. The print itself is the V3 mock's machine: one printer, two wires.

use super::{clock, ChunkRecord, Machine, Push, Shared};
use crate::printer::sdcp::file_server::HOST_PLACEHOLDER;
use crate::printer::sdcp::protocol::{self, machine, transfer, Cmd, Request};
use md5::{Digest, Md5};
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use serde_json::{json, Value};
use std::io::Write;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{broadcast, watch};
use tokio_util::sync::CancellationToken;

/// Answer the UDP port, follow `M66666` to the broker, run the print clock.
pub(super) async fn serve(s: Arc<Shared>, stop: CancellationToken, udp: std::net::UdpSocket) {
    let Ok(udp) = tokio::net::UdpSocket::from_std(udp) else { return };
    tokio::spawn(clock(s.clone(), stop.clone()));
    let (orders, rx) = watch::channel::<Option<SocketAddr>>(None);
    tokio::spawn(mqtt(s.clone(), stop.clone(), rx));
    let mut buf = [0u8; 512];
    loop {
        let (n, from) = tokio::select! {
            _ = stop.cancelled() => return,
            r = udp.recv_from(&mut buf) => match r { Ok(r) => r, Err(_) => continue },
        };
        let said = String::from_utf8_lossy(&buf[..n]).trim().to_string();
        let answer = {
            let Ok(m) = s.m.lock() else { return };
            if m.booting() {
                continue;
            }
            if said == protocol::DISCOVERY_PROBE {
                Some(discovery_answer(&m))
            } else {
                None
            }
        };
        if let Some(a) = answer {
            let _ = udp.send_to(a.to_string().as_bytes(), from).await;
        } else if let Some(port) = said.strip_prefix("M66666").and_then(|p| p.trim().parse::<u16>().ok()) {
            // The broker is at the sender's address.
            orders.send_replace(Some(SocketAddr::new(from.ip(), port)));
        }
    }
}

fn discovery_answer(m: &Machine) -> Value {
    json!({
        "Id": format!("{:032x}", u128::from_str_radix(&m.o.mainboard_id, 16).unwrap_or(0)),
        "Data": { "Attributes": m.attributes(), "Status": v1_status(&m.status()) },
    })
}

/// V1's status: `CurrentStatus` one number, the end of a print 16 as the Saturn 3 Ultra says.
fn v1_status(s: &protocol::Status) -> Value {
    let mut v = serde_json::to_value(s).unwrap_or_default();
    let c = &s.current_status;
    let current = if c.contains(&machine::FILE_TRANSFERRING) {
        machine::FILE_TRANSFERRING
    } else if c.contains(&machine::PRINTING) {
        machine::PRINTING
    } else {
        machine::IDLE
    };
    v["CurrentStatus"] = json!(current);
    if s.print_info.status == protocol::PrintState::Complete.code() {
        v["PrintInfo"]["Status"] = json!(16);
    }
    v["FileTransferInfo"] = serde_json::to_value(&s.file_transfer_info).unwrap_or_default();
    v
}

/// A message the machine made for V3's WebSocket, as V1 publishes it: (topic, payload).
fn to_v1(id: &str, text: &str) -> Option<(String, String)> {
    let v: Value = serde_json::from_str(text).ok()?;
    let topic = v.get("Topic")?.as_str()?.to_string();
    let kind = topic.split('/').nth(1)?;
    let data = match kind {
        "status" => {
            let s: protocol::Status = serde_json::from_value(v.get("Status")?.clone()).ok()?;
            json!({ "Status": v1_status(&s), "MainboardID": id, "TimeStamp": protocol::now_s() })
        }
        "attributes" => {
            json!({ "Attributes": v.get("Attributes")?, "MainboardID": id, "TimeStamp": protocol::now_s() })
        }
        _ => v.get("Data")?.clone(),
    };
    let payload = json!({ "Id": id, "Data": data });
    Some((format!("/{topic}"), payload.to_string()))
}

/// Why one broker session ended.
enum Left {
    Stop,
    /// Dropped (Wi-Fi gone, a reboot, Cmd 64): back only when told again.
    Gone,
    /// Told to join another broker.
    Elsewhere,
}

/// Join the broker each `M66666` names, until stopped.
async fn mqtt(s: Arc<Shared>, stop: CancellationToken, mut orders: watch::Receiver<Option<SocketAddr>>) {
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            r = orders.changed() => if r.is_err() { return },
        }
        loop {
            let Some(broker) = *orders.borrow_and_update() else { break };
            match session(&s, &stop, broker, &mut orders).await {
                Left::Stop => return,
                Left::Gone => break,
                Left::Elsewhere => continue,
            }
        }
    }
}

fn publish(client: &AsyncClient, id: &str, text: &str) {
    if let Some((topic, payload)) = to_v1(id, text) {
        let _ = client.try_publish(topic, QoS::AtMostOnce, false, payload);
    }
}

async fn session(
    s: &Arc<Shared>,
    stop: &CancellationToken,
    broker: SocketAddr,
    orders: &mut watch::Receiver<Option<SocketAddr>>,
) -> Left {
    let id = match s.m.lock() {
        Ok(m) => m.o.mainboard_id.clone(),
        Err(_) => return Left::Stop,
    };
    let mut o = MqttOptions::new(id.clone(), broker.ip().to_string(), broker.port());
    o.set_keep_alive(Duration::from_secs(5));
    o.set_max_packet_size(1 << 20, 1 << 20);
    let (client, mut ev) = AsyncClient::new(o, 1024);
    let _ = client.try_subscribe(format!("/sdcp/request/{id}"), QoS::AtMostOnce);
    let mut pushes = s.push.subscribe();
    loop {
        tokio::select! {
            _ = stop.cancelled() => return Left::Stop,
            r = orders.changed() => {
                if r.is_err() {
                    return Left::Stop;
                }
                // Told again: the same broker is where it is already.
                if *orders.borrow() != Some(broker) {
                    return Left::Elsewhere;
                }
                orders.borrow_and_update();
            }
            e = ev.poll() => match e {
                Ok(Event::Incoming(Packet::ConnAck(_))) => {
                    let st = s.m.lock().map(|m| m.status_push());
                    if let Ok(Push::Text(t)) = st {
                        publish(&client, &id, &t);
                    }
                }
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let Ok(req) = serde_json::from_slice::<Request>(&p.payload) else { continue };
                    if !on_request(s, &client, &id, &req, broker) {
                        return Left::Gone;
                    }
                }
                Ok(_) => {}
                Err(e) => {
                    tracing::debug!("mock sdcp v1: broker {broker}: {e}");
                    return Left::Gone;
                }
            },
            p = pushes.recv() => match p {
                Ok(Push::Text(t)) => publish(&client, &id, &t),
                // Gone without a word, as when the printer's Wi-Fi drops.
                Ok(Push::Kick) => return Left::Gone,
                Err(broadcast::error::RecvError::Lagged(_)) => {}
                Err(broadcast::error::RecvError::Closed) => return Left::Stop,
            },
        }
    }
}

/// Answer one request; false when it says to leave the broker.
fn on_request(s: &Arc<Shared>, client: &AsyncClient, id: &str, req: &Request, broker: SocketAddr) -> bool {
    let d = &req.data;
    if !d.mainboard_id.is_empty() && !d.mainboard_id.eq_ignore_ascii_case(id) {
        return true;
    }
    let respond = |data: Value| {
        let t = protocol::response_message(id, d, data).to_string();
        publish(client, id, &t);
    };
    match Cmd::from_code(d.cmd) {
        Some(Cmd::Download) => {
            let begun = s.m.lock().ok().and_then(|mut m| m.begin_download(&d.data));
            match begun {
                Some((url, push)) => {
                    respond(json!({ "Ack": 0 }));
                    let _ = s.push.send(push);
                    let url = url.replace(HOST_PLACEHOLDER, &broker.ip().to_string());
                    tokio::spawn(download(s.clone(), url, d.data.clone()));
                }
                None => respond(json!({ "Ack": 1 })),
            }
            true
        }
        Some(Cmd::Disconnect) => {
            respond(json!({ "Ack": 0 }));
            false
        }
        _ => {
            let (replies, broadcasts) = match s.m.lock() {
                Ok(mut m) => m.request(req),
                Err(_) => return false,
            };
            for r in replies {
                publish(client, id, &r);
            }
            for b in broadcasts {
                let _ = s.push.send(b);
            }
            true
        }
    }
}

fn field<'a>(data: &'a Value, names: &[&str]) -> Option<&'a Value> {
    names.iter().find_map(|n| data.get(*n))
}

/// Fetch `url` and hand the bytes to the machine; status pushed as it goes.
async fn download(s: Arc<Shared>, url: String, data: Value) {
    let got = fetch(&s, &url).await;
    let push = match s.m.lock() {
        Ok(mut m) => m.end_download(&s, &url, &data, got),
        Err(_) => return,
    };
    let _ = s.push.send(push);
}

async fn fetch(s: &Shared, url: &str) -> Result<Vec<u8>, String> {
    let client = reqwest::Client::builder()
        .connect_timeout(Duration::from_secs(5))
        .build()
        .map_err(|e| e.to_string())?;
    let mut resp = client.get(url).send().await.map_err(|e| format!("GET {url}: {e}"))?;
    if !resp.status().is_success() {
        return Err(format!("GET {url}: HTTP {}", resp.status()));
    }
    let mut body = Vec::new();
    let mut next_push = 0u64;
    while let Some(chunk) = resp.chunk().await.map_err(|e| format!("GET {url}: {e}"))? {
        body.extend_from_slice(&chunk);
        if body.len() as u64 >= next_push {
            next_push = body.len() as u64 + (1 << 20);
            let push = s.m.lock().map(|mut m| {
                m.transfer.download_offset = body.len() as u64;
                m.status_push()
            });
            if let Ok(p) = push {
                let _ = s.push.send(p);
            }
        }
    }
    Ok(body)
}

impl Machine {
    /// Cmd 256: the URL to fetch and the status to push, or `None` when busy.
    fn begin_download(&mut self, data: &Value) -> Option<(String, Push)> {
        if self.print.is_some() || self.transferring || self.booting() {
            return None;
        }
        let url = field(data, &["URL", "Url"])?.as_str()?.to_string();
        let name = field(data, &["Filename"])?.as_str()?.to_string();
        if field(data, &["CleanCache"]).and_then(Value::as_u64) == Some(1) {
            for f in std::mem::take(&mut self.files).into_keys() {
                let _ = std::fs::remove_file(self.o.storage.join(f));
            }
        }
        self.transfer = protocol::FileTransferInfo {
            status: transfer::NONE,
            download_offset: 0,
            check_offset: 0,
            file_total_size: field(data, &["FileSize"]).and_then(Value::as_u64).unwrap_or(0),
            filename: name,
        };
        self.transferring = true;
        Some((url, self.status_push()))
    }

    /// The download of `url` ended with `got`: check it (size, MD5, display), keep it or not,
    /// journal the outcome; the status to push.
    fn end_download(&mut self, s: &Shared, url: &str, data: &Value, got: Result<Vec<u8>, String>) -> Push {
        let index = self.downloads;
        self.downloads += 1;
        self.transferring = false;
        let md5 = field(data, &["MD5", "Md5"]).and_then(Value::as_str).unwrap_or("").to_ascii_lowercase();
        let name = self.transfer.filename.clone();
        let (len, outcome) = match got {
            Err(e) => (0, format!("refused: {e}")),
            Ok(mut body) => {
                let mut corrupted = false;
                if self.o.faults.download_corrupt == Some(index) && !self.fired[5] && !body.is_empty() {
                    self.fired[5] = true;
                    let k = body.len() / 2;
                    body[k] ^= 0x40;
                    corrupted = true;
                }
                self.transfer.download_offset = body.len() as u64;
                let sum = Md5::digest(&body).iter().map(|b| format!("{b:02x}")).collect::<String>();
                let outcome = if body.len() as u64 != self.transfer.file_total_size || sum != md5 {
                    if corrupted {
                        "corrupted md5-failed".to_string()
                    } else {
                        "md5-failed".to_string()
                    }
                } else {
                    match self.store(&name, &body) {
                        Ok(()) => {
                            self.files.insert(name.clone(), body.len() as u64);
                            "ok".to_string()
                        }
                        Err((what, _)) => what.to_string(),
                    }
                };
                self.transfer.check_offset = self.transfer.download_offset;
                (body.len(), outcome)
            }
        };
        self.transfer.status = if outcome == "ok" { transfer::DONE } else { transfer::FAILED };
        // One line per download, as the V3 face logs each chunk: the URL's path, offset 0.
        let path = url.split_once("://").and_then(|(_, r)| r.split_once('/')).map_or("", |(_, p)| p);
        let r = ChunkRecord { uuid: format!("/{path}"), offset: 0, len, outcome };
        if let Some(f) = &mut self.upload_log {
            let _ = writeln!(f, "{} {} {} {}", r.uuid, r.offset, r.len, r.outcome);
        }
        if let Ok(mut c) = s.chunks.lock() {
            c.push(r);
        }
        self.status_push()
    }
}
