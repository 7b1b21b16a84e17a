//! Fixtures shared by the tests of the bank, the fault monitor and the moving grid: the
//! Table 12 robot with three accelerometers, a plant at rest, the Table 11 bank, and the
//! §6.4.1 run (true payload 0.281 kg, open-loop trapezoidal moves).

#![cfg(test)]

use crate::control::{Cycle, Leg};
use crate::estimate::bank::{
    Axis, Bank, BankEstimate, BankSpec, Engine, Parameter, Scoring, Selection, StateDifference,
};
use crate::estimate::design::NoiseModel;
use crate::model::Robot;
use crate::model::presets::{self, flashman_table10};
use crate::sim::{Plant, SensorNoise};

/// Table 10's gantry with the Table 12 accelerometers (cart, 0.239 m, tip) carrying
/// `payload` kg.
pub(crate) fn robot_with_three_accelerometers(payload: f64) -> Robot {
    let mut s = presets::with_accelerometers(flashman_table10(), &presets::TABLE12_ACCELEROMETERS);
    s.tip.mass_kg = payload;
    Robot::new(s).unwrap()
}

/// `truth` sampled at 1 kHz, at rest at 0 m, with sensor noise (seeded) if `noise`.
pub(crate) fn plant_at_rest(truth: &Robot, noise: bool, seed: u64) -> Plant {
    let mut plant = Plant::new(
        truth,
        1000.0,
        1,
        SensorNoise {
            enabled: noise,
            encoder_resolution: None,
            seed,
        },
    )
    .unwrap();
    plant.settle_at(0.0).unwrap();
    plant
}

/// Two open-loop round trips 0 → 0.2 → 0 m (2 m/s, 30 m/s²), 1.5 s dwells: 6.7 s.
pub(crate) fn round_trips() -> Cycle {
    let there = Leg {
        target: 0.2,
        dwell_s: 1.5,
    };
    let back = Leg {
        target: 0.0,
        dwell_s: 1.5,
    };
    Cycle::new(0.0, &[there, back, there, back], 2.0, 30.0).unwrap()
}

/// The Table 11 bank: 0.200–0.300 kg in five candidates, output-residual scoring.
pub(crate) fn table11_bank(selection: Selection) -> BankSpec {
    BankSpec {
        axes: vec![Axis {
            parameter: Parameter::TipMassKg,
            values: vec![0.200, 0.225, 0.250, 0.275, 0.300],
        }],
        high_gain: NoiseModel {
            input_std: 1e-4,
            state_variance: 1e-12,
        },
        low_gain_noise_factor: 1e4,
        weight_time_constant_s: 1.0,
        weight_sharpness: 10.0,
        selection,
        excitation_threshold: 0.05,
        scheduling: None,
        scoring: Scoring::OutputResidual,
        engine: Engine::Vectorised,
        fault_detection: None,
        moving_dwell_s: None,
    }
}

/// §6.4.1: true 0.281 kg, candidates of Table 11, accelerometers at the cart, 0.239 m and
/// the tip, open-loop trapezoidal moves. Returns the last estimate.
pub(crate) fn run_641(selection: Selection, noise: bool) -> BankEstimate {
    run_641_with(table11_bank(selection), noise)
}

pub(crate) fn run_641_with(spec: BankSpec, noise: bool) -> BankEstimate {
    run_641_truth(spec, 0.281, noise)
}

pub(crate) fn run_641_truth(spec: BankSpec, truth_kg: f64, noise: bool) -> BankEstimate {
    let truth = robot_with_three_accelerometers(truth_kg);
    let model = robot_with_three_accelerometers(0.25);
    let mut plant = plant_at_rest(&truth, noise, 2);
    let mut bank = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
    let cycle = moves_641(&[0.2, 0.0]);
    step_through(
        &mut bank,
        &mut plant,
        &truth,
        &cycle,
        |_, _| {},
        |_, _, _| {},
    )
}

/// The §6.4.1 moves (2 m/s, 30 m/s²) from 0 m to each target in turn, 2 s dwells.
pub(crate) fn moves_641(targets: &[f64]) -> Cycle {
    let legs: Vec<Leg> = targets
        .iter()
        .map(|&target| Leg {
            target,
            dwell_s: 2.0,
        })
        .collect();
    Cycle::new(0.0, &legs, 2.0, 30.0).unwrap()
}

/// Steps `bank` through `cycle` open loop on `plant` (of `truth`, whose sensors it reads)
/// at 1 kHz: `corrupt(k, y)` may change
/// sample k's measurements before the bank reads them (a non-finite reading is stepped
/// without, [`Bank::step_without`]), `observe(k, estimate, plant)` sees each estimate.
/// Returns the last estimate.
pub(crate) fn step_through(
    bank: &mut Bank,
    plant: &mut Plant,
    truth: &Robot,
    cycle: &Cycle,
    mut corrupt: impl FnMut(usize, &mut [f64]),
    mut observe: impl FnMut(usize, &BankEstimate, &Plant),
) -> BankEstimate {
    let sensors = truth.sensors();
    let (mut y, mut est) = (Vec::new(), bank.new_estimate());
    let mut unusable = vec![false; sensors.len()];
    for k in 0..(cycle.duration_s() * 1000.0) as usize {
        let u = cycle.at(k as f64 / 1000.0).0;
        plant.measure(sensors, u, &mut y);
        corrupt(k, &mut y);
        for (b, v) in unusable.iter_mut().zip(&y) {
            *b = !v.is_finite();
        }
        bank.step_without(u, &y, &unusable, &mut est).unwrap();
        observe(k, &est, plant);
        plant.step(u);
    }
    est
}

pub(crate) fn state_difference(selection: Selection, sharpness: f64) -> BankSpec {
    let mut spec = table11_bank(selection);
    spec.scoring = Scoring::StateDifference(StateDifference {
        sensors: [0, 2],
        mode_weights: vec![],
        exponent: 1.0,
    });
    spec.weight_sharpness = sharpness;
    spec
}

/// Drives a bank with a seeded excitation through a plant with another payload and
/// returns every estimate.
pub(crate) fn drive(bank: &mut Bank, truth: &Robot, steps: usize) -> Vec<BankEstimate> {
    let mut plant = plant_at_rest(truth, true, 9);
    let sensors = truth.sensors().to_vec();
    let (mut y, mut est, mut all) = (Vec::new(), bank.new_estimate(), Vec::new());
    for k in 0..steps {
        let t = k as f64 / 1000.0;
        let u = 0.05 * (1.0 - (-3.0 * t).exp()) * (7.0 * t).sin();
        plant.measure(&sensors, u, &mut y);
        bank.step(u, &y, &mut est).unwrap();
        plant.step(u);
        all.push(est.clone());
    }
    all
}

pub(crate) fn relative_gap(a: &[f64], b: &[f64]) -> f64 {
    let scale = a.iter().chain(b).fold(0.0f64, |m, x| m.max(x.abs()));
    let gap = a
        .iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    if scale == 0.0 { gap } else { gap / scale }
}

/// The moving two-link arm of the pose-scheduling tests: `examples/chain/two-link.toml`'s
/// arm (its model at the straight pose) ...
pub(crate) fn moving_arm() -> crate::model::ChainRobot {
    crate::model::ChainRobot::new(crate::model::presets::two_link_arm(0.0)).unwrap()
}

/// ... the elbow grid the scheduled models are designed on: 0° to 150° every 15° ...
pub(crate) fn elbow_grid_rad() -> Vec<f64> {
    (0..=10).map(|k| (15.0 * k as f64).to_radians()).collect()
}

/// ... and the RMS of the scheduled estimate's summed squared tip error over `steps`
/// samples against the best of the fixed ones' (scheduled, best fixed, every fixed) ...
pub(crate) fn scheduled_and_best_fixed(
    err_scheduled: f64,
    err_fixed: &[f64],
    steps: usize,
) -> (f64, f64, Vec<f64>) {
    let rms = |e: f64| (e / steps as f64).sqrt();
    let fixed: Vec<f64> = err_fixed.iter().copied().map(rms).collect();
    let best = fixed.iter().copied().fold(f64::INFINITY, f64::min);
    (rms(err_scheduled), best, fixed)
}

/// ... its elbow swinging 0° → 150° → 0° over `period_s` (a cosine profile) ...
pub(crate) fn swinging_elbow(t: f64, period_s: f64) -> f64 {
    crate::sim::JointMotion {
        from_rad: 0.0,
        to_rad: 150f64.to_radians(),
        period_s: Some(period_s),
    }
    .at(t)
}

/// ... while the belt moves the cart between 0 and 0.1 m every 2 s (a 1 − cos ramp over
/// 0.5 s, then a 1.5 s dwell).
pub(crate) fn belt_moves(t: f64) -> f64 {
    let k = (t / 2.0).floor();
    let s = (t - 2.0 * k).min(0.5) / 0.5;
    let from = if k as i64 % 2 == 0 { 0.0 } else { 0.1 };
    from + (0.1 - 2.0 * from) * 0.5 * (1.0 - (std::f64::consts::PI * s).cos())
}

/// ... and the truth they run against: the moving arm simulated with four modes per link
/// (`sim::ChainPlant`), ADXL325 noise on its three accelerometers, sampled at 1 kHz.
pub(crate) struct ArmTruth {
    plant: crate::sim::ChainPlant,
    y: Vec<f64>,
}

impl ArmTruth {
    /// At rest, its noise seeded with `seed`.
    pub(crate) fn new(seed: u64) -> Self {
        let noise = crate::sim::SensorNoise {
            enabled: true,
            encoder_resolution: None,
            seed,
        };
        Self {
            plant: crate::sim::ChainPlant::new(&moving_arm(), 4, 1000.0, noise).unwrap(),
            y: Vec::with_capacity(3),
        }
    }

    /// The accelerometers' readings at `pose_rad` with `payload_kg` under input `u`.
    pub(crate) fn measure(&mut self, pose_rad: f64, payload_kg: f64, u: f64) -> &[f64] {
        self.plant.set(&[pose_rad], payload_kg).unwrap();
        self.plant.measure(u, &mut self.y);
        &self.y
    }

    /// The forearm tip's displacement along its normal at the pose measured last, m.
    pub(crate) fn tip_m(&self) -> f64 {
        self.plant.tip_position_m()
    }

    /// The cart's position, m.
    pub(crate) fn cart_m(&self) -> f64 {
        self.plant.drive_position_m()
    }

    /// One sample under `u` at the pose measured last.
    pub(crate) fn step(&mut self, u: f64) {
        self.plant.step(u);
    }
}
