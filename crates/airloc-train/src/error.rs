//! Errors of training: each names the file, the epoch or the setting at fault.

use airloc_data::DataError;
use airloc_infer::InferError;
use airloc_model::ModelError;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Data(#[from] DataError),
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
        epoch: usize,
        batch: usize,
        loss: f32,
    },
}

pub type Result<T, E = TrainError> = std::result::Result<T, E>;
