//! Numerical building blocks the crates lack or that we want under our own tests:
//! quadrature, scalar root finding and zero-order-hold discretization.
//!
//! Later issues add the DARE and the Stein/Lyapunov solvers here. Nothing in this module
//! knows about robots.

pub mod quadrature;
pub mod roots;
pub mod zoh;

pub use quadrature::GaussLegendre;
pub use roots::{RootError, brent, sign_change_brackets};
pub use zoh::zoh;
