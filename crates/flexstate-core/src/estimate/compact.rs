//! The compact bank kernel: the same current-form observer pair per candidate as
//! [`super::packed`] (thesis eq. 194–196, the same scores), stored in about a third of the
//! bytes so that large banks stay in cache. Three changes of representation, none of which
//! changes the observers in exact arithmetic:
//!
//! 1. **Modal coordinates** ξ = T⁻¹z, with T from [`crate::linalg::block_diagonal`]: Ad is
//!    block-diagonal with 2×2 blocks, 2n numbers instead of n². The cart damper couples
//!    the undamped modes, but not the eigenvectors of Ad. Bd, C and the gains become
//!    T⁻¹Bd, C·T and T⁻¹L; residuals and scores are the same quantities as in z.
//! 2. **Deviation from rest**: the stored state is δz = z − e·u_h, where e = (I − Ad)⁻¹Bd
//!    is the state at rest under a unit input and u_h the input held over the last
//!    interval. Then δz̄(k) = Ad·δẑ(k−1) + (Bd − e)·(u(k−1) − u_h) and
//!    ŷ(k) = C·δz̄ + (C·e + D)·u(k−1) + D·(u(k) − u(k−1)). An accelerometer's static gain
//!    C·e + D is zero, so the large, cancelling C·z and D·u of a belt drive (≈ 4·10⁴ · the
//!    cart's position on FLASHMan) never meet in single precision: only input increments
//!    and deviations do.
//! 3. **f32** storage and arithmetic, eight models per 256-bit register. The matrices'
//!    rounding (6·10⁻⁸ relative) is a model perturbation far below a grid step; the states'
//!    rounding is bounded by the observers' contraction.
//!
//! A slab past the cache (8 MiB and up) is streamed with prefetch requests a few blocks
//! ahead of the step (`Prefetch`), which halves a 50 000-model step here; they change no
//! result.
//!
//! T, T⁻¹ and e (f64) stay outside the streamed slab: they are read only where the bank
//! reads or sets a model's state (the selected or weighted candidates, the scheduled
//! command, a reset). Operation order is fixed and the same on every ISA, as in the f64
//! kernel, so results do not depend on the machine or the thread count; they differ from
//! the f64 kernel's in the last digits of single precision (the bank tests hold the
//! selections and payload estimates equal on the Chapter VI scenarios).
//!
//! What it does not do: the Bayesian likelihood score (its running sum outgrows single
//! precision; the f64 kernel does it), models without a static equilibrium (a rigid-body
//! mode: I − Ad is singular) or without a well-conditioned modal form, odd state counts.

use nalgebra::{DMatrix, DVector};

use super::packed::{LANES, MAX_OUTPUTS, MAX_STATES, for_blocks, padded_lanes, with_kernel_sizes};
use crate::linalg::BlockDiagonal;

/// Eight models' values of one entry, single precision.
#[repr(C, align(32))]
#[derive(Debug, Clone, Copy, PartialEq)]
struct Lanes([f32; LANES]);

const ZERO: Lanes = Lanes([0.0; LANES]);

/// Offsets (in `Lanes`) of each item inside a block.
#[derive(Debug, Clone, Copy)]
struct Layout {
    /// 2×2 blocks of Ad in ξ, four entries per block.
    ad: usize,
    /// T⁻¹(Bd − e).
    g: usize,
    /// C·T.
    c: usize,
    /// Static gain C·e + D.
    ds: usize,
    d: usize,
    lh: usize,
    ll: usize,
    zh: usize,
    zl: usize,
    score: usize,
    stride: usize,
}

impl Layout {
    fn new(n: usize, p: usize) -> Self {
        let ad = 0;
        let g = ad + 2 * n;
        let c = g + n;
        let ds = c + p * n;
        let d = ds + p;
        let lh = d + p;
        let ll = lh + n * p;
        let zh = ll + n * p;
        let zl = zh + n;
        let score = zl + n;
        Self {
            ad,
            g,
            c,
            ds,
            d,
            lh,
            ll,
            zh,
            zl,
            score,
            stride: score + 1,
        }
    }
}

/// One model as the compact kernel takes it.
pub(crate) struct CompactModel<'a> {
    /// Ad's block-diagonal form.
    pub form: &'a BlockDiagonal,
    /// e = (I − Ad)⁻¹Bd.
    pub equilibrium: &'a DVector<f64>,
    pub bd: &'a DVector<f64>,
    pub c: &'a DMatrix<f64>,
    pub d: &'a DVector<f64>,
    /// High-gain (state) observer gain, n × p.
    pub l_high: &'a DMatrix<f64>,
    /// Low-gain (scoring) observer gain, n × p.
    pub l_low: &'a DMatrix<f64>,
}

/// The per-sample inputs every model shares, in single precision.
struct Shared {
    n: usize,
    p: usize,
    layout: Layout,
    /// u(k−1) − u_h.
    du_prev: f32,
    /// u(k−1).
    u_prev: f32,
    /// u(k) − u(k−1).
    du: f32,
    y: [f32; MAX_OUTPUTS],
    inv_var: [f32; MAX_OUTPUTS],
    alpha: f32,
}

/// The bank's observers, compact.
#[derive(Clone)]
pub(crate) struct CompactBank {
    n: usize,
    p: usize,
    len: usize,
    layout: Layout,
    data: Vec<Lanes>,
    /// Per model, row-major: T (n²), T⁻¹ (n²), e (n).
    cold: Vec<f64>,
    /// The input the stored states deviate about (u_h).
    u_held: f64,
    arch: pulp::Arch,
    prefetch: Prefetch,
}

impl std::fmt::Debug for CompactBank {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CompactBank")
            .field("models", &self.len)
            .field("states", &self.n)
            .field("outputs", &self.p)
            .finish_non_exhaustive()
    }
}

impl CompactBank {
    /// Zeroed storage for `len` models of `n` (even) states and `p` outputs, at rest at
    /// input `u0` (the caller has checked the caps and the total size).
    pub fn new(len: usize, n: usize, p: usize, u0: f64) -> Self {
        debug_assert!(n <= MAX_STATES && p <= MAX_OUTPUTS && n.is_multiple_of(2) && len > 0);
        let layout = Layout::new(n, p);
        let lanes = len.div_ceil(LANES) * layout.stride;
        Self {
            n,
            p,
            len,
            layout,
            data: vec![ZERO; lanes],
            prefetch: Prefetch::for_slab(lanes * std::mem::size_of::<Lanes>()),
            cold: vec![0.0; len * Self::cold_stride(n)],
            u_held: u0,
            arch: pulp::Arch::new(),
        }
    }

    fn cold_stride(n: usize) -> usize {
        2 * n * n + n
    }

    /// Bytes per model: what a step streams through (single precision) and the f64
    /// transform kept beside it.
    pub fn bytes_per_model_for(n: usize, p: usize) -> usize {
        Layout::new(n, p).stride * std::mem::size_of::<f32>()
            + Self::cold_stride(n) * std::mem::size_of::<f64>()
    }

    fn with_padding(&self, i: usize) -> std::ops::Range<usize> {
        padded_lanes(i, self.len)
    }

    fn put(&mut self, i: usize, at: usize, v: f64) {
        let (base, lane) = (i / LANES * self.layout.stride, i % LANES);
        self.data[base + at].0[lane] = v as f32;
    }

    fn get(&self, i: usize, at: usize) -> f64 {
        f64::from(self.data[i / LANES * self.layout.stride + at].0[i % LANES])
    }

    /// Model `i`'s T, T⁻¹ and e.
    fn cold(&self, i: usize) -> (&[f64], &[f64], &[f64]) {
        let n = self.n;
        let c = &self.cold[i * Self::cold_stride(n)..(i + 1) * Self::cold_stride(n)];
        let (t, rest) = c.split_at(n * n);
        let (t_inv, e) = rest.split_at(n * n);
        (t, t_inv, e)
    }

    /// Row `r` of T⁻¹·x for model `i`, x given entry by entry: into modal coordinates.
    fn to_modal(&self, i: usize, r: usize, x: impl Fn(usize) -> f64) -> f64 {
        let (_, t_inv, _) = self.cold(i);
        let n = self.n;
        (0..n).map(|j| t_inv[r * n + j] * x(j)).sum()
    }

    /// Row `r` of T·ξ + e·u for model `i`: a deviation about input `u` back in z.
    fn to_physical(&self, i: usize, r: usize, xi: &[f64], u: f64) -> f64 {
        let (t, _, e) = self.cold(i);
        let n = self.n;
        let row = &t[r * n..(r + 1) * n];
        row.iter().zip(xi).fold(e[r] * u, |acc, (t, x)| acc + t * x)
    }

    /// Stores model `i` (shapes checked by the caller) in its modal coordinates.
    pub fn set_model(&mut self, i: usize, m: &CompactModel<'_>) {
        let (n, p, o) = (self.n, self.p, self.layout);
        let t = &m.form.t;
        let g = &m.form.t_inv * (m.bd - m.equilibrium);
        let c = m.c * t;
        let ds = m.c * m.equilibrium + m.d;
        let cold = Self::cold_stride(n);
        let slot = &mut self.cold[i * cold..(i + 1) * cold];
        for r in 0..n {
            for j in 0..n {
                slot[r * n + j] = t[(r, j)];
                slot[n * n + r * n + j] = m.form.t_inv[(r, j)];
            }
            slot[2 * n * n + r] = m.equilibrium[r];
        }
        for k in self.with_padding(i) {
            for (b, blk) in m.form.blocks.iter().enumerate() {
                for (j, v) in blk.iter().enumerate() {
                    self.put(k, o.ad + 4 * b + j, *v);
                }
            }
            for r in 0..n {
                self.put(k, o.g + r, g[r]);
            }
            for s in 0..p {
                for j in 0..n {
                    self.put(k, o.c + s * n + j, c[(s, j)]);
                }
                self.put(k, o.ds + s, ds[s]);
                self.put(k, o.d + s, m.d[s]);
            }
        }
        self.set_gains(i, m.l_high, m.l_low);
    }

    /// Replaces model `i`'s gains (given in z) by T⁻¹L, padding lanes included;
    /// allocation-free.
    pub fn set_gains(&mut self, i: usize, l_high: &DMatrix<f64>, l_low: &DMatrix<f64>) {
        let (n, p, o) = (self.n, self.p, self.layout);
        for (at, l) in [(o.lh, l_high), (o.ll, l_low)] {
            for r in 0..n {
                for s in 0..p {
                    let v = self.to_modal(i, r, |j| l[(j, s)]);
                    for k in self.with_padding(i) {
                        self.put(k, at + r * p + s, v);
                    }
                }
            }
        }
    }

    /// Sets both observers of model `i` to the state `z` (at the current time, in z) and
    /// its score to zero; allocation-free.
    pub fn reset_model(&mut self, i: usize, z: &DVector<f64>) {
        let (o, u_h) = (self.layout, self.u_held);
        for r in 0..self.n {
            let (_, _, e) = self.cold(i);
            let v = self.to_modal(i, r, |j| z[j] - e[j] * u_h);
            for k in self.with_padding(i) {
                self.put(k, o.zh + r, v);
                self.put(k, o.zl + r, v);
            }
        }
        for k in self.with_padding(i) {
            self.put(k, o.score, 0.0);
        }
    }

    /// Copies every model's score into `out` (length = models).
    pub fn scores_into(&self, out: &mut [f64]) {
        let (stride, at) = (self.layout.stride, self.layout.score);
        for (chunk, block) in out.chunks_mut(LANES).zip(self.data.chunks_exact(stride)) {
            for (o, v) in chunk.iter_mut().zip(&block[at].0) {
                *o = f64::from(*v);
            }
        }
    }

    /// Overwrites every model's score; padding lanes copy the last model.
    pub fn set_scores(&mut self, scores: &[f64]) {
        let at = self.layout.score;
        for (i, score) in scores.iter().enumerate().take(self.len) {
            for k in self.with_padding(i) {
                self.put(k, at, *score);
            }
        }
    }

    /// Model `i`'s high-gain state estimate (in z) into `out`: T·δξ + e·u_h.
    pub fn high_state_into(&self, i: usize, out: &mut [f64]) {
        let mut xi = [0.0; MAX_STATES];
        for (j, x) in xi.iter_mut().enumerate().take(self.n) {
            *x = self.get(i, self.layout.zh + j);
        }
        for (r, z) in out.iter_mut().enumerate().take(self.n) {
            *z = self.to_physical(i, r, &xi, self.u_held);
        }
    }

    /// Model `i`'s prediction ẑ(k+1|k) = Ad·ẑ + Bd·u of its high-gain observer, in z,
    /// entry by entry through `f(row, value)` (allocation-free).
    pub fn predict_high(&self, i: usize, u: f64, mut f: impl FnMut(usize, f64)) {
        let (n, o) = (self.n, self.layout);
        let du = u - self.u_held;
        let mut bar = [0.0; MAX_STATES];
        for b in 0..n / 2 {
            let (x0, x1) = (self.get(i, o.zh + 2 * b), self.get(i, o.zh + 2 * b + 1));
            let blk: [f64; 4] = std::array::from_fn(|j| self.get(i, o.ad + 4 * b + j));
            bar[2 * b] = blk[0] * x0 + blk[1] * x1 + self.get(i, o.g + 2 * b) * du;
            bar[2 * b + 1] = blk[2] * x0 + blk[3] * x1 + self.get(i, o.g + 2 * b + 1) * du;
        }
        for r in 0..n {
            f(r, self.to_physical(i, r, &bar, u));
        }
    }

    /// Advances every model one sample without a measurement (u(k−1) = `u_prev`): both
    /// observers take their open-loop prediction, scores unchanged. Scalar code (it runs
    /// only for a sample whose reading could not be used), allocation-free.
    pub fn coast(&mut self, u_prev: f64) {
        let (n, o) = (self.n, self.layout);
        let du = (u_prev - self.u_held) as f32;
        for block in self.data.chunks_exact_mut(o.stride) {
            for lane in 0..LANES {
                for z in [o.zh, o.zl] {
                    for b in 0..n / 2 {
                        let a = |j: usize| block[o.ad + 4 * b + j].0[lane];
                        let (x0, x1) = (block[z + 2 * b].0[lane], block[z + 2 * b + 1].0[lane]);
                        let y0 =
                            a(0).mul_add(x0, a(1).mul_add(x1, block[o.g + 2 * b].0[lane] * du));
                        let y1 =
                            a(2).mul_add(x0, a(3).mul_add(x1, block[o.g + 2 * b + 1].0[lane] * du));
                        block[z + 2 * b].0[lane] = y0;
                        block[z + 2 * b + 1].0[lane] = y1;
                    }
                }
            }
        }
        self.u_held = u_prev;
    }

    /// Steps every model for input u(k) (u(k−1) = `u_prev`) and measurement y(k); the
    /// sample has been checked. `pool` spreads blocks over its threads for large banks;
    /// the result is the same with or without it.
    pub fn step(
        &mut self,
        u_prev: f64,
        u: f64,
        y: &[f64],
        inv_var: &[f64],
        alpha: f64,
        pool: Option<&rayon::ThreadPool>,
    ) {
        let mut shared = Shared {
            n: self.n,
            p: self.p,
            layout: self.layout,
            du_prev: (u_prev - self.u_held) as f32,
            u_prev: u_prev as f32,
            du: (u - u_prev) as f32,
            y: [0.0; MAX_OUTPUTS],
            inv_var: [0.0; MAX_OUTPUTS],
            alpha: alpha as f32,
        };
        for (k, (y, w)) in y.iter().zip(inv_var).enumerate() {
            shared.y[k] = *y as f32;
            shared.inv_var[k] = *w as f32;
        }
        let arch = self.arch;
        for_blocks(&mut self.data, self.layout.stride, pool, |chunk| {
            arch.dispatch(Kernel {
                data: chunk,
                shared: &shared,
                prefetch: self.prefetch,
            })
        });
        self.u_held = u_prev;
    }
}

/// The kernel as a `pulp` SIMD task (compiled once per ISA with its target features).
struct Kernel<'a> {
    data: &'a mut [Lanes],
    shared: &'a Shared,
    prefetch: Prefetch,
}

/// Blocks ahead of the one being stepped whose memory is requested, and how often within a
/// block (every 4 `Lanes`: one request per 128 bytes, the pair of 64-byte lines the cores'
/// adjacent-line prefetchers fetch together), and the slab size from which it pays. Measured
/// on this project's 2-core EPYC VM (README, "Large banks"): 50 000 models 0.64–0.86 ms
/// against 0.85–1.34 ms without, 2–8 blocks ahead within noise of each other; below about
/// 8 MiB (≈ 22 000 FLASHMan models) the slab stays in cache and the requests cost 5–15 %.
const PREFETCH_BLOCKS_AHEAD: usize = 4;
const PREFETCH_EVERY_LANES: usize = 4;
const PREFETCH_MIN_BYTES: usize = 8 << 20;

/// Asks the cache for memory a few blocks ahead of the step: a large bank streams from
/// memory, and a block's arithmetic is long enough to hide the fetch of a later one, which
/// the hardware prefetchers alone did not (the step took about the sum of its arithmetic
/// and its memory time). Results do not change: a prefetch reads nothing into the program.
/// A no-op off x86-64 and for slabs that stay in cache.
#[derive(Debug, Clone, Copy)]
struct Prefetch {
    #[cfg(target_arch = "x86_64")]
    sse: Option<pulp::core_arch::x86::Sse>,
}

impl Prefetch {
    /// For a slab of `bytes`.
    fn for_slab(bytes: usize) -> Self {
        let wanted = bytes >= PREFETCH_MIN_BYTES;
        #[cfg(not(target_arch = "x86_64"))]
        let _ = wanted;
        Self {
            #[cfg(target_arch = "x86_64")]
            sse: pulp::core_arch::x86::Sse::try_new().filter(|_| wanted),
        }
    }

    /// Requests the memory of `data[from..to]` (clamped to `data`).
    #[inline(always)]
    fn request(self, data: &[Lanes], from: usize, to: usize) {
        #[cfg(target_arch = "x86_64")]
        if let Some(sse) = self.sse {
            let lanes = data.get(from..to.min(data.len())).unwrap_or(&[]);
            for chunk in lanes.chunks(PREFETCH_EVERY_LANES) {
                sse._mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(chunk.as_ptr().cast::<i8>());
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (data, from, to);
    }
}

impl pulp::WithSimd for Kernel<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let s = self.shared;
        // Common sizes get their own copy with constant dimensions (the loops unroll);
        // same operations in the same order as the general copy.
        macro_rules! sizes {
            ($(($n:literal, $p:literal)),*) => {
                match (s.n, s.p) {
                    $(($n, $p) => for i in 0..self.data.len() / s.layout.stride {
                        let b = block_after_prefetch(self.data, i, s.layout.stride, self.prefetch);
                        step_block(b, s, $n, $p);
                    },)*
                    (n, p) => for i in 0..self.data.len() / s.layout.stride {
                        let b = block_after_prefetch(self.data, i, s.layout.stride, self.prefetch);
                        step_block(b, s, n, p);
                    },
                }
            };
        }
        with_kernel_sizes!(sizes);
    }
}

/// Block `i` (`stride` lanes) of `data`, after requesting the memory of the block
/// [`PREFETCH_BLOCKS_AHEAD`] later. (A plain call in the kernel's loop, not a closure it
/// passes: a closure is not compiled with the kernel's target features unless inlined.)
#[inline(always)]
fn block_after_prefetch(
    data: &mut [Lanes],
    i: usize,
    stride: usize,
    prefetch: Prefetch,
) -> &mut [Lanes] {
    let (through, later) = data.split_at_mut((i + 1) * stride);
    let ahead = (PREFETCH_BLOCKS_AHEAD - 1) * stride;
    prefetch.request(later, ahead, ahead + stride);
    &mut through[i * stride..]
}

/// a·b + c per lane, fused (the same bits on every ISA).
#[inline(always)]
fn fma(a: &Lanes, b: &Lanes, c: &Lanes) -> Lanes {
    let mut out = ZERO;
    for l in 0..LANES {
        out.0[l] = a.0[l].mul_add(b.0[l], c.0[l]);
    }
    out
}

/// a·x per lane.
#[inline(always)]
fn scale(a: &Lanes, x: f32) -> Lanes {
    let mut out = ZERO;
    for l in 0..LANES {
        out.0[l] = a.0[l] * x;
    }
    out
}

/// One block's step: δz̄ = Ad·δẑ + g·Δu(k−1) per 2×2 block, r = y − ds·u(k−1) − D·Δu(k)
/// − C·δz̄, δẑ = δz̄ + L·r for both observers, J ← J + α(Σ r_low²/σ² − J).
#[inline(always)]
fn step_block(b: &mut [Lanes], s: &Shared, n: usize, p: usize) {
    let o = s.layout;
    let (params, state) = b.split_at_mut(o.zh);
    let (zh, rest) = state.split_at_mut(n);
    let (zl, score) = rest.split_at_mut(n);
    let (ad, g) = (&params[o.ad..o.ad + 2 * n], &params[o.g..o.g + n]);
    let mut bar_h = [ZERO; MAX_STATES];
    let mut bar_l = [ZERO; MAX_STATES];
    for k in 0..n / 2 {
        let (i, j) = (2 * k, 2 * k + 1);
        let blk = &ad[4 * k..4 * k + 4];
        let (g0, g1) = (scale(&g[i], s.du_prev), scale(&g[j], s.du_prev));
        bar_h[i] = fma(&blk[0], &zh[i], &fma(&blk[1], &zh[j], &g0));
        bar_h[j] = fma(&blk[2], &zh[i], &fma(&blk[3], &zh[j], &g1));
        bar_l[i] = fma(&blk[0], &zl[i], &fma(&blk[1], &zl[j], &g0));
        bar_l[j] = fma(&blk[2], &zl[i], &fma(&blk[3], &zl[j], &g1));
    }
    let c = &params[o.c..o.c + p * n];
    let (ds, d) = (&params[o.ds..o.ds + p], &params[o.d..o.d + p]);
    let mut res_h = [ZERO; MAX_OUTPUTS];
    let mut res_l = [ZERO; MAX_OUTPUTS];
    for k in 0..p {
        let row = &c[k * n..(k + 1) * n];
        // ŷ = ds·u(k−1) + D·Δu(k) + C·δz̄ (the first two shared by both observers),
        // r = y − ŷ.
        let base = fma(&ds[k], &Lanes([s.u_prev; LANES]), &scale(&d[k], s.du));
        let (mut yh, mut yl) = (base, base);
        for (cv, (bh, bl)) in row.iter().zip(bar_h.iter().zip(&bar_l)) {
            yh = fma(cv, bh, &yh);
            yl = fma(cv, bl, &yl);
        }
        for l in 0..LANES {
            res_h[k].0[l] = s.y[k] - yh.0[l];
            res_l[k].0[l] = s.y[k] - yl.0[l];
        }
    }
    let (lh, ll) = (&params[o.lh..o.lh + n * p], &params[o.ll..o.ll + n * p]);
    for r in 0..n {
        let (mut ah, mut al) = (bar_h[r], bar_l[r]);
        for k in 0..p {
            ah = fma(&lh[r * p + k], &res_h[k], &ah);
            al = fma(&ll[r * p + k], &res_l[k], &al);
        }
        zh[r] = ah;
        zl[r] = al;
    }
    let mut e = ZERO;
    for (r, w) in res_l[..p].iter().zip(&s.inv_var) {
        e = fma(&scale(r, *w), r, &e);
    }
    let sc = &mut score[0];
    for l in 0..LANES {
        sc.0[l] = s.alpha.mul_add(e.0[l] - sc.0[l], sc.0[l]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_block_is_taken_once_in_order_with_requests_past_the_end_harmless() {
        // Ten blocks of three `Lanes`, the prefetch requests on (as for a large slab) and
        // reaching past the slab's end for the last blocks: each block taken once, whole,
        // in order, and nothing else touched.
        let stride = 3;
        let mut data = vec![ZERO; 10 * stride];
        let prefetch = Prefetch::for_slab(PREFETCH_MIN_BYTES);
        for i in 0..data.len() / stride {
            let block = block_after_prefetch(&mut data, i, stride, prefetch);
            assert_eq!(block.len(), stride);
            block[0].0[0] += (i + 1) as f32;
        }
        for (i, block) in data.chunks(stride).enumerate() {
            assert_eq!(block[0].0[0], (i + 1) as f32, "block {i}");
            assert!(block[1..].iter().all(|l| *l == ZERO));
        }
    }
}
