//! The shared job queue of a farm of several hosts, in PostgreSQL (`[queue] url`).
//!
//! Architecture invariant: the database holds what hosts must agree on (which jobs exist, who holds
//! each under which lease epoch, whether its print began, where its outputs are); each host's spool
//! holds its own work. A host changes a job only through [`SharedQueue`] and only under a lease
//! whose epoch is still the job's: claims and the sweep bump the epoch, so a host that was paused or
//! cut off past its lease is refused on its next write ([`QueueError::Fenced`]) and never starts
//! that print. A job whose print began is never handed to another host by expiry: it becomes
//! `interrupted` until its own host proves the print again or an operator retries it.

pub mod host;
pub mod local;
mod migrate;

use crate::farm::intake::SizeCaps;
use crate::farm::spool::{ClaimedJob, Dropped, JobRecord};
use std::path::Path;

use deadpool_postgres::{Manager, ManagerConfig, Pool, RecyclingMethod, Runtime};
use sha2::{Digest, Sha256};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::Notify;
use tokio_postgres::NoTls;
use tokio_util::sync::CancellationToken;

/// How long a statement, a lock wait, a connect or a wait for a pooled connection may take.
const DB_TIMEOUT: Duration = Duration::from_secs(5);

/// Why the shared queue refused or failed.
#[derive(Debug, thiserror::Error)]
pub enum QueueError {
    /// The URL does not parse.
    #[error("[queue] url: {0}")]
    Url(String),
    /// The database could not be reached at start.
    #[error("queue database {target}: {reason}")]
    Unreachable {
        /// Host, port and database, without credentials.
        target: String,
        /// Why.
        reason: String,
    },
    /// The database holds a newer schema than this binary knows.
    #[error("queue database schema {schema} is at version {found}; this lampshade knows up to {known}: upgrade it")]
    Newer {
        /// The schema.
        schema: String,
        /// Its version.
        found: i32,
        /// Ours.
        known: i32,
    },
    /// The configured URL could not be read (its `url_file` or credential).
    #[error(transparent)]
    Config(#[from] crate::farm::config::ConfigError),
    /// A statement failed (the database went away, a timeout).
    #[error("queue database: {0}")]
    Db(#[from] tokio_postgres::Error),
    /// No connection could be had in time.
    #[error("queue database: {0}")]
    Pool(#[from] deadpool_postgres::PoolError),
    /// The lease this host held was superseded: the write was refused.
    #[error(
        "job {job}: lease epoch {held} is superseded (the job is at epoch {current:?}, host {holder:?}): write of {state:?} refused"
    )]
    Fenced {
        /// The job.
        job: String,
        /// The epoch this host held.
        held: i64,
        /// The job's epoch now (`None`: the job is gone).
        current: Option<i64>,
        /// Who holds it now.
        holder: Option<String>,
        /// The state this host tried to write.
        state: String,
    },
    /// This host holds no lease on the job (lost, ended, or never claimed here): nothing was written.
    #[error("job {job}: this host holds no lease on it: write of {state:?} refused")]
    NotHeld {
        /// The job.
        job: String,
        /// The state this host tried to write.
        state: String,
    },
}

impl QueueError {
    /// Whether the job is not this host's to write (as opposed to the database being away).
    pub fn is_fenced(&self) -> bool {
        matches!(self, QueueError::Fenced { .. } | QueueError::NotHeld { .. })
    }
}

/// A claim on one job: its id and the epoch every write must name.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Lease {
    /// The job.
    pub job: String,
    /// The fencing token.
    pub epoch: i64,
}

/// A job claimed from the queue with its inputs.
#[derive(Debug)]
pub struct Claimed {
    /// The lease.
    pub lease: Lease,
    /// The stem it was dropped under.
    pub stem: String,
    /// Its input files: name and bytes.
    pub files: Vec<(String, Vec<u8>)>,
}

/// What submitting a pair did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Submitted {
    /// A new job with this id.
    New(String),
    /// These inputs are already job `id`, in `state`.
    Known {
        /// The job.
        id: String,
        /// Its state now.
        state: String,
    },
}

/// A working printer of this host (idle, printing or paused), which a claimed job may be for.
#[derive(Clone, Debug)]
pub struct WorkingPrinter {
    /// Its name.
    pub name: String,
    /// Its material.
    pub material: String,
}

/// What the scheduler asks of the queue its jobs come from: the spool's own inbox on one host
/// ([`local::LocalQueue`]), the farm's database on several ([`host::HostQueue`]).
///
/// Architecture invariant: past start the scheduler names no implementation. Whatever a queue
/// tells the outside world (leases, fencing, the farm's board) happens in these calls; the jobs a
/// host holds meanwhile are on its [`crate::farm::book::JobBook`], the same for both.
#[async_trait::async_trait]
pub trait JobQueue: Send + Sync {
    /// Take in drops the watcher found complete; the jobs this host claimed from them at once (one
    /// host claims at intake; a farm submits, deletes the inbox copies once the database has them,
    /// and claims later).
    async fn intake(&self, ready: Vec<Dropped>, caps: &SizeCaps) -> Vec<ClaimedJob>;
    /// Claim up to `want` waiting jobs these working printers fit, held in work/.
    async fn claim(&self, working: &[WorkingPrinter], want: usize) -> Vec<ClaimedJob>;
    /// Wait until a claim may find something new (never, for a queue that claims at intake).
    async fn claimable(&self);
    /// Claimed jobs whose print has not begun: a farm claims no more than its printers can start.
    fn unstarted(&self) -> usize;
    /// Whether `rec`'s print may start on `printer` now; a fenced error means it is another host's.
    async fn start_print(&self, rec: &JobRecord, printer: &str) -> Result<(), QueueError>;
    /// Whether a job found in work/ at start is still this host's (one that is not is removed).
    async fn keep_found(&self, job: &mut ClaimedJob) -> bool;
    /// Take an interrupted job back for the operator's retry here: `Ok(false)` if it is another
    /// host's now.
    async fn retake(&self, job: &ClaimedJob) -> Result<bool, QueueError>;
    /// A job ended in `dir` (done/ or failed/).
    fn finished(&self, rec: &JobRecord, dir: &Path);
    /// Jobs this host held and no longer does, found since the last call.
    fn take_lost(&self) -> Vec<host::Lost>;
    /// Of these interrupted jobs held here, those an operator has since given to another host.
    async fn released(&self, interrupted: &[String]) -> Vec<String>;
}

/// One fenced state write.
#[derive(Clone, Debug, Default)]
pub struct StateWrite {
    /// The state's name (as `JobState::as_str`).
    pub state: String,
    /// Printer it is on.
    pub printer: Option<String>,
    /// Layers once sliced.
    pub layers: Option<u32>,
    /// Last layer finished.
    pub last_layer: Option<u32>,
    /// Copies finished.
    pub copies_done: u32,
    /// Why it failed or was interrupted.
    pub error: Option<String>,
    /// What the outputs are (done/failed): path and size.
    pub outputs: Option<Vec<(String, u64)>>,
    /// Why, briefly (the event's note).
    pub note: String,
}

/// One host as the database sees it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct HostRow {
    /// Name.
    pub host: String,
    /// Its daemon's pid.
    pub pid: i32,
    /// Seconds since it last renewed.
    pub seen_s_ago: f64,
    /// Its printers as it reported them.
    pub printers: serde_json::Value,
}

/// One job as the database sees it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct JobRow {
    /// Id.
    pub id: String,
    /// Stem.
    pub stem: String,
    /// State.
    pub state: String,
    /// Host holding it.
    pub host: Option<String>,
    /// Printer it is on.
    pub printer: Option<String>,
    /// Lease epoch.
    pub epoch: i64,
    /// Seconds left on its lease (negative: expired).
    pub lease_s: Option<f64>,
    /// Whether its print began.
    pub started: bool,
    /// Layers.
    pub layers: Option<i32>,
    /// Last layer finished.
    pub last_layer: Option<i32>,
    /// Why it failed or was interrupted.
    pub error: Option<String>,
    /// Outputs on its host.
    pub outputs: Option<serde_json::Value>,
}

/// Everything `lampshade status --farm` shows.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FarmBoard {
    /// Hosts.
    pub hosts: Vec<HostRow>,
    /// Jobs, oldest first.
    pub jobs: Vec<JobRow>,
    /// Writes the fencing token refused.
    pub refused: i64,
}

impl FarmBoard {
    /// The board as text: one line a host, one a job.
    pub fn render(&self) -> String {
        let mut out = format!("hosts: {}\n", self.hosts.len());
        for h in &self.hosts {
            let names: Vec<&str> = h
                .printers
                .as_array()
                .map(|a| a.iter().filter_map(|p| p["name"].as_str()).collect())
                .unwrap_or_default();
            out += &format!(
                "  {:<16} pid {:<7} seen {:>5.1} s ago  printers: {}\n",
                h.host,
                h.pid,
                h.seen_s_ago,
                names.join(", ")
            );
        }
        out +=
            &format!("jobs: {} (writes refused by the fencing token: {})\n", self.jobs.len(), self.refused);
        for j in &self.jobs {
            let lease = j.lease_s.map_or("-".to_string(), |s| format!("{s:.1} s"));
            let layer = match (j.last_layer, j.layers) {
                (Some(k), Some(n)) => format!("layer {}/{n}", k + 1),
                (None, Some(n)) => format!("{n} layers"),
                _ => String::new(),
            };
            out += &format!(
                "  {:<30} {:<12} {:<14} {:<8} epoch {:<3} lease {:<8} {layer}\n",
                j.id,
                j.state,
                j.host.as_deref().unwrap_or("-"),
                j.printer.as_deref().unwrap_or("-"),
                j.epoch,
                lease
            );
            if let Some(e) = &j.error {
                out += &format!("      {e}\n");
            }
        }
        out
    }
}

/// The farm's shared queue: a connection pool on one schema, as one host.
#[derive(Clone)]
pub struct SharedQueue {
    pool: Pool,
    pg: tokio_postgres::Config,
    schema: String,
    host: String,
    lease: Duration,
}

/// States in which a job is on a host and not yet printing.
const UNSTARTED: &str = "('claimed', 'generating', 'slicing', 'queued')";

/// The intake key of a drop: its stem and every file's name, length and bytes, in name order.
pub(crate) fn intake_key(stem: &str, files: &[(String, Vec<u8>)]) -> String {
    let mut sorted: Vec<&(String, Vec<u8>)> = files.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(&b.0));
    let mut h = Sha256::new();
    h.update(stem.as_bytes());
    for (name, bytes) in sorted {
        h.update([0u8]);
        h.update(name.as_bytes());
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn target_of(pg: &tokio_postgres::Config) -> String {
    let host = pg
        .get_hosts()
        .first()
        .map(|h| match h {
            tokio_postgres::config::Host::Tcp(s) => s.clone(),
            tokio_postgres::config::Host::Unix(p) => p.display().to_string(),
        })
        .unwrap_or_else(|| "localhost".into());
    let port = pg.get_ports().first().copied().unwrap_or(5432);
    format!("{host}:{port}/{}", pg.get_dbname().unwrap_or("?"))
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

impl SharedQueue {
    /// The queue `[queue]` names, connected; `None` when it names none (the host's own spool queue).
    pub async fn open(q: &crate::farm::config::QueueConfig) -> Result<Option<Self>, QueueError> {
        let Some(url) = q.resolved_url()? else { return Ok(None) };
        let lease = Duration::from_secs_f64(q.lease_secs);
        Self::connect(&url, &q.schema, &q.host_name(), lease).await.map(Some)
    }

    /// Connect to `url` as `host` and bring `schema` to this binary's version.
    /// An unreachable database is [`QueueError::Unreachable`], naming it.
    pub async fn connect(url: &str, schema: &str, host: &str, lease: Duration) -> Result<Self, QueueError> {
        let mut pg: tokio_postgres::Config = url.parse().map_err(|e: tokio_postgres::Error| {
            QueueError::Url(format!("{e} (expected postgres://user@host:port/database)"))
        })?;
        let ms = DB_TIMEOUT.as_millis();
        pg.connect_timeout(DB_TIMEOUT)
            .application_name("lampshade")
            .keepalives_idle(Duration::from_secs(10))
            .options(format!("-c search_path={schema} -c statement_timeout={ms} -c lock_timeout={ms}"));
        let target = target_of(&pg);
        let mgr = Manager::from_config(
            pg.clone(),
            NoTls,
            ManagerConfig { recycling_method: RecyclingMethod::Fast },
        );
        let pool = Pool::builder(mgr)
            .max_size(4)
            .runtime(Runtime::Tokio1)
            .wait_timeout(Some(DB_TIMEOUT))
            .create_timeout(Some(DB_TIMEOUT))
            .recycle_timeout(Some(DB_TIMEOUT))
            .build()
            .map_err(|e| QueueError::Url(e.to_string()))?;
        let q = SharedQueue { pool, pg, schema: schema.to_string(), host: host.to_string(), lease };
        let unreachable = |e: &dyn std::fmt::Display| QueueError::Unreachable {
            target: target.clone(),
            reason: e.to_string(),
        };
        let mut c = q.pool.get().await.map_err(|e| unreachable(&e))?;
        migrate::apply(&mut c, schema).await?;
        Ok(q)
    }

    /// This host's name.
    pub fn host(&self) -> &str {
        &self.host
    }

    /// The lease length.
    pub fn lease(&self) -> Duration {
        self.lease
    }

    /// The NOTIFY channel jobs are announced on.
    fn channel(&self) -> String {
        format!("lampshade_{}", self.schema)
    }

    /// Record this host and its printers (also its heartbeat).
    pub async fn register(&self, printers: &[WorkingPrinter]) -> Result<(), QueueError> {
        let list: Vec<serde_json::Value> =
            printers.iter().map(|p| serde_json::json!({"name": p.name, "material": p.material})).collect();
        let c = self.pool.get().await?;
        c.execute(
            "INSERT INTO hosts (host, pid, printers) VALUES ($1, $2, $3::text::jsonb)
             ON CONFLICT (host) DO UPDATE SET pid = $2, seen_at = now(),
                 printers = CASE WHEN $3 = '[]' THEN hosts.printers ELSE $3::text::jsonb END",
            &[&self.host, &(std::process::id() as i32), &serde_json::Value::from(list).to_string()],
        )
        .await?;
        Ok(())
    }

    /// Put a drop's inputs in the queue, once: the same stem and bytes again (dropped twice, or seen
    /// by two hosts) answer [`Submitted::Known`].
    pub async fn submit(
        &self,
        stem: &str,
        files: &[(String, Vec<u8>)],
        want_printer: Option<&str>,
        want_material: Option<&str>,
    ) -> Result<Submitted, QueueError> {
        let key = intake_key(stem, files);
        let id = format!("{}-{}", crate::farm::spool::id_safe(stem), &key[..12]);
        let mut c = self.pool.get().await?;
        let tx = c.transaction().await?;
        let n = tx
            .execute(
                "INSERT INTO jobs (id, intake_key, stem, state, want_printer, want_material, submitted_by)
                 VALUES ($1, $2, $3, 'waiting', $4, $5, $6) ON CONFLICT DO NOTHING",
                &[&id, &key, &stem, &want_printer, &want_material, &self.host],
            )
            .await?;
        if n == 0 {
            tx.rollback().await?;
            let row = c.query_one("SELECT id, state FROM jobs WHERE intake_key = $1", &[&key]).await?;
            return Ok(Submitted::Known { id: row.get(0), state: row.get(1) });
        }
        for (name, bytes) in files {
            tx.execute("INSERT INTO inputs (job_id, name, bytes) VALUES ($1, $2, $3)", &[&id, name, bytes])
                .await?;
        }
        tx.execute(
            "INSERT INTO events (job_id, host, epoch, state, note) VALUES ($1, $2, 0, 'waiting', 'submitted')",
            &[&id, &self.host],
        )
        .await?;
        tx.execute("SELECT pg_notify($1, $2)", &[&self.channel(), &id]).await?;
        tx.commit().await?;
        Ok(Submitted::New(id))
    }

    /// Claim the oldest job one of `idle` (this host's working printers) fits: one waiting, or
    /// unstarted on a host whose lease ran out. Skips rows another host is claiming at this instant (`FOR UPDATE SKIP LOCKED`).
    pub async fn claim(&self, idle: &[WorkingPrinter]) -> Result<Option<Claimed>, QueueError> {
        if idle.is_empty() {
            return Ok(None);
        }
        let names: Vec<String> = idle.iter().map(|p| p.name.to_lowercase()).collect();
        let materials: Vec<String> = idle.iter().map(|p| p.material.to_lowercase()).collect();
        let mut c = self.pool.get().await?;
        let tx = c.transaction().await?;
        let sql = format!(
            "WITH pick AS (
                 SELECT id FROM jobs
                 WHERE (state = 'waiting' OR (state IN {UNSTARTED} AND NOT started AND lease_until < now()))
                   AND (want_material IS NULL OR lower(want_material) = ANY($2))
                   AND (want_printer IS NULL OR lower(want_printer) = ANY($3))
                 ORDER BY created_at, id
                 LIMIT 1 FOR UPDATE SKIP LOCKED)
             UPDATE jobs j SET state = 'claimed', host = $1, printer = NULL, epoch = j.epoch + 1,
                 lease_until = now() + $4 * interval '1 second', updated_at = now()
             FROM pick WHERE j.id = pick.id
             RETURNING j.id, j.stem, j.epoch"
        );
        let Some(row) = tx.query_opt(&sql, &[&self.host, &materials, &names, &secs(self.lease)]).await?
        else {
            tx.commit().await?;
            return Ok(None);
        };
        let lease = Lease { job: row.get(0), epoch: row.get(2) };
        let stem: String = row.get(1);
        tx.execute(
            "INSERT INTO events (job_id, host, epoch, state, note) VALUES ($1, $2, $3, 'claimed', '')",
            &[&lease.job, &self.host, &lease.epoch],
        )
        .await?;
        let files = tx
            .query("SELECT name, bytes FROM inputs WHERE job_id = $1 ORDER BY name", &[&lease.job])
            .await?
            .into_iter()
            .map(|r| (r.get(0), r.get(1)))
            .collect();
        tx.commit().await?;
        Ok(Some(Claimed { lease, stem, files }))
    }

    /// Renew the leases this host holds; answers the ones still its own (the rest are lost).
    pub async fn renew(&self, held: &[Lease]) -> Result<Vec<Lease>, QueueError> {
        let c = self.pool.get().await?;
        c.execute(
            "UPDATE hosts SET seen_at = now(), pid = $2 WHERE host = $1",
            &[&self.host, &(std::process::id() as i32)],
        )
        .await?;
        if held.is_empty() {
            return Ok(Vec::new());
        }
        let ids: Vec<&str> = held.iter().map(|l| l.job.as_str()).collect();
        let epochs: Vec<i64> = held.iter().map(|l| l.epoch).collect();
        let rows = c
            .query(
                "UPDATE jobs j SET lease_until = now() + $4 * interval '1 second'
                 FROM unnest($2::text[], $3::bigint[]) AS l(id, epoch)
                 WHERE j.id = l.id AND j.epoch = l.epoch AND j.host = $1
                   AND j.state NOT IN ('waiting', 'done', 'failed', 'interrupted')
                 RETURNING j.id, j.epoch",
                &[&self.host, &ids, &epochs, &secs(self.lease)],
            )
            .await?;
        let kept: Vec<Lease> = rows.into_iter().map(|r| Lease { job: r.get(0), epoch: r.get(1) }).collect();
        // A renewal the fencing token refused is recorded like any refused write.
        let lost: Vec<&Lease> = held.iter().filter(|l| !kept.contains(l)).collect();
        if !lost.is_empty() {
            let ids: Vec<&str> = lost.iter().map(|l| l.job.as_str()).collect();
            let epochs: Vec<i64> = lost.iter().map(|l| l.epoch).collect();
            c.execute(
                "INSERT INTO refused (job_id, host, held_epoch, current_epoch, current_host, state)
                 SELECT l.id, $1, l.epoch, j.epoch, j.host, 'renew'
                 FROM unnest($2::text[], $3::bigint[]) AS l(id, epoch) LEFT JOIN jobs j ON j.id = l.id",
                &[&self.host, &ids, &epochs],
            )
            .await?;
        }
        Ok(kept)
    }

    /// Write a job's state under `lease`; refused ([`QueueError::Fenced`], and recorded) when the
    /// job's epoch moved on. `done` and `failed` end the lease.
    pub async fn write(&self, lease: &Lease, w: &StateWrite) -> Result<(), QueueError> {
        let outputs = w.outputs.as_ref().map(|o| {
            serde_json::Value::from(
                o.iter().map(|(p, n)| serde_json::json!({"path": p, "bytes": n})).collect::<Vec<_>>(),
            )
            .to_string()
        });
        let layers = w.layers.map(|n| n as i32);
        let last = w.last_layer.map(|n| n as i32);
        let copies = w.copies_done as i32;
        let mut c = self.pool.get().await?;
        let tx = c.transaction().await?;
        let before = tx
            .query_opt(
                "WITH old AS (
                     SELECT id, state FROM jobs
                     WHERE id = $1 AND epoch = $2 AND host = $11
                       AND state NOT IN ('waiting', 'done', 'failed', 'interrupted')
                     FOR UPDATE)
                 UPDATE jobs SET state = $3, printer = COALESCE($4, printer), layers = COALESCE($5, layers),
                     last_layer = $6, copies_done = $7, error = $8, outputs = COALESCE($9::text::jsonb, outputs),
                     started = started OR $3 IN ('printing', 'paused', 'at-printer'),
                     lease_until = CASE WHEN $3 IN ('done', 'failed') THEN NULL
                                        ELSE now() + $10 * interval '1 second' END,
                     updated_at = now()
                 FROM old WHERE jobs.id = old.id
                 RETURNING old.state",
                &[
                    &lease.job,
                    &lease.epoch,
                    &w.state,
                    &w.printer,
                    &layers,
                    &last,
                    &copies,
                    &w.error,
                    &outputs,
                    &secs(self.lease),
                    &self.host,
                ],
            )
            .await?;
        let Some(before) = before else {
            let now = tx.query_opt("SELECT epoch, host FROM jobs WHERE id = $1", &[&lease.job]).await?;
            let (current, holder) = match &now {
                Some(r) => (Some(r.get::<_, i64>(0)), r.get::<_, Option<String>>(1)),
                None => (None, None),
            };
            tx.execute(
                "INSERT INTO refused (job_id, host, held_epoch, current_epoch, current_host, state)
                 VALUES ($1, $2, $3, $4, $5, $6)",
                &[&lease.job, &self.host, &lease.epoch, &current, &holder, &w.state],
            )
            .await?;
            tx.commit().await?;
            return Err(QueueError::Fenced {
                job: lease.job.clone(),
                held: lease.epoch,
                current,
                holder,
                state: w.state.clone(),
            });
        };
        // The journal keeps changes of state, not every layer.
        if before.get::<_, &str>(0) != w.state {
            tx.execute(
                "INSERT INTO events (job_id, host, epoch, state, note) VALUES ($1, $2, $3, $4, $5)",
                &[&lease.job, &self.host, &lease.epoch, &w.state, &w.note],
            )
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// Interrupt every started job whose host stopped renewing (its printer is on that host): the
    /// epoch moves on, so that host must prove the print again through [`SharedQueue::reacquire`].
    pub async fn sweep(&self) -> Result<Vec<String>, QueueError> {
        let c = self.pool.get().await?;
        let rows = c
            .query(
                "WITH gone AS (
                     UPDATE jobs SET state = 'interrupted', epoch = epoch + 1, updated_at = now(),
                         error = 'host ' || host || ' stopped renewing its lease during the print'
                     WHERE started AND state IN ('printing', 'paused', 'at-printer') AND lease_until < now()
                     RETURNING id, host, epoch)
                 INSERT INTO events (job_id, host, epoch, state, note)
                 SELECT id, $1, epoch, 'interrupted', 'lease of ' || host || ' expired mid-print' FROM gone
                 RETURNING job_id",
                &[&self.host],
            )
            .await?;
        Ok(rows.into_iter().map(|r| r.get(0)).collect())
    }

    /// Take back a started job this host's printer holds after its lease lapsed (or the sweep
    /// interrupted it), as `state` (`queued`: an operator's retry here, from layer 0); `None` when an
    /// operator retried it elsewhere or it ended.
    pub async fn reacquire(&self, job: &str, state: &str) -> Result<Option<Lease>, QueueError> {
        let c = self.pool.get().await?;
        let row = c
            .query_opt(
                "UPDATE jobs SET epoch = epoch + 1, state = $3, error = NULL, updated_at = now(),
                     started = $3 IN ('printing', 'paused', 'at-printer', 'interrupted'),
                     lease_until = now() + $4 * interval '1 second'
                 WHERE id = $1 AND host = $2 AND started AND state IN ('printing', 'paused', 'at-printer', 'interrupted')
                 RETURNING epoch",
                &[&job, &self.host, &state, &secs(self.lease)],
            )
            .await?;
        let Some(row) = row else { return Ok(None) };
        let lease = Lease { job: job.to_string(), epoch: row.get(0) };
        c.execute(
            "INSERT INTO events (job_id, host, epoch, state, note) VALUES ($1, $2, $3, $4, 'printer proved the print; lease taken back')",
            &[&lease.job, &self.host, &lease.epoch, &state],
        )
        .await?;
        Ok(Some(lease))
    }

    /// An operator's retry of an interrupted job on any host: it waits again, from layer 0.
    pub async fn retry(&self, job: &str) -> Result<bool, QueueError> {
        let c = self.pool.get().await?;
        let n = c
            .execute(
                "UPDATE jobs SET state = 'waiting', host = NULL, printer = NULL, epoch = epoch + 1,
                     started = false, last_layer = NULL, error = NULL, lease_until = NULL, updated_at = now()
                 WHERE id = $1 AND state = 'interrupted'",
                &[&job],
            )
            .await?;
        if n == 1 {
            c.execute("SELECT pg_notify($1, $2)", &[&self.channel(), &job]).await?;
        }
        Ok(n == 1)
    }

    /// Of `jobs` (interrupted here), those that are no longer this host's: retried by an operator
    /// (which clears the host) and waiting, or taken by another host since. A job the database
    /// still gives this host stays, whatever state it shows: the host's own write of `interrupted`
    /// may not have reached it yet.
    pub async fn released(&self, jobs: &[String]) -> Result<Vec<String>, QueueError> {
        if jobs.is_empty() {
            return Ok(Vec::new());
        }
        let c = self.pool.get().await?;
        let rows = c
            .query(
                "SELECT q.id FROM unnest($1::text[]) AS q(id) LEFT JOIN jobs j ON j.id = q.id
                 WHERE j.id IS NULL OR j.host IS DISTINCT FROM $2",
                &[&jobs, &self.host],
            )
            .await?;
        Ok(rows.iter().map(|r| r.get(0)).collect())
    }

    /// Hosts, jobs and leases, as `lampshade status --farm` shows them.
    pub async fn board(&self) -> Result<FarmBoard, QueueError> {
        let c = self.pool.get().await?;
        let hosts = c
            .query(
                "SELECT host, pid, extract(epoch FROM now() - seen_at)::float8, printers::text FROM hosts ORDER BY host",
                &[],
            )
            .await?
            .into_iter()
            .map(|r| HostRow {
                host: r.get(0),
                pid: r.get(1),
                seen_s_ago: r.get(2),
                printers: serde_json::from_str(r.get::<_, &str>(3)).unwrap_or_default(),
            })
            .collect();
        let jobs = c
            .query(
                "SELECT id, stem, state, host, printer, epoch, extract(epoch FROM lease_until - now())::float8,
                        started, layers, last_layer, error, outputs::text
                 FROM jobs ORDER BY created_at, id",
                &[],
            )
            .await?
            .into_iter()
            .map(|r| JobRow {
                id: r.get(0),
                stem: r.get(1),
                state: r.get(2),
                host: r.get(3),
                printer: r.get(4),
                epoch: r.get(5),
                lease_s: r.get(6),
                started: r.get(7),
                layers: r.get(8),
                last_layer: r.get(9),
                error: r.get(10),
                outputs: r.get::<_, Option<&str>>(11).and_then(|s| serde_json::from_str(s).ok()),
            })
            .collect();
        let refused = c.query_one("SELECT count(*) FROM refused", &[]).await?.get(0);
        Ok(FarmBoard { hosts, jobs, refused })
    }

    /// Listen for announced jobs and wake `wake` on each, reconnecting (every second) while the
    /// database is away, until `stop`.
    pub fn listen(&self, wake: Arc<Notify>, stop: CancellationToken) -> tokio::task::JoinHandle<()> {
        use futures_util::StreamExt;
        let pg = self.pg.clone();
        let channel = self.channel();
        tokio::spawn(async move {
            while !stop.is_cancelled() {
                if let Ok((client, mut conn)) = pg.connect(NoTls).await {
                    let mut messages = futures_util::stream::poll_fn(move |cx| conn.poll_message(cx));
                    let sql = format!("LISTEN {channel}");
                    let listen = client.batch_execute(&sql);
                    // The connection must be driven while LISTEN runs.
                    let mut listen = std::pin::pin!(listen);
                    let listening = loop {
                        tokio::select! {
                            r = &mut listen => break r.is_ok(),
                            m = messages.next() => if m.is_none_or(|m| m.is_err()) { break false },
                        }
                    };
                    if listening {
                        // A reconnect may have missed announcements: look once.
                        wake.notify_one();
                        loop {
                            tokio::select! {
                                m = messages.next() => match m {
                                    Some(Ok(tokio_postgres::AsyncMessage::Notification(_))) => wake.notify_one(),
                                    Some(Ok(_)) => {}
                                    _ => break,
                                },
                                _ = stop.cancelled() => return,
                            }
                        }
                    }
                }
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                    _ = stop.cancelled() => return,
                }
            }
        })
    }
}
