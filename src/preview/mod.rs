//! Previews of the lit lampshade and the fidelity score.
//!
//! Owner: preview work (issue 6).
