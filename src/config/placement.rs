//! The placement request and report: what `flexstate placement` takes and prints (and,
//! later, `POST /api/v1/robots/{id}/placement` accepts and returns).
//!
//! A `PlacementRequest` is plain data with the same meaning as the CLI flags; strings such
//! as `state:3` or `0.131..0.431:31` are parsed here, once, into the core's
//! `PlacementSpec`. The report's field names are a contract (README, "Placement JSON").

use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use flexstate_core::analysis::placement::{
    Fitness, GaSettings, PayloadSet, PerStateOptima, PlacementProblem, PlacementReport,
    PlacementSpec, evenly_spaced, place_source,
};
use flexstate_core::analysis::sweep::{Probe, Sweep, grid, nodal_points, sweep};
use flexstate_core::analysis::{AnalysisError, GramianKind, StateRule, ellipsoid};
use flexstate_core::model::{ADXL325_NOISE_DENSITY, Measurement, ModelSource};
use flexstate_core::nalgebra::Complex;

use super::ConfigError;
use super::robot::{DEFAULT_POSITION_NOISE_DENSITY, DEFAULT_STRAIN_NOISE_DENSITY};

/// Default points of the dense comparison sweep.
pub const DEFAULT_DENSE_POINTS: usize = 2101;
/// Largest sweep reported.
pub const MAX_SWEEP_POINTS: usize = 20_001;

/// A placement request; every field has the CLI flag's meaning and default.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PlacementRequest {
    /// `quality` (default), `state:<i>` (1-based), `robust-quality` or `residual-node`.
    #[serde(default = "default_fitness")]
    pub fitness: String,
    /// Payload set for `robust-quality`: `lo..hi:count`, `a,b,c` or `gauss:std:count`.
    pub payloads: Option<String>,
    /// What `robust-quality` is robust over: `payload` (default) or `pose` (a chain).
    pub robust_over: Option<String>,
    /// Poses for `robust_over = "pose"`: joint angles in degrees, poses separated by `,` and
    /// a pose's joints by `;` (`0;30,45;30`), or `lo..hi:count` for a one-joint chain.
    pub poses: Option<String>,
    /// Number of sensors to place (default 1).
    #[serde(default = "one")]
    pub sensors: usize,
    /// Sensor kind placed: `accelerometer` (default), `strain` or `position`.
    #[serde(default = "default_kind")]
    pub kind: String,
    /// Strain only: distance from the neutral axis, m (default half the thickness).
    pub distance_from_neutral_axis_m: Option<f64>,
    /// Noise density of the placed sensor (default by kind).
    pub noise_density: Option<f64>,
    /// Ids of configured sensors kept in every group.
    #[serde(default)]
    pub fixed: Vec<String>,
    /// `continuous` (default), `discrete:<hz>` or `finite:<hz>:<samples>`.
    #[serde(default = "default_gramian")]
    pub gramian: String,
    /// State rule for `state:<i>`: `physical` (default) or `thesis`.
    #[serde(default = "default_rule")]
    pub rule: String,
    /// Weight outputs by inverse noise density (eq. 170).
    #[serde(default)]
    pub noise_weighted: bool,
    /// GA seed (default 1).
    #[serde(default = "one_u64")]
    pub seed: u64,
    /// GA population (default 20).
    pub population: Option<usize>,
    /// GA generations (default 100).
    pub generations: Option<usize>,
    /// Stop after this many generations without improvement (default 30; 0 = never).
    pub stall: Option<usize>,
    /// Points of the dense comparison sweep (default 2101).
    pub dense_points: Option<usize>,
    /// Include a sweep with this many points in the report.
    pub sweep_points: Option<usize>,
    /// Observer poles (1/s) for the Ackermann gains in the sweep (default −100, −110, …).
    pub observer_poles: Option<Vec<f64>>,
}

fn default_fitness() -> String {
    "quality".into()
}
fn default_kind() -> String {
    "accelerometer".into()
}
fn default_gramian() -> String {
    "continuous".into()
}
fn default_rule() -> String {
    "physical".into()
}
fn one() -> usize {
    1
}
fn one_u64() -> u64 {
    1
}

impl Default for PlacementRequest {
    fn default() -> Self {
        Self {
            fitness: default_fitness(),
            payloads: None,
            robust_over: None,
            poses: None,
            sensors: 1,
            kind: default_kind(),
            distance_from_neutral_axis_m: None,
            noise_density: None,
            fixed: Vec::new(),
            gramian: default_gramian(),
            rule: default_rule(),
            noise_weighted: false,
            seed: 1,
            population: None,
            generations: None,
            stall: None,
            dense_points: None,
            sweep_points: None,
            observer_poles: None,
        }
    }
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

fn number(field: &str, s: &str) -> Result<f64, ConfigError> {
    s.trim()
        .parse::<f64>()
        .ok()
        .filter(|x| x.is_finite())
        .ok_or_else(|| invalid(field, format!("'{s}' is not a finite number")))
}

fn count(field: &str, s: &str) -> Result<usize, ConfigError> {
    s.trim()
        .parse::<usize>()
        .map_err(|_| invalid(field, format!("'{s}' is not a count")))
}

/// Largest number of poses a robust placement evaluates.
pub const MAX_POSES: usize = 101;

/// Poses in degrees: `a;b,c;d` (poses by `,`, a pose's joints by `;`) or `lo..hi:count`
/// for one joint; returned in radians.
pub fn parse_poses(s: &str) -> Result<Vec<Vec<f64>>, ConfigError> {
    const F: &str = "poses";
    let poses: Vec<Vec<f64>> = if let Some((range, n)) = s.split_once(':') {
        let (lo, hi) = range
            .split_once("..")
            .ok_or_else(|| invalid(F, "expected <lo>..<hi>:<count> or a;b,c;d (degrees)"))?;
        let (lo, hi, n) = (number(F, lo)?, number(F, hi)?, count(F, n)?);
        // The count is checked before anything is allocated.
        if !(1..=MAX_POSES).contains(&n) {
            return Err(invalid(
                F,
                format!("{n} poses; 1 to {MAX_POSES} are evaluated"),
            ));
        }
        evenly_spaced(lo, hi, n)
            .into_iter()
            .map(|a| vec![a])
            .collect()
    } else {
        s.split(',')
            .map(|p| p.split(';').map(|a| number(F, a)).collect())
            .collect::<Result<_, _>>()?
    };
    if !(1..=MAX_POSES).contains(&poses.len()) {
        return Err(invalid(
            F,
            format!("{} poses; 1 to {MAX_POSES} are evaluated", poses.len()),
        ));
    }
    Ok(poses
        .into_iter()
        .map(|p| p.into_iter().map(f64::to_radians).collect())
        .collect())
}

/// `lo..hi:count`, `a,b,c` or `gauss:std:count`.
pub fn parse_payloads(s: &str, seed: u64) -> Result<PayloadSet, ConfigError> {
    const F: &str = "payloads";
    if let Some(rest) = s.strip_prefix("gauss:") {
        let (std, n) = rest
            .split_once(':')
            .ok_or_else(|| invalid(F, "expected gauss:<std_kg>:<count>"))?;
        return Ok(PayloadSet::Gaussian {
            std_kg: number(F, std)?,
            count: count(F, n)?,
            seed,
        });
    }
    if let Some((range, n)) = s.split_once(':') {
        let (lo, hi) = range
            .split_once("..")
            .ok_or_else(|| invalid(F, "expected <lo>..<hi>:<count>"))?;
        return Ok(PayloadSet::Range {
            lo_kg: number(F, lo)?,
            hi_kg: number(F, hi)?,
            count: count(F, n)?,
        });
    }
    let list = s
        .split(',')
        .map(|x| number(F, x))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(PayloadSet::List(list))
}

fn parse_fitness(s: &str, rule: StateRule) -> Result<Fitness, ConfigError> {
    match s {
        "quality" => Ok(Fitness::Quality),
        "robust-quality" => Ok(Fitness::RobustQuality),
        "residual-node" => Ok(Fitness::ResidualNode),
        _ => match s.strip_prefix("state:") {
            Some(i) => {
                let i = count("fitness", i)?;
                if i == 0 {
                    return Err(invalid("fitness", "states are numbered from 1"));
                }
                Ok(Fitness::State { index: i - 1, rule })
            }
            None => Err(invalid(
                "fitness",
                format!("'{s}': expected quality, state:<i>, robust-quality or residual-node"),
            )),
        },
    }
}

/// `continuous`, `discrete:HZ` or `finite:HZ:SAMPLES`.
pub fn parse_gramian(s: &str) -> Result<GramianKind, ConfigError> {
    const F: &str = "gramian";
    let parts: Vec<&str> = s.split(':').collect();
    match parts.as_slice() {
        ["continuous"] => Ok(GramianKind::Continuous),
        ["discrete", hz] => Ok(GramianKind::Discrete {
            sample_rate_hz: number(F, hz)?,
        }),
        ["finite", hz, n] => Ok(GramianKind::FiniteHorizon {
            sample_rate_hz: number(F, hz)?,
            samples: count(F, n)?,
        }),
        _ => Err(invalid(
            F,
            format!("'{s}': expected continuous, discrete:<hz> or finite:<hz>:<samples>"),
        )),
    }
}

impl PlacementRequest {
    /// The core specification for `robot` (a link, or an imported robot whose strain
    /// probes need `distance_from_neutral_axis_m`).
    pub fn to_spec(&self, robot: &ModelSource) -> Result<PlacementSpec, ConfigError> {
        let half_thickness_m = match robot {
            ModelSource::Link(r) => r.link().section.half_thickness_m(),
            ModelSource::Imported(_) | ModelSource::Chain(_) => None,
        };
        let rule = match self.rule.as_str() {
            "physical" => StateRule::Physical,
            "thesis" => StateRule::Thesis,
            other => {
                return Err(invalid(
                    "rule",
                    format!("'{other}': expected physical or thesis"),
                ));
            }
        };
        let fitness = parse_fitness(&self.fitness, rule)?;
        let (measurement, default_noise) = match self.kind.as_str() {
            "accelerometer" => (Measurement::Acceleration, ADXL325_NOISE_DENSITY),
            "position" => (Measurement::Position, DEFAULT_POSITION_NOISE_DENSITY),
            "strain" => {
                let v = self
                    .distance_from_neutral_axis_m
                    .or(half_thickness_m)
                    .ok_or_else(|| {
                        invalid(
                            "distance_from_neutral_axis_m",
                            "required for strain unless the link is a rectangle (half its thickness is the default)",
                        )
                    })?;
                if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                    return Err(invalid("distance_from_neutral_axis_m", "allowed (0, 1] m"));
                }
                (
                    Measurement::Strain {
                        distance_from_neutral_axis_m: v,
                    },
                    DEFAULT_STRAIN_NOISE_DENSITY,
                )
            }
            other => {
                return Err(invalid(
                    "kind",
                    format!("'{other}': expected accelerometer, strain or position"),
                ));
            }
        };
        if self.distance_from_neutral_axis_m.is_some() && self.kind != "strain" {
            return Err(invalid(
                "distance_from_neutral_axis_m",
                "only used with kind = strain",
            ));
        }
        let noise_density = self.noise_density.unwrap_or(default_noise);
        let mut fixed = Vec::with_capacity(self.fixed.len());
        for id in &self.fixed {
            let s = robot
                .sensors()
                .iter()
                .find(|s| &s.id == id)
                .ok_or_else(|| {
                    let known: Vec<&str> = robot.sensors().iter().map(|s| s.id.as_str()).collect();
                    invalid(
                        "fixed",
                        format!(
                            "no sensor '{id}' on this robot (known: {})",
                            known.join(", ")
                        ),
                    )
                })?;
            fixed.push(s.clone());
        }
        let over_pose = match self.robust_over.as_deref() {
            None | Some("payload") => false,
            Some("pose") => true,
            Some(other) => {
                return Err(invalid(
                    "robust_over",
                    format!("'{other}': expected payload or pose"),
                ));
            }
        };
        if (over_pose || self.poses.is_some()) && fitness != Fitness::RobustQuality {
            return Err(invalid(
                "robust_over",
                "only used with fitness robust-quality",
            ));
        }
        let poses_rad = match (over_pose, &self.poses) {
            (true, Some(p)) => parse_poses(p)?,
            (true, None) => {
                return Err(invalid(
                    "poses",
                    "robust over pose needs the poses, e.g. 0..150:7 (degrees)",
                ));
            }
            (false, Some(_)) => {
                return Err(invalid("poses", "only used with robust_over = pose"));
            }
            (false, None) => Vec::new(),
        };
        let payloads = match (&self.payloads, fitness) {
            (Some(_), Fitness::RobustQuality) if over_pose => {
                return Err(invalid(
                    "payloads",
                    "robust over pose keeps the payload: give poses, not payloads",
                ));
            }
            (Some(p), Fitness::RobustQuality) => Some(parse_payloads(p, self.seed)?),
            (Some(_), _) => {
                return Err(invalid("payloads", "only used with fitness robust-quality"));
            }
            (None, Fitness::RobustQuality) if !over_pose => {
                return Err(invalid(
                    "payloads",
                    "robust-quality needs payloads, e.g. 0.131..0.431:31",
                ));
            }
            (None, _) => None,
        };
        let mut ga = GaSettings::table4(self.seed);
        if let Some(p) = self.population {
            ga.population = p;
        }
        if let Some(g) = self.generations {
            ga.generations = g;
        }
        if let Some(s) = self.stall {
            ga.stall_generations = (s > 0).then_some(s);
        }
        if let Some(n) = self.sweep_points
            && !(2..=MAX_SWEEP_POINTS).contains(&n)
        {
            return Err(invalid(
                "sweep_points",
                format!("{n} is out of range: allowed 2..={MAX_SWEEP_POINTS}"),
            ));
        }
        Ok(PlacementSpec {
            fitness,
            sensors: self.sensors,
            probe: Probe {
                measurement,
                noise_density,
            },
            fixed,
            gramian: parse_gramian(&self.gramian)?,
            noise_weighted: self.noise_weighted,
            payloads,
            poses_rad,
            ga,
            dense_points: self.dense_points.unwrap_or(DEFAULT_DENSE_POINTS),
        })
    }

    /// Observer poles for the sweep's Ackermann gains: as given, or −100, −110, … (Figure 39).
    pub fn poles(&self, states: usize) -> Vec<Complex<f64>> {
        match &self.observer_poles {
            Some(p) => p.iter().map(|&x| Complex::new(x, 0.0)).collect(),
            None => (0..states)
                .map(|k| Complex::new(-100.0 - 10.0 * k as f64, 0.0))
                .collect(),
        }
    }
}

/// The JSON report of a placement.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PlacementOutput {
    /// Robot name.
    pub robot: String,
    /// Fitness as requested.
    pub fitness: String,
    /// Which gramian was used.
    pub gramian: String,
    /// Sensor kind placed.
    pub kind: String,
    /// Fixed sensors in every group.
    pub fixed: Vec<String>,
    /// Best position of the first (or only) sensor, m: the refined GA result.
    pub best_position_m: f64,
    /// Best positions of all placed sensors, m, ascending.
    pub best_positions_m: Vec<f64>,
    /// Fitness there.
    pub best_fitness: f64,
    /// The genetic search before refinement.
    pub ga: GaOutput,
    /// The dense-sweep comparison (single sensor).
    pub dense_sweep: Option<DenseOutput>,
    /// |GA refined − dense| for a single sensor, m.
    pub agreement_m: Option<f64>,
    /// Table 5: per-state maxima of one sensor on the nominal model, by both rules.
    pub per_state_best_m: PerStateOutput,
    /// §4.4: one sensor per mode at its modal state's maximum (physical rule), m.
    pub per_mode_placement_m: Vec<f64>,
    /// Where the placed kind of sensor is blind to each mode, nominal model.
    pub nodes: Vec<NodeOutput>,
    /// Singular values and directions of the gramian at the best placement.
    pub ellipsoid_at_best: EllipsoidOutput,
    /// For robust-quality: the payloads and Q of each perturbed model at the best placement.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robust: Option<RobustOutput>,
    /// The sweep, when asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sweep: Option<SweepOutput>,
}

/// GA summary.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct GaOutput {
    /// Seed.
    pub seed: u64,
    /// Population.
    pub population: usize,
    /// Generations evaluated.
    pub generations_run: usize,
    /// Whether the stall rule stopped it.
    pub stopped_by_stall: bool,
    /// Best fitness after each generation.
    pub best_per_generation: Vec<f64>,
    /// Best individual before refinement, m.
    pub best_positions_m: Vec<f64>,
    /// Its fitness.
    pub best_fitness: f64,
}

/// Dense-sweep optimum.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct DenseOutput {
    /// Grid points.
    pub points: usize,
    /// Best position (Brent-refined between grid neighbours), m.
    pub best_position_m: f64,
    /// Fitness there.
    pub best_fitness: f64,
}

/// Per-state optima.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PerStateOutput {
    /// Gramian diagonal in modal coordinates (eq. 159).
    pub physical: Vec<f64>,
    /// Largest singular-vector component (Appendix C).
    pub thesis: Vec<f64>,
}

/// Nodes of one mode.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct NodeOutput {
    /// Mode label.
    pub mode: String,
    /// Nodal points, m.
    pub nodes_m: Vec<f64>,
}

/// Ellipsoid of detectability.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct EllipsoidOutput {
    /// Singular values, descending.
    pub singular_values: Vec<f64>,
    /// Directions: row k is the unit direction of singular value k.
    pub directions: Vec<Vec<f64>>,
}

/// Robust-fitness detail.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RobustOutput {
    /// Perturbed payloads, kg (empty when robust over poses).
    pub payloads_kg: Vec<f64>,
    /// Robust over poses: each pose's joint angles, degrees.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub poses_deg: Option<Vec<Vec<f64>>>,
    /// Q of each perturbed model (payload or pose) at the best placement.
    pub quality_at_best: Vec<f64>,
    /// Its minimum: what the placement guarantees over the set.
    pub minimum_quality_at_best: f64,
    /// Q of each at the nominal model's own optimum (one probe: the dense sweep; several:
    /// the genetic search and refinement), for comparison.
    pub quality_at_nominal_optimum: Option<Vec<f64>>,
    /// Its minimum.
    pub minimum_quality_at_nominal_optimum: Option<f64>,
    /// That nominal optimum for one probe, m.
    pub nominal_optimum_m: Option<f64>,
    /// That nominal optimum, m (every probe).
    pub nominal_optimum_positions_m: Option<Vec<f64>>,
}

/// A sweep of one sensor along the link (fixed sensors included).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SweepOutput {
    /// Positions, m.
    pub positions_m: Vec<f64>,
    /// Q at each position (nominal model).
    pub quality: Vec<f64>,
    /// `[state][point]`, physical rule.
    pub per_state_physical: Vec<Vec<f64>>,
    /// `[state][point]`, thesis rule.
    pub per_state_thesis: Vec<Vec<f64>>,
    /// `[state][point]` |L_i| of the Ackermann observer gain (single output only).
    pub observer_gain_abs: Option<Vec<Vec<f64>>>,
    /// The fitness at each position (single sensor).
    pub fitness: Vec<f64>,
    /// For robust-quality: `[model][point]` Q of each perturbed model.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub perturbed_quality: Option<Vec<Vec<f64>>>,
}

impl PlacementOutput {
    /// Assembles the report; computes the sweep if `sweep_points` is given.
    pub fn build(
        robot: &ModelSource,
        at: Option<f64>,
        request: &PlacementRequest,
        spec: &PlacementSpec,
        problem: &PlacementProblem,
        report: &PlacementReport,
        sweep_points: Option<usize>,
    ) -> Result<Self, AnalysisError> {
        let model = problem.nominal().model();
        let best = &report.refined_positions_m;
        let g = problem.nominal().gramian(best)?;
        let e = ellipsoid(&g.w);
        let PerStateOptima {
            physical_m,
            thesis_m,
        } = report.per_state.clone();
        let robust = if spec.fitness == Fitness::RobustQuality {
            let nominal_spec = PlacementSpec {
                fitness: Fitness::Quality,
                payloads: None,
                poses_rad: Vec::new(),
                ..spec.clone()
            };
            // The single-model optimum: the dense sweep for one probe, else the whole search.
            let nominal_opt: Option<Vec<f64>> = if spec.sensors == 1 {
                let nominal_problem = PlacementProblem::for_source(robot, at, &nominal_spec)?;
                flexstate_core::analysis::placement::dense_search(
                    &nominal_problem,
                    spec.dense_points,
                )
                .map(|d| vec![d.0])
            } else {
                let (_, r) = place_source(robot, at, &nominal_spec, &AtomicBool::new(false))?;
                Some(r.refined_positions_m)
            };
            let quality_at_best = problem.perturbed_quality(best);
            let quality_at_nominal_optimum =
                nominal_opt.as_ref().map(|y| problem.perturbed_quality(y));
            let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
            Some(RobustOutput {
                payloads_kg: problem.perturbed_payloads_kg().to_vec(),
                poses_deg: (!spec.poses_rad.is_empty()).then(|| {
                    spec.poses_rad
                        .iter()
                        .map(|p| p.iter().map(|a| a.to_degrees()).collect())
                        .collect()
                }),
                minimum_quality_at_best: min(&quality_at_best),
                minimum_quality_at_nominal_optimum: quality_at_nominal_optimum.as_deref().map(min),
                quality_at_best,
                quality_at_nominal_optimum,
                nominal_optimum_m: nominal_opt.as_ref().filter(|y| y.len() == 1).map(|y| y[0]),
                nominal_optimum_positions_m: nominal_opt,
            })
        } else {
            None
        };
        let sweep = match sweep_points {
            Some(n) => Some(sweep_output(problem, request, n)?),
            None => None,
        };
        Ok(Self {
            robot: robot.name().to_owned(),
            fitness: request.fitness.clone(),
            gramian: spec.gramian.describe(),
            kind: request.kind.clone(),
            fixed: request.fixed.clone(),
            best_position_m: best[0],
            best_positions_m: best.clone(),
            best_fitness: report.refined_fitness,
            ga: GaOutput {
                seed: spec.ga.seed,
                population: spec.ga.population,
                generations_run: report.ga.generations_run,
                stopped_by_stall: report.ga.stopped_by_stall,
                best_per_generation: report.ga.best_per_generation.clone(),
                best_positions_m: report.ga.best_positions_m.clone(),
                best_fitness: report.ga.best_fitness,
            },
            dense_sweep: report.dense.map(|(y, f)| DenseOutput {
                points: spec.dense_points,
                best_position_m: y,
                best_fitness: f,
            }),
            agreement_m: report.dense.map(|(y, _)| (y - best[0]).abs()),
            per_state_best_m: PerStateOutput {
                physical: physical_m,
                thesis: thesis_m,
            },
            per_mode_placement_m: report.per_mode_m.clone(),
            nodes: nodal_points(model, spec.probe.measurement)
                .into_iter()
                .map(|n| NodeOutput {
                    mode: n.label.key(),
                    nodes_m: n.nodes_m,
                })
                .collect(),
            ellipsoid_at_best: EllipsoidOutput {
                singular_values: e.singular_values,
                directions: e
                    .directions
                    .column_iter()
                    .map(|c| c.iter().copied().collect())
                    .collect(),
            },
            robust,
            sweep,
        })
    }
}

/// One sensor swept along the link on the nominal model (the `sweep` of a placement report).
pub fn sweep_output(
    problem: &PlacementProblem,
    request: &PlacementRequest,
    points: usize,
) -> Result<SweepOutput, AnalysisError> {
    let setup = problem.nominal();
    let ys = grid(problem.length_m(), points);
    let poles = request.poles(setup.model().state_dim());
    let s: Sweep = sweep(setup, &ys, Some(&poles))?;
    let single = problem.sensors() == 1;
    let fitness = if single {
        ys.iter().map(|&y| problem.fitness(&[y])).collect()
    } else {
        Vec::new()
    };
    let perturbed_quality = (!problem.perturbed_payloads_kg().is_empty()).then(|| {
        let per_point: Vec<Vec<f64>> = ys
            .iter()
            .map(|&y| problem.perturbed_quality(&[y]))
            .collect();
        (0..problem.perturbed_payloads_kg().len())
            .map(|m| per_point.iter().map(|row| row[m]).collect())
            .collect()
    });
    Ok(SweepOutput {
        positions_m: s.positions_m,
        quality: s.quality,
        per_state_physical: s.per_state_physical,
        per_state_thesis: s.per_state_thesis,
        observer_gain_abs: s.observer_gain_abs,
        fitness,
        perturbed_quality,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payload_syntax() {
        assert!(matches!(
            parse_payloads("0.131..0.431:31", 1).unwrap(),
            PayloadSet::Range { count: 31, .. }
        ));
        assert_eq!(
            parse_payloads("0.2, 0.3", 1).unwrap(),
            PayloadSet::List(vec![0.2, 0.3])
        );
        assert!(matches!(
            parse_payloads("gauss:0.15:10", 4).unwrap(),
            PayloadSet::Gaussian {
                count: 10,
                seed: 4,
                ..
            }
        ));
        assert!(
            parse_payloads("0.1..x:3", 1)
                .unwrap_err()
                .to_string()
                .contains("payloads")
        );
        assert!(parse_payloads("nan", 1).is_err());
    }

    #[test]
    fn fitness_and_gramian_syntax() {
        assert_eq!(
            parse_fitness("state:3", StateRule::Thesis).unwrap(),
            Fitness::State {
                index: 2,
                rule: StateRule::Thesis
            }
        );
        assert!(parse_fitness("state:0", StateRule::Physical).is_err());
        assert!(
            parse_fitness("best", StateRule::Physical)
                .unwrap_err()
                .to_string()
                .contains("expected")
        );
        assert_eq!(
            parse_gramian("discrete:1000").unwrap(),
            GramianKind::Discrete {
                sample_rate_hz: 1000.0
            }
        );
        assert_eq!(
            parse_gramian("finite:500:2000").unwrap(),
            GramianKind::FiniteHorizon {
                sample_rate_hz: 500.0,
                samples: 2000
            }
        );
        assert!(parse_gramian("discrete").is_err());
    }
}
