//! The HTTP server SDCP V1 printers download jobs from (Cmd 256 names a URL on it). It serves only
//! the files on offer, each under an unguessable path (a random token), and each only until one
//! download of it reached its end or the offer is withdrawn: anything else is 404. One server per
//! configured address, started on first use and kept for the life of the process, shared by
//! every V1 printer of it.

use axum::body::Body;
use axum::extract::State;
use axum::http::{header, Method, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Router;
use std::collections::HashMap;
use std::io::Read;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use tokio::io::AsyncReadExt;

/// Where the printer substitutes the address it reached the broker at (the printers' own
/// placeholder), for a server bound to every interface.
pub const HOST_PLACEHOLDER: &str = "${ipaddr}";

type Offers = Arc<Mutex<HashMap<String, PathBuf>>>;

/// A running file server.
pub struct FileServer {
    addr: SocketAddr,
    offers: Offers,
}

/// One file on offer; withdrawn when dropped.
pub struct Offer {
    path: String,
    url: String,
    offers: Offers,
}

impl Offer {
    /// The URL the printer is given.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// True until one download reached the file's end.
    pub fn is_open(&self) -> bool {
        self.offers.lock().map(|o| o.contains_key(&self.path)).unwrap_or(false)
    }
}

impl Drop for Offer {
    fn drop(&mut self) {
        if let Ok(mut o) = self.offers.lock() {
            o.remove(&self.path);
        }
    }
}

fn servers() -> &'static Mutex<HashMap<SocketAddr, Arc<FileServer>>> {
    static S: OnceLock<Mutex<HashMap<SocketAddr, Arc<FileServer>>>> = OnceLock::new();
    S.get_or_init(|| Mutex::new(HashMap::new()))
}

/// 128 bits from the system's random source, hex.
fn token() -> std::io::Result<String> {
    let mut b = [0u8; 16];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut b)?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

impl FileServer {
    /// The server for `serve` (port 0: a free port, once per process), started unless it runs.
    pub fn at(serve: SocketAddr) -> std::io::Result<Arc<FileServer>> {
        let mut map = servers().lock().unwrap_or_else(|p| p.into_inner());
        if let Some(s) = map.get(&serve) {
            return Ok(s.clone());
        }
        let l = std::net::TcpListener::bind(serve)
            .map_err(|e| std::io::Error::new(e.kind(), format!("file server on {serve}: {e}")))?;
        l.set_nonblocking(true)?;
        let addr = l.local_addr()?;
        let offers: Offers = Arc::default();
        let o = offers.clone();
        std::thread::Builder::new().name("sdcp-files".into()).spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                Ok(rt) => rt,
                Err(e) => return tracing::error!("sdcp file server on {addr}: no runtime: {e}"),
            };
            rt.block_on(async move {
                let Ok(l) = tokio::net::TcpListener::from_std(l) else { return };
                let app = Router::new().fallback(answer).with_state(o);
                if let Err(e) = axum::serve(l, app).await {
                    tracing::error!("sdcp file server on {addr} stopped: {e}");
                }
            });
        })?;
        tracing::info!("sdcp: serving job downloads on http://{addr}");
        let s = Arc::new(FileServer { addr, offers });
        map.insert(serve, s.clone());
        Ok(s)
    }

    /// Where it listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Offer `file` as `name` until one download of it ends (or the offer is dropped).
    pub fn offer(&self, file: &Path, name: &str) -> std::io::Result<Offer> {
        let safe: String = name
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' })
            .collect();
        let path = format!("/{}/{safe}", token()?);
        let host = if self.addr.ip().is_unspecified() {
            HOST_PLACEHOLDER.to_string()
        } else {
            SocketAddr::new(self.addr.ip(), 0).to_string().trim_end_matches(":0").to_string()
        };
        let url = format!("http://{host}:{}{path}", self.addr.port());
        if let Ok(mut o) = self.offers.lock() {
            o.insert(path.clone(), file.to_path_buf());
        }
        Ok(Offer { path, url, offers: self.offers.clone() })
    }
}

async fn answer(State(offers): State<Offers>, method: Method, uri: Uri) -> Response {
    let path = uri.path().to_string();
    let Some(file) = offers.lock().ok().and_then(|o| o.get(&path).cloned()) else {
        return StatusCode::NOT_FOUND.into_response();
    };
    let Ok(mut f) = tokio::fs::File::open(&file).await else {
        return StatusCode::NOT_FOUND.into_response();
    };
    let size = f.metadata().await.map(|m| m.len()).unwrap_or(0);
    let head = [
        (header::CONTENT_TYPE, "application/octet-stream".to_string()),
        (header::CONTENT_LENGTH, size.to_string()),
    ];
    match method {
        Method::HEAD => (head, Body::empty()).into_response(),
        Method::GET => {
            let (tx, rx) = tokio::sync::mpsc::channel::<std::io::Result<Vec<u8>>>(4);
            tokio::spawn(async move {
                let mut buf = vec![0u8; 256 * 1024];
                loop {
                    match f.read(&mut buf).await {
                        Ok(0) => break,
                        Ok(n) => {
                            if tx.send(Ok(buf[..n].to_vec())).await.is_err() {
                                // The printer hung up: the offer stays for another try.
                                return;
                            }
                        }
                        Err(e) => {
                            let _ = tx.send(Err(e)).await;
                            return;
                        }
                    }
                }
                // Handed over to its end: nothing is served under that path any more.
                if let Ok(mut o) = offers.lock() {
                    o.remove(&path);
                }
            });
            let stream =
                futures_util::stream::unfold(rx, |mut rx| async move { rx.recv().await.map(|c| (c, rx)) });
            (head, Body::from_stream(stream)).into_response()
        }
        _ => StatusCode::METHOD_NOT_ALLOWED.into_response(),
    }
}
