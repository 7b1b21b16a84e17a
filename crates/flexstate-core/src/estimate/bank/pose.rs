//! A bank scheduled over a chain's pose: every payload candidate's model and filters designed
//! on a grid of elbow angles in the chain's pose-independent coordinates
//! (`model::chain_lpv`), and blended entry by entry at the measured angle before each step
//! ([`Bank::set_pose`]). The candidates' states carry over unchanged, since [q, q̇] means the
//! same at every pose; the selection, scores and everything else of the bank are as for a
//! fixed grid.
//!
//! With scheduling, every grid point (pose × payload) gets its own output-weighted LQR
//! (§6.7), checked against |λ| ≤ 1 − 2ε (eq. 306); the gains are blended like the models,
//! and Appendix A's δ (eq. 307) is the largest ‖Ã‖ step between neighbours in payload or in
//! pose. Refused (naming the key): the compact engine (its modal form would be rebuilt at
//! every pose), state-difference scoring, fault detection and a moving grid.

use nalgebra::{DMatrix, DVector};

use super::candidate::{Built, Filters, filters};
use super::scheduling::{BuiltLqr, lqr_on_rows};
use super::spec::{BankSpec, Engine, Parameter, Scheduling, Scoring};
use super::{Bank, BankError};
use crate::estimate::scheduled::{blend_model, blend_slices};
use crate::linalg::neighbours;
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
    /// (1 − t)·a + t·b into `self`, allocation-free.
    fn blend(&mut self, a: &CandidateAt, b: &CandidateAt, t: f64) {
        blend_model(&mut self.model, &a.model, &b.model, t);
        let (f, fa, fb) = (&mut self.filters, &a.filters, &b.filters);
        blend_slices(
            f.l_high.as_mut_slice(),
            fa.l_high.as_slice(),
            fb.l_high.as_slice(),
            t,
        );
        blend_slices(
            f.l_low.as_mut_slice(),
            fa.l_low.as_slice(),
            fb.l_low.as_slice(),
            t,
        );
        blend_slices(
            f.s_inv.as_mut_slice(),
            fa.s_inv.as_slice(),
            fb.s_inv.as_slice(),
            t,
        );
        f.log_det_s = (1.0 - t) * fa.log_det_s + t * fb.log_det_s;
        blend_slices(
            self.tip_row.as_mut_slice(),
            a.tip_row.as_slice(),
            b.tip_row.as_slice(),
            t,
        );
        if let (Some(k), Some(ka), Some(kb)) = (&mut self.lqr_gain, &a.lqr_gain, &b.lqr_gain) {
            blend_slices(k.as_mut_slice(), ka.as_slice(), kb.as_slice(), t);
        }
    }
}

/// A point's velocity row: its position row moved to the q̇ block, into `out`.
fn velocity_row_into(position: &DVector<f64>, out: &mut DVector<f64>) {
    let n = position.len() / 2;
    out.rows_mut(n, n).copy_from(&position.rows(0, n));
}

/// The grid of poses and each candidate's model at each.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct PoseSchedule {
    poses_rad: Vec<f64>,
    /// [pose][candidate].
    grid: Vec<Vec<CandidateAt>>,
    /// The blend at the last pose set, per candidate.
    pub work: Vec<CandidateAt>,
    /// The (clamped) pose `work` was blended at; NaN before the first.
    blended_at: f64,
}

impl PoseSchedule {
    /// Blends every candidate at `pose_rad` (held at the grid's ends) into `work`; false
    /// when `work` is already there (the pose did not move).
    pub fn blend(&mut self, pose_rad: f64) -> bool {
        let p = &self.poses_rad;
        let x = pose_rad.clamp(p[0], p[p.len() - 1]);
        if x == self.blended_at {
            return false;
        }
        self.blended_at = x;
        let (i, j, t) = neighbours(p, x);
        for (k, w) in self.work.iter_mut().enumerate() {
            w.blend(&self.grid[i][k], &self.grid[j][k], t);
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
    pose: f64,
    payload_kg: f64,
) -> Result<(DVector<f64>, DMatrix<f64>, f64), BankError> {
    let values = [payload_kg];
    let row = |m, s| {
        chain
            .output_row(&[pose], payload_kg, m, s)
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
    pose: f64,
    payload_kg: f64,
    sample_rate_hz: f64,
) -> Result<(CandidateAt, Option<ClosedLoop>), BankError> {
    let values = [payload_kg];
    let dm = chain
        .linear_model(&[pose], payload_kg)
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
    let tip_row = chain.position_row(&[pose], chain.length_m()).transpose();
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

/// The pose schedule a chain robot's bank is designed on: the elbow angles and the assumed
/// modes per link of the pose-independent coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct PosePlan {
    /// Elbow angles, rad, strictly ascending.
    pub poses_rad: Vec<f64>,
    /// Modes per link (1 to `chain_lpv::MAX_MODES_PER_LINK`).
    pub modes_per_link: usize,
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
                &p.poses_rad,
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
    /// elbow angle: models in the pose-independent coordinates with `modes_per_link` modes,
    /// designed at `poses_rad` (ascending; one pose gives a bank fixed there), starting at
    /// the first pose at rest under the input `u0` (K⁻¹Q·u0: the same at every pose).
    pub fn pose_scheduled(
        robot: &ChainRobot,
        modes_per_link: usize,
        spec: BankSpec,
        poses_rad: &[f64],
        sample_rate_hz: f64,
        u0: f64,
    ) -> Result<Self, BankError> {
        spec.check(robot.sensors().len())?;
        if robot.spec().links.len() != 2 {
            return Err(unsupported(
                "robot.links",
                "a pose-scheduled bank schedules one joint: the chain has two links",
            ));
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
        let ascending = poses_rad.windows(2).all(|w| w[1] > w[0]);
        if poses_rad.is_empty() || !ascending || poses_rad.iter().any(|p| !p.is_finite()) {
            return Err(unsupported(
                "poses",
                "one or more finite elbow angles, strictly ascending",
            ));
        }
        let chain = ChainLpv::new(robot, modes_per_link)?;
        let mut grid = Vec::with_capacity(poses_rad.len());
        // Each grid point's scheduled closed loop and its radius (scheduling only).
        let mut loops = Vec::with_capacity(poses_rad.len());
        for &p in poses_rad {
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
                .map(|k| {
                    (0..poses_rad.len())
                        .map(|p| closed(p, k).1)
                        .fold(0.0, f64::max)
                })
                .collect();
            let mut delta: f64 = 0.0;
            for p in 0..poses_rad.len() {
                for k in 0..axis.values.len() {
                    if k + 1 < axis.values.len() {
                        delta = delta.max((&closed(p, k).0 - &closed(p, k + 1).0).norm());
                    }
                    if p + 1 < poses_rad.len() {
                        delta = delta.max((&closed(p, k).0 - &closed(p + 1, k).0).norm());
                    }
                }
            }
            bank.closed_loop_variation = Some(delta);
        }
        bank.schedule = Some(Box::new(PoseSchedule {
            poses_rad: poses_rad.to_vec(),
            work: grid[0].clone(),
            grid,
            blended_at: poses_rad[0],
        }));
        Ok(bank)
    }

    /// The elbow angles a pose-scheduled bank was designed at (`None` for any other bank).
    pub fn scheduled_poses_rad(&self) -> Option<&[f64]> {
        self.schedule.as_deref().map(|s| s.poses_rad.as_slice())
    }

    /// Moves a pose-scheduled bank's models to the measured elbow angle (held at the grid's
    /// ends) before the next [`Bank::step`]; the candidates keep their states.
    /// Allocation-free. A bank without a pose schedule is refused.
    pub fn set_pose(&mut self, pose_rad: f64) -> Result<(), BankError> {
        let Some(schedule) = self.schedule.as_mut() else {
            return Err(unsupported(
                "poses",
                "this bank is not scheduled over a pose",
            ));
        };
        if !pose_rad.is_finite() {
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

#[cfg(test)]
mod tests;
