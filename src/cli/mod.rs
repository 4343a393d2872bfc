//! Command-line front end: parses arguments and reports errors with anyhow.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

pub mod daemon;
pub mod demo;
pub mod discover;
pub mod generate;
pub mod inspect;
pub mod job;
pub mod mock_printer;
pub mod preview;
pub mod print;
pub mod printers;
pub mod send;
pub mod slice;
pub mod status;
pub mod surface;

/// Top-level command line.
#[derive(Parser, Debug)]
#[command(name = "lampshade", version, about = "Photo + lampshade surface → printed lithophane lampshade")]
pub struct Cli {
    /// The subcommand to run.
    #[command(subcommand)]
    pub command: Command,
}

/// Every subcommand.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// Turn an open lampshade surface and a photo into a closed, printable lithophane (STL).
    Generate(generate::Args),
    /// Make an open surface of revolution to use as a lampshade input.
    Surface(surface::Args),
    /// Render a preview sheet of a generated lampshade, lit from inside, with a fidelity score.
    Preview(preview::Args),
    /// Slice a closed mesh into anti-aliased resin layer masks, in the printer's file format.
    Slice(slice::Args),
    /// List built-in printer profiles and materials.
    Printers(printers::Args),
    /// Show what a printer would see in a job file (any format), checking every layer.
    Inspect(inspect::Args),
    /// Run a mock resin printer behind a pseudo-terminal (sdcp: on a network address).
    MockPrinter(mock_printer::Args),
    /// Print a sliced job on a printer: over a serial line, or (sdcp) over the network.
    Print(print::Args),
    /// Stream a plain G-code file over the Marlin host protocol.
    Send(send::Args),
    /// Find Elegoo SDCP network printers (UDP M99999) and list what answers.
    Discover(discover::Args),
    /// Run the print-farm daemon on a drop folder.
    Daemon(daemon::Args),
    /// Show the daemon's queue and printers.
    Status(status::Args),
    /// Print an interrupted job again from layer 0, or go on with a paused one.
    Retry(job::Args),
    /// Cancel a job: stop its print or take it out of the queue (it goes to failed/).
    Cancel(job::Args),
    /// Pause a job's print after the layer exposing now.
    Pause(job::Args),
    /// Resume a paused print (after a printer error was cleared).
    Resume(job::Args),
    /// Say that a job waiting at a printer with no link (at-printer) printed: the copy is done.
    Printed(job::Args),
    /// Say that a job waiting at a printer with no link failed there (--reason): it goes to failed/.
    Failed(job::Args),
    /// End-to-end demo: temp spool, mock printer, sample pair, printed.
    Demo(demo::Args),
}

/// Parse the command line, run it, and turn an error into a message and a non-zero exit.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    init_tracing();
    let result = match cli.command {
        Command::Generate(a) => generate::run(a),
        Command::Surface(a) => surface::run(a),
        Command::Preview(a) => preview::run(a),
        Command::Slice(a) => slice::run(a),
        Command::Printers(a) => printers::run(a),
        Command::Inspect(a) => inspect::run(a),
        Command::MockPrinter(a) => mock_printer::run(a),
        Command::Print(a) => print::run(a),
        Command::Send(a) => send::run(a),
        Command::Discover(a) => discover::run(a),
        Command::Daemon(a) => daemon::run(a),
        Command::Status(a) => status::run(a),
        Command::Retry(a) => job::run(a, lampshade::farm::operator::Request::Retry),
        Command::Cancel(a) => job::run(a, lampshade::farm::operator::Request::Cancel),
        Command::Pause(a) => job::run(a, lampshade::farm::operator::Request::Pause),
        Command::Resume(a) => job::run(a, lampshade::farm::operator::Request::Resume),
        Command::Printed(a) => job::run(a, lampshade::farm::operator::Request::Printed),
        Command::Failed(a) => job::run(a, lampshade::farm::operator::Request::Failed),
        Command::Demo(a) => demo::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Logs go to stderr through tracing; `RUST_LOG` picks the level (journald adds its own timestamps).
fn init_tracing() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info,rumqttd=off"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}
