//! `mbmpc bench`: times each planner's `plan()` on the thesis' settings over models of the
//! thesis' shapes with fixed random weights, beside the machine's f32 matrix-product rate
//! on products of the same shapes (the roofline the planners' work is bounded by).
//!
//! The work per plan is known exactly: every model evaluation is one pass of the MLP, whose
//! matrix products cost `2 · Σ inputs · outputs` FLOPs per row (biases, activations, the
//! cost and the sampling are not counted). Random shooting evaluates K · H rows; CEM
//! iterations · K · H plus H for scoring its mean; gradient descent, per step, a forward
//! and a backward (input-gradient) pass over H rows, plus a final forward pass.
//!
//! The roofline is first scanned (both kernels, three row counts, before and after a
//! task's planners). With one thread, each planner's fraction of it is then measured in
//! the same moments as its plans: the timed plans run in chunks with a round of the
//! fastest product between chunks, and each chunk's rate is divided by the rounds around
//! it (this VM's speed drifts by up to 2× within seconds, so a roofline measured at
//! another moment made the fraction swing between 49 % and 80 % for the same binary).
//! With more threads, each planner's chunks alternate with chunks of the same planner on
//! one thread, and the speed-up is the median over those pairs (`speedup_vs_one_thread`).

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use thiserror::Error;

use crate::cost::{Cost, CostConfig, CostError};
use crate::model::mlp::{dense_product, matmul, Layer};
use crate::model::{DynamicsModel, Ensemble, Mlp, ModelError, Normalizer, WeightInit};
use crate::planner::{self, PerDim, PlanError, PlannerConfig};

/// Errors of the benchmark (all of them bugs in its fixed settings).
#[derive(Debug, Error)]
pub enum BenchError {
    /// A planner could not be built or failed to plan.
    #[error("bench: {0}")]
    Plan(#[from] PlanError),
    /// The model could not be built.
    #[error("bench: {0}")]
    Model(#[from] ModelError),
    /// The cost could not be built.
    #[error("bench: {0}")]
    Cost(#[from] CostError),
    /// The cost text did not parse.
    #[error("bench: cost: {0}")]
    CostParse(#[from] toml::de::Error),
    /// Fewer than one timed plan was asked for.
    #[error("bench: --plans must be at least 1")]
    NoPlans,
}

/// What to run.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Threads each planner (and the roofline) may use. Default 1.
    pub threads: usize,
    /// Timed plans per planner, after the warm-up. Default 200.
    pub plans: usize,
    /// Untimed plans before the timed ones. Default 20.
    pub warmup: usize,
    /// Members of the model planned over (`[model] ensemble`): each plan scores every
    /// candidate under each of them. Default 1.
    pub ensemble: usize,
    /// Only the planners whose "task/planner" name contains this (for profiling; `mbmpc
    /// bench` reads it from the environment variable `MBMPC_BENCH_ONLY`). Default: all.
    pub only: Option<String>,
}

impl Default for BenchOptions {
    fn default() -> BenchOptions {
        BenchOptions {
            threads: 1,
            plans: 200,
            ensemble: 1,
            warmup: 20,
            only: None,
        }
    }
}

/// The matrix-product rate on one task's layer shapes.
#[derive(Clone, Debug, Serialize)]
pub struct Roofline {
    /// Task name.
    pub task: &'static str,
    /// Layer widths `[in, hidden.., out]`.
    pub layers: Vec<usize>,
    /// Rows of the fastest product measured (the planner's population or one block of it).
    pub rows: usize,
    /// f32 GFLOP/s of `rows × in` through every layer's product, no bias or activation:
    /// the faster of the two kernels below.
    pub gflops: f64,
    /// The same with `matrixmultiply::sgemm` (packs both operands per call).
    pub sgemm_gflops: f64,
    /// The same with the MLP's tiled kernel (0 where the widths have none).
    pub tiled_gflops: f64,
}

/// One planner's timing.
#[derive(Clone, Debug, Serialize)]
pub struct PlannerTiming {
    /// Task name ("insertion", "cartpole").
    pub task: &'static str,
    /// Planner kind.
    pub planner: &'static str,
    /// Its settings, e.g. "K=2000 H=10".
    pub setting: String,
    /// Median wall time of one plan, ms.
    pub median_ms: f64,
    /// 90th percentile, ms.
    pub p90_ms: f64,
    /// Mean ms per plan.
    pub mean_ms: f64,
    /// Plans per second over the timed plans (1000 / mean_ms).
    pub plans_per_second: f64,
    /// FLOPs of the MLP's matrix products in one plan.
    pub flops_per_plan: f64,
    /// Achieved GFLOP/s at the median time.
    pub gflops: f64,
    /// The roofline this planner is compared with, GFLOP/s: with one thread the median of
    /// the roofline rounds interleaved with its plans (the faster kernel at the fastest
    /// row count of the task's scan); with more, the task's scan ([`Roofline::gflops`]).
    pub roofline_gflops: f64,
    /// The planner's rate as a fraction of that roofline. With one thread, measured on the
    /// machine at the same moment: per chunk of plans, the chunk's median rate over the
    /// mean of the roofline rounds before and after it, the median over the chunks; with
    /// more, `gflops / Roofline::gflops`.
    pub roofline_fraction: f64,
    /// `gflops` as a fraction of `sgemm`'s rate on the same shapes.
    pub sgemm_fraction: f64,
    /// With more than one thread: the same planner on one thread, timed in chunks that
    /// alternate with this one's, its median ms over this one's (the median over the
    /// chunk pairs): the speed-up at the same moments. None with one thread.
    pub speedup_vs_one_thread: Option<f64>,
    /// The thesis' ms per control step for this planner, where it gives one.
    pub thesis_ms: Option<f64>,
}

/// Everything one `mbmpc bench` measured.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// Threads.
    pub threads: usize,
    /// Timed plans per planner.
    pub plans: usize,
    /// Untimed warm-up plans per planner.
    pub warmup: usize,
    /// Members of the model each plan is scored under.
    pub ensemble: usize,
    /// The kernels this CPU runs ([`crate::model::vector_kernels`]).
    pub vector_kernels: String,
    /// The matrix-product rate per task.
    pub roofline: Vec<Roofline>,
    /// Per planner.
    pub planners: Vec<PlannerTiming>,
}

/// A task's shapes, model, cost, bounds, start state and planner settings.
struct Task {
    name: &'static str,
    layers: Vec<usize>,
    model: Ensemble,
    cost: Cost,
    lo: Vec<f32>,
    hi: Vec<f32>,
    x0: Vec<f32>,
    planners: Vec<(PlannerConfig, Option<f64>)>,
}

const CARTPOLE_COST: &str = r#"
[[terms]]
kind = "state_quadratic"
indices = [0, 1]
weights = [1.0, 1e6]
[[terms]]
kind = "action_quadratic"
weight = 0.1
"#;

/// `members` models of the given shape, each with Glorot weights from a fixed seed.
fn ensemble(
    state_dim: usize,
    action_dim: usize,
    hidden: usize,
    members: usize,
) -> Result<Ensemble, BenchError> {
    let models = (0..members.max(1) as u64)
        .map(|seed| model(state_dim, action_dim, hidden, seed))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Ensemble::new(models)?)
}

/// A model of the given shape with Glorot weights from `seed`; its output is scaled to
/// small state changes (output std 0.01) as a trained model's would be.
fn model(
    state_dim: usize,
    action_dim: usize,
    hidden: usize,
    seed: u64,
) -> Result<DynamicsModel, BenchError> {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let layers = [state_dim + action_dim, hidden, state_dim];
    let mlp = Mlp::init(&layers, WeightInit::GlorotUniform, &mut rng);
    let mut input_norm = Normalizer::identity(state_dim + action_dim);
    for sd in input_norm.std.iter_mut() {
        *sd = rng.gen_range(0.5..2.0);
    }
    let output_norm = Normalizer {
        mean: vec![0.0; state_dim],
        std: vec![0.01; state_dim],
    };
    Ok(DynamicsModel::new(
        state_dim,
        action_dim,
        input_norm,
        output_norm,
        mlp,
    )?)
}

fn cost(text: &str, state_dim: usize, action_dim: usize) -> Result<Cost, BenchError> {
    let cfg: CostConfig = toml::from_str(text)?;
    Ok(Cost::new(&cfg, state_dim, action_dim)?)
}

fn shooting(
    horizon: usize,
    samples: usize,
    hold: f32,
    refine_steps: usize,
    refine_candidates: usize,
) -> PlannerConfig {
    PlannerConfig::RandomShooting {
        horizon,
        samples,
        range: None,
        threads: 1,
        warm_start: false,
        hold,
        refine_steps,
        refine_learning_rate: REFINE_LEARNING_RATE,
        refine_candidates,
    }
}

/// The insertion configs' first step size of the gradient refinement (random shooting's
/// and CEM's).
const REFINE_LEARNING_RATE: f32 = 2.0;

fn cem(
    horizon: usize,
    samples: usize,
    elites: usize,
    init_var: PerDim,
    refine_steps: usize,
    refine_candidates: usize,
) -> PlannerConfig {
    PlannerConfig::Cem {
        horizon,
        samples,
        elites,
        iterations: 4,
        init_mean: PerDim::Scalar(0.0),
        init_var,
        alpha: 0.0,
        threads: 1,
        refine_steps,
        refine_learning_rate: REFINE_LEARNING_RATE,
        refine_candidates,
        sampling: planner::cem::Sampling::Clipped,
    }
}

fn gradient(horizon: usize, steps: usize) -> PlannerConfig {
    PlannerConfig::Gradient {
        horizon,
        steps,
        learning_rate: 0.5,
        threads: 1,
    }
}

/// The thesis' two tasks (4.3, 4.4) with its planner settings and its timings (Tables 4.1
/// and 4.2 give the insertion task's ms per step).
fn tasks(members: usize) -> Result<Vec<Task>, BenchError> {
    let lo = vec![-6.0f32, -6.0, -6.0, -2.0, -1.0, -1.0, -1.0];
    let hi = lo.iter().map(|v| -v).collect();
    let mut rng = Pcg64Mcg::seed_from_u64(1);
    let x0 = (0..32).map(|_| rng.gen_range(-0.5..0.5)).collect();
    let insertion = Task {
        name: "insertion",
        layers: vec![39, 64, 32],
        model: ensemble(32, 7, 64, members)?,
        // Eq. 4.16 with arbitrary targets (the model's weights are random anyway).
        cost: Cost::new(
            &CostConfig::insertion(
                &[0.5, 0.1, 0.3, 0.5, 0.12, 0.3, 0.5, 0.1, 0.32],
                &[0.1, -0.4, 0.2, 0.3, 0.0, 0.5, -0.1],
                0.001,
            ),
            32,
            7,
        )?,
        lo,
        hi,
        x0,
        planners: vec![
            // insertion-shooting's hold and refinement of its 4 cheapest draws
            (shooting(10, 2000, 0.8, 9, 4), Some(31.6)),
            // insertion-cem's refinement of its final mean and 3 cheapest elites (CEM-GD)
            (
                cem(
                    10,
                    200,
                    10,
                    PerDim::Vector(vec![36.0, 36.0, 36.0, 4.0, 1.0, 1.0, 1.0]),
                    9,
                    4,
                ),
                Some(38.5),
            ),
            (gradient(10, 9), Some(43.1)),
        ],
    };
    let cartpole = Task {
        name: "cartpole",
        layers: vec![5, 32, 4],
        model: ensemble(4, 1, 32, members)?,
        cost: cost(CARTPOLE_COST, 4, 1)?,
        lo: vec![-10.0],
        hi: vec![10.0],
        x0: vec![0.01, -0.02, 0.005, 0.01],
        planners: vec![
            (shooting(8, 20, 0.0, 0, 1), None),
            (cem(8, 10, 5, PerDim::Scalar(25.0), 0, 1), None),
            (gradient(5, 3), None),
        ],
    };
    Ok(vec![insertion, cartpole])
}

/// FLOPs of the matrix products of one MLP pass over one row.
fn flops_per_row(layers: &[usize]) -> f64 {
    layers.windows(2).map(|w| 2.0 * (w[0] * w[1]) as f64).sum()
}

/// Rollouts of the gradient refinement: its steps at least once each, forward and back,
/// and once more for the starting point, for each refined candidate (its retries after a
/// rise are not counted).
fn refine_rollouts(steps: usize, candidates: usize) -> usize {
    if steps > 0 {
        2 * (steps + 1) * candidates
    } else {
        0
    }
}

/// The refinement in a setting's name: ` refine=9x4`, or nothing when it is off.
fn refine_setting(steps: usize, candidates: usize) -> String {
    match (steps, candidates) {
        (0, _) => String::new(),
        (steps, 1) => format!(" refine={steps}"),
        (steps, n) => format!(" refine={steps}x{n}"),
    }
}

/// FLOPs of the matrix products of one plan.
fn flops_per_plan(cfg: &PlannerConfig, layers: &[usize]) -> f64 {
    let row = flops_per_row(layers);
    match cfg {
        PlannerConfig::RandomShooting {
            horizon,
            samples,
            refine_steps,
            refine_candidates,
            ..
        } => {
            let refine = refine_rollouts(*refine_steps, *refine_candidates);
            ((samples + refine) * horizon) as f64 * row
        }
        PlannerConfig::Cem {
            horizon,
            samples,
            iterations,
            refine_steps,
            refine_candidates,
            ..
        } => {
            let refine = refine_rollouts(*refine_steps, *refine_candidates);
            ((iterations * samples + 1 + refine) * horizon) as f64 * row
        }
        PlannerConfig::Gradient { horizon, steps, .. } => ((2 * steps + 1) * horizon) as f64 * row,
    }
}

fn setting(cfg: &PlannerConfig) -> String {
    match cfg {
        PlannerConfig::RandomShooting {
            horizon,
            samples,
            hold,
            refine_steps,
            refine_candidates,
            ..
        } => {
            let hold = if *hold > 0.0 {
                format!(" hold={hold}")
            } else {
                String::new()
            };
            let refine = refine_setting(*refine_steps, *refine_candidates);
            format!("K={samples} H={horizon}{hold}{refine}")
        }
        PlannerConfig::Cem {
            horizon,
            samples,
            elites,
            iterations,
            refine_steps,
            refine_candidates,
            ..
        } => {
            let refine = refine_setting(*refine_steps, *refine_candidates);
            format!("{samples}x{iterations} e={elites} H={horizon}{refine}")
        }
        PlannerConfig::Gradient { horizon, steps, .. } => format!("{steps} steps H={horizon}"),
    }
}

/// Sorted sample's value at quantile `q` (nearest rank).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() as f64 * q).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

/// The pure products `rows × layers[0]` through every layer (fixed random weights, zero
/// bias, no activation) on `threads` threads, each with its own rows: one round is about
/// 2 ms of work at 30 GFLOP/s per thread, with `sgemm` or the MLP's tiled kernel.
struct Products {
    dense: Vec<Layer>,
    layers: Vec<usize>,
    per_thread: usize,
    threads: usize,
    input: Vec<f32>,
    reps: usize,
    /// Whether the tiled kernel takes these widths on this CPU.
    tiled_exists: bool,
}

impl Products {
    fn new(layers: &[usize], rows: usize, threads: usize) -> Products {
        let per_thread = rows.div_ceil(threads).max(1);
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        let dense: Vec<Layer> = layers
            .windows(2)
            .map(|w| Layer {
                inputs: w[0],
                outputs: w[1],
                weights: (0..w[0] * w[1]).map(|_| rng.gen_range(-0.3..0.3)).collect(),
                bias: vec![0.0; w[1]],
            })
            .collect();
        let input: Vec<f32> = (0..per_thread * layers[0])
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        let flops = flops_per_row(layers) * per_thread as f64;
        let reps = ((60e6 / flops).ceil() as usize).clamp(1, 100_000);
        let mut probe = vec![0.0; per_thread * layers[1]];
        let tiled_exists = dense_product(per_thread, &dense[0], &input, &mut probe);
        Products {
            dense,
            layers: layers.to_vec(),
            per_thread,
            threads,
            input,
            reps,
            tiled_exists,
        }
    }

    /// One thread's `reps` passes; returns an output value (kept from the optimiser).
    fn passes(&self, tiled: bool) -> f32 {
        let n = self.per_thread;
        let mut acts: Vec<Vec<f32>> = self.layers.iter().map(|w| vec![0.0; n * w]).collect();
        acts[0].copy_from_slice(&self.input);
        for _ in 0..self.reps {
            for (l, layer) in self.dense.iter().enumerate() {
                let (done, rest) = acts.split_at_mut(l + 1);
                if !(tiled && dense_product(n, layer, &done[l], &mut rest[0])) {
                    let (k, c) = (layer.inputs, layer.outputs);
                    matmul(n, k, c, &done[l], &layer.weights, &mut rest[0]);
                }
            }
        }
        acts.last().map_or(0.0, |a| a[0])
    }

    /// GFLOP/s of one round on every thread at once.
    fn round(&self, tiled: bool) -> f64 {
        let t = Instant::now();
        if self.threads == 1 {
            std::hint::black_box(self.passes(tiled));
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = (0..self.threads)
                    .map(|_| s.spawn(|| self.passes(tiled)))
                    .collect();
                for h in handles {
                    std::hint::black_box(h.join().ok());
                }
            });
        }
        let flops =
            flops_per_row(&self.layers) * (self.per_thread * self.threads * self.reps) as f64;
        flops / t.elapsed().as_secs_f64() / 1e9
    }
}

/// The rate of the pure products (see [`Products`]): the median over rounds, for `sgemm`
/// and for the MLP's tiled kernel (0 when the widths have no tiled kernel on this CPU).
fn product_rate(layers: &[usize], rows: usize, threads: usize) -> (f64, f64) {
    let p = Products::new(layers, rows, threads);
    let kernels: &[bool] = if p.tiled_exists {
        &[false, true]
    } else {
        &[false]
    };
    for &tiled in kernels {
        p.round(tiled); // warm-up
    }
    // Rounds of the two kernels alternate, so that both see the same machine.
    let mut rates = [Vec::new(), Vec::new()];
    for _ in 0..ROUNDS {
        for &tiled in kernels {
            rates[usize::from(tiled)].push(p.round(tiled));
        }
    }
    let mut rate = [0.0f64; 2];
    for (r, mut v) in rate.iter_mut().zip(rates) {
        v.sort_by(f64::total_cmp);
        *r = quantile(&v, 0.5);
    }
    (rate[0], rate[1])
}

/// Timed rounds of each roofline product (each about 2 ms of work); the rate is their
/// median.
const ROUNDS: usize = 21;

/// Chunks the timed plans of one planner are split into; a round of the roofline product
/// runs before each chunk and after the last.
const CHUNKS: usize = 20;

/// One planner's timed plans, sorted, and the roofline rounds interleaved with them.
struct Timed {
    /// ms per plan, sorted.
    times: Vec<f64>,
    /// Per chunk: the chunk's median ms per plan and the mean of the two roofline rounds
    /// around it (GFLOP/s).
    chunks: Vec<(f64, f64)>,
    /// With a baseline: the median over chunks of the baseline's median ms over the
    /// chunk's.
    speedup: Option<f64>,
}

/// Times one planner: `warmup` plans, then `plans` timed ones from the same state, in
/// [`CHUNKS`] chunks with a round of `roof` (the roofline product, kernel `tiled`) before
/// each chunk and after the last, so that the planner and the roofline are compared on
/// the same machine at the same moment (a VM's speed drifts by 2× over seconds).
fn time_planner(
    task: &Task,
    cfg: &PlannerConfig,
    opts: &BenchOptions,
    roof: Option<(&Products, bool)>,
    baseline: Option<&PlannerConfig>,
) -> Result<Timed, BenchError> {
    let build = |cfg: &PlannerConfig| -> Result<Box<dyn planner::Planner>, BenchError> {
        let mut p = planner::build(cfg, &task.lo, &task.hi, 7)?;
        p.reset();
        for _ in 0..opts.warmup {
            std::hint::black_box(p.plan(&task.model, &task.cost, &task.x0)?);
        }
        Ok(p)
    };
    let mut p = build(cfg)?;
    let mut base = baseline.map(build).transpose()?;
    let mut times = Vec::with_capacity(opts.plans);
    let mut chunks = Vec::with_capacity(CHUNKS);
    let mut speedups = Vec::with_capacity(CHUNKS);
    let per_chunk = opts.plans.div_ceil(CHUNKS).max(1);
    // Each round follows the plans at once, on a core as busy (as warm, as clocked) as
    // theirs: a pause before it lets a VM's idle vCPU lose its place and slows the round.
    let round = || roof.map_or(0.0, |(p, tiled)| p.round(tiled));
    let mut before = round();
    let mut chunk = Vec::with_capacity(per_chunk);
    let mut base_chunk = Vec::with_capacity(per_chunk);
    while times.len() < opts.plans {
        chunk.clear();
        while chunk.len() < per_chunk && times.len() + chunk.len() < opts.plans {
            let t = Instant::now();
            let plan = p.plan(&task.model, &task.cost, &task.x0)?;
            chunk.push(t.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(plan);
        }
        let after = round();
        times.extend_from_slice(&chunk);
        chunk.sort_by(f64::total_cmp);
        let ms = quantile(&chunk, 0.5);
        chunks.push((ms, 0.5 * (before + after)));
        before = after;
        if let Some(base) = base.as_mut() {
            // As many one-thread plans right after, for the speed-up at this moment.
            base_chunk.clear();
            for _ in 0..chunk.len() {
                let t = Instant::now();
                let plan = base.plan(&task.model, &task.cost, &task.x0)?;
                base_chunk.push(t.elapsed().as_secs_f64() * 1e3);
                std::hint::black_box(plan);
            }
            base_chunk.sort_by(f64::total_cmp);
            speedups.push(quantile(&base_chunk, 0.5) / ms);
        }
    }
    times.sort_by(f64::total_cmp);
    speedups.sort_by(f64::total_cmp);
    Ok(Timed {
        times,
        chunks,
        speedup: (!speedups.is_empty()).then(|| quantile(&speedups, 0.5)),
    })
}

/// Runs the benchmark.
pub fn run(opts: &BenchOptions) -> Result<BenchReport, BenchError> {
    if opts.plans == 0 {
        return Err(BenchError::NoPlans);
    }
    let threads = opts.threads.max(1);
    let mut roofline = Vec::new();
    let mut planners = Vec::new();
    for task in tasks(opts.ensemble)? {
        let mut row_counts = Vec::new();
        for (cfg, _) in &task.planners {
            if let PlannerConfig::RandomShooting { samples, .. } = cfg {
                row_counts.push(*samples);
                row_counts.push(samples.div_ceil(8).max(1));
                // The planners' own block: each thread multiplies blocks of this many rows.
                row_counts.push(planner::BLOCK_ROWS.min(*samples) * threads);
            }
        }
        // The fastest row count for each kernel, measured before the task's planners
        // and again after them (the better of the two: the machine's speed drifts).
        let mut best = Roofline {
            task: task.name,
            layers: task.layers.clone(),
            rows: 0,
            gflops: 0.0,
            sgemm_gflops: 0.0,
            tiled_gflops: 0.0,
        };
        let measure_roofline = |best: &mut Roofline| {
            for &rows in &row_counts {
                let (sgemm, tiled) = product_rate(&task.layers, rows, threads);
                best.sgemm_gflops = best.sgemm_gflops.max(sgemm);
                best.tiled_gflops = best.tiled_gflops.max(tiled);
                if sgemm.max(tiled) > best.gflops {
                    best.gflops = sgemm.max(tiled);
                    best.rows = rows;
                }
            }
        };
        measure_roofline(&mut best);
        // The interleaved roofline rounds use the kernel and row count the scan found
        // fastest. One thread only: with more, a round's freshly started threads meet the
        // planner pool's workers spinning down and sleeping vCPUs, and ran at 40–80 % of
        // the scan's rate on this VM; there the scan is the roofline.
        let tiled = best.tiled_gflops >= best.sgemm_gflops && best.tiled_gflops > 0.0;
        let roof = (threads == 1).then(|| Products::new(&task.layers, best.rows.max(1), 1));
        let interleave = roof.as_ref().map(|r| (r, tiled));
        let mut timed = Vec::new();
        for (cfg, thesis_ms) in &task.planners {
            let name = format!("{}/{}", task.name, cfg.kind_name());
            if opts
                .only
                .as_ref()
                .is_some_and(|o| !name.contains(o.as_str()))
            {
                continue;
            }
            let mut one = cfg.clone();
            one.set_threads(1);
            let mut cfg = cfg.clone();
            cfg.set_threads(threads);
            let baseline = (threads > 1).then_some(&one);
            let t = time_planner(&task, &cfg, opts, interleave, baseline)?;
            timed.push((cfg, *thesis_ms, t));
        }
        measure_roofline(&mut best);
        let (scan_roof, sgemm_roof) = (best.gflops, best.sgemm_gflops);
        roofline.push(best);
        for (cfg, thesis_ms, t) in timed {
            let times = &t.times;
            let median = quantile(times, 0.5);
            let mean = times.iter().sum::<f64>() / times.len() as f64;
            let flops = flops_per_plan(&cfg, &task.layers) * task.model.members().len() as f64;
            let gflops = flops / (median * 1e-3) / 1e9;
            // Each chunk's rate over the roofline measured around it; the median chunk.
            let mut fractions: Vec<f64> = t
                .chunks
                .iter()
                .filter(|(_, r)| *r > 0.0)
                .map(|(ms, r)| flops / (ms * 1e-3) / 1e9 / r)
                .collect();
            fractions.sort_by(f64::total_cmp);
            let mut roofs: Vec<f64> = t.chunks.iter().map(|(_, r)| *r).collect();
            roofs.sort_by(f64::total_cmp);
            let (roofline_gflops, roofline_fraction) = if fractions.is_empty() {
                (
                    scan_roof,
                    if scan_roof > 0.0 {
                        gflops / scan_roof
                    } else {
                        0.0
                    },
                )
            } else {
                (quantile(&roofs, 0.5), quantile(&fractions, 0.5))
            };
            planners.push(PlannerTiming {
                task: task.name,
                planner: cfg.kind_name(),
                setting: setting(&cfg),
                median_ms: median,
                p90_ms: quantile(times, 0.9),
                mean_ms: mean,
                plans_per_second: 1e3 / mean,
                flops_per_plan: flops,
                gflops,
                roofline_gflops,
                roofline_fraction,
                speedup_vs_one_thread: t.speedup,
                sgemm_fraction: if sgemm_roof > 0.0 {
                    gflops / sgemm_roof
                } else {
                    0.0
                },
                thesis_ms,
            });
        }
    }
    Ok(BenchReport {
        threads,
        plans: opts.plans,
        warmup: opts.warmup,
        ensemble: opts.ensemble.max(1),
        vector_kernels: crate::model::vector_kernels().to_string(),
        roofline,
        planners,
    })
}

/// The report as a table.
pub fn format_table(r: &BenchReport) -> String {
    let mut out = format!(
        "mbmpc bench: {} thread(s), {} kernels, {} timed plans per planner after {} warm-up plans{}\n",
        r.threads,
        r.vector_kernels,
        r.plans,
        r.warmup,
        if r.ensemble > 1 {
            format!(", an ensemble of {} models", r.ensemble)
        } else {
            String::new()
        }
    );
    for roof in &r.roofline {
        let shape: Vec<String> = roof.layers.iter().map(|w| w.to_string()).collect();
        out += &format!(
            "roofline {:<9}: f32 products {} x {} rows: {:.1} GFLOP/s \
             (sgemm {:.1}, tiled kernel {:.1})\n",
            roof.task,
            shape.join("->"),
            roof.rows,
            roof.gflops,
            roof.sgemm_gflops,
            roof.tiled_gflops
        );
    }
    out += &format!(
        "{:<9} {:<15} {:<18} {:>9} {:>8} {:>9} {:>10} {:>8} {:>8} {:>8} {:>8} {:>9} {:>9}\n",
        "task",
        "planner",
        "setting",
        "median_ms",
        "p90_ms",
        "plans/s",
        "MFLOP/plan",
        "GFLOP/s",
        "roof_GF/s",
        "roofline",
        "of_sgemm",
        "thesis_ms",
        "vs_1thr"
    );
    for p in &r.planners {
        out += &format!(
            "{:<9} {:<15} {:<18} {:>9.3} {:>8.3} {:>9.0} {:>10.3} {:>8.1} {:>9.1} {:>7.0}% {:>7.0}% {:>9} {:>9}\n",
            p.task,
            p.planner,
            p.setting,
            p.median_ms,
            p.p90_ms,
            p.plans_per_second,
            p.flops_per_plan / 1e6,
            p.gflops,
            p.roofline_gflops,
            100.0 * p.roofline_fraction,
            100.0 * p.sgemm_fraction,
            p.thesis_ms.map_or("-".to_string(), |t| format!("{t:.1}")),
            p.speedup_vs_one_thread
                .map_or("-".to_string(), |x| format!("{x:.2}x"))
        );
    }
    out
}

/// `mbmpc bench`: runs and prints the table, or one JSON object with `json`.
pub fn main(opts: &BenchOptions, json: bool) -> anyhow::Result<()> {
    let mut opts = opts.clone();
    if opts.only.is_none() {
        opts.only = std::env::var("MBMPC_BENCH_ONLY").ok();
    }
    let report = run(&opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", format_table(&report));
    }
    Ok(())
}
