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

    /// Load the release's `.pth` (with `config`) or one of ours (its stored configuration wins).
    pub fn load(
        path: impl AsRef<Path>,
        config: &NetVladConfig,
        device: &Device,
    ) -> Result<(NetVlad, NetVladConfig)> {
        let state = StateDict::load(path)?;
        let config = stored_config::<NetVladConfig>(&state, Kind::NetVlad)?
            .unwrap_or_else(|| config.clone());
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

    /// Load the release's `.pth` (with `config`) or one of ours (its stored configuration wins).
    pub fn load(
        path: impl AsRef<Path>,
        config: &GeometryConfig,
        device: &Device,
    ) -> Result<Geometry> {
        let state = StateDict::load(path)?;
        let config = stored_config::<GeometryConfig>(&state, Kind::Geometry)?
            .unwrap_or_else(|| config.clone());
        config.init_from_state(&state, device)
    }
}

impl Gcn {
    /// Save with the release's keys (`.bpk` or `.safetensors`).
    pub fn save(&self, config: &GcnConfig, path: impl AsRef<Path>) -> Result<()> {
        save(self.to_state(), Kind::Gcn, to_json(config), path.as_ref())
    }

    /// Load the release's `.pth` (with `config`) or one of ours (its stored configuration wins).
    pub fn load(
        path: impl AsRef<Path>,
        config: &GcnConfig,
        device: &Device,
    ) -> Result<(Gcn, GcnConfig)> {
        let state = StateDict::load(path)?;
        let config =
            stored_config::<GcnConfig>(&state, Kind::Gcn)?.unwrap_or_else(|| config.clone());
        Ok((config.init_from_state(&state, device)?, config))
    }
}
