//! A serial port driven from tokio: blocking reader and writer threads bridged with channels.
//!
//! Works for anything `serialport` opens (pty, USB CDC, UART). The port is opened in exclusive
//! mode (TIOCEXCL + flock), so a port held by another process is refused at once.

use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;

/// Why a port could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The path does not exist.
    #[error("{port}: no such serial port")]
    Missing {
        /// Port path.
        port: String,
    },
    /// Another process holds the port.
    #[error("{port}: port is in use by another process ({detail})")]
    Busy {
        /// Port path.
        port: String,
        /// OS detail.
        detail: String,
    },
    /// Any other open failure (permissions, not a tty, …).
    #[error("{port}: cannot open serial port: {detail}")]
    Other {
        /// Port path.
        port: String,
        /// OS detail.
        detail: String,
    },
}

/// What the reader thread delivers.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkEvent {
    /// One text line, newline and `\r` stripped.
    Line(String),
    /// The port hung up or failed; no more events follow.
    Closed(String),
}

/// An open serial link.
pub struct SerialLink {
    tx: Option<std::sync::mpsc::Sender<Vec<u8>>>,
    rx: mpsc::UnboundedReceiver<LinkEvent>,
    stop: Arc<AtomicBool>,
    closed: bool,
    threads: Vec<std::thread::JoinHandle<()>>,
}

/// Write all of `buf`; a full output buffer (the port's timeout) just means wait and retry.
fn write_fully(port: &mut serialport::TTYPort, mut buf: &[u8], stop: &AtomicBool) -> std::io::Result<()> {
    while !buf.is_empty() {
        if stop.load(Ordering::Relaxed) {
            return Err(std::io::Error::other("link closed"));
        }
        match port.write(buf) {
            Ok(0) => {
                return Err(std::io::Error::new(std::io::ErrorKind::WriteZero, "port accepted no bytes"))
            }
            Ok(n) => buf = &buf[n..],
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                        | std::io::ErrorKind::WouldBlock
                ) => {}
            Err(e) => return Err(e),
        }
    }
    // No flush: tcdrain would wait for the wire and leave gaps between frames.
    Ok(())
}

/// Open `port` exclusively at `baud` (ignored by ptys) and start the reader and writer threads.
pub fn open(port: &str, baud: u32) -> Result<SerialLink, OpenError> {
    if std::fs::metadata(port).is_err() {
        return Err(OpenError::Missing { port: port.to_string() });
    }
    let p = serialport::new(port, baud)
        .timeout(Duration::from_millis(50))
        .open_native()
        .map_err(|e| classify_open_error(port, e))?;
    let reader = p.try_clone_native().map_err(|e| classify_open_error(port, e))?;
    let mut writer = p;
    let stop = Arc::new(AtomicBool::new(false));
    let (ev_tx, ev_rx) = mpsc::unbounded_channel();
    let (wr_tx, wr_rx) = std::sync::mpsc::channel::<Vec<u8>>();

    let stop_r = stop.clone();
    let ev_tx_r = ev_tx.clone();
    let name = port.to_string();
    let reader = std::thread::Builder::new()
        .name(format!("serial-rx {name}"))
        .spawn(move || read_loop(reader, ev_tx_r, stop_r))
        .map_err(|e| OpenError::Other { port: port.to_string(), detail: e.to_string() })?;
    let stop_w = stop.clone();
    let writer = std::thread::Builder::new()
        .name(format!("serial-tx {name}"))
        .spawn(move || {
            while let Ok(buf) = wr_rx.recv() {
                if let Err(e) = write_fully(&mut writer, &buf, &stop_w) {
                    let _ = ev_tx.send(LinkEvent::Closed(format!("write failed: {e}")));
                    return;
                }
            }
        })
        .map_err(|e| OpenError::Other { port: port.to_string(), detail: e.to_string() })?;
    Ok(SerialLink { tx: Some(wr_tx), rx: ev_rx, stop, closed: false, threads: vec![reader, writer] })
}

fn classify_open_error(port: &str, e: serialport::Error) -> OpenError {
    let detail = e.to_string();
    let lower = detail.to_lowercase();
    let busy = matches!(e.kind, serialport::ErrorKind::NoDevice)
        || lower.contains("busy")
        || lower.contains("would block")
        || lower.contains("temporarily unavailable");
    if matches!(e.kind, serialport::ErrorKind::Io(std::io::ErrorKind::NotFound))
        || lower.contains("no such file")
    {
        OpenError::Missing { port: port.to_string() }
    } else if busy {
        OpenError::Busy { port: port.to_string(), detail }
    } else {
        OpenError::Other { port: port.to_string(), detail }
    }
}

fn read_loop(mut port: serialport::TTYPort, tx: mpsc::UnboundedSender<LinkEvent>, stop: Arc<AtomicBool>) {
    let mut buf = vec![0u8; 4096];
    let mut line = Vec::with_capacity(256);
    while !stop.load(Ordering::Relaxed) {
        match port.read(&mut buf) {
            Ok(0) => {
                let _ = tx.send(LinkEvent::Closed("end of file".into()));
                return;
            }
            Ok(n) => {
                for &b in &buf[..n] {
                    if b == b'\n' {
                        let s = String::from_utf8_lossy(&line).trim_end_matches('\r').to_string();
                        line.clear();
                        if !s.is_empty() && tx.send(LinkEvent::Line(s)).is_err() {
                            return;
                        }
                    } else if line.len() < 4096 {
                        line.push(b);
                    }
                }
            }
            Err(e)
                if e.kind() == std::io::ErrorKind::TimedOut
                    || e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => {
                let _ = tx.send(LinkEvent::Closed(format!("read failed: {e}")));
                return;
            }
        }
    }
}

impl SerialLink {
    /// Queue bytes for the writer thread (never blocks the runtime).
    pub fn send(&mut self, bytes: Vec<u8>) {
        if let Some(tx) = &self.tx {
            if tx.send(bytes).is_err() {
                self.closed = true;
            }
        }
    }

    /// Queue a text line; `\n` is appended.
    pub(crate) fn send_line(&mut self, line: &str) {
        let mut b = Vec::with_capacity(line.len() + 1);
        b.extend_from_slice(line.as_bytes());
        b.push(b'\n');
        self.send(b);
    }

    /// Next event, or `None` after `deadline`.
    pub(crate) async fn recv_until(&mut self, deadline: tokio::time::Instant) -> Option<LinkEvent> {
        if self.closed {
            return Some(LinkEvent::Closed("link closed".into()));
        }
        match tokio::time::timeout_at(deadline, self.rx.recv()).await {
            Ok(Some(ev)) => {
                if matches!(ev, LinkEvent::Closed(_)) {
                    self.closed = true;
                }
                Some(ev)
            }
            Ok(None) => {
                self.closed = true;
                Some(LinkEvent::Closed("link threads ended".into()))
            }
            Err(_) => None,
        }
    }

    /// An event that is already waiting, without waiting.
    pub fn try_recv(&mut self) -> Option<LinkEvent> {
        self.rx.try_recv().ok()
    }

    /// Stop both threads and wait until they have closed the port (so it can be reopened at once).
    /// Idempotent.
    pub async fn close(&mut self) {
        self.tx = None;
        self.stop.store(true, Ordering::Relaxed);
        let threads = std::mem::take(&mut self.threads);
        let _ = tokio::task::spawn_blocking(move || {
            for t in threads {
                let _ = t.join();
            }
        })
        .await;
        self.closed = true;
    }

    /// True once the link reported a failure.
    pub(crate) fn is_closed(&self) -> bool {
        self.closed
    }
}

impl Drop for SerialLink {
    fn drop(&mut self) {
        // Dropping the sender ends the writer; the flag ends the reader within its 50 ms timeout.
        self.tx = None;
        self.stop.store(true, Ordering::Relaxed);
    }
}
