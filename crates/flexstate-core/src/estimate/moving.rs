//! Re-centring a moving bank off the sample path (Lashlee & Maybeck; thesis §2.4.3, §7.2.3).
//!
//! A moving bank asks to be re-centred (`BankEstimate::regrid_suggested`) when its best
//! candidate has sat on the edge of the grid; building the shifted bank builds every model
//! again (about 0.2 ms per model on a 2-core VM, `benches/bank.rs`), far more than one
//! sample. [`Recentring`] takes the plan ([`Bank::recentre_plan`]) when the bank asks, hands
//! it to the caller's [`BankBuilder`] while the old bank keeps estimating, and swaps the
//! built bank in (handing it the running estimate, [`Bank::hand_over`]) a fixed number of
//! samples later, waiting for the build only if it is late. The swap sample depends on the
//! samples alone, never on where or how fast the build ran, so a run replayed through a
//! fresh bank (a resumed stream) re-centres at the same samples and gives the same
//! estimates.
//!
//! Where the build runs is the caller's choice, never the core's (the service on its
//! blocking pool; [`BuildWhenDue`], for the simulator, builds on the sample the swap is
//! due). Not here: choosing the new grid (the bank's `recentre_plan`), or refining it.

use super::bank::{Bank, BankEstimate, RecentrePlan};
use crate::model::ModelError;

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
pub struct PendingBank(Box<dyn FnOnce() -> Result<Bank, ModelError> + Send>);

impl PendingBank {
    /// A bank that `wait` gives (for a builder: join its work there).
    pub fn new(wait: impl FnOnce() -> Result<Bank, ModelError> + Send + 'static) -> Self {
        Self(Box::new(wait))
    }

    /// The built bank, or why it could not be built.
    pub fn wait(self) -> Result<Bank, ModelError> {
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
    ) -> Result<bool, ModelError> {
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
    use crate::estimate::bank::Selection;
    use crate::estimate::bank::tests::{
        plant_at_rest, robot_with_three_accelerometers, round_trips, table11_bank,
    };

    /// The Table 11 grid (0.200–0.300 kg), moving after 0.3 s on the edge.
    fn moving_bank() -> Bank {
        let mut spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        spec.moving_dwell_s = Some(0.3);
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
}
