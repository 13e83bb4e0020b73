//! The two training configurations, TOML files whose every field a flag can override:
//! [`GeometryTrainConfig`] (`configs/train_geometry.toml` holds the release's values) and
//! [`ObjectTrainConfig`] (`configs/train_objects.toml`). A model's widths are the model's own
//! configuration (`GeometryConfig`, `GcnConfig`): a TOML table names the fields it changes.

use std::path::{Path, PathBuf};

use airloc_infer::Ensemble;
use airloc_model::loss::Margins;
use airloc_model::{Engine, GcnConfig, GeometryConfig};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize};

use crate::adam::AdamSettings;
use crate::run::RunSettings;
use crate::{Result, TrainError};

/// What both configurations do alike with the fields they share (`epochs`, `batch`, `seed`,
/// `keep_last`, `adam`, `out`, the margins).
macro_rules! run_config {
    ($config:ty) => {
        impl $config {
            /// Read a TOML file; unknown fields and wrong types are errors naming the file and
            /// field.
            pub fn from_toml_file(path: &Path) -> Result<Self> {
                from_toml_file(path)
            }

            pub(crate) fn to_toml(&self) -> String {
                toml::to_string_pretty(self).unwrap_or_default()
            }

            /// The loss's margins.
            pub fn margins(&self) -> Margins {
                Margins {
                    positive: self.positive_margin,
                    negative: self.negative_margin,
                }
            }

            /// What the training loop needs.
            pub fn run(&self) -> RunSettings {
                RunSettings {
                    epochs: self.epochs,
                    batch: self.batch,
                    seed: self.seed,
                    keep_last: self.keep_last,
                    patience: self.patience,
                    adam: self.adam,
                    out: self.out.clone(),
                    config_toml: self.to_toml(),
                }
            }
        }
    };
}

/// Everything a run of the geometry module needs.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeometryTrainConfig {
    /// Dataset root (release layout) or cache folder.
    pub data: PathBuf,
    /// Training buildings (the release's scenes; the file's `buildings`, formerly `scenes`).
    #[serde(rename = "buildings")]
    pub scenes: Vec<String>,
    /// Held-out buildings validated each epoch (none: no validation, the last epoch is the best).
    #[serde(rename = "val_buildings")]
    pub val_scenes: Vec<String>,
    /// Database images per room (validation's K, and the least a training room is given).
    pub k: usize,
    /// Draw each training room's K per step from `k..=k_max` (unset: always `k`, the release's).
    pub k_max: Option<usize>,
    /// Use a training room's database images beyond `k_max` as extra queries (the release: its
    /// query images only).
    pub database_queries: bool,
    /// The chance that a training query is one image alone instead of a pair (the release: 0,
    /// always pairs).
    pub single_images: f64,
    /// Score each step's queries against their own rooms and this many other training rooms
    /// drawn at random, not every room (the release: every room).
    pub negatives: Option<usize>,
    /// Dropout on the attention's hidden layer (layer 1's output) during training: the paper's
    /// GAT uses 0.5, the release's module none (0).
    pub dropout: f64,
    /// Frozen NetVLAD weights, for the validation of the full `airloc` method.
    pub netvlad: Option<PathBuf>,
    /// Epochs to train.
    pub epochs: usize,
    /// Queries per batch, each batch against all training rooms.
    pub batch: usize,
    /// The seed of the run's random draws.
    pub seed: u64,
    /// The optimiser's settings.
    pub adam: AdamSettings,
    /// The loss's positive margin ([`Margins::positive`]).
    pub positive_margin: f64,
    /// The loss's negative margin ([`Margins::negative`]).
    pub negative_margin: f64,
    /// The ensemble used when validating `airloc` (a TOML table `[ensemble]` with `t_diff`
    /// and `w`; unset: the paper's).
    pub ensemble: Ensemble,
    /// Where checkpoints, the log and the plot go.
    pub out: PathBuf,
    /// Standardise the raw pixel features for the first layer: its initial weights and bias
    /// absorb the training features' mean and spread, and its Adam steps are scaled by the
    /// spread, which is Adam on standardised inputs in the release's architecture (checkpoints
    /// stay the release's). Off reproduces the release's training.
    pub standardize: bool,
    /// Epoch checkpoints kept besides the best (the oldest are removed; 0 keeps all).
    pub keep_last: usize,
    /// Stop when validation has not improved for this many epochs (`epochs` is then the most).
    pub patience: Option<usize>,
    /// Validate on the first this many query images of each held-out room (default: all).
    pub val_queries_per_room: Option<usize>,
    /// The geometry module's widths (the release's by default; a table names those it changes).
    #[serde(deserialize_with = "geometry_widths")]
    pub model: GeometryConfig,
    /// Who computes the steps: `host` (forward and backward by hand on host buffers) or `burn`
    /// (burn's autodiff on the device). Unset: host on the CPU backends, burn elsewhere.
    pub engine: Option<Engine>,
}

impl Default for GeometryTrainConfig {
    fn default() -> Self {
        let (margins, ensemble) = (Margins::default(), Ensemble::default());
        GeometryTrainConfig {
            data: PathBuf::from("datasets/synthetic"),
            scenes: Vec::new(),
            val_scenes: Vec::new(),
            k: 1,
            k_max: None,
            database_queries: false,
            single_images: 0.0,
            negatives: None,
            dropout: 0.0,
            netvlad: None,
            epochs: 35,
            batch: 16,
            seed: 0,
            adam: AdamSettings::default(),
            positive_margin: margins.positive,
            negative_margin: margins.negative,
            ensemble,
            out: PathBuf::from("checkpoints/geometry"),
            keep_last: 3,
            patience: None,
            val_queries_per_room: None,
            standardize: false,
            model: GeometryConfig::new(),
            engine: None,
        }
    }
}

run_config!(GeometryTrainConfig);

impl GeometryTrainConfig {
    /// How epochs draw queries and steps their rooms.
    pub(crate) fn sampling(&self) -> crate::data::Sampling {
        crate::data::Sampling {
            k_max: self.k_max.unwrap_or(self.k),
            database_queries: self.database_queries,
            single: self.single_images,
            negatives: self.negatives,
        }
    }

    /// Refuse settings that cannot train.
    pub fn check(&self) -> Result<()> {
        if self.k == 0 {
            return Err(TrainError::Config(format!(
                "k must be 1 or more, found k = {}",
                self.k
            )));
        }
        if self.k_max.is_some_and(|m| m < self.k) {
            return Err(TrainError::Config(format!(
                "k_max must be k ({}) or more, found k_max = {}",
                self.k,
                self.k_max.unwrap_or(0)
            )));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(TrainError::Config(format!(
                "dropout is a chance in [0, 1), found {}",
                self.dropout
            )));
        }
        if !(0.0..=1.0).contains(&self.single_images) {
            return Err(TrainError::Config(format!(
                "single_images is a chance between 0 and 1, found {}",
                self.single_images
            )));
        }
        if self.val_queries_per_room == Some(0) {
            return Err(TrainError::Config(
                "val_queries_per_room must be 1 or more (leave it out for all queries)".into(),
            ));
        }
        check_run(
            &self.scenes,
            &self.val_scenes,
            self.batch,
            self.epochs,
            &self.adam,
        )
    }
}

/// Which object encoder to train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum ObjectEncoder {
    /// The GCN baseline, trained from scratch.
    Gcn,
    /// NetVLAD, fine-tuned from its k-means start.
    Netvlad,
}

impl ObjectEncoder {
    /// The encoder named `gcn` or `netvlad`.
    pub fn parse(name: &str) -> Result<ObjectEncoder> {
        match name {
            "gcn" => Ok(ObjectEncoder::Gcn),
            "netvlad" => Ok(ObjectEncoder::Netvlad),
            other => Err(TrainError::Config(format!(
                "unknown encoder `{other}`: expected gcn or netvlad"
            ))),
        }
    }

    /// Its name, as [`ObjectEncoder::parse`] reads it.
    pub fn name(self) -> &'static str {
        match self {
            ObjectEncoder::Gcn => "gcn",
            ObjectEncoder::Netvlad => "netvlad",
        }
    }
}

/// Everything a run of an object encoder needs.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectTrainConfig {
    /// The dataset's root.
    pub data: PathBuf,
    /// Training buildings (the file's `buildings`, formerly `scenes`).
    #[serde(rename = "buildings")]
    pub scenes: Vec<String>,
    /// Validation buildings (`val_buildings`, formerly `val_scenes`).
    #[serde(rename = "val_buildings")]
    pub val_scenes: Vec<String>,
    /// The encoder to train.
    pub encoder: ObjectEncoder,
    /// NetVLAD to start from (`--encoder netvlad`: required; the k-means initialisation).
    pub netvlad: Option<PathBuf>,
    /// Epochs to train.
    pub epochs: usize,
    /// Image pairs per batch.
    pub batch: usize,
    /// The seed of the run's random draws.
    pub seed: u64,
    /// The optimiser's settings.
    pub adam: AdamSettings,
    /// The loss's positive margin ([`Margins::positive`]).
    pub positive_margin: f64,
    /// The loss's negative margin ([`Margins::negative`]).
    pub negative_margin: f64,
    /// The run's folder: checkpoints, `log.csv`, the curves.
    pub out: PathBuf,
    /// Epoch checkpoints kept (0: all).
    pub keep_last: usize,
    /// Stop when validation has not improved for this many epochs (`epochs` is then the most).
    pub patience: Option<usize>,
    /// Query images per room in training and validation pairs (default: all).
    pub queries_per_room: Option<usize>,
    /// Keypoints per object in training and validation: a larger object keeps an evenly
    /// strided subset (default: all). A GCN keeps the limit in its checkpoint and encodes
    /// within it everywhere; NetVLAD, trained so, still encodes every keypoint.
    pub max_points: Option<usize>,
    /// The GCN's widths (the release's by default; a table names those it changes).
    #[serde(deserialize_with = "gcn_widths")]
    pub gcn: GcnConfig,
}

impl Default for ObjectTrainConfig {
    fn default() -> Self {
        let margins = Margins::default();
        ObjectTrainConfig {
            data: PathBuf::from("datasets/synthetic"),
            scenes: Vec::new(),
            val_scenes: Vec::new(),
            encoder: ObjectEncoder::Gcn,
            netvlad: None,
            epochs: 10,
            batch: 8,
            seed: 7,
            adam: AdamSettings::default(),
            positive_margin: margins.positive,
            negative_margin: margins.negative,
            out: PathBuf::from("checkpoints/objects"),
            keep_last: 3,
            patience: None,
            queries_per_room: None,
            max_points: None,
            gcn: GcnConfig::new(),
        }
    }
}

run_config!(ObjectTrainConfig);

impl ObjectTrainConfig {
    /// The GCN to train: `gcn`'s widths, within `max_points`.
    pub(crate) fn gcn_config(&self) -> GcnConfig {
        GcnConfig {
            max_points: self.max_points,
            ..self.gcn.clone()
        }
    }

    /// What training and validation pairs take of each room.
    pub fn pair_limits(&self) -> crate::data::PairLimits {
        crate::data::PairLimits {
            queries_per_room: self.queries_per_room,
            max_points: self.max_points,
        }
    }

    /// Refuse settings that cannot train.
    pub fn check(&self) -> Result<()> {
        if self.encoder == ObjectEncoder::Netvlad && self.netvlad.is_none() {
            return Err(TrainError::Config("--encoder netvlad fine-tunes a NetVLAD: give its start with --netvlad (`airloc netvlad init` makes one)".into()));
        }
        if self.gcn.max_points.is_some() {
            return Err(TrainError::Config(
                "[gcn] max_points: set `max_points` at the top level, where it limits the pairs too"
                    .into(),
            ));
        }
        check_run(
            &self.scenes,
            &self.val_scenes,
            self.batch,
            self.epochs,
            &self.adam,
        )
    }
}

fn from_toml_file<C: DeserializeOwned>(path: &Path) -> Result<C> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
    toml::from_str(&text).map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))
}

/// The checks both configurations share.
fn check_run(
    scenes: &[String],
    val_scenes: &[String],
    batch: usize,
    epochs: usize,
    a: &AdamSettings,
) -> Result<()> {
    let bad = |m: String| Err(TrainError::Config(m));
    if scenes.is_empty() {
        return bad(
            "no training buildings: set `buildings` in the configuration, or --building (or --split train)"
                .into(),
        );
    }
    if batch == 0 || epochs == 0 {
        return bad(format!(
            "batch and epochs must be 1 or more, found batch = {batch}, epochs = {epochs}"
        ));
    }
    if !(a.lr > 0.0 && a.lr.is_finite())
        || !(0.0..1.0).contains(&a.beta1)
        || !(0.0..1.0).contains(&a.beta2)
        || a.eps <= 0.0
    {
        return bad(format!(
            "adam: expected lr > 0, betas in [0, 1), eps > 0; found {a:?}"
        ));
    }
    if let Some(s) = val_scenes.iter().find(|s| scenes.contains(s)) {
        return bad(format!(
            "building `{s}` is both a training and a validation building"
        ));
    }
    Ok(())
}

fn geometry_widths<'de, D: Deserializer<'de>>(d: D) -> Result<GeometryConfig, D::Error> {
    over_defaults(d, GeometryConfig::new())
}

fn gcn_widths<'de, D: Deserializer<'de>>(d: D) -> Result<GcnConfig, D::Error> {
    over_defaults(d, GcnConfig::new())
}

/// A model configuration from a table that names only the fields it changes; a field the
/// configuration does not have is an error naming it.
fn over_defaults<'de, D, C>(d: D, defaults: C) -> Result<C, D::Error>
where
    D: Deserializer<'de>,
    C: Serialize + DeserializeOwned,
{
    use serde::de::Error;
    let given = toml::Table::deserialize(d)?;
    let mut table = toml::Table::try_from(&defaults).map_err(D::Error::custom)?;
    for (key, value) in given {
        if !table.contains_key(&key) {
            let known: Vec<&str> = table.keys().map(String::as_str).collect();
            return Err(D::Error::custom(format!(
                "unknown field `{key}`, expected one of {}",
                known.join(", ")
            )));
        }
        table.insert(key, value);
    }
    toml::Value::Table(table)
        .try_into()
        .map_err(D::Error::custom)
}
