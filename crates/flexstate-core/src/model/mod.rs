//! The modeling core (thesis Chapter III and §4.2): from a robot description to a modal
//! state-space model with sensor outputs.
//!
//! Pipeline: [`Robot`] (validated description) → [`tmm`] mode shapes of the clamped link →
//! [`basis::ShapeFunctions`] → [`amm::MechanicalModel`] (M, C, K, Q) → [`ModalModel`]
//! (Φ, ω², Ĉ, A, B, labels) → [`output`] rows (C, D) → [`DiscreteModel`] (ZOH).
//! A user's own linear model skips the pipeline: [`StateSpaceRobot`] → [`LinearModel`] →
//! [`DiscreteModel`]. Nothing here does I/O or parsing.

pub mod amm;
pub mod basis;
pub mod chain;
pub mod chain_amm;
mod chain_fe;
pub mod chain_lpv;
pub mod convergence;
pub mod discrete;
pub mod error;
pub mod imported;
pub mod modal;
pub mod output;
pub mod presets;
pub mod robot;
pub mod source;
pub mod state_space;
pub mod tmm;

pub use amm::{MechanicalModel, RigidCoordinate};
pub use basis::ShapeFunctions;
pub use chain_amm::{ChainLink, ChainRobot, ChainSpec};
pub use discrete::DiscreteModel;
pub use error::{ModelError, Result};
pub use imported::{ImportedInput, ModalDamping, ModalRobot, ModalRobotSpec, ModalSet, Station};
pub use modal::{ModalModel, ModeFrequency, ModeLabel};
pub use output::{Measurement, OutputModel, OutputRow};
pub use robot::{
    ADXL325_NOISE_DENSITY, BasisSpec, BeltSpec, DriveSpec, LinkSpec, Robot, RobotSpec, RotaryInput,
    Section, SensorKind, SensorSpec, TipSpec,
};
pub use source::{Description, ModelSource};
pub use state_space::{
    LinearModel, StateSpaceRobot, StateSpaceSensor, StateSpaceSet, StateSpaceSpec,
};
