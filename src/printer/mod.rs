//! The printers: one driver interface ([`driver`]) and a folder per back end, each with its mock
//! beside it — [`lampshade`] (the project's framed protocol, docs/printer-protocol.md),
//! [`chitu`] (ChiTu boards: UART + USB storage; what every ChiTu board speaks is
//! [`chitu_board`] and [`chitu_status`]; the board both ChiTu mocks simulate is [`chitu_board_mock`]),
//! [`chitu_network`] (networked ChiTu boards: UDP),
//! [`direct`] (framebuffer + G-code board), [`sdcp`] (Elegoo network printers: WebSocket + HTTP
//! upload), [`prusalink`] (Prusa SL1/SL1S: PrusaLink's HTTP API) and [`storage`] (printers with no
//! link: the file on their drive, the operator's word); [`drive`] is the drive the file printers
//! without an upload share, [`ends`] judges how a print on a file printer ended, [`follow`] is the
//! one follow loop every file printer runs over its own transport.
//!
//! Architecture invariant: this module knows job files, layers and masks, never meshes, and never
//! the drop folder; `crate::farm` drives it only through [`driver::PrinterDriver`].

pub mod chitu;
pub mod chitu_board;
pub mod chitu_board_mock;
pub mod chitu_network;
pub mod chitu_status;
pub mod direct;
pub mod drive;
pub mod driver;
pub mod ends;
pub mod faults;
pub mod follow;
pub mod gcode;
pub mod job_name;
pub mod journal;
pub mod lampshade;
pub mod link;
pub(crate) mod marlin;
pub mod prusalink;
pub mod pty;
pub mod sdcp;
pub mod storage;

use driver::{DriverError, DriverKind, DriverSpec, PrinterDriver};

/// The driver `spec.kind` names, for the printer `spec` describes.
pub fn open_driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    match spec.kind {
        DriverKind::Lampshade => lampshade::driver(spec),
        DriverKind::ChituSerial => chitu::driver(spec),
        DriverKind::ChituNetwork => chitu_network::driver(spec),
        DriverKind::Direct => direct::driver(spec),
        DriverKind::Sdcp => sdcp::driver(spec),
        DriverKind::Storage => storage::driver(spec),
        DriverKind::Prusalink => prusalink::driver(spec),
    }
}
