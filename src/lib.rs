//! flexstate: the service and command-line shell around `flexstate-core`.
//!
//! This crate owns I/O and wire formats: configuration parsing (`api`), the command line
//! (`cli`). The numerics live in `flexstate-core` and never see a file, a socket or a clock.

pub mod api;
pub mod cli;
