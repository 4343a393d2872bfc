//! The printer link: protocol, host side, and a mock printer behind a pseudo-terminal.
//!
//! Owner: printer-link work (issue 4). Knows layers and masks, never meshes.

pub mod job;
