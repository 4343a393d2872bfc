//! `lampshade demo`.

/// Arguments of `lampshade demo`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade demo`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade demo` is not implemented yet")
}
