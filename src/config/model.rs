//! The derived-model report: what `flexstate model --json` prints (and, later,
//! `GET /api/v1/robots/{id}/model` returns).
//!
//! Field names are a public contract (README, "Model JSON"): `natural_frequencies_hz`,
//! `damped_frequencies_hz`, `damping_ratios`, `mode_labels`, `clamped_frequencies_hz`,
//! `state_space` {`a`, `b`, `outputs`: [{`sensor`, `c`, `d`}]}. Matrices are lists of rows.

use serde::Serialize;
use utoipa::ToSchema;

use super::rows;
use flexstate_core::model::convergence::{TRUNCATION_WARNING, frequency_changes};
use flexstate_core::model::{
    ChainRobot, DiscreteModel, DriveSpec, ImportedInput, ModalModel, ModalRobot, ModelError,
    ModelSource, Robot, RotaryInput, SensorSpec,
};

/// Everything the modeling core derives from a robot description.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ModelReport {
    /// Robot name.
    pub robot: String,
    /// `gantry`, `rotary`, `modal` or `chain`.
    pub kind: &'static str,
    /// What the input u is, in words.
    pub input: &'static str,
    /// Unit of u.
    pub input_unit: &'static str,
    /// `tmm`, `polynomial` or `imported`.
    pub basis: &'static str,
    /// Number of shape functions (imported: of stations).
    pub basis_functions: usize,
    /// State names in order: η₁…η_n then their rates.
    pub state: Vec<String>,
    /// Undamped natural frequencies, Hz, ascending.
    pub natural_frequencies_hz: Vec<f64>,
    /// Damped frequencies from the eigenvalues of A, Hz (0 when overdamped).
    pub damped_frequencies_hz: Vec<f64>,
    /// Damping ratios (`null` for a rigid-body mode).
    pub damping_ratios: Vec<Option<f64>>,
    /// `rigid_body`, `drive`, `beam_1`, `beam_2`, …
    pub mode_labels: Vec<String>,
    /// Truncation: the relative change of each mode's undamped frequency from the model
    /// with one beam mode fewer (`null` for the newest mode, and with one beam mode).
    pub frequency_changes: Vec<Option<f64>>,
    /// Set when a mode moved by more than 0.1 % as the last beam mode was added: more
    /// modes (`basis.modes`, or `basis.accuracy`) would still change it.
    pub truncation_warning: Option<String>,
    /// TMM frequencies of the link clamped at its base with its payload, Hz.
    pub clamped_frequencies_hz: Vec<f64>,
    /// The same clamped link through the assumed-modes model with this basis, Hz (how good
    /// the basis is: Table 2).
    pub clamped_amm_frequencies_hz: Vec<f64>,
    /// Continuous state space.
    pub state_space: StateSpaceReport,
    /// Zero-order-hold model, when a sample rate was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub discrete: Option<DiscreteReport>,
}

/// ż = A z + B u and one output row per sensor.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StateSpaceReport {
    /// A (2n × 2n), rows.
    pub a: Vec<Vec<f64>>,
    /// B (2n × 1), rows.
    pub b: Vec<Vec<f64>>,
    /// Sensor outputs in configuration order.
    pub outputs: Vec<OutputReport>,
}

/// y = c·z + d·u for one sensor.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct OutputReport {
    /// Sensor id.
    pub sensor: String,
    /// `accelerometer`, `strain` or `position`.
    pub kind: &'static str,
    /// Location along the link, m.
    pub location_m: f64,
    /// Measurement unit.
    pub unit: &'static str,
    /// C row (2n).
    pub c: Vec<f64>,
    /// D.
    pub d: f64,
}

/// `x[k+1] = Ad·x[k] + Bd·u[k]`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct DiscreteReport {
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Ad, rows.
    pub ad: Vec<Vec<f64>>,
    /// Bd, rows.
    pub bd: Vec<Vec<f64>>,
}

impl ModelReport {
    /// Reports `m` with `sensors`; the fields that only a link has (truncation, clamped
    /// frequencies) are left empty and `kind`, `input` and `basis` unset.
    fn of_model(
        name: &str,
        m: &ModalModel,
        sensors: &[SensorSpec],
        sample_rate_hz: Option<f64>,
    ) -> Result<Self, ModelError> {
        let freqs = m.frequencies();
        let n = m.modes();
        let outputs = sensors
            .iter()
            .map(|s: &SensorSpec| {
                let row = m.sensor_row(s);
                OutputReport {
                    sensor: s.id.clone(),
                    kind: s.kind.name(),
                    location_m: s.location_m,
                    unit: s.kind.unit(),
                    c: row.c.iter().copied().collect(),
                    d: row.d,
                }
            })
            .collect();
        let discrete = match sample_rate_hz {
            Some(rate) => {
                let d = DiscreteModel::new(m, rate, m.outputs(sensors))?;
                Some(DiscreteReport {
                    sample_rate_hz: rate,
                    ad: rows(&d.ad),
                    bd: rows(&d.bd),
                })
            }
            None => None,
        };
        Ok(ModelReport {
            robot: name.to_owned(),
            kind: "",
            input: "",
            input_unit: m.input_unit(),
            basis: "",
            basis_functions: 0,
            state: (1..=n)
                .map(|i| format!("eta_{i}"))
                .chain((1..=n).map(|i| format!("eta_dot_{i}")))
                .collect(),
            natural_frequencies_hz: freqs.iter().map(|f| f.undamped_hz).collect(),
            damped_frequencies_hz: freqs.iter().map(|f| f.damped_hz).collect(),
            damping_ratios: freqs.iter().map(|f| f.damping_ratio).collect(),
            mode_labels: freqs.iter().map(|f| f.label.key()).collect(),
            frequency_changes: vec![None; n],
            truncation_warning: None,
            clamped_frequencies_hz: Vec::new(),
            clamped_amm_frequencies_hz: Vec::new(),
            state_space: StateSpaceReport {
                a: rows(m.a()),
                b: rows(m.b()),
                outputs,
            },
            discrete,
        })
    }

    /// Builds the model of `robot` and reports it; `sample_rate_hz` adds the ZOH model.
    pub fn build(
        robot: &Robot,
        sample_rate_hz: Option<f64>,
    ) -> Result<(Self, ModalModel), ModelError> {
        let m = ModalModel::new(robot)?;
        let mut report = Self::of_model(&robot.spec().name, &m, robot.sensors(), sample_rate_hz)?;
        let basis_functions = m
            .basis()
            .ok_or_else(|| ModelError::Numerical("a link model without its basis".into()))?;
        report.kind = match robot.drive() {
            DriveSpec::Gantry { .. } => "gantry",
            DriveSpec::Rotary { .. } => "rotary",
        };
        report.input = input_name(robot.drive());
        report.basis = match robot.spec().basis {
            flexstate_core::model::BasisSpec::Tmm { .. } => "tmm",
            flexstate_core::model::BasisSpec::Polynomial { .. } => "polynomial",
        };
        report.basis_functions = basis_functions.len();
        let changes = frequency_changes(robot)?;
        let worst = m
            .frequencies()
            .iter()
            .zip(&changes)
            .filter_map(|(f, c)| c.map(|c| (f, c)))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        report.truncation_warning = worst.filter(|(_, c)| *c > TRUNCATION_WARNING).map(|(f, c)| {
            format!(
                "the {} moved {:.2} % when beam mode {} was added: the model is not converged there; keep more modes (basis.modes) or set basis.accuracy",
                f.label.describe(m.rigid()),
                100.0 * c,
                robot.spec().beam_modes
            )
        });
        report.frequency_changes = changes;
        report.clamped_frequencies_hz = m.clamped_frequencies_hz();
        report.clamped_amm_frequencies_hz =
            ModalModel::clamped_amm_frequencies_hz(robot, basis_functions)?;
        Ok((report, m))
    }

    /// The report of any model source: a link's own model, or an imported robot's at
    /// `value` (default its lowest listed value, `ModelSource::reference_value`).
    pub fn of_source(
        source: &ModelSource,
        value: Option<f64>,
        sample_rate_hz: Option<f64>,
    ) -> Result<(Self, ModalModel), ModelError> {
        match source {
            ModelSource::Link(r) => Self::build(r, sample_rate_hz),
            ModelSource::Imported(r) => {
                Self::build_imported(r, value.unwrap_or(source.reference_value()), sample_rate_hz)
            }
            ModelSource::Chain(r) => Self::build_chain(r, sample_rate_hz),
        }
    }

    /// The model of a chain at its configured pose and payload (`kind` `chain`, `basis`
    /// `tmm`: the clamped chain's modes, listed in `clamped_frequencies_hz`).
    pub fn build_chain(
        robot: &ChainRobot,
        sample_rate_hz: Option<f64>,
    ) -> Result<(Self, ModalModel), ModelError> {
        let m = robot.model_at(robot.spec().tip.mass_kg)?;
        let mut report = Self::of_model(&robot.spec().name, &m, robot.sensors(), sample_rate_hz)?;
        report.kind = "chain";
        report.input = input_name(&robot.spec().drive);
        report.basis = "tmm";
        report.basis_functions = robot.spec().modes;
        report.clamped_frequencies_hz = robot.clamped_frequencies_hz()?;
        Ok((report, m))
    }

    /// The model of an imported robot at `value` of its parameter (`kind` `modal`,
    /// `basis` `imported`, `basis_functions` its station count).
    pub fn build_imported(
        robot: &ModalRobot,
        value: f64,
        sample_rate_hz: Option<f64>,
    ) -> Result<(Self, ModalModel), ModelError> {
        let m = robot.model_at(value)?;
        let mut report = Self::of_model(&robot.spec().name, &m, robot.sensors(), sample_rate_hz)?;
        report.kind = "modal";
        report.input = match robot.spec().input {
            ImportedInput::BeltDisplacement => "belt displacement",
            ImportedInput::MotorAngle => "motor angle",
            ImportedInput::HubTorque => "hub torque",
        };
        report.basis = "imported";
        report.basis_functions = m.stations().map_or(0, |s| s.locations_m().len());
        Ok((report, m))
    }
}

/// What a drive's input u is, for the report.
fn input_name(drive: &DriveSpec) -> &'static str {
    match drive {
        DriveSpec::Gantry { .. } => "belt displacement",
        DriveSpec::Rotary {
            input: RotaryInput::Torque,
            ..
        } => "hub torque",
        DriveSpec::Rotary { .. } => "motor angle",
    }
}
