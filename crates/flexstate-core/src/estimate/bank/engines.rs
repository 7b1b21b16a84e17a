//! The three engines that step every candidate's observers and keep their scores: the
//! vectorised kernel of [`crate::estimate::packed`] (eight models per instruction), its
//! compact form [`crate::estimate::compact`] (modal coordinates, single precision), and the
//! scalar reference, one [`LinearObserver`] pair per model (plus the two single-sensor
//! observers of the state-difference sub-estimator, which has no packed kernel). Scores:
//! the low-passed low-gain residual energy J_i = LPF_τ(Σ_s r_s²/σ_s²) (§6.6.1), the
//! Bayesian −ln p increment ½(rᵀS⁻¹r + ln det S), or γᵀWγ with γ = (ΛᵀΛ)⁻¹Λᵀδ_z (eq. 291).
//!
//! Not here: what the scores mean (selection and weights, [`super::select`]).

use nalgebra::{DMatrix, DVector};

use super::candidate::Built;
use super::pose::CandidateAt;
use super::spec::{Engine, Scoring};
use super::{BankError, MAX_BANK_BYTES};
use crate::estimate::compact::{CompactBank, CompactModel};
use crate::estimate::observer::{LinearObserver, ObserverError, ObserverForm};
use crate::estimate::packed::{self, PackedBank, PackedModel, PackedScoring};

/// The two single-sensor observers of the state-difference sub-estimator and (ΛᵀΛ)⁻¹Λᵀ.
#[derive(Clone)]
struct DiffObservers {
    a: LinearObserver,
    b: LinearObserver,
    lambda_pinv: DMatrix<f64>,
}

/// One model's observers on the reference engine.
#[derive(Clone)]
struct ReferencePair {
    high: LinearObserver,
    low: LinearObserver,
    diff: Option<DiffObservers>,
    /// S⁻¹ and ln det S of the high-gain filter's innovations (Bayesian scoring).
    s_inv: DMatrix<f64>,
    log_det_s: f64,
    score: f64,
}

/// The reference engine: every model's observers, and the state-difference scratch
/// (δ_z, γ and W's diagonal).
#[derive(Clone)]
pub(super) struct Reference {
    pairs: Vec<ReferencePair>,
    delta: DVector<f64>,
    gamma: DVector<f64>,
    mode_weights: Vec<f64>,
}

/// The observers of every candidate, on one engine.
#[derive(Clone)]
pub(super) enum Observers {
    Packed(PackedBank),
    Compact(CompactBank),
    Reference(Reference),
}

/// What one step of the observers reads besides the sample.
pub(super) struct StepInputs<'a> {
    pub scoring: &'a Scoring,
    /// The previous sample's input (the observers' z̄ uses it).
    pub u_prev: f64,
    /// 1/σ_s² per sensor (0 for an excluded sensor).
    pub inv_noise_var: &'a [f64],
    /// The scores' low-pass factor per sample.
    pub alpha: f64,
    pub pool: Option<&'a rayon::ThreadPool>,
}

impl Observers {
    /// Checks the model's size against the kernel's caps and the memory cap, then allocates
    /// the observers' storage for `total` models of `dm`'s shape, at rest at input `u0`.
    pub fn allocate(
        engine: Engine,
        scoring: &Scoring,
        total: usize,
        dm: &crate::model::DiscreteModel,
        u0: f64,
    ) -> Result<Self, BankError> {
        let (n, p) = (dm.ad.nrows(), dm.outputs.c.nrows());
        for (key, what, value, max) in [
            ("bank", "states", n, packed::MAX_STATES),
            ("sensors", "outputs", p, packed::MAX_OUTPUTS),
        ] {
            if value > max {
                return Err(BankError::TooLarge {
                    key,
                    what,
                    value,
                    max,
                });
            }
        }
        let packed_scoring = match scoring {
            Scoring::Bayesian { .. } => PackedScoring::Likelihood,
            _ => PackedScoring::LowGainResidual,
        };
        // The packed and reference engines hold about the same: matrices, gains and states
        // per model.
        let per_model = match engine {
            Engine::Compact => CompactBank::bytes_per_model_for(n, p),
            _ => PackedBank::bytes_per_model_for(n, p, packed_scoring),
        };
        if total
            .checked_mul(per_model)
            .is_none_or(|b| b > MAX_BANK_BYTES)
        {
            return Err(BankError::Memory {
                models: total,
                bytes_per_model: per_model,
                cap_mib: MAX_BANK_BYTES >> 20,
            });
        }
        let modes = n / 2;
        // The state-difference sub-estimator (three observers per model) has no packed
        // kernel: it always runs on the scalar engine.
        Ok(match (engine, scoring) {
            (Engine::Vectorised, Scoring::OutputResidual | Scoring::Bayesian { .. }) => {
                Observers::Packed(PackedBank::new(total, n, p, packed_scoring))
            }
            // The spec's check refused the other scorings; block_diagonalize odd sizes.
            (Engine::Compact, _) => Observers::Compact(CompactBank::new(total, n, p, u0)),
            _ => Observers::Reference(Reference {
                pairs: Vec::with_capacity(total),
                delta: DVector::zeros(n),
                gamma: DVector::zeros(modes),
                mode_weights: match scoring {
                    Scoring::StateDifference(sd) if !sd.mode_weights.is_empty() => {
                        sd.mode_weights.clone()
                    }
                    _ => vec![1.0; modes],
                },
            }),
        })
    }

    /// Adds built candidate `flat` (the next in order), at rest at `z0`, input `u0` held.
    pub fn push(
        &mut self,
        flat: usize,
        b: &Built,
        scoring: &Scoring,
        u0: f64,
    ) -> Result<(), BankError> {
        let bd = &b.dm.bd.column(0).into_owned();
        let d = &b.dm.outputs.d.column(0).into_owned();
        match self {
            Observers::Packed(p) => {
                let second = match scoring {
                    Scoring::Bayesian { .. } => &b.s_inv,
                    _ => &b.l_low,
                };
                p.set_model(
                    flat,
                    &PackedModel {
                        ad: &b.dm.ad,
                        bd: bd.as_slice(),
                        c: &b.dm.outputs.c,
                        d: d.as_slice(),
                        l_high: &b.l_high,
                        second,
                        log_det_s: b.log_det_s,
                    },
                );
                p.reset_model(flat, &b.z0);
            }
            Observers::Compact(c) => {
                let form = b.compact.as_ref().expect("built for the compact engine");
                c.set_model(
                    flat,
                    &CompactModel {
                        form: &form.form,
                        equilibrium: &form.equilibrium,
                        bd,
                        c: &b.dm.outputs.c,
                        d,
                        l_high: &b.l_high,
                        l_low: &b.l_low,
                    },
                );
                c.reset_model(flat, &b.z0);
            }
            Observers::Reference(r) => {
                let observer = |dm, l| -> Result<LinearObserver, ObserverError> {
                    let mut o = LinearObserver::new(dm, l, ObserverForm::Current)?;
                    o.reset(&b.z0, u0)?;
                    Ok(o)
                };
                let diff = match &b.diff {
                    Some(d) => Some(DiffObservers {
                        a: observer(&d.models[0], d.gains[0].clone())?,
                        b: observer(&d.models[1], d.gains[1].clone())?,
                        lambda_pinv: d.lambda_pinv.clone(),
                    }),
                    None => None,
                };
                r.pairs.push(ReferencePair {
                    diff,
                    high: observer(&b.dm, b.l_high.clone())?,
                    low: observer(&b.dm, b.l_low.clone())?,
                    s_inv: b.s_inv.clone(),
                    log_det_s: b.log_det_s,
                    score: 0.0,
                });
            }
        }
        Ok(())
    }

    /// Replaces candidate `i`'s model and filters in place, keeping its states (a
    /// pose-scheduled bank; not the compact engine, which `Bank::pose_scheduled` refuses).
    /// Allocation-free.
    pub fn set_candidate(&mut self, i: usize, m: &CandidateAt, scoring: &Scoring) {
        let (dm, f) = (&m.model, &m.filters);
        match self {
            Observers::Packed(p) => {
                let second = match scoring {
                    Scoring::Bayesian { .. } => &f.s_inv,
                    _ => &f.l_low,
                };
                p.set_model(
                    i,
                    &PackedModel {
                        ad: &dm.ad,
                        bd: dm.bd.as_slice(),
                        c: &dm.outputs.c,
                        d: dm.outputs.d.as_slice(),
                        l_high: &f.l_high,
                        second,
                        log_det_s: f.log_det_s,
                    },
                );
            }
            Observers::Reference(r) => {
                let pair = &mut r.pairs[i];
                // Same shapes and finite by construction (the grid's own designs).
                let _ = pair.high.set_model(dm, &f.l_high);
                let _ = pair.low.set_model(dm, &f.l_low);
                pair.s_inv.copy_from(&f.s_inv);
                pair.log_det_s = f.log_det_s;
            }
            Observers::Compact(_) => {
                unreachable!("Bank::pose_scheduled refuses the compact engine")
            }
        }
    }

    /// The engine stepping the observers.
    pub fn engine(&self) -> Engine {
        match self {
            Observers::Packed(_) => Engine::Vectorised,
            Observers::Compact(_) => Engine::Compact,
            Observers::Reference(_) => Engine::ScalarReference,
        }
    }

    /// Steps every model's observers on sample (u, y) and updates its score.
    pub fn step(&mut self, u: f64, y: &[f64], s: &StepInputs) -> Result<(), ObserverError> {
        match self {
            Observers::Packed(p) => {
                p.step(s.u_prev, u, y, s.inv_noise_var, s.alpha, s.pool);
                Ok(())
            }
            Observers::Compact(c) => {
                c.step(s.u_prev, u, y, s.inv_noise_var, s.alpha, s.pool);
                Ok(())
            }
            Observers::Reference(r) => r.step(u, y, s),
        }
    }

    /// Advances every model's observers one sample on input u(k) (u(k−1) = `u_prev`)
    /// without a measurement; scores unchanged.
    pub fn coast(&mut self, u: f64, u_prev: f64) {
        match self {
            Observers::Packed(p) => p.coast(u_prev),
            Observers::Compact(c) => c.coast(u_prev),
            Observers::Reference(r) => {
                for c in r.pairs.iter_mut() {
                    c.high.coast(u);
                    c.low.coast(u);
                    if let Some(d) = c.diff.as_mut() {
                        d.a.coast(u);
                        d.b.coast(u);
                    }
                }
            }
        }
    }

    pub fn scores_into(&self, out: &mut [f64]) {
        match self {
            Observers::Packed(p) => p.scores_into(out),
            Observers::Compact(c) => c.scores_into(out),
            Observers::Reference(r) => {
                for (o, c) in out.iter_mut().zip(&r.pairs) {
                    *o = c.score;
                }
            }
        }
    }

    pub fn set_scores(&mut self, scores: &[f64]) {
        match self {
            Observers::Packed(p) => p.set_scores(scores),
            Observers::Compact(c) => c.set_scores(scores),
            Observers::Reference(r) => {
                for (c, s) in r.pairs.iter_mut().zip(scores) {
                    c.score = *s;
                }
            }
        }
    }

    /// Restarts every observer of model `i` from `z` (input `u_prev` held) with score 0.
    pub fn reset_model(&mut self, i: usize, z: &DVector<f64>, u_prev: f64) {
        match self {
            Observers::Packed(p) => p.reset_model(i, z),
            Observers::Compact(c) => c.reset_model(i, z),
            Observers::Reference(r) => {
                // Shapes match by construction, so these cannot fail.
                let c = &mut r.pairs[i];
                let _ = c.high.reset(z, u_prev);
                let _ = c.low.reset(z, u_prev);
                if let Some(d) = c.diff.as_mut() {
                    let _ = d.a.reset(z, u_prev);
                    let _ = d.b.reset(z, u_prev);
                }
                c.score = 0.0;
            }
        }
    }

    /// Replaces model `i`'s high- and low-gain observer gains in place.
    pub fn set_gains(&mut self, i: usize, high: &DMatrix<f64>, low: &DMatrix<f64>) {
        match self {
            Observers::Packed(p) => p.set_gains(i, high, low),
            Observers::Compact(c) => c.set_gains(i, high, low),
            Observers::Reference(r) => {
                // Shapes match by construction.
                let _ = r.pairs[i].high.set_gain(high);
                let _ = r.pairs[i].low.set_gain(low);
            }
        }
    }

    pub fn high_state_into(&self, i: usize, out: &mut [f64]) {
        match self {
            Observers::Packed(p) => p.high_state_into(i, out),
            Observers::Compact(c) => c.high_state_into(i, out),
            Observers::Reference(r) => out.copy_from_slice(r.pairs[i].high.state().as_slice()),
        }
    }

    /// Calls `f(j, z_j)` for each entry of model `i`'s high-gain prediction ẑ(k+1|k) from
    /// the last input `u_last`; `pred` is the reference engine's scratch.
    pub fn predict_high(
        &self,
        i: usize,
        u_last: f64,
        pred: &mut DVector<f64>,
        mut f: impl FnMut(usize, f64),
    ) {
        match self {
            Observers::Packed(p) => p.predict_high(i, u_last, f),
            Observers::Compact(c) => c.predict_high(i, u_last, f),
            Observers::Reference(r) => {
                r.pairs[i].high.predict(pred);
                for (j, z) in pred.iter().enumerate() {
                    f(j, *z);
                }
            }
        }
    }
}

impl Reference {
    fn step(&mut self, u: f64, y: &[f64], s: &StepInputs) -> Result<(), ObserverError> {
        for c in self.pairs.iter_mut() {
            c.high.step(u, y)?;
            match s.scoring {
                Scoring::OutputResidual => {
                    c.low.step(u, y)?;
                    let e: f64 = c
                        .low
                        .residual()
                        .iter()
                        .zip(s.inv_noise_var)
                        .map(|(r, w)| r * r * w)
                        .sum();
                    c.score += s.alpha * (e - c.score);
                }
                Scoring::StateDifference(sd) => {
                    let d = c.diff.as_mut().expect("built with the scoring");
                    let [a, b] = sd.sensors;
                    d.a.step(u, &y[a..=a])?;
                    d.b.step(u, &y[b..=b])?;
                    // δ_z = ẑ_a − ẑ_b; γ = (ΛᵀΛ)⁻¹Λᵀδ_z (eq. 291); q = γᵀWγ.
                    self.delta.copy_from(d.a.state());
                    self.delta -= d.b.state();
                    self.gamma.gemv(1.0, &d.lambda_pinv, &self.delta, 0.0);
                    let q: f64 = self
                        .gamma
                        .iter()
                        .zip(&self.mode_weights)
                        .map(|(g, w)| w * g * g)
                        .sum();
                    c.score += s.alpha * (q - c.score);
                }
                Scoring::Bayesian { .. } => {
                    // score = −ln p (up to a constant): += ½(rᵀS⁻¹r + ln det S).
                    let r = c.high.residual();
                    let mut q = 0.0;
                    for i in 0..r.len() {
                        for j in 0..r.len() {
                            q += r[i] * c.s_inv[(i, j)] * r[j];
                        }
                    }
                    c.score += 0.5 * (q + c.log_det_s);
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::estimate::bank::{Axis, Bank, BankSpec, Parameter, Selection};
    use crate::estimate::fixtures::{
        drive, moves_641, plant_at_rest, relative_gap, robot_with_three_accelerometers,
        step_through, table11_bank,
    };
    use crate::model::Robot;
    use crate::model::presets::{self, flashman_table10};

    #[test]
    fn vectorised_engine_agrees_with_the_scalar_reference() {
        // 13 candidates (a partial last block of eight), both scorings, both selections:
        // states and weights agree to 1e-12 relative to each sample's largest entry, the tip
        // position to 1e-12 of its largest excursion, over 1500 samples.
        let truth = robot_with_three_accelerometers(0.262);
        let model = robot_with_three_accelerometers(0.25);
        let scorings = [
            Scoring::OutputResidual,
            Scoring::Bayesian {
                log_floor: (1e-6f64).ln(),
            },
        ];
        for scoring in scorings {
            for selection in [
                Selection::Switching { hysteresis: 0.05 },
                Selection::WeightedAverage,
            ] {
                let mut spec = table11_bank(selection);
                spec.scoring = scoring.clone();
                spec.axes = vec![Axis {
                    parameter: Parameter::TipMassKg,
                    values: vec![
                        0.2, 0.23, 0.26, 0.29, 0.32, 0.35, 0.38, 0.41, 0.44, 0.47, 0.5, 0.53, 0.56,
                    ],
                }];
                let mut runs = Vec::new();
                for engine in [Engine::ScalarReference, Engine::Vectorised] {
                    spec.engine = engine;
                    let mut bank = Bank::new(&model, spec.clone(), 1000.0, 0.01).unwrap();
                    assert_eq!(bank.engine(), engine);
                    runs.push(drive(&mut bank, &truth, 1500));
                }
                let mut worst = [0.0f64; 3];
                for (a, b) in runs[0].iter().zip(&runs[1]) {
                    assert_eq!(a.selected, b.selected, "{scoring:?} {selection:?}");
                    assert!(
                        b.weights
                            .iter()
                            .chain(b.state.iter())
                            .all(|x| x.is_finite()),
                        "{scoring:?} {selection:?}: non-finite weights or state"
                    );
                    worst[0] = worst[0].max(relative_gap(a.state.as_slice(), b.state.as_slice()));
                    worst[1] =
                        worst[1].max(relative_gap(a.weights.as_slice(), b.weights.as_slice()));
                    worst[2] = worst[2].max((a.tip_position_m - b.tip_position_m).abs());
                }
                // The tip against its largest excursion over the run (it passes through 0).
                let tip_scale = runs[0]
                    .iter()
                    .fold(0.0f64, |m, e| m.max(e.tip_position_m.abs()));
                worst[2] /= tip_scale;
                // Bayesian weights are exp(−Σ log-likelihood increments) over every sample so
                // far: rounding in the sum (≈1e-14 per sample, increments of order 10) moves
                // them by Δw/w = Δ(ln p), measured 2e-11 after 1500 samples; their tolerance
                // is 1e-10. Everything else: 1e-12.
                let weight_tol = match scoring {
                    Scoring::Bayesian { .. } => 1e-10,
                    _ => 1e-12,
                };
                assert!(
                    worst[0] < 1e-12 && worst[1] < weight_tol && worst[2] < 1e-12,
                    "{scoring:?} {selection:?}: state/weights/tip gaps {worst:?}"
                );
            }
        }
    }

    /// Every sample's (selected candidate, payload estimate, state) of the §6.4.1 moves
    /// with truth `truth_kg` on a bank of `spec` on `engine`.
    fn trace_641(
        mut spec: BankSpec,
        engine: Engine,
        truth_kg: f64,
        noise: bool,
    ) -> Vec<(usize, f64, DVector<f64>)> {
        spec.engine = engine;
        let truth = robot_with_three_accelerometers(truth_kg);
        let mut plant = plant_at_rest(&truth, noise, 2);
        let model = robot_with_three_accelerometers(0.25);
        let mut bank = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
        assert_eq!(bank.engine(), engine);
        let mut out = Vec::new();
        step_through(
            &mut bank,
            &mut plant,
            &truth,
            &moves_641(&[0.2, 0.0, 0.2]),
            |_, _| {},
            |_, est, _| out.push((est.selected, est.parameters[0], est.state.clone())),
        );
        out
    }

    #[test]
    fn compact_engine_gives_the_f64_kernels_selections_and_payloads_on_the_chapter_vi_runs() {
        // §6.4.1 (Table 11 candidates, truth 0.281 kg, switching, and weighted at the
        // interpolating sharpness, with and without noise), the truth on a candidate, and a
        // 41-candidate grid over 0.1–0.5 kg: at every sample the same selection, the
        // payload estimate within 1e-5 kg (4e-4 of the Table 11 step) and the state within
        // 1e-5 of the largest state entry over the run (it passes through 0 at rest).
        // Measured: switching payloads equal to the last bit, weighted ones within 2e-6 kg
        // (the single-precision scores move the weights), state gaps below 1e-6.
        let fine = {
            let mut s = table11_bank(Selection::Switching { hysteresis: 0.05 });
            s.axes[0].values = (0..41).map(|k| 0.1 + 0.01 * k as f64).collect();
            s
        };
        let weighted = {
            let mut s = table11_bank(Selection::WeightedAverage);
            s.weight_sharpness = crate::estimate::bank::INTERPOLATING_SHARPNESS;
            s
        };
        let switching = table11_bank(Selection::Switching { hysteresis: 0.05 });
        let cases = [
            ("switching", switching.clone(), 0.281, true),
            ("switching, no noise", switching.clone(), 0.281, false),
            ("switching, truth on 0.225", switching, 0.225, true),
            ("weighted", weighted.clone(), 0.281, true),
            ("weighted, no noise", weighted, 0.281, false),
            ("41 candidates", fine, 0.337, true),
        ];
        for (name, spec, truth_kg, noise) in cases {
            let f64_run = trace_641(spec.clone(), Engine::Vectorised, truth_kg, noise);
            let compact = trace_641(spec, Engine::Compact, truth_kg, noise);
            let (mut payload_gap, mut state_gap) = (0.0f64, 0.0f64);
            for (k, (a, b)) in f64_run.iter().zip(&compact).enumerate() {
                assert_eq!(a.0, b.0, "{name}: selection differs at sample {k}");
                payload_gap = payload_gap.max((a.1 - b.1).abs());
                state_gap = state_gap.max((&a.2 - &b.2).amax());
            }
            state_gap /= f64_run.iter().fold(0.0f64, |m, a| m.max(a.2.amax()));
            assert!(
                payload_gap < 1e-5 && state_gap < 1e-5,
                "{name}: payload gap {payload_gap:e} kg, state gap {state_gap:e}"
            );
        }
    }

    #[test]
    fn compact_engine_schedules_the_same_lqr_commands_in_closed_loop() {
        // §6.8 in short: the Table 13 switching bank (0.35–0.55 kg) scheduling the
        // output-weighted LQR, closed loop on a plant whose payload steps from 0.36 to
        // 0.503 kg at 1.5 s. Both engines select the same candidate at every sample and
        // command the same drive to 1e-5 of the largest command (measured: 6e-7).
        let truth = |kg| robot_with_three_accelerometers(kg);
        let mut spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        spec.axes[0].values = vec![0.35, 0.4, 0.45, 0.5, 0.55];
        spec.scheduling = Some(crate::estimate::bank::Scheduling {
            tip_acceleration_weight: 1.0,
            drive_position_weight: 1e4,
            input_weight: 1e2,
            margin: 0.0005,
        });
        let cycle = moves_641(&[0.2, 0.0]);
        let mut runs = Vec::new();
        for engine in [Engine::Vectorised, Engine::Compact] {
            spec.engine = engine;
            let model = truth(0.36);
            let mut bank = Bank::new(&model, spec.clone(), 1000.0, 0.0).unwrap();
            let mut plant = plant_at_rest(&model, true, 5);
            let (mut y, mut est, mut u) = (Vec::new(), bank.new_estimate(), 0.0);
            let mut trace = Vec::new();
            for k in 0..(cycle.duration_s() * 1000.0) as usize {
                if k == 1500 {
                    plant.set_tip_mass(0.503).unwrap();
                }
                plant.measure(model.sensors(), u, &mut y);
                bank.step(u, &y, &mut est).unwrap();
                u = bank
                    .command(cycle.at(k as f64 / 1000.0).0, &est.weights)
                    .unwrap();
                plant.step(u);
                trace.push((est.selected, u));
            }
            runs.push(trace);
        }
        let scale = runs[0].iter().fold(0.0f64, |m, t| m.max(t.1.abs()));
        let mut gap = 0.0f64;
        for (k, (a, b)) in runs[0].iter().zip(&runs[1]).enumerate() {
            assert_eq!(a.0, b.0, "selection differs at sample {k}");
            gap = gap.max((a.1 - b.1).abs() / scale);
        }
        // The bank followed the pick (it ends on 0.45 kg after one 2 s dwell).
        assert!(runs[0].last().unwrap().0 >= 2, "{:?}", runs[0].last());
        assert!(gap < 1e-5, "commands differ by {gap:e} of the largest");
    }

    #[test]
    fn compact_engine_refuses_what_it_cannot_take() {
        let model = robot_with_three_accelerometers(0.25);
        let mut spec = table11_bank(Selection::WeightedAverage);
        spec.engine = Engine::Compact;
        spec.scoring = Scoring::Bayesian {
            log_floor: (1e-6f64).ln(),
        };
        let err = Bank::new(&model, spec, 1000.0, 0.0).unwrap_err();
        assert_eq!(err.key(), Some("bank.engine"), "{err}");
        // A hub driven by torque has a rigid-body mode: no static equilibrium. (Its bank
        // fails earlier, at the Kalman design; the compact form refuses it on its own.)
        let mut s = presets::with_accelerometers(flashman_table10(), &[("tip", 0.42)]);
        s.drive = crate::model::DriveSpec::Rotary {
            hub_inertia_kg_m2: 0.05,
            joint_damping_n_m_s_rad: 0.1,
            input: crate::model::RotaryInput::Torque,
        };
        let robot = Robot::new(s).unwrap();
        let modal = crate::model::ModalModel::new(&robot).unwrap();
        let dm = crate::model::DiscreteModel::new(&modal, 1000.0, modal.outputs(robot.sensors()))
            .unwrap();
        let err = super::super::candidate::compact_form(&dm, &[0.25])
            .err()
            .unwrap();
        assert_eq!(err.key(), Some("bank.engine"), "{err}");
        assert!(err.to_string().contains("rigid-body"), "{err}");
    }

    #[test]
    fn general_size_kernel_agrees_with_the_scalar_reference() {
        // Four accelerometers: not one of the kernel's fixed sizes, so the general copy runs.
        let four = |payload: f64| {
            let mut s = presets::with_accelerometers(
                flashman_table10(),
                &[("cart", 0.0), ("a1", 0.15), ("a2", 0.3), ("tip", 0.42)],
            );
            s.tip.mass_kg = payload;
            Robot::new(s).unwrap()
        };
        let mut spec = table11_bank(Selection::WeightedAverage);
        spec.axes[0].values = (0..11).map(|k| 0.2 + 0.03 * k as f64).collect();
        let mut runs = Vec::new();
        for engine in [Engine::ScalarReference, Engine::Vectorised] {
            spec.engine = engine;
            let mut bank = Bank::new(&four(0.25), spec.clone(), 1000.0, 0.0).unwrap();
            runs.push(drive(&mut bank, &four(0.31), 1000));
        }
        for (a, b) in runs[0].iter().zip(&runs[1]) {
            assert!(relative_gap(a.state.as_slice(), b.state.as_slice()) < 1e-12);
            assert!(relative_gap(a.weights.as_slice(), b.weights.as_slice()) < 1e-12);
        }
        assert_eq!(runs[1].last().unwrap().weights.len(), 11);
    }

    #[test]
    fn results_do_not_depend_on_the_thread_pool() {
        let truth = robot_with_three_accelerometers(0.3);
        let model = robot_with_three_accelerometers(0.25);
        let mut spec = table11_bank(Selection::WeightedAverage);
        // Enough models for the pool to take over (4096 and up).
        spec.axes[0].values = (0..4200).map(|k| 0.1 + 0.4 * k as f64 / 4199.0).collect();
        let mut single = Bank::new(&model, spec.clone(), 1000.0, 0.0).unwrap();
        // Built on the pool too (chunks of candidates in parallel, stored in order).
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let mut threaded = Bank::with_pool(&model, spec, 1000.0, 0.0, Arc::new(pool)).unwrap();
        let a = drive(&mut single, &truth, 100);
        let b = drive(&mut threaded, &truth, 100);
        assert!(
            a == b,
            "estimates differ between one thread and a pool of three"
        );
    }
}
