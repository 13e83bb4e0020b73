//! The training configuration: a TOML file (`configs/train_geometry.toml` holds the release's
//! values) whose every field a flag can override.

use std::path::{Path, PathBuf};

use airloc_model::GeometryConfig;
use serde::{Deserialize, Serialize};

use crate::adam::AdamSettings;
use crate::{Result, TrainError};

/// Widths of the geometry module to train (the release's by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelWidths {
    pub points_encoder_dims: Vec<usize>,
    pub hidden_dim: usize,
    pub nheads: usize,
    pub nout: usize,
}

impl Default for ModelWidths {
    fn default() -> Self {
        let c = GeometryConfig::new();
        ModelWidths {
            points_encoder_dims: c.points_encoder_dims,
            hidden_dim: c.hidden_dim,
            nheads: c.nheads,
            nout: c.nout,
        }
    }
}

impl ModelWidths {
    pub fn geometry(&self) -> GeometryConfig {
        GeometryConfig::new()
            .with_points_encoder_dims(self.points_encoder_dims.clone())
            .with_hidden_dim(self.hidden_dim)
            .with_nheads(self.nheads)
            .with_nout(self.nout)
    }
}

/// Everything a training run needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Dataset root (release layout) or cache folder.
    pub data: PathBuf,
    /// Training scenes.
    pub scenes: Vec<String>,
    /// Held-out scenes validated each epoch (none: no validation, the last epoch is the best).
    pub val_scenes: Vec<String>,
    /// Database images per room.
    pub k: usize,
    /// Frozen NetVLAD weights, for the validation of the full `airloc` method.
    pub netvlad: Option<PathBuf>,
    pub epochs: usize,
    /// Queries per batch, each batch against all training rooms.
    pub batch: usize,
    pub seed: u64,
    pub adam: AdamSettings,
    pub positive_margin: f64,
    pub negative_margin: f64,
    /// The ensemble used when validating `airloc`.
    pub t_diff: f32,
    pub w: f32,
    /// Where checkpoints, the log and the plot go.
    pub out: PathBuf,
    /// flex, ndarray, or wgpu (in a build with `--features wgpu`).
    pub device: String,
    /// Standardise the raw pixel features for the first layer: its initial weights and bias
    /// absorb the training features' mean and spread, and its Adam steps are scaled by the
    /// spread, which is Adam on standardised inputs in the release's architecture (checkpoints
    /// stay the release's). Off reproduces the release's training.
    pub standardize: bool,
    /// Epoch checkpoints kept besides the best (the oldest are removed; 0 keeps all).
    pub keep_last: usize,
    pub model: ModelWidths,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            data: PathBuf::from("datasets/synthetic"),
            scenes: Vec::new(),
            val_scenes: Vec::new(),
            k: 1,
            netvlad: None,
            epochs: 35,
            batch: 16,
            seed: 0,
            adam: AdamSettings::default(),
            positive_margin: 1.0,
            negative_margin: 0.2,
            t_diff: 0.1,
            w: 10.0,
            out: PathBuf::from("checkpoints/geometry"),
            device: "flex".into(),
            keep_last: 3,
            standardize: false,
            model: ModelWidths::default(),
        }
    }
}

impl TrainConfig {
    /// Read a TOML file; unknown fields and wrong types are errors naming the file and field.
    pub fn from_toml_file(path: &Path) -> Result<TrainConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
        toml::from_str(&text).map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// Refuse settings that cannot train.
    pub fn check(&self) -> Result<()> {
        let bad = |m: String| Err(TrainError::Config(m));
        if self.scenes.is_empty() {
            return bad("no training scenes (set `scenes` or --scenes)".into());
        }
        if self.k == 0 || self.batch == 0 || self.epochs == 0 {
            return bad(format!(
                "k, batch and epochs must be 1 or more, found k = {}, batch = {}, epochs = {}",
                self.k, self.batch, self.epochs
            ));
        }
        let a = &self.adam;
        if !(a.lr > 0.0 && a.lr.is_finite())
            || !(0.0..1.0).contains(&a.beta1)
            || !(0.0..1.0).contains(&a.beta2)
            || a.eps <= 0.0
        {
            return bad(format!(
                "adam: expected lr > 0, betas in [0, 1), eps > 0; found {a:?}"
            ));
        }
        if let Some(s) = self.val_scenes.iter().find(|s| self.scenes.contains(s)) {
            return bad(format!(
                "scene `{s}` is both a training and a validation scene"
            ));
        }
        Ok(())
    }
}
