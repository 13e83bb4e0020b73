//! Errors of training: each names the file, the epoch or the setting at fault.

use airloc_data::DataError;
use airloc_infer::InferError;
use airloc_model::ModelError;

/// What can stop a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A model could not be built, read or written.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The dataset could not be read.
    #[error(transparent)]
    Data(#[from] DataError),
    /// The inference layer failed (validation's encoding and scoring).
    #[error(transparent)]
    Infer(#[from] InferError),
    /// A configuration file or flag that does not make sense.
    #[error("{0}")]
    Config(String),
    /// A checkpoint that cannot be resumed from.
    #[error("{0}")]
    Resume(String),
    /// The loss became NaN or infinite.
    #[error(
        "non-finite loss {loss} at epoch {epoch}, batch {batch}: training stopped; the last good checkpoint is kept"
    )]
    NonFinite {
        /// The epoch (from 1).
        epoch: usize,
        /// The batch within it (from 0).
        batch: usize,
        /// The loss it gave.
        loss: f32,
    },
}

/// A result of training.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;
