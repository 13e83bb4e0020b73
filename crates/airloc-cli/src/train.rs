//! `airloc train` (the geometry module) and `airloc netvlad init` (k-means centroids).

use airloc_model::Checkpoint;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use airloc_data::Dataset;
use airloc_data::scene::{Descriptors, SceneData};
use airloc_model::Device;
use airloc_train::config::{GeometryTrainConfig, ObjectEncoder, ObjectTrainConfig};
use airloc_train::geometry::train_geometry;
use airloc_train::kmeans::{KMeans, init_netvlad};
use airloc_train::objects::train_objects;
use airloc_train::run::{Epoch, Measures, Progress};
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

/// `airloc train [flags]` trains the geometry module; `airloc train objects` an object encoder.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub(crate) struct TrainCommand {
    #[command(subcommand)]
    pub(crate) objects: Option<TrainSub>,
    #[command(flatten)]
    pub(crate) geometry: TrainArgs,
}

#[derive(Subcommand)]
pub(crate) enum TrainSub {
    /// Train an object encoder (the GCN baseline, or NetVLAD from its k-means start) with the
    /// object-matching loss on pairs of images of one room.
    Objects(ObjectArgs),
}

/// The flags both trainers take; each overrides its configuration's field.
#[derive(Args)]
pub(crate) struct RunArgs {
    /// A TOML configuration (configs/train_geometry.toml and configs/train_objects.toml carry
    /// the release's values).
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// The dataset: a root in the release's layout or a cache folder (the config's `data`).
    #[arg(long)]
    pub(crate) data: Option<PathBuf>,
    /// Training buildings (the release's scenes), comma-separated (the config's `buildings`).
    #[arg(long = "building", value_delimiter = ',', value_name = "NAMES")]
    pub(crate) scenes: Vec<String>,
    /// Train on the release's split instead of --building: `train` (its 11 training buildings; validation on --val-building, else the last of them, held out).
    #[arg(long, value_enum, conflicts_with = "scenes")]
    pub(crate) split: Option<crate::buildings::SplitArg>,
    /// Validation buildings, held out of training (default: the last training building, when
    /// there are two or more; never a building a table reports).
    #[arg(long = "val-building", value_delimiter = ',', value_name = "NAMES")]
    pub(crate) val_scenes: Vec<String>,
    /// Train on every training building and validate on none.
    #[arg(long, conflicts_with = "val_scenes")]
    pub(crate) no_val: bool,
    /// NetVLAD weights: frozen, for validating the full airloc method (`train`); the start to
    /// fine-tune (`train objects --encoder netvlad`).
    #[arg(long)]
    pub(crate) netvlad: Option<PathBuf>,
    /// Epochs at most (the config's `epochs`).
    #[arg(long)]
    pub(crate) epochs: Option<usize>,
    /// Adam's learning rate (the config's `[adam] lr`).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::POSITIVE))]
    pub(crate) lr: Option<f64>,
    /// Queries (`train`) or image pairs (`train objects`) per batch.
    #[arg(long)]
    pub(crate) batch: Option<usize>,
    /// Seed of initialisation, sampling and shuffling: a run is reproducible from it.
    #[arg(long)]
    pub(crate) seed: Option<u64>,
    /// Folder for the epoch checkpoints, best.bpk, log.csv and curves.png (the config's `out`).
    #[arg(long, value_parser = crate::values::output_folder)]
    pub(crate) out: Option<PathBuf>,
    /// Continue from a checkpoint written by a run of the same task and widths.
    #[arg(long)]
    pub(crate) resume: Option<PathBuf>,
}

/// A configuration read from `--config` (or the default) with the flags of `RunArgs` applied:
/// both configurations name these fields alike.
macro_rules! configure {
    ($config:ty, $a:expr) => {
        configure!($config, $a, <$config>::default())
    };
    ($config:ty, $a:expr, $base:expr) => {{
        let a: &RunArgs = $a;
        if a.config.is_none() && a.data.is_none() {
            return Err(crate::Usage(
                "name the data: --config FILE (configs/ holds the release's settings and the synthetic world's) or --data DIR with --building NAMES"
                    .into(),
            )
            .into());
        }
        let mut cfg = match &a.config {
            Some(p) => <$config>::from_toml_file(p)?,
            None => $base,
        };
        if let Some(v) = &a.data {
            cfg.data = v.clone();
        }
        let named = crate::buildings::training(&a.scenes, a.split)?;
        if !named.is_empty() {
            cfg.scenes = named;
        }
        if !a.val_scenes.is_empty() {
            cfg.val_scenes = a.val_scenes.clone();
        }
        if a.split.is_some() {
            // The split's validation buildings come out of the split (by default its last), not
            // from the configuration, whose buildings are another dataset's.
            cfg.scenes.retain(|s| !a.val_scenes.contains(s));
            if a.val_scenes.is_empty() {
                cfg.val_scenes.clear();
            }
        }
        if let Some(v) = &a.netvlad {
            cfg.netvlad = Some(v.clone());
        }
        if let Some(v) = a.epochs {
            cfg.epochs = v;
        }
        if let Some(v) = a.lr {
            cfg.adam.lr = v;
        }
        if let Some(v) = a.batch {
            cfg.batch = v;
        }
        if let Some(v) = a.seed {
            cfg.seed = v;
        }
        if let Some(v) = &a.out {
            cfg.out = v.clone();
        }
        hold_out(&mut cfg.scenes, &mut cfg.val_scenes, a.no_val);
        cfg
    }};
}

/// Without validation buildings, the last of two or more training buildings is held out for
/// validation (and said so), unless `--no-val`.
fn hold_out(scenes: &mut Vec<String>, val: &mut Vec<String>, no_val: bool) {
    if no_val {
        val.clear();
    } else if val.is_empty()
        && scenes.len() >= 2
        && let Some(v) = scenes.pop()
    {
        tracing::info!(
            "validating on training building {v}, held out of training (choose with --val-building; --no-val trains on all)"
        );
        val.push(v);
    }
}

#[derive(Args)]
pub(crate) struct ObjectArgs {
    /// Which encoder to train (the config's `encoder`).
    #[arg(long, value_enum)]
    pub(crate) encoder: Option<ObjectEncoder>,
    #[command(flatten)]
    pub(crate) run: RunArgs,
}

/// A geometry training recipe by name: the model's widths and the optimiser's settings, with
/// the data, buildings and output left to the flags.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum Recipe {
    /// The release's (REFERENCE.md section 4, configs/train_geometry.toml): points encoder
    /// 12-32-64-128-256, hidden 512, 8 heads, 1,024 out, lr 1e-4, 35 epochs. Its checkpoints are
    /// the release's and load in its code.
    Release,
    /// This project's (configs/train_geometry_synthetic.toml, the quickstart's): points encoder
    /// 12-32-64-128, hidden 128, 4 heads, 256 out, lr 3e-4 chosen on a validation building,
    /// standardised first-layer inputs, 25 epochs; it learns where the release's recipe learns
    /// little (docs/training.md). Its checkpoints need this project: the release's code fixes
    /// its widths.
    Recommended,
}

/// The recommended recipe's file, embedded: the quickstart trains with it.
const RECOMMENDED: &str = include_str!("../../../configs/train_geometry_synthetic.toml");

/// The recommended recipe's file as written (its synthetic world's paths and buildings
/// included): the quickstart's and `study`'s training.
pub(crate) fn recommended_file() -> Result<GeometryTrainConfig> {
    toml::from_str(RECOMMENDED).context("the built-in recommended recipe")
}

impl Recipe {
    /// The recipe's configuration, its paths and buildings the release's defaults.
    pub(crate) fn config(self) -> Result<GeometryTrainConfig> {
        let mut cfg = GeometryTrainConfig::default();
        if self == Recipe::Recommended {
            let recipe = recommended_file()?;
            let (data, out) = (cfg.data.clone(), cfg.out.clone());
            cfg = GeometryTrainConfig {
                data,
                out,
                netvlad: None,
                ..recipe
            };
            cfg.scenes.clear();
            cfg.val_scenes.clear();
        }
        Ok(cfg)
    }
}

#[derive(Args)]
pub(crate) struct TrainArgs {
    /// The recipe, unless --config names a file: `release` (the default) or `recommended`.
    #[arg(long, value_enum, conflicts_with = "config")]
    pub(crate) recipe: Option<Recipe>,
    /// Database images per room (validation's K, and the least a training room is given).
    #[arg(long)]
    pub(crate) k: Option<usize>,
    /// Draw each training room's K per step from K up to this (the release: always K).
    #[arg(long)]
    pub(crate) k_max: Option<usize>,
    /// Use training rooms' database images beyond the largest K as extra queries.
    #[arg(long)]
    pub(crate) database_queries: bool,
    /// The chance that a training query is one image alone rather than a pair (the release: 0).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::UNIT))]
    pub(crate) single_images: Option<f64>,
    /// Score each step against the queries' own rooms and this many others drawn at random, not every training room (the release: every room).
    #[arg(long)]
    pub(crate) negatives: Option<usize>,
    /// Dropout on the attention's hidden layer while training (the paper's GAT: 0.5; the release: 0).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::CHANCE))]
    pub(crate) dropout: Option<f64>,
    /// Who computes the steps: host (forward and backward by hand on host buffers; the default on flex and ndarray) or burn (burn's autodiff on the device; the default on wgpu). Both reproduce the release's steps
    #[arg(long, value_enum)]
    pub(crate) engine: Option<crate::device::EngineArg>,
    #[command(flatten)]
    pub(crate) run: RunArgs,
}

#[derive(Subcommand)]
pub(crate) enum NetvladCommand {
    /// Initialise NetVLAD from k-means centroids of database descriptors.
    Init {
        /// The dataset: a root in the release's layout or a cache folder.
        #[arg(long)]
        data: PathBuf,
        /// Buildings to draw descriptors from (the release's scenes), comma-separated: training
        /// buildings, never those a table reports.
        #[arg(
            long = "building",
            value_delimiter = ',',
            value_name = "NAMES",
            required_unless_present = "split"
        )]
        scenes: Vec<String>,
        /// The release's split instead of --building: `train` (its 11 training buildings).
        #[arg(long, value_enum, conflicts_with = "scenes")]
        split: Option<crate::buildings::SplitArg>,
        /// Database images per room to draw descriptors from.
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// Clusters (NetVLAD's K; the release's 32).
        #[arg(long, default_value_t = 32)]
        clusters: usize,
        /// Descriptors sampled for k-means.
        #[arg(long, default_value_t = 50000)]
        samples: usize,
        /// Seed of the sampling and of k-means++.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output checkpoint (.bpk or .safetensors).
        #[arg(long, value_parser = crate::values::output(&["bpk", "safetensors"], false))]
        out: PathBuf,
    },
}

pub(crate) struct Bars {
    epochs: ProgressBar,
    batches: ProgressBar,
    /// Printed before each epoch's line (which run it is, when runs go side by side).
    label: String,
}

impl Bars {
    /// An epoch bar and a batch bar.
    pub(crate) fn new(epochs: usize) -> Bars {
        Bars::within(&crate::log::multi(), "", epochs)
    }

    /// The bars of one of several runs going side by side in `multi`, their lines headed by
    /// `label`.
    pub(crate) fn within(multi: &MultiProgress, label: &str, epochs: usize) -> Bars {
        let style = |t: &str| {
            ProgressStyle::with_template(&format!("{label:<9}{t}"))
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ")
        };
        Bars {
            epochs: multi.add(crate::log::bar(epochs as u64).with_style(style(
                "epochs  [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}",
            ))),
            batches: multi
                .add(crate::log::bar(1).with_style(style("batches [{bar:30}] {pos}/{len} {msg}"))),
            label: if label.is_empty() {
                String::new()
            } else {
                format!("{label}: ")
            },
        }
    }

    pub(crate) fn finish(&self) {
        self.batches.finish_and_clear();
        self.epochs.finish();
    }
}

impl<M: Measures> Progress<M> for Bars {
    fn start(&self, first: usize, epochs: usize, batches: usize) {
        self.epochs.set_length(epochs as u64);
        self.epochs.set_position(first.saturating_sub(1) as u64);
        self.batches.set_length(batches as u64);
    }
    fn batch(&self, _epoch: usize, batch: usize, loss: f32) {
        self.batches.set_position(batch as u64);
        self.batches.set_message(format!("loss {loss:.4}"));
    }
    fn epoch(&self, m: &Epoch<M>) {
        self.epochs.inc(1);
        self.batches.set_position(0);
        let summary = m.measured.summary();
        self.epochs
            .set_message(format!("train {:.4} | {summary}", m.train_loss));
        let line = format!(
            "{}epoch {:>3}: train loss {:.4}, {summary}, {:.1} {}/s, {:.1} s",
            self.label,
            m.epoch,
            m.train_loss,
            m.items_per_second,
            M::ITEMS,
            m.seconds
        );
        // indicatif prints nothing when its output (stderr) is not a terminal, and prints to
        // stderr: a log of stdout gets every epoch's line either way.
        if self.epochs.is_hidden() || !std::io::stdout().is_terminal() {
            println!("{line}");
        } else {
            self.epochs.println(line);
        }
    }
    fn warn(&self, message: &str) {
        self.epochs.suspend(|| tracing::warn!("{message}"));
    }
}

/// The training and the validation scenes of a dataset, loaded.
/// The training and validation scenes; `train_descriptors` says whether training reads the
/// training scenes' descriptors (the geometry module does not).
fn split(
    data: &Path,
    train: &[String],
    val: &[String],
    train_descriptors: Descriptors,
) -> Result<(Vec<SceneData>, Vec<SceneData>)> {
    let dataset = Dataset::open(data)?;
    Ok((
        dataset.load_all_with(train, train_descriptors)?,
        dataset.load_all(val)?,
    ))
}

pub(crate) fn run(cmd: TrainCommand, device: &Device) -> Result<()> {
    match cmd.objects {
        Some(TrainSub::Objects(a)) => run_objects(a, device),
        None => run_geometry(cmd.geometry, device),
    }
}

pub(crate) fn run_objects(a: ObjectArgs, device: &Device) -> Result<()> {
    let mut cfg = configure!(ObjectTrainConfig, &a.run);
    if let Some(e) = a.encoder {
        cfg.encoder = e;
    }
    cfg.check()?;
    let (train_scenes, val_scenes) =
        split(&cfg.data, &cfg.scenes, &cfg.val_scenes, Descriptors::Load)?;
    let bars = Bars::new(cfg.epochs);
    let start = Instant::now();
    let trained = train_objects(
        &cfg,
        &train_scenes,
        &val_scenes,
        a.run.resume.as_deref(),
        device,
        &bars,
    )
    .context("training the object encoder")?;
    bars.finish();
    let done = &trained.run;
    if let Some(r) = done.initial.as_ref().and_then(|m| m.val_reid_accuracy) {
        let floor = trained
            .val_floor
            .map(|f| {
                format!(
                    "; an object's mean descriptor, no learning: {:.2}%",
                    100.0 * f
                )
            })
            .unwrap_or_default();
        println!(
            "before training: validation re-identification {:.2}%{floor}",
            100.0 * r
        );
    }
    let best = done
        .history
        .iter()
        .find(|m| m.epoch == done.best_epoch)
        .and_then(|m| m.measured.val_reid_accuracy)
        .map(|x| format!(" (validation re-identification {:.2}%)", 100.0 * x))
        .unwrap_or_default();
    println!(
        "trained the {} encoder {} epochs on {} images in {:.1} s; best epoch {}{best}: {} (export {}); log {}",
        cfg.encoder.name(),
        done.history.len(),
        trained.images,
        start.elapsed().as_secs_f64(),
        done.best_epoch,
        done.best.display(),
        done.exported.display(),
        cfg.out.join("log.csv").display()
    );
    Ok(())
}

pub(crate) fn run_geometry(a: TrainArgs, device: &Device) -> Result<()> {
    let base = a.recipe.unwrap_or(Recipe::Release).config()?;
    let mut cfg = configure!(GeometryTrainConfig, &a.run, base);
    if let Some(v) = a.k {
        cfg.k = v;
    }
    if a.k_max.is_some() {
        cfg.k_max = a.k_max;
    }
    if a.database_queries {
        cfg.database_queries = true;
    }
    if let Some(v) = a.single_images {
        cfg.single_images = v;
    }
    if a.negatives.is_some() {
        cfg.negatives = a.negatives;
    }
    if let Some(v) = a.dropout {
        cfg.dropout = v;
    }
    if let Some(e) = a.engine {
        cfg.engine = Some(e.engine());
    }
    cfg.check()?;
    let (train_scenes, val_scenes) =
        split(&cfg.data, &cfg.scenes, &cfg.val_scenes, Descriptors::Skip)?;
    let bars = Bars::new(cfg.epochs);
    let start = Instant::now();
    let trained = train_geometry(
        &cfg,
        &train_scenes,
        &val_scenes,
        a.run.resume.as_deref(),
        device,
        &bars,
    )
    .context("training")?;
    bars.finish();
    let done = &trained.run;
    let qps: f64 = done.history.iter().map(|m| m.items_per_second).sum::<f64>()
        / done.history.len().max(1) as f64;
    println!(
        "trained {} epochs on {} rooms and {} query images in {:.1} s ({qps:.0} queries/s); best epoch {}: {} (export {}); log {}",
        done.history.len(),
        trained.rooms,
        trained.images,
        start.elapsed().as_secs_f64(),
        done.best_epoch,
        done.best.display(),
        done.exported.display(),
        cfg.out.join("log.csv").display()
    );
    if let Some(c) = &trained.ensemble {
        println!(
            "ensemble chosen on validation: T_diff {} w {}, airloc {:.2}% on {} validation queries (the paper's T_diff {} w {}: {:.2}%); {}",
            c.ensemble.t_diff,
            c.ensemble.w,
            100.0 * c.val_accuracy,
            c.val_queries,
            airloc_infer::Ensemble::default().t_diff,
            airloc_infer::Ensemble::default().w,
            100.0 * c.paper_val_accuracy,
            cfg.out
                .join(airloc_train::geometry::ENSEMBLE_FILE)
                .display()
        );
    }
    Ok(())
}

pub(crate) fn run_netvlad(cmd: NetvladCommand, device: &Device) -> Result<()> {
    match cmd {
        NetvladCommand::Init {
            data,
            scenes,
            split,
            k,
            clusters,
            samples,
            seed,
            out,
        } => {
            let names = crate::buildings::training(&scenes, split)?;
            let scenes = Dataset::open(&data)?.load_all(&names)?;
            let start = Instant::now();
            let spinner = crate::log::spinner().with_message(format!(
                "k-means: {clusters} clusters over up to {samples} descriptors"
            ));
            spinner.enable_steady_tick(std::time::Duration::from_millis(200));
            let settings = KMeans {
                clusters,
                samples,
                seed,
                ..KMeans::default()
            };
            let model = init_netvlad(&scenes, k, settings, device)?;
            spinner.finish_and_clear();
            model.save(&out)?;
            crate::log::status!(
                "k-means ({clusters} clusters, up to {samples} descriptors) in {:.1} s: {}",
                start.elapsed().as_secs_f64(),
                out.display()
            );
        }
    }
    Ok(())
}
