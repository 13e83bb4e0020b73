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
pub struct HostNetVlad {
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
    pub fn from_netvlad(model: &NetVlad) -> HostNetVlad {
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
        for row in assign.chunks_exact_mut(k) {
            row.iter_mut().zip(&self.bias).for_each(|(v, b)| *v += b);
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            // Below -104 the exponential is 0 in f32; libm's underflow path is slow to say so.
            row.iter_mut().for_each(|v| {
                let x = *v - max;
                *v = if x < -104.0 { 0.0 } else { x.exp() }
            });
            let sum: f32 = row.iter().sum();
            row.iter_mut().for_each(|v| *v /= sum);
        }
        assign
    }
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
