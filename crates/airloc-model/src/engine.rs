//! Which implementation runs a network on a device: burn's modules, or the host engines
//! (SuperPoint's convolutions in [`crate::host::superpoint::HostSuperPoint`], the geometry module's
//! training step in [`crate::host::geometry`]). Both pass the same parity tests.

use burn::tensor::Device;
use serde::{Deserialize, Serialize};

/// burn's modules or a host engine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Engine {
    /// burn's modules on the device (and its autodiff for training).
    Burn,
    /// Host buffers and `gemm`, forward and backward by hand; on the CPU backends.
    Host,
}

impl Engine {
    /// Host on the CPU backends (flex, ndarray), burn's modules elsewhere.
    pub fn for_device(device: &Device) -> Engine {
        let cpu = *device == Device::flex() || Some(device) == crate::ndarray_device().as_ref();
        if cpu { Engine::Host } else { Engine::Burn }
    }

    /// The device's engine first, then burn's where that is the host one: what the parity
    /// checks and the benchmarks compare.
    pub fn available(device: &Device) -> Vec<Engine> {
        match Engine::for_device(device) {
            Engine::Host => vec![Engine::Host, Engine::Burn],
            Engine::Burn => vec![Engine::Burn],
        }
    }

    /// `host` or `burn`.
    pub fn name(self) -> &'static str {
        match self {
            Engine::Host => "host",
            Engine::Burn => "burn",
        }
    }
}
