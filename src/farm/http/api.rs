//! The REST handlers: status, a job's details and preview, uploads, operator requests.

use super::{ApiError, AppState};
use crate::farm::intake::{open_no_follow, read_capped, refusal_of_whole, SizeCaps};
use crate::farm::operator::{self, Request, RequestError};
use crate::farm::spool::{read_records, rename_noreplace, JobRecord, JobState, Spool, StageError};
use crate::farm::status::FarmStatus;
use crate::farm::watch::{kind_of, FileKind};
use axum::extract::{Multipart, Path as UrlPath, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::AsyncWriteExt;

/// Where uploads are assembled, under the spool root: outside the inbox, on its filesystem, so the
/// finished job folder is renamed in whole and the watcher never sees half an upload.
const UPLOADS: &str = "uploads";

/// Finished jobs listed in the status (newest first); older ones stay reachable by id.
const RECENT_FINISHED: usize = 50;

/// The status as the page shows it.
#[derive(Debug, Serialize)]
pub(crate) struct WebStatus {
    /// This host.
    pub host: String,
    /// The daemon's live status (printers, queue, counts).
    #[serde(flatten)]
    pub farm: FarmStatus,
    /// Jobs in work/ and the newest finished ones, newest first.
    pub jobs: Vec<JobSummary>,
    /// How many of `jobs` are in each state.
    pub by_state: BTreeMap<String, usize>,
}

/// One job as the page lists it.
#[derive(Debug, Serialize)]
pub(crate) struct JobSummary {
    /// Job id.
    pub id: String,
    /// The name it was dropped or uploaded under.
    pub stem: String,
    /// State.
    pub state: JobState,
    /// Printer it is on or was last on.
    pub printer: Option<String>,
    /// Layers once sliced.
    pub layers: Option<u32>,
    /// Copies done of the total.
    pub copies: String,
    /// Unix time of its last transition.
    pub updated: f64,
    /// Why it failed or was interrupted (reason and hint).
    pub error: Option<StageError>,
    /// The preview's fidelity score (`ssim`, `psnr_db`), once generated.
    pub fidelity: Option<serde_json::Value>,
    /// Whether `GET /api/jobs/{id}/preview.png` has a sheet.
    pub preview: bool,
}

/// Ids and printer names as the spool and config write them; nothing else reaches a path.
pub(crate) fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 200
        && !s.starts_with('.')
        && s.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// Where a job's folder is: its real directory (never a link) in work/, done/ or failed/.
fn job_dir(spool: &Spool, id: &str) -> Result<(PathBuf, &'static str), ApiError> {
    if !valid_name(id) {
        return Err(ApiError::new(StatusCode::BAD_REQUEST, format!("{id:?} is not a job id")));
    }
    for (place, dir) in [("work", &spool.work), ("done", &spool.done), ("failed", &spool.failed)] {
        let d = dir.join(id);
        if std::fs::symlink_metadata(&d).is_ok_and(|m| m.is_dir()) {
            return Ok((d, place));
        }
    }
    Err(ApiError::new(StatusCode::NOT_FOUND, format!("no job {id} in work/, done/ or failed/")))
}

/// A small JSON file of a job's folder, read without following links.
fn read_json(dir: &Path, name: &str) -> Option<serde_json::Value> {
    let bytes = read_capped(&dir.join(name), 8 << 20, "the API's report size").ok()?;
    serde_json::from_slice(&bytes).ok()
}

fn summary(place_dir: &Path, r: JobRecord) -> JobSummary {
    let dir = place_dir.join(&r.id);
    let fidelity =
        read_json(&dir, "generate.json").and_then(|g| g.get("fidelity").cloned()).filter(|f| !f.is_null());
    let total = r.settings.as_ref().map_or(1, |s| s.copies);
    JobSummary {
        preview: std::fs::symlink_metadata(dir.join("preview.png")).is_ok_and(|m| m.is_file()),
        copies: format!("{}/{}", r.copies_done, total),
        updated: r.history.last().map_or(0.0, |t| t.at),
        id: r.id,
        stem: r.stem,
        state: r.state,
        printer: r.printer,
        layers: r.layers,
        error: r.error,
        fidelity,
    }
}

/// The whole status document (reads the spool: call off the runtime's threads).
pub(crate) fn web_status(st: &AppState) -> WebStatus {
    let spool = st.farm.spool();
    let mut jobs: Vec<JobSummary> =
        read_records(&spool.work).into_iter().map(|r| summary(&spool.work, r)).collect();
    let mut finished: Vec<JobSummary> = read_records(&spool.done)
        .into_iter()
        .map(|r| summary(&spool.done, r))
        .chain(read_records(&spool.failed).into_iter().map(|r| summary(&spool.failed, r)))
        .collect();
    finished.sort_by(|a, b| b.updated.total_cmp(&a.updated));
    finished.truncate(RECENT_FINISHED);
    jobs.sort_by(|a, b| b.updated.total_cmp(&a.updated));
    jobs.extend(finished);
    let mut by_state = BTreeMap::new();
    for j in &jobs {
        *by_state.entry(j.state.as_str().to_string()).or_insert(0) += 1;
    }
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "localhost".into());
    WebStatus { host, farm: st.farm.status.snapshot(), jobs, by_state }
}

/// `GET /api/status`.
pub(crate) async fn status(State(st): State<Arc<AppState>>) -> Result<Json<WebStatus>, ApiError> {
    tokio::task::spawn_blocking(move || Json(web_status(&st))).await.map_err(internal)
}

/// `GET /metrics`: the farm in OpenMetrics text, for Prometheus.
pub(crate) async fn metrics(State(st): State<Arc<AppState>>) -> Response {
    let board = &st.farm.status;
    let text = board.metrics.render(&board.snapshot());
    ([(header::CONTENT_TYPE, crate::farm::metrics::CONTENT_TYPE)], text).into_response()
}

fn internal(e: impl std::fmt::Display) -> ApiError {
    ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())
}

/// `GET /api/jobs/{id}`: the record, settings, stage reports and error.json.
pub(crate) async fn job(
    State(st): State<Arc<AppState>>,
    UrlPath(id): UrlPath<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    tokio::task::spawn_blocking(move || {
        let (dir, place) = job_dir(st.farm.spool(), &id)?;
        let record = read_json(&dir, "state.json").ok_or_else(|| {
            ApiError::new(StatusCode::NOT_FOUND, format!("job {id} has no readable state.json"))
        })?;
        let settings = record.get("settings").cloned();
        Ok(Json(serde_json::json!({
            "id": id,
            "place": place,
            "record": record,
            "settings": settings,
            "report": read_json(&dir, "report.json"),
            "generate": read_json(&dir, "generate.json"),
            "slice": read_json(&dir, "slice.json"),
            "error": read_json(&dir, "error.json"),
            "preview": std::fs::symlink_metadata(dir.join("preview.png")).is_ok_and(|m| m.is_file()),
        })))
    })
    .await
    .map_err(internal)?
}

/// `GET /api/jobs/{id}/preview.png`: the generated preview sheet (never an input).
pub(crate) async fn preview(
    State(st): State<Arc<AppState>>,
    UrlPath(id): UrlPath<String>,
) -> Result<Response, ApiError> {
    let bytes = tokio::task::spawn_blocking(move || {
        let (dir, _) = job_dir(st.farm.spool(), &id)?;
        let missing = || ApiError::new(StatusCode::NOT_FOUND, format!("job {id} has no preview (yet)"));
        let mut f = open_no_follow(&dir.join("preview.png")).map_err(|_| missing())?;
        let mut buf = Vec::new();
        (&mut f).take(64 << 20).read_to_end(&mut buf).map_err(internal)?;
        Ok::<_, ApiError>(buf)
    })
    .await
    .map_err(internal)??;
    Ok(([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "no-cache")], bytes).into_response())
}

/// Any other path.
pub(crate) async fn not_found() -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "no such page or API endpoint")
}

fn request_error(e: RequestError) -> ApiError {
    let status = match &e {
        RequestError::NoSuchJob { .. } | RequestError::Ambiguous { .. } => StatusCode::NOT_FOUND,
        RequestError::WrongState { .. } => StatusCode::CONFLICT,
        RequestError::NoReason => StatusCode::BAD_REQUEST,
        RequestError::Io { .. } => StatusCode::INTERNAL_SERVER_ERROR,
    };
    ApiError::new(status, e.to_string())
}

/// Record an operator request for exactly job `id` (no prefixes over HTTP: a click names one job).
fn job_request(st: &AppState, id: &str, r: Request) -> Result<Json<serde_json::Value>, ApiError> {
    job_request_with(st, id, r, "")
}

/// [`job_request`] with the operator's words (a failure's reason).
fn job_request_with(
    st: &AppState,
    id: &str,
    r: Request,
    words: &str,
) -> Result<Json<serde_json::Value>, ApiError> {
    let (_, place) = job_dir(st.farm.spool(), id)?;
    if place != "work" {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            format!("job {id} is finished (in {place}/); `{}` applies to jobs in work/", r.as_str()),
        ));
    }
    let rec = operator::request_with(&st.farm.spool().root, id, r, words).map_err(request_error)?;
    Ok(Json(serde_json::json!({ "id": rec.id, "requested": r.as_str(), "state": rec.state })))
}

/// `POST /api/jobs/{id}/retry`.
pub(crate) async fn retry(
    State(st): State<Arc<AppState>>,
    UrlPath(id): UrlPath<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    tokio::task::spawn_blocking(move || job_request(&st, &id, Request::Retry)).await.map_err(internal)?
}

/// `POST /api/jobs/{id}/cancel`.
pub(crate) async fn cancel(
    State(st): State<Arc<AppState>>,
    UrlPath(id): UrlPath<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    tokio::task::spawn_blocking(move || job_request(&st, &id, Request::Cancel)).await.map_err(internal)?
}

/// `POST /api/jobs/{id}/printed`: the print at a printer with no link came out.
pub(crate) async fn printed(
    State(st): State<Arc<AppState>>,
    UrlPath(id): UrlPath<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    tokio::task::spawn_blocking(move || job_request(&st, &id, Request::Printed)).await.map_err(internal)?
}

/// What `POST /api/jobs/{id}/failed` carries.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct FailedBody {
    /// What went wrong at the printer, in the operator's words.
    reason: String,
}

/// `POST /api/jobs/{id}/failed` with `{"reason": "…"}`: the print at a printer with no link failed.
pub(crate) async fn failed(
    State(st): State<Arc<AppState>>,
    UrlPath(id): UrlPath<String>,
    body: axum::body::Bytes,
) -> Result<Json<serde_json::Value>, ApiError> {
    // Parsed here, not by an extractor, so a bad body is answered like every other error.
    let body: FailedBody = serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(StatusCode::BAD_REQUEST, format!("the body must be {{\"reason\": \"…\"}}: {e}"))
    })?;
    tokio::task::spawn_blocking(move || job_request_with(&st, &id, Request::Failed, &body.reason))
        .await
        .map_err(internal)?
}

/// Pause or resume the job on printer `name`, through the same marker as `lampshade pause|resume`.
fn printer_request(st: &AppState, name: &str, r: Request) -> Result<Json<serde_json::Value>, ApiError> {
    let cfg = st.farm.config();
    let printer = (valid_name(name))
        .then(|| cfg.printer(name))
        .flatten()
        .ok_or_else(|| ApiError::new(StatusCode::NOT_FOUND, format!("no printer {name:?} in the config")))?;
    let snap = st.farm.status.snapshot();
    let job = snap.printers.iter().find(|p| p.name == printer.name).and_then(|p| p.job.clone()).ok_or_else(
        || {
            ApiError::new(
                StatusCode::CONFLICT,
                format!("printer {} has no job to {}", printer.name, r.as_str()),
            )
        },
    )?;
    let mut answer = job_request(st, &job, r)?;
    answer.0["printer"] = printer.name.clone().into();
    Ok(answer)
}

/// `POST /api/printers/{name}/pause`.
pub(crate) async fn pause(
    State(st): State<Arc<AppState>>,
    UrlPath(name): UrlPath<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    tokio::task::spawn_blocking(move || printer_request(&st, &name, Request::Pause))
        .await
        .map_err(internal)?
}

/// `POST /api/printers/{name}/resume`.
pub(crate) async fn resume(
    State(st): State<Arc<AppState>>,
    UrlPath(name): UrlPath<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    tokio::task::spawn_blocking(move || printer_request(&st, &name, Request::Resume))
        .await
        .map_err(internal)?
}

/// Remove what an upload interrupted by a crash or stop left in `uploads/`.
pub(crate) fn clear_stale_uploads(spool: &Spool) {
    let dir = spool.root.join(UPLOADS);
    if let Ok(rd) = std::fs::read_dir(&dir) {
        for e in rd.filter_map(|e| e.ok()) {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// An upload being assembled; removed unless it was handed to the inbox.
struct Staging {
    dir: PathBuf,
    handed_over: bool,
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.handed_over {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// One file of the upload, written into the staging folder.
struct Received {
    kind: FileKind,
    path: PathBuf,
    shown: String,
}

fn form_error(e: axum::extract::multipart::MultipartError) -> ApiError {
    // A body that paused past `[http] body_timeout_secs` is the client's delay, not a server error.
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(&e);
    while let Some(c) = cause {
        if c.is::<tower_http::timeout::TimeoutError>() {
            return ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                "reading the upload: its body paused for longer than [http] body_timeout_secs",
            );
        }
        cause = c.source();
    }
    ApiError::new(e.status(), format!("reading the upload: {}", e.body_text()))
}

/// `POST /api/jobs` (multipart: `image`, `surface`, optional `settings`): the drop folder's checks
/// and limits, then the job folder renamed into the inbox whole. 201 with the job id once the
/// watcher has claimed it (202 with only the stem if it has not within a few seconds).
pub(crate) async fn upload(
    State(st): State<Arc<AppState>>,
    mut form: Multipart,
) -> Result<Response, ApiError> {
    let cfg = st.farm.config();
    let caps = SizeCaps::from_limits(&cfg.limits);
    let spool = st.farm.spool().clone();
    let uploads = spool.root.join(UPLOADS);
    tokio::fs::create_dir_all(&uploads).await.map_err(internal)?;
    let token = format!("{:08x}", fastrand::u32(..));
    let mut staging = Staging { dir: uploads.join(format!(".{token}")), handed_over: false };
    tokio::fs::create_dir(&staging.dir).await.map_err(internal)?;
    let mut got: Vec<Received> = Vec::new();
    let mut image_stem = String::new();
    // The first refusal; the rest of the body is still read (and dropped) so the client, still
    // sending, gets the answer instead of a reset connection.
    let mut refused: Option<ApiError> = None;
    while let Some(mut field) = form.next_field().await.map_err(form_error)? {
        let part = field.name().unwrap_or("").to_string();
        let expected = match part.as_str() {
            "image" => FileKind::Image,
            "surface" => FileKind::Surface,
            "settings" => FileKind::Settings,
            other => {
                refused.get_or_insert(ApiError::new(
                    StatusCode::BAD_REQUEST,
                    format!("unknown form field {other:?}; the fields are image, surface and settings"),
                ));
                while field.chunk().await.map_err(form_error)?.is_some() {}
                continue;
            }
        };
        let file_name = field.file_name().map(str::to_string);
        let (dest, shown) = match (expected, &file_name) {
            (FileKind::Settings, _) => {
                ("job.toml".to_string(), file_name.clone().unwrap_or_else(|| "settings".into()))
            }
            (_, Some(n)) => {
                let ext =
                    Path::new(n).extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
                if kind_of(Path::new(n)) != Some(expected) {
                    let want = if expected == FileKind::Image {
                        "an image (.png, .jpg, .jpeg, .webp, .tif, .tiff, .bmp)"
                    } else {
                        "a surface (.stl, .obj, .ply)"
                    };
                    refused.get_or_insert(ApiError::new(
                        StatusCode::UNPROCESSABLE_ENTITY,
                        format!("{part}: {n:?} is not named as {want}"),
                    ));
                    while field.chunk().await.map_err(form_error)?.is_some() {}
                    continue;
                }
                if expected == FileKind::Image {
                    image_stem = Path::new(n)
                        .file_stem()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default();
                }
                (format!("{part}.{ext}"), n.clone())
            }
            (_, None) => {
                refused.get_or_insert(ApiError::new(
                    StatusCode::BAD_REQUEST,
                    format!("{part}: a file is expected (with its file name)"),
                ));
                while field.chunk().await.map_err(form_error)?.is_some() {}
                continue;
            }
        };
        if got.iter().any(|r| r.kind == expected) {
            refused.get_or_insert(ApiError::new(StatusCode::BAD_REQUEST, format!("{part} given twice")));
            while field.chunk().await.map_err(form_error)?.is_some() {}
            continue;
        }
        let path = staging.dir.join(&dest);
        let mut out = tokio::fs::File::create(&path).await.map_err(internal)?;
        let (cap, _) = caps.of(expected);
        let mut len = 0u64;
        while let Some(chunk) = field.chunk().await.map_err(form_error)? {
            len += chunk.len() as u64;
            if len <= cap && refused.is_none() {
                out.write_all(&chunk).await.map_err(internal)?;
            }
        }
        out.flush().await.map_err(internal)?;
        if let Some(why) = caps.refusal(&shown, expected, len) {
            refused.get_or_insert(ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, why));
        }
        got.push(Received { kind: expected, path, shown });
    }
    if let Some(e) = refused {
        return Err(e);
    }
    for (kind, what) in [(FileKind::Image, "an image"), (FileKind::Surface, "a surface")] {
        if !got.iter().any(|r| r.kind == kind) {
            let field = if kind == FileKind::Image { "image" } else { "surface" };
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                format!("the upload lacks {what} (form field {field})"),
            ));
        }
    }
    // The drop folder's checks, on the files as they will be claimed.
    let checked = {
        let cfg = cfg.clone();
        tokio::task::spawn_blocking(move || {
            got.iter().find_map(|r| refusal_of_whole(&r.path, &r.shown, r.kind, &cfg))
        })
        .await
        .map_err(internal)?
    };
    if let Some(why) = checked {
        return Err(ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, why));
    }
    let stem = format!("{}-{token}", safe_stem(&image_stem));
    let target = spool.inbox.join(&stem);
    let moved = rename_noreplace(&staging.dir, &target).map_err(internal)?;
    if !moved {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            format!("{stem} is already in the inbox; upload again"),
        ));
    }
    staging.handed_over = true;
    let _ = crate::farm::spool::fsync_dir(&spool.inbox);
    tracing::info!(%stem, "upload moved into the inbox");
    let wait = cfg.spool.settle() + cfg.spool.poll_interval() + Duration::from_secs(5);
    let id = wait_for_claim(&spool, &stem, wait).await;
    let body = serde_json::json!({ "id": id, "stem": stem });
    let code = if id.is_some() { StatusCode::CREATED } else { StatusCode::ACCEPTED };
    let mut r = (code, Json(body)).into_response();
    if let Some(id) = id {
        if let Ok(v) = format!("/api/jobs/{id}").parse() {
            r.headers_mut().insert(header::LOCATION, v);
        }
    }
    Ok(r)
}

/// A name's stem reduced to what job ids are made of (the spool shortens ids further).
fn safe_stem(s: &str) -> String {
    let s: String = s
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .take(32)
        .collect();
    if s.trim_matches('_').is_empty() {
        "upload".into()
    } else {
        s
    }
}

/// The id of the job claimed from inbox name `stem`, once the watcher has taken it.
async fn wait_for_claim(spool: &Spool, stem: &str, wait: Duration) -> Option<String> {
    let t0 = Instant::now();
    loop {
        let (s, name) = (spool.clone(), stem.to_string());
        let found = tokio::task::spawn_blocking(move || {
            [&s.work, &s.failed, &s.done]
                .into_iter()
                .flat_map(|d| read_records(d))
                .find(|r| r.stem == name)
                .map(|r| r.id)
        })
        .await
        .ok()
        .flatten();
        if found.is_some() || t0.elapsed() > wait {
            return found;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_that_could_leave_the_spool_are_not_names() {
        for bad in ["", "..", ".", "../x", "a/b", ".hidden", "a\\b", "a b", "%2e%2e", "a\0b"] {
            assert!(!valid_name(bad), "{bad:?}");
        }
        for good in ["anna-1765900000-1a2b3", "p0", "Saturn_4.ultra"] {
            assert!(valid_name(good), "{good:?}");
        }
        assert_eq!(safe_stem("Anna's photo"), "Anna_s_photo");
        assert_eq!(safe_stem("../.."), "upload");
    }
}
