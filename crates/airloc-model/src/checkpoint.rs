//! The project's own checkpoints: a burnpack (or safetensors) file with the release's keys and
//! the module's kind and configuration in its metadata. Each model's `load` and `save` live with
//! the model and go through here; loading accepts the release's `.pth` as well.

use std::path::Path;

use burn::tensor::Device;

use crate::state::StateDict;
use crate::{ModelError, Result};

/// A module saved and loaded as a checkpoint: its state with the release's keys, its
/// configuration, and how to build it from both. `save`, `load` and `tagged_state` are the same
/// for every model.
pub trait Checkpoint: Sized {
    /// The kind stored under [`KIND_KEY`].
    const KIND: Kind;
    /// The module's configuration, stored under [`CONFIG_KEY`].
    type Config: burn::config::Config;

    /// The module's state with the release's keys.
    fn to_state(&self) -> StateDict;

    /// The configuration this module was built with.
    fn config(&self) -> Self::Config;

    /// The configuration read off the release's keys and shapes (a `.pth` carries none).
    fn infer_config(state: &StateDict) -> Result<Self::Config>;

    /// The module of `config` with `state`'s values.
    fn from_state(config: &Self::Config, state: &StateDict, device: &Device) -> Result<Self>;

    /// [`Checkpoint::to_state`] tagged with the kind and the configuration.
    fn tagged_state(&self) -> StateDict {
        let mut state = self.to_state();
        tag(&mut state, Self::KIND, &self.config());
        state
    }

    /// Save with the release's keys (`.bpk`, `.safetensors` or `.pth` by extension), the kind
    /// and configuration in the metadata. The write is atomic.
    fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        save(self.to_state(), Self::KIND, &self.config(), path.as_ref())
    }

    /// Load the release's `.pth` (widths read off its shapes) or one of ours (its stored
    /// configuration wins).
    fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let state = StateDict::load(path)?;
        let config = config_or_inferred(&state, Self::KIND, Self::infer_config)?;
        Self::from_state(&config, &state, device)
    }
}

/// Metadata key naming the module a checkpoint holds.
pub const KIND_KEY: &str = "airloc.kind";
/// Metadata key holding the module's configuration as JSON.
pub const CONFIG_KEY: &str = "airloc.config";

/// Which module a checkpoint holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// The NetVLAD aggregator (appearance; the release's `netvlad.pth`).
    NetVlad,
    /// The geometry module (the graph-attention network over object differences).
    Geometry,
    /// The GCN object encoder (the paper's baseline).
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
pub(crate) fn tag<C: serde::Serialize>(state: &mut StateDict, kind: Kind, config: &C) {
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

/// Configuration fields added after checkpoints of their kind were first written, with the
/// value an older checkpoint means (the behaviour it was trained with).
const ADDED_FIELDS: &[(Kind, &str, &str)] = &[(Kind::Gcn, "positions", "\"image\"")];

/// `json` with the fields of [`ADDED_FIELDS`] an older checkpoint of `kind` lacks, inserted
/// as text: the rest is left byte for byte (a parse and print could move a float's last bit).
fn with_added_fields(json: &str, kind: Kind) -> String {
    let Ok(serde_json::Value::Object(fields)) = serde_json::from_str(json) else {
        return json.to_string();
    };
    let mut out = json.trim().to_string();
    for (k, name, value) in ADDED_FIELDS {
        if *k == kind && !fields.contains_key(*name) {
            let body = out.strip_prefix('{').unwrap_or(&out).trim_start();
            let sep = if body.starts_with('}') { "" } else { "," };
            out = format!("{{\"{name}\":{value}{sep}{body}");
        }
    }
    out
}

/// The configuration stored in a checkpoint, if it is one of ours and of `kind`.
pub(crate) fn stored_config<C: burn::config::Config>(
    state: &StateDict,
    kind: Kind,
) -> Result<Option<C>> {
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
            C::load_binary(with_added_fields(json, kind).as_bytes())
                .map(Some)
                .map_err(|e| ModelError::Format {
                    path: state.source.clone(),
                    message: format!(
                        "metadata `{CONFIG_KEY}` is not a valid {} configuration: {e}",
                        kind.name()
                    ),
                })
        }
        Some(k) => Err(wrong_kind(state, k, kind.name())),
    }
}

/// The configuration a checkpoint was saved with if it is one of ours, else the one `infer`
/// reads off the release's keys: what every model's `load` builds from. A file of another
/// module is named as such.
pub(crate) fn config_or_inferred<C: burn::config::Config>(
    state: &StateDict,
    kind: Kind,
    infer: impl FnOnce(&StateDict) -> Result<C>,
) -> Result<C> {
    match stored_config::<C>(state, kind)? {
        Some(c) => Ok(c),
        None => expect_kind(state, kind.name()).and_then(|()| infer(state)),
    }
}

/// An error naming the module `state` holds when its keys name another than `kind`.
pub(crate) fn expect_kind(state: &StateDict, kind: &str) -> Result<()> {
    match recognised(state) {
        Some(other) if other != kind => Err(wrong_kind(state, other, kind)),
        _ => Ok(()),
    }
}

/// "this is a NetVLAD checkpoint (by its keys), expected a geometry-module one".
fn wrong_kind(state: &StateDict, found: &str, expected: &str) -> ModelError {
    let how = match state.metadata.contains_key(KIND_KEY) {
        true => "by its tag",
        false => "by its keys",
    };
    ModelError::Format {
        path: state.source.clone(),
        message: format!(
            "this is a {} checkpoint ({how}), expected a {} one",
            display_name(found),
            display_name(expected)
        ),
    }
}

/// The module a checkpoint holds: the kind it is tagged with, else the one its keys name (the
/// release's files carry no tag): `netvlad`, `geometry`, `gcn` or `superpoint`.
pub fn recognised(state: &StateDict) -> Option<&'static str> {
    if let Some(k) = state.metadata.get(KIND_KEY) {
        return [Kind::NetVlad, Kind::Geometry, Kind::Gcn]
            .into_iter()
            .map(Kind::name)
            .find(|n| n == k);
    }
    let has = |head: &str| {
        state
            .tensors
            .keys()
            .any(|k| k.split('.').next() == Some(head))
    };
    [
        ("gnn", "geometry"),
        ("gcn", "gcn"),
        ("netvlad", "netvlad"),
        ("convPa", "superpoint"),
    ]
    .into_iter()
    .find(|(head, _)| has(head))
    .map(|(_, kind)| kind)
}

/// How a kind is written in a sentence.
fn display_name(kind: &str) -> &str {
    match kind {
        "netvlad" => "NetVLAD",
        "geometry" => "geometry-module",
        "gcn" => "GCN",
        "superpoint" => "SuperPoint",
        other => other,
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
pub fn count(state: &StateDict, prefix: &str, leaf: &str) -> usize {
    (0..)
        .take_while(|k| state.contains(&format!("{prefix}{k}.{leaf}")))
        .count()
}
