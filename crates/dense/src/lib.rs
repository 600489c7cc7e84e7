//! `skyhook-dense`: the frozen ensemble's dense layers, `act(x · W + b)`, on the widest vector
//! unit this CPU has.
//!
//! Two kernels, chosen at run time by [`Kernel::detect`]:
//! - [`Kernel::Avx2Fma`], written here with `std::arch` for x86-64 with AVX2 and FMA (Intel
//!   since Haswell, AMD since Zen): the weights are packed once into column panels of
//!   [`PANEL`] floats, `k`-major, and a 5-row × 16-column register tile runs down the inner
//!   dimension, then adds the bias and applies SiLU before the tile leaves the registers. No
//!   packing per call, no second pass over the activations. Ten accumulators: two FMA pipes of
//!   latency 4 need at least eight in flight. (A 6-row tile built at opt-level 2 had LLVM
//!   spill accumulators to the stack inside the inner loop, 64 ms a plan; at the opt-level 3
//!   this crate is built with, 5 and 6 rows measure the same, 29.1 and 28.6 ms.)
//! - [`Kernel::Portable`], everywhere else (and on request): the `gemm` crate's product with a
//!   scalar epilogue. Pure Rust, so the build needs nothing new where AVX2 is absent.
//!
//! Both read only the input columns in `columns` (a list of ranges), so a caller that knows
//! the other columns' share of the first layer (the planner's real past, the same in every
//! row) passes it in the bias instead. The frozen ensemble's tests check both kernels against
//! burn's forward pass.

// The kernels are `std::arch` intrinsics and `gemm` on raw pointers: unsafe by nature, each
// block with the argument that makes it sound (the workspace denies unsafe code elsewhere).
#![allow(unsafe_code)]

use std::ops::Range;

use gemm::{gemm, Parallelism};

/// Columns per packed weight panel: two AVX2 registers of f32.
pub const PANEL: usize = 16;

/// Which code computes the dense layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// Hand-written AVX2 + FMA register tiles over pre-packed weights (x86-64).
    Avx2Fma,
    /// The `gemm` crate's product and a scalar epilogue; runs on any CPU.
    Portable,
}

impl Kernel {
    /// The fastest kernel this CPU runs.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return Kernel::Avx2Fma;
        }
        Kernel::Portable
    }

    /// Whether this CPU can run the kernel.
    pub fn available(self) -> bool {
        match self {
            Kernel::Portable => true,
            Kernel::Avx2Fma => Kernel::detect() == Kernel::Avx2Fma,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx2Fma => "avx2-fma",
            Kernel::Portable => "portable",
        }
    }
}

/// The activation applied in a layer's epilogue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// x · σ(x) (swish), the hidden layers'.
    Silu,
    /// None, the output layer's.
    Identity,
}

/// One layer of every member, in the two layouts the kernels read.
#[derive(Debug, Clone)]
pub struct DenseLayer {
    pub d_in: usize,
    pub d_out: usize,
    /// `[members][d_in][d_out]`, row-major (the portable kernel, the backward pass).
    pub weight: Vec<f32>,
    /// `[members][d_out]`.
    pub bias: Vec<f32>,
    /// `[members][panels][d_in][PANEL]`, zero beyond `d_out`.
    packed: Vec<f32>,
    /// `[members][panels · PANEL]`, zero beyond `d_out`.
    padded_bias: Vec<f32>,
}

impl DenseLayer {
    pub fn new(d_in: usize, d_out: usize, weight: Vec<f32>, bias: Vec<f32>) -> Self {
        let members = bias.len() / d_out.max(1);
        assert_eq!(
            weight.len(),
            members * d_in * d_out,
            "weights of the wrong size"
        );
        let panels = d_out.div_ceil(PANEL);
        let mut packed = vec![0.0; members * panels * d_in * PANEL];
        let mut padded_bias = vec![0.0; members * panels * PANEL];
        for m in 0..members {
            for k in 0..d_in {
                for j in 0..d_out {
                    let (p, c) = (j / PANEL, j % PANEL);
                    packed[((m * panels + p) * d_in + k) * PANEL + c] =
                        weight[(m * d_in + k) * d_out + j];
                }
            }
            padded_bias[m * panels * PANEL..][..d_out]
                .copy_from_slice(&bias[m * d_out..(m + 1) * d_out]);
        }
        Self {
            d_in,
            d_out,
            weight,
            bias,
            packed,
            padded_bias,
        }
    }

    /// Column panels of the output; an output row holds `panels() · PANEL` floats.
    pub fn panels(&self) -> usize {
        self.d_out.div_ceil(PANEL)
    }

    /// Width of an output row in the buffers the kernels write (`d_out` rounded up to a panel).
    pub fn padded_width(&self) -> usize {
        self.panels() * PANEL
    }

    pub fn member_weight(&self, m: usize) -> &[f32] {
        &self.weight[m * self.d_in * self.d_out..(m + 1) * self.d_in * self.d_out]
    }

    /// Members of the ensemble the layer holds.
    pub fn members(&self) -> usize {
        self.bias.len() / self.d_out.max(1)
    }

    /// Member `m`'s bias, zero-padded to [`Self::padded_width`].
    pub fn member_padded_bias(&self, m: usize) -> &[f32] {
        let w = self.padded_width();
        &self.padded_bias[m * w..(m + 1) * w]
    }

    /// `bias + Σ_{k ∈ columns} x[k] · W[k][..]` for member `m`, padded: the share of the
    /// input columns a later call leaves out, folded into its bias.
    pub fn fold_into_bias(&self, m: usize, x: &[f32], columns: Range<usize>, out: &mut [f32]) {
        assert!(columns.end <= self.d_in && x.len() >= columns.end);
        let w = self.member_weight(m);
        out[..self.padded_width()].copy_from_slice(self.member_padded_bias(m));
        for k in columns {
            let row = &w[k * self.d_out..(k + 1) * self.d_out];
            for (o, wk) in out.iter_mut().zip(row) {
                *o += x[k] * wk;
            }
        }
    }

    /// `out[r][..padded_width] = act(Σ_{k ∈ columns} x[r·x_stride + k] · W[k][..] + bias)` for
    /// member `m` and each of `rows` rows; `bias` is padded (by default the layer's own).
    ///
    /// # Panics
    ///
    /// When a buffer is too short for what it is asked to hold, a column range is outside the
    /// layer's inputs, `m` is not a member, or a stride is so large that the end of the rows
    /// cannot be represented: every offset the kernels form is checked here, so none reads or
    /// writes outside the slices.
    #[allow(clippy::too_many_arguments)]
    pub fn apply(
        &self,
        kernel: Kernel,
        m: usize,
        x: &[f32],
        x_stride: usize,
        rows: usize,
        columns: &[Range<usize>],
        bias: Option<&[f32]>,
        activation: Activation,
        out: &mut [f32],
        out_stride: usize,
    ) {
        let width = self.padded_width();
        assert!(m < self.members(), "member {m} of {}", self.members());
        let bias = bias.unwrap_or_else(|| self.member_padded_bias(m));
        assert!(
            bias.len() >= width,
            "a bias of {} for {width} columns",
            bias.len()
        );
        assert!(
            out_stride >= width,
            "output rows of {out_stride} for {width} columns"
        );
        assert!(columns
            .iter()
            .all(|c| c.start <= c.end && c.end <= self.d_in));
        // The portable kernel hands the strides to `gemm` as `isize`.
        assert!(
            isize::try_from(x_stride).is_ok() && isize::try_from(out_stride).is_ok(),
            "strides {x_stride} and {out_stride} do not fit an isize"
        );
        if rows == 0 {
            return;
        }
        let last_column = columns.iter().map(|c| c.end).max().unwrap_or(0);
        assert!(
            block_end(rows, x_stride, last_column).is_some_and(|end| end <= x.len()),
            "an input of {} values for {rows} rows of stride {x_stride} and {last_column} columns",
            x.len()
        );
        assert!(
            block_end(rows, out_stride, width).is_some_and(|end| end <= out.len()),
            "an output of {} values for {rows} rows of stride {out_stride} and {width} columns",
            out.len()
        );
        match kernel {
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2Fma if Kernel::Avx2Fma.available() => {
                let panels = self.panels();
                // `m < members` (asserted), so this is inside `packed`: members × panels ×
                // d_in × PANEL floats were allocated for it.
                let panel_floats = panels * self.d_in * PANEL;
                let packed = &self.packed[m * panel_floats..][..panel_floats];
                // SAFETY: AVX2 and FMA are present (`available` checked above). The pointers
                // meet `avx2::dense`'s contract by the assertions above: `x` holds rows
                // `r < rows` of stride `x_stride` up to column `last_column`, the largest end
                // of `columns`, each `≤ d_in`; `out` holds `rows` rows of stride `out_stride ≥
                // width = panels · PANEL`; `bias` holds `width` floats; `packed` holds
                // `panels · d_in · PANEL`; the output does not alias the inputs (a `&mut`
                // beside shared slices).
                unsafe {
                    avx2::dense(
                        x.as_ptr(),
                        x_stride,
                        rows,
                        packed.as_ptr(),
                        self.d_in,
                        panels,
                        columns,
                        bias.as_ptr(),
                        activation == Activation::Silu,
                        out.as_mut_ptr(),
                        out_stride,
                    )
                }
            }
            _ => self.apply_portable(
                m, x, x_stride, rows, columns, bias, activation, out, out_stride,
            ),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn apply_portable(
        &self,
        m: usize,
        x: &[f32],
        x_stride: usize,
        rows: usize,
        columns: &[Range<usize>],
        bias: &[f32],
        activation: Activation,
        out: &mut [f32],
        out_stride: usize,
    ) {
        let (d_out, w) = (self.d_out, self.member_weight(m));
        let mut first = true;
        for c in columns.iter().filter(|c| !c.is_empty()) {
            // SAFETY: `apply` checked that lhs covers `rows` rows at stride `x_stride` from
            // column `c.start` to `c.end ≤ d_in`, that dst covers `rows` rows of `d_out ≤
            // out_stride` floats at stride `out_stride`, and that both strides fit an isize;
            // rhs is rows `c` of member `m`'s `d_in × d_out` weights; dst is a `&mut` and does
            // not alias them.
            unsafe {
                gemm(
                    rows,
                    d_out,
                    c.len(),
                    out.as_mut_ptr(),
                    1,
                    out_stride as isize,
                    !first,
                    x.as_ptr().add(c.start),
                    1,
                    x_stride as isize,
                    w.as_ptr().add(c.start * d_out),
                    1,
                    d_out as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    Parallelism::None,
                );
            }
            first = false;
        }
        for row in out.chunks_mut(out_stride).take(rows) {
            if first {
                row[..d_out].iter_mut().for_each(|v| *v = 0.0);
            }
            for (v, b) in row[..d_out].iter_mut().zip(bias) {
                *v += b;
                if activation == Activation::Silu {
                    *v /= 1.0 + exp_approx(-*v);
                }
            }
            row[d_out..self.padded_width()]
                .iter_mut()
                .for_each(|v| *v = 0.0);
        }
    }
}

/// Where `rows` rows of `stride` floats end when each row uses its first `width`:
/// `(rows − 1) · stride + width`, or `None` when that does not fit a `usize` (a stride a
/// plain product would wrap, passing a length check it should fail). `rows ≥ 1`.
fn block_end(rows: usize, stride: usize, width: usize) -> Option<usize> {
    rows.checked_sub(1)?.checked_mul(stride)?.checked_add(width)
}

/// The f32 multiply-add rate one core of this CPU reaches with the widest vectors the chosen
/// kernel uses and no memory traffic (12 independent chains, as the register tile has),
/// GFLOP/s over about `millis` ms: the ceiling a kernel's throughput is measured against.
/// `None` where the kernel has no vector peak to measure (the portable one).
pub fn fma_peak_gflops(kernel: Kernel, millis: u64) -> Option<f64> {
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma if kernel.available() => {
            let started = std::time::Instant::now();
            let mut flops = 0.0;
            let mut sink = 0.0;
            while started.elapsed().as_millis() < u128::from(millis) {
                // SAFETY: AVX2 and FMA are present (`available` checked above); the function
                // touches no memory but its own locals.
                sink += unsafe { avx2::fma_chains(1 << 20) };
                // 12 chains × 8 lanes × 2 flops per iteration.
                flops += (1u64 << 20) as f64 * 12.0 * 8.0 * 2.0;
            }
            std::hint::black_box(sink);
            Some(flops / started.elapsed().as_secs_f64() / 1e9)
        }
        _ => None,
    }
}

/// e^x for x in f32 range, branch-free so loops over slices vectorise: Cephes' `expf`
/// (range reduction by ln 2 to |r| ≤ ln 2 / 2, degree-5 polynomial, about 1 ulp) with the
/// exponent built from bits. Inputs are clamped to ±87 (e^±87 is near f32's limits). The AVX2
/// kernel computes the same polynomial eight lanes at a time.
#[inline(always)]
pub fn exp_approx(x: f32) -> f32 {
    let x = x.clamp(-87.0, 87.0);
    // Round to nearest by the 1.5·2²³ trick (no `floor` call, which baseline x86-64 lacks as
    // an instruction and would stop the loop vectorising).
    const ROUND: f32 = 12_582_912.0;
    let n = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = x - n * EXP_LN2_HI + n * EXP_LN2_LO;
    let p =
        ((((EXP_P[0] * r + EXP_P[1]) * r + EXP_P[2]) * r + EXP_P[3]) * r + EXP_P[4]) * r + EXP_P[5];
    let y = p * r * r + r + 1.0;
    y * f32::from_bits(((n as i32).wrapping_add(127) as u32) << 23)
}

/// ln 2 split in two so that n · ln 2 is exact to f32 precision (Cephes).
const EXP_LN2_HI: f32 = 0.693_359_4;
const EXP_LN2_LO: f32 = 2.121_944_4e-4;
/// Cephes' `expf` polynomial, highest degree first.
const EXP_P: [f32; 6] = [
    1.987_569_1e-4,
    1.398_199_9e-3,
    8.333_452e-3,
    4.166_579_6e-2,
    1.666_666_5e-1,
    0.5,
];

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    use std::ops::Range;

    use super::{EXP_LN2_HI, EXP_LN2_LO, EXP_P, PANEL};

    /// Rows per register tile.
    const TILE_ROWS: usize = 5;

    /// [`super::DenseLayer::apply`] on raw pointers: for each panel `p < panels` and row
    /// `r < rows`, `out[r·out_stride + p·PANEL ..][..PANEL] = act(Σ_{k ∈ columns}
    /// x[r·x_stride + k] · packed[(p·d_in + k)·PANEL ..][..PANEL] + bias[p·PANEL ..][..PANEL])`.
    ///
    /// # Safety
    ///
    /// The CPU has AVX2 and FMA. `x` is valid for reads of `(rows − 1)·x_stride + e` floats,
    /// `e` the largest end of `columns`, and every range of `columns` is within `0..d_in`;
    /// `packed` for `panels · d_in · PANEL` floats; `bias` for `panels · PANEL`; `out` for
    /// writes of `(rows − 1)·out_stride + panels · PANEL` floats, not overlapping the others.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn dense(
        x: *const f32,
        x_stride: usize,
        rows: usize,
        packed: *const f32,
        d_in: usize,
        panels: usize,
        columns: &[Range<usize>],
        bias: *const f32,
        silu: bool,
        out: *mut f32,
        out_stride: usize,
    ) {
        // Panel by panel, rows inside: a panel (d_in × 16 floats, 13 KB at 200 inputs) stays in
        // L1 while the rows' inputs stream past it. The products below cannot wrap: each is
        // an offset inside a buffer the caller vouches for, and a buffer's length fits a usize.
        for p in 0..panels {
            // SAFETY: `p < panels`, so `p·d_in·PANEL` and `p·PANEL` are inside `packed` and
            // `bias` (the contract).
            let (w, b) = unsafe {
                (
                    packed.add(p.wrapping_mul(d_in).wrapping_mul(PANEL)),
                    bias.add(p.wrapping_mul(PANEL)),
                )
            };
            let mut r = 0;
            while r < rows {
                let n = (rows - r).min(TILE_ROWS);
                // SAFETY: `r < rows`: row `r` starts inside `x` and `out`, column `p·PANEL`
                // of it inside `out` (the contract).
                let (x, o) = unsafe {
                    (
                        x.add(r.wrapping_mul(x_stride)),
                        out.add(r.wrapping_mul(out_stride))
                            .add(p.wrapping_mul(PANEL)),
                    )
                };
                // SAFETY: the CPU features are the caller's; rows `r .. r + n ≤ rows` from
                // `x` and `o`, panel `p` of `packed` and its `PANEL` bias floats are inside
                // the buffers, which is `tile`'s contract for `n` rows.
                unsafe {
                    match n {
                        5 => tile::<5>(x, x_stride, w, columns, b, silu, o, out_stride),
                        4 => tile::<4>(x, x_stride, w, columns, b, silu, o, out_stride),
                        3 => tile::<3>(x, x_stride, w, columns, b, silu, o, out_stride),
                        2 => tile::<2>(x, x_stride, w, columns, b, silu, o, out_stride),
                        _ => tile::<1>(x, x_stride, w, columns, b, silu, o, out_stride),
                    }
                }
                r = r.wrapping_add(n);
            }
        }
    }

    /// `iterations` rounds of 12 independent 8-lane FMAs; returns a sum so none is dropped.
    ///
    /// # Safety
    ///
    /// The CPU has AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn fma_chains(iterations: u64) -> f32 {
        let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        let mut acc = [_mm256_set1_ps(1.0); 12];
        for _ in 0..iterations {
            for v in acc.iter_mut() {
                *v = _mm256_fmadd_ps(*v, a, b);
            }
        }
        let mut total = _mm256_setzero_ps();
        for v in acc {
            total = _mm256_add_ps(total, v);
        }
        let mut lanes = [0.0f32; 8];
        // SAFETY: `lanes` holds the 8 floats stored.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), total) };
        lanes.iter().sum()
    }

    /// `R` rows × one panel: the accumulators live in registers for the whole inner loop.
    ///
    /// # Safety
    ///
    /// The CPU has AVX2 and FMA. `x` is valid for reads of `(R − 1)·x_stride + e` floats, `e`
    /// the largest end of `columns`; `panel` for `e · PANEL` floats; `bias` for `PANEL`; `out`
    /// for writes of `(R − 1)·out_stride + PANEL` floats, not overlapping the others.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize>(
        x: *const f32,
        x_stride: usize,
        panel: *const f32,
        columns: &[Range<usize>],
        bias: *const f32,
        silu: bool,
        out: *mut f32,
        out_stride: usize,
    ) {
        let mut lo = [_mm256_setzero_ps(); R];
        let mut hi = [_mm256_setzero_ps(); R];
        // Row offsets once, and pointers stepped through the loop: index arithmetic inside it
        // would carry the dev profile's overflow checks, whose branches cost registers (the
        // accumulators spilled to the stack) and half the speed.
        let offsets: [usize; R] = std::array::from_fn(|i| i.wrapping_mul(x_stride));
        for c in columns {
            // SAFETY: column `c.start < e` starts inside `x` and inside `panel` (the contract).
            let (mut w, mut xk) =
                unsafe { (panel.add(c.start.wrapping_mul(PANEL)), x.add(c.start)) };
            for _ in 0..c.end.wrapping_sub(c.start) {
                // SAFETY: `w` is column `k < e` of the panel, `PANEL` = 16 floats; `xk` is
                // column `k` of row 0, and `offsets[i] = i·x_stride`, `i < R`, keeps row `i`'s
                // column `k` inside `x`; stepping by a column stays inside until `k = e`.
                unsafe {
                    let w_lo = _mm256_loadu_ps(w);
                    let w_hi = _mm256_loadu_ps(w.add(8));
                    for i in 0..R {
                        let a = _mm256_broadcast_ss(&*xk.add(offsets[i]));
                        lo[i] = _mm256_fmadd_ps(a, w_lo, lo[i]);
                        hi[i] = _mm256_fmadd_ps(a, w_hi, hi[i]);
                    }
                    w = w.add(PANEL);
                    xk = xk.add(1);
                }
            }
        }
        // SAFETY: `bias` holds `PANEL` = 16 floats (the contract).
        let (b_lo, b_hi) = unsafe { (_mm256_loadu_ps(bias), _mm256_loadu_ps(bias.add(8))) };
        for i in 0..R {
            let (mut v_lo, mut v_hi) = (_mm256_add_ps(lo[i], b_lo), _mm256_add_ps(hi[i], b_hi));
            if silu {
                v_lo = swish(v_lo);
                v_hi = swish(v_hi);
            }
            // SAFETY: row `i < R` of `out` holds `PANEL` = 16 floats from `i·out_stride`.
            unsafe {
                let o = out.add(i.wrapping_mul(out_stride));
                _mm256_storeu_ps(o, v_lo);
                _mm256_storeu_ps(o.add(8), v_hi);
            }
        }
    }

    /// x · σ(x) = x / (1 + e^{−x}).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn swish(x: __m256) -> __m256 {
        let one = _mm256_set1_ps(1.0);
        _mm256_div_ps(
            x,
            _mm256_add_ps(one, exp(_mm256_sub_ps(_mm256_setzero_ps(), x))),
        )
    }

    /// [`super::exp_approx`], eight lanes.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn exp(x: __m256) -> __m256 {
        let x = _mm256_min_ps(
            _mm256_max_ps(x, _mm256_set1_ps(-87.0)),
            _mm256_set1_ps(87.0),
        );
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
        );
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_HI), x);
        let r = _mm256_fmadd_ps(n, _mm256_set1_ps(EXP_LN2_LO), r);
        let mut p = _mm256_set1_ps(EXP_P[0]);
        for c in &EXP_P[1..] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(*c));
        }
        let one = _mm256_set1_ps(1.0);
        let y = _mm256_fmadd_ps(p, _mm256_mul_ps(r, r), _mm256_add_ps(r, one));
        let scale = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
            _mm256_cvtps_epi32(n),
            _mm256_set1_epi32(127),
        )));
        _mm256_mul_ps(y, scale)
    }
}

#[cfg(test)]
#[allow(clippy::single_range_in_vec_init)] // one range is a valid list of column ranges
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// The layer in f64, one element at a time: what both kernels must agree with.
    fn reference(
        layer: &DenseLayer,
        m: usize,
        x: &[f32],
        rows: usize,
        cols: &[Range<usize>],
    ) -> Vec<f64> {
        let mut out = Vec::new();
        for r in 0..rows {
            for j in 0..layer.d_out {
                let mut v = f64::from(layer.bias[m * layer.d_out + j]);
                for k in cols.iter().flat_map(|c| c.clone()) {
                    v += f64::from(x[r * layer.d_in + k])
                        * f64::from(layer.member_weight(m)[k * layer.d_out + j]);
                }
                out.push(v / (1.0 + (-v).exp()));
            }
        }
        out
    }

    #[test]
    fn exp_approx_is_within_two_ulps_over_the_range_used() {
        for i in -8700..=8700 {
            let x = i as f32 * 0.01;
            let (got, want) = (exp_approx(x), x.exp());
            assert!(
                (got - want).abs() <= 2.5e-7 * want,
                "exp({x}) = {got}, want {want}"
            );
        }
    }

    #[test]
    fn both_kernels_compute_the_layer_over_any_column_ranges_and_row_counts() {
        // 37 outputs: two full panels and a partial one; 1..=13 rows: every tile height.
        let (members, d_in, d_out) = (2, 23, 37);
        let layer = DenseLayer::new(
            d_in,
            d_out,
            random(members * d_in * d_out, 1),
            random(members * d_out, 2),
        );
        let column_sets: [&[Range<usize>]; 3] = [&[0..d_in], &[0..5, 20..23], &[]];
        for kernel in [Kernel::Avx2Fma, Kernel::Portable] {
            if !kernel.available() {
                continue;
            }
            for rows in 1..=13 {
                let x = random(rows * d_in, 3 + rows as u64);
                for cols in column_sets {
                    let stride = layer.padded_width();
                    let mut out = vec![f32::NAN; rows * stride];
                    layer.apply(
                        kernel,
                        1,
                        &x,
                        d_in,
                        rows,
                        cols,
                        None,
                        Activation::Silu,
                        &mut out,
                        stride,
                    );
                    let want = reference(&layer, 1, &x, rows, cols);
                    for r in 0..rows {
                        for j in 0..d_out {
                            let (got, want) = (out[r * stride + j], want[r * d_out + j]);
                            // f32 sums of ≤ 24 terms of size ≤ 1: within 24 ulps of 24.
                            assert!(
                                (f64::from(got) - want).abs() <= 1e-5,
                                "{kernel:?}, {rows} rows, columns {cols:?}: [{r}][{j}] = {got}, want {want}"
                            );
                        }
                        assert!(out[r * stride + d_out..(r + 1) * stride]
                            .iter()
                            .all(|v| *v == 0.0));
                    }
                }
            }
        }
    }

    /// A stride whose product with the rows wraps a `usize` would pass a plain length check
    /// (`(rows − 1) · stride + columns` wraps to a small number) and send the kernel far
    /// outside the input: it is refused before any kernel runs, on every kernel.
    #[test]
    fn a_stride_that_wraps_is_refused_not_read() {
        let layer = DenseLayer::new(4, 16, random(4 * 16, 8), random(16, 9));
        // Fits an isize (as the portable kernel needs), yet (3 − 1) · (2^63 − 1) + 4 wraps to
        // 2: a plain product would pass the length check with 4 floats of input.
        let wrapping = isize::MAX as usize;
        assert_eq!(2usize.wrapping_mul(wrapping).wrapping_add(4), 2);
        for kernel in [Kernel::Avx2Fma, Kernel::Portable] {
            if !kernel.available() {
                continue;
            }
            let refused = std::panic::catch_unwind(|| {
                let mut out = vec![0.0; 3 * 16];
                layer.apply(
                    kernel,
                    0,
                    &[0.0; 4],
                    wrapping,
                    3,
                    &[0..4],
                    None,
                    Activation::Identity,
                    &mut out,
                    16,
                );
            })
            .expect_err("a wrapping stride must be refused");
            let message = refused
                .downcast_ref::<String>()
                .map(String::as_str)
                .unwrap_or_default();
            assert!(message.contains("of stride"), "{kernel:?}: {message}");
        }
        // A member past the ensemble is refused the same way.
        let past = std::panic::catch_unwind(|| {
            let mut out = vec![0.0; 16];
            layer.apply(
                Kernel::detect(),
                1,
                &[0.0; 4],
                4,
                1,
                &[0..4],
                None,
                Activation::Identity,
                &mut out,
                16,
            );
        });
        assert!(past.is_err(), "member 1 of 1 must be refused");
    }

    #[test]
    fn a_share_folded_into_the_bias_equals_reading_its_columns() {
        let (d_in, d_out) = (30, 20);
        let layer = DenseLayer::new(d_in, d_out, random(d_in * d_out, 4), random(d_out, 5));
        let rows = 7;
        // Columns 10..25 the same in every row, as the planner's real past is.
        let mut x = random(rows * d_in, 6);
        let shared = random(d_in, 7);
        for row in x.chunks_exact_mut(d_in) {
            row[10..25].copy_from_slice(&shared[10..25]);
        }
        let width = layer.padded_width();
        let mut folded = vec![0.0; width];
        layer.fold_into_bias(0, &shared, 10..25, &mut folded);
        let kernel = Kernel::detect();
        let (mut full, mut split) = (vec![0.0; rows * width], vec![0.0; rows * width]);
        layer.apply(
            kernel,
            0,
            &x,
            d_in,
            rows,
            &[0..d_in],
            None,
            Activation::Identity,
            &mut full,
            width,
        );
        layer.apply(
            kernel,
            0,
            &x,
            d_in,
            rows,
            &[0..10, 25..30],
            Some(&folded),
            Activation::Identity,
            &mut split,
            width,
        );
        for (a, b) in full.iter().zip(&split) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "{a} vs {b}");
        }
    }
}
