//! An observer scheduled on a measured joint angle: models and Kalman gains designed on a
//! grid of poses, blended entry by entry between the two grid poses around the measured
//! one at every sample (the pose-scheduled models; thesis §7.2.2's limitation of a
//! single model set).
//!
//! Blending is only meaningful when every grid pose's model is in the same coordinates: the
//! grid is built on `model::chain_lpv`, whose state [q, q̇] means the same at every pose.
//! The blend of two current-form Kalman gains is not itself a Kalman gain; the grid's
//! spacing bounds how far it can be from one, and the tests measure the result.
//!
//! Not here: a bank of such observers over payloads and over several joints
//! (`estimate/bank/pose.rs`), and the pose's own rate (the model neglects the velocity
//! terms of a moving joint).

use nalgebra::{DMatrix, DVector};
use thiserror::Error;

use super::design::{KalmanDesign, NoiseModel};
use super::observer::{LinearObserver, ObserverError, ObserverForm};
use crate::linalg::{RiccatiError, bracket};
use crate::model::chain_lpv::ChainLpv;
use crate::model::{DiscreteModel, ModelError};

/// Why a pose grid could not be built or stepped.
#[derive(Debug, Error)]
pub enum ScheduleError {
    /// The grid's poses are not usable.
    #[error("poses: {0}")]
    Grid(String),
    /// A grid pose's model could not be built.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A grid pose's Kalman design failed.
    #[error("the Kalman design at {pose_deg:.1}°: {source}")]
    Riccati {
        /// The pose, degrees.
        pose_deg: f64,
        /// Why.
        source: RiccatiError,
    },
    /// The observer refused a sample or a model.
    #[error(transparent)]
    Observer(#[from] ObserverError),
}

/// One pose's sampled model and current-form gain.
#[derive(Debug, Clone, PartialEq)]
pub struct GridModel {
    /// Ad, Bd and the sensors' C, D.
    pub model: DiscreteModel,
    /// L (current form).
    pub l: DMatrix<f64>,
}

/// `out` ← w·x (`first`) or `out` + w·x, entry by entry (same lengths), allocation-free:
/// a weighted sum of grid models built one grid point at a time.
pub(crate) fn accumulate_slices(out: &mut [f64], x: &[f64], w: f64, first: bool) {
    for (o, x) in out.iter_mut().zip(x) {
        *o = if first { w * x } else { *o + w * x };
    }
}

/// [`accumulate_slices`] on a sampled model's Ad, Bd, C and D (the sensors' ids and noise
/// stay `out`'s).
pub(crate) fn accumulate_model(out: &mut DiscreteModel, x: &DiscreteModel, w: f64, first: bool) {
    accumulate_slices(out.ad.as_mut_slice(), x.ad.as_slice(), w, first);
    accumulate_slices(out.bd.as_mut_slice(), x.bd.as_slice(), w, first);
    let (o, x) = (&mut out.outputs, &x.outputs);
    accumulate_slices(o.c.as_mut_slice(), x.c.as_slice(), w, first);
    accumulate_slices(o.d.as_mut_slice(), x.d.as_slice(), w, first);
}

/// (1 − t)·a + t·b entry by entry into `out` (same lengths), allocation-free.
pub(crate) fn blend_slices(out: &mut [f64], a: &[f64], b: &[f64], t: f64) {
    accumulate_slices(out, a, 1.0 - t, true);
    accumulate_slices(out, b, t, false);
}

/// The blend of two sampled models' Ad, Bd, C and D into `out` (same shapes; the
/// sensors' ids and noise stay `out`'s), allocation-free.
pub(crate) fn blend_model(out: &mut DiscreteModel, a: &DiscreteModel, b: &DiscreteModel, t: f64) {
    accumulate_model(out, a, 1.0 - t, true);
    accumulate_model(out, b, t, false);
}

/// Models and gains on a grid of one joint's angle.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseGrid {
    poses_rad: Vec<f64>,
    models: Vec<GridModel>,
}

impl PoseGrid {
    /// The grid of `chain` at `poses_rad` (ascending, two or more) with payload
    /// `tip_mass_kg`, sampled at `sample_rate_hz`, each with its steady-state Kalman gain.
    pub fn new(
        chain: &ChainLpv,
        poses_rad: &[f64],
        tip_mass_kg: f64,
        sample_rate_hz: f64,
        noise: &NoiseModel,
    ) -> Result<Self, ScheduleError> {
        let ascending = poses_rad.windows(2).all(|w| w[1] > w[0]);
        if poses_rad.len() < 2 || !ascending || poses_rad.iter().any(|p| !p.is_finite()) {
            return Err(ScheduleError::Grid(
                "two or more joint angles, strictly ascending".into(),
            ));
        }
        let mut models = Vec::with_capacity(poses_rad.len());
        for &p in poses_rad {
            let dm = chain
                .linear_model(&[p], tip_mass_kg)?
                .discretise(sample_rate_hz)?;
            let l = KalmanDesign {
                noise: noise.clone(),
            }
            .gains(&dm)
            .map_err(|source| ScheduleError::Riccati {
                pose_deg: p.to_degrees(),
                source,
            })?
            .current;
            models.push(GridModel { model: dm, l });
        }
        Ok(Self {
            poses_rad: poses_rad.to_vec(),
            models,
        })
    }

    /// The grid poses, rad.
    pub fn poses_rad(&self) -> &[f64] {
        &self.poses_rad
    }

    /// The model of grid pose `i`.
    pub fn model(&self, i: usize) -> &GridModel {
        &self.models[i]
    }

    /// The blend at `pose_rad` (held at the grid's ends) into `out`, allocation-free.
    pub fn blend_into(&self, pose_rad: f64, out: &mut GridModel) {
        let (i, t) = bracket(&self.poses_rad, pose_rad);
        let (a, b) = (&self.models[i], &self.models[i + 1]);
        blend_model(&mut out.model, &a.model, &b.model, t);
        blend_slices(out.l.as_mut_slice(), a.l.as_slice(), b.l.as_slice(), t);
    }
}

/// A current-form observer whose model and gain follow the measured pose.
#[derive(Debug, Clone)]
pub struct ScheduledObserver {
    grid: PoseGrid,
    blended: GridModel,
    observer: LinearObserver,
}

impl ScheduledObserver {
    /// Starts at rest (ẑ = 0) with the grid's first model.
    pub fn new(grid: PoseGrid) -> Result<Self, ScheduleError> {
        let first = grid.models[0].clone();
        let observer = LinearObserver::new(&first.model, first.l.clone(), ObserverForm::Current)?;
        Ok(Self {
            grid,
            blended: first,
            observer,
        })
    }

    /// One sample at the measured pose: blend the model there, then step (allocation-free).
    pub fn step(&mut self, pose_rad: f64, u: f64, y: &[f64]) -> Result<(), ScheduleError> {
        self.grid.blend_into(pose_rad, &mut self.blended);
        self.observer
            .set_model(&self.blended.model, &self.blended.l)?;
        self.observer.step(u, y)?;
        Ok(())
    }

    /// The estimate ẑ(k|k) in [q, q̇].
    pub fn state(&self) -> &DVector<f64> {
        self.observer.state()
    }
}

#[cfg(test)]
mod tests;
