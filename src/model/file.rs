//! The self-describing model file: JSON with the architecture, the normalisation, the
//! weights and the training metadata, written atomically (temp file in the same folder,
//! fsync, rename, fsync of the folder) so that a controller never reads half a model.

use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::dynamics::{DynamicsModel, Normalizer};
use super::features::DistanceFeature;
use super::mlp::{Layer, Mlp};
use super::train::{TrainConfig, TrainReport};
use super::ModelError;

/// The `format` field of every model file.
pub const FORMAT: &str = "mbmpc-dynamics-model";
/// The `version` this code writes and reads.
pub const VERSION: u32 = 1;

/// Training metadata stored with the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMeta {
    /// Rows trained on (training plus validation).
    pub samples: usize,
    /// Eq. 3.7 on the training split.
    pub train_loss: f32,
    /// Eq. 3.7 on the validation split, if there was one.
    pub val_loss: Option<f32>,
    /// Epochs run.
    pub epochs: usize,
    /// Training wall-clock time, seconds.
    pub seconds: f64,
    /// The RL iteration this model was trained for (-1: on the initial data only).
    pub iteration: i32,
    /// The training seed.
    pub seed: u64,
    /// The training configuration.
    pub config: TrainConfig,
    /// When the file was made, µs since the Unix epoch.
    pub created_utime: i64,
}

impl ModelMeta {
    /// Metadata from a training report, stamped with the current time.
    pub fn new(report: &TrainReport, iteration: i32, seed: u64, config: &TrainConfig) -> ModelMeta {
        let created_utime = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| i64::try_from(d.as_micros()).unwrap_or(i64::MAX));
        ModelMeta {
            samples: report.samples,
            train_loss: report.train_loss,
            val_loss: report.val_loss,
            epochs: report.epochs,
            seconds: report.seconds,
            iteration,
            seed,
            config: config.clone(),
            created_utime,
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LayerFile {
    inputs: usize,
    outputs: usize,
    /// `inputs × outputs`, row-major.
    weights: Vec<f32>,
    bias: Vec<f32>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct NormFile {
    mean: Vec<f32>,
    std: Vec<f32>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFile {
    format: String,
    version: u32,
    state_dim: usize,
    action_dim: usize,
    /// Documentation for readers of the file: x' = x + (net(([x,u] − in.mean)/in.std) ·
    /// out.std + out.mean), ReLU after every layer but the last.
    equation: String,
    hidden: Vec<usize>,
    activation: String,
    /// Derived inputs φ(x) after the state in the network's input, `[x, φ(x), u]`
    /// (absent when there are none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    distance_features: Vec<DistanceFeature>,
    input_norm: NormFile,
    output_norm: NormFile,
    layers: Vec<LayerFile>,
    meta: ModelMeta,
}

const EQUATION: &str =
    "x_next = x + net((concat(x,u) - input_norm.mean) / input_norm.std) * output_norm.std + output_norm.mean";

/// Writes `model` and `meta` to `path` atomically. Refuses an inconsistent or non-finite
/// model.
pub fn save(path: &Path, model: &DynamicsModel, meta: &ModelMeta) -> Result<(), ModelError> {
    model.check_consistent()?;
    let file = ModelFile {
        format: FORMAT.to_string(),
        version: VERSION,
        state_dim: model.state_dim(),
        action_dim: model.action_dim(),
        equation: EQUATION.to_string(),
        hidden: model.hidden(),
        activation: "relu".to_string(),
        distance_features: model.features.clone(),
        input_norm: NormFile {
            mean: model.input_norm.mean.clone(),
            std: model.input_norm.std.clone(),
        },
        output_norm: NormFile {
            mean: model.output_norm.mean.clone(),
            std: model.output_norm.std.clone(),
        },
        layers: model
            .mlp
            .layers
            .iter()
            .map(|l| LayerFile {
                inputs: l.inputs,
                outputs: l.outputs,
                weights: l.weights.clone(),
                bias: l.bias.clone(),
            })
            .collect(),
        meta: meta.clone(),
    };
    let bytes = serde_json::to_vec_pretty(&file).map_err(|e| ModelError::Json {
        path: path.display().to_string(),
        source: e,
    })?;
    write_atomic(path, &bytes)
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    let io = |e: std::io::Error| ModelError::Io {
        path: path.display().to_string(),
        source: e,
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".to_string());
    let tmp = dir.join(format!(".{name}.tmp.{}", std::process::id()));
    let result = (|| {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        fs::rename(&tmp, path)?;
        File::open(&dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result.map_err(io)
}

/// The file of ensemble member `i` of the model in `path`: `path` itself for member 0,
/// `<stem>.m<i>.json` beside it for the others (`models/model-007.m2.json`).
pub fn member_path(path: &Path, i: usize) -> std::path::PathBuf {
    if i == 0 {
        return path.to_path_buf();
    }
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!("{stem}.m{i}.json"))
}

/// Loads the `members` files of an ensemble model ([`member_path`]); the error names the
/// file that failed.
pub fn load_ensemble(path: &Path, members: usize) -> Result<crate::model::Ensemble, ModelError> {
    let models = (0..members.max(1))
        .map(|i| load(&member_path(path, i)))
        .collect::<Result<Vec<_>, _>>()?;
    crate::model::Ensemble::new(models)
}

/// Reads a model file and checks it (format, version, shapes, finite values).
pub fn load(path: &Path) -> Result<DynamicsModel, ModelError> {
    load_with_meta(path).map(|(m, _)| m)
}

/// Like [`load`], also returning the training metadata.
pub fn load_with_meta(path: &Path) -> Result<(DynamicsModel, ModelMeta), ModelError> {
    let p = path.display().to_string();
    let mut text = String::new();
    File::open(path)
        .and_then(|mut f| f.read_to_string(&mut text))
        .map_err(|e| ModelError::Io {
            path: p.clone(),
            source: e,
        })?;
    let file: ModelFile = serde_json::from_str(&text).map_err(|e| ModelError::Json {
        path: p.clone(),
        source: e,
    })?;
    let invalid = |msg: String| ModelError::Invalid(format!("{p}: {msg}"));
    if file.format != FORMAT || file.version != VERSION {
        return Err(invalid(format!(
            "format {:?} version {} (this build reads {FORMAT:?} version {VERSION})",
            file.format, file.version
        )));
    }
    let mlp = Mlp {
        layers: file
            .layers
            .into_iter()
            .map(|l| Layer {
                inputs: l.inputs,
                outputs: l.outputs,
                weights: l.weights,
                bias: l.bias,
            })
            .collect(),
    };
    let model = DynamicsModel::with_features(
        file.state_dim,
        file.action_dim,
        file.distance_features,
        Normalizer {
            mean: file.input_norm.mean,
            std: file.input_norm.std,
        },
        Normalizer {
            mean: file.output_norm.mean,
            std: file.output_norm.std,
        },
        mlp,
    )
    .map_err(|e| invalid(e.to_string()))?;
    if model.hidden() != file.hidden {
        return Err(invalid(format!(
            "hidden {:?} does not match the layers {:?}",
            file.hidden,
            model.hidden()
        )));
    }
    if file.activation != "relu" {
        return Err(invalid(format!(
            "activation {:?} (only relu)",
            file.activation
        )));
    }
    Ok((model, file.meta))
}

/// SHA-256 of the file's bytes, lowercase hex: the content hash in MODEL messages.
pub fn file_sha256(path: &Path) -> Result<String, ModelError> {
    let bytes = fs::read(path).map_err(|e| ModelError::Io {
        path: path.display().to_string(),
        source: e,
    })?;
    let digest = Sha256::digest(&bytes);
    Ok(digest.iter().map(|b| format!("{b:02x}")).collect())
}
