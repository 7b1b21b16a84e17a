//! `flexstate placement`: its flags, the GA or exhaustive search over a robot's sensor
//! positions (or a state-space robot's outputs), and the readable report and SVG.

use super::*;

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

/// `flexstate placement` on a state-space robot: the best `--sensors` of its listed outputs
/// (`--fixed` ones in every subset) by the worst gramian quality over its sets (or `--at`).
/// The options that search positions along a link are refused by name.
pub(super) fn run_output_placement(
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

pub(super) fn run_placement(args: PlacementArgs) -> Result<String, CliError> {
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
pub(super) fn placement_text(o: &PlacementOutput) -> String {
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
