//! Writing a file so that a failure leaves what was there: every file the project writes goes
//! through here.

use std::fs;
use std::path::{Path, PathBuf};

use crate::{DataError, Result};

/// Write `bytes` to `path` through a sibling temporary file and a rename; on error, the path
/// that failed and why (for crates with errors of their own).
pub fn write_file_atomic(
    path: &Path,
    bytes: &[u8],
) -> std::result::Result<(), (PathBuf, std::io::Error)> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        fs::create_dir_all(dir).map_err(|e| (dir.to_path_buf(), e))?;
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    fs::write(&tmp, bytes).map_err(|e| (tmp.clone(), e))?;
    fs::rename(&tmp, path).map_err(|e| {
        let _ = fs::remove_file(&tmp);
        (path.to_path_buf(), e)
    })
}

/// [`write_file_atomic`] with this crate's error.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_file_atomic(path, bytes).map_err(|(p, e)| DataError::io(&p, e))
}
