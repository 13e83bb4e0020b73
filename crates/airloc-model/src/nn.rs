//! Small building blocks shared by the modules, each matching one torch function exactly.

use burn::module::{Param, RunningState};
use burn::nn::{BatchNorm, Linear, LinearConfig};
use burn::tensor::{Device, Tensor, TensorData};

use crate::Result;
use crate::state::StateDict;

/// `torch.nn.functional.normalize(x, p=2, dim)`: `x / max(|x|, 1e-12)`, written
/// `sqrt(max(|x|², 1e-24))` so that a zero row (an empty NetVLAD cluster) has a zero gradient, as
/// in torch, instead of `0 · ∞`.
pub fn l2_normalize<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    let norm = x.clone().square().sum_dim(dim).clamp_min(1e-24).sqrt();
    x.div(norm)
}

/// Build a burn `Linear` from torch keys `<prefix>.weight` `[out, in]` and `<prefix>.bias`.
pub(crate) fn linear_from_state(
    state: &StateDict,
    prefix: &str,
    d_in: usize,
    d_out: usize,
    bias: bool,
    device: &Device,
) -> Result<Linear> {
    let weight = state.linear_weight(&format!("{prefix}.weight"), d_in, d_out, device)?;
    let bias = if bias {
        Some(Param::from_tensor(state.tensor(
            &format!("{prefix}.bias"),
            [d_out],
            device,
        )?))
    } else {
        None
    };
    Ok(Linear {
        weight: Param::from_tensor(weight),
        bias,
    })
}

/// Write a burn `Linear` under torch keys.
pub(crate) fn linear_to_state(state: &mut StateDict, prefix: &str, linear: &Linear) {
    state.insert_linear_weight(format!("{prefix}.weight"), linear.weight.val());
    if let Some(b) = &linear.bias {
        state.insert(format!("{prefix}.bias"), b.val());
    }
}

/// A fresh `Linear` with torch's default initialisation bounds.
pub(crate) fn linear(d_in: usize, d_out: usize, bias: bool, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out).with_bias(bias).init(device)
}

/// Row-major f32 data as a tensor.
pub fn tensor_from<const D: usize>(
    data: Vec<f32>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D> {
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// Read a tensor back as row-major f32.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    // Into, not to: the data's buffer becomes the vector where it can, rather than a copy.
    t.into_data().try_into_vec_as::<f32>().unwrap_or_default()
}

/// Consecutive groups of `order` (sorted by ascending length) to pad and run together: at most
/// `max` objects each, and the padded rows (count x longest) at most 1/8 above the real rows,
/// so that padding costs little while most groups stay large.
pub(crate) fn padded_chunks<'a>(
    order: &'a [usize],
    len: impl Fn(usize) -> usize,
    max: usize,
) -> Vec<&'a [usize]> {
    let mut chunks = Vec::new();
    let (mut start, mut real) = (0, 0);
    for (at, &i) in order.iter().enumerate() {
        let n = len(i);
        let count = at - start + 1;
        if count > 1 && (count > max || 8 * count * n > 9 * (real + n)) {
            chunks.push(&order[start..at]);
            (start, real) = (at, 0);
        }
        real += n;
    }
    if start < order.len() {
        chunks.push(&order[start..]);
    }
    chunks
}

/// Rows computed in `order` (chunks of a length-sorted batch), concatenated and put back in the
/// callers' order: row `order[k]` of the result is row `k` of the concatenation.
pub(crate) fn unsort_rows(parts: Vec<Tensor<2>>, order: &[usize], device: &Device) -> Tensor<2> {
    let sorted = Tensor::cat(parts, 0);
    let mut inverse = vec![0i64; order.len()];
    for (pos, &i) in order.iter().enumerate() {
        inverse[i] = pos as i64;
    }
    let index =
        Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(inverse, [order.len()]), device);
    sorted.select(0, index)
}

/// A BatchNorm from its four tensors (torch eps 1e-5, momentum 0.1).
pub(crate) fn batch_norm(
    gamma: Tensor<1>,
    beta: Tensor<1>,
    mean: Tensor<1>,
    var: Tensor<1>,
) -> BatchNorm {
    BatchNorm {
        gamma: Param::from_tensor(gamma),
        beta: Param::from_tensor(beta),
        training: Param::from_bool(true),
        running_mean: RunningState::new(mean),
        running_var: RunningState::new(var),
        momentum: 0.1,
        epsilon: 1e-5,
    }
}

/// A BatchNorm from torch keys `<prefix>.{weight,bias,running_mean,running_var}`.
pub(crate) fn bn_from_state(
    s: &StateDict,
    prefix: &str,
    n: usize,
    device: &Device,
) -> Result<BatchNorm> {
    let t = |k: &str| s.tensor(&format!("{prefix}.{k}"), [n], device);
    Ok(batch_norm(
        t("weight")?,
        t("bias")?,
        t("running_mean")?,
        t("running_var")?,
    ))
}

/// A BatchNorm at identity: gamma 1, beta 0, running mean 0, variance 1.
pub(crate) fn fresh_bn(n: usize, device: &Device) -> BatchNorm {
    batch_norm(
        Tensor::ones([n], device),
        Tensor::zeros([n], device),
        Tensor::zeros([n], device),
        Tensor::ones([n], device),
    )
}

#[cfg(test)]
mod tests {
    use super::padded_chunks;

    #[test]
    fn padded_chunks_cover_the_order_within_the_padding_bound() {
        // Lengths of a skewed object population, sorted as the encoders sort them.
        let mut lens: Vec<usize> = (0..300)
            .map(|i| 4 + (i * i * 7919) % 500 / (1 + i % 9))
            .collect();
        lens.sort();
        let order: Vec<usize> = (0..lens.len()).collect();
        let chunks = padded_chunks(&order, |i| lens[i], 64);
        let joined: Vec<usize> = chunks.iter().flat_map(|c| c.iter().copied()).collect();
        assert_eq!(joined, order, "every object once, in order");
        let (mut padded, mut real) = (0, 0);
        for c in &chunks {
            assert!(!c.is_empty() && c.len() <= 64);
            let longest = lens[*c.last().unwrap()];
            let sum: usize = c.iter().map(|&i| lens[i]).sum();
            assert!(c.len() == 1 || 8 * c.len() * longest <= 9 * sum, "{c:?}");
            (padded, real) = (padded + c.len() * longest, real + sum);
        }
        // Far fewer groups than objects: the bound still lets most groups grow.
        assert!(chunks.len() < order.len() / 3, "{} groups", chunks.len());
        assert!(padded * 8 <= real * 9);
        // One chunk of 64 would have padded far more.
        let fixed: usize = order
            .chunks(64)
            .map(|c| c.len() * lens[*c.last().unwrap()])
            .sum();
        assert!(fixed > padded, "{fixed} vs {padded}");
    }
}
