//! flexstate-core: the numerics of flexstate, plain synchronous Rust on nalgebra.
//!
//! Implements Post (2013), *Robust state estimation for the control of flexible robotic
//! manipulators*: the hybrid transfer-matrix / assumed-modes model of a flexible link on a
//! drive (Chapter III), its sensor outputs (§4.2), and observability analysis with sensor
//! placement (Chapter IV), and the first pieces of estimation and control (Chapter V):
//! the DARE, discrete LQR, the linear observer and its Ackermann and Kalman gains.
//!
//! # Notation (as in the thesis)
//! | symbol | meaning | unit |
//! |---|---|---|
//! | y | position along the link from its base | m |
//! | w(y, t) | transverse link deflection | m |
//! | ψ_i(y) | i-th assumed-mode shape function | – |
//! | q = [q₀, q_f] | generalised coordinates: drive (cart m / hub rad) and shape amplitudes | – |
//! | M, C, K, Q | mass, damping, stiffness, input of M·q̈ + C·q̇ + K·q = Q·u | SI |
//! | Φ, ω², Ĉ | mass-normalised modes, squared natural frequencies, ΦᵀCΦ | – , rad²/s², 1/s |
//! | z = [η, η̇] | modal state | – |
//! | A, B, C, D | continuous state space ż = Az + Bu, y = Cz + Du | – |
//! | Ad, Bd | zero-order-hold discretisation at the sample rate | – |
//! | γ | structural damping coefficient ("loss factor"), C_flex = γ·K_flex | s |
//! | u | input: belt displacement x_d (m), motor angle (rad) or hub torque (N·m) | – |
//!
//! # Architecture invariants
//! No I/O, no clock, no threads, no printing, no serde: everything comes in as arguments and
//! goes out as values. Configuration arrives already parsed, and is validated here once.

#![deny(clippy::print_stdout, clippy::print_stderr)]

pub mod analysis;
pub mod control;
pub mod estimate;
pub mod linalg;
pub mod model;
pub mod sim;

pub use nalgebra;
