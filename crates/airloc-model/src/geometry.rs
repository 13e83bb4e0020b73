//! The geometry module: a graph attention network over the differences of encoded objects
//! (paper Sec. III-C, eqs. 4-7; REFERENCE.md section 3).
//!
//! Two exact forms are provided. [`Geometry::forward_edges`] follows the release literally in
//! edge space (`E = Z(Z-1)/2` edges, `E x E` attention, `E x 4096` products).
//! [`Geometry::forward`] uses three identities to avoid almost all of that work:
//! - the head transform is linear, so `h(g_j - g_i) = u_j - u_i` with `u = g Wᵀ` on the Z nodes,
//!   and `A h = (A M) u` where `M` (`E x Z`) is the edge incidence matrix;
//! - attention logits are linear too: `a·h_e = (M (u a))_e`;
//! - layer 2 is only averaged: `mean_i (A₂ h₂)_i = (1ᵀA₂/E) X W₂ᵀ`, and its logits are `X (W₂ᵀ a)`,
//!   so `h₂ = X W₂ᵀ` (`E x 1024`) is never formed.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::{leaky_relu, relu};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::nn::{l2_normalize, linear, linear_from_state, linear_to_state, tensor_from};
use crate::state::StateDict;
use airloc_data::GEOMETRIC_FEATURES;

use crate::checkpoint::{Checkpoint, Kind, count, rows};
use crate::{ModelError, Result};

/// Widths of the geometry module; defaults are the release's.
#[derive(Config, Debug)]
pub struct GeometryConfig {
    /// Points encoder widths, input first: `12 -> 32 -> 64 -> 128 -> 256`.
    #[config(default = "vec![12, 32, 64, 128, 256]")]
    pub points_encoder_dims: Vec<usize>,
    /// Width of each attention head.
    #[config(default = 512)]
    pub hidden_dim: usize,
    /// Number of heads in the first attention layer.
    #[config(default = 8)]
    pub nheads: usize,
    /// Width of the room embedding.
    #[config(default = 1024)]
    pub nout: usize,
    /// Negative slope of the leaky ReLUs.
    #[config(default = 0.01)]
    pub(crate) slope: f64,
}

/// One attention head: `h = x Wᵀ`, `A[i,j] = leaky_relu(a1·h_j + a2·h_i)`, output `A h`.
#[derive(Module, Debug)]
pub struct AttentionHead {
    /// `tran`, no bias.
    pub tran: Linear,
    /// `att1` as a column `[hidden, 1]`.
    pub(crate) att1: Param<Tensor<2>>,
    /// `att2` as a column `[hidden, 1]`.
    pub(crate) att2: Param<Tensor<2>>,
}

/// The geometry module.
#[derive(Module, Debug)]
pub struct Geometry {
    /// `points_encoder.point_encoder{0,2,4,..}`: Linear + ReLU, no ReLU after the last.
    pub points_encoder: Vec<Linear>,
    /// `gnn.attention_{k}`.
    pub heads: Vec<AttentionHead>,
    /// `gnn.attn`, the output head.
    pub(crate) attn: AttentionHead,
    /// `gnn.linear`.
    pub(crate) linear: Linear,
    /// Negative slope of the leaky ReLUs.
    pub(crate) slope: f64,
}

/// Products of the weights that the node-space form uses, made once per model (or per training
/// step) instead of once per room: all heads' `Wᵀ` stacked, their logit directions `Wᵀa`
/// pulled back to the node space, and layer 2's `W₂ᵀa`.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// `[H, node, D]`: every head's transform.
    w_heads: Tensor<3>,
    v1: Tensor<2>,
    v2: Tensor<2>,
    w2: Tensor<2>,
    w2a1: Tensor<2>,
    w2a2: Tensor<2>,
}

/// Upper bound on `rooms x heads x E x E` attention entries in one batched pass (16 MB): large
/// enough to amortise the weights, small enough to stay in cache.
const ATTENTION_BUDGET: usize = 4 << 20;

impl GeometryConfig {
    /// The release's widths with `torch.nn.Linear`'s default initialisation.
    pub fn init(&self, device: &Device) -> Geometry {
        let dims = &self.points_encoder_dims;
        let node = *dims.last().unwrap_or(&GEOMETRIC_FEATURES);
        let head = |d_in: usize, d_h: usize| AttentionHead {
            tran: linear(d_in, d_h, false, device),
            att1: Param::from_tensor(linear(d_h, 1, false, device).weight.val()),
            att2: Param::from_tensor(linear(d_h, 1, false, device).weight.val()),
        };
        Geometry {
            points_encoder: dims
                .windows(2)
                .map(|w| linear(w[0], w[1], true, device))
                .collect(),
            heads: (0..self.nheads)
                .map(|_| head(node, self.hidden_dim))
                .collect(),
            attn: head(self.hidden_dim * self.nheads, self.nout),
            linear: linear(self.nout, self.nout, true, device),
            slope: self.slope,
        }
    }

    /// Build from the release's keys (the duplicates `layers.*` / `attns.*` are ignored).
    pub fn init_from_state(&self, state: &StateDict, device: &Device) -> Result<Geometry> {
        let dims = &self.points_encoder_dims;
        if dims.len() < 2 || dims[0] != GEOMETRIC_FEATURES {
            return Err(ModelError::Input(format!(
                "points_encoder_dims must start with {GEOMETRIC_FEATURES} and have 2 or more entries, found {dims:?}"
            )));
        }
        let pe = state.scope("points_encoder");
        let points_encoder = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                linear_from_state(
                    &pe,
                    &format!("point_encoder{}", 2 * i),
                    w[0],
                    w[1],
                    true,
                    device,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let gnn = state.scope("gnn");
        let node = dims[dims.len() - 1];
        let heads = (0..self.nheads)
            .map(|k| {
                head_from_state(
                    &gnn.scope(&format!("attention_{k}")),
                    node,
                    self.hidden_dim,
                    device,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        if gnn.contains(&format!("attention_{}.tran.weight", self.nheads)) {
            return Err(ModelError::Input(format!(
                "{}: the checkpoint has more than the {} attention heads configured",
                state.source.display(),
                self.nheads
            )));
        }
        let attn = head_from_state(
            &gnn.scope("attn"),
            self.hidden_dim * self.nheads,
            self.nout,
            device,
        )?;
        let linear = linear_from_state(&gnn, "linear", self.nout, self.nout, true, device)?;
        Ok(Geometry {
            points_encoder,
            heads,
            attn,
            linear,
            slope: self.slope,
        })
    }
}

fn head_from_state(
    s: &StateDict,
    d_in: usize,
    d_h: usize,
    device: &Device,
) -> Result<AttentionHead> {
    let tran = linear_from_state(s, "tran", d_in, d_h, false, device)?;
    let att = |name: &str| -> Result<Param<Tensor<2>>> {
        Ok(Param::from_tensor(s.linear_weight(
            &format!("{name}.weight"),
            d_h,
            1,
            device,
        )?))
    };
    Ok(AttentionHead {
        tran,
        att1: att("att1")?,
        att2: att("att2")?,
    })
}

impl AttentionHead {
    /// The head in edge space, literally: `A = leaky_relu(1 (h a1)ᵀ + (h a2) 1ᵀ)`, output `A h`.
    pub(crate) fn attend(&self, x: Tensor<2>, slope: f64) -> Tensor<2> {
        let h = self.tran.forward(x);
        let s1 = h.clone().matmul(self.att1.val()); // [E, 1]: a1·h_j
        let s2 = h.clone().matmul(self.att2.val()); // [E, 1]: a2·h_i
        let a = leaky_relu(s1.transpose() + s2, slope);
        a.matmul(h)
    }

    fn to_state(&self, s: &mut StateDict, prefix: &str) {
        linear_to_state(s, &format!("{prefix}.tran"), &self.tran);
        s.insert_linear_weight(format!("{prefix}.att1.weight"), self.att1.val());
        s.insert_linear_weight(format!("{prefix}.att2.weight"), self.att2.val());
    }
}

/// Dropout on layer 1's output, the input of the output head (the paper trains its GAT with
/// dropout 0.5; the release's module has none): each value is kept with chance `1 - p` and
/// scaled by `1 / (1 - p)`. Training only; evaluation never drops. The draws are a function of
/// `seed`, the graph's index in the step and the value's place, so that both training engines
/// drop the same values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dropout {
    /// The chance that a value is dropped.
    pub p: f32,
    /// The seed the draws are a function of.
    pub seed: u64,
}

impl Dropout {
    /// The scales of graph `graph`'s layer-1 values, `[E, H·D]` row-major (`len` of them):
    /// 0 or `1 / (1 - p)`, from a splitmix64 stream of the graph's own, 16 bits per value.
    pub(crate) fn scales(&self, graph: usize, len: usize) -> Vec<f32> {
        let mut state = self.seed ^ (graph as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let threshold = (self.p.clamp(0.0, 1.0) * 65536.0).round() as u32;
        let keep = 1.0 / (1.0 - self.p);
        let mut out = Vec::with_capacity(len);
        while out.len() < len {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            for q in 0..4 {
                if out.len() < len {
                    let u = ((z >> (16 * q)) & 0xFFFF) as u32;
                    out.push(if u >= threshold { keep } else { 0.0 });
                }
            }
        }
        out
    }

    /// The scales of a padded batch's graphs `first..first + R` in burn's layer-1 layout,
    /// `[R, H, Emax, D]` (padding edges kept: their values are masked anyway).
    pub fn batch_scales(
        &self,
        first: usize,
        edges: &[usize],
        emax: usize,
        heads: usize,
        dim: usize,
        device: &Device,
    ) -> Tensor<4> {
        let hd = heads * dim;
        let r = edges.len();
        let mut out = vec![1.0f32; r * heads * emax * dim];
        for (k, &e) in edges.iter().enumerate() {
            let s = self.scales(first + k, e * hd);
            for i in 0..e {
                for h in 0..heads {
                    let dst = ((k * heads + h) * emax + i) * dim;
                    out[dst..dst + dim]
                        .copy_from_slice(&s[i * hd + h * dim..i * hd + (h + 1) * dim]);
                }
            }
        }
        tensor_from(out, [r, heads, emax, dim], device)
    }
}

/// Index pairs `(i, j)`, `i < j`, of the upper triangle in row-major order.
pub(crate) fn edge_pairs(z: usize) -> Vec<(usize, usize)> {
    (0..z)
        .flat_map(|i| (i + 1..z).map(move |j| (i, j)))
        .collect()
}

/// Objects per room of rooms given as row-major `Z x 12` features; a room whose length is not
/// a multiple of 12, or with fewer than 2 objects, is an error naming it.
pub(crate) fn object_counts(rooms: &[&[f32]]) -> Result<Vec<usize>> {
    let f = GEOMETRIC_FEATURES;
    rooms
        .iter()
        .enumerate()
        .map(|(r, room)| {
            if room.len() % f != 0 || room.len() / f < 2 {
                return Err(ModelError::Input(format!(
                    "room {r}: expected Z x {f} features with Z >= 2 objects, found {} values",
                    room.len()
                )));
            }
            Ok(room.len() / f)
        })
        .collect()
}

/// A padded batch of rooms ready for [`Geometry::forward`].
#[derive(Debug, Clone)]
pub struct RoomBatch {
    /// `[R, Zmax, 12]` geometric features, zero-padded.
    pub(crate) features: Tensor<3>,
    /// `[R, Emax, Zmax]`: +1 at `j`, -1 at `i` for edge `(i, j)`; zero rows for padding.
    pub(crate) incidence: Tensor<3>,
    /// `[R, 1, Emax]`: 1 for a real edge.
    pub(crate) edge_mask: Tensor<3>,
    /// `[R, 1]`: the number of edges of each room.
    pub(crate) edge_count: Tensor<2>,
}

impl RoomBatch {
    /// Pad rooms given as row-major `Z_r x 12` features (each `Z_r >= 2`).
    pub fn new(rooms: &[&[f32]], device: &Device) -> Result<RoomBatch> {
        let f = GEOMETRIC_FEATURES;
        let zs = object_counts(rooms)?;
        let r = rooms.len();
        let zmax = zs.iter().copied().max().unwrap_or(2);
        let emax = zmax * (zmax - 1) / 2;
        let mut feats = vec![0.0f32; r * zmax * f];
        let mut inc = vec![0.0f32; r * emax * zmax];
        let mut mask = vec![0.0f32; r * emax];
        let mut count = vec![0.0f32; r];
        for (k, room) in rooms.iter().enumerate() {
            feats[k * zmax * f..k * zmax * f + room.len()].copy_from_slice(room);
            let pairs = edge_pairs(zs[k]);
            count[k] = pairs.len() as f32;
            for (e, (i, j)) in pairs.into_iter().enumerate() {
                let row = (k * emax + e) * zmax;
                inc[row + j] = 1.0;
                inc[row + i] = -1.0;
                mask[k * emax + e] = 1.0;
            }
        }
        Ok(RoomBatch {
            features: tensor_from(feats, [r, zmax, f], device),
            incidence: tensor_from(inc, [r, emax, zmax], device),
            edge_mask: tensor_from(mask, [r, 1, emax], device),
            edge_count: tensor_from(count, [r, 1], device),
        })
    }
}

impl Geometry {
    /// Points encoder then L2 over the last axis: `g = L2(MLP(o))` of the features `o` (paper
    /// eqs. 4-5, whose differences `e_jk = g_j - g_k` the attention takes).
    pub fn encode_objects<const D: usize>(&self, features: Tensor<D>) -> Tensor<D> {
        let last = self.points_encoder.len() - 1;
        let mut x = features;
        for (i, layer) in self.points_encoder.iter().enumerate() {
            x = layer.forward(x);
            if i < last {
                x = relu(x);
            }
        }
        l2_normalize(x, D - 1)
    }

    /// Width of the room embedding.
    pub(crate) fn output_dim(&self) -> usize {
        self.linear.weight.dims()[1]
    }

    /// One room's embedding in edge space, as the release computes it (eqs. 6-7).
    /// `features`: `[Z, 12]`, `Z >= 2`. Returns `[nout]`, unit length.
    pub fn forward_edges(&self, features: Tensor<2>) -> Tensor<1> {
        let device = features.device();
        let [z, _] = features.dims();
        let (ii, jj): (Vec<i64>, Vec<i64>) = edge_pairs(z)
            .into_iter()
            .map(|(i, j)| (i as i64, j as i64))
            .unzip();
        let e = ii.len();
        let index = |v: Vec<i64>| Tensor::<1, Int>::from_data(TensorData::new(v, [e]), &device);
        let g = self.encode_objects(features);
        let edges = g.clone().select(0, index(jj)) - g.select(0, index(ii));
        let layer1 = Tensor::cat(
            self.heads
                .iter()
                .map(|h| h.attend(edges.clone(), self.slope))
                .collect(),
            1,
        );
        let layer2 = self.attn.attend(leaky_relu(layer1, self.slope), self.slope);
        let pooled = self.linear.forward(layer2.mean_dim(0));
        l2_normalize(pooled, 1).reshape([self.output_dim()])
    }

    /// The weight products the node-space form needs, computed once (see [`Prepared`]).
    pub fn prepare(&self) -> Prepared {
        let heads = &self.heads;
        let fold = |pick: fn(&AttentionHead) -> Tensor<2>| {
            Tensor::cat(
                heads
                    .iter()
                    .map(|h| h.tran.weight.val().matmul(pick(h)))
                    .collect(),
                1,
            )
        };
        let w2 = self.attn.tran.weight.val();
        Prepared {
            w_heads: Tensor::stack(heads.iter().map(|h| h.tran.weight.val()).collect(), 0),
            v1: fold(|h| h.att1.val()),
            v2: fold(|h| h.att2.val()),
            w2a1: w2.clone().matmul(self.attn.att1.val()),
            w2a2: w2.clone().matmul(self.attn.att2.val()),
            w2,
        }
    }

    /// Room embeddings of a padded batch, by the exact node-space rewrite (see the module doc).
    /// Returns `[R, nout]`, unit rows. Differentiable; the form training uses.
    pub fn forward(&self, batch: &RoomBatch) -> Tensor<2> {
        self.forward_prepared(&self.prepare(), batch)
    }

    /// [`Geometry::forward`] with the weight products already made.
    pub(crate) fn forward_prepared(&self, p: &Prepared, batch: &RoomBatch) -> Tensor<2> {
        self.forward_dropped(p, batch, None)
    }

    /// `Geometry::forward_prepared` with layer 1's output scaled by `dropout`'s
    /// `[R, H, Emax, D]` scales ([`Dropout::batch_scales`]): the training form with dropout.
    pub fn forward_dropped(
        &self,
        p: &Prepared,
        batch: &RoomBatch,
        dropout: Option<Tensor<4>>,
    ) -> Tensor<2> {
        let [r, z, _] = batch.features.dims();
        let [_, e, _] = batch.incidence.dims();
        let nh = self.heads.len();
        let [_, dh] = self.heads[0].tran.weight.dims();
        let slope = self.slope;

        let g = self.encode_objects(batch.features.clone()); // [R, Z, node]
        let u = g
            .clone()
            .unsqueeze_dim::<4>(1)
            .matmul(p.w_heads.clone().unsqueeze_dim::<4>(0)); // [R, H, Z, D]
        let m = batch.incidence.clone();
        // Logits a·h_e = (M (g Wᵀa))_e for every head at once.
        let s1 = m
            .clone()
            .matmul(g.clone().matmul(p.v1.clone().unsqueeze_dim::<3>(0))); // [R, E, H]
        let s2 = m
            .clone()
            .matmul(g.matmul(p.v2.clone().unsqueeze_dim::<3>(0)));
        // A[r,h,i,j] = leaky(s1[j] + s2[i])
        let a = leaky_relu(
            s1.permute([0, 2, 1]).unsqueeze_dim::<4>(2)
                + s2.permute([0, 2, 1]).unsqueeze_dim::<4>(3),
            slope,
        ); // [R, H, E, E]
        let am = a.matmul(m.unsqueeze_dim::<4>(1).expand([r, nh, e, z])); // [R, H, E, Z]
        // Layer 1 stays head-major, [R, H, E, D]: the concatenation over heads is only ever
        // contracted below, so it is never materialised.
        let mask = batch.edge_mask.clone(); // [R, 1, E]
        let mut x = leaky_relu(am.matmul(u), slope) * mask.clone().unsqueeze_dim::<4>(3); // [R, H, E, D]
        if let Some(d) = dropout {
            x = x * d;
        }

        // Layer 2, pooled: logits X (W₂ᵀ a), column means of A₂, then one product with W₂.
        let per_head = |v: &Tensor<2>| v.clone().reshape([1, nh, dh, 1]);
        let t1 = x
            .clone()
            .matmul(per_head(&p.w2a1))
            .sum_dim(1)
            .reshape([r, e, 1]); // [R, E, 1]
        let t2 = x
            .clone()
            .matmul(per_head(&p.w2a2))
            .sum_dim(1)
            .reshape([r, e, 1]);
        let a2 = leaky_relu(t1.permute([0, 2, 1]) + t2, slope); // [R, E, E]: [i, j]
        let col_mean = mask.matmul(a2) / batch.edge_count.clone().unsqueeze_dim::<3>(2); // [R, 1, E]
        let pooled = col_mean
            .unsqueeze_dim::<4>(1)
            .matmul(x)
            .reshape([r, nh * dh])
            .matmul(p.w2.clone()); // [R, nout]
        l2_normalize(self.linear.forward(pooled), 1)
    }

    /// Embeddings of many rooms, each row-major `Z_r x 12` (`Z_r >= 2`), `[R, nout]` in input
    /// order. Rooms are sorted by size and batched within a memory budget.
    pub fn embed_rooms(&self, rooms: &[&[f32]], device: &Device) -> Result<Tensor<2>> {
        self.embed_rooms_with(&self.prepare(), rooms, device)
    }

    /// [`Geometry::embed_rooms`] with the weight products of [`Geometry::prepare`] made already
    /// (a caller embedding rooms one at a time prepares once).
    pub(crate) fn embed_rooms_with(
        &self,
        prepared: &Prepared,
        rooms: &[&[f32]],
        device: &Device,
    ) -> Result<Tensor<2>> {
        if rooms.is_empty() {
            return Ok(Tensor::zeros([0, self.output_dim()], device));
        }
        let f = GEOMETRIC_FEATURES;
        let mut order: Vec<usize> = (0..rooms.len()).collect();
        order.sort_by_key(|&i| rooms[i].len());
        let nh = self.heads.len().max(1);
        let mut parts = Vec::new();
        let mut start = 0;
        while start < order.len() {
            let mut end = start + 1;
            while end < order.len() {
                let z = rooms[order[end]].len() / f;
                let e = z * z.saturating_sub(1) / 2;
                if (end + 1 - start) * nh * e * e > ATTENTION_BUDGET {
                    break;
                }
                end += 1;
            }
            let chunk: Vec<&[f32]> = order[start..end].iter().map(|&i| rooms[i]).collect();
            parts.push(self.forward_prepared(prepared, &RoomBatch::new(&chunk, device)?));
            start = end;
        }
        Ok(crate::nn::unsort_rows(parts, &order, device))
    }
}

impl GeometryConfig {
    /// This configuration with its widths read off the release's keys (the slope is kept):
    /// a `.pth` of any width loads without being told its configuration.
    pub fn infer_from_state(&self, state: &StateDict) -> Result<GeometryConfig> {
        let mut dims = vec![airloc_data::GEOMETRIC_FEATURES];
        for i in (0..).step_by(2) {
            let key = format!("points_encoder.point_encoder{i}.weight");
            if !state.contains(&key) {
                break;
            }
            dims.push(rows(state, &key)?);
        }
        Ok(GeometryConfig {
            points_encoder_dims: dims,
            hidden_dim: rows(state, "gnn.attention_0.tran.weight")?,
            nheads: count(state, "gnn.attention_", "tran.weight"),
            nout: rows(state, "gnn.attn.tran.weight")?,
            slope: self.slope,
        })
    }
}

impl Checkpoint for Geometry {
    const KIND: Kind = Kind::Geometry;
    type Config = GeometryConfig;

    /// The release's keys, duplicates included (`layers.*`, `attns.*`), so that the release's
    /// `load_state_dict` (strict) accepts the file.
    fn to_state(&self) -> StateDict {
        let mut s = StateDict::default();
        for (i, l) in self.points_encoder.iter().enumerate() {
            linear_to_state(&mut s, &format!("points_encoder.point_encoder{}", 2 * i), l);
            linear_to_state(&mut s, &format!("points_encoder.layers.{}", 2 * i), l);
        }
        for (k, h) in self.heads.iter().enumerate() {
            h.to_state(&mut s, &format!("gnn.attention_{k}"));
            h.to_state(&mut s, &format!("gnn.attns.{k}"));
        }
        self.attn.to_state(&mut s, "gnn.attn");
        linear_to_state(&mut s, "gnn.linear", &self.linear);
        s
    }

    /// The configuration this module was built with (read off its shapes).
    fn config(&self) -> GeometryConfig {
        let mut dims: Vec<usize> = self
            .points_encoder
            .iter()
            .map(|l| l.weight.dims()[0])
            .collect();
        if let Some(l) = self.points_encoder.last() {
            dims.push(l.weight.dims()[1]);
        }
        GeometryConfig {
            points_encoder_dims: dims,
            hidden_dim: self
                .heads
                .first()
                .map(|h| h.tran.weight.dims()[1])
                .unwrap_or(0),
            nheads: self.heads.len(),
            nout: self.output_dim(),
            slope: self.slope,
        }
    }

    fn infer_config(state: &StateDict) -> Result<GeometryConfig> {
        GeometryConfig::new().infer_from_state(state)
    }

    fn from_state(config: &GeometryConfig, state: &StateDict, device: &Device) -> Result<Geometry> {
        config.init_from_state(state, device)
    }
}
