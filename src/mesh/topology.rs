//! Edge topology: boundary loops, manifoldness, orientation checks.
//!
//! Owner: mesh topology work (issue 2).
