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

/// A validated stage cost for fixed state and action dimensions.
#[derive(Clone, Debug)]
pub struct Cost {
    state_dim: usize,
    action_dim: usize,
    terms: Vec<Term>,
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
                } => {
                    let d2: f32 = idx
                        .iter()
                        .zip(target)
                        .map(|(&i, t)| {
                            let d = x[i] - t;
                            d * d
                        })
                        .sum();
                    w * (d2 + alpha).ln()
                }
            };
        }
        c
    }

    /// c(x_i, u_i) for n rows (xs n × s, us n × m) into `out` (n).
    pub fn stage_batch(&self, xs: &[f32], us: &[f32], n: usize, out: &mut [f32]) {
        let (s, m) = (self.state_dim, self.action_dim);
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
                        let d2: f32 = idx
                            .iter()
                            .zip(target)
                            .map(|(&i, t)| {
                                let d = x[i] - t;
                                d * d
                            })
                            .sum();
                        let k = 2.0 * w / (d2 + alpha);
                        for (&i, t) in idx.iter().zip(target) {
                            gxr[i] += k * (x[i] - t);
                        }
                    }
                }
            }
        }
    }
}
