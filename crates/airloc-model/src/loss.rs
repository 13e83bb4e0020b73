//! The room-matching loss that trains the geometry module (REFERENCE.md section 4).

use burn::tensor::Tensor;
use burn::tensor::activation::relu;

/// Margins of the room-matching loss; the default is the release's, 1.0 and 0.2 (the paper's ζ),
/// and every default elsewhere is this one.
#[derive(Debug, Clone, Copy)]
pub struct Margins {
    pub positive: f64,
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
