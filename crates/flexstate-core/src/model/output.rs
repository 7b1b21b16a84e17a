//! Measurement models y = C·z + D·u of the modal state (thesis eq. 121, 134, 143–145, 162).
//!
//! With β(y) = [r(y), ψ_1(y), …, ψ_n(y)] (r = 1 for a cart, r = y for a hub):
//! - position of link point y: C = [βΦ, 0], D = 0 (eq. 121); at y = 0 on a gantry that is
//!   the cart (encoder) position;
//! - velocity: C = [0, βΦ], D = 0;
//! - acceleration: C = [−βΦω², −βΦĈ], D = βΦΦᵀQ (eq. 143–144). This equals C_pos·A² and
//!   C_pos·A·B, the row a test checks.
//!   Math note: Appendix B's `C_accel` drops Φ in the damping block (`[1,Basis]*-N_C_r`);
//!   eq. (143) is the consistent form and the one used here;
//! - surface strain at distance v from the neutral axis: C = [−v·β″Φ, 0], D = 0 (eq. 134).
//!
//! Several sensors stack row-wise into one `OutputModel` (eq. 162). Noise is described by
//! the sensor's density; turning it into a covariance is the estimator's job.

use nalgebra::{DMatrix, RowDVector};

use super::modal::ModalModel;
use super::robot::{SensorKind, SensorSpec};

/// What a single output row measures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Measurement {
    /// Absolute position of link point y, m.
    Position,
    /// Velocity of link point y, m/s.
    Velocity,
    /// Acceleration of link point y, m/s².
    Acceleration,
    /// Surface strain at distance v from the neutral axis.
    Strain {
        /// v, m.
        distance_from_neutral_axis_m: f64,
    },
}

impl From<SensorKind> for Measurement {
    fn from(k: SensorKind) -> Self {
        match k {
            SensorKind::Accelerometer => Measurement::Acceleration,
            SensorKind::Position => Measurement::Position,
            SensorKind::Strain {
                distance_from_neutral_axis_m,
            } => Measurement::Strain {
                distance_from_neutral_axis_m,
            },
        }
    }
}

/// One output row: y = c·z + d·u.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputRow {
    /// C row (1 × 2n).
    pub c: RowDVector<f64>,
    /// Feedthrough D.
    pub d: f64,
}

/// Stacked outputs of a sensor group (eq. 162).
#[derive(Debug, Clone, PartialEq)]
pub struct OutputModel {
    /// Sensor ids in row order.
    pub ids: Vec<String>,
    /// C (p × 2n).
    pub c: DMatrix<f64>,
    /// D (p × 1).
    pub d: DMatrix<f64>,
    /// Noise density of each row, in the row's unit per √Hz.
    pub noise_density: Vec<f64>,
}

impl ModalModel {
    /// The output row of `measurement` at link position `y_m` (clamped to [0, L]).
    pub fn output_row(&self, measurement: Measurement, y_m: f64) -> OutputRow {
        let n = self.modes();
        let mut c = RowDVector::zeros(2 * n);
        let mut d = 0.0;
        match measurement {
            Measurement::Position => {
                c.columns_mut(0, n).copy_from(&self.displacement_row(y_m));
            }
            Measurement::Velocity => {
                c.columns_mut(n, n).copy_from(&self.displacement_row(y_m));
            }
            Measurement::Acceleration => {
                let bp = self.displacement_row(y_m);
                let w2 = DMatrix::from_diagonal(self.omega_sq());
                c.columns_mut(0, n).copy_from(&(-(&bp * w2)));
                c.columns_mut(n, n)
                    .copy_from(&(-(&bp * self.modal_damping())));
                d = (&bp * self.modal_input())[0];
            }
            Measurement::Strain {
                distance_from_neutral_axis_m,
            } => {
                let cp = self.curvature_row(y_m);
                c.columns_mut(0, n)
                    .copy_from(&(cp * -distance_from_neutral_axis_m));
            }
        }
        OutputRow { c, d }
    }

    /// The row of one configured sensor.
    pub fn sensor_row(&self, sensor: &SensorSpec) -> OutputRow {
        self.output_row(sensor.kind.into(), sensor.location_m)
    }

    /// Tip position (m) row.
    pub fn tip_position(&self) -> OutputRow {
        self.output_row(Measurement::Position, self.link_length_m())
    }

    /// Tip velocity (m/s) row.
    pub fn tip_velocity(&self) -> OutputRow {
        self.output_row(Measurement::Velocity, self.link_length_m())
    }

    /// Stacks the rows of a sensor group in the given order (eq. 162).
    pub fn outputs(&self, sensors: &[SensorSpec]) -> OutputModel {
        let p = sensors.len();
        let mut c = DMatrix::zeros(p, self.state_dim());
        let mut d = DMatrix::zeros(p, 1);
        for (i, s) in sensors.iter().enumerate() {
            let row = self.sensor_row(s);
            c.set_row(i, &row.c);
            d[(i, 0)] = row.d;
        }
        OutputModel {
            ids: sensors.iter().map(|s| s.id.clone()).collect(),
            c,
            d,
            noise_density: sensors.iter().map(|s| s.noise_density).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::robot::{Robot, tests::flashman_spec};

    #[test]
    fn accelerometer_row_equals_position_row_through_the_dynamics() {
        // C_acc = C_pos·A², D_acc = C_pos·A·B (eq. 143–144); 1e-12 relative.
        let m = ModalModel::new(&Robot::new(flashman_spec()).unwrap()).unwrap();
        for y in [0.0, 0.1, 0.239, 0.4122, 0.42] {
            let pos = m.output_row(Measurement::Position, y);
            let acc = m.output_row(Measurement::Acceleration, y);
            let c2 = &pos.c * m.a() * m.a();
            let d2 = (&pos.c * m.a() * m.b())[0];
            assert!((&acc.c - &c2).norm() <= 1e-12 * c2.norm(), "y = {y}");
            assert!((acc.d - d2).abs() <= 1e-12 * d2.abs().max(1.0), "y = {y}");
            let vel = m.output_row(Measurement::Velocity, y);
            assert!((&vel.c - &pos.c * m.a()).norm() <= 1e-12 * vel.c.norm());
        }
    }

    #[test]
    fn strain_vanishes_at_the_free_tip_and_peaks_at_the_root() {
        let m = ModalModel::new(&Robot::new(flashman_spec()).unwrap()).unwrap();
        let strain = Measurement::Strain {
            distance_from_neutral_axis_m: 0.001585,
        };
        let root = m.output_row(strain, 0.0);
        let tip = m.output_row(strain, 0.42);
        assert!(tip.c.norm() < 1e-9 * root.c.norm());
        assert_eq!(root.d, 0.0);
    }

    #[test]
    fn sensor_groups_stack_in_order() {
        let mut spec = flashman_spec();
        spec.sensors.push(crate::model::SensorSpec {
            id: "cart".into(),
            kind: SensorKind::Position,
            location_m: 0.0,
            noise_density: 1e-6,
            range: None,
        });
        let robot = Robot::new(spec).unwrap();
        let m = ModalModel::new(&robot).unwrap();
        let out = m.outputs(robot.sensors());
        assert_eq!(out.ids, vec!["tip", "cart"]);
        assert_eq!(out.c.row(0), m.sensor_row(&robot.sensors()[0]).c);
        assert_eq!(out.c.row(1), m.output_row(Measurement::Position, 0.0).c);
        assert_eq!(out.d[(1, 0)], 0.0);
    }
}
