//! The chunked HTTP upload of a job file: multipart POSTs of 1 MB to `/uploadFile/upload`, each
//! with the whole file's MD5, its offset, the transfer's `Uuid` and the total size. A chunk the
//! printer refuses is sent again; a file whose MD5 the printer cannot confirm goes again whole.

use super::protocol::{UploadReply, CHUNK};
use md5::{Digest, Md5};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio::time::Instant;

/// How often one chunk is sent before the upload gives up.
const CHUNK_TRIES: u32 = 5;
/// How often the whole file is sent when the printer's MD5 check fails.
const FILE_TRIES: u32 = 3;
/// How long one chunk may take.
const CHUNK_TIMEOUT: Duration = Duration::from_secs(60);

/// What went up, for the log and the bench.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UploadReport {
    /// File size.
    pub bytes: u64,
    /// Chunk requests made (re-sends included).
    pub requests: u32,
    /// Chunks sent again after a refusal or a failed request.
    pub resent: u32,
    /// Times the whole file went again after the printer's MD5 check failed.
    pub restarted: u32,
    /// From the first request to the last answer.
    pub elapsed: Duration,
    /// Every refusal, in words.
    pub refusals: Vec<String>,
}

impl UploadReport {
    /// Throughput, MB/s (10^6 bytes).
    pub fn mb_per_s(&self) -> f64 {
        self.bytes as f64 / 1e6 / self.elapsed.as_secs_f64().max(1e-9)
    }
}

/// Why an upload did not go through.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum UploadError {
    /// The job file could not be read.
    #[error("{path}: {detail}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        detail: String,
    },
    /// The printer says the file is not for it (resolution, model, format): its words.
    #[error("the printer refused {name}: {words}")]
    Mismatch {
        /// File name on the printer.
        name: String,
        /// The printer's words.
        words: String,
    },
    /// Retries ran out.
    #[error("upload of {name} failed: {detail}")]
    Failed {
        /// File name on the printer.
        name: String,
        /// The last failure.
        detail: String,
    },
}

/// The MD5 of the file at `path`, lower-case hex.
pub(crate) fn file_md5(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Md5::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// A new transfer id: 32 hex digits.
fn new_uuid() -> String {
    format!("{:016x}{:016x}", fastrand::u64(..), fastrand::u64(..))
}

fn read_chunk(path: &Path, offset: u64, len: usize) -> std::io::Result<Vec<u8>> {
    let mut f = std::fs::File::open(path)?;
    f.seek(SeekFrom::Start(offset))?;
    let mut buf = vec![0u8; len];
    f.read_exact(&mut buf)?;
    Ok(buf)
}

enum Sent {
    Ok,
    /// Not taken: send it again.
    Again(String),
    /// The printer's MD5 check failed: the whole file again.
    Md5(String),
    /// Not for this printer.
    Mismatch(String),
}

/// One transfer: what every chunk's form repeats.
struct Transfer<'a> {
    url: &'a str,
    name: &'a str,
    md5: &'a str,
    uuid: String,
    total: u64,
}

async fn send_chunk(http: &reqwest::Client, t: &Transfer<'_>, offset: u64, chunk: Vec<u8>) -> Sent {
    let (url, name, md5, uuid, total) = (t.url, t.name, t.md5, t.uuid.as_str(), t.total);
    let part = match reqwest::multipart::Part::bytes(chunk)
        .file_name(name.to_string())
        .mime_str("application/octet-stream")
    {
        Ok(p) => p,
        Err(e) => return Sent::Again(e.to_string()),
    };
    let form = reqwest::multipart::Form::new()
        .text("S-File-MD5", md5.to_string())
        .text("Check", "1")
        .text("Offset", offset.to_string())
        .text("Uuid", uuid.to_string())
        .text("TotalSize", total.to_string())
        .part("File", part);
    let resp = match http.post(url).multipart(form).timeout(CHUNK_TIMEOUT).send().await {
        Ok(r) => r,
        Err(e) => return Sent::Again(format!("request failed: {e}")),
    };
    let status = resp.status();
    let body = resp.text().await.unwrap_or_default();
    let reply: UploadReply = match serde_json::from_str(&body) {
        Ok(r) => r,
        Err(_) => {
            return Sent::Again(format!("HTTP {status}: `{}`", body.chars().take(200).collect::<String>()))
        }
    };
    if reply.success {
        Sent::Ok
    } else if reply.is_mismatch() {
        Sent::Mismatch(reply.words())
    } else if reply.is_md5_failure() {
        Sent::Md5(reply.words())
    } else {
        Sent::Again(reply.words())
    }
}

/// Send `path` as `name` to `url` in chunks of `chunk` bytes; `note` hears of every re-send.
pub async fn upload(
    http: &reqwest::Client,
    url: &str,
    path: &Path,
    name: &str,
    chunk: usize,
    mut note: impl FnMut(String),
) -> Result<UploadReport, UploadError> {
    let read_err = |e: std::io::Error| UploadError::Read { path: path.to_path_buf(), detail: e.to_string() };
    let p = path.to_path_buf();
    let md5 = tokio::task::spawn_blocking(move || file_md5(&p))
        .await
        .map_err(|e| UploadError::Read { path: path.to_path_buf(), detail: e.to_string() })?
        .map_err(read_err)?;
    let total = std::fs::metadata(path).map_err(read_err)?.len();
    let chunk = chunk.clamp(1, CHUNK * 16);
    let mut report = UploadReport { bytes: total, ..UploadReport::default() };
    let t0 = Instant::now();
    'file: for attempt in 1..=FILE_TRIES {
        let t = Transfer { url, name, md5: &md5, uuid: new_uuid(), total };
        let mut offset = 0u64;
        while offset < total {
            let len = (total - offset).min(chunk as u64) as usize;
            let p = path.to_path_buf();
            let data = tokio::task::spawn_blocking(move || read_chunk(&p, offset, len))
                .await
                .map_err(|e| UploadError::Read { path: path.to_path_buf(), detail: e.to_string() })?
                .map_err(read_err)?;
            let mut tries = 0;
            loop {
                tries += 1;
                report.requests += 1;
                match send_chunk(http, &t, offset, data.clone()).await {
                    Sent::Ok => break,
                    Sent::Mismatch(words) => {
                        return Err(UploadError::Mismatch { name: name.to_string(), words });
                    }
                    Sent::Md5(words) => {
                        report.refusals.push(words.clone());
                        if attempt == FILE_TRIES {
                            return Err(UploadError::Failed {
                                name: name.to_string(),
                                detail: format!(
                                    "the printer's MD5 check failed {FILE_TRIES} times ({words})"
                                ),
                            });
                        }
                        report.restarted += 1;
                        note(format!(
                            "the printer's MD5 check of {name} failed ({words}): sending the file again"
                        ));
                        continue 'file;
                    }
                    Sent::Again(words) => {
                        report.refusals.push(words.clone());
                        if tries >= CHUNK_TRIES {
                            return Err(UploadError::Failed {
                                name: name.to_string(),
                                detail: format!(
                                    "the chunk at offset {offset} was refused {tries} times ({words})"
                                ),
                            });
                        }
                        report.resent += 1;
                        note(format!(
                            "the printer refused the chunk of {name} at offset {offset} ({words}): sending it again"
                        ));
                        tokio::time::sleep(Duration::from_millis(50 * tries as u64)).await;
                    }
                }
            }
            offset += len as u64;
        }
        report.elapsed = t0.elapsed();
        return Ok(report);
    }
    unreachable!("the last file attempt returns")
}
