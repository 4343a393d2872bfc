//! Shared by the tests that run `lampshade mock-printer` as its own process.
#![allow(dead_code)] // each test binary uses its own part

pub mod farm;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The binary under test.
pub const BIN: &str = env!("CARGO_BIN_EXE_lampshade");

/// A running `mock-printer`, stopped (SIGTERM) on drop.
pub struct Mock(pub Child);

impl Drop for Mock {
    fn drop(&mut self) {
        let _ =
            nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.0.id() as i32), nix::sys::signal::SIGTERM);
        let _ = self.0.wait();
    }
}

/// Start `lampshade mock-printer --link link extra…` and wait for its link to appear.
pub fn start_mock(link: &Path, extra: &[&str]) -> Mock {
    let child = Command::new(BIN)
        .arg("mock-printer")
        .arg("--link")
        .arg(link)
        .args(extra)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while !link.exists() {
        assert!(t.elapsed() < Duration::from_secs(5), "mock printer did not place its link");
        std::thread::sleep(Duration::from_millis(10));
    }
    Mock(child)
}
