//! The three planners on analytic problems with known minimisers, bounds, warm starts,
//! the NaN fallback, the gradient against finite differences, and the config format.

use mbmpc::cost::{Cost, CostConfig};
use mbmpc::model::{Dynamics, DynamicsModel, Ensemble, Mlp, Normalizer, WeightInit, Workspace};
use mbmpc::planner::{
    build, Bounds, Cem, Fallback, GradientDescent, PerDim, Planner, PlannerConfig, RandomShooting,
};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

/// x' = A x + B u, A s × s and B s × m row-major.
struct Linear {
    s: usize,
    m: usize,
    a: Vec<f32>,
    b: Vec<f32>,
}

impl Linear {
    /// u moves x directly: x' = x + u.
    fn integrator(dim: usize) -> Linear {
        let mut a = vec![0.0; dim * dim];
        let mut b = vec![0.0; dim * dim];
        for i in 0..dim {
            a[i * dim + i] = 1.0;
            b[i * dim + i] = 1.0;
        }
        Linear {
            s: dim,
            m: dim,
            a,
            b,
        }
    }

    /// 1-D point mass [p, v] pushed by force u, step dt.
    fn point_mass(dt: f32) -> Linear {
        Linear {
            s: 2,
            m: 1,
            a: vec![1.0, dt, 0.0, 1.0],
            b: vec![0.0, dt],
        }
    }
}

impl Dynamics for Linear {
    fn state_dim(&self) -> usize {
        self.s
    }
    fn action_dim(&self) -> usize {
        self.m
    }
    fn step(&self, xs: &[f32], us: &[f32], n: usize, out: &mut [f32], _ws: &mut Workspace) {
        let (s, m) = (self.s, self.m);
        for r in 0..n {
            for i in 0..s {
                let mut v = 0.0;
                for j in 0..s {
                    v += self.a[i * s + j] * xs[r * s + j];
                }
                for j in 0..m {
                    v += self.b[i * m + j] * us[r * m + j];
                }
                out[r * s + i] = v;
            }
        }
    }
    fn vjp(
        &self,
        _xs: &[f32],
        _us: &[f32],
        n: usize,
        g: &[f32],
        gx: &mut [f32],
        gu: &mut [f32],
        _ws: &mut Workspace,
    ) {
        let (s, m) = (self.s, self.m);
        for r in 0..n {
            for j in 0..s {
                gx[r * s + j] = (0..s).map(|i| self.a[i * s + j] * g[r * s + i]).sum();
            }
            for j in 0..m {
                gu[r * m + j] = (0..s).map(|i| self.b[i * m + j] * g[r * s + i]).sum();
            }
        }
    }
}

/// A model whose every prediction is NaN.
struct Broken;

impl Dynamics for Broken {
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn step(&self, _: &[f32], _: &[f32], _: usize, out: &mut [f32], _: &mut Workspace) {
        out.fill(f32::NAN);
    }
    fn vjp(
        &self,
        _: &[f32],
        _: &[f32],
        _: usize,
        _: &[f32],
        gx: &mut [f32],
        gu: &mut [f32],
        _: &mut Workspace,
    ) {
        gx.fill(f32::NAN);
        gu.fill(f32::NAN);
    }
}

fn cost(toml_text: &str, s: usize, m: usize) -> Cost {
    let cfg: CostConfig = toml::from_str(toml_text).expect("cost parse");
    Cost::new(&cfg, s, m).expect("cost valid")
}

fn configs(horizon: usize) -> Vec<PlannerConfig> {
    // Random shooting three times: every step drawn afresh, the shooting configs' hold,
    // and the hold with the insertion-shooting configs' gradient refinement.
    let shooting = |hold, refine_steps| PlannerConfig::RandomShooting {
        horizon,
        samples: 2000,
        range: None,
        threads: 1,
        warm_start: false,
        hold,
        refine_steps,
        refine_learning_rate: 0.5,
        refine_candidates: 1,
    };
    vec![
        shooting(0.0, 0),
        shooting(0.8, 0),
        shooting(0.8, 9),
        PlannerConfig::Cem {
            horizon,
            samples: 200,
            elites: 10,
            iterations: 6,
            init_mean: PerDim::Scalar(0.0),
            init_var: PerDim::Scalar(1.0),
            alpha: 0.0,
            threads: 1,
            refine_steps: 0,
            refine_learning_rate: 0.5,
            refine_candidates: 1,
            sampling: mbmpc::planner::cem::Sampling::Clipped,
        },
        PlannerConfig::Gradient {
            horizon,
            steps: 200,
            learning_rate: 0.2,
            threads: 1,
        },
    ]
}

#[test]
fn each_planner_finds_the_minimiser_of_a_quadratic() {
    // x' = x + u, c = ‖x' − t‖² + 0.5 ‖u‖²: with H = 1 the minimiser is
    // u* = (t − x0) / 1.5.
    let model = Linear::integrator(2);
    let c = cost(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0, 1]\ntarget = [0.5, -0.2]\n\
         [[terms]]\nkind = \"action_quadratic\"\nweight = 0.5\n",
        2,
        2,
    );
    let x0 = [-0.4f32, 0.7];
    let u_star = [(0.5 + 0.4) / 1.5, (-0.2 - 0.7) / 1.5];
    for (cfg, tol) in configs(1).into_iter().zip([0.08, 0.08, 0.02, 0.02, 1e-3]) {
        let mut p = build(&cfg, &[-1.0, -1.0], &[1.0, 1.0], 3).expect("build");
        let plan = p.plan(&model, &c, &x0).expect("plan");
        assert!(plan.fallback.is_none());
        for d in 0..2 {
            assert!(
                (plan.action[d] - u_star[d]).abs() < tol,
                "{}: {:?} vs {u_star:?}",
                p.kind(),
                plan.action
            );
        }
        let expected = c.stage(
            &[x0[0] + plan.action[0], x0[1] + plan.action[1]],
            &plan.action,
        );
        assert!(
            (plan.predicted_cost - expected).abs() < 1e-4,
            "{}",
            p.kind()
        );
    }
}

/// ‖p‖² + 0.1 v² + 0.001 u² for [`Linear::point_mass`].
fn point_mass_cost() -> Cost {
    cost(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0, 1]\nweights = [1.0, 0.1]\n\
         [[terms]]\nkind = \"action_quadratic\"\nweight = 0.001\n",
        2,
        1,
    )
}

#[test]
fn each_planner_drives_a_point_mass_to_the_origin() {
    let model = Linear::point_mass(0.1);
    let c = point_mass_cost();
    for cfg in configs(10) {
        let mut p = build(&cfg, &[-2.0], &[2.0], 5).expect("build");
        p.reset();
        let mut x = [1.0f32, 0.0];
        let mut ws = Workspace::new();
        for _ in 0..80 {
            let plan = p.plan(&model, &c, &x).expect("plan");
            assert!(plan.action[0].abs() <= 2.0);
            let mut next = [0.0; 2];
            model.step(&x, &plan.action, 1, &mut next, &mut ws);
            x = next;
        }
        assert!(
            x[0].abs() < 0.1 && x[1].abs() < 0.2,
            "{}: final {x:?}",
            p.kind()
        );
    }
}

#[test]
fn actions_always_respect_the_bounds() {
    // The target is far outside the bounds: the best action sits on them.
    let model = Linear::integrator(2);
    let c = cost(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0, 1]\ntarget = [50.0, -50.0]\n",
        2,
        2,
    );
    let (lo, hi) = ([-0.5f32, 0.25], [1.0f32, 0.75]);
    let mut rng = Pcg64Mcg::seed_from_u64(1);
    for cfg in configs(5) {
        let mut p = build(&cfg, &lo, &hi, 8).expect("build");
        for _ in 0..20 {
            let x0 = [rng.gen_range(-3.0f32..3.0), rng.gen_range(-3.0f32..3.0)];
            let plan = p.plan(&model, &c, &x0).expect("plan");
            for d in 0..2 {
                assert!(
                    plan.action[d] >= lo[d] && plan.action[d] <= hi[d],
                    "{}: {:?}",
                    p.kind(),
                    plan.action
                );
            }
            assert!(plan.predicted_cost.is_finite());
        }
    }
    // With H = 1 the best action is the corner nearest the target.
    for cfg in configs(1) {
        let mut p = build(&cfg, &lo, &hi, 8).expect("build");
        let plan = p.plan(&model, &c, &[0.0, 0.0]).expect("plan");
        assert!(plan.action[0] > 0.9, "{}: {:?}", p.kind(), plan.action);
        assert!(plan.action[1] < 0.3, "{}: {:?}", p.kind(), plan.action);
    }
}

#[test]
fn nan_model_falls_back_to_the_safe_action() {
    let c = cost(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0]\n[[terms]]\nkind = \"action_quadratic\"\n",
        2,
        1,
    );
    for cfg in configs(4) {
        // Zero is outside [0.5, 1]: the safe action is 0.5.
        let mut p = build(&cfg, &[0.5], &[1.0], 1).expect("build");
        let plan = p.plan(&Broken, &c, &[0.0, 0.0]).expect("plan");
        assert_eq!(plan.action, vec![0.5], "{}", p.kind());
        assert_eq!(plan.fallback, Some(Fallback::NonFiniteCost), "{}", p.kind());
        let model = Linear::point_mass(0.1);
        let plan = p.plan(&model, &c, &[f32::NAN, 0.0]).expect("plan");
        assert_eq!(plan.fallback, Some(Fallback::NonFiniteState));
        assert_eq!(plan.action, vec![0.5]);
    }
}

#[test]
fn dimension_mismatches_are_errors() {
    let model = Linear::point_mass(0.1);
    let c = cost("[[terms]]\nkind = \"action_quadratic\"\n", 2, 1);
    for cfg in configs(3) {
        let mut p = build(&cfg, &[-1.0, -1.0], &[1.0, 1.0], 0).expect("build");
        assert!(p.plan(&model, &c, &[0.0, 0.0]).is_err());
        let mut p = build(&cfg, &[-1.0], &[1.0], 0).expect("build");
        assert!(p.plan(&model, &c, &[0.0, 0.0, 0.0]).is_err());
    }
    assert!(build(&configs(3)[0], &[1.0], &[-1.0], 0).is_err());
    assert!(build(&configs(3)[0], &[-1.0], &[1.0, 2.0], 0).is_err());
}

#[test]
fn cem_warm_start_shifts_the_mean() {
    let model = Linear::point_mass(0.1);
    let c = cost(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0]\n[[terms]]\nkind = \"action_quadratic\"\nweight = 0.01\n",
        2,
        1,
    );
    let bounds = Bounds::new(&[-3.0], &[3.0]).expect("bounds");
    let params = mbmpc::planner::cem::CemParams {
        horizon: 5,
        samples: 50,
        elites: 5,
        iterations: 3,
        init_mean: PerDim::Scalar(0.25),
        init_var: PerDim::Vector(vec![4.0]),
        alpha: 0.0,
    };
    let mut cem = Cem::new(bounds, params.clone(), 2, 1).expect("cem");
    assert_eq!(cem.warm_start_mean(), vec![0.25; 5]);
    let plan = cem.plan(&model, &c, &[1.0, 0.0]).expect("plan");
    let mean = cem.mean().to_vec();
    assert_eq!(plan.action[0], mean[0]);
    let warm = cem.warm_start_mean();
    assert_eq!(&warm[..4], &mean[1..]);
    assert_eq!(warm[4], 0.25);
    // With zero iterations a plan returns the warm-start mean's first step unchanged.
    let mut frozen = Cem::new(
        Bounds::new(&[-3.0], &[3.0]).expect("bounds"),
        mbmpc::planner::cem::CemParams {
            iterations: 0,
            ..params
        },
        2,
        1,
    )
    .expect("cem");
    let p1 = frozen.plan(&model, &c, &[1.0, 0.0]).expect("plan");
    assert_eq!(p1.action, vec![0.25]);
    cem.reset();
    assert_eq!(cem.warm_start_mean(), vec![0.25; 5]);
    // Same seed, same plans.
    let mut a = build(&configs(5)[2], &[-2.0], &[2.0], 77).expect("build");
    let mut b = build(&configs(5)[2], &[-2.0], &[2.0], 77).expect("build");
    for _ in 0..3 {
        assert_eq!(
            a.plan(&model, &c, &[1.0, 0.0]).expect("plan"),
            b.plan(&model, &c, &[1.0, 0.0]).expect("plan")
        );
    }
    b.reseed(78);
    a.reset();
    b.reset();
    assert_ne!(
        a.plan(&model, &c, &[1.0, 0.0]).expect("plan"),
        b.plan(&model, &c, &[1.0, 0.0]).expect("plan")
    );
}

/// V of `seq` (H × m) from `x0` under `model`, the planners' Σ c(x_{t+1}, u_t).
fn sequence_cost(model: &Linear, c: &Cost, x0: &[f32], seq: &[f32]) -> f32 {
    let mut ws = Workspace::new();
    let mut x = x0.to_vec();
    let mut v = 0.0;
    for u in seq.chunks_exact(model.m) {
        let mut next = vec![0.0; model.s];
        model.step(&x, u, 1, &mut next, &mut ws);
        v += c.stage(&next, u);
        x = next;
    }
    v
}

/// Random shooting of `k` sequences over `h` steps within ±2, one thread, for
/// [`Linear::point_mass`].
fn point_mass_shooting(h: usize, k: usize, seed: u64, warm_start: bool) -> RandomShooting {
    let bounds = Bounds::new(&[-2.0], &[2.0]).expect("bounds");
    RandomShooting::new(bounds, h, k, None, seed, 1, warm_start).expect("shooting")
}

#[test]
fn shooting_warm_start_keeps_the_previous_plan_while_it_is_cheapest() {
    let model = Linear::point_mass(0.1);
    let c = point_mass_cost();
    let (h, k) = (8, 30);
    let shooting = |warm: bool| point_mass_shooting(h, k, 9, warm);
    let mut warm = shooting(true);
    assert!(warm.sequence().is_none());
    let mut x = vec![1.0f32, 0.0];
    let mut ws = Workspace::new();
    let mut kept = 0;
    for _ in 0..60 {
        let previous = warm.sequence().map(<[f32]>::to_vec);
        let plan = warm.plan(&model, &c, &x).expect("plan");
        let seq = warm
            .sequence()
            .expect("a warm planner keeps its sequence")
            .to_vec();
        assert_eq!(plan.action[..], seq[..1]);
        assert!((plan.predicted_cost - sequence_cost(&model, &c, &x, &seq)).abs() < 1e-4);
        if let Some(prev) = previous {
            // The previous plan one step on, the safe action (0) appended: the plan is
            // never worse than it, and is it when nothing fresh was cheaper.
            let mut shifted = prev[1..].to_vec();
            shifted.push(0.0);
            let v_shifted = sequence_cost(&model, &c, &x, &shifted);
            assert!(plan.predicted_cost <= v_shifted + 1e-5);
            if seq == shifted {
                kept += 1;
            }
        }
        let mut next = [0.0; 2];
        model.step(&x, &plan.action, 1, &mut next, &mut ws);
        x = next.to_vec();
    }
    assert!(kept > 10, "the shifted plan was kept {kept} times of 59");
    warm.reset();
    assert!(warm.sequence().is_none());
    // Without warm start nothing is carried over.
    let mut cold = shooting(false);
    cold.plan(&model, &c, &x).expect("plan");
    assert!(cold.sequence().is_none());
}

#[test]
fn shooting_refinement_lowers_the_chosen_sequences_cost_and_never_raises_it() {
    let model = Linear::point_mass(0.1);
    let c = point_mass_cost();
    let (h, k) = (8, 30);
    let shooting = |steps: usize| {
        point_mass_shooting(h, k, 4, true)
            .with_refine(steps, 0.5)
            .expect("refine")
    };
    let (mut plain, mut refined) = (shooting(0), shooting(3));
    let mut lower = 0;
    for i in 0..40 {
        let x = [1.0 - 0.05 * i as f32, 0.3 - 0.02 * i as f32];
        // The same draws (one seed; the refinement draws nothing), each planner's
        // previous plan forgotten: the refinement starts from the plain planner's choice.
        plain.reset();
        refined.reset();
        let p0 = plain.plan(&model, &c, &x).expect("plan");
        let p1 = refined.plan(&model, &c, &x).expect("plan");
        assert!(
            p1.predicted_cost <= p0.predicted_cost,
            "{i}: {p1:?} vs {p0:?}"
        );
        if p1.predicted_cost < p0.predicted_cost - 1e-4 {
            lower += 1;
        }
        // The plan is the refined sequence's first action and its cost, within bounds.
        let seq = refined
            .sequence()
            .expect("warm start keeps the sequence")
            .to_vec();
        assert_eq!(p1.action[..], seq[..1]);
        assert!(seq.iter().all(|u| (-2.0..=2.0).contains(u)), "{seq:?}");
        assert!((p1.predicted_cost - sequence_cost(&model, &c, &x, &seq)).abs() < 1e-4);
    }
    // 30 uniform draws leave room: the gradient improves on nearly every one.
    assert!(lower >= 30, "lower in {lower} of 40");
    // A step size that is not positive is a config error.
    for lr in [0.0, -1.0, f32::NAN] {
        let p = point_mass_shooting(h, k, 4, false);
        assert!(p.with_refine(3, lr).is_err(), "{lr}");
    }
}

#[test]
fn refining_more_candidates_never_raises_the_plans_cost_and_sometimes_lowers_it() {
    let model = Linear::point_mass(0.1);
    let c = point_mass_cost();
    let (h, k) = (8, 30);
    // One step from a large step size, halved until the cost falls: each candidate gets
    // its own step, so the cheapest draw is often not the cheapest after its refinement.
    let shooting = |n: usize, warm: bool| {
        point_mass_shooting(h, k, 4, warm)
            .with_refine(1, 8.0)
            .and_then(|p| p.with_refine_candidates(n))
            .expect("refine")
    };
    for warm in [false, true] {
        let (mut one, mut four) = (shooting(1, warm), shooting(4, warm));
        let mut x = [1.0f32, 0.3];
        let mut lower = 0;
        for i in 0..40 {
            // The same draws (one seed; the refinement draws nothing); with warm start both
            // carry over their own plans, so the four-candidate planner's is reset to the
            // one-candidate planner's state every tenth step only.
            if i % 10 == 0 {
                one.reset();
                four.reset();
            }
            let p1 = one.plan(&model, &c, &x).expect("plan");
            let p4 = four.plan(&model, &c, &x).expect("plan");
            if !warm || i % 10 == 0 {
                // The same candidates and more: never a dearer plan.
                assert!(
                    p4.predicted_cost <= p1.predicted_cost,
                    "{i}: {p4:?} vs {p1:?}"
                );
            }
            if p4.predicted_cost < p1.predicted_cost - 1e-5 {
                lower += 1;
            }
            assert!(p4.action.iter().all(|u| (-2.0..=2.0).contains(u)), "{p4:?}");
            if warm {
                // The plan is the chosen sequence's first action and that sequence's cost.
                let seq = four
                    .sequence()
                    .expect("warm start keeps the sequence")
                    .to_vec();
                assert_eq!(p4.action[..], seq[..1]);
                let v = sequence_cost(&model, &c, &x, &seq);
                assert!((p4.predicted_cost - v).abs() < 1e-4, "{i}: {v} vs {p4:?}");
            }
            x = [x[0] + 0.1 * x[1], x[1] + 0.1 * p4.action[0]];
        }
        assert!(lower >= 10, "warm {warm}: lower in {lower} of 40");
    }
    // No candidate at all is a config error.
    assert!(point_mass_shooting(h, k, 4, false)
        .with_refine(1, 0.05)
        .and_then(|p| p.with_refine_candidates(0))
        .is_err());
}

#[test]
fn cem_refinement_lowers_the_means_cost_and_more_candidates_never_raise_it() {
    let model = Linear::point_mass(0.1);
    let c = point_mass_cost();
    let params = mbmpc::planner::cem::CemParams {
        horizon: 8,
        samples: 30,
        elites: 5,
        iterations: 2,
        init_mean: PerDim::Scalar(0.0),
        init_var: PerDim::Scalar(1.0),
        alpha: 0.0,
    };
    let cem = |steps: usize, lr: f32, n: usize| {
        let bounds = Bounds::new(&[-2.0], &[2.0]).expect("bounds");
        Cem::new(bounds, params.clone(), 4, 1)
            .and_then(|p| p.with_refine(steps, lr))
            .and_then(|p| p.with_refine_candidates(n))
            .expect("cem")
    };
    let (mut plain, mut refined) = (cem(0, 0.5, 1), cem(3, 0.5, 1));
    // One step from a large step size, halved until the cost falls: each candidate gets
    // its own step, so the mean is often not the cheapest after its refinement.
    let (mut one, mut four) = (cem(1, 8.0, 1), cem(1, 8.0, 4));
    let (mut lower, mut lower4) = (0, 0);
    for i in 0..40 {
        let x = [1.0 - 0.05 * i as f32, 0.3 - 0.02 * i as f32];
        // The same samples (one seed; the refinement draws nothing), each planner's
        // previous mean forgotten: the refinement starts from the plain planner's mean.
        for p in [&mut plain, &mut refined, &mut one, &mut four] {
            p.reset();
        }
        let p0 = plain.plan(&model, &c, &x).expect("plan");
        let p1 = refined.plan(&model, &c, &x).expect("plan");
        assert!(
            p1.predicted_cost <= p0.predicted_cost + 1e-5,
            "{i}: {p1:?} vs {p0:?}"
        );
        if p1.predicted_cost < p0.predicted_cost - 1e-4 {
            lower += 1;
        }
        // The plan is the refined mean's first action and its cost, within bounds; the
        // refined mean is what the next call starts from.
        let mean = refined.mean().to_vec();
        assert_eq!(p1.action[..], mean[..1]);
        assert!(mean.iter().all(|u| (-2.0..=2.0).contains(u)), "{mean:?}");
        assert!((p1.predicted_cost - sequence_cost(&model, &c, &x, &mean)).abs() < 1e-4);
        assert_eq!(&refined.warm_start_mean()[..7], &mean[1..]);
        // The mean and three elites refined: never a dearer plan than the mean alone.
        let q1 = one.plan(&model, &c, &x).expect("plan");
        let q4 = four.plan(&model, &c, &x).expect("plan");
        assert!(
            q4.predicted_cost <= q1.predicted_cost,
            "{i}: {q4:?} vs {q1:?}"
        );
        if q4.predicted_cost < q1.predicted_cost - 1e-5 {
            lower4 += 1;
        }
        let mean4 = four.mean().to_vec();
        assert_eq!(q4.action[..], mean4[..1]);
        let v4 = sequence_cost(&model, &c, &x, &mean4);
        assert!((q4.predicted_cost - v4).abs() < 1e-4, "{i}: {v4} vs {q4:?}");
    }
    // Two CEM iterations over 30 samples leave room: the gradient improves on nearly
    // every mean, and an elite sometimes ends cheaper than the refined mean.
    assert!(lower >= 30, "lower in {lower} of 40");
    assert!(lower4 >= 15, "four candidates lower in {lower4} of 40");
    // A step size that is not positive, or no candidate at all, is a config error.
    let bounds = || Bounds::new(&[-2.0], &[2.0]).expect("bounds");
    for lr in [0.0, -1.0, f32::NAN] {
        let p = Cem::new(bounds(), params.clone(), 4, 1).expect("cem");
        assert!(p.with_refine(3, lr).is_err(), "{lr}");
    }
    let p = Cem::new(bounds(), params.clone(), 4, 1).expect("cem");
    assert!(p.with_refine_candidates(0).is_err());
}

#[test]
fn refine_keeps_only_steps_that_lower_the_cost() {
    let model = Linear::point_mass(0.1);
    let c = point_mass_cost();
    let h = 6;
    let x0 = [1.0f32, 0.0];
    // The refinement takes its steps and first step size from the planner.
    let gd = |steps, lr| {
        GradientDescent::new(Bounds::new(&[-2.0], &[2.0]).expect("bounds"), h, steps, lr)
            .expect("gd")
    };
    let start = vec![0.5f32; h];
    let v0 = sequence_cost(&model, &c, &x0, &start);
    // No steps: the sequence as it is, and its cost.
    let mut us = start.clone();
    let (kept, v) = gd(0, 0.5)
        .refine(&model, &c, &x0, &mut us)
        .expect("refine")
        .expect("finite");
    assert_eq!((kept, us.clone()), (0, start.clone()));
    assert!((v - v0).abs() < 1e-5);
    // A step size far too large for this cost: halved until the steps lower it.
    for lr in [0.5, 1e4] {
        let mut us = start.clone();
        let (kept, v) = gd(5, lr)
            .refine(&model, &c, &x0, &mut us)
            .expect("refine")
            .expect("finite");
        assert!(kept >= 1, "lr {lr}: {kept}");
        assert!(v < v0, "lr {lr}: {v} vs {v0}");
        assert!((v - sequence_cost(&model, &c, &x0, &us)).abs() < 1e-4);
        assert!(us.iter().all(|u| (-2.0..=2.0).contains(u)));
    }
    // A model that predicts NaN: nothing to refine, the sequence untouched.
    let mut us = start.clone();
    assert_eq!(
        gd(3, 0.5)
            .refine(&Broken, &c, &x0, &mut us)
            .expect("refine"),
        None
    );
    assert_eq!(us, start);
    // A sequence of the wrong length is an error.
    assert!(gd(3, 0.5).refine(&model, &c, &x0, &mut [0.0; 3]).is_err());
}

#[test]
fn gradient_warm_start_shifts_and_reset_zeroes() {
    let model = Linear::point_mass(0.1);
    let c = cost(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0]\n",
        2,
        1,
    );
    let bounds = Bounds::new(&[-1.0], &[1.0]).expect("bounds");
    let mut g = GradientDescent::new(bounds, 4, 3, 0.5).expect("gd");
    assert_eq!(g.solution(), &[0.0; 4]);
    g.plan(&model, &c, &[1.0, 0.0]).expect("plan");
    let sol = g.solution().to_vec();
    assert!(sol.iter().any(|u| *u != 0.0));
    // Zero steps: the plan is the shifted previous solution.
    let mut g0 =
        GradientDescent::new(Bounds::new(&[-1.0], &[1.0]).expect("b"), 4, 0, 0.5).expect("gd");
    let p = g0.plan(&model, &c, &[1.0, 0.0]).expect("plan");
    assert_eq!(p.action, vec![0.0]);
    g.reset();
    assert_eq!(g.solution(), &[0.0; 4]);
}

#[test]
fn planner_gradient_matches_finite_differences() {
    let mut rng = Pcg64Mcg::seed_from_u64(21);
    let (s, m, h) = (4, 2, 5);
    let model = small_model(s, m, &mut rng);
    let c = cost(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0, 1]\ntarget = [0.3, -0.1]\n\
         [[terms]]\nkind = \"state_quadratic\"\nindices = [2, 3]\nweight = 0.02\n\
         [[terms]]\nkind = \"action_quadratic\"\nweight = 0.05\n\
         [[terms]]\nkind = \"log_distance\"\nindices = [0, 1]\ntarget = [0.3, -0.1]\nalpha = 0.05\n",
        s,
        m,
    );
    let mut g = GradientDescent::new(Bounds::new(&[-1.0; 2], &[1.0; 2]).expect("b"), h, 1, 0.1)
        .expect("gd");
    let x0 = [0.2f32, -0.3, 0.5, 0.1];
    let us: Vec<f32> = (0..h * m).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let mut grad = vec![0.0; h * m];
    let v = g
        .value_and_gradient(&model, &c, &x0, &us, &mut grad)
        .expect("grad");
    assert!(v.is_finite());
    let eps = 1e-3f32;
    let mut scratch = vec![0.0; h * m];
    for i in 0..h * m {
        let mut up = us.clone();
        up[i] += eps;
        let vp = g
            .value_and_gradient(&model, &c, &x0, &up, &mut scratch)
            .expect("v");
        up[i] -= 2.0 * eps;
        let vm = g
            .value_and_gradient(&model, &c, &x0, &up, &mut scratch)
            .expect("v");
        let num = f64::from(vp - vm) / (2.0 * f64::from(eps));
        let err = (f64::from(grad[i]) - num).abs();
        assert!(
            err < 2e-2 * num.abs().max(1.0),
            "du[{i}]: {} vs {num}",
            grad[i]
        );
    }
    assert!(grad.iter().any(|g| g.abs() > 1e-2));
}

/// A small learned model with non-trivial normalisations.
fn small_model(s: usize, m: usize, rng: &mut Pcg64Mcg) -> DynamicsModel {
    let mut mlp = Mlp::init(&[s + m, 16, s], WeightInit::GlorotUniform, rng);
    for l in &mut mlp.layers {
        for b in &mut l.bias {
            *b = rng.gen_range(-0.2..0.2);
        }
    }
    DynamicsModel::new(
        s,
        m,
        Normalizer {
            mean: vec![0.1; s + m],
            std: vec![1.5; s + m],
        },
        Normalizer {
            mean: vec![0.0; s],
            std: vec![0.2; s],
        },
        mlp,
    )
    .expect("model")
}

/// Over an ensemble, gradient descent's value and gradient are the means of its
/// members' values and gradients.
#[test]
fn gradient_over_an_ensemble_is_the_members_mean() {
    let mut rng = Pcg64Mcg::seed_from_u64(22);
    let (s, m, h) = (4, 2, 5);
    let members: Vec<DynamicsModel> = (0..3).map(|_| small_model(s, m, &mut rng)).collect();
    let c = cost(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0, 1]\ntarget = [0.3, -0.1]\n\
         [[terms]]\nkind = \"action_quadratic\"\nweight = 0.05\n",
        s,
        m,
    );
    let mut g = GradientDescent::new(Bounds::new(&[-1.0; 2], &[1.0; 2]).expect("b"), h, 1, 0.1)
        .expect("gd");
    let x0 = [0.2f32, -0.3, 0.5, 0.1];
    let us: Vec<f32> = (0..h * m).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let (mut want_v, mut want_g) = (0.0f64, vec![0.0f64; h * m]);
    let mut grad = vec![0.0; h * m];
    let mut values = Vec::new();
    for member in &members {
        let v = g
            .value_and_gradient(member, &c, &x0, &us, &mut grad)
            .expect("grad");
        values.push(v);
        want_v += f64::from(v) / 3.0;
        for (w, d) in want_g.iter_mut().zip(&grad) {
            *w += f64::from(*d) / 3.0;
        }
    }
    assert!(
        (values[0] - values[1]).abs() > 1e-4,
        "members should differ"
    );
    let ensemble = Ensemble::new(members).expect("ensemble");
    let v = g
        .value_and_gradient(&ensemble, &c, &x0, &us, &mut grad)
        .expect("grad");
    assert!(
        (f64::from(v) - want_v).abs() < 1e-5 * want_v.abs().max(1.0),
        "{v} vs {want_v}"
    );
    for (got, want) in grad.iter().zip(&want_g) {
        assert!((f64::from(*got) - want).abs() < 1e-5, "{got} vs {want}");
    }
}

/// An ensemble's mean step and its vector-Jacobian product agree with finite
/// differences, and building one checks its members.
#[test]
fn ensemble_step_is_the_mean_and_checks_members() {
    let mut rng = Pcg64Mcg::seed_from_u64(23);
    let (s, m) = (4, 2);
    let members: Vec<DynamicsModel> = (0..2).map(|_| small_model(s, m, &mut rng)).collect();
    let ensemble = Ensemble::new(members.clone()).expect("ensemble");
    let (x, u) = ([0.2f32, -0.3, 0.5, 0.1], [0.4f32, -0.7]);
    let mut ws = Workspace::new();
    let (mut a, mut b, mut mean) = (vec![0.0; s], vec![0.0; s], vec![0.0; s]);
    members[0].step(&x, &u, 1, &mut a, &mut ws);
    members[1].step(&x, &u, 1, &mut b, &mut ws);
    ensemble.step(&x, &u, 1, &mut mean, &mut ws);
    for i in 0..s {
        assert!((mean[i] - 0.5 * (a[i] + b[i])).abs() < 1e-6);
    }
    let gn = [1.0f32, -0.5, 0.25, 2.0];
    let (mut gx, mut gu) = (vec![0.0; s], vec![0.0; m]);
    ensemble.vjp(&x, &u, 1, &gn, &mut gx, &mut gu, &mut ws);
    let eps = 1e-3f32;
    let dot = |x: &[f32], u: &[f32], ws: &mut Workspace| {
        let mut out = vec![0.0; s];
        ensemble.step(x, u, 1, &mut out, ws);
        out.iter()
            .zip(&gn)
            .map(|(o, g)| f64::from(o * g))
            .sum::<f64>()
    };
    for j in 0..m {
        let (mut up, mut dn) = (u, u);
        up[j] += eps;
        dn[j] -= eps;
        let num = (dot(&x, &up, &mut ws) - dot(&x, &dn, &mut ws)) / (2.0 * f64::from(eps));
        assert!(
            (f64::from(gu[j]) - num).abs() < 1e-2 * num.abs().max(1.0),
            "du{j}"
        );
    }
    assert!(Ensemble::new(Vec::new()).is_err());
    let other = small_model(5, m, &mut rng);
    let err = Ensemble::new(vec![members[0].clone(), other]).expect_err("dims differ");
    assert!(err.to_string().contains("member 1"), "{err}");
}

#[test]
fn planner_config_is_a_tagged_enum() {
    #[derive(serde::Deserialize)]
    struct Wrap {
        planner: PlannerConfig,
    }
    let w: Wrap = toml::from_str(
        "[planner]\nkind = \"cem\"\nhorizon = 10\nsamples = 200\nelites = 10\n\
         iterations = 4\ninit_var = [36, 36, 36, 4, 1, 1, 1]\n",
    )
    .expect("parse");
    match &w.planner {
        PlannerConfig::Cem {
            init_var,
            init_mean,
            ..
        } => {
            assert_eq!(
                init_var,
                &PerDim::Vector(vec![36.0, 36.0, 36.0, 4.0, 1.0, 1.0, 1.0])
            );
            assert_eq!(init_mean, &PerDim::Scalar(0.0));
        }
        other => panic!("parsed {other:?}"),
    }
    let w: Wrap = toml::from_str("[planner]\nkind = \"cem\"\ninit_var = 25\n").expect("parse");
    assert!(matches!(
        w.planner,
        PlannerConfig::Cem { init_var: PerDim::Scalar(v), .. } if v == 25.0
    ));
    let w: Wrap = toml::from_str(
        "[planner]\nkind = \"gradient\"\nsteps = 3\nlearning_rate = 0.01\nhorizon = 5\n",
    )
    .expect("parse");
    assert!(matches!(
        w.planner,
        PlannerConfig::Gradient {
            steps: 3,
            horizon: 5,
            ..
        }
    ));
    let w: Wrap = toml::from_str("[planner]\nkind = \"random_shooting\"\n").expect("parse");
    assert!(matches!(
        w.planner,
        PlannerConfig::RandomShooting {
            horizon: 10,
            samples: 2000,
            range: None,
            threads: 1,
            warm_start: false,
            hold: 0.0,
            refine_steps: 0,
            ..
        }
    ));
    // Unknown keys and kinds are parse errors.
    assert!(toml::from_str::<Wrap>("[planner]\nkind = \"cem\"\nelite = 5\n").is_err());
    assert!(toml::from_str::<Wrap>("[planner]\nkind = \"mppi\"\n").is_err());
    // An init_var of the wrong length fails when built.
    let w: Wrap = toml::from_str("[planner]\nkind = \"cem\"\ninit_var = [1, 2]\n").expect("parse");
    assert!(build(&w.planner, &[-1.0; 3], &[1.0; 3], 0).is_err());
    // A hold outside [0, 1) (at 1 every value is repeated for ever) fails when built.
    for hold in ["1.0", "-0.1"] {
        let text = format!("[planner]\nkind = \"random_shooting\"\nhold = {hold}\n");
        let w: Wrap = toml::from_str(&text).expect("parse");
        assert!(build(&w.planner, &[-1.0], &[1.0], 0).is_err(), "{hold}");
    }
    // Range narrows random shooting.
    let w: Wrap =
        toml::from_str("[planner]\nkind = \"random_shooting\"\nrange = [0.1]\nsamples = 50\n")
            .expect("parse");
    let mut p = build(&w.planner, &[-5.0], &[5.0], 0).expect("build");
    let c = cost(
        "[[terms]]\nkind = \"state_quadratic\"\nindices = [0]\ntarget = [100.0]\n",
        2,
        1,
    );
    let plan = p
        .plan(&Linear::point_mass(0.1), &c, &[0.0, 0.0])
        .expect("plan");
    assert!(plan.action[0].abs() <= 0.1);
}

#[test]
fn a_cheaper_candidate_is_the_plan_and_a_dearer_one_changes_nothing() {
    // `Planner::set_candidates` (the controller's PD prior): random shooting with few
    // draws and CEM with a narrow search, each handed the sequence a wide CEM finds.
    let model = Linear::point_mass(0.1);
    let c = point_mass_cost();
    let h = 8;
    let cem = |samples: usize, iterations: usize, var: f32, seed: u64| {
        let params = mbmpc::planner::cem::CemParams {
            horizon: h,
            samples,
            elites: 2.min(samples),
            iterations,
            init_mean: PerDim::Scalar(0.0),
            init_var: PerDim::Scalar(var),
            alpha: 0.0,
        };
        Cem::new(
            Bounds::new(&[-2.0], &[2.0]).expect("bounds"),
            params,
            seed,
            1,
        )
        .expect("cem")
    };
    let x0 = [1.0f32, 0.0];
    let mut wide = cem(500, 10, 1.0, 1);
    wide.plan(&model, &c, &x0).expect("plan");
    let good = wide.mean().to_vec();
    let v_good = sequence_cost(&model, &c, &x0, &good);
    // Pushing away from the origin at the bound: dearer than anything either finds.
    let bad = vec![2.0f32; h];
    let v_bad = sequence_cost(&model, &c, &x0, &bad);
    let planners = || -> Vec<Box<dyn Planner>> {
        vec![
            Box::new(point_mass_shooting(h, 3, 7, false)),
            Box::new(cem(6, 1, 0.01, 7)),
        ]
    };
    for ((mut with_good, mut with_bad), mut without) in
        planners().into_iter().zip(planners()).zip(planners())
    {
        let kind = without.kind();
        let own = without.plan(&model, &c, &x0).expect("plan");
        assert!(
            v_good < own.predicted_cost && own.predicted_cost < v_bad,
            "{kind}: the test needs {v_good} < {} < {v_bad}",
            own.predicted_cost
        );
        // Among dearer ones, before and after it: each is scored as itself.
        let mut three = bad.clone();
        three.extend_from_slice(&good);
        three.extend(bad.iter().map(|u| -u));
        with_good.set_candidates(&three);
        let plan = with_good.plan(&model, &c, &x0).expect("plan");
        assert!(
            plan.predicted_cost <= v_good + 1e-5,
            "{kind}: {} vs {v_good}",
            plan.predicted_cost
        );
        assert_eq!(plan.action[0], good[0], "{kind}");
        assert!(
            (plan.predicted_cost - v_good).abs() < 1e-4,
            "{kind}: the cost of another"
        );
        with_bad.set_candidates(&bad);
        assert_eq!(with_bad.plan(&model, &c, &x0).expect("plan"), own, "{kind}");
        // Reset forgets the candidates: the next plan is the planner's own again.
        with_good.reset();
        with_good.reseed(7);
        without.reset();
        without.reseed(7);
        assert_eq!(
            with_good.plan(&model, &c, &x0).expect("plan"),
            without.plan(&model, &c, &x0).expect("plan"),
            "{kind}"
        );
    }
}
