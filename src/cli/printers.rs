//! `lampshade printers`.

/// Arguments of `lampshade printers`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade printers`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade printers` is not implemented yet")
}
