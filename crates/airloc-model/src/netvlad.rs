//! The appearance object encoder: NetVLAD over an object's SuperPoint descriptors
//! (paper Sec. III-B; REFERENCE.md section 1).

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};

use crate::nn::{l2_normalize, linear_to_state, tensor_from, to_vec};
use crate::state::StateDict;

use crate::checkpoint::{Checkpoint, Kind};
use crate::{ModelError, Result};

/// Widths of the NetVLAD encoder; defaults are the release's.
#[derive(Config, Debug)]
pub struct NetVladConfig {
    /// Number of clusters K.
    #[config(default = 32)]
    pub clusters: usize,
    /// Descriptor width D (SuperPoint: 256).
    #[config(default = 256)]
    pub dim: usize,
    /// Soft-assignment sharpness of the release's initialisation.
    #[config(default = 100.0)]
    pub(crate) alpha: f64,
}

/// NetVLAD: a 1x1 convolution (here a linear map) for soft assignment, and the centroids.
#[derive(Module, Debug)]
pub struct NetVlad {
    /// `conv` of the release: `[D] -> [K]` with bias.
    pub(crate) assign: Linear,
    /// The K centroids, `[K, D]`.
    pub(crate) centroids: Param<Tensor<2>>,
}

/// The most objects per padded batch when encoding many objects.
const CHUNK: usize = 256;

impl NetVladConfig {
    /// The release's initialisation from centroids: `W = 2 alpha x`, `b = -alpha |x_c|`.
    pub fn init_from_centroids(&self, centroids: &[f32], device: &Device) -> Result<NetVlad> {
        let (k, d) = (self.clusters, self.dim);
        if centroids.len() != k * d {
            return Err(ModelError::Input(format!(
                "centroids: expected {k} x {d} values, found {}",
                centroids.len()
            )));
        }
        let a = self.alpha as f32;
        // burn's weight is [in, out] = [D, K].
        let mut w = vec![0.0; d * k];
        let mut b = vec![0.0; k];
        for c in 0..k {
            let row = &centroids[c * d..(c + 1) * d];
            b[c] = -a * row.iter().map(|v| v * v).sum::<f32>().sqrt();
            for j in 0..d {
                w[j * k + c] = 2.0 * a * row[j];
            }
        }
        Ok(NetVlad {
            assign: Linear {
                weight: Param::from_tensor(tensor_from(w, [d, k], device)),
                bias: Some(Param::from_tensor(tensor_from(b, [k], device))),
            },
            centroids: Param::from_tensor(tensor_from(centroids.to_vec(), [k, d], device)),
        })
    }

    /// Build from the release's keys `netvlad.{conv.weight, conv.bias, centroids}`.
    pub fn init_from_state(&self, state: &StateDict, device: &Device) -> Result<NetVlad> {
        let (k, d) = (self.clusters, self.dim);
        let s = state.scope("netvlad");
        // The 1x1 conv weight [K, D, 1, 1] is a linear map [D] -> [K].
        let w = s.get("conv.weight", &[k, d, 1, 1])?;
        let weight = tensor_from(crate::state::transpose(&w.data, k, d), [d, k], device);
        Ok(NetVlad {
            assign: Linear {
                weight: Param::from_tensor(weight),
                bias: Some(Param::from_tensor(s.tensor("conv.bias", [k], device)?)),
            },
            centroids: Param::from_tensor(s.tensor("centroids", [k, d], device)?),
        })
    }
}

impl NetVlad {
    /// Number of clusters and descriptor width.
    pub(crate) fn dims(&self) -> (usize, usize) {
        let [k, d] = self.centroids.dims();
        (k, d)
    }

    /// Width of the output vector, `K * D`.
    pub fn output_dim(&self) -> usize {
        let (k, d) = self.dims();
        k * d
    }

    /// NetVLAD of a padded batch: `descs` `[B, N, D]`, `mask` `[B, N]` (1 for a real keypoint).
    /// `V[c] = sum_i a_c(d_i) (d_i - x_c)`, intra-normalised, flattened, L2 (paper eq. 1).
    pub fn forward(&self, descs: Tensor<3>, mask: Tensor<2>) -> Tensor<2> {
        let [b, _, _] = descs.dims();
        let (k, d) = self.dims();
        let mask = mask.unsqueeze_dim::<3>(2); // [B, N, 1]
        let assign = softmax(self.assign.forward(descs.clone()), 2) * mask.clone();
        // Sum the residuals about the object's mean m: sum_i a_i (d_i - m) + (sum_i a_i)(m - x_c).
        // Both parts are differences of nearby vectors taken before any product, which keeps
        // the clusters near the object as exact as the literal sum (the subtraction
        // sum_i a_i d_i - (sum_i a_i) x_c would cancel there).
        let mean =
            (descs.clone() * mask.clone()).sum_dim(1) / mask.clone().sum_dim(1).clamp_min(1.0); // [B, 1, D]
        let centred = (descs - mean.clone()) * mask;
        let spread = assign.clone().swap_dims(1, 2).matmul(centred); // [B, K, D]
        let mass = assign.sum_dim(1).swap_dims(1, 2); // [B, K, 1]
        let offset = mean - self.centroids.val().unsqueeze_dim::<3>(0); // [B, K, D]
        let v = l2_normalize(spread + mass * offset, 2).reshape([b, k * d]);
        l2_normalize(l2_normalize(v, 1), 1)
    }

    /// NetVLAD of many objects at once, each a row-major `N_i x D` slice (N_i >= 1), by the
    /// device's engine ([`crate::Engine::for_device`]); by burn's modules where gradients are
    /// tracked (an autodiff device), which the host engine does not carry.
    pub fn encode(&self, objects: &[&[f32]], device: &Device) -> Result<Tensor<2>> {
        let engine = if device.is_autodiff() {
            crate::Engine::Burn
        } else {
            crate::Engine::for_device(device)
        };
        self.encode_on(engine, objects, device)
    }

    /// [`NetVlad::encode`] by a given engine: the host one ([`crate::host::netvlad`]), or burn's
    /// modules, objects padded in length-sorted chunks so that little work is wasted on padding.
    pub(crate) fn encode_on(
        &self,
        engine: crate::Engine,
        objects: &[&[f32]],
        device: &Device,
    ) -> Result<Tensor<2>> {
        let (_, d) = self.dims();
        for (i, o) in objects.iter().enumerate() {
            if o.is_empty() || o.len() % d != 0 {
                return Err(ModelError::Input(format!(
                    "object {i}: expected N x {d} descriptor values with N >= 1, found {}",
                    o.len()
                )));
            }
        }
        if objects.is_empty() {
            return Ok(Tensor::zeros([0, self.output_dim()], device));
        }
        if engine == crate::Engine::Host {
            let host = crate::host::netvlad::HostNetVlad::from_netvlad(self);
            let rows = [objects.len(), self.output_dim()];
            return Ok(tensor_from(host.encode(objects), rows, device));
        }
        let mut order: Vec<usize> = (0..objects.len()).collect();
        order.sort_by_key(|&i| objects[i].len());
        let mut parts = Vec::new();
        for chunk in crate::nn::padded_chunks(&order, |i| objects[i].len() / d, CHUNK) {
            let n = chunk
                .iter()
                .map(|&i| objects[i].len() / d)
                .max()
                .unwrap_or(1);
            let mut data = vec![0.0f32; chunk.len() * n * d];
            let mut mask = vec![0.0f32; chunk.len() * n];
            for (row, &i) in chunk.iter().enumerate() {
                let o = objects[i];
                data[row * n * d..row * n * d + o.len()].copy_from_slice(o);
                mask[row * n..row * n + o.len() / d].fill(1.0);
            }
            let descs = tensor_from(data, [chunk.len(), n, d], device);
            let mask = tensor_from(mask, [chunk.len(), n], device);
            parts.push(self.forward(descs, mask));
        }
        Ok(crate::nn::unsort_rows(parts, &order, device))
    }

    /// Centroids as row-major f32 (for k-means initialisation and inspection).
    pub fn centroids_vec(&self) -> Vec<f32> {
        to_vec(self.centroids.val())
    }
}

impl NetVladConfig {
    /// This configuration with clusters and width read off `netvlad.centroids` (alpha kept).
    pub fn infer_from_state(&self, state: &StateDict) -> Result<NetVladConfig> {
        let e = state
            .tensors
            .get("netvlad.centroids")
            .ok_or_else(|| ModelError::MissingKey {
                path: state.source.clone(),
                key: "netvlad.centroids".into(),
            })?;
        match e.shape[..] {
            [k, d] if k > 0 && d > 0 => Ok(NetVladConfig {
                clusters: k,
                dim: d,
                alpha: self.alpha,
            }),
            [_, _] => Err(ModelError::Format {
                path: state.source.clone(),
                message: format!(
                    "key `netvlad.centroids` has shape {:?}: expected [clusters, width], both above 0",
                    e.shape
                ),
            }),
            _ => Err(ModelError::Shape {
                path: state.source.clone(),
                key: "netvlad.centroids".into(),
                expected: vec![self.clusters, self.dim],
                found: e.shape.clone(),
            }),
        }
    }
}

impl Checkpoint for NetVlad {
    const KIND: Kind = Kind::NetVlad;
    type Config = NetVladConfig;

    /// The release's keys, with the 1x1 conv weight as `[K, D, 1, 1]`.
    fn to_state(&self) -> StateDict {
        let (k, d) = self.dims();
        let mut s = StateDict::default();
        linear_to_state(&mut s, "netvlad.conv", &self.assign);
        if let Some(e) = s.tensors.get_mut("netvlad.conv.weight") {
            e.shape = vec![k, d, 1, 1];
        }
        s.insert("netvlad.centroids", self.centroids.val());
        s
    }

    /// The configuration this module was built with (`alpha` only shapes the initialisation
    /// from centroids, so the default is reported).
    fn config(&self) -> NetVladConfig {
        let (k, d) = self.dims();
        NetVladConfig::new().with_clusters(k).with_dim(d)
    }

    fn infer_config(state: &StateDict) -> Result<NetVladConfig> {
        NetVladConfig::new().infer_from_state(state)
    }

    fn from_state(config: &NetVladConfig, state: &StateDict, device: &Device) -> Result<NetVlad> {
        config.init_from_state(state, device)
    }
}
