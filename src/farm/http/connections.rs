//! The server's connections: an accept loop that caps them (in all and per client address) and
//! keeps a reserve of the process's descriptors for the spool and the printers, each connection
//! served by hyper under a header timeout and with a pause limit inside request bodies.
//!
//! At a cap, a client that is not being answered (it has not sent a whole request yet, or sits
//! idle between requests) makes room for the new one, the longest idle first: requests being
//! answered and event streams are never shed, and a new client is refused only when every place
//! is busy. So clients that never finish their headers cannot keep an operator out, nor run the
//! daemon out of descriptors.

use axum::body::{Body, Bytes};
use http_body::{Frame, SizeHint};
use hyper_util::rt::{TokioIo, TokioTimer};
use std::collections::HashMap;
use std::convert::Infallible;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::net::{TcpListener, TcpStream};
use tokio_util::sync::CancellationToken;
use tower::ServiceExt;

/// What the accept loop holds connections to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Limits {
    /// Connections in all (lowered further when descriptors run short).
    pub total: usize,
    /// Connections from one client address.
    pub per_address: usize,
    /// How long a client may take to send a request's headers (also the idle time allowed
    /// between requests on a kept-alive connection).
    pub header_timeout: Duration,
    /// The longest pause allowed inside a request body.
    pub body_timeout: Duration,
}

/// Serve `app` on `listener` within `limits` until `shutdown` is cancelled.
pub(crate) async fn serve(
    listener: TcpListener,
    app: axum::Router,
    limits: Limits,
    descriptors: crate::farm::descriptors::Budget,
    shutdown: CancellationToken,
) {
    let table = Arc::new(Table::new(limits, descriptors));
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new()).header_read_timeout(limits.header_timeout);
    let mut tasks = tokio::task::JoinSet::new();
    let mut warned = Warned::default();
    loop {
        let (stream, peer) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => c,
                // A client gone before it was taken.
                Err(e) if is_connection_error(&e) => continue,
                Err(e) => {
                    // Out of descriptors (EMFILE/ENFILE): wait a little rather than spin on a
                    // listener that stays readable.
                    warned.accept_error(&e);
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            Some(_) = tasks.join_next(), if !tasks.is_empty() => continue,
            _ = shutdown.cancelled() => break,
        };
        let admitted = table.admit(peer);
        warned.report(&table, peer);
        // Refused: dropping the stream closes it at once.
        let Some(conn) = admitted else { continue };
        tasks.spawn(connection(stream, conn, table.clone(), app.clone(), http.clone(), shutdown.clone()));
    }
    drop(listener);
    // Answers under way finish (hyper closes each connection once its answer is out).
    let _ =
        tokio::time::timeout(Duration::from_secs(2), async { while tasks.join_next().await.is_some() {} })
            .await;
}

/// Serve one connection until it closes, is shed, or the server stops.
async fn connection(
    stream: TcpStream,
    conn: Admitted,
    table: Arc<Table>,
    app: axum::Router,
    http: hyper::server::conn::http1::Builder,
    shutdown: CancellationToken,
) {
    let busy = conn.busy.clone();
    let body_timeout = table.limits.body_timeout;
    let service = hyper::service::service_fn(move |req: hyper::Request<hyper::body::Incoming>| {
        let guard = Busy::enter(&busy);
        let req = req.map(|b| Body::new(tower_http::timeout::TimeoutBody::new(body_timeout, b)));
        let app = app.clone();
        async move {
            let resp = app.oneshot(req).await.unwrap_or_else(|e: Infallible| match e {});
            Ok::<_, Infallible>(resp.map(|inner| Answer { inner, _guard: guard }))
        }
    });
    let served = http.serve_connection(TokioIo::new(stream), service);
    tokio::pin!(served);
    let mut stopping = false;
    loop {
        tokio::select! {
            r = served.as_mut() => {
                if let Err(e) = r {
                    tracing::debug!(peer = %conn.peer, "http connection: {e}");
                }
                break;
            }
            // Shed: dropping the connection closes it at once.
            _ = conn.shed.cancelled() => break,
            _ = shutdown.cancelled(), if !stopping => {
                stopping = true;
                served.as_mut().graceful_shutdown();
            }
        }
    }
    table.remove(conn.id);
}

/// A connection's requests being answered, and since when it has had none.
#[derive(Debug)]
struct Busy {
    answering: AtomicUsize,
    /// Milliseconds since the table's start.
    idle_since: AtomicU64,
    epoch: Instant,
}

impl Busy {
    fn new(epoch: Instant) -> Arc<Self> {
        Arc::new(Busy {
            answering: AtomicUsize::new(0),
            idle_since: AtomicU64::new(epoch.elapsed().as_millis() as u64),
            epoch,
        })
    }

    fn enter(this: &Arc<Self>) -> BusyGuard {
        this.answering.fetch_add(1, Ordering::SeqCst);
        BusyGuard(this.clone())
    }

    /// Since when it has not been answering anything, or `None` while it is.
    fn idle_since(&self) -> Option<u64> {
        (self.answering.load(Ordering::SeqCst) == 0).then(|| self.idle_since.load(Ordering::SeqCst))
    }
}

/// Held from a request's arrival until its answer's body is done (or dropped).
struct BusyGuard(Arc<Busy>);

impl Drop for BusyGuard {
    fn drop(&mut self) {
        self.0.idle_since.store(self.0.epoch.elapsed().as_millis() as u64, Ordering::SeqCst);
        self.0.answering.fetch_sub(1, Ordering::SeqCst);
    }
}

/// An answer's body, holding its connection busy while it is sent (an event stream: for its life).
struct Answer {
    inner: Body,
    _guard: BusyGuard,
}

impl http_body::Body for Answer {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.get_mut().inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// One open connection as the table knows it.
struct Open {
    ip: IpAddr,
    busy: Arc<Busy>,
    shed: CancellationToken,
}

/// What a connection task gets on admission.
struct Admitted {
    id: u64,
    peer: SocketAddr,
    busy: Arc<Busy>,
    shed: CancellationToken,
}

/// The open connections, and the room the caps and the descriptors leave.
struct Table {
    limits: Limits,
    epoch: Instant,
    inner: Mutex<Inner>,
}

struct Inner {
    open: HashMap<u64, Open>,
    next_id: u64,
    descriptors: crate::farm::descriptors::Budget,
    /// Clients refused and connections shed since the last warning.
    refused: u64,
    shed: u64,
}

impl Table {
    fn new(limits: Limits, descriptors: crate::farm::descriptors::Budget) -> Self {
        Table {
            limits,
            epoch: Instant::now(),
            inner: Mutex::new(Inner { open: HashMap::new(), next_id: 0, descriptors, refused: 0, shed: 0 }),
        }
    }

    /// Take a new connection from `peer` if there is room, shedding an idle one to make it;
    /// `None` when every place it could take is busy.
    fn admit(&self, peer: SocketAddr) -> Option<Admitted> {
        let ip = peer.ip().to_canonical();
        let mut inner = self.inner.lock().unwrap();
        let inner = &mut *inner;
        let live = inner.open.len();
        // The descriptors this process may still give connections (the new one is open already).
        let room = inner.descriptors.room_for_connections(live + 1);
        let total = self.limits.total.min(room);
        let from_ip = inner.open.values().filter(|c| c.ip == ip).count();
        let victim = if from_ip >= self.limits.per_address {
            Some(Self::longest_idle(&inner.open, Some(ip)))
        } else if live >= total {
            Some(Self::longest_idle(&inner.open, None))
        } else {
            None
        };
        match victim {
            Some(None) => {
                inner.refused += 1;
                return None;
            }
            Some(Some(id)) => {
                if let Some(c) = inner.open.remove(&id) {
                    c.shed.cancel();
                }
                inner.shed += 1;
            }
            None => {}
        }
        let id = inner.next_id;
        inner.next_id += 1;
        let busy = Busy::new(self.epoch);
        let shed = CancellationToken::new();
        inner.open.insert(id, Open { ip, busy: busy.clone(), shed: shed.clone() });
        Some(Admitted { id, peer, busy, shed })
    }

    /// The connection (from `ip`, or any) idle the longest, if one is idle.
    fn longest_idle(open: &HashMap<u64, Open>, ip: Option<IpAddr>) -> Option<u64> {
        open.iter()
            .filter(|(_, c)| ip.is_none_or(|ip| c.ip == ip))
            .filter_map(|(id, c)| c.busy.idle_since().map(|t| (t, *id)))
            .min()
            .map(|(_, id)| id)
    }

    fn remove(&self, id: u64) {
        self.inner.lock().unwrap().open.remove(&id);
    }

    /// (refused, shed) since the last call, and the connections open now.
    fn take_counts(&self) -> (u64, u64, usize) {
        let mut inner = self.inner.lock().unwrap();
        let counts = (inner.refused, inner.shed, inner.open.len());
        (inner.refused, inner.shed) = (0, 0);
        counts
    }
}

/// Warnings at most every 10 s, with what happened since: a flood is one line, not thousands.
#[derive(Default)]
struct Warned {
    last: Option<Instant>,
}

impl Warned {
    fn due(&self) -> bool {
        self.last.is_none_or(|t| t.elapsed() >= Duration::from_secs(10))
    }

    /// Clients refused and connections shed since the last warning, if any and one is due.
    fn report(&mut self, table: &Table, peer: SocketAddr) {
        if !self.due() {
            return;
        }
        let (refused, shed, open) = table.take_counts();
        if refused + shed == 0 {
            return;
        }
        self.last = Some(Instant::now());
        tracing::warn!(
            "http: at a connection cap ({open} open; [http] max_connections = {}, \
             max_connections_per_address = {}, or the descriptors kept for the farm): refused \
             {refused} client(s) and shed {shed} idle one(s) since the last warning (the last from {})",
            table.limits.total,
            table.limits.per_address,
            peer.ip()
        );
    }

    fn accept_error(&mut self, e: &std::io::Error) {
        if self.due() {
            self.last = Some(Instant::now());
            tracing::warn!("http: cannot take a connection: {e}");
        }
    }
}

/// Errors of one client's connection, not of the listener.
fn is_connection_error(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::*;
    matches!(e.kind(), ConnectionRefused | ConnectionAborted | ConnectionReset)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(total: usize, per_address: usize) -> Table {
        let limits = Limits {
            total,
            per_address,
            header_timeout: Duration::from_secs(10),
            body_timeout: Duration::from_secs(30),
        };
        Table::new(limits, crate::farm::descriptors::Budget::of_limit(1 << 20))
    }

    fn from(host: u8) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, host], 40000))
    }

    #[test]
    fn at_a_cap_the_longest_idle_makes_room_and_busy_ones_never_do() {
        let t = table(3, 2);
        let a1 = t.admit(from(1)).unwrap();
        let _busy1 = Busy::enter(&a1.busy);
        let a2 = t.admit(from(1)).unwrap();
        // The address is at its cap: its idle connection goes, its busy one stays.
        let a3 = t.admit(from(1)).unwrap();
        assert!(a2.shed.is_cancelled() && !a1.shed.is_cancelled());
        let _busy3 = Busy::enter(&a3.busy);
        assert!(t.admit(from(1)).is_none(), "both of the address's places are busy");
        // Another address still gets in, up to the cap in all; then an idle one anywhere goes.
        let b1 = t.admit(from(2)).unwrap();
        let c1 = t.admit(from(3)).unwrap();
        assert!(b1.shed.is_cancelled());
        let _busy_c = Busy::enter(&c1.busy);
        assert!(t.admit(from(4)).is_none(), "every place is busy");
        // An answer done makes its connection idle again, and so a candidate.
        drop(_busy1);
        let d1 = t.admit(from(4)).unwrap();
        assert!(a1.shed.is_cancelled() && !d1.shed.is_cancelled());
        assert_eq!(t.take_counts(), (2, 3, 3));
    }

    #[test]
    fn a_closed_connection_frees_its_place() {
        let t = table(1, 1);
        let a = t.admit(from(1)).unwrap();
        let _busy = Busy::enter(&a.busy);
        assert!(t.admit(from(2)).is_none());
        t.remove(a.id);
        assert!(t.admit(from(2)).is_some());
    }
}
