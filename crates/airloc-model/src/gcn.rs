//! The GCN object-encoder baseline (paper Table I, "GCN"; REFERENCE.md section 5).

use burn::config::Config;
use burn::module::Module;
use burn::nn::{BatchNorm, Linear};
use burn::tensor::activation::{leaky_relu, relu, softmax};
use burn::tensor::{Device, Tensor};

use crate::nn::{
    bn_from_state, fresh_bn, l2_normalize, linear, linear_from_state, linear_to_state, tensor_from,
};
use crate::state::StateDict;

use crate::checkpoint::{Checkpoint, Kind, count, rows};
use crate::{ModelError, Result};

/// Widths of the GCN encoder; defaults are the release's.
#[derive(Config, Debug)]
pub struct GcnConfig {
    /// SuperPoint descriptor width.
    #[config(default = 256)]
    pub descriptor_dim: usize,
    /// Points encoder widths, input first.
    #[config(default = "vec![2, 4, 8, 16]")]
    pub points_encoder_dims: Vec<usize>,
    /// Width of each attention head and of the merged message.
    #[config(default = 512)]
    pub hidden_dim: usize,
    /// Heads per attention block.
    #[config(default = 4)]
    pub nheads: usize,
    /// Width of the object descriptor.
    #[config(default = 2048)]
    pub nout: usize,
    /// Negative slope of the attention's leaky ReLU.
    #[config(default = 0.2)]
    pub alpha: f64,
    /// Keypoints per object: a larger object is encoded from the evenly strided subset
    /// [`kept_keypoints`] picks, the subset it was trained on (default: every keypoint, as the
    /// release).
    #[config(default = "None")]
    pub max_points: Option<usize>,
    /// Where BatchNorm takes its statistics in training (evaluation uses the running ones).
    #[config(default = "BatchStatistics::PerObject")]
    pub batch_statistics: BatchStatistics,
    /// The frame of the keypoint positions the points encoder reads (default: the image's
    /// pixels, as the release).
    #[config(default = "Positions::Image")]
    pub positions: Positions,
}

/// The frame of the keypoint positions the GCN's points encoder reads.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Positions {
    /// Pixel coordinates in the image, as the release: where the object lies in the view.
    #[default]
    Image,
    /// The object's own frame: centred on its keypoints' centroid, divided by their RMS
    /// distance from it. Where a keypoint lies on the object, whatever the view's framing.
    Object,
    /// No positions (zeros): the descriptors alone.
    None,
}

/// Where the GCN's BatchNorm layers take their statistics in training.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BatchStatistics {
    /// Each object's own keypoints, as the release, which trains one object at a time.
    #[default]
    PerObject,
    /// All keypoints of the batch's objects together.
    Batch,
}

/// The keypoints an object of `n` keypoints keeps within `max_points`: every `step`-th, the
/// fewest steps that fit (at least 4 keypoints are kept where there are 4).
pub fn kept_keypoints(n: usize, max_points: Option<usize>) -> Vec<usize> {
    let step = max_points.map_or(1, |m| n.div_ceil(m.max(4)).max(1));
    (0..n).step_by(step).collect()
}

/// One head: `q, k, v = relu(·)`, `adj = softmax_row(leaky_relu(q kᵀ))`, output `adj v`.
#[derive(Module, Debug)]
pub(crate) struct GcnHead {
    pub(crate) tranq: Linear,
    pub(crate) trank: Linear,
    pub(crate) tranv: Linear,
}

/// An attention block: heads, `merge` + ReLU, `[x, m]`, two MLP layers with BatchNorm.
#[derive(Module, Debug)]
pub struct GcnBlock {
    pub(crate) heads: Vec<GcnHead>,
    pub(crate) merge: Linear,
    pub(crate) mlp1: Linear,
    pub(crate) bn1: BatchNorm,
    pub(crate) mlp2: Linear,
    pub(crate) bn2: BatchNorm,
}

/// The GCN object encoder.
#[derive(Module, Debug)]
pub struct Gcn {
    /// `points_encoder.point_encoder{0,3,6}`.
    pub(crate) points_linear: Vec<Linear>,
    /// `points_encoder.point_encoder{1,4}`.
    pub(crate) points_bn: Vec<BatchNorm>,
    /// The first attention block (`atten1`).
    pub atten1: GcnBlock,
    /// The second attention block (`atten2`).
    pub atten2: GcnBlock,
    /// The output projection (`tran1`).
    pub tran1: Linear,
    pub(crate) feature_encoder1: Linear,
    pub(crate) feature_encoder2: Linear,
    pub(crate) feature_encoder3: Linear,
    pub(crate) location_encoder1: Linear,
    pub(crate) location_encoder2: Linear,
    /// Negative slope of the attention's leaky ReLU.
    pub alpha: f64,
    /// See [`GcnConfig::max_points`].
    #[module(skip)]
    pub max_points: Option<usize>,
    /// See [`GcnConfig::batch_statistics`].
    #[module(skip)]
    pub batch_statistics: BatchStatistics,
    /// See [`GcnConfig::positions`].
    #[module(skip)]
    pub(crate) positions: Positions,
}

fn bn_to_state(s: &mut StateDict, prefix: &str, bn: &BatchNorm) {
    s.insert(format!("{prefix}.weight"), bn.gamma.val());
    s.insert(format!("{prefix}.bias"), bn.beta.val());
    // value_sync: `value()` may lag one update behind.
    s.insert(
        format!("{prefix}.running_mean"),
        bn.running_mean.value_sync(),
    );
    s.insert(format!("{prefix}.running_var"), bn.running_var.value_sync());
    // torch keeps a 0-d counter; strict loading wants the key, its value is not used in eval.
    s.tensors.insert(
        format!("{prefix}.num_batches_tracked"),
        crate::state::Entry {
            shape: vec![],
            data: vec![0.0],
        },
    );
}

impl GcnConfig {
    fn check(&self) -> Result<()> {
        if self.points_encoder_dims.len() != 4 || self.points_encoder_dims[0] != 2 {
            return Err(ModelError::Input(format!(
                "GCN points_encoder_dims must be [2, a, b, c], found {:?}",
                self.points_encoder_dims
            )));
        }
        Ok(())
    }

    fn width(&self) -> usize {
        self.descriptor_dim + self.points_encoder_dims[3]
    }

    /// A freshly initialised encoder.
    pub fn init(&self, device: &Device) -> Result<Gcn> {
        self.check()?;
        let p = &self.points_encoder_dims;
        let (w, hd) = (self.width(), self.hidden_dim);
        let block = || GcnBlock {
            heads: (0..self.nheads)
                .map(|_| GcnHead {
                    tranq: linear(w, hd, true, device),
                    trank: linear(w, hd, true, device),
                    tranv: linear(w, hd, true, device),
                })
                .collect(),
            merge: linear(self.nheads * hd, hd, true, device),
            mlp1: linear(w + hd, w + hd, true, device),
            bn1: fresh_bn(w + hd, device),
            mlp2: linear(w + hd, w, true, device),
            bn2: fresh_bn(w, device),
        };
        Ok(Gcn {
            points_linear: p
                .windows(2)
                .map(|d| linear(d[0], d[1], true, device))
                .collect(),
            points_bn: vec![fresh_bn(p[1], device), fresh_bn(p[2], device)],
            atten1: block(),
            atten2: block(),
            tran1: linear(w, w, true, device),
            feature_encoder1: linear(w, w, true, device),
            feature_encoder2: linear(w, self.nout, true, device),
            feature_encoder3: linear(self.nout, self.nout, true, device),
            location_encoder1: linear(w, w, true, device),
            location_encoder2: linear(w, self.nout, true, device),
            alpha: self.alpha,
            max_points: self.max_points,
            batch_statistics: self.batch_statistics,
            positions: self.positions,
        })
    }

    /// Build from the release's keys, BatchNorm running statistics included.
    pub fn init_from_state(&self, state: &StateDict, device: &Device) -> Result<Gcn> {
        self.check()?;
        let p = &self.points_encoder_dims;
        let (w, hd) = (self.width(), self.hidden_dim);
        let pe = state.scope("points_encoder");
        let points_linear = [0, 3, 6]
            .iter()
            .zip(p.windows(2))
            .map(|(k, d)| {
                linear_from_state(&pe, &format!("point_encoder{k}"), d[0], d[1], true, device)
            })
            .collect::<Result<Vec<_>>>()?;
        let points_bn = vec![
            bn_from_state(&pe, "point_encoder1", p[1], device)?,
            bn_from_state(&pe, "point_encoder4", p[2], device)?,
        ];
        let gcn = state.scope("gcn");
        let block = |name: &str| -> Result<GcnBlock> {
            let b = gcn.scope(name);
            let heads = (0..self.nheads)
                .map(|k| {
                    let h = b.scope(&format!("attention_{k}"));
                    Ok(GcnHead {
                        tranq: linear_from_state(&h, "tranq", w, hd, true, device)?,
                        trank: linear_from_state(&h, "trank", w, hd, true, device)?,
                        tranv: linear_from_state(&h, "tranv", w, hd, true, device)?,
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            Ok(GcnBlock {
                heads,
                merge: linear_from_state(&b, "merge", self.nheads * hd, hd, true, device)?,
                mlp1: linear_from_state(&b, "mlp1", w + hd, w + hd, true, device)?,
                bn1: bn_from_state(&b, "bn1", w + hd, device)?,
                mlp2: linear_from_state(&b, "mlp2", w + hd, w, true, device)?,
                bn2: bn_from_state(&b, "bn2", w, device)?,
            })
        };
        let sp = gcn.scope("sparsification");
        Ok(Gcn {
            points_linear,
            points_bn,
            atten1: block("atten1")?,
            atten2: block("atten2")?,
            tran1: linear_from_state(&gcn, "tran1", w, w, true, device)?,
            feature_encoder1: linear_from_state(&sp, "feature_encoder1", w, w, true, device)?,
            feature_encoder2: linear_from_state(
                &sp,
                "feature_encoder2",
                w,
                self.nout,
                true,
                device,
            )?,
            feature_encoder3: linear_from_state(
                &sp,
                "feature_encoder3",
                self.nout,
                self.nout,
                true,
                device,
            )?,
            location_encoder1: linear_from_state(&sp, "location_encoder1", w, w, true, device)?,
            location_encoder2: linear_from_state(
                &sp,
                "location_encoder2",
                w,
                self.nout,
                true,
                device,
            )?,
            alpha: self.alpha,
            max_points: self.max_points,
            batch_statistics: self.batch_statistics,
            positions: self.positions,
        })
    }
}

/// BatchNorm over the channel axis of `[B, N, C]` points. In training (an autodiff device, the
/// layer trainable) the statistics are each object's own keypoints' (`PerObject`, as the
/// release runs one object at a time) or all the batch's keypoints' (`Batch`); `mask`
/// `[B, N, 1]` marks the real keypoints, and the running statistics take one update per group
/// in order (momentum 0.1 each, unbiased variance).
fn bn_points(
    bn: &BatchNorm,
    x: Tensor<3>,
    mask: &Tensor<3>,
    statistics: BatchStatistics,
) -> Tensor<3> {
    let [b, n, c] = x.dims();
    if !(x.device().is_autodiff() && bn.training.is_enabled()) {
        return bn.forward(x.reshape([b * n, c])).reshape([b, n, c]);
    }
    let device = x.device();
    // Sums over each group's keypoints: [G, 1, C], G = B objects or 1 batch.
    let (groups, sum): (usize, fn(Tensor<3>) -> Tensor<3>) = match statistics {
        BatchStatistics::PerObject => (b, |t| t.sum_dim(1)),
        BatchStatistics::Batch => (1, |t| t.sum_dim(1).sum_dim(0)),
    };
    let count = sum(mask.clone());
    let mean = sum(x.clone() * mask.clone()) / count.clone();
    let centred = (x - mean.clone()) * mask.clone();
    let var = sum(centred.clone().square()) / count.clone(); // biased
    let gamma = bn.gamma.val().reshape([1, 1, c]);
    let beta = bn.beta.val().reshape([1, 1, c]);
    let y = centred / (var.clone() + bn.epsilon).sqrt() * gamma + beta;
    // Running statistics after G sequential updates: (1-m)^G r + sum_k m (1-m)^(G-1-k) v_k.
    let m = bn.momentum;
    let weights: Vec<f32> = (0..groups)
        .map(|k| (m * (1.0 - m).powi((groups - 1 - k) as i32)) as f32)
        .collect();
    let w = crate::nn::tensor_from(weights, [groups, 1, 1], &device);
    let keep = (1.0 - m).powi(groups as i32);
    let unbiased = var.detach() * count.clone().detach() / (count.detach() - 1.0).clamp_min(1.0);
    let mean_update = (mean.detach() * w.clone()).sum_dim(0).reshape([c]);
    let var_update = (unbiased * w).sum_dim(0).reshape([c]);
    let rm = bn.running_mean.value_sync().to_device(&device);
    let rv = bn.running_var.value_sync().to_device(&device);
    bn.running_mean
        .update((rm.mul_scalar(keep) + mean_update).detach());
    bn.running_var
        .update((rv.mul_scalar(keep) + var_update).detach());
    y * mask.clone()
}

/// Keypoint positions `[B, N, 2]` in the frame `positions` names; `mask` `[B, N, 1]`.
pub fn in_frame(points: Tensor<3>, mask: &Tensor<3>, positions: Positions) -> Tensor<3> {
    match positions {
        Positions::Image => points,
        Positions::None => points.zeros_like(),
        Positions::Object => {
            let count = mask.clone().sum_dim(1).clamp_min(1.0); // [B, 1, 1]
            let centroid = (points.clone() * mask.clone()).sum_dim(1) / count.clone();
            let centred = (points - centroid) * mask.clone();
            let radius = (centred.clone().square().sum_dim(2).sum_dim(1) / count).sqrt();
            centred / radius.clamp_min(1e-6)
        }
    }
}

impl GcnBlock {
    /// The block over `x` `[B, N, W]`; `key_bias` `[B, 1, N]` masks padded keys, `mask`
    /// `[B, N, 1]` marks real keypoints.
    pub fn forward(
        &self,
        x: Tensor<3>,
        key_bias: Tensor<3>,
        mask: &Tensor<3>,
        alpha: f64,
        statistics: BatchStatistics,
    ) -> Tensor<3> {
        let messages = self
            .heads
            .iter()
            .map(|h| {
                let q = relu(h.tranq.forward(x.clone()));
                let k = relu(h.trank.forward(x.clone()));
                let v = relu(h.tranv.forward(x.clone()));
                let logits = leaky_relu(q.matmul(k.swap_dims(1, 2)), alpha) + key_bias.clone();
                softmax(logits, 2).matmul(v)
            })
            .collect();
        let m = relu(self.merge.forward(Tensor::cat(messages, 2)));
        let x = Tensor::cat(vec![x, m], 2);
        let x = relu(bn_points(&self.bn1, self.mlp1.forward(x), mask, statistics));
        relu(bn_points(&self.bn2, self.mlp2.forward(x), mask, statistics))
    }

    fn to_state(&self, s: &mut StateDict, prefix: &str) {
        for (k, h) in self.heads.iter().enumerate() {
            linear_to_state(s, &format!("{prefix}.attention_{k}.tranq"), &h.tranq);
            linear_to_state(s, &format!("{prefix}.attention_{k}.trank"), &h.trank);
            linear_to_state(s, &format!("{prefix}.attention_{k}.tranv"), &h.tranv);
        }
        linear_to_state(s, &format!("{prefix}.merge"), &self.merge);
        linear_to_state(s, &format!("{prefix}.mlp1"), &self.mlp1);
        bn_to_state(s, &format!("{prefix}.bn1"), &self.bn1);
        linear_to_state(s, &format!("{prefix}.mlp2"), &self.mlp2);
        bn_to_state(s, &format!("{prefix}.bn2"), &self.bn2);
    }
}

impl Gcn {
    /// Width of the object descriptor.
    pub fn output_dim(&self) -> usize {
        self.feature_encoder3.weight.dims()[1]
    }

    /// Descriptor width expected at the input.
    pub fn descriptor_dim(&self) -> usize {
        self.tran1.weight.dims()[0] - self.points_linear[2].weight.dims()[1]
    }

    /// The points encoder's unit codes `[B, N, P]` of positions `[B, N, 2]` (in the frame
    /// [`GcnConfig::positions`] names); `mask` `[B, N, 1]` marks real keypoints.
    pub fn point_codes(&self, points: Tensor<3>, mask: &Tensor<3>) -> Tensor<3> {
        let mut p = in_frame(points, mask, self.positions);
        for (i, layer) in self.points_linear.iter().enumerate() {
            p = layer.forward(p);
            if let Some(bn) = self.points_bn.get(i) {
                p = relu(bn_points(bn, p, mask, self.batch_statistics));
            }
        }
        l2_normalize(p, 2)
    }

    /// Object descriptors of a padded batch: positions `[B, N, 2]`, descriptors `[B, N, 256]`,
    /// `mask` `[B, N]` (1 for a real keypoint). Returns `[B, nout]`, unit rows.
    pub fn forward(&self, points: Tensor<3>, descs: Tensor<3>, mask: Tensor<2>) -> Tensor<2> {
        let [b, _, _] = points.dims();
        let point_mask = mask.clone().unsqueeze_dim::<3>(2); // [B, N, 1]
        let x = Tensor::cat(vec![descs, self.point_codes(points, &point_mask)], 2);
        // Padded keypoints are never attended to: a large negative bias on their columns.
        let key_bias = (mask.clone() - 1.0).mul_scalar(1e9).unsqueeze_dim::<3>(1);
        let x = self.atten1.forward(
            x,
            key_bias.clone(),
            &point_mask,
            self.alpha,
            self.batch_statistics,
        );
        let x = self
            .atten2
            .forward(x, key_bias, &point_mask, self.alpha, self.batch_statistics);
        let x = relu(self.tran1.forward(x));
        let d = relu(
            self.feature_encoder2
                .forward(relu(self.feature_encoder1.forward(x.clone()))),
        );
        let l = relu(
            self.location_encoder2
                .forward(relu(self.location_encoder1.forward(x))),
        );
        let pooled = (l * d * mask.unsqueeze_dim::<3>(2))
            .sum_dim(1)
            .reshape([b, self.output_dim()]);
        l2_normalize(self.feature_encoder3.forward(pooled), 1)
    }

    /// Encode many objects, each `(positions N x 2, descriptors N x D)` row-major, `N >= 1`
    /// (within [`GcnConfig::max_points`] when it is set).
    pub fn encode(&self, objects: &[(&[f32], &[f32])], device: &Device) -> Result<Tensor<2>> {
        let d = self.descriptor_dim();
        for (i, (p, x)) in objects.iter().enumerate() {
            if p.is_empty() || p.len() % 2 != 0 || x.len() != p.len() / 2 * d {
                return Err(ModelError::Input(format!(
                    "object {i}: expected N x 2 positions and N x {d} descriptors with N >= 1, found {} and {} values",
                    p.len(),
                    x.len()
                )));
            }
        }
        if objects.is_empty() {
            return Ok(Tensor::zeros([0, self.output_dim()], device));
        }
        let kept: Vec<Vec<usize>> = objects
            .iter()
            .map(|(p, _)| kept_keypoints(p.len() / 2, self.max_points))
            .collect();
        let mut order: Vec<usize> = (0..objects.len()).collect();
        order.sort_by_key(|&i| kept[i].len());
        let mut parts = Vec::new();
        for chunk in crate::nn::padded_chunks(&order, |i| kept[i].len(), 64) {
            let n = chunk.iter().map(|&i| kept[i].len()).max().unwrap_or(1);
            let c = chunk.len();
            let (mut pts, mut ds, mut mask) =
                (vec![0.0; c * n * 2], vec![0.0; c * n * d], vec![0.0; c * n]);
            for (row, &i) in chunk.iter().enumerate() {
                let (p, x) = objects[i];
                for (slot, &k) in kept[i].iter().enumerate() {
                    let at = row * n + slot;
                    pts[2 * at..2 * at + 2].copy_from_slice(&p[2 * k..2 * k + 2]);
                    ds[d * at..d * (at + 1)].copy_from_slice(&x[d * k..d * (k + 1)]);
                    mask[at] = 1.0;
                }
            }
            parts.push(self.forward(
                tensor_from(pts, [c, n, 2], device),
                tensor_from(ds, [c, n, d], device),
                tensor_from(mask, [c, n], device),
            ));
        }
        Ok(crate::nn::unsort_rows(parts, &order, device))
    }
}

impl GcnConfig {
    /// This configuration with its widths read off the release's keys (alpha is kept).
    pub(crate) fn infer_from_state(&self, state: &StateDict) -> Result<GcnConfig> {
        let pe = |i: usize| rows(state, &format!("points_encoder.point_encoder{i}.weight"));
        let tran1 = rows(state, "gcn.tran1.weight")?;
        let points = pe(6)?;
        Ok(GcnConfig {
            descriptor_dim: tran1.saturating_sub(points),
            points_encoder_dims: vec![2, pe(0)?, pe(3)?, points],
            hidden_dim: rows(state, "gcn.atten1.merge.weight")?,
            nheads: count(state, "gcn.atten1.attention_", "tranq.weight"),
            nout: rows(state, "gcn.sparsification.feature_encoder3.weight")?,
            alpha: self.alpha,
            max_points: self.max_points,
            batch_statistics: self.batch_statistics,
            positions: self.positions,
        })
    }
}

impl Checkpoint for Gcn {
    const KIND: Kind = Kind::Gcn;
    type Config = GcnConfig;

    /// The release's keys.
    fn to_state(&self) -> StateDict {
        let mut s = StateDict::default();
        for (k, l) in [0, 3, 6].iter().zip(&self.points_linear) {
            linear_to_state(&mut s, &format!("points_encoder.point_encoder{k}"), l);
        }
        for (k, bn) in [1, 4].iter().zip(&self.points_bn) {
            bn_to_state(&mut s, &format!("points_encoder.point_encoder{k}"), bn);
        }
        self.atten1.to_state(&mut s, "gcn.atten1");
        self.atten2.to_state(&mut s, "gcn.atten2");
        linear_to_state(&mut s, "gcn.tran1", &self.tran1);
        for (name, l) in [
            ("feature_encoder1", &self.feature_encoder1),
            ("feature_encoder2", &self.feature_encoder2),
            ("feature_encoder3", &self.feature_encoder3),
            ("location_encoder1", &self.location_encoder1),
            ("location_encoder2", &self.location_encoder2),
        ] {
            linear_to_state(&mut s, &format!("gcn.sparsification.{name}"), l);
        }
        s
    }

    /// The configuration this module was built with, read off its layers.
    fn config(&self) -> GcnConfig {
        let out = |l: &Linear| l.weight.dims()[1];
        let mut points = vec![2];
        points.extend(self.points_linear.iter().map(out));
        GcnConfig {
            descriptor_dim: self.descriptor_dim(),
            points_encoder_dims: points,
            hidden_dim: out(&self.atten1.merge),
            nheads: self.atten1.heads.len(),
            nout: self.output_dim(),
            alpha: self.alpha,
            max_points: self.max_points,
            batch_statistics: self.batch_statistics,
            positions: self.positions,
        }
    }

    fn infer_config(state: &StateDict) -> Result<GcnConfig> {
        GcnConfig::new().infer_from_state(state)
    }

    fn from_state(config: &GcnConfig, state: &StateDict, device: &Device) -> Result<Gcn> {
        config.init_from_state(state, device)
    }
}
