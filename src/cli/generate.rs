//! `lampshade generate`.

/// Arguments of `lampshade generate`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade generate`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade generate` is not implemented yet")
}
