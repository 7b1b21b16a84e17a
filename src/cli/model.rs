//! `flexstate model`: a robot's modal model as text or JSON (`--at` a parameter value,
//! `--over-pose` a chain's sweep), and `--export-modal` (a link robot written as an imported
//! modal robot).

use super::*;

/// `flexstate model CHAIN --over-pose POSES`: the modes at each pose.
pub(super) fn run_pose_sweep(path: &PathBuf, json: bool, poses: &str) -> Result<String, CliError> {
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
pub(super) fn run_model(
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
pub(super) fn export_modal_robot(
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

/// The readable form of a model report.
pub(super) fn model_table(report: &ModelReport, model: &ModalModel) -> String {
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
