//! Diagnostic (ignored by default): MPC with the insertion task's own cost and planner,
//! but over the true simulator instead of a learned model. It separates "the cost and
//! the planner settings cannot solve the task" from "the learned model is not good
//! enough". Run with
//! `cargo test --release --test insertion_oracle -- --ignored --nocapture`;
//! `ORACLE_CONFIG`, `ORACLE_SAMPLES`, `ORACLE_ITERATIONS`, `ORACLE_STEPS` override the
//! config file, K, CEM iterations and episode length; `ORACLE_SEED` (default 1) picks the
//! noisy initial state; `ORACLE_START` (seven comma-separated joint angles) starts from
//! that arm configuration at rest instead, e.g. a learned controller's stalled state;
//! `ORACLE_TRACE=1` prints every step's state and action as `state k: …` / `action k: …`
//! lines of comma-separated values, to replay the oracle's actions through a learned model.

use std::path::PathBuf;
use std::sync::Mutex;

use mbmpc::cost::Cost;
use mbmpc::model::{Dynamics, Workspace};
use mbmpc::planner::{self, PlannerConfig};
use mbmpc::sim::{state_vector, Plant};

/// The simulator as a batched one-step model: each row is set into the plant (q, q̇),
/// stepped one control period and observed.
struct SimDynamics {
    plant: Mutex<Plant>,
    n: usize,
    m: usize,
}

impl Dynamics for SimDynamics {
    fn state_dim(&self) -> usize {
        self.n
    }
    fn action_dim(&self) -> usize {
        self.m
    }
    fn step(&self, xs: &[f32], us: &[f32], rows: usize, x_next: &mut [f32], _ws: &mut Workspace) {
        let (n, m) = (self.n, self.m);
        let dofs = self.m;
        let mut p = self.plant.lock().expect("plant lock");
        for r in 0..rows {
            let x = &xs[r * n..(r + 1) * n];
            let q: Vec<f64> = x[..dofs].iter().map(|&v| f64::from(v)).collect();
            let qd: Vec<f64> = x[dofs..2 * dofs].iter().map(|&v| f64::from(v)).collect();
            let u: Vec<f64> = us[r * m..(r + 1) * m]
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            let out = &mut x_next[r * n..(r + 1) * n];
            let ok = p.set_state(&q, &qd).is_ok() && p.step(&u).is_ok();
            if ok {
                for (o, v) in out.iter_mut().zip(state_vector(&p.observe())) {
                    *o = v as f32;
                }
            } else {
                out.fill(f32::NAN);
                p.reset(0);
            }
        }
    }
    fn vjp(
        &self,
        _xs: &[f32],
        _us: &[f32],
        rows: usize,
        _g_next: &[f32],
        gx: &mut [f32],
        gu: &mut [f32],
        _ws: &mut Workspace,
    ) {
        gx[..rows * self.n].fill(0.0);
        gu[..rows * self.m].fill(0.0);
    }
}

fn env_usize(key: &str) -> Option<usize> {
    std::env::var(key).ok().and_then(|v| v.parse().ok())
}

#[test]
#[ignore = "diagnostic: minutes of simulation"]
fn oracle_mpc_over_the_true_simulator() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let file =
        std::env::var("ORACLE_CONFIG").unwrap_or_else(|_| "configs/insertion-cem.toml".into());
    let mut cfg = mbmpc::config::load(&root.join(&file), &[])
        .expect("config")
        .config;
    match &mut cfg.planner {
        PlannerConfig::Cem {
            samples,
            iterations,
            elites,
            ..
        } => {
            if let Some(k) = env_usize("ORACLE_SAMPLES") {
                *samples = k;
                *elites = (*elites).min(k / 5).max(1);
            }
            if let Some(i) = env_usize("ORACLE_ITERATIONS") {
                *iterations = i;
            }
        }
        PlannerConfig::RandomShooting {
            samples,
            refine_steps,
            ..
        } => {
            // The oracle has no gradients to refine the chosen draw with.
            *refine_steps = 0;
            if let Some(k) = env_usize("ORACLE_SAMPLES") {
                *samples = k;
            }
        }
        PlannerConfig::Gradient { .. } => panic!("the oracle has no gradients"),
    }
    let steps = env_usize("ORACLE_STEPS").unwrap_or(cfg.task.steps);
    let (n, m) = (cfg.state_dim(), cfg.action_dim());
    let cost = Cost::new(&cfg.cost, n, m).expect("cost");
    let lo: Vec<f32> = cfg.task.action_low.iter().map(|&v| v as f32).collect();
    let hi: Vec<f32> = cfg.task.action_high.iter().map(|&v| v as f32).collect();
    let mut planner = planner::build(&cfg.planner, &lo, &hi, 7).expect("planner");
    let model = SimDynamics {
        plant: Mutex::new(Plant::load(&cfg.plant).expect("plant")),
        n,
        m,
    };
    let mut real = Plant::load(&cfg.plant).expect("plant");
    real.reset(env_usize("ORACLE_SEED").unwrap_or(1) as u64);
    if let Ok(start) = std::env::var("ORACLE_START") {
        let q: Vec<f64> = start
            .split(',')
            .map(|v| v.trim().parse().expect("ORACLE_START: seven numbers"))
            .collect();
        real.set_state(&q, &vec![0.0; q.len()])
            .expect("ORACLE_START state");
    }
    let trace = std::env::var("ORACLE_TRACE").is_ok_and(|v| v == "1");
    let csv = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.6}"))
            .collect::<Vec<_>>()
            .join(",")
    };
    let (mut state_cost, mut input_cost) = (0.0, 0.0);
    for k in 0..steps {
        let x = state_vector(&real.observe());
        let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        let plan = planner.plan(&model, &cost, &x32).expect("plan");
        let u: Vec<f64> = plan.action.iter().map(|&v| f64::from(v)).collect();
        if trace {
            eprintln!("state {k}: {}", csv(&x));
            eprintln!("action {k}: {}", csv(&u));
        }
        real.step(&u).expect("step");
        let x = state_vector(&real.observe());
        state_cost += cfg.task.eval_cost(&x);
        input_cost += u.iter().map(|v| v * v).sum::<f64>();
        if k % 5 == 0 || k + 1 == steps {
            eprintln!(
                "step {k:3}: tip ({:.3}, {:.3}, {:.3}) top ({:.3}, {:.3}, {:.3}) predicted V {:.2}",
                x[14], x[15], x[16], x[20], x[21], x[22], plan.predicted_cost
            );
        }
    }
    let x = state_vector(&real.observe());
    let success = cfg.task.success(&x, true);
    eprintln!("oracle: success {success}, state cost {state_cost:.1}, input cost {input_cost:.0}");
}
