#![warn(missing_docs)]
//! AirLoc's networks (Aryan et al., 2023) in burn, with the release's checkpoints.
//!
//! - [`netvlad`]: the appearance object encoder (NetVLAD over SuperPoint descriptors);
//! - [`geometry`]: the geometry module, a graph attention network over object differences;
//! - [`host`]: the host engines on the CPU devices: matrix products over `gemm`, SuperPoint's
//!   convolutions and network, the geometry module forward and backward by hand;
//! - [`engine`]: which implementation runs on a device ([`Engine`]), and the page that names
//!   every form of the geometry module and the test that holds each;
//! - [`gcn`]: the GCN object-encoder baseline;
//! - [`nn`]: small building blocks, each matching one torch function;
//! - [`error`]: [`ModelError`], naming the file and what was wrong;
//! - [`loss`]: the room-matching loss;
//! - [`superpoint`]: the SuperPoint keypoint front end (detector and descriptor heads);
//! - [`state`]: reading `.pth`, safetensors and burnpack checkpoints, and writing the last two;
//! - [`checkpoint`]: the [`Checkpoint`] trait every model saves and loads through, and the
//!   metadata our checkpoints carry (kind, configuration);
//! - `parity` and `workload` (feature `bench`): the checks against the release's outputs
//!   and the benchmark workloads, for the tests, `cargo bench`, `airloc parity` and `airloc bench`.
//!
//! Every module takes a [`burn::tensor::Device`]; nothing assumes a backend.

pub mod checkpoint;
pub mod engine;
pub mod error;
pub mod gcn;
pub mod geometry;
pub mod host;
pub mod loss;
pub mod netvlad;
pub mod nn;
#[cfg(any(test, feature = "bench"))]
pub mod parity;
pub mod state;
pub mod superpoint;
#[cfg(any(test, feature = "bench"))]
pub mod workload;

pub use checkpoint::Checkpoint;
pub use engine::Engine;
pub use error::{ModelError, Result};
pub use gcn::{BatchStatistics, Gcn, GcnConfig, Positions};
pub use geometry::{Geometry, GeometryConfig};
pub use netvlad::{NetVlad, NetVladConfig};
pub use state::StateDict;
pub use superpoint::{ExtractOptions, SuperPoint, SuperPointConfig};

pub use burn::tensor::Device;

/// Whether this build has the wgpu backend (cargo feature `wgpu`).
pub const WGPU_BUILT: bool = cfg!(feature = "wgpu");

/// The ndarray device when this build has the backend (cargo feature `ndarray`), else `None`.
pub fn ndarray_device() -> Option<Device> {
    #[cfg(feature = "ndarray")]
    #[allow(deprecated)]
    return Some(Device::ndarray());
    #[cfg(not(feature = "ndarray"))]
    None
}

/// The wgpu device when this build has the backend (cargo feature `wgpu`), else `None`. Opening
/// it asks nothing of the adapter: see [`wgpu_if_available`].
pub fn wgpu_device() -> Option<Device> {
    #[cfg(feature = "wgpu")]
    return Some(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice));
    #[cfg(not(feature = "wgpu"))]
    None
}

/// A device as tables and JSON name it: `flex (CPU)`, `ndarray (CPU)`, `wgpu (default adapter)`; burn's
/// own name for any other.
pub fn device_name(device: &Device) -> String {
    if *device == Device::flex() {
        "flex (CPU)".into()
    } else if Some(device) == ndarray_device().as_ref() {
        "ndarray (CPU)".into()
    } else if Some(device) == wgpu_device().as_ref() {
        "wgpu (default adapter)".into()
    } else {
        format!("{device:?}")
    }
}

/// The wgpu device if this build has wgpu and an adapter answers a one-sum probe, else `None`
/// (wgpu panics when no adapter exists; the probe catches that).
pub fn wgpu_if_available() -> Option<Device> {
    std::panic::catch_unwind(|| {
        let d = wgpu_device()?;
        let t = burn::tensor::Tensor::<1>::from_floats([1.0, 2.0], &d);
        let v: f32 = t.sum().into_scalar();
        (v == 3.0).then_some(d)
    })
    .ok()
    .flatten()
}
