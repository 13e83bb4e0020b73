//! Errors of the data layer: each names the file, the field and what was expected.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Pickle {
        path: PathBuf,
        #[source]
        source: crate::pickle::PickleError,
    },
    #[error("{path}: field `{field}`: {message}")]
    Field {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

impl DataError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub fn field(path: &Path, field: impl Into<String>, message: impl Into<String>) -> Self {
        DataError::Field {
            path: path.to_path_buf(),
            field: field.into(),
            message: message.into(),
        }
    }
    pub fn invalid(path: &Path, message: impl Into<String>) -> Self {
        DataError::Invalid {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;

/// The index of the first NaN or infinity in `values`, if there is one: every reader checks what
/// it reads with this, so a bad number stops at the file it came from.
pub fn first_non_finite<T: Copy + Into<f64>>(values: &[T]) -> Option<usize> {
    values.iter().position(|&v| !v.into().is_finite())
}

/// The error for a non-finite value at `index` of a field whose rows are `cols` wide.
pub fn non_finite(path: &Path, field: &str, index: usize, cols: usize, value: f64) -> DataError {
    DataError::field(
        path,
        field,
        format!(
            "value {value} at index {index} (row {}, column {}) is not finite",
            index / cols.max(1),
            index % cols.max(1)
        ),
    )
}
