//! The MQTT broker SDCP V1 printers join: embedded (rumqttd, started once per listen address and
//! kept for the life of the process, shared by every V1 printer of it) or an external one named by
//! `mqtt://host:port`. A V1 printer is told only a port (`M66666 <port>`) and connects to the host
//! that told it, so an external broker must run on this host too.

use std::collections::HashMap;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

/// Which broker the V1 printers and the host meet on.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum BrokerConfig {
    /// Started by lampshade, listening here (port 0: a free port, chosen once per process).
    Embedded(SocketAddr),
    /// Already running on this host: `mqtt://host:port`.
    External {
        /// Where the host reaches it.
        host: String,
        /// Its port (the one printers are told).
        port: u16,
    },
}

impl Default for BrokerConfig {
    fn default() -> BrokerConfig {
        BrokerConfig::Embedded(SocketAddr::new(Ipv4Addr::UNSPECIFIED.into(), DEFAULT_PORT))
    }
}

/// The port the embedded broker listens on unless configured.
pub const DEFAULT_PORT: u16 = 1883;

/// Why a broker setting or the embedded broker failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BrokerError {
    /// Not `embedded` or `mqtt://host:port`.
    #[error("broker {0:?}: not \"embedded\" or mqtt://HOST:PORT")]
    Url(String),
    /// The embedded broker could not listen.
    #[error("the embedded MQTT broker cannot listen on {addr}: {detail}")]
    Listen {
        /// Where it was to listen.
        addr: SocketAddr,
        /// Why not.
        detail: String,
    },
}

impl BrokerConfig {
    /// `embedded` or `mqtt://host[:port]` (port 1883 when left out).
    pub fn parse(s: &str, listen: SocketAddr) -> Result<BrokerConfig, BrokerError> {
        let t = s.trim();
        if t.eq_ignore_ascii_case("embedded") {
            return Ok(BrokerConfig::Embedded(listen));
        }
        let rest = t.strip_prefix("mqtt://").ok_or_else(|| BrokerError::Url(s.to_string()))?;
        let rest = rest.trim_end_matches('/');
        if rest.is_empty() || rest.contains(['/', ' ', '@']) {
            return Err(BrokerError::Url(s.to_string()));
        }
        let (host, port) = match rest.rsplit_once(':') {
            Some((h, p)) if !h.ends_with(':') => (
                h.trim_matches(['[', ']']).to_string(),
                p.parse().map_err(|_| BrokerError::Url(s.to_string()))?,
            ),
            _ => (rest.trim_matches(['[', ']']).to_string(), DEFAULT_PORT),
        };
        Ok(BrokerConfig::External { host, port })
    }

    /// Where the host's client connects and the port printers are told, the embedded broker
    /// started first when it is the one.
    pub fn endpoint(&self) -> Result<(String, u16), BrokerError> {
        match self {
            BrokerConfig::External { host, port } => Ok((host.clone(), *port)),
            BrokerConfig::Embedded(listen) => {
                let bound = embedded(*listen)?;
                let ip =
                    if bound.ip().is_unspecified() { IpAddr::from(Ipv4Addr::LOCALHOST) } else { bound.ip() };
                Ok((ip.to_string(), bound.port()))
            }
        }
    }
}

/// The embedded brokers of this process: configured address → where it listens.
fn brokers() -> &'static Mutex<HashMap<SocketAddr, SocketAddr>> {
    static B: OnceLock<Mutex<HashMap<SocketAddr, SocketAddr>>> = OnceLock::new();
    B.get_or_init(|| Mutex::new(HashMap::new()))
}

/// Start the embedded broker for `listen` unless it runs; where it listens.
pub fn embedded(listen: SocketAddr) -> Result<SocketAddr, BrokerError> {
    let mut map = brokers().lock().unwrap_or_else(|p| p.into_inner());
    if let Some(a) = map.get(&listen) {
        return Ok(*a);
    }
    let fail = |detail: String| BrokerError::Listen { addr: listen, detail };
    // rumqttd binds in its own thread and only logs a failure: bind here first, so a taken port
    // (another broker) is an error rather than a broker that is someone else's.
    let probe = std::net::TcpListener::bind(listen).map_err(|e| fail(e.to_string()))?;
    let bound = probe.local_addr().map_err(|e| fail(e.to_string()))?;
    drop(probe);
    let config = rumqttd::Config {
        id: 0,
        router: rumqttd::RouterConfig {
            max_connections: 1024,
            max_outgoing_packet_count: 200,
            max_segment_size: 1 << 20,
            max_segment_count: 10,
            ..Default::default()
        },
        v4: Some(HashMap::from([(
            "sdcp".to_string(),
            rumqttd::ServerSettings {
                name: "sdcp-v1".into(),
                listen: bound,
                tls: None,
                next_connection_delay_ms: 1,
                connections: rumqttd::ConnectionSettings {
                    connection_timeout_ms: 10_000,
                    max_payload_size: 1 << 20,
                    max_inflight_count: 100,
                    auth: None,
                    external_auth: None,
                    dynamic_filters: true,
                },
            },
        )])),
        ..Default::default()
    };
    std::thread::Builder::new()
        .name("sdcp-broker".into())
        .spawn(move || {
            let mut b = rumqttd::Broker::new(config);
            if let Err(e) = b.start() {
                tracing::error!("sdcp: the embedded MQTT broker on {bound} stopped: {e}");
            }
        })
        .map_err(|e| fail(e.to_string()))?;
    // Listening before anyone is told the port.
    let reach = SocketAddr::new(
        if bound.ip().is_unspecified() { Ipv4Addr::LOCALHOST.into() } else { bound.ip() },
        bound.port(),
    );
    let t0 = std::time::Instant::now();
    while std::net::TcpStream::connect_timeout(&reach, Duration::from_millis(200)).is_err() {
        if t0.elapsed() > Duration::from_secs(5) {
            return Err(fail("it did not start listening within 5 s".into()));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    tracing::info!("sdcp: embedded MQTT broker listening on {bound}");
    map.insert(listen, bound);
    Ok(bound)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broker_settings_parse() {
        let l: SocketAddr = "0.0.0.0:1883".parse().unwrap();
        assert_eq!(BrokerConfig::parse("embedded", l).unwrap(), BrokerConfig::Embedded(l));
        assert_eq!(
            BrokerConfig::parse("mqtt://127.0.0.1:1884", l).unwrap(),
            BrokerConfig::External { host: "127.0.0.1".into(), port: 1884 }
        );
        assert_eq!(
            BrokerConfig::parse("mqtt://broker.lan", l).unwrap(),
            BrokerConfig::External { host: "broker.lan".into(), port: 1883 }
        );
        assert!(BrokerConfig::parse("tcp://h:1", l).is_err());
        assert!(BrokerConfig::parse("mqtt://h:x", l).is_err());
    }
}
