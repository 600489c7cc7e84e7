//! The trained ensemble with θ frozen, on plain f32 matrices: forward passes for prediction
//! and planning, and the gradient of the Gaussian NLL with respect to chosen input columns
//! (the latent z) for test-time inference. Weights are exported once from the burn module;
//! a test checks this path against burn's forward and autodiff to 1e-5.
//!
//! Why not burn here: per-op overhead dominates these small batched products (a 5 × 4×200
//! forward of 250 rows took 9 ms in burn's `flex` backend against ~1.5 ms here), and test-time
//! inference runs many small steps. Products go through the `gemm` crate, one member per
//! rayon task.

use std::ops::Range;

use gemm::{gemm, Parallelism};
use rayon::prelude::*;

use crate::net::EnsembleNet;
use skyhook_dense::{exp_approx, Activation, DenseLayer, Kernel};

/// Rows per work item.
const CHUNK_ROWS: usize = 128;

/// Backward deltas smaller than this are flushed to zero (see the SiLU step).
const SUBNORMAL_FLUSH: f32 = 1e-30;

#[derive(Debug, Clone)]
pub struct FrozenEnsemble {
    members: usize,
    layers: Vec<DenseLayer>,
    output_dim: usize,
    /// `[members][output_dim]`.
    max_logvar: Vec<f32>,
    min_logvar: Vec<f32>,
    kernel: Kernel,
}

/// What a forward pass reads of the first layer's input: only `columns` of each row, the
/// share of the others (the same in every row) folded into `bias`, `[members][padded width]`
/// ([`FrozenEnsemble::fold_first_layer`] computes it).
#[derive(Debug, Clone, Copy)]
pub struct FirstLayer<'a> {
    pub columns: &'a [Range<usize>],
    pub bias: &'a [f32],
}

/// A forward pass's work item: `rows` rows of member `member` from row `first_row`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WorkItem {
    pub member: usize,
    pub first_row: usize,
    pub rows: usize,
}

/// The buffers of one work item of a forward pass; `out` ends with its raw outputs,
/// [`FrozenEnsemble::output_stride`] floats a row.
#[derive(Debug, Default, Clone)]
pub struct ForwardScratch {
    act: [Vec<f32>; 2],
    pub out: Vec<f32>,
}

/// `dst[m×n] = lhs[m×k] · rhs[k×n]` (row-major), or with `rhs` transposed when `rhs_t`
/// (then `rhs` is stored `[n][k]`).
fn matmul(dst: &mut [f32], lhs: &[f32], rhs: &[f32], m: usize, k: usize, n: usize, rhs_t: bool) {
    // Checked in release builds too: the SAFETY argument below rests on it, and with checked
    // products so that a size that wraps cannot pass.
    let fits = |len: usize, a: usize, b: usize| a.checked_mul(b).is_some_and(|need| need <= len);
    assert!(
        fits(dst.len(), m, n) && fits(lhs.len(), m, k) && fits(rhs.len(), k, n),
        "matmul of {m}×{k} by {k}×{n} into buffers of {}, {} and {}",
        lhs.len(),
        rhs.len(),
        dst.len()
    );
    assert!(
        isize::try_from(k.max(n)).is_ok(),
        "strides {k} and {n} do not fit an isize"
    );
    if m == 0 || n == 0 {
        return;
    }
    let (rhs_cs, rhs_rs) = if rhs_t {
        (k as isize, 1)
    } else {
        (1, n as isize)
    };
    // SAFETY: the pointers cover m×n, m×k and k×n elements with the strides given (asserted
    // above, the strides fitting an isize), and dst does not alias the inputs (a `&mut`
    // beside shared slices).
    unsafe {
        gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            rhs_cs,
            rhs_rs,
            0.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// σ(a) for every element, vectorisable.
fn sigmoid_slice(a: &[f32], out: &mut [f32]) {
    for (o, x) in out.iter_mut().zip(a) {
        *o = 1.0 / (1.0 + exp_approx(-*x));
    }
}

#[inline]
fn softplus(x: f32) -> f32 {
    // Stable: log(1 + e^x) = max(x, 0) + log(1 + e^-|x|).
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// Activations kept for one member's backward pass.
#[derive(Default)]
struct MemberScratch {
    /// Pre-activations of each hidden layer, `[rows][width]`.
    pre: Vec<Vec<f32>>,
    /// σ of those pre-activations.
    sig: Vec<Vec<f32>>,
    /// SiLU output of the current layer.
    act: Vec<f32>,
    out: Vec<f32>,
    delta: Vec<f32>,
    delta_prev: Vec<f32>,
}

impl FrozenEnsemble {
    /// Exports the weights of a burn ensemble.
    pub fn from_net(net: &EnsembleNet) -> Self {
        let members = net.members();
        let layers = net
            .layers
            .iter()
            .map(|l| {
                let [_, d_in, d_out] = l.weight.dims();
                DenseLayer::new(
                    d_in,
                    d_out,
                    l.weight.val().into_data().iter::<f32>().collect(),
                    l.bias.val().into_data().iter::<f32>().collect(),
                )
            })
            .collect();
        let output_dim = net.max_logvar.dims()[2];
        Self {
            members,
            layers,
            output_dim,
            max_logvar: net.max_logvar.val().into_data().iter::<f32>().collect(),
            min_logvar: net.min_logvar.val().into_data().iter::<f32>().collect(),
            kernel: Kernel::detect(),
        }
    }

    /// The kernel the forward passes run on ([`Kernel::detect`]'s unless set).
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Runs the forward passes on `kernel`; an error names a kernel this CPU lacks.
    pub fn set_kernel(&mut self, kernel: Kernel) -> Result<(), String> {
        if !kernel.available() {
            return Err(format!("this CPU cannot run the {} kernel", kernel.name()));
        }
        self.kernel = kernel;
        Ok(())
    }

    pub fn members(&self) -> usize {
        self.members
    }

    pub fn input_dim(&self) -> usize {
        self.layers[0].d_in
    }

    pub fn output_dim(&self) -> usize {
        self.output_dim
    }

    /// Runs member `m` on `x` (`[rows][input_dim]`), leaving pre-activations and the raw
    /// output in `s`.
    fn forward_member(&self, m: usize, x: &[f32], rows: usize, s: &mut MemberScratch) {
        let hidden = self.layers.len() - 1;
        s.pre.resize_with(hidden, Vec::new);
        s.sig.resize_with(hidden, Vec::new);
        for (l, layer) in self.layers.iter().enumerate() {
            let w = &layer.weight[m * layer.d_in * layer.d_out..(m + 1) * layer.d_in * layer.d_out];
            let b = &layer.bias[m * layer.d_out..(m + 1) * layer.d_out];
            let mut dst = if l < hidden {
                std::mem::take(&mut s.pre[l])
            } else {
                std::mem::take(&mut s.out)
            };
            dst.resize(rows * layer.d_out, 0.0);
            let lhs: &[f32] = if l == 0 { x } else { &s.act };
            matmul(&mut dst, lhs, w, rows, layer.d_in, layer.d_out, false);
            for row in dst.chunks_exact_mut(layer.d_out) {
                row.iter_mut().zip(b).for_each(|(v, bb)| *v += bb);
            }
            if l < hidden {
                let mut sig = std::mem::take(&mut s.sig[l]);
                sig.resize(dst.len(), 0.0);
                sigmoid_slice(&dst, &mut sig);
                s.act.resize(dst.len(), 0.0);
                for ((o, a), g) in s.act.iter_mut().zip(&dst).zip(&sig) {
                    *o = a * g;
                }
                s.pre[l] = dst;
                s.sig[l] = sig;
            } else {
                s.out = dst;
            }
        }
    }

    /// Bounded log-variance and its derivative with respect to the raw output.
    #[inline]
    fn logvar(&self, m: usize, d: usize, raw: f32) -> (f32, f32) {
        let max = self.max_logvar[m * self.output_dim + d];
        let min = self.min_logvar[m * self.output_dim + d];
        let lv1 = max - softplus(max - raw);
        let lv = min + softplus(lv1 - min);
        (lv, sigmoid(max - raw) * sigmoid(lv1 - min))
    }

    /// Floats per row of a work item's raw output ([`ForwardScratch::out`]): the mean's
    /// `output_dim` columns, then the raw log-variance's, padded to a panel.
    pub fn output_stride(&self) -> usize {
        self.layers.last().map_or(0, DenseLayer::padded_width)
    }

    /// The first layer's width padded to a panel: a [`FirstLayer::bias`] holds this many
    /// floats per member.
    pub fn first_layer_width(&self) -> usize {
        self.layers[0].padded_width()
    }

    /// Member `m`'s first-layer bias with the share of `columns` of `x` (one input row)
    /// folded in, into `out` (`first_layer_width` floats).
    pub fn fold_first_layer(&self, m: usize, x: &[f32], columns: Range<usize>, out: &mut [f32]) {
        self.layers[0].fold_into_bias(m, x, columns, out);
    }

    /// The work items of a pass over `rows` rows per member: at most [`CHUNK_ROWS`] rows each
    /// and of equal size within a member, in the member-major order of the outputs. Small, even
    /// items balance the two cores (five members do not split evenly) and keep activations in
    /// cache.
    pub fn work_items(&self, rows: usize) -> Vec<WorkItem> {
        let pieces = rows.div_ceil(CHUNK_ROWS).max(1);
        let size = rows.div_ceil(pieces).max(1);
        let mut out = Vec::new();
        for member in 0..self.members {
            let mut first_row = 0;
            while first_row < rows {
                let n = size.min(rows - first_row);
                out.push(WorkItem {
                    member,
                    first_row,
                    rows: n,
                });
                first_row += n;
            }
        }
        out
    }

    /// Runs one work item: `x` holds its rows (`x_stride` floats apart, the first layer's
    /// input in front); the raw outputs land in `s.out`.
    fn forward_item(
        &self,
        m: usize,
        x: &[f32],
        x_stride: usize,
        rows: usize,
        first: Option<FirstLayer<'_>>,
        s: &mut ForwardScratch,
    ) {
        let all_columns = 0..self.input_dim();
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let width = layer.padded_width();
            let mut dst = if l == last {
                std::mem::take(&mut s.out)
            } else {
                std::mem::take(&mut s.act[l % 2])
            };
            dst.resize(rows * width, 0.0);
            let hidden_columns = 0..layer.d_in;
            let (input, stride, columns, bias) = match (l, first) {
                (0, Some(f)) => (x, x_stride, f.columns, Some(&f.bias[m * width..][..width])),
                (0, None) => (x, x_stride, std::slice::from_ref(&all_columns), None),
                _ => (
                    &s.act[(l - 1) % 2][..],
                    self.layers[l - 1].padded_width(),
                    std::slice::from_ref(&hidden_columns),
                    None,
                ),
            };
            let activation = if l == last {
                Activation::Identity
            } else {
                Activation::Silu
            };
            layer.apply(
                self.kernel,
                m,
                input,
                stride,
                rows,
                columns,
                bias,
                activation,
                &mut dst,
                width,
            );
            if l == last {
                s.out = dst;
            } else {
                s.act[l % 2] = dst;
            }
        }
    }

    /// The forward pass of `items` over `x` (`[members][rows][x_stride]`), in parallel, each
    /// item's raw outputs left in its scratch (`scratch.len() == items.len()`): the planner's
    /// pass, which allocates nothing once the scratch has grown.
    pub fn forward_items(
        &self,
        x: &[f32],
        x_stride: usize,
        rows: usize,
        first: Option<FirstLayer<'_>>,
        items: &[WorkItem],
        scratch: &mut [ForwardScratch],
    ) {
        assert_eq!(items.len(), scratch.len(), "one scratch per work item");
        assert!(x_stride >= self.input_dim());
        assert!(
            x.len() >= self.members * rows * x_stride,
            "input of the wrong size"
        );
        if let Some(f) = first {
            assert!(f.bias.len() >= self.members * self.first_layer_width());
        }
        scratch
            .par_iter_mut()
            .zip(items.par_iter())
            .for_each(|(s, item)| {
                let start = (item.member * rows + item.first_row) * x_stride;
                let x = &x[start..start + item.rows * x_stride];
                self.forward_item(item.member, x, x_stride, item.rows, first, s);
            });
    }

    /// Mean and bounded log-variance of output `d` of a raw output row of member `m`.
    #[inline]
    pub fn read_output(&self, m: usize, raw: &[f32], d: usize) -> (f32, f32) {
        (raw[d], self.logvar(m, d, raw[self.output_dim + d]).0)
    }

    /// Forward pass: `x` is `[members][rows][input_dim]`; returns (mean, log-variance), each
    /// `[members][rows][output_dim]`.
    pub fn forward(&self, x: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>) {
        let (d_in, d) = (self.input_dim(), self.output_dim);
        assert_eq!(
            x.len(),
            self.members * rows * d_in,
            "input of the wrong size"
        );
        let items = self.work_items(rows);
        let mut scratch = vec![ForwardScratch::default(); items.len()];
        self.forward_items(x, d_in, rows, None, &items, &mut scratch);
        let stride = self.output_stride();
        let mut mean = Vec::with_capacity(self.members * rows * d);
        let mut logvar = Vec::with_capacity(self.members * rows * d);
        for (item, s) in items.iter().zip(&scratch) {
            for raw in s.out.chunks_exact(stride).take(item.rows) {
                for j in 0..d {
                    let (mu, lv) = self.read_output(item.member, raw, j);
                    mean.push(mu);
                    logvar.push(lv);
                }
            }
        }
        (mean, logvar)
    }

    /// The mean over members and rows of ½ Σ_d [(μ − y)² e^{−lv} + lv], and its gradient with
    /// respect to input columns `grad_from..input_dim` of every row, `[members][rows][cols]`.
    /// `targets` is `[rows][output_dim]`, the same for every member.
    pub fn nll_with_input_grad(
        &self,
        x: &[f32],
        rows: usize,
        targets: &[f32],
        grad_from: usize,
    ) -> (f64, Vec<f32>) {
        let (d_in, d) = (self.input_dim(), self.output_dim);
        assert_eq!(
            x.len(),
            self.members * rows * d_in,
            "input of the wrong size"
        );
        assert_eq!(targets.len(), rows * d, "targets of the wrong size");
        let cols = d_in - grad_from;
        let scale = 1.0 / (self.members * rows) as f32;
        let parts: Vec<(f64, Vec<f32>)> = self
            .work_items(rows)
            .into_par_iter()
            .map_init(MemberScratch::default, |s, item| {
                let (m, r0, n) = (item.member, item.first_row, item.rows);
                let start = (m * rows + r0) * d_in;
                self.forward_member(m, &x[start..start + n * d_in], n, s);
                let targets = &targets[r0 * d..(r0 + n) * d];
                let rows = n;
                // Loss and its gradient with respect to the raw output.
                let mut nll = 0.0f64;
                s.delta.resize(rows * 2 * d, 0.0);
                for r in 0..rows {
                    for j in 0..d {
                        let mu = s.out[r * 2 * d + j];
                        let (lv, dlv) = self.logvar(m, j, s.out[r * 2 * d + d + j]);
                        let err = mu - targets[r * d + j];
                        let inv_var = (-lv).exp();
                        nll += 0.5 * f64::from(err * err * inv_var + lv);
                        s.delta[r * 2 * d + j] = scale * err * inv_var;
                        s.delta[r * 2 * d + d + j] =
                            scale * 0.5 * (1.0 - err * err * inv_var) * dlv;
                    }
                }
                // Back through the layers, down to the first layer's input.
                for l in (0..self.layers.len()).rev() {
                    let layer = &self.layers[l];
                    let w = &layer.weight
                        [m * layer.d_in * layer.d_out..(m + 1) * layer.d_in * layer.d_out];
                    if l == 0 {
                        // Only the requested input columns: rows grad_from.. of W₁.
                        let mut g = vec![0.0; rows * cols];
                        matmul(
                            &mut g,
                            &s.delta,
                            &w[grad_from * layer.d_out..],
                            rows,
                            layer.d_out,
                            cols,
                            true,
                        );
                        return (nll, g);
                    }
                    s.delta_prev.resize(rows * layer.d_in, 0.0);
                    matmul(
                        &mut s.delta_prev,
                        &s.delta,
                        w,
                        rows,
                        layer.d_out,
                        layer.d_in,
                        true,
                    );
                    // Through SiLU: d/da [a σ(a)] = σ(a) (1 + a (1 − σ(a))). A saturated unit
                    // (σ near 0) can push the product below f32's normal range, and subnormal
                    // operands slow the next product's FMAs by ~70× (measured on a synthetic
                    // product): flush them, as FTZ would; they are 10⁻³⁰ of the gradient's scale.
                    for ((g, a), sg) in s
                        .delta_prev
                        .iter_mut()
                        .zip(&s.pre[l - 1])
                        .zip(&s.sig[l - 1])
                    {
                        let v = *g * sg * (1.0 + a * (1.0 - sg));
                        *g = if v.abs() < SUBNORMAL_FLUSH { 0.0 } else { v };
                    }
                    std::mem::swap(&mut s.delta, &mut s.delta_prev);
                }
                unreachable!("the loop returns at the first layer")
            })
            .collect();
        let mut total = 0.0;
        let mut grad = Vec::with_capacity(self.members * rows * cols);
        for (nll, g) in parts {
            total += nll;
            grad.extend(g);
        }
        (total / (self.members * rows) as f64, grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::gaussian_nll;
    use crate::spec::{ModelConfig, Variant};
    use burn::prelude::*;
    use burn::tensor::TensorData;
    use rand::{Rng, SeedableRng};

    fn net(device: &Device) -> EnsembleNet {
        let config = ModelConfig {
            members: 3,
            hidden_width: 24,
            hidden_layers: 3,
            ..ModelConfig::paper(Variant::Latent)
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        EnsembleNet::new(&config, 8, 3, &mut rng, device)
    }

    fn random(n: usize, scale: f32, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-scale..scale)).collect()
    }

    fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            let tol = 1e-5 * (1.0 + x.abs().max(y.abs()));
            assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs burn {y}");
        }
    }

    #[test]
    fn the_forward_pass_agrees_with_burn() {
        let device = Device::flex();
        let net = net(&device);
        // 300 rows: more than two chunks per member.
        let rows = 300;
        let x = random(3 * rows * 8, 2.0, 1);
        let (bm, blv) = net.forward(Tensor::from_data(
            TensorData::new(x.clone(), [3, rows, 8]),
            &device,
        ));
        let (bm, blv): (Vec<f32>, Vec<f32>) = (
            bm.into_data().iter::<f32>().collect(),
            blv.into_data().iter::<f32>().collect(),
        );
        let mut ran = Vec::new();
        for kernel in [Kernel::Avx2Fma, Kernel::Portable] {
            let mut frozen = FrozenEnsemble::from_net(&net);
            if frozen.set_kernel(kernel).is_err() {
                continue;
            }
            let (mean, logvar) = frozen.forward(&x, rows);
            close(&mean, &bm, &format!("{} mean", kernel.name()));
            close(&logvar, &blv, &format!("{} logvar", kernel.name()));
            ran.push(kernel);
        }
        assert!(ran.contains(&Kernel::detect()) && ran.contains(&Kernel::Portable));
    }

    #[test]
    fn the_input_gradient_agrees_with_burn_autodiff() {
        let device = Device::flex().autodiff();
        let net = net(&device).no_grad();
        let frozen = FrozenEnsemble::from_net(&net);
        let rows = 150;
        let x = random(3 * rows * 8, 2.0, 2);
        let y = random(rows * 3, 1.0, 3);
        let (nll, grad) = frozen.nll_with_input_grad(&x, rows, &y, 6);

        let xt = Tensor::<3>::from_data(TensorData::new(x, [3, rows, 8]), &device).require_grad();
        let yt = Tensor::<2>::from_data(TensorData::new(y, [rows, 3]), &device)
            .unsqueeze_dim::<3>(0)
            .expand([3, rows, 3]);
        let (m, lv) = net.forward(xt.clone());
        let loss = gaussian_nll(m, lv, yt).mean();
        let burn_nll = loss.clone().into_data().iter::<f32>().next().unwrap();
        let grads = loss.backward();
        let gx: Vec<f32> = xt.grad(&grads).unwrap().into_data().iter::<f32>().collect();
        let burn_grad: Vec<f32> = gx
            .chunks_exact(8)
            .flat_map(|row| row[6..].to_vec())
            .collect();
        assert!(
            (nll as f32 - burn_nll).abs() <= 1e-5 * (1.0 + burn_nll.abs()),
            "{nll} vs {burn_nll}"
        );
        close(&grad, &burn_grad, "dnll/dz");
    }
}
