//! Writing a file so that a failure leaves what was there: every file the project writes goes
//! through here. A temporary sibling with a unique name (tempfile's, so two threads or two
//! processes writing one path never share it), its bytes synced, then renamed over the path,
//! then the folder synced: a crash at any point leaves the old file or the new one.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

pub use tempfile::{NamedTempFile, TempPath};

use crate::{DataError, Result};

/// The path that failed and why (for crates with errors of their own).
pub(crate) type Failure = (PathBuf, std::io::Error);

/// A new temporary file beside `path`, named `.<name>.<what>XXXXXX<suffix>` (`what` may be
/// empty), removed when dropped unless [`persist`]ed. The folder is created.
pub fn temp_beside(
    path: &Path,
    what: &str,
    suffix: &str,
) -> std::result::Result<NamedTempFile, Failure> {
    let dir = match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(d) => {
            fs::create_dir_all(d).map_err(|e| (d.to_path_buf(), e))?;
            d
        }
        None => Path::new("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let what = if what.is_empty() {
        String::new()
    } else {
        format!("{what}.")
    };
    let prefix = format!(".{name}.{what}");
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(suffix);
    // As `File::create` makes a file: read-write for all, less the umask (tempfile's own
    // default, owner-only, would outlive the rename).
    #[cfg(unix)]
    builder.permissions(std::os::unix::fs::PermissionsExt::from_mode(0o666));
    builder
        .tempfile_in(dir)
        .map_err(|e| (dir.join(format!(".{name}.{what}*{suffix}")), e))
}

/// Sync the temporary file's bytes, rename it onto `path`, sync the folder. On error the
/// temporary file is removed and `path` is as it was.
pub fn persist(tmp: TempPath, path: &Path) -> std::result::Result<(), Failure> {
    fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .map_err(|e| (tmp.to_path_buf(), e))?;
    tmp.persist(path)
        .map_err(|e| (path.to_path_buf(), e.error))?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        // The directory entry too (a no-op where directories cannot be opened).
        if let Ok(d) = fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Write `bytes` to `path` through a temporary sibling and a rename.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> std::result::Result<(), Failure> {
    let mut tmp = temp_beside(path, "", ".tmp")?;
    tmp.write_all(bytes)
        .map_err(|e| (tmp.path().to_path_buf(), e))?;
    persist(tmp.into_temp_path(), path)
}

/// [`write_file_atomic`] with this crate's error.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_file_atomic(path, bytes).map_err(|(p, e)| DataError::io(&p, e))
}

/// Is `file_name` a temporary sibling of `target` that [`write_file_atomic`] left when killed
/// before its rename (`.<name>.XXXXXX.tmp`)?
pub fn is_left_temporary(target: &Path, file_name: &str) -> bool {
    let Some(name) = target.file_name() else {
        return false;
    };
    file_name
        .strip_prefix(&format!(".{}.", name.to_string_lossy()))
        .and_then(|r| r.strip_suffix(".tmp"))
        .is_some_and(|r| !r.is_empty() && r.bytes().all(|b| b.is_ascii_alphanumeric()))
}
