//! Training the object encoders (the GCN baseline, or NetVLAD fine-tuned from its k-means
//! initialisation) with the object-matching loss: two images of one room, the objects that share
//! an instance id are the positives, every other pair a negative.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use airloc_data::scene::SceneData;
use airloc_model::checkpoint::{CONFIG_KEY, KIND_KEY};
use airloc_model::loss::{Margins, room_matching_loss};
use airloc_model::nn::{l2_normalize, tensor_from, to_vec};
use airloc_model::state::{StateDict, write_atomic};
use airloc_model::{Device, Gcn, GcnConfig, NetVlad, NetVladConfig, device_from_name};
use burn::module::Module;
use burn::tensor::Tensor;
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::adam::{Adam, AdamSettings, parameter_sizes};
use crate::training::{RunState, TRAIN_KEY};
use crate::{Result, TrainError};

/// Which object encoder to train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObjectEncoder {
    Gcn,
    Netvlad,
}

impl ObjectEncoder {
    pub fn parse(name: &str) -> Result<ObjectEncoder> {
        match name {
            "gcn" => Ok(ObjectEncoder::Gcn),
            "netvlad" => Ok(ObjectEncoder::Netvlad),
            other => Err(TrainError::Config(format!(
                "unknown encoder `{other}`: expected gcn or netvlad"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ObjectEncoder::Gcn => "gcn",
            ObjectEncoder::Netvlad => "netvlad",
        }
    }
}

/// Widths of the GCN to train (the release's by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GcnWidths {
    pub points_encoder_dims: Vec<usize>,
    pub hidden_dim: usize,
    pub nheads: usize,
    pub nout: usize,
}

impl Default for GcnWidths {
    fn default() -> Self {
        let c = GcnConfig::new();
        GcnWidths {
            points_encoder_dims: c.points_encoder_dims,
            hidden_dim: c.hidden_dim,
            nheads: c.nheads,
            nout: c.nout,
        }
    }
}

impl GcnWidths {
    pub fn config(&self) -> GcnConfig {
        GcnConfig::new()
            .with_points_encoder_dims(self.points_encoder_dims.clone())
            .with_hidden_dim(self.hidden_dim)
            .with_nheads(self.nheads)
            .with_nout(self.nout)
    }
}

/// `configs/train_objects.toml`: every field a flag can override.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectTrainConfig {
    pub data: PathBuf,
    pub scenes: Vec<String>,
    pub val_scenes: Vec<String>,
    pub encoder: ObjectEncoder,
    /// NetVLAD to start from (`--encoder netvlad`: required; the k-means initialisation).
    pub netvlad: Option<PathBuf>,
    pub epochs: usize,
    /// Image pairs per batch.
    pub batch: usize,
    pub seed: u64,
    pub adam: AdamSettings,
    pub positive_margin: f64,
    pub negative_margin: f64,
    pub out: PathBuf,
    pub device: String,
    /// Epoch checkpoints kept (0: all).
    pub keep_last: usize,
    pub gcn: GcnWidths,
}

impl Default for ObjectTrainConfig {
    fn default() -> Self {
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
            positive_margin: 1.0,
            negative_margin: 0.2,
            out: PathBuf::from("checkpoints/objects"),
            device: "flex".into(),
            keep_last: 3,
            gcn: GcnWidths::default(),
        }
    }
}

impl ObjectTrainConfig {
    /// Read a TOML file; unknown fields and wrong types are errors naming the file and field.
    pub fn from_toml_file(path: &Path) -> Result<ObjectTrainConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
        toml::from_str(&text).map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    pub fn check(&self) -> Result<()> {
        let bad = |m: String| Err(TrainError::Config(m));
        if self.scenes.is_empty() {
            return bad("no training scenes (set `scenes` or --scenes)".into());
        }
        if self.batch == 0 || self.epochs == 0 {
            return bad(format!(
                "batch and epochs must be 1 or more, found batch = {}, epochs = {}",
                self.batch, self.epochs
            ));
        }
        if !(self.adam.lr > 0.0 && self.adam.lr.is_finite()) {
            return bad(format!("adam.lr must be positive, found {}", self.adam.lr));
        }
        if self.encoder == ObjectEncoder::Netvlad && self.netvlad.is_none() {
            return bad("--encoder netvlad fine-tunes a NetVLAD: give its start with --netvlad (`airloc netvlad init` makes one)".into());
        }
        if let Some(s) = self.val_scenes.iter().find(|s| self.scenes.contains(s)) {
            return bad(format!(
                "scene `{s}` is both a training and a validation scene"
            ));
        }
        Ok(())
    }
}

/// One object of one image: its instance id, positions (row, col) and descriptors.
#[derive(Debug, Clone)]
pub struct TrainObject {
    pub id: String,
    pub points: Vec<f32>,
    pub descs: Vec<f32>,
}

/// The images of every room of some scenes, objects with more than 3 keypoints only.
#[derive(Debug, Clone)]
pub struct PairSet {
    /// Per room, its images (database and query), each a list of objects.
    pub rooms: Vec<Vec<Vec<TrainObject>>>,
}

/// Two images of one room: `(room, image a, image b)`.
pub type Pair = (usize, usize, usize);

impl PairSet {
    pub fn new(scenes: &[SceneData]) -> PairSet {
        let mut rooms = Vec::new();
        for s in scenes {
            for room in &s.rooms {
                let key = s.room_key(&room.name);
                let objects = |img: &airloc_data::reloc::ImageObjects| -> Vec<TrainObject> {
                    img.objects
                        .iter()
                        .filter(|o| o.points.len() > 3)
                        .map(|o| TrainObject {
                            id: o.id.clone(),
                            points: o.points.iter().flatten().copied().collect(),
                            descs: o.descs.clone(),
                        })
                        .collect()
                };
                let mut images: Vec<Vec<TrainObject>> =
                    room.images.iter().map(|(_, img)| objects(img)).collect();
                images.extend(
                    s.queries
                        .iter()
                        .filter(|q| q.room_key == key)
                        .map(|q| objects(&q.image)),
                );
                images.retain(|i| !i.is_empty());
                rooms.push(images);
            }
        }
        PairSet { rooms }
    }

    pub fn image_count(&self) -> usize {
        self.rooms.iter().map(Vec::len).sum()
    }

    fn shares_an_instance(&self, (r, a, b): Pair) -> bool {
        let ids: BTreeSet<&str> = self.rooms[r][a].iter().map(|o| o.id.as_str()).collect();
        self.rooms[r][b].iter().any(|o| ids.contains(o.id.as_str()))
    }

    /// Each image with another of its room drawn at random (seeded), shuffled; pairs with no
    /// common instance are left out and counted.
    pub fn epoch_pairs(&self, seed: u64) -> (Vec<Pair>, usize) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut pairs, skipped) = self.pairs_with(|a, n| {
            let b = rng.random_range(0..n - 1);
            if b >= a { b + 1 } else { b }
        });
        for i in (1..pairs.len()).rev() {
            let j = rng.random_range(0..=i);
            pairs.swap(i, j);
        }
        (pairs, skipped)
    }

    /// Deterministic pairs for validation: each image with the next of its room (wrapping).
    pub fn fixed_pairs(&self) -> (Vec<Pair>, usize) {
        self.pairs_with(|a, n| (a + 1) % n)
    }

    /// Each image `a` of every room of `n >= 2` images with image `partner(a, n)`, in order;
    /// pairs with no common instance are left out and counted.
    fn pairs_with(&self, mut partner: impl FnMut(usize, usize) -> usize) -> (Vec<Pair>, usize) {
        let mut pairs = Vec::new();
        let mut skipped = 0;
        for (r, images) in self.rooms.iter().enumerate() {
            let n = images.len();
            if n < 2 {
                continue;
            }
            for a in 0..n {
                let p = (r, a, partner(a, n));
                if self.shares_an_instance(p) {
                    pairs.push(p);
                } else {
                    skipped += 1;
                }
            }
        }
        (pairs, skipped)
    }
}

/// The encoder being trained.
#[derive(Debug, Clone)]
pub enum Encoder {
    Gcn(Gcn),
    Netvlad(NetVlad),
}

impl Encoder {
    /// Unit descriptors `[objects, D]` of one image's objects.
    pub fn encode(&self, objects: &[TrainObject], device: &Device) -> Result<Tensor<2>> {
        Ok(self.encode_images(&[objects], device)?.remove(0))
    }

    /// Unit descriptors of several images' objects, all objects in one batched call (GCN
    /// objects padded: in training each is normalised by its own keypoints' statistics, as
    /// the release, which runs one object at a time).
    pub fn encode_images(
        &self,
        images: &[&[TrainObject]],
        device: &Device,
    ) -> Result<Vec<Tensor<2>>> {
        let all: Vec<&TrainObject> = images.iter().flat_map(|i| i.iter()).collect();
        let rows = match self {
            Encoder::Netvlad(m) => {
                let d: Vec<&[f32]> = all.iter().map(|o| o.descs.as_slice()).collect();
                l2_normalize(m.encode(&d, device)?, 1)
            }
            Encoder::Gcn(m) => {
                let d: Vec<(&[f32], &[f32])> = all
                    .iter()
                    .map(|o| (o.points.as_slice(), o.descs.as_slice()))
                    .collect();
                m.encode(&d, device)?
            }
        };
        let mut out = Vec::with_capacity(images.len());
        let mut at = 0;
        for i in images {
            out.push(rows.clone().narrow(0, at, i.len()));
            at += i.len();
        }
        Ok(out)
    }

    fn to_state(&self) -> StateDict {
        match self {
            Encoder::Gcn(m) => m.to_state(),
            Encoder::Netvlad(m) => m.to_state(),
        }
    }

    fn parameter_sizes(&self) -> Vec<usize> {
        match self {
            Encoder::Gcn(m) => parameter_sizes(m),
            Encoder::Netvlad(m) => parameter_sizes(m),
        }
    }

    fn step(self, adam: &mut Adam, grads: &burn::tensor::Gradients) -> Encoder {
        match self {
            Encoder::Gcn(m) => Encoder::Gcn(adam.step(m, grads)),
            Encoder::Netvlad(m) => Encoder::Netvlad(adam.step(m, grads)),
        }
    }

    /// The encoder off the autodiff device, BatchNorm running statistics synchronised.
    fn valid(&self, cfg: &ObjectTrainConfig, device: &Device) -> Result<Encoder> {
        Ok(match self {
            Encoder::Gcn(m) => {
                Encoder::Gcn(cfg.gcn.config().init_from_state(&m.to_state(), device)?)
            }
            Encoder::Netvlad(m) => Encoder::Netvlad(m.valid()),
        })
    }
}

/// `C[i, j] = 1` where object i of image a and object j of image b have one instance id.
fn same_instance(a: &[TrainObject], b: &[TrainObject], device: &Device) -> Tensor<2> {
    let c: Vec<f32> = a
        .iter()
        .flat_map(|x| b.iter().map(move |y| (x.id == y.id) as u8 as f32))
        .collect();
    tensor_from(c, [a.len(), b.len()], device)
}

/// The object-matching loss of one pair: `S = O_a O_bᵀ`, the same form and margins as the
/// room-matching loss (eq. 6) with `C` the instance identity.
pub fn object_matching_loss(
    oa: Tensor<2>,
    ob: Tensor<2>,
    a: &[TrainObject],
    b: &[TrainObject],
    margins: Margins,
    device: &Device,
) -> Tensor<1> {
    room_matching_loss(oa, ob, same_instance(a, b, device), margins)
}

/// Re-identification over pairs: each object of image a whose instance is in image b, matched to
/// its most similar object of b; returns (correct, asked) and the mean loss.
pub fn reidentify(
    enc: &Encoder,
    set: &PairSet,
    pairs: &[Pair],
    margins: Margins,
    device: &Device,
) -> Result<(usize, usize, f64)> {
    // Every image the pairs name, encoded once, in batched calls over all their objects.
    let mut slot: BTreeMap<(usize, usize), usize> = BTreeMap::new();
    for &(r, a, b) in pairs {
        for i in [a, b] {
            let next = slot.len();
            slot.entry((r, i)).or_insert(next);
        }
    }
    let mut images: Vec<&[TrainObject]> = vec![&[]; slot.len()];
    for (&(r, i), &k) in &slot {
        images[k] = &set.rooms[r][i];
    }
    let encoded = enc.encode_images(&images, device)?;
    let (mut correct, mut asked, mut loss) = (0usize, 0usize, 0.0f64);
    for &(r, a, b) in pairs {
        let (ia, ib) = (&set.rooms[r][a], &set.rooms[r][b]);
        let oa = encoded[slot[&(r, a)]].clone();
        let ob = encoded[slot[&(r, b)]].clone();
        let s = to_vec(oa.clone().matmul(ob.clone().transpose()));
        loss += to_vec(object_matching_loss(oa, ob, ia, ib, margins, device))[0] as f64;
        for (i, x) in ia.iter().enumerate() {
            if !ib.iter().any(|y| y.id == x.id) {
                continue;
            }
            let row = &s[i * ib.len()..(i + 1) * ib.len()];
            let best = (0..ib.len()).max_by(|&p, &q| row[p].total_cmp(&row[q]).then(q.cmp(&p)));
            asked += 1;
            correct += best.is_some_and(|j| ib[j].id == x.id) as usize;
        }
    }
    Ok((correct, asked, loss / pairs.len().max(1) as f64))
}

/// What one epoch measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectEpochMetrics {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: Option<f64>,
    /// Nearest-object re-identification accuracy on the validation pairs.
    pub val_reid_accuracy: Option<f64>,
    pub pairs_skipped: usize,
    pub pairs_per_second: f64,
    pub seconds: f64,
}

/// Callbacks for progress bars.
pub trait ObjectProgress {
    fn start(&self, _first_epoch: usize, _epochs: usize, _batches: usize) {}
    fn batch(&self, _epoch: usize, _batch: usize, _loss: f32) {}
    fn epoch(&self, _metrics: &ObjectEpochMetrics) {}
}

impl ObjectProgress for crate::training::Silent {}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ObjectTrainState {
    encoder: ObjectEncoder,
    #[serde(flatten)]
    run: RunState<ObjectEpochMetrics>,
    gcn: Option<GcnWidths>,
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct TrainedObjects {
    /// Validation re-identification before the first step (fresh runs only).
    pub initial_reid: Option<f64>,
    pub best_epoch: usize,
    pub best: PathBuf,
    pub exported: PathBuf,
    pub history: Vec<ObjectEpochMetrics>,
    pub images: usize,
}

fn epoch_seed(seed: u64, epoch: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (epoch as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

fn config_json(enc: &Encoder, cfg: &ObjectTrainConfig) -> String {
    match enc {
        Encoder::Gcn(_) => serde_json::to_string(&cfg.gcn.config()).unwrap_or_default(),
        Encoder::Netvlad(m) => {
            let (k, d) = m.dims();
            serde_json::to_string(&NetVladConfig::new().with_clusters(k).with_dim(d))
                .unwrap_or_default()
        }
    }
}

fn checkpoint_state(
    enc: &Encoder,
    adam: &Adam,
    ts: &ObjectTrainState,
    cfg: &ObjectTrainConfig,
) -> Result<StateDict> {
    let mut state = enc.to_state();
    adam.to_state(&mut state);
    state
        .metadata
        .insert(KIND_KEY.into(), cfg.encoder.name().into());
    state
        .metadata
        .insert(CONFIG_KEY.into(), config_json(enc, cfg));
    state.metadata.insert(
        TRAIN_KEY.into(),
        serde_json::to_string(ts).map_err(|e| TrainError::Config(e.to_string()))?,
    );
    Ok(state)
}

fn write_log(out: &Path, history: &[ObjectEpochMetrics]) -> Result<()> {
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.6}")).unwrap_or_default();
    let mut csv = String::from(
        "epoch,train_loss,val_loss,val_reid_accuracy,pairs_skipped,pairs_per_second,seconds\n",
    );
    for m in history {
        csv.push_str(&format!(
            "{},{:.6},{},{},{},{:.1},{:.2}\n",
            m.epoch,
            m.train_loss,
            opt(m.val_loss),
            opt(m.val_reid_accuracy),
            m.pairs_skipped,
            m.pairs_per_second,
            m.seconds
        ));
    }
    write_atomic(&out.join("log.csv"), csv.as_bytes())?;
    Ok(())
}

fn plot(out: &Path, history: &[ObjectEpochMetrics]) -> Result<()> {
    use airloc_infer::plot::{Panel, line_panels};
    let series = |name: &str, f: &dyn Fn(&ObjectEpochMetrics) -> Option<f64>| {
        let pts: Vec<(f64, f64)> = history
            .iter()
            .filter_map(|m| f(m).map(|v| (m.epoch as f64, v)))
            .collect();
        (!pts.is_empty()).then(|| (name.to_string(), pts))
    };
    let panels: Vec<Panel> = [
        Panel {
            title: "object-matching loss",
            y_label: "loss",
            series: [
                series("train", &|m| Some(m.train_loss)),
                series("validation", &|m| m.val_loss),
            ]
            .into_iter()
            .flatten()
            .collect(),
        },
        Panel {
            title: "validation re-identification",
            y_label: "accuracy",
            series: [series("nearest object", &|m| m.val_reid_accuracy)]
                .into_iter()
                .flatten()
                .collect(),
        },
    ]
    .into_iter()
    .filter(|p| !p.series.is_empty())
    .collect();
    line_panels(&panels, "epoch", &out.join("curves.png"))?;
    Ok(())
}

/// A GCN whose linear layers are drawn as torch initialises them (uniform in `±1/sqrt(fan_in)`)
/// from a generator of our own, seeded (BatchNorm at identity): two runs start alike.
fn seeded_gcn(cfg: &ObjectTrainConfig, device: &Device) -> Result<Gcn> {
    let config = cfg.gcn.config();
    let mut state = config.init(device)?.to_state();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x6763_6e5f_696e_6974);
    let linear_in = |state: &StateDict, weight: &str| -> Option<usize> {
        state
            .tensors
            .get(weight)
            .filter(|e| e.shape.len() == 2)
            .map(|e| e.shape[1])
    };
    let keys: Vec<String> = state.tensors.keys().cloned().collect();
    for k in keys {
        let fan_in = if k.ends_with(".weight") {
            linear_in(&state, &k)
        } else if let Some(stem) = k.strip_suffix(".bias") {
            linear_in(&state, &format!("{stem}.weight"))
        } else {
            None
        };
        if let (Some(fan_in), Some(e)) = (fan_in, state.tensors.get_mut(&k)) {
            let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
            e.data
                .iter_mut()
                .for_each(|v| *v = rng.random_range(-bound..bound) as f32);
        }
    }
    Ok(config.init_from_state(&state, device)?)
}

fn fresh_encoder(cfg: &ObjectTrainConfig, device: &Device) -> Result<Encoder> {
    Ok(match cfg.encoder {
        ObjectEncoder::Gcn => Encoder::Gcn(seeded_gcn(cfg, device)?),
        ObjectEncoder::Netvlad => {
            let path = cfg
                .netvlad
                .as_ref()
                .ok_or_else(|| TrainError::Config("--encoder netvlad needs --netvlad".into()))?;
            Encoder::Netvlad(NetVlad::load(path, &NetVladConfig::new(), device)?.0)
        }
    })
}

fn resumed_encoder(
    cfg: &ObjectTrainConfig,
    path: &Path,
    state: &StateDict,
    device: &Device,
) -> Result<Encoder> {
    Ok(match cfg.encoder {
        ObjectEncoder::Gcn => Encoder::Gcn(cfg.gcn.config().init_from_state(state, device)?),
        ObjectEncoder::Netvlad => {
            let c = NetVladConfig::new().infer_from_state(state)?;
            Encoder::Netvlad(
                c.init_from_state(state, device)
                    .map_err(|e| TrainError::Resume(format!("{}: {e}", path.display())))?,
            )
        }
    })
}

/// Train (or resume) an object encoder on `train_scenes`, validating on `val_scenes`.
pub fn train_objects(
    cfg: &ObjectTrainConfig,
    train_scenes: &[SceneData],
    val_scenes: &[SceneData],
    resume: Option<&Path>,
    progress: &dyn ObjectProgress,
) -> Result<TrainedObjects> {
    cfg.check()?;
    let plain = device_from_name(&cfg.device)?;
    let device = plain.clone().autodiff();
    let set = PairSet::new(train_scenes);
    let val = (!val_scenes.is_empty()).then(|| {
        let v = PairSet::new(val_scenes);
        let (pairs, _) = v.fixed_pairs();
        (v, pairs)
    });
    let margins = Margins {
        positive: cfg.positive_margin,
        negative: cfg.negative_margin,
    };
    let mut adam = Adam::new(AdamSettings { ..cfg.adam });
    let (mut enc, mut ts) = match resume {
        Some(path) => {
            let state = StateDict::load(path)?;
            let json = state.metadata.get(TRAIN_KEY).ok_or_else(|| {
                TrainError::Resume(format!(
                    "{}: not a training checkpoint (its metadata has no `{TRAIN_KEY}`)",
                    path.display()
                ))
            })?;
            let ts: ObjectTrainState = serde_json::from_str(json).map_err(|_| {
                TrainError::Resume(format!(
                    "{}: not an object-encoder training checkpoint (a geometry run's?)",
                    path.display()
                ))
            })?;
            if ts.encoder != cfg.encoder {
                return Err(TrainError::Resume(format!(
                    "{}: a checkpoint of the {} encoder, but --encoder is {}",
                    path.display(),
                    ts.encoder.name(),
                    cfg.encoder.name()
                )));
            }
            if cfg.encoder == ObjectEncoder::Gcn && ts.gcn.as_ref() != Some(&cfg.gcn) {
                return Err(TrainError::Resume(format!(
                    "{}: trained with GCN widths {:?}, the configuration asks for {:?}",
                    path.display(),
                    ts.gcn,
                    cfg.gcn
                )));
            }
            if ts.run.epoch >= cfg.epochs {
                return Err(TrainError::Resume(format!(
                    "{}: already at epoch {} of {}: raise --epochs to continue",
                    path.display(),
                    ts.run.epoch,
                    cfg.epochs
                )));
            }
            let enc = resumed_encoder(cfg, path, &state, &device)?;
            adam.load_moments(&state, &enc.parameter_sizes(), &device)?;
            adam.step = ts.run.step;
            (enc, ts)
        }
        None => (
            fresh_encoder(cfg, &device)?,
            ObjectTrainState {
                encoder: cfg.encoder,
                run: RunState::new(cfg.seed),
                gcn: (cfg.encoder == ObjectEncoder::Gcn).then(|| cfg.gcn.clone()),
            },
        ),
    };
    std::fs::create_dir_all(&cfg.out)
        .map_err(|e| TrainError::Config(format!("{}: {e}", cfg.out.display())))?;
    write_atomic(&cfg.out.join("config.toml"), cfg.to_toml().as_bytes())?;
    // The starting encoder's validation re-identification (k-means NetVLAD, or a fresh GCN).
    let initial_reid = match (&val, ts.run.epoch) {
        (Some((v, vp)), 0) => {
            let (c, n, _) = reidentify(&enc.valid(cfg, &plain)?, v, vp, margins, &plain)?;
            Some(c as f64 / n.max(1) as f64)
        }
        _ => None,
    };
    let (first_pairs, _) = set.epoch_pairs(epoch_seed(ts.run.seed, ts.run.epoch + 1));
    progress.start(
        ts.run.epoch + 1,
        cfg.epochs,
        first_pairs.len().div_ceil(cfg.batch),
    );
    let best_path = cfg.out.join("best.bpk");
    let exported = cfg.out.join("best.safetensors");
    for epoch in ts.run.epoch + 1..=cfg.epochs {
        let start = Instant::now();
        let (pairs, skipped) = set.epoch_pairs(epoch_seed(ts.run.seed, epoch));
        if pairs.is_empty() {
            return Err(TrainError::Config(format!(
                "no training pair shares an instance ({skipped} pairs left out): nothing to learn from"
            )));
        }
        let (mut total, mut count) = (0.0f64, 0usize);
        for (b, chunk) in pairs.chunks(cfg.batch).enumerate() {
            let images: Vec<&[TrainObject]> = chunk
                .iter()
                .flat_map(|&(r, a, bb)| [set.rooms[r][a].as_slice(), set.rooms[r][bb].as_slice()])
                .collect();
            let encoded = enc.encode_images(&images, &device)?;
            let losses: Vec<Tensor<1>> = images
                .chunks(2)
                .zip(encoded.chunks(2))
                .map(|(i, o)| {
                    object_matching_loss(o[0].clone(), o[1].clone(), i[0], i[1], margins, &device)
                })
                .collect();
            let loss = Tensor::cat(losses, 0).mean();
            let value = to_vec(loss.clone())[0];
            if !value.is_finite() {
                return Err(TrainError::NonFinite {
                    epoch,
                    batch: b + 1,
                    loss: value,
                });
            }
            let grads = loss.backward();
            enc = enc.step(&mut adam, &grads);
            total += value as f64 * chunk.len() as f64;
            count += chunk.len();
            progress.batch(epoch, b + 1, value);
        }
        let train_seconds = start.elapsed().as_secs_f64();
        let plain_enc = enc.valid(cfg, &plain)?;
        let (val_loss, reid) = match &val {
            Some((v, vp)) => {
                let (c, n, l) = reidentify(&plain_enc, v, vp, margins, &plain)?;
                (Some(l), Some(c as f64 / n.max(1) as f64))
            }
            None => (None, None),
        };
        let metrics = ObjectEpochMetrics {
            epoch,
            train_loss: total / count.max(1) as f64,
            val_loss,
            val_reid_accuracy: reid,
            pairs_skipped: skipped,
            pairs_per_second: count as f64 / train_seconds.max(1e-9),
            seconds: start.elapsed().as_secs_f64(),
        };
        // The best by validation re-identification (then the earlier epoch); without
        // validation, the latest.
        let score = reid.unwrap_or(epoch as f64);
        let is_best = ts.run.record(epoch, adam.step, &metrics, score);
        let state = checkpoint_state(&plain_enc, &adam, &ts, cfg)?;
        crate::training::save_epoch(
            &cfg.out,
            epoch,
            cfg.keep_last,
            &state,
            is_best.then_some(&best_path),
        )?;
        if is_best {
            // The export: the release's keys, no optimiser state.
            let mut export = plain_enc.to_state();
            export
                .metadata
                .insert(KIND_KEY.into(), cfg.encoder.name().into());
            export
                .metadata
                .insert(CONFIG_KEY.into(), config_json(&plain_enc, cfg));
            export.save_safetensors(&exported)?;
        }
        write_log(&cfg.out, &ts.run.history)?;
        if let Err(e) = plot(&cfg.out, &ts.run.history) {
            eprintln!("warning: {e}");
        }
        progress.epoch(&metrics);
    }
    Ok(TrainedObjects {
        initial_reid,
        best_epoch: ts.run.best(),
        best: best_path,
        exported,
        history: ts.run.history,
        images: set.image_count(),
    })
}
