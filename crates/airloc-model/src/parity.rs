//! Checks against the release's outputs in a parity fixture folder ([`default_fixtures`]).
//! The integration tests assert on these numbers; `airloc parity` prints them.

use std::path::Path;

use burn::tensor::Device;

use crate::nn::{tensor_from, to_vec};
use crate::state::{Entry, StateDict};
use crate::{Checkpoint, Gcn, Geometry, ModelError, NetVlad, Result};
use airloc_data::geometric_features;

/// The fixture folder `airloc parity` and the tests read: `$AIRLOC_PARITY_FIXTURES`, else this
/// source tree's `tests/fixtures/parity` (the repository's byte-identical copy of the release's
/// outputs: checkpoints written by torch, inputs, outputs).
pub fn default_fixtures() -> std::path::PathBuf {
    std::env::var_os("AIRLOC_PARITY_FIXTURES")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| {
            std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/parity")
        })
}

/// One comparison: what was computed, its largest error, and the contract's tolerance.
#[derive(Debug, Clone)]
pub struct Check {
    /// What was compared.
    pub name: String,
    /// Its largest absolute error against the release's output.
    pub max_error: f32,
    /// The most the contract allows.
    pub tolerance: f32,
}

impl Check {
    /// Whether the error is within the tolerance.
    pub fn passed(&self) -> bool {
        self.max_error <= self.tolerance
    }
}

fn cases(dir: &Path, name: &str) -> Result<StateDict> {
    StateDict::load(dir.join(name))
}

fn entry<'a>(s: &'a StateDict, key: &str) -> Result<&'a Entry> {
    s.tensors.get(key).ok_or_else(|| ModelError::MissingKey {
        path: s.source.clone(),
        key: key.to_string(),
    })
}

/// Largest absolute difference of two slices: infinite when their lengths differ or either
/// holds a NaN or an infinity, so a comparison against it cannot pass on bad numbers. Every
/// test that compares against a reference goes through this (or [`max_abs_diff_f64`],
/// [`max_rel_diff`]).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    let worst = max_abs_diff_f64(
        &a.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        &b.iter().map(|&v| v as f64).collect::<Vec<_>>(),
    );
    // Differences of f32 values are exact in f64; rounding back keeps the f32 answer.
    worst as f32
}

/// [`max_abs_diff`] in f64.
pub fn max_abs_diff_f64(a: &[f64], b: &[f64]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    a.iter().zip(b).fold(0.0, |m, (x, y)| {
        let d = (x - y).abs();
        if d.is_finite() {
            m.max(d)
        } else {
            f64::INFINITY
        }
    })
}

/// [`max_abs_diff`] relative to the largest magnitude in the reference `b` (infinite where
/// `b` holds a non-finite value).
pub fn max_rel_diff(a: &[f32], b: &[f32]) -> f32 {
    let scale = b.iter().fold(0.0f32, |m, v| {
        if v.is_finite() {
            m.max(v.abs())
        } else {
            f32::INFINITY
        }
    });
    if !scale.is_finite() {
        return f32::INFINITY;
    }
    max_abs_diff(a, b) / scale.max(f32::MIN_POSITIVE)
}

/// NetVLAD on `netvlad_cases.safetensors` with the checkpoint `file`, by the device's engine.
pub fn netvlad(dir: &Path, file: &str, device: &Device, tolerance: f32) -> Result<Check> {
    netvlad_on(
        dir,
        file,
        crate::Engine::for_device(device),
        device,
        tolerance,
    )
}

/// [`netvlad`] by a given engine; a check named after it where it is not the device's.
pub fn netvlad_on(
    dir: &Path,
    file: &str,
    engine: crate::Engine,
    device: &Device,
    tolerance: f32,
) -> Result<Check> {
    let model = NetVlad::load(dir.join(file), device)?;
    let c = cases(dir, "netvlad_cases.safetensors")?;
    let n = entry(&c, "expected")?.shape[0];
    let objects = (0..n)
        .map(|i| Ok(entry(&c, &format!("object_{i}_descs"))?.data.as_slice()))
        .collect::<Result<Vec<_>>>()?;
    let out = to_vec(model.encode_on(engine, &objects, device)?);
    let name = if engine == crate::Engine::for_device(device) {
        format!("netvlad ({file})")
    } else {
        format!("netvlad ({file}, {} engine)", engine.name())
    };
    Ok(Check {
        name,
        max_error: max_abs_diff(&out, &entry(&c, "expected")?.data),
        tolerance,
    })
}

/// Keypoint positions of every object of room `r` in `geometry_cases.safetensors`.
pub(crate) fn room_points(c: &StateDict, r: usize) -> Result<Vec<Vec<[f64; 2]>>> {
    let z = entry(c, &format!("room_{r}_features"))?.shape[0];
    (0..z)
        .map(|o| {
            Ok(entry(c, &format!("room_{r}_object_{o}_points"))?
                .data
                .chunks_exact(2)
                .map(|p| [p[0] as f64, p[1] as f64])
                .collect())
        })
        .collect()
}

fn rooms(c: &StateDict) -> usize {
    (0..)
        .take_while(|r| c.contains(&format!("room_{r}_features")))
        .count()
}

/// Geometric features; the error of each feature is relative to its largest magnitude.
pub fn features(dir: &Path, tolerance: f32) -> Result<Check> {
    let c = cases(dir, "geometry_cases.safetensors")?;
    let mut worst = 0.0f32;
    for r in 0..rooms(&c) {
        let expected = &entry(&c, &format!("room_{r}_features"))?.data;
        let mut got = Vec::new();
        for p in room_points(&c, r)? {
            got.extend_from_slice(&geometric_features(&p)?);
        }
        for f in 0..12 {
            let col = |v: &[f32]| v.iter().skip(f).step_by(12).copied().collect::<Vec<_>>();
            worst = worst.max(max_rel_diff(&col(&got), &col(expected)));
        }
    }
    Ok(Check {
        name: "geometric features (relative)".into(),
        max_error: worst,
        tolerance,
    })
}

/// Room embeddings with `geometry_dataparallel.pth`: the batched node-space form, and the
/// literal edge-space form room by room.
pub fn geometry(dir: &Path, device: &Device, tolerance: f32) -> Result<Vec<Check>> {
    let model = Geometry::load(dir.join("geometry_dataparallel.pth"), device)?;
    let c = cases(dir, "geometry_cases.safetensors")?;
    let n = rooms(&c);
    let feats = (0..n)
        .map(|r| Ok(entry(&c, &format!("room_{r}_features"))?.data.as_slice()))
        .collect::<Result<Vec<_>>>()?;
    let expected = &entry(&c, "expected")?.data;
    let batched = to_vec(model.embed_rooms(&feats, device)?);
    let d = model.output_dim();
    let mut plain = Vec::with_capacity(n * d);
    for room in &feats {
        plain.extend(to_vec(model.forward_edges(tensor_from(
            room.to_vec(),
            [room.len() / 12, 12],
            device,
        ))));
    }
    let mut checks = vec![
        Check {
            name: "geometry embedding, node-space batched".into(),
            max_error: max_abs_diff(&batched, expected),
            tolerance,
        },
        Check {
            name: "geometry embedding, edge-space".into(),
            max_error: max_abs_diff(&plain, expected),
            tolerance,
        },
    ];
    // What inference runs on this device, where that is the host engine's split sums.
    let embedder = crate::engine::RoomEmbedder::new(&model, device);
    if embedder.engine() == crate::Engine::Host {
        checks.push(Check {
            name: "geometry embedding, host inference (split sums)".into(),
            max_error: max_abs_diff(&to_vec(embedder.embed(&model, &feats, device)?), expected),
            tolerance,
        });
    }
    Ok(checks)
}

/// The GCN encoder with `gcn_small.pth` (its widths read off the file).
pub fn gcn(dir: &Path, device: &Device, tolerance: f32) -> Result<Check> {
    let model = Gcn::load(dir.join("gcn_small.pth"), device)?;
    let c = cases(dir, "gcn_cases.safetensors")?;
    let n = entry(&c, "expected")?.shape[0];
    let objects = (0..n)
        .map(|i| {
            Ok((
                entry(&c, &format!("object_{i}_points"))?.data.as_slice(),
                entry(&c, &format!("object_{i}_descs"))?.data.as_slice(),
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let out = to_vec(model.encode(&objects, device)?);
    Ok(Check {
        name: "gcn (gcn_small.pth)".into(),
        max_error: max_abs_diff(&out, &entry(&c, "expected")?.data),
        tolerance,
    })
}

/// The largest error against the release each check allows: one home for the contract. Each
/// sits at 8x to 20x the largest error measured on flex, ndarray and wgpu (`airloc parity
/// --device D`, 2026-12-18, AMD EPYC with AVX2, wgpu on Mesa's software adapter), NetVLAD
/// closer, so that a regression of 100x fails. The measured errors are flex's unless named.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerances {
    /// Measured 6.6e-6 (6.5e-6 on wgpu): the soft assignment (alpha = 100) amplifies
    /// reordered f32 sums; kept at the 1e-5 it has always been.
    pub netvlad: f32,
    /// Relative to each feature column's largest magnitude; measured 0 (f64 throughout).
    pub features: f32,
    /// Measured 1.3e-7 (node space, 1.4e-7 on ndarray, 1.5e-7 on wgpu), 1.3e-7 (edge space).
    pub geometry: f32,
    /// Measured 6.0e-8 on all three.
    pub gcn: f32,
    /// SuperPoint's preprocessed input in [0, 1]; measured 1.2e-7 (an ulp at 1).
    pub(crate) superpoint_input: f32,
    /// SuperPoint's logits; measured 6.6e-7 (host engine), 1.4e-6 (burn), 1.8e-6 (wgpu).
    pub(crate) superpoint_logits: f32,
    /// SuperPoint's probabilities; measured 1.9e-8 (host), 5.6e-8 (burn).
    pub(crate) superpoint_probability: f32,
    /// SuperPoint's raw and sampled descriptors; measured 1.2e-7 (host), 1.8e-7 (burn), 2.2e-7
    /// (wgpu).
    pub(crate) superpoint_descriptors: f32,
}

impl Tolerances {
    /// flex and ndarray: the contract.
    pub const CPU: Tolerances = Tolerances {
        netvlad: 1e-5,
        features: 1e-6,
        geometry: 2e-6,
        gcn: 1e-6,
        superpoint_input: 1e-6,
        superpoint_logits: 2e-5,
        superpoint_probability: 1e-6,
        superpoint_descriptors: 2e-6,
    };

    /// wgpu: the CPU contract, and for NetVLAD about 8x the 6.5e-6 measured on Mesa's software
    /// adapter, whose reordered sums move with the adapter.
    pub const WGPU: Tolerances = Tolerances {
        netvlad: 5e-5,
        ..Tolerances::CPU
    };

    /// The tolerances for a device: the CPU contract where the host engine runs
    /// ([`crate::Engine::for_device`]), wgpu's elsewhere.
    pub fn for_device(device: &Device) -> Tolerances {
        match crate::Engine::for_device(device) {
            crate::Engine::Host => Self::CPU,
            crate::Engine::Burn => Self::WGPU,
        }
    }
}

/// Every check of this crate at the device's [`Tolerances`].
pub fn all(dir: &Path, device: &Device) -> Result<Vec<Check>> {
    let t = Tolerances::for_device(device);
    let mut out = vec![
        netvlad(dir, "netvlad.pth", device, t.netvlad)?,
        netvlad(dir, "netvlad_dataparallel.pth", device, t.netvlad)?,
        features(dir, t.features)?,
    ];
    // Where the host engine runs, burn's modules too (what other devices run).
    if crate::Engine::for_device(device) == crate::Engine::Host {
        let burn = netvlad_on(dir, "netvlad.pth", crate::Engine::Burn, device, t.netvlad)?;
        out.insert(2, burn);
    }
    out.extend(geometry(dir, device, t.geometry)?);
    out.push(gcn(dir, device, t.gcn)?);
    Ok(out)
}

/// Two keypoints ordered by our probabilities, each within `error` of the release's, can swap
/// only where the release's probabilities differ by at most twice that: the tie allowance of
/// the order check follows from the probability error measured, never a constant below it.
pub(crate) fn order_tie(probability_error: f32) -> f32 {
    2.0 * probability_error
}

/// SuperPoint with `superpoint_dataparallel.pth` on `superpoint_image.png` (given decoded, grey
/// `height x width`) at the fixture's reduced resize and recorded threshold.
pub fn superpoint(
    dir: &Path,
    grey: &[u8],
    size: [usize; 2],
    device: &Device,
    path: crate::superpoint::DescriptorPath,
    engine: crate::superpoint::Engine,
    t: Tolerances,
) -> Result<Vec<Check>> {
    let model = crate::superpoint::Network::new(
        crate::SuperPoint::load(dir.join("superpoint_dataparallel.pth"), device)?,
        engine,
    );
    let manifest_path = dir.join("superpoint_manifest.json");
    let text =
        std::fs::read_to_string(&manifest_path).map_err(|e| ModelError::io(&manifest_path, e))?;
    let manifest: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| ModelError::Format {
            path: manifest_path.clone(),
            message: format!("not JSON: {e}"),
        })?;
    let field = |keys: &[&str]| -> Result<f64> {
        keys.iter()
            .try_fold(&manifest, |v, k| v.get(k))
            .and_then(|v| v.as_f64())
            .ok_or_else(|| ModelError::Format {
                path: manifest_path.clone(),
                message: format!("missing number `{}`", keys.join(".")),
            })
    };
    let o = crate::ExtractOptions::new()
        .with_min_size(field(&["preprocess", "min_size"])? as usize)
        .with_max_size(field(&["preprocess", "max_size"])? as usize)
        .with_threshold(field(&["threshold"])?)
        .with_nms_radius(field(&["nms_dist"])? as usize)
        .with_border(field(&["border_remove"])? as usize);
    let x = model.extract(grey, size[0], size[1], &o, path, device)?;
    let c = cases(dir, "superpoint_cases.safetensors")?;
    let expected: Vec<[i64; 2]> = entry(&c, "points")?
        .data
        .chunks_exact(2)
        .map(|p| [p[0] as i64, p[1] as i64])
        .collect();
    // Each of our keypoints' place in the release's list, by position.
    let place: Vec<Option<usize>> = x
        .keypoints
        .points
        .iter()
        .map(|p| expected.iter().position(|e| e == p))
        .collect();
    // One to one: a keypoint of ours matched twice would hide one of the release's.
    let matched: std::collections::BTreeSet<usize> = place.iter().flatten().copied().collect();
    let missing = (expected.len() - matched.len()) + (x.keypoints.points.len() - matched.len());
    // Order: the largest gap in the release's own probabilities between two keypoints we order
    // differently (0 when the order is identical; a near-tie below f32 noise otherwise).
    let release_prob = &entry(&c, "prob")?.data;
    let pw = x.input.padded[1];
    let score = |k: usize| {
        let d = x.detections[k];
        release_prob[d.row * pw + d.col]
    };
    let mut order_gap = 0.0f32;
    for i in 0..place.len() {
        for j in i + 1..place.len() {
            if let (Some(a), Some(b)) = (place[i], place[j])
                && a > b
            {
                order_gap = order_gap.max((score(i) - score(j)).abs());
            }
        }
    }
    // Descriptors compared keypoint by keypoint, by position.
    let dim = x.keypoints.descs.len() / x.keypoints.points.len().max(1);
    let release_descs = &entry(&c, "point_descs")?.data;
    let mut desc_error = if missing == 0 { 0.0f32 } else { f32::INFINITY };
    for (k, p) in place.iter().enumerate() {
        if let Some(e) = p {
            desc_error = desc_error.max(max_abs_diff(
                &x.keypoints.descs[k * dim..(k + 1) * dim],
                &release_descs[e * dim..(e + 1) * dim],
            ));
        }
    }
    let check = |name: &str, ours: &[f32], key: &str, tolerance: f32| -> Result<Check> {
        Ok(Check {
            name: format!("superpoint {}: {name}", engine.name()),
            max_error: max_abs_diff(ours, &entry(&c, key)?.data),
            tolerance,
        })
    };
    let probability = check("probability", &x.prob, "prob", t.superpoint_probability)?;
    let tie = order_tie(probability.max_error);
    Ok(vec![
        check("input", &x.input.data, "input", t.superpoint_input)?,
        check("logits", &x.semi, "semi", t.superpoint_logits)?,
        probability,
        check(
            "raw descriptors",
            &x.desc_raw,
            "desc_raw",
            t.superpoint_descriptors,
        )?,
        Check {
            name: format!(
                "superpoint {}: keypoints {}/{} (missing)",
                engine.name(),
                x.keypoints.points.len(),
                expected.len()
            ),
            max_error: missing as f32,
            tolerance: 0.0,
        },
        Check {
            name: format!(
                "superpoint {}: order (swap gap; 2x prob. error)",
                engine.name()
            ),
            max_error: order_gap,
            tolerance: tie,
        },
        Check {
            name: format!(
                "superpoint {}: keypoint descs ({})",
                engine.name(),
                match path {
                    crate::superpoint::DescriptorPath::Sparse => "sparse",
                    crate::superpoint::DescriptorPath::Dense => "dense",
                }
            ),
            max_error: desc_error,
            tolerance: t.superpoint_descriptors,
        },
    ])
}
