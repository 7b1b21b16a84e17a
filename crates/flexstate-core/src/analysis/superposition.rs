//! What another command would have done to a recorded run, by superposition through the
//! linear model (thesis eq. 114–120 with the tip accelerometer's row, eq. 121–145,
//! discretised by zero-order hold). The plant ran under one command only; had the drive
//! followed commands c′ instead of the positions u it had, the sensor would have read
//!
//! ```text
//! ŷ′[k] = y[k] + Δy[k],   Δz[k+1] = Ad Δz[k] + Bd Δu[k],   Δy[k] = c Δz[k] + d Δu[k],
//! Δu[k] = c′[k − 1] − u[k],   Δu[0] = 0,   Δz[0] = 0
//! ```
//!
//! with y the measured signal and (Ad, Bd, c, d) the model the caller picks for each
//! stretch ([`EffectModel`]); Δz ([`CommandEffect`]) carries over from one model to the
//! next. It assumes an ideal drive (position in, position out) and a plant that is linear
//! about the run, as the bank's own models do. The service's run comparison
//! (`GET /runs/{id}/compare`) applies it per move; issue 35 moved it here from there.
//!
//! What it does not do: pick the models (the caller: the source bank's candidate at each
//! move's end) or read a run.

use nalgebra::{DMatrix, DVector};

use crate::model::{DiscreteModel, ModalModel, ModelError, OutputRow, SensorSpec};

/// The model through which a command difference moves one sensor: (Ad, Bd) of a modal
/// model held at the sample rate, and the sensor's output row (c, d).
#[derive(Debug, Clone)]
pub struct EffectModel {
    ad: DMatrix<f64>,
    bd: DVector<f64>,
    row: OutputRow,
}

impl EffectModel {
    /// `modal` at `sample_rate_hz`, seen through `sensor`; the discretisation's error (a
    /// sample rate outside its range) as it comes.
    pub fn new(
        modal: &ModalModel,
        sensor: &SensorSpec,
        sample_rate_hz: f64,
    ) -> Result<Self, ModelError> {
        let row = modal.sensor_row(sensor);
        let d = DiscreteModel::new(
            modal,
            sample_rate_hz,
            modal.outputs(std::slice::from_ref(sensor)),
        )?;
        Ok(Self {
            bd: d.bd.column(0).into_owned(),
            ad: d.ad,
            row,
        })
    }

    /// Its state count (what a [`CommandEffect`] stepped through it holds).
    pub fn states(&self) -> usize {
        self.ad.nrows()
    }
}

/// Δz of the module doc, stepped through whichever model the stretch has; allocation-free
/// once made.
#[derive(Debug, Clone)]
pub struct CommandEffect {
    z: DVector<f64>,
    next: DVector<f64>,
}

impl CommandEffect {
    /// Δz = 0 for `states` states.
    pub fn new(states: usize) -> Self {
        Self {
            z: DVector::zeros(states),
            next: DVector::zeros(states),
        }
    }

    /// Δy of this sample for input difference `du`, then Δz advanced through `m`.
    pub fn step(&mut self, m: &EffectModel, du: f64) -> f64 {
        let cz: f64 = m.row.c.iter().zip(self.z.iter()).map(|(c, z)| c * z).sum();
        let dy = cz + m.row.d * du;
        self.next.gemv(1.0, &m.ad, &self.z, 0.0);
        self.next.axpy(du, &m.bd, 1.0);
        std::mem::swap(&mut self.z, &mut self.next);
        dy
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::fixtures::robot_with_three_accelerometers;
    use crate::model::{Measurement, SensorKind};
    use crate::sim::{Plant, SensorNoise};

    /// A smooth rest-to-rest move to 0.2 m in `t_move_s`.
    fn command(t_s: f64, t_move_s: f64) -> f64 {
        let x = (t_s / t_move_s).clamp(0.0, 1.0);
        0.2 * x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
    }

    #[test]
    fn superposition_predicts_the_truth_plant_under_another_command() {
        // The truth plant (its own generalised coordinates, integrated by its own hold,
        // not the modal model) driven by a 0.3 s move and by a 0.2 s one: the first run's
        // tip acceleration plus the modal model's response to the command difference is
        // the second run's. Both are linear in the same basis, so they agree to rounding:
        // 1e-9 of the difference's RMS.
        let robot = robot_with_three_accelerometers(0.2);
        let fs = 1000.0;
        let tip = robot
            .sensors()
            .iter()
            .filter(|s| matches!(s.kind, SensorKind::Accelerometer))
            .max_by(|a, b| a.location_m.total_cmp(&b.location_m))
            .unwrap()
            .clone();
        let model = EffectModel::new(&ModalModel::new(&robot).unwrap(), &tip, fs).unwrap();
        let quiet = SensorNoise {
            enabled: false,
            encoder_resolution: None,
            seed: 1,
        };
        let (mut a, mut b) = (
            Plant::new(&robot, fs, 1, quiet).unwrap(),
            Plant::new(&robot, fs, 1, quiet).unwrap(),
        );
        let mut effect = CommandEffect::new(model.states());
        let (mut err, mut diff) = (0.0, 0.0);
        for k in 0..2_000 {
            let t = k as f64 / fs;
            let (u1, u2) = (command(t, 0.3), command(t, 0.2));
            let y1 = a.true_output(Measurement::Acceleration, tip.location_m, u1);
            let y2 = b.true_output(Measurement::Acceleration, tip.location_m, u2);
            let dy = effect.step(&model, u2 - u1);
            err += (y1 + dy - y2).powi(2);
            diff += (y2 - y1).powi(2);
            a.step(u1);
            b.step(u2);
        }
        let rel = (err / diff).sqrt();
        assert!(diff > 1.0, "the two moves shake the tip differently");
        assert!(
            rel < 1e-9,
            "prediction error {rel:.2e} of the difference's RMS"
        );
    }
}
