//! Where a robot's models come from: a link built here (TMM mode shapes, assumed modes,
//! eq. 7–121), an imported modal robot (`model::imported`) or a chain of links at a pose
//! (`model::chain_amm`). Each gives a [`ModalModel`] and sensors, which is all a bank, a
//! design or placement reads.
//!
//! A state-space robot (`model::state_space`) is not a source: it has no modal structure
//! or shapes, so it serves `model` and `design` only.

use super::chain_amm::ChainRobot;
use super::error::Result;
use super::imported::ModalRobot;
use super::modal::ModalModel;
use super::robot::{Robot, SensorSpec};
use super::state_space::StateSpaceRobot;

/// A robot whose models are modal.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelSource {
    /// A gantry or rotary link.
    Link(Robot),
    /// Imported modes at listed parameter values.
    Imported(ModalRobot),
    /// A chain of links on a cart at its configured pose.
    Chain(ChainRobot),
}

impl ModelSource {
    /// The sensors, in output order.
    pub fn sensors(&self) -> &[SensorSpec] {
        match self {
            ModelSource::Link(r) => r.sensors(),
            ModelSource::Imported(r) => r.sensors(),
            ModelSource::Chain(r) => r.sensors(),
        }
    }

    /// Its revolute joints (a chain's, from the base outward; none for other robots): how
    /// many angles each measured sample carries.
    pub fn joints(&self) -> usize {
        match self {
            ModelSource::Chain(r) => r.spec().links.len().saturating_sub(1),
            ModelSource::Link(_) | ModelSource::Imported(_) => 0,
        }
    }

    /// The robot's name.
    pub fn name(&self) -> &str {
        match self {
            ModelSource::Link(r) => &r.spec().name,
            ModelSource::Imported(r) => &r.spec().name,
            ModelSource::Chain(r) => &r.spec().name,
        }
    }
}

impl ModelSource {
    /// The model at `value` of the source's parameter: a link's tip mass (kg), an
    /// imported robot's listed parameter.
    pub fn model_at(&self, value: f64) -> Result<ModalModel> {
        match self {
            ModelSource::Link(r) => ModalModel::new(&r.with_tip_mass(value)?),
            ModelSource::Imported(r) => r.model_at(value),
            ModelSource::Chain(r) => r.model_at(value),
        }
    }

    /// The parameter `model_at` takes: `tip_mass_kg` for a link.
    pub fn parameter(&self) -> &str {
        match self {
            ModelSource::Link(_) | ModelSource::Chain(_) => "tip_mass_kg",
            ModelSource::Imported(r) => &r.spec().parameter,
        }
    }

    /// The model the robot is described at when no value is named: a link's own, an
    /// imported robot's only set or, when it lists several, its lowest-valued one.
    pub fn reference_model(&self) -> Result<ModalModel> {
        match self {
            ModelSource::Link(r) => ModalModel::new(r),
            ModelSource::Imported(_) | ModelSource::Chain(_) => {
                self.model_at(self.reference_value())
            }
        }
    }

    /// The parameter value of [`ModelSource::reference_model`].
    pub fn reference_value(&self) -> f64 {
        match self {
            ModelSource::Link(r) => r.tip().mass_kg,
            ModelSource::Imported(r) => r.values()[0],
            ModelSource::Chain(r) => r.spec().tip.mass_kg,
        }
    }

    /// The value the robot is described at: a link's tip mass, an imported robot's only
    /// set (`None` when it lists several).
    pub fn nominal(&self) -> Option<f64> {
        match self {
            ModelSource::Link(r) => Some(r.tip().mass_kg),
            ModelSource::Chain(r) => Some(r.spec().tip.mass_kg),
            ModelSource::Imported(r) => match r.values().as_slice() {
                [only] => Some(*only),
                _ => None,
            },
        }
    }
}

impl From<Robot> for ModelSource {
    fn from(r: Robot) -> Self {
        ModelSource::Link(r)
    }
}

impl From<ModalRobot> for ModelSource {
    fn from(r: ModalRobot) -> Self {
        ModelSource::Imported(r)
    }
}

/// Any robot a user describes: one with modal models (a [`ModelSource`]) or a state-space
/// robot (its own A, B, C, D, no modal structure). What takes either (a streamed run, a
/// simulation's estimator) holds this; what needs modal models takes the [`ModelSource`]
/// and refuses the other by name.
#[derive(Debug, Clone, PartialEq)]
pub enum Description {
    /// A link, imported or chain robot.
    Modal(ModelSource),
    /// A state-space robot.
    StateSpace(StateSpaceRobot),
}

impl Description {
    /// Its sensor ids, in output order.
    pub fn sensor_ids(&self) -> Vec<&str> {
        match self {
            Description::Modal(s) => s.sensors().iter().map(|s| s.id.as_str()).collect(),
            Description::StateSpace(r) => r.spec().sensors.iter().map(|s| s.id.as_str()).collect(),
        }
    }

    /// The full scale of sensor `id` (`f64::INFINITY`: none given, or not a sensor of it).
    pub fn range(&self, id: &str) -> f64 {
        match self {
            Description::Modal(m) => m
                .sensors()
                .iter()
                .find(|s| s.id == id)
                .and_then(|s| s.range)
                .unwrap_or(f64::INFINITY),
            Description::StateSpace(_) => f64::INFINITY,
        }
    }

    /// Joint angles per sample (a chain's joints; 0 otherwise).
    pub fn joints(&self) -> usize {
        self.modal().map_or(0, ModelSource::joints)
    }

    /// The modal source, if it is one.
    pub fn modal(&self) -> Option<&ModelSource> {
        match self {
            Description::Modal(m) => Some(m),
            Description::StateSpace(_) => None,
        }
    }
}
