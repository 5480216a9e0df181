//! `mbmpc play`: the learned skill, used. Episodes of MPC over a run's model, without
//! exploration and without learning: the same processes as `mbmpc run` (the plant,
//! the logger, the controller) in a directory of their own, the controller handed the
//! run's newest model (or another) instead of a trainer's, and a summary of how the
//! episodes went. On a robot (`plant.external`) this is how the skill is performed once
//! it is learned; in simulation it measures the final controller as it is, without the
//! learning episodes' random actions.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::config::{self, PolicyKind};
use crate::run::{self, RunOptions};

/// What `mbmpc play` does.
pub struct PlayOptions {
    /// The run directory whose config.toml (and by default whose newest model) is used.
    pub run: PathBuf,
    /// The model file; default the newest `models/model-*.json` of the run.
    pub model: Option<PathBuf>,
    /// Episodes to play.
    pub episodes: usize,
    /// Keep the run's epsilon-greedy exploration (default: none, every step the planner's).
    pub explore: bool,
    /// Where the episodes go (`out`; default `<run>/play-<UTC time>`), `--set`s applied to
    /// the run's config, quiet/verbose, recording.
    pub run_opts: RunOptions,
}

/// What the episodes gave; also written to `DIR/play.toml`.
#[derive(Debug, Clone, Serialize)]
pub struct PlaySummary {
    pub dir: PathBuf,
    pub model: PathBuf,
    pub model_sha256: String,
    /// The iteration number the episodes ran under (the run's last model's + 1), which
    /// seeds their initial states.
    pub iteration: i32,
    pub episodes: usize,
    pub successes: usize,
    pub epsilon: f64,
    /// Means over the episodes of thesis eqs. 4.8/4.11 and 4.9/4.12.
    pub state_cost_mean: f64,
    pub input_cost_mean: f64,
    /// Per MPC step.
    pub compute_ms_mean: f64,
    pub compute_ms_max: f64,
    pub faults: i64,
    pub seconds: f64,
}

/// The newest model of a run: the highest (iteration, episode) among
/// `models/model-<it>.json` and `models/model-<it>-e<e>.json` (members `.m<i>` aside).
pub fn newest_model(run: &Path) -> Result<(PathBuf, i32)> {
    let dir = run.join("models");
    let entries = std::fs::read_dir(&dir)
        .with_context(|| format!("{}: no models/ folder: not a run directory?", run.display()))?;
    let mut best: Option<((i32, i32), PathBuf)> = None;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some((it, ep, false)) = run::model_file_key(&name) else {
            continue;
        };
        let key = (it, ep);
        if best.as_ref().is_none_or(|(k, _)| key > *k) {
            best = Some((key, e.path()));
        }
    }
    match best {
        Some(((it, _), path)) => Ok((path, it)),
        None => bail!(
            "{}: no model yet (models/ is empty: the run has not trained one)",
            run.display()
        ),
    }
}

/// Plays the episodes; see the module docs.
pub fn play(opts: &PlayOptions) -> Result<PlaySummary> {
    if opts.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let run = std::fs::canonicalize(&opts.run)
        .with_context(|| format!("{}: no such run directory", opts.run.display()))?;
    let cfg_path = run.join("config.toml");
    if !cfg_path.exists() {
        bail!("{}: no config.toml: not a run directory", run.display());
    }
    let mut cfg = config::load(&cfg_path, &opts.run_opts.sets)?.config;
    let (model, last) = match &opts.model {
        Some(m) => {
            let path = std::fs::canonicalize(m)
                .with_context(|| format!("model {}: no such file", m.display()))?;
            let it = path
                .file_name()
                .and_then(|n| run::model_file_key(&n.to_string_lossy()))
                .map_or(cfg.experiment.iterations as i32, |(it, ..)| it);
            (path, it)
        }
        None => newest_model(&run)?,
    };
    run::default_url(&mut cfg);
    // The play's own experiment: no initial data, one "iteration" of the episodes.
    cfg.initial.episodes = 0;
    cfg.experiment.iterations = 1;
    cfg.experiment.episodes = opts.episodes;
    if !opts.explore {
        cfg.experiment.epsilon = 0.0;
        cfg.experiment.stall = None;
    }
    cfg.validate()
        .map_err(|(k, w)| anyhow::anyhow!("config {}: key `{k}`: {w}", cfg_path.display()))?;
    let dir = opts
        .run_opts
        .out
        .clone()
        .unwrap_or_else(|| run.join(format!("play-{}", run::utc_stamp())));
    if dir.join("episodes.csv").exists() {
        bail!(
            "{} already holds played episodes: choose another --out",
            dir.display()
        );
    }
    run::check_channels_free(&cfg)?;
    std::fs::create_dir_all(dir.join("logs"))?;
    let dir = std::fs::canonicalize(&dir)?;
    config::write_resolved(&cfg, &dir.join("config.toml"))?;
    run::record_host(&dir);
    let iteration = last + 1;
    let started = Instant::now();
    let progress = run::Progress::new(&cfg, &opts.run_opts, &run::ResumePoint::FRESH);
    let steps = cfg.task.steps;
    let reports = run::with_session(&cfg, &dir, &opts.run_opts, progress, |s| {
        s.ready()?;
        s.use_model(&model, last)?;
        s.compute_us.clear();
        let mut reports = Vec::new();
        for e in 0..opts.episodes {
            s.progress.episode_start(1, e, steps);
            let r = s.episode(iteration, e as i32, PolicyKind::Mpc, steps)?;
            s.progress.episode_end(&r, steps);
            reports.push(r);
        }
        let us = std::mem::take(&mut s.compute_us);
        Ok((reports, us))
    })?;
    let (reports, us) = reports;
    let n = reports.len() as f64;
    let mean =
        |f: &dyn Fn(&crate::msg::episode_report_t) -> f64| reports.iter().map(f).sum::<f64>() / n;
    let (us_mean, _) = run::mean_std(&us);
    let summary = PlaySummary {
        dir: dir.clone(),
        model_sha256: crate::model::file_sha256(&model)?,
        model,
        iteration,
        episodes: reports.len(),
        successes: reports.iter().filter(|r| r.success).count(),
        epsilon: cfg.experiment.epsilon,
        state_cost_mean: mean(&|r| r.state_cost),
        input_cost_mean: mean(&|r| r.input_cost),
        compute_ms_mean: us_mean / 1000.0,
        compute_ms_max: us.iter().copied().max().unwrap_or(0) as f64 / 1000.0,
        faults: reports.iter().map(|r| i64::from(r.faults)).sum(),
        seconds: started.elapsed().as_secs_f64(),
    };
    let text = toml::to_string_pretty(&summary).unwrap_or_default();
    crate::fsutil::write_atomic(
        &dir.join("play.toml"),
        format!("# mbmpc play: what the episodes gave\n{text}").as_bytes(),
    )?;
    Ok(summary)
}
