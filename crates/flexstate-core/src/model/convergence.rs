//! Truncation of the low-order model: the assumed-modes model keeps `beam_modes` shape
//! functions (eq. 59–62), and every mode's frequency still moves as more are added (the
//! rotary example's drive mode is 0.9 % high with two, 0.006 % with four). This reports how
//! much each mode moved when the last beam mode was added, and finds the fewest beam modes
//! whose modes moved by at most a requested accuracy.
//!
//! The change from n − 1 to n shape functions is an estimate of the error of the smaller
//! model, not a bound on that of the larger (the assumed-modes frequencies converge from
//! above, so the true error of n is usually smaller still). Not here: the clamped-link
//! comparison against the exact TMM frequencies (`ModelReport`), which checks the basis
//! rather than the count.

use super::ModelError;
use super::modal::{ModalModel, ModeLabel};
use super::robot::{MAX_BEAM_MODES, Robot, RobotSpec};

/// A mode that moved more than this (relative) when the last beam mode was added is worth
/// a warning: more modes, or `basis.accuracy`, would change it.
pub const TRUNCATION_WARNING: f64 = 1e-3;

/// Per mode of `robot`'s model, in its frequency order, the relative change of its
/// undamped frequency from the model with one beam mode fewer, matched by label; `None`
/// for the mode the smaller model lacks, and for every mode of a one-beam-mode robot.
pub fn frequency_changes(robot: &Robot) -> Result<Vec<Option<f64>>, ModelError> {
    let full = ModalModel::new(robot)?;
    let n = robot.spec().beam_modes;
    if n < 2 {
        return Ok(vec![None; full.frequencies().len()]);
    }
    let mut spec = robot.spec().clone();
    spec.beam_modes = n - 1;
    let fewer = ModalModel::new(&Robot::new(spec)?)?;
    let before: Vec<(ModeLabel, f64)> = fewer
        .frequencies()
        .iter()
        .map(|f| (f.label, f.undamped_hz))
        .collect();
    Ok(full
        .frequencies()
        .iter()
        .map(|f| {
            before
                .iter()
                .find(|(l, _)| *l == f.label)
                .filter(|(_, hz)| *hz > 0.0)
                .map(|(_, hz)| (f.undamped_hz - hz).abs() / hz)
        })
        .collect())
}

/// The fewest beam modes (2 to `MAX_BEAM_MODES`: one has nothing to be compared with)
/// for which no mode moved by more than `accuracy` (relative) when the last was added;
/// `spec.beam_modes` is ignored. An error names `basis.accuracy` and what the most modes
/// reach when none does.
pub fn fewest_beam_modes(spec: &RobotSpec, accuracy: f64) -> Result<usize, ModelError> {
    if !(accuracy.is_finite() && accuracy > 0.0 && accuracy < 1.0) {
        return Err(ModelError::inconsistent(
            "basis.accuracy",
            format!("{accuracy}: allowed (0, 1), a relative change of frequency"),
        ));
    }
    let mut worst = f64::NAN;
    for n in 2..=MAX_BEAM_MODES {
        let mut s = spec.clone();
        s.beam_modes = n;
        let robot = Robot::new(s)?;
        worst = frequency_changes(&robot)?
            .into_iter()
            .flatten()
            .fold(0.0, f64::max);
        if worst <= accuracy {
            return Ok(n);
        }
    }
    Err(ModelError::inconsistent(
        "basis.accuracy",
        format!(
            "{accuracy}: with {MAX_BEAM_MODES} beam modes, the most this model keeps, a mode still moved by {worst:.2e}"
        ),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::robot::tests::flashman_spec;

    /// FLASHMan with two beam modes: the first beam mode hardly moves from one to two, the
    /// second beam mode is new; asking for 1 % gives two modes, 1e-12 is out of reach.
    #[test]
    fn changes_are_matched_by_label_and_the_count_follows_the_accuracy() {
        let mut spec = flashman_spec();
        spec.beam_modes = 2;
        let robot = Robot::new(spec.clone()).unwrap();
        let model = ModalModel::new(&robot).unwrap();
        let changes = frequency_changes(&robot).unwrap();
        assert_eq!(changes.len(), model.frequencies().len());
        for (f, c) in model.frequencies().iter().zip(&changes) {
            match f.label {
                ModeLabel::Beam(2) => assert_eq!(*c, None),
                _ => assert!(
                    c.is_some_and(|c| (0.0..0.5).contains(&c)),
                    "{:?}: {c:?}",
                    f.label
                ),
            }
        }
        let mut one = spec.clone();
        one.beam_modes = 1;
        assert!(
            frequency_changes(&Robot::new(one).unwrap())
                .unwrap()
                .iter()
                .all(Option::is_none)
        );
        let loose = changes.iter().flatten().fold(0.0, |a: f64, b| a.max(*b));
        assert_eq!(fewest_beam_modes(&spec, loose.max(1e-9) * 1.01).unwrap(), 2);
        let e = fewest_beam_modes(&spec, 1e-12).unwrap_err().to_string();
        assert!(e.contains("basis.accuracy"), "{e}");
        assert!(fewest_beam_modes(&spec, 0.0).is_err());
    }
}
