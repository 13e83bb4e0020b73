//! The room-matching loss that trains the geometry module (REFERENCE.md section 4): on burn's
//! tensors (autodiff differentiates it) and on host buffers with its gradient by hand (the host
//! engine), side by side and tested against each other.

use burn::tensor::Tensor;
use burn::tensor::activation::relu;

/// Margins of the room-matching loss; the default is the release's, 1.0 and 0.2 (the paper's ζ),
/// and every default elsewhere is this one.
#[derive(Debug, Clone, Copy)]
pub struct Margins {
    /// A true room's score is pushed up to this.
    pub positive: f64,
    /// Another room's score is pushed down to this (the paper's ζ).
    pub negative: f64,
}

impl Default for Margins {
    fn default() -> Self {
        Self {
            positive: 1.0,
            negative: 0.2,
        }
    }
}

/// The room-matching loss `L_r` (paper eq. 10, with the release's positive margin).
/// `S = ref · ancᵀ`; `sum(C relu(m⁺ - S)) / sum(C) + sum((1-C) relu(S - m⁻)) / sum(1-C)`,
/// a part with an empty mask counting 0. `reference` `[R, D]`, `anchor` `[Q, D]` (unit rows),
/// `conns` `[R, Q]` with 1 where query q is of room r. Returns a one-element tensor.
pub fn room_matching_loss(
    reference: Tensor<2>,
    anchor: Tensor<2>,
    conns: Tensor<2>,
    m: Margins,
) -> Tensor<1> {
    let s = reference.matmul(anchor.transpose());
    let negatives = conns.clone().neg().add_scalar(1.0);
    let pos = (conns.clone() * relu(s.clone().neg().add_scalar(m.positive))).sum();
    let neg = (negatives.clone() * relu(s.sub_scalar(m.negative))).sum();
    // With a binary mask, max(count, 1) is the count, or 1 where the numerator is 0 anyway.
    pos / conns.sum().clamp_min(1.0) + neg / negatives.sum().clamp_min(1.0)
}

/// [`room_matching_loss`] on host buffers, the host engine's (paper eq. 10) of
/// `reference` `[R, D]` against `anchor` `[Q, D]` with `conns` `[R, Q]`, and its gradient with
/// respect to both (`[R, D]` then `[Q, D]`, one buffer).
pub fn room_matching_loss_and_gradient(
    reference: &[f32],
    anchor: &[f32],
    conns: &[f32],
    dim: usize,
    m: Margins,
) -> (f32, Vec<f32>) {
    let (r, q) = (reference.len() / dim, anchor.len() / dim);
    let (mp, mn) = (m.positive as f32, m.negative as f32);
    let positives: f32 = conns.iter().sum();
    let negatives: f32 = conns.iter().map(|c| 1.0 - c).sum();
    let (cp, cn) = (positives.max(1.0), negatives.max(1.0));
    let (mut pos, mut neg) = (0.0f32, 0.0f32);
    let mut ds = vec![0.0f32; r * q];
    for i in 0..r {
        let ri = &reference[i * dim..(i + 1) * dim];
        for j in 0..q {
            let s: f32 = ri
                .iter()
                .zip(&anchor[j * dim..(j + 1) * dim])
                .map(|(a, b)| a * b)
                .sum();
            let c = conns[i * q + j];
            // As torch's relu, a NaN similarity makes the loss NaN.
            if s.is_nan() {
                pos = f32::NAN;
            }
            if mp - s > 0.0 {
                pos += c * (mp - s);
                ds[i * q + j] -= c / cp;
            }
            if s - mn > 0.0 {
                neg += (1.0 - c) * (s - mn);
                ds[i * q + j] += (1.0 - c) / cn;
            }
        }
    }
    let mut grad = vec![0.0f32; (r + q) * dim];
    let (dref, danc) = grad.split_at_mut(r * dim);
    for i in 0..r {
        for j in 0..q {
            let d = ds[i * q + j];
            if d == 0.0 {
                continue;
            }
            let (ri, aj) = (
                &reference[i * dim..(i + 1) * dim],
                &anchor[j * dim..(j + 1) * dim],
            );
            dref[i * dim..(i + 1) * dim]
                .iter_mut()
                .zip(aj)
                .for_each(|(g, a)| *g += d * a);
            danc[j * dim..(j + 1) * dim]
                .iter_mut()
                .zip(ri)
                .for_each(|(g, a)| *g += d * a);
        }
    }
    (pos / cp + neg / cn, grad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{tensor_from, to_vec};
    use burn::tensor::Device;

    #[test]
    fn the_loss_and_its_gradient_match_burns() {
        let device = Device::flex().autodiff();
        let (r, q, d) = (3, 4, 5);
        let unit = |n: usize, seed: usize| -> Vec<f32> {
            let mut v: Vec<f32> = (0..n * d)
                .map(|i| ((i * 7 + seed * 13) % 17) as f32 - 8.0)
                .collect();
            for row in v.chunks_exact_mut(d) {
                let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
                row.iter_mut().for_each(|x| *x /= norm);
            }
            v
        };
        let (reference, anchor) = (unit(r, 1), unit(q, 2));
        let conns: Vec<f32> = (0..r * q).map(|i| (i % 5 == 0) as u8 as f32).collect();
        let (loss, grad) =
            room_matching_loss_and_gradient(&reference, &anchor, &conns, d, Margins::default());
        let rt = tensor_from(reference.clone(), [r, d], &device).require_grad();
        let at = tensor_from(anchor.clone(), [q, d], &device).require_grad();
        let l = room_matching_loss(
            rt.clone(),
            at.clone(),
            tensor_from(conns.clone(), [r, q], &device),
            Margins::default(),
        );
        let want = to_vec(l.clone())[0];
        let g = l.backward();
        let mut want_grad = to_vec(rt.grad(&g).unwrap());
        want_grad.extend(to_vec(at.grad(&g).unwrap()));
        assert!((loss - want).abs() < 1e-6, "{loss} {want}");
        assert!(crate::parity::max_abs_diff(&grad, &want_grad) < 1e-6);

        let mut broken = anchor.clone();
        broken[3] = f32::NAN;
        let (nan, _) =
            room_matching_loss_and_gradient(&reference, &broken, &conns, d, Margins::default());
        assert!(nan.is_nan());
    }
}
