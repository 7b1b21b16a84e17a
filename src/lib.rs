//! flexstate: the service and command-line shell around `flexstate-core`.
//!
//! This crate owns I/O and wire formats: `config` (the robot, bank, scenario and placement
//! file formats, and the reports built from them), the command line (`cli`), reports for
//! people (`report`: SVG plots), and the service: `app` (both listeners, one shutdown),
//! `grpc` (the run stream), `rest` (configuration and history), `service` (the run machine
//! and lifecycle), `store` (SQLite), `error` and `metrics`. The numerics live in
//! `flexstate-core` and never see a file, a socket or a clock.

pub mod app;
pub mod auth;
pub mod cli;
pub mod client;
pub mod config;
pub mod demo;
pub mod dn;
pub mod error;
mod fuzz;
pub mod grpc;
pub mod listen;
pub mod loadgen;
pub mod metrics;
pub mod report;
pub mod rest;
pub mod service;
pub mod settings;
pub mod shards;
pub mod store;
pub mod tls;
pub mod web;
