//! A bank scheduled over a chain's pose: every payload candidate's model and filters designed
//! on a grid of joint angles (the product of one ascending list per joint) in the chain's
//! pose-independent coordinates (`model::chain_lpv`), and blended entry by entry at the
//! measured angles before each step ([`Bank::set_pose`]): linearly between the two grid
//! angles around each joint's, so multilinearly between the 2^J grid poses around the
//! measured one. The candidates' states carry over unchanged, since [q, q̇] means the
//! same at every pose; the selection, scores and everything else of the bank are as for a
//! fixed grid.
//!
//! With scheduling, every grid point (pose × payload) gets its own output-weighted LQR
//! (§6.7), checked against |λ| ≤ 1 − 2ε (eq. 306); the gains are blended like the models,
//! and Appendix A's δ (eq. 307) is the largest ‖Ã‖ step between neighbours in payload or
//! along any joint. Refused (naming the key): the compact engine (its modal form would be rebuilt at
//! every pose), state-difference scoring, fault detection and a moving grid.

use nalgebra::{DMatrix, DVector};

use super::candidate::{Built, Filters, filters};
use super::scheduling::{BuiltLqr, lqr_on_rows};
use super::spec::{BankSpec, Engine, Parameter, Scheduling, Scoring};
use super::{Bank, BankError};
use crate::estimate::scheduled::{accumulate_model, accumulate_slices};
use crate::linalg::neighbours;
use crate::model::chain_amm::MAX_LINKS;
use crate::model::chain_lpv::ChainLpv;
use crate::model::{ChainRobot, DiscreteModel, Measurement, ModelSource};

/// One candidate's model, filters, tip row and scheduled LQR gain at a pose (or blended
/// between two).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct CandidateAt {
    pub model: DiscreteModel,
    pub filters: Filters,
    /// The tip's position row (its velocity row is the same in the q̇ block).
    pub tip_row: DVector<f64>,
    /// Scheduled LQR gain (scheduling only).
    pub lqr_gain: Option<DVector<f64>>,
}

impl CandidateAt {
    /// `self` ← w·c (`first`) or `self` + w·c, allocation-free: one grid pose's share of
    /// a blend.
    fn accumulate(&mut self, c: &CandidateAt, w: f64, first: bool) {
        accumulate_model(&mut self.model, &c.model, w, first);
        let (f, fc) = (&mut self.filters, &c.filters);
        accumulate_slices(f.l_high.as_mut_slice(), fc.l_high.as_slice(), w, first);
        accumulate_slices(f.l_low.as_mut_slice(), fc.l_low.as_slice(), w, first);
        accumulate_slices(f.s_inv.as_mut_slice(), fc.s_inv.as_slice(), w, first);
        accumulate_slices(
            std::slice::from_mut(&mut f.log_det_s),
            &[fc.log_det_s],
            w,
            first,
        );
        accumulate_slices(self.tip_row.as_mut_slice(), c.tip_row.as_slice(), w, first);
        if let (Some(k), Some(kc)) = (&mut self.lqr_gain, &c.lqr_gain) {
            accumulate_slices(k.as_mut_slice(), kc.as_slice(), w, first);
        }
    }
}

/// A point's velocity row: its position row moved to the q̇ block, into `out`.
fn velocity_row_into(position: &DVector<f64>, out: &mut DVector<f64>) {
    let n = position.len() / 2;
    out.rows_mut(n, n).copy_from(&position.rows(0, n));
}

/// Most joints a schedule spans (a chain's joints).
const MAX_JOINTS: usize = MAX_LINKS - 1;

/// The grid of poses and each candidate's model at each.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct PoseSchedule {
    /// Per joint, its grid angles.
    joints_rad: Vec<Vec<f64>>,
    /// [grid pose][candidate], the grid poses in row-major order over the joints (the last
    /// joint's angle varies fastest).
    grid: Vec<Vec<CandidateAt>>,
    /// The blend at the last pose set, per candidate.
    pub work: Vec<CandidateAt>,
    /// The (clamped) pose `work` was blended at; NaN before the first.
    blended_at: [f64; MAX_JOINTS],
}

/// The flat index of the grid pose with per-joint indices `at` on axes of `lengths`.
fn grid_index(lengths: impl Iterator<Item = usize>, at: impl Iterator<Item = usize>) -> usize {
    lengths.zip(at).fold(0, |flat, (len, i)| flat * len + i)
}

impl PoseSchedule {
    /// Blends every candidate at `pose_rad` (one angle per joint, each held at its axis's
    /// ends) into `work`; false when `work` is already there (the pose did not move).
    pub fn blend(&mut self, pose_rad: &[f64]) -> bool {
        let joints = self.joints_rad.len();
        let mut x = [0.0; MAX_JOINTS];
        for ((x, p), axis) in x.iter_mut().zip(pose_rad).zip(&self.joints_rad) {
            *x = p.clamp(axis[0], axis[axis.len() - 1]);
        }
        if x[..joints] == self.blended_at[..joints] {
            return false;
        }
        self.blended_at = x;
        // Per joint the two grid angles around its own and the upper one's weight; the
        // grid poses around the measured one are their 2^J combinations, each weighted by
        // the product of its joints' weights.
        let mut around = [(0usize, 0usize, 0.0f64); MAX_JOINTS];
        for ((n, axis), x) in around.iter_mut().zip(&self.joints_rad).zip(&x) {
            *n = neighbours(axis, *x);
        }
        for corner in 0..1usize << joints {
            let upper = |j: usize| corner >> (joints - 1 - j) & 1 == 1;
            let index = grid_index(
                self.joints_rad.iter().map(Vec::len),
                (0..joints).map(|j| if upper(j) { around[j].1 } else { around[j].0 }),
            );
            let weight = (0..joints).fold(1.0, |w, j| {
                w * if upper(j) {
                    around[j].2
                } else {
                    1.0 - around[j].2
                }
            });
            for (w, c) in self.work.iter_mut().zip(&self.grid[index]) {
                w.accumulate(c, weight, corner == 0);
            }
        }
        true
    }
}

/// A scheduled LQR's closed loop Ad − Bd·K and its spectral radius.
type ClosedLoop = (DMatrix<f64>, f64);

fn unsupported(key: &'static str, reason: &'static str) -> BankError {
    BankError::Unsupported { key, reason }
}

/// The output-weighted LQR of §6.7 at `pose` (the tip's acceleration and the cart's
/// position penalised): its gain, closed loop and spectral radius.
fn scheduled_lqr_at(
    chain: &ChainLpv,
    sch: &Scheduling,
    dm: &DiscreteModel,
    pose: &[f64],
    payload_kg: f64,
) -> Result<(DVector<f64>, DMatrix<f64>, f64), BankError> {
    let values = [payload_kg];
    let row = |m, s| {
        chain
            .output_row(pose, payload_kg, m, s)
            .map_err(|source| BankError::Candidate {
                values: values.to_vec(),
                source,
            })
    };
    lqr_on_rows(
        sch,
        dm,
        row(Measurement::Acceleration, chain.length_m())?,
        row(Measurement::Position, 0.0)?,
        &values,
    )
}

/// Candidate `values`' model and filters at `pose`, and its scheduled LQR's closed loop
/// and radius (for Appendix A's checks over the grid).
fn candidate_at(
    chain: &ChainLpv,
    spec: &BankSpec,
    pose: &[f64],
    payload_kg: f64,
    sample_rate_hz: f64,
) -> Result<(CandidateAt, Option<ClosedLoop>), BankError> {
    let values = [payload_kg];
    let dm = chain
        .linear_model(pose, payload_kg)
        .and_then(|m| m.discretise(sample_rate_hz))
        .map_err(|source| BankError::Candidate {
            values: values.to_vec(),
            source,
        })?;
    let filters = filters(spec, &dm, &values)?;
    let (lqr_gain, closed) = match &spec.scheduling {
        Some(sch) => {
            let (gain, closed, radius) = scheduled_lqr_at(chain, sch, &dm, pose, payload_kg)?;
            (Some(gain), Some((closed, radius)))
        }
        None => (None, None),
    };
    let tip_row = chain.position_row(pose, chain.length_m()).transpose();
    Ok((
        CandidateAt {
            model: dm,
            filters,
            tip_row,
            lqr_gain,
        },
        closed,
    ))
}

/// The pose schedule a chain robot's bank is designed on: the grid's angles per joint and
/// the assumed modes per link of the pose-independent coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct PosePlan {
    /// Per joint (base outward), its grid angles, rad, strictly ascending; the grid is
    /// their product.
    pub joints_rad: Vec<Vec<f64>>,
    /// Modes per link (1 to `chain_lpv::MAX_MODES_PER_LINK`).
    pub modes_per_link: usize,
}

impl PosePlan {
    /// The number of grid poses (the product of the joints' angle counts; saturating).
    pub fn grid_len(&self) -> usize {
        self.joints_rad
            .iter()
            .fold(1, |n, axis| n.saturating_mul(axis.len()))
    }
}

impl Bank {
    /// `source`'s bank: scheduled over `plan`'s poses when there is one (a chain robot's
    /// only, refused naming `poses` otherwise), else [`Bank::from_source`]; at rest under
    /// the input `u0`.
    pub fn from_plan(
        source: &ModelSource,
        spec: BankSpec,
        plan: Option<&PosePlan>,
        sample_rate_hz: f64,
        u0: f64,
    ) -> Result<Self, BankError> {
        match (plan, source) {
            (None, _) => Self::from_source(source, spec, sample_rate_hz, u0),
            (Some(p), ModelSource::Chain(robot)) => Self::pose_scheduled(
                robot,
                p.modes_per_link,
                spec,
                &p.joints_rad,
                sample_rate_hz,
                u0,
            ),
            (Some(_), _) => Err(unsupported(
                "poses",
                "a bank is scheduled over pose on a chain robot only",
            )),
        }
    }

    /// A bank over `robot`'s payloads (`spec`'s one `tip_mass_kg` axis) scheduled over its
    /// joint angles: models in the pose-independent coordinates with `modes_per_link` modes,
    /// designed on the product of `joints_rad` (one ascending list per joint, base outward;
    /// one angle on every joint gives a bank fixed there), starting at the first grid pose
    /// at rest under the input `u0` (K⁻¹Q·u0: the same at every pose).
    pub fn pose_scheduled(
        robot: &ChainRobot,
        modes_per_link: usize,
        spec: BankSpec,
        joints_rad: &[Vec<f64>],
        sample_rate_hz: f64,
        u0: f64,
    ) -> Result<Self, BankError> {
        spec.check(robot.sensors().len())?;
        if joints_rad.len() != robot.spec().links.len() - 1 {
            // One list of angles per joint.
            let joints = robot.spec().links.len() - 1;
            return Err(BankError::Count {
                key: "poses (joints)",
                value: joints_rad.len(),
                min: joints,
                max: joints,
            });
        }
        let [axis] = spec.axes.as_slice() else {
            return Err(unsupported(
                "bank.axes",
                "a pose-scheduled bank has one axis, tip_mass_kg",
            ));
        };
        if axis.parameter != Parameter::TipMassKg {
            return Err(unsupported(
                "bank.axes.parameter",
                "a pose-scheduled bank's axis is tip_mass_kg",
            ));
        }
        if spec.engine == Engine::Compact {
            return Err(unsupported(
                "bank.engine",
                "the compact engine's modal form would be rebuilt at every pose",
            ));
        }
        if matches!(spec.scoring, Scoring::StateDifference(_)) {
            return Err(unsupported(
                "bank.scoring",
                "state-difference scoring has no pose-scheduled design",
            ));
        }
        if spec.fault_detection.is_some() || spec.moving_dwell_s.is_some() {
            return Err(unsupported(
                "bank.fault_detection",
                "fault detection and a moving grid are not pose-scheduled",
            ));
        }
        for axis in joints_rad {
            let ascending = axis.windows(2).all(|w| w[1] > w[0]);
            if axis.is_empty() || !ascending || axis.iter().any(|p| !p.is_finite()) {
                return Err(unsupported(
                    "poses",
                    "one or more finite angles per joint, strictly ascending",
                ));
            }
        }
        let poses = grid_poses(joints_rad);
        let chain = ChainLpv::new(robot, modes_per_link)?;
        let mut grid = Vec::with_capacity(poses.len());
        // Each grid point's scheduled closed loop and its radius (scheduling only).
        let mut loops = Vec::with_capacity(poses.len());
        for p in &poses {
            let (at, closed): (Vec<_>, Vec<_>) = axis
                .values
                .iter()
                .map(|&m| candidate_at(&chain, &spec, p, m, sample_rate_hz))
                .collect::<Result<Vec<_>, _>>()?
                .into_iter()
                .unzip();
            grid.push(at);
            loops.push(closed);
        }
        let z_unit = chain.equilibrium_per_unit_input()?;
        let build = |i: usize| -> Result<Built, BankError> {
            let c = &grid[0][i];
            let mut tip_velocity_row = DVector::zeros(c.tip_row.len());
            velocity_row_into(&c.tip_row, &mut tip_velocity_row);
            Ok(Built {
                values: vec![axis.values[i]],
                index: vec![i],
                z0: &z_unit * u0,
                tip_row: c.tip_row.clone(),
                tip_velocity_row,
                dm: c.model.clone(),
                l_high: c.filters.l_high.clone(),
                l_low: c.filters.l_low.clone(),
                s_inv: c.filters.s_inv.clone(),
                log_det_s: c.filters.log_det_s,
                lqr: c.lqr_gain.as_ref().zip(loops[0][i].as_ref()).map(
                    |(gain, (closed, radius))| BuiltLqr {
                        closed: closed.clone(),
                        radius: *radius,
                        gain: gain.clone(),
                        z_unit: z_unit.clone(),
                    },
                ),
                diff: None,
                fault: None,
                compact: None,
            })
        };
        let source = ModelSource::Chain(robot.clone());
        let noise: Vec<f64> = robot.sensors().iter().map(|s| s.noise_density).collect();
        let mut bank = Self::from_candidates(
            Some(&source),
            &noise,
            &spec,
            sample_rate_hz,
            u0,
            None,
            build,
        )?;
        if spec.scheduling.is_some() {
            // Appendix A over the whole grid: each candidate's worst closed-loop radius over
            // the poses, and δ between neighbours in payload and in pose.
            let closed = |p: usize, k: usize| loops[p][k].as_ref().expect("designed");
            bank.closed_loop_radii = (0..axis.values.len())
                .map(|k| (0..poses.len()).map(|p| closed(p, k).1).fold(0.0, f64::max))
                .collect();
            let mut delta: f64 = 0.0;
            for p in 0..poses.len() {
                for k in 0..axis.values.len() {
                    if k + 1 < axis.values.len() {
                        delta = delta.max((&closed(p, k).0 - &closed(p, k + 1).0).norm());
                    }
                    for q in grid_neighbours(joints_rad, p) {
                        delta = delta.max((&closed(p, k).0 - &closed(q, k).0).norm());
                    }
                }
            }
            bank.closed_loop_variation = Some(delta);
        }
        let mut blended_at = [f64::NAN; MAX_JOINTS];
        blended_at[..joints_rad.len()].copy_from_slice(&poses[0]);
        bank.schedule = Some(Box::new(PoseSchedule {
            joints_rad: joints_rad.to_vec(),
            work: grid[0].clone(),
            grid,
            blended_at,
        }));
        Ok(bank)
    }

    /// The grid angles per joint a pose-scheduled bank was designed on (`None` for any
    /// other bank).
    pub fn scheduled_joints_rad(&self) -> Option<&[Vec<f64>]> {
        self.schedule.as_deref().map(|s| s.joints_rad.as_slice())
    }

    /// Moves a pose-scheduled bank's models to the measured joint angles (one per joint,
    /// base outward, each held at its grid's ends) before the next [`Bank::step`]; the
    /// candidates keep their states. Allocation-free. A bank without a pose schedule, or
    /// another count of angles, is refused.
    pub fn set_pose(&mut self, pose_rad: &[f64]) -> Result<(), BankError> {
        let Some(schedule) = self.schedule.as_mut() else {
            return Err(unsupported(
                "poses",
                "this bank is not scheduled over a pose",
            ));
        };
        if pose_rad.len() != schedule.joints_rad.len() {
            return Err(unsupported(
                "pose",
                "one measured angle per joint of the schedule",
            ));
        }
        if pose_rad.iter().any(|p| !p.is_finite()) {
            return Err(unsupported(
                "pose",
                "the measured joint angle is not finite",
            ));
        }
        if !schedule.blend(pose_rad) {
            return Ok(()); // the models are already at this pose
        }
        for (i, (w, c)) in schedule
            .work
            .iter()
            .zip(self.candidates.iter_mut())
            .enumerate()
        {
            self.observers.set_candidate(i, w, &self.spec.scoring);
            c.tip_row.copy_from(&w.tip_row);
            velocity_row_into(&w.tip_row, &mut c.tip_velocity_row);
            if let (Some((k, _)), Some(gain)) = (&mut c.lqr, &w.lqr_gain) {
                k.copy_from(gain);
            }
        }
        Ok(())
    }
}

/// Every pose of the grid `joints_rad` spans, in [`PoseSchedule`]'s row-major order.
fn grid_poses(joints_rad: &[Vec<f64>]) -> Vec<Vec<f64>> {
    joints_rad.iter().fold(vec![Vec::new()], |poses, axis| {
        poses
            .iter()
            .flat_map(|p| {
                axis.iter().map(move |a| {
                    let mut q = p.clone();
                    q.push(*a);
                    q
                })
            })
            .collect()
    })
}

/// The grid poses one step up along each joint from grid pose `flat`.
fn grid_neighbours(joints_rad: &[Vec<f64>], flat: usize) -> impl Iterator<Item = usize> + '_ {
    let mut stride = 1;
    let mut steps = Vec::with_capacity(joints_rad.len());
    for axis in joints_rad.iter().rev() {
        if (flat / stride) % axis.len() + 1 < axis.len() {
            steps.push(flat + stride);
        }
        stride *= axis.len();
    }
    steps.into_iter()
}

#[cfg(test)]
mod tests;
