//! `lampshade status`: the daemon's queue and printers, from its socket or status file.

use lampshade::farm::config::Config;
use lampshade::farm::status::read_status;
use std::path::PathBuf;

/// Arguments of `lampshade status`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Print the status document as JSON.
    #[arg(long)]
    pub json: bool,
    /// The daemon's configuration (names the status socket and file).
    #[arg(long, default_value = "/etc/lampshade/lampshade.toml")]
    pub config: PathBuf,
    /// Read this status socket instead of the config's.
    #[arg(long)]
    pub socket: Option<PathBuf>,
    /// Read this status file instead of the config's.
    #[arg(long)]
    pub file: Option<PathBuf>,
}

/// Run `lampshade status`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (socket, file) = if args.socket.is_some() || args.file.is_some() {
        (args.socket, args.file)
    } else {
        let cfg = Config::load(&args.config)?;
        (cfg.status.socket, cfg.status.file)
    };
    let status = read_status(socket.as_deref(), file.as_deref())?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&status)?);
    } else {
        print!("{}", status.render());
    }
    Ok(())
}
