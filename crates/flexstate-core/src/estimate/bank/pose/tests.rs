//! The two-link arm moving through its workspace with a payload pick: the pose-scheduled
//! bank against banks fixed at one pose.

#![cfg(test)]

use nalgebra::RowDVector;

use super::*;
use crate::estimate::bank::{Axis, Selection};
use crate::estimate::fixtures::table11_bank;
use crate::estimate::fixtures::{
    ArmTruth, belt_moves, elbow_grid_rad, moving_arm, scheduled_and_best_fixed, swinging_elbow,
};

fn spec() -> BankSpec {
    BankSpec {
        axes: vec![Axis {
            parameter: Parameter::TipMassKg,
            values: (0..7).map(|k| 0.1 + 0.05 * k as f64).collect(),
        }],
        ..table11_bank(Selection::Switching { hysteresis: 0.05 })
    }
}

/// A scheduled bank racing banks fixed at single poses on the same samples, with each
/// one's summed squared tip error (every state read at the measured pose: the coordinates
/// are the same at every pose, so a fixed bank is judged on its model).
struct Race {
    scheduled: Bank,
    est: crate::estimate::bank::BankEstimate,
    fixed: Vec<Bank>,
    fixed_est: Vec<crate::estimate::bank::BankEstimate>,
    err_scheduled: f64,
    err_fixed: Vec<f64>,
    steps: usize,
}

impl Race {
    fn new(scheduled: Bank, fixed: Vec<Bank>) -> Self {
        Self {
            est: scheduled.new_estimate(),
            fixed_est: fixed.iter().map(Bank::new_estimate).collect(),
            err_fixed: vec![0.0; fixed.len()],
            scheduled,
            fixed,
            err_scheduled: 0.0,
            steps: 0,
        }
    }

    /// One sample at `pose` under `u` with readings `y`; `row` reads the tip from a state,
    /// `tip_true` is the truth's.
    fn step(&mut self, pose: &[f64], u: f64, y: &[f64], row: &RowDVector<f64>, tip_true: f64) {
        self.scheduled.set_pose(pose).unwrap();
        self.scheduled.step(u, y, &mut self.est).unwrap();
        self.err_scheduled += ((row * &self.est.state)[0] - tip_true).powi(2);
        for ((b, e), err) in self
            .fixed
            .iter_mut()
            .zip(self.fixed_est.iter_mut())
            .zip(self.err_fixed.iter_mut())
        {
            b.step(u, y, e).unwrap();
            *err += ((row * &e.state)[0] - tip_true).powi(2);
        }
        self.steps += 1;
    }

    /// The scheduled bank's payload estimate now.
    fn payload_kg(&self) -> f64 {
        self.est.parameters[0]
    }

    /// (scheduled, best fixed, every fixed) tip RMS, m, and the fixed banks' payloads.
    fn result(&self) -> (f64, f64, Vec<f64>, Vec<f64>) {
        let (sched, best, all) =
            scheduled_and_best_fixed(self.err_scheduled, &self.err_fixed, self.steps);
        let payloads = self.fixed_est.iter().map(|e| e.parameters[0]).collect();
        (sched, best, all, payloads)
    }
}

#[test]
fn the_pose_scheduled_bank_finds_the_payload_and_halves_the_best_fixed_banks_tip_error() {
    // Truth: the arm in its pose-independent coordinates with four modes per link, the
    // elbow swinging 0° → 150° → 0° over 10 s while the cart moves 0.1 m every 2 s, a
    // 0.15 kg payload until the pick at 3 s and 0.35 kg after, ADXL325 noise. Banks: seven
    // payloads 0.10–0.40 kg on models with three modes per link; the scheduled one on a
    // 15° grid, blended at the measured angle, against each grid pose's fixed bank. The
    // scheduled bank holds the payload within one candidate step (0.05 kg) before and after
    // the pick, and its tip estimate's RMS error is at most half of the best fixed bank's.
    // Measured: 0.15 and 0.35 kg exactly; 0.38 mm against 1.08 mm (the 15° bank; up to
    // 2.1 mm), while the fixed banks end anywhere from 0.10 to 0.40 kg. The truth is the
    // same family of model with one more mode per link (`model::chain_lpv` checks the
    // family against the FE model).
    let fs = 1000.0;
    let robot = moving_arm();
    let mut truth = ArmTruth::new(3);
    let model = ChainLpv::new(&robot, 3).unwrap();
    let poses = elbow_grid_rad();
    let scheduled =
        Bank::pose_scheduled(&robot, 3, spec(), std::slice::from_ref(&poses), fs, 0.0).unwrap();
    let fixed: Vec<Bank> = poses
        .iter()
        .map(|&p| Bank::pose_scheduled(&robot, 3, spec(), &[vec![p]], fs, 0.0).unwrap())
        .collect();
    let mut race = Race::new(scheduled, fixed);
    let tip = model.length_m();
    let mut before_pick = f64::NAN;
    for k in 0..(10.0 * fs) as usize {
        let t = k as f64 / fs;
        let (pose, u) = (swinging_elbow(t, 10.0), belt_moves(t));
        let payload = if t < 3.0 { 0.15 } else { 0.35 };
        let y = truth.measure(pose, payload, u).to_vec();
        let row = model.position_row(&[pose], tip);
        race.step(&[pose], u, &y, &row, truth.tip_m());
        if k + 1 == (3.0 * fs) as usize {
            before_pick = race.payload_kg();
        }
        truth.step(u);
    }
    let (sched, best, _, fixed_payloads) = race.result();
    let after = race.payload_kg();
    assert!(
        (before_pick - 0.15).abs() <= 0.05 + 1e-9 && (after - 0.35).abs() <= 0.05 + 1e-9,
        "payload {before_pick} before the pick (0.15), {after} after (0.35)"
    );
    assert!(
        sched <= 0.5 * best,
        "tip RMS scheduled {sched:.3e} m, best fixed {best:.3e} m; fixed payloads {fixed_payloads:?}"
    );
}

#[test]
fn scheduled_lqr_over_the_pose_damps_the_moving_arm_within_appendix_as_bounds() {
    // The same run, the belt now driven by the scheduled command u = r − K(ẑ − z_ref) with
    // §6.7's weights (tip acceleration 1, cart position 1e4, input 1e2) and the gains
    // blended at the measured elbow angle: every grid point's closed loop is inside 1 − 2ε,
    // Appendix A's δ is reported, and the forearm tip's vibration (its motion less the
    // cart's rigid share, x·cos θ along its normal) is at most half of open loop's.
    // Measured: 0.61 mm against 2.11 mm RMS; δ = 1.9e3 (in [q, q̇], whose scale is not the
    // modal one's).
    let fs = 1000.0;
    let robot = moving_arm();
    let poses = elbow_grid_rad();
    let mut s = spec();
    s.scheduling = Some(crate::estimate::bank::Scheduling {
        tip_acceleration_weight: 1.0,
        drive_position_weight: 1e4,
        input_weight: 1e2,
        margin: 1e-4,
    });
    let bank = Bank::pose_scheduled(&robot, 3, s, std::slice::from_ref(&poses), fs, 0.0).unwrap();
    let bound = 1.0 - 2.0 * 1e-4;
    assert!(bank.closed_loop_radii().iter().all(|r| *r < bound));
    let delta = bank.closed_loop_variation().unwrap();
    assert!(delta.is_finite() && delta > 0.0);
    let mut deviation = [0.0f64; 2];
    for (run, closed) in [false, true].into_iter().enumerate() {
        let mut truth = ArmTruth::new(3);
        let mut est = bank.new_estimate();
        let mut b = bank.clone();
        for k in 0..(10.0 * fs) as usize {
            let t = k as f64 / fs;
            let (pose, r) = (swinging_elbow(t, 10.0), belt_moves(t));
            let payload = if t < 3.0 { 0.15 } else { 0.35 };
            b.set_pose(&[pose]).unwrap();
            let u = if closed {
                b.command(r, &est.weights).unwrap()
            } else {
                r
            };
            let y = truth.measure(pose, payload, u).to_vec();
            b.step(u, &y, &mut est).unwrap();
            // The forearm tip's vibration: its motion less the cart's rigid share.
            deviation[run] += (truth.tip_m() - truth.cart_m() * pose.cos()).powi(2);
            truth.step(u);
        }
    }
    let (open, closed) = ((deviation[0] / 1e4).sqrt(), (deviation[1] / 1e4).sqrt());
    assert!(
        closed.is_finite() && closed <= 0.5 * open,
        "forearm tip vibration RMS: scheduled LQR {closed:.3e} m, open loop {open:.3e} m; δ = {delta:.3e}"
    );
}

#[test]
fn a_pose_scheduled_bank_refuses_what_it_cannot_schedule_and_steps_without_allocating() {
    let robot = moving_arm();
    let poses = vec![0.0, 0.5];
    let mut s = spec();
    s.engine = Engine::Compact;
    let e =
        Bank::pose_scheduled(&robot, 2, s, std::slice::from_ref(&poses), 1000.0, 0.0).unwrap_err();
    assert!(e.to_string().contains("bank.engine"), "{e}");
    let mut s = spec();
    s.axes[0].parameter = Parameter::BeltStiffnessNM;
    s.axes[0].values = vec![2e5];
    let e =
        Bank::pose_scheduled(&robot, 2, s, std::slice::from_ref(&poses), 1000.0, 0.0).unwrap_err();
    assert!(e.to_string().contains("bank.axes.parameter"), "{e}");
    let e = Bank::pose_scheduled(&robot, 2, spec(), &[vec![0.5, 0.1]], 1000.0, 0.0).unwrap_err();
    assert!(e.to_string().contains("poses"), "{e}");
    // One list of angles per joint: the arm has one.
    let two = [poses.clone(), poses.clone()];
    let e = Bank::pose_scheduled(&robot, 2, spec(), &two, 1000.0, 0.0).unwrap_err();
    assert!(e.to_string().contains("poses (joints)"), "{e}");
    let mut bank =
        Bank::pose_scheduled(&robot, 2, spec(), std::slice::from_ref(&poses), 1000.0, 0.0).unwrap();
    assert!(bank.set_pose(&[f64::NAN]).is_err());
    assert!(bank.set_pose(&[0.1, 0.2]).is_err(), "one angle per joint");
    let mut est = bank.new_estimate();
    let count = allocation_counter::measure(|| {
        for k in 0..100 {
            bank.set_pose(&[0.005 * k as f64]).unwrap();
            bank.step(1e-4 * k as f64, &[0.01, 0.02, 0.03], &mut est)
                .unwrap();
        }
    })
    .count_total;
    assert_eq!(count, 0);
    // A fixed-grid bank has no pose to set.
    let mut plain = Bank::new(
        &crate::estimate::fixtures::robot_with_three_accelerometers(0.25),
        table11_bank(Selection::WeightedAverage),
        1000.0,
        0.0,
    )
    .unwrap();
    assert!(plain.set_pose(&[0.1]).is_err());
}

#[test]
fn a_bank_scheduled_over_two_joints_follows_a_three_link_arm_through_its_workspace() {
    // `presets::three_link_arm`: the elbow swinging 0° → 150° → 0° over 10 s and the wrist
    // −60° → 60° → −60° over 7 s while the cart moves, the pick from 0.15 to 0.35 kg at 3 s.
    // Truth: the arm in its pose-independent coordinates with three modes per link, ADXL325
    // noise on four accelerometers. Banks: seven payloads on models with two modes per link;
    // the scheduled one on the product grid elbow 0°–150° × wrist −60°–60° every 15° (99
    // poses), blended bilinearly at the measured angles, against the bank fixed at each pose
    // of the 30° grid (30). The scheduled bank holds the payload within one candidate step
    // before and after the pick, and its tip error is at most half of the best fixed bank's.
    // Measured: 0.15 and 0.35 kg; 1.03 mm against 3.17 mm (up to 9.8 mm), the fixed banks
    // ending anywhere from 0.10 to 0.40 kg; on a 30° scheduled grid 1.55 mm.
    let fs = 1000.0;
    let robot = ChainRobot::new(crate::model::presets::three_link_arm(0.0, 0.0)).unwrap();
    let noise = crate::sim::SensorNoise {
        enabled: true,
        encoder_resolution: None,
        seed: 7,
    };
    let mut truth = crate::sim::ChainPlant::new(&robot, 3, fs, noise).unwrap();
    let model = ChainLpv::new(&robot, 2).unwrap();
    let grid = vec![
        (0..11)
            .map(|k| (15.0 * k as f64).to_radians())
            .collect::<Vec<_>>(),
        (0..9)
            .map(|k| (-60.0 + 15.0 * k as f64).to_radians())
            .collect(),
    ];
    let scheduled = Bank::pose_scheduled(&robot, 2, spec(), &grid, fs, 0.0).unwrap();
    assert_eq!(scheduled.scheduled_joints_rad(), Some(grid.as_slice()));
    let coarse = vec![
        (0..6)
            .map(|k| (30.0 * k as f64).to_radians())
            .collect::<Vec<_>>(),
        (0..5)
            .map(|k| (-60.0 + 30.0 * k as f64).to_radians())
            .collect(),
    ];
    let fixed: Vec<Bank> = grid_poses(&coarse)
        .iter()
        .map(|p| {
            let at: Vec<Vec<f64>> = p.iter().map(|a| vec![*a]).collect();
            Bank::pose_scheduled(&robot, 2, spec(), &at, fs, 0.0).unwrap()
        })
        .collect();
    let elbow = crate::sim::JointMotion {
        from_rad: 0.0,
        to_rad: 150f64.to_radians(),
        period_s: Some(10.0),
    };
    let wrist = crate::sim::JointMotion {
        from_rad: (-60f64).to_radians(),
        to_rad: 60f64.to_radians(),
        period_s: Some(7.0),
    };
    let mut race = Race::new(scheduled, fixed);
    let tip = model.length_m();
    let (mut before_pick, mut y) = (f64::NAN, Vec::new());
    for k in 0..(10.0 * fs) as usize {
        let t = k as f64 / fs;
        let (pose, u) = ([elbow.at(t), wrist.at(t)], belt_moves(t));
        let payload = if t < 3.0 { 0.15 } else { 0.35 };
        truth.set(&pose, payload).unwrap();
        truth.measure(u, &mut y);
        let row = model.position_row(&pose, tip);
        race.step(&pose, u, &y, &row, truth.tip_position_m());
        if k + 1 == (3.0 * fs) as usize {
            before_pick = race.payload_kg();
        }
        truth.step(u);
    }
    let (sched, best, all, fixed_payloads) = race.result();
    let after = race.payload_kg();
    let worst = all.iter().copied().fold(0.0, f64::max);
    let summary = format!(
        "payload {before_pick} before the pick (0.15), {after} after (0.35); tip RMS scheduled {sched:.3e} m, fixed {best:.3e}…{worst:.3e} m; fixed payloads {fixed_payloads:?}"
    );
    assert!(
        (before_pick - 0.15).abs() <= 0.05 + 1e-9 && (after - 0.35).abs() <= 0.05 + 1e-9,
        "{summary}"
    );
    assert!(sched <= 0.5 * best, "{summary}");
}

#[test]
fn grid_poses_are_row_major_and_neighbours_step_one_joint() {
    let grid = vec![vec![0.0, 1.0, 2.0], vec![10.0, 20.0]];
    let poses = grid_poses(&grid);
    assert_eq!(poses.len(), 6);
    assert_eq!(poses[1], vec![0.0, 20.0]);
    assert_eq!(poses[2], vec![1.0, 10.0]);
    // From (1.0, 10.0): one up the elbow is index 4, one up the wrist index 3.
    let mut up: Vec<usize> = grid_neighbours(&grid, 2).collect();
    up.sort();
    assert_eq!(up, vec![3, 4]);
    assert_eq!(grid_neighbours(&grid, 5).count(), 0);
    assert_eq!(grid_index([3, 2].into_iter(), [2, 1].into_iter()), 5);
}
