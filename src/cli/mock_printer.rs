//! `lampshade mock-printer`.

/// Arguments of `lampshade mock-printer`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade mock-printer`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade mock-printer` is not implemented yet")
}
