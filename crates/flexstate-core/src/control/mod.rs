//! Controllers on the discrete model (thesis §5.6, §6.7–6.8, Appendix A).
//!
//! - [`lqr`]: discrete LQR on states, and the output-weighted LQR of §5.6/§6.8 (penalties on
//!   outputs such as tip acceleration and cart position, with the feedthrough's cross term).
//!
//! Later work adds gain scheduling, the PID baseline, trajectories and input shaping.

pub mod lqr;

pub use lqr::{ControlError, Lqr, OutputPenalty};
