//! Stage costs as data (thesis 4.2): a task's cost c(x, u) is a list of terms in its
//! config, not code. Evaluated for a batch of rows in the planners' rollout pass, with its
//! gradient for the gradient planner.
//!
//! Cart-pole (eq. 4.10), state [x, θ, ẋ, θ̇]:
//! ```toml
//! [[cost.terms]]
//! kind = "state_quadratic"
//! indices = [0, 1]
//! weights = [1.0, 1e6]
//! [[cost.terms]]
//! kind = "action_quadratic"
//! weight = 0.1
//! ```
//! Insertion (eq. 4.16): `state_quadratic` on p (target p_r) and q (target q_r), weight
//! 0.02 on q̇, `action_quadratic` 0.001 (0.05 for the gradient planner, eq. 4.17) and
//! `log_distance` on p with target p_r, weight 1, alpha 1e-5.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::model::mlp::with_wide_vectors;

/// One additive term of the stage cost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CostTerm {
    /// `weight · Σ_i weights[i] · (x[indices[i]] − target[i])²`.
    StateQuadratic {
        /// State indices penalised.
        indices: Vec<usize>,
        /// Target per index (state units). Default: all zero.
        #[serde(default)]
        target: Option<Vec<f32>>,
        /// Overall weight. Default 1.
        #[serde(default = "one")]
        weight: f32,
        /// Per-index weights. Default: all one.
        #[serde(default)]
        weights: Option<Vec<f32>>,
    },
    /// `weight · Σ_j weights[j] · u[j]²` over all action dimensions.
    ActionQuadratic {
        /// Overall weight. Default 1.
        #[serde(default = "one")]
        weight: f32,
        /// Per-action-dimension weights. Default: all one.
        #[serde(default)]
        weights: Option<Vec<f32>>,
    },
    /// Lorentzian ρ-function (Levine et al.; thesis eq. 4.16):
    /// `weight · ln(Σ_i (x[indices[i]] − target[i])² + alpha)`.
    LogDistance {
        /// State indices of the distance.
        indices: Vec<usize>,
        /// Target per index (state units).
        target: Vec<f32>,
        /// Weight w_l. Default 1.
        #[serde(default = "one")]
        weight: f32,
        /// α > 0, the squared distance at which the term flattens. Default 1e-5.
        #[serde(default = "default_alpha")]
        alpha: f32,
    },
}

fn one() -> f32 {
    1.0
}

fn default_alpha() -> f32 {
    1e-5
}

/// The stage cost c(x, u): a sum of terms.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostConfig {
    /// The terms, summed.
    pub terms: Vec<CostTerm>,
}

impl CostConfig {
    /// The thesis' insertion cost over the state [q (7), q̇ (7), p (9: tip, middle, top),
    /// …]: ‖p − p_r‖² + ‖q − q_r‖² + 0.02 ‖q̇‖² + `action_weight` ‖u‖² +
    /// log(‖p − p_r‖² + 1e-5) — eq. 4.16 with `action_weight` 0.001, eq. 4.17 with 0.05.
    /// The configs/insertion-*.toml files spell out the same terms.
    pub fn insertion(p_r: &[f32; 9], q_r: &[f32; 7], action_weight: f32) -> CostConfig {
        let p: Vec<usize> = (14..23).collect();
        CostConfig {
            terms: vec![
                CostTerm::StateQuadratic {
                    indices: p.clone(),
                    target: Some(p_r.to_vec()),
                    weight: 1.0,
                    weights: None,
                },
                CostTerm::StateQuadratic {
                    indices: (0..7).collect(),
                    target: Some(q_r.to_vec()),
                    weight: 1.0,
                    weights: None,
                },
                CostTerm::StateQuadratic {
                    indices: (7..14).collect(),
                    target: None,
                    weight: 0.02,
                    weights: None,
                },
                CostTerm::ActionQuadratic {
                    weight: action_weight,
                    weights: None,
                },
                CostTerm::LogDistance {
                    indices: p,
                    target: p_r.to_vec(),
                    weight: 1.0,
                    alpha: 1e-5,
                },
            ],
        }
    }
}

/// A configuration the cost cannot be built from.
#[derive(Debug, Error)]
pub enum CostError {
    /// A state index is out of range.
    #[error(
        "cost term {term} ({kind}): state index {index} out of range for state dim {state_dim}"
    )]
    Index {
        /// Term number (0-based).
        term: usize,
        /// Term kind.
        kind: &'static str,
        /// The index.
        index: usize,
        /// The state dimension.
        state_dim: usize,
    },
    /// A list has the wrong length.
    #[error("cost term {term} ({kind}): {what} has {got} values, expected {expected}")]
    Length {
        /// Term number (0-based).
        term: usize,
        /// Term kind.
        kind: &'static str,
        /// The list.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length it must have.
        expected: usize,
    },
    /// A number is non-finite or out of range.
    #[error("cost term {term} ({kind}): {what}")]
    Value {
        /// Term number (0-based).
        term: usize,
        /// Term kind.
        kind: &'static str,
        /// What is wrong.
        what: String,
    },
}

#[derive(Clone, Debug)]
enum Term {
    /// Σ w_i (x[idx_i] − t_i)²
    State {
        idx: Vec<usize>,
        target: Vec<f32>,
        w: Vec<f32>,
    },
    /// Σ w_j u_j²
    Action { w: Vec<f32> },
    /// w · ln(Σ (x[idx_i] − t_i)² + α)
    Log {
        idx: Vec<usize>,
        target: Vec<f32>,
        w: f32,
        alpha: f32,
    },
}

/// The terms merged into dense per-dimension arrays, so that a row's cost is a few
/// vectorised passes over x and u instead of a walk through index lists: every quadratic
/// state term folds into one weight and target per state dimension, every log term into a
/// multiplicity and target per dimension. Built when the terms allow it (no index with two
/// different targets); a weight of zero marks a dimension that no term reads, which is
/// skipped so that a non-finite value there cannot reach the cost.
#[derive(Clone, Debug)]
struct Dense {
    wx: Vec<f32>,
    tx: Vec<f32>,
    wu: Vec<f32>,
    /// Per log term: multiplicity per state dimension, target per dimension, weight, α.
    logs: Vec<(Vec<f32>, Vec<f32>, f32, f32)>,
    /// The same terms as a list of the state columns read, for [`Dense::stage_rows`]'
    /// rows-in-lanes blocks; None when there are more than [`MAX_LOGS`] log terms.
    cols: Option<Columns>,
    /// The same terms as padded per-column vectors, for the AVX-512 row-major blocks of
    /// [`Dense::stage_rows`]; None when [`Dense::cols`] is None or the shape is not one
    /// they take (see [`RowPlan`]).
    rows: Option<RowPlan>,
}

/// Log terms the rows-in-lanes blocks take (more fall back to row-by-row).
const MAX_LOGS: usize = 4;

/// Rows per rows-in-lanes block of [`Dense::stage_rows`].
const BLOCK: usize = 16;

/// The columns a dense cost reads: one entry per (state column, target) pair, whose
/// squared distance `d²` adds `wq · d²` to the quadratic sum and `mult[k] · d²` to log
/// term k's distance (so that a column shared by a quadratic and a log term with the same
/// target is read and squared once), and the action columns with their weights.
#[derive(Clone, Debug)]
struct Columns {
    /// State column of each entry.
    col: Vec<usize>,
    /// Target of each entry.
    target: Vec<f32>,
    /// Quadratic weight of each entry (0 when only log terms read it).
    wq: Vec<f32>,
    /// Multiplicity per entry and log term, entry-major (`entries × logs.len()`).
    mult: Vec<f32>,
    /// Action columns with a non-zero weight, and the weights.
    ucol: Vec<usize>,
    wu: Vec<f32>,
}

impl Columns {
    fn build(d: &Dense) -> Option<Columns> {
        let nl = d.logs.len();
        if nl > MAX_LOGS {
            return None;
        }
        let mut c = Columns {
            col: Vec::new(),
            target: Vec::new(),
            wq: Vec::new(),
            mult: Vec::new(),
            ucol: Vec::new(),
            wu: Vec::new(),
        };
        let entry = |c: &mut Columns, j: usize, t: f32| -> usize {
            let found = c
                .col
                .iter()
                .zip(&c.target)
                .position(|(&cj, ct)| cj == j && ct.to_bits() == t.to_bits());
            found.unwrap_or_else(|| {
                c.col.push(j);
                c.target.push(t);
                c.wq.push(0.0);
                c.mult.extend(std::iter::repeat_n(0.0, nl));
                c.col.len() - 1
            })
        };
        for (j, (&w, &t)) in d.wx.iter().zip(&d.tx).enumerate() {
            if w != 0.0 {
                let e = entry(&mut c, j, t);
                c.wq[e] += w;
            }
        }
        for (k, (mult, t, _, _)) in d.logs.iter().enumerate() {
            for (j, (&mu, &t)) in mult.iter().zip(t).enumerate() {
                if mu != 0.0 {
                    let e = entry(&mut c, j, t);
                    c.mult[e * nl + k] += mu;
                }
            }
        }
        for (j, &w) in d.wu.iter().enumerate() {
            if w != 0.0 {
                c.ucol.push(j);
                c.wu.push(w);
            }
        }
        Some(c)
    }
}

/// The columns of [`Columns`] as padded vectors for the row-major AVX-512 blocks
/// ([`blocks_rows_avx512`]), for the shapes they take: at most 32 state columns (two
/// chunks of [`BLOCK`]), at most 16 action columns, at most one log term, and every
/// state column read with one target (so each row's `d = x − target` is squared once and
/// weighted by `wq` into the quadratic sum and by `mult` into the log term's distance).
/// Columns no term reads are masked off the load, so a non-finite value there never
/// reaches the cost. Padding lanes hold zeros.
#[derive(Clone, Debug)]
struct RowPlan {
    /// Chunks of 16 state columns: 1 or 2.
    x_chunks: usize,
    /// Log terms: 0 or 1.
    logs: usize,
    target: [f32; 2 * BLOCK],
    wq: [f32; 2 * BLOCK],
    mult: [f32; 2 * BLOCK],
    /// Per chunk, the lanes read (columns below s that a term reads).
    mask: [u16; 2],
    wu: [f32; BLOCK],
    /// The action lanes with a non-zero weight.
    u_mask: u16,
}

impl RowPlan {
    /// None when the shape is not one the row-major blocks take.
    fn build(c: &Columns, s: usize, m: usize, logs: usize) -> Option<RowPlan> {
        if s == 0 || s > 2 * BLOCK || m > BLOCK || logs > 1 {
            return None;
        }
        let mut rp = RowPlan {
            x_chunks: s.div_ceil(BLOCK),
            logs,
            target: [0.0; 2 * BLOCK],
            wq: [0.0; 2 * BLOCK],
            mult: [0.0; 2 * BLOCK],
            mask: [0; 2],
            wu: [0.0; BLOCK],
            u_mask: 0,
        };
        for (e, (&j, (&t, &w))) in c.col.iter().zip(c.target.iter().zip(&c.wq)).enumerate() {
            let bit = 1 << (j % BLOCK);
            if rp.mask[j / BLOCK] & bit != 0 {
                return None; // a column read with two targets
            }
            rp.mask[j / BLOCK] |= bit;
            rp.target[j] = t;
            rp.wq[j] = w;
            if logs == 1 {
                rp.mult[j] = c.mult[e];
            }
        }
        for (&j, &w) in c.ucol.iter().zip(&c.wu) {
            rp.wu[j] = w;
            rp.u_mask |= 1 << j;
        }
        Some(rp)
    }
}

/// ln(x) by Cephes' `logf` (range reduction to [√½, √2) and a degree-9 polynomial,
/// relative error about 1e-7), branch-free so that a loop of it vectorises; x that is not
/// positive, normal and finite goes to the standard `ln`.
#[inline(always)]
pub fn ln_fast(x: f32) -> f32 {
    let v = ln_poly(x);
    if ln_poly_valid(x) {
        v
    } else {
        x.ln()
    }
}

#[inline(always)]
fn ln_poly_valid(x: f32) -> bool {
    let b = x.to_bits();
    (0x0080_0000..0x7f80_0000).contains(&b)
}

#[inline(always)]
fn ln_poly(x: f32) -> f32 {
    const SQRT_HALF: f32 = std::f32::consts::FRAC_1_SQRT_2;
    let bits = x.to_bits();
    let e = ((bits >> 23) & 0xff) as i32 - 126;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f00_0000);
    let small = m < SQRT_HALF;
    let e = (e - i32::from(small)) as f32;
    let m = if small { m + m } else { m } - 1.0;
    let z = m * m;
    let mut y = 7.037_683_6e-2;
    for c in [
        -1.151_461e-1,
        1.167_699_9e-1,
        -1.242_014_1e-1,
        1.424_932_3e-1,
        -1.666_805_8e-1,
        2.000_071_4e-1,
        -2.499_999_4e-1,
        3.333_333e-1,
    ] {
        y = y * m + c;
    }
    y = y * m * z;
    y += -2.121_944_4e-4 * e;
    y += -0.5 * z;
    m + y + 0.693_359_4 * e
}

/// Σ_k (x[idx[k]] − target[k])², the squared distance of the Lorentzian term.
#[inline]
fn sq_dist(x: &[f32], idx: &[usize], target: &[f32]) -> f32 {
    idx.iter()
        .zip(target)
        .map(|(&i, t)| {
            let d = x[i] - t;
            d * d
        })
        .sum()
}

/// `Σ_j w_j (x_j − t_j)²` over the dimensions with `w_j ≠ 0`, in 8 lanes.
#[inline(always)]
fn weighted_sq(x: &[f32], t: &[f32], w: &[f32]) -> f32 {
    const L: usize = 8;
    let mut acc = [0f32; L];
    let n = x.len().min(t.len()).min(w.len());
    let (xc, tc, wc) = (
        x[..n].chunks_exact(L),
        t[..n].chunks_exact(L),
        w[..n].chunks_exact(L),
    );
    let rest = n - n % L;
    for ((x, t), w) in xc.zip(tc).zip(wc) {
        for l in 0..L {
            let d = x[l] - t[l];
            let v = w[l] * d * d;
            acc[l] += if w[l] != 0.0 { v } else { 0.0 };
        }
    }
    let mut sum: f32 = acc.iter().sum();
    for j in rest..n {
        if w[j] != 0.0 {
            let d = x[j] - t[j];
            sum += w[j] * d * d;
        }
    }
    sum
}

impl Dense {
    /// Merges the terms, or None when an index has two different targets.
    fn build(terms: &[Term], state_dim: usize, action_dim: usize) -> Option<Dense> {
        let mut wx = vec![0f32; state_dim];
        let mut tx = vec![0f32; state_dim];
        let mut wu = vec![0f32; action_dim];
        let mut logs = Vec::new();
        // Merges weight w at target t into dimension i; false on conflicting targets.
        fn merge(w_acc: &mut [f32], t_acc: &mut [f32], i: usize, w: f32, t: f32) -> bool {
            if w_acc[i] != 0.0 && t_acc[i] != t {
                return false;
            }
            w_acc[i] += w;
            t_acc[i] = t;
            // Weights that cancel to exactly 0 would hide the dimension; keep it exact.
            w_acc[i] != 0.0 || w == 0.0
        }
        for term in terms {
            match term {
                Term::State { idx, target, w } => {
                    for ((&i, &t), &w) in idx.iter().zip(target).zip(w) {
                        if w != 0.0 && !merge(&mut wx, &mut tx, i, w, t) {
                            return None;
                        }
                    }
                }
                Term::Action { w } => {
                    for (acc, w) in wu.iter_mut().zip(w) {
                        *acc += w;
                    }
                }
                Term::Log {
                    idx,
                    target,
                    w,
                    alpha,
                } => {
                    let mut mult = vec![0f32; state_dim];
                    let mut t_log = vec![0f32; state_dim];
                    for (&i, &t) in idx.iter().zip(target) {
                        if !merge(&mut mult, &mut t_log, i, 1.0, t) {
                            return None;
                        }
                    }
                    logs.push((mult, t_log, *w, *alpha));
                }
            }
        }
        let mut d = Dense {
            wx,
            tx,
            wu,
            logs,
            cols: None,
            rows: None,
        };
        d.cols = Columns::build(&d);
        d.rows = d
            .cols
            .as_ref()
            .and_then(|c| RowPlan::build(c, state_dim, action_dim, d.logs.len()));
        Some(d)
    }

    #[inline]
    fn stage(&self, x: &[f32], u: &[f32]) -> f32 {
        let mut c = weighted_sq(x, &self.tx, &self.wx);
        for (uv, w) in u.iter().zip(&self.wu) {
            c += w * uv * uv;
        }
        for (mult, t, w, alpha) in &self.logs {
            c += w * ln_fast(weighted_sq(x, t, mult) + alpha);
        }
        c
    }

    /// `out[i] = c(x_i, u_i)` for the rows one row at a time (each row's weighted squares
    /// summed across vector lanes), the log terms' logarithms taken over blocks of rows at
    /// once so that they vectorise. The rows after the last full rows-in-lanes block.
    #[inline(always)]
    fn stage_rows_by_row(&self, xs: &[f32], us: &[f32], s: usize, m: usize, out: &mut [f32]) {
        const CHUNK: usize = 64;
        let mut d2 = [0f32; CHUNK];
        for (c, out) in out.chunks_mut(CHUNK).enumerate() {
            let r0 = c * CHUNK;
            for (i, o) in out.iter_mut().enumerate() {
                let (x, u) = (
                    &xs[(r0 + i) * s..(r0 + i + 1) * s],
                    &us[(r0 + i) * m..(r0 + i + 1) * m],
                );
                let mut v = weighted_sq(x, &self.tx, &self.wx);
                for (uv, w) in u.iter().zip(&self.wu) {
                    v += w * uv * uv;
                }
                *o = v;
            }
            let mut all_valid = true;
            for (mult, t, w, alpha) in &self.logs {
                let d2 = &mut d2[..out.len()];
                for (i, d) in d2.iter_mut().enumerate() {
                    let x = &xs[(r0 + i) * s..(r0 + i + 1) * s];
                    *d = weighted_sq(x, t, mult) + alpha;
                }
                for (o, d) in out.iter_mut().zip(d2.iter()) {
                    all_valid &= ln_poly_valid(*d);
                    *o += w * ln_poly(*d);
                }
            }
            if !all_valid {
                // Rare (a non-finite state): redo the chunk row by row with the
                // standard logarithm where the polynomial does not apply.
                for (i, o) in out.iter_mut().enumerate() {
                    let x = &xs[(r0 + i) * s..(r0 + i + 1) * s];
                    *o = self.stage(x, &us[(r0 + i) * m..(r0 + i + 1) * m]);
                }
            }
        }
    }

    /// `out[i] = c(x_i, u_i)` for the rows (xs n × s, us n × m). With AVX-512, every row
    /// through [`blocks_rows_avx512`] (contiguous loads per row, the sums reduced across
    /// a block's rows at once). Otherwise blocks of [`BLOCK`] rows with the rows in vector
    /// lanes (each column the cost reads gathered from the block's rows, its squared
    /// distance shared by the quadratic and the log terms, the logarithms of the block at
    /// once), with AVX2 gathers when the CPU has them, and the rows after the last full
    /// block one by one.
    fn stage_rows(&self, xs: &[f32], us: &[f32], s: usize, m: usize, out: &mut [f32]) {
        let n = out.len();
        #[cfg(target_arch = "x86_64")]
        if let Some(rp) = &self.rows {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has the feature the function is compiled for.
                unsafe { blocks_rows_avx512(self, rp, xs, us, s, m, out) };
                return;
            }
        }
        let full = match &self.cols {
            Some(_) if s > 0 && s <= GATHER_MAX && m <= GATHER_MAX => n - n % BLOCK,
            _ => 0,
        };
        if let Some(c) = self.cols.as_ref().filter(|_| full > 0) {
            let (xs_b, us_b, out_b) = (&xs[..full * s], &us[..full * m], &mut out[..full]);
            let mut done = false;
            #[cfg(target_arch = "x86_64")]
            {
                use std::arch::is_x86_feature_detected as has;
                if has!("avx2") && has!("fma") {
                    // SAFETY: the CPU has the features the function is compiled for.
                    unsafe { blocks_avx2(self, c, xs_b, us_b, s, m, out_b) };
                    done = true;
                }
            }
            if !done {
                blocks_portable(self, c, xs_b, us_b, s, m, out_b);
            }
        }
        if full < n {
            with_wide_vectors(
                #[inline(always)]
                || {
                    self.stage_rows_by_row(
                        &xs[full * s..n * s],
                        &us[full * m..n * m],
                        s,
                        m,
                        &mut out[full..],
                    )
                },
            );
        }
    }

    /// `out[i] = c(x_i, u_i)` over the full blocks of [`BLOCK`] rows of `out` (its length
    /// a multiple of BLOCK) with the rows in lanes; `gx(xb, j)` / `gu(ub, j)` give column j
    /// of a block's state rows `xb` (BLOCK × s) and action rows `ub` (BLOCK × m).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn blocks(
        &self,
        c: &Columns,
        xs: &[f32],
        us: &[f32],
        s: usize,
        m: usize,
        out: &mut [f32],
        gx: impl Fn(&[f32], usize) -> [f32; BLOCK],
        gu: impl Fn(&[f32], usize) -> [f32; BLOCK],
    ) {
        let nl = self.logs.len().min(MAX_LOGS);
        for (b, o) in out.chunks_exact_mut(BLOCK).enumerate() {
            let xb = &xs[b * BLOCK * s..(b + 1) * BLOCK * s];
            let ub = &us[b * BLOCK * m..(b + 1) * BLOCK * m];
            let mut quad = [0f32; BLOCK];
            let mut dist = [[0f32; BLOCK]; MAX_LOGS];
            for (e, (&j, (&t, &w))) in c.col.iter().zip(c.target.iter().zip(&c.wq)).enumerate() {
                let v = gx(xb, j);
                let mut d2 = [0f32; BLOCK];
                for l in 0..BLOCK {
                    let d = v[l] - t;
                    d2[l] = d * d;
                    quad[l] += w * d2[l];
                }
                for (dk, &mu) in dist[..nl].iter_mut().zip(&c.mult[e * nl..(e + 1) * nl]) {
                    for l in 0..BLOCK {
                        dk[l] += mu * d2[l];
                    }
                }
            }
            for (&j, &w) in c.ucol.iter().zip(&c.wu) {
                let v = gu(ub, j);
                for l in 0..BLOCK {
                    quad[l] += w * v[l] * v[l];
                }
            }
            self.finish(quad, &dist[..nl], xb, ub, s, m, o);
        }
    }

    /// The end of a block: `out[l] = quad[l] + Σ_k w_k · ln(dist[k][l] + α_k)`, a row
    /// redone alone when one of its logarithms' arguments is not positive and finite.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn finish(
        &self,
        mut quad: [f32; BLOCK],
        dist: &[[f32; BLOCK]],
        xs: &[f32],
        us: &[f32],
        s: usize,
        m: usize,
        out: &mut [f32],
    ) {
        // Per lane: whether every logarithm's argument is one the polynomial takes.
        let mut valid = [true; BLOCK];
        for (dk, &(_, _, w, alpha)) in dist.iter().zip(&self.logs) {
            for l in 0..BLOCK {
                let a = dk[l] + alpha;
                valid[l] &= ln_poly_valid(a);
                quad[l] += w * ln_poly(a);
            }
        }
        out.copy_from_slice(&quad[..out.len()]);
        for (l, o) in out.iter_mut().enumerate() {
            if !valid[l] {
                // Rare (a non-finite state): this row again, with the standard logarithm
                // where the polynomial does not apply. The block's other rows keep theirs.
                *o = self.stage(&xs[l * s..(l + 1) * s], &us[l * m..(l + 1) * m]);
            }
        }
    }
}

/// Largest row stride the gathers' 32-bit lane offsets take (wider rows go row by row).
const GATHER_MAX: usize = (i32::MAX as usize) / BLOCK;

/// Column `col` of the [`BLOCK`] rows of stride `stride` in `base`, one lane per row.
#[inline(always)]
fn gather_lanes(base: &[f32], stride: usize, col: usize) -> [f32; BLOCK] {
    let mut v = [0f32; BLOCK];
    for (l, v) in v.iter_mut().enumerate() {
        *v = base[l * stride + col];
    }
    v
}

/// Full blocks of [`BLOCK`] rows, each column gathered lane by lane (no SIMD gathers):
/// the version for CPUs without AVX2 and for blocks the gather versions cannot take.
fn blocks_portable(
    d: &Dense,
    c: &Columns,
    xs: &[f32],
    us: &[f32],
    s: usize,
    m: usize,
    out: &mut [f32],
) {
    d.blocks(
        c,
        xs,
        us,
        s,
        m,
        out,
        |base, col| gather_lanes(base, s, col),
        |base, col| gather_lanes(base, m, col),
    );
}

/// Every row of [`Dense::stage_rows`] with AVX-512, row-major: in blocks of [`BLOCK`]
/// rows (the last one short), each row's state and action are loaded a chunk of 16
/// columns at a time (the columns the cost does not read masked off), their weighted
/// squares summed into one vector per row for the quadratic part and one for the log
/// term, and the block's vectors reduced across lanes together ([`lane_sums16`]), so that
/// lane l holds row l's sums. No gathers: a row is two contiguous loads at the insertion
/// task's 32 states. A row's result depends only on that row.
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn blocks_rows_avx512(
    d: &Dense,
    rp: &RowPlan,
    xs: &[f32],
    us: &[f32],
    s: usize,
    m: usize,
    out: &mut [f32],
) {
    let n = out
        .len()
        .min(xs.len() / s)
        .min(us.len().checked_div(m).unwrap_or(usize::MAX));
    match (rp.x_chunks, rp.logs) {
        (1, 0) => rows_kernel::<1, 0>(d, rp, xs, us, s, m, n, out),
        (1, _) => rows_kernel::<1, 1>(d, rp, xs, us, s, m, n, out),
        (_, 0) => rows_kernel::<2, 0>(d, rp, xs, us, s, m, n, out),
        _ => rows_kernel::<2, 1>(d, rp, xs, us, s, m, n, out),
    }
}

/// [`blocks_rows_avx512`] for `XC` chunks of state columns and `NL` log terms, the plan's
/// vectors held in registers across the rows.
///
/// # Safety
/// The CPU must have AVX-512F; `n` rows of `xs` (stride s ≤ 16 · XC) and `us` (stride
/// m ≤ 16) exist.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
// Indexing by chunk and log term keeps the parallel fixed-size arrays in registers.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
unsafe fn rows_kernel<const XC: usize, const NL: usize>(
    d: &Dense,
    rp: &RowPlan,
    xs: &[f32],
    us: &[f32],
    s: usize,
    m: usize,
    n: usize,
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    // Lanes of chunk c that lie inside a row of `width` columns.
    let inside = |c: usize, width: usize| -> u16 {
        let left = width.saturating_sub(c * BLOCK).min(BLOCK);
        ((1u32 << left) - 1) as u16
    };
    let mut mask = [0u16; XC];
    let (mut t, mut wq) = ([_mm512_setzero_ps(); XC], [_mm512_setzero_ps(); XC]);
    let mut mu = [[_mm512_setzero_ps(); XC]; NL];
    for c in 0..XC {
        mask[c] = rp.mask[c] & inside(c, s);
        t[c] = _mm512_loadu_ps(rp.target.as_ptr().add(c * BLOCK));
        wq[c] = _mm512_loadu_ps(rp.wq.as_ptr().add(c * BLOCK));
        for k in 0..NL {
            mu[k][c] = _mm512_loadu_ps(rp.mult.as_ptr().add(c * BLOCK));
        }
    }
    let umask = rp.u_mask & inside(0, m);
    let wu = _mm512_loadu_ps(rp.wu.as_ptr());
    for b0 in (0..n).step_by(BLOCK) {
        let rows = (n - b0).min(BLOCK);
        let mut quad = [_mm512_setzero_ps(); BLOCK];
        let mut dist = [[_mm512_setzero_ps(); BLOCK]; NL];
        for r in 0..rows {
            let x = xs.as_ptr().add((b0 + r) * s);
            let mut q = _mm512_setzero_ps();
            let mut dk = [_mm512_setzero_ps(); NL];
            for c in 0..XC {
                // SAFETY: masked-off lanes are not read; the others are columns < s of
                // row b0 + r < n.
                let v = _mm512_maskz_loadu_ps(mask[c], x.add(c * BLOCK));
                let dv = _mm512_sub_ps(v, t[c]);
                let sq = _mm512_maskz_mul_ps(mask[c], dv, dv);
                q = _mm512_fmadd_ps(wq[c], sq, q);
                for k in 0..NL {
                    dk[k] = _mm512_fmadd_ps(mu[k][c], sq, dk[k]);
                }
            }
            // SAFETY: as above, for the action row of m ≤ 16 columns.
            let v = _mm512_maskz_loadu_ps(umask, us.as_ptr().add((b0 + r) * m));
            q = _mm512_fmadd_ps(_mm512_mul_ps(wu, v), v, q);
            quad[r] = q;
            for k in 0..NL {
                dist[k][r] = dk[k];
            }
        }
        let q = std::mem::transmute::<__m512, [f32; BLOCK]>(lane_sums16(&quad));
        let mut dl = [[0f32; BLOCK]; NL];
        for k in 0..NL {
            dl[k] = std::mem::transmute::<__m512, [f32; BLOCK]>(lane_sums16(&dist[k]));
        }
        d.finish(
            q,
            &dl,
            &xs[b0 * s..(b0 + rows) * s],
            &us[b0 * m..(b0 + rows) * m],
            s,
            m,
            &mut out[b0..b0 + rows],
        );
    }
}

/// Lane l of the result is the sum of the 16 lanes of `v[l]` (a transposing reduction:
/// four levels of shuffles and adds, 45 instructions for 16 sums). Each sum's order of
/// additions is fixed, whatever the other vectors hold.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn lane_sums16(v: &[std::arch::x86_64::__m512; BLOCK]) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    // Pairs of rows (a, b): per 128-bit chunk [a0 + a2, b0 + b2, a1 + a3, b1 + b3].
    let mut s = [_mm512_setzero_ps(); 8];
    for (i, s) in s.iter_mut().enumerate() {
        let (a, b) = (v[2 * i], v[2 * i + 1]);
        *s = _mm512_add_ps(_mm512_unpacklo_ps(a, b), _mm512_unpackhi_ps(a, b));
    }
    // Quads of rows: per chunk [a, b, c, d], each that row's sum over the chunk.
    let mut t = [_mm512_setzero_ps(); 4];
    for (i, t) in t.iter_mut().enumerate() {
        let (a, b) = (s[2 * i], s[2 * i + 1]);
        *t = _mm512_add_ps(
            _mm512_shuffle_ps::<0x44>(a, b),
            _mm512_shuffle_ps::<0xEE>(a, b),
        );
    }
    // Eight rows: chunks [rows 0-3 over chunks 0+1, over 2+3, rows 4-7 over 0+1, 2+3].
    let halves = |a: __m512, b: __m512| {
        _mm512_add_ps(
            _mm512_shuffle_f32x4::<0x88>(a, b),
            _mm512_shuffle_f32x4::<0xDD>(a, b),
        )
    };
    let (w0, w1) = (halves(t[0], t[1]), halves(t[2], t[3]));
    // Sixteen rows: chunk i holds rows 4i..4i + 4.
    halves(w0, w1)
}

/// The blocks of [`Dense::stage_rows`] with AVX2 gathers (two of 8 lanes per column).
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn blocks_avx2(
    d: &Dense,
    c: &Columns,
    xs: &[f32],
    us: &[f32],
    s: usize,
    m: usize,
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let offsets = |stride: usize| _mm256_mullo_epi32(lanes, _mm256_set1_epi32(stride as i32));
    let (ox, ou) = (offsets(s), offsets(m));
    let gather = |base: &[f32], stride: usize, off: __m256i, col: usize| -> [f32; BLOCK] {
        if col < stride && base.len() >= BLOCK * stride {
            // SAFETY: lane l of half h reads base[(8h + l) · stride + col], in bounds by
            // the check above.
            unsafe {
                let p = base.as_ptr().add(col);
                let lo = _mm256_i32gather_ps::<4>(p, off);
                let hi = _mm256_i32gather_ps::<4>(p.add(8 * stride), off);
                std::mem::transmute::<[__m256; 2], [f32; BLOCK]>([lo, hi])
            }
        } else {
            gather_lanes(base, stride, col)
        }
    };
    d.blocks(
        c,
        xs,
        us,
        s,
        m,
        out,
        |base, col| gather(base, s, ox, col),
        |base, col| gather(base, m, ou, col),
    );
}

/// A validated stage cost for fixed state and action dimensions.
#[derive(Clone, Debug)]
pub struct Cost {
    state_dim: usize,
    action_dim: usize,
    terms: Vec<Term>,
    dense: Option<Dense>,
}

impl Cost {
    /// Checks `cfg` against the dimensions (indices in range, list lengths, finite
    /// weights, α > 0) and builds the cost.
    pub fn new(cfg: &CostConfig, state_dim: usize, action_dim: usize) -> Result<Cost, CostError> {
        let mut terms = Vec::with_capacity(cfg.terms.len());
        for (t, term) in cfg.terms.iter().enumerate() {
            let kind = match term {
                CostTerm::StateQuadratic { .. } => "state_quadratic",
                CostTerm::ActionQuadratic { .. } => "action_quadratic",
                CostTerm::LogDistance { .. } => "log_distance",
            };
            let len = |what, got: usize, expected: usize| {
                if got == expected {
                    Ok(())
                } else {
                    Err(CostError::Length {
                        term: t,
                        kind,
                        what,
                        got,
                        expected,
                    })
                }
            };
            let finite = |what: &str, v: &[f32]| {
                if v.iter().all(|x| x.is_finite()) {
                    Ok(())
                } else {
                    Err(CostError::Value {
                        term: t,
                        kind,
                        what: format!("{what} must be finite"),
                    })
                }
            };
            let indices_ok = |idx: &[usize]| {
                idx.iter()
                    .find(|&&i| i >= state_dim)
                    .map_or(Ok(()), |&index| {
                        Err(CostError::Index {
                            term: t,
                            kind,
                            index,
                            state_dim,
                        })
                    })
            };
            terms.push(match term {
                CostTerm::StateQuadratic {
                    indices,
                    target,
                    weight,
                    weights,
                } => {
                    indices_ok(indices)?;
                    let target = target.clone().unwrap_or_else(|| vec![0.0; indices.len()]);
                    len("target", target.len(), indices.len())?;
                    let ws = weights.clone().unwrap_or_else(|| vec![1.0; indices.len()]);
                    len("weights", ws.len(), indices.len())?;
                    finite("target", &target)?;
                    finite("weights", &ws)?;
                    finite("weight", &[*weight])?;
                    Term::State {
                        idx: indices.clone(),
                        target,
                        w: ws.iter().map(|w| w * weight).collect(),
                    }
                }
                CostTerm::ActionQuadratic { weight, weights } => {
                    let ws = weights.clone().unwrap_or_else(|| vec![1.0; action_dim]);
                    len("weights", ws.len(), action_dim)?;
                    finite("weights", &ws)?;
                    finite("weight", &[*weight])?;
                    Term::Action {
                        w: ws.iter().map(|w| w * weight).collect(),
                    }
                }
                CostTerm::LogDistance {
                    indices,
                    target,
                    weight,
                    alpha,
                } => {
                    indices_ok(indices)?;
                    len("target", target.len(), indices.len())?;
                    finite("target", target)?;
                    finite("weight", &[*weight])?;
                    if !(alpha.is_finite() && *alpha > 0.0) {
                        return Err(CostError::Value {
                            term: t,
                            kind,
                            what: format!("alpha must be positive, got {alpha}"),
                        });
                    }
                    Term::Log {
                        idx: indices.clone(),
                        target: target.clone(),
                        w: *weight,
                        alpha: *alpha,
                    }
                }
            });
        }
        Ok(Cost {
            dense: Dense::build(&terms, state_dim, action_dim),
            state_dim,
            action_dim,
            terms,
        })
    }

    /// State dimension.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Action dimension.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// c(x, u) of one row.
    pub fn stage(&self, x: &[f32], u: &[f32]) -> f32 {
        if let Some(d) = &self.dense {
            return d.stage(x, u);
        }
        let mut c = 0.0;
        for term in &self.terms {
            c += match term {
                Term::State { idx, target, w } => idx
                    .iter()
                    .zip(target)
                    .zip(w)
                    .map(|((&i, t), w)| {
                        let d = x[i] - t;
                        w * d * d
                    })
                    .sum::<f32>(),
                Term::Action { w } => u.iter().zip(w).map(|(u, w)| w * u * u).sum::<f32>(),
                Term::Log {
                    idx,
                    target,
                    w,
                    alpha,
                } => w * (sq_dist(x, idx, target) + alpha).ln(),
            };
        }
        c
    }

    /// c(x_i, u_i) for n rows (xs n × s, us n × m) into `out` (n).
    pub fn stage_batch(&self, xs: &[f32], us: &[f32], n: usize, out: &mut [f32]) {
        let (s, m) = (self.state_dim, self.action_dim);
        if let Some(d) = &self.dense {
            let n = n.min(out.len());
            d.stage_rows(&xs[..n * s], &us[..n * m], s, m, &mut out[..n]);
            return;
        }
        for (i, o) in out.iter_mut().enumerate().take(n) {
            *o = self.stage(&xs[i * s..(i + 1) * s], &us[i * m..(i + 1) * m]);
        }
    }

    /// ∂c/∂x and ∂c/∂u of n rows, written (not added) into `gx` (n × s) and `gu` (n × m).
    pub fn grad_batch(&self, xs: &[f32], us: &[f32], n: usize, gx: &mut [f32], gu: &mut [f32]) {
        let (s, m) = (self.state_dim, self.action_dim);
        gx[..n * s].fill(0.0);
        gu[..n * m].fill(0.0);
        for r in 0..n {
            let x = &xs[r * s..(r + 1) * s];
            let u = &us[r * m..(r + 1) * m];
            let gxr = &mut gx[r * s..(r + 1) * s];
            let gur = &mut gu[r * m..(r + 1) * m];
            for term in &self.terms {
                match term {
                    Term::State { idx, target, w } => {
                        for ((&i, t), w) in idx.iter().zip(target).zip(w) {
                            gxr[i] += 2.0 * w * (x[i] - t);
                        }
                    }
                    Term::Action { w } => {
                        for ((g, u), w) in gur.iter_mut().zip(u).zip(w) {
                            *g += 2.0 * w * u;
                        }
                    }
                    Term::Log {
                        idx,
                        target,
                        w,
                        alpha,
                    } => {
                        let k = 2.0 * w / (sq_dist(x, idx, target) + alpha);
                        for (&i, t) in idx.iter().zip(target) {
                            gxr[i] += k * (x[i] - t);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn insertion() -> Cost {
        let cfg = CostConfig::insertion(
            &[
                0.4001, 0.0, 0.0218, 0.4001, 0.0, 0.0718, 0.4001, 0.0, 0.1218,
            ],
            &[-0.4418, 2.3409, 2.2246, 1.0392, -2.5351, 1.5942, 0.0],
            0.001,
        );
        Cost::new(&cfg, 23, 7).expect("valid")
    }

    fn rows(n: usize, s: usize, m: usize) -> (Vec<f32>, Vec<f32>) {
        let xs = (0..n * s)
            .map(|i| ((i * 37 % 101) as f32) * 0.03 - 1.5)
            .collect();
        let us = (0..n * m).map(|i| ((i * 13 % 29) as f32) - 14.0).collect();
        (xs, us)
    }

    /// Every block implementation (AVX-512, AVX2 where the CPU has them, the portable
    /// one) gives the row-by-row values, to float rounding, NaN rows included.
    #[test]
    fn cost_blocks_agree_with_rows() {
        let cost = insertion();
        let d = cost.dense.as_ref().expect("dense");
        let c = d.cols.as_ref().expect("columns");
        let (s, m, n) = (23, 7, 48);
        let (mut xs, us) = rows(n, s, m);
        xs[5 * s + 16] = f32::NAN;
        let mut want = vec![0f32; n];
        d.stage_rows_by_row(&xs, &us, s, m, &mut want);
        let check = |got: &[f32], what: &str| {
            for (r, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (g.is_nan() && w.is_nan()) || (g - w).abs() <= 1e-5 * w.abs().max(1.0),
                    "{what} row {r}: {g} vs {w}"
                );
            }
        };
        let mut got = vec![0f32; n];
        blocks_portable(d, c, &xs, &us, s, m, &mut got);
        check(&got, "portable");
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") && has!("fma") {
                got.fill(0.0);
                // SAFETY: the CPU has the features.
                unsafe { blocks_avx2(d, c, &xs, &us, s, m, &mut got) };
                check(&got, "avx2");
            }
            if has!("avx512f") {
                let rp = d.rows.as_ref().expect("row plan");
                // Full blocks and a short last one; a row alone gives the same bits.
                for rows in [n, 37] {
                    got.fill(0.0);
                    // SAFETY: the CPU has the feature.
                    unsafe {
                        blocks_rows_avx512(d, rp, &xs, &us, s, m, &mut got[..rows]);
                    }
                    check(&got[..rows], "avx512");
                    for r in [0, 17, rows - 1] {
                        let mut one = [0f32];
                        let (x, u) = (&xs[r * s..(r + 1) * s], &us[r * m..(r + 1) * m]);
                        // SAFETY: as above.
                        unsafe { blocks_rows_avx512(d, rp, x, u, s, m, &mut one) };
                        assert!(
                            one[0].to_bits() == got[r].to_bits()
                                || (one[0].is_nan() && got[r].is_nan()),
                            "row {r}: alone {} in the block {}",
                            one[0],
                            got[r]
                        );
                    }
                }
            }
        }
    }

    /// The lane sums of 16 vectors are each vector's sum.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn lane_sums16_sums_each_vector() {
        use std::arch::x86_64::*;
        if !std::arch::is_x86_feature_detected!("avx512f") {
            return;
        }
        let vals: Vec<[f32; BLOCK]> = (0..BLOCK)
            .map(|r| {
                std::array::from_fn(|l| ((r * 31 + l * 7) % 23) as f32 - 11.0 + r as f32 * 0.25)
            })
            .collect();
        // SAFETY: the CPU has the feature; the arrays are 16 floats.
        let got: [f32; BLOCK] = unsafe {
            let v: [__m512; BLOCK] = std::array::from_fn(|r| _mm512_loadu_ps(vals[r].as_ptr()));
            std::mem::transmute::<__m512, [f32; BLOCK]>(lane_sums16(&v))
        };
        for (r, row) in vals.iter().enumerate() {
            let want: f32 = row.iter().sum();
            assert!(
                (got[r] - want).abs() < 1e-4,
                "row {r}: {} vs {want}",
                got[r]
            );
        }
    }

    /// A/B timing of the insertion cost over one shooting plan's rows (K·H = 20000),
    /// row-by-row against the batch path (row-major blocks with AVX-512, rows in lanes
    /// elsewhere), interleaved. `cargo test --release --lib
    /// cost_ab -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn cost_ab_timing() {
        let cost = insertion();
        let d = cost.dense.as_ref().expect("dense");
        let (s, m) = (23, 7);
        let (xs, us) = rows(20_000, s, m);
        let mut out = [0f32; 48];
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for _ in 0..41 {
            let t = std::time::Instant::now();
            for (xc, uc) in xs.chunks(48 * s).zip(us.chunks(48 * m)) {
                with_wide_vectors(|| d.stage_rows_by_row(xc, uc, s, m, &mut out[..xc.len() / s]));
            }
            a.push(t.elapsed().as_secs_f64() * 1e3);
            let t = std::time::Instant::now();
            for (xc, uc) in xs.chunks(48 * s).zip(us.chunks(48 * m)) {
                d.stage_rows(xc, uc, s, m, &mut out[..xc.len() / s]);
            }
            b.push(t.elapsed().as_secs_f64() * 1e3);
        }
        a.sort_by(f64::total_cmp);
        b.sort_by(f64::total_cmp);
        println!(
            "row-by-row median {:.3} ms, batch median {:.3} ms",
            a[20], b[20]
        );
    }
}
