//! SuperPoint on the host engine: the release's network as [`super::conv`] runs it.

use burn::nn::BatchNorm;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;

use super::conv::{Epilogue, HostConv, Padded};
use crate::superpoint::{POOL_AFTER, Preprocessed, SuperPoint};

/// SuperPoint with its weights on the host, in the form [`super::conv`] runs: each convolution
/// one GEMM per tile with bias, ReLU and pooling fused, the two heads' 3 x 3 convolutions one
/// 512-wide convolution, and each head's two batch norms folded into its 1 x 1 convolution
/// (exact in real arithmetic: the release's order is conv, ReLU, BN, conv, BN).
#[derive(Debug, Clone)]
pub struct HostSuperPoint {
    /// The seven VGG convolutions; ReLU follows each, pooling those of [`POOL_AFTER`].
    pub vgg: Vec<HostConv>,
    /// `convPa` and `convDa` stacked: 256 point channels, then 256 descriptor channels.
    pub heads: HostConv,
    /// `bnPb(convPb(bnPa(.)))` as one 1 x 1 convolution.
    pub points: HostConv,
    /// `bnDb(convDb(bnDa(.)))` as one 1 x 1 convolution.
    pub descriptors: HostConv,
}

/// A batch norm in evaluation mode as `scale * x + shift` per channel.
fn bn_affine(bn: &BatchNorm) -> (Vec<f64>, Vec<f64>) {
    let v =
        |t: Tensor<1>| -> Vec<f64> { crate::nn::to_vec(t).into_iter().map(f64::from).collect() };
    let (gamma, beta) = (v(bn.gamma.val()), v(bn.beta.val()));
    let (mean, var) = (v(bn.running_mean.value()), v(bn.running_var.value()));
    let scale: Vec<f64> = gamma
        .iter()
        .zip(&var)
        .map(|(g, v)| g / (v + bn.epsilon).sqrt())
        .collect();
    let shift = beta
        .iter()
        .zip(mean.iter().zip(&scale))
        .map(|(b, (m, s))| b - m * s)
        .collect();
    (scale, shift)
}

fn host_conv(c: &Conv2d) -> HostConv {
    let [c_out, c_in, k, _] = c.weight.dims();
    HostConv {
        c_in,
        c_out,
        k,
        weight: crate::nn::to_vec(c.weight.val()),
        bias: c
            .bias
            .as_ref()
            .map(|b| crate::nn::to_vec(b.val()))
            .unwrap_or_else(|| vec![0.0; c_out]),
    }
}

/// `bn_after(conv(bn_before(x)))` as one 1 x 1 convolution.
fn fold_pointwise(bn_before: &BatchNorm, conv: &Conv2d, bn_after: &BatchNorm) -> HostConv {
    let c = host_conv(conv);
    let (s_in, t_in) = bn_affine(bn_before);
    let (s_out, t_out) = bn_affine(bn_after);
    let mut weight = Vec::with_capacity(c.weight.len());
    let mut bias = Vec::with_capacity(c.c_out);
    for o in 0..c.c_out {
        let row = &c.weight[o * c.c_in..(o + 1) * c.c_in];
        let mut b = f64::from(c.bias[o]);
        for (i, &w) in row.iter().enumerate() {
            weight.push((s_out[o] * f64::from(w) * s_in[i]) as f32);
            b += f64::from(w) * t_in[i];
        }
        bias.push((s_out[o] * b + t_out[o]) as f32);
    }
    HostConv { weight, bias, ..c }
}

impl HostSuperPoint {
    /// The host form of `model`'s weights.
    pub fn new(model: &SuperPoint) -> HostSuperPoint {
        let (pa, da) = (host_conv(&model.conv_pa), host_conv(&model.conv_da));
        let heads = HostConv {
            c_in: pa.c_in,
            c_out: pa.c_out + da.c_out,
            k: pa.k,
            weight: [pa.weight, da.weight].concat(),
            bias: [pa.bias, da.bias].concat(),
        };
        HostSuperPoint {
            vgg: model.vgg.iter().map(host_conv).collect(),
            heads,
            points: fold_pointwise(&model.bn_pa, &model.conv_pb, &model.bn_pb),
            descriptors: fold_pointwise(&model.bn_da, &model.conv_db, &model.bn_db),
        }
    }

    /// Descriptor width.
    pub(crate) fn descriptor_dim(&self) -> usize {
        self.descriptors.c_out
    }

    /// The network on one preprocessed image: detector logits `65 x H/8 x W/8` and raw
    /// descriptors `D x H/8 x W/8`, row-major (what [`SuperPoint::forward`] computes).
    pub fn forward(&self, input: &Preprocessed) -> (Vec<f32>, Vec<f32>) {
        let [ph, pw] = input.padded;
        let mut x = Padded::from_chw(&input.data, 3, ph, pw, 1);
        for (i, c) in self.vgg.iter().enumerate() {
            let e = Epilogue {
                relu: true,
                pool: POOL_AFTER.contains(&i),
            };
            x = c.forward(&x, e, 1);
        }
        let heads = self.heads.forward(
            &x,
            Epilogue {
                relu: true,
                pool: false,
            },
            0,
        );
        let semi = self.points.pointwise(&heads, 0);
        let desc_raw = self.descriptors.pointwise(&heads, self.points.c_in);
        (semi, desc_raw)
    }
}
