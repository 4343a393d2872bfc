//! `direct`: the host is the controller (NanoDLP, Odyssey): masks on a Linux framebuffer, Z and
//! light by G-code to a Marlin / Klipper board (`../shared/specs/real-printers.md` §2).

use crate::printer::driver::{DriverError, DriverSpec, ErrorKind, PrinterDriver};

/// The `direct` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Err(DriverError::new(spec.name, ErrorKind::Connect, "the direct driver is not built yet"))
}
