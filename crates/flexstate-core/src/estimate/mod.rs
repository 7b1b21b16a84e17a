//! State estimation on the discrete model (thesis Chapter V).
//!
//! - [`observer`]: the common linear observer — prediction and current forms (Figure 45),
//!   direct feedthrough D handled, several outputs, an allocation-free in-place `step`, and
//!   rejection of non-finite samples that keeps the last good state;
//! - [`design`]: observer gains — Ackermann pole placement for one output (eq. 165 in
//!   discrete time) and the steady-state Kalman filter from the DARE, with Q and R from
//!   physical noise (accelerometer noise density × √bandwidth, process noise on the input).
//!
//! - [`kalman`]: the time-varying Kalman filter (covariance recursion, eq. 236–249);
//! - sliding mode: the linear observer with a Walcott–Zak switching term (and its boundary
//!   layer variant), gain from `design::sliding_mode_gain`.
//!
//! - [`ekf`]: the extended Kalman filter estimating the payload jointly with the state.
//!
//! - [`bank`]: the multiple-model adaptive estimator (output-residual, Bayesian and
//!   state-difference sub-estimators, switching and weighted averaging, gain scheduling,
//!   moving grid re-centred off the sample path), on [`packed`], the vectorised kernel, or
//!   [`compact`], the same observers in modal coordinates and single precision for large
//!   banks, with [`fault`] for sensor faults.
//!
//! All observers implement [`StateObserver`].

pub mod bank;
pub mod compact;
pub mod design;
pub mod ekf;
pub mod fault;
pub mod kalman;
pub mod observer;
pub mod packed;
pub mod scheduled;

pub(crate) mod fixtures;

pub use design::{
    KalmanDesign, KalmanGains, NoiseModel, ackermann_discrete, pole_placement_gain,
    sliding_mode_gain,
};
pub use ekf::{EkfNoise, PayloadEkf};
pub use kalman::KalmanFilter;
pub use observer::{LinearObserver, ObserverError, ObserverForm, StateObserver, Switching};
