//! Helpers the binary's tests share.
#![allow(dead_code)]

use std::path::Path;
use std::process::{Command, Output};

/// Run the `airloc` binary built for these tests.
pub fn airloc(args: &[&str]) -> Output {
    airloc_in(Path::new("."), args)
}

/// [`airloc`] run in `dir`, where relative paths start.
pub fn airloc_in(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_airloc"))
        .current_dir(dir)
        .args(args)
        // The log lines tests read are the default filter's.
        .env_remove("RUST_LOG")
        .output()
        .expect("the binary runs")
}

/// A configuration of the repository's `configs/`.
pub fn config(name: &str) -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(name)
}

/// Its stdout and stderr, for messages and assertions.
pub fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The scenes of a dataset in the release's layout, as the library lists them.
pub fn scenes_of(root: &Path) -> Vec<String> {
    let scenes = airloc_data::reloc::scenes(root).unwrap_or_else(|e| panic!("{e}"));
    scenes.into_iter().map(|(_, s)| s).collect()
}

/// A recursive copy of a fixture folder (to break one file of it).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// A run that failed as a user's mistake must: exit status `code` (1 for bad input, 2 for a
/// usage error; a panic exits 101) and no panic message. Returns its text.
pub fn failed(o: &Output, code: i32) -> String {
    let t = text(o);
    assert_eq!(o.status.code(), Some(code), "exit status, with: {t}");
    assert!(!t.contains("panicked"), "a panic: {t}");
    t
}
