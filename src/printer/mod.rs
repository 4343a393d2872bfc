//! The printer link: protocol, host side, and a mock printer behind a pseudo-terminal.
//!
//! Owner: printer-link work (issue 4). Knows layers and masks, never meshes.
//! The wire protocol is written down in docs/printer-protocol.md.

pub mod chitu;
pub mod direct;
pub mod driver;
pub mod gcode;
pub mod host;
pub mod job;
pub mod lampshade;
pub mod link;
pub mod marlin;
pub mod mock;
pub mod protocol;
pub mod pty;

use driver::{DriverError, DriverKind, DriverSpec, PrinterDriver};

/// The driver `spec.kind` names, for the printer `spec` describes.
pub fn open_driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    match spec.kind {
        DriverKind::Lampshade => lampshade::driver(spec),
        DriverKind::ChituSerial => chitu::driver(spec),
        DriverKind::Direct => direct::driver(spec),
    }
}
