//! Training the geometry module with the room-matching loss (REFERENCE.md section 4): batches of
//! queries against every training room, Adam as torch, validation each epoch, checkpoints with
//! the optimiser state for an exact resume, a CSV log and a PNG of the curves.

use std::path::{Path, PathBuf};
use std::time::Instant;

use airloc_data::scene::SceneData;
use airloc_infer::eval::EvalOptions;
use airloc_infer::{Encoders, Method, evaluate};
use airloc_model::checkpoint::{CONFIG_KEY, KIND_KEY};
use airloc_model::geometry::RoomBatch;
use airloc_model::loss::{Margins, room_matching_loss};
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::state::{StateDict, write_atomic};
use airloc_model::{Device, Geometry, NetVlad, NetVladConfig, device_from_name};
use burn::module::Module;
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use crate::adam::{Adam, parameter_sizes};
use crate::config::{ModelWidths, TrainConfig};
use crate::data::{Sample, TrainingSet};
use crate::{Result, TrainError};

/// Metadata key of the training state in a checkpoint.
pub const TRAIN_KEY: &str = "airloc.train";

/// What one epoch measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: Option<f64>,
    /// Room accuracy of the geometry embedding alone on the validation queries.
    pub val_geometry_accuracy: Option<f64>,
    /// Accuracy of the full `airloc` method (needs NetVLAD weights) and of appearance alone.
    pub val_airloc_accuracy: Option<f64>,
    pub val_appearance_accuracy: Option<f64>,
    pub queries_per_second: f64,
    pub seconds: f64,
}

/// Callbacks for progress bars.
pub trait Progress {
    fn start(&self, _first_epoch: usize, _epochs: usize, _batches: usize) {}
    fn batch(&self, _epoch: usize, _batch: usize, _loss: f32) {}
    fn epoch(&self, _metrics: &EpochMetrics) {}
}

/// No progress output.
pub struct Silent;
impl Progress for Silent {}

/// Where a run stands, in every checkpoint of geometry and object-encoder training (its keys sit
/// at the top level of the saved JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct RunState<M> {
    pub epoch: usize,
    pub step: u64,
    pub seed: u64,
    pub best_epoch: Option<usize>,
    pub best_score: f64,
    pub history: Vec<M>,
}

impl<M: Clone> RunState<M> {
    pub fn new(seed: u64) -> Self {
        RunState {
            epoch: 0,
            step: 0,
            seed,
            best_epoch: None,
            best_score: f64::NEG_INFINITY,
            history: Vec::new(),
        }
    }

    /// Record a finished epoch and its score; true when the score is the best so far.
    pub fn record(&mut self, epoch: usize, step: u64, metrics: &M, score: f64) -> bool {
        let is_best = score > self.best_score;
        self.epoch = epoch;
        self.step = step;
        self.history.push(metrics.clone());
        if is_best {
            self.best_score = score;
            self.best_epoch = Some(epoch);
        }
        is_best
    }

    /// The best epoch, or the last when none scored.
    pub fn best(&self) -> usize {
        self.best_epoch.unwrap_or(self.epoch)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    #[serde(flatten)]
    run: RunState<EpochMetrics>,
    model: ModelWidths,
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct Trained {
    pub best_epoch: usize,
    /// `best.bpk` (with the training state) and its export `best.safetensors`.
    pub best: PathBuf,
    pub exported: PathBuf,
    pub history: Vec<EpochMetrics>,
    pub rooms: usize,
    pub images: usize,
}

fn epoch_seed(seed: u64, epoch: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (epoch as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// One Adam step of the room-matching loss (eq. 6): a batch of queries against every training
/// room. Returns the model after the step and the batch's loss; a non-finite loss leaves the
/// model as it was.
pub fn training_step(
    model: Geometry,
    adam: &mut Adam,
    rooms: &RoomBatch,
    batch: &RoomBatch,
    connections: Tensor<2>,
    margins: Margins,
) -> (Geometry, f32) {
    let loss = room_matching_loss(
        model.forward(rooms),
        model.forward(batch),
        connections,
        margins,
    );
    let value = to_vec(loss.clone())[0];
    if !value.is_finite() {
        return (model, value);
    }
    let grads = loss.backward();
    (adam.step(model, &grads), value)
}

fn features_of(samples: &[Sample]) -> Vec<&[f32]> {
    samples.iter().map(|s| s.features.as_slice()).collect()
}

/// `[R, Q]` with 1 where query `q` is of room `r`.
fn connections(rooms: usize, samples: &[Sample], device: &Device) -> Tensor<2> {
    let mut c = vec![0.0f32; rooms * samples.len()];
    for (q, s) in samples.iter().enumerate() {
        c[s.room * samples.len() + q] = 1.0;
    }
    tensor_from(c, [rooms, samples.len()], device)
}

struct Validation<'a> {
    set: TrainingSet,
    queries: Vec<Sample>,
    scenes: &'a [SceneData],
}

fn validate(
    cfg: &TrainConfig,
    model: &Geometry,
    val: &Validation<'_>,
    netvlad: Option<&NetVlad>,
    device: &Device,
) -> Result<(f64, f64, Option<f64>, Option<f64>)> {
    let rooms_refs: Vec<&[f32]> = val.set.rooms.iter().map(Vec::as_slice).collect();
    let rooms = model.embed_rooms(&rooms_refs, device)?;
    let queries = model.embed_rooms(&features_of(&val.queries), device)?;
    let margins = Margins {
        positive: cfg.positive_margin,
        negative: cfg.negative_margin,
    };
    let conns = connections(val.set.room_count(), &val.queries, device);
    let loss = to_vec(room_matching_loss(
        rooms.clone(),
        queries.clone(),
        conns,
        margins,
    ))[0] as f64;
    // Geometry alone: the best of all validation rooms, as the release's protocol asks.
    let g = to_vec(queries.matmul(rooms.transpose())); // [Q, R]
    let r = val.set.room_count();
    let mut correct = 0;
    for (q, s) in val.queries.iter().enumerate() {
        let best = (0..r).max_by(|&a, &b| g[q * r + a].total_cmp(&g[q * r + b]).then(b.cmp(&a)));
        correct += (best == Some(s.room)) as usize;
    }
    let geometry_acc = correct as f64 / val.queries.len().max(1) as f64;
    let (airloc, appearance) = match netvlad {
        Some(nv) => {
            let enc = Encoders::new(device.clone(), nv.clone(), Some(model.clone()), None);
            let opts = EvalOptions {
                ks: vec![cfg.k],
                methods: vec![Method::Airloc, Method::Appearance],
                t_diffs: vec![cfg.t_diff],
                ws: vec![cfg.w],
                ..EvalOptions::default()
            };
            let report = evaluate(&enc, val.scenes, &opts, &|_, _| {})?;
            let acc = |m| report.row(m, cfg.k, None).map(|r| r.accuracy);
            (acc(Method::Airloc), acc(Method::Appearance))
        }
        None => (None, None),
    };
    Ok((loss, geometry_acc, airloc, appearance))
}

fn checkpoint_state(model: &Geometry, adam: &Adam, ts: &TrainState) -> Result<StateDict> {
    let mut state = model.to_state();
    adam.to_state(&mut state);
    state.metadata.insert(KIND_KEY.into(), "geometry".into());
    state.metadata.insert(
        CONFIG_KEY.into(),
        serde_json::to_string(&model.config()).unwrap_or_default(),
    );
    state.metadata.insert(
        TRAIN_KEY.into(),
        serde_json::to_string(ts).map_err(|e| TrainError::Config(e.to_string()))?,
    );
    Ok(state)
}

/// Write `epoch_NNN.bpk`, drop the one `keep_last` epochs older (0 keeps all), and copy the
/// state to `best` when the epoch is the best so far.
pub(crate) fn save_epoch(
    out: &Path,
    epoch: usize,
    keep_last: usize,
    state: &StateDict,
    best: Option<&PathBuf>,
) -> Result<()> {
    state.save_burnpack(out.join(format!("epoch_{epoch:03}.bpk")))?;
    if keep_last > 0 && epoch > keep_last {
        let _ = std::fs::remove_file(out.join(format!("epoch_{:03}.bpk", epoch - keep_last)));
    }
    if let Some(best) = best {
        state.save_burnpack(best)?;
    }
    Ok(())
}

fn write_log(out: &Path, history: &[EpochMetrics]) -> Result<()> {
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.6}")).unwrap_or_default();
    let mut csv = String::from(
        "epoch,train_loss,val_loss,val_geometry_accuracy,val_airloc_accuracy,val_appearance_accuracy,queries_per_second,seconds\n",
    );
    for m in history {
        csv.push_str(&format!(
            "{},{:.6},{},{},{},{},{:.1},{:.2}\n",
            m.epoch,
            m.train_loss,
            opt(m.val_loss),
            opt(m.val_geometry_accuracy),
            opt(m.val_airloc_accuracy),
            opt(m.val_appearance_accuracy),
            m.queries_per_second,
            m.seconds
        ));
    }
    write_atomic(&out.join("log.csv"), csv.as_bytes())?;
    Ok(())
}

fn plot(out: &Path, history: &[EpochMetrics]) -> Result<()> {
    use airloc_infer::plot::{Panel, line_panels};
    let series = |name: &str, f: &dyn Fn(&EpochMetrics) -> Option<f64>| {
        let pts: Vec<(f64, f64)> = history
            .iter()
            .filter_map(|m| f(m).map(|v| (m.epoch as f64, v)))
            .collect();
        (!pts.is_empty()).then(|| (name.to_string(), pts))
    };
    let loss = Panel {
        title: "room-matching loss",
        y_label: "loss",
        series: [
            series("train", &|m| Some(m.train_loss)),
            series("validation", &|m| m.val_loss),
        ]
        .into_iter()
        .flatten()
        .collect(),
    };
    let acc = Panel {
        title: "validation accuracy",
        y_label: "accuracy",
        series: [
            series("geometry alone", &|m| m.val_geometry_accuracy),
            series("airloc", &|m| m.val_airloc_accuracy),
            series("appearance", &|m| m.val_appearance_accuracy),
        ]
        .into_iter()
        .flatten()
        .collect(),
    };
    let panels: Vec<Panel> = [loss, acc]
        .into_iter()
        .filter(|p| !p.series.is_empty())
        .collect();
    line_panels(&panels, "epoch", &out.join("curves.png"))?;
    Ok(())
}

/// torch's default initialisation of every layer (weights and biases uniform in
/// `±1/sqrt(fan_in)`) drawn from a generator of our own, seeded: the backend's global generator
/// is shared by every thread, so two runs in one process would not start alike.
fn seeded_init(model: Geometry, seed: u64, device: &Device) -> Geometry {
    use burn::module::{ModuleMapper, Param};
    use rand::rngs::ChaCha8Rng;
    use rand::{RngExt, SeedableRng};
    struct Init<'a> {
        rng: ChaCha8Rng,
        fan_in: usize,
        device: &'a Device,
    }
    impl ModuleMapper for Init<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (id, tensor, mapper) = param.consume();
            let dims = tensor.dims();
            // burn's Linear weight is [in, out] and the attention vectors are [hidden, 1]: the
            // first axis is the fan-in; a bias takes the fan-in of the weight before it.
            if D >= 2 {
                self.fan_in = dims[0];
            }
            let bound = 1.0 / (self.fan_in.max(1) as f64).sqrt();
            let n: usize = dims.iter().product();
            let values: Vec<f32> = (0..n)
                .map(|_| self.rng.random_range(-bound..bound) as f32)
                .collect();
            drop(tensor);
            Param::from_mapped_value(
                id,
                tensor_from(values, dims, self.device).require_grad(),
                mapper,
            )
        }
    }
    model.map(&mut Init {
        rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6765_6f6d_6574_7279),
        fan_in: 1,
        device,
    })
}

/// Mean and standard deviation of each of the 12 features over the training rooms' objects.
fn feature_stats(set: &TrainingSet) -> ([f64; 12], [f64; 12]) {
    let (mut sum, mut sq, mut n) = ([0.0f64; 12], [0.0f64; 12], 0.0f64);
    for room in &set.rooms {
        for o in room.chunks_exact(12) {
            for j in 0..12 {
                sum[j] += o[j] as f64;
                sq[j] += (o[j] as f64).powi(2);
            }
            n += 1.0;
        }
    }
    let mean = sum.map(|s| s / n.max(1.0));
    let mut std = [1.0f64; 12];
    for j in 0..12 {
        let var = sq[j] / n.max(1.0) - mean[j] * mean[j];
        // A constant feature (the zero first moments) keeps its scale.
        std[j] = if var > 1e-12 { var.sqrt() } else { 1.0 };
    }
    (mean, std)
}

/// The first layer's weights divided by each input's spread and its bias shifted by the mean:
/// at initialisation the points encoder sees standardised features.
fn standardize_first_layer(mut model: Geometry, set: &TrainingSet, device: &Device) -> Geometry {
    let (mean, std) = feature_stats(set);
    let layer = &mut model.points_encoder[0];
    let [d_in, d_out] = layer.weight.dims();
    let w = to_vec(layer.weight.val().inner());
    let b = layer
        .bias
        .as_ref()
        .map(|b| to_vec(b.val().inner()))
        .unwrap_or_else(|| vec![0.0; d_out]);
    let mut w2 = vec![0.0f32; d_in * d_out];
    let mut b2 = b.clone();
    for i in 0..d_in {
        for o in 0..d_out {
            let v = w[i * d_out + o] as f64 / std[i];
            w2[i * d_out + o] = v as f32;
            b2[o] -= (v * mean[i]) as f32;
        }
    }
    layer.weight = burn::module::Param::from_tensor(tensor_from(w2, [d_in, d_out], device));
    layer.bias = Some(burn::module::Param::from_tensor(tensor_from(
        b2,
        [d_out],
        device,
    )));
    model
}

/// Per-element step scales `1/σ_i` of the first layer's `[12, out]` weight.
fn first_layer_scales(set: &TrainingSet, d_out: usize, device: &Device) -> Tensor<1> {
    let (_, std) = feature_stats(set);
    let s: Vec<f32> = (0..12)
        .flat_map(|i| std::iter::repeat_n((1.0 / std[i]) as f32, d_out))
        .collect();
    tensor_from(s, [12 * d_out], device)
}

/// Train (or resume from `resume`) with `cfg` on `train_scenes`, validating on `val_scenes`.
pub fn train(
    cfg: &TrainConfig,
    train_scenes: &[SceneData],
    val_scenes: &[SceneData],
    resume: Option<&Path>,
    progress: &dyn Progress,
) -> Result<Trained> {
    cfg.check()?;
    let plain = device_from_name(&cfg.device)?;
    let device = plain.clone().autodiff();
    let set = TrainingSet::new(train_scenes, cfg.k)?;
    let val = if val_scenes.is_empty() {
        None
    } else {
        let vs = TrainingSet::new(val_scenes, cfg.k)?;
        let queries = vs.single_image_queries();
        Some(Validation {
            set: vs,
            queries,
            scenes: val_scenes,
        })
    };
    let netvlad = cfg
        .netvlad
        .as_ref()
        .map(|p| NetVlad::load(p, &NetVladConfig::new(), &plain).map(|(m, _)| m))
        .transpose()?;
    let geometry_config = cfg.model.geometry();
    let mut adam = Adam::new(cfg.adam);
    let (mut model, mut ts) = match resume {
        Some(path) => {
            let state = StateDict::load(path)?;
            let json = state.metadata.get(TRAIN_KEY).ok_or_else(|| {
                TrainError::Resume(format!(
                    "{}: not a training checkpoint (its metadata has no `{TRAIN_KEY}`)",
                    path.display()
                ))
            })?;
            let ts: TrainState = serde_json::from_str(json).map_err(|e| {
                TrainError::Resume(format!("{}: `{TRAIN_KEY}`: {e}", path.display()))
            })?;
            if ts.model != cfg.model {
                return Err(TrainError::Resume(format!(
                    "{}: trained with widths {:?}, the configuration asks for {:?}",
                    path.display(),
                    ts.model,
                    cfg.model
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
            let model = geometry_config.init_from_state(&state, &device)?;
            adam.load_moments(&state, &parameter_sizes(&model), &device)?;
            adam.step = ts.run.step;
            (model, ts)
        }
        None => {
            let mut model = seeded_init(geometry_config.init(&device), cfg.seed, &device);
            if cfg.standardize {
                model = standardize_first_layer(model, &set, &device);
            }
            let ts = TrainState {
                run: RunState::new(cfg.seed),
                model: cfg.model.clone(),
            };
            (model, ts)
        }
    };
    if cfg.standardize {
        adam.scales = vec![(
            0,
            first_layer_scales(&set, model.points_encoder[0].weight.dims()[1], &plain),
        )];
    }
    std::fs::create_dir_all(&cfg.out)
        .map_err(|e| TrainError::Config(format!("{}: {e}", cfg.out.display())))?;
    write_atomic(&cfg.out.join("config.toml"), cfg.to_toml().as_bytes())?;

    let room_refs: Vec<&[f32]> = set.rooms.iter().map(Vec::as_slice).collect();
    let rooms = RoomBatch::new(&room_refs, &device)?;
    let margins = Margins {
        positive: cfg.positive_margin,
        negative: cfg.negative_margin,
    };
    let batches = set.image_count().div_ceil(cfg.batch);
    progress.start(ts.run.epoch + 1, cfg.epochs, batches);
    let best_path = cfg.out.join("best.bpk");
    let exported = cfg.out.join("best.safetensors");
    for epoch in ts.run.epoch + 1..=cfg.epochs {
        let start = Instant::now();
        let queries = set.epoch_queries(epoch_seed(ts.run.seed, epoch));
        let mut total = 0.0f64;
        let mut count = 0usize;
        for (b, chunk) in queries.chunks(cfg.batch).enumerate() {
            let batch = RoomBatch::new(&features_of(chunk), &device)?;
            let conns = connections(set.room_count(), chunk, &device);
            let value;
            (model, value) = training_step(model, &mut adam, &rooms, &batch, conns, margins);
            if !value.is_finite() {
                return Err(TrainError::NonFinite {
                    epoch,
                    batch: b + 1,
                    loss: value,
                });
            }
            total += value as f64 * chunk.len() as f64;
            count += chunk.len();
            progress.batch(epoch, b + 1, value);
        }
        let train_seconds = start.elapsed().as_secs_f64();
        let plain_model = model.valid();
        let (val_loss, geo, airloc, appearance) = match &val {
            Some(v) => {
                let (l, g, a, p) = validate(cfg, &plain_model, v, netvlad.as_ref(), &plain)?;
                (Some(l), Some(g), a, p)
            }
            None => (None, None, None, None),
        };
        let metrics = EpochMetrics {
            epoch,
            train_loss: total / count.max(1) as f64,
            val_loss,
            val_geometry_accuracy: geo,
            val_airloc_accuracy: airloc,
            val_appearance_accuracy: appearance,
            queries_per_second: count as f64 / train_seconds.max(1e-9),
            seconds: start.elapsed().as_secs_f64(),
        };
        // The best by validation accuracy: airloc's when NetVLAD is given, ties broken by the
        // geometry embedding's (then the earlier epoch); geometry alone without NetVLAD; without
        // validation, the latest.
        let score = match (airloc, geo) {
            (Some(a), Some(g)) => a + 1e-3 * g,
            (None, Some(g)) => g,
            _ => epoch as f64,
        };
        let is_best = ts.run.record(epoch, adam.step, &metrics, score);
        let state = checkpoint_state(&plain_model, &adam, &ts)?;
        save_epoch(
            &cfg.out,
            epoch,
            cfg.keep_last,
            &state,
            is_best.then_some(&best_path),
        )?;
        if is_best {
            plain_model.save(&exported)?;
        }
        write_log(&cfg.out, &ts.run.history)?;
        // A plot that cannot be drawn (no font) does not stop training.
        if let Err(e) = plot(&cfg.out, &ts.run.history) {
            eprintln!("warning: {e}");
        }
        progress.epoch(&metrics);
    }
    Ok(Trained {
        best_epoch: ts.run.best(),
        best: best_path,
        exported,
        history: ts.run.history,
        rooms: set.room_count(),
        images: set.image_count(),
    })
}
