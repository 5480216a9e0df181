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
        Some(Dense { wx, tx, wu, logs })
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

    /// `out[i] = c(x_i, u_i)` for the rows, the log terms' logarithms taken over blocks
    /// of rows at once so that they vectorise.
    #[inline(always)]
    fn stage_rows(&self, xs: &[f32], us: &[f32], s: usize, m: usize, out: &mut [f32]) {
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
            with_wide_vectors(
                #[inline(always)]
                || d.stage_rows(&xs[..n * s], &us[..n * m], s, m, &mut out[..n]),
            );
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
