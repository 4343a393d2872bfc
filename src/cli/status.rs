//! `lampshade status`.

/// Arguments of `lampshade status`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade status`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade status` is not implemented yet")
}
