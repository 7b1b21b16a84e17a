//! The vectorised hot path of the estimator bank: every candidate's pair of current-form
//! observers (thesis eq. 194–196) stepped eight models at a time.
//!
//! Models are stored structure-of-arrays in blocks of [`LANES`] = 8: entry (i, j) of Ad of
//! the eight models of a block sits in one 64-byte-aligned `[f64; 8]`, so one AVX-512
//! instruction (or two AVX2 ones) does the same multiply-add for eight models. Each block
//! keeps its models' matrices (Ad, Bd, C, D, the high-gain L and the scoring data) and their
//! states in one contiguous slab, so a step reads each model's data exactly once, in order.
//! The high- and low-gain observers of a model share Ad, Bd, C and D, which are loaded once
//! for both. The ISA is chosen at run time (`pulp`: AVX-512, else AVX2+FMA, else SSE2); the
//! kernel is plain lane loops that LLVM vectorises for the chosen ISA, with the same
//! operation order on every ISA, so results do not depend on the machine or the thread
//! count (reductions over candidates happen afterwards, in candidate order).
//!
//! Per sample and model: z̄ = Ad·ẑ + Bd·u(k−1), ŷ = C·z̄ + D·u(k), r = y − ŷ, ẑ = z̄ + L·r,
//! for the high-gain (state) and low-gain (scoring) observers, and the score update —
//! J ← J + α(Σ_s r_low,s² / σ_s² − J) (§6.6.1) or J ← J + ½(rᵀS⁻¹r + ln det S) (Bayesian).
//!
//! What it does not do: selection, weights and parameters (the bank does those over the
//! scores), the prediction-form observer or switching terms (the bank uses the current form).
//! The scalar reference it is tested against is [`super::LinearObserver`].

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

/// Models per block (one AVX-512 register of f64).
pub const LANES: usize = 8;
/// Largest state dimension the packed kernel takes.
pub const MAX_STATES: usize = 32;
/// Largest output count the packed kernel takes.
pub const MAX_OUTPUTS: usize = 16;
/// Blocks per parallel task (2048 models): a bank under two tasks' worth steps on one
/// thread, where waking a pool costs more than it saves (measured: 1000 models take
/// 11 µs alone, 28 µs on two threads).
const MIN_BLOCKS_PER_TASK: usize = 256;

/// Eight models' values of one matrix entry.
#[repr(C, align(64))]
#[derive(Debug, Clone, Copy, PartialEq)]
struct Lanes([f64; LANES]);

const ZERO: Lanes = Lanes([0.0; LANES]);

/// How the kernel scores a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PackedScoring {
    /// Low-passed, noise-normalised residual energy of the low-gain observer.
    LowGainResidual,
    /// Accumulated negative log-likelihood of the high-gain residual.
    Likelihood,
}

/// Offsets (in `Lanes`) of each item inside a block.
#[derive(Debug, Clone, Copy)]
struct Layout {
    ad: usize,
    bd: usize,
    c: usize,
    d: usize,
    lh: usize,
    /// Low-gain L (n·p) or S⁻¹ (p·p).
    second: usize,
    log_det: usize,
    zh: usize,
    zl: usize,
    score: usize,
    stride: usize,
}

impl Layout {
    fn new(n: usize, p: usize, scoring: PackedScoring) -> Self {
        let ad = 0;
        let bd = ad + n * n;
        let c = bd + n;
        let d = c + p * n;
        let lh = d + p;
        let second = lh + n * p;
        let (log_det, zh) = match scoring {
            PackedScoring::LowGainResidual => (second + n * p, second + n * p),
            PackedScoring::Likelihood => (second + p * p, second + p * p + 1),
        };
        let zl = zh + n;
        let score = match scoring {
            PackedScoring::LowGainResidual => zl + n,
            PackedScoring::Likelihood => zl,
        };
        Self {
            ad,
            bd,
            c,
            d,
            lh,
            second,
            log_det,
            zh,
            zl,
            score,
            stride: score + 1,
        }
    }
}

/// One model's matrices, as the packed bank takes them.
pub(crate) struct PackedModel<'a> {
    pub ad: &'a DMatrix<f64>,
    pub bd: &'a [f64],
    pub c: &'a DMatrix<f64>,
    pub d: &'a [f64],
    /// High-gain (state) observer gain, n × p.
    pub l_high: &'a DMatrix<f64>,
    /// Low-gain observer gain n × p (residual scoring) or S⁻¹ p × p (likelihood).
    pub second: &'a DMatrix<f64>,
    /// ln det S (likelihood scoring; ignored otherwise).
    pub log_det_s: f64,
}

/// Per-sample inputs shared by every model.
#[derive(Clone, Copy)]
struct Shared<'a> {
    n: usize,
    p: usize,
    scoring: PackedScoring,
    layout: Layout,
    u_prev: f64,
    u: f64,
    y: &'a [f64],
    inv_var: &'a [f64],
    alpha: f64,
}

/// The bank's observers, packed.
#[derive(Clone)]
pub(crate) struct PackedBank {
    n: usize,
    p: usize,
    len: usize,
    scoring: PackedScoring,
    layout: Layout,
    data: Vec<Lanes>,
    arch: pulp::Arch,
}

impl std::fmt::Debug for PackedBank {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PackedBank")
            .field("models", &self.len)
            .field("states", &self.n)
            .field("outputs", &self.p)
            .finish_non_exhaustive()
    }
}

impl PackedBank {
    /// Zeroed storage for `len` models of `n` states and `p` outputs (the caller has checked
    /// `n ≤ MAX_STATES`, `p ≤ MAX_OUTPUTS` and the total size).
    pub fn new(len: usize, n: usize, p: usize, scoring: PackedScoring) -> Self {
        debug_assert!(n <= MAX_STATES && p <= MAX_OUTPUTS && len > 0);
        let layout = Layout::new(n, p, scoring);
        let blocks = len.div_ceil(LANES);
        Self {
            n,
            p,
            len,
            scoring,
            layout,
            data: vec![ZERO; blocks * layout.stride],
            arch: pulp::Arch::new(),
        }
    }

    /// Bytes of model data and state per model (what a step streams through).
    pub fn bytes_per_model_for(n: usize, p: usize, scoring: PackedScoring) -> usize {
        Layout::new(n, p, scoring).stride * std::mem::size_of::<f64>()
    }

    fn slot(&self, i: usize) -> (usize, usize) {
        (i / LANES * self.layout.stride, i % LANES)
    }

    fn with_padding(&self, i: usize) -> std::ops::Range<usize> {
        padded_lanes(i, self.len)
    }

    fn put_matrix(&mut self, i: usize, at: usize, m: &DMatrix<f64>) {
        let (base, lane) = self.slot(i);
        let cols = m.ncols();
        for r in 0..m.nrows() {
            for c in 0..cols {
                self.data[base + at + r * cols + c].0[lane] = m[(r, c)];
            }
        }
    }

    fn put_vector(&mut self, i: usize, at: usize, v: &[f64]) {
        let (base, lane) = self.slot(i);
        for (k, x) in v.iter().enumerate() {
            self.data[base + at + k].0[lane] = *x;
        }
    }

    /// Stores model `i` (shapes checked by the caller). Lanes past the last model repeat it,
    /// so padding lanes compute finite numbers that are never read.
    pub fn set_model(&mut self, i: usize, m: &PackedModel<'_>) {
        let o = self.layout;
        for k in self.with_padding(i) {
            self.put_matrix(k, o.ad, m.ad);
            self.put_vector(k, o.bd, m.bd);
            self.put_matrix(k, o.c, m.c);
            self.put_vector(k, o.d, m.d);
            self.put_matrix(k, o.lh, m.l_high);
            self.put_matrix(k, o.second, m.second);
            if self.scoring == PackedScoring::Likelihood {
                let (base, lane) = self.slot(k);
                self.data[base + o.log_det].0[lane] = m.log_det_s;
            }
        }
    }

    /// Replaces model `i`'s high-gain L and its low-gain L (residual scoring) in place,
    /// padding lanes included; allocation-free.
    pub fn set_gains(&mut self, i: usize, l_high: &DMatrix<f64>, l_low: &DMatrix<f64>) {
        let o = self.layout;
        for k in self.with_padding(i) {
            self.put_matrix(k, o.lh, l_high);
            if self.scoring == PackedScoring::LowGainResidual {
                self.put_matrix(k, o.second, l_low);
            }
        }
    }

    /// Sets both observers of model `i` (and its padding lanes if it is the last) to `z0`
    /// and its score to zero.
    pub fn reset_model(&mut self, i: usize, z0: &DVector<f64>) {
        let o = self.layout;
        for k in self.with_padding(i) {
            self.put_vector(k, o.zh, z0.as_slice());
            if self.scoring == PackedScoring::LowGainResidual {
                self.put_vector(k, o.zl, z0.as_slice());
            }
            let (base, lane) = self.slot(k);
            self.data[base + o.score].0[lane] = 0.0;
        }
    }

    /// Copies every model's score into `out` (length = models).
    pub fn scores_into(&self, out: &mut [f64]) {
        let (stride, at) = (self.layout.stride, self.layout.score);
        for (chunk, block) in out.chunks_mut(LANES).zip(self.data.chunks_exact(stride)) {
            chunk.copy_from_slice(&block[at].0[..chunk.len()]);
        }
    }

    /// Overwrites every model's score (Bayesian renormalisation); padding lanes copy the
    /// last model.
    pub fn set_scores(&mut self, scores: &[f64]) {
        let (stride, at) = (self.layout.stride, self.layout.score);
        let last = scores[scores.len() - 1];
        for (chunk, block) in scores.chunks(LANES).zip(self.data.chunks_exact_mut(stride)) {
            let lanes = &mut block[at].0;
            lanes[..chunk.len()].copy_from_slice(chunk);
            lanes[chunk.len()..].fill(last);
        }
    }

    /// Model `i`'s high-gain state estimate into `out`.
    pub fn high_state_into(&self, i: usize, out: &mut [f64]) {
        let (base, lane) = self.slot(i);
        let at = base + self.layout.zh;
        for (k, z) in out.iter_mut().enumerate() {
            *z = self.data[at + k].0[lane];
        }
    }

    /// Model `i`'s prediction ẑ(k+1|k) = Ad·ẑ + Bd·u of its high-gain observer, entry by
    /// entry through `f(row, value)` (allocation-free).
    pub fn predict_high(&self, i: usize, u: f64, mut f: impl FnMut(usize, f64)) {
        let (base, lane) = self.slot(i);
        let o = self.layout;
        let n = self.n;
        for r in 0..n {
            let mut acc = 0.0;
            for c in 0..n {
                acc +=
                    self.data[base + o.ad + r * n + c].0[lane] * self.data[base + o.zh + c].0[lane];
            }
            acc += self.data[base + o.bd + r].0[lane] * u;
            f(r, acc);
        }
    }

    /// Advances every model one sample without a measurement: both observers take their
    /// open-loop prediction z̄ = Ad·ẑ + Bd·u(k−1) (`u_prev`), scores unchanged. Scalar
    /// code (it runs only for a sample whose reading could not be used), allocation-free.
    pub fn coast(&mut self, u_prev: f64) {
        let (n, o) = (self.n, self.layout);
        let mut bar = [0.0; MAX_STATES];
        let states: &[usize] = match self.scoring {
            PackedScoring::LowGainResidual => &[o.zh, o.zl],
            PackedScoring::Likelihood => &[o.zh],
        };
        for block in self.data.chunks_exact_mut(o.stride) {
            for lane in 0..LANES {
                for &z in states {
                    for (r, b) in bar.iter_mut().enumerate().take(n) {
                        let mut acc = block[o.bd + r].0[lane] * u_prev;
                        for c in 0..n {
                            acc += block[o.ad + r * n + c].0[lane] * block[z + c].0[lane];
                        }
                        *b = acc;
                    }
                    for (r, b) in bar.iter().enumerate().take(n) {
                        block[z + r].0[lane] = *b;
                    }
                }
            }
        }
    }

    /// Steps every model for input u(k) (u(k−1) = `u_prev`) and measurement y(k); the
    /// sample has been checked. `pool` spreads blocks over its threads for large banks;
    /// the result is the same with or without it.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        u_prev: f64,
        u: f64,
        y: &[f64],
        inv_var: &[f64],
        alpha: f64,
        pool: Option<&rayon::ThreadPool>,
    ) {
        let shared = Shared {
            n: self.n,
            p: self.p,
            scoring: self.scoring,
            layout: self.layout,
            u_prev,
            u,
            y,
            inv_var,
            alpha,
        };
        let arch = self.arch;
        for_blocks(&mut self.data, self.layout.stride, pool, |chunk| {
            arch.dispatch(Kernel {
                data: chunk,
                shared: &shared,
            })
        });
    }
}

/// Model `i`'s lane of `len` models, and for the last model also the padding lanes after it
/// (which repeat it, so they compute finite numbers that are never read). The packed and
/// compact kernels share it.
pub(crate) fn padded_lanes(i: usize, len: usize) -> std::ops::Range<usize> {
    if i + 1 == len {
        i..len.div_ceil(LANES) * LANES
    } else {
        i..i + 1
    }
}

/// Runs `step` over `data` (blocks of `stride` entries): in one call, or for banks of at
/// least two tasks' worth of blocks in chunks of whole blocks on `pool`'s threads. The
/// packed and compact kernels share it.
pub(crate) fn for_blocks<L: Send>(
    data: &mut [L],
    stride: usize,
    pool: Option<&rayon::ThreadPool>,
    step: impl Fn(&mut [L]) + Sync,
) {
    let blocks = data.len() / stride;
    match pool {
        Some(pool) if blocks >= 2 * MIN_BLOCKS_PER_TASK && pool.current_num_threads() > 1 => {
            let per_task = blocks
                .div_ceil(pool.current_num_threads())
                .max(MIN_BLOCKS_PER_TASK);
            pool.install(|| data.par_chunks_mut(per_task * stride).for_each(&step));
        }
        _ => step(data),
    }
}

/// The kernel as a `pulp` SIMD task: `with_simd` is compiled once per ISA with its target
/// features enabled, and everything below it is inlined into it.
struct Kernel<'a, 'b> {
    data: &'a mut [Lanes],
    shared: &'a Shared<'b>,
}

impl pulp::WithSimd for Kernel<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        step_blocks(self.data, self.shared);
    }
}

/// Per-block intermediates (z̄ and r of both observers), reused across the blocks of a step.
struct Scratch {
    bar_h: [Lanes; MAX_STATES],
    bar_l: [Lanes; MAX_STATES],
    res_h: [Lanes; MAX_OUTPUTS],
    res_l: [Lanes; MAX_OUTPUTS],
}

/// Normalised weights w_i = exp(−ρ(s·J_i − c)) / Σ_j exp(−ρ(s·J_j − c)) into `out`,
/// vectorised on the best ISA; returns the unnormalised sum. The sum is taken in eight fixed
/// partial sums, so the result does not depend on the machine. Exponents below −708 count
/// as −708 (a weight of 3e-308 rather than less).
pub(crate) fn normalised_weights(
    arch: pulp::Arch,
    scores: &[f64],
    rho: f64,
    s: f64,
    c: f64,
    out: &mut [f64],
) -> f64 {
    arch.dispatch(WeightTask {
        scores,
        rho,
        s,
        c,
        out,
    })
}

struct WeightTask<'a> {
    scores: &'a [f64],
    rho: f64,
    s: f64,
    c: f64,
    out: &'a mut [f64],
}

impl pulp::WithSimd for WeightTask<'_> {
    type Output = f64;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> f64 {
        for (w, j) in self.out.iter_mut().zip(self.scores) {
            *w = exp_fast(-self.rho * self.s.mul_add(*j, -self.c));
        }
        let mut partial = [0.0; LANES];
        let mut chunks = self.out.chunks_exact(LANES);
        for c in &mut chunks {
            for l in 0..LANES {
                partial[l] += c[l];
            }
        }
        for (l, w) in chunks.remainder().iter().enumerate() {
            partial[l] += w;
        }
        let total = partial.iter().sum::<f64>();
        let inv = 1.0 / total;
        for w in self.out.iter_mut() {
            *w *= inv;
        }
        total
    }
}

/// (index of the smallest, smallest, largest) score, the first index on ties; eight
/// independent partial reductions, so it runs at throughput rather than latency.
pub(crate) fn min_max(scores: &[f64]) -> (usize, f64, f64) {
    let mut lo = [f64::INFINITY; LANES];
    let mut at = [0usize; LANES];
    let mut hi = [f64::NEG_INFINITY; LANES];
    for (c, chunk) in scores.chunks(LANES).enumerate() {
        for (l, &v) in chunk.iter().enumerate() {
            if v < lo[l] {
                lo[l] = v;
                at[l] = c * LANES + l;
            }
            hi[l] = hi[l].max(v);
        }
    }
    let (mut best, mut j_min) = (0, f64::INFINITY);
    for l in 0..LANES {
        if lo[l] < j_min || (lo[l] == j_min && at[l] < best) {
            j_min = lo[l];
            best = at[l];
        }
    }
    (
        best,
        j_min,
        hi.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    )
}

/// exp(x) without branches, so it vectorises: 2^k·e^r with |r| ≤ ln 2 / 2 and a degree-13
/// Taylor polynomial (truncation < 5e-18 relative); within 2 ulp of libm. x is clamped to
/// [−708, 709].
#[inline(always)]
pub(crate) fn exp_fast(x: f64) -> f64 {
    // ln 2 split (fdlibm): LN2_HI has its low bits zero, so k·LN2_HI is exact.
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    let x = x.clamp(-708.0, 709.0);
    let k = (x * std::f64::consts::LOG2_E).round();
    let r = k.mul_add(-LN2_LO, k.mul_add(-LN2_HI, x));
    // 1/13!, …, 1/1!, 1/0!
    const C: [f64; 14] = [
        1.0 / 6_227_020_800.0,
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ];
    let mut p = C[0];
    for c in &C[1..] {
        p = p.mul_add(r, *c);
    }
    // 2^k from the bits of k + 1023 (an integer in 1..=2046), placed in the low mantissa
    // bits by adding 2^52 and shifted into the exponent field: no float→int conversion, so
    // it vectorises.
    let biased = (k + 1023.0) + 4_503_599_627_370_496.0;
    p * f64::from_bits(biased.to_bits() << 52)
}

/// Calls the macro `$m` with the (states, outputs) sizes the kernels compile a fixed-size
/// copy for: FLASHMan's three modes and one fewer or more, with one to three sensors. The
/// packed and compact kernels share the list.
macro_rules! with_kernel_sizes {
    ($m:ident) => {
        $m!(
            (4, 1),
            (4, 2),
            (4, 3),
            (6, 1),
            (6, 2),
            (6, 3),
            (8, 1),
            (8, 2),
            (8, 3)
        )
    };
}
pub(crate) use with_kernel_sizes;

/// Steps consecutive blocks (inlined into each ISA's dispatch target).
#[inline(always)]
fn step_blocks(data: &mut [Lanes], s: &Shared<'_>) {
    let mut scratch = Scratch {
        bar_h: [ZERO; MAX_STATES],
        bar_l: [ZERO; MAX_STATES],
        res_h: [ZERO; MAX_OUTPUTS],
        res_l: [ZERO; MAX_OUTPUTS],
    };
    let low = s.scoring == PackedScoring::LowGainResidual;
    // Common sizes get their own copy with constant dimensions: the loops unroll and z̄, r
    // stay in registers. Same operations in the same order as the general copy.
    macro_rules! sizes {
        ($(($n:literal, $p:literal)),*) => {
            match (s.n, s.p, low) {
                $(
                    ($n, $p, true) => for block in data.chunks_exact_mut(s.layout.stride) {
                        step_block(block, s, &mut scratch, $n, $p, true);
                    },
                )*
                (n, p, low) => for block in data.chunks_exact_mut(s.layout.stride) {
                    step_block(block, s, &mut scratch, n, p, low);
                },
            }
        };
    }
    with_kernel_sizes!(sizes);
}

/// acc ← a·b + acc, fused (one rounding; a hardware FMA on AVX2/AVX-512, the exact libm
/// `fma` on older machines, so every ISA gives the same bits).
#[inline(always)]
fn fma_lanes(acc: &mut Lanes, a: &Lanes, b: &Lanes) {
    for l in 0..LANES {
        acc.0[l] = a.0[l].mul_add(b.0[l], acc.0[l]);
    }
}

#[inline(always)]
fn step_block(b: &mut [Lanes], s: &Shared<'_>, w: &mut Scratch, n: usize, p: usize, low: bool) {
    let o = s.layout;
    let (params, state) = b.split_at_mut(o.zh);
    let (zh, rest) = state.split_at_mut(n);
    let (zl, score) = rest.split_at_mut(if low { n } else { 0 });
    let ad = &params[o.ad..o.ad + n * n];
    let bd = &params[o.bd..o.bd + n];
    let c = &params[o.c..o.c + p * n];
    let d = &params[o.d..o.d + p];
    let lh = &params[o.lh..o.lh + n * p];

    // z̄ = Ad·ẑ + Bd·u(k−1), one pass over Ad for both observers.
    let Scratch {
        bar_h,
        bar_l,
        res_h,
        res_l,
    } = w;
    for r in 0..n {
        let row = &ad[r * n..(r + 1) * n];
        let (mut ah, mut al) = (ZERO, ZERO);
        for (a, (h, l)) in row.iter().zip(zh.iter().zip(zl.iter())) {
            fma_lanes(&mut ah, a, h);
            fma_lanes(&mut al, a, l);
        }
        if !low {
            for (a, h) in row.iter().zip(zh.iter()) {
                fma_lanes(&mut ah, a, h);
            }
        }
        for l in 0..LANES {
            ah.0[l] = bd[r].0[l].mul_add(s.u_prev, ah.0[l]);
            al.0[l] = bd[r].0[l].mul_add(s.u_prev, al.0[l]);
        }
        bar_h[r] = ah;
        bar_l[r] = al;
    }
    // r = y − C·z̄ − D·u.
    for k in 0..p {
        let row = &c[k * n..(k + 1) * n];
        let (mut yh, mut yl) = (ZERO, ZERO);
        for (j, cv) in row.iter().enumerate() {
            fma_lanes(&mut yh, cv, &bar_h[j]);
            if low {
                fma_lanes(&mut yl, cv, &bar_l[j]);
            }
        }
        for l in 0..LANES {
            res_h[k].0[l] = s.y[k] - d[k].0[l].mul_add(s.u, yh.0[l]);
            res_l[k].0[l] = s.y[k] - d[k].0[l].mul_add(s.u, yl.0[l]);
        }
    }
    // ẑ = z̄ + L·r.
    for r in 0..n {
        let mut acc = bar_h[r];
        for k in 0..p {
            fma_lanes(&mut acc, &lh[r * p + k], &res_h[k]);
        }
        zh[r] = acc;
    }
    let second = &params[o.second..];
    let sc = &mut score[0];
    if low {
        let ll = &second[..n * p];
        for r in 0..n {
            let mut acc = bar_l[r];
            for k in 0..p {
                fma_lanes(&mut acc, &ll[r * p + k], &res_l[k]);
            }
            zl[r] = acc;
        }
        // J ← J + α(Σ r²/σ² − J)
        let mut e = ZERO;
        for (r, w) in res_l[..p].iter().zip(s.inv_var) {
            for l in 0..LANES {
                e.0[l] = (r.0[l] * w).mul_add(r.0[l], e.0[l]);
            }
        }
        for l in 0..LANES {
            sc.0[l] = s.alpha.mul_add(e.0[l] - sc.0[l], sc.0[l]);
        }
    } else {
        // J ← J + ½(rᵀS⁻¹r + ln det S)
        let s_inv = &second[..p * p];
        let log_det = &params[o.log_det];
        let mut q = ZERO;
        for i in 0..p {
            for j in 0..p {
                for l in 0..LANES {
                    q.0[l] = (res_h[i].0[l] * s_inv[i * p + j].0[l]).mul_add(res_h[j].0[l], q.0[l]);
                }
            }
        }
        for l in 0..LANES {
            sc.0[l] += 0.5 * (q.0[l] + log_det.0[l]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_is_within_two_ulp_of_libm() {
        let mut worst: f64 = 0.0;
        for k in 0..200_001 {
            let x = -700.0 + 1400.0 * k as f64 / 200_000.0;
            let (got, want) = (exp_fast(x), x.exp());
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 2.0 * f64::EPSILON, "worst relative error {worst:e}");
        assert_eq!(exp_fast(0.0), 1.0);
        assert!(exp_fast(-1e6) > 0.0 && exp_fast(-1e6) < 1e-300);
    }

    #[test]
    fn min_max_matches_a_plain_scan_including_ties() {
        for len in [1usize, 7, 8, 9, 50] {
            for seed in 0..20u64 {
                // Few distinct values, so ties are common.
                let scores: Vec<f64> = (0..len as u64)
                    .map(|k| ((k * 7 + seed * 13) % 5) as f64)
                    .collect();
                let mut want = (0, f64::INFINITY, f64::NEG_INFINITY);
                for (i, &v) in scores.iter().enumerate() {
                    if v < want.1 {
                        want.0 = i;
                        want.1 = v;
                    }
                    want.2 = want.2.max(v);
                }
                assert_eq!(min_max(&scores), want, "{scores:?}");
            }
        }
    }

    #[test]
    fn weights_are_normalised_and_match_the_scalar_formula() {
        let scores: Vec<f64> = (0..37).map(|k| 1.0 + 0.1 * k as f64).collect();
        let mut w = vec![0.0; scores.len()];
        let total = normalised_weights(pulp::Arch::new(), &scores, 3.0, 0.5, 1.0, &mut w);
        let want: Vec<f64> = scores
            .iter()
            .map(|j| (-3.0 * (j / 2.0 - 1.0)).exp())
            .collect();
        let want_total: f64 = want.iter().sum();
        assert!((total - want_total).abs() < 1e-14 * want_total);
        for (a, b) in w.iter().zip(&want) {
            assert!(
                (a - b / want_total).abs() < 1e-14,
                "{a} vs {}",
                b / want_total
            );
        }
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-14);
        // All scores zero and the smallest score clamped to the smallest positive number
        // (the bank's first sample): equal weights, not NaN.
        let zeros = [0.0; 5];
        let tiny = 1.0 / f64::MIN_POSITIVE;
        normalised_weights(pulp::Arch::new(), &zeros, 10.0, tiny, 1.0, &mut w[..5]);
        assert!(
            w[..5].iter().all(|x| (x - 0.2).abs() < 1e-15),
            "{:?}",
            &w[..5]
        );
    }
}
