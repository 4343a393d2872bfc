//! `chitu-serial`: a ChiTu mainboard over its UART, the job file on a USB drive the host provides
//! (mariner's way, `../shared/specs/real-printers.md` §1).
//!
//! The job is copied into the directory the board sees as its USB drive, the drive re-attached,
//! the file selected with `M23` and started with `M6030`; from there the board is followed as every
//! ChiTu board is ([`crate::printer::chitu_board`], on the file printers' follower). The board
//! opens `.ctb`, `.cbddlp` or `.photon` only ([`READS`]).

pub mod mock;
pub(crate) mod uart;

pub use crate::printer::chitu_board::READS;
use crate::printer::chitu_board::{error_in, BoardLink, ChituBoard, LinkFault, REPLY_TIMEOUT};
use crate::printer::chitu_status::LayerTable;
use crate::printer::drive;
use crate::printer::driver::{
    DriverError, DriverEvent, DriverKind, DriverSpec, ErrorKind, EventSender, JobFile, PrinterDriver,
};
use crate::printer::follow::Follower;
use crate::printer::link::OpenError;
use std::path::PathBuf;
use std::time::{Duration, SystemTime};
use tokio::time::Instant;
use uart::{Uart, UartError};

/// `M6030` opens the file and homes first: the board answers slowly.
const START_TIMEOUT: Duration = Duration::from_secs(6);
/// How long a board may take to see a file after its drive was re-attached.
const REMOUNT_WAIT: Duration = Duration::from_secs(3);

/// The `chitu-serial` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Ok(Box::new(ChituDriver::new(spec)))
}

/// How long the printer waited for the host, as the host measured it (for the bench).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Timings {
    /// Copying the job into the storage and verifying the copy (size and CRC-32).
    pub copy_and_verify: Option<Duration>,
    /// Re-attaching the drive, `M23` and `M6030`, until the board's `ok` to `M6030`.
    pub select_and_start: Option<Duration>,
    /// From the `ok` to `M6030` until an `M4000` first showed the board reading layer data.
    pub start_to_first_layer: Option<Duration>,
    /// Round trip of every `M4000` poll.
    pub m4000_round_trips: Vec<Duration>,
}

/// The `chitu-serial` driver: the file printers' follower over a ChiTu board on its UART.
pub type ChituDriver = Follower<ChituBoard<UartAndDrive>>;

impl Follower<ChituBoard<UartAndDrive>> {
    /// A driver for `spec` (nothing is opened yet).
    pub fn new(spec: DriverSpec) -> ChituDriver {
        Follower::over(ChituBoard::new(UartAndDrive {
            spec,
            uart: None,
            copy_and_verify: None,
            select_and_start: None,
        }))
    }

    /// What the host measured so far.
    pub fn timings(&self) -> Timings {
        let b = self.transport();
        Timings {
            copy_and_verify: b.link.copy_and_verify,
            select_and_start: b.link.select_and_start,
            start_to_first_layer: b.start_to_first_layer,
            m4000_round_trips: b.m4000_round_trips.clone(),
        }
    }
}

/// A ChiTu board's UART plus the directory it sees as its USB drive: the link under
/// [`ChituDriver`].
pub struct UartAndDrive {
    spec: DriverSpec,
    uart: Option<Uart>,
    copy_and_verify: Option<Duration>,
    select_and_start: Option<Duration>,
}

impl UartAndDrive {
    fn port(&self) -> String {
        self.spec.port.to_string_lossy().into_owned()
    }

    fn err(&self, kind: ErrorKind, e: impl std::fmt::Display) -> DriverError {
        DriverError::new(&self.spec.name, kind, e.to_string())
    }

    fn storage_dir(&self) -> Result<PathBuf, DriverError> {
        self.spec.storage.clone().ok_or_else(|| {
            self.err(ErrorKind::Storage, "no storage directory configured (`storage`, `--storage`): a ChiTu board prints from its USB drive")
        })
    }

    /// A command whose reply must contain `want` and no error; anything else is refused in the
    /// printer's words.
    async fn expect(
        &mut self,
        command: &str,
        want: &str,
        timeout: Duration,
    ) -> Result<Vec<String>, DriverError> {
        let reply = self.command(command, timeout).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        if let Some(e) = error_in(&reply) {
            return Err(self.err(ErrorKind::Refused, format!("`{command}` refused: {e}")));
        }
        if !reply.iter().any(|l| l.contains(want)) {
            return Err(self.err(
                ErrorKind::Refused,
                format!("`{command}`: expected `{want}`, the printer said `{}`", reply.join(" | ")),
            ));
        }
        Ok(reply)
    }

    async fn reattach(&self) -> Result<(), DriverError> {
        if let Some(cmd) = &self.spec.storage_reattach {
            drive::reattach(cmd).await.map_err(|e| self.err(ErrorKind::Storage, e))?;
        }
        Ok(())
    }

    /// Remove the files of ended prints (all ours but `keep`) and re-attach when something went.
    async fn clean_storage(&self, keep: Option<String>, events: &EventSender) -> Result<(), DriverError> {
        let dir = self.storage_dir()?;
        let removed = tokio::task::spawn_blocking(move || drive::remove_ended(&dir, keep.as_deref()))
            .await
            .map_err(|e| self.err(ErrorKind::Storage, e))?
            .map_err(|e| self.err(ErrorKind::Storage, e))?;
        if !removed.is_empty() {
            let _ =
                events.send(DriverEvent::Note(format!("removed ended job files: {}", removed.join(", "))));
            self.reattach().await?;
        }
        Ok(())
    }
}

#[async_trait::async_trait]
impl BoardLink for UartAndDrive {
    fn kind(&self) -> DriverKind {
        DriverKind::ChituSerial
    }

    fn spec(&self) -> &DriverSpec {
        &self.spec
    }

    fn address(&self) -> String {
        self.port()
    }

    fn is_open(&self) -> bool {
        self.uart.is_some()
    }

    /// Open the UART (a port just released by another session may be busy for a moment).
    async fn open(&mut self) -> Result<(), DriverError> {
        let port = self.port();
        let t0 = Instant::now();
        let uart = loop {
            match Uart::open(&port, self.spec.baud) {
                Ok(u) => break u,
                Err(OpenError::Busy { .. }) if t0.elapsed() < Duration::from_secs(5) => {
                    tokio::time::sleep(Duration::from_millis(100)).await
                }
                Err(e) => return Err(self.err(ErrorKind::Connect, e)),
            }
        };
        self.uart = Some(uart);
        Ok(())
    }

    async fn close(&mut self) {
        if let Some(mut u) = self.uart.take() {
            u.close().await;
        }
    }

    async fn command(&mut self, command: &str, timeout: Duration) -> Result<Vec<String>, LinkFault> {
        match self.uart.as_mut() {
            Some(u) => u.command(command, timeout).await.map_err(|e| match e {
                UartError::Closed(why) => LinkFault::Closed(why),
                e @ UartError::Timeout { .. } => LinkFault::Timeout(e.to_string()),
            }),
            None => Err(LinkFault::Closed("not connected".into())),
        }
    }

    fn note_error(&mut self, line: &str) {
        if let Some(u) = self.uart.as_mut() {
            u.note_error(line);
        }
    }

    fn take_unsolicited_error(&mut self) -> Option<String> {
        self.uart.as_mut().and_then(Uart::take_unsolicited_error)
    }

    fn not_a_board(&self, got: &str) -> String {
        format!(
            "{}: no ChiTu firmware version in the reply to M4002 ({got}); is this a ChiTu board's UART at {} baud?",
            self.port(),
            self.spec.baud
        )
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        let dir = self.storage_dir()?;
        let need = std::fs::metadata(&job.path)
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?
            .len();
        tokio::task::spawn_blocking(move || drive::check_usable(&dir, need))
            .await
            .map_err(|e| self.err(ErrorKind::Storage, e))?
            .map_err(|e| self.err(ErrorKind::Storage, e))
    }

    /// Copy the job to the drive, verified, and start it with `M23` / `M6030`.
    async fn put_and_start(
        &mut self,
        job: &JobFile,
        name: &str,
        events: &EventSender,
    ) -> Result<(), DriverError> {
        let dir = self.storage_dir()?;
        self.clean_storage(None, events).await?;
        let (d, src, n) = (dir.clone(), job.path.clone(), name.to_string());
        let t0 = Instant::now();
        let dest = tokio::task::spawn_blocking(move || drive::put(&d, &src, &n))
            .await
            .map_err(|e| self.err(ErrorKind::Storage, e))?
            .map_err(|e| self.err(ErrorKind::Storage, e))?;
        self.copy_and_verify = Some(t0.elapsed());
        let t0 = Instant::now();
        let _ = events.send(DriverEvent::Note(format!(
            "copied {} to {} (size and CRC-32 verified)",
            job.path.display(),
            dest.display()
        )));
        self.reattach().await?;
        let started = async {
            // A re-attached drive takes the board a moment to read again: retry while it says it
            // cannot open the file.
            let t0 = Instant::now();
            loop {
                match self.expect(&format!("M23 /{name}"), "File opened", REPLY_TIMEOUT).await {
                    Err(e) if e.kind == ErrorKind::Refused && t0.elapsed() < REMOUNT_WAIT => {
                        tokio::time::sleep(Duration::from_millis(100)).await
                    }
                    r => break r,
                }
            }?;
            self.expect(&format!("M6030 '{name}'"), "ok", START_TIMEOUT).await
        }
        .await;
        if let Err(e) = started {
            // The job stays on the host; the copy the printer would not take goes.
            let _ = self.clean_storage(None, events).await;
            return Err(e);
        }
        self.select_and_start = Some(t0.elapsed());
        Ok(())
    }

    async fn remove_ended(&mut self, events: &EventSender) -> Result<(), DriverError> {
        self.clean_storage(None, events).await
    }

    fn put_at(&self, name: &str) -> Option<SystemTime> {
        std::fs::metadata(self.spec.storage.as_ref()?.join(name)).ok()?.modified().ok()
    }

    fn stored_table(&self, name: &str) -> Option<LayerTable> {
        LayerTable::open(&self.spec.storage.as_ref()?.join(name)).ok()
    }
}
