//! The printer link: protocol, host side, and a mock printer behind a pseudo-terminal.
//!
//! Owner: printer-link work (issue 4). Knows layers and masks, never meshes.
//! The wire protocol is written down in docs/printer-protocol.md.

pub mod gcode;
pub mod host;
pub mod job;
pub mod link;
pub mod mock;
pub mod protocol;
