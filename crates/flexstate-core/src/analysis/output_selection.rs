//! Sensor placement for a state-space robot (issue 21 §1): a linear model has no positions to
//! search, only the outputs it lists (C's rows: each a sensor that could be installed), so
//! placement picks the `count` of them that observe the model best. A subset S is scored by
//! the observation quality Q = σ_min/σ_max of its gramian W_S (eq. 161; eq. 155 or 153 with
//! C_Sᵀ·C_S, or C_SᵀR⁻¹C_S noise-weighted as eq. 170), at each of the parameter values asked
//! (a state-space robot's sets) and kept at its worst, so that the choice holds across the
//! parameter as the thesis's robust fitness does across payloads. Every subset is scored: a
//! model lists a handful of outputs, and [`MAX_SUBSETS`] bounds the count.
//!
//! Not here: positions along a structure (`analysis::placement`, for link, modal and chain
//! robots), or outputs the model does not list.

use nalgebra::{DMatrix, DVector};

use super::error::{AnalysisError, Result};
use super::gramian::{GramianKind, GramianSolver};
use super::quality::observation_quality;
use crate::model::StateSpaceRobot;

/// Most subsets one selection scores.
pub const MAX_SUBSETS: usize = 100_000;

/// One subset of outputs and its quality.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputChoice {
    /// Output indices (C's rows), ascending.
    pub outputs: Vec<usize>,
    /// Q at each value asked, in order.
    pub quality: Vec<f64>,
    /// The smallest of `quality`: the subset's score.
    pub worst_quality: f64,
}

/// Every subset scored, best first.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputSelection {
    /// The parameter values the subsets were scored at.
    pub values: Vec<f64>,
    /// Best first (ties: the lexicographically first subset first).
    pub ranked: Vec<OutputChoice>,
}

/// The next `k`-subset of `0..p` after `s` in lexicographic order, in place; false after
/// the last.
fn next_subset(s: &mut [usize], p: usize) -> bool {
    let k = s.len();
    for i in (0..k).rev() {
        if s[i] < p - k + i {
            s[i] += 1;
            for j in i + 1..k {
                s[j] = s[j - 1] + 1;
            }
            return true;
        }
    }
    false
}

/// n choose k, saturating.
fn binomial(n: usize, k: usize) -> usize {
    (0..k).fold(1usize, |acc, i| acc.saturating_mul(n - i) / (i + 1))
}

/// Scores every subset of `count` of `robot`'s outputs that includes `fixed`, at `values`
/// (within its sets), with gramians of `kind`, noise-weighted or not.
pub fn select_outputs(
    robot: &StateSpaceRobot,
    count: usize,
    fixed: &[usize],
    values: &[f64],
    kind: GramianKind,
    noise_weighted: bool,
) -> Result<OutputSelection> {
    let p = robot.spec().sensors.len();
    if !(1..=p).contains(&count) {
        return Err(AnalysisError::invalid(
            "sensors",
            format!("{count} outputs: the robot lists {p}, choose 1 to {p}"),
        ));
    }
    if fixed.len() > count || fixed.iter().any(|&f| f >= p) {
        return Err(AnalysisError::invalid(
            "fixed",
            format!("at most {count} of the robot's {p} outputs"),
        ));
    }
    let subsets = binomial(p - fixed.len(), count - fixed.len());
    if subsets > MAX_SUBSETS {
        return Err(AnalysisError::invalid(
            "sensors",
            format!("{subsets} subsets of {count} outputs: at most {MAX_SUBSETS} are scored"),
        ));
    }
    if values.is_empty() {
        return Err(AnalysisError::invalid("at", "at least one parameter value"));
    }
    // Per value: the gramian solver of its A and its output rows.
    let mut models = Vec::with_capacity(values.len());
    for &v in values {
        let m = robot
            .at(v)
            .map_err(|e| AnalysisError::invalid("at", e.to_string()))?;
        models.push((GramianSolver::for_matrix(&m.a, kind)?, m.outputs));
    }
    let weights: DVector<f64> = DVector::from_iterator(
        p,
        robot
            .spec()
            .sensors
            .iter()
            .map(|s| 1.0 / (s.noise_density * s.noise_density)),
    );
    let free: Vec<usize> = (0..p).filter(|i| !fixed.contains(i)).collect();
    let mut pick: Vec<usize> = (0..count - fixed.len()).collect();
    let mut ranked = Vec::with_capacity(subsets);
    loop {
        let mut outputs: Vec<usize> = fixed
            .iter()
            .copied()
            .chain(pick.iter().map(|&i| free[i]))
            .collect();
        outputs.sort_unstable();
        let mut quality = Vec::with_capacity(values.len());
        for (solver, o) in &models {
            let c = DMatrix::from_fn(outputs.len(), o.c.ncols(), |r, j| o.c[(outputs[r], j)]);
            let w = DVector::from_iterator(outputs.len(), outputs.iter().map(|&k| weights[k]));
            let g = solver.gramian(&c, noise_weighted.then_some(&w))?;
            quality.push(observation_quality(&g.w));
        }
        let worst_quality = quality.iter().copied().fold(f64::INFINITY, f64::min);
        ranked.push(OutputChoice {
            outputs,
            quality,
            worst_quality,
        });
        if pick.is_empty() || !next_subset(&mut pick, free.len()) {
            break;
        }
    }
    // Stable: equal scores keep their lexicographic order.
    ranked.sort_by(|a, b| b.worst_quality.total_cmp(&a.worst_quality));
    Ok(OutputSelection {
        values: values.to_vec(),
        ranked,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::state_space::tests::two_mass;

    #[test]
    fn subsets_are_enumerated_once_each_in_order() {
        let mut s = vec![0, 1];
        let mut seen = vec![s.clone()];
        while next_subset(&mut s, 4) {
            seen.push(s.clone());
        }
        assert_eq!(
            seen,
            [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]].map(|x| x.to_vec())
        );
        assert_eq!(binomial(4, 2), 6);
        assert_eq!(binomial(30, 15), 155_117_520);
    }

    #[test]
    fn the_ranking_is_each_subsets_worst_gramian_quality() {
        // Every score is Q of the gramian checked independently (the Lyapunov residual of
        // AᵀW + WA + CᵀC below 1e-9 of ‖CᵀC‖; one output's noise weight scales W and not
        // its condition number), taken at its worst over the values; the ranking is by it.
        let robot = two_mass(&[0.2, 0.3, 0.4]);
        let values = [0.2, 0.3, 0.4];
        let one = select_outputs(&robot, 1, &[], &values, GramianKind::Continuous, true).unwrap();
        assert_eq!(one.ranked.len(), 3);
        for choice in &one.ranked {
            for (i, &v) in values.iter().enumerate() {
                let m = robot.at(v).unwrap();
                let k = choice.outputs[0];
                let c = m.outputs.c.rows(k, 1).into_owned();
                let w = GramianSolver::for_matrix(&m.a, GramianKind::Continuous)
                    .unwrap()
                    .gramian(&c, Some(&DVector::from_element(1, 1.0)))
                    .unwrap()
                    .w;
                let residual = &m.a.transpose() * &w + &w * &m.a + c.transpose() * &c;
                assert!(residual.norm() < 1e-9 * (c.transpose() * &c).norm());
                let q = observation_quality(&w);
                // Q is a ratio in [0, 1] whose small values carry the round-off of W's
                // largest eigenvalue (ε·σ_max): 1e-12 absolute on top of 1e-6 relative.
                assert!(
                    (q - choice.quality[i]).abs() <= 1e-6 * q + 1e-12,
                    "{q} vs {}",
                    choice.quality[i]
                );
            }
            let worst = choice.quality.iter().copied().fold(f64::INFINITY, f64::min);
            assert_eq!(choice.worst_quality, worst);
        }
        assert!(
            one.ranked
                .windows(2)
                .all(|w| w[0].worst_quality >= w[1].worst_quality)
        );
        // With the cart's encoder fixed, the second sensor is chosen among the other two.
        let two = select_outputs(&robot, 2, &[2], &values, GramianKind::Continuous, true).unwrap();
        assert_eq!(two.ranked.len(), 2);
        assert!(two.ranked.iter().all(|c| c.outputs.contains(&2)));
        // Bad requests name their key.
        let e = select_outputs(&robot, 4, &[], &values, GramianKind::Continuous, true);
        assert!(e.unwrap_err().to_string().contains("sensors"));
        let e = select_outputs(&robot, 1, &[], &[0.9], GramianKind::Continuous, true);
        assert!(e.unwrap_err().to_string().contains("at"));
    }
}
