//! Sensor placement (thesis §4.4–4.6, Appendix C, Tables 4–5).
//!
//! A [`PlacementProblem`] turns a robot and a [`PlacementSpec`] into a fitness function of
//! k probe positions:
//! - `Fitness::Quality`: observation quality Q of the nominal model (eq. 161);
//! - `Fitness::State`: one state's singular value by the chosen [`StateRule`];
//! - `Fitness::RobustQuality`: the minimum of Q over models with perturbed payloads (an
//!   explicit list, a range, or seeded Gaussian draws). Math note: Appendix C's robust loop
//!   always evaluates plant 1 (`N_M_r{1}` inside `for l = 1:num_plants`) and overwrites
//!   `temp_fitness(1)`; here every plant is evaluated and the worst one counts;
//! - `Fitness::ResidualNode`: §4.6's use of modal occlusion against spillover — Q of the
//!   design model times (1 − |s_r(y)|/max|s_r|) per sensor, where s_r is the shape of the
//!   first beam mode *not* modelled: high where the design modes are seen and the residual
//!   mode is not.
//!
//! [`genetic_search`] is the genetic algorithm of Figure 32 with Table 4's settings: rank
//! (linearly) weighted parent selection without asexual reproduction, elites, crossover
//! that takes most genes from the dominant parent, mutation biased to small changes (the
//! real-coded analogue of Appendix C's preference for low-order bits), and a stop rule when
//! the best fitness has not improved for a number of generations. It is seeded and
//! reproducible. [`place`] then refines the best individual with bounded Brent searches and
//! compares it with a dense sweep (single sensor), and reports the per-state optima
//! (Table 5) and the one-sensor-per-mode placement of §4.4.
//!
//! An imported modal robot has shapes only at its stations, and its sensors must sit on
//! one: the genetic search runs on the shapes interpolated between stations, then the
//! refinement is a coordinate search over the stations, and the single-probe sweeps (dense,
//! per-state) visit the stations. Its robust fitness takes payloads within its listed sets;
//! residual-node needs a model with one more beam mode, which an import does not give.

use std::sync::atomic::{AtomicBool, Ordering};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::error::{AnalysisError, Result};
use super::gramian::GramianKind;
use super::quality::{StateRule, observation_quality, state_singular_values};
use super::sweep::{ObservationSetup, Probe, grid};
use crate::linalg::brent_minimize;
use crate::model::{Measurement, ModalModel, ModeLabel, ModelSource, Robot, SensorSpec};

/// Payload masses of the perturbed models of a robust fitness.
#[derive(Debug, Clone, PartialEq)]
pub enum PayloadSet {
    /// Exactly these masses, kg.
    List(Vec<f64>),
    /// `count` evenly spaced masses from `lo_kg` to `hi_kg`.
    Range {
        /// First mass, kg.
        lo_kg: f64,
        /// Last mass, kg.
        hi_kg: f64,
        /// Number of masses (≥ 2).
        count: usize,
    },
    /// |nominal + N(0, std²)| drawn `count` times with `seed` (Appendix C's construction).
    Gaussian {
        /// Standard deviation, kg.
        std_kg: f64,
        /// Number of draws.
        count: usize,
        /// RNG seed.
        seed: u64,
    },
}

/// `count` (≥ 2) evenly spaced values from `lo` to `hi`, both included.
pub fn evenly_spaced(lo: f64, hi: f64, count: usize) -> Vec<f64> {
    (0..count)
        .map(|k| lo + (hi - lo) * k as f64 / (count - 1) as f64)
        .collect()
}

/// Largest number of perturbed models.
pub const MAX_PERTURBED_MODELS: usize = 64;

impl PlacementSpec {
    /// An upper bound on the gramians [`place`] solves: each fitness evaluation of the
    /// genetic search and the dense sweep, and the per-state grid, on the nominal model and
    /// every perturbed one. A server bounds a request's work by it before starting.
    pub fn gramian_evaluations(&self) -> f64 {
        let perturbed = match &self.payloads {
            Some(PayloadSet::List(v)) => v.len(),
            Some(PayloadSet::Range { count, .. } | PayloadSet::Gaussian { count, .. }) => *count,
            None => 0,
        };
        let models = (1 + perturbed.min(MAX_PERTURBED_MODELS)) as f64;
        let ga = self.ga.population as f64 * self.ga.generations as f64;
        let grids = (self.dense_points + self.dense_points.max(PER_STATE_POINTS)) as f64;
        (ga + grids) * models
    }
}

impl PayloadSet {
    /// The masses, kg, for a robot whose nominal payload is `nominal_kg`.
    pub fn masses(&self, nominal_kg: f64) -> Result<Vec<f64>> {
        // Refuse an absurd count before generating anything.
        if let PayloadSet::Range { count, .. } | PayloadSet::Gaussian { count, .. } = self
            && *count > MAX_PERTURBED_MODELS
        {
            return Err(AnalysisError::invalid(
                "payloads",
                format!("{count} masses asked for: allowed 1..={MAX_PERTURBED_MODELS}"),
            ));
        }
        let v = match self {
            PayloadSet::List(v) => v.clone(),
            PayloadSet::Range {
                lo_kg,
                hi_kg,
                count,
            } => {
                if *count < 2 {
                    return Err(AnalysisError::invalid(
                        "payloads",
                        "a range needs at least 2 masses",
                    ));
                }
                evenly_spaced(*lo_kg, *hi_kg, *count)
            }
            PayloadSet::Gaussian {
                std_kg,
                count,
                seed,
            } => {
                if !(std_kg.is_finite() && *std_kg >= 0.0) {
                    return Err(AnalysisError::invalid(
                        "payloads",
                        "the standard deviation must be ≥ 0",
                    ));
                }
                let mut rng = ChaCha8Rng::seed_from_u64(*seed);
                (0..*count)
                    .map(|_| (nominal_kg + std_kg * standard_normal(&mut rng)).abs())
                    .collect()
            }
        };
        if v.is_empty() || v.len() > MAX_PERTURBED_MODELS {
            return Err(AnalysisError::invalid(
                "payloads",
                format!(
                    "{} masses given: allowed 1..={MAX_PERTURBED_MODELS}",
                    v.len()
                ),
            ));
        }
        if let Some(bad) = v.iter().find(|m| !(m.is_finite() && **m >= 0.0)) {
            return Err(AnalysisError::invalid(
                "payloads",
                format!("{bad} kg is not a valid mass"),
            ));
        }
        Ok(v)
    }
}

/// A standard normal draw (Box–Muller).
fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// What a placement maximises.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fitness {
    /// Observation quality Q of the nominal model.
    Quality,
    /// The singular value of one state (0-based index) by a rule.
    State {
        /// State index, 0-based.
        index: usize,
        /// Attribution rule.
        rule: StateRule,
    },
    /// Minimum Q over the perturbed models.
    RobustQuality,
    /// Q of the design model, discounted where the first unmodelled beam mode is seen.
    ResidualNode,
}

/// Genetic-search settings (defaults: Table 4).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaSettings {
    /// Population size.
    pub population: usize,
    /// Maximum generations.
    pub generations: usize,
    /// Elites copied unchanged.
    pub elites: usize,
    /// Probability of a crossover event.
    pub crossover_probability: f64,
    /// Probability of mutation when there is no crossover.
    pub mutation_probability: f64,
    /// Stop when the best fitness has not improved for this many generations.
    pub stall_generations: Option<usize>,
    /// RNG seed.
    pub seed: u64,
}

impl GaSettings {
    /// Table 4: population 20, 100 generations, 2 elites, crossover 25 %, mutation 80 %;
    /// stop after 30 generations without improvement.
    pub fn table4(seed: u64) -> Self {
        Self {
            population: 20,
            generations: 100,
            elites: 2,
            crossover_probability: 0.25,
            mutation_probability: 0.8,
            stall_generations: Some(30),
            seed,
        }
    }

    fn validate(&self) -> Result<()> {
        if !(4..=10_000).contains(&self.population) {
            return Err(AnalysisError::invalid("ga.population", "allowed 4..=10000"));
        }
        if !(1..=100_000).contains(&self.generations) {
            return Err(AnalysisError::invalid(
                "ga.generations",
                "allowed 1..=100000",
            ));
        }
        if self.elites >= self.population {
            return Err(AnalysisError::invalid(
                "ga.elites",
                "must be smaller than the population",
            ));
        }
        for (name, p) in [
            ("ga.crossover_probability", self.crossover_probability),
            ("ga.mutation_probability", self.mutation_probability),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(AnalysisError::invalid(name, "allowed [0, 1]"));
            }
        }
        if self.stall_generations == Some(0) {
            return Err(AnalysisError::invalid(
                "ga.stall_generations",
                "must be ≥ 1",
            ));
        }
        Ok(())
    }
}

/// Everything a user chooses about a placement.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacementSpec {
    /// What to maximise.
    pub fitness: Fitness,
    /// How many probes to place (1–8).
    pub sensors: usize,
    /// The kind of sensor placed.
    pub probe: Probe,
    /// Sensors that stay where they are (e.g. the cart encoder), part of every group.
    pub fixed: Vec<SensorSpec>,
    /// Which gramian.
    pub gramian: GramianKind,
    /// Weight outputs by their inverse noise density (eq. 170).
    pub noise_weighted: bool,
    /// Perturbed payloads (`RobustQuality` needs these or `poses_rad`).
    pub payloads: Option<PayloadSet>,
    /// `RobustQuality` over a chain's workspace: its joint configurations (one angle per
    /// joint, rad), instead of payloads.
    pub poses_rad: Vec<Vec<f64>>,
    /// Genetic-search settings.
    pub ga: GaSettings,
    /// Points of the dense comparison sweep (single probe).
    pub dense_points: usize,
}

/// Largest number of probes placed at once.
pub const MAX_PROBES: usize = 8;

/// The fitness function of a placement.
#[derive(Debug, Clone)]
pub struct PlacementProblem {
    fitness: Fitness,
    sensors: usize,
    length_m: f64,
    /// Nominal model first, then the perturbed ones (robust fitness).
    setups: Vec<ObservationSetup>,
    /// Payload of each setup, kg.
    payloads_kg: Vec<f64>,
    /// Residual-mode shape and its largest magnitude (ResidualNode).
    residual: Option<(ModalModel, usize, f64)>,
    /// An imported robot's stations, m: the only places a sensor can go.
    stations: Option<Vec<f64>>,
}

impl PlacementProblem {
    /// Builds all models and solvers for a link robot; every fallible step happens here.
    pub fn new(robot: &Robot, spec: &PlacementSpec) -> Result<Self> {
        Self::for_source(&ModelSource::Link(robot.clone()), None, spec)
    }

    /// As [`PlacementProblem::new`] for any source, its nominal model at `at` of its
    /// parameter (default: a link's payload, an imported robot's only set; one with several
    /// sets needs `at`, the error names it).
    pub fn for_source(source: &ModelSource, at: Option<f64>, spec: &PlacementSpec) -> Result<Self> {
        if !(1..=MAX_PROBES).contains(&spec.sensors) {
            return Err(AnalysisError::invalid(
                "sensors",
                format!("{} is out of range: allowed 1..={MAX_PROBES}", spec.sensors),
            ));
        }
        let nominal_value = at.or(source.nominal()).ok_or_else(|| {
            AnalysisError::invalid(
                "at",
                format!(
                    "the robot lists several values of {}: say which to place on (--at)",
                    source.parameter()
                ),
            )
        })?;
        let nominal = source.model_at(nominal_value)?;
        let n = nominal.state_dim();
        if let Fitness::State { index, .. } = spec.fitness
            && index >= n
        {
            return Err(AnalysisError::invalid(
                "fitness",
                format!(
                    "state {} does not exist: the model has states 1..={n}",
                    index + 1
                ),
            ));
        }
        let setup = |m: ModalModel| {
            ObservationSetup::new(
                m,
                spec.gramian,
                &spec.fixed,
                spec.probe,
                spec.noise_weighted,
            )
        };
        let mut payloads_kg = vec![nominal_value];
        let mut setups = vec![setup(nominal.clone())?];
        match (
            spec.fitness,
            spec.payloads.as_ref(),
            spec.poses_rad.as_slice(),
            source,
        ) {
            (Fitness::RobustQuality, Some(_), [_, ..], _) => {
                return Err(AnalysisError::invalid(
                    "poses",
                    "robust-quality runs over payloads or over poses, not both",
                ));
            }
            (Fitness::RobustQuality, None, [], _) => {
                return Err(AnalysisError::invalid(
                    "payloads",
                    "robust-quality needs a set of payloads (or, for a chain, of poses)",
                ));
            }
            (Fitness::RobustQuality, Some(set), [], _) => {
                for m in set.masses(nominal_value)? {
                    setups.push(setup(source.model_at(m)?)?);
                    payloads_kg.push(m);
                }
            }
            (Fitness::RobustQuality, None, poses, ModelSource::Chain(chain)) => {
                for pose in poses {
                    setups.push(setup(chain.with_pose(pose)?.model_at(nominal_value)?)?);
                }
            }
            (Fitness::RobustQuality, None, _, _) => {
                return Err(AnalysisError::invalid(
                    "poses",
                    "robust-quality over poses needs a chain robot (its joints set the pose)",
                ));
            }
            _ => {}
        }
        let residual = match (spec.fitness, source) {
            (Fitness::ResidualNode, ModelSource::Imported(_) | ModelSource::Chain(_)) => {
                return Err(AnalysisError::invalid(
                    "fitness",
                    "residual-node needs the model with one more beam mode: only a single link gives it",
                ));
            }
            (Fitness::ResidualNode, ModelSource::Link(robot)) => {
                Some(residual_mode(robot, &nominal, spec.probe.measurement)?)
            }
            _ => None,
        };
        Ok(Self {
            fitness: spec.fitness,
            sensors: spec.sensors,
            length_m: nominal.link_length_m(),
            stations: nominal.stations().map(|s| s.locations_m().to_vec()),
            setups,
            payloads_kg,
            residual,
        })
    }
}

/// The first unmodelled beam mode of `robot` (residual-node): the model with one more beam
/// mode, the mode's index and its largest |shape| along the link.
fn residual_mode(
    robot: &Robot,
    nominal: &ModalModel,
    probe: Measurement,
) -> Result<(ModalModel, usize, f64)> {
    let modes = robot.spec().beam_modes;
    if modes >= crate::model::robot::MAX_BEAM_MODES {
        return Err(AnalysisError::invalid(
            "fitness",
            "residual-node needs a model with at most 3 beam modes (the 4th is the residual)",
        ));
    }
    let mut s = robot.spec().clone();
    s.beam_modes = modes + 1;
    let augmented = ModalModel::new(&Robot::new(s)?)?;
    let index = augmented
        .labels()
        .iter()
        .position(|l| *l == ModeLabel::Beam(modes + 1))
        .ok_or_else(|| AnalysisError::invalid("fitness", "the residual beam mode was not found"))?;
    let max = grid(nominal.link_length_m(), 2001)
        .into_iter()
        .map(|y| residual_shape(&augmented, index, probe, y).abs())
        .fold(0.0, f64::max);
    Ok((augmented, index, max.max(f64::MIN_POSITIVE)))
}

impl PlacementProblem {
    /// Number of probes.
    pub fn sensors(&self) -> usize {
        self.sensors
    }

    /// Link length, m (positions lie in [0, L]).
    pub fn length_m(&self) -> f64 {
        self.length_m
    }

    /// An imported robot's stations (the positions its placement chooses from), m.
    pub fn stations(&self) -> Option<&[f64]> {
        self.stations.as_deref()
    }

    /// The nominal setup.
    pub fn nominal(&self) -> &ObservationSetup {
        &self.setups[0]
    }

    /// Payloads of the perturbed models (robust fitness over payloads), kg, without the
    /// nominal; empty over poses.
    pub fn perturbed_payloads_kg(&self) -> &[f64] {
        &self.payloads_kg[1..]
    }

    /// Observation quality of each perturbed model at `positions_m`.
    pub fn perturbed_quality(&self, positions_m: &[f64]) -> Vec<f64> {
        self.setups[1..]
            .iter()
            .map(|s| quality_of(s, positions_m))
            .collect()
    }

    /// The fitness of probes at `positions_m` (higher is better).
    pub fn fitness(&self, positions_m: &[f64]) -> f64 {
        match self.fitness {
            Fitness::Quality => quality_of(&self.setups[0], positions_m),
            Fitness::State { index, rule } => self.setups[0]
                .gramian(positions_m)
                .map(|g| state_singular_values(&g.w, rule)[index])
                .unwrap_or(0.0),
            Fitness::RobustQuality => self.setups[1..]
                .iter()
                .map(|s| quality_of(s, positions_m))
                .fold(f64::INFINITY, f64::min),
            Fitness::ResidualNode => {
                let q = quality_of(&self.setups[0], positions_m);
                let (model, index, max) = self
                    .residual
                    .as_ref()
                    .map_or((None, 0, 1.0), |(m, i, x)| (Some(m), *i, *x));
                let probe = self.setups[0].probe().measurement;
                positions_m.iter().fold(q, |acc, &y| {
                    let seen =
                        model.map_or(0.0, |m| residual_shape(m, index, probe, y).abs() / max);
                    acc * (1.0 - seen.min(1.0))
                })
            }
        }
    }
}

/// Q at positions; a (never expected) solver failure scores 0 rather than aborting a search.
fn quality_of(setup: &ObservationSetup, positions_m: &[f64]) -> f64 {
    setup
        .gramian(positions_m)
        .map(|g| observation_quality(&g.w))
        .unwrap_or(0.0)
}

fn residual_shape(model: &ModalModel, index: usize, measurement: Measurement, y: f64) -> f64 {
    match measurement {
        Measurement::Strain { .. } => model.curvature_row(y)[index],
        _ => model.displacement_row(y)[index],
    }
}

/// A placement and everything it was compared with.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacementReport {
    /// The genetic search.
    pub ga: GaResult,
    /// GA best after bounded Brent refinement, m (ascending).
    pub refined_positions_m: Vec<f64>,
    /// Its fitness.
    pub refined_fitness: f64,
    /// Dense-sweep optimum (position m, fitness) for a single probe.
    pub dense: Option<(f64, f64)>,
    /// Table 5 per-state optima of a single probe on the nominal model.
    pub per_state: PerStateOptima,
    /// §4.4 one-probe-per-mode placement, m.
    pub per_mode_m: Vec<f64>,
}

/// Smallest grid for the per-state optima.
const PER_STATE_POINTS: usize = 8401;

/// Refinement radius around the GA's best, as a fraction of the link length.
const REFINE_RADIUS: f64 = 0.01;

/// Runs the whole placement: GA, refinement, dense comparison and per-state optima.
pub fn place(robot: &Robot, spec: &PlacementSpec) -> Result<(PlacementProblem, PlacementReport)> {
    place_source(
        &ModelSource::Link(robot.clone()),
        None,
        spec,
        &AtomicBool::new(false),
    )
}

/// [`place`], stopping with [`AnalysisError::Cancelled`] soon after `cancel` is set (it is
/// looked at every generation of the genetic search and before each later stage), for a
/// caller on another thread whose client went away.
pub fn place_cancellable(
    robot: &Robot,
    spec: &PlacementSpec,
    cancel: &AtomicBool,
) -> Result<(PlacementProblem, PlacementReport)> {
    place_source(&ModelSource::Link(robot.clone()), None, spec, cancel)
}

/// [`place_cancellable`] for any model source, nominal at `at` of its parameter
/// ([`PlacementProblem::for_source`]); an imported robot places at its stations.
pub fn place_source(
    source: &ModelSource,
    at: Option<f64>,
    spec: &PlacementSpec,
    cancel: &AtomicBool,
) -> Result<(PlacementProblem, PlacementReport)> {
    if !(3..=200_001).contains(&spec.dense_points) {
        return Err(AnalysisError::invalid("dense_points", "allowed 3..=200001"));
    }
    let check = || {
        if cancel.load(Ordering::Relaxed) {
            Err(AnalysisError::Cancelled)
        } else {
            Ok(())
        }
    };
    let problem = PlacementProblem::for_source(source, at, spec)?;
    let ga = genetic_search_cancellable(&problem, &spec.ga, cancel)?;
    check()?;
    let (refined_positions_m, refined_fitness) = match problem.stations() {
        Some(stations) => refine_on_stations(&problem, &ga.best_positions_m, stations),
        None => refine(
            &problem,
            &ga.best_positions_m,
            REFINE_RADIUS * problem.length_m(),
        ),
    };
    check()?;
    let dense = dense_search(&problem, spec.dense_points);
    check()?;
    // The thesis rule jumps where singular values cross, and its σ5 artefact is narrower
    // than 0.1 mm on FLASHMan: search per-state optima on a fine grid regardless.
    let per_state = per_state_optima(problem.nominal(), spec.dense_points.max(PER_STATE_POINTS))?;
    let per_mode_m = per_mode_placement(&per_state, problem.nominal().model().modes());
    Ok((
        problem,
        PlacementReport {
            ga,
            refined_positions_m,
            refined_fitness,
            dense,
            per_state,
            per_mode_m,
        },
    ))
}

mod optima;
mod search;
#[cfg(test)]
mod tests;

pub use optima::{PerStateOptima, per_mode_placement, per_state_optima};
pub use search::{
    GaResult, dense_search, genetic_search, genetic_search_cancellable, refine, refine_on_stations,
};
