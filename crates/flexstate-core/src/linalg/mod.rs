//! Numerical building blocks the crates lack or that we want under our own tests:
//! quadrature, scalar root finding and minimisation, grid brackets for interpolation, zero-order-hold discretization,
//! Lyapunov/Stein equations, the real block-diagonal (modal) form and the discrete and continuous algebraic Riccati equations.
//! Nothing in this module knows about robots.

pub mod block_diagonal;
pub mod bracket;
pub(crate) mod dense;
pub mod lyapunov;
pub mod optimize;
pub mod quadrature;
pub mod riccati;
pub mod roots;
pub mod zoh;

pub use block_diagonal::{BlockDiagonal, block_diagonalize};
pub use bracket::{bracket, neighbours};
pub use lyapunov::{
    LinalgError, LyapunovKind, LyapunovSolution, LyapunovSolver, lyapunov_continuous, stein,
};
pub use optimize::brent_minimize;
pub use quadrature::GaussLegendre;
pub use riccati::{CareSolution, DareSolution, RiccatiError, care, dare};
pub use roots::{RootError, brent, sign_change_brackets};
pub use zoh::zoh;
