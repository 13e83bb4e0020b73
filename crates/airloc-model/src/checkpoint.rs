//! The project's own checkpoints: a burnpack (or safetensors) file with the release's keys and
//! the module's configuration in its metadata; loading accepts the release's `.pth` as well.

use std::path::Path;

use burn::tensor::Device;

use crate::state::StateDict;
use crate::{Gcn, GcnConfig, Geometry, GeometryConfig, ModelError, NetVlad, NetVladConfig, Result};

/// Metadata key naming the module a checkpoint holds.
pub const KIND_KEY: &str = "airloc.kind";
/// Metadata key holding the module's configuration as JSON.
pub const CONFIG_KEY: &str = "airloc.config";

/// Which module a checkpoint holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    NetVlad,
    Geometry,
    Gcn,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::NetVlad => "netvlad",
            Kind::Geometry => "geometry",
            Kind::Gcn => "gcn",
        }
    }
}

/// Save a module's state as burnpack (`.bpk`) or safetensors (`.safetensors`), by extension,
/// with its kind and configuration in the metadata. The write is atomic.
fn save(mut state: StateDict, kind: Kind, config: String, path: &Path) -> Result<()> {
    state.metadata.insert(KIND_KEY.into(), kind.name().into());
    state.metadata.insert(CONFIG_KEY.into(), config);
    match path.extension().and_then(|e| e.to_str()) {
        Some("safetensors") => state.save_safetensors(path),
        Some("bpk") | None => state.save_burnpack(path),
        Some(other) => Err(ModelError::Input(format!(
            "{}: unknown checkpoint extension `.{other}`: expected .bpk or .safetensors",
            path.display()
        ))),
    }
}

/// The configuration stored in a checkpoint, if it is one of ours and of `kind`.
fn stored_config<C: burn::config::Config>(state: &StateDict, kind: Kind) -> Result<Option<C>> {
    match state.metadata.get(KIND_KEY) {
        None => Ok(None),
        Some(k) if k == kind.name() => {
            let json = state
                .metadata
                .get(CONFIG_KEY)
                .ok_or_else(|| ModelError::Format {
                    path: state.source.clone(),
                    message: format!("metadata has no `{CONFIG_KEY}`"),
                })?;
            C::load_binary(json.as_bytes())
                .map(Some)
                .map_err(|e| ModelError::Format {
                    path: state.source.clone(),
                    message: format!(
                        "metadata `{CONFIG_KEY}` is not a valid {} configuration: {e}",
                        kind.name()
                    ),
                })
        }
        Some(k) => Err(ModelError::Format {
            path: state.source.clone(),
            message: format!("holds a `{k}` module, expected `{}`", kind.name()),
        }),
    }
}

/// The first axis of `key`'s shape, or a missing-key error naming the file.
fn rows(state: &StateDict, key: &str) -> Result<usize> {
    let e = state
        .tensors
        .get(key)
        .ok_or_else(|| ModelError::MissingKey {
            path: state.source.clone(),
            key: key.to_string(),
        })?;
    Ok(e.shape.first().copied().unwrap_or(0))
}

/// How many `<prefix>{k}.<leaf>` keys there are for k = 0, 1, ...
fn count(state: &StateDict, prefix: &str, leaf: &str) -> usize {
    (0..)
        .take_while(|k| state.contains(&format!("{prefix}{k}.{leaf}")))
        .count()
}

impl GeometryConfig {
    /// This configuration with its widths read off the release's keys (the slope is kept):
    /// a `.pth` of any width loads without being told its configuration.
    pub fn infer_from_state(&self, state: &StateDict) -> Result<GeometryConfig> {
        let mut dims = vec![crate::features::GEOMETRIC_FEATURES];
        for i in (0..).step_by(2) {
            let key = format!("points_encoder.point_encoder{i}.weight");
            if !state.contains(&key) {
                break;
            }
            dims.push(rows(state, &key)?);
        }
        Ok(GeometryConfig {
            points_encoder_dims: dims,
            hidden_dim: rows(state, "gnn.attention_0.tran.weight")?,
            nheads: count(state, "gnn.attention_", "tran.weight"),
            nout: rows(state, "gnn.attn.tran.weight")?,
            slope: self.slope,
        })
    }
}

impl GcnConfig {
    /// This configuration with its widths read off the release's keys (alpha is kept).
    pub fn infer_from_state(&self, state: &StateDict) -> Result<GcnConfig> {
        let pe = |i: usize| rows(state, &format!("points_encoder.point_encoder{i}.weight"));
        let tran1 = rows(state, "gcn.tran1.weight")?;
        let points = pe(6)?;
        Ok(GcnConfig {
            descriptor_dim: tran1.saturating_sub(points),
            points_encoder_dims: vec![2, pe(0)?, pe(3)?, points],
            hidden_dim: rows(state, "gcn.atten1.merge.weight")?,
            nheads: count(state, "gcn.atten1.attention_", "tranq.weight"),
            nout: rows(state, "gcn.sparsification.feature_encoder3.weight")?,
            alpha: self.alpha,
        })
    }
}

impl NetVladConfig {
    /// This configuration with clusters and width read off `netvlad.centroids` (alpha kept).
    pub fn infer_from_state(&self, state: &StateDict) -> Result<NetVladConfig> {
        let e = state
            .tensors
            .get("netvlad.centroids")
            .ok_or_else(|| ModelError::MissingKey {
                path: state.source.clone(),
                key: "netvlad.centroids".into(),
            })?;
        match e.shape[..] {
            [k, d] => Ok(NetVladConfig {
                clusters: k,
                dim: d,
                alpha: self.alpha,
            }),
            _ => Err(ModelError::Shape {
                path: state.source.clone(),
                key: "netvlad.centroids".into(),
                expected: vec![self.clusters, self.dim],
                found: e.shape.clone(),
            }),
        }
    }
}

fn to_json<C: burn::config::Config>(c: &C) -> String {
    serde_json::to_string(c).unwrap_or_default()
}

impl NetVlad {
    /// Save with the release's keys (`.bpk` or `.safetensors`).
    pub fn save(&self, config: &NetVladConfig, path: impl AsRef<Path>) -> Result<()> {
        save(
            self.to_state(),
            Kind::NetVlad,
            to_json(config),
            path.as_ref(),
        )
    }

    /// Load the release's `.pth` (widths read off its shapes) or one of ours (its stored
    /// configuration wins).
    pub fn load(
        path: impl AsRef<Path>,
        config: &NetVladConfig,
        device: &Device,
    ) -> Result<(NetVlad, NetVladConfig)> {
        let state = StateDict::load(path)?;
        let config = match stored_config::<NetVladConfig>(&state, Kind::NetVlad)? {
            Some(c) => c,
            None => config.infer_from_state(&state)?,
        };
        Ok((config.init_from_state(&state, device)?, config))
    }
}

impl Geometry {
    /// Save with the release's keys (`.bpk` or `.safetensors`).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        save(
            self.to_state(),
            Kind::Geometry,
            to_json(&self.config()),
            path.as_ref(),
        )
    }

    /// Load the release's `.pth` (widths read off its shapes) or one of ours (its stored
    /// configuration wins).
    pub fn load(
        path: impl AsRef<Path>,
        config: &GeometryConfig,
        device: &Device,
    ) -> Result<Geometry> {
        let state = StateDict::load(path)?;
        let config = match stored_config::<GeometryConfig>(&state, Kind::Geometry)? {
            Some(c) => c,
            None => config.infer_from_state(&state)?,
        };
        config.init_from_state(&state, device)
    }
}

impl Gcn {
    /// Save with the release's keys (`.bpk` or `.safetensors`).
    pub fn save(&self, config: &GcnConfig, path: impl AsRef<Path>) -> Result<()> {
        save(self.to_state(), Kind::Gcn, to_json(config), path.as_ref())
    }

    /// Load the release's `.pth` (widths read off its shapes) or one of ours (its stored
    /// configuration wins).
    pub fn load(
        path: impl AsRef<Path>,
        config: &GcnConfig,
        device: &Device,
    ) -> Result<(Gcn, GcnConfig)> {
        let state = StateDict::load(path)?;
        let config = match stored_config::<GcnConfig>(&state, Kind::Gcn)? {
            Some(c) => c,
            None => config.infer_from_state(&state)?,
        };
        Ok((config.init_from_state(&state, device)?, config))
    }
}
