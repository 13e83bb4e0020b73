//! Errors of checkpoint reading and model building; each names the file and what was wrong.

use std::path::{Path, PathBuf};

/// What can go wrong reading, building or writing a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("{path}: missing key `{key}`")]
    MissingKey { path: PathBuf, key: String },
    #[error(
        "{path}: key `{key}` has shape {found:?}, expected {expected:?} for this configuration"
    )]
    Shape {
        path: PathBuf,
        key: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("invalid input: {0}")]
    Input(String),
    #[error(transparent)]
    Features(#[from] airloc_data::FeatureError),
}

impl ModelError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        ModelError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// This crate's result.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;
