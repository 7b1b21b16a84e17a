//! Input–output identification of a plant's vibration modes from one recorded window: the
//! drive-health figures (issue 20 §4) of a move and its settle window.
//!
//! Under feedback (the damping command, or a cell's own PI loop on the cart) the drive keeps
//! moving in a dwell, so a settle window is not a free decay, and an output-only method
//! (ERA, ESPRIT) would read the controller's work as the plant's. This fit uses the drive
//! position as the input. The window must also hold an excitation the loop did not make
//! from the output, the move's setpoint: in a dwell alone the drive's motion is the
//! controller's answer to the vibration, nearly one sinusoid per mode, and any poles near
//! the true ones fit it to the noise (measured: a FLASHMan dwell under the cell's PI loop
//! put the drive mode anywhere in 17–39 Hz; the move and its dwell, within 0.003 %, Hz
//! per Hz). A sampled linear
//! plant with n underdamped mode pairs and the input held between samples (the model of
//! eq. 120 through `model::discrete`) answers, on a window starting at k = 0,
//!
//! ```text
//! y_j(k) = β_j + d_j·u'(k) + Σ_i [ b_ij·v_i(k−1) + b'_ij·v_i(k−2) + c_ij·rᵢᵏcos(kφᵢ) + c'_ij·rᵢᵏsin(kφᵢ) ]
//! v_i(k) = u'(k) + 2rᵢcos φᵢ·v_i(k−1) − rᵢ²·v_i(k−2),   v_i(−1) = v_i(−2) = 0
//! ```
//!
//! with the pole pᵢ = rᵢe^{±iφᵢ} = exp(sᵢT), sᵢ = ωᵢ(−ζᵢ ± i√(1−ζᵢ²)), u' = u − u(0), the
//! transfer D + C(zI − A_d)⁻¹B_d in partial fractions and the free response of the state the
//! window starts in (the last two terms); β_j takes a sensor's offset. For given poles
//! y is linear in everything else, so the fit is separable (variable projection, Golub &
//! Pereyra 1973): the cost of (ωᵢ, ζᵢ) is the residual of each channel's least-squares
//! projection onto the shared columns, weighted by 1/σ_j, minimised by Levenberg–Marquardt
//! in (ln ωᵢ, logit ζᵢ). An output-error fit with white measurement noise stays consistent
//! under feedback, since the command for sample k only reaches the plant at k + 1.
//!
//! The standard errors are the Gauss–Newton ones, s²(JᵀJ)⁻¹ with s² the residual variance
//! per degree of freedom: they hold when the plant is the model and the noise white, and
//! understate the error otherwise (the caller combines windows with a Birge ratio).
//!
//! Not here: which windows to use, which mode is which, and what a frequency says about the
//! belt (`analysis::drive_health`).

use std::f64::consts::TAU;

use nalgebra::{DMatrix, DVector};

use super::AnalysisError;
use crate::linalg::optimize::brent_minimize;

/// A mode's starting point (the model's pole).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModeGuess {
    /// Natural frequency |s|/2π, Hz.
    pub natural_hz: f64,
    /// Damping ratio −Re s/|s|, 0 < ζ < 1.
    pub damping_ratio: f64,
}

/// One window of a recording.
#[derive(Debug, Clone, Copy)]
pub struct FitWindow<'a> {
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// The input held over each sample (drive position), one per sample.
    pub input: &'a [f64],
    /// Each output channel, as long as `input`.
    pub outputs: &'a [Vec<f64>],
    /// Each channel's noise standard deviation, its weight in the fit (same unit).
    pub noise_std: &'a [f64],
}

/// An identified mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModeFit {
    /// Natural frequency |s|/2π, Hz.
    pub natural_hz: f64,
    /// Its standard error, Hz.
    pub natural_hz_se: f64,
    /// Damping ratio.
    pub damping_ratio: f64,
    /// Its standard error.
    pub damping_ratio_se: f64,
}

/// The fit of one window.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowFit {
    /// The modes, in the order of the guesses.
    pub modes: Vec<ModeFit>,
    /// RMS of the weighted residual: about 1 when the noise is as stated and the plant
    /// is the model.
    pub residual_scale: f64,
    /// Levenberg–Marquardt iterations taken.
    pub iterations: usize,
}

/// Fewest samples in a window, per parameter of the fit.
const SAMPLES_PER_PARAMETER: usize = 8;
/// Iteration cap of the Levenberg–Marquardt loop.
const MAX_ITERATIONS: usize = 60;
/// Grid points of the scan of the first mode to refine (`scan`), over ±40 %.
const SCAN_POINTS: usize = 33;

/// Fits the modes of `window` from `guess`. With `scan = Some(i)`, mode i's frequency is
/// first searched over ±40 % of its guess (the others held), so that a mode that moved
/// far from the model (a worn belt) is not caught in a neighbouring minimum.
pub fn fit_modes(
    window: &FitWindow,
    guess: &[ModeGuess],
    scan: Option<usize>,
) -> Result<WindowFit, AnalysisError> {
    let problem = Problem::new(window, guess.len())?;
    for g in guess {
        let frequency_ok = g.natural_hz > 0.0 && g.natural_hz < window.sample_rate_hz / 2.0;
        let damping_ok = g.damping_ratio > 0.0 && g.damping_ratio < 1.0;
        if !(frequency_ok && damping_ok) {
            return Err(AnalysisError::invalid(
                "guess",
                format!(
                    "each mode needs 0 < f < {} Hz (Nyquist) and 0 < ζ < 1, got {} Hz, ζ {}",
                    window.sample_rate_hz / 2.0,
                    g.natural_hz,
                    g.damping_ratio
                ),
            ));
        }
    }
    let mut theta = DVector::from_iterator(
        2 * guess.len(),
        guess.iter().flat_map(|g| {
            [
                (TAU * g.natural_hz).ln(),
                (g.damping_ratio / (1.0 - g.damping_ratio)).ln(),
            ]
        }),
    );
    if let Some(i) = scan.filter(|&i| i < guess.len()) {
        problem.scan(&mut theta, i);
    }
    problem.levenberg_marquardt(theta)
}

/// The separable least-squares problem of one window.
struct Problem<'a> {
    window: &'a FitWindow<'a>,
    modes: usize,
    /// u − u(0).
    input: Vec<f64>,
    /// Weighted outputs, N × channels.
    y: DMatrix<f64>,
    dt_s: f64,
}

impl<'a> Problem<'a> {
    fn new(window: &'a FitWindow<'a>, modes: usize) -> Result<Self, AnalysisError> {
        let n = window.input.len();
        let channels = window.outputs.len();
        let columns = 2 + 4 * modes;
        if modes == 0 || channels == 0 || channels != window.noise_std.len() {
            return Err(AnalysisError::invalid(
                "window",
                "needs at least one mode and one output channel, with a noise figure per channel",
            ));
        }
        let needed = SAMPLES_PER_PARAMETER * (columns + 2 * modes);
        if n < needed {
            return Err(AnalysisError::invalid(
                "window",
                format!("{n} samples, fewer than the {needed} a {modes}-mode fit needs"),
            ));
        }
        if !(window.sample_rate_hz.is_finite() && window.sample_rate_hz > 0.0) {
            return Err(AnalysisError::invalid(
                "sample_rate_hz",
                "must be finite and positive",
            ));
        }
        let mut y = DMatrix::zeros(n, channels);
        for (j, (out, &sigma)) in window.outputs.iter().zip(window.noise_std).enumerate() {
            if out.len() != n || !(sigma.is_finite() && sigma > 0.0) {
                return Err(AnalysisError::invalid(
                    "window",
                    format!(
                        "channel {j}: {} samples for {n} inputs, noise {sigma}",
                        out.len()
                    ),
                ));
            }
            for (k, v) in out.iter().enumerate() {
                y[(k, j)] = v / sigma;
            }
        }
        if !window.input.iter().all(|v| v.is_finite()) || !y.iter().all(|v| v.is_finite()) {
            return Err(AnalysisError::invalid(
                "window",
                "a reading or input is not finite",
            ));
        }
        let u0 = window.input[0];
        Ok(Self {
            window,
            modes,
            input: window.input.iter().map(|u| u - u0).collect(),
            y,
            dt_s: 1.0 / window.sample_rate_hz,
        })
    }

    /// The shared columns for parameters θ = [ln ω₀, logit ζ₀, …], each scaled to unit norm
    /// (the projection does not change; the QR is better conditioned).
    fn columns(&self, theta: &DVector<f64>) -> DMatrix<f64> {
        let n = self.input.len();
        let mut b = DMatrix::zeros(n, 2 + 4 * self.modes);
        let cols = b.as_mut_slice();
        cols[..n].fill(1.0);
        cols[n..2 * n].copy_from_slice(&self.input);
        for (i, block) in cols[2 * n..].chunks_exact_mut(4 * n).enumerate() {
            let omega = theta[2 * i].exp();
            let zeta = logistic(theta[2 * i + 1]);
            let r = (-zeta * omega * self.dt_s).exp();
            let phi = omega * (1.0 - zeta * zeta).sqrt() * self.dt_s;
            let (a1, a2) = (2.0 * r * phi.cos(), r * r);
            let (pr, pi) = (r * phi.cos(), r * phi.sin());
            let (lagged_1, rest) = block.split_at_mut(n);
            let (lagged_2, rest) = rest.split_at_mut(n);
            let (free_re, free_im) = rest.split_at_mut(n);
            let (mut v1, mut v2) = (0.0, 0.0); // v(k−1), v(k−2)
            let (mut re, mut im) = (1.0, 0.0); // pᵏ by repeated multiplication
            for k in 0..n {
                lagged_1[k] = v1;
                lagged_2[k] = v2;
                free_re[k] = re;
                free_im[k] = im;
                let v = self.input[k] + a1 * v1 - a2 * v2;
                v2 = v1;
                v1 = v;
                (re, im) = (re * pr - im * pi, re * pi + im * pr);
            }
        }
        for col in cols.chunks_exact_mut(n) {
            let norm = dot(col, col).sqrt();
            if norm > 0.0 {
                col.iter_mut().for_each(|c| *c /= norm);
            }
        }
        b
    }

    /// The weighted residual of every channel after projection, stacked: the columns
    /// orthonormalised by modified Gram–Schmidt, twice (so they are orthogonal to working
    /// precision, Giraud et al. 2005; a column that depends on the others is dropped), then
    /// each channel stripped of its component along each. A quarter of the work of a
    /// Householder QR with Q formed, for the same projection.
    fn residual(&self, theta: &DVector<f64>) -> DVector<f64> {
        let mut q = self.columns(theta);
        let n = q.nrows();
        let p = q.ncols();
        let cols = q.as_mut_slice();
        for k in 0..p {
            let (done, rest) = cols.split_at_mut(k * n);
            let ck = &mut rest[..n];
            for _ in 0..2 {
                for qj in done.chunks_exact(n) {
                    let d = dot(qj, ck);
                    ck.iter_mut().zip(qj).for_each(|(c, q)| *c -= d * q);
                }
            }
            // The column had unit norm: what is left is its independent part.
            let norm = dot(ck, ck).sqrt();
            let scale = if norm > 1e-10 { 1.0 / norm } else { 0.0 };
            ck.iter_mut().for_each(|c| *c *= scale);
        }
        let mut r = self.y.clone();
        for rj in r.as_mut_slice().chunks_exact_mut(n) {
            for qk in cols.chunks_exact(n) {
                let d = dot(qk, rj);
                rj.iter_mut().zip(qk).for_each(|(c, q)| *c -= d * q);
            }
        }
        DVector::from_column_slice(r.as_slice())
    }

    fn cost(&self, theta: &DVector<f64>) -> f64 {
        self.residual(theta).norm_squared()
    }

    /// Mode i's frequency by a grid over ±40 % and Brent between the grid's neighbours.
    fn scan(&self, theta: &mut DVector<f64>, i: usize) {
        let centre = theta[2 * i];
        let span = 1.4f64.ln();
        let mut at = |x: f64| {
            let mut t = theta.clone();
            t[2 * i] = x;
            self.cost(&t)
        };
        let step = 2.0 * span / (SCAN_POINTS - 1) as f64;
        let best = (0..SCAN_POINTS)
            .map(|k| centre - span + step * k as f64)
            .map(|x| (x, at(x)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(centre, |(x, _)| x);
        let (x, _) = brent_minimize(&mut at, best - step, best + step, 1e-9);
        theta[2 * i] = x;
    }

    /// Levenberg–Marquardt on the projected residual, Jacobian by forward differences.
    fn levenberg_marquardt(&self, mut theta: DVector<f64>) -> Result<WindowFit, AnalysisError> {
        let p = theta.len();
        let mut r = self.residual(&theta);
        let mut cost = r.norm_squared();
        let mut lambda = 1e-3;
        let mut iterations = 0;
        let mut jac = self.jacobian(&theta, &r);
        while iterations < MAX_ITERATIONS {
            iterations += 1;
            let jtj = jac.transpose() * &jac;
            let grad = jac.transpose() * &r;
            let mut accepted = false;
            while lambda < 1e12 {
                let mut lhs = jtj.clone();
                for d in 0..p {
                    lhs[(d, d)] += lambda * jtj[(d, d)].max(1e-12);
                }
                let Some(step) = lhs.cholesky().map(|c| c.solve(&(-&grad))) else {
                    lambda *= 10.0;
                    continue;
                };
                let trial = &theta + &step;
                let r_trial = self.residual(&trial);
                let c_trial = r_trial.norm_squared();
                if c_trial.is_finite() && c_trial < cost {
                    let gain = (cost - c_trial) / cost;
                    theta = trial;
                    r = r_trial;
                    cost = c_trial;
                    lambda = (lambda / 3.0).max(1e-12);
                    accepted = true;
                    if gain < 1e-12 || step.amax() < 1e-10 {
                        let jac = self.jacobian(&theta, &r);
                        return self.finish(theta, &r, &jac, iterations);
                    }
                    break;
                }
                lambda *= 4.0;
            }
            if !accepted {
                break; // no descent left: at the minimum to working precision
            }
            jac = self.jacobian(&theta, &r);
        }
        // `jac` is the Jacobian at `theta` here, whichever way the loop ended.
        self.finish(theta, &r, &jac, iterations)
    }

    fn jacobian(&self, theta: &DVector<f64>, r: &DVector<f64>) -> DMatrix<f64> {
        let mut jac = DMatrix::zeros(r.len(), theta.len());
        for d in 0..theta.len() {
            let h = 1e-6 * theta[d].abs().max(1.0);
            let mut t = theta.clone();
            t[d] += h;
            jac.set_column(d, &((self.residual(&t) - r) / h));
        }
        jac
    }

    fn finish(
        &self,
        theta: DVector<f64>,
        r: &DVector<f64>,
        jac: &DMatrix<f64>,
        iterations: usize,
    ) -> Result<WindowFit, AnalysisError> {
        let m = r.len();
        let linear = (2 + 4 * self.modes) * self.window.outputs.len();
        let dof = m.saturating_sub(linear + theta.len()).max(1);
        let s2 = r.norm_squared() / dof as f64;
        let var = parameter_variances(jac, s2);
        let modes = (0..self.modes)
            .map(|i| {
                let omega = theta[2 * i].exp();
                let zeta = logistic(theta[2 * i + 1]);
                ModeFit {
                    natural_hz: omega / TAU,
                    natural_hz_se: omega / TAU * var[2 * i].sqrt(),
                    damping_ratio: zeta,
                    damping_ratio_se: zeta * (1.0 - zeta) * var[2 * i + 1].sqrt(),
                }
            })
            .collect();
        Ok(WindowFit {
            modes,
            residual_scale: (r.norm_squared() / m as f64).sqrt(),
            iterations,
        })
    }
}

/// The diagonal of s²(JᵀJ)⁻¹ through the SVD of J: a parameter the window does not
/// determine (a mode the window never excited, so J has no direction along it) gets an
/// infinite variance rather than making the whole fit fail.
fn parameter_variances(jac: &DMatrix<f64>, s2: f64) -> Vec<f64> {
    let p = jac.ncols();
    let svd = jac.clone().svd(false, true);
    let Some(vt) = svd.v_t else {
        return vec![f64::INFINITY; p];
    };
    let sv = svd.singular_values;
    let floor = 1e-9 * sv.max();
    (0..p)
        .map(|d| {
            let mut v = 0.0;
            for (i, &sigma) in sv.iter().enumerate() {
                let weight = vt[(i, d)] * vt[(i, d)];
                if sigma > floor {
                    v += weight / (sigma * sigma);
                } else if weight > 1e-12 {
                    return f64::INFINITY;
                }
            }
            s2 * v
        })
        .collect()
}

/// Σ aᵢbᵢ in four interleaved partial sums (so the compiler may keep them in one vector
/// register; the order is fixed, so the result is the same on every run).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; 4];
    let (a4, b4) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = a4
        .remainder()
        .iter()
        .zip(b4.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in a4.zip(b4) {
        for l in 0..4 {
            acc[l] += x[l] * y[l];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

fn logistic(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::robot::tests::flashman_spec;
    use crate::model::{ModalModel, ModeLabel, Robot};

    /// Index of the drive mode.
    fn drive(robot: &Robot) -> usize {
        let m = ModalModel::new(robot).unwrap();
        m.labels()
            .iter()
            .position(|l| *l == ModeLabel::Drive)
            .unwrap()
    }

    /// FLASHMan's modes as the model has them (guesses and truth).
    fn model_modes(robot: &Robot) -> Vec<ModeGuess> {
        ModalModel::new(robot)
            .unwrap()
            .frequencies()
            .iter()
            .map(|f| {
                let zeta = f.damping_ratio.unwrap();
                ModeGuess {
                    natural_hz: f.damped_hz / (1.0 - zeta * zeta).sqrt(),
                    damping_ratio: zeta,
                }
            })
            .collect()
    }

    /// 1.2 s of the truth plant after a step of the drive, then a drive that keeps moving
    /// by a small random walk (as a damping command does); noisy or not.
    pub(crate) fn record(
        robot: &Robot,
        noise: bool,
        seed: u64,
    ) -> (Vec<f64>, Vec<Vec<f64>>, Vec<f64>) {
        let fs = 1000.0;
        let mut plant = crate::estimate::fixtures::plant_at_rest(robot, noise, seed);
        // A 40 ms ramp to 5 mm (excites every mode), then the window.
        for k in 0..40 {
            plant.step(5e-3 * k as f64 / 40.0);
        }
        let sensors = robot.sensors().to_vec();
        let (mut u, mut ys) = (Vec::new(), vec![Vec::new(); sensors.len()]);
        let mut y = Vec::new();
        let mut drive = 5e-3;
        for k in 0..1200u64 {
            drive += 2e-6 * (((k * 7919 + seed) % 13) as f64 - 6.0);
            plant.measure(&sensors, drive, &mut y);
            u.push(drive);
            for (c, v) in ys.iter_mut().zip(&y) {
                c.push(*v);
            }
            plant.step(drive);
        }
        let band: f64 = fs / 2.0;
        let sigma = sensors
            .iter()
            .map(|s| s.noise_density * band.sqrt())
            .collect();
        (u, ys, sigma)
    }

    #[test]
    fn noise_free_window_gives_the_plants_poles() {
        let robot = Robot::new(flashman_spec()).unwrap();
        let truth = model_modes(&robot);
        let (u, ys, sigma) = record(&robot, false, 1);
        // Start 8 % off in frequency and 50 % in damping.
        let guess: Vec<ModeGuess> = truth
            .iter()
            .map(|m| ModeGuess {
                natural_hz: m.natural_hz * 1.08,
                damping_ratio: m.damping_ratio * 1.5,
            })
            .collect();
        let w = FitWindow {
            sample_rate_hz: 1000.0,
            input: &u,
            outputs: &ys,
            noise_std: &sigma,
        };
        let fit = fit_modes(&w, &guess, Some(drive(&robot))).unwrap();
        // The truth plant is the model sampled exactly: its poles to 1e-6 relative.
        for (f, t) in fit.modes.iter().zip(&truth) {
            assert!(
                (f.natural_hz / t.natural_hz - 1.0).abs() < 1e-6,
                "{f:?} vs {t:?}"
            );
            assert!(
                (f.damping_ratio / t.damping_ratio - 1.0).abs() < 1e-5,
                "{f:?} vs {t:?}"
            );
        }
    }

    #[test]
    fn noisy_window_is_within_its_stated_error_and_a_far_drive_mode_is_found() {
        // The belt at 75 % of the model's stiffness: the drive mode 13 % below the guess.
        let mut spec = flashman_spec();
        if let crate::model::DriveSpec::Gantry { belt, .. } = &mut spec.drive {
            *belt = crate::model::BeltSpec::Stiffness {
                stiffness_n_m: 0.75 * belt.stiffness_n_m(),
            };
        }
        let worn = Robot::new(spec).unwrap();
        let truth = model_modes(&worn);
        let guess = model_modes(&Robot::new(flashman_spec()).unwrap());
        let i = drive(&worn);
        let mut misses = 0;
        for seed in 1..=6 {
            let (u, ys, sigma) = record(&worn, true, seed);
            let w = FitWindow {
                sample_rate_hz: 1000.0,
                input: &u,
                outputs: &ys,
                noise_std: &sigma,
            };
            let fit = fit_modes(&w, &guess, Some(i)).unwrap();
            // The noise is as stated: the weighted residual's RMS is 1 within 5 %.
            assert!((fit.residual_scale - 1.0).abs() < 0.05, "{fit:?}");
            let d = fit.modes[i];
            // Within 0.5 % of the truth, and the stated error is honest: beyond 3 σ at
            // most once in six draws.
            assert!(
                (d.natural_hz / truth[i].natural_hz - 1.0).abs() < 5e-3,
                "{d:?} vs {:?}",
                truth[i]
            );
            if (d.natural_hz - truth[i].natural_hz).abs() > 3.0 * d.natural_hz_se {
                misses += 1;
            }
        }
        assert!(misses <= 1, "{misses} of 6 beyond 3 σ");
    }

    #[test]
    fn bad_windows_are_refused() {
        let g = [ModeGuess {
            natural_hz: 10.0,
            damping_ratio: 0.05,
        }];
        let u = vec![0.0; 20];
        let ys = vec![vec![0.0; 20]];
        let w = FitWindow {
            sample_rate_hz: 1000.0,
            input: &u,
            outputs: &ys,
            noise_std: &[1.0],
        };
        assert!(fit_modes(&w, &g, None).is_err(), "too short");
        let u = vec![0.0; 400];
        let mut ys = vec![vec![0.0; 400]];
        ys[0][3] = f64::NAN;
        let w = FitWindow {
            sample_rate_hz: 1000.0,
            input: &u,
            outputs: &ys,
            noise_std: &[1.0],
        };
        assert!(fit_modes(&w, &g, None).is_err(), "not finite");
        let bad = [ModeGuess {
            natural_hz: 600.0,
            damping_ratio: 0.05,
        }];
        let ys = vec![vec![0.0; 400]];
        let w = FitWindow {
            sample_rate_hz: 1000.0,
            input: &u,
            outputs: &ys,
            noise_std: &[1.0],
        };
        let e = fit_modes(&w, &bad, None).unwrap_err().to_string();
        assert!(e.contains("Nyquist"), "{e}");
    }
}
