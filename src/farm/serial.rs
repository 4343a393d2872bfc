//! [`PrinterLink`] over a serial line, through `crate::printer`'s host.

use super::config::PrinterConfig;
use super::printers::{LinkFactory, PrintEvent, PrintFailure, PrintJob, PrintOutcome, PrinterLink};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// A printer on a serial port.
#[derive(Debug)]
pub struct SerialPrinterLink {
    /// The printer's config.
    pub printer: PrinterConfig,
}

impl PrinterLink for SerialPrinterLink {
    fn print(
        &mut self,
        job: &PrintJob,
        from: u32,
        _events: &mut dyn FnMut(PrintEvent),
        _stop: &AtomicBool,
    ) -> Result<PrintOutcome, PrintFailure> {
        let _ = (job, from);
        Err(PrintFailure {
            reason: format!(
                "{}: the serial printer host is not wired into this build yet",
                self.printer.port.display()
            ),
            last_finished: None,
        })
    }

    fn last_finished_layer(&mut self, _print_id: &str) -> Result<Option<u32>, PrintFailure> {
        Ok(None)
    }
}

/// Links for configured printers over their serial ports.
pub fn serial_links() -> LinkFactory {
    Arc::new(|p: &PrinterConfig| Box::new(SerialPrinterLink { printer: p.clone() }) as Box<dyn PrinterLink>)
}
