//! `lampshade daemon`.

/// Arguments of `lampshade daemon`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade daemon`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade daemon` is not implemented yet")
}
