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
//! [`design`] and [`runs`] (`replay`, `tune`, `health` on stored runs).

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
pub mod runs;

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

/// Flags of `flexstate placement` (each maps onto a `PlacementRequest` field).
#[derive(Debug, clap::Args)]
pub struct PlacementArgs {
    /// Robot description, TOML or JSON.
    pub robot: PathBuf,
    /// quality | state:I (1-based state index) | robust-quality | residual-node.
    #[arg(long, default_value = "quality")]
    pub fitness: String,
    /// Payloads for robust-quality: LO..HI:COUNT, A,B,… (kg) or gauss:STD:COUNT (a modal
    /// robot: values of its parameter, within its sets).
    #[arg(long)]
    pub payloads: Option<String>,
    /// robust-quality over `payload` (default) or, for a chain, over `pose` (--poses).
    #[arg(long)]
    pub robust_over: Option<String>,
    /// Chain poses for --robust-over pose, joint angles in degrees: LO..HI:COUNT for one
    /// joint, or poses by `,` and a pose's joints by `;` (`0;30,45;30`).
    #[arg(long, allow_hyphen_values = true)]
    pub poses: Option<String>,
    /// Modal robots: the parameter value of the nominal model (required when several sets
    /// are listed). Sensors are placed at the robot's stations.
    #[arg(long)]
    pub at: Option<f64>,
    /// Number of sensors to place.
    #[arg(long, default_value_t = 1)]
    pub sensors: usize,
    /// Kind of sensor placed: accelerometer | strain | position.
    #[arg(long, default_value = "accelerometer")]
    pub kind: String,
    /// Strain only: distance from the neutral axis, m (default half the thickness).
    #[arg(long)]
    pub distance_from_neutral_axis_m: Option<f64>,
    /// Configured sensor ids kept in every group (repeatable), e.g. the cart encoder.
    #[arg(long = "fixed", value_name = "ID")]
    pub fixed: Vec<String>,
    /// continuous | discrete:HZ | finite:HZ:SAMPLES.
    #[arg(long, default_value = "continuous")]
    pub gramian: String,
    /// State rule for state:I: physical | thesis.
    #[arg(long, default_value = "physical")]
    pub rule: String,
    /// Weight outputs by inverse noise density (eq. 170).
    #[arg(long)]
    pub noise_weighted: bool,
    /// Random seed of the genetic search (and of gauss: payloads).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// GA population (Table 4: 20).
    #[arg(long)]
    pub population: Option<usize>,
    /// GA generations (Table 4: 100).
    #[arg(long)]
    pub generations: Option<usize>,
    /// Stop after this many generations without improvement (default 30; 0 = never).
    #[arg(long)]
    pub stall: Option<usize>,
    /// Points of the dense comparison sweep (default 2101).
    #[arg(long)]
    pub dense_points: Option<usize>,
    /// Include a sweep with this many points in the JSON (and the plot).
    #[arg(long)]
    pub sweep_points: Option<usize>,
    /// Print the JSON report.
    #[arg(long)]
    pub json: bool,
    /// Write an SVG plot of the sweep here.
    #[arg(long, value_name = "FILE")]
    pub svg: Option<PathBuf>,
}

/// Sweep points used for a plot when none were asked for.
const DEFAULT_PLOT_POINTS: usize = 841;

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

/// `flexstate model CHAIN --over-pose POSES`: the modes at each pose.
fn run_pose_sweep(path: &PathBuf, json: bool, poses: &str) -> Result<String, CliError> {
    let config = |cause| CliError::Config {
        path: path.clone(),
        cause,
    };
    let files::AnyRobot::Chain(robot) = load_any_robot(path)? else {
        return Err(config(ConfigError::Invalid {
            field: "over_pose".into(),
            reason: "sweeps a chain robot's joint angles (this robot has none)".into(),
        }));
    };
    let poses = files::placement::parse_poses(poses).map_err(config)?;
    let report =
        files::chain::PoseSweepReport::build(&robot, &poses).map_err(|cause| CliError::Model {
            path: path.clone(),
            cause,
        })?;
    Ok(if json {
        serde_json::to_string_pretty(&report)? + "\n"
    } else {
        report.table()
    })
}

/// `flexstate model`: the report of any robot kind, or a link robot's modal export.
fn run_model(
    path: &PathBuf,
    json: bool,
    sample_rate_hz: Option<f64>,
    at: Option<f64>,
    export_modal: Option<&str>,
    stations: usize,
) -> Result<String, CliError> {
    let config = |cause| CliError::Config {
        path: path.clone(),
        cause,
    };
    let model_error = |cause| CliError::Model {
        path: path.clone(),
        cause,
    };
    let robot = load_any_robot(path)?;
    if export_modal.is_some() && !matches!(robot, files::AnyRobot::Link(_)) {
        return Err(config(ConfigError::Invalid {
            field: "export_modal".into(),
            reason: "exports a gantry or rotary robot (this one is imported already)".into(),
        }));
    }
    if at.is_some() && !matches!(robot, files::AnyRobot::Modal(_)) {
        return Err(config(ConfigError::Invalid {
            field: "at".into(),
            reason: "picks a set of a modal robot (a link robot's payload is its [tip] mass)"
                .into(),
        }));
    }
    let (report, model) = match robot {
        files::AnyRobot::Chain(r) => {
            ModelReport::build_chain(&r, sample_rate_hz).map_err(model_error)?
        }
        files::AnyRobot::StateSpace(r) => {
            let report = files::state_space::StateSpaceModelReport::build(&r, sample_rate_hz)
                .map_err(config)?;
            return Ok(if json {
                serde_json::to_string_pretty(&report)? + "\n"
            } else {
                report.table()
            });
        }
        files::AnyRobot::Link(r) => {
            if let Some(payloads) = export_modal {
                return export_modal_robot(&r, payloads, stations).map_err(config);
            }
            ModelReport::build(&r, sample_rate_hz).map_err(model_error)?
        }
        files::AnyRobot::Modal(r) => {
            let value = match (at, r.values().as_slice()) {
                (Some(v), _) => v,
                (None, [only]) => *only,
                (None, values) => {
                    return Err(config(ConfigError::Invalid {
                        field: "at".into(),
                        reason: format!(
                            "the robot lists {} = {values:?}: say which to report (--at)",
                            r.spec().parameter
                        ),
                    }));
                }
            };
            ModelReport::build_imported(&r, value, sample_rate_hz).map_err(model_error)?
        }
    };
    Ok(if json {
        serde_json::to_string_pretty(&report)? + "\n"
    } else {
        model_table(&report, &model)
    })
}

/// A link robot as a `kind = "modal"` TOML file with one set per payload.
fn export_modal_robot(
    robot: &Robot,
    payloads: &str,
    stations: usize,
) -> Result<String, ConfigError> {
    use flexstate_core::analysis::placement::{PayloadSet, evenly_spaced};
    use flexstate_core::model::imported::{export_link, link_stations};
    const F: &str = "export_modal";
    let values = match files::placement::parse_payloads(payloads, 0)? {
        PayloadSet::List(v) => v,
        PayloadSet::Range {
            lo_kg,
            hi_kg,
            count,
        } => evenly_spaced(lo_kg, hi_kg, count),
        PayloadSet::Gaussian { .. } => {
            return Err(ConfigError::Invalid {
                field: F.into(),
                reason: "expected V1,V2,… or LO..HI:COUNT payloads (kg)".into(),
            });
        }
    };
    if !(1..=flexstate_core::model::imported::MAX_MODAL_SETS).contains(&values.len()) {
        return Err(ConfigError::Invalid {
            field: F.into(),
            reason: format!(
                "{} payloads; 1 to {} sets are exported",
                values.len(),
                flexstate_core::model::imported::MAX_MODAL_SETS
            ),
        });
    }
    if stations > 200 {
        return Err(ConfigError::Invalid {
            field: "stations".into(),
            reason: format!("{stations}: at most 200 between base and tip"),
        });
    }
    let spec = export_link(robot, &values, &link_stations(robot, stations))?;
    let file = files::modal::ModalConfig::from(&spec);
    let text = toml::to_string(&file).map_err(|e| ConfigError::Invalid {
        field: F.into(),
        reason: format!("cannot write TOML: {e}"),
    })?;
    Ok(format!(
        "# {} exported by flexstate model --export-modal: {} set(s) of its modes, shapes at {} stations.\n{text}",
        robot.spec().name,
        values.len(),
        spec.sets[0].stations.len()
    ))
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

fn run_simulate(
    path: &std::path::Path,
    json: bool,
    csv: Option<&std::path::Path>,
) -> Result<String, CliError> {
    let p = path.to_path_buf();
    let text = std::fs::read_to_string(path).map_err(|cause| CliError::Read {
        path: p.clone(),
        cause,
    })?;
    let base = path.parent().unwrap_or_else(|| std::path::Path::new("."));
    let (config, spec) = files::scenario::parse_scenario(&text, Format::from_path(path), base)
        .map_err(|cause| CliError::Config {
            path: p.clone(),
            cause,
        })?;
    let result = flexstate_core::sim::scenario::run(&spec).map_err(|e| CliError::Config {
        path: p.clone(),
        cause: ConfigError::Invalid {
            field: "scenario".into(),
            reason: e.to_string(),
        },
    })?;
    if let Some(csv_path) = csv {
        std::fs::write(csv_path, files::scenario::trace_csv(&spec, &result)).map_err(|e| {
            CliError::Plot {
                path: csv_path.to_path_buf(),
                cause: e.to_string(),
            }
        })?;
    }
    let report = files::scenario::SimulationReport::new(&config, &spec, &result);
    if json {
        return Ok(serde_json::to_string_pretty(&report)? + "\n");
    }
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{} — truth payload {:.3} kg, controller {}, {} samples at {} Hz{}",
        report.scenario,
        report.truth_payload_kg,
        report.controller,
        report.samples,
        spec.sample_rate_hz,
        if report.stable { "" } else { " — UNSTABLE" }
    );
    let _ = writeln!(
        s,
        "{:<24} {:>12} {:>14} {:>16} {:>16}",
        "estimator", "model kg", "observer", "tip RMS err mm", "tip peak err mm"
    );
    for e in &report.estimators {
        let _ = writeln!(
            s,
            "{:<24} {:>12.3} {:>14} {:>16.3} {:>16.3}",
            e.name,
            e.model_payload_kg,
            e.observer,
            e.tip_rms_error_m * 1e3,
            e.tip_peak_error_m * 1e3
        );
        for (k, v) in &e.final_parameters {
            let _ = writeln!(s, "{:<24} {k} estimate at the end: {v:.4}", "");
        }
        if let Some(id) = &e.excluded_sensor {
            let _ = writeln!(s, "{:<24} excluded faulty sensor: {id}", "");
        }
        if e.regrids > 0 {
            let _ = writeln!(
                s,
                "{:<24} moving bank: grid re-centred {} times",
                "", e.regrids
            );
        }
    }
    let opt = |v: Option<f64>, digits: usize| {
        v.map_or_else(|| "—".to_string(), |x| format!("{x:.digits$}"))
    };
    let _ = writeln!(
        s,
        "\n{:<6} {:>9} {:>9} {:>10} {:>12} {:>12} {:>10}",
        "move", "start s", "target", "settle s", "5% settle s", "resid m/s²", "ζ (logdec)"
    );
    for (i, m) in report.moves.iter().enumerate() {
        let _ = writeln!(
            s,
            "{:<6} {:>9.3} {:>9.4} {:>10} {:>12} {:>12} {:>10}",
            i + 1,
            m.start_s,
            m.target,
            opt(m.settle_time_s, 3),
            opt(m.settle_5pct_s, 3),
            opt(m.residual_vibration_rms_m_s2, 4),
            opt(m.damping_ratio, 4)
        );
    }
    let _ = writeln!(
        s,
        "cycle time (motion + settling): {} s; longest settle: {} s",
        opt(report.cycle_time_s, 3),
        opt(report.settle_time_s, 3)
    );
    if let Some(r) = report.design_closed_loop_radius {
        let _ = writeln!(
            s,
            "LQR design closed-loop spectral radius on its own model: {r:.6}"
        );
    }
    if let Some(c) = csv {
        let _ = writeln!(s, "time series written to {}", c.display());
    }
    Ok(s)
}

/// `flexstate placement` on a state-space robot: the best `--sensors` of its listed outputs
/// (`--fixed` ones in every subset) by the worst gramian quality over its sets (or `--at`).
/// The options that search positions along a link are refused by name.
fn run_output_placement(
    args: &PlacementArgs,
    robot: &flexstate_core::model::StateSpaceRobot,
) -> Result<String, CliError> {
    let config = |cause| CliError::Config {
        path: args.robot.clone(),
        cause,
    };
    let positional = [
        (
            !matches!(args.fitness.as_str(), "quality" | "robust-quality"),
            "fitness",
        ),
        (args.payloads.is_some(), "payloads"),
        (args.robust_over.is_some(), "robust_over"),
        (args.poses.is_some(), "poses"),
        (args.kind != "accelerometer", "kind"),
        (
            args.distance_from_neutral_axis_m.is_some(),
            "distance_from_neutral_axis_m",
        ),
        (args.population.is_some(), "population"),
        (args.generations.is_some(), "generations"),
        (args.stall.is_some(), "stall"),
        (args.dense_points.is_some(), "dense_points"),
        (args.sweep_points.is_some(), "sweep_points"),
        (args.svg.is_some(), "svg"),
    ];
    if let Some((_, key)) = positional.iter().find(|(given, _)| *given) {
        return Err(config(ConfigError::Invalid {
            field: (*key).into(),
            reason: "searches positions along a link: a state_space robot's placement picks among its listed outputs (--sensors, --fixed, --at, --gramian, --noise-weighted)".into(),
        }));
    }
    let gramian = files::placement::parse_gramian(&args.gramian).map_err(config)?;
    let report = files::output_placement::OutputPlacementReport::build(
        robot,
        args.sensors,
        &args.fixed,
        args.at,
        gramian,
        args.noise_weighted,
    )
    .map_err(config)?;
    Ok(if args.json {
        serde_json::to_string_pretty(&report)? + "\n"
    } else {
        report.table()
    })
}

fn run_placement(args: PlacementArgs) -> Result<String, CliError> {
    let path = args.robot.clone();
    let robot = match load_any_robot(&path)? {
        files::AnyRobot::Link(r) => ModelSource::Link(r),
        files::AnyRobot::Modal(r) => ModelSource::Imported(r),
        files::AnyRobot::Chain(r) => ModelSource::Chain(r),
        files::AnyRobot::StateSpace(r) => return run_output_placement(&args, &r),
    };
    if args.at.is_some() && matches!(robot, ModelSource::Link(_)) {
        return Err(CliError::Config {
            path,
            cause: ConfigError::Invalid {
                field: "at".into(),
                reason: "picks a set of a modal robot (a link robot's payload is its [tip] mass)"
                    .into(),
            },
        });
    }
    let request = PlacementRequest {
        fitness: args.fitness,
        payloads: args.payloads,
        robust_over: args.robust_over,
        poses: args.poses,
        sensors: args.sensors,
        kind: args.kind,
        distance_from_neutral_axis_m: args.distance_from_neutral_axis_m,
        noise_density: None,
        fixed: args.fixed,
        gramian: args.gramian,
        rule: args.rule,
        noise_weighted: args.noise_weighted,
        seed: args.seed,
        population: args.population,
        generations: args.generations,
        stall: args.stall,
        dense_points: args.dense_points,
        sweep_points: args.sweep_points,
        observer_poles: None,
    };
    let analysis = |cause| CliError::Analysis {
        path: path.clone(),
        cause,
    };
    let spec = request.to_spec(&robot).map_err(|cause| CliError::Config {
        path: path.clone(),
        cause,
    })?;
    let (problem, report) = place_source(
        &robot,
        args.at,
        &spec,
        &std::sync::atomic::AtomicBool::new(false),
    )
    .map_err(analysis)?;
    let sweep_points = args
        .sweep_points
        .or(args.svg.as_ref().map(|_| DEFAULT_PLOT_POINTS));
    let out = PlacementOutput::build(
        &robot,
        args.at,
        &request,
        &spec,
        &problem,
        &report,
        sweep_points,
    )
    .map_err(analysis)?;
    if let Some(svg_path) = &args.svg {
        let model = problem.nominal().model();
        let n = model.modes();
        let labels: Vec<String> = (0..2 * n)
            .map(|i| {
                let label = model.labels()[i % n].key();
                if i < n {
                    format!("σ{} (η{}, {label})", i + 1, i + 1)
                } else {
                    format!("σ{} (dη{}/dt, {label})", i + 1, i - n + 1)
                }
            })
            .collect();
        let plot_err = |cause: String| CliError::Plot {
            path: svg_path.clone(),
            cause,
        };
        let svg = placement_svg(&out, &labels).map_err(|e: PlotError| plot_err(e.to_string()))?;
        std::fs::write(svg_path, svg).map_err(|e| plot_err(e.to_string()))?;
    }
    let mut text = if args.json {
        serde_json::to_string_pretty(&out)? + "\n"
    } else {
        placement_text(&out)
    };
    if let (Some(p), false) = (&args.svg, args.json) {
        let _ = writeln!(text, "plot written to {}", p.display());
    }
    Ok(text)
}

/// The readable form of a placement report.
fn placement_text(o: &PlacementOutput) -> String {
    let mut s = String::new();
    let m = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let fixed = if o.fixed.is_empty() {
        String::new()
    } else {
        format!(" with fixed {}", o.fixed.join(", "))
    };
    let _ = writeln!(
        s,
        "{} — placing {} {}(s){fixed}; fitness {}; gramian {}",
        o.robot,
        o.best_positions_m.len(),
        o.kind,
        o.fitness,
        o.gramian
    );
    let _ = writeln!(
        s,
        "best: {} m (fitness {:.6e})",
        m(&o.best_positions_m),
        o.best_fitness
    );
    let _ = writeln!(
        s,
        "  genetic search: {} m (fitness {:.6e}) after {} generations, seed {}{}",
        m(&o.ga.best_positions_m),
        o.ga.best_fitness,
        o.ga.generations_run,
        o.ga.seed,
        if o.ga.stopped_by_stall {
            ", stopped by the stall rule"
        } else {
            ""
        }
    );
    if let (Some(d), Some(a)) = (&o.dense_sweep, o.agreement_m) {
        let _ = writeln!(
            s,
            "  dense sweep ({} points): {:.4} m (fitness {:.6e}); GA and sweep agree to {:.3} mm",
            d.points,
            d.best_position_m,
            d.best_fitness,
            a * 1e3
        );
    }
    let _ = writeln!(
        s,
        "per-state maxima, physical rule (σ1…): {} m",
        m(&o.per_state_best_m.physical)
    );
    let _ = writeln!(
        s,
        "per-state maxima, thesis rule   (σ1…): {} m",
        m(&o.per_state_best_m.thesis)
    );
    let _ = writeln!(
        s,
        "one sensor per mode (§4.4):            {} m",
        m(&o.per_mode_placement_m)
    );
    for n in &o.nodes {
        if !n.nodes_m.is_empty() {
            let _ = writeln!(s, "  blind to {} at {} m", n.mode, m(&n.nodes_m));
        }
    }
    if let Some(r) = &o.robust {
        let worst = r.minimum_quality_at_best;
        match &r.poses_deg {
            Some(poses) => {
                let _ = writeln!(
                    s,
                    "robust over {} poses (joint angles {} °): worst-case Q {worst:.3e} at the best placement",
                    poses.len(),
                    poses
                        .iter()
                        .map(|p| p
                            .iter()
                            .map(|a| format!("{a:.1}"))
                            .collect::<Vec<_>>()
                            .join(";"))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            None => {
                let _ = writeln!(
                    s,
                    "robust over {} payloads ({:.3}–{:.3} kg): worst-case Q {worst:.3e} at the best placement",
                    r.payloads_kg.len(),
                    r.payloads_kg.iter().copied().fold(f64::INFINITY, f64::min),
                    r.payloads_kg
                        .iter()
                        .copied()
                        .fold(f64::NEG_INFINITY, f64::max),
                );
            }
        }
        if let (Some(y), Some(wn)) = (
            &r.nominal_optimum_positions_m,
            r.minimum_quality_at_nominal_optimum,
        ) {
            let _ = writeln!(
                s,
                "  the nominal-Q optimum {} m has worst-case Q {wn:.3e} ({:.1}× lower)",
                m(y),
                worst / wn.max(f64::MIN_POSITIVE)
            );
        }
    }
    s
}

/// The readable form of a model report.
fn model_table(report: &ModelReport, model: &ModalModel) -> String {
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
    match report.basis {
        "imported" => {
            let _ = writeln!(
                s,
                "shapes: imported at {} stations\n",
                report.basis_functions
            );
        }
        "tmm" if report.kind == "chain" => {
            let _ = writeln!(
                s,
                "basis: TMM modes of the chain clamped at its base, {} functions\n",
                report.basis_functions
            );
        }
        b => {
            let basis = if b == "tmm" {
                "TMM mode shapes of the clamped link"
            } else {
                "polynomials (y/L)^(j+1)"
            };
            let _ = writeln!(s, "basis: {basis}, {} functions\n", report.basis_functions);
        }
    }
    let _ = writeln!(
        s,
        "{:<5} {:<28} {:>13} {:>13} {:>14} {:>12}",
        "mode", "label", "undamped Hz", "damped Hz", "damping ratio", "Δ vs n−1"
    );
    for (i, (f, change)) in model
        .frequencies()
        .iter()
        .zip(&report.frequency_changes)
        .enumerate()
    {
        let ratio = f
            .damping_ratio
            .map_or_else(|| "—".to_string(), |z| format!("{z:.4}"));
        let change = change.map_or_else(|| "—".to_string(), |c| format!("{:.3} %", 100.0 * c));
        let _ = writeln!(
            s,
            "{:<5} {:<28} {:>13.4} {:>13.4} {:>14} {:>12}",
            i + 1,
            f.label.describe(model.rigid()),
            f.undamped_hz,
            f.damped_hz,
            ratio,
            change
        );
    }
    if let Some(w) = &report.truncation_warning {
        let _ = writeln!(s, "warning: {w}");
    }
    let list = |v: &[f64]| {
        v.iter()
            .map(|f| format!("{f:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if report.kind == "chain" {
        let _ = writeln!(
            s,
            "\nclamped chain (base held, payload on), its assumed modes: TMM {} Hz",
            list(&report.clamped_frequencies_hz)
        );
    } else if !report.clamped_frequencies_hz.is_empty() {
        let _ = writeln!(
            s,
            "\nclamped link (base held, payload on): TMM {} Hz; AMM with this basis {} Hz",
            list(&report.clamped_frequencies_hz),
            list(&report.clamped_amm_frequencies_hz)
        );
    }
    if report.state_space.outputs.is_empty() {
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
