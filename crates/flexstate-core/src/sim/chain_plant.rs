//! The truth plant of a chain robot (issue 21 §3): the arm in its pose-independent
//! coordinates (`model::chain_lpv`, z = [q, q̇]) with more modes per link than the
//! estimators use, so that it is not their model. Its joints follow the angles it is given
//! sample by sample and its payload changes at a pick, q and q̇ carrying over (they mean the
//! same at every pose and payload); each sample is integrated exactly with the input held
//! (zero-order hold) on the model at that sample's pose. Measurements add white noise from
//! each sensor's density over the Nyquist band, from a seeded ChaCha8.
//!
//! Not here: the velocity terms of a moving joint (as in `model::chain_lpv`, the pose is
//! taken to change slowly against the modes), gravity, or quantisation.

use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::plant::{SensorNoise, measure_outputs};
use crate::linalg::zoh;
use crate::model::chain_lpv::ChainLpv;
use crate::model::{ChainRobot, LinearModel, Measurement, ModelError, OutputRow};

/// A simulated chain robot.
#[derive(Debug, Clone)]
pub struct ChainPlant {
    chain: ChainLpv,
    sample_rate_hz: f64,
    noise: SensorNoise,
    rng: ChaCha8Rng,
    z: DVector<f64>,
    pose_rad: Vec<f64>,
    tip_mass_kg: f64,
    /// The model at `pose_rad` and `tip_mass_kg`, its hold over one sample and its tip
    /// acceleration row.
    model: LinearModel,
    ad: DMatrix<f64>,
    bd: DMatrix<f64>,
    tip_acceleration: OutputRow,
}

impl ChainPlant {
    /// `robot` at rest at its file pose and payload, with `modes_per_link` modes per link,
    /// sampled at `sample_rate_hz`.
    pub fn new(
        robot: &ChainRobot,
        modes_per_link: usize,
        sample_rate_hz: f64,
        noise: SensorNoise,
    ) -> Result<Self, ModelError> {
        crate::model::discrete::check_sample_rate(sample_rate_hz)?;
        let chain = ChainLpv::new(robot, modes_per_link)?;
        let pose_rad = robot.pose_rad();
        let tip_mass_kg = robot.spec().tip.mass_kg;
        let model = chain.linear_model(&pose_rad, tip_mass_kg)?;
        let (ad, bd) = zoh(&model.a, &model.b, 1.0 / sample_rate_hz);
        let tip_acceleration = chain.output_row(
            &pose_rad,
            tip_mass_kg,
            Measurement::Acceleration,
            chain.length_m(),
        )?;
        Ok(Self {
            tip_acceleration,
            z: DVector::zeros(2 * chain.dof()),
            chain,
            sample_rate_hz,
            noise,
            rng: ChaCha8Rng::seed_from_u64(noise.seed),
            pose_rad,
            tip_mass_kg,
            model,
            ad,
            bd,
        })
    }

    /// The joint angles now, rad, from the base outward.
    pub fn pose_rad(&self) -> &[f64] {
        &self.pose_rad
    }

    /// The payload now, kg.
    pub fn tip_mass_kg(&self) -> f64 {
        self.tip_mass_kg
    }

    /// Moves the joints to `pose_rad` (one angle per joint) and sets the payload, for the
    /// next measurement and step; the state carries over.
    pub fn set(&mut self, pose_rad: &[f64], tip_mass_kg: f64) -> Result<(), ModelError> {
        if pose_rad == self.pose_rad.as_slice() && tip_mass_kg == self.tip_mass_kg {
            return Ok(());
        }
        let model = self.chain.linear_model(pose_rad, tip_mass_kg)?;
        self.tip_acceleration = self.chain.output_row(
            pose_rad,
            tip_mass_kg,
            Measurement::Acceleration,
            self.chain.length_m(),
        )?;
        (self.ad, self.bd) = zoh(&model.a, &model.b, 1.0 / self.sample_rate_hz);
        self.model = model;
        self.pose_rad.clear();
        self.pose_rad.extend_from_slice(pose_rad);
        self.tip_mass_kg = tip_mass_kg;
        Ok(())
    }

    /// The sensors' readings (the robot's, in order) under input `u`, into `out`.
    pub fn measure(&mut self, u: f64, out: &mut Vec<f64>) {
        let band = self.sample_rate_hz / 2.0;
        let o = &self.model.outputs;
        measure_outputs(o, &self.z, u, band, &self.noise, &mut self.rng, out);
    }

    /// Puts the arm at rest at its static equilibrium under a held input `u` (the same at
    /// every pose and payload: K and Q do not depend on them).
    pub fn settle_at(&mut self, u: f64) -> Result<(), ModelError> {
        self.z = self.chain.equilibrium_per_unit_input()? * u;
        Ok(())
    }

    /// The end of the chain's acceleration along its last link's normal under `u`, m/s².
    pub fn tip_acceleration_m_s2(&self, u: f64) -> f64 {
        (&self.tip_acceleration.c * &self.z)[0] + self.tip_acceleration.d * u
    }

    /// One sample under the held input `u`.
    pub fn step(&mut self, u: f64) {
        self.z = &self.ad * &self.z + self.bd.column(0) * u;
    }

    /// The end of the chain's displacement along its last link's normal, m.
    pub fn tip_position_m(&self) -> f64 {
        (self
            .chain
            .position_row(&self.pose_rad, self.chain.length_m())
            * &self.z)[0]
    }

    /// The drive's coordinate: the cart's position, m (a hub's angle, rad).
    pub fn drive_position_m(&self) -> f64 {
        self.z[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_input_settles_where_the_statics_say_at_any_pose() {
        // K and Q do not depend on the pose or payload (`ChainLpv`), so the plant under a
        // held input ends at K⁻¹Q·u whatever the pose it moved through. The first mode's
        // decay here is a 6.5 s time constant: 100 s after the last pose change bring the
        // cart within 1e-9 m of it. The elbow's spring has no damper of its own, so its mode
        // still rings at a few 1e-5 m/s²: the readings are checked far below the ADXL325's
        // noise (3.3e-3 m/s² RMS at 1 kHz), not at zero.
        let robot = ChainRobot::new(crate::model::presets::two_link_arm(0.0)).unwrap();
        let quiet = SensorNoise {
            enabled: false,
            encoder_resolution: None,
            seed: 1,
        };
        let mut plant = ChainPlant::new(&robot, 2, 1000.0, quiet).unwrap();
        let statics = ChainLpv::new(&robot, 2)
            .unwrap()
            .equilibrium_per_unit_input()
            .unwrap();
        for k in 0..110_000 {
            let pose = if k < 10_000 { 1.0 } else { 0.5 };
            plant.set(&[pose], 0.3).unwrap();
            plant.step(0.05);
        }
        let gap = (plant.drive_position_m() - 0.05 * statics[0]).abs();
        assert!(
            gap < 1e-9,
            "{gap:e}: {} against {}",
            plant.drive_position_m(),
            0.05 * statics[0]
        );
        let mut y = Vec::new();
        plant.measure(0.05, &mut y);
        assert!(y.iter().all(|a| a.abs() < 1e-4), "{y:?}");
        assert_eq!(plant.pose_rad(), [0.5]);
        assert!(plant.set(&[0.1, 0.2], 0.3).is_err(), "one angle per joint");
    }
}
