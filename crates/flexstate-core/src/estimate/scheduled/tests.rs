//! The two-link arm moving through its workspace: an observer scheduled on the measured
//! elbow angle against observers fixed at one pose.

#![cfg(test)]

use super::*;
use crate::estimate::fixtures::{
    ArmTruth, belt_moves, elbow_grid_rad, moving_arm, scheduled_and_best_fixed, swinging_elbow,
};
use crate::model::chain_lpv::ChainLpv;

#[test]
fn an_observer_scheduled_on_the_elbow_halves_the_best_fixed_poses_tip_error() {
    // Truth: the arm in its pose-independent coordinates with four modes per link, its
    // hold recomputed at every sample's elbow angle, accelerometer noise of the ADXL325.
    // Observers (three modes per link, Kalman gains on a 15° grid): the scheduled one,
    // blending the grid at the measured angle, against each grid pose's fixed observer.
    // Over the 8 s run the scheduled tip estimate's RMS error is at most half of the best
    // fixed one's. Measured: 0.065 mm against 1.21 mm for the best fixed pose (30°) and up
    // to 1.73 mm (150°). The truth is the same family of model with one more mode per link,
    // not an independent one (the family is checked against the FE model in
    // `model::chain_lpv`).
    let fs = 1000.0;
    let robot = moving_arm();
    let mut truth = ArmTruth::new(5);
    let model = ChainLpv::new(&robot, 3).unwrap();
    let noise = NoiseModel {
        input_std: 1e-4,
        state_variance: 1e-12,
    };
    let grid_poses = elbow_grid_rad();
    let grid = PoseGrid::new(&model, &grid_poses, 0.2, fs, &noise).unwrap();
    let mut scheduled = ScheduledObserver::new(grid.clone()).unwrap();
    let mut fixed: Vec<LinearObserver> = (0..grid_poses.len())
        .map(|i| {
            let g = grid.model(i);
            LinearObserver::new(&g.model, g.l.clone(), ObserverForm::Current).unwrap()
        })
        .collect();
    let tip = model.length_m();
    let (mut err_sched, mut err_fixed) = (0.0f64, vec![0.0f64; fixed.len()]);
    let steps = (8.0 * fs) as usize;
    for k in 0..steps {
        let t = k as f64 / fs;
        let (pose, u) = (swinging_elbow(t, 8.0), belt_moves(t));
        let y = truth.measure(pose, 0.2, u).to_vec();
        scheduled.step(pose, u, &y).unwrap();
        let tip_true = truth.tip_m();
        let tip_sched = (model.position_row(&[pose], tip) * scheduled.state())[0];
        err_sched += (tip_sched - tip_true).powi(2);
        for (i, o) in fixed.iter_mut().enumerate() {
            o.step(u, &y).unwrap();
            // The same coordinates at every pose: a fixed observer's q is read at the
            // measured pose too, so the gap is its wrong model, not a wrong projection.
            let est = (model.position_row(&[pose], tip) * o.state())[0];
            err_fixed[i] += (est - tip_true).powi(2);
        }
        truth.step(u);
    }
    let (sched, best, all) = scheduled_and_best_fixed(err_sched, &err_fixed, steps);
    assert!(
        sched <= 0.5 * best,
        "tip RMS error: scheduled {sched:.3e} m, best fixed {best:.3e} m (all fixed: {all:?})"
    );
}

#[test]
fn the_blend_is_each_grid_model_at_its_own_pose_and_refuses_a_bad_grid() {
    let robot = moving_arm();
    let model = ChainLpv::new(&robot, 2).unwrap();
    let noise = NoiseModel {
        input_std: 1e-4,
        state_variance: 1e-12,
    };
    let poses = [0.0, 0.5, 1.0];
    let grid = PoseGrid::new(&model, &poses, 0.2, 1000.0, &noise).unwrap();
    let mut out = grid.model(0).clone();
    for (i, &p) in poses.iter().enumerate() {
        grid.blend_into(p, &mut out);
        assert_eq!(&out, grid.model(i));
    }
    // Halfway, every entry is the mean of its neighbours.
    grid.blend_into(0.25, &mut out);
    let (a, b) = (grid.model(0), grid.model(1));
    assert!((&out.model.ad - (&a.model.ad + &b.model.ad) * 0.5).amax() < 1e-15);
    assert!((&out.l - (&a.l + &b.l) * 0.5).amax() < 1e-12 * a.l.amax());
    assert!(PoseGrid::new(&model, &[0.5, 0.5], 0.2, 1000.0, &noise).is_err());
    assert!(PoseGrid::new(&model, &[0.5], 0.2, 1000.0, &noise).is_err());
    assert!(PoseGrid::new(&model, &[0.0, f64::NAN], 0.2, 1000.0, &noise).is_err());
    // A scheduled step allocates nothing; a bad sample is refused.
    let mut obs = ScheduledObserver::new(grid).unwrap();
    let count = allocation_counter::measure(|| {
        for k in 0..100 {
            obs.step(0.01 * k as f64, 1e-4, &[0.01, 0.02, 0.03])
                .unwrap();
        }
    })
    .count_total;
    assert_eq!(count, 0);
    assert!(obs.step(0.3, 0.0, &[0.0, f64::NAN, 0.0]).is_err());
    assert!(obs.step(0.3, 0.0, &[0.0, 0.0]).is_err());
}
