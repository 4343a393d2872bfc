//! `chitu-serial`: a ChiTu mainboard over its UART, the job file on a USB drive the host provides
//! (mariner's way, `../shared/specs/real-printers.md` §1).

use crate::printer::driver::{DriverError, DriverSpec, ErrorKind, PrinterDriver};

/// The `chitu-serial` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Err(DriverError::new(spec.name, ErrorKind::Connect, "the chitu-serial driver is not built yet"))
}
