//! The fixture folders that the tests, the benches and `airloc parity` read: the repository's
//! byte-identical copy of the release's outputs under `tests/fixtures/` (see its README), unless
//! an environment variable names another copy (fixtures regenerated with another seed, say).

use std::path::PathBuf;

/// The workspace's `tests/fixtures/<name>`.
fn in_repository(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name)
}

fn from_env_or(var: &str, name: &str) -> PathBuf {
    std::env::var_os(var)
        .map(PathBuf::from)
        .unwrap_or_else(|| in_repository(name))
}

/// Checkpoints, inputs and outputs written by torch with the release's modules:
/// `$AIRLOC_PARITY_FIXTURES`, else `tests/fixtures/parity`.
pub fn parity() -> PathBuf {
    from_env_or("AIRLOC_PARITY_FIXTURES", "parity")
}

/// A small dataset in the release's layout: `$AIRLOC_RELOC_FIXTURE`, else
/// `tests/fixtures/reloc110-mini`.
pub fn reloc_mini() -> PathBuf {
    from_env_or("AIRLOC_RELOC_FIXTURE", "reloc110-mini")
}
