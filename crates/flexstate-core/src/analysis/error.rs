//! Errors of the observability and placement analysis.

use nalgebra::Complex;
use thiserror::Error;

use crate::linalg::LinalgError;
use crate::model::ModelError;

/// What can go wrong in an analysis.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum AnalysisError {
    /// The infinite-horizon gramian does not exist: a pole is not strictly stable.
    #[error(
        "the {gramian} gramian does not exist: the model has a {what} pole at {re:.6} {sign} {im:.6}i; use a finite-horizon discrete gramian"
    )]
    NoSteadyStateGramian {
        /// `continuous` or `discrete`.
        gramian: &'static str,
        /// `rigid-body`, `marginally stable` or `unstable`.
        what: &'static str,
        /// Real part of the offending eigenvalue.
        re: f64,
        /// `+` or `−`.
        sign: char,
        /// |imaginary part|.
        im: f64,
    },
    /// A setting is out of range or inconsistent; names the field.
    #[error("{field}: {reason}")]
    Invalid {
        /// Setting name (as in the CLI/REST request).
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// Building a perturbed model failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A matrix equation failed.
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    /// The caller's cancellation flag was set; no result.
    #[error("cancelled")]
    Cancelled,
}

impl AnalysisError {
    pub(crate) fn no_gramian(gramian: &'static str, what: &'static str, l: Complex<f64>) -> Self {
        AnalysisError::NoSteadyStateGramian {
            gramian,
            what,
            re: l.re,
            sign: if l.im < 0.0 { '−' } else { '+' },
            im: l.im.abs(),
        }
    }

    pub(crate) fn invalid(field: &str, reason: impl Into<String>) -> Self {
        AnalysisError::Invalid {
            field: field.to_owned(),
            reason: reason.into(),
        }
    }
}

/// Shorthand.
pub type Result<T, E = AnalysisError> = std::result::Result<T, E>;
