//! The command line: `flexstate model <robot.toml|json> [--json] [--sample-rate-hz R]`.
//!
//! Parses arguments (clap), reads the file, calls the core and prints either a readable
//! table or the JSON report of `api::model`. Later issues add `serve`, `demo`, `placement`,
//! `simulate` and `design` here.

use std::fmt::Write as _;
use std::path::PathBuf;

use clap::{Parser, Subcommand};
use thiserror::Error;

use flexstate_core::model::{ModalModel, Robot};

use crate::api::{self, ConfigError, Format, ModelReport};

/// flexstate: flexible-state estimation, payload identification and vibration-damping
/// control for lightweight flexible robots.
#[derive(Debug, Parser)]
#[command(name = "flexstate", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Build the low-order model of a robot and print its modes (and, with --json, its
    /// state space and sensor outputs).
    Model {
        /// Robot description, TOML or JSON (by extension).
        robot: PathBuf,
        /// Print the full JSON report instead of a table.
        #[arg(long)]
        json: bool,
        /// Also discretise with a zero-order hold at this rate (Hz).
        #[arg(long, value_name = "HZ")]
        sample_rate_hz: Option<f64>,
    },
}

/// What can go wrong running a command.
#[derive(Debug, Error)]
pub enum CliError {
    /// The file could not be read.
    #[error("cannot read {path}: {cause}")]
    Read {
        /// File.
        path: PathBuf,
        /// Cause.
        cause: std::io::Error,
    },
    /// The configuration is unusable.
    #[error("{path}: {cause}")]
    Config {
        /// File.
        path: PathBuf,
        /// Cause.
        cause: ConfigError,
    },
    /// The model could not be built.
    #[error("{path}: {cause}")]
    Model {
        /// File.
        path: PathBuf,
        /// Cause.
        cause: flexstate_core::model::ModelError,
    },
    /// JSON encoding failed.
    #[error("cannot encode JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// Reads and validates a robot file.
pub fn load_robot(path: &PathBuf) -> Result<Robot, CliError> {
    let meta = std::fs::metadata(path).map_err(|cause| CliError::Read {
        path: path.clone(),
        cause,
    })?;
    if meta.len() > api::MAX_CONFIG_BYTES as u64 {
        return Err(CliError::Config {
            path: path.clone(),
            cause: ConfigError::TooLarge {
                size: usize::try_from(meta.len()).unwrap_or(usize::MAX),
                max: api::MAX_CONFIG_BYTES,
            },
        });
    }
    let text = std::fs::read_to_string(path).map_err(|cause| CliError::Read {
        path: path.clone(),
        cause,
    })?;
    api::parse_robot(&text, Format::from_path(path)).map_err(|cause| CliError::Config {
        path: path.clone(),
        cause,
    })
}

/// Runs a parsed command and returns what it prints on standard output.
pub fn run(cli: Cli) -> Result<String, CliError> {
    match cli.command {
        Command::Model {
            robot,
            json,
            sample_rate_hz,
        } => {
            let r = load_robot(&robot)?;
            let (report, model) =
                ModelReport::build(&r, sample_rate_hz).map_err(|cause| CliError::Model {
                    path: robot.clone(),
                    cause,
                })?;
            if json {
                Ok(serde_json::to_string_pretty(&report)? + "\n")
            } else {
                Ok(model_table(&r, &report, &model))
            }
        }
    }
}

/// The readable form of a model report.
fn model_table(robot: &Robot, report: &ModelReport, model: &ModalModel) -> String {
    let mut s = String::new();
    let n = model.modes();
    let _ = writeln!(
        s,
        "{} — {} robot, {} modes (state dimension {}), input: {} ({})",
        report.robot,
        report.kind,
        n,
        2 * n,
        report.input,
        report.input_unit
    );
    let basis = match report.basis {
        "tmm" => "TMM mode shapes of the clamped link",
        _ => "polynomials (y/L)^(j+1)",
    };
    let _ = writeln!(s, "basis: {basis}, {} functions\n", report.basis_functions);
    let _ = writeln!(
        s,
        "{:<5} {:<28} {:>13} {:>13} {:>14}",
        "mode", "label", "undamped Hz", "damped Hz", "damping ratio"
    );
    for (i, f) in model.frequencies().iter().enumerate() {
        let ratio = f
            .damping_ratio
            .map_or_else(|| "—".to_string(), |z| format!("{z:.4}"));
        let _ = writeln!(
            s,
            "{:<5} {:<28} {:>13.4} {:>13.4} {:>14}",
            i + 1,
            f.label.describe(model.rigid()),
            f.undamped_hz,
            f.damped_hz,
            ratio
        );
    }
    let list = |v: &[f64]| {
        v.iter()
            .map(|f| format!("{f:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let _ = writeln!(
        s,
        "\nclamped link (base held, payload on): TMM {} Hz; AMM with this basis {} Hz",
        list(&report.clamped_frequencies_hz),
        list(&report.clamped_amm_frequencies_hz)
    );
    if robot.sensors().is_empty() {
        let _ = writeln!(s, "sensors: none");
    } else {
        let _ = writeln!(s, "sensors:");
        for o in &report.state_space.outputs {
            let _ = writeln!(
                s,
                "  {:<12} {:<14} at {:.4} m  feedthrough D = {:.6e} {}/{}",
                o.sensor, o.kind, o.location_m, o.d, o.unit, report.input_unit
            );
        }
    }
    if let Some(d) = &report.discrete {
        let _ = writeln!(
            s,
            "zero-order hold at {} Hz: Ad, Bd in the --json report",
            d.sample_rate_hz
        );
    }
    let _ = writeln!(s, "(--json prints A, B and each sensor's C, D)");
    s
}
