//! What `flexstate simulate` and `POST /api/v1/simulations` answer: the run's JSON report
//! (its field names are a contract: README, "Simulation JSON") and the CSV of every sample.

use super::*;

/// The JSON report of a run.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SimulationReport {
    /// Scenario name.
    pub scenario: String,
    /// Truth payload at the start, kg.
    pub truth_payload_kg: f64,
    /// Controller kind.
    pub controller: ControllerKind,
    /// Per estimator: name, modelled payload, observer, tip errors.
    pub estimators: Vec<EstimatorReport>,
    /// Longest §6.6.1 settle time over the moves, s (`null` if a move never settled).
    pub settle_time_s: Option<f64>,
    /// Σ (motion + settle time) over the moves, s (`null` if a move never settled).
    pub cycle_time_s: Option<f64>,
    /// Whether every signal stayed finite and bounded.
    pub stable: bool,
    /// LQR only: spectral radius of Ad − Bd·K on the controller's model.
    pub design_closed_loop_radius: Option<f64>,
    /// Scheduled LQR: Appendix A's slow-variation bound between neighbouring candidates.
    pub scheduling_variation: Option<f64>,
    /// Per move.
    pub moves: Vec<MoveReport>,
    /// Residual vibration (RMS tip acceleration over each dwell), m/s², per move; null for a
    /// dwell the run did not complete (it went unstable).
    pub residual_vibration_rms_m_s2: Vec<Option<f64>>,
    /// Payload estimate of the first payload-estimating estimator, [t_s, kg] every 10 ms.
    pub payload_estimate_kg: Vec<[f64; 2]>,
    /// That estimator's payload at the end of each move's dwell, kg.
    pub selected_at_end_of_moves_kg: Vec<Option<f64>>,
    /// Samples simulated.
    pub samples: usize,
}

/// One estimator's result.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct EstimatorReport {
    /// Name.
    pub name: String,
    /// Modelled payload, kg.
    pub model_payload_kg: f64,
    /// Observer kind.
    pub observer: ObserverKind,
    /// RMS tip-position error, m.
    pub tip_rms_error_m: f64,
    /// Peak tip-position error, m.
    pub tip_peak_error_m: f64,
    /// Samples refused.
    pub rejected_samples: usize,
    /// Final payload estimate, kg (payload-estimating observers only).
    pub final_payload_kg: Option<f64>,
    /// Final estimate of every identified parameter, by key (e.g. `cart_damping_n_s_m`).
    pub final_parameters: std::collections::BTreeMap<String, f64>,
    /// Id of the sensor a bank excluded as faulty, if any.
    pub excluded_sensor: Option<String>,
    /// Times a moving bank re-centred its grid.
    pub regrids: usize,
}

/// One move's result.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct MoveReport {
    /// Start of motion, s.
    pub start_s: f64,
    /// End of motion (and shaping), s.
    pub end_s: f64,
    /// Target.
    pub target: f64,
    /// §6.6.1 settle time after the motion, s.
    pub settle_time_s: Option<f64>,
    /// RMS tip acceleration over the dwell, m/s² (null if the run stopped before its end).
    pub residual_vibration_rms_m_s2: Option<f64>,
    /// 5 % settle time of the tip position, s.
    pub settle_5pct_s: Option<f64>,
    /// Log-decrement damping ratio (§5.6).
    pub damping_ratio: Option<f64>,
}

impl SimulationReport {
    /// Builds the report of `result` for scenario `c` run as `spec`.
    pub fn new(c: &ScenarioConfig, spec: &RunSpec, result: &RunResult) -> Self {
        let first_payload = result
            .trace
            .payload_estimate_kg
            .iter()
            .position(|p| !p.is_empty());
        Self {
            scenario: c.name.clone(),
            truth_payload_kg: spec.truth.value(),
            controller: c.controller.kind,
            estimators: result
                .estimators
                .iter()
                .zip(&c.estimators)
                .zip(&spec.estimators)
                .map(|((m, ec), es)| EstimatorReport {
                    name: m.name.clone(),
                    model_payload_kg: es.value,
                    observer: ec.observer,
                    tip_rms_error_m: m.tip_rms_error_m,
                    tip_peak_error_m: m.tip_peak_error_m,
                    rejected_samples: m.rejected_samples,
                    final_payload_kg: m.final_payload_kg,
                    final_parameters: m
                        .final_parameters
                        .iter()
                        .map(|(k, v)| ((*k).to_string(), *v))
                        .collect(),
                    excluded_sensor: m
                        .excluded_sensor
                        .map(|k| spec.truth.sensor_ids()[k].to_owned()),
                    regrids: m.regrids,
                })
                .collect(),
            settle_time_s: result.settle_time_s,
            cycle_time_s: result.cycle_time_s,
            stable: result.stable,
            design_closed_loop_radius: result.design_closed_loop_radius,
            scheduling_variation: result.scheduling_variation,
            residual_vibration_rms_m_s2: result
                .moves
                .iter()
                .map(|m| Some(m.residual_vibration_rms_m_s2).filter(|v| v.is_finite()))
                .collect(),
            payload_estimate_kg: first_payload
                .map(|i| {
                    let p = &result.trace.payload_estimate_kg[i];
                    let step = ((spec.sample_rate_hz / 100.0).round() as usize).max(1);
                    (0..p.len())
                        .step_by(step)
                        .map(|k| [result.trace.t_s[k], p[k]])
                        .collect()
                })
                .unwrap_or_default(),
            selected_at_end_of_moves_kg: first_payload
                .map(|i| {
                    result
                        .moves
                        .iter()
                        .map(|m| m.payload_at_end_kg[i])
                        .collect()
                })
                .unwrap_or_default(),
            moves: result
                .moves
                .iter()
                .map(|m| MoveReport {
                    start_s: m.start_s,
                    end_s: m.end_s,
                    target: m.target,
                    settle_time_s: m.settle_time_s,
                    residual_vibration_rms_m_s2: Some(m.residual_vibration_rms_m_s2)
                        .filter(|v| v.is_finite()),
                    settle_5pct_s: m.settle_5pct_s,
                    damping_ratio: m.damping_ratio,
                })
                .collect(),
            samples: result.trace.t_s.len(),
        }
    }
}

/// The trace as CSV: t_s, reference, command, tip_true_m, tip_acceleration_m_s2, payload_kg,
/// then `tip_est_NAME` per estimator and `payload_est_NAME` per payload-estimating one.
pub fn trace_csv(spec: &RunSpec, result: &RunResult) -> String {
    let t = &result.trace;
    let mut s = String::from("t_s,reference,command,tip_true_m,tip_acceleration_m_s2,payload_kg");
    let clean = |n: &str| n.replace([',', '\n', '"'], "_");
    for e in &spec.estimators {
        s.push_str(",tip_est_");
        s.push_str(&clean(&e.name));
    }
    for (e, p) in spec.estimators.iter().zip(&t.payload_estimate_kg) {
        if !p.is_empty() {
            s.push_str(",payload_est_");
            s.push_str(&clean(&e.name));
        }
    }
    s.push('\n');
    for k in 0..t.t_s.len() {
        s.push_str(&format!(
            "{:.6},{:.9},{:.9},{:.9},{:.6},{:.6}",
            t.t_s[k],
            t.reference[k],
            t.command[k],
            t.tip_true_m[k],
            t.tip_acceleration_m_s2[k],
            t.payload_kg[k]
        ));
        for est in &t.tip_estimate_m {
            s.push_str(&format!(",{:.9}", est[k]));
        }
        for p in t.payload_estimate_kg.iter().filter(|p| !p.is_empty()) {
            s.push_str(&format!(",{:.6}", p[k]));
        }
        s.push('\n');
    }
    s
}
