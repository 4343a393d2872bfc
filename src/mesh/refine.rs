//! Refinement that stays on the input surface until edges reach a target spacing.
//!
//! Owner: mesh refinement work (issue 2).
