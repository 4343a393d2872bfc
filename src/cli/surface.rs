//! `lampshade surface`.

/// Arguments of `lampshade surface`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run `lampshade surface`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`lampshade surface` is not implemented yet")
}
