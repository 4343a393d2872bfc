//! One session with an SDCP printer — a V3 WebSocket, or (V1) the printer's topics on an MQTT
//! broker: requests matched to their responses by `RequestID`, pushes (status, attributes, errors,
//! notices) kept in order for the follower, and the heartbeat (V3's `ping`/`pong`, V1's Cmd 0).

use super::protocol::{parse_incoming, parse_v1, Attributes, Cmd, Incoming, Request, Status};
use futures_util::stream::SplitSink;
use futures_util::{SinkExt, StreamExt};
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use serde_json::Value;
use std::collections::VecDeque;
use std::time::Duration;
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

type Sink = SplitSink<WebSocketStream<MaybeTlsStream<TcpStream>>, Message>;

/// Why the session failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum LinkError {
    /// The WebSocket could not be opened.
    #[error("cannot open {url}: {detail}")]
    Connect {
        /// The WebSocket URL.
        url: String,
        /// What went wrong.
        detail: String,
    },
    /// The WebSocket closed or failed.
    #[error("{0}")]
    Closed(String),
    /// No answer in time.
    #[error("no answer to {what} within {secs:.1} s")]
    Timeout {
        /// What was asked.
        what: String,
        /// How long it waited.
        secs: f64,
    },
}

/// Where requests go.
enum Out {
    /// V3: text frames on the WebSocket.
    Ws(Box<Sink>),
    /// V1: publishes to `/sdcp/request/<MainboardID>`.
    Mqtt(AsyncClient),
}

/// An open session.
pub struct Link {
    url: String,
    mainboard: String,
    out: Out,
    rx: mpsc::UnboundedReceiver<Result<Incoming, LinkError>>,
    reader: JoinHandle<()>,
    backlog: VecDeque<Incoming>,
    seq: u64,
    last_heard: Instant,
}

impl Link {
    /// Open `url` (within `timeout`), addressing requests to `mainboard` (may be empty until the
    /// attributes tell it).
    pub async fn connect(url: &str, mainboard: &str, timeout: Duration) -> Result<Link, LinkError> {
        let err = |detail: String| LinkError::Connect { url: url.to_string(), detail };
        let (ws, _) = tokio::time::timeout(timeout, tokio_tungstenite::connect_async(url))
            .await
            .map_err(|_| err(format!("no answer within {:.1} s", timeout.as_secs_f64())))?
            .map_err(|e| err(e.to_string()))?;
        let (sink, mut stream) = ws.split();
        let (tx, rx) = mpsc::unbounded_channel();
        let reader = tokio::spawn(async move {
            loop {
                let why = match stream.next().await {
                    Some(Ok(Message::Text(t))) => {
                        match parse_incoming(t.as_str()) {
                            Ok(m) => {
                                if tx.send(Ok(m)).is_err() {
                                    return;
                                }
                            }
                            Err(e) => tracing::debug!("sdcp: skipped a frame ({e}): {}", t.as_str()),
                        }
                        continue;
                    }
                    Some(Ok(Message::Close(frame))) => format!(
                        "the printer closed the WebSocket{}",
                        frame.map_or(String::new(), |f| format!(
                            " ({} {})",
                            u16::from(f.code),
                            f.reason.as_str()
                        ))
                    ),
                    Some(Ok(_)) => continue,
                    Some(Err(e)) => format!("WebSocket failed: {e}"),
                    None => "the WebSocket ended".to_string(),
                };
                let _ = tx.send(Err(LinkError::Closed(why)));
                return;
            }
        });
        Ok(Link {
            url: url.to_string(),
            mainboard: mainboard.to_string(),
            out: Out::Ws(Box::new(sink)),
            rx,
            reader,
            backlog: VecDeque::new(),
            seq: 0,
            last_heard: Instant::now(),
        })
    }

    /// Join the broker at `host:port` (within `timeout`) as the host, on the topics of the V1
    /// printer `mainboard`: its responses, status and attributes.
    pub async fn mqtt(host: &str, port: u16, mainboard: &str, timeout: Duration) -> Result<Link, LinkError> {
        let url = format!("mqtt://{host}:{port}");
        let err = |detail: String| LinkError::Connect { url: url.clone(), detail };
        let mut o = MqttOptions::new(format!("lampshade-{:016x}", fastrand::u64(..)), host, port);
        o.set_keep_alive(Duration::from_secs(5));
        o.set_max_packet_size(1 << 20, 1 << 20);
        let (client, mut ev) = AsyncClient::new(o, 256);
        let topics = ["response", "status", "attributes"].map(|k| format!("/sdcp/{k}/{mainboard}"));
        for t in &topics {
            client.subscribe(t, QoS::AtMostOnce).await.map_err(|e| err(e.to_string()))?;
        }
        // Requests sent before the broker took the subscriptions would lose their answers.
        let deadline = Instant::now() + timeout;
        let mut acked = 0;
        while acked < topics.len() {
            match tokio::time::timeout_at(deadline, ev.poll()).await {
                Err(_) => return Err(err(format!("no answer within {:.1} s", timeout.as_secs_f64()))),
                Ok(Err(e)) => return Err(err(e.to_string())),
                Ok(Ok(Event::Incoming(Packet::SubAck(_)))) => acked += 1,
                Ok(Ok(_)) => {}
            }
        }
        let (tx, rx) = mpsc::unbounded_channel();
        let where_ = url.clone();
        let reader = tokio::spawn(async move {
            loop {
                match ev.poll().await {
                    Ok(Event::Incoming(Packet::Publish(p))) => match parse_v1(&p.topic, &p.payload) {
                        Ok(m) => {
                            if tx.send(Ok(m)).is_err() {
                                return;
                            }
                        }
                        Err(e) => tracing::debug!("sdcp: skipped a message on {} ({e})", p.topic),
                    },
                    Ok(_) => {}
                    Err(e) => {
                        let _ = tx.send(Err(LinkError::Closed(format!("the MQTT broker at {where_}: {e}"))));
                        return;
                    }
                }
            }
        });
        Ok(Link {
            url,
            mainboard: mainboard.to_string(),
            out: Out::Mqtt(client),
            rx,
            reader,
            backlog: VecDeque::new(),
            seq: 0,
            last_heard: Instant::now(),
        })
    }

    /// The URL this session is open on.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Address requests to `mainboard` from now on.
    pub(crate) fn set_mainboard(&mut self, mainboard: &str) {
        self.mainboard = mainboard.to_string();
    }

    /// When the printer last said anything.
    pub(crate) fn last_heard(&self) -> Instant {
        self.last_heard
    }

    async fn send_text(&mut self, text: String) -> Result<(), LinkError> {
        match &mut self.out {
            Out::Ws(sink) => sink
                .send(Message::Text(text.into()))
                .await
                .map_err(|e| LinkError::Closed(format!("send failed: {e}"))),
            Out::Mqtt(client) => client
                .publish(format!("/sdcp/request/{}", self.mainboard), QoS::AtMostOnce, false, text)
                .await
                .map_err(|e| LinkError::Closed(format!("publish to {} failed: {e}", self.url))),
        }
    }

    /// Send `cmd` with `data`; the request's id.
    pub async fn send(&mut self, cmd: Cmd, data: Value) -> Result<String, LinkError> {
        self.seq += 1;
        let id = format!("{:016x}{:08x}", fastrand::u64(..), self.seq);
        let req = Request::new(cmd, &self.mainboard, &id, data);
        let mut v = serde_json::to_value(&req).expect("a request serializes");
        if let (Out::Mqtt(_), Some(o)) = (&self.out, v.as_object_mut()) {
            // V1 names the topic by the MQTT topic alone.
            o.remove("Topic");
        }
        let text = v.to_string();
        self.send_text(text).await?;
        Ok(id)
    }

    /// Forget the pushes queued so far (news of an earlier print); a closed link stays noticed.
    pub(crate) fn discard_queued(&mut self) {
        self.backlog.clear();
        while let Ok(m) = self.rx.try_recv() {
            if let Err(why) = m {
                // Keep the close for the next read.
                let (tx, rx) = mpsc::unbounded_channel();
                let _ = tx.send(Err(why));
                self.rx = rx;
                return;
            }
        }
    }

    /// The heartbeat.
    pub(crate) async fn ping(&mut self) -> Result<(), LinkError> {
        match self.out {
            Out::Ws(_) => self.send_text("ping".into()).await,
            // V1 has no ping: a status request is answered as surely.
            Out::Mqtt(_) => self.send(Cmd::Status, serde_json::json!({})).await.map(|_| ()),
        }
    }

    /// The next message from the printer (pushes kept back by [`Link::request`] first). Cancel-safe.
    pub async fn next(&mut self) -> Result<Incoming, LinkError> {
        if let Some(m) = self.backlog.pop_front() {
            return Ok(m);
        }
        match self.rx.recv().await {
            Some(Ok(m)) => {
                self.last_heard = Instant::now();
                Ok(m)
            }
            Some(Err(closed)) => Err(closed),
            None => Err(LinkError::Closed("the WebSocket reader stopped".into())),
        }
    }

    async fn recv_within(
        &mut self,
        deadline: Instant,
        what: &str,
        t: Duration,
    ) -> Result<Incoming, LinkError> {
        match tokio::time::timeout_at(deadline, self.rx.recv()).await {
            Err(_) => Err(LinkError::Timeout { what: what.to_string(), secs: t.as_secs_f64() }),
            Ok(Some(Ok(m))) => {
                self.last_heard = Instant::now();
                Ok(m)
            }
            Ok(Some(Err(closed))) => Err(closed),
            Ok(None) => Err(LinkError::Closed("the WebSocket reader stopped".into())),
        }
    }

    /// Send `cmd` and wait (`timeout`) for its response's `Data`; pushes meanwhile are kept.
    pub async fn request(&mut self, cmd: Cmd, data: Value, timeout: Duration) -> Result<Value, LinkError> {
        let id = self.send(cmd, data).await?;
        let deadline = Instant::now() + timeout;
        let what = format!("Cmd {}", cmd.code());
        loop {
            match self.recv_within(deadline, &what, timeout).await? {
                Incoming::Response { request_id, data, .. } if request_id == id => return Ok(data),
                Incoming::Response { .. } | Incoming::Pong => {}
                m => self.backlog.push_back(m),
            }
        }
    }

    /// Ask for the status (Cmd 0) and wait for the push; earlier pushes stay queued.
    pub async fn status(&mut self, timeout: Duration) -> Result<Status, LinkError> {
        let deadline = Instant::now() + timeout;
        // Pushes queued before the request are older news for the follower; they stay queued.
        let mark = self.backlog.len();
        self.request(Cmd::Status, serde_json::json!({}), timeout).await?;
        loop {
            let fresh = self.backlog.iter().skip(mark).rev().find(|m| matches!(m, Incoming::Status(_)));
            if let Some(Incoming::Status(s)) = fresh {
                return Ok(s.clone());
            }
            let m = self.recv_within(deadline, "the status push", timeout).await?;
            self.backlog.push_back(m);
        }
    }

    /// Ask for the attributes (Cmd 1) and wait for the push.
    pub async fn attributes(&mut self, timeout: Duration) -> Result<Attributes, LinkError> {
        let deadline = Instant::now() + timeout;
        self.send(Cmd::Attributes, serde_json::json!({})).await?;
        loop {
            match self.recv_within(deadline, "the attributes push", timeout).await? {
                Incoming::Attributes(a) => return Ok(a),
                Incoming::Response { .. } | Incoming::Pong => {}
                m => self.backlog.push_back(m),
            }
        }
    }

    /// Close the session.
    pub async fn close(mut self) {
        match &mut self.out {
            Out::Ws(sink) => {
                let _ = tokio::time::timeout(Duration::from_millis(500), sink.close()).await;
            }
            Out::Mqtt(client) => {
                let _ = client.try_disconnect();
                // The reader polls the disconnect out before it is stopped.
                let _ = tokio::time::timeout(Duration::from_millis(200), &mut self.reader).await;
            }
        }
        self.reader.abort();
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.reader.abort();
    }
}
