//! Errors of the data layer: each names the file, the field and what was expected.

use std::path::{Path, PathBuf};

/// What can go wrong reading or writing a dataset, a cache or a world.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// A pickle that the reader cannot follow.
    #[error("{path}: {source}")]
    Pickle {
        /// The file.
        path: PathBuf,
        /// Where in it, and what.
        #[source]
        source: crate::pickle::PickleError,
    },
    /// A field of a file holds the wrong thing.
    #[error("{path}: field `{field}`: {message}")]
    Field {
        /// The file.
        path: PathBuf,
        /// The field.
        field: String,
        /// What was expected, and what was found.
        message: String,
    },
    /// A file, or a folder, is not what it should be.
    #[error("{path}: {message}")]
    Invalid {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
}

impl DataError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub(crate) fn field(path: &Path, field: impl Into<String>, message: impl Into<String>) -> Self {
        DataError::Field {
            path: path.to_path_buf(),
            field: field.into(),
            message: message.into(),
        }
    }
    pub(crate) fn invalid(path: &Path, message: impl Into<String>) -> Self {
        DataError::Invalid {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

/// A result of the data layer.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

/// The index of the first NaN or infinity in `values`, if there is one: every reader checks what
/// it reads with this, so a bad number stops at the file it came from.
pub(crate) fn first_non_finite<T: Copy + Into<f64>>(values: &[T]) -> Option<usize> {
    values.iter().position(|&v| !v.into().is_finite())
}

/// `first_non_finite` for `f32`s at memory speed: blocks of 64 are tested without a branch
/// (all exponent bits set is NaN or infinity), and only a block that fails is searched.
pub fn first_non_finite_f32(values: &[f32]) -> Option<usize> {
    const EXPONENT: u32 = 0x7f80_0000;
    let bad = |b: &[f32]| {
        b.iter()
            .fold(false, |m, v| m | (v.to_bits() & EXPONENT == EXPONENT))
    };
    values
        .chunks(64)
        .enumerate()
        .find(|(_, b)| bad(b))
        .and_then(|(k, b)| b.iter().position(|v| !v.is_finite()).map(|i| 64 * k + i))
}

/// The error for a non-finite value at `index` of a field whose rows are `cols` wide.
pub(crate) fn non_finite(
    path: &Path,
    field: &str,
    index: usize,
    cols: usize,
    value: f64,
) -> DataError {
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

#[cfg(test)]
mod tests {
    use super::{first_non_finite, first_non_finite_f32};

    #[test]
    fn the_block_test_finds_the_first_non_finite_float_as_the_plain_search_does() {
        let bad = [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::from_bits(0x7fc0_1234),
        ];
        for len in [0, 1, 63, 64, 65, 200] {
            let mut v: Vec<f32> = (0..len).map(|i| (i as f32 - 50.0) * 1e30).collect();
            if len > 2 {
                v[1] = f32::MIN_POSITIVE / 4.0; // subnormal, finite
                v[2] = f32::MAX;
            }
            assert_eq!(first_non_finite_f32(&v), None, "len {len}");
            for at in [0, 1, 63, 64, 65, 130, 199]
                .into_iter()
                .filter(|&a| a < len)
            {
                for (k, &b) in bad.iter().enumerate() {
                    let mut w = v.clone();
                    w[at] = b;
                    if at + 7 < len {
                        w[at + 7] = bad[(k + 1) % bad.len()];
                    }
                    assert_eq!(first_non_finite_f32(&w), Some(at), "len {len}, at {at}");
                    assert_eq!(first_non_finite_f32(&w), first_non_finite(&w));
                }
            }
        }
    }
}
