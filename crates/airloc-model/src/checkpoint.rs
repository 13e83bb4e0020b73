//! The project's own checkpoints: a burnpack (or safetensors) file with the release's keys and
//! the module's kind and configuration in its metadata. Each model's `load` and `save` live with
//! the model and go through here; loading accepts the release's `.pth` as well.

use std::path::Path;

use crate::state::StateDict;
use crate::{ModelError, Result};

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
    /// The name stored under [`KIND_KEY`].
    pub fn name(self) -> &'static str {
        match self {
            Kind::NetVlad => "netvlad",
            Kind::Geometry => "geometry",
            Kind::Gcn => "gcn",
        }
    }
}

/// Record in `state`'s metadata which module it holds and the module's configuration.
pub fn tag<C: serde::Serialize>(state: &mut StateDict, kind: Kind, config: &C) {
    state.metadata.insert(KIND_KEY.into(), kind.name().into());
    state.metadata.insert(
        CONFIG_KEY.into(),
        serde_json::to_string(config).unwrap_or_default(),
    );
}

/// Save a module's state as burnpack (`.bpk`), safetensors (`.safetensors`) or a PyTorch
/// checkpoint (`.pth`, which has no room for the metadata), by extension, tagged with its kind
/// and configuration. The write is atomic.
pub fn save<C: serde::Serialize>(
    mut state: StateDict,
    kind: Kind,
    config: &C,
    path: &Path,
) -> Result<()> {
    tag(&mut state, kind, config);
    match path.extension().and_then(|e| e.to_str()) {
        Some("safetensors") => state.save_safetensors(path),
        Some("bpk") | None => state.save_burnpack(path),
        Some("pth" | "pt") => state.save_pth(path, ""),
        Some(other) => Err(ModelError::Input(format!(
            "{}: unknown checkpoint extension `.{other}`: expected .bpk, .safetensors or .pth",
            path.display()
        ))),
    }
}

/// The configuration stored in a checkpoint, if it is one of ours and of `kind`.
pub fn stored_config<C: burn::config::Config>(state: &StateDict, kind: Kind) -> Result<Option<C>> {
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

/// The configuration a checkpoint was saved with if it is one of ours, else the one `infer`
/// reads off the release's keys: what every model's `load` builds from.
pub fn config_or_inferred<C: burn::config::Config>(
    state: &StateDict,
    kind: Kind,
    infer: impl FnOnce(&StateDict) -> Result<C>,
) -> Result<C> {
    match stored_config::<C>(state, kind)? {
        Some(c) => Ok(c),
        None => infer(state),
    }
}

/// The first axis of `key`'s shape, or a missing-key error naming the file.
pub(crate) fn rows(state: &StateDict, key: &str) -> Result<usize> {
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
pub(crate) fn count(state: &StateDict, prefix: &str, leaf: &str) -> usize {
    (0..)
        .take_while(|k| state.contains(&format!("{prefix}{k}.{leaf}")))
        .count()
}
