//! Shared by the tests that run `lampshade mock-printer` as its own process.
#![allow(dead_code)] // each test binary uses its own part

pub mod cylinder_shell;
pub mod farm;
pub mod pg;
pub mod sdcp;
pub mod solids;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// What a mock's journal must hold after printing the job file at `job` as `name`: every layer once.
pub fn expected_journal(job: &Path, name: &str) -> Vec<lampshade::printer::journal::JournalEntry> {
    let mut r = lampshade::slice::format::open(job).unwrap();
    (0..r.layer_count())
        .map(|i| lampshade::printer::journal::JournalEntry::of_layer(name, &r.layer(i).unwrap()))
        .collect()
}

/// A binary STL of `mesh` (the library's writer: the slicer's reader is what these tests check).
pub fn write_stl(path: &Path, mesh: &lampshade::mesh::TriMesh) {
    lampshade::mesh::io::write_stl(path, mesh).unwrap();
}

/// The binary under test.
pub const BIN: &str = env!("CARGO_BIN_EXE_lampshade");

/// The binary under test as a command, ready for arguments.
pub fn lampshade() -> Command {
    Command::new(BIN)
}

/// Run the binary with `args` and wait for its output.
pub fn run<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> std::process::Output {
    lampshade().args(args).output().expect("run lampshade")
}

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
