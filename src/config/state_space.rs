//! The `kind = "state_space"` robot file: a user's own linear model (README, "State-space
//! robots"), and its `model` report.
//!
//! Matrices are lists of rows, as `flexstate model --json` prints them, so a python-control
//! or MATLAB model is pasted as `a = [[0, 1], [-1, 0]]`. Validation of shapes and values
//! happens once, in `flexstate_core::model::StateSpaceRobot::new`; this module only checks
//! that each matrix is rectangular, naming the ragged row.

use serde::{Deserialize, Serialize};

use flexstate_core::model::{
    LinearModel, StateSpaceRobot, StateSpaceSensor, StateSpaceSet, StateSpaceSpec,
};
use flexstate_core::nalgebra::{Complex, DMatrix};

use super::design::pairs;
use super::{ConfigError, rows};

/// A whole `kind = "state_space"` file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateSpaceConfig {
    /// Human-readable name.
    pub name: String,
    /// Always `state_space` here.
    pub kind: String,
    /// What the sets are indexed by, e.g. `mass_kg`.
    pub parameter: String,
    /// The input's unit (default `input`).
    #[serde(default = "default_input_unit")]
    pub input_unit: String,
    /// State names (default `z1`, `z2`, …).
    pub states: Option<Vec<String>>,
    /// The outputs, in C's row order.
    pub sensors: Vec<SensorConfig>,
    /// The matrix sets.
    pub sets: Vec<SetConfig>,
    /// The tip's position as a row over the states (what `simulate` compares estimates
    /// with; required there).
    pub tip_position: Option<Vec<f64>>,
}

fn default_input_unit() -> String {
    "input".into()
}

/// `[[sensors]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Id.
    pub id: String,
    /// Unit, for people (default empty).
    #[serde(default)]
    pub unit: String,
    /// White-noise density, unit/√Hz.
    pub noise_density: f64,
}

/// `[[sets]]`: one parameter value's matrices, lists of rows.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetConfig {
    /// The parameter's value.
    pub value: f64,
    /// A (states × states).
    pub a: Vec<Vec<f64>>,
    /// B (states × 1).
    pub b: Vec<Vec<f64>>,
    /// C (sensors × states).
    pub c: Vec<Vec<f64>>,
    /// D (sensors × 1).
    pub d: Vec<Vec<f64>>,
}

/// A matrix from its rows; a ragged row is named.
fn matrix(field: &str, rows: &[Vec<f64>]) -> Result<DMatrix<f64>, ConfigError> {
    let cols = rows.first().map_or(0, Vec::len);
    if let Some((i, r)) = rows.iter().enumerate().find(|(_, r)| r.len() != cols) {
        return Err(ConfigError::Invalid {
            field: format!("{field}[{i}]"),
            reason: format!("has {} entries where row 0 has {cols}", r.len()),
        });
    }
    Ok(DMatrix::from_fn(rows.len(), cols, |i, j| rows[i][j]))
}

impl TryFrom<StateSpaceConfig> for StateSpaceRobot {
    type Error = ConfigError;

    fn try_from(c: StateSpaceConfig) -> Result<Self, ConfigError> {
        let mut sets = Vec::with_capacity(c.sets.len());
        for (i, s) in c.sets.iter().enumerate() {
            let field = |m: &str| format!("sets[{i}].{m}");
            sets.push(StateSpaceSet {
                value: s.value,
                a: matrix(&field("a"), &s.a)?,
                b: matrix(&field("b"), &s.b)?,
                c: matrix(&field("c"), &s.c)?,
                d: matrix(&field("d"), &s.d)?,
            });
        }
        let n = sets.first().map_or(0, |s| s.a.nrows());
        let states = c
            .states
            .unwrap_or_else(|| (1..=n).map(|i| format!("z{i}")).collect());
        Ok(StateSpaceRobot::new(StateSpaceSpec {
            name: c.name,
            parameter: c.parameter,
            input_unit: c.input_unit,
            states,
            sensors: c
                .sensors
                .into_iter()
                .map(|s| StateSpaceSensor {
                    id: s.id,
                    unit: s.unit,
                    noise_density: s.noise_density,
                })
                .collect(),
            sets,
            tip_position: c.tip_position,
        })?)
    }
}

/// `model --json` of a state-space robot.
#[derive(Debug, Clone, Serialize)]
pub struct StateSpaceModelReport {
    /// Robot name.
    pub robot: String,
    /// `state_space`.
    pub kind: &'static str,
    /// What the sets are indexed by.
    pub parameter: String,
    /// Unit of u.
    pub input_unit: String,
    /// State names in order.
    pub state: Vec<String>,
    /// Per set, ascending by value.
    pub sets: Vec<SetReport>,
}

/// One set: its poles and matrices.
#[derive(Debug, Clone, Serialize)]
pub struct SetReport {
    /// The parameter's value.
    pub value: f64,
    /// Eigenvalues of A as [re, im], ascending by magnitude.
    pub poles: Vec<[f64; 2]>,
    /// Per complex pair (Im > 0): |λ|/2π, Hz.
    pub natural_frequencies_hz: Vec<f64>,
    /// Per complex pair: −Re λ/|λ|.
    pub damping_ratios: Vec<f64>,
    /// A, B and the sensor rows.
    pub state_space: MatricesReport,
    /// Zero-order-hold model, when a sample rate was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub discrete: Option<super::model::DiscreteReport>,
}

/// ż = A z + B u and one output row per sensor (the link report's `state_space` without
/// locations).
#[derive(Debug, Clone, Serialize)]
pub struct MatricesReport {
    /// A, rows.
    pub a: Vec<Vec<f64>>,
    /// B, rows.
    pub b: Vec<Vec<f64>>,
    /// Sensor outputs in file order.
    pub outputs: Vec<SensorRowReport>,
}

/// y = c·z + d·u for one sensor.
#[derive(Debug, Clone, Serialize)]
pub struct SensorRowReport {
    /// Sensor id.
    pub sensor: String,
    /// Its unit.
    pub unit: String,
    /// C row.
    pub c: Vec<f64>,
    /// D.
    pub d: f64,
}

fn set_report(
    robot: &StateSpaceRobot,
    m: &LinearModel,
    sample_rate_hz: Option<f64>,
) -> Result<SetReport, ConfigError> {
    let poles = m.poles();
    let oscillatory: Vec<&Complex<f64>> = poles.iter().filter(|p| p.im > 0.0).collect();
    let discrete = match sample_rate_hz {
        Some(rate) => {
            let d = m.discretise(rate)?;
            Some(super::model::DiscreteReport {
                sample_rate_hz: rate,
                ad: rows(&d.ad),
                bd: rows(&d.bd),
            })
        }
        None => None,
    };
    Ok(SetReport {
        value: m.parameter_value,
        poles: pairs(&poles),
        natural_frequencies_hz: oscillatory
            .iter()
            .map(|p| p.norm() / std::f64::consts::TAU)
            .collect(),
        // `+ 0.0` turns an undamped mode's −0 into 0.
        damping_ratios: oscillatory.iter().map(|p| -p.re / p.norm() + 0.0).collect(),
        state_space: MatricesReport {
            a: rows(&m.a),
            b: rows(&m.b),
            outputs: robot
                .spec()
                .sensors
                .iter()
                .enumerate()
                .map(|(i, s)| SensorRowReport {
                    sensor: s.id.clone(),
                    unit: s.unit.clone(),
                    c: m.outputs.c.row(i).iter().copied().collect(),
                    d: m.outputs.d[(i, 0)],
                })
                .collect(),
        },
        discrete,
    })
}

impl StateSpaceModelReport {
    /// Reports every set of `robot`; `sample_rate_hz` adds each set's ZOH model.
    pub fn build(
        robot: &StateSpaceRobot,
        sample_rate_hz: Option<f64>,
    ) -> Result<Self, ConfigError> {
        let spec = robot.spec();
        let sets = robot
            .values()
            .into_iter()
            .map(|v| set_report(robot, &robot.at(v)?, sample_rate_hz))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            robot: spec.name.clone(),
            kind: "state_space",
            parameter: spec.parameter.clone(),
            input_unit: spec.input_unit.clone(),
            state: spec.states.clone(),
            sets,
        })
    }

    /// The readable table `flexstate model` prints.
    pub fn table(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} (state space, {} states, input in {}, sensors {})",
            self.robot,
            self.state.len(),
            self.input_unit,
            self.sets[0]
                .state_space
                .outputs
                .iter()
                .map(|o| o.sensor.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
        for set in &self.sets {
            let _ = writeln!(s, "\n{} = {}", self.parameter, set.value);
            let _ = writeln!(
                s,
                "  poles: {}",
                set.poles
                    .iter()
                    .map(|[re, im]| format!("{re:.6}{im:+.6}i"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            for (f, z) in set.natural_frequencies_hz.iter().zip(&set.damping_ratios) {
                let _ = writeln!(s, "  mode {f:>12.6} Hz   ζ = {z:.6}");
            }
        }
        s
    }
}
