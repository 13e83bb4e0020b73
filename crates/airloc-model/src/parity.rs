//! Checks against the release's outputs in a parity fixture folder (`shared/fixtures/parity`).
//! The integration tests assert on these numbers; `airloc parity` prints them.

use std::path::{Path, PathBuf};

use burn::tensor::Device;

use crate::nn::{tensor_from, to_vec};
use crate::state::{Entry, StateDict};
use crate::{
    Gcn, GcnConfig, Geometry, GeometryConfig, ModelError, NetVlad, NetVladConfig, Result,
    geometric_features,
};

/// One comparison: what was computed, its largest error, and the contract's tolerance.
#[derive(Debug, Clone)]
pub struct Check {
    pub name: String,
    pub max_error: f32,
    pub tolerance: f32,
}

impl Check {
    pub fn passed(&self) -> bool {
        self.max_error <= self.tolerance
    }
}

/// `AIRLOC_PARITY_FIXTURES`, else `<workspace>/../shared/fixtures/parity`.
pub fn default_fixtures() -> PathBuf {
    match std::env::var_os("AIRLOC_PARITY_FIXTURES") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/parity"),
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

/// Largest absolute difference of two equally long slices (infinite if the lengths differ).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() {
        return f32::INFINITY;
    }
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(
            0.0,
            |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) },
        )
}

/// NetVLAD on `netvlad_cases.safetensors` with the checkpoint `file`.
pub fn netvlad(dir: &Path, file: &str, device: &Device, tolerance: f32) -> Result<Check> {
    let (model, _) = NetVlad::load(dir.join(file), &NetVladConfig::new(), device)?;
    let c = cases(dir, "netvlad_cases.safetensors")?;
    let n = entry(&c, "expected")?.shape[0];
    let objects = (0..n)
        .map(|i| Ok(entry(&c, &format!("object_{i}_descs"))?.data.as_slice()))
        .collect::<Result<Vec<_>>>()?;
    let out = to_vec(model.encode(&objects, device)?);
    Ok(Check {
        name: format!("netvlad ({file})"),
        max_error: max_abs_diff(&out, &entry(&c, "expected")?.data),
        tolerance,
    })
}

/// Keypoint positions of every object of room `r` in `geometry_cases.safetensors`.
pub fn room_points(c: &StateDict, r: usize) -> Result<Vec<Vec<[f64; 2]>>> {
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
            let (e, g) = (col(expected), col(&got));
            let scale = e
                .iter()
                .fold(0.0f32, |m, v| m.max(v.abs()))
                .max(f32::MIN_POSITIVE);
            worst = worst.max(max_abs_diff(&e, &g) / scale);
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
    let model = Geometry::load(
        dir.join("geometry_dataparallel.pth"),
        &GeometryConfig::new(),
        device,
    )?;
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
    Ok(vec![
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
    ])
}

/// The GCN encoder with `gcn_small.pth` (hidden 48, 2 heads, 96 out).
pub fn gcn(dir: &Path, device: &Device, tolerance: f32) -> Result<Check> {
    let config = GcnConfig::new()
        .with_hidden_dim(48)
        .with_nheads(2)
        .with_nout(96);
    let (model, _) = Gcn::load(dir.join("gcn_small.pth"), &config, device)?;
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

/// Every check of this crate at the given tolerance scale (CPU: the contract's; wgpu: 1e-3).
pub fn all(dir: &Path, device: &Device, gpu: bool) -> Result<Vec<Check>> {
    let (t5, t4) = if gpu { (1e-3, 1e-3) } else { (1e-5, 1e-4) };
    let mut out = vec![
        netvlad(dir, "netvlad.pth", device, t5)?,
        netvlad(dir, "netvlad_dataparallel.pth", device, t5)?,
        features(dir, 1e-4)?,
    ];
    out.extend(geometry(dir, device, t4)?);
    out.push(gcn(dir, device, t4)?);
    Ok(out)
}
