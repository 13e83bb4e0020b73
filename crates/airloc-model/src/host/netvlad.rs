//! NetVLAD on host buffers, the CPU backends' inference engine: what
//! [`NetVlad::forward`](crate::netvlad::NetVlad::forward) computes (paper eq. 1, REFERENCE.md
//! section 1), each object at its own length (no padding, no mask), the soft assignment of every
//! keypoint of every object in one GEMM and each object's residual sums in one more.

use rayon::prelude::*;

use crate::host::{Threads, View, dot, matmul, product, widest};
use crate::netvlad::NetVlad;
use crate::nn::to_vec;

/// A NetVLAD's weights as host vectors.
#[derive(Debug, Clone)]
pub(crate) struct HostNetVlad {
    /// The soft assignment's `[D, K]` weight and `[K]` bias.
    weight: Vec<f32>,
    bias: Vec<f32>,
    /// `[K, D]`.
    centroids: Vec<f32>,
    k: usize,
    d: usize,
}

/// `x / sqrt(max(|x|², 1e-24))`, burn's [`crate::nn::l2_normalize`] on one row.
#[inline(always)]
fn normalize(x: &mut [f32]) {
    let norm = dot(x, x).max(1e-24).sqrt();
    x.iter_mut().for_each(|v| *v /= norm);
}

impl HostNetVlad {
    pub(crate) fn from_netvlad(model: &NetVlad) -> HostNetVlad {
        let (k, d) = model.dims();
        let bias = match &model.assign.bias {
            Some(b) => to_vec(b.val()),
            None => vec![0.0; k],
        };
        HostNetVlad {
            weight: to_vec(model.assign.weight.val()),
            bias,
            centroids: to_vec(model.centroids.val()),
            k,
            d,
        }
    }

    /// `[objects, K·D]`, unit rows: each object an `N_i x D` row-major slice, `N_i >= 1` (the
    /// caller checks).
    pub fn encode(&self, objects: &[&[f32]]) -> Vec<f32> {
        let (k, d) = (self.k, self.d);
        let mut out = vec![0.0f32; objects.len() * k * d];
        // Object by object, each on one thread: its descriptors are read where they lie (not
        // copied into one matrix of every keypoint) and its assignments stay in cache.
        out.par_chunks_exact_mut(k * d)
            .zip(objects.par_iter())
            .for_each(|(v, o)| {
                let assign = self.assignments(o);
                object(self, o, &assign, v)
            });
        out
    }

    /// `a = softmax_c(W d_i + b)` for each row `d_i` of `descs`, `[N, K]`.
    fn assignments(&self, descs: &[f32]) -> Vec<f32> {
        let (k, d) = (self.k, self.d);
        let n = descs.len() / d;
        let mut assign = product(
            View::new(descs, n, d),
            View::new(&self.weight, d, k),
            Threads::One,
        );
        softmax_rows(&mut assign, &self.bias);
        assign
    }
}

/// `e^x` for `x <= 0` (a softmax's logits less their largest) in plain multiplies and adds, so
/// that a loop of them goes eight lanes at once and gives the same bits on every CPU: Cephes'
/// `expf` (the exponent by rounding `x log₂e`, the rest by Cody and Waite's two-part ln 2 and a
/// degree-5 polynomial), within 1 ulp of e^x; 0 below -87, where e^x is under 1.7e-38, no weight
/// beside the row's largest (1).
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    // 1.5 · 2^23: adding it rounds to an integer, which its low bits then hold.
    const SHIFT: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_2e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    let two_n = f32::from_bits(((t.to_bits() as i32 - SHIFT.to_bits() as i32 + 127) << 23) as u32);
    if x < -87.0 { 0.0 } else { y * two_n }
}

/// Each row of `assign` (`[N, K]`) to `softmax(row + bias)`: the largest and the sum in eight
/// lanes, the exponentials by [`exp_nonpositive`].
#[inline(always)]
fn softmax_rows_inline(assign: &mut [f32], bias: &[f32]) {
    const L: usize = 8;
    for row in assign.chunks_exact_mut(bias.len()) {
        row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
        let mut top = [f32::NEG_INFINITY; L];
        let mut lanes = row.chunks_exact(L);
        for c in &mut lanes {
            top.iter_mut().zip(c).for_each(|(t, &v)| *t = t.max(v));
        }
        let max = lanes
            .remainder()
            .iter()
            .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        let max = top.iter().fold(max, |m, &v| m.max(v));
        row.iter_mut().for_each(|v| *v = exp_nonpositive(*v - max));
        let mut sums = [0.0f32; L];
        let mut lanes = row.chunks_exact(L);
        for c in &mut lanes {
            sums.iter_mut().zip(c).for_each(|(s, &v)| *s += v);
        }
        let sum = sums.iter().sum::<f32>() + lanes.remainder().iter().sum::<f32>();
        row.iter_mut().for_each(|v| *v /= sum);
    }
}

widest! {
    /// [`softmax_rows_inline`] at the CPU's widest vectors.
    fn softmax_rows(assign: &mut [f32], bias: &[f32]) -> () = softmax_rows_inline;
}

/// One object's `V[c] = Σ_i a_c(d_i) (d_i - m) + (Σ_i a_c(d_i)) (m - x_c)` about its mean `m`
/// (the form [`NetVlad::forward`] uses, whose parts are differences of nearby vectors), each
/// row to unit length, then the whole twice, into `v`.
#[inline(always)]
fn object_inline(host: &HostNetVlad, descs: &[f32], assign: &[f32], v: &mut [f32]) {
    let (k, d) = (host.k, host.d);
    let n = descs.len() / d;
    let mut mean = vec![0.0f32; d];
    for row in descs.chunks_exact(d) {
        mean.iter_mut().zip(row).for_each(|(m, x)| *m += x);
    }
    mean.iter_mut().for_each(|m| *m /= n.max(1) as f32);
    let mut centred = descs.to_vec();
    for row in centred.chunks_exact_mut(d) {
        row.iter_mut().zip(&mean).for_each(|(x, m)| *x -= m);
    }
    // spread = Aᵀ C, [K, D].
    matmul(
        v,
        d,
        View::new(assign, n, k).t(),
        View::new(&centred, n, d),
        false,
        Threads::One,
    );
    let mut mass = vec![0.0f32; k];
    for row in assign.chunks_exact(k) {
        mass.iter_mut().zip(row).for_each(|(s, a)| *s += a);
    }
    for ((row, x), &s) in v
        .chunks_exact_mut(d)
        .zip(host.centroids.chunks_exact(d))
        .zip(&mass)
    {
        for ((r, &m), &c) in row.iter_mut().zip(&mean).zip(x) {
            *r += s * (m - c);
        }
        normalize(row);
    }
    normalize(v);
    normalize(v);
}

widest! {
    /// [`object_inline`] at the CPU's widest vectors.
    fn object(host: &HostNetVlad, descs: &[f32], assign: &[f32], v: &mut [f32]) -> () = object_inline;
}

#[cfg(test)]
mod tests {
    use crate::netvlad::NetVladConfig;
    use crate::nn::to_vec;
    use crate::{Device, Engine};

    fn objects(sizes: &[usize], d: usize) -> Vec<Vec<f32>> {
        let mut s = 11u64;
        sizes
            .iter()
            .map(|&n| {
                (0..n * d)
                    .map(|_| {
                        s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                        (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
                    })
                    .collect()
            })
            .collect()
    }

    /// The host engine against burn's padded batches, on objects of 1 to 150 keypoints with
    /// the release's widths.
    #[test]
    fn host_encoding_matches_burns_modules() {
        let device = Device::flex();
        let centroids = &objects(&[32], 256)[0];
        let model = NetVladConfig::new()
            .init_from_centroids(centroids, &device)
            .unwrap();
        let o = objects(&[1, 2, 60, 150, 7, 33], 256);
        let refs: Vec<&[f32]> = o.iter().map(Vec::as_slice).collect();
        let host = to_vec(model.encode_on(Engine::Host, &refs, &device).unwrap());
        let burn = to_vec(model.encode_on(Engine::Burn, &refs, &device).unwrap());
        assert_eq!(host.len(), 6 * 8192);
        let err = crate::parity::max_abs_diff(&host, &burn);
        assert!(err < 2e-6, "{err}");
    }

    /// The polynomial exponential within 1 ulp of f64's e^x, rounded, over a softmax's range
    /// (and 0 below -87).
    #[test]
    fn the_exponential_is_within_an_ulp() {
        let mut worst = 0u32;
        for i in 0..=2_000_000 {
            let x = -87.0 * i as f32 / 2_000_000.0;
            let e = (x as f64).exp() as f32;
            worst = worst.max(super::exp_nonpositive(x).to_bits().abs_diff(e.to_bits()));
        }
        assert!(worst <= 1, "{worst} ulp");
        assert_eq!(super::exp_nonpositive(-87.5), 0.0);
        assert_eq!(super::exp_nonpositive(0.0), 1.0);
    }

    /// Softmax rows of 5, 32 and 33 clusters (no eight-lane block, whole blocks, a tail) against
    /// the f64 definition, logits spread wide enough that some weights are 0.
    #[test]
    fn softmax_rows_match_the_definition_at_any_width() {
        for k in [5usize, 32, 33] {
            let bias: Vec<f32> = (0..k).map(|c| (c as f32 * 0.37).sin()).collect();
            let logits: Vec<f32> = (0..7 * k).map(|i| (i as f32 * 1.31).cos() * 60.0).collect();
            let mut got = logits.clone();
            super::softmax_rows(&mut got, &bias);
            for (row, out) in logits.chunks(k).zip(got.chunks(k)) {
                // The logits less their max as f32 has them; the rest in f64.
                let z: Vec<f32> = row.iter().zip(&bias).map(|(&v, &b)| v + b).collect();
                let max = z.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                let e: Vec<f64> = z.iter().map(|&v| ((v - max) as f64).exp()).collect();
                let sum: f64 = e.iter().sum();
                for (&e, &o) in e.iter().zip(out) {
                    // Relative to the weight, or absolute where e^x is flushed below e^-87.
                    let want = e / sum;
                    let tol = 1e-6 * want + 2e-38;
                    assert!((o as f64 - want).abs() <= tol, "{k}: {o} against {want}");
                }
                let total: f32 = out.iter().sum();
                assert!((total - 1.0).abs() < 1e-6, "{k}: rows sum to {total}");
            }
        }
    }

    /// On an autodiff device the encoding carries gradients (burn's modules run there).
    #[test]
    fn encoding_on_an_autodiff_device_is_differentiable() {
        let device = Device::flex().autodiff();
        let centroids = &objects(&[32], 256)[0];
        let model = NetVladConfig::new()
            .init_from_centroids(centroids, &device)
            .unwrap();
        let o = objects(&[5, 9], 256);
        let refs: Vec<&[f32]> = o.iter().map(Vec::as_slice).collect();
        let grads = model.encode(&refs, &device).unwrap().sum().backward();
        let g = model.centroids.val().grad(&grads).map(to_vec).unwrap();
        assert!(g.iter().any(|v| *v != 0.0));
    }
}
