//! Connecting fails clearly and quickly for a missing port, a port held by another process,
//! and a device that does not speak the protocol.

use lampshade::printer::lampshade::mock::{MockOptions, MockPrinter};
use lampshade::printer::lampshade::session::{ConnectOptions, HostError, PrintSession};
use lampshade::printer::link::OpenError;
use std::os::fd::AsFd;
use std::time::{Duration, Instant};

fn connect(port: &str) -> (Result<PrintSession, HostError>, Duration) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let t = Instant::now();
    let r = rt.block_on(PrintSession::connect(port, 115200, ConnectOptions::default()));
    (r, t.elapsed())
}

#[test]
fn a_missing_port_is_a_clear_error_at_once() {
    let (r, took) = connect("/dev/does-not-exist-lampshade");
    let e = r.err().expect("fails");
    assert!(matches!(e, HostError::Open(OpenError::Missing { .. })), "{e}");
    assert!(e.to_string().contains("/dev/does-not-exist-lampshade"), "{e}");
    assert!(took < Duration::from_secs(1));
}

#[test]
fn a_port_held_by_another_process_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let m = MockPrinter::spawn(MockOptions::new(dir.path().join("p0"))).unwrap();
    let port = m.link().to_str().unwrap().to_string();
    let holder = serialport::new(&port, 115200).open_native().expect("first opener gets the port");
    let (r, took) = connect(&port);
    let e = r.err().expect("second opener is refused");
    assert!(matches!(e, HostError::Open(OpenError::Busy { .. })), "{e}");
    assert!(e.to_string().contains("in use"), "{e}");
    assert!(took < Duration::from_secs(1));
    drop(holder);
    // Once released, the port connects.
    let (r, _) = connect(&port);
    assert!(r.is_ok(), "{:?}", r.err());
}

#[test]
fn a_device_that_does_not_speak_the_protocol_is_named_within_seconds() {
    // A pty whose far end chatters like some other device.
    let pty = nix::pty::openpty(None, None).unwrap();
    let mut t = nix::sys::termios::tcgetattr(&pty.slave).unwrap();
    nix::sys::termios::cfmakeraw(&mut t);
    nix::sys::termios::tcsetattr(&pty.slave, nix::sys::termios::SetArg::TCSANOW, &t).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("modem");
    std::os::unix::fs::symlink(nix::unistd::ttyname(&pty.slave).unwrap(), &link).unwrap();
    let master = pty.master;
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let done2 = done.clone();
    let chatter = std::thread::spawn(move || {
        let mut buf = [0u8; 256];
        while !done2.load(std::sync::atomic::Ordering::Relaxed) {
            let mut fds = [nix::poll::PollFd::new(master.as_fd(), nix::poll::PollFlags::POLLIN)];
            if nix::poll::poll(&mut fds, nix::poll::PollTimeout::from(100u16)).unwrap_or(0) > 0
                && nix::unistd::read(&master, &mut buf).is_ok()
            {
                let _ = nix::unistd::write(&master, b"AT OK\r\nNO CARRIER\r\n");
            }
        }
    });
    let (r, took) = connect(link.to_str().unwrap());
    let e = r.err().expect("not a printer");
    let msg = e.to_string();
    assert!(matches!(e, HostError::NoProtocol { .. }), "{msg}");
    assert!(msg.contains("modem") && msg.contains("NO CARRIER"), "{msg}");
    assert!(took < Duration::from_secs(5), "{took:?}");
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    chatter.join().unwrap();
    drop(pty.slave);
}

#[test]
fn a_board_slow_to_answer_its_first_line_is_asked_for_status_correctly() {
    // The board answers the first line 1.5 s late, longer than one handshake attempt waits: the
    // answers to that attempt arrive during the next one. They must not be taken for the answers to
    // the next commands (they were: the status query took a stale `ok` and lost its status line).
    let dir = tempfile::tempdir().unwrap();
    let mut o = MockOptions::new(dir.path().join("p0"));
    o.faults = lampshade::printer::lampshade::mock::Faults::parse("slow-first-s=1.5").unwrap();
    let m = MockPrinter::spawn(o).unwrap();
    let port = m.link().to_str().unwrap().to_string();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut s = PrintSession::connect(&port, 115200, ConnectOptions::default()).await.expect("connects");
        for _ in 0..3 {
            let st = s.status().await.expect("a status line for every status query");
            assert_eq!(st.state, "idle", "{}", st.to_line());
        }
        s.command("M115").await.expect("and the next command gets its own answer");
    });
}
