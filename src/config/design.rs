//! `flexstate design`: the discrete model, an observer gain and an LQR gain with everything
//! needed to check them independently (eigenvalues, Riccati residuals), and optionally a
//! stability map of the static design under payload error (§6.8.1). Field names are a
//! contract (README, "Design JSON").

use serde::Serialize;

use flexstate_core::control::{Design, Lqr, OutputPenalty, coupled_loop, stability_map};
use flexstate_core::estimate::{KalmanDesign, NoiseModel, pole_placement_gain, sliding_mode_gain};
use flexstate_core::model::{DiscreteModel, Measurement, ModalModel, ModelSource, SensorSpec};
use flexstate_core::nalgebra::{Complex, DMatrix};

use super::{ConfigError, rows};

/// The observer `design` builds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DesignObserver {
    /// The steady-state Kalman filter.
    Kalman,
    /// Pole placement (`--poles`).
    Poles,
    /// The Kalman gain with the Walcott–Zak switching term.
    SlidingMode,
}

impl DesignObserver {
    /// The flag's spelling.
    pub fn name(self) -> &'static str {
        match self {
            DesignObserver::Kalman => "kalman",
            DesignObserver::Poles => "poles",
            DesignObserver::SlidingMode => "sliding-mode",
        }
    }
}

/// What to design.
#[derive(Debug, Clone, PartialEq)]
pub struct DesignRequest {
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// The observer to design.
    pub observer: DesignObserver,
    /// Discrete observer poles (for `poles`).
    pub poles: Option<Vec<Complex<f64>>>,
    /// Kalman input disturbance per sample.
    pub input_std: f64,
    /// Kalman extra state variance.
    pub state_variance: f64,
    /// Sliding-mode ρ.
    pub rho: f64,
    /// LQR weights: tip acceleration², drive position², input².
    pub lqr: (f64, f64, f64),
    /// Grid of the robot's parameter (a link's payload, kg) for a stability map (designed
    /// = true grid).
    pub stability_payloads_kg: Option<Vec<f64>>,
}

/// The JSON report.
#[derive(Debug, Clone, Serialize)]
pub struct DesignReport {
    /// Robot name.
    pub robot: String,
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Ad (rows).
    pub ad: Vec<Vec<f64>>,
    /// Bd (rows).
    pub bd: Vec<Vec<f64>>,
    /// Per sensor: id, C row, D.
    pub outputs: Vec<DesignOutput>,
    /// The observer.
    pub observer: ObserverReport,
    /// The LQR.
    pub lqr: LqrReport,
    /// Eigenvalues of the coupled loop on the design model itself (controller ∪ observer).
    pub closed_loop_eigenvalues: Vec<[f64; 2]>,
    /// Stability map, if asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stability_map: Option<StabilityMapReport>,
}

/// One sensor row.
#[derive(Debug, Clone, Serialize)]
pub struct DesignOutput {
    /// Sensor id.
    pub sensor: String,
    /// C row.
    pub c: Vec<f64>,
    /// D.
    pub d: f64,
}

/// Observer design.
#[derive(Debug, Clone, Serialize)]
pub struct ObserverReport {
    /// `kalman`, `poles` or `sliding-mode`.
    pub kind: &'static str,
    /// Always `current`: ẑ(k|k) = z̄ + L(y − C z̄ − D u).
    pub form: &'static str,
    /// L (states × sensors), rows.
    pub l: Vec<Vec<f64>>,
    /// Eigenvalues of the error dynamics Ad − Ad·L·C, as [re, im].
    pub eigenvalues: Vec<[f64; 2]>,
    /// Kalman: relative residual of the dual DARE.
    pub riccati_residual: Option<f64>,
    /// Sliding mode: K_s (states × sensors), rows.
    pub ks: Option<Vec<Vec<f64>>>,
}

/// LQR design.
#[derive(Debug, Clone, Serialize)]
pub struct LqrReport {
    /// Weights: tip acceleration², drive position², input².
    pub weights: [f64; 3],
    /// K (1 × states).
    pub k: Vec<f64>,
    /// Eigenvalues of Ad − Bd·K, as [re, im].
    pub closed_loop_eigenvalues: Vec<[f64; 2]>,
    /// Relative residual of the DARE.
    pub riccati_residual: f64,
}

/// Spectral radius of the coupled loop for designed × true payloads.
#[derive(Debug, Clone, Serialize)]
pub struct StabilityMapReport {
    /// The parameter mapped: `tip_mass_kg` for a link; an imported robot's own (its values
    /// are then in the `*_payloads_kg` lists, whatever their unit).
    pub parameter: String,
    /// Payloads the static design assumes (rows), kg.
    pub designed_payloads_kg: Vec<f64>,
    /// True payloads (columns), kg.
    pub true_payloads_kg: Vec<f64>,
    /// `[designed][true]` spectral radius (≥ 1: unstable; null: design failed).
    pub spectral_radius: Vec<Vec<Option<f64>>>,
}

/// Eigenvalues as [re, im], ascending by magnitude.
pub(crate) fn pairs(v: &[Complex<f64>]) -> Vec<[f64; 2]> {
    let mut out: Vec<[f64; 2]> = v.iter().map(|z| [z.re, z.im]).collect();
    out.sort_by(|a, b| (a[0] * a[0] + a[1] * a[1]).total_cmp(&(b[0] * b[0] + b[1] * b[1])));
    out
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

/// The gains designed on one robot.
struct Designed {
    dm: DiscreteModel,
    lqr: Lqr,
    l: DMatrix<f64>,
    residual: Option<f64>,
    ks: Option<DMatrix<f64>>,
}

/// Designs observer and LQR on `modal` observed by `sensors` (all of them).
fn design_on(
    modal: &ModalModel,
    sensors: &[SensorSpec],
    req: &DesignRequest,
) -> Result<Designed, ConfigError> {
    if sensors.is_empty() {
        return Err(invalid(
            "sensors",
            "the robot has no sensors to design an observer for",
        ));
    }
    let dm = DiscreteModel::new(modal, req.sample_rate_hz, modal.outputs(sensors))?;
    let kalman = || {
        KalmanDesign {
            noise: NoiseModel {
                input_std: req.input_std,
                state_variance: req.state_variance,
            },
        }
        .gains(&dm)
        .map_err(|e| invalid("observer", e.to_string()))
    };
    let (l, residual, ks) = match req.observer {
        DesignObserver::Kalman => {
            let g = kalman()?;
            (g.current, Some(g.riccati.residual), None)
        }
        DesignObserver::SlidingMode => {
            let g = kalman()?;
            let ks = sliding_mode_gain(&dm, &g.current, true, req.rho, 1.0)
                .map_err(|e| invalid("rho", e.to_string()))?;
            (g.current, Some(g.riccati.residual), Some(ks))
        }
        DesignObserver::Poles => {
            let poles = req
                .poles
                .as_ref()
                .ok_or_else(|| invalid("poles", "required with --observer poles"))?;
            (
                pole_placement_gain(&dm, poles, true)
                    .map_err(|e| invalid("poles", e.to_string()))?
                    .0,
                None,
                None,
            )
        }
    };
    let l_len = modal.link_length_m();
    let (wa, wp, wu) = req.lqr;
    let lqr = Lqr::output_weighted(
        &dm,
        &[
            OutputPenalty {
                row: modal.output_row(Measurement::Acceleration, l_len),
                weight: wa,
            },
            OutputPenalty {
                row: modal.output_row(Measurement::Position, 0.0),
                weight: wp,
            },
        ],
        wu,
    )
    .map_err(|e| invalid("lqr", e.to_string()))?;
    Ok(Designed {
        dm,
        lqr,
        l,
        residual,
        ks,
    })
}

impl DesignReport {
    /// Designs on `source` at `value` of its parameter (a link's payload) and reports.
    pub fn build(
        source: &ModelSource,
        value: f64,
        req: &DesignRequest,
    ) -> Result<Self, ConfigError> {
        let sensors = source.sensors();
        let Designed {
            dm,
            lqr,
            l,
            residual,
            ks,
        } = design_on(&source.model_at(value)?, sensors, req)?;
        let observer_eig: Vec<Complex<f64>> = (&dm.ad - &dm.ad * &l * &dm.outputs.c)
            .complex_eigenvalues()
            .iter()
            .copied()
            .collect();
        let coupled = coupled_loop(&dm, &dm, &lqr.gain, &l);
        let stability_map = match &req.stability_payloads_kg {
            Some(payloads) => {
                let map = stability_map(
                    payloads,
                    payloads,
                    |p| -> Result<Design, ConfigError> {
                        let d = design_on(&source.model_at(p)?, sensors, req)?;
                        Ok(Design {
                            model: d.dm,
                            k: d.lqr.gain,
                            l: d.l,
                        })
                    },
                    |p| -> Result<DiscreteModel, ConfigError> {
                        let m = source.model_at(p)?;
                        Ok(DiscreteModel::new(
                            &m,
                            req.sample_rate_hz,
                            m.outputs(sensors),
                        )?)
                    },
                );
                Some(StabilityMapReport {
                    parameter: source.parameter().to_owned(),
                    designed_payloads_kg: payloads.clone(),
                    true_payloads_kg: payloads.clone(),
                    spectral_radius: map
                        .into_iter()
                        .map(|row| {
                            row.into_iter()
                                .map(|x| x.is_finite().then_some(x))
                                .collect()
                        })
                        .collect(),
                })
            }
            None => None,
        };
        Ok(Self {
            robot: source.name().to_owned(),
            sample_rate_hz: req.sample_rate_hz,
            ad: rows(&dm.ad),
            bd: rows(&dm.bd),
            outputs: dm
                .outputs
                .ids
                .iter()
                .enumerate()
                .map(|(i, id)| DesignOutput {
                    sensor: id.clone(),
                    c: dm.outputs.c.row(i).iter().copied().collect(),
                    d: dm.outputs.d[(i, 0)],
                })
                .collect(),
            observer: ObserverReport {
                kind: req.observer.name(),
                form: "current",
                l: rows(&l),
                eigenvalues: pairs(&observer_eig),
                riccati_residual: residual,
                ks: ks.as_ref().map(rows),
            },
            lqr: LqrReport {
                weights: [req.lqr.0, req.lqr.1, req.lqr.2],
                k: lqr.gain.iter().copied().collect(),
                closed_loop_eigenvalues: pairs(&lqr.closed_loop_eigenvalues),
                riccati_residual: lqr.riccati.residual,
            },
            closed_loop_eigenvalues: pairs(&coupled.eigenvalues),
            stability_map,
        })
    }
}
