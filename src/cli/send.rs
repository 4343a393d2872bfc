//! `lampshade send`.

/// Arguments of `lampshade send`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade send`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade send` is not implemented yet")
}
