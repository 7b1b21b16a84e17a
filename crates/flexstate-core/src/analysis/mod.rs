//! Observability analysis and sensor placement (thesis Chapter IV, §4.3–4.7, Appendix C).
//!
//! - [`observability`]: the test matrix and its rank;
//! - [`gramian`]: continuous, steady-state discrete, finite-horizon and noise-weighted
//!   observability gramians;
//! - [`quality`]: per-state singular values (thesis and physical rules), observation
//!   quality Q, the ellipsoid of detectability, Ackermann observer gains;
//! - [`sweep`]: those quantities along the link for a moving sensor, alone or with fixed
//!   sensors (eq. 162–164), and the nodal points where a sensor goes blind to a mode;
//! - [`placement`]: fitness functions (Q, a state's σ, robust Q over perturbed payloads,
//!   residual-mode nodes), a seeded genetic search with the settings of Table 4, bounded
//!   Brent refinement and the dense-sweep comparison;
//! - [`output_selection`]: a state-space robot's best subset of its listed outputs;
//! - [`cycle`]: moves, settle times and residual vibration of a recorded run (§6.6.1);
//! - [`superposition`]: what another command would have done to a recorded run.
//!
//! Nothing here reads files or prints; plots are drawn by the service from these numbers.

pub mod consistency;
pub mod cycle;
pub mod drive_health;
pub mod error;
pub mod gramian;
pub mod modal_fit;
pub mod observability;
pub mod output_selection;
pub mod placement;
pub mod quality;
pub mod superposition;
pub mod sweep;

pub use error::AnalysisError;
pub use gramian::{Gramian, GramianKind, GramianSolver};
pub use observability::{observability_matrix, observability_rank};
pub use quality::{
    Ellipsoid, StateRule, ackermann_observer_gain, ellipsoid, observation_quality,
    state_singular_values,
};
