//! `mbmpc train`: fits the dynamics model to the aggregated data set (thesis 3.3),
//! writes the model file atomically and publishes `model_update_t`.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result};

use crate::config::{Config, Refit};
use crate::dataset;
use crate::model::train::{train_from, TrainConfig, TrainError, TrainReport};
use crate::model::{DynamicsModel, Transitions};
use crate::msg::model_update_t;
use crate::seeds::{episode_seed, stream_seed, Stream};

/// The training seed of the model for episode `episode` of an iteration (0: the
/// iteration's model; others only with `[experiment] refit = "episode"`).
pub fn train_seed(config: &Config, iteration: i32, episode: i32) -> u64 {
    stream_seed(
        episode_seed(config.experiment.seed, iteration, -1 - episode.max(0)),
        Stream::Train,
    )
}

/// The training seed of ensemble member `i` (member 0: the iteration's seed itself).
fn member_seed(seed: u64, i: usize) -> u64 {
    if i == 0 {
        seed
    } else {
        stream_seed(
            seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            Stream::Train,
        )
    }
}

/// Trains on `data` (windowed to the config's most recent iterations, or with
/// `[experiment] refit = "episode"` to as many iterations' worth of the most recent
/// episodes), writes `out`. `episode` is the episode of `iteration` the model is for
/// (its seed). With `init`, training starts from that model file's weights. Returns the
/// report and the file's sha256.
pub fn train_to_file(
    config: &Config,
    data: &Path,
    out: &Path,
    iteration: i32,
    episode: i32,
    init: Option<&Path>,
) -> Result<(TrainReport, String)> {
    let n = config.state_dim();
    let m = config.action_dim();
    let mut rows = dataset::read_rows(data, n, m)?;
    // train() keeps only the configured window of recent iterations; the per-episode
    // window is cut here instead.
    let mut train_cfg = config.model.clone();
    if let (Refit::Episode | Refit::Failure, Some(w)) =
        (config.experiment.refit, config.model.window_iterations)
    {
        rows = dataset::episode_window(&rows, w, config.experiment.episodes);
        train_cfg.window_iterations = None;
    }
    if config.model.substate_samples > 0 {
        let path = data.with_file_name("substates.csv");
        if path.is_file() {
            let subs = dataset::read_substates(&path, n)?;
            let extra = dataset::substate_rows(&rows, &subs);
            eprintln!(
                "train: {} rows from the states sampled inside the periods ({})",
                extra.len(),
                path.display()
            );
            rows.extend(extra);
        }
    }
    let (failed, added) = dataset::repeat_failed_episodes(
        &mut rows,
        config.model.failed_episode_copies,
        |last, n| !config.task.recorded_success(&last.x_next, n),
    );
    if added > 0 {
        eprintln!(
            "train: the {added} added rows are {failed} failed episodes' {} more times",
            config.model.failed_episode_copies - 1
        );
    }
    let t = dataset::to_transitions(&rows, n, m);
    if t.is_empty() {
        anyhow::bail!("{}: no usable transitions to train on", data.display());
    }
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let seed = train_seed(config, iteration, episode);
    let members = config.model.ensemble.max(1);
    let mut jobs = Vec::with_capacity(members);
    for i in 0..members {
        let init = match init.map(|p| crate::model::member_path(p, i)) {
            Some(p) if i == 0 || p.is_file() => Some(
                crate::model::file::load(&p)
                    .with_context(|| format!("loading the initial model {}", p.display()))?,
            ),
            _ => None,
        };
        let mut cfg = train_cfg.clone();
        if config.model.feature_members.is_some_and(|k| i >= k) {
            cfg.distance_features.clear();
        }
        jobs.push(Member {
            cfg,
            seed: member_seed(seed, i),
            init,
        });
    }
    // The members are independent (each its own seed, start and data order): they train
    // on as many threads as the machine has, with the same result as one after another.
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut trained = train_members(&t, &jobs, threads);
    let mut first = None;
    // Member 0 is the model file itself; the others are written first, so that when the
    // model file appears every member is in place.
    for i in (0..members).rev() {
        let (model, report) = trained[i]
            .take()
            .with_context(|| format!("training member {i}: its thread panicked"))?
            .with_context(|| format!("training on {}", data.display()))?;
        let meta = crate::model::ModelMeta::new(&report, iteration, jobs[i].seed, &config.model);
        let path = crate::model::member_path(out, i);
        crate::model::file::save(&path, &model, &meta)
            .with_context(|| format!("writing model {}", path.display()))?;
        if i == 0 {
            first = Some(report);
        }
    }
    let report = first.context("no model was trained")?;
    let hash = crate::model::file::file_sha256(out)
        .with_context(|| format!("hashing {}", out.display()))?;
    Ok((report, hash))
}

/// A trained member, or why it could not be.
type Trained = Result<(DynamicsModel, TrainReport), TrainError>;

/// One ensemble member's training job.
struct Member {
    cfg: TrainConfig,
    seed: u64,
    init: Option<DynamicsModel>,
}

/// Trains every member of `jobs` on `t`, on up to `threads` threads (members taken in
/// turn by whichever thread is free); the results in the order of `jobs`, `None` for a
/// member whose thread panicked. Each member's training is the same computation
/// whichever thread runs it.
fn train_members(t: &Transitions, jobs: &[Member], threads: usize) -> Vec<Option<Trained>> {
    let one = |j: &Member| train_from(t, &j.cfg, j.seed, j.init.as_ref());
    let threads = threads.clamp(1, jobs.len().max(1));
    let next = AtomicUsize::new(0);
    let mut results: Vec<Option<Trained>> = jobs.iter().map(|_| None).collect();
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| {
                    let mut done = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(job) = jobs.get(i) else { break };
                        done.push((i, one(job)));
                    }
                    done
                })
            })
            .collect();
        for h in handles {
            // A member whose thread panicked stays `None`.
            if let Ok(done) = h.join() {
                for (i, r) in done {
                    results[i] = Some(r);
                }
            }
        }
    });
    results
}

pub fn run(
    config: &Config,
    data: &Path,
    out: &Path,
    iteration: i32,
    episode: i32,
    init: Option<&Path>,
    publish: bool,
) -> Result<()> {
    let (report, hash) = train_to_file(config, data, out, iteration, episode, init)?;
    let abs = std::fs::canonicalize(out).unwrap_or_else(|_| out.to_path_buf());
    let which = if episode > 0 {
        format!("iteration {iteration} episode {episode}")
    } else {
        format!("iteration {iteration}")
    };
    eprintln!(
        "train: {which}: {} samples, train loss {:.3e}, validation loss {:.3e}, {:.1} s -> {}",
        report.samples,
        report.train_loss,
        report.val_loss.unwrap_or(f32::NAN),
        report.seconds,
        abs.display()
    );
    if publish {
        let lcm = crate::proc::open_lcm(config)?;
        let msg = model_update_t {
            utime: crate::proc::now_us(),
            iteration,
            model_path: abs.display().to_string(),
            content_hash: hash,
            samples: report.samples as i64,
            train_loss: report.train_loss as f64,
            val_loss: report.val_loss.map_or(f64::NAN, f64::from),
            status: model_update_t::STATUS_NEW,
            message: String::new(),
        };
        lcm.publish(&config.lcm.channels().model, &msg)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::DistanceFeature;

    /// A small nonlinear system: x' = x + 0.1 (sin x₁, u).
    fn data(rows: usize) -> Transitions {
        let mut t = Transitions::new(2, 1);
        for i in 0..rows {
            let a = (i as f32 * 0.37).sin();
            let b = (i as f32 * 0.11).cos();
            let u = (i as f32 * 0.73).sin();
            let x = [a, b];
            let xn = [a + 0.1 * b.sin(), b + 0.1 * u];
            t.push(&x, &[u], &xn, (i % 3) as i32).expect("row lengths");
        }
        t
    }

    #[test]
    fn members_train_alike_on_one_thread_or_several() {
        let t = data(600);
        let base = TrainConfig {
            epochs: 6,
            hidden: vec![8],
            ..TrainConfig::default()
        };
        let featured = TrainConfig {
            distance_features: vec![DistanceFeature {
                indices: vec![0, 1],
                target: vec![0.5, 0.0],
                radius: None,
            }],
            ..base.clone()
        };
        let first = train_from(&t, &base, 7, None).expect("trains").0;
        let jobs: Vec<Member> = (0..5)
            .map(|i| Member {
                cfg: if i < 2 {
                    featured.clone()
                } else {
                    base.clone()
                },
                seed: member_seed(7, i),
                init: (i == 4).then(|| first.clone()),
            })
            .collect();
        let strip = |r: Vec<Option<Trained>>| -> Vec<(DynamicsModel, usize, f32)> {
            r.into_iter()
                .map(|m| {
                    let (model, rep) = m.expect("no panic").expect("trains");
                    (model, rep.samples, rep.train_loss)
                })
                .collect()
        };
        let one = strip(train_members(&t, &jobs, 1));
        // The members differ from each other (seeds, features, a warm start) ...
        for i in 1..one.len() {
            assert_ne!(one[i].0, one[i - 1].0, "members {} and {i}", i - 1);
        }
        // ... and each is the same whichever thread trained it, in the jobs' order.
        for threads in [2, 3, 8] {
            assert_eq!(
                strip(train_members(&t, &jobs, threads)),
                one,
                "{threads} threads"
            );
        }
    }
}
