//! Which implementation runs a network on a device, chosen once by [`Engine::for_device`]:
//! burn's modules, or the host engines ([`crate::host`]) on the CPU devices. This is the one
//! boundary between them; everything above it (inference, training, the benchmarks) asks here.
//!
//! # The forms of the geometry module
//!
//! burn's module in [`crate::geometry`] is the readable reference; the others compute the same
//! function faster and are held to it, and to the release's outputs, by tests:
//!
//! | form | for | held by |
//! |---|---|---|
//! | [`Geometry::forward_edges`](crate::geometry::Geometry::forward_edges): edge space, as the release computes eqs. 6-7 | the reference one room at a time | parity "geometry embedding, edge-space" (`tests/parity.rs`, `airloc parity`) |
//! | [`Geometry::forward`](crate::geometry::Geometry::forward): node space, padded batches, differentiable | training by burn's autodiff (wgpu, `--engine burn`); inference on wgpu | parity "node-space batched" |
//! | [`HostGeometry::forward`](crate::host::geometry::HostGeometry::forward) and `backward`: node space per graph, the chain rule by hand | the training step on CPU devices (`airloc-train`'s `engine::HostSteps`) | `host::geometry` tests `forward_matches_the_node_space_form`, `gradients_match_burns_autodiff`, `dropout_matches_burns_autodiff_through_the_same_scales`; `airloc-train`'s `three_adam_steps_match_the_release_on_the_host_engine` |
//! | `HostGeometry::embed`: layer 1 by running sums over the sorted edges | inference on CPU devices, through [`RoomEmbedder`] | `embed_matches_the_forward_pass`; parity "host inference (split sums)" |
//!
//! The room-matching loss has two forms in [`crate::loss`]: on burn's tensors (autodiff) and
//! on host buffers with its gradient (`the_loss_and_its_gradient_match_burns`).
//!
//! A change to the forward pass is made in `geometry.rs` first (both burn forms), then in
//! `host/geometry.rs` (`forward`, `backward`, `embed`); the tests above then say which form
//! disagrees. A change that leaves the release's architecture also needs the parity fixtures
//! regenerated (`tests/regen/`) and, where the checkpoint's keys change, `checkpoint.rs`.
//!
//! NetVLAD ([`crate::netvlad`], host: [`crate::host::netvlad`]) and SuperPoint
//! ([`crate::superpoint`], host: [`crate::host::superpoint`]) have one burn form and one host
//! form each, both under the same parity checks.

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
/// backends the host engine's `HostGeometry::embed` (layer 1 by running sums, `O(E D)` a head),
/// elsewhere burn's node-space form with its weight products made once.
#[derive(Debug, Clone)]
pub enum RoomEmbedder {
    /// The host engine, with its weight products made once.
    Host(HostGeometry, Products),
    /// burn's node-space form, prepared once.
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

    /// Which engine runs it.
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
