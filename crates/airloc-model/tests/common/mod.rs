//! Shared helpers of the parity tests: the fixture folder, the cases, the devices.
#![allow(dead_code)]

use std::path::PathBuf;

use airloc_model::Device;
use airloc_model::state::StateDict;

pub fn fixtures() -> PathBuf {
    airloc_testkit::parity()
}

pub fn fixture(name: &str) -> PathBuf {
    let p = fixtures().join(name);
    assert!(
        p.is_file(),
        "fixture {} is missing (set AIRLOC_PARITY_FIXTURES)",
        p.display()
    );
    p
}

pub fn cases(name: &str) -> StateDict {
    StateDict::load(fixture(name)).expect("cases load")
}

pub fn entry<'a>(s: &'a StateDict, key: &str) -> &'a airloc_model::state::Entry {
    s.tensors
        .get(key)
        .unwrap_or_else(|| panic!("cases have no `{key}`"))
}

#[allow(unused_imports)]
pub use airloc_model::parity::max_abs_diff;

/// The wgpu device, or `None` when this build or machine has none (see `wgpu_or_skip`).
pub fn wgpu() -> Option<Device> {
    airloc_testkit::wgpu_or_skip("wgpu parity")
}

/// The ndarray device in a build with `--features ndarray` (CI's second pass), else `None`.
pub fn ndarray() -> Option<Device> {
    airloc_model::ndarray_device()
}
