//! `lampshade retry|cancel|pause|resume|printed|failed ID`: an operator's request for one job.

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
    /// (retry) An interrupted job of the farm's shared queue: it waits again for any host, from layer 0.
    #[arg(long)]
    pub farm: bool,
    /// (failed) What went wrong at the printer, in your words: the job's recorded error.
    #[arg(long)]
    pub reason: Option<String>,
}

/// Record `request` for the job; the daemon acts on it within a second while it prints, else at its
/// next scan.
pub fn run(args: Args, request: Request) -> anyhow::Result<()> {
    let cfg = Config::load(&args.config)?;
    if args.farm {
        anyhow::ensure!(request == Request::Retry, "--farm goes with retry only");
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let retried = rt.block_on(async {
            let Some(q) = lampshade::farm::queue::SharedQueue::open(&cfg.queue).await? else {
                anyhow::bail!("{}: no [queue] url: this host is not part of a farm", args.config.display());
            };
            Ok(q.retry(&args.id).await?)
        })?;
        anyhow::ensure!(retried, "{}: no interrupted job of that id in the farm's queue", args.id);
        println!(
            "{}: retry requested on the farm's queue; the first host with a printer it fits prints it",
            args.id
        );
        return Ok(());
    }
    anyhow::ensure!(args.reason.is_none() || request == Request::Failed, "--reason goes with failed only");
    let words = args.reason.as_deref().unwrap_or("");
    let rec = operator::request_with(&cfg.spool.root, &args.id, request, words)?;
    println!("{}: {} requested (job was {})", rec.id, request.as_str(), rec.state);
    Ok(())
}
