//! The learned dynamics model (thesis 3.3): transition data, the MLP, input/output
//! normalisation, Adam training and the model file. Pure computation; the only I/O is the
//! model file.

pub mod adam;
pub mod data;
pub mod dynamics;
pub mod features;
pub mod file;
pub mod mlp;
pub mod train;

pub use data::{DataError, Transitions};
pub use dynamics::{Dynamics, DynamicsModel, Ensemble, MlpStep, Normalizer};
pub use features::DistanceFeature;
pub use file::{file_sha256, load, load_ensemble, load_with_meta, member_path, save, ModelMeta};
pub use mlp::{vector_kernels, Mlp, WeightInit, Workspace};
pub use train::{renormalize, train, train_from, TrainConfig, TrainError, TrainReport};

use thiserror::Error;

/// Errors of the model and its file.
#[derive(Debug, Error)]
pub enum ModelError {
    /// Reading or writing the file failed.
    #[error("model file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not valid model JSON.
    #[error("model file {path}: not a valid model file: {source}")]
    Json {
        /// The file.
        path: String,
        /// The parse error (with line and column).
        source: serde_json::Error,
    },
    /// The model is inconsistent or has non-finite values.
    #[error("invalid model: {0}")]
    Invalid(String),
    /// The model was trained for other dimensions than the task's.
    #[error(
        "model is for state/action dims {model_state}/{model_action} but the task has \
         {state}/{action}; retrain the model for this task"
    )]
    ShapeMismatch {
        /// The model's state dimension.
        model_state: usize,
        /// The model's action dimension.
        model_action: usize,
        /// The task's state dimension.
        state: usize,
        /// The task's action dimension.
        action: usize,
    },
    /// A batch's slices do not match n and the model's dimensions.
    #[error(
        "batch of {n}: xs/us/out have {xs}/{us}/{out} values for dims {state_dim}/{action_dim}"
    )]
    BatchShape {
        /// Rows.
        n: usize,
        /// Length of xs.
        xs: usize,
        /// Length of us.
        us: usize,
        /// Length of the output.
        out: usize,
        /// State dimension.
        state_dim: usize,
        /// Action dimension.
        action_dim: usize,
    },
}
