//! The print-farm daemon: watcher, spool, scheduler, status, systemd integration.
//!
//! Owner: farm work (issue 5). The only part of the crate that touches the drop folder.

pub(crate) mod book;
pub mod config;
pub mod descriptors;
pub mod http;
pub mod intake;
pub mod metrics;
pub mod operator;
pub mod pipeline;
pub mod printers;
pub mod queue;
pub mod scheduler;
pub mod spool;
pub mod status;
pub mod systemd;
pub mod watch;
