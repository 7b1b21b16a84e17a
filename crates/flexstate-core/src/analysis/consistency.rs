//! Filter consistency from a recorded run: the statistics a tuning report judges a Kalman
//! filter's noise settings by (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications
//! to Tracking and Navigation*, §5.4; the thesis tunes its filters by hand and states no
//! test). For each output channel of a filter with innovation ν and predicted innovation
//! variance S (S = C·P·Cᵀ + R, eq. 236–239's steady state):
//!
//! - the normalised innovation squared ε = ν²/S: for a consistent filter ε is χ²(1), so
//!   the mean over N samples lies within χ²_N(α/2)/N … χ²_N(1 − α/2)/N with confidence 1 − α
//!   (`NisBounds`), and so does the mean over each window of W samples;
//! - whiteness: the normalised innovation's sample autocorrelation ρ(ℓ) for lags ℓ ≥ 1
//!   lies within ±z_{1−α/2}/√N for a white sequence; the share of lags outside is reported;
//! - the measurement noise seen where the plant is still, from fourth differences: for
//!   white noise of variance σ², `Δ⁴y = y[k] − 4y[k−1] + 6y[k−2] − 4y[k−3] + y[k−4]` has
//!   variance 70σ², while a vibration of frequency f has its power scaled by
//!   (2 sin(πf/fs))⁸: 2e-5 at fs/50, 0.02 at fs/10 (second differences leave 0.15 of a
//!   beam mode at fs/10 against 6σ², which doubled the noise measured on FLASHMan's mid
//!   accelerometer).
//!
//! The quantiles are approximations, stated with their accuracy: [`normal_quantile`]
//! (Acklam's rational approximation, relative error below 1.2e-9) and [`chi2_quantile`]
//! (Wilson–Hilferty, relative error below 1e-3 from 30 degrees of freedom up).
//!
//! What it does not do: run the filter (the caller does, with its own model), or decide
//! what to change (the report does).

/// The p-quantile of the standard normal distribution, 0 < p < 1 (Acklam's algorithm,
/// relative error below 1.2e-9; NaN outside (0, 1)).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    if !(p > 0.0 && p < 1.0) {
        return f64::NAN;
    }
    let tail = |q: f64| {
        let t = (-2.0 * q.ln()).sqrt();
        (((((C[0] * t + C[1]) * t + C[2]) * t + C[3]) * t + C[4]) * t + C[5])
            / ((((D[0] * t + D[1]) * t + D[2]) * t + D[3]) * t + 1.0)
    };
    const LOW: f64 = 0.024_25;
    if p < LOW {
        tail(p)
    } else if p > 1.0 - LOW {
        -tail(1.0 - p)
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// The p-quantile of the χ² distribution with `dof` degrees of freedom (Wilson–Hilferty:
/// relative error below 1e-3 for `dof` ≥ 30; use it for window and run sums, not single
/// samples).
pub fn chi2_quantile(p: f64, dof: f64) -> f64 {
    let z = normal_quantile(p);
    let h = 2.0 / (9.0 * dof);
    dof * (1.0 - h + z * h.sqrt()).powi(3)
}

/// The most of `n` independent tests at level `p` (each failing with probability p) a
/// sound sequence fails at `confidence`: the smallest k with P(X ≤ k) ≥ confidence for X
/// binomial(n, p). Twenty autocorrelation lags at a 95 % band: 3 (P(X ≤ 3) = 0.984).
pub fn binomial_allowance(n: usize, p: f64, confidence: f64) -> usize {
    let q = 1.0 - p;
    // pmf(0) = qⁿ, pmf(k+1) = pmf(k)·(n−k)/(k+1)·p/q.
    let mut pmf = q.powi(n as i32);
    let mut cdf = pmf;
    for k in 0..n {
        if cdf >= confidence {
            return k;
        }
        pmf *= (n - k) as f64 / (k + 1) as f64 * p / q;
        cdf += pmf;
    }
    n
}

/// Where the mean of N normalised innovations squared lies for a consistent filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NisBounds {
    /// Lower bound of the mean.
    pub lo: f64,
    /// Upper bound.
    pub hi: f64,
}

impl NisBounds {
    /// The two-sided bounds of a mean over `n` samples at `confidence` (e.g. 0.95).
    pub fn new(n: u64, confidence: f64) -> Self {
        let a = (1.0 - confidence) / 2.0;
        let n = n.max(1) as f64;
        // Wilson–Hilferty's cube goes below zero for a few degrees of freedom at high
        // confidence; a mean of squares cannot.
        Self {
            lo: (chi2_quantile(a, n) / n).max(0.0),
            hi: chi2_quantile(1.0 - a, n) / n,
        }
    }

    /// Whether `mean` lies within.
    pub fn contains(&self, mean: f64) -> bool {
        mean >= self.lo && mean <= self.hi
    }
}

/// One channel's innovation statistics, fed one normalised innovation ν/√S at a time.
#[derive(Debug, Clone)]
pub struct InnovationStats {
    window: usize,
    lags: usize,
    n: u64,
    sum_sq: f64,
    /// Σ x[k]·x[k−ℓ] for ℓ = 1..=lags, over the k that have a predecessor ℓ back.
    lag_sums: Vec<f64>,
    /// The last `lags` values, newest at `(head + lags − 1) % lags`.
    recent: Vec<f64>,
    head: usize,
    seen: usize,
    window_sum: f64,
    window_n: usize,
    window_means: Vec<f64>,
}

impl InnovationStats {
    /// Statistics with NIS windows of `window` samples and autocorrelation lags 1..=`lags`.
    pub fn new(window: usize, lags: usize) -> Self {
        Self {
            window: window.max(1),
            lags,
            n: 0,
            sum_sq: 0.0,
            lag_sums: vec![0.0; lags],
            recent: vec![0.0; lags],
            head: 0,
            seen: 0,
            window_sum: 0.0,
            window_n: 0,
            window_means: Vec::new(),
        }
    }

    /// Adds one normalised innovation x = ν/√S (ε = x²).
    pub fn push(&mut self, x: f64) {
        self.n += 1;
        self.sum_sq += x * x;
        // recent[(head + lags − ℓ) % lags] is x[k−ℓ].
        for l in 1..=self.lags.min(self.seen) {
            let back = self.recent[(self.head + self.lags - l) % self.lags];
            self.lag_sums[l - 1] += x * back;
        }
        if self.lags > 0 {
            self.recent[self.head] = x;
            self.head = (self.head + 1) % self.lags;
            self.seen += 1;
        }
        self.window_sum += x * x;
        self.window_n += 1;
        if self.window_n == self.window {
            self.window_means.push(self.window_sum / self.window as f64);
            self.window_sum = 0.0;
            self.window_n = 0;
        }
    }

    /// Forgets the lag history (a gap in the sequence: the next value has no predecessor).
    pub fn break_sequence(&mut self) {
        self.seen = 0;
    }

    /// Samples added.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// Mean NIS over every sample (NaN before the first).
    pub fn mean_nis(&self) -> f64 {
        self.sum_sq / self.n as f64
    }

    /// Each full window's mean NIS.
    pub fn window_means(&self) -> &[f64] {
        &self.window_means
    }

    /// The window length.
    pub fn window(&self) -> usize {
        self.window
    }

    /// ρ(ℓ) for ℓ = 1..=lags (each lag sum over the variance, both per sample; 0 for a
    /// sequence without variance).
    pub fn autocorrelation(&self) -> Vec<f64> {
        let var = self.sum_sq / self.n as f64;
        self.lag_sums
            .iter()
            .map(|s| {
                let r = s / self.n as f64 / var;
                if r.is_finite() { r } else { 0.0 }
            })
            .collect()
    }
}

/// Measurement noise where the plant is still, from fourth differences (module doc).
#[derive(Debug, Clone, Default)]
pub struct StillNoise {
    /// The stretch's last four readings, oldest first, and how many it has had.
    last: [f64; 4],
    filled: usize,
    sum: f64,
    n: u64,
}

impl StillNoise {
    /// Binomial coefficients of Δ⁴, and the variance of Δ⁴ of unit white noise (Σ c²).
    const COEFFICIENTS: [f64; 5] = [1.0, -4.0, 6.0, -4.0, 1.0];
    const GAIN: f64 = 70.0;

    /// Adds a reading of a still stretch.
    pub fn push(&mut self, y: f64) {
        if self.filled == 4 {
            let c = Self::COEFFICIENTS;
            let d4 = c[0] * y
                + c[1] * self.last[3]
                + c[2] * self.last[2]
                + c[3] * self.last[1]
                + c[4] * self.last[0];
            self.sum += d4 * d4;
            self.n += 1;
        }
        self.last.rotate_left(1);
        self.last[3] = y;
        self.filled = (self.filled + 1).min(4);
    }

    /// The still stretch ended; the next reading starts another.
    pub fn end_stretch(&mut self) {
        self.filled = 0;
    }

    /// Differences counted.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// The noise's standard deviation per sample (NaN before five readings of a stretch).
    pub fn std(&self) -> f64 {
        (self.sum / (Self::GAIN * self.n as f64)).sqrt()
    }

    /// The white-noise density that gives that deviation over the Nyquist band at
    /// `sample_rate_hz`, unit/√Hz (σ = density·√(fs/2), as the simulator and the Kalman
    /// design take a density).
    pub fn density(&self, sample_rate_hz: f64) -> f64 {
        self.std() / (sample_rate_hz / 2.0).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::sim::plant::standard_normal;

    #[test]
    fn quantiles_match_tabulated_values() {
        // Normal: Φ⁻¹ tabulated to 10 digits (Abramowitz & Stegun 26.2).
        for (p, z) in [
            (0.975, 1.959_963_985),
            (0.5, 0.0),
            (0.995, 2.575_829_304),
            (0.001, -3.090_232_306),
        ] {
            let got = normal_quantile(p);
            assert!(
                (got - z).abs() <= 1.2e-9 * (1.0 + z.abs()),
                "Φ⁻¹({p}) = {got}, not {z}"
            );
        }
        assert!(normal_quantile(0.0).is_nan() && normal_quantile(1.5).is_nan());
        // χ²: tabulated quantiles (NIST/SEMATECH e-Handbook 1.3.6.7.4 and R's qchisq).
        for (p, k, q) in [
            (0.975, 30.0, 46.979_2),
            (0.025, 30.0, 16.790_8),
            (0.975, 100.0, 129.561_2),
            (0.025, 1000.0, 914.257_4),
            (0.975, 1000.0, 1_089.531),
        ] {
            let got = chi2_quantile(p, k);
            assert!((got - q).abs() <= 1e-3 * q, "χ²({p}, {k}) = {got}, not {q}");
        }
    }

    #[test]
    fn the_binomial_allowance_is_the_tabulated_quantile() {
        // P(X ≤ k) for binomial(20, 0.05): 0.358, 0.736, 0.925, 0.984.
        assert_eq!(binomial_allowance(20, 0.05, 0.95), 3);
        assert_eq!(binomial_allowance(20, 0.05, 0.90), 2);
        assert_eq!(binomial_allowance(20, 0.05, 0.30), 0);
        // binomial(100, 0.05) at 0.95: P(X ≤ 8) = 0.937, P(X ≤ 9) = 0.972.
        assert_eq!(binomial_allowance(100, 0.05, 0.95), 9);
    }

    #[test]
    fn a_white_unit_sequence_is_consistent_and_white() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut s = InnovationStats::new(1000, 20);
        for _ in 0..100_000 {
            s.push(standard_normal(&mut rng));
        }
        let b = NisBounds::new(s.count(), 0.95);
        assert!(b.contains(s.mean_nis()), "{} outside {b:?}", s.mean_nis());
        let band = normal_quantile(0.975) / (s.count() as f64).sqrt();
        let outside = s
            .autocorrelation()
            .iter()
            .filter(|r| r.abs() > band)
            .count();
        assert!(outside <= 3, "{outside} of 20 lags outside ±{band}");
        let wb = NisBounds::new(1000, 0.95);
        let bad = s
            .window_means()
            .iter()
            .filter(|m| !wb.contains(**m))
            .count();
        assert_eq!(s.window_means().len(), 100);
        assert!(bad <= 12, "{bad} of 100 windows outside {wb:?}");
    }

    #[test]
    fn too_small_a_variance_and_a_coloured_sequence_are_caught() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        // Innovations 1.24 times larger than S says: NIS 1.54, well past the bound.
        let mut big = InnovationStats::new(1000, 5);
        // A first-order autoregression (ρ(1) = 0.5): not white.
        let mut ar = InnovationStats::new(1000, 5);
        let mut x = 0.0;
        for _ in 0..20_000 {
            let w = standard_normal(&mut rng);
            big.push(1.24 * w);
            x = 0.5 * x + w * (0.75f64).sqrt();
            ar.push(x);
        }
        assert!(!NisBounds::new(big.count(), 0.95).contains(big.mean_nis()));
        assert!((big.mean_nis() - 1.24f64.powi(2)).abs() < 0.05);
        let rho = ar.autocorrelation();
        assert!(
            (rho[0] - 0.5).abs() < 0.03 && (rho[1] - 0.25).abs() < 0.03,
            "{rho:?}"
        );
    }

    #[test]
    fn still_noise_sees_the_noise_through_a_vibration() {
        // σ = 0.055 m/s² (250 µg/√Hz at 1 kHz) under a 0.3 m/s² vibration at 5 Hz and a
        // 0.5 m/s² one at 100 Hz (a beam mode that second differences would count as
        // noise): the fourth differences give σ within 2 %, and its density back.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let fs = 1000.0;
        let density = 250e-6 * 9.80665;
        let sigma = density * (fs / 2.0f64).sqrt();
        let mut s = StillNoise::default();
        for k in 0..50_000 {
            if k % 5_000 == 0 {
                s.end_stretch();
            }
            let t = k as f64 / fs;
            let w = standard_normal(&mut rng);
            let tau = std::f64::consts::TAU;
            s.push(0.3 * (tau * 5.0 * t).sin() + 0.5 * (tau * 100.0 * t).sin() + sigma * w);
        }
        assert!(
            (s.std() / sigma - 1.0).abs() < 0.02,
            "{} vs {sigma}",
            s.std()
        );
        assert!((s.density(fs) / density - 1.0).abs() < 0.02);
        assert_eq!(s.count(), 50_000 - 10 * 4);
    }
}
