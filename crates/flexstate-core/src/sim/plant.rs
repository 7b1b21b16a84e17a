//! The truth plant: a robot simulated in its own generalised coordinates, independent of
//! whatever model an estimator uses (thesis §5.5.2, §6.4: "true" payload ≠ modelled payload).
//!
//! State x = [q, q̇] of M·q̈ + C·q̇ + K·q = Q·u (`model::amm`) with a basis fixed when the
//! plant is built (the TMM shapes of its own description), so that changing the payload
//! mid-run (pick/drop) changes only M and keeps q, q̇ continuous. Each sample is integrated
//! exactly with the command held (zero-order hold), in `substeps` exact pieces so that a
//! finer internal clock is available. Measurements add white noise
//! from each sensor's density over the Nyquist band and quantise position sensors and the
//! measured input (the encoder) to a resolution; randomness comes from a seeded ChaCha8.

use nalgebra::{DMatrix, DVector};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::linalg::zoh;
use crate::model::amm::{MechanicalModel, influence};
use crate::model::basis::ShapeFunctions;
use crate::model::{Measurement, ModelError, OutputModel, Robot, SensorKind, SensorSpec};

/// How measurements are corrupted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorNoise {
    /// Add white noise from each sensor's noise density.
    pub enabled: bool,
    /// Quantisation step of position sensors and of the measured input (encoder), in their
    /// unit; `None` for none.
    pub encoder_resolution: Option<f64>,
    /// Seed of the noise.
    pub seed: u64,
}

/// A simulated robot.
#[derive(Debug, Clone)]
pub struct Plant {
    robot: Robot,
    basis: ShapeFunctions,
    mech: MechanicalModel,
    sample_rate_hz: f64,
    substeps: usize,
    ad: DMatrix<f64>,
    bd: DMatrix<f64>,
    x: DVector<f64>,
    noise: SensorNoise,
    rng: ChaCha8Rng,
}

/// Largest number of internal sub-steps per sample.
pub const MAX_SUBSTEPS: usize = 1000;

impl Plant {
    /// Builds the plant of `robot` sampled at `sample_rate_hz` with `substeps` internal steps.
    pub fn new(
        robot: &Robot,
        sample_rate_hz: f64,
        substeps: usize,
        noise: SensorNoise,
    ) -> Result<Self, ModelError> {
        crate::model::discrete::check_sample_rate(sample_rate_hz)?;
        if !(1..=MAX_SUBSTEPS).contains(&substeps) {
            return Err(ModelError::CountOutOfRange {
                field: "substeps".into(),
                value: substeps,
                min: 1,
                max: MAX_SUBSTEPS,
            });
        }
        if let Some(r) = noise.encoder_resolution
            && !(r.is_finite() && r > 0.0)
        {
            return Err(ModelError::OutOfRange {
                field: "encoder_resolution".into(),
                value: r,
                allowed: "a positive number".into(),
            });
        }
        let (basis, _) = ShapeFunctions::for_robot(robot)?;
        let mech = MechanicalModel::assemble(robot, &basis);
        let n = 2 * mech.dof();
        let mut plant = Self {
            robot: robot.clone(),
            basis,
            mech,
            sample_rate_hz,
            substeps,
            ad: DMatrix::zeros(n, n),
            bd: DMatrix::zeros(n, 1),
            x: DVector::zeros(n),
            noise,
            rng: ChaCha8Rng::seed_from_u64(noise.seed),
        };
        plant.discretise()?;
        Ok(plant)
    }

    fn discretise(&mut self) -> Result<(), ModelError> {
        let dof = self.mech.dof();
        let minv = self
            .mech
            .mass
            .clone()
            .cholesky()
            .ok_or_else(|| {
                ModelError::Numerical("plant mass matrix is not positive definite".into())
            })?
            .inverse();
        let n = 2 * dof;
        let mut a = DMatrix::zeros(n, n);
        a.view_mut((0, dof), (dof, dof)).fill_with_identity();
        a.view_mut((dof, 0), (dof, dof))
            .copy_from(&(-(&minv * &self.mech.stiffness)));
        a.view_mut((dof, dof), (dof, dof))
            .copy_from(&(-(&minv * &self.mech.damping)));
        let mut b = DMatrix::zeros(n, 1);
        b.view_mut((dof, 0), (dof, 1))
            .copy_from(&(&minv * &self.mech.input));
        let h = 1.0 / (self.sample_rate_hz * self.substeps as f64);
        let (ad, bd) = zoh(&a, &b, h);
        self.ad = ad;
        self.bd = bd;
        Ok(())
    }

    /// The description the plant was built from (with the current payload).
    pub fn robot(&self) -> &Robot {
        &self.robot
    }

    /// Sample rate, Hz.
    pub fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }

    /// Changes the tip payload (pick or drop) keeping q and q̇.
    pub fn set_tip_mass(&mut self, mass_kg: f64) -> Result<(), ModelError> {
        self.robot = self.robot.with_tip_mass(mass_kg)?;
        self.mech = MechanicalModel::assemble(&self.robot, &self.basis);
        self.discretise()
    }

    /// Sets the state to the static equilibrium for a constant input u.
    pub fn settle_at(&mut self, u: f64) -> Result<(), ModelError> {
        let dof = self.mech.dof();
        let q = self
            .mech
            .stiffness
            .clone()
            .lu()
            .solve(&(&self.mech.input * u))
            .ok_or_else(|| {
                ModelError::Numerical("no static equilibrium (rigid-body mode)".into())
            })?;
        self.x.fill(0.0);
        self.x.rows_mut(0, dof).copy_from(&q);
        Ok(())
    }

    /// Advances one sample with the command `u` held.
    pub fn step(&mut self, u: f64) {
        for _ in 0..self.substeps {
            self.x = &self.ad * &self.x + &self.bd * u;
        }
    }

    /// Generalised accelerations q̈ for the current state and input.
    fn q_ddot(&self, u: f64) -> DVector<f64> {
        let dof = self.mech.dof();
        let q = self.x.rows(0, dof);
        let qd = self.x.rows(dof, dof);
        let rhs = &self.mech.input * u - &self.mech.damping * qd - &self.mech.stiffness * q;
        self.mech
            .mass
            .clone()
            .cholesky()
            .map_or_else(|| DVector::zeros(dof), |c| c.solve(&rhs))
    }

    /// The noise-free value of `measurement` at link position `y_m` under input `u`.
    pub fn true_output(&self, measurement: Measurement, y_m: f64, u: f64) -> f64 {
        let dof = self.mech.dof();
        let (v, _, c) = influence(self.mech.rigid, &self.basis, y_m);
        match measurement {
            Measurement::Position => v.dot(&self.x.rows(0, dof)),
            Measurement::Velocity => v.dot(&self.x.rows(dof, dof)),
            Measurement::Acceleration => v.dot(&self.q_ddot(u)),
            Measurement::Strain {
                distance_from_neutral_axis_m,
            } => -distance_from_neutral_axis_m * c.dot(&self.x.rows(0, dof)),
        }
    }

    /// Tip position (m, or arc m for a hub).
    pub fn tip_position(&self) -> f64 {
        self.true_output(Measurement::Position, self.robot.link().length_m, 0.0)
    }

    /// Tip acceleration under input `u`.
    pub fn tip_acceleration(&self, u: f64) -> f64 {
        self.true_output(Measurement::Acceleration, self.robot.link().length_m, u)
    }

    /// Position of the rigid (cart or hub) coordinate.
    pub fn drive_position(&self) -> f64 {
        self.x[0]
    }

    fn gaussian(&mut self) -> f64 {
        standard_normal(&mut self.rng)
    }

    fn quantise(&self, v: f64) -> f64 {
        match self.noise.encoder_resolution {
            Some(r) => (v / r).round() * r,
            None => v,
        }
    }

    /// Measures `sensors` (in order) under input `u`, with noise and quantisation.
    pub fn measure(&mut self, sensors: &[SensorSpec], u: f64, out: &mut Vec<f64>) {
        out.clear();
        let band = self.sample_rate_hz / 2.0;
        for s in sensors {
            let clean = self.true_output(s.kind.into(), s.location_m, u);
            let noisy = if self.noise.enabled {
                clean + s.noise_density * band.sqrt() * self.gaussian()
            } else {
                clean
            };
            out.push(match s.kind {
                SensorKind::Position => self.quantise(noisy),
                _ => noisy,
            });
        }
    }

    /// The input as the encoder reports it (quantised).
    pub fn measured_input(&self, u: f64) -> f64 {
        self.quantise(u)
    }
}

/// y = C·z + D·u of `outputs`, with each output's white noise over the Nyquist band when
/// enabled, into `out`.
pub(crate) fn measure_outputs(
    outputs: &OutputModel,
    z: &DVector<f64>,
    u: f64,
    band_hz: f64,
    noise: &SensorNoise,
    rng: &mut ChaCha8Rng,
    out: &mut Vec<f64>,
) {
    out.clear();
    for i in 0..outputs.c.nrows() {
        let clean = (outputs.c.row(i) * z)[0] + outputs.d[(i, 0)] * u;
        out.push(if noise.enabled {
            clean + outputs.noise_density[i] * band_hz.sqrt() * standard_normal(rng)
        } else {
            clean
        });
    }
}

/// One standard normal draw (Box–Muller, one of the pair).
pub(crate) fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::robot::tests::flashman_spec;
    use crate::model::{DiscreteModel, ModalModel};

    fn quiet() -> SensorNoise {
        SensorNoise {
            enabled: false,
            encoder_resolution: None,
            seed: 1,
        }
    }

    #[test]
    fn plant_matches_the_modal_model_it_shares_a_basis_with() {
        // Same robot, same basis: simulating q and simulating η = Φ⁻¹q give the same tip
        // acceleration for the same ZOH input (1e-9 relative).
        let robot = Robot::new(flashman_spec()).unwrap();
        let m = ModalModel::new(&robot).unwrap();
        let d = DiscreteModel::new(&m, 1000.0, m.outputs(robot.sensors())).unwrap();
        let mut plant = Plant::new(&robot, 1000.0, 1, quiet()).unwrap();
        let mut z = DVector::zeros(6);
        let tip = m.output_row(Measurement::Acceleration, 0.42);
        let mut max_err: f64 = 0.0;
        let mut max_val: f64 = 0.0;
        for k in 0..500 {
            let u = if k > 10 { 0.01 } else { 0.0 };
            let a_plant = plant.tip_acceleration(u);
            let a_modal = (&tip.c * &z)[0] + tip.d * u;
            max_err = max_err.max((a_plant - a_modal).abs());
            max_val = max_val.max(a_modal.abs());
            plant.step(u);
            z = &d.ad * &z + &d.bd * u;
        }
        assert!(max_err < 1e-9 * max_val, "{max_err} vs {max_val}");
    }

    #[test]
    fn static_equilibrium_follows_the_belt_and_payload_changes_keep_the_state() {
        let robot = Robot::new(flashman_spec()).unwrap();
        let mut plant = Plant::new(&robot, 1000.0, 4, quiet()).unwrap();
        plant.settle_at(0.2).unwrap();
        assert!((plant.tip_position() - 0.2).abs() < 1e-12);
        assert!((plant.drive_position() - 0.2).abs() < 1e-12);
        plant.step(0.2);
        assert!((plant.tip_position() - 0.2).abs() < 1e-9);
        plant.set_tip_mass(0.5).unwrap();
        assert!((plant.tip_position() - 0.2).abs() < 1e-9);
        assert!(plant.set_tip_mass(-1.0).is_err());
    }

    #[test]
    fn noise_has_the_density_times_root_bandwidth_and_encoders_quantise() {
        let robot = Robot::new(flashman_spec()).unwrap();
        let noise = SensorNoise {
            enabled: true,
            encoder_resolution: Some(1e-5),
            seed: 9,
        };
        let mut plant = Plant::new(&robot, 1000.0, 1, noise).unwrap();
        let sensors = robot.sensors().to_vec();
        let mut out = Vec::new();
        let n = 20_000;
        let mut sum2 = 0.0;
        for _ in 0..n {
            plant.measure(&sensors, 0.0, &mut out);
            sum2 += out[0] * out[0];
        }
        let rms = (sum2 / n as f64).sqrt();
        let expected = sensors[0].noise_density * 500f64.sqrt();
        assert!((rms / expected - 1.0).abs() < 0.03, "{rms} vs {expected}");
        assert!((plant.measured_input(0.123_456_78) - 0.123_46).abs() < 1e-15);
    }
}
