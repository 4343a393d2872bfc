//! lampshade: a photo and an open lampshade surface become a printed lithophane lampshade.
//!
//! Data flows one way: surface + image → [`litho`] → closed mesh → [`slice`] → layer masks →
//! [`printer`]. [`farm`] orchestrates and is the only part that touches the drop folder.

pub mod cli;
pub mod farm;
pub mod litho;
pub mod mesh;
pub mod preview;
pub mod printer;
pub mod slice;

// Unit tests use the integration tests' solids fixture; it names the crate `lampshade` as they do.
#[cfg(test)]
extern crate self as lampshade;
#[cfg(test)]
#[path = "../tests/common/solids.rs"]
mod solids;
