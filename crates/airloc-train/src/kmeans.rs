//! NetVLAD without the release's weights: k-means over database descriptors, then the
//! release's initialisation from the centroids (REFERENCE.md section 1).

use airloc_data::scene::SceneData;
use airloc_model::nn::tensor_from;
use airloc_model::{NetVlad, NetVladConfig};
use burn::tensor::{Device, Tensor};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};

use crate::{Result, TrainError};

/// Settings of the k-means initialisation.
#[derive(Debug, Clone, Copy)]
pub struct KMeans {
    /// Clusters (NetVLAD's K).
    pub clusters: usize,
    /// Descriptors sampled from the database images (all of them if fewer).
    pub samples: usize,
    /// Lloyd iterations.
    pub iterations: usize,
    /// The seed of the sampling and the first centroids.
    pub seed: u64,
}

impl Default for KMeans {
    fn default() -> Self {
        KMeans {
            clusters: 32,
            samples: 50_000,
            iterations: 25,
            seed: 0,
        }
    }
}

/// Up to `samples` descriptors (row-major `N x 256`) of the first `k` database images of every
/// room, drawn without replacement, deterministic in `seed`.
pub fn sample_descriptors(scenes: &[SceneData], k: usize, samples: usize, seed: u64) -> Vec<f32> {
    let all: Vec<&[f32]> = scenes
        .iter()
        .flat_map(|s| &s.rooms)
        .flat_map(|r| r.images.iter().filter(|(id, _)| (*id as usize) < k))
        .flat_map(|(_, img)| &img.objects)
        .flat_map(|o| o.descs.chunks_exact(256))
        .collect();
    let mut index: Vec<usize> = (0..all.len()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = samples.min(all.len());
    for i in 0..n {
        let j = rng.random_range(i..all.len());
        index.swap(i, j);
    }
    index[..n]
        .iter()
        .flat_map(|&i| all[i].iter().copied())
        .collect()
}

/// Index of the nearest centroid of every row, by `|x|² - 2 x·c + |c|²` in one product.
fn assign(x: &Tensor<2>, c: &[f32], k: usize, d: usize, device: &Device) -> Vec<usize> {
    let c = tensor_from(c.to_vec(), [k, d], device);
    let cn = c.clone().square().sum_dim(1).transpose(); // [1, K]
    let dist = cn - x.clone().matmul(c.transpose()).mul_scalar(2.0); // |x|² is constant per row
    let [n, _] = x.dims();
    let idx = dist.argmin(1).reshape([n]);
    idx.into_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .unwrap_or_default()
        .into_iter()
        .map(|v| v as usize)
        .collect()
}

/// Centroids (`clusters x 256`, row-major) by k-means++ seeding and Lloyd iterations.
pub(crate) fn kmeans(descs: &[f32], settings: KMeans, device: &Device) -> Result<Vec<f32>> {
    let (k, d) = (settings.clusters, 256);
    let n = descs.len() / d;
    if n < k {
        return Err(TrainError::Config(format!(
            "k-means needs at least {k} descriptors, the database images hold {n}"
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed ^ 0x6b6d65616e73);
    let row = |i: usize| &descs[i * d..(i + 1) * d];
    let dist2 = |a: &[f32], b: &[f32]| -> f64 {
        a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum()
    };
    // k-means++: each next centroid drawn with probability proportional to D².
    let mut centroids: Vec<f32> = row(rng.random_range(0..n)).to_vec();
    let mut best: Vec<f64> = (0..n).map(|i| dist2(row(i), &centroids[..d])).collect();
    for c in 1..k {
        let total: f64 = best.iter().sum();
        let mut target = rng.random_range(0.0..1.0) * total;
        let mut pick = n - 1;
        for (i, b) in best.iter().enumerate() {
            target -= b;
            if target <= 0.0 {
                pick = i;
                break;
            }
        }
        centroids.extend_from_slice(row(pick));
        for (i, b) in best.iter_mut().enumerate() {
            *b = b.min(dist2(row(i), &centroids[c * d..(c + 1) * d]));
        }
    }
    let x = tensor_from(descs.to_vec(), [n, d], device);
    for _ in 0..settings.iterations {
        let labels = assign(&x, &centroids, k, d, device);
        let mut sums = vec![0.0f64; k * d];
        let mut counts = vec![0usize; k];
        for (i, &l) in labels.iter().enumerate() {
            counts[l] += 1;
            for (s, v) in sums[l * d..(l + 1) * d].iter_mut().zip(row(i)) {
                *s += *v as f64;
            }
        }
        for c in 0..k {
            if counts[c] > 0 {
                for j in 0..d {
                    centroids[c * d + j] = (sums[c * d + j] / counts[c] as f64) as f32;
                }
            }
        }
    }
    Ok(centroids)
}

/// A NetVLAD with the release's initialisation from k-means centroids of `scenes`' database
/// descriptors.
pub fn init_netvlad(
    scenes: &[SceneData],
    k_images: usize,
    settings: KMeans,
    device: &Device,
) -> Result<NetVlad> {
    let descs = sample_descriptors(scenes, k_images, settings.samples, settings.seed);
    let centroids = kmeans(&descs, settings, device)?;
    let config = NetVladConfig::new().with_clusters(settings.clusters);
    Ok(config.init_from_centroids(&centroids, device)?)
}
