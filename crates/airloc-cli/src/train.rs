//! `airloc train` (the geometry module) and `airloc netvlad init` (k-means centroids).

use std::path::PathBuf;
use std::time::Instant;

use airloc_model::device_from_name;
use airloc_train::config::TrainConfig;
use airloc_train::kmeans::{KMeans, init_netvlad};
use airloc_train::objects::{
    ObjectEncoder, ObjectEpochMetrics, ObjectProgress, ObjectTrainConfig, train_objects,
};
use airloc_train::training::{EpochMetrics, Progress, train};
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use crate::dataset::load_scene;

/// `airloc train [flags]` trains the geometry module; `airloc train objects` an object encoder.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct TrainCommand {
    #[command(subcommand)]
    pub objects: Option<TrainSub>,
    #[command(flatten)]
    pub geometry: TrainArgs,
}

#[derive(Subcommand)]
pub enum TrainSub {
    /// Train an object encoder (the GCN baseline, or NetVLAD from its k-means start) with the
    /// object-matching loss on pairs of images of one room.
    Objects(ObjectArgs),
}

#[derive(Args)]
pub struct ObjectArgs {
    /// A TOML configuration (configs/train_objects.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// gcn or netvlad.
    #[arg(long)]
    pub encoder: Option<String>,
    #[arg(long)]
    pub data: Option<PathBuf>,
    #[arg(long, value_delimiter = ',')]
    pub scenes: Vec<String>,
    #[arg(long, value_delimiter = ',')]
    pub val_scenes: Vec<String>,
    /// NetVLAD to fine-tune (`--encoder netvlad`).
    #[arg(long)]
    pub netvlad: Option<PathBuf>,
    #[arg(long)]
    pub epochs: Option<usize>,
    #[arg(long)]
    pub lr: Option<f64>,
    /// Image pairs per batch.
    #[arg(long)]
    pub batch: Option<usize>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from a checkpoint written by a run of the same encoder and configuration.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    #[arg(long)]
    pub device: Option<String>,
}

#[derive(Args)]
pub struct TrainArgs {
    /// A TOML configuration (configs/train_geometry.toml carries the release's values).
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub data: Option<PathBuf>,
    #[arg(long, value_delimiter = ',')]
    pub scenes: Vec<String>,
    #[arg(long, value_delimiter = ',')]
    pub val_scenes: Vec<String>,
    #[arg(long)]
    pub k: Option<usize>,
    /// Frozen NetVLAD, for validating the full airloc method.
    #[arg(long)]
    pub netvlad: Option<PathBuf>,
    #[arg(long)]
    pub epochs: Option<usize>,
    #[arg(long)]
    pub lr: Option<f64>,
    #[arg(long)]
    pub batch: Option<usize>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from a checkpoint written by a run of the same configuration.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    #[arg(long)]
    pub device: Option<String>,
}

#[derive(Subcommand)]
pub enum NetvladCommand {
    /// Initialise NetVLAD from k-means centroids of database descriptors.
    Init {
        #[arg(long)]
        data: PathBuf,
        #[arg(long, value_delimiter = ',', required = true)]
        scenes: Vec<String>,
        /// Database images per room to draw descriptors from.
        #[arg(long, default_value_t = 10)]
        k: usize,
        #[arg(long, default_value_t = 32)]
        clusters: usize,
        #[arg(long, default_value_t = 50000)]
        samples: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output checkpoint (.bpk or .safetensors).
        #[arg(long)]
        out: PathBuf,
    },
}

pub struct Bars {
    epochs: ProgressBar,
    batches: ProgressBar,
}

impl Bars {
    /// An epoch bar and a batch bar.
    pub fn new(epochs: usize) -> Bars {
        let multi = MultiProgress::new();
        let style = |t: &str| {
            ProgressStyle::with_template(t)
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ")
        };
        Bars {
            epochs: multi.add(ProgressBar::new(epochs as u64).with_style(style(
                "epochs  [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}",
            ))),
            batches: multi
                .add(ProgressBar::new(1).with_style(style("batches [{bar:30}] {pos}/{len} {msg}"))),
        }
    }

    pub fn finish(&self) {
        self.batches.finish_and_clear();
        self.epochs.finish();
    }
}

impl Progress for Bars {
    fn start(&self, first: usize, epochs: usize, batches: usize) {
        self.epochs.set_length(epochs as u64);
        self.epochs.set_position(first.saturating_sub(1) as u64);
        self.batches.set_length(batches as u64);
    }
    fn batch(&self, _epoch: usize, batch: usize, loss: f32) {
        self.batches.set_position(batch as u64);
        self.batches.set_message(format!("loss {loss:.4}"));
    }
    fn epoch(&self, m: &EpochMetrics) {
        self.epochs.inc(1);
        self.batches.set_position(0);
        let pct = |v: Option<f64>| {
            v.map(|x| format!("{:.1}%", 100.0 * x))
                .unwrap_or("-".into())
        };
        self.epochs.set_message(format!(
            "train {:.4} val {} | geometry {} airloc {} appearance {}",
            m.train_loss,
            m.val_loss.map(|v| format!("{v:.4}")).unwrap_or("-".into()),
            pct(m.val_geometry_accuracy),
            pct(m.val_airloc_accuracy),
            pct(m.val_appearance_accuracy)
        ));
        self.epochs.println(format!(
            "epoch {:>3}: train loss {:.4}, val loss {}, val accuracy geometry {} airloc {} appearance {}, {:.0} queries/s, {:.1} s",
            m.epoch,
            m.train_loss,
            m.val_loss.map(|v| format!("{v:.4}")).unwrap_or("-".into()),
            pct(m.val_geometry_accuracy),
            pct(m.val_airloc_accuracy),
            pct(m.val_appearance_accuracy),
            m.queries_per_second,
            m.seconds
        ));
    }
}

impl ObjectProgress for Bars {
    fn start(&self, first: usize, epochs: usize, batches: usize) {
        Progress::start(self, first, epochs, batches);
    }
    fn batch(&self, epoch: usize, batch: usize, loss: f32) {
        Progress::batch(self, epoch, batch, loss);
    }
    fn epoch(&self, m: &ObjectEpochMetrics) {
        self.epochs.inc(1);
        self.batches.set_position(0);
        let reid = m
            .val_reid_accuracy
            .map(|x| format!("{:.1}%", 100.0 * x))
            .unwrap_or("-".into());
        let val = m.val_loss.map(|v| format!("{v:.4}")).unwrap_or("-".into());
        self.epochs.set_message(format!(
            "train {:.4} val {val} | re-id {reid}",
            m.train_loss
        ));
        self.epochs.println(format!(
            "epoch {:>3}: train loss {:.4}, val loss {val}, val re-identification {reid}, {} pairs left out (no common instance), {:.1} pairs/s, {:.1} s",
            m.epoch, m.train_loss, m.pairs_skipped, m.pairs_per_second, m.seconds
        ));
    }
}

pub fn run(cmd: TrainCommand) -> Result<()> {
    match cmd.objects {
        Some(TrainSub::Objects(a)) => run_objects(a),
        None => run_train(cmd.geometry),
    }
}

pub fn run_objects(a: ObjectArgs) -> Result<()> {
    let mut cfg = match &a.config {
        Some(p) => ObjectTrainConfig::from_toml_file(p)?,
        None => ObjectTrainConfig::default(),
    };
    if let Some(e) = &a.encoder {
        cfg.encoder = ObjectEncoder::parse(e)?;
    }
    if let Some(v) = a.data {
        cfg.data = v;
    }
    if !a.scenes.is_empty() {
        cfg.scenes = a.scenes;
    }
    if !a.val_scenes.is_empty() {
        cfg.val_scenes = a.val_scenes;
    }
    if let Some(v) = a.netvlad {
        cfg.netvlad = Some(v);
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
    if let Some(v) = a.out {
        cfg.out = v;
    }
    if let Some(v) = a.device {
        cfg.device = v;
    }
    cfg.check()?;
    let load = |names: &[String]| -> Result<Vec<_>> {
        names.iter().map(|s| load_scene(&cfg.data, s)).collect()
    };
    let train_scenes = load(&cfg.scenes)?;
    let val_scenes = load(&cfg.val_scenes)?;
    let bars = Bars::new(cfg.epochs);
    let start = Instant::now();
    let done = train_objects(&cfg, &train_scenes, &val_scenes, a.resume.as_deref(), &bars)
        .context("training the object encoder")?;
    bars.finish();
    if let Some(r) = done.initial_reid {
        println!(
            "before training: validation re-identification {:.2}%",
            100.0 * r
        );
    }
    let best = done
        .history
        .iter()
        .find(|m| m.epoch == done.best_epoch)
        .and_then(|m| m.val_reid_accuracy)
        .map(|x| format!(" (validation re-identification {:.2}%)", 100.0 * x))
        .unwrap_or_default();
    println!(
        "trained the {} encoder {} epochs on {} images in {:.1} s; best epoch {}{best}: {} (export {}); log {}",
        cfg.encoder.name(),
        done.history.len(),
        done.images,
        start.elapsed().as_secs_f64(),
        done.best_epoch,
        done.best.display(),
        done.exported.display(),
        cfg.out.join("log.csv").display()
    );
    Ok(())
}

pub fn run_train(a: TrainArgs) -> Result<()> {
    let mut cfg = match &a.config {
        Some(p) => TrainConfig::from_toml_file(p)?,
        None => TrainConfig::default(),
    };
    if let Some(v) = a.data {
        cfg.data = v;
    }
    if !a.scenes.is_empty() {
        cfg.scenes = a.scenes;
    }
    if !a.val_scenes.is_empty() {
        cfg.val_scenes = a.val_scenes;
    }
    if let Some(v) = a.k {
        cfg.k = v;
    }
    if let Some(v) = a.netvlad {
        cfg.netvlad = Some(v);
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
    if let Some(v) = a.out {
        cfg.out = v;
    }
    if let Some(v) = a.device {
        cfg.device = v;
    }
    cfg.check()?;
    let load = |names: &[String]| -> Result<Vec<_>> {
        names.iter().map(|s| load_scene(&cfg.data, s)).collect()
    };
    let train_scenes = load(&cfg.scenes)?;
    let val_scenes = load(&cfg.val_scenes)?;
    let bars = Bars::new(cfg.epochs);
    let start = Instant::now();
    let done =
        train(&cfg, &train_scenes, &val_scenes, a.resume.as_deref(), &bars).context("training")?;
    bars.finish();
    let qps: f64 = done
        .history
        .iter()
        .map(|m| m.queries_per_second)
        .sum::<f64>()
        / done.history.len().max(1) as f64;
    println!(
        "trained {} epochs on {} rooms and {} query images in {:.1} s ({qps:.0} queries/s); best epoch {}: {} (export {}); log {}",
        done.history.len(),
        done.rooms,
        done.images,
        start.elapsed().as_secs_f64(),
        done.best_epoch,
        done.best.display(),
        done.exported.display(),
        cfg.out.join("log.csv").display()
    );
    Ok(())
}

pub fn run_netvlad(cmd: NetvladCommand) -> Result<()> {
    match cmd {
        NetvladCommand::Init {
            data,
            scenes,
            k,
            clusters,
            samples,
            seed,
            out,
        } => {
            let device = device_from_name("flex")?;
            let scenes = scenes
                .iter()
                .map(|s| load_scene(&data, s))
                .collect::<Result<Vec<_>>>()?;
            let start = Instant::now();
            let settings = KMeans {
                clusters,
                samples,
                seed,
                ..KMeans::default()
            };
            let (model, config) = init_netvlad(&scenes, k, settings, &device)?;
            model.save(&config, &out)?;
            println!(
                "k-means ({clusters} clusters, up to {samples} descriptors) in {:.1} s: {}",
                start.elapsed().as_secs_f64(),
                out.display()
            );
        }
    }
    Ok(())
}
