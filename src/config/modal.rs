//! The `kind = "modal"` robot file: modes imported from a finite-element model (README,
//! "Imported modal robots"), and the export of a link robot into one
//! (`flexstate model --export-modal`).
//!
//! The layout is this crate's own (TOML or JSON): per set the frequencies, damping, modal
//! input gains and, per station, each mode's value, slope and curvature. A Nastran or
//! Abaqus frequency-and-participation table is not read directly: its participation factors
//! are for a base excitation along the model's global axes, not the gain of a belt or hub
//! input, and its mode shapes come from separate node tables keyed by node numbers, with a
//! normalisation the user chooses. Converting needs the user's mapping of nodes to stations
//! and of the drive to a load vector (ΦᵀQ), so it is left to the user (the README lists
//! the steps).
//! Validation happens once, in `flexstate_core::model::ModalRobot::new`.

use serde::{Deserialize, Serialize};

use flexstate_core::model::imported::{ImportedInput, ModalDamping, ModalSet, Station};
use flexstate_core::model::{ModalRobot, ModalRobotSpec, ModeLabel};
use flexstate_core::nalgebra::DMatrix;

use super::ConfigError;
use super::robot::{SensorConfig, sensor_specs};

/// A whole `kind = "modal"` file.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ModalConfig {
    /// Human-readable name.
    pub name: String,
    /// Always `modal` here.
    pub kind: String,
    /// What the sets are indexed by; `tip_mass_kg` (or another bank parameter key) lets a
    /// bank's axis run over it.
    pub parameter: String,
    /// `belt_displacement` (m), `motor_angle` (rad) or `hub_torque` (N·m).
    pub input: InputConfig,
    /// Per mode: `rigid_body`, `drive`, `beam_1`, … (default: 0 Hz is the rigid-body mode,
    /// the rest beam modes in order).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<Vec<String>>,
    /// Sensors, each at a station (a strain gauge needs `distance_from_neutral_axis_m`).
    #[serde(default)]
    pub sensors: Vec<SensorConfig>,
    /// The modes at each parameter value.
    pub sets: Vec<SetConfig>,
}

/// The input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InputConfig {
    /// A belt (pulley) displacement driving a cart, m.
    BeltDisplacement,
    /// A motor angle through a joint spring, rad.
    MotorAngle,
    /// A hub torque, N·m.
    HubTorque,
}

/// `[[sets]]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SetConfig {
    /// The parameter's value.
    pub value: f64,
    /// Undamped natural frequencies, Hz.
    pub frequencies_hz: Vec<f64>,
    /// Damping ratios (modal damping), or
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub damping_ratios: Option<Vec<f64>>,
    /// the full modal damping matrix Ĉ = ΦᵀCΦ, 1/s, rows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub modal_damping: Option<Vec<Vec<f64>>>,
    /// Modal input gains ΦᵀQ.
    pub input_gains: Vec<f64>,
    /// Shapes, base (0 m) to tip.
    pub stations: Vec<StationConfig>,
}

/// `[[sets.stations]]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StationConfig {
    /// Distance from the base, m.
    pub location_m: f64,
    /// Per mode: displacement per unit modal coordinate.
    pub value: Vec<f64>,
    /// Per mode: slope.
    pub slope: Vec<f64>,
    /// Per mode: curvature, 1/m.
    pub curvature: Vec<f64>,
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

impl TryFrom<ModalConfig> for ModalRobot {
    type Error = ConfigError;

    fn try_from(c: ModalConfig) -> Result<Self, ConfigError> {
        let labels = match &c.labels {
            Some(keys) => Some(
                keys.iter()
                    .enumerate()
                    .map(|(i, k)| {
                        ModeLabel::from_key(k).ok_or_else(|| {
                            invalid(
                                &format!("labels[{i}]"),
                                format!("'{k}': expected rigid_body, drive or beam_<k>"),
                            )
                        })
                    })
                    .collect::<Result<Vec<_>, _>>()?,
            ),
            None => None,
        };
        let mut sets = Vec::with_capacity(c.sets.len());
        for (i, s) in c.sets.into_iter().enumerate() {
            let damping = match (s.damping_ratios, s.modal_damping) {
                (Some(z), None) => ModalDamping::Ratios(z),
                (None, Some(rows)) => {
                    let n = rows.len();
                    if let Some((r, row)) = rows.iter().enumerate().find(|(_, r)| r.len() != n) {
                        return Err(invalid(
                            &format!("sets[{i}].modal_damping[{r}]"),
                            format!("has {} entries; Ĉ is {n} × {n}", row.len()),
                        ));
                    }
                    ModalDamping::Matrix(DMatrix::from_fn(n, n, |r, k| rows[r][k]))
                }
                _ => {
                    return Err(invalid(
                        &format!("sets[{i}]"),
                        "give damping_ratios or modal_damping (one of them)",
                    ));
                }
            };
            sets.push(ModalSet {
                value: s.value,
                frequencies_hz: s.frequencies_hz,
                damping,
                input_gains: s.input_gains,
                stations: s
                    .stations
                    .into_iter()
                    .map(|st| Station {
                        location_m: st.location_m,
                        value: st.value,
                        slope: st.slope,
                        curvature: st.curvature,
                    })
                    .collect(),
            });
        }
        Ok(ModalRobot::new(ModalRobotSpec {
            name: c.name,
            parameter: c.parameter,
            input: match c.input {
                InputConfig::BeltDisplacement => ImportedInput::BeltDisplacement,
                InputConfig::MotorAngle => ImportedInput::MotorAngle,
                InputConfig::HubTorque => ImportedInput::HubTorque,
            },
            labels,
            sensors: sensor_specs(&c.sensors, None)?,
            sets,
        })?)
    }
}

impl From<&ModalRobotSpec> for ModalConfig {
    /// The file that reads back as `spec` (numbers printed to the last bit).
    fn from(spec: &ModalRobotSpec) -> Self {
        let rows = |m: &DMatrix<f64>| super::rows(m);
        Self {
            name: spec.name.clone(),
            kind: "modal".into(),
            parameter: spec.parameter.clone(),
            input: match spec.input {
                ImportedInput::BeltDisplacement => InputConfig::BeltDisplacement,
                ImportedInput::MotorAngle => InputConfig::MotorAngle,
                ImportedInput::HubTorque => InputConfig::HubTorque,
            },
            labels: spec
                .labels
                .as_ref()
                .map(|l| l.iter().map(ModeLabel::key).collect()),
            sensors: spec.sensors.iter().map(SensorConfig::from).collect(),
            sets: spec
                .sets
                .iter()
                .map(|s| SetConfig {
                    value: s.value,
                    frequencies_hz: s.frequencies_hz.clone(),
                    damping_ratios: match &s.damping {
                        ModalDamping::Ratios(z) => Some(z.clone()),
                        ModalDamping::Matrix(_) => None,
                    },
                    modal_damping: match &s.damping {
                        ModalDamping::Matrix(c) => Some(rows(c)),
                        ModalDamping::Ratios(_) => None,
                    },
                    input_gains: s.input_gains.clone(),
                    stations: s
                        .stations
                        .iter()
                        .map(|st| StationConfig {
                            location_m: st.location_m,
                            value: st.value.clone(),
                            slope: st.slope.clone(),
                            curvature: st.curvature.clone(),
                        })
                        .collect(),
                })
                .collect(),
        }
    }
}
