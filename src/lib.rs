//! lampshade: a photo and an open lampshade surface become a printed lithophane lampshade.
//!
//! Data flows one way: surface + image → [`litho`] → closed mesh → [`slice`] → layer masks →
//! [`printer`]. [`farm`] orchestrates and is the only part that touches the drop folder.
//!
//! Architecture invariant (checked by `tests/architecture.rs`): a module names only the modules
//! upstream of it. [`mesh`] names none; [`litho`] names `mesh`; [`slice`] names `mesh`, `litho` and
//! [`job`] (the layer types it makes); [`preview`] names `mesh` and `litho`; [`printer`] names `job`
//! and `slice` (it reads `.goo` files) but never `litho`, `mesh` or `farm`; [`job`] names none; only
//! [`farm`] names everything.

pub mod farm;
pub mod job;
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
