//! `lampshade print`.

/// Arguments of `lampshade print`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade print`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade print` is not implemented yet")
}
