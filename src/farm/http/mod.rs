//! The farm's web page and REST API (`[http]`): live status, job details and previews, uploads into
//! the inbox, operator requests, and updates by Server-Sent Events, served by axum on the daemon's
//! own runtime and stopped by its shutdown token.
//!
//! Security: every request that changes anything needs `Authorization: Bearer <token>` (the token
//! from `[http] token_file`); beyond loopback every request needs the token (a browser may give it
//! as the password of HTTP Basic for reads, so the page and its event stream load), and the server
//! refuses to start without one. Request paths name jobs and printers only by validated names and
//! never reach the filesystem outside the spool.
//!
//! Slow or many clients cannot stop the farm: headers must come within `header_timeout_secs`,
//! bodies may pause at most `body_timeout_secs`, and connections are capped in all and per client
//! address, with a reserve of descriptors kept for the spool and the printers ([`connections`]).

mod api;
mod connections;
mod events;
mod page;

use super::config::HttpConfig;
use super::scheduler::Farm;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use tokio_util::sync::CancellationToken;

/// The name systemd's `LoadCredential=` gives the token when `token_file` is not set.
pub(crate) const CREDENTIAL_NAME: &str = "http-token";

/// Why the HTTP server could not start.
#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    /// Listening beyond loopback without a token would let anyone on the network read the farm.
    #[error(
        "[http] listen = {addr} is beyond loopback, and no token is set: set [http] token_file \
         (or systemd LoadCredential=http-token:FILE) so that every request needs it"
    )]
    NoTokenBeyondLoopback {
        /// The configured address.
        addr: SocketAddr,
    },
    /// The token file could not be read.
    #[error("{}: cannot read the HTTP token: {error}", path.display())]
    Token {
        /// The token file.
        path: PathBuf,
        /// The OS error (in the message, so not a `source` that a report would print again).
        error: std::io::Error,
    },
    /// The token file holds nothing usable.
    #[error("{}: the HTTP token file is empty", path.display())]
    EmptyToken {
        /// The token file.
        path: PathBuf,
    },
    /// The address could not be bound.
    #[error("[http] listen = {addr}: {error}")]
    Bind {
        /// The configured address.
        addr: SocketAddr,
        /// The OS error (in the message, so not a `source` that a report would print again).
        error: std::io::Error,
    },
}

/// What every handler shares.
pub(crate) struct AppState {
    farm: Arc<Farm>,
    token: Option<String>,
    loopback: bool,
    shutdown: CancellationToken,
}

/// A bound, not yet serving, HTTP server.
pub(crate) struct Server {
    listener: tokio::net::TcpListener,
    state: Arc<AppState>,
    limits: connections::Limits,
}

impl Server {
    /// Bind `[http] listen` for `farm` (`None` when HTTP is off), reading the token first.
    pub async fn bind(
        cfg: &HttpConfig,
        farm: Arc<Farm>,
        shutdown: CancellationToken,
    ) -> Result<Option<Server>, HttpError> {
        let Some(addr) = cfg.listen else { return Ok(None) };
        let token = read_token(cfg)?;
        let loopback = addr.ip().is_loopback();
        if !loopback && token.is_none() {
            return Err(HttpError::NoTokenBeyondLoopback { addr });
        }
        let listener =
            tokio::net::TcpListener::bind(addr).await.map_err(|error| HttpError::Bind { addr, error })?;
        api::clear_stale_uploads(farm.spool());
        let limits = connections::Limits {
            total: cfg.max_connections,
            per_address: cfg.max_connections_per_address,
            header_timeout: cfg.header_timeout(),
            body_timeout: cfg.body_timeout(),
        };
        let state = Arc::new(AppState { farm, token, loopback, shutdown });
        Ok(Some(Server { listener, state, limits }))
    }

    /// Serve until the shutdown token is cancelled.
    pub(crate) async fn serve(self) {
        let shutdown = self.state.shutdown.clone();
        let app = router(self.state);
        let descriptors = crate::farm::descriptors::Budget::new();
        if let Ok(a) = self.listener.local_addr() {
            let (limit, reserve) = descriptors.describe();
            tracing::info!(
                "web page and API on http://{a}/ (at most {} connections, {} per address; \
                 {reserve} of {limit} descriptors kept for the farm)",
                self.limits.total,
                self.limits.per_address
            );
        }
        connections::serve(self.listener, app, self.limits, descriptors, shutdown).await;
    }
}

/// The token from `token_file`, else from systemd's credentials directory, else none.
fn read_token(cfg: &HttpConfig) -> Result<Option<String>, HttpError> {
    let path = match &cfg.token_file {
        Some(p) => p.clone(),
        None => match std::env::var_os("CREDENTIALS_DIRECTORY") {
            Some(d) if PathBuf::from(&d).join(CREDENTIAL_NAME).is_file() => {
                PathBuf::from(d).join(CREDENTIAL_NAME)
            }
            _ => return Ok(None),
        },
    };
    let text =
        std::fs::read_to_string(&path).map_err(|error| HttpError::Token { path: path.clone(), error })?;
    let token = text.trim().to_string();
    if token.is_empty() {
        return Err(HttpError::EmptyToken { path });
    }
    Ok(Some(token))
}

fn router(state: Arc<AppState>) -> axum::Router {
    use axum::routing::{get, post};
    let caps = super::intake::SizeCaps::from_limits(&state.farm.config().limits);
    // The upload's whole body: its three files at their caps, plus room for the form's framing.
    let upload_limit = (caps.image + caps.surface + caps.settings + (1 << 20)) as usize;
    use std::convert::Infallible;
    let upload = post(api::upload)
        .layer::<_, Infallible>(axum::extract::DefaultBodyLimit::disable())
        .layer::<_, Infallible>(tower_http::limit::RequestBodyLimitLayer::new(upload_limit));
    axum::Router::new()
        .route("/", get(page::index))
        .route("/app.js", get(page::script))
        .route("/style.css", get(page::style))
        .route("/api/status", get(api::status))
        .route("/metrics", get(api::metrics))
        .route("/api/events", get(events::events))
        .route("/api/jobs", upload)
        .route("/api/jobs/{id}", get(api::job))
        .route("/api/jobs/{id}/preview.png", get(api::preview))
        .route("/api/jobs/{id}/retry", post(api::retry))
        .route("/api/jobs/{id}/cancel", post(api::cancel))
        .route("/api/jobs/{id}/printed", post(api::printed))
        .route("/api/jobs/{id}/failed", post(api::failed))
        .route("/api/printers/{name}/pause", post(api::pause))
        .route("/api/printers/{name}/resume", post(api::resume))
        .fallback(api::not_found)
        // Bodies of requests other than uploads are small (operator requests carry at most a reason).
        .layer(axum::extract::DefaultBodyLimit::max(64 << 10))
        .layer(axum::middleware::from_fn_with_state(state.clone(), authorize))
        .with_state(state)
}

/// An answer that is not a success: a status and a reason, as `{"error": reason}`.
#[derive(Debug, thiserror::Error)]
#[error("{status}: {message}")]
pub(crate) struct ApiError {
    /// The HTTP status.
    pub status: StatusCode,
    /// What went wrong, for the operator.
    pub message: String,
}

impl ApiError {
    /// An error answer with `status`.
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self { status, message: message.into() }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.status, axum::Json(serde_json::json!({ "error": self.message }))).into_response()
    }
}

/// Token check before any handler runs (and before an upload's body is read).
async fn authorize(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let changing = !matches!(*req.method(), Method::GET | Method::HEAD);
    if !changing && st.loopback {
        return next.run(req).await;
    }
    match check_token(st.token.as_deref(), req.headers(), changing) {
        Ok(()) => next.run(req).await,
        Err(why) => {
            drain_small_body(req).await;
            // Reads beyond loopback may use the browser's own login prompt (Basic, token as password);
            // changes only the Bearer header, which a page on another site cannot make a browser send.
            let challenge = if changing {
                "Bearer realm=\"lampshade\""
            } else {
                "Basic realm=\"lampshade\", charset=\"UTF-8\""
            };
            let mut r = ApiError::new(StatusCode::UNAUTHORIZED, why.to_string()).into_response();
            r.headers_mut().insert(header::WWW_AUTHENTICATE, header::HeaderValue::from_static(challenge));
            r
        }
    }
}

/// Largest body read (and dropped) before a refusal is answered.
const DRAIN_MAX: usize = 64 << 10;

/// Reads and drops a refused request's body when it is small (at most [`DRAIN_MAX`], for at most
/// 2 s), so a client still sending it reads the answer instead of a connection closed under it.
/// A larger body is left unread: the connection closes, as it must not carry it.
async fn drain_small_body(req: Request) {
    let declared =
        req.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()?.parse::<u64>().ok());
    if declared.is_some_and(|n| n > DRAIN_MAX as u64) {
        return;
    }
    let read = axum::body::to_bytes(req.into_body(), DRAIN_MAX);
    let _ = tokio::time::timeout(std::time::Duration::from_secs(2), read).await;
}

/// Why a request may not go on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
enum AuthError {
    /// The daemon has no token, so nothing may be changed.
    #[error("this daemon has no [http] token_file, so nothing may be changed over HTTP")]
    NoToken,
    /// The request carries no usable token.
    #[error("this request needs the token: Authorization: Bearer <token>")]
    Missing,
    /// The request carries another token.
    #[error("wrong token")]
    Wrong,
}

/// Whether `headers` carry `token`: as a Bearer token, or (reads only) as HTTP Basic's password.
fn check_token(token: Option<&str>, headers: &HeaderMap, changing: bool) -> Result<(), AuthError> {
    let token = token.ok_or(AuthError::NoToken)?;
    let given = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).ok_or(AuthError::Missing)?;
    // The scheme's name is case-insensitive (RFC 9110 §11.1): `bearer` is `Bearer`.
    let (scheme, credentials) = given.trim_start().split_once(' ').unwrap_or((given, ""));
    let offered = if scheme.eq_ignore_ascii_case("bearer") {
        Some(credentials.trim().to_string())
    } else if scheme.eq_ignore_ascii_case("basic") && !changing {
        use base64::Engine;
        base64::engine::general_purpose::STANDARD
            .decode(credentials.trim())
            .ok()
            .and_then(|raw| String::from_utf8(raw).ok())
            .and_then(|pair| pair.split_once(':').map(|(_, pw)| pw.to_string()))
    } else {
        None
    };
    match offered {
        Some(t) if same(t.as_bytes(), token.as_bytes()) => Ok(()),
        Some(_) => Err(AuthError::Wrong),
        None => Err(AuthError::Missing),
    }
}

/// Compare without stopping at the first difference, so timing does not tell how much matched.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(auth: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, auth.parse().unwrap());
        h
    }

    #[test]
    fn bearer_for_changes_basic_only_for_reads() {
        let basic = format!("Basic {}", {
            use base64::Engine;
            base64::engine::general_purpose::STANDARD.encode("op:s3cret")
        });
        assert!(check_token(Some("s3cret"), &headers("Bearer s3cret"), true).is_ok());
        assert!(check_token(Some("s3cret"), &headers("bearer s3cret"), true).is_ok(), "RFC 9110 §11.1");
        assert!(check_token(Some("s3cret"), &headers("BEARER  s3cret"), true).is_ok());
        assert_eq!(check_token(Some("s3cret"), &headers("Bearers3cret"), true), Err(AuthError::Missing));
        assert_eq!(check_token(Some("s3cret"), &headers("Bearer s3cre"), true), Err(AuthError::Wrong));
        assert!(check_token(Some("s3cret"), &headers(&basic), false).is_ok());
        assert!(check_token(Some("s3cret"), &headers(&basic), true).is_err(), "Basic never changes anything");
        assert_eq!(
            check_token(None, &headers("Bearer s3cret"), true),
            Err(AuthError::NoToken),
            "no token configured"
        );
        assert_eq!(check_token(Some("s3cret"), &HeaderMap::new(), false), Err(AuthError::Missing));
    }
}
