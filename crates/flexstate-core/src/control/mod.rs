//! Controllers on the discrete model (thesis §5.6, §6.7–6.8, Appendix A).
//!
//! - [`lqr`]: discrete LQR on states, and the output-weighted LQR of §5.6/§6.8 (penalties on
//!   outputs such as tip acceleration and cart position, with the feedthrough's cross term);
//! - [`placement`]: robust multi-input pole placement (Kautsky–Nichols–Van Dooren) and its
//!   dual for observers with several outputs;
//! - [`trajectory`]: trapezoidal moves (Table 8), cycles with dwells, the §6.6.1 settle rule;
//! - [`shaper`]: ZV, ZVD and EI input shapers;
//! - [`robustness`]: the coupled plant-plus-observer loop under model error (eq. 216–221)
//!   and stability maps over designed × true payloads (§6.8.1).
//!
//! Later work adds gain scheduling and the PID baseline.

pub mod lqr;
pub mod placement;
pub mod robustness;
pub mod shaper;
pub mod trajectory;

pub use lqr::{ControlError, Lqr, OutputPenalty};
pub use placement::{PolePlacement, place_observer, place_state_feedback};
pub use robustness::{
    ContinuousLoop, CoupledLoop, Design, continuous_loop, coupled_loop, stability_map,
};
pub use shaper::{InputShaper, ShaperKind};
pub use trajectory::{Cycle, Leg, Trapezoid, settle_time};
