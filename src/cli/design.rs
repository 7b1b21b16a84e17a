//! `flexstate design`: its flags, the dispatch on the robot's kind (a link robot's
//! Kalman/LQR design in `config::design`, a state-space robot's pole-placed design in
//! `config::linear_design`), and the readable text of both reports.

use std::fmt::Write as _;
use std::path::PathBuf;

use flexstate_core::analysis::placement::{PayloadSet, evenly_spaced};
use flexstate_core::model::{ModelSource, StateSpaceRobot};
use flexstate_core::nalgebra::Complex;

use crate::cli::{CliError, load_any_robot};
use crate::config::design::{DesignObserver, DesignReport, DesignRequest};
use crate::config::linear_design::{
    ControllerOn, DesignTime, LinearDesignReport, LinearDesignRequest,
};
use crate::config::{self as files, AnyRobot, ConfigError};

/// Flags of `flexstate design`.
#[derive(Debug, Clone, clap::Args)]
pub struct DesignArgs {
    /// Robot description (its sensors are the observer's outputs).
    pub robot: PathBuf,
    /// Sample rate, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub sample_rate_hz: f64,
    /// The observer.
    #[arg(long, value_enum, default_value = "kalman")]
    pub observer: DesignObserver,
    /// Observer poles for --observer poles, comma separated: `-0.5`, `-1+2i`, `-1-2i` or
    /// `-1±2i` (a conjugate pair). Discrete poles for a discrete design (Ackermann for one
    /// sensor, robust KNV placement for several).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub poles: Option<Vec<String>>,
    /// Kalman: input disturbance per sample (input unit).
    #[arg(long, default_value_t = 1e-4)]
    pub input_std: f64,
    /// Kalman: extra white state noise variance per sample.
    #[arg(long, default_value_t = 1e-12)]
    pub state_variance: f64,
    /// Sliding mode: ρ of K_s = ρ·P⁻¹·Cᵀ.
    #[arg(long, default_value_t = 1e-3)]
    pub rho: f64,
    /// Link robots: LQR weights TIP_ACCEL,DRIVE_POSITION,INPUT (output-weighted, §5.6).
    #[arg(long, value_delimiter = ',', default_value = "1,1e4,1e2")]
    pub lqr: Vec<f64>,
    /// Link robots: payload grid LO..HI:COUNT (kg). Modal and state-space robots: `sets`
    /// (the listed values), a list `V1,V2,…` or LO..HI:COUNT of the parameter. A stability
    /// map of the static designs.
    #[arg(long)]
    pub stability_map: Option<String>,
    /// State-space robots: design on the continuous model (eq. 221) or the sampled one.
    #[arg(long, value_enum, default_value = "discrete")]
    pub time: DesignTime,
    /// Modal and state-space robots: the parameter value to design at (required when
    /// several are listed; between two, the model is interpolated).
    #[arg(long)]
    pub at: Option<f64>,
    /// State-space robots: the controller's poles (A − B·K), as --poles.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub controller_poles: Option<Vec<String>>,
    /// State-space robots: the stability map's controller is placed on the designed model
    /// (a static design) or on the true plant (§5.1.3's example).
    #[arg(long, value_enum, default_value = "designed")]
    pub stability_controller: ControllerOn,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// One pole: `re`, `re+imi`, `re-imi` (`j` also), or `re±imi` for a conjugate pair.
fn parse_pole(field: &str, text: &str, out: &mut Vec<Complex<f64>>) -> Result<(), ConfigError> {
    let t = text.trim();
    let bad = || {
        invalid(
            field,
            format!("'{t}' is not a pole: expected -0.5, -1+2i, -1-2i or -1±2i"),
        )
    };
    let number = |s: &str| -> Result<f64, ConfigError> {
        let v: f64 = s.trim().parse().map_err(|_| bad())?;
        if v.is_finite() { Ok(v) } else { Err(bad()) }
    };
    let Some(body) = t.strip_suffix('i').or_else(|| t.strip_suffix('j')) else {
        out.push(Complex::new(number(t)?, 0.0));
        return Ok(());
    };
    if let Some((re, im)) = body.split_once('±') {
        let (re, im) = (number(re)?, number(im)?.abs());
        out.extend([Complex::new(re, im), Complex::new(re, -im)]);
        return Ok(());
    }
    // The imaginary part's sign: the last + or − that is not a leading sign or an exponent's.
    let bytes = body.as_bytes();
    let split = (1..bytes.len())
        .rev()
        .find(|&k| matches!(bytes[k], b'+' | b'-') && !matches!(bytes[k - 1], b'e' | b'E'));
    let (re, im) = match split {
        Some(k) => (number(&body[..k])?, number(&body[k..])?),
        None => (0.0, number(body)?),
    };
    out.push(Complex::new(re, im));
    Ok(())
}

/// A comma-separated pole list (clap has split it).
pub fn parse_poles(field: &str, items: &[String]) -> Result<Vec<Complex<f64>>, ConfigError> {
    let mut out = Vec::with_capacity(items.len() + 1);
    for item in items {
        parse_pole(field, item, &mut out)?;
    }
    Ok(out)
}

/// Runs `flexstate design`.
pub fn run_design(args: DesignArgs) -> Result<String, CliError> {
    let robot = load_any_robot(&args.robot)?;
    let config = |cause| CliError::Config {
        path: args.robot.clone(),
        cause,
    };
    let poles = args
        .poles
        .as_deref()
        .map(|p| parse_poles("poles", p))
        .transpose()
        .map_err(config)?;
    let source = match robot {
        AnyRobot::Link(r) => ModelSource::Link(r),
        AnyRobot::Modal(r) => ModelSource::Imported(r),
        AnyRobot::Chain(r) => ModelSource::Chain(r),
        AnyRobot::StateSpace(r) => return design_state_space(&args, &r, poles),
    };
    if args.controller_poles.is_some() || args.time != DesignTime::Discrete {
        return Err(config(invalid(
            "time",
            "--time and --controller-poles apply to state_space robots; a link or modal robot's controller is the output-weighted LQR (--lqr)",
        )));
    }
    let value = match (args.at, &source) {
        (Some(_), ModelSource::Link(_) | ModelSource::Chain(_)) => {
            return Err(config(invalid(
                "at",
                "picks a set of a modal or state_space robot (a link robot's payload is its [tip] mass)",
            )));
        }
        (Some(v), _) => v,
        (None, s) => s.nominal().ok_or_else(|| {
            config(invalid(
                "at",
                format!(
                    "the robot lists several values of {}: say which to design at (--at)",
                    s.parameter()
                ),
            ))
        })?,
    };
    let req = link_request(&args, poles, &source).map_err(config)?;
    let report = DesignReport::build(&source, value, &req).map_err(config)?;
    printed(args.json, &report, design_text)
}

/// `design` on a state-space robot.
fn design_state_space(
    args: &DesignArgs,
    r: &StateSpaceRobot,
    poles: Option<Vec<Complex<f64>>>,
) -> Result<String, CliError> {
    let config = |cause| CliError::Config {
        path: args.robot.clone(),
        cause,
    };
    let controller_poles = args
        .controller_poles
        .as_deref()
        .ok_or_else(|| {
            invalid(
                "controller_poles",
                "a state_space robot's controller places poles: give --controller-poles",
            )
        })
        .and_then(|p| parse_poles("controller_poles", p))
        .map_err(config)?;
    let stability_values = args
        .stability_map
        .as_deref()
        .map(|t| stability_values(t, &r.values()))
        .transpose()
        .map_err(config)?;
    let req = LinearDesignRequest {
        time: args.time,
        sample_rate_hz: args.sample_rate_hz,
        at: args.at,
        observer: args.observer,
        observer_poles: poles,
        controller_poles,
        input_std: args.input_std,
        state_variance: args.state_variance,
        rho: args.rho,
        stability_values,
        controller_on: args.stability_controller,
    };
    let report = LinearDesignReport::build(r, &req).map_err(config)?;
    printed(args.json, &report, linear_design_text)
}

/// The report as JSON or as the readable `text`.
fn printed<T: serde::Serialize>(
    json: bool,
    report: &T,
    text: impl FnOnce(&T) -> String,
) -> Result<String, CliError> {
    Ok(if json {
        serde_json::to_string_pretty(report)? + "\n"
    } else {
        text(report)
    })
}

/// The link design's request from the flags.
fn link_request(
    args: &DesignArgs,
    poles: Option<Vec<Complex<f64>>>,
    source: &ModelSource,
) -> Result<DesignRequest, ConfigError> {
    let lqr = &args.lqr;
    if lqr.len() != 3 {
        return Err(invalid(
            "lqr",
            "expected three weights TIP_ACCEL,DRIVE_POSITION,INPUT",
        ));
    }
    let stability_payloads_kg = match (&args.stability_map, source) {
        (None, _) => None,
        // An imported robot's map takes its listed values too.
        (Some(text), ModelSource::Imported(r)) => Some(stability_values(text, &r.values())?),
        (Some(text), ModelSource::Link(_) | ModelSource::Chain(_)) => {
            match files::placement::parse_payloads(text, 0)? {
                PayloadSet::Range {
                    lo_kg,
                    hi_kg,
                    count,
                } if (2..=41).contains(&count) => Some(evenly_spaced(lo_kg, hi_kg, count)),
                _ => {
                    return Err(invalid(
                        "stability_map",
                        "expected LO..HI:COUNT with 2 to 41 payloads",
                    ));
                }
            }
        }
    };
    Ok(DesignRequest {
        sample_rate_hz: args.sample_rate_hz,
        observer: args.observer,
        poles,
        input_std: args.input_std,
        state_variance: args.state_variance,
        rho: args.rho,
        lqr: (lqr[0], lqr[1], lqr[2]),
        stability_payloads_kg,
    })
}

/// A state-space map's values: `sets`, a list, or LO..HI:COUNT (2 to 41 values).
fn stability_values(text: &str, listed: &[f64]) -> Result<Vec<f64>, ConfigError> {
    const F: &str = "stability_map";
    let values = if text.trim() == "sets" {
        listed.to_vec()
    } else {
        match files::placement::parse_payloads(text, 0)
            .map_err(|_| invalid(F, "expected sets, V1,V2,… or LO..HI:COUNT"))?
        {
            PayloadSet::Range {
                lo_kg,
                hi_kg,
                count,
            } => evenly_spaced(lo_kg, hi_kg, count),
            PayloadSet::List(v) => v,
            PayloadSet::Gaussian { .. } => {
                return Err(invalid(F, "expected sets, V1,V2,… or LO..HI:COUNT"));
            }
        }
    };
    if !(1..=41).contains(&values.len()) {
        return Err(invalid(
            F,
            format!("{} values; 1 to 41 are mapped", values.len()),
        ));
    }
    Ok(values)
}

/// The outputs' sensor ids, comma separated.
fn sensor_list(outputs: &[crate::config::design::DesignOutput]) -> String {
    outputs
        .iter()
        .map(|o| o.sensor.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

fn eig(v: &[[f64; 2]]) -> String {
    v.iter()
        .map(|[re, im]| format!("{re:.6}{im:+.6}i"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn linear_design_text(d: &LinearDesignReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{} at {} = {} ({}{}): {} states, sensors {}",
        d.robot,
        d.parameter,
        d.designed_value,
        d.time,
        d.sample_rate_hz
            .map_or_else(String::new, |r| format!(" at {r} Hz")),
        d.a.len(),
        sensor_list(&d.outputs)
    );
    let _ = writeln!(
        s,
        "observer ({}, {} form): L = {:?}",
        d.observer.kind, d.observer.form, d.observer.l
    );
    let _ = writeln!(s, "  eigenvalues: {}", eig(&d.observer.eigenvalues));
    let _ = writeln!(s, "controller (poles): K = {:?}", d.controller.k);
    let _ = writeln!(s, "  eigenvalues: {}", eig(&d.controller.eigenvalues));
    let _ = writeln!(
        s,
        "coupled loop on the design model: {}",
        eig(&d.closed_loop.eigenvalues)
    );
    if let Some(m) = &d.stability_map {
        let _ = writeln!(
            s,
            "\nstability map: {} of the coupled loop, controller placed on the {} plant (rows: designed {p}, columns: true {p})",
            m.measure.replace('_', " "),
            m.controller_designed_on,
            p = d.parameter
        );
        let limit = if m.measure == "spectral_abscissa" {
            0.0
        } else {
            1.0
        };
        map_grid(
            &mut s,
            &m.true_values,
            &m.designed_values,
            &m.value,
            limit,
            10,
        );
        let _ = writeln!(s, "(! = unstable; --json lists every cell's eigenvalues)");
    }
    s
}

/// A stability map's grid: the true values as a header, then per designed value its cells,
/// marked `!` at or past `limit` (unstable), `—` where the design failed.
fn map_grid(
    s: &mut String,
    columns: &[f64],
    rows: &[f64],
    cells: &[Vec<Option<f64>>],
    limit: f64,
    width: usize,
) {
    let _ = write!(s, "{:>width$}", "");
    for t in columns {
        let _ = write!(s, "{t:>width$.4}");
    }
    let _ = writeln!(s);
    for (r, row) in rows.iter().zip(cells) {
        let _ = write!(s, "{r:>width$.4}");
        for v in row {
            let cell = v.map_or_else(
                || "—".to_string(),
                |x| {
                    if x >= limit {
                        format!("{x:.4}!")
                    } else {
                        format!("{x:.4}")
                    }
                },
            );
            let _ = write!(s, "{cell:>width$}");
        }
        let _ = writeln!(s);
    }
}

fn design_text(d: &DesignReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{} at {} Hz: {} states, sensors {}",
        d.robot,
        d.sample_rate_hz,
        d.ad.len(),
        sensor_list(&d.outputs)
    );
    let _ = writeln!(
        s,
        "observer ({}, current form): |λ| ≤ {:.6}",
        d.observer.kind,
        d.observer
            .eigenvalues
            .last()
            .map_or(0.0, |[a, b]| (a * a + b * b).sqrt())
    );
    let _ = writeln!(
        s,
        "  eigenvalues of Ad − Ad·L·C: {}",
        eig(&d.observer.eigenvalues)
    );
    if let Some(r) = d.observer.riccati_residual {
        let _ = writeln!(s, "  Kalman Riccati residual {r:.3e}");
    }
    let _ = writeln!(s, "LQR (weights {:?}): K = {:?}", d.lqr.weights, d.lqr.k);
    let _ = writeln!(
        s,
        "  eigenvalues of Ad − Bd·K: {}",
        eig(&d.lqr.closed_loop_eigenvalues)
    );
    let _ = writeln!(s, "  Riccati residual {:.3e}", d.lqr.riccati_residual);
    if let Some(m) = &d.stability_map {
        let _ = writeln!(
            s,
            "\nstability map: spectral radius of the coupled loop (rows: designed {p}, columns: true {p})",
            p = m.parameter
        );
        map_grid(
            &mut s,
            &m.true_payloads_kg,
            &m.designed_payloads_kg,
            &m.spectral_radius,
            1.0,
            9,
        );
        let _ = writeln!(s, "(! = unstable)");
    }
    let _ = writeln!(
        s,
        "(--json prints ad, bd, each sensor's c and d, l, k and all eigenvalues)"
    );
    s
}
