//! What the farm asks of a printer: print a sliced job from a layer on, reporting each layer, able
//! to stop after the current layer; and say which layer of a job it last finished. The scheduler
//! only knows [`PrinterLink`]; the serial implementation wraps `crate::printer`.

use super::config::PrinterConfig;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// A job as a printer receives it.
#[derive(Clone, Debug, PartialEq)]
pub struct PrintJob {
    /// Id the printer records (job id plus copy), so a restart can ask about exactly this print.
    pub print_id: String,
    /// The sliced file.
    pub goo: PathBuf,
    /// Number of layers.
    pub layers: u32,
}

/// Progress from a printer.
#[derive(Clone, Debug, PartialEq)]
pub enum PrintEvent {
    /// Connected, capabilities known.
    Connected(String),
    /// Layer started exposing.
    LayerStarted(u32),
    /// Layer exposed and lifted.
    LayerFinished(u32),
    /// Something worth logging (resends, slow link, reconnects).
    Note(String),
}

/// How a print ended without an error.
#[derive(Clone, Debug, PartialEq)]
pub enum PrintOutcome {
    /// Every layer finished.
    Finished,
    /// Stopped on request after a layer finished and the plate lifted.
    Stopped {
        /// The last layer finished.
        last_finished: Option<u32>,
    },
    /// The printer lost the job (rebooted): never continue blind.
    Interrupted {
        /// The last layer the printer reported finished.
        last_finished: Option<u32>,
        /// What happened.
        reason: String,
    },
}

/// A printer failure (link lost for good, printer fault that did not clear).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{reason}")]
pub struct PrintFailure {
    /// What went wrong.
    pub reason: String,
    /// The last layer finished before it did.
    pub last_finished: Option<u32>,
}

/// What a printer proves about a print after the daemon restarted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Proof {
    /// It holds the print and says which layer it finished last (`None`: none yet). Going on from
    /// the printer's own record exposes no layer twice.
    Holds(Option<u32>),
    /// It does not hold the print (another job loaded, rebooted since, unknown).
    Nothing,
}

/// One printer, as the farm drives it. Calls block; the scheduler runs them off the async runtime.
pub trait PrinterLink: Send {
    /// Print `job` from layer `from` on. `stop` set means: finish the current layer, lift, return
    /// `Stopped`.
    fn print(
        &mut self,
        job: &PrintJob,
        from: u32,
        events: &mut dyn FnMut(PrintEvent),
        stop: &AtomicBool,
    ) -> Result<PrintOutcome, PrintFailure>;

    /// What the printer itself proves about print `print_id` after a restart.
    fn proof_of(&mut self, print_id: &str) -> Result<Proof, PrintFailure>;
}

/// Makes the link for a configured printer.
pub type LinkFactory = Arc<dyn Fn(&PrinterConfig) -> Box<dyn PrinterLink> + Send + Sync>;
