//! `lampshade send`: stream a plain G-code file over the Marlin host protocol.

use anyhow::Context;
use lampshade::printer::gcode::{gcode_commands, send_gcode, SendOptions};
use std::path::PathBuf;
use std::time::Duration;

/// Arguments of `lampshade send`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Serial port of the printer.
    #[arg(long)]
    pub port: String,
    /// The G-code file.
    pub file: PathBuf,
    /// Line rate.
    #[arg(long, default_value_t = 115200)]
    pub baud: u32,
    /// Wait this long for an `ok` before sending the line again, ms.
    #[arg(long, default_value_t = 2000)]
    pub ok_timeout_ms: u64,
}

/// Run `lampshade send`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.file)
        .with_context(|| format!("{}: cannot read", args.file.display()))?;
    let commands = gcode_commands(&text);
    if commands.is_empty() {
        anyhow::bail!("{}: no G-code commands in the file", args.file.display());
    }
    let opts = SendOptions {
        ok_timeout: Duration::from_millis(args.ok_timeout_ms.max(1)),
        ..SendOptions::default()
    };
    let rt = tokio::runtime::Runtime::new()?;
    let total = commands.len();
    let report = rt.block_on(send_gcode(&args.port, args.baud, &commands, &opts, |done, total| {
        if done % 100 == 0 || done == total {
            eprintln!("line {done} of {total}");
        }
    }))?;
    for e in &report.command_errors {
        eprintln!("printer: {e}");
    }
    eprintln!(
        "sent {} of {total} lines in {:.1} s ({} resent on request, {} lost oks recovered, {} busy)",
        report.lines,
        report.elapsed.as_secs_f64(),
        report.resends,
        report.timeouts,
        report.busy
    );
    Ok(())
}
