//! A pseudo-terminal for mock printers: the mock holds the master, the host opens the slave
//! through a symlink, as it would open `/dev/ttyUSB0`.

use std::os::fd::OwnedFd;
use std::path::Path;
use std::path::PathBuf;
use std::time::Duration;

/// Why a mock's pty could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    /// The pty pair could not be made.
    #[error("cannot open a pseudo-terminal: {0}")]
    Pty(String),
    /// The symlink could not be placed.
    #[error("{path}: cannot place the link to the pseudo-terminal: {detail}")]
    Link {
        /// Link path.
        path: PathBuf,
        /// OS detail.
        detail: String,
    },
}

/// The pty pair and the symlink pointing at its slave.
pub(crate) struct Pty {
    /// The master end the mock reads and writes (non-blocking).
    pub master: OwnedFd,
    _slave: OwnedFd,
}

impl Pty {
    /// Make a raw, non-blocking pty pair and point `link` at its slave (replaced atomically).
    pub fn open(link: &Path) -> Result<Pty, PtyError> {
        use nix::sys::termios;
        let r = nix::pty::openpty(None, None).map_err(|e| PtyError::Pty(e.to_string()))?;
        // Raw from the start: no echo, no newline translation, 8-bit clean.
        let mut t = termios::tcgetattr(&r.slave).map_err(|e| PtyError::Pty(e.to_string()))?;
        termios::cfmakeraw(&mut t);
        termios::tcsetattr(&r.slave, termios::SetArg::TCSANOW, &t)
            .map_err(|e| PtyError::Pty(e.to_string()))?;
        let flags = nix::fcntl::fcntl(&r.master, nix::fcntl::FcntlArg::F_GETFL)
            .map_err(|e| PtyError::Pty(e.to_string()))?;
        let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
        nix::fcntl::fcntl(&r.master, nix::fcntl::FcntlArg::F_SETFL(flags))
            .map_err(|e| PtyError::Pty(e.to_string()))?;
        let slave_path = nix::unistd::ttyname(&r.slave).map_err(|e| PtyError::Pty(e.to_string()))?;
        // Replace the link atomically so a reconnecting host never sees it missing.
        let tmp = link.with_extension(format!("tmp{}", std::process::id()));
        let _ = std::fs::remove_file(&tmp);
        let link_err = |e: std::io::Error| PtyError::Link { path: link.to_path_buf(), detail: e.to_string() };
        std::os::unix::fs::symlink(&slave_path, &tmp).map_err(link_err)?;
        std::fs::rename(&tmp, link).map_err(link_err)?;
        Ok(Pty { master: r.master, _slave: r.slave })
    }

    /// Write to the host; with nobody reading, output is lost as on a real UART.
    pub fn write(&self, bytes: &[u8]) {
        // Non-blocking: with nobody reading, output is lost as on a real UART.
        let mut off = 0;
        let mut spins = 0;
        while off < bytes.len() {
            match nix::unistd::write(&self.master, &bytes[off..]) {
                Ok(n) => off += n,
                Err(nix::errno::Errno::EAGAIN) if spins < 20 => {
                    spins += 1;
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(_) => return,
            }
        }
    }
}

/// The thread a mock printer runs on: stopped, and its link removed, when dropped.
pub(crate) struct MockThread {
    link: PathBuf,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MockThread {
    /// Run `body` on a thread called `name` until it returns; it is handed the flag
    /// [`MockThread::stop`] sets and must return soon after. `link` is removed at the stop.
    pub fn spawn(
        name: &str,
        link: &Path,
        body: impl FnOnce(&std::sync::atomic::AtomicBool) + Send + 'static,
    ) -> std::io::Result<MockThread> {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::Builder::new().name(name.into()).spawn(move || body(&flag))?;
        Ok(MockThread { link: link.to_path_buf(), stop, thread: Some(thread) })
    }

    /// The symlink a host opens.
    pub fn link(&self) -> &Path {
        &self.link
    }

    /// True while the thread runs.
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stop the thread, wait for it and remove the link (idempotent).
    pub fn stop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.link);
    }
}

impl Drop for MockThread {
    fn drop(&mut self) {
        self.stop();
    }
}
