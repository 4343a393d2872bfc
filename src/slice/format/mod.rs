//! Printer file formats.

pub mod goo;
