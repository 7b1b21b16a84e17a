//! Simulation (thesis §5.5.2, §6.4–6.8): a truth plant built from its own robot description,
//! driven through reference motions, measured with realistic sensors, and estimated by the
//! observers of `estimate`.
//!
//! - [`plant`]: the truth plant in generalised coordinates, payload pick/drop, noise and
//!   quantisation;
//! - [`chain_plant`]: a chain robot's truth plant, its joints following given angles;
//! - [`truth`]: the truth of a run for each robot kind (link, imported modal, chain);
//! - [`scenario`]: a run — reference cycle (optionally shaped), open loop or LQR/PID control,
//!   several estimators side by side — and its metrics (tip estimation error, settle times,
//!   residual vibration, cycle time, log-decrement damping).

pub mod chain_plant;
pub mod plant;
pub mod scenario;
pub mod truth;

pub use chain_plant::ChainPlant;
pub use plant::{Plant, SensorNoise};
pub use truth::{JointMotion, Truth};
