//! A multilayer perceptron on plain row-major `f32` slices: ReLU hidden layers, a linear
//! output layer, batched forward and backward passes over n rows through
//! `matrixmultiply::sgemm` (thesis 3.3). Backward gives both the weight gradients (for
//! training) and the vector-Jacobian product with respect to the inputs (for the gradient
//! planner, thesis 3.4).

use rand::Rng;
use serde::{Deserialize, Serialize};

/// How initial weights are drawn (biases start at zero).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightInit {
    /// Glorot/Xavier uniform, U(±sqrt(6 / (fan_in + fan_out))): TensorFlow's default,
    /// which the thesis and Nagabandi et al. used.
    #[default]
    GlorotUniform,
    /// He/Kaiming uniform, U(±sqrt(6 / fan_in)), made for ReLU layers.
    HeUniform,
}

/// One dense layer: `out = in · weights + bias`, weights `inputs × outputs` row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Layer {
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
    /// Weights, `inputs × outputs`, row-major.
    pub weights: Vec<f32>,
    /// Bias, `outputs`.
    pub bias: Vec<f32>,
}

/// The MLP: layers in order; every layer but the last is followed by a ReLU.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    /// The dense layers, input to output.
    pub layers: Vec<Layer>,
}

/// Gradients of a loss with respect to every weight and bias, shaped like the [`Mlp`].
#[derive(Clone, Debug, PartialEq)]
pub struct MlpGrads {
    /// Per layer: d loss / d weights (`inputs × outputs`).
    pub weights: Vec<Vec<f32>>,
    /// Per layer: d loss / d bias.
    pub bias: Vec<Vec<f32>>,
}

/// Scratch buffers of one forward/backward pass, reused across calls so that the hot
/// loops do not allocate. After a forward pass it holds the activations that a backward
/// pass over the same rows needs, so keep one workspace per recorded pass.
#[derive(Clone, Debug, Default)]
pub struct Workspace {
    /// `acts[0]` is the input (n × in); `acts[l + 1]` the output of layer l (after ReLU
    /// for hidden layers).
    pub(crate) acts: Vec<Vec<f32>>,
    pub(crate) delta: Vec<f32>,
    pub(crate) delta_prev: Vec<f32>,
    /// d loss / d input of the last backward pass (n × in).
    pub(crate) grad_input: Vec<f32>,
    /// Free scratch for callers of the MLP (e.g. the de-normalised output gradient).
    pub(crate) scratch: Vec<f32>,
    /// Second free scratch for callers (e.g. reciprocal standard deviations).
    pub(crate) scratch2: Vec<f32>,
    /// Third free scratch for callers (e.g. the state rows joined with derived inputs).
    pub(crate) scratch3: Vec<f32>,
    /// Row count of the last forward pass.
    pub(crate) rows: usize,
}

impl Workspace {
    /// An empty workspace; buffers grow on first use.
    pub fn new() -> Workspace {
        Workspace::default()
    }
}

/// Row counts up to this use the `small` module's matrix-vector loops instead of `sgemm`, whose
/// packing of both operands costs more than the product for a handful of rows (the
/// gradient planner's single sequence, cart-pole's small populations).
pub const SMALL_ROWS: usize = 4;

/// `c = a · b + beta · c` with explicit strides: m × k times k × n.
///
/// Bounds are checked here (cheaply, once per call) because `sgemm` takes raw pointers.
/// Which kernel runs depends on `m` and the strides only, so a row's result does not
/// depend on how many other rows share the call beyond that.
#[allow(clippy::too_many_arguments)]
fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    beta: f32,
    c: &mut [f32],
    rsc: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    let last = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs;
    // Invariants of this module's callers; a failure is a bug, never data-dependent.
    assert!(k == 0 || (a.len() > last(m, k, rsa, csa) && b.len() > last(k, n, rsb, csb)));
    assert!(c.len() > last(m, n, rsc, 1));
    let mut a_buf = [0f32; 256];
    if m <= SMALL_ROWS && k > 0 && (csb == 1 || rsb == 1) && (csa == 1 || k <= a_buf.len()) {
        for r in 0..m {
            let c_row = &mut c[r * rsc..r * rsc + n];
            // The row of a as a contiguous slice (copied when strided).
            let a_row: &[f32] = if csa == 1 {
                &a[r * rsa..r * rsa + k]
            } else {
                for (i, v) in a_buf[..k].iter_mut().enumerate() {
                    *v = a[r * rsa + i * csa];
                }
                &a_buf[..k]
            };
            if csb == 1 {
                small::row_times_matrix(a_row, b, rsb, beta, c_row);
            } else {
                small::row_times_transposed(a_row, b, csb, beta, c_row);
            }
        }
        return;
    }
    // SAFETY: the asserts above keep every element sgemm touches inside the slices.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa as isize,
            csa as isize,
            b.as_ptr(),
            rsb as isize,
            csb as isize,
            beta,
            c.as_mut_ptr(),
            rsc as isize,
            1,
        );
    }
}

/// `c = a · b` for row-major `a` (m × k), `b` (k × n) and `c` (m × n), through the same
/// kernels as the MLP's passes (the `bench` roofline measures this).
///
/// # Panics
/// If a slice is shorter than its shape.
pub fn matmul(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    gemm(m, k, n, a, (k, 1), b, (n, 1), 0.0, c, n);
}

/// `out[j] = Σ_i a[i] · w[i · stride + j]` for one row `a` (a vector times a matrix whose
/// rows are contiguous, `stride` apart, with `stride ≥ out.len()` rounded up to a multiple
/// of [`ROW_LANES`] and the padding readable). Sixteen columns at a time with four partial
/// sums over i, so that the chain of dependent additions is a quarter of the length
/// (meant for a single row, where that chain, not the arithmetic, sets the time; the sums'
/// order therefore differs from the batched kernels'). Inline it into
/// [`with_wide_vectors`] to get the wide instructions.
///
/// # Panics
/// If `w` is shorter than `a.len()` rows of `stride`, or `stride` is not a multiple of
/// [`ROW_LANES`] at least `out.len()`.
#[inline(always)]
pub fn row_times_rows(a: &[f32], w: &[f32], stride: usize, out: &mut [f32]) {
    const L: usize = ROW_LANES;
    assert!(stride.is_multiple_of(L) && stride >= out.len() && w.len() >= a.len() * stride);
    let k = a.len();
    for (c, out) in out.chunks_mut(L).enumerate() {
        let mut acc = [[0f32; L]; 4];
        let mut i = 0;
        while i + 4 <= k {
            for (p, acc_p) in acc.iter_mut().enumerate() {
                let row = &w[(i + p) * stride + c * L..(i + p) * stride + (c + 1) * L];
                let av = a[i + p];
                for (x, r) in acc_p.iter_mut().zip(row) {
                    *x = av.mul_add(*r, *x);
                }
            }
            i += 4;
        }
        while i < k {
            let row = &w[i * stride + c * L..i * stride + (c + 1) * L];
            for (x, r) in acc[0].iter_mut().zip(row) {
                *x = a[i].mul_add(*r, *x);
            }
            i += 1;
        }
        let mut sum = [0f32; L];
        for (l, s) in sum.iter_mut().enumerate() {
            *s = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
        }
        out.copy_from_slice(&sum[..out.len()]);
    }
}

/// The column block of [`row_times_rows`].
pub const ROW_LANES: usize = 16;

/// Which kernels the network and cost loops run on this CPU. Each sums in its own order,
/// so results (and whole runs) are bit-for-bit repeatable on CPUs with the same kernels
/// and differ slightly between them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VectorKernels {
    /// AVX-512F.
    Avx512,
    /// AVX2 with FMA.
    Avx2Fma,
    /// Neither.
    Plain,
}

impl VectorKernels {
    /// This CPU's, detected at run time (the detection is cached by the standard library).
    #[inline(always)]
    pub fn detect() -> VectorKernels {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f") {
                return VectorKernels::Avx512;
            }
            if has!("avx2") && has!("fma") {
                return VectorKernels::Avx2Fma;
            }
        }
        VectorKernels::Plain
    }

    /// `"avx512"`, `"avx2+fma"` or `"plain"`.
    pub fn name(self) -> &'static str {
        match self {
            VectorKernels::Avx512 => "avx512",
            VectorKernels::Avx2Fma => "avx2+fma",
            VectorKernels::Plain => "plain",
        }
    }
}

/// The name of this CPU's [`VectorKernels`].
pub fn vector_kernels() -> &'static str {
    VectorKernels::detect().name()
}

/// Runs `f` compiled for the widest vector instructions this CPU has
/// ([`VectorKernels::detect`]), so that the elementwise loops `f` inlines (normalisation,
/// cost terms, sampling) are vectorised as wide as the matrix kernels. Only what `f`
/// inlines benefits; the arithmetic it asks for is the same.
#[inline(always)]
pub fn with_wide_vectors<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    match VectorKernels::detect() {
        // SAFETY: the CPU has the feature the function is compiled for.
        VectorKernels::Avx512 => return unsafe { wide::avx512(f) },
        // SAFETY: as above.
        VectorKernels::Avx2Fma => return unsafe { wide::avx2(f) },
        VectorKernels::Plain => {}
    }
    f()
}

#[cfg(target_arch = "x86_64")]
mod wide {
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
        f()
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
        f()
    }
}

/// `out = in · W + b` for `n` rows of `layer` through the tiled kernels of the forward
/// pass, if this CPU and the layer's width have one (returns false otherwise and leaves
/// `out` alone). The `bench` roofline measures this beside [`matmul`].
pub fn dense_product(n: usize, layer: &Layer, input: &[f32], out: &mut [f32]) -> bool {
    tiles::dense_layer(n, layer, input, false, out)
}

/// The operands of one [`dense_fused`] call over `n` rows.
pub struct FusedInput<'a> {
    /// The first `k1` input columns of each row, row-major with row stride `k1`.
    pub a: &'a [f32],
    /// Columns of the input taken from `a` (the rest come from `a2`).
    pub k1: usize,
    /// The remaining `inputs − k1` columns, row stride `inputs − k1` (empty when
    /// `k1 == inputs`).
    pub a2: &'a [f32],
    /// Added to the output after the bias (n × outputs), or empty for none.
    pub residual: &'a [f32],
    /// Whether a ReLU follows.
    pub relu: bool,
}

/// `out = act([a, a2] · W + b) + residual` for `n` rows: the input may be split in two
/// row-major parts (a state and an action, without copying them into one row) and a
/// residual may be added after the bias (a state update `x' = x + f(x, u)`). Runs the
/// tiled kernels where this CPU and the layer's width have one, `sgemm` otherwise; in
/// both, a row's result does not depend on the other rows of the call. `scratch` is
/// only used on the `sgemm` path (to join the two parts).
///
/// # Panics
/// If a slice is shorter than its shape.
pub fn dense_fused(
    n: usize,
    layer: &Layer,
    x: &FusedInput<'_>,
    out: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    let (k, c) = (layer.inputs, layer.outputs);
    let k2 = k - x.k1.min(k);
    assert!(x.k1 <= k && x.a.len() >= n * x.k1 && x.a2.len() >= n * k2 && out.len() >= n * c);
    assert!(x.residual.is_empty() || x.residual.len() >= n * c);
    if tiles::dense_split(n, layer, x, out) {
        return;
    }
    let input: &[f32] = if k2 == 0 {
        x.a
    } else {
        resize(scratch, n * k);
        for (r, row) in scratch.chunks_exact_mut(k).take(n).enumerate() {
            row[..x.k1].copy_from_slice(&x.a[r * x.k1..(r + 1) * x.k1]);
            row[x.k1..].copy_from_slice(&x.a2[r * k2..(r + 1) * k2]);
        }
        scratch
    };
    gemm(n, k, c, input, (k, 1), &layer.weights, (c, 1), 0.0, out, c);
    for (r, row) in out.chunks_exact_mut(c).take(n).enumerate() {
        for (v, b) in row.iter_mut().zip(&layer.bias) {
            let z = *v + b;
            *v = if x.relu { z.max(0.0) } else { z };
        }
        if !x.residual.is_empty() {
            for (v, res) in row.iter_mut().zip(&x.residual[r * c..(r + 1) * c]) {
                *v += res;
            }
        }
    }
}

/// A dense layer `out = act(in · W + b)` for many rows without packing either operand:
/// W's rows are already contiguous panels, so a register tile of R rows × C columns
/// accumulates `in[r, i] · W[i, c..c + C]` over i with the weights streaming from L1, and
/// the bias and ReLU are applied to the tile before it is stored. Compiled for AVX-512 or
/// AVX2 with FMA when the CPU has them (detected at run time); elsewhere, or for widths
/// the tiles do not divide, the caller falls back to `sgemm`. Each output element is the
/// same FMA chain over i in order whatever tile it falls in, so a row's result does not
/// depend on the other rows of the call.
mod tiles {
    use super::Layer;

    /// Computes the layer into `out` (n × outputs) and returns true, or returns false
    /// (touching nothing) when no tiled kernel fits this CPU and shape.
    pub(super) fn dense_layer(
        n: usize,
        layer: &Layer,
        input: &[f32],
        relu: bool,
        out: &mut [f32],
    ) -> bool {
        let x = super::FusedInput {
            a: input,
            k1: layer.inputs,
            a2: &[],
            residual: &[],
            relu,
        };
        dense_split(n, layer, &x, out)
    }

    /// [`dense_layer`] for an input split in two parts and an optional residual (see
    /// [`super::dense_fused`]).
    pub(super) fn dense_split(
        n: usize,
        layer: &Layer,
        x: &super::FusedInput<'_>,
        out: &mut [f32],
    ) -> bool {
        let (k, c) = (layer.inputs, layer.outputs);
        let k2 = k.saturating_sub(x.k1);
        if k == 0
            || x.k1 > k
            || x.a.len() < n * x.k1
            || x.a2.len() < n * k2
            || !(x.residual.is_empty() || x.residual.len() >= n * c)
            || out.len() < n * c
            || layer.weights.len() < k * c
            || layer.bias.len() < c
        {
            return false;
        }
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let p = x86::Panel {
                n,
                k,
                k1: x.k1,
                cols: c,
                a: x.a.as_ptr(),
                a2: x.a2.as_ptr(),
                w: layer.weights.as_ptr(),
                bias: layer.bias.as_ptr(),
                res: if x.residual.is_empty() {
                    std::ptr::null()
                } else {
                    x.residual.as_ptr()
                },
                out: out.as_mut_ptr(),
                relu: x.relu,
            };
            // SAFETY: the CPU has the features each function is compiled for, the slice
            // lengths were checked above, and each call's column panel divides `c`.
            unsafe {
                if has!("avx512f") {
                    if c % 64 == 0 {
                        x86::avx512::<6, 4>(&p);
                        return true;
                    }
                    if c % 32 == 0 {
                        x86::avx512::<12, 2>(&p);
                        return true;
                    }
                    if c % 16 == 0 {
                        x86::avx512::<12, 1>(&p);
                        return true;
                    }
                }
                if has!("avx2") && has!("fma") && c % 16 == 0 {
                    x86::avx2::<6, 2>(&p);
                    return true;
                }
            }
        }
        let _ = (n, x, out);
        false
    }

    #[cfg(target_arch = "x86_64")]
    pub(super) mod x86 {
        use std::arch::x86_64::*;

        /// One layer's operands as raw pointers (lengths checked by the caller): input
        /// columns `0..k1` of row r at `a[r · k1..]`, columns `k1..k` at `a2[r · (k −
        /// k1)..]`; `res` (n × cols) is added after the bias unless null.
        pub(in super::super) struct Panel {
            pub n: usize,
            pub k: usize,
            pub k1: usize,
            pub cols: usize,
            pub a: *const f32,
            pub a2: *const f32,
            pub w: *const f32,
            pub bias: *const f32,
            pub res: *const f32,
            pub out: *mut f32,
            pub relu: bool,
        }

        /// Rows `r0..` of the panel in tiles of R, then the remainder in tiles of 4, 2
        /// and 1 rows (each row's arithmetic is the same in any tile).
        macro_rules! row_tiles {
            ($p:expr, $c0:expr, $tile:ident, $r:ident, $v:ident) => {{
                let mut r0 = 0;
                while r0 + $r <= $p.n {
                    $tile::<$r, $v>($p, r0, $c0);
                    r0 += $r;
                }
                while r0 + 4 <= $p.n {
                    $tile::<4, $v>($p, r0, $c0);
                    r0 += 4;
                }
                while r0 + 2 <= $p.n {
                    $tile::<2, $v>($p, r0, $c0);
                    r0 += 2;
                }
                while r0 < $p.n {
                    $tile::<1, $v>($p, r0, $c0);
                    r0 += 1;
                }
            }};
        }

        /// Tiles of R rows × 16·V columns in zmm registers.
        #[target_feature(enable = "avx512f")]
        pub(in super::super) unsafe fn avx512<const R: usize, const V: usize>(p: &Panel) {
            for c0 in (0..p.cols).step_by(16 * V) {
                row_tiles!(p, c0, tile512, R, V);
            }
        }

        #[inline(always)]
        unsafe fn tile512<const R: usize, const V: usize>(p: &Panel, r0: usize, c0: usize) {
            let mut acc = [[_mm512_setzero_ps(); V]; R];
            let k2 = p.k - p.k1;
            // The input's two parts, one after the other: i over 0..k1 from `a`, then
            // over k1..k from `a2`.
            for (part, width, first) in [(p.a, p.k1, 0), (p.a2, k2, p.k1)] {
                for j in 0..width {
                    let wp = p.w.add((first + j) * p.cols + c0);
                    let mut wv = [_mm512_setzero_ps(); V];
                    for (v, w) in wv.iter_mut().enumerate() {
                        *w = _mm512_loadu_ps(wp.add(16 * v));
                    }
                    for (r, acc_r) in acc.iter_mut().enumerate() {
                        let av = _mm512_set1_ps(*part.add((r0 + r) * width + j));
                        for (x, w) in acc_r.iter_mut().zip(&wv) {
                            *x = _mm512_fmadd_ps(av, *w, *x);
                        }
                    }
                }
            }
            let zero = _mm512_setzero_ps();
            for v in 0..V {
                let b = _mm512_loadu_ps(p.bias.add(c0 + 16 * v));
                for (r, acc_r) in acc.iter().enumerate() {
                    let at = (r0 + r) * p.cols + c0 + 16 * v;
                    let mut z = _mm512_add_ps(acc_r[v], b);
                    if p.relu {
                        z = _mm512_max_ps(z, zero);
                    }
                    if !p.res.is_null() {
                        z = _mm512_add_ps(z, _mm512_loadu_ps(p.res.add(at)));
                    }
                    _mm512_storeu_ps(p.out.add(at), z);
                }
            }
        }

        /// Tiles of R rows × 8·V columns in ymm registers.
        #[target_feature(enable = "avx2,fma")]
        pub(in super::super) unsafe fn avx2<const R: usize, const V: usize>(p: &Panel) {
            for c0 in (0..p.cols).step_by(8 * V) {
                row_tiles!(p, c0, tile256, R, V);
            }
        }

        #[inline(always)]
        unsafe fn tile256<const R: usize, const V: usize>(p: &Panel, r0: usize, c0: usize) {
            let mut acc = [[_mm256_setzero_ps(); V]; R];
            let k2 = p.k - p.k1;
            // The input's two parts, one after the other: i over 0..k1 from `a`, then
            // over k1..k from `a2`.
            for (part, width, first) in [(p.a, p.k1, 0), (p.a2, k2, p.k1)] {
                for j in 0..width {
                    let wp = p.w.add((first + j) * p.cols + c0);
                    let mut wv = [_mm256_setzero_ps(); V];
                    for (v, w) in wv.iter_mut().enumerate() {
                        *w = _mm256_loadu_ps(wp.add(8 * v));
                    }
                    for (r, acc_r) in acc.iter_mut().enumerate() {
                        let av = _mm256_set1_ps(*part.add((r0 + r) * width + j));
                        for (x, w) in acc_r.iter_mut().zip(&wv) {
                            *x = _mm256_fmadd_ps(av, *w, *x);
                        }
                    }
                }
            }
            let zero = _mm256_setzero_ps();
            for v in 0..V {
                let b = _mm256_loadu_ps(p.bias.add(c0 + 8 * v));
                for (r, acc_r) in acc.iter().enumerate() {
                    let at = (r0 + r) * p.cols + c0 + 8 * v;
                    let mut z = _mm256_add_ps(acc_r[v], b);
                    if p.relu {
                        z = _mm256_max_ps(z, zero);
                    }
                    if !p.res.is_null() {
                        z = _mm256_add_ps(z, _mm256_loadu_ps(p.res.add(at)));
                    }
                    _mm256_storeu_ps(p.out.add(at), z);
                }
            }
        }
    }
}

/// Matrix-vector kernels for one row at a time, written so that the compiler vectorises
/// them; on x86-64 with AVX2 and FMA (detected at run time, as `matrixmultiply` does) the
/// same code is compiled a second time for those instructions.
mod small {
    /// `c = a · B + beta · c` for one row `a` (k values) and B row-major with row stride
    /// `rsb` (each of the k rows of B contiguous).
    pub(super) fn row_times_matrix(a: &[f32], b: &[f32], rsb: usize, beta: f32, c: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has the features the function is compiled for.
            unsafe { axpy_rows_fma(a, b, rsb, beta, c) };
            return;
        }
        axpy_rows::<false>(a, b, rsb, beta, c);
    }

    /// `c[j] = Σ_i a_i · B[i, j] + beta · c[j]` where column j of B is contiguous at
    /// `b[j · csb..]` (B is the transpose of a row-major matrix).
    pub(super) fn row_times_transposed(a: &[f32], b: &[f32], csb: usize, beta: f32, c: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has the features the function is compiled for.
            unsafe { dots_fma(a, b, csb, beta, c) };
            return;
        }
        dots::<false>(a, b, csb, beta, c);
    }

    #[inline(always)]
    fn madd<const FMA: bool>(x: f32, y: f32, acc: f32) -> f32 {
        if FMA {
            x.mul_add(y, acc)
        } else {
            x * y + acc
        }
    }

    #[inline(always)]
    fn axpy_rows<const FMA: bool>(a: &[f32], b: &[f32], rsb: usize, beta: f32, c: &mut [f32]) {
        let n = c.len();
        if beta == 0.0 {
            c.fill(0.0);
        } else if beta != 1.0 {
            c.iter_mut().for_each(|v| *v *= beta);
        }
        for (i, &av) in a.iter().enumerate() {
            let row = &b[i * rsb..i * rsb + n];
            for (cv, bv) in c.iter_mut().zip(row) {
                *cv = madd::<FMA>(av, *bv, *cv);
            }
        }
    }

    #[inline(always)]
    fn dots<const FMA: bool>(a: &[f32], b: &[f32], csb: usize, beta: f32, c: &mut [f32]) {
        const LANES: usize = 16;
        let k = a.len();
        for (j, cv) in c.iter_mut().enumerate() {
            let col = &b[j * csb..j * csb + k];
            let mut acc = [0f32; LANES];
            let mut ac = a.chunks_exact(LANES);
            let mut bc = col.chunks_exact(LANES);
            for (x, y) in (&mut ac).zip(&mut bc) {
                for l in 0..LANES {
                    acc[l] = madd::<FMA>(x[l], y[l], acc[l]);
                }
            }
            // Pairwise, so that the reduction is a few vector adds.
            let mut w = LANES;
            while w > 1 {
                w /= 2;
                for l in 0..w {
                    acc[l] += acc[l + w];
                }
            }
            let mut sum = acc[0];
            for (x, y) in ac.remainder().iter().zip(bc.remainder()) {
                sum = madd::<FMA>(*x, *y, sum);
            }
            *cv = if beta == 0.0 { sum } else { sum + beta * *cv };
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn axpy_rows_fma(a: &[f32], b: &[f32], rsb: usize, beta: f32, c: &mut [f32]) {
        axpy_rows::<true>(a, b, rsb, beta, c);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn dots_fma(a: &[f32], b: &[f32], csb: usize, beta: f32, c: &mut [f32]) {
        dots::<true>(a, b, csb, beta, c);
    }
}

fn resize(v: &mut Vec<f32>, len: usize) {
    if v.len() != len {
        v.resize(len, 0.0);
    }
}

impl Mlp {
    /// An MLP with the given layer widths (`[in, hidden.., out]`, at least two), all
    /// weights and biases zero.
    pub fn zeros(sizes: &[usize]) -> Mlp {
        let layers = sizes
            .windows(2)
            .map(|w| Layer {
                inputs: w[0],
                outputs: w[1],
                weights: vec![0.0; w[0] * w[1]],
                bias: vec![0.0; w[1]],
            })
            .collect();
        Mlp { layers }
    }

    /// An MLP with weights drawn by `init` from `rng` and zero biases.
    pub fn init<R: Rng>(sizes: &[usize], init: WeightInit, rng: &mut R) -> Mlp {
        let mut mlp = Mlp::zeros(sizes);
        for layer in &mut mlp.layers {
            let (fan_in, fan_out) = (layer.inputs as f32, layer.outputs as f32);
            let limit = match init {
                WeightInit::GlorotUniform => (6.0 / (fan_in + fan_out)).sqrt(),
                WeightInit::HeUniform => (6.0 / fan_in).sqrt(),
            };
            for w in &mut layer.weights {
                *w = rng.gen_range(-limit..=limit);
            }
        }
        mlp
    }

    /// Layer widths `[in, hidden.., out]`.
    pub fn sizes(&self) -> Vec<usize> {
        let mut s: Vec<usize> = self.layers.iter().map(|l| l.inputs).collect();
        s.push(self.output_dim());
        s
    }

    /// Input width.
    pub fn input_dim(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inputs)
    }

    /// Output width.
    pub fn output_dim(&self) -> usize {
        self.layers.last().map_or(0, |l| l.outputs)
    }

    /// Total number of weights and biases.
    pub fn param_count(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.weights.len() + l.bias.len())
            .sum()
    }

    /// Zero gradients shaped like this MLP.
    pub fn zero_grads(&self) -> MlpGrads {
        MlpGrads {
            weights: self
                .layers
                .iter()
                .map(|l| vec![0.0; l.weights.len()])
                .collect(),
            bias: self
                .layers
                .iter()
                .map(|l| vec![0.0; l.bias.len()])
                .collect(),
        }
    }

    /// Prepares `ws` for `n` rows and returns the input buffer (n × in) to fill before
    /// [`Mlp::forward_in_place`].
    pub fn input_buffer<'w>(&self, n: usize, ws: &'w mut Workspace) -> &'w mut [f32] {
        let layers = self.layers.len();
        if ws.acts.len() != layers + 1 {
            ws.acts.resize(layers + 1, Vec::new());
        }
        resize(&mut ws.acts[0], n * self.input_dim());
        &mut ws.acts[0]
    }

    /// Forward pass over `n` rows whose input is already in `ws` (see
    /// [`Mlp::input_buffer`]); returns the output (n × out). Keeps the activations in
    /// `ws` for a backward pass.
    pub fn forward_in_place<'w>(&self, n: usize, ws: &'w mut Workspace) -> &'w [f32] {
        ws.rows = n;
        for (l, layer) in self.layers.iter().enumerate() {
            let (done, rest) = ws.acts.split_at_mut(l + 1);
            let input = &done[l];
            let out = &mut rest[0];
            resize(out, n * layer.outputs);
            let relu = l + 1 < self.layers.len();
            if tiles::dense_layer(n, layer, input, relu, out) {
                continue;
            }
            gemm(
                n,
                layer.inputs,
                layer.outputs,
                input,
                (layer.inputs, 1),
                &layer.weights,
                (layer.outputs, 1),
                0.0,
                out,
                layer.outputs,
            );
            // Bias and (for hidden layers) the ReLU in one pass over the product.
            for row in out.chunks_exact_mut(layer.outputs) {
                for (v, b) in row.iter_mut().zip(&layer.bias) {
                    let z = *v + b;
                    *v = if relu { z.max(0.0) } else { z };
                }
            }
        }
        &ws.acts[self.layers.len()]
    }

    /// Forward pass over `n` rows of `input` (n × in, row-major); returns the output
    /// (n × out) held in `ws`.
    pub fn forward<'w>(&self, input: &[f32], n: usize, ws: &'w mut Workspace) -> &'w [f32] {
        self.input_buffer(n, ws).copy_from_slice(input);
        self.forward_in_place(n, ws)
    }

    /// Backward pass for the forward pass recorded in `ws`, given `grad_out` = d loss /
    /// d output (n × out). Adds the weight gradients into `grads` when given (so zero it
    /// first), and when `want_input` is true leaves d loss / d input (n × in) in `ws`
    /// (read it with [`Mlp::grad_input`]).
    pub fn backward(
        &self,
        ws: &mut Workspace,
        grad_out: &[f32],
        mut grads: Option<&mut MlpGrads>,
        want_input: bool,
    ) {
        let n = ws.rows;
        let layers = self.layers.len();
        ws.delta.clear();
        ws.delta.extend_from_slice(grad_out);
        for l in (0..layers).rev() {
            let layer = &self.layers[l];
            let input = &ws.acts[l];
            if let Some(g) = grads.as_deref_mut() {
                // dW += inputᵀ · delta
                gemm(
                    layer.inputs,
                    n,
                    layer.outputs,
                    input,
                    (1, layer.inputs),
                    &ws.delta,
                    (layer.outputs, 1),
                    1.0,
                    &mut g.weights[l],
                    layer.outputs,
                );
                for row in ws.delta.chunks_exact(layer.outputs) {
                    for (gb, d) in g.bias[l].iter_mut().zip(row) {
                        *gb += d;
                    }
                }
            }
            if l == 0 && !want_input {
                break;
            }
            // delta_prev = delta · Wᵀ, then through the ReLU of the previous layer.
            resize(&mut ws.delta_prev, n * layer.inputs);
            gemm(
                n,
                layer.outputs,
                layer.inputs,
                &ws.delta,
                (layer.outputs, 1),
                &layer.weights,
                (1, layer.outputs),
                0.0,
                &mut ws.delta_prev,
                layer.inputs,
            );
            if l > 0 {
                for (d, a) in ws.delta_prev.iter_mut().zip(input) {
                    if *a <= 0.0 {
                        *d = 0.0;
                    }
                }
            }
            std::mem::swap(&mut ws.delta, &mut ws.delta_prev);
        }
        if want_input {
            std::mem::swap(&mut ws.grad_input, &mut ws.delta);
        }
    }

    /// d loss / d input (n × in) from the last [`Mlp::backward`] with `want_input`.
    pub fn grad_input<'w>(&self, ws: &'w Workspace) -> &'w [f32] {
        &ws.grad_input
    }

    /// Every parameter tensor in a fixed order (w0, b0, w1, b1, ...), for optimisers.
    pub fn params_mut(&mut self) -> Vec<&mut Vec<f32>> {
        let mut out = Vec::with_capacity(2 * self.layers.len());
        for l in &mut self.layers {
            out.push(&mut l.weights);
            out.push(&mut l.bias);
        }
        out
    }

    /// True when every weight and bias is finite.
    pub fn is_finite(&self) -> bool {
        self.layers
            .iter()
            .all(|l| l.weights.iter().chain(&l.bias).all(|v| v.is_finite()))
    }
}

impl MlpGrads {
    /// Sets every gradient to zero.
    pub fn zero(&mut self) {
        for v in self.weights.iter_mut().chain(self.bias.iter_mut()) {
            v.fill(0.0);
        }
    }

    /// Every gradient tensor in the order of [`Mlp::params_mut`].
    pub fn tensors(&self) -> Vec<&Vec<f32>> {
        let mut out = Vec::with_capacity(2 * self.weights.len());
        for (w, b) in self.weights.iter().zip(&self.bias) {
            out.push(w);
            out.push(b);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// `act(in · W + b)` the plain way, in f64.
    fn naive(n: usize, layer: &Layer, input: &[f32], relu: bool) -> Vec<f64> {
        let (k, c) = (layer.inputs, layer.outputs);
        let mut out = vec![0f64; n * c];
        for r in 0..n {
            for j in 0..c {
                let mut v = f64::from(layer.bias[j]);
                for i in 0..k {
                    v += f64::from(input[r * k + i]) * f64::from(layer.weights[i * c + j]);
                }
                out[r * c + j] = if relu { v.max(0.0) } else { v };
            }
        }
        out
    }

    fn layer(k: usize, c: usize, rng: &mut rand_pcg::Pcg64Mcg) -> Layer {
        Layer {
            inputs: k,
            outputs: c,
            weights: (0..k * c).map(|_| rng.gen_range(-1.0..1.0)).collect(),
            bias: (0..c).map(|_| rng.gen_range(-1.0..1.0)).collect(),
        }
    }

    fn close(got: &[f32], want: &[f64]) {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!(
                (f64::from(*g) - w).abs() < 1e-4 * w.abs().max(1.0),
                "{g} vs {w}"
            );
        }
    }

    #[test]
    fn every_tiled_kernel_matches_the_plain_product() {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(4);
        for &(n, k, c) in &[
            (1, 39, 64),
            (7, 39, 64),
            (13, 64, 32),
            (25, 5, 16),
            (6, 3, 48),
        ] {
            let l = layer(k, c, &mut rng);
            let input: Vec<f32> = (0..n * k).map(|_| rng.gen_range(-1.0..1.0)).collect();
            for relu in [false, true] {
                let want = naive(n, &l, &input, relu);
                let mut out = vec![f32::NAN; n * c];
                if tiles::dense_layer(n, &l, &input, relu, &mut out) {
                    close(&out, &want);
                }
                #[cfg(target_arch = "x86_64")]
                {
                    use std::arch::is_x86_feature_detected as has;
                    let mut out = vec![f32::NAN; n * c];
                    let p = tiles::x86::Panel {
                        n,
                        k,
                        k1: k,
                        cols: c,
                        a: input.as_ptr(),
                        a2: std::ptr::null(),
                        w: l.weights.as_ptr(),
                        bias: l.bias.as_ptr(),
                        res: std::ptr::null(),
                        out: out.as_mut_ptr(),
                        relu,
                    };
                    if has!("avx2") && has!("fma") && c % 16 == 0 {
                        // SAFETY: features checked; lengths are exactly n·k, k·c, c, n·c.
                        unsafe { tiles::x86::avx2::<6, 2>(&p) };
                        close(&out, &want);
                    }
                    if has!("avx512f") && c % 16 == 0 {
                        // SAFETY: as above.
                        unsafe { tiles::x86::avx512::<12, 1>(&p) };
                        close(&out, &want);
                    }
                }
                // The sgemm path of the forward pass for the same layer.
                let mut mm = vec![0f32; n * c];
                matmul(n, k, c, &input, &l.weights, &mut mm);
                for (row, _) in mm.chunks_exact_mut(c).zip(0..n) {
                    for (v, b) in row.iter_mut().zip(&l.bias) {
                        *v += b;
                        if relu {
                            *v = v.max(0.0);
                        }
                    }
                }
                close(&mm, &want);
            }
        }
    }

    #[test]
    fn few_row_kernels_match_the_plain_product() {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
        let l = layer(39, 64, &mut rng);
        let delta: Vec<f32> = (0..2 * 64).map(|_| rng.gen_range(-1.0..1.0)).collect();
        // delta · Wᵀ (2 × 39) through the dot-product kernel.
        let mut got = vec![0f32; 2 * 39];
        gemm(
            2,
            64,
            39,
            &delta,
            (64, 1),
            &l.weights,
            (1, 64),
            0.0,
            &mut got,
            39,
        );
        for r in 0..2 {
            for j in 0..39 {
                let want: f64 = (0..64)
                    .map(|o| f64::from(delta[r * 64 + o]) * f64::from(l.weights[j * 64 + o]))
                    .sum();
                close(&got[r * 39 + j..r * 39 + j + 1], &[want]);
            }
        }
    }
}
