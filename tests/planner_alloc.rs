//! After the first call, `plan()` allocates nothing but the returned action (one vector
//! of m floats), on one thread or several: every buffer is the planner's and reused. Counted with a global
//! allocator. The file is its own program (`harness = false` in Cargo.toml): under
//! libtest the harness's main thread allocates while it sets up, at a time set by the OS
//! scheduler, and on a loaded machine that landed inside the measured plans (5 and 12
//! "allocations" in 8 of 15 runs beside two busy loops). Here nothing else runs.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use mbmpc::cost::{Cost, CostConfig};
use mbmpc::model::{Dynamics, DynamicsModel, Ensemble, Mlp, Normalizer, WeightInit};
use mbmpc::planner::{build, PerDim, PlannerConfig};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        System.alloc(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        System.realloc(ptr, layout, new_size)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn main() {
    // `cargo test` passes its own arguments (filters, --test-threads): a filter that does
    // not match this check skips it, like libtest would; options are ignored, with the
    // value of those libtest reads as a separate word.
    let mut args = Vec::new();
    let mut words = std::env::args().skip(1);
    while let Some(a) = words.next() {
        if [
            "--test-threads",
            "--skip",
            "--color",
            "--format",
            "--logfile",
            "-Z",
        ]
        .contains(&a.as_str())
        {
            words.next();
        } else if !a.starts_with('-') {
            args.push(a);
        }
    }
    let name = "plan_allocates_only_its_result";
    if args.iter().any(|f| !name.contains(f.as_str())) {
        println!("{name}: skipped (filter)");
        return;
    }
    plan_allocates_only_its_result();
    println!("{name}: ok");
}

fn plan_allocates_only_its_result() {
    let mut rng = Pcg64Mcg::seed_from_u64(1);
    let mlp = Mlp::init(&[39, 64, 32], WeightInit::GlorotUniform, &mut rng);
    let out = Normalizer {
        mean: vec![0.0; 32],
        std: vec![0.01; 32],
    };
    let model = DynamicsModel::new(32, 7, Normalizer::identity(39), out, mlp).expect("model");
    let cfg: CostConfig = toml::from_str(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0, 1]\n\
         [[terms]]\nkind = \"action_quadratic\"\nweight = 0.001\n\
         [[terms]]\nkind = \"log_distance\"\nindices = [2, 3]\ntarget = [0.0, 0.1]\n",
    )
    .expect("parse");
    let cost = Cost::new(&cfg, 32, 7).expect("cost");
    let cfgs = [
        PlannerConfig::RandomShooting {
            horizon: 10,
            samples: 2000,
            range: None,
            threads: 1,
            warm_start: false,
            // The shooting configs' hold: its sampling path must not allocate either.
            hold: 0.8,
            // And the insertion-shooting configs' refinement: its gradient steps too.
            refine_steps: 9,
            refine_learning_rate: 0.5,
            // Four candidates refined, as insertion-shooting's refine_candidates.
            refine_candidates: 4,
        },
        PlannerConfig::Cem {
            horizon: 10,
            samples: 200,
            elites: 10,
            iterations: 4,
            init_mean: PerDim::Scalar(0.0),
            init_var: PerDim::Scalar(1.0),
            alpha: 0.0,
            threads: 1,
            // The gradient refinement of the mean and three elites (CEM-GD): its steps
            // must not allocate either.
            refine_steps: 9,
            refine_learning_rate: 2.0,
            refine_candidates: 4,
            sampling: mbmpc::planner::cem::Sampling::Clipped,
        },
        PlannerConfig::Gradient {
            horizon: 10,
            steps: 9,
            learning_rate: 0.5,
            threads: 1,
        },
    ];
    let x0 = vec![0.1f32; 32];
    // With two threads too: the planner's worker threads are made once, with it.
    let mut two = cfgs[..2].to_vec();
    for cfg in &mut two {
        cfg.set_threads(2);
    }
    // And over an ensemble of three members.
    let members = (0..3)
        .map(|_| {
            let mlp = Mlp::init(&[39, 64, 32], WeightInit::GlorotUniform, &mut rng);
            DynamicsModel::new(
                32,
                7,
                Normalizer::identity(39),
                model.output_norm.clone(),
                mlp,
            )
            .expect("member")
        })
        .collect();
    let ensemble = Ensemble::new(members).expect("ensemble");
    let models: [(&str, &dyn Dynamics); 2] = [("one model", &model), ("ensemble", &ensemble)];
    for (what, m) in models {
        for cfg in cfgs.iter().chain(&two) {
            let mut p = build(cfg, &[-1.0; 7], &[1.0; 7], 0).expect("build");
            p.plan(m, &cost, &x0).expect("first plan");
            for _ in 0..3 {
                let before = ALLOCS.load(Ordering::Relaxed);
                let plan = p.plan(m, &cost, &x0).expect("plan");
                let n = ALLOCS.load(Ordering::Relaxed) - before;
                assert!(plan.action.len() == 7);
                assert!(
                    n <= 1,
                    "{} ({} threads, {what}): {n} allocations in one plan",
                    cfg.kind_name(),
                    cfg.threads()
                );
            }
        }
    }
}
