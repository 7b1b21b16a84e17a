//! The moving bank (Lashlee & Maybeck; thesis §2.4.3, §7.2.3): when its best candidate
//! has sat on the edge of the grid, the bank asks to be re-centred
//! (`BankEstimate::regrid_suggested`); [`Bank::recentre_plan`] gives the shifted grid (same
//! count and spacing, centred on the selected candidate), [`RecentrePlan::build`] builds
//! it, and [`Bank::hand_over`] gives it the running estimate.
//!
//! Building the shifted bank builds every model again (about 0.2 ms per model on a 2-core
//! VM, `benches/bank.rs`), far more than one sample. [`Recentring`] takes the plan when the
//! bank asks, hands it to the caller's [`BankBuilder`] while the old bank keeps estimating,
//! and swaps the built bank in a fixed number of samples later, waiting for the build only
//! if it is late. The swap sample depends on the samples alone, never on where or how fast
//! the build ran, so a run replayed through a fresh bank (a resumed stream) re-centres at
//! the same samples and gives the same estimates.
//!
//! Where the build runs is the caller's choice, never the core's (the service on its
//! blocking pool; [`BuildWhenDue`], for the simulator, builds on the sample the swap is
//! due). Not here: refining (rather than shifting) the grid.

use std::sync::Arc;

use super::spec::BankSpec;
use super::{Bank, BankError, BankEstimate};
use crate::model::ModelSource;

impl Bank {
    /// The moving bank's step (Lashlee & Maybeck, §2.4.3): a new bank whose grid is centred
    /// on the selected candidate along every axis where it sits on the edge, same count and
    /// spacing (shifted up if a value would not be positive: every bank parameter is a
    /// positive quantity), handed the running estimate ([`Bank::hand_over`]). Builds every
    /// model inline; [`Recentring`] builds it off the sample path instead.
    pub fn recentred(&self, estimate: &BankEstimate) -> Result<Bank, BankError> {
        let mut next = self.recentre_plan().build()?;
        self.hand_over(&mut next, estimate);
        Ok(next)
    }

    /// What the re-centred bank is built from (cheap: the shifted grid and what this bank
    /// was built from); [`RecentrePlan::build`] is the heavy part.
    pub fn recentre_plan(&self) -> RecentrePlan {
        let mut spec = self.spec.clone();
        let index = &self.grid_index[self.selected];
        for (a, axis) in spec.axes.iter_mut().enumerate() {
            let n = axis.values.len();
            if n < 2 || (index[a] != 0 && index[a] != n - 1) {
                continue;
            }
            let step = (axis.values[n - 1] - axis.values[0]) / (n - 1) as f64;
            let centre = self.grid[self.selected][a];
            let mut lo = centre - step * ((n - 1) / 2) as f64;
            if lo <= 0.0 {
                lo = step.min(centre);
            }
            axis.values = (0..n).map(|k| lo + step * k as f64).collect();
        }
        RecentrePlan {
            source: self.source.clone(),
            spec,
            sample_rate_hz: self.sample_rate_hz,
            u0: self.last_u,
            pool: self.pool.clone(),
        }
    }

    /// Hands this bank's running estimate to `next`, a bank built from its
    /// [`Bank::recentre_plan`] (same robot, so same state size): every candidate starts
    /// from `estimate` and the last input, the selection from the candidate nearest this
    /// bank's, the parameters held until the residuals separate the models again.
    pub fn hand_over(&self, next: &mut Bank, estimate: &BankEstimate) {
        next.last_u = self.last_u;
        for i in 0..next.candidates.len() {
            next.observers.reset_model(i, &estimate.state, self.last_u);
        }
        let old = &self.grid[self.selected];
        next.selected = (0..next.grid.len())
            .min_by(|&i, &j| {
                let d = |k: usize| -> f64 {
                    next.grid[k]
                        .iter()
                        .zip(old)
                        .map(|(a, b)| (a - b).powi(2))
                        .sum()
                };
                d(i).total_cmp(&d(j))
            })
            .unwrap_or(0);
        next.held_parameters.clone_from(&self.held_parameters);
    }
}

/// A moving bank's next grid ([`Bank::recentre_plan`]), to be built anywhere (it owns what
/// it needs) and then handed the running estimate ([`Bank::hand_over`]).
pub struct RecentrePlan {
    source: Option<ModelSource>,
    spec: BankSpec,
    sample_rate_hz: f64,
    u0: f64,
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl std::fmt::Debug for RecentrePlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecentrePlan")
            .field("axes", &self.spec.axes)
            .finish_non_exhaustive()
    }
}

impl RecentrePlan {
    /// Models the bank will have.
    pub fn models(&self) -> usize {
        self.spec.axes.iter().map(|a| a.values.len()).product()
    }

    /// Builds every model of the re-centred bank (allocates: off the sample path).
    pub fn build(self) -> Result<Bank, BankError> {
        let Some(source) = &self.source else {
            return Err(BankError::Unsupported {
                key: "bank.moving",
                reason: "a state-space robot's bank cannot move",
            });
        };
        Bank::build(source, self.spec, self.sample_rate_hz, self.u0, self.pool)
    }
}

/// Shortest delay before a swap, s: a small bank builds in about a millisecond.
const MIN_DELAY_S: f64 = 0.01;
/// Budgeted build time per model, s: about twice the measured cost, so a build on a
/// loaded machine is still done when the swap is due.
const BUILD_S_PER_MODEL: f64 = 5e-4;

/// Where a re-centred bank is built.
pub trait BankBuilder: Send {
    /// Starts building `plan`; the returned [`PendingBank`] gives the bank when it is due.
    fn start(&mut self, plan: RecentrePlan) -> PendingBank;
}

/// A re-centred bank being built: [`PendingBank::wait`] gives it, waiting for the build if
/// it is still running.
pub struct PendingBank(Box<dyn FnOnce() -> Result<Bank, BankError> + Send>);

impl PendingBank {
    /// A bank that `wait` gives (for a builder: join its work there).
    pub fn new(wait: impl FnOnce() -> Result<Bank, BankError> + Send + 'static) -> Self {
        Self(Box::new(wait))
    }

    /// The built bank, or why it could not be built.
    pub fn wait(self) -> Result<Bank, BankError> {
        (self.0)()
    }
}

impl std::fmt::Debug for PendingBank {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("PendingBank")
    }
}

/// Builds the plan on the sample the swap is due, in the caller's own step: the
/// simulator's choice (the result is the same as a build anywhere else).
#[derive(Debug, Clone, Copy, Default)]
pub struct BuildWhenDue;

impl BankBuilder for BuildWhenDue {
    fn start(&mut self, plan: RecentrePlan) -> PendingBank {
        PendingBank::new(move || plan.build())
    }
}

/// A re-centred bank being built.
#[derive(Debug)]
struct InFlight {
    /// Samples still to step on the old bank.
    due_in: u64,
    build: PendingBank,
}

/// Drives the re-centring of one moving bank; call [`Recentring::after_step`] after every
/// step.
pub struct Recentring {
    sample_rate_hz: f64,
    builder: Box<dyn BankBuilder>,
    in_flight: Option<InFlight>,
}

impl std::fmt::Debug for Recentring {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recentring")
            .field("sample_rate_hz", &self.sample_rate_hz)
            .field("in_flight", &self.in_flight)
            .finish_non_exhaustive()
    }
}

impl Recentring {
    /// For a bank stepped at `sample_rate_hz`, its re-centred banks built by `builder`.
    pub fn new(sample_rate_hz: f64, builder: Box<dyn BankBuilder>) -> Self {
        Self {
            sample_rate_hz,
            builder,
            in_flight: None,
        }
    }

    /// Samples between the bank asking and the re-centred bank of `models` models taking
    /// over: the budgeted build time (0.5 ms per model, at least 10 ms), at least one.
    pub fn delay_samples(&self, models: usize) -> u64 {
        let s = (BUILD_S_PER_MODEL * models as f64).max(MIN_DELAY_S);
        ((s * self.sample_rate_hz).ceil() as u64).max(1)
    }

    /// After `bank` stepped to `estimate`: starts building the re-centred bank when the
    /// estimate asks for one and none is being built, and swaps it in when it is due.
    /// `Ok(true)` when a re-centred bank took over. A build that failed (`Err`) leaves the
    /// old bank in place; the next request builds again.
    pub fn after_step(
        &mut self,
        bank: &mut Bank,
        estimate: &BankEstimate,
    ) -> Result<bool, BankError> {
        match self.in_flight.take() {
            Some(InFlight { due_in, build }) if due_in > 1 => {
                self.in_flight = Some(InFlight {
                    due_in: due_in - 1,
                    build,
                });
                Ok(false)
            }
            Some(InFlight { build, .. }) => {
                let mut next = build.wait()?;
                bank.hand_over(&mut next, estimate);
                *bank = next;
                Ok(true)
            }
            None if estimate.regrid_suggested => {
                let plan = bank.recentre_plan();
                let due_in = self.delay_samples(plan.models());
                let build = self.builder.start(plan);
                self.in_flight = Some(InFlight { due_in, build });
                Ok(false)
            }
            None => Ok(false),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::bank::{Engine, Selection};
    use crate::estimate::fixtures::{
        plant_at_rest, robot_with_three_accelerometers, round_trips, table11_bank,
    };

    /// The Table 11 grid (0.200–0.300 kg), moving after 0.3 s on the edge.
    fn moving_bank() -> Bank {
        moving_bank_on(Engine::Vectorised)
    }

    fn moving_bank_on(engine: Engine) -> Bank {
        let mut spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        spec.moving_dwell_s = Some(0.3);
        spec.engine = engine;
        Bank::new(&robot_with_three_accelerometers(0.25), spec, 1000.0, 0.0).unwrap()
    }

    /// The drive and accelerations of a plant carrying 0.381 kg (outside the grid) through
    /// open-loop moves, with sensor noise.
    fn samples() -> Vec<(f64, Vec<f64>)> {
        let truth = robot_with_three_accelerometers(0.381);
        let mut plant = plant_at_rest(&truth, true, 3);
        let cycle = round_trips();
        let sensors = truth.sensors().to_vec();
        let mut y = Vec::new();
        (0..(cycle.duration_s() * 1000.0) as usize)
            .map(|k| {
                let u = cycle.at(k as f64 / 1000.0).0;
                plant.measure(&sensors, u, &mut y);
                plant.step(u);
                (u, y.clone())
            })
            .collect()
    }

    /// Steps a bank through `data` with re-centring: the samples at which a new bank took
    /// over, and every estimate.
    fn run(bank: Bank, data: &[(f64, Vec<f64>)]) -> (Vec<usize>, Vec<BankEstimate>) {
        run_with(bank, data, Box::new(BuildWhenDue))
    }

    /// As [`run`], the re-centred banks built by `builder`.
    fn run_with(
        mut bank: Bank,
        data: &[(f64, Vec<f64>)],
        builder: Box<dyn BankBuilder>,
    ) -> (Vec<usize>, Vec<BankEstimate>) {
        let mut est = bank.new_estimate();
        let mut r = Recentring::new(1000.0, builder);
        let mut swaps = Vec::new();
        let mut all = Vec::new();
        for (k, (u, y)) in data.iter().enumerate() {
            bank.step(*u, y, &mut est).unwrap();
            if r.after_step(&mut bank, &est).unwrap() {
                swaps.push(k);
            }
            all.push(est.clone());
        }
        (swaps, all)
    }

    #[test]
    fn a_recentred_bank_takes_over_a_fixed_delay_after_the_request_and_replays_exactly() {
        let bank = moving_bank();
        let data = samples();
        // The first request, found by stepping without re-centring.
        let mut plain = bank.clone();
        let mut est = plain.new_estimate();
        let asked = data
            .iter()
            .position(|(u, y)| {
                plain.step(*u, y, &mut est).unwrap();
                est.regrid_suggested
            })
            .expect("the bank asks to re-centre");
        let delay = Recentring::new(1000.0, Box::new(BuildWhenDue)).delay_samples(bank.len());
        assert_eq!(delay, 10, "5 models: the 10 ms floor at 1 kHz");
        let (swaps, first) = run(bank.clone(), &data);
        assert_eq!(swaps.first(), Some(&(asked + delay as usize)), "{swaps:?}");
        assert!(swaps.len() >= 2, "walks out of the grid: {swaps:?}");
        // Up to the swap the old bank estimates alone, exactly as without re-centring.
        let mut plain = bank.clone();
        let mut est = plain.new_estimate();
        for (k, (u, y)) in data.iter().enumerate().take(asked + delay as usize) {
            plain.step(*u, y, &mut est).unwrap();
            assert_eq!(est, first[k], "sample {k}");
        }
        // The swap points and estimates depend on the samples only: a second pass (a
        // resumed run's replay) is identical, bit for bit.
        let (swaps2, second) = run(bank.clone(), &data);
        assert_eq!(swaps, swaps2);
        assert_eq!(first, second);
        // Built as soon as it is asked for (as a builder off the sample path has it ready
        // early) instead of when due: the same swaps and estimates.
        let (swaps3, third) = run_with(bank, &data, Box::new(BuildAtOnce));
        assert_eq!(swaps, swaps3);
        assert_eq!(first, third);
        // It ends above the original grid, towards the truth.
        let last = first.last().unwrap().parameters[0];
        assert!(last > 0.3, "{last}");
    }

    #[test]
    fn a_compact_moving_bank_recentres_where_the_vectorised_one_does() {
        // The hand-over restarts every new candidate from the old bank's state (in z, so
        // through each new model's T⁻¹ and e): same swaps, selections and payloads.
        let data = samples();
        let (swaps, exact) = run(moving_bank(), &data);
        let (swaps_compact, compact) = run(moving_bank_on(Engine::Compact), &data);
        assert_eq!(swaps, swaps_compact);
        for (k, (a, b)) in exact.iter().zip(&compact).enumerate() {
            assert_eq!(a.selected, b.selected, "sample {k}");
            assert_eq!(a.parameters, b.parameters, "sample {k}");
        }
    }

    /// A builder that builds on the sample the bank asks, and keeps the result until due.
    struct BuildAtOnce;

    impl BankBuilder for BuildAtOnce {
        fn start(&mut self, plan: RecentrePlan) -> PendingBank {
            let built = plan.build();
            PendingBank::new(move || built)
        }
    }

    #[test]
    fn the_delay_budgets_the_build_by_model_count() {
        let r = Recentring::new(1000.0, Box::new(BuildWhenDue));
        assert_eq!(r.delay_samples(1), 10);
        assert_eq!(r.delay_samples(1000), 500);
        assert_eq!(
            Recentring::new(1.0, Box::new(BuildWhenDue)).delay_samples(5),
            1
        );
    }

    #[test]
    fn recentring_shifts_an_edge_axis_and_keeps_values_positive() {
        let model = robot_with_three_accelerometers(0.25);
        let mut spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        spec.moving_dwell_s = Some(0.3);
        let mut bank = Bank::new(&model, spec.clone(), 1000.0, 0.0).unwrap();
        let est = bank.new_estimate();
        // Selected: the last candidate (0.300 kg) → grid 0.250–0.350 kg, same spacing.
        bank.selected = 4;
        let next = bank.recentred(&est).unwrap();
        let values = &next.axes()[0].values;
        let want = [0.25, 0.275, 0.3, 0.325, 0.35];
        assert!(
            values.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12),
            "{values:?}"
        );
        assert_eq!(next.candidate(next.selected), &[0.3]);
        // Selected the first (0.200 kg) on a grid that would cross zero: starts at one step.
        spec.axes[0].values = vec![0.02, 0.04, 0.06, 0.08, 0.1];
        let mut bank = Bank::new(&model, spec.clone(), 1000.0, 0.0).unwrap();
        bank.selected = 0;
        let next = bank.recentred(&est).unwrap();
        assert!(
            next.axes()[0].values.iter().all(|v| *v > 0.0),
            "{:?}",
            next.axes()[0].values
        );
        // An interior selection leaves the grid alone.
        bank.selected = 2;
        assert_eq!(
            bank.recentred(&est).unwrap().axes()[0].values,
            spec.axes[0].values
        );
        spec.moving_dwell_s = Some(0.0);
        assert!(Bank::new(&model, spec, 1000.0, 0.0).is_err());
    }
}
