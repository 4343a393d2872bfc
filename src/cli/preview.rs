//! `lampshade preview`.

/// Arguments of `lampshade preview`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade preview`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade preview` is not implemented yet")
}
