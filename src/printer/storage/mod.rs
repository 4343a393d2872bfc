//! `storage`: a printer with no link (Anycubic Photon Mono family, Mars 4 / Saturn 3 without a
//! network, any stick-fed printer).
//!
//! The job file is copied onto the printer's drive (a USB mass-storage gadget's image mount, a
//! stick, a share) under its print's name, verified by size and CRC-32, and the drive re-attached
//! when a command is configured. Nothing more reaches the printer: the operator starts the file at
//! its panel and says how the print went ([`Control::Printed`], or [`Control::Stop`] when it
//! failed). The file on the drive is the only proof a restart has, so it stays until the next print
//! is copied; files the daemon did not write are never touched.

use crate::printer::drive::{self, StorageError};
use crate::printer::driver::{
    check_configured_resolution, check_file_format, CancellationToken, Control, ControlReceiver, DriverError,
    DriverEvent, DriverKind, DriverSpec, ErrorKind, EventSender, JobFile, Outcome, PrinterDriver,
    PrinterInfo, Proof, Start,
};
use crate::printer::job_name;
use std::path::PathBuf;

/// The `storage` driver for `spec` (its `storage` directory is the printer).
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    let Some(dir) = spec.storage.clone() else {
        return Err(DriverError::new(
            &spec.name,
            ErrorKind::Storage,
            "no storage directory configured (`storage`): a printer with no link prints from its drive",
        ));
    };
    Ok(Box::new(StorageDriver { spec, dir }))
}

/// A printer with no link, reached only through the directory it reads job files from.
pub struct StorageDriver {
    spec: DriverSpec,
    dir: PathBuf,
}

impl StorageDriver {
    fn err(&self, kind: ErrorKind, e: impl std::fmt::Display) -> DriverError {
        DriverError::new(&self.spec.name, kind, e.to_string())
    }

    fn info(&self) -> PrinterInfo {
        PrinterInfo {
            model: self.spec.expected_model.clone().unwrap_or_else(|| "printer with no link".into()),
            firmware: String::new(),
            resolution: None,
            detail: format!(
                "no link: job files go to {}, the operator starts each print at the printer",
                self.dir.display()
            ),
        }
    }

    /// Run blocking drive work off the runtime; its failures are storage errors.
    async fn blocking<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> Result<T, StorageError> + Send + 'static,
    ) -> Result<T, DriverError> {
        tokio::task::spawn_blocking(f)
            .await
            .map_err(|e| self.err(ErrorKind::Storage, e))?
            .map_err(|e| self.err(ErrorKind::Storage, e))
    }

    async fn reattach(&self) -> Result<(), DriverError> {
        if let Some(cmd) = &self.spec.storage_reattach {
            drive::reattach(cmd).await.map_err(|e| self.err(ErrorKind::Storage, e))?;
        }
        Ok(())
    }

    /// Whether `name` on the drive is `job` byte for byte (size and CRC-32); false when it is gone.
    async fn holds_copy(&self, job: &JobFile, name: &str) -> Result<bool, DriverError> {
        let (copy, src) = (self.dir.join(name), job.path.clone());
        let want = tokio::task::spawn_blocking(move || drive::size_and_crc(&src))
            .await
            .map_err(|e| self.err(ErrorKind::Job, e))?
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?;
        let got = tokio::task::spawn_blocking(move || drive::size_and_crc(&copy).ok())
            .await
            .map_err(|e| self.err(ErrorKind::Storage, e))?;
        Ok(got == Some(want))
    }

    /// Put `job` on the drive as `name`, verified, then remove the files of ended prints (a full
    /// drive is tried once more after that) and re-attach the drive.
    async fn copy(&self, job: &JobFile, name: &str, events: &EventSender) -> Result<PathBuf, DriverError> {
        let (dir, src, n) = (self.dir.clone(), job.path.clone(), name.to_string());
        let put = move || drive::put(&dir, &src, &n);
        let first =
            tokio::task::spawn_blocking(put.clone()).await.map_err(|e| self.err(ErrorKind::Storage, e))?;
        let dest = match first {
            Err(full @ StorageError::Full { .. }) => {
                // The daemon's own old files may be what fills it.
                let dir = self.dir.clone();
                let removed = self.blocking(move || drive::remove_ended(&dir, None)).await?;
                if removed.is_empty() {
                    return Err(self.err(ErrorKind::Storage, full));
                }
                let _ = events
                    .send(DriverEvent::Note(format!("removed ended job files: {}", removed.join(", "))));
                self.blocking(put).await?
            }
            r => r.map_err(|e| self.err(ErrorKind::Storage, e))?,
        };
        let _ = events.send(DriverEvent::Note(format!(
            "copied {} to {} (size and CRC-32 verified)",
            job.path.display(),
            dest.display()
        )));
        let (dir, keep) = (self.dir.clone(), name.to_string());
        let removed = self.blocking(move || drive::remove_ended(&dir, Some(&keep))).await?;
        if !removed.is_empty() {
            let _ =
                events.send(DriverEvent::Note(format!("removed ended job files: {}", removed.join(", "))));
        }
        self.reattach().await?;
        Ok(dest)
    }

    /// Wait for the operator's word, or let go at shutdown (the file stays on the drive).
    async fn wait(
        &self,
        events: &EventSender,
        control: &mut ControlReceiver,
        shutdown: &CancellationToken,
    ) -> Outcome {
        let mut open = true;
        loop {
            tokio::select! {
                // The operator's word first: a request taken from its marker is never lost to a
                // shutdown arriving at the same moment.
                biased;
                c = control.recv(), if open => match c {
                    Some(Control::Printed) => {
                        let how = "the operator reported that the print came out".to_string();
                        let _ = events.send(DriverEvent::Ended { how });
                        return Outcome::Finished;
                    }
                    Some(Control::Stop) => return Outcome::Stopped { last_finished: None },
                    Some(Control::Pause | Control::Resume) => {
                        let _ = events.send(DriverEvent::Note(
                            "a printer with no link cannot be paused or resumed by the host: use its panel".into(),
                        ));
                    }
                    None => open = false,
                },
                _ = shutdown.cancelled() => return Outcome::Detached { last_finished: None },
            }
        }
    }
}

#[async_trait::async_trait]
impl PrinterDriver for StorageDriver {
    fn name(&self) -> &str {
        &self.spec.name
    }

    fn kind(&self) -> DriverKind {
        DriverKind::Storage
    }

    async fn connect(&mut self) -> Result<PrinterInfo, DriverError> {
        let dir = self.dir.clone();
        self.blocking(move || drive::check_usable(&dir, 0)).await?;
        Ok(self.info())
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        // The printer cannot tell its display: the configured profile's is the check.
        check_configured_resolution(&self.spec, job)?;
        check_file_format(&self.spec, &[], job)?;
        let need = std::fs::metadata(&job.path)
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?
            .len();
        let dir = self.dir.clone();
        self.blocking(move || drive::check_usable(&dir, need)).await
    }

    async fn print(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        mut control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError> {
        let name = job_name::file_name_for(&job.print_id, job.format.format);
        let _ = events.send(DriverEvent::Connected(self.info()));
        let path = match start {
            // After a restart the copy on the drive is the print, if it still is the job.
            Start::Resume { .. } if self.holds_copy(job, &name).await? => {
                let path = self.dir.join(&name);
                let _ = events.send(DriverEvent::Note(format!(
                    "{} is still on the drive, the job byte for byte (size and CRC-32)",
                    path.display()
                )));
                path
            }
            Start::Resume { .. } => {
                let _ = events.send(DriverEvent::Note(format!(
                    "{name} is gone from the drive or differs from the job: copying it again"
                )));
                self.copy(job, &name, &events).await?
            }
            Start::Beginning => self.copy(job, &name, &events).await?,
        };
        let _ = events.send(DriverEvent::AtPrinter { path });
        Ok(self.wait(&events, &mut control, &shutdown).await)
    }

    async fn proof_of(&mut self, print_id: &str, _recorded: Option<u32>) -> Result<Proof, DriverError> {
        let dir = self.dir.clone();
        let names = tokio::task::spawn_blocking(move || {
            let files = std::fs::read_dir(&dir)?
                .filter_map(|e| e.ok())
                .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
                .map(|e| e.file_name().to_string_lossy().into_owned());
            Ok::<Vec<String>, std::io::Error>(files.collect())
        })
        .await
        .map_err(|e| self.err(ErrorKind::Storage, e))?
        // A drive not (yet) mounted is a printer not reached: asked again, not taken as empty.
        .map_err(|e| self.err(ErrorKind::Connect, format!("storage {}: {e}", self.dir.display())))?;
        // The printer says nothing of layers: a file there means the print waits for the operator.
        Ok(if names.iter().any(|n| job_name::is_file_of(print_id, n)) {
            Proof::Holds(None)
        } else {
            Proof::Nothing
        })
    }

    async fn close(&mut self) {}
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::printer::driver::control_channel;
    use crate::slice::format::goo::{GooHeader, GooWriter, LayerDef, RleEncoder};
    use crate::slice::format::Format;
    use std::os::unix::fs::MetadataExt;
    use std::path::Path;

    fn job(dir: &Path) -> JobFile {
        let path = dir.join("job.goo");
        let header = GooHeader {
            printer_name: "stick".into(),
            x_resolution: 16,
            y_resolution: 8,
            ..GooHeader::default()
        };
        let mut w = GooWriter::create(&path, header.clone()).unwrap();
        for k in 0..4u32 {
            let mut e = RleEncoder::new();
            e.run(0, 100 - k);
            e.run(255, 28 + k);
            w.write_layer(&LayerDef { z_mm: 0.05 * (k + 1) as f32, ..LayerDef::default() }, &e.finish())
                .unwrap();
        }
        w.finish(header).unwrap();
        JobFile::open("ring-1.c0", &path).unwrap()
    }

    fn rig() -> (tempfile::TempDir, PathBuf, JobFile, StorageDriver) {
        let t = tempfile::tempdir().unwrap();
        let stick = t.path().join("stick");
        std::fs::create_dir(&stick).unwrap();
        let j = job(t.path());
        let mut spec = DriverSpec::new("photon", DriverKind::Storage, "");
        spec.storage = Some(stick.clone());
        spec.expected_resolution = Some((16, 8));
        let d = StorageDriver { spec, dir: stick.clone() };
        (t, stick, j, d)
    }

    /// Print `j` from `start`, send `word` once the file is placed (`None`: shut down instead);
    /// the outcome and every event.
    async fn run(
        d: &mut StorageDriver,
        j: &JobFile,
        start: Start,
        word: Option<Control>,
    ) -> (Outcome, Vec<DriverEvent>) {
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let (ctl, ctl_rx) = control_channel();
        let stop = CancellationToken::new();
        let print = d.print(j, start, tx, ctl_rx, stop.clone());
        tokio::pin!(print);
        let mut events = Vec::new();
        let outcome = loop {
            tokio::select! {
                o = &mut print => break o.unwrap(),
                Some(e) = rx.recv() => {
                    if matches!(e, DriverEvent::AtPrinter { .. }) {
                        // A pause reaches a printer with no link as a note, and changes nothing.
                        let _ = ctl.send(Control::Pause);
                        match word {
                            Some(c) => { let _ = ctl.send(c); }
                            None => stop.cancel(),
                        }
                    }
                    events.push(e);
                }
            }
        };
        while let Ok(e) = rx.try_recv() {
            events.push(e);
        }
        (outcome, events)
    }

    #[tokio::test]
    async fn the_file_is_placed_verified_and_the_operator_decides_how_it_ended() {
        let (_t, stick, j, mut d) = rig();
        let name = job_name::file_name_for(&j.print_id, Format::Goo);
        std::fs::write(stick.join("user-model.pwmx"), b"not ours").unwrap();
        std::fs::write(stick.join(job_name::file_name_for("old-1.c0", Format::Goo)), b"ended print").unwrap();
        d.check(&j).await.unwrap();
        let (o, events) = run(&mut d, &j, Start::Beginning, Some(Control::Printed)).await;
        assert_eq!(o, Outcome::Finished);
        assert!(events.contains(&DriverEvent::AtPrinter { path: stick.join(&name) }), "{events:?}");
        assert!(events.iter().any(|e| matches!(e, DriverEvent::Ended { .. })), "{events:?}");
        assert_eq!(std::fs::read(stick.join(&name)).unwrap(), std::fs::read(&j.path).unwrap());
        let mut left: Vec<String> = std::fs::read_dir(&stick)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(
            left,
            [name.clone(), "user-model.pwmx".to_string()],
            "the ended print's file went, not the user's"
        );
        let (o, _) = run(&mut d, &j, Start::Beginning, Some(Control::Stop)).await;
        assert_eq!(o, Outcome::Stopped { last_finished: None });
    }

    #[tokio::test]
    async fn after_a_restart_the_file_on_the_drive_is_the_proof_and_is_not_copied_again() {
        let (_t, stick, j, mut d) = rig();
        let name = job_name::file_name_for(&j.print_id, Format::Goo);
        assert_eq!(d.proof_of(&j.print_id, None).await.unwrap(), Proof::Nothing);
        let (o, _) = run(&mut d, &j, Start::Beginning, None).await;
        assert_eq!(o, Outcome::Detached { last_finished: None });
        let placed = std::fs::metadata(stick.join(&name)).unwrap();
        assert_eq!(d.proof_of(&j.print_id, None).await.unwrap(), Proof::Holds(None));
        assert_eq!(d.proof_of("ring-1.c1", None).await.unwrap(), Proof::Nothing, "another copy's print");
        let (o, _) = run(&mut d, &j, Start::Resume { next: 0 }, Some(Control::Printed)).await;
        assert_eq!(o, Outcome::Finished);
        let again = std::fs::metadata(stick.join(&name)).unwrap();
        assert_eq!(
            (again.ino(), again.mtime_nsec()),
            (placed.ino(), placed.mtime_nsec()),
            "not copied again"
        );
        // A copy that differs from the job (or is gone) is put there again.
        std::fs::write(stick.join(&name), b"truncated").unwrap();
        let (o, _) = run(&mut d, &j, Start::Resume { next: 0 }, Some(Control::Printed)).await;
        assert_eq!(o, Outcome::Finished);
        assert_eq!(std::fs::read(stick.join(&name)).unwrap(), std::fs::read(&j.path).unwrap());
        std::fs::remove_file(stick.join(&name)).unwrap();
        let (_, events) = run(&mut d, &j, Start::Resume { next: 0 }, Some(Control::Printed)).await;
        assert!(stick.join(&name).exists(), "{events:?}");
    }

    #[tokio::test]
    async fn a_missing_drive_and_a_job_for_another_display_are_refused_by_name() {
        let (_t, stick, j, mut d) = rig();
        d.spec.expected_resolution = Some((32, 16));
        let e = d.check(&j).await.unwrap_err();
        assert!(e.kind == ErrorKind::Mismatch && e.message.contains("32x16"), "{e}");
        std::fs::remove_dir(&stick).unwrap();
        d.spec.expected_resolution = None;
        let e = d.check(&j).await.unwrap_err();
        assert!(e.kind == ErrorKind::Storage && e.message.contains("does not exist"), "{e}");
        let e = d.proof_of(&j.print_id, None).await.unwrap_err();
        assert_eq!(e.kind, ErrorKind::Connect, "asked again after a restart: {e}");
        assert!(driver(DriverSpec::new("p", DriverKind::Storage, "")).is_err());
    }
}
