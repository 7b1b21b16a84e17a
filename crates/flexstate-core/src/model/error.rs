//! The one error type of the modeling core: what was wrong, where, and what is allowed.
//!
//! Field names are the configuration paths a user wrote (`link.length_m`,
//! `sensors[2].location_m`), so the service can pass them through unchanged.

use thiserror::Error;

use crate::linalg::RootError;

/// Everything that can go wrong while describing a robot or building its model.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    /// A number is NaN or infinite.
    #[error("{field} must be a finite number (got {value})")]
    NotFinite {
        /// Configuration path of the value.
        field: String,
        /// The offending value.
        value: f64,
    },
    /// A number lies outside its allowed range.
    #[error("{field} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        /// Configuration path of the value.
        field: String,
        /// The offending value.
        value: f64,
        /// The allowed range, with units, e.g. `(0, 50] m`.
        allowed: String,
    },
    /// A count (modes, series length, cables, sensors) lies outside its range.
    #[error("{field} = {value} is out of range: allowed {min}..={max}")]
    CountOutOfRange {
        /// Configuration path of the value.
        field: String,
        /// The offending count.
        value: usize,
        /// Smallest allowed.
        min: usize,
        /// Largest allowed.
        max: usize,
    },
    /// A sensor sits outside [0, L] along the link.
    #[error("{field} = {location_m} m is off the link: allowed [0, {length_m}] m")]
    SensorOffLink {
        /// Configuration path of the location.
        field: String,
        /// Requested location.
        location_m: f64,
        /// Link length.
        length_m: f64,
    },
    /// Two sensors share an id, or an id is empty or too long.
    #[error("{field}: {reason}")]
    InvalidSensorId {
        /// Configuration path of the id.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Two settings contradict each other (e.g. a polynomial series shorter than the mode count).
    #[error("{field}: {reason}")]
    Inconsistent {
        /// Configuration path of the setting.
        field: String,
        /// Why it cannot be used.
        reason: String,
    },
    /// The transfer-matrix sweep found fewer natural frequencies than requested.
    #[error(
        "found only {found} of the {requested} requested natural frequencies below the sweep limit of {limit_hz} Hz; raise basis.sweep_limit_hz or ask for fewer modes"
    )]
    TooFewRoots {
        /// Roots found.
        found: usize,
        /// Roots requested.
        requested: usize,
        /// Sweep limit in Hz.
        limit_hz: f64,
    },
    /// The frequency sweep would need too many steps or leaves the range where the
    /// transfer matrices can be evaluated in double precision.
    #[error("frequency sweep up to {limit_hz} Hz is not tractable: {reason}")]
    SweepIntractable {
        /// Sweep limit in Hz.
        limit_hz: f64,
        /// Why.
        reason: String,
    },
    /// Root refinement failed.
    #[error("natural-frequency refinement failed: {0}")]
    Root(#[from] RootError),
    /// A matrix that must be positive definite or invertible is not (a model that is
    /// degenerate, e.g. a vanishing mass).
    #[error("numerical failure: {0}")]
    Numerical(String),
}

impl ModelError {
    /// The configuration path the error is about, when it names one.
    pub fn field(&self) -> Option<&str> {
        match self {
            ModelError::NotFinite { field, .. }
            | ModelError::OutOfRange { field, .. }
            | ModelError::CountOutOfRange { field, .. }
            | ModelError::SensorOffLink { field, .. }
            | ModelError::InvalidSensorId { field, .. }
            | ModelError::Inconsistent { field, .. } => Some(field),
            _ => None,
        }
    }

    /// `Inconsistent` for configuration path `field`.
    pub fn inconsistent(field: &str, reason: impl Into<String>) -> Self {
        ModelError::Inconsistent {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Shorthand for results of the modeling core.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;

/// How a range bound is checked.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Bound {
    /// `value ≥ x`
    Closed(f64),
    /// `value > x`
    Open(f64),
}

/// Checks that `value` is finite and within `[lo, hi]` (each end open or closed);
/// `unit` goes into the message.
pub(crate) fn check_range(field: &str, value: f64, lo: Bound, hi: Bound, unit: &str) -> Result<()> {
    if !value.is_finite() {
        return Err(ModelError::NotFinite {
            field: field.to_owned(),
            value,
        });
    }
    let lo_ok = match lo {
        Bound::Closed(x) => value >= x,
        Bound::Open(x) => value > x,
    };
    let hi_ok = match hi {
        Bound::Closed(x) => value <= x,
        Bound::Open(x) => value < x,
    };
    if lo_ok && hi_ok {
        return Ok(());
    }
    let (lb, lv) = match lo {
        Bound::Closed(x) => ('[', x),
        Bound::Open(x) => ('(', x),
    };
    let (hb, hv) = match hi {
        Bound::Closed(x) => (']', x),
        Bound::Open(x) => (')', x),
    };
    let unit = if unit.is_empty() {
        String::new()
    } else {
        format!(" {unit}")
    };
    Err(ModelError::OutOfRange {
        field: field.to_owned(),
        value,
        allowed: format!("{lb}{}, {}{hb}{unit}", fmt_num(lv), fmt_num(hv)),
    })
}

/// A bound printed for people: plain for ordinary magnitudes, scientific otherwise.
fn fmt_num(x: f64) -> String {
    let a = x.abs();
    if a == 0.0 || (1e-3..1e6).contains(&a) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// Checks `min ≤ value ≤ max` for a count.
pub(crate) fn check_count(field: &str, value: usize, min: usize, max: usize) -> Result<()> {
    if (min..=max).contains(&value) {
        Ok(())
    } else {
        Err(ModelError::CountOutOfRange {
            field: field.to_owned(),
            value,
            min,
            max,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_error_names_field_and_bounds() {
        let e = check_range(
            "link.length_m",
            -1.0,
            Bound::Open(0.0),
            Bound::Closed(50.0),
            "m",
        )
        .unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("link.length_m"), "{msg}");
        assert!(msg.contains("(0, 50] m"), "{msg}");
    }

    #[test]
    fn nan_is_reported_as_not_finite() {
        let e = check_range("x", f64::NAN, Bound::Closed(0.0), Bound::Closed(1.0), "").unwrap_err();
        assert!(matches!(e, ModelError::NotFinite { .. }));
    }
}
