//! Threads split the population without changing the plan: for a given seed, random
//! shooting and CEM return the same actions and predicted costs, bit for bit, with 1, 2
//! or 3 threads, over a model of the thesis' insertion shapes (39→64→32, random weights).

use mbmpc::cost::{Cost, CostConfig};
use mbmpc::model::{DynamicsModel, Mlp, Normalizer, WeightInit};
use mbmpc::planner::{build, PerDim, Plan, PlannerConfig};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

fn model() -> DynamicsModel {
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    let mlp = Mlp::init(&[39, 64, 32], WeightInit::GlorotUniform, &mut rng);
    let output = Normalizer {
        mean: vec![0.0; 32],
        std: vec![0.05; 32],
    };
    DynamicsModel::new(32, 7, Normalizer::identity(39), output, mlp).expect("model")
}

fn cost() -> Cost {
    let cfg: CostConfig = toml::from_str(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0, 1, 2, 3]\ntarget = [0.1, 0.2, 0.3, 0.4]\n\
         [[terms]]\nkind = \"action_quadratic\"\nweight = 0.01\n\
         [[terms]]\nkind = \"log_distance\"\nindices = [5, 6, 7]\ntarget = [0.1, 0.0, -0.1]\n",
    )
    .expect("parse");
    Cost::new(&cfg, 32, 7).expect("cost")
}

fn plans(cfg: &PlannerConfig, threads: usize) -> Vec<Plan> {
    let mut cfg = cfg.clone();
    cfg.set_threads(threads);
    assert_eq!(cfg.threads(), threads);
    let (model, cost) = (model(), cost());
    let lo = [-6.0f32, -6.0, -6.0, -2.0, -1.0, -1.0, -1.0];
    let hi = lo.map(|v| -v);
    let mut p = build(&cfg, &lo, &hi, 11).expect("build");
    p.reset();
    p.reseed(5);
    let mut rng = Pcg64Mcg::seed_from_u64(9);
    (0..3)
        .map(|_| {
            let x: Vec<f32> = (0..32).map(|_| rng.gen_range(-0.5..0.5)).collect();
            p.plan(&model, &cost, &x).expect("plan")
        })
        .collect()
}

#[test]
fn plans_do_not_depend_on_the_thread_count() {
    let cfgs = [
        PlannerConfig::RandomShooting {
            horizon: 5,
            samples: 700,
            range: None,
            threads: 1,
            warm_start: false,
            hold: 0.0,
            // With the shooting configs' refinement (on the calling thread, after the
            // draws): the draws and the refined plan must both not depend on it.
            refine_steps: 9,
            refine_learning_rate: 0.5,
            // Four candidates refined, as insertion-shooting's refine_candidates.
            refine_candidates: 4,
        },
        PlannerConfig::Cem {
            horizon: 5,
            samples: 300,
            elites: 10,
            iterations: 3,
            init_mean: PerDim::Scalar(0.0),
            init_var: PerDim::Scalar(4.0),
            alpha: 0.1,
            threads: 1,
            refine_steps: 0,
            refine_learning_rate: 0.5,
            refine_candidates: 1,
            sampling: mbmpc::planner::cem::Sampling::Truncated,
        },
    ];
    for cfg in &cfgs {
        let one = plans(cfg, 1);
        assert!(one.iter().all(|p| p.fallback.is_none()));
        // The plans change from step to step: the test compares real work.
        assert_ne!(one[0].action, one[1].action);
        for threads in [2, 3, 8] {
            let many = plans(cfg, threads);
            for (a, b) in one.iter().zip(&many) {
                assert_eq!(
                    a.action,
                    b.action,
                    "{} with {threads} threads",
                    cfg.kind_name()
                );
                assert_eq!(
                    a.predicted_cost.to_bits(),
                    b.predicted_cost.to_bits(),
                    "{} with {threads} threads",
                    cfg.kind_name()
                );
            }
        }
    }
}

#[test]
fn zero_threads_is_a_config_error() {
    let cfg: PlannerConfig =
        toml::from_str("kind = \"random_shooting\"\nthreads = 0\n").expect("parse");
    assert!(build(&cfg, &[-1.0], &[1.0], 0).is_err());
    let cfg: PlannerConfig = toml::from_str("kind = \"cem\"\nthreads = 2\n").expect("parse");
    assert_eq!(cfg.threads(), 2);
    let cfg: PlannerConfig = toml::from_str("kind = \"gradient\"\n").expect("parse");
    assert_eq!(cfg.threads(), 1);
}
