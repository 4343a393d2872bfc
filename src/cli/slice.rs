//! `lampshade slice`.

/// Arguments of `lampshade slice`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade slice`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade slice` is not implemented yet")
}
