//! `lampshade status`: the daemon's queue and printers, from its socket or status file.

use lampshade::farm::config::Config;
use lampshade::farm::queue::SharedQueue;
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
    /// Every host, printer, job and lease of the farm, from the shared queue's database.
    #[arg(long)]
    pub farm: bool,
}

/// Run `lampshade status`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.farm {
        return farm(&args);
    }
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

/// `lampshade status --farm`: the shared queue as the database holds it.
fn farm(args: &Args) -> anyhow::Result<()> {
    let cfg = Config::load(&args.config)?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let board = rt.block_on(async {
        let Some(q) = SharedQueue::open(&cfg.queue).await? else {
            anyhow::bail!("{}: no [queue] url: this host is not part of a farm", args.config.display());
        };
        Ok(q.board().await?)
    })?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&board)?);
    } else {
        print!("{}", board.render());
    }
    Ok(())
}
