//! `lampshade retry|cancel|pause|resume ID`: an operator's request for one job.

use lampshade::farm::config::Config;
use lampshade::farm::operator::{self, Request};
use std::path::PathBuf;

/// Arguments shared by the job requests.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The job id as `lampshade status` shows it (a unique prefix is enough).
    pub id: String,
    /// The daemon's configuration (names the spool).
    #[arg(long, default_value = "/etc/lampshade/lampshade.toml")]
    pub config: PathBuf,
}

/// Record `request` for the job; the daemon acts on it within a second while it prints, else at its
/// next scan.
pub fn run(args: Args, request: Request) -> anyhow::Result<()> {
    let cfg = Config::load(&args.config)?;
    let rec = operator::request(&cfg.spool.root, &args.id, request)?;
    let state = format!("{:?}", rec.state).to_lowercase();
    println!("{}: {} requested (job was {state})", rec.id, request.as_str());
    Ok(())
}
