//! Model evaluation on logged transitions: the prediction error of thesis Figures 4.4,
//! 4.6 and 4.8, one step ahead and open loop over the planning horizon.

use crate::dataset::Row;
use crate::model::{Dynamics, Workspace};

/// Mean squared prediction error of `model` (a learned model, or an ensemble's mean
/// prediction) on the rows of `iteration`:
/// (one step ahead, open loop over `horizon` steps). Open loop: from each step k of an
/// episode with k + horizon steps after it, the model is rolled out with the logged
/// actions and compared with the logged state `horizon` steps later. NaN where there
/// is nothing to compare.
pub fn prediction_errors(
    model: &dyn Dynamics,
    rows: &[Row],
    iteration: i32,
    horizon: usize,
) -> (f64, f64) {
    let (n, m) = (model.state_dim(), model.action_dim());
    let mut ws = Workspace::new();
    let mut next = vec![0f32; n];
    let mut step = |x: &[f32], u: &[f32], out: &mut Vec<f32>| -> bool {
        if x.len() != n || u.len() != m {
            return false;
        }
        model.step(x, u, 1, &mut next, &mut ws);
        out.clear();
        out.extend_from_slice(&next);
        true
    };
    let sq = |a: &[f32], b: &[f64]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(&p, &t)| (p as f64 - t).powi(2))
            .sum::<f64>()
            / b.len().max(1) as f64
    };
    let ep_rows: Vec<&Row> = rows.iter().filter(|r| r.iteration == iteration).collect();
    let (mut e1, mut c1) = (0.0, 0usize);
    let mut out = Vec::with_capacity(n);
    for r in &ep_rows {
        let x: Vec<f32> = r.x.iter().map(|&v| v as f32).collect();
        let u: Vec<f32> = r.u.iter().map(|&v| v as f32).collect();
        if step(&x, &u, &mut out) {
            e1 += sq(&out, &r.x_next);
            c1 += 1;
        }
    }
    // Open loop: consecutive rows of the same episode.
    let (mut eh, mut ch) = (0.0, 0usize);
    let h = horizon.max(1);
    for k in 0..ep_rows.len() {
        if k + h > ep_rows.len() {
            break;
        }
        let window = &ep_rows[k..k + h];
        let contiguous = window
            .windows(2)
            .all(|w| w[1].episode == w[0].episode && w[1].step == w[0].step + 1);
        if !contiguous {
            continue;
        }
        let mut x: Vec<f32> = window[0].x.iter().map(|&v| v as f32).collect();
        let mut ok = true;
        for r in window {
            let u: Vec<f32> = r.u.iter().map(|&v| v as f32).collect();
            if !step(&x, &u, &mut out) {
                ok = false;
                break;
            }
            x.clone_from(&out);
        }
        if ok {
            eh += sq(&x, &window[h - 1].x_next);
            ch += 1;
        }
    }
    let div = |s: f64, c: usize| if c == 0 { f64::NAN } else { s / c as f64 };
    (div(e1, c1), div(eh, ch))
}
