//! `flexstate design` on a state-space robot: a pole-placed controller and an observer on
//! the continuous model (eq. 221) or on its zero-order-hold model, and the stability map of
//! that static design over the robot's parameter (thesis §5.1.3, eq. 225–229; §6.8.1).
//!
//! A state-space robot has no tip or drive rows, so the output-weighted LQR of a link design
//! does not apply; the controller places the poles it is given (`--controller-poles`). The
//! thesis's example tunes the controller to the true plant ("assuming the system poles can
//! be tuned to the desired locations") and only the observer to the model; the map does
//! either (`--stability-controller true|designed`).

use serde::Serialize;

use flexstate_core::control::{
    continuous_loop, coupled_loop, place_observer, place_state_feedback,
};
use flexstate_core::estimate::{KalmanDesign, NoiseModel, pole_placement_gain, sliding_mode_gain};
use flexstate_core::model::{DiscreteModel, LinearModel, StateSpaceRobot};
use flexstate_core::nalgebra::{Complex, DMatrix};

use super::design::{DesignObserver, DesignOutput, ObserverReport, pairs};
use super::{ConfigError, rows};

/// Whether the design is continuous (eq. 221) or on the sampled model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DesignTime {
    /// On the zero-order-hold model at `--sample-rate-hz`, current-form observer.
    Discrete,
    /// On ż = A·z + B·u itself (pole placement only).
    Continuous,
}

/// Which plant the map's controller is designed on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ControllerOn {
    /// The model the observer is designed on (a static design, as a cell would run it).
    Designed,
    /// The true plant (§5.1.3's assumption: only the observer sees the model error).
    True,
}

impl ControllerOn {
    fn name(self) -> &'static str {
        match self {
            ControllerOn::Designed => "designed",
            ControllerOn::True => "true",
        }
    }
}

/// What to design on a state-space robot.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearDesignRequest {
    /// Continuous or sampled.
    pub time: DesignTime,
    /// Sample rate for a discrete design, Hz.
    pub sample_rate_hz: f64,
    /// The parameter value to design at (required when the robot lists several).
    pub at: Option<f64>,
    /// The observer.
    pub observer: DesignObserver,
    /// Observer poles (for `poles`).
    pub observer_poles: Option<Vec<Complex<f64>>>,
    /// Controller poles (A − B·K, or Ad − Bd·K).
    pub controller_poles: Vec<Complex<f64>>,
    /// Kalman input disturbance per sample.
    pub input_std: f64,
    /// Kalman extra state variance.
    pub state_variance: f64,
    /// Sliding-mode ρ.
    pub rho: f64,
    /// Designed = true values for a stability map.
    pub stability_values: Option<Vec<f64>>,
    /// The map's controller.
    pub controller_on: ControllerOn,
}

/// The JSON report.
#[derive(Debug, Clone, Serialize)]
pub struct LinearDesignReport {
    /// Robot name.
    pub robot: String,
    /// The parameter's name.
    pub parameter: String,
    /// The value designed at.
    pub designed_value: f64,
    /// `continuous` or `discrete`.
    pub time: &'static str,
    /// Discrete designs: the sample rate, Hz.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sample_rate_hz: Option<f64>,
    /// A (continuous) or Ad (discrete), rows.
    pub a: Vec<Vec<f64>>,
    /// B or Bd, rows.
    pub b: Vec<Vec<f64>>,
    /// Per sensor: id, C row, D.
    pub outputs: Vec<DesignOutput>,
    /// The observer (form `continuous` or `current`).
    pub observer: ObserverReport,
    /// The pole-placed controller.
    pub controller: ControllerReport,
    /// The coupled loop on the design model itself: eq. 221 (continuous, on [z, e]) or the
    /// sampled loop on [x, z̄].
    pub closed_loop: LoopReport,
    /// Stability map, if asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stability_map: Option<LinearStabilityMap>,
}

/// u = −K·ẑ.
#[derive(Debug, Clone, Serialize)]
pub struct ControllerReport {
    /// Always `poles`.
    pub kind: &'static str,
    /// K (1 × states).
    pub k: Vec<f64>,
    /// Eigenvalues of A − B·K, as [re, im].
    pub eigenvalues: Vec<[f64; 2]>,
}

/// A coupled loop.
#[derive(Debug, Clone, Serialize)]
pub struct LoopReport {
    /// The loop matrix, rows.
    pub matrix: Vec<Vec<f64>>,
    /// Its eigenvalues, as [re, im].
    pub eigenvalues: Vec<[f64; 2]>,
}

/// The coupled loop over designed × true parameter values.
#[derive(Debug, Clone, Serialize)]
pub struct LinearStabilityMap {
    /// Values the static design assumes (rows).
    pub designed_values: Vec<f64>,
    /// True values (columns).
    pub true_values: Vec<f64>,
    /// `designed` or `true`: the plant the controller was placed on.
    pub controller_designed_on: &'static str,
    /// `spectral_abscissa` (continuous: largest Re λ, ≥ 0 unstable) or `spectral_radius`
    /// (discrete: largest |λ|, ≥ 1 unstable).
    pub measure: &'static str,
    /// `[designed][true]` measure (null: the design failed there).
    pub value: Vec<Vec<Option<f64>>>,
    /// `[designed][true]` eigenvalues of the coupled loop, as [re, im].
    pub eigenvalues: Vec<Vec<Vec<[f64; 2]>>>,
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

/// A model at one value, continuous and (for a discrete design) sampled.
struct Plant {
    linear: LinearModel,
    discrete: Option<DiscreteModel>,
}

impl Plant {
    fn at(
        robot: &StateSpaceRobot,
        value: f64,
        req: &LinearDesignRequest,
    ) -> Result<Self, ConfigError> {
        let linear = robot.at(value)?;
        let discrete = match req.time {
            DesignTime::Discrete => Some(linear.discretise(req.sample_rate_hz)?),
            DesignTime::Continuous => None,
        };
        Ok(Self { linear, discrete })
    }

    /// (A, B, C) of the design: continuous or sampled.
    fn matrices(&self) -> (&DMatrix<f64>, &DMatrix<f64>, &DMatrix<f64>) {
        match &self.discrete {
            Some(d) => (&d.ad, &d.bd, &d.outputs.c),
            None => (&self.linear.a, &self.linear.b, &self.linear.outputs.c),
        }
    }
}

/// Poles on the stable side for `time`, named by `field`.
fn check_poles(field: &str, poles: &[Complex<f64>], time: DesignTime) -> Result<(), ConfigError> {
    let bad = poles.iter().find(|p| match time {
        // Written so that NaN parts count as bad.
        DesignTime::Continuous => p.re.is_nan() || p.im.is_nan() || p.re >= 0.0,
        DesignTime::Discrete => p.norm().is_nan() || p.norm() >= 1.0,
    });
    match (bad, time) {
        (Some(p), DesignTime::Continuous) => Err(invalid(
            field,
            format!("{p} is not in the open left half-plane (a continuous design)"),
        )),
        (Some(p), DesignTime::Discrete) => Err(invalid(
            field,
            format!("{p} is not inside the unit circle (a discrete design)"),
        )),
        (None, _) => Ok(()),
    }
}

/// K placing A − B·K at the controller poles.
fn controller(plant: &Plant, req: &LinearDesignRequest) -> Result<DMatrix<f64>, ConfigError> {
    let (a, b, _) = plant.matrices();
    Ok(place_state_feedback(a, b, &req.controller_poles)
        .map_err(|e| invalid("controller_poles", e.to_string()))?
        .gain)
}

/// An observer design.
struct ObserverGain {
    /// L (states × sensors).
    l: DMatrix<f64>,
    /// Kalman designs: the dual DARE's relative residual.
    riccati_residual: Option<f64>,
    /// Sliding mode: K_s.
    ks: Option<DMatrix<f64>>,
}

/// The observer gain, its Riccati residual and sliding-mode gain where they apply.
fn observer(plant: &Plant, req: &LinearDesignRequest) -> Result<ObserverGain, ConfigError> {
    let poles = || {
        req.observer_poles
            .as_deref()
            .ok_or_else(|| invalid("poles", "required with --observer poles"))
    };
    match (&plant.discrete, req.observer) {
        (None, DesignObserver::Poles) => {
            let (a, _, c) = plant.matrices();
            let l = place_observer(a, c, poles()?).map_err(|e| invalid("poles", e.to_string()))?;
            Ok(ObserverGain {
                l: l.gain,
                riccati_residual: None,
                ks: None,
            })
        }
        (None, other) => Err(invalid(
            "observer",
            format!(
                "a continuous design places the observer's poles (--observer poles); {} designs on the sampled model (--time discrete)",
                other.name()
            ),
        )),
        (Some(d), DesignObserver::Poles) => Ok(ObserverGain {
            l: pole_placement_gain(d, poles()?, true)
                .map_err(|e| invalid("poles", e.to_string()))?
                .0,
            riccati_residual: None,
            ks: None,
        }),
        (Some(d), kind) => {
            let g = KalmanDesign {
                noise: NoiseModel {
                    input_std: req.input_std,
                    state_variance: req.state_variance,
                },
            }
            .gains(d)
            .map_err(|e| invalid("observer", e.to_string()))?;
            let ks = match kind {
                DesignObserver::SlidingMode => Some(
                    sliding_mode_gain(d, &g.current, true, req.rho, 1.0)
                        .map_err(|e| invalid("rho", e.to_string()))?,
                ),
                _ => None,
            };
            Ok(ObserverGain {
                l: g.current,
                riccati_residual: Some(g.riccati.residual),
                ks,
            })
        }
    }
}

/// A coupled loop, continuous or sampled.
struct Coupled {
    matrix: DMatrix<f64>,
    eigenvalues: Vec<Complex<f64>>,
    /// Spectral abscissa (continuous) or radius (sampled).
    measure: f64,
}

/// The coupled loop of a design (`model`, K, L) on `truth`.
fn coupled(
    truth: &Plant,
    model: &Plant,
    k: &DMatrix<f64>,
    l: &DMatrix<f64>,
) -> Result<Coupled, ConfigError> {
    match (&truth.discrete, &model.discrete) {
        (Some(t), Some(m)) => {
            let cl = coupled_loop(t, m, k, l);
            Ok(Coupled {
                matrix: cl.matrix,
                eigenvalues: cl.eigenvalues,
                measure: cl.spectral_radius,
            })
        }
        _ => {
            let cl = continuous_loop(&truth.linear, &model.linear, k, l)
                .map_err(|e| invalid("robot", e.to_string()))?;
            Ok(Coupled {
                matrix: cl.matrix,
                eigenvalues: cl.eigenvalues,
                measure: cl.spectral_abscissa,
            })
        }
    }
}

impl LinearDesignReport {
    /// Designs and reports.
    pub fn build(robot: &StateSpaceRobot, req: &LinearDesignRequest) -> Result<Self, ConfigError> {
        let values = robot.values();
        let designed_value = match (req.at, values.as_slice()) {
            (Some(v), _) => v,
            (None, [only]) => *only,
            (None, _) => {
                return Err(invalid(
                    "at",
                    format!(
                        "the robot lists {} = {values:?}: say which to design at (--at)",
                        robot.spec().parameter
                    ),
                ));
            }
        };
        check_poles("controller_poles", &req.controller_poles, req.time)?;
        if let Some(p) = &req.observer_poles {
            check_poles("poles", p, req.time)?;
        }
        let plant = Plant::at(robot, designed_value, req)?;
        let k = controller(&plant, req)?;
        let ObserverGain {
            l,
            riccati_residual,
            ks,
        } = observer(&plant, req)?;
        let (a, b, c) = plant.matrices();
        let observer_eig: Vec<Complex<f64>> = match plant.discrete {
            Some(_) => (a - a * &l * c)
                .complex_eigenvalues()
                .iter()
                .copied()
                .collect(),
            None => (a - &l * c).complex_eigenvalues().iter().copied().collect(),
        };
        let controller_eig: Vec<Complex<f64>> =
            (a - b * &k).complex_eigenvalues().iter().copied().collect();
        let on_itself = coupled(&plant, &plant, &k, &l)?;
        let stability_map = match &req.stability_values {
            Some(v) => Some(stability_map(robot, req, v)?),
            None => None,
        };
        let outputs = &plant.linear.outputs;
        Ok(Self {
            robot: robot.spec().name.clone(),
            parameter: robot.spec().parameter.clone(),
            designed_value,
            time: match req.time {
                DesignTime::Continuous => "continuous",
                DesignTime::Discrete => "discrete",
            },
            sample_rate_hz: plant.discrete.as_ref().map(|d| d.sample_rate_hz),
            a: rows(a),
            b: rows(b),
            outputs: outputs
                .ids
                .iter()
                .enumerate()
                .map(|(i, id)| DesignOutput {
                    sensor: id.clone(),
                    c: outputs.c.row(i).iter().copied().collect(),
                    d: outputs.d[(i, 0)],
                })
                .collect(),
            observer: ObserverReport {
                kind: req.observer.name(),
                form: match req.time {
                    DesignTime::Continuous => "continuous",
                    DesignTime::Discrete => "current",
                },
                l: rows(&l),
                eigenvalues: pairs(&observer_eig),
                riccati_residual,
                ks: ks.as_ref().map(rows),
            },
            controller: ControllerReport {
                kind: "poles",
                k: k.iter().copied().collect(),
                eigenvalues: pairs(&controller_eig),
            },
            closed_loop: LoopReport {
                matrix: rows(&on_itself.matrix),
                eigenvalues: pairs(&on_itself.eigenvalues),
            },
            stability_map,
        })
    }
}

/// The coupled loop for every (designed, true) value pair.
fn stability_map(
    robot: &StateSpaceRobot,
    req: &LinearDesignRequest,
    values: &[f64],
) -> Result<LinearStabilityMap, ConfigError> {
    let plants = values
        .iter()
        .map(|&v| Plant::at(robot, v, req))
        .collect::<Result<Vec<_>, _>>()?;
    let mut value = Vec::with_capacity(values.len());
    let mut eigenvalues = Vec::with_capacity(values.len());
    for model in &plants {
        let designed = observer(model, req).and_then(|g| Ok((g.l, controller(model, req)?)));
        let mut row = Vec::with_capacity(plants.len());
        let mut eig_row = Vec::with_capacity(plants.len());
        for truth in &plants {
            let cell = designed.as_ref().ok().and_then(|(l, k_model)| {
                let k = match req.controller_on {
                    ControllerOn::Designed => Ok(k_model.clone()),
                    ControllerOn::True => controller(truth, req),
                };
                k.and_then(|k| coupled(truth, model, &k, l)).ok()
            });
            row.push(cell.as_ref().map(|c| c.measure));
            eig_row.push(cell.map_or_else(Vec::new, |c| pairs(&c.eigenvalues)));
        }
        value.push(row);
        eigenvalues.push(eig_row);
    }
    Ok(LinearStabilityMap {
        designed_values: values.to_vec(),
        true_values: values.to_vec(),
        controller_designed_on: req.controller_on.name(),
        measure: match req.time {
            DesignTime::Continuous => "spectral_abscissa",
            DesignTime::Discrete => "spectral_radius",
        },
        value,
        eigenvalues,
    })
}
