//! Printer files and layer images.

pub mod goo;
pub mod png;
