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

/// The fuzz sweeps' inputs: `good` with one bit flipped, `cases` times (or `$AIRLOC_FUZZ_CASES`
/// times), at positions from a fixed xorshift sequence seeded by `seed`; each with the byte it
/// changed. A sweep that would flip nothing fails the test that asked for it: an empty
/// `good`, and `$AIRLOC_FUZZ_CASES` set to 0 or to something not a count, are refused.
pub fn bit_flips(good: &[u8], cases: usize, seed: u64) -> impl Iterator<Item = (usize, Vec<u8>)> {
    let cases = match std::env::var("AIRLOC_FUZZ_CASES") {
        Ok(v) => match v.trim().parse::<usize>() {
            Ok(n) if n > 0 => n,
            _ => panic!("AIRLOC_FUZZ_CASES={v:?}: expected a count of bit flips above 0"),
        },
        Err(_) => cases,
    };
    assert!(
        cases > 0 && !good.is_empty(),
        "a bit-flip sweep that flips nothing"
    );
    let mut state = seed | 1;
    let good = good.to_vec();
    (0..cases).map(move |_| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let mut bytes = good.clone();
        let at = (state as usize) % bytes.len().max(1);
        if let Some(b) = bytes.get_mut(at) {
            *b ^= 1 << (state >> 61);
        }
        (at, bytes)
    })
}
