//! What an operator asks of a job from outside the daemon (`lampshade retry|cancel|pause|resume ID`,
//! and for a job at a printer with no link `lampshade printed|failed ID`).
//!
//! Requests are marker files in the job's folder under `work/`: they survive a restart, need no
//! socket the daemon must be up to answer, and the daemon takes each one once (it removes it). A
//! request in the operator's words (why a print failed) keeps them as the marker's content.

use super::spool::{read_records, write_atomic, JobRecord, JobState};
use std::path::{Path, PathBuf};

/// An operator's request for one job.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Request {
    /// Print an interrupted job again from layer 0, or go on with a paused one.
    Retry,
    /// End the job: stop its print, take it out of the queue; it goes to `failed/`.
    Cancel,
    /// Pause a print after the layer exposing now.
    Pause,
    /// Resume a paused print (after a printer error has been cleared).
    Resume,
    /// The print of a job at a printer with no link came out: the copy is done.
    Printed,
    /// The print of a job at a printer with no link failed there (the operator's reason with it):
    /// the job goes to `failed/`.
    Failed,
}

/// The longest reason kept (a line of the job's record, not a report).
const MAX_WORDS: usize = 500;

impl Request {
    /// The marker file's name (and the subcommand's).
    pub fn as_str(self) -> &'static str {
        match self {
            Request::Retry => "retry",
            Request::Cancel => "cancel",
            Request::Pause => "pause",
            Request::Resume => "resume",
            Request::Printed => "printed",
            Request::Failed => "failed",
        }
    }

    /// The states the request makes sense in.
    fn allowed(self, s: JobState) -> bool {
        use JobState::*;
        match self {
            Request::Retry => matches!(s, Interrupted | Paused),
            Request::Cancel => !matches!(s, Done | Failed),
            Request::Pause => s == Printing,
            Request::Resume => s == Paused,
            Request::Printed | Request::Failed => s == AtPrinter,
        }
    }
}

/// Why a request was not recorded.
#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    /// No job in `work/` has that id (or prefix).
    #[error("no job {id} in {work} (finished and failed jobs are in done/ and failed/)")]
    NoSuchJob {
        /// What was asked for.
        id: String,
        /// The work folder searched.
        work: PathBuf,
    },
    /// The prefix names several jobs.
    #[error("{id} names {n} jobs ({names}); give more of the id")]
    Ambiguous {
        /// What was asked for.
        id: String,
        /// How many matched.
        n: usize,
        /// Their ids.
        names: String,
    },
    /// The job is in a state the request does not apply to.
    #[error("job {id} is {state}; `{request}` applies to {applies}")]
    WrongState {
        /// The job.
        id: String,
        /// Its state.
        state: String,
        /// The request.
        request: &'static str,
        /// The states it applies to.
        applies: &'static str,
    },
    /// `failed` without the operator's reason.
    #[error("`failed` needs the operator's reason: say what went wrong at the printer (--reason \"…\")")]
    NoReason,
    /// The marker could not be written.
    #[error("{path}: cannot record the request: {error}")]
    Io {
        /// The marker.
        path: PathBuf,
        /// The OS error (in the message, so not a `source` that a report would print again).
        error: std::io::Error,
    },
}

/// Record `request` for the job in `spool_root/work/` whose id is `id` (or starts with it); returns
/// the job as it stood.
pub fn request(spool_root: &Path, id: &str, request: Request) -> Result<JobRecord, RequestError> {
    request_with(spool_root, id, request, "")
}

/// [`request`] with the operator's `words` kept in the marker (needed by [`Request::Failed`], the
/// reason; one line of at most 500 characters is kept).
pub fn request_with(
    spool_root: &Path,
    id: &str,
    request: Request,
    words: &str,
) -> Result<JobRecord, RequestError> {
    let words: String =
        words.split_whitespace().collect::<Vec<_>>().join(" ").chars().take(MAX_WORDS).collect();
    if request == Request::Failed && words.is_empty() {
        return Err(RequestError::NoReason);
    }
    let work = spool_root.join("work");
    let records = read_records(&work);
    let exact: Vec<&JobRecord> = records.iter().filter(|r| r.id == id).collect();
    let found: Vec<&JobRecord> =
        if exact.is_empty() { records.iter().filter(|r| r.id.starts_with(id)).collect() } else { exact };
    let rec = match found.as_slice() {
        [] => return Err(RequestError::NoSuchJob { id: id.into(), work }),
        [one] => (*one).clone(),
        many => {
            return Err(RequestError::Ambiguous {
                id: id.into(),
                n: many.len(),
                names: many.iter().map(|r| r.id.as_str()).collect::<Vec<_>>().join(", "),
            })
        }
    };
    if !request.allowed(rec.state) {
        let applies = match request {
            Request::Retry => "interrupted or paused jobs",
            Request::Cancel => "jobs not yet done or failed",
            Request::Pause => "printing jobs",
            Request::Resume => "paused jobs",
            Request::Printed | Request::Failed => "jobs at a printer with no link (at-printer)",
        };
        return Err(RequestError::WrongState {
            id: rec.id.clone(),
            state: rec.state.to_string(),
            request: request.as_str(),
            applies,
        });
    }
    let path = work.join(&rec.id).join(request.as_str());
    // Words are written whole (renamed into place): the daemon never reads half a reason.
    let written =
        if words.is_empty() { std::fs::write(&path, b"") } else { write_atomic(&path, words.as_bytes()) };
    written.map_err(|error| RequestError::Io { path, error })?;
    Ok(rec)
}

/// Remove the operator's marker `r` from a job folder; true if it was there.
pub fn take(dir: &Path, r: Request) -> bool {
    std::fs::remove_file(dir.join(r.as_str())).is_ok()
}

/// Remove the operator's marker `r` from a job folder; the words it held if it was there.
pub fn take_words(dir: &Path, r: Request) -> Option<String> {
    let path = dir.join(r.as_str());
    let words =
        std::fs::read(&path).map(|b| String::from_utf8_lossy(&b).trim().to_string()).unwrap_or_default();
    std::fs::remove_file(&path).is_ok().then_some(words)
}
