//! Shared helpers: the fixture folders, f64-exact reading of the cases, devices.
#![allow(dead_code)]

use std::path::PathBuf;

use airloc_data::scene::SceneData;
use airloc_model::Device;

pub fn parity_dir() -> PathBuf {
    airloc_testkit::parity()
}

pub fn reloc_dir() -> PathBuf {
    airloc_testkit::reloc_mini()
}

/// Every scene of the fixture, as the library lists them.
pub fn scenes() -> Vec<SceneData> {
    let names = airloc_data::reloc::scenes(&reloc_dir()).expect("the fixture's scenes");
    assert!(
        names.len() >= 2,
        "the pooled protocol needs two scenes or more"
    );
    names
        .iter()
        .map(|(_, s)| SceneData::read_release(&reloc_dir(), s).expect("reloc110-mini reads"))
        .collect()
}

/// A tensor of a safetensors file as f64 (whatever its dtype), with its shape.
pub fn read_f64(file: &str, key: &str) -> (Vec<f64>, Vec<usize>) {
    let path = parity_dir().join(file);
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let v = st
        .tensor(key)
        .unwrap_or_else(|_| panic!("{file} has no `{key}`"));
    let b = v.data();
    let data = match v.dtype() {
        safetensors::Dtype::F32 => b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        safetensors::Dtype::F64 => b
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        safetensors::Dtype::I64 => b
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        other => panic!("{key}: dtype {other:?}"),
    };
    (data, v.shape().to_vec())
}

pub fn read_f32(file: &str, key: &str) -> (Vec<f32>, Vec<usize>) {
    let (d, s) = read_f64(file, key);
    (d.into_iter().map(|v| v as f32).collect(), s)
}

/// The wgpu device, or `None` when this build or machine has none (see `wgpu_or_skip`).
pub fn wgpu() -> Option<Device> {
    airloc_testkit::wgpu_or_skip("the wgpu comparison")
}

/// The ndarray device in a build with `--features ndarray` (CI's second pass), else `None`.
pub fn ndarray() -> Option<Device> {
    airloc_model::ndarray_device()
}

/// The parity weights (NetVLAD, geometry, GCN) on flex.
pub fn encoders() -> airloc_infer::Encoders {
    let p = parity_dir();
    airloc_infer::Encoders::load(
        Device::flex(),
        &p.join("netvlad.pth"),
        Some(&p.join("geometry_dataparallel.pth")),
        Some(&p.join("gcn_small.pth")),
    )
    .unwrap()
}

/// The fixture's last scene.
pub fn one_scene() -> SceneData {
    scenes().pop().unwrap()
}
