//! The Adam optimiser (Kingma and Ba 2015; thesis 3.3) over a list of parameter tensors.

/// Adam's first and second moment estimates for a fixed list of tensors.
#[derive(Clone, Debug)]
pub struct Adam {
    /// Step size α.
    pub learning_rate: f32,
    /// Decay rate of the first moment estimate, β1.
    pub beta1: f32,
    /// Decay rate of the second moment estimate, β2.
    pub beta2: f32,
    /// ε added to the square root of the second moment.
    pub eps: f32,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    t: i32,
}

impl Adam {
    /// Zero moments for tensors of the given lengths.
    pub fn new(lengths: &[usize], learning_rate: f32, beta1: f32, beta2: f32, eps: f32) -> Adam {
        Adam {
            learning_rate,
            beta1,
            beta2,
            eps,
            m: lengths.iter().map(|&n| vec![0.0; n]).collect(),
            v: lengths.iter().map(|&n| vec![0.0; n]).collect(),
            t: 0,
        }
    }

    /// One update of every tensor: `params[i] -= α · m̂ / (sqrt(v̂) + ε)` with the
    /// bias-corrected moments. `params` and `grads` must match the lengths given to
    /// [`Adam::new`], in the same order (extra tensors are ignored).
    pub fn step(&mut self, params: &mut [&mut Vec<f32>], grads: &[&Vec<f32>]) {
        self.t = self.t.saturating_add(1);
        let bc1 = 1.0 - self.beta1.powi(self.t);
        let bc2 = 1.0 - self.beta2.powi(self.t);
        let step = self.learning_rate * bc2.sqrt() / bc1;
        let eps_hat = self.eps * bc2.sqrt();
        for (((p, g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            for (((p, &g), m), v) in p
                .iter_mut()
                .zip(g.iter())
                .zip(m.iter_mut())
                .zip(v.iter_mut())
            {
                *m = self.beta1 * *m + (1.0 - self.beta1) * g;
                *v = self.beta2 * *v + (1.0 - self.beta2) * g * g;
                *p -= step * *m / (v.sqrt() + eps_hat);
            }
        }
    }
}
