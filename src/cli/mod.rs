//! The command line:
//! - `flexstate model <robot.toml|json> [--json] [--sample-rate-hz R]`;
//! - `flexstate placement <robot> --fitness quality|state:<i>|robust-quality|residual-node
//!   [--payloads …] [--sensors k] [--seed n] [--json] [--svg FILE] …`.
//!
//! - `flexstate serve` and `flexstate demo [--fast] [--exit]` (run in `main` on a tokio
//!   runtime; see `app` and `demo`).
//!
//! Parses arguments (clap), reads the file, calls the core and prints either readable text
//! or the JSON reports of `config`. Its submodules are the commands with more to them:
//! `model`, `placement`, `simulate`, [`design`] and [`runs`] (`replay`, `tune`, `health` on
//! stored runs); this file holds the arguments, [`CliError`] and the dispatch.

use std::fmt::Write as _;
use std::path::PathBuf;

use clap::{Parser, Subcommand};
use thiserror::Error;

use flexstate_core::analysis::AnalysisError;
use flexstate_core::analysis::placement::place_source;
use flexstate_core::model::{ModalModel, ModelSource, Robot};

use crate::config::{
    self as files, ConfigError, Format, ModelReport, PlacementOutput, PlacementRequest,
};
use crate::report::plot::{PlotError, placement_svg};

pub mod design;
mod model;
mod placement;
pub mod runs;
mod simulate;

use model::{run_model, run_pose_sweep};
pub use placement::PlacementArgs;
use placement::run_placement;
use simulate::run_simulate;

/// `serve` settings: flags, then `FLEXSTATE_*` environment variables, then the TOML file,
/// then the defaults (`settings`).
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// TOML file with any of the settings the README's settings table lists (environment
    /// variables and flags override it).
    #[arg(long, env = "FLEXSTATE_CONFIG")]
    pub config: Option<PathBuf>,
    /// The settings given as flags or environment variables.
    #[command(flatten)]
    pub layer: crate::settings::SettingsLayer,
    /// Log format: text or json.
    #[arg(long, env = "FLEXSTATE_LOG_FORMAT", default_value = "text")]
    pub log_format: String,
}

impl ServeArgs {
    /// The settings these arguments give.
    pub fn settings(&self) -> Result<crate::settings::ServeSettings, CliError> {
        let mut s = crate::settings::ServeSettings::default();
        if let Some(p) = &self.config {
            let text = std::fs::read_to_string(p).map_err(|cause| CliError::Read {
                path: p.clone(),
                cause,
            })?;
            let file =
                crate::settings::SettingsLayer::from_toml(&text).map_err(|e| CliError::Config {
                    path: p.clone(),
                    cause: ConfigError::Parse {
                        format: "TOML",
                        message: e.to_string(),
                    },
                })?;
            s.apply(file);
        }
        s.apply(self.layer.clone());
        Ok(s)
    }
}

/// What `flexstate token` does.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum TokenAction {
    /// Makes a token and prints its secret, once (it is stored only as a hash).
    Create {
        /// The name it is known by (1–64 letters, digits, '-' or '_').
        #[arg(long)]
        name: String,
        /// reader (every GET), operator (also Run streams and simulations) or admin (also
        /// robots, banks and tokens).
        #[arg(long)]
        role: crate::store::tokens::Role,
    },
    /// Lists the tokens (never a secret).
    List,
    /// Revokes a token: the next request with it is refused.
    Revoke {
        /// Its name.
        #[arg(long)]
        name: String,
    },
}

/// `demo` options.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Stream unthrottled instead of in real time at 1 kHz.
    #[arg(long)]
    pub fast: bool,
    /// Stop after the summary instead of serving until Ctrl-C.
    #[arg(long)]
    pub exit: bool,
    /// The thesis's identification experiment instead: the cell runs its own PI loop on
    /// the cart and streams in batches; the service only estimates (no vibration control).
    #[arg(long)]
    pub open_loop: bool,
    /// Samples per frame with --open-loop (default 10; the closed loop sends one per frame).
    #[arg(long, default_value_t = 10)]
    pub batch: usize,
    /// The simulated cell's belt at this share of the configured stiffness (a worn belt:
    /// drive health then reads it; the model and bank keep the configured belt).
    #[arg(long, default_value_t = 1.0)]
    pub truth_belt_share: f64,
    /// A stored bank to step beside the run's own as a shadow (up to four; the demo
    /// stores `table13-payload` and `table13-scheduled`).
    #[arg(long)]
    pub shadow_bank: Vec<String>,
    /// The server's settings.
    #[command(flatten)]
    pub serve: ServeArgs,
}

/// `loadgen` options.
#[derive(Debug, Clone, clap::Args)]
pub struct LoadgenArgs {
    /// gRPC endpoint.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub grpc: String,
    /// REST endpoint used to store the demo robot and bank first (omit against the echo
    /// server).
    #[arg(long)]
    pub http: Option<String>,
    /// Robots (streams, one connection each).
    #[arg(long, default_value_t = 10)]
    pub robots: usize,
    /// Samples per frame.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Samples per second per robot.
    #[arg(long, default_value_t = 1000.0)]
    pub rate_hz: f64,
    /// Duration, s.
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Server process id, for its CPU time from /proc.
    #[arg(long)]
    pub server_pid: Option<u32>,
    /// Bank configuration (JSON) every robot runs: by default the §6.6.1 high/low-gain
    /// output-residual bank over Table 13's five payloads.
    #[arg(long, default_value = r#"{"candidates": "0.35..0.55:5"}"#)]
    pub bank: String,
    /// One more robot on this bank (JSON), measured apart from the others, such as
    /// `{"candidates": "0.05..1.0:10000"}`: do light runs keep their latency beside a heavy
    /// one?
    #[arg(long)]
    pub heavy_bank: Option<String>,
    /// TLS CA and token.
    #[command(flatten)]
    pub access: crate::client::Access,
}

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
// Built once per process from argv: the size difference between variants costs nothing.
#[allow(clippy::large_enum_variant)]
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
        /// Modal robots: the parameter value to report (required when several sets are
        /// listed; between two sets the model is interpolated).
        #[arg(long)]
        at: Option<f64>,
        /// Link robots: print the robot as a `kind = "modal"` file instead, with one set per
        /// payload (`V1,V2,…` or LO..HI:COUNT, kg); it reads back as the same models.
        #[arg(long, value_name = "PAYLOADS")]
        export_modal: Option<String>,
        /// With --export-modal: stations between base and tip besides the sensors'.
        #[arg(long, default_value_t = 8)]
        stations: usize,
        /// Chain robots: the modes at each of these poses instead, joint angles in degrees
        /// (LO..HI:COUNT for one joint, or poses by `,` and joints by `;`).
        #[arg(long, value_name = "POSES", allow_hyphen_values = true)]
        over_pose: Option<String>,
    },
    /// Run the estimation service: gRPC run streams and the REST API on one store (a SQLite
    /// file, or a PostgreSQL database several nodes share).
    Serve(ServeArgs),
    /// Start the service and drive it with a simulated FLASHMan cell through the Table 13
    /// pick-and-place cycle, as a real gRPC client; then keep serving until Ctrl-C.
    Demo(DemoArgs),
    /// API tokens in a database, beside a running server or before its first start (the
    /// first admin token): once one exists, every request but the health checks needs one.
    Token {
        /// What to do.
        #[command(subcommand)]
        action: TokenAction,
        /// The store: a SQLite file or a PostgreSQL URL.
        #[arg(
            long,
            global = true,
            env = "FLEXSTATE_DATABASE",
            default_value = "data/flexstate.db"
        )]
        database: crate::store::DatabaseUrl,
    },
    /// Apply the store's migrations and exit (before a rolling upgrade starts the new
    /// nodes: the old ones keep serving on the newer schema). Prints the schema version.
    Migrate {
        /// The store: a SQLite file or a PostgreSQL URL.
        #[arg(long, env = "FLEXSTATE_DATABASE", default_value = "data/flexstate.db")]
        database: crate::store::DatabaseUrl,
    },
    /// Replay a stored run under another bank (and robot revision) against the database
    /// directly, beside a running server or without one: the derived run is stored with
    /// `source_run_id` naming its source. Shows a progress bar; prints the derived run's id.
    Replay(ReplayArgs),
    /// The tuning report of a stored run: per sensor the normalised innovation squared
    /// against its χ² bounds, whiteness and the noise measured where the robot is still,
    /// per move whether the bank was excited enough, and what to change.
    Tune(TuneArgs),
    /// Drive health of a robot's runs: per finished run the drive mode's frequency and
    /// damping, the beam modes and the belt stiffness they imply, the trend and the
    /// warning (`GET /api/v1/robots/{id}/health`).
    Health(HealthArgs),
    /// Load generator: N simulated robots, each its own connection and stream, at a fixed
    /// rate; prints latency percentiles and the server's CPU per sample as JSON.
    Loadgen(LoadgenArgs),
    /// The naive baseline for `loadgen`: a tonic stream answering every sample with an
    /// estimate of the same shape, no bank and no store.
    EchoServer {
        /// Listen address.
        #[arg(long, default_value = "127.0.0.1:50052")]
        addr: std::net::SocketAddr,
    },
    /// Place sensors from observability-gramian quality (genetic search, refined and checked
    /// against a dense sweep), and report per-state optima, nodes and the ellipsoid.
    Placement(PlacementArgs),
    /// Design an observer and an LQR on the discrete model and print what is needed to check
    /// them (gains, eigenvalues, Riccati residuals), optionally a payload stability map.
    Design(design::DesignArgs),
    /// Simulate a scenario: a truth plant through a move cycle, estimators side by side, open
    /// loop or LQR/PID control; prints estimation errors, settle and cycle times.
    Simulate {
        /// Scenario file, TOML or JSON.
        scenario: PathBuf,
        /// Print the JSON report.
        #[arg(long)]
        json: bool,
        /// Write the time series here as CSV.
        #[arg(long, value_name = "FILE")]
        csv: Option<PathBuf>,
    },
}

/// Flags of `flexstate replay`.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The run to replay (finished or interrupted).
    pub run_id: String,
    /// A stored bank: `ID` (its latest revision) or `ID@REVISION`.
    #[arg(
        long,
        required_unless_present = "bank_file",
        conflicts_with = "bank_file"
    )]
    pub bank: Option<String>,
    /// A bank from a TOML or JSON file instead (kept with the derived run).
    #[arg(long, value_name = "FILE")]
    pub bank_file: Option<PathBuf>,
    /// The robot revision (default: the one the run ran with).
    #[arg(long)]
    pub robot_revision: Option<u64>,
    /// The derived run's label (default "replay of RUN").
    #[arg(long)]
    pub label: Option<String>,
    /// The store: a SQLite file or a PostgreSQL URL.
    #[arg(long, env = "FLEXSTATE_DATABASE", default_value = "data/flexstate.db")]
    pub database: crate::store::DatabaseUrl,
    /// Candidate models a bank may have.
    #[arg(long, default_value_t = 20_000)]
    pub max_models: usize,
    /// No progress bar (for scripts).
    #[arg(long)]
    pub quiet: bool,
}

/// Flags of `flexstate tune`.
#[derive(Debug, clap::Args)]
pub struct TuneArgs {
    /// The run.
    pub run_id: String,
    /// Confidence of the χ² bounds and the whiteness band, in (0.5, 0.9999].
    #[arg(long, default_value_t = 0.95)]
    pub confidence: f64,
    /// The store: a SQLite file or a PostgreSQL URL.
    #[arg(long, env = "FLEXSTATE_DATABASE", default_value = "data/flexstate.db")]
    pub database: crate::store::DatabaseUrl,
    /// Candidate models a bank may have.
    #[arg(long, default_value_t = 20_000)]
    pub max_models: usize,
    /// The report as JSON (the REST endpoint's).
    #[arg(long)]
    pub json: bool,
}

/// Flags of `flexstate health`.
#[derive(Debug, clap::Args)]
pub struct HealthArgs {
    /// The robot.
    pub robot_id: String,
    /// The robot's last runs listed.
    #[arg(long, default_value_t = crate::service::health::DEFAULT_RUNS)]
    pub limit: u64,
    /// Warn when a run's belt stiffness is more than this share below the configured.
    #[arg(long, default_value_t = 0.1)]
    pub warning_share: f64,
    /// First identify the finished runs that have no figures yet (runs stored before drive
    /// health existed), and store theirs.
    #[arg(long)]
    pub identify_missing: bool,
    /// The store: a SQLite file or a PostgreSQL URL.
    #[arg(long, env = "FLEXSTATE_DATABASE", default_value = "data/flexstate.db")]
    pub database: crate::store::DatabaseUrl,
    /// The report as JSON (the REST endpoint's).
    #[arg(long)]
    pub json: bool,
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
    /// The analysis failed or its settings are invalid.
    #[error("{path}: {cause}")]
    Analysis {
        /// File.
        path: PathBuf,
        /// Cause.
        cause: AnalysisError,
    },
    /// The plot could not be drawn or written.
    #[error("cannot write the plot {path}: {cause}")]
    Plot {
        /// File.
        path: PathBuf,
        /// Cause.
        cause: String,
    },
    /// JSON encoding failed.
    #[error("cannot encode JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// Reads and validates a robot file of any kind.
pub fn load_any_robot(path: &PathBuf) -> Result<files::AnyRobot, CliError> {
    let meta = std::fs::metadata(path).map_err(|cause| CliError::Read {
        path: path.clone(),
        cause,
    })?;
    if meta.len() > files::MAX_CONFIG_BYTES as u64 {
        return Err(CliError::Config {
            path: path.clone(),
            cause: ConfigError::TooLarge {
                size: usize::try_from(meta.len()).unwrap_or(usize::MAX),
                max: files::MAX_CONFIG_BYTES,
            },
        });
    }
    let text = std::fs::read_to_string(path).map_err(|cause| CliError::Read {
        path: path.clone(),
        cause,
    })?;
    files::parse_any_robot(&text, Format::from_path(path)).map_err(|cause| CliError::Config {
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
            at,
            export_modal,
            stations,
            over_pose,
        } => match over_pose {
            Some(poses) => run_pose_sweep(&robot, json, &poses),
            None => run_model(
                &robot,
                json,
                sample_rate_hz,
                at,
                export_modal.as_deref(),
                stations,
            ),
        },
        Command::Placement(args) => run_placement(args),
        Command::Serve(_)
        | Command::Demo(_)
        | Command::Token { .. }
        | Command::Migrate { .. }
        | Command::Loadgen(_)
        | Command::EchoServer { .. }
        | Command::Replay(_)
        | Command::Tune(_)
        | Command::Health(_) => Ok(String::from(
            "serve and demo run on the service runtime (flexstate::main)\n",
        )),
        Command::Simulate {
            scenario,
            json,
            csv,
        } => run_simulate(&scenario, json, csv.as_deref()),
        Command::Design(args) => design::run_design(args),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn serve_settings(args: &[&str]) -> crate::settings::ServeSettings {
        let argv = ["flexstate", "serve"].iter().chain(args).copied();
        match Cli::try_parse_from(argv).unwrap().command {
            Command::Serve(a) => a.settings().unwrap(),
            _ => unreachable!("parsed a serve command"),
        }
    }

    /// The TOML file's durability holds unless a flag says otherwise (clap's default used
    /// to overwrite it).
    #[test]
    fn durability_comes_from_the_file_unless_a_flag_overrides_it() {
        let path = std::env::temp_dir().join(format!("flexstate-cli-{}.toml", std::process::id()));
        std::fs::write(&path, "durability = \"normal\"\nmax_runs = 7\n").unwrap();
        let file = path.to_str().unwrap();
        let s = serve_settings(&["--config", file]);
        assert_eq!(s.durability, crate::store::Durability::Normal);
        assert_eq!(s.max_runs, 7);
        let s = serve_settings(&["--config", file, "--durability", "full"]);
        assert_eq!(s.durability, crate::store::Durability::Full);
        assert_eq!(
            serve_settings(&[]).durability,
            crate::store::Durability::Full
        );
        let _ = std::fs::remove_file(&path);
    }
}
