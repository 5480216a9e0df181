//! The transition data set D (thesis 3.2): one row per observed (x, u, x') transition,
//! row-major in flat `f32` vectors, tagged with the RL iteration that produced it (the
//! initial-data collection is iteration 0), and the training window over iterations
//! (thesis 4.4.1: "only the data produced in the most recent five iterations").

use thiserror::Error;

/// Errors from building or reading a transition set.
#[derive(Debug, Error)]
pub enum DataError {
    /// A row's vector has the wrong length for this set.
    #[error("transition row: {what} has {got} values, expected {expected}")]
    RowLength {
        /// Which vector (x, u or x_next).
        what: &'static str,
        /// Its length.
        got: usize,
        /// The set's dimension.
        expected: usize,
    },
}

/// Transitions (x_k, u_k, x_{k+1}), row-major: row i of `x` is
/// `x[i * state_dim..(i + 1) * state_dim]`, likewise `u` (action_dim) and `x_next`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Transitions {
    /// State dimension s.
    pub state_dim: usize,
    /// Action dimension m.
    pub action_dim: usize,
    /// States x_k, n × s.
    pub x: Vec<f32>,
    /// Actions u_k, n × m.
    pub u: Vec<f32>,
    /// Next states x_{k+1}, n × s.
    pub x_next: Vec<f32>,
    /// RL iteration of each row; 0 for the initial data.
    pub iteration: Vec<i32>,
}

impl Transitions {
    /// An empty set for the given dimensions.
    pub fn new(state_dim: usize, action_dim: usize) -> Transitions {
        Transitions {
            state_dim,
            action_dim,
            ..Transitions::default()
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.iteration.len()
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.iteration.is_empty()
    }

    /// Appends one row; rejects vectors of the wrong length (the set is left unchanged).
    pub fn push(
        &mut self,
        x: &[f32],
        u: &[f32],
        x_next: &[f32],
        iteration: i32,
    ) -> Result<(), DataError> {
        for (what, got, expected) in [
            ("x", x.len(), self.state_dim),
            ("u", u.len(), self.action_dim),
            ("x_next", x_next.len(), self.state_dim),
        ] {
            if got != expected {
                return Err(DataError::RowLength {
                    what,
                    got,
                    expected,
                });
            }
        }
        self.x.extend_from_slice(x);
        self.u.extend_from_slice(u);
        self.x_next.extend_from_slice(x_next);
        self.iteration.push(iteration);
        Ok(())
    }

    /// The rows whose iteration is among the `last_n_iterations` most recent distinct
    /// iterations present (the highest numbers; the initial data, 0, is the oldest), in
    /// their original order. `window(0)` is empty.
    pub fn window(&self, last_n_iterations: usize) -> Transitions {
        let mut distinct: Vec<i32> = self.iteration.clone();
        distinct.sort_unstable();
        distinct.dedup();
        let keep_from = distinct.len().saturating_sub(last_n_iterations);
        let kept = &distinct[keep_from..];
        let mut out = Transitions::new(self.state_dim, self.action_dim);
        let (s, m) = (self.state_dim, self.action_dim);
        for (i, &it) in self.iteration.iter().enumerate() {
            if kept.binary_search(&it).is_ok() {
                out.x.extend_from_slice(&self.x[i * s..(i + 1) * s]);
                out.u.extend_from_slice(&self.u[i * m..(i + 1) * m]);
                out.x_next
                    .extend_from_slice(&self.x_next[i * s..(i + 1) * s]);
                out.iteration.push(it);
            }
        }
        out
    }
}
