//! Derived inputs of the learned model (`[model] distance_features`, ours): each feature
//! is the Euclidean distance of some state components from a target,
//! `φ(x) = sqrt(Σ_i (x[indices_i] − target_i)² + ε²)`, and the network sees
//! `[x, φ(x), u]` instead of `[x, u]`. For the insertion task the features are the
//! horizontal distances of the peg's points from the hole's axis: with one hidden layer a
//! gate "the peg can sink only within a few millimetres of the axis" is one ReLU of such
//! a distance, where from x and y alone it takes a ring of units. ε (0.1 mm in metres)
//! keeps φ differentiable at the axis.

use serde::{Deserialize, Serialize};

/// The smoothing ε of every distance feature, in state units.
pub const SMOOTH: f32 = 1e-4;

/// One derived input: the distance of the state components `indices` from `target`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistanceFeature {
    /// State indices, at least one.
    pub indices: Vec<usize>,
    /// One target value per index.
    pub target: Vec<f32>,
    /// When given, φ is clipped to at most this distance (constant, gradient 0, beyond
    /// it), so that the feature only tells apart states near the target.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius: Option<f32>,
}

impl DistanceFeature {
    /// `φ(x)` for one state row.
    #[inline]
    pub fn value(&self, x: &[f32]) -> f32 {
        let d = self.distance(x);
        self.radius.map_or(d, |r| d.min(r))
    }

    /// The smoothed distance before the clip.
    #[inline]
    fn distance(&self, x: &[f32]) -> f32 {
        let mut sq = SMOOTH * SMOOTH;
        for (&i, t) in self.indices.iter().zip(&self.target) {
            let d = x[i] - t;
            sq += d * d;
        }
        sq.sqrt()
    }
}

/// Why a feature list does not fit a state.
pub fn check(features: &[DistanceFeature], state_dim: usize) -> Result<(), String> {
    for (f, feat) in features.iter().enumerate() {
        if feat.indices.is_empty() {
            return Err(format!("feature {f} has no indices"));
        }
        if feat.indices.len() != feat.target.len() {
            return Err(format!(
                "feature {f} has {} indices and {} target values",
                feat.indices.len(),
                feat.target.len()
            ));
        }
        if let Some(i) = feat.indices.iter().find(|&&i| i >= state_dim) {
            return Err(format!(
                "feature {f}: index {i} is outside the state (dimension {state_dim})"
            ));
        }
        if !feat.target.iter().all(|t| t.is_finite()) {
            return Err(format!("feature {f} has a non-finite target"));
        }
        if feat.radius.is_some_and(|r| !(r.is_finite() && r > 0.0)) {
            return Err(format!("feature {f}: radius must be finite and above 0"));
        }
    }
    Ok(())
}

/// The state part of the network's input for n rows of `xs` (n × s): `xs` itself without
/// features, else `[x, φ(x)]` (n × (s + F)) written into `buf`.
pub fn state_input<'a>(
    features: &[DistanceFeature],
    xs: &'a [f32],
    s: usize,
    n: usize,
    buf: &'a mut Vec<f32>,
) -> &'a [f32] {
    if features.is_empty() {
        return xs;
    }
    augment(features, xs, s, n, buf);
    buf
}

/// Writes `[x, φ(x)]` for n rows of `xs` (n × s) into `out` (n × (s + F)).
pub fn augment(features: &[DistanceFeature], xs: &[f32], s: usize, n: usize, out: &mut Vec<f32>) {
    let w = s + features.len();
    out.clear();
    out.resize(n * w, 0.0);
    for (row, x) in out.chunks_exact_mut(w).zip(xs.chunks_exact(s)).take(n) {
        row[..s].copy_from_slice(x);
        for (v, feat) in row[s..].iter_mut().zip(features) {
            *v = feat.value(x);
        }
    }
}

/// Adds `Σ_f g_φ[f] · ∂φ_f/∂x` to `gx` for one state row `x`.
pub fn add_grad(features: &[DistanceFeature], x: &[f32], g_phi: &[f32], gx: &mut [f32]) {
    for (feat, g) in features.iter().zip(g_phi) {
        let d = feat.distance(x);
        if feat.radius.is_some_and(|r| d > r) {
            continue;
        }
        let scale = g / d;
        for (&i, t) in feat.indices.iter().zip(&feat.target) {
            gx[i] += scale * (x[i] - t);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn axis() -> DistanceFeature {
        DistanceFeature {
            indices: vec![0, 2],
            target: vec![0.4, -0.1],
            radius: None,
        }
    }

    #[test]
    fn the_value_is_the_smoothed_distance() {
        let f = axis();
        let x = [0.43, 9.0, -0.14];
        let want = (0.03f32 * 0.03 + 0.04 * 0.04 + SMOOTH * SMOOTH).sqrt();
        assert!((f.value(&x) - want).abs() < 1e-7, "{}", f.value(&x));
        assert!((f.value(&[0.4, 0.0, -0.1]) - SMOOTH).abs() < 1e-9);
        let mut out = Vec::new();
        augment(
            &[f.clone(), f],
            &[0.43, 9.0, -0.14, 0.4, 1.0, -0.1],
            3,
            2,
            &mut out,
        );
        assert_eq!(out.len(), 10);
        assert_eq!(&out[..3], &[0.43, 9.0, -0.14]);
        assert!((out[3] - want).abs() < 1e-7 && (out[4] - want).abs() < 1e-7);
        assert!((out[8] - SMOOTH).abs() < 1e-9);
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        let f = axis();
        let x = [0.41, 2.0, -0.095];
        let mut gx = [0.0f32; 3];
        add_grad(std::slice::from_ref(&f), &x, &[2.0], &mut gx);
        for j in 0..3 {
            let h = 1e-3f32;
            let (mut a, mut b) = (x, x);
            a[j] += h;
            b[j] -= h;
            let fd = 2.0 * (f.value(&a) - f.value(&b)) / (2.0 * h);
            assert!(
                (gx[j] - fd).abs() < 2e-2 * fd.abs().max(1.0),
                "{j}: {} vs {fd}",
                gx[j]
            );
        }
        assert_eq!(gx[1], 0.0);
    }

    #[test]
    fn a_bad_list_is_refused() {
        assert!(check(&[axis()], 3).is_ok());
        assert!(check(&[axis()], 2).unwrap_err().contains("index 2"));
        let mut f = axis();
        f.target.pop();
        assert!(check(&[f], 3).unwrap_err().contains("2 indices and 1"));
        let f = DistanceFeature {
            indices: vec![],
            target: vec![],
            radius: None,
        };
        assert!(check(&[f], 3).unwrap_err().contains("no indices"));
        let f = DistanceFeature {
            radius: Some(0.0),
            ..axis()
        };
        assert!(check(&[f], 3).unwrap_err().contains("radius"));
    }

    #[test]
    fn a_radius_clips_the_value_and_its_gradient() {
        let f = DistanceFeature {
            radius: Some(0.03),
            ..axis()
        };
        let (near, far) = ([0.41, 0.0, -0.1], [0.5, 0.0, -0.1]);
        assert!((f.value(&near) - axis().value(&near)).abs() < 1e-9);
        assert_eq!(f.value(&far), 0.03);
        let mut gx = [0.0f32; 3];
        add_grad(std::slice::from_ref(&f), &far, &[1.0], &mut gx);
        assert_eq!(gx, [0.0; 3]);
        add_grad(std::slice::from_ref(&f), &near, &[1.0], &mut gx);
        assert!(gx[0] > 0.9, "{gx:?}");
    }
}
