//! flexstate: the service and command-line shell around `flexstate-core`.
//!
//! This crate owns I/O and wire formats: configuration parsing (`api`), the command line
//! (`cli`) and reports for people (`report`: SVG plots). The numerics live in
//! `flexstate-core` and never see a file, a socket or a clock.

pub mod api;
pub mod cli;
pub mod grpc;
pub mod report;
