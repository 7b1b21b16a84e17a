//! Tests of the pose-independent chain coordinates: against the independent frame FE model
//! at every pose, the pose entering M alone, and the accelerometer identity.

use super::*;
use crate::model::ChainSpec;
use crate::model::chain_fe::chain_on_drive;
use crate::model::modal::generalized_eigen;
use crate::model::presets::{two_link_arm, two_link_arm_on_hub};

fn undamped_hz(m: &MechanicalModel) -> Vec<f64> {
    let (w2, _) = generalized_eigen(&m.mass, &m.stiffness).unwrap();
    w2.iter()
        .map(|x| x.max(0.0).sqrt() / std::f64::consts::TAU)
        .collect()
}

#[test]
fn one_set_of_coordinates_gives_every_poses_frequencies_within_one_percent_of_fe() {
    // Three modes per link, fixed at the file's pose and payload, then M(θ) at each elbow
    // angle against the frame FE model (40 elements per link, real EA): the lowest four
    // within 1 %. Measured: the first three within 4e-5 and the fourth (≈ 190 Hz) within
    // 1.1e-3 at every pose, about as close as each pose's own clamped chain modes
    // (`model::chain_amm`); with the outboard mass lumped without its inertia the first two
    // were 1–2 % off at ±90°.
    // The same on the hub (`presets::two_link_arm_on_hub`). Measured there: within 1.1e-3.
    let drives: [fn(f64) -> ChainSpec; 2] = [two_link_arm, two_link_arm_on_hub];
    for arm in drives {
        let lpv = ChainLpv::new(&ChainRobot::new(arm(0.0)).unwrap(), 3).unwrap();
        assert_eq!(lpv.dof(), 1 + 3 + 1 + 3);
        for deg in [-90.0f64, 0.0, 45.0, 90.0, 135.0, 150.0] {
            let elbow = deg.to_radians();
            let got = undamped_hz(&lpv.mechanical(&[elbow], 0.2).unwrap());
            let fe: Vec<f64> = chain_on_drive(&arm(elbow), BASE_ANGLE_RAD, 4)
                .iter()
                .map(|w| w / std::f64::consts::TAU)
                .collect();
            for (g, f) in got.iter().zip(&fe) {
                assert!((g / f - 1.0).abs() < 1e-2, "{deg}°: {got:?} FE {fe:?}");
            }
        }
    }
}

#[test]
fn the_pose_enters_the_mass_matrix_alone() {
    // K, C and Q do not depend on the pose; M does, smoothly (its change over 1e-4 rad is
    // first order), and is symmetric positive definite.
    let lpv = ChainLpv::new(&two_link(0.3), 3).unwrap();
    let a = lpv.mechanical(&[0.3], 0.2).unwrap();
    let b = lpv.mechanical(&[1.7], 0.2).unwrap();
    assert_eq!(a.stiffness, b.stiffness);
    assert_eq!(a.damping, b.damping);
    assert_eq!(a.input, b.input);
    assert!((&a.mass - &b.mass).amax() > 1e-3);
    let c = lpv.mechanical(&[0.3 + 1e-4], 0.2).unwrap();
    assert!((&a.mass - &c.mass).amax() < 1e-3 * (&a.mass - &b.mass).amax());
    assert!((&a.mass - a.mass.transpose()).amax() < 1e-14 * a.mass.amax());
    assert!(a.mass.clone().cholesky().is_some());
}

#[test]
fn accelerometer_rows_are_the_position_rows_through_a_squared() {
    // C_acc = C_pos·A², D_acc = C_pos·A·B (eq. 143–144's identity), at two poses.
    let lpv = ChainLpv::new(&two_link(0.8), 2).unwrap();
    for elbow in [0.8, 2.0] {
        let m = lpv.linear_model(&[elbow], 0.2).unwrap();
        let n = lpv.dof();
        for (i, s) in [0.0, 0.25, 0.45].iter().enumerate() {
            let r = lpv.point_rows(&[elbow], *s);
            let mut pos = RowDVector::zeros(2 * n);
            pos.columns_mut(0, n)
                .copy_from(&(&r.g[0] * r.normal[0] + &r.g[1] * r.normal[1]));
            let c2 = &pos * &m.a * &m.a;
            let d2 = (&pos * &m.a * &m.b)[0];
            let row = m.outputs.c.row(i);
            assert!((row - &c2).amax() <= 1e-9 * c2.amax(), "{elbow} {s}");
            assert!((m.outputs.d[(i, 0)] - d2).abs() <= 1e-9 * d2.abs().max(1.0));
        }
    }
}

/// The example's arm at `elbow_rad`.
fn two_link(elbow_rad: f64) -> ChainRobot {
    ChainRobot::new(two_link_arm(elbow_rad)).unwrap()
}
