//! Selection and weights as pure functions of the candidates' scores (thesis §6.5): the
//! switching rule with hysteresis (MMSAE), the weights w_i of weighted averaging (MMWAAE)
//! for each scoring (for output residuals a local posterior whose temperature the scores
//! give), the excitation test of §6.8.1 and the parameter estimate with its
//! weighted spread.
//!
//! Not here: computing the scores ([`super::engines`]) or blending the states (the bank's
//! step, which owns the observers).

use super::spec::{BankSpec, Scoring, Selection};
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

/// The sharpness ρ = (h/σ)² at which the output-residual posterior's standard deviation σ
/// is 0.6 grid steps h: the width at which a weighted mean over the best candidate and its
/// neighbours recovers an optimum between them with the least bias (within 5 % of a step
/// for a quadratic score, tested). Larger ρ tends to switching, smaller to the mean of the
/// neighbourhood.
pub const INTERPOLATING_SHARPNESS: f64 = 1.0 / (0.6 * 0.6);

/// Where each candidate sits on the grid (`[candidate][axis]` indices, first axis
/// fastest in the flat index).
pub(super) struct Grid<'a> {
    pub index: &'a [Vec<usize>],
    pub axis_len: &'a [usize],
}

/// Writes the normalised weights for the spec's scoring and sharpness:
/// - output residual: the local posterior of [`output_residual_posterior`], its curvature
///   at least `excitation_threshold`·J_min (differences the bank calls noise do not
///   sharpen it);
/// - Bayesian: the probabilities exp(−score);
/// - state difference: exp(−ρ·J)^p relative to the best, exp(−ρp(J − J_min)) (eq. 292).
pub(super) fn weights(
    arch: pulp::Arch,
    spec: &BankSpec,
    scores: &[f64],
    e: Extremes,
    grid: &Grid,
    out: &mut [f64],
) {
    let sharpness = spec.weight_sharpness;
    match &spec.scoring {
        Scoring::OutputResidual => {
            let floor = spec.excitation_threshold * e.j_min;
            output_residual_posterior(scores, e.best, grid, sharpness, floor, out);
        }
        Scoring::Bayesian { .. } => {
            packed::normalised_weights(arch, scores, 1.0, 1.0, 0.0, out);
        }
        Scoring::StateDifference(sd) => {
            let rho = sharpness * sd.exponent;
            packed::normalised_weights(arch, scores, rho, 1.0, e.j_min, out);
        }
    }
}

/// The output-residual weights as a posterior over the parameter (thesis §6.5: an
/// estimate between the candidates).
///
/// Near its optimum θ* the residual energy is quadratic in the parameter error,
/// J(θ) ≈ J* + Σ_a ½κ_a(θ_a − θ*_a)², and the posterior of a likelihood exp(−J/T) is
/// Gaussian about θ* (the Laplace approximation, here with a diagonal Hessian). Far from
/// it the energy saturates (a badly mismatched low-gain filter still follows its
/// measurements loosely; on §6.4.1 the 0.200 kg candidate scores below the 0.225 kg one),
/// so the far candidates' scores are not a likelihood, and under the sharp likelihood of
/// the data their posterior mass is nil anyway: the weights live on the best candidate and
/// its neighbours (one step along each axis, the 3^axes block clipped at the edges) and
/// are 0 elsewhere.
///
/// Along each axis a the temperature comes from the scores through the best: their second
/// difference D_a = J(−h) − 2J(0) + J(h) = κ_a·h² (the three points nearest the best at an
/// edge; at least twice the step to its nearer neighbour, so a locally flat or concave
/// reading cannot make the weights sharper; on a two-value axis, twice that step; and at
/// least `floor`, the size of a difference that is noise, so that scores at the noise
/// floor give a flat posterior and the weights stay well conditioned). The
/// axis's weights are v_a(o) ∝ exp(−ρ·(J(o) − J(0))/D_a) for the neighbours o = −1, 0, 1
/// along it, whose standard deviation is h/√ρ (ρ = [`INTERPOLATING_SHARPNESS`] makes it
/// 0.6 steps), and a candidate of the block weighs ∏_a v_a(o_a). Scores all equal along
/// an axis (no excitation) weigh its neighbours equally. Allocation-free.
pub(super) fn output_residual_posterior(
    scores: &[f64],
    best: usize,
    grid: &Grid,
    sharpness: f64,
    floor: f64,
    out: &mut [f64],
) {
    const MAX_AXES: usize = 3;
    let at = &grid.index[best];
    // v[a][o + 1]: the weight along axis a of the neighbour at offset o (0 off the grid).
    let mut v = [[0.0f64; 3]; MAX_AXES];
    let mut stride = 1;
    for (a, &n) in grid.axis_len.iter().enumerate().take(MAX_AXES) {
        let k = at[a];
        // The score at index j along this axis, the other coordinates those of the best.
        let along = |j: usize| scores[best + j * stride - k * stride];
        let d = axis_curvature(n, k, along).max(floor);
        for (slot, o) in v[a].iter_mut().zip(-1isize..=1) {
            let Some(j) = k.checked_add_signed(o).filter(|j| *j < n) else {
                continue;
            };
            *slot = if d > 0.0 {
                (-sharpness * (along(j) - along(k)) / d).exp()
            } else {
                1.0
            };
        }
        let sum: f64 = v[a].iter().sum();
        for w in &mut v[a] {
            *w /= sum;
        }
        stride *= n;
    }
    out.fill(0.0);
    let axes = grid.axis_len.len().min(MAX_AXES);
    for code in 0..3usize.pow(axes as u32) {
        let (mut flat, mut stride, mut c, mut w) = (0, 1, code, 1.0);
        for (a, &n) in grid.axis_len.iter().enumerate().take(axes) {
            let o = c % 3;
            c /= 3;
            w *= v[a][o];
            // Off the grid (w = 0): any index will do, nothing is written.
            flat += (at[a] + o).saturating_sub(1).min(n - 1) * stride;
            stride *= n;
        }
        if w > 0.0 {
            out[flat] = w;
        }
    }
}

/// D_a along an axis of `n` values through index `k` (`along(j)`: the score at index j):
/// the second difference of the three points nearest k, at least twice the step from k to
/// its nearer neighbour; 0 for a single value.
fn axis_curvature(n: usize, k: usize, along: impl Fn(usize) -> f64) -> f64 {
    if n < 2 {
        return 0.0;
    }
    let step_to_nearer = [k.checked_sub(1), (k + 1 < n).then_some(k + 1)]
        .into_iter()
        .flatten()
        .map(|j| along(j) - along(k))
        .fold(f64::INFINITY, f64::min);
    let second = if n >= 3 {
        let c = k.clamp(1, n - 2);
        along(c - 1) - 2.0 * along(c) + along(c + 1)
    } else {
        0.0
    };
    second.max(2.0 * step_to_nearer).max(0.0)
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
        run_641_with, state_difference, table11_bank,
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

    #[test]
    fn output_residual_weighted_averaging_lands_between_the_two_best_nearer_the_truth() {
        // §6.4.1 (truth 0.281 kg): with the local posterior at the interpolating sharpness
        // the estimate lies strictly between 0.275 and 0.300 kg and nearer the truth than
        // either candidate (0.275 is 0.006 kg away). Measured: 0.2776 kg (weights 0.12,
        // 0.66 and 0.22 on 0.250, 0.275 and 0.300 kg), with and without noise; the old
        // weights exp(−10(J/J_min − 1)) ended on 0.27500000000000224.
        for noise in [false, true] {
            let mut spec = table11_bank(Selection::WeightedAverage);
            spec.weight_sharpness = INTERPOLATING_SHARPNESS;
            let est = run_641_with(spec, noise);
            let m = est.parameters[0];
            assert!(m > 0.275 + 1e-3 && m < 0.300, "noise {noise}: {m}");
            assert!((m - 0.281).abs() < 0.006, "noise {noise}: {m}");
            assert!(
                est.spread[0] > 1e-3 && est.spread[0] < 0.025,
                "{:?}",
                est.spread
            );
            assert!((est.weights.sum() - 1.0).abs() < 1e-12);
            // Only the best and its neighbours carry weight.
            assert_eq!(est.weights[0], 0.0);
            assert_eq!(est.weights[1], 0.0);
        }
    }

    /// The weighted mean of `grid` values (flat, first axis fastest) along `axis`.
    fn mean_along(weights: &[f64], grid: &Grid, axis: usize) -> f64 {
        weights
            .iter()
            .zip(grid.index)
            .map(|(w, at)| w * at[axis] as f64)
            .sum()
    }

    /// The flat grid of `axis_len` as `[candidate][axis]` indices.
    fn indices(axis_len: &[usize]) -> Vec<Vec<usize>> {
        let total: usize = axis_len.iter().product();
        (0..total)
            .map(|mut flat| {
                axis_len
                    .iter()
                    .map(|n| {
                        let k = flat % n;
                        flat /= n;
                        k
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn the_local_posterior_interpolates_a_quadratic_score_within_five_percent_of_a_step() {
        // J = 2 + Σ_a c_a (θ_a − θ*_a)² on a 7 × 5 grid of unit steps (curvatures 3 and
        // 40, each axis its own temperature): the weighted mean recovers θ* to 0.05 steps
        // for optima up to half a step from a candidate, along both axes; weights sum to 1 and vanish outside the
        // 3 × 3 block around the best.
        let axis_len = [7, 5];
        let index = indices(&axis_len);
        let grid = Grid {
            index: &index,
            axis_len: &axis_len,
        };
        let mut weights = vec![0.0; index.len()];
        for (o0, o1) in [(0.0, 0.0), (0.24, -0.1), (-0.45, 0.3), (0.49, 0.49)] {
            let opt = [3.0 + o0, 2.0 + o1];
            let scores: Vec<f64> = index
                .iter()
                .map(|at| {
                    let d0 = at[0] as f64 - opt[0];
                    let d1 = at[1] as f64 - opt[1];
                    2.0 + 3.0 * d0 * d0 + 40.0 * d1 * d1
                })
                .collect();
            let best = Extremes::of(&scores).best;
            output_residual_posterior(
                &scores,
                best,
                &grid,
                INTERPOLATING_SHARPNESS,
                0.0,
                &mut weights,
            );
            assert!((weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            for (w, at) in weights.iter().zip(&index) {
                let near = at
                    .iter()
                    .zip(&index[best])
                    .all(|(a, b)| a.abs_diff(*b) <= 1);
                assert!(
                    near || *w == 0.0,
                    "weight {w} at {at:?}, best {:?}",
                    index[best]
                );
            }
            for axis in 0..2 {
                let m = mean_along(&weights, &grid, axis);
                assert!(
                    (m - opt[axis]).abs() < 0.05,
                    "optimum {opt:?}, axis {axis}: mean {m}"
                );
            }
        }
        // One axis alone: within 0.05 steps everywhere up to half a step.
        let axis_len = [7];
        let index = indices(&axis_len);
        let grid = Grid {
            index: &index,
            axis_len: &axis_len,
        };
        let mut weights = vec![0.0; 7];
        for k in 0..=20 {
            let opt = 3.0 - 0.5 + 0.05 * k as f64;
            let scores: Vec<f64> = (0..7)
                .map(|j| 1.0 + 3.0 * (j as f64 - opt).powi(2))
                .collect();
            let best = Extremes::of(&scores).best;
            output_residual_posterior(
                &scores,
                best,
                &grid,
                INTERPOLATING_SHARPNESS,
                0.0,
                &mut weights,
            );
            let m = mean_along(&weights, &grid, 0);
            assert!((m - opt).abs() < 0.05, "optimum {opt}: mean {m}");
        }
        // Equal scores: the neighbourhood weighs equally.
        output_residual_posterior(
            &[1.0; 7],
            3,
            &grid,
            INTERPOLATING_SHARPNESS,
            0.0,
            &mut weights,
        );
        assert_eq!(
            weights,
            [0.0, 0.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0, 0.0, 0.0]
        );
    }
}
