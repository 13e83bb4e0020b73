//! Errors of relocalization: each names the file or input and what was expected.

use std::path::PathBuf;

use airloc_data::DataError;
use airloc_model::ModelError;

/// What can go wrong encoding, matching or evaluating.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    /// A model could not be read or run.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The dataset could not be read.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A database file that is not one, or does not fit the weights or the request.
    #[error("{path}: {message}")]
    Database {
        /// The database file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A request that cannot be answered (unknown scene, K too large, a method without weights).
    #[error("{0}")]
    Input(String),
}

impl InferError {
    /// A [`InferError::Database`] of `path`.
    pub fn database(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        InferError::Database {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// A result of inference.
pub type Result<T, E = InferError> = std::result::Result<T, E>;
