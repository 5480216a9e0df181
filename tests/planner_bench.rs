//! Planner timings on the thesis' insertion settings (32 states, 7 torques, a 39→64→32
//! MLP with random weights). Ignored by default; run in release:
//! `cargo test --release --test planner_bench -- --ignored --nocapture`.

use std::time::Instant;

use mbmpc::cost::{Cost, CostConfig};
use mbmpc::model::{DynamicsModel, Mlp, Normalizer, WeightInit};
use mbmpc::planner::{build, PerDim, PlannerConfig};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

fn insertion_cost() -> Cost {
    let cfg: CostConfig = toml::from_str(
        r#"
[[terms]]
kind = "state_quadratic"
indices = [14, 15, 16, 17, 18, 19, 20, 21, 22]
[[terms]]
kind = "state_quadratic"
indices = [0, 1, 2, 3, 4, 5, 6]
[[terms]]
kind = "state_quadratic"
indices = [7, 8, 9, 10, 11, 12, 13]
weight = 0.02
[[terms]]
kind = "action_quadratic"
weight = 0.001
[[terms]]
kind = "log_distance"
indices = [14, 15, 16, 17, 18, 19, 20, 21, 22]
target = [0, 0, 0, 0, 0, 0, 0, 0, 0]
alpha = 1e-5
"#,
    )
    .expect("parse");
    Cost::new(&cfg, 32, 7).expect("cost")
}

#[test]
#[ignore]
fn time_planners_on_insertion_sizes() {
    let mut rng = Pcg64Mcg::seed_from_u64(0);
    let mlp = Mlp::init(&[39, 64, 32], WeightInit::GlorotUniform, &mut rng);
    let model = DynamicsModel::new(
        32,
        7,
        Normalizer::identity(39),
        Normalizer {
            mean: vec![0.0; 32],
            std: vec![0.01; 32],
        },
        mlp,
    )
    .expect("model");
    let cost = insertion_cost();
    let lo = [-6.0f32, -6.0, -6.0, -2.0, -1.0, -1.0, -1.0];
    let hi = lo.map(|v| -v);
    let cfgs = [
        PlannerConfig::RandomShooting {
            horizon: 10,
            samples: 2000,
            range: None,
            threads: 1,
        },
        PlannerConfig::Cem {
            horizon: 10,
            samples: 200,
            elites: 10,
            iterations: 4,
            init_mean: PerDim::Scalar(0.0),
            init_var: PerDim::Vector(vec![36.0, 36.0, 36.0, 4.0, 1.0, 1.0, 1.0]),
            alpha: 0.0,
            threads: 1,
        },
        PlannerConfig::Gradient {
            horizon: 10,
            steps: 9,
            learning_rate: 0.5,
            threads: 1,
        },
    ];
    let x0 = vec![0.1f32; 32];
    for cfg in &cfgs {
        let mut p = build(cfg, &lo, &hi, 1).expect("build");
        p.plan(&model, &cost, &x0).expect("warm up");
        let reps = 50;
        let mut times = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t = Instant::now();
            let plan = p.plan(&model, &cost, &x0).expect("plan");
            times.push(t.elapsed().as_secs_f64() * 1e3);
            assert!(plan.action.iter().all(|u| u.is_finite()));
        }
        times.sort_by(f64::total_cmp);
        let mean = times.iter().sum::<f64>() / reps as f64;
        eprintln!(
            "{:>16}: mean {mean:.3} ms, median {:.3} ms, max {:.3} ms",
            p.kind(),
            times[reps / 2],
            times[reps - 1]
        );
    }
}
