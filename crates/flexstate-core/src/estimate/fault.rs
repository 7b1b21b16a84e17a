//! Sensor-fault detection over sensor subsets (thesis §6.9): with more sensors than needed,
//! observers that each leave one sensor out tell which sensor is inconsistent with the rest.
//!
//! For each candidate model the monitor runs one Kalman observer on all p sensors and p
//! observers that each leave one sensor out (the "generalised observer scheme"). Each scores
//! its own residuals by the low-passed, noise-normalised energy per sensor used,
//! e = LPF(Σ r_s²/σ_s²)/(sensors used), a few units on a healthy, well-modelled robot. The
//! score of a subset is its best (smallest) over the candidates, so model error — the
//! reason for the bank — is taken out by the candidate nearest the truth. A stuck, dead or
//! biased sensor k corrupts every observer that uses it, so those score high while the ones
//! that leave k out stay consistent. The rule: sensor k is faulty when e_all > ratio,
//! e_k < ratio, e_all > ratio·e_k and every other e_j > √ratio·e_k, held for one time
//! constant. A
//! constant bias is partly absorbed by the observers as a static deflection, so only biases
//! well above the noise are found (tests use 3 m/s² against 0.05 m/s² of noise per sample).
//! A detected sensor is latched (reported until [`FaultMonitor::clear`]).
//!
//! Cost: (p + 1) scalar observers per candidate and sample, on top of the bank.
//!
//! Not here: faults in the input channel, two simultaneous sensor faults, or recovery of a
//! sensor once it is excluded (a caller clears the latch when the sensor is repaired).

use nalgebra::{DMatrix, DVector};

use super::design::{KalmanDesign, NoiseModel};
use super::observer::{LinearObserver, ObserverError, ObserverForm, check_sample};
use crate::model::{DiscreteModel, ModalModel, ModelError, SensorSpec};

/// Detection settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultDetection {
    /// How many times more inconsistent (than the noise floor, and than the observer that
    /// leaves the sensor out) the all-sensor observer must be; the other leave-one-out
    /// observers must be √ratio times worse (> 1; e.g. 10).
    pub ratio: f64,
    /// Low-pass time constant of the residual energies, s (e.g. 0.2).
    pub time_constant_s: f64,
    /// State noise variance of the monitor's Kalman designs (e.g. 1e-8): more than a bank's
    /// high-gain filter, so the monitor tracks small model error instead of flagging it.
    pub state_variance: f64,
}

impl FaultDetection {
    /// Checks the settings for `sensors` sensors.
    pub fn check(&self, sensors: usize) -> Result<(), ModelError> {
        if sensors < 3 {
            return Err(ModelError::inconsistent(
                "fault_detection",
                format!(
                    "{sensors} sensors: telling a faulty sensor from the rest needs at least 3"
                ),
            ));
        }
        if !(self.ratio.is_finite() && self.ratio > 1.0) {
            return Err(ModelError::inconsistent(
                "fault_detection.ratio",
                "must be > 1",
            ));
        }
        if !(self.state_variance.is_finite() && self.state_variance >= 0.0) {
            return Err(ModelError::inconsistent(
                "fault_detection.state_variance",
                "must be ≥ 0",
            ));
        }
        if !(self.time_constant_s.is_finite() && self.time_constant_s > 0.0) {
            return Err(ModelError::inconsistent(
                "fault_detection.time_constant_s",
                "must be positive",
            ));
        }
        Ok(())
    }
}

/// One observer and the sensors it reads.
#[derive(Debug, Clone)]
struct SubsetObserver {
    observer: LinearObserver,
    sensors: Vec<usize>,
    energy: f64,
}

impl SubsetObserver {
    /// Steps on u(k) and the readings of this subset's sensors (gathered into `ybuf`),
    /// and low-passes its noise-normalised residual energy (rate `alpha`).
    fn measure(
        &mut self,
        u: f64,
        y: &[f64],
        ybuf: &mut Vec<f64>,
        inv_var: &[f64],
        alpha: f64,
    ) -> Result<(), ObserverError> {
        ybuf.clear();
        ybuf.extend(self.sensors.iter().map(|&k| y[k]));
        self.observer.step(u, ybuf)?;
        let e: f64 = self
            .observer
            .residual()
            .iter()
            .zip(&self.sensors)
            .map(|(r, &k)| r * r * inv_var[k])
            .sum();
        self.energy += alpha * (e - self.energy);
        Ok(())
    }
}

/// One candidate's all-sensor and leave-one-out observers.
#[derive(Debug, Clone)]
pub struct SubsetObservers {
    /// `[0]` reads every sensor; `[1 + k]` leaves sensor k out.
    subsets: Vec<SubsetObserver>,
}

impl SubsetObservers {
    /// Designs the p + 1 Kalman observers of one model (`modal`, sampled as `dm`; `noise`
    /// as the bank's high-gain design), starting at rest at input `u0`.
    pub fn new(
        modal: &ModalModel,
        dm: &DiscreteModel,
        sensors: &[SensorSpec],
        noise: &NoiseModel,
        u0: f64,
    ) -> Result<Self, ModelError> {
        let p = sensors.len();
        let z0 = modal.equilibrium(u0);
        let mut subsets = Vec::with_capacity(p + 1);
        for left_out in std::iter::once(None).chain((0..p).map(Some)) {
            let used: Vec<usize> = (0..p).filter(|s| Some(*s) != left_out).collect();
            let specs: Vec<SensorSpec> = used.iter().map(|&s| sensors[s].clone()).collect();
            let dm = dm.with_outputs(modal.outputs(&specs));
            let gain = KalmanDesign {
                noise: noise.clone(),
            }
            .gains(&dm)
            .map_err(|e| ModelError::inconsistent("fault_detection", e.to_string()))?
            .current;
            let mut observer = LinearObserver::new(&dm, gain, ObserverForm::Current)
                .map_err(|e| ModelError::inconsistent("fault_detection", e.to_string()))?;
            observer
                .reset(&z0, u0)
                .map_err(|e| ModelError::inconsistent("fault_detection", e.to_string()))?;
            subsets.push(SubsetObserver {
                observer,
                sensors: used,
                energy: 0.0,
            });
        }
        Ok(Self { subsets })
    }

    /// The estimate of the observer that leaves `sensor` out (it never read that sensor).
    pub fn state_without(&self, sensor: usize) -> &DVector<f64> {
        self.subsets[sensor + 1].observer.state()
    }

    /// The gain of the observer that leaves `sensor` out, widened to all p sensors with a
    /// zero column for `sensor` (what a bank observer switches to when it is excluded).
    pub fn gain_without(&self, sensor: usize) -> DMatrix<f64> {
        let s = &self.subsets[sensor + 1];
        widen_gain(s.observer.gain(), &s.sensors, self.subsets[0].sensors.len())
    }
}

/// Widens a gain designed on the sensors `used` (columns in that order) to all `p` sensors,
/// with zero columns for the others: the observer then ignores them.
pub fn widen_gain(l: &DMatrix<f64>, used: &[usize], p: usize) -> DMatrix<f64> {
    let mut wide = DMatrix::zeros(l.nrows(), p);
    for (c, &k) in used.iter().enumerate() {
        wide.set_column(k, &l.column(c));
    }
    wide
}

/// The monitor over every candidate's subset observers.
#[derive(Debug, Clone)]
pub struct FaultMonitor {
    candidates: Vec<SubsetObservers>,
    inv_var: Vec<f64>,
    alpha: f64,
    ratio: f64,
    ybuf: Vec<f64>,
    /// Per subset, the smallest per-sensor energy over the candidates.
    best: Vec<f64>,
    excluded: Option<usize>,
    /// Candidate sensor and for how many consecutive samples the rule has held.
    pending: Option<(usize, usize)>,
    confirm_samples: usize,
}

impl FaultMonitor {
    /// The monitor over `candidates` (built by [`SubsetObservers::new`] on the same
    /// `sensors`, at least three).
    pub fn new(
        candidates: Vec<SubsetObservers>,
        sensors: &[SensorSpec],
        settings: FaultDetection,
        sample_rate_hz: f64,
    ) -> Result<Self, ModelError> {
        let p = sensors.len();
        settings.check(p)?;
        if candidates.is_empty() || candidates.iter().any(|c| c.subsets.len() != p + 1) {
            return Err(ModelError::inconsistent(
                "fault_detection",
                "every candidate needs its p + 1 subset observers",
            ));
        }
        Ok(Self {
            candidates,
            inv_var: sensors
                .iter()
                .map(|s| 2.0 / (s.noise_density * s.noise_density * sample_rate_hz))
                .collect(),
            alpha: 1.0 - (-1.0 / (settings.time_constant_s * sample_rate_hz)).exp(),
            ratio: settings.ratio,
            ybuf: Vec::with_capacity(p),
            best: vec![0.0; p + 1],
            excluded: None,
            pending: None,
            confirm_samples: (settings.time_constant_s * sample_rate_hz).ceil() as usize,
        })
    }

    /// The latched faulty sensor, if any.
    pub fn excluded(&self) -> Option<usize> {
        self.excluded
    }

    /// Candidate `i`'s subset observers.
    pub fn candidate(&self, i: usize) -> &SubsetObservers {
        &self.candidates[i]
    }

    /// Forgets the latch (the sensor was repaired); energies restart from zero.
    pub fn clear(&mut self) {
        self.excluded = None;
        self.pending = None;
        for c in &mut self.candidates {
            for s in &mut c.subsets {
                s.energy = 0.0;
            }
        }
    }

    /// Per-sensor normalised residual energy of each subset (`[0]` all sensors, `[1 + k]`
    /// without sensor k), the best over the candidates, as of the last step.
    pub fn energies(&self) -> &[f64] {
        &self.best
    }

    /// A sample whose readings flagged in `unusable` cannot be used (non-finite, saturated):
    /// every subset observer that reads none of them steps on the others, the rest advance
    /// without a measurement ([`LinearObserver::coast`]); energies of coasted subsets are
    /// held, and no fault is judged on this sample. Allocation-free.
    pub fn step_without(
        &mut self,
        u: f64,
        y: &[f64],
        unusable: &[bool],
    ) -> Result<(), ObserverError> {
        for c in &mut self.candidates {
            for s in c.subsets.iter_mut() {
                if s.sensors.iter().any(|&k| unusable[k]) {
                    s.observer.coast(u);
                    continue;
                }
                s.measure(u, y, &mut self.ybuf, &self.inv_var, self.alpha)?;
            }
        }
        Ok(())
    }

    /// Steps every observer on u(k), y(k) (all sensors, in order); returns the sensor found
    /// faulty at this sample, if any (once; then it stays in [`FaultMonitor::excluded`]).
    /// Allocation-free.
    pub fn step(&mut self, u: f64, y: &[f64]) -> Result<Option<usize>, ObserverError> {
        check_sample(u, y, self.inv_var.len())?;
        self.best.fill(f64::INFINITY);
        for c in &mut self.candidates {
            for (j, s) in c.subsets.iter_mut().enumerate() {
                s.measure(u, y, &mut self.ybuf, &self.inv_var, self.alpha)?;
                self.best[j] = self.best[j].min(s.energy / s.sensors.len() as f64);
            }
        }
        if self.excluded.is_some() {
            return Ok(None);
        }
        let all = self.best[0];
        let loo = &self.best[1..];
        let (k, best) = loo
            .iter()
            .copied()
            .enumerate()
            .fold((0, f64::INFINITY), |b, c| if c.1 < b.1 { c } else { b });
        let others_worse = loo
            .iter()
            .enumerate()
            .all(|(j, e)| j == k || *e > self.ratio.sqrt() * best);
        // The subset without k must itself be consistent (near the noise floor): when no
        // subset is, model error dominates and no sensor can be blamed.
        if !(all > self.ratio && best < self.ratio && all > self.ratio * best && others_worse) {
            self.pending = None;
            return Ok(None);
        }
        // The rule must hold for one time constant on the same sensor (transients at the
        // start of a move can satisfy it for a few samples).
        let count = match self.pending {
            Some((j, c)) if j == k => c + 1,
            _ => 1,
        };
        self.pending = Some((k, count));
        if count >= self.confirm_samples {
            self.excluded = Some(k);
            return Ok(Some(k));
        }
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Cycle, Leg};
    use crate::estimate::fixtures::{plant_at_rest, robot_with_three_accelerometers as robot};

    /// Runs two moves; `fault(k, y)` corrupts the measurements from sample 1500 on.
    fn run(
        truth_payload: f64,
        model_payloads: &[f64],
        fault: impl Fn(usize, &mut [f64]),
    ) -> (Option<usize>, Option<usize>) {
        let truth = robot(truth_payload);
        let mut plant = plant_at_rest(&truth, true, 5);
        let settings = FaultDetection {
            ratio: 10.0,
            time_constant_s: 0.2,
            state_variance: 1e-8,
        };
        let noise = NoiseModel {
            input_std: 1e-4,
            state_variance: settings.state_variance,
        };
        let candidates: Vec<SubsetObservers> = model_payloads
            .iter()
            .map(|&m| {
                let r = robot(m);
                let modal = ModalModel::new(&r).unwrap();
                let dm = DiscreteModel::new(&modal, 1000.0, modal.outputs(r.sensors())).unwrap();
                SubsetObservers::new(&modal, &dm, r.sensors(), &noise, 0.0).unwrap()
            })
            .collect();
        let mut monitor = FaultMonitor::new(candidates, truth.sensors(), settings, 1000.0).unwrap();
        let legs = [
            Leg {
                target: 0.2,
                dwell_s: 1.0,
            },
            Leg {
                target: 0.0,
                dwell_s: 1.0,
            },
        ];
        let cycle = Cycle::new(0.0, &legs, 2.0, 30.0).unwrap();
        let sensors = truth.sensors().to_vec();
        let (mut y, mut first) = (Vec::new(), None);
        for k in 0..(cycle.duration_s() * 1000.0) as usize {
            let u = cycle.at(k as f64 / 1000.0).0;
            plant.measure(&sensors, u, &mut y);
            if k >= 1500 {
                fault(k, &mut y);
            }
            if let Some(s) = monitor.step(u, &y).unwrap() {
                first.get_or_insert(s);
            }
            plant.step(u);
        }
        (first, monitor.excluded())
    }

    #[test]
    fn stuck_dead_and_biased_accelerometers_are_found() {
        // Sensor order: cart, 0.239 m, tip. Faults start during the return move.
        for (sensor, kind) in [(0, "biased"), (2, "dead"), (1, "stuck"), (2, "biased")] {
            let (first, latched) = run(0.25, &[0.25], |_, y| match kind {
                "dead" => y[sensor] = 0.0,
                "stuck" => y[sensor] = 3.0,
                _ => y[sensor] += 3.0,
            });
            assert_eq!(first, Some(sensor), "{kind} sensor {sensor}");
            assert_eq!(latched, Some(sensor));
        }
        // A dead accelerometer on a robot whose payload sits on or near a candidate (grid
        // 50 g apart): found while a candidate is within about 3 g of the truth. Farther
        // off, the nearest candidate's model error keeps every subset above the noise floor
        // and nothing is blamed (never the wrong sensor).
        let grid = [0.2, 0.25, 0.3, 0.35];
        for (sensor, truth) in [(2, 0.3), (1, 0.25), (0, 0.35), (0, 0.347)] {
            let (first, _) = run(truth, &grid, |_, y| y[sensor] = 0.0);
            assert_eq!(
                first,
                Some(sensor),
                "dead sensor {sensor}, truth {truth} kg"
            );
        }
        for (sensor, truth) in [(2, 0.294), (2, 0.275), (1, 0.206), (0, 0.325)] {
            let (first, _) = run(truth, &grid, |_, y| y[sensor] = 0.0);
            assert!(
                first.is_none_or(|s| s == sensor),
                "dead sensor {sensor}, truth {truth} kg: blamed {first:?}"
            );
        }
    }

    #[test]
    fn model_error_alone_is_not_a_sensor_fault() {
        let grid = [0.2, 0.25, 0.3, 0.35];
        for (truth, models) in [
            (0.25, &[0.25][..]),
            (0.35, &[0.2][..]),
            (0.15, &[0.3][..]),
            (0.288, &grid[..]),
            (0.4, &grid[..]),
        ] {
            let (first, _) = run(truth, models, |_, _| {});
            assert_eq!(first, None, "truth {truth} kg, models {models:?}");
        }
    }

    #[test]
    fn needs_three_sensors_and_sane_settings() {
        let noise = NoiseModel {
            input_std: 1e-4,
            state_variance: 1e-12,
        };
        let ok = FaultDetection {
            ratio: 10.0,
            time_constant_s: 0.2,
            state_variance: 1e-8,
        };
        let r = robot(0.25);
        let modal = ModalModel::new(&r).unwrap();
        let dm = DiscreteModel::new(&modal, 1000.0, modal.outputs(r.sensors())).unwrap();
        let subsets = SubsetObservers::new(&modal, &dm, r.sensors(), &noise, 0.0).unwrap();
        assert!(FaultMonitor::new(vec![subsets.clone()], &r.sensors()[..2], ok, 1000.0).is_err());
        assert!(FaultMonitor::new(vec![], r.sensors(), ok, 1000.0).is_err());
        for bad in [
            FaultDetection { ratio: 1.0, ..ok },
            FaultDetection {
                time_constant_s: f64::NAN,
                ..ok
            },
        ] {
            assert!(FaultMonitor::new(vec![subsets.clone()], r.sensors(), bad, 1000.0).is_err());
        }
        // The widened gain has a zero column for the sensor left out.
        let l = subsets.gain_without(1);
        assert_eq!(l.shape(), (6, 3));
        assert!(l.column(1).iter().all(|x| *x == 0.0));
        assert!(l.column(0).iter().any(|x| *x != 0.0));
    }
}
