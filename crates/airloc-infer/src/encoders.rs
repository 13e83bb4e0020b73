//! The networks a relocalizer uses, on one device, with fingerprints of their weights so that a
//! database and its queries are known to come from the same ones.

use std::path::Path;

use airloc_model::engine::RoomEmbedder;
use airloc_model::state::StateDict;
use airloc_model::{Checkpoint, Device, Gcn, Geometry, NetVlad};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::Result;

/// Content fingerprints (the first 16 hex digits of a SHA-256 over keys, shapes and values),
/// and the files the weights were read from where they were.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fingerprints {
    /// NetVLAD's.
    pub netvlad: String,
    pub(crate) geometry: Option<String>,
    pub(crate) gcn: Option<String>,
    /// Where each was loaded from (weights made in memory have none); not part of the
    /// identity: the same weights from another file are the same weights.
    #[serde(default, skip_serializing_if = "WeightFiles::is_empty")]
    pub(crate) files: WeightFiles,
}

/// The files a database's weights were read from ([`Fingerprints::files`]).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct WeightFiles {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) netvlad: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) geometry: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) gcn: Option<String>,
}

impl WeightFiles {
    fn is_empty(&self) -> bool {
        self.netvlad.is_none() && self.geometry.is_none() && self.gcn.is_none()
    }
}

impl Fingerprints {
    /// Each module's name, fingerprint (none: not loaded) and file: NetVLAD, geometry, GCN.
    pub fn modules(&self) -> [(&'static str, Option<&str>, Option<&str>); 3] {
        let f = &self.files;
        [
            ("NetVLAD", Some(self.netvlad.as_str()), f.netvlad.as_deref()),
            ("geometry", self.geometry.as_deref(), f.geometry.as_deref()),
            ("GCN", self.gcn.as_deref(), f.gcn.as_deref()),
        ]
    }

    /// "15bd476a21e3a8c0 (checkpoints/netvlad.pth)": a module's fingerprint and its file.
    pub fn named(hash: Option<&str>, file: Option<&str>) -> String {
        match (hash, file) {
            (None, _) => "-".into(),
            (Some(h), None) => h.into(),
            (Some(h), Some(f)) => format!("{h} ({f})"),
        }
    }
}

/// Fingerprint of a module's state: independent of the file format it came from.
pub(crate) fn fingerprint(state: &StateDict) -> String {
    let mut h = Sha256::new();
    for (k, e) in &state.tensors {
        h.update(k.as_bytes());
        for s in &e.shape {
            h.update((*s as u64).to_le_bytes());
        }
        // The floats' little-endian bytes, in bulk where they are this machine's.
        if cfg!(target_endian = "little") {
            h.update(bytemuck::cast_slice::<f32, u8>(&e.data));
        } else {
            for v in &e.data {
                h.update(v.to_le_bytes());
            }
        }
    }
    h.finalize()[..8]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// NetVLAD (always), the geometry module and the GCN encoder (when a method needs them), on one
/// device. Read through its accessors: what is derived from the weights (fingerprints, the
/// geometry module's weight products) is made once, in [`Encoders::new`], and cannot go stale.
pub struct Encoders {
    device: Device,
    netvlad: NetVlad,
    geometry: Option<Geometry>,
    gcn: Option<Gcn>,
    /// How the geometry module embeds rooms on this device, made once.
    embedder: Option<RoomEmbedder>,
    fingerprints: Fingerprints,
}

impl Encoders {
    /// The encoders of these modules on `device`, fingerprinted.
    pub fn new(
        device: Device,
        netvlad: NetVlad,
        geometry: Option<Geometry>,
        gcn: Option<Gcn>,
    ) -> Encoders {
        let fingerprints = Fingerprints {
            netvlad: fingerprint(&netvlad.to_state()),
            geometry: geometry.as_ref().map(|g| fingerprint(&g.to_state())),
            gcn: gcn.as_ref().map(|g| fingerprint(&g.to_state())),
            files: WeightFiles::default(),
        };
        let embedder = geometry.as_ref().map(|g| RoomEmbedder::new(g, &device));
        Encoders {
            device,
            netvlad,
            geometry,
            gcn,
            embedder,
            fingerprints,
        }
    }

    /// Load the release's `.pth` or the project's checkpoints (widths are read off the files).
    pub fn load(
        device: Device,
        netvlad: &Path,
        geometry: Option<&Path>,
        gcn: Option<&Path>,
    ) -> Result<Encoders> {
        let nv = NetVlad::load(netvlad, &device)?;
        let geo = geometry.map(|p| Geometry::load(p, &device)).transpose()?;
        let gcn_model = gcn.map(|p| Gcn::load(p, &device)).transpose()?;
        let mut enc = Encoders::new(device, nv, geo, gcn_model);
        let name = |p: &Path| p.display().to_string();
        enc.fingerprints.files = WeightFiles {
            netvlad: Some(name(netvlad)),
            geometry: geometry.map(name),
            gcn: gcn.map(name),
        };
        Ok(enc)
    }

    /// The device they run on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// NetVLAD.
    pub fn netvlad(&self) -> &NetVlad {
        &self.netvlad
    }

    /// The geometry module, where loaded.
    pub fn geometry(&self) -> Option<&Geometry> {
        self.geometry.as_ref()
    }

    /// The GCN, where loaded.
    pub fn gcn(&self) -> Option<&Gcn> {
        self.gcn.as_ref()
    }

    pub(crate) fn embedder(&self) -> Option<&RoomEmbedder> {
        self.embedder.as_ref()
    }

    /// Their fingerprints, and the files they were read from.
    pub fn fingerprints(&self) -> &Fingerprints {
        &self.fingerprints
    }
}
