//! Errors of checkpoint reading and model building; each names the file and what was wrong.

use std::path::{Path, PathBuf};

/// What can go wrong reading, building or writing a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// A file is not what it should be (not a checkpoint, another module's, a bad header).
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// A checkpoint lacks a tensor the module needs.
    #[error("{path}: missing key `{key}`")]
    MissingKey {
        /// The checkpoint.
        path: PathBuf,
        /// The tensor's key, as the release names it.
        key: String,
    },
    /// A checkpoint's tensor has another shape than the configuration asks for.
    #[error(
        "{path}: key `{key}` has shape {found:?}, expected {expected:?} for this configuration"
    )]
    Shape {
        /// The checkpoint.
        path: PathBuf,
        /// The tensor's key.
        key: String,
        /// The shape the configuration asks for.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// An input tensor or value the networks cannot take.
    #[error("invalid input: {0}")]
    Input(String),
    /// An object's geometric features could not be computed.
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
