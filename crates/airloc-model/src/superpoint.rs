//! The release's SuperPoint variant: VGG16 convolutions up to the third pooling, a detector
//! head and a descriptor head (paper section III-A; the network of `points_model.pth`).
//!
//! [`SuperPoint::forward`] is the network in burn and [`crate::host::superpoint::HostSuperPoint::forward`] the same
//! network on host GEMMs (the default on CPU devices); [`Network::extract`] runs either with
//! [`preprocess`], [`detect`] and [`sample_descriptors`], the release's host-side steps around it.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, PaddingConfig2d};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};

use crate::host::superpoint::HostSuperPoint;
use crate::nn::{bn_from_state, l2_normalize};
use crate::state::StateDict;
use crate::{ModelError, Result};

/// Pixels per detector cell (three 2 x 2 poolings).
pub(crate) const CELL: usize = 8;
/// VGG16 `features` indices of the convolutions kept (the file may hold 17..28; unused).
pub const VGG_CONVS: [usize; 7] = [0, 2, 5, 7, 10, 12, 14];
/// A 2 x 2 pooling follows these convolutions (positions in [`VGG_CONVS`]).
pub const POOL_AFTER: [usize; 3] = [1, 3, 6];

/// Widths of the network; the defaults are the release's (VGG16's).
#[derive(Config, Debug)]
pub struct SuperPointConfig {
    /// Output channels of the seven VGG convolutions.
    #[config(default = "vec![64, 64, 128, 128, 256, 256, 256]")]
    pub(crate) vgg_dims: Vec<usize>,
    /// Width of the first convolution of each head.
    #[config(default = 256)]
    pub(crate) head_dim: usize,
    /// Descriptor width.
    #[config(default = 256)]
    pub(crate) descriptor_dim: usize,
}

/// Detection and preprocessing settings; the defaults are the release's.
#[derive(Config, Debug)]
pub struct ExtractOptions {
    /// The shorter side is resized to this...
    #[config(default = 480)]
    pub min_size: usize,
    /// ...unless the longer side would pass this.
    #[config(default = 640)]
    pub max_size: usize,
    /// Keypoint probability threshold.
    #[config(default = 0.15)]
    pub(crate) threshold: f64,
    /// Grid non-maximum suppression radius, in pixels of the resized image.
    #[config(default = 4)]
    pub(crate) nms_radius: usize,
    /// Keypoints this close to the resized image's border are dropped.
    #[config(default = 4)]
    pub(crate) border: usize,
}

/// The network.
#[derive(Module, Debug)]
pub struct SuperPoint {
    /// `pretrained_net.features.{0,2,5,7,10,12,14}`, each followed by a ReLU.
    pub vgg: Vec<Conv2d>,
    /// The encoder's 2 x 2 max pooling.
    pub pool: MaxPool2d,
    /// The detector head's 3 x 3 convolution (`convPa`).
    pub conv_pa: Conv2d,
    /// Its batch norm (`bnPa`).
    pub bn_pa: BatchNorm,
    /// The detector head's 1 x 1 convolution to 65 cells (`convPb`).
    pub conv_pb: Conv2d,
    /// Its batch norm (`bnPb`).
    pub bn_pb: BatchNorm,
    /// The descriptor head's 3 x 3 convolution (`convDa`).
    pub conv_da: Conv2d,
    /// Its batch norm (`bnDa`).
    pub bn_da: BatchNorm,
    /// The descriptor head's 1 x 1 convolution to 256 channels (`convDb`).
    pub conv_db: Conv2d,
    /// Its batch norm (`bnDb`).
    pub bn_db: BatchNorm,
}

/// What the network computes for a batch.
#[derive(Debug, Clone)]
pub struct SuperPointOutput {
    /// Detector logits `[B, 65, H/8, W/8]` (64 cell positions and the dustbin).
    pub semi: Tensor<4>,
    /// Descriptors before upsampling and normalisation, `[B, D, H/8, W/8]`.
    pub desc_raw: Tensor<4>,
}

fn conv(d_in: usize, d_out: usize, k: usize, device: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([d_in, d_out], [k, k])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .init(device)
}

fn conv_from_state(
    s: &StateDict,
    prefix: &str,
    d_in: usize,
    d_out: usize,
    k: usize,
    device: &Device,
) -> Result<Conv2d> {
    let mut c = conv(d_in, d_out, k, device);
    c.weight =
        Param::from_tensor(s.tensor(&format!("{prefix}.weight"), [d_out, d_in, k, k], device)?);
    c.bias = Some(Param::from_tensor(s.tensor(
        &format!("{prefix}.bias"),
        [d_out],
        device,
    )?));
    Ok(c)
}

impl SuperPointConfig {
    fn check(&self) -> Result<()> {
        if self.vgg_dims.len() != VGG_CONVS.len() {
            return Err(ModelError::Input(format!(
                "SuperPoint vgg_dims must list {} widths, found {:?}",
                VGG_CONVS.len(),
                self.vgg_dims
            )));
        }
        Ok(())
    }

    fn last(&self) -> usize {
        self.vgg_dims[VGG_CONVS.len() - 1]
    }

    /// A freshly initialised network (torch's default bounds; BatchNorm at identity statistics).
    pub fn init(&self, device: &Device) -> Result<SuperPoint> {
        self.check()?;
        let mut d_in = 3;
        let vgg = self
            .vgg_dims
            .iter()
            .map(|&d_out| {
                let c = conv(d_in, d_out, 3, device);
                d_in = d_out;
                c
            })
            .collect();
        let (c, h, d) = (self.last(), self.head_dim, self.descriptor_dim);
        let cells = CELL * CELL + 1;
        let bn = |n| crate::nn::fresh_bn(n, device);
        Ok(SuperPoint {
            vgg,
            pool: MaxPool2dConfig::new([2, 2]).init(),
            conv_pa: conv(c, h, 3, device),
            bn_pa: bn(h),
            conv_pb: conv(h, cells, 1, device),
            bn_pb: bn(cells),
            conv_da: conv(c, h, 3, device),
            bn_da: bn(h),
            conv_db: conv(h, d, 1, device),
            bn_db: bn(d),
        })
    }

    /// Build from the release's keys (`pretrained_net.features.<i>`, `convPa`, `bnPa`, ...);
    /// `module.` is already stripped by [`StateDict::load`].
    pub fn init_from_state(&self, state: &StateDict, device: &Device) -> Result<SuperPoint> {
        self.check()?;
        let f = state.scope("pretrained_net.features");
        let mut d_in = 3;
        let mut vgg = Vec::new();
        for (&i, &d_out) in VGG_CONVS.iter().zip(&self.vgg_dims) {
            vgg.push(conv_from_state(&f, &i.to_string(), d_in, d_out, 3, device)?);
            d_in = d_out;
        }
        let (c, h, d) = (self.last(), self.head_dim, self.descriptor_dim);
        let cells = CELL * CELL + 1;
        Ok(SuperPoint {
            vgg,
            pool: MaxPool2dConfig::new([2, 2]).init(),
            conv_pa: conv_from_state(state, "convPa", c, h, 3, device)?,
            bn_pa: bn_from_state(state, "bnPa", h, device)?,
            conv_pb: conv_from_state(state, "convPb", h, cells, 1, device)?,
            bn_pb: bn_from_state(state, "bnPb", cells, device)?,
            conv_da: conv_from_state(state, "convDa", c, h, 3, device)?,
            bn_da: bn_from_state(state, "bnDa", h, device)?,
            conv_db: conv_from_state(state, "convDb", h, d, 1, device)?,
            bn_db: bn_from_state(state, "bnDb", d, device)?,
        })
    }

    /// Widths read off a checkpoint's shapes (a file of another architecture fails on its keys).
    pub(crate) fn infer_from_state(&self, state: &StateDict) -> Result<SuperPointConfig> {
        let out = |key: &str| -> Result<usize> {
            state
                .tensors
                .get(key)
                .and_then(|e| e.shape.first().copied())
                .ok_or_else(|| ModelError::MissingKey {
                    path: state.source.clone(),
                    key: key.to_string(),
                })
        };
        let vgg_dims = VGG_CONVS
            .iter()
            .map(|i| out(&format!("pretrained_net.features.{i}.weight")))
            .collect::<Result<Vec<_>>>()?;
        Ok(SuperPointConfig {
            vgg_dims,
            head_dim: out("convPa.weight")?,
            descriptor_dim: out("convDb.weight")?,
        })
    }
}

impl SuperPoint {
    /// Read a checkpoint (`.pth` with or without `module.`, safetensors, burnpack).
    pub fn load(path: impl AsRef<std::path::Path>, device: &Device) -> Result<SuperPoint> {
        let state = StateDict::load(path)?;
        crate::checkpoint::expect_kind(&state, "superpoint")?;
        SuperPointConfig::new()
            .infer_from_state(&state)?
            .init_from_state(&state, device)
    }

    /// Descriptor width.
    pub(crate) fn descriptor_dim(&self) -> usize {
        self.conv_db.weight.dims()[0]
    }

    /// The shared encoder: VGG16 convolutions with ReLU, 2 x 2 max pooling after the 2nd, 4th
    /// and 7th; stride 8.
    pub(crate) fn backbone(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = x;
        for (i, c) in self.vgg.iter().enumerate() {
            x = relu(c.forward(x));
            if POOL_AFTER.contains(&i) {
                x = self.pool.forward(x);
            }
        }
        x
    }

    /// `[B, 3, H, W]` (H, W multiples of 8) to detector logits and raw descriptors. Each head is
    /// conv 3x3, ReLU, BatchNorm, conv 1x1, BatchNorm (the release puts BN after the ReLU).
    pub fn forward(&self, x: Tensor<4>) -> SuperPointOutput {
        let f = self.backbone(x);
        let semi = self.bn_pb.forward(
            self.conv_pb
                .forward(self.bn_pa.forward(relu(self.conv_pa.forward(f.clone())))),
        );
        let desc_raw = self.bn_db.forward(
            self.conv_db
                .forward(self.bn_da.forward(relu(self.conv_da.forward(f)))),
        );
        SuperPointOutput { semi, desc_raw }
    }
}

/// Keypoint probability `[B, H, W]`: softmax over the 65 cell channels, dustbin dropped, the
/// 64 channels of each cell spread over its 8 x 8 pixels (channel = 8 * dy + dx).
pub fn keypoint_probability(semi: Tensor<4>) -> Tensor<3> {
    let [b, c, hc, wc] = semi.dims();
    let p = softmax(semi, 1).narrow(1, 0, c - 1);
    p.reshape([b, CELL, CELL, hc, wc])
        .permute([0, 3, 1, 4, 2])
        .reshape([b, hc * CELL, wc * CELL])
}

/// Dense descriptors `[B, D, H, W]`: bilinear upsampling by 8 (align_corners false), then unit
/// length over channels. The plain path; [`sample_descriptors`] reads only the keypoints.
pub fn dense_descriptors(desc_raw: Tensor<4>) -> Tensor<4> {
    let [_, _, hc, wc] = desc_raw.dims();
    let up = interpolate(
        desc_raw,
        InterpolateOptions::new(InterpolateMode::Bilinear)
            .with_align_corners(false)
            .with_output_size([hc * CELL, wc * CELL]),
    );
    l2_normalize(up, 1)
}

/// The network's input for one grey image.
#[derive(Debug, Clone)]
pub struct Preprocessed {
    /// `3 x padded[0] x padded[1]`, row-major: grey / 255 in each channel, zero padding.
    pub data: Vec<f32>,
    /// The original image's `[height, width]`.
    pub(crate) original: [usize; 2],
    /// After resizing.
    pub resized: [usize; 2],
    /// After zero-padding to multiples of 32.
    pub padded: [usize; 2],
}

/// The resized `[height, width]`: the short side becomes `min_size` unless the long side would
/// then pass `max_size`, in which case the long side becomes `max_size`.
pub fn resized_size(height: usize, width: usize, min_size: usize, max_size: usize) -> [usize; 2] {
    let (short, long) = (height.min(width) as f64, height.max(width) as f64);
    let mut scale = min_size as f64 / short;
    if long * scale > max_size as f64 {
        scale = max_size as f64 / long;
    }
    let side = |s: usize| ((s as f64 * scale).round() as usize).max(1);
    [side(height), side(width)]
}

/// Bilinear resampling of one channel with half-pixel centres (torch's `interpolate`,
/// `align_corners=False`, no antialiasing).
pub(crate) fn resize_bilinear(src: &[f32], h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
    let taps = |n_in: usize, n_out: usize| -> Vec<(usize, usize, f32)> {
        let scale = n_in as f32 / n_out as f32;
        (0..n_out)
            .map(|o| {
                let s = (scale * (o as f32 + 0.5) - 0.5).max(0.0);
                let i0 = (s as usize).min(n_in - 1);
                let i1 = if i0 + 1 < n_in { i0 + 1 } else { i0 };
                (i0, i1, s - i0 as f32)
            })
            .collect()
    };
    let (ty, tx) = (taps(h, oh), taps(w, ow));
    let mut out = Vec::with_capacity(oh * ow);
    for &(y0, y1, ly) in &ty {
        let (r0, r1) = (&src[y0 * w..(y0 + 1) * w], &src[y1 * w..(y1 + 1) * w]);
        for &(x0, x1, lx) in &tx {
            let top = (1.0 - lx) * r0[x0] + lx * r0[x1];
            let bottom = (1.0 - lx) * r1[x0] + lx * r1[x1];
            out.push((1.0 - ly) * top + ly * bottom);
        }
    }
    out
}

/// The release's preprocessing: grey / 255, resized ([`resized_size`]), zero-padded to
/// multiples of 32, replicated to 3 channels.
pub fn preprocess(
    grey: &[u8],
    height: usize,
    width: usize,
    o: &ExtractOptions,
) -> Result<Preprocessed> {
    if height == 0 || width == 0 || grey.len() != height * width {
        return Err(ModelError::Input(format!(
            "expected a {height} x {width} grey image ({} values), found {} values",
            height * width,
            grey.len()
        )));
    }
    let [rh, rw] = resized_size(height, width, o.min_size, o.max_size);
    let scaled: Vec<f32> = grey.iter().map(|&v| v as f32 / 255.0).collect();
    let resized = resize_bilinear(&scaled, height, width, rh, rw);
    let (ph, pw) = (rh.div_ceil(32) * 32, rw.div_ceil(32) * 32);
    let mut data = vec![0.0f32; 3 * ph * pw];
    for c in 0..3 {
        for r in 0..rh {
            let at = c * ph * pw + r * pw;
            data[at..at + rw].copy_from_slice(&resized[r * rw..(r + 1) * rw]);
        }
    }
    Ok(Preprocessed {
        data,
        original: [height, width],
        resized: [rh, rw],
        padded: [ph, pw],
    })
}

/// A detected keypoint on the network's (resized, padded) grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Its row.
    pub row: usize,
    /// Its column.
    pub col: usize,
    /// The detector's probability there.
    pub score: f32,
}

/// Threshold (strictly above), grid non-maximum suppression (strongest first: a kept point clears the square of
/// `nms_radius` around it), then removal of points within `border` of the resized image's edge.
/// `prob` is `height x width` row-major (the padded grid); returned strongest first.
pub fn detect(
    prob: &[f32],
    height: usize,
    width: usize,
    resized: [usize; 2],
    o: &ExtractOptions,
) -> Vec<Detection> {
    // Strictly above, compared in f32 as torch compares a float tensor with a Python float.
    let threshold = o.threshold as f32;
    let mut candidates: Vec<Detection> = prob
        .iter()
        .enumerate()
        .filter(|(_, p)| **p > threshold)
        .map(|(i, &score)| Detection {
            row: i / width,
            col: i % width,
            score,
        })
        .collect();
    // Stable: equal scores keep row-major order.
    candidates.sort_by(|a, b| b.score.total_cmp(&a.score));
    let r = o.nms_radius;
    let mut free = vec![true; height * width];
    let mut kept = Vec::new();
    for d in candidates {
        if !free[d.row * width + d.col] {
            continue;
        }
        for y in d.row.saturating_sub(r)..(d.row + r + 1).min(height) {
            free[y * width + d.col.saturating_sub(r)..y * width + (d.col + r + 1).min(width)]
                .fill(false);
        }
        kept.push(d);
    }
    let b = o.border;
    kept.retain(|d| d.row >= b && d.row + b < resized[0] && d.col >= b && d.col + b < resized[1]);
    kept
}

/// Descriptors at `points` (pixels of the padded grid) read from `desc_raw` (`D x hc x wc`,
/// row-major) as bilinear upsampling by 8 would give them, then unit length. Equal to indexing
/// [`dense_descriptors`], without computing the whole map.
pub fn sample_descriptors(
    desc_raw: &[f32],
    dim: usize,
    hc: usize,
    wc: usize,
    points: &[Detection],
) -> Vec<f32> {
    let tap = |p: usize, n: usize| -> (usize, usize, f32) {
        let s = ((p as f32 + 0.5) / CELL as f32 - 0.5).max(0.0);
        let i0 = (s as usize).min(n - 1);
        let i1 = if i0 + 1 < n { i0 + 1 } else { i0 };
        (i0, i1, s - i0 as f32)
    };
    let plane = hc * wc;
    let mut out = Vec::with_capacity(points.len() * dim);
    for d in points {
        let (y0, y1, ly) = tap(d.row, hc);
        let (x0, x1, lx) = tap(d.col, wc);
        let start = out.len();
        for c in 0..dim {
            let m = &desc_raw[c * plane..(c + 1) * plane];
            let top = (1.0 - lx) * m[y0 * wc + x0] + lx * m[y0 * wc + x1];
            let bottom = (1.0 - lx) * m[y1 * wc + x0] + lx * m[y1 * wc + x1];
            out.push((1.0 - ly) * top + ly * bottom);
        }
        let v = &mut out[start..];
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= norm);
    }
    out
}

/// Positions on the resized grid scaled back to the original image and rounded half to even
/// (as torch and numpy round), `(row, col)`.
pub(crate) fn to_original(
    points: &[Detection],
    resized: [usize; 2],
    original: [usize; 2],
) -> Vec<[i64; 2]> {
    let sy = original[0] as f64 / resized[0] as f64;
    let sx = original[1] as f64 / resized[1] as f64;
    points
        .iter()
        .map(|d| {
            [
                (d.row as f64 * sy).round_ties_even() as i64,
                (d.col as f64 * sx).round_ties_even() as i64,
            ]
        })
        .collect()
}

/// How descriptors are read at the keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DescriptorPath {
    /// Bilinear taps at the kept pixels only ([`sample_descriptors`]).
    #[default]
    Sparse,
    /// The whole upsampled map, then indexed ([`dense_descriptors`]): the release's way.
    Dense,
}

/// Keypoints of one image, the release's `points/<id>.pkl` content.
#[derive(Debug, Clone, Default)]
pub struct Keypoints {
    /// `(row, col)` in the original image, strongest first.
    pub points: Vec<[i64; 2]>,
    /// Row-major `N x D`, unit rows.
    pub descs: Vec<f32>,
}

/// Everything one image goes through, host-side (what the parity test compares).
#[derive(Debug, Clone)]
pub struct Extraction {
    pub(crate) input: Preprocessed,
    /// `65 x H/8 x W/8`.
    pub(crate) semi: Vec<f32>,
    /// `H x W` (the padded grid).
    pub(crate) prob: Vec<f32>,
    /// `D x H/8 x W/8`.
    pub(crate) desc_raw: Vec<f32>,
    /// Kept keypoints on the padded grid, strongest first.
    pub(crate) detections: Vec<Detection>,
    /// The keypoints in the photo's own pixels, with their descriptors.
    pub keypoints: Keypoints,
}

/// Detection and descriptors from the network's two outputs (host vectors, `65 x hc x wc` and
/// `D x hc x wc`), whichever path computed them.
fn finish(
    input: Preprocessed,
    semi: Vec<f32>,
    desc_raw: Vec<f32>,
    dim: usize,
    o: &ExtractOptions,
    path: DescriptorPath,
    device: &Device,
) -> Result<Extraction> {
    let [ph, pw] = input.padded;
    let (hc, wc) = (ph / CELL, pw / CELL);
    let cells = semi.len() / (hc * wc);
    let semi_t = crate::nn::tensor_from(semi.clone(), [1, cells, hc, wc], device);
    let prob = crate::nn::to_vec(keypoint_probability(semi_t));
    let detections = detect(&prob, ph, pw, input.resized, o);
    let descs = match path {
        DescriptorPath::Sparse => sample_descriptors(&desc_raw, dim, hc, wc, &detections),
        DescriptorPath::Dense => {
            let raw = crate::nn::tensor_from(desc_raw.clone(), [1, dim, hc, wc], device);
            // The whole map (D x H x W f32: 315 MB at 480 x 640) may exceed what a GPU
            // adapter allocates at once; that is an error to report, not a panic.
            let dense = dense_descriptors(raw)
                .try_into_data()
                .map_err(|e| {
                    ModelError::Input(format!(
                        "the dense descriptor map ({dim} x {ph} x {pw}) could not be computed on this device: {e:?}; the sparse path reads only the keypoints"
                    ))
                })?
                .convert::<f32>()
                .try_into_vec::<f32>()
                .map_err(|e| ModelError::Input(format!("dense descriptor map: {e:?}")))?;
            let plane = ph * pw;
            let mut v = Vec::with_capacity(detections.len() * dim);
            for d in &detections {
                v.extend((0..dim).map(|c| dense[c * plane + d.row * pw + d.col]));
            }
            v
        }
    };
    let points = to_original(&detections, input.resized, input.original);
    Ok(Extraction {
        semi,
        prob,
        desc_raw,
        keypoints: Keypoints { points, descs },
        detections,
        input,
    })
}

pub use crate::engine::Engine;

/// SuperPoint ready to run on one engine.
#[derive(Debug, Clone)]
pub enum Network {
    /// burn's module.
    Burn(SuperPoint),
    /// The host engine's direct convolutions.
    Host(HostSuperPoint),
}

impl Network {
    /// `model` on `engine`.
    pub fn new(model: SuperPoint, engine: Engine) -> Network {
        match engine {
            Engine::Burn => Network::Burn(model),
            Engine::Host => Network::Host(HostSuperPoint::new(&model)),
        }
    }

    /// Read a checkpoint ([`SuperPoint::load`]) for [`Engine::for_device`].
    pub fn load(path: impl AsRef<std::path::Path>, device: &Device) -> Result<Network> {
        Ok(Network::new(
            SuperPoint::load(path, device)?,
            Engine::for_device(device),
        ))
    }

    /// Which engine runs it.
    pub fn engine(&self) -> Engine {
        match self {
            Network::Burn(_) => Engine::Burn,
            Network::Host(_) => Engine::Host,
        }
    }

    pub(crate) fn descriptor_dim(&self) -> usize {
        match self {
            Network::Burn(m) => m.descriptor_dim(),
            Network::Host(m) => m.descriptor_dim(),
        }
    }

    /// The release's front end for one grey image (`height x width`, row-major); `device`
    /// holds the tensors (on the host engine only the probability's and the dense map's).
    pub fn extract(
        &self,
        grey: &[u8],
        height: usize,
        width: usize,
        o: &ExtractOptions,
        path: DescriptorPath,
        device: &Device,
    ) -> Result<Extraction> {
        let input = preprocess(grey, height, width, o)?;
        let (semi, desc_raw) = match self {
            Network::Burn(m) => {
                let [ph, pw] = input.padded;
                let x = crate::nn::tensor_from(input.data.clone(), [1, 3, ph, pw], device);
                let out = m.forward(x);
                (crate::nn::to_vec(out.semi), crate::nn::to_vec(out.desc_raw))
            }
            Network::Host(m) => m.forward(&input),
        };
        finish(
            input,
            semi,
            desc_raw,
            self.descriptor_dim(),
            o,
            path,
            device,
        )
    }
}
