//! Training the geometry module with the room-matching loss (paper eq. 10; REFERENCE.md
//! section 4): batches of queries against every training room, Adam as torch. Validation
//! measures the loss, the geometry embedding alone, and with NetVLAD the full `airloc` method.

use std::borrow::Cow;
use std::ops::Range;
use std::path::Path;

use airloc_data::scene::{Part, SceneData};
use airloc_infer::eval::{EvalOptions, Loaded, Scenes};
use airloc_infer::{Encoders, Ensemble, Method, evaluate, evaluate_scenes};
use airloc_model::Checkpoint;
use airloc_model::loss::{Margins, room_matching_loss};
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::state::StateDict;
use airloc_model::{Device, Engine, Geometry, GeometryConfig, NetVlad};
use burn::module::Module;
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::adam::Adam;
use crate::config::GeometryTrainConfig;
use crate::data::{Sample, Sampling, TrainingSet};
use crate::engine::{GeometrySteps, steps_for};
use crate::run::{self, Measures, Progress, Task, Trained, cell};

/// What validation measured after an epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeometryMeasures {
    /// The room-matching loss on the validation queries.
    pub val_loss: Option<f64>,
    /// Room accuracy of the geometry embedding alone on the validation queries.
    pub val_geometry_accuracy: Option<f64>,
    /// Accuracy of the full `airloc` method (needs NetVLAD weights) and of appearance alone.
    pub val_airloc_accuracy: Option<f64>,
    /// Room accuracy of appearance alone, beside it.
    pub val_appearance_accuracy: Option<f64>,
}

impl Measures for GeometryMeasures {
    const ITEMS: &'static str = "queries";
    const COLUMNS: &'static str =
        "val_loss,val_geometry_accuracy,val_airloc_accuracy,val_appearance_accuracy";
    const LOSS: &'static str = "room-matching loss";
    const ACCURACY: &'static str = "validation accuracy";

    fn csv(&self) -> String {
        format!(
            "{},{},{},{}",
            cell(self.val_loss),
            cell(self.val_geometry_accuracy),
            cell(self.val_airloc_accuracy),
            cell(self.val_appearance_accuracy)
        )
    }

    fn val_loss(&self) -> Option<f64> {
        self.val_loss
    }

    fn accuracies(&self) -> Vec<(&'static str, Option<f64>)> {
        vec![
            ("geometry alone", self.val_geometry_accuracy),
            ("airloc", self.val_airloc_accuracy),
            ("appearance", self.val_appearance_accuracy),
        ]
    }

    /// Airloc's accuracy when NetVLAD is given, ties broken by the geometry embedding's;
    /// geometry alone without NetVLAD.
    fn score(&self) -> Option<f64> {
        match (self.val_airloc_accuracy, self.val_geometry_accuracy) {
            (Some(a), Some(g)) => Some(a + 1e-3 * g),
            (None, Some(g)) => Some(g),
            _ => None,
        }
    }

    fn summary(&self) -> String {
        let pct = |v: Option<f64>| {
            v.map(|x| format!("{:.1}%", 100.0 * x))
                .unwrap_or("-".into())
        };
        format!(
            "val loss {}, val accuracy geometry {} airloc {} appearance {}",
            self.val_loss
                .map(|v| format!("{v:.4}"))
                .unwrap_or("-".into()),
            pct(self.val_geometry_accuracy),
            pct(self.val_airloc_accuracy),
            pct(self.val_appearance_accuracy)
        )
    }
}

/// A finished run of the geometry module.
pub struct TrainedGeometry {
    /// The run's epochs and checkpoints.
    pub run: Trained<GeometryMeasures>,
    /// Training rooms.
    pub rooms: usize,
    /// Query images.
    pub images: usize,
    /// The ensemble chosen on validation for the best epoch (with NetVLAD and validation
    /// scenes), also written to [`ENSEMBLE_FILE`] beside the checkpoint.
    pub ensemble: Option<ChosenEnsemble>,
}

/// Where a run writes the ensemble it chose on validation, beside `best.bpk`.
pub const ENSEMBLE_FILE: &str = "ensemble.toml";

/// `T_diff` and `w` chosen on the validation buildings for one trained module, and what they
/// and the paper's reach there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChosenEnsemble {
    /// The chosen `T_diff` and `w`.
    pub ensemble: Ensemble,
    /// `airloc`'s validation accuracy with it, and with the paper's ensemble.
    pub val_accuracy: f64,
    /// The same with the paper's ensemble.
    pub paper_val_accuracy: f64,
    /// The validation queries and scenes it was chosen on, and the epoch's checkpoint.
    pub val_queries: usize,
    /// The validation buildings.
    pub val_scenes: Vec<String>,
    pub(crate) epoch: usize,
    pub(crate) k: usize,
}

impl ChosenEnsemble {
    /// Read a file `choose_ensemble` wrote, naming the file and field on error.
    pub fn read(path: &Path) -> Result<ChosenEnsemble> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| crate::TrainError::Config(format!("{}: {e}", path.display())))?;
        toml::from_str(&text).map_err(|e| {
            crate::TrainError::Config(format!(
                "{}: not an ensemble chosen on validation: {e}",
                path.display()
            ))
        })
    }
}

/// The ensemble of the paper's sweeps ([`airloc_infer::paper::ensemble_grid`]) under which `model` with `netvlad` locates
/// the most validation queries at K = `k`. Ties go to the paper's ensemble, then to the smaller
/// `T_diff` and `w` (geometry consulted less, and weighted less).
pub(crate) fn choose_ensemble(
    model: &Geometry,
    netvlad: &NetVlad,
    val_scenes: &dyn Scenes,
    k: usize,
    device: &Device,
) -> Result<(Ensemble, f64, f64, usize)> {
    let paper = Ensemble::default();
    let ensembles = airloc_infer::paper::ensemble_grid();
    let enc = Encoders::new(device.clone(), netvlad.clone(), Some(model.clone()), None);
    let opts = EvalOptions {
        ks: vec![k],
        methods: vec![Method::Airloc],
        ensembles: ensembles.clone(),
        ..EvalOptions::default()
    };
    let report = evaluate_scenes(&enc, val_scenes, &opts, &|_, _| {})?;
    let acc = |e: Ensemble| {
        report
            .row(Method::Airloc, k, Some(e))
            .map_or(0.0, |r| r.accuracy)
    };
    let queries = report
        .row(Method::Airloc, k, Some(paper))
        .map_or(0, |r| r.queries);
    let mut best = paper;
    for &e in &ensembles[1..] {
        let (a, b) = (acc(e), acc(best));
        if a > b || (a == b && best != paper && (e.t_diff, e.w) < (best.t_diff, best.w)) {
            best = e;
        }
    }
    Ok((best, acc(best), acc(paper), queries))
}

fn features_of(samples: &[Sample]) -> Vec<&[f32]> {
    samples.iter().map(|s| s.features.as_slice()).collect()
}

/// `[R, Q]` row-major with 1 where query `q` is of room `r`.
fn connection_values(rooms: usize, samples: &[Sample]) -> Vec<f32> {
    let mut c = vec![0.0f32; rooms * samples.len()];
    for (q, s) in samples.iter().enumerate() {
        c[s.room * samples.len() + q] = 1.0;
    }
    c
}

/// [`connection_values`] as a tensor.
fn connections(rooms: usize, samples: &[Sample], device: &Device) -> Tensor<2> {
    tensor_from(
        connection_values(rooms, samples),
        [rooms, samples.len()],
        device,
    )
}

struct Validation<'a> {
    set: TrainingSet,
    queries: Vec<Sample>,
    /// The held-out scenes, or their first queries of each room (`val_queries_per_room`).
    scenes: Cow<'a, [SceneData]>,
}

/// The geometry module's training: the loop's [`Task`].
struct GeometryTask<'a> {
    cfg: &'a GeometryTrainConfig,
    plain: Device,
    device: Device,
    set: TrainingSet,
    val: Option<Validation<'a>>,
    netvlad: Option<NetVlad>,
    queries: Vec<Sample>,
    sampling: Sampling,
    /// This epoch's seed: each step draws its rooms from it and its first item.
    epoch_seed: u64,
    /// Who computes the steps, chosen once ([`crate::engine::steps_for`]).
    steps: Box<dyn GeometrySteps>,
}

#[derive(Serialize, Deserialize)]
struct GeometryIdentity {
    model: GeometryConfig,
}

impl Task for GeometryTask<'_> {
    type Model = Geometry;
    type Plain = Geometry;
    type Measures = GeometryMeasures;
    type Identity = GeometryIdentity;

    fn device(&self) -> &Device {
        &self.device
    }

    fn identity(&self) -> GeometryIdentity {
        GeometryIdentity {
            model: self.cfg.model.clone(),
        }
    }

    fn refuse(&self, path: &Path, found: &GeometryIdentity) -> String {
        format!(
            "{}: trained with widths {:?}, the configuration asks for {:?}",
            path.display(),
            found.model,
            self.cfg.model
        )
    }

    fn fresh(&mut self) -> Result<Geometry> {
        let model = seeded_init(
            self.cfg.model.init(&self.device),
            self.cfg.seed,
            &self.device,
        );
        Ok(if self.cfg.standardize {
            standardize_first_layer(model, &self.set, &self.device)
        } else {
            model
        })
    }

    fn resumed(&mut self, state: &StateDict, _path: &Path) -> Result<Geometry> {
        Ok(self.cfg.model.init_from_state(state, &self.device)?)
    }

    fn prepare(&self, model: &Geometry, adam: &mut Adam) {
        if self.cfg.standardize {
            let d_out = model.points_encoder[0].weight.dims()[1];
            adam.scales = vec![(0, first_layer_scales(&self.set, d_out, &self.plain))];
        }
    }

    fn begin_epoch(&mut self, seed: u64) -> Result<usize> {
        self.queries = self.set.epoch_queries_with(seed, self.cfg.single_images);
        self.epoch_seed = seed;
        Ok(self.queries.len())
    }

    fn step(
        &mut self,
        model: Geometry,
        adam: &mut Adam,
        items: Range<usize>,
    ) -> Result<(Geometry, f32)> {
        use rand::SeedableRng;
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(
            self.epoch_seed ^ (items.start as u64).wrapping_mul(0x2545_F491_4F6C_DD1D),
        );
        let chunk = &self.queries[items];
        let queries = features_of(chunk);
        let margins = self.cfg.margins();
        let rooms = self.set.step_rooms(chunk, &self.sampling, &mut rng);
        let dropout = (self.cfg.dropout > 0.0).then(|| airloc_model::geometry::Dropout {
            p: self.cfg.dropout as f32,
            seed: rand::RngExt::random(&mut rng),
        });
        match rooms {
            None => {
                let conns = connection_values(self.set.room_count(), chunk);
                self.steps
                    .step(model, adam, None, &queries, &conns, margins, dropout)
            }
            Some(sub) => {
                // The connections over the step's rooms: query q against the step's room i.
                let mut conns = vec![0.0f32; sub.rooms.len() * chunk.len()];
                for (q, s) in chunk.iter().enumerate() {
                    if let Some(i) = sub.rooms.iter().position(|&r| r == s.room) {
                        conns[i * chunk.len() + q] = 1.0;
                    }
                }
                let rooms: Vec<&[f32]> = sub.features.iter().map(Vec::as_slice).collect();
                self.steps.step(
                    model,
                    adam,
                    Some(&rooms),
                    &queries,
                    &conns,
                    margins,
                    dropout,
                )
            }
        }
    }

    fn sync(&mut self, model: Geometry, adam: &mut Adam) -> Result<Geometry> {
        Ok(self.steps.sync(model, adam))
    }

    fn plain(&self, model: &Geometry) -> Result<Geometry> {
        Ok(model.valid())
    }

    fn measure(&self, model: &Geometry) -> Result<GeometryMeasures> {
        let Some(val) = &self.val else {
            return Ok(GeometryMeasures {
                val_loss: None,
                val_geometry_accuracy: None,
                val_airloc_accuracy: None,
                val_appearance_accuracy: None,
            });
        };
        let device = &self.plain;
        let rooms_refs: Vec<&[f32]> = val.set.rooms.iter().map(Vec::as_slice).collect();
        let rooms = model.embed_rooms(&rooms_refs, device)?;
        let queries = model.embed_rooms(&features_of(&val.queries), device)?;
        let conns = connections(val.set.room_count(), &val.queries, device);
        let loss = to_vec(room_matching_loss(
            rooms.clone(),
            queries.clone(),
            conns,
            self.cfg.margins(),
        ))[0] as f64;
        // Geometry alone: the best of all validation rooms, as the release's protocol asks.
        let g = to_vec(queries.matmul(rooms.transpose())); // [Q, R]
        let r = val.set.room_count();
        let mut correct = 0;
        for (q, s) in val.queries.iter().enumerate() {
            let best =
                (0..r).max_by(|&a, &b| g[q * r + a].total_cmp(&g[q * r + b]).then(b.cmp(&a)));
            correct += (best == Some(s.room)) as usize;
        }
        let geometry = correct as f64 / val.queries.len().max(1) as f64;
        let (airloc, appearance) = match &self.netvlad {
            Some(nv) => {
                let enc = Encoders::new(device.clone(), nv.clone(), Some(model.clone()), None);
                let opts = EvalOptions {
                    ks: vec![self.cfg.k],
                    methods: vec![Method::Airloc, Method::Appearance],
                    ensembles: vec![self.cfg.ensemble],
                    ..EvalOptions::default()
                };
                let report = evaluate(&enc, &val.scenes, &opts, &|_, _| {})?;
                let acc = |m| report.row(m, self.cfg.k, None).map(|r| r.accuracy);
                (acc(Method::Airloc), acc(Method::Appearance))
            }
            None => (None, None),
        };
        Ok(GeometryMeasures {
            val_loss: Some(loss),
            val_geometry_accuracy: Some(geometry),
            val_airloc_accuracy: airloc,
            val_appearance_accuracy: appearance,
        })
    }

    fn halt(&self, history: &[run::Epoch<GeometryMeasures>]) -> Option<String> {
        // A run shorter than the guard's window is judged on all its epochs when it ends.
        let window = COLLAPSE_EPOCHS.min(self.cfg.epochs.max(1));
        collapsed(history, self.cfg.margins(), window)
    }

    fn checkpoint(&self, model: &Geometry) -> StateDict {
        model.tagged_state()
    }

    fn export(&self, model: &Geometry, path: &Path) -> Result<()> {
        Ok(model.save(path)?)
    }
}

/// The room-matching loss when every embedding is the same unit vector (every similarity 1):
/// `relu(m⁺ - 1) + relu(1 - m⁻)`, 0.8 at the release's margins.
pub fn constant_embedding_loss(m: Margins) -> f64 {
    (m.positive - 1.0).max(0.0) + (1.0 - m.negative).max(0.0)
}

/// Epochs in a row whose training loss sits at [`constant_embedding_loss`] before the run is
/// stopped as collapsed, and how close counts as at it.
pub const COLLAPSE_EPOCHS: usize = 2;
/// How close to that loss counts as at it.
pub const COLLAPSE_TOLERANCE: f64 = 2e-3;

/// Why a run has collapsed, if it has: its last `window` training losses (at most
/// [`COLLAPSE_EPOCHS`] while a run goes on) within [`COLLAPSE_TOLERANCE`] of what a constant
/// embedding gives. Such a model tells no two rooms apart (seen at lr 1e-3 on a 12-building
/// world), and more epochs do not bring it back.
pub fn collapsed(
    history: &[run::Epoch<GeometryMeasures>],
    m: Margins,
    window: usize,
) -> Option<String> {
    let c = constant_embedding_loss(m);
    let last = history.get(history.len().checked_sub(window.max(1))?..)?;
    last.iter()
        .all(|e| (e.train_loss - c).abs() < COLLAPSE_TOLERANCE)
        .then(|| {
            format!(
                "the embeddings have collapsed: the training loss has sat at {:.4} for {} epoch(s), \
                 the {c:.4} that one embedding for every room gives; a lower learning rate (--lr) may train",
                last[last.len() - 1].train_loss,
                last.len()
            )
        })
}

/// Train the geometry module (or resume from `resume`) with `cfg` on `train_scenes`,
/// validating on `val_scenes`, on `device` (its autodiff form for the steps).
pub fn train_geometry(
    cfg: &GeometryTrainConfig,
    train_scenes: &[SceneData],
    val_scenes: &[SceneData],
    resume: Option<&Path>,
    device: &Device,
    progress: &dyn Progress<GeometryMeasures>,
) -> Result<TrainedGeometry> {
    train_geometry_from(
        cfg,
        train_scenes,
        &Loaded(val_scenes),
        resume,
        device,
        progress,
    )
}

/// [`train_geometry`] with the validation scenes read from `val_scenes` as they are needed: the
/// first queries of each room for the epochs (`val_queries_per_room`), every query at the end.
/// The training scenes' descriptors are not read.
pub fn train_geometry_from(
    cfg: &GeometryTrainConfig,
    train_scenes: &[SceneData],
    val_scenes: &dyn Scenes,
    resume: Option<&Path>,
    device: &Device,
    progress: &dyn Progress<GeometryMeasures>,
) -> Result<TrainedGeometry> {
    cfg.check()?;
    let autodiff = device.clone().autodiff();
    let sampling = cfg.sampling();
    let set = TrainingSet::with_sampling(train_scenes, cfg.k, &sampling)?;
    let val = if val_scenes.count() == 0 {
        None
    } else {
        let scenes: Cow<[SceneData]> = match (cfg.val_queries_per_room, val_scenes.loaded()) {
            (None, Some(loaded)) => Cow::Borrowed(loaded),
            (per_room, _) => (0..val_scenes.count())
                .map(|i| match per_room {
                    Some(n) => Ok(val_scenes.first_queries(i, n)?),
                    None => Ok(val_scenes.scene(i, Part::Whole)?.into_owned()),
                })
                .collect::<Result<Vec<_>>>()?
                .into(),
        };
        let vs = TrainingSet::new(&scenes, cfg.k)?;
        let queries = vs.single_image_queries();
        Some(Validation {
            set: vs,
            queries,
            scenes,
        })
    };
    let netvlad = cfg
        .netvlad
        .as_ref()
        .map(|p| NetVlad::load(p, device))
        .transpose()?;
    let room_refs: Vec<&[f32]> = set.rooms.iter().map(Vec::as_slice).collect();
    let engine = cfg.engine.unwrap_or_else(|| Engine::for_device(device));
    let steps = steps_for(engine, &room_refs, &autodiff)?;
    let (room_count, images) = (set.room_count(), set.image_count());
    let mut task = GeometryTask {
        cfg,
        plain: device.clone(),
        device: autodiff,
        set,
        val,
        netvlad,
        queries: Vec::new(),
        sampling,
        epoch_seed: 0,
        steps,
    };
    let run = run::run(&mut task, &cfg.run(), resume, progress)?;
    // Chosen on every validation query, not only the first ones each epoch validates on.
    let ensemble = match (&task.netvlad, &task.val) {
        (Some(nv), Some(_)) => {
            let best = Geometry::load(&run.best, device)?;
            let (ensemble, val_accuracy, paper_val_accuracy, val_queries) =
                choose_ensemble(&best, nv, val_scenes, cfg.k, device)?;
            let chosen = ChosenEnsemble {
                ensemble,
                val_accuracy,
                paper_val_accuracy,
                val_queries,
                val_scenes: cfg.val_scenes.clone(),
                epoch: run.best_epoch,
                k: cfg.k,
            };
            let text = toml::to_string_pretty(&chosen)
                .map_err(|e| crate::TrainError::Config(e.to_string()))?;
            airloc_data::atomic::write_atomic(
                &cfg.out.join(ENSEMBLE_FILE),
                format!(
                    "# T_diff and w chosen on the validation buildings for best.bpk (airloc train).\n\
                     # `airloc eval --ensemble FILE` reports it beside the paper's 0.1 and 10.\n{text}"
                )
                .as_bytes(),
            )?;
            Some(chosen)
        }
        _ => None,
    };
    Ok(TrainedGeometry {
        run,
        rooms: room_count,
        images,
        ensemble,
    })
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
