//! The truth a simulated run measures, for each robot kind a model source can be
//! (`model::ModelSource`):
//!
//! - a link: [`Plant`], its own generalised coordinates and basis (§5.5.2);
//! - an imported modal robot: its own modal model at the truth's parameter value, sampled
//!   exactly with the input held. An imported model is all that is known of such a robot,
//!   so the truth is the estimators' model family (their error is the parameter, the noise
//!   and the design, not unmodelled dynamics), and a payload event is refused: the modal
//!   coordinates of two sets are not the same coordinates, so the state cannot carry over;
//! - a chain: [`ChainPlant`] (pose-independent coordinates, more modes per link than the
//!   estimators'), each joint following its [`JointMotion`];
//! - a state-space robot: its own A, B, C, D at the truth's value (the user's model is the
//!   truth, as for an import), its tip the file's `tip_position` row; a parameter event
//!   moves to another value with the state kept (the sets share their coordinates: the
//!   premise of interpolating them).
//!
//! Noise is each sensor's density over the Nyquist band for every kind; the encoder's
//! resolution quantises the measured input (and a link's position sensors).

use nalgebra::DVector;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::chain_plant::ChainPlant;
use super::plant::{Plant, SensorNoise, measure_outputs};
use crate::model::{
    ChainRobot, Description, DiscreteModel, Measurement, ModalModel, ModalRobot, ModelError,
    ModelSource, OutputRow, Robot, SensorSpec, StateSpaceRobot,
};

/// A chain's joint during a run: held at `from_rad`, or, with a period, swinging from it to
/// `to_rad` and back over each `period_s` (a 1 − cos profile).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointMotion {
    /// Angle at the start (and the end of each period), rad.
    pub from_rad: f64,
    /// Angle at the middle of each period, rad.
    pub to_rad: f64,
    /// Period of the swing, s; `None`: held.
    pub period_s: Option<f64>,
}

impl JointMotion {
    /// The angle at `t_s`.
    pub fn at(&self, t_s: f64) -> f64 {
        match self.period_s {
            None => self.from_rad,
            Some(p) => {
                let s = 0.5 * (1.0 - (std::f64::consts::TAU * t_s / p).cos());
                self.from_rad + (self.to_rad - self.from_rad) * s
            }
        }
    }
}

/// The truth of a run.
#[derive(Debug, Clone, PartialEq)]
pub enum Truth {
    /// A gantry or rotary link, at its description's payload.
    Link(Robot),
    /// An imported modal robot at `value` of its parameter.
    Imported {
        /// The robot.
        robot: ModalRobot,
        /// The truth's parameter value (within the robot's sets).
        value: f64,
    },
    /// A chain robot at its description's payload, simulated with `modes_per_link` modes
    /// per link, its joints following `joints`.
    Chain {
        /// The robot.
        robot: ChainRobot,
        /// Modes per link of the truth (`model::chain_lpv`).
        modes_per_link: usize,
        /// Each joint's angle over the run, base outward.
        joints: Vec<JointMotion>,
    },
    /// A state-space robot at `value` of its parameter (it must name `tip_position`).
    StateSpace {
        /// The robot.
        robot: StateSpaceRobot,
        /// The truth's parameter value (within the robot's sets).
        value: f64,
    },
}

impl Truth {
    /// The ids of the sensors measured, in order.
    pub fn sensor_ids(&self) -> Vec<&str> {
        fn ids(s: &[SensorSpec]) -> Vec<&str> {
            s.iter().map(|s| s.id.as_str()).collect()
        }
        match self {
            Truth::Link(r) => ids(r.sensors()),
            Truth::Imported { robot, .. } => ids(robot.sensors()),
            Truth::Chain { robot, .. } => ids(robot.sensors()),
            Truth::StateSpace { robot, .. } => {
                robot.spec().sensors.iter().map(|s| s.id.as_str()).collect()
            }
        }
    }

    /// The truth's parameter value at the start: the payload, or an imported robot's value.
    pub fn value(&self) -> f64 {
        match self {
            Truth::Link(r) => r.tip().mass_kg,
            Truth::Imported { value, .. } => *value,
            Truth::Chain { robot, .. } => robot.spec().tip.mass_kg,
            Truth::StateSpace { value, .. } => *value,
        }
    }

    /// The description an estimator of this truth builds on (its own).
    pub fn description(&self) -> Description {
        match self {
            Truth::Link(r) => Description::Modal(ModelSource::Link(r.clone())),
            Truth::Imported { robot, .. } => {
                Description::Modal(ModelSource::Imported(robot.clone()))
            }
            Truth::Chain { robot, .. } => Description::Modal(ModelSource::Chain(robot.clone())),
            Truth::StateSpace { robot, .. } => Description::StateSpace(robot.clone()),
        }
    }
}

/// A state-space robot simulated at one parameter value.
#[derive(Debug, Clone)]
pub(super) struct LinearPlant {
    robot: StateSpaceRobot,
    value: f64,
    sample_rate_hz: f64,
    sampled: DiscreteModel,
    tip: OutputRow,
    tip_acceleration: OutputRow,
    z: DVector<f64>,
    noise: SensorNoise,
    rng: ChaCha8Rng,
}

/// A state-space robot's sampled model at `value`, its tip's position and acceleration rows.
fn linear_at(
    robot: &StateSpaceRobot,
    value: f64,
    sample_rate_hz: f64,
) -> Result<(DiscreteModel, OutputRow, OutputRow), ModelError> {
    let m = robot.at(value)?;
    let row = robot.spec().tip_position.clone().ok_or_else(|| {
        ModelError::inconsistent(
            "tip_position",
            "a state-space robot needs its tip as a row over the states to be simulated",
        )
    })?;
    let c = nalgebra::RowDVector::from_vec(row);
    // The tip's acceleration: d²/dt² (c·z) = c·A²·z + c·A·B·u.
    let acceleration = OutputRow {
        c: &c * &m.a * &m.a,
        d: (&c * &m.a * &m.b)[0],
    };
    Ok((
        m.discretise(sample_rate_hz)?,
        OutputRow { c, d: 0.0 },
        acceleration,
    ))
}

impl LinearPlant {
    fn new(
        robot: &StateSpaceRobot,
        value: f64,
        sample_rate_hz: f64,
        noise: SensorNoise,
    ) -> Result<Self, ModelError> {
        let (sampled, tip, tip_acceleration) = linear_at(robot, value, sample_rate_hz)?;
        Ok(Self {
            robot: robot.clone(),
            value,
            sample_rate_hz,
            z: DVector::zeros(robot.spec().states.len()),
            sampled,
            tip,
            tip_acceleration,
            noise,
            rng: ChaCha8Rng::seed_from_u64(noise.seed),
        })
    }

    /// Moves to the model at `value`; the state is kept.
    fn set_value(&mut self, value: f64) -> Result<(), ModelError> {
        (self.sampled, self.tip, self.tip_acceleration) =
            linear_at(&self.robot, value, self.sample_rate_hz)?;
        self.value = value;
        Ok(())
    }

    /// At rest under the held input `u`: z = −A⁻¹·B·u.
    fn settle_at(&mut self, u: f64) -> Result<(), ModelError> {
        self.z =
            self.robot.at(self.value)?.equilibrium(u).ok_or_else(|| {
                ModelError::Numerical("A is singular: no static equilibrium".into())
            })?;
        Ok(())
    }
}

/// An imported robot's modal model simulated at one parameter value.
#[derive(Debug, Clone)]
pub(super) struct ModalPlant {
    value: f64,
    model: ModalModel,
    sampled: DiscreteModel,
    tip: OutputRow,
    tip_acceleration: OutputRow,
    base: OutputRow,
    z: DVector<f64>,
    band_hz: f64,
    noise: SensorNoise,
    rng: ChaCha8Rng,
}

impl ModalPlant {
    fn new(
        robot: &ModalRobot,
        value: f64,
        sample_rate_hz: f64,
        noise: SensorNoise,
    ) -> Result<Self, ModelError> {
        let model = robot.model_at(value)?;
        let sampled = DiscreteModel::new(&model, sample_rate_hz, model.outputs(robot.sensors()))?;
        let l = model.link_length_m();
        Ok(Self {
            tip: model.output_row(Measurement::Position, l),
            tip_acceleration: model.output_row(Measurement::Acceleration, l),
            base: model.output_row(Measurement::Position, 0.0),
            z: DVector::zeros(model.state_dim()),
            value,
            model,
            sampled,
            band_hz: sample_rate_hz / 2.0,
            noise,
            rng: ChaCha8Rng::seed_from_u64(noise.seed),
        })
    }
}

/// c·z + d·u of one output row.
fn row(r: &OutputRow, z: &DVector<f64>, u: f64) -> f64 {
    (&r.c * z)[0] + r.d * u
}

/// The simulated truth of a run, built from a [`Truth`].
#[derive(Debug, Clone)]
pub(super) enum TruthPlant {
    /// The plant and its sensors.
    Link(Box<Plant>, Vec<SensorSpec>),
    Modal(Box<ModalPlant>),
    /// The plant, each joint's motion and the pose buffer it is moved to.
    Chain(Box<ChainPlant>, Vec<JointMotion>, Vec<f64>),
    StateSpace(Box<LinearPlant>),
}

impl TruthPlant {
    pub(super) fn new(
        truth: &Truth,
        sample_rate_hz: f64,
        substeps: usize,
        noise: SensorNoise,
    ) -> Result<Self, ModelError> {
        Ok(match truth {
            Truth::Link(r) => Self::Link(
                Box::new(Plant::new(r, sample_rate_hz, substeps, noise)?),
                r.sensors().to_vec(),
            ),
            Truth::Imported { robot, value } => Self::Modal(Box::new(ModalPlant::new(
                robot,
                *value,
                sample_rate_hz,
                noise,
            )?)),
            Truth::Chain {
                robot,
                modes_per_link,
                joints,
            } => {
                let mut plant = ChainPlant::new(robot, *modes_per_link, sample_rate_hz, noise)?;
                let pose: Vec<f64> = joints.iter().map(|j| j.at(0.0)).collect();
                plant.set(&pose, robot.spec().tip.mass_kg)?;
                Self::Chain(Box::new(plant), joints.clone(), pose)
            }
            Truth::StateSpace { robot, value } => Self::StateSpace(Box::new(LinearPlant::new(
                robot,
                *value,
                sample_rate_hz,
                noise,
            )?)),
        })
    }

    /// The joint angles at `t_s` (a chain's, base outward; `None` for other kinds), the
    /// plant moved there (allocation-free).
    pub(super) fn move_joints(&mut self, t_s: f64) -> Result<Option<&[f64]>, ModelError> {
        match self {
            Self::Chain(p, joints, pose) => {
                for (a, j) in pose.iter_mut().zip(joints.iter()) {
                    *a = j.at(t_s);
                }
                let payload = p.tip_mass_kg();
                p.set(pose, payload)?;
                Ok(Some(pose))
            }
            _ => Ok(None),
        }
    }

    pub(super) fn settle_at(&mut self, u: f64) -> Result<(), ModelError> {
        match self {
            Self::Link(p, _) => p.settle_at(u),
            Self::Modal(p) => {
                p.z = p.model.equilibrium(u);
                Ok(())
            }
            Self::Chain(p, ..) => p.settle_at(u),
            Self::StateSpace(p) => p.settle_at(u),
        }
    }

    /// Changes the payload (a state-space robot's parameter value); refused for an imported
    /// robot (see the module doc).
    pub(super) fn set_tip_mass(&mut self, mass_kg: f64) -> Result<(), ModelError> {
        match self {
            Self::Link(p, _) => p.set_tip_mass(mass_kg),
            Self::StateSpace(p) => p.set_value(mass_kg),
            Self::Modal(_) => Err(ModelError::OutOfRange {
                field: "events".into(),
                value: mass_kg,
                allowed: "none for an imported modal robot (its sets' modal coordinates differ, so a state cannot carry over)".into(),
            }),
            Self::Chain(p, ..) => {
                let pose = p.pose_rad().to_vec();
                p.set(&pose, mass_kg)
            }
        }
    }

    /// The truth's parameter value now.
    pub(super) fn value(&self) -> f64 {
        match self {
            Self::Link(p, _) => p.robot().tip().mass_kg,
            Self::Modal(p) => p.value,
            Self::Chain(p, ..) => p.tip_mass_kg(),
            Self::StateSpace(p) => p.value,
        }
    }

    pub(super) fn measure(&mut self, u: f64, out: &mut Vec<f64>) {
        match self {
            Self::Link(p, sensors) => p.measure(sensors, u, out),
            Self::Modal(p) => {
                let band = p.band_hz;
                measure_outputs(&p.sampled.outputs, &p.z, u, band, &p.noise, &mut p.rng, out);
            }
            Self::Chain(p, ..) => p.measure(u, out),
            Self::StateSpace(p) => {
                let band = p.sample_rate_hz / 2.0;
                measure_outputs(&p.sampled.outputs, &p.z, u, band, &p.noise, &mut p.rng, out);
            }
        }
    }

    /// The input as the encoder reports it.
    pub(super) fn measured_input(&self, u: f64, noise: &SensorNoise) -> f64 {
        match (self, noise.encoder_resolution) {
            (Self::Link(p, _), _) => p.measured_input(u),
            (_, Some(r)) => (u / r).round() * r,
            (_, None) => u,
        }
    }

    pub(super) fn tip_position(&self) -> f64 {
        match self {
            Self::Link(p, _) => p.tip_position(),
            Self::Modal(p) => row(&p.tip, &p.z, 0.0),
            Self::Chain(p, ..) => p.tip_position_m(),
            Self::StateSpace(p) => row(&p.tip, &p.z, 0.0),
        }
    }

    pub(super) fn tip_acceleration(&self, u: f64) -> f64 {
        match self {
            Self::Link(p, _) => p.tip_acceleration(u),
            Self::Modal(p) => row(&p.tip_acceleration, &p.z, u),
            Self::Chain(p, ..) => p.tip_acceleration_m_s2(u),
            Self::StateSpace(p) => row(&p.tip_acceleration, &p.z, u),
        }
    }

    /// The drive's position (`None`: a state-space robot names none).
    pub(super) fn drive_position(&self) -> Option<f64> {
        match self {
            Self::Link(p, _) => Some(p.drive_position()),
            Self::Modal(p) => Some(row(&p.base, &p.z, 0.0)),
            Self::Chain(p, ..) => Some(p.drive_position_m()),
            Self::StateSpace(_) => None,
        }
    }

    pub(super) fn step(&mut self, u: f64) {
        match self {
            Self::Link(p, _) => p.step(u),
            Self::Modal(p) => {
                let s = &p.sampled;
                p.z = &s.ad * &p.z + s.bd.column(0) * u;
            }
            Self::Chain(p, ..) => p.step(u),
            Self::StateSpace(p) => {
                let s = &p.sampled;
                p.z = &s.ad * &p.z + s.bd.column(0) * u;
            }
        }
    }
}
