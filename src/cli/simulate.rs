//! `flexstate simulate`: a scenario file run through the core's simulator, as text, JSON
//! or a CSV of every sample.

use super::*;

pub(super) fn run_simulate(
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
