//! `mbmpc train`: fits the dynamics model to the aggregated data set (thesis 3.3),
//! writes the model file atomically and publishes `model_update_t`.

use std::path::Path;

use anyhow::{Context, Result};

use crate::config::Config;
use crate::dataset;
use crate::model::train::{train_from, TrainReport};
use crate::msg::model_update_t;
use crate::seeds::{episode_seed, stream_seed, Stream};

/// The training seed of an iteration.
pub fn train_seed(config: &Config, iteration: i32) -> u64 {
    stream_seed(
        episode_seed(config.experiment.seed, iteration, -1),
        Stream::Train,
    )
}

/// Trains on `data` (windowed to the config's most recent iterations), writes `out`.
/// With `init`, training starts from that model file's weights. Returns the report and
/// the file's sha256.
pub fn train_to_file(
    config: &Config,
    data: &Path,
    out: &Path,
    iteration: i32,
    init: Option<&Path>,
) -> Result<(TrainReport, String)> {
    let n = config.state_dim();
    let m = config.action_dim();
    let rows = dataset::read_rows(data, n, m)?;
    // train() keeps only the configured window of recent iterations.
    let t = dataset::to_transitions(&rows, n, m);
    if t.is_empty() {
        anyhow::bail!("{}: no usable transitions to train on", data.display());
    }
    let init = match init {
        Some(p) => Some(
            crate::model::file::load(p)
                .with_context(|| format!("loading the initial model {}", p.display()))?,
        ),
        None => None,
    };
    let (model, report) = train_from(
        &t,
        &config.model,
        train_seed(config, iteration),
        init.as_ref(),
    )
    .with_context(|| format!("training on {}", data.display()))?;
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let meta = crate::model::ModelMeta::new(
        &report,
        iteration,
        train_seed(config, iteration),
        &config.model,
    );
    crate::model::file::save(out, &model, &meta)
        .with_context(|| format!("writing model {}", out.display()))?;
    let hash = crate::model::file::file_sha256(out)
        .with_context(|| format!("hashing {}", out.display()))?;
    Ok((report, hash))
}

pub fn run(
    config: &Config,
    data: &Path,
    out: &Path,
    iteration: i32,
    init: Option<&Path>,
    publish: bool,
) -> Result<()> {
    let (report, hash) = train_to_file(config, data, out, iteration, init)?;
    let abs = std::fs::canonicalize(out).unwrap_or_else(|_| out.to_path_buf());
    eprintln!(
        "train: iteration {iteration}: {} samples, train loss {:.3e}, validation loss {:.3e}, {:.1} s -> {}",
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
