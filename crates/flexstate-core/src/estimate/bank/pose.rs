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

use super::candidate::{Built, filters};
use super::scheduling::{BuiltLqr, lqr_on_rows};
use super::spec::{BankSpec, Engine, Parameter, Scheduling, Scoring};
use super::{Bank, BankError};
use crate::model::chain_lpv::ChainLpv;
use crate::model::{ChainRobot, DiscreteModel, Measurement, ModelSource};

/// Largest |λ|.
fn spectral_radius(m: &DMatrix<f64>) -> f64 {
    m.complex_eigenvalues()
        .iter()
        .map(|l| l.norm())
        .fold(0.0, f64::max)
}

/// One candidate's model and filters at a pose (or blended between two).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct CandidateAt {
    pub ad: DMatrix<f64>,
    pub bd: DVector<f64>,
    pub c: DMatrix<f64>,
    pub d: DVector<f64>,
    pub l_high: DMatrix<f64>,
    pub l_low: DMatrix<f64>,
    pub s_inv: DMatrix<f64>,
    pub log_det_s: f64,
    pub tip_row: DVector<f64>,
    pub tip_velocity_row: DVector<f64>,
    /// Scheduled LQR (scheduling only): the gain and its closed loop Ad − Bd·K.
    pub lqr: Option<(DVector<f64>, DMatrix<f64>)>,
}

impl CandidateAt {
    /// (1 − t)·a + t·b into `self`, allocation-free.
    fn blend(&mut self, a: &CandidateAt, b: &CandidateAt, t: f64) {
        fn mix(out: &mut [f64], x: &[f64], y: &[f64], t: f64) {
            for ((o, x), y) in out.iter_mut().zip(x).zip(y) {
                *o = (1.0 - t) * x + t * y;
            }
        }
        mix(self.ad.as_mut_slice(), a.ad.as_slice(), b.ad.as_slice(), t);
        mix(self.bd.as_mut_slice(), a.bd.as_slice(), b.bd.as_slice(), t);
        mix(self.c.as_mut_slice(), a.c.as_slice(), b.c.as_slice(), t);
        mix(self.d.as_mut_slice(), a.d.as_slice(), b.d.as_slice(), t);
        mix(
            self.l_high.as_mut_slice(),
            a.l_high.as_slice(),
            b.l_high.as_slice(),
            t,
        );
        mix(
            self.l_low.as_mut_slice(),
            a.l_low.as_slice(),
            b.l_low.as_slice(),
            t,
        );
        mix(
            self.s_inv.as_mut_slice(),
            a.s_inv.as_slice(),
            b.s_inv.as_slice(),
            t,
        );
        self.log_det_s = (1.0 - t) * a.log_det_s + t * b.log_det_s;
        mix(
            self.tip_row.as_mut_slice(),
            a.tip_row.as_slice(),
            b.tip_row.as_slice(),
            t,
        );
        mix(
            self.tip_velocity_row.as_mut_slice(),
            a.tip_velocity_row.as_slice(),
            b.tip_velocity_row.as_slice(),
            t,
        );
        if let (Some((k, _)), Some((ka, _)), Some((kb, _))) = (&mut self.lqr, &a.lqr, &b.lqr) {
            mix(k.as_mut_slice(), ka.as_slice(), kb.as_slice(), t);
        }
    }
}

/// The grid of poses and each candidate's model at each.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct PoseSchedule {
    poses_rad: Vec<f64>,
    /// [pose][candidate].
    grid: Vec<Vec<CandidateAt>>,
    /// The blend at the last pose set, per candidate.
    pub work: Vec<CandidateAt>,
}

impl PoseSchedule {
    /// Blends every candidate at `pose_rad` (held at the grid's ends) into `work`.
    pub fn blend(&mut self, pose_rad: f64) {
        let p = &self.poses_rad;
        if p.len() == 1 {
            return; // one pose: `work` is it
        }
        let x = pose_rad.clamp(p[0], p[p.len() - 1]);
        let i = p.partition_point(|&v| v <= x).clamp(1, p.len() - 1) - 1;
        let t = ((x - p[i]) / (p[i + 1] - p[i])).clamp(0.0, 1.0);
        for (k, w) in self.work.iter_mut().enumerate() {
            w.blend(&self.grid[i][k], &self.grid[i + 1][k], t);
        }
    }
}

fn unsupported(key: &'static str, reason: &'static str) -> BankError {
    BankError::Unsupported { key, reason }
}

/// The output-weighted LQR of §6.7 at `pose` (the tip's acceleration and the cart's
/// position penalised): its gain and closed loop.
fn scheduled_lqr_at(
    chain: &ChainLpv,
    sch: &Scheduling,
    dm: &DiscreteModel,
    pose: f64,
    payload_kg: f64,
) -> Result<(DVector<f64>, DMatrix<f64>), BankError> {
    let values = [payload_kg];
    let row = |m, s| {
        chain
            .output_row(&[pose], payload_kg, m, s)
            .map_err(|source| BankError::Candidate {
                values: values.to_vec(),
                source,
            })
    };
    let (gain, closed, _) = lqr_on_rows(
        sch,
        dm,
        row(Measurement::Acceleration, chain.length_m())?,
        row(Measurement::Position, 0.0)?,
        &values,
    )?;
    Ok((gain, closed))
}

/// Candidate `values`' model and filters (and scheduled LQR) at `pose`.
fn candidate_at(
    chain: &ChainLpv,
    spec: &BankSpec,
    pose: f64,
    payload_kg: f64,
    sample_rate_hz: f64,
) -> Result<CandidateAt, BankError> {
    let values = [payload_kg];
    let model = |source| BankError::Candidate {
        values: values.to_vec(),
        source,
    };
    let dm = chain
        .linear_model(&[pose], payload_kg)
        .and_then(|m| m.discretise(sample_rate_hz))
        .map_err(model)?;
    let f = filters(spec, &dm, &values)?;
    let lqr = match &spec.scheduling {
        Some(sch) => Some(scheduled_lqr_at(chain, sch, &dm, pose, payload_kg)?),
        None => None,
    };
    let n = dm.ad.nrows();
    let tip = chain.length_m();
    let tip_row = chain.position_row(&[pose], tip).transpose();
    let mut tip_velocity_row = DVector::zeros(n);
    // The velocity of a point is its position row moved to the q̇ block.
    tip_velocity_row
        .rows_mut(n / 2, n / 2)
        .copy_from(&tip_row.rows(0, n / 2));
    Ok(CandidateAt {
        bd: dm.bd.column(0).into_owned(),
        d: dm.outputs.d.column(0).into_owned(),
        ad: dm.ad,
        c: dm.outputs.c,
        l_high: f.l_high,
        l_low: f.l_low,
        s_inv: f.s_inv,
        log_det_s: f.log_det_s,
        tip_row,
        tip_velocity_row,
        lqr,
    })
}

impl Bank {
    /// A bank over `robot`'s payloads (`spec`'s one `tip_mass_kg` axis) scheduled over its
    /// elbow angle: models in the pose-independent coordinates with `modes_per_link` modes,
    /// designed at `poses_rad` (ascending; one pose gives a bank fixed there), starting at
    /// rest at the first pose.
    pub fn pose_scheduled(
        robot: &ChainRobot,
        modes_per_link: usize,
        spec: BankSpec,
        poses_rad: &[f64],
        sample_rate_hz: f64,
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
        for &p in poses_rad {
            grid.push(
                axis.values
                    .iter()
                    .map(|&m| candidate_at(&chain, &spec, p, m, sample_rate_hz))
                    .collect::<Result<Vec<_>, _>>()?,
            );
        }
        let first = &grid[0];
        let z_unit = chain.equilibrium_per_unit_input()?;
        let build = |i: usize| -> Result<Built, BankError> {
            let c = &first[i];
            Ok(Built {
                values: vec![axis.values[i]],
                index: vec![i],
                z0: DVector::zeros(c.ad.nrows()),
                tip_row: c.tip_row.clone(),
                tip_velocity_row: c.tip_velocity_row.clone(),
                dm: crate::model::DiscreteModel {
                    sample_rate_hz,
                    ad: c.ad.clone(),
                    bd: DMatrix::from_column_slice(c.bd.len(), 1, c.bd.as_slice()),
                    outputs: crate::model::OutputModel {
                        ids: robot.sensors().iter().map(|s| s.id.clone()).collect(),
                        c: c.c.clone(),
                        d: DMatrix::from_column_slice(c.d.len(), 1, c.d.as_slice()),
                        noise_density: robot.sensors().iter().map(|s| s.noise_density).collect(),
                    },
                },
                l_high: c.l_high.clone(),
                l_low: c.l_low.clone(),
                s_inv: c.s_inv.clone(),
                log_det_s: c.log_det_s,
                lqr: c.lqr.as_ref().map(|(gain, closed)| BuiltLqr {
                    closed: closed.clone(),
                    radius: 0.0, // the grid's worst, set below
                    gain: gain.clone(),
                    z_unit: z_unit.clone(),
                }),
                diff: None,
                fault: None,
                compact: None,
            })
        };
        let source = ModelSource::Chain(robot.clone());
        let mut bank = Self::from_candidates(&source, &spec, sample_rate_hz, 0.0, None, build)?;
        if spec.scheduling.is_some() {
            // Appendix A over the whole grid: each candidate's worst closed-loop radius over
            // the poses, and δ between neighbours in payload and in pose.
            let closed = |p: usize, k: usize| &grid[p][k].lqr.as_ref().expect("designed").1;
            bank.closed_loop_radii = (0..axis.values.len())
                .map(|k| {
                    (0..poses_rad.len())
                        .map(|p| spectral_radius(closed(p, k)))
                        .fold(0.0, f64::max)
                })
                .collect();
            let mut delta: f64 = 0.0;
            for p in 0..poses_rad.len() {
                for k in 0..axis.values.len() {
                    if k + 1 < axis.values.len() {
                        delta = delta.max((closed(p, k) - closed(p, k + 1)).norm());
                    }
                    if p + 1 < poses_rad.len() {
                        delta = delta.max((closed(p, k) - closed(p + 1, k)).norm());
                    }
                }
            }
            bank.closed_loop_variation = Some(delta);
        }
        bank.schedule = Some(Box::new(PoseSchedule {
            poses_rad: poses_rad.to_vec(),
            work: grid[0].clone(),
            grid,
        }));
        Ok(bank)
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
        schedule.blend(pose_rad);
        for (i, w) in schedule.work.iter().enumerate() {
            self.observers.set_candidate(i, w, &self.spec.scoring);
            self.candidates[i].tip_row.copy_from(&w.tip_row);
            self.candidates[i]
                .tip_velocity_row
                .copy_from(&w.tip_velocity_row);
            if let (Some((k, _)), Some((gain, _))) = (&mut self.candidates[i].lqr, &w.lqr) {
                k.copy_from(gain);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
