//! Selection and weights as pure functions of the candidates' scores (thesis §6.5): the
//! switching rule with hysteresis (MMSAE), the weights w_i of weighted averaging (MMWAAE)
//! for each scoring, the excitation test of §6.8.1 and the parameter estimate with its
//! weighted spread.
//!
//! Not here: computing the scores ([`super::engines`]) or blending the states (the bank's
//! step, which owns the observers).

use super::spec::{Scoring, Selection};
use crate::estimate::packed;

/// The scores' extremes: the best (lowest) candidate, J_min (floored at the smallest
/// positive f64 so ratios stay finite) and J_max.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Extremes {
    pub best: usize,
    pub j_min: f64,
    pub j_max: f64,
}

impl Extremes {
    pub fn of(scores: &[f64]) -> Self {
        let (best, j_min, j_max) = packed::min_max(scores);
        Self {
            best,
            j_min: j_min.max(f64::MIN_POSITIVE),
            j_max,
        }
    }
}

/// Bayesian scores are −ln p up to a constant: renormalised so the best is 0, and floored at
/// `log_floor` below it so no model is ever ruled out for good (a model can recover after
/// the plant changes).
pub(super) fn floor_log_probabilities(scores: &mut [f64], log_floor: f64) {
    let best = scores.iter().copied().fold(f64::INFINITY, f64::min);
    for s in scores.iter_mut() {
        *s = (*s - best).min(-log_floor);
    }
}

/// The selected candidate after a step: the best, except that switching keeps `current`
/// until another is better by the hysteresis (a score below (1 − h) of the current one;
/// for log-probabilities, ahead by more than −ln(1 − h)). The first sample always takes the
/// best.
pub(super) fn select(
    scoring: &Scoring,
    selection: Selection,
    scores: &[f64],
    best: usize,
    current: usize,
    first_sample: bool,
) -> usize {
    let Selection::Switching { hysteresis } = selection else {
        return best;
    };
    let better = match scoring {
        Scoring::OutputResidual | Scoring::StateDifference(_) => {
            scores[best] < (1.0 - hysteresis) * scores[current]
        }
        Scoring::Bayesian { .. } => scores[current] > -(1.0 - hysteresis).ln(),
    };
    if better || first_sample {
        best
    } else {
        current
    }
}

/// Writes the normalised weights w_i ∝ exp(−ρ·(J_i·scale − offset)) for `scoring`:
/// - output residual: exp(−ρ(J/J_min − 1)), ρ the bank's sharpness;
/// - Bayesian: the probabilities exp(−score);
/// - state difference: exp(−ρ·J)^p relative to the best, exp(−ρp(J − J_min)) (eq. 292).
pub(super) fn weights(
    arch: pulp::Arch,
    scoring: &Scoring,
    sharpness: f64,
    scores: &[f64],
    j_min: f64,
    out: &mut [f64],
) {
    let (rho, scale, offset) = match scoring {
        Scoring::OutputResidual => (sharpness, 1.0 / j_min, 1.0),
        Scoring::Bayesian { .. } => (1.0, 1.0, 0.0),
        Scoring::StateDifference(sd) => (sharpness * sd.exponent, 1.0, j_min),
    };
    packed::normalised_weights(arch, scores, rho, scale, offset, out);
}

/// Nothing distinguishes the models yet (§6.8.1): the residual scores are within the
/// threshold of each other (J_max/J_min − 1), or every log-probability is within it of the
/// best.
pub(super) fn low_excitation(scoring: &Scoring, e: Extremes, threshold: f64) -> bool {
    match scoring {
        Scoring::OutputResidual | Scoring::StateDifference(_) => {
            e.j_max / e.j_min - 1.0 < threshold
        }
        Scoring::Bayesian { .. } => e.j_max < threshold,
    }
}

/// The estimate of parameter `axis` and its variance over the candidates: the selected
/// candidate's value (variance 0) when switching, the weighted mean and variance when
/// averaging.
pub(super) fn parameter_moments(
    selection: Selection,
    weights: &[f64],
    grid: &[Vec<f64>],
    selected: usize,
    axis: usize,
) -> (f64, f64) {
    match selection {
        Selection::Switching { .. } => (grid[selected][axis], 0.0),
        Selection::WeightedAverage => {
            let mean: f64 = weights.iter().zip(grid).map(|(w, g)| w * g[axis]).sum();
            let var: f64 = weights
                .iter()
                .zip(grid)
                .map(|(w, g)| w * (g[axis] - mean).powi(2))
                .sum();
            (mean, var)
        }
    }
}

/// The candidate at `index` (per axis) is on the edge of an axis with more than one value.
pub(super) fn on_grid_edge(index: &[usize], axis_len: &[usize]) -> bool {
    index
        .iter()
        .zip(axis_len)
        .any(|(&k, &n)| n > 1 && (k == 0 || k == n - 1))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::bank::Bank;
    use crate::estimate::fixtures::{
        plant_at_rest, robot_with_three_accelerometers, round_trips, run_641, run_641_truth,
        state_difference, table11_bank,
    };

    #[test]
    fn switching_bank_selects_0_275_kg_for_a_true_0_281_kg() {
        for noise in [false, true] {
            let est = run_641(Selection::Switching { hysteresis: 0.05 }, noise);
            assert!(
                (est.parameters[0] - 0.275).abs() < 1e-12,
                "noise {noise}: {:?}",
                est.parameters
            );
        }
    }

    #[test]
    fn weighted_averaging_lands_between_the_two_best_candidates() {
        let est = run_641(Selection::WeightedAverage, false);
        let m = est.parameters[0];
        assert!(m > 0.25 && m < 0.30, "{m}");
        assert!((m - 0.281).abs() < (0.25f64 - 0.281).abs(), "{m}");
        assert!((est.weights.sum() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bayesian_bank_identifies_the_payload_and_recovers_after_a_change() {
        // The classic MMAE on the §6.4.1 setup selects 0.275 kg; after the plant's payload
        // changes the floored log-probabilities let another model take over.
        let truth = robot_with_three_accelerometers(0.281);
        let model = robot_with_three_accelerometers(0.25);
        let mut spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        spec.scoring = Scoring::Bayesian {
            log_floor: (1e-6f64).ln(),
        };
        let mut plant = plant_at_rest(&truth, true, 4);
        let mut bank = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
        let mut est = bank.new_estimate();
        let cycle = round_trips();
        let sensors = truth.sensors().to_vec();
        let mut y = Vec::new();
        let mut before_change = 0.0;
        for k in 0..(cycle.duration_s() * 1000.0) as usize {
            if k == 3300 {
                before_change = est.parameters[0];
                plant.set_tip_mass(0.205).unwrap();
            }
            let u = cycle.at(k as f64 / 1000.0).0;
            plant.measure(&sensors, u, &mut y);
            bank.step(u, &y, &mut est).unwrap();
            plant.step(u);
        }
        assert!(
            (before_change - 0.275).abs() < 1e-12,
            "before the change: {before_change}"
        );
        assert!(
            (est.parameters[0] - 0.2).abs() < 1e-12,
            "after the change: {:?}",
            est.parameters
        );
    }

    #[test]
    fn true_payloads_on_a_candidate_are_recovered_exactly() {
        // §6.4.1 setup with the truth on each Table 11 candidate in turn, with noise, for
        // the output-residual and the state-difference sub-estimators.
        for truth_kg in [0.2, 0.225, 0.25, 0.275, 0.3] {
            for spec in [
                table11_bank(Selection::Switching { hysteresis: 0.05 }),
                state_difference(Selection::Switching { hysteresis: 0.05 }, 1e-4),
            ] {
                let scoring = spec.scoring.clone();
                let est = run_641_truth(spec, truth_kg, true);
                assert!(
                    (est.parameters[0] - truth_kg).abs() < 1e-12,
                    "truth {truth_kg} kg, {scoring:?}: {:?}",
                    est.parameters
                );
            }
        }
    }
}
