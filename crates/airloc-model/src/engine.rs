//! Which implementation runs a network on a device: burn's modules, or the host engines
//! (SuperPoint's convolutions in [`crate::host::superpoint::HostSuperPoint`], the geometry module's
//! training step and room embeddings in [`crate::host::geometry`]). Both pass the same parity
//! tests.

use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::geometry::{Geometry, Prepared};
use crate::host::geometry::{HostGeometry, Products};
use crate::nn::tensor_from;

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

/// The geometry module as inference runs it, chosen once by [`Engine::for_device`]: on the CPU
/// backends the host engine's [`HostGeometry::embed`] (layer 1 by running sums, `O(E D)` a head),
/// elsewhere burn's node-space form with its weight products made once.
#[derive(Debug, Clone)]
pub enum RoomEmbedder {
    Host(HostGeometry, Products),
    Burn(Prepared),
}

impl RoomEmbedder {
    /// (A module whose parameters the host engine cannot lay out, which no checkpoint loader
    /// produces, runs on burn's form.)
    pub fn new(model: &Geometry, device: &Device) -> RoomEmbedder {
        match Engine::for_device(device) {
            Engine::Host => match HostGeometry::from_geometry(model) {
                Ok(host) => {
                    let products = host.inference_products();
                    RoomEmbedder::Host(host, products)
                }
                Err(_) => RoomEmbedder::Burn(model.prepare()),
            },
            Engine::Burn => RoomEmbedder::Burn(model.prepare()),
        }
    }

    pub fn engine(&self) -> Engine {
        match self {
            RoomEmbedder::Host(..) => Engine::Host,
            RoomEmbedder::Burn(_) => Engine::Burn,
        }
    }

    /// `[rooms.len(), nout]` unit rows: each room row-major `Z x 12`, `Z >= 2`.
    pub fn embed(&self, model: &Geometry, rooms: &[&[f32]], device: &Device) -> Result<Tensor<2>> {
        match self {
            RoomEmbedder::Host(host, products) => {
                let rows = host.embed(products, rooms)?;
                Ok(tensor_from(rows, [rooms.len(), model.output_dim()], device))
            }
            RoomEmbedder::Burn(prepared) => model.embed_rooms_with(prepared, rooms, device),
        }
    }
}
