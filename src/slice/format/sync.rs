//! Syncing a job file being written to disk as it grows.

use std::fs::File;

/// Bytes written between background syncs.
pub(crate) const SYNC_EVERY: u64 = 64 << 20;

/// Flushes a file being written to the disk on its own thread, so the final sync finds little left.
///
/// A 300 MB job synced only at the end waits for all of it (0.3 s and more on a slow card); synced
/// as it goes, the writer never waits for the disk: a request while one runs is skipped.
pub(crate) struct BackgroundSync {
    wake: Option<std::sync::mpsc::SyncSender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl BackgroundSync {
    /// Start syncing `file` (a clone of its handle) on a thread; `None` if that cannot be done.
    pub(crate) fn start(file: &File) -> Option<BackgroundSync> {
        let file = file.try_clone().ok()?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<()>(1);
        let thread = std::thread::Builder::new()
            .name("job-sync".into())
            .spawn(move || {
                // Errors surface at the final sync, which the writer checks.
                while rx.recv().is_ok() {
                    let _ = file.sync_data();
                }
            })
            .ok()?;
        Some(BackgroundSync { wake: Some(tx), thread: Some(thread) })
    }

    /// Ask for a sync; skipped while one runs.
    pub(crate) fn request(&self) {
        if let Some(tx) = &self.wake {
            let _ = tx.try_send(());
        }
    }

    /// Stop the thread after the sync in progress.
    pub(crate) fn stop(&mut self) {
        self.wake = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for BackgroundSync {
    fn drop(&mut self) {
        self.stop();
    }
}
