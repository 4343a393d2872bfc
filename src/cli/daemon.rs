//! `lampshade daemon`: run the print farm on a drop folder until SIGTERM; SIGHUP reloads the config.

use anyhow::Context;
use lampshade::farm::config::Config;
use lampshade::farm::pipeline::RealPipeline;
use lampshade::farm::printers::real_drivers;
use lampshade::farm::scheduler::{Control, Farm};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Arguments of `lampshade daemon`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The daemon's configuration.
    #[arg(long, default_value = "/etc/lampshade/lampshade.toml")]
    pub config: PathBuf,
}

/// Run `lampshade daemon`.
pub fn run(args: Args) -> anyhow::Result<()> {
    lampshade::farm::descriptors::raise_limit_logged();
    let cfg = Config::load(&args.config)?;
    let pipeline = RealPipeline::new(&cfg).map_err(|e| e.in_config(&args.config))?;
    let drivers = real_drivers(pipeline.profiles().clone());
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let result: anyhow::Result<()> = rt.block_on(async {
        let farm = Farm::new(cfg, Some(args.config.clone()), Arc::new(pipeline), drivers)
            .context("starting the farm")?;
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        spawn_signal_handlers(tx)?;
        farm.run(rx).await.map_err(anyhow::Error::from)
    });
    // Generation/slicing threads still running are abandoned: their jobs' states are on disk and
    // the next start redoes them.
    rt.shutdown_timeout(Duration::from_millis(200));
    result
}

/// SIGHUP → reload; SIGTERM/SIGINT → stop.
pub fn spawn_signal_handlers(tx: tokio::sync::mpsc::UnboundedSender<Control>) -> anyhow::Result<()> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut hup = signal(SignalKind::hangup())?;
    let mut term = signal(SignalKind::terminate())?;
    let mut int = signal(SignalKind::interrupt())?;
    tokio::spawn(async move {
        loop {
            let c = tokio::select! {
                _ = hup.recv() => Control::Reload,
                _ = term.recv() => Control::Stop,
                _ = int.recv() => Control::Stop,
            };
            tracing::info!(?c, "signal");
            if tx.send(c).is_err() {
                break;
            }
        }
    });
    Ok(())
}
