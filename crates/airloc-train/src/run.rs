//! The training loop both trainers share: seeded epochs, resume, checkpoints (rotation and
//! best), the CSV log and the plot, progress callbacks, the stop on a non-finite loss. A
//! [`Task`] says what one step does, what validation measures, and what a checkpoint holds
//! (in the spirit of burn's `TrainStep` / `ValidStep`): [`crate::geometry`] and
//! [`crate::objects`] are the two.

use std::fmt::Debug;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Instant;

use airloc_data::atomic::write_atomic;
use airloc_model::Device;
use airloc_model::state::StateDict;
use burn::module::Module;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::adam::{Adam, AdamSettings, parameter_sizes};
use crate::{Result, TrainError};

/// Metadata key of the training state in a checkpoint.
pub(crate) const TRAIN_KEY: &str = "airloc.train";

/// What the loop takes from a configuration.
#[derive(Debug, Clone)]
pub struct RunSettings {
    pub(crate) epochs: usize,
    /// Training items (queries, image pairs) per step.
    pub(crate) batch: usize,
    pub(crate) seed: u64,
    /// Epoch checkpoints kept besides the best (0 keeps all).
    pub(crate) keep_last: usize,
    /// Stop once validation has not improved for this many epochs.
    pub(crate) patience: Option<usize>,
    pub(crate) adam: AdamSettings,
    /// Where checkpoints, `config.toml`, the log and the plot go.
    pub(crate) out: PathBuf,
    /// The configuration as written to `config.toml`.
    pub(crate) config_toml: String,
}

impl RunSettings {
    pub(crate) fn best(&self) -> PathBuf {
        self.out.join("best.bpk")
    }

    pub(crate) fn exported(&self) -> PathBuf {
        self.out.join("best.safetensors")
    }

    fn epoch_checkpoint(&self, epoch: usize) -> PathBuf {
        self.out.join(format!("epoch_{epoch:03}.bpk"))
    }

    /// Written when `patience` stopped the run: the epoch it stopped after.
    fn stopped_marker(&self) -> PathBuf {
        self.out.join("stopped_early")
    }

    /// The best checkpoint of a run of this very configuration that reached its last epoch (or
    /// was stopped by `patience`), if `out` holds one.
    pub fn finished(&self) -> Option<PathBuf> {
        let same = std::fs::read_to_string(self.out.join("config.toml")).ok()? == self.config_toml;
        let best = self.best();
        let ended = self.epoch_checkpoint(self.epochs).is_file() || self.stopped_marker().is_file();
        (same && best.is_file() && ended).then_some(best)
    }
}

/// What a task measures after each epoch beside the training loss: validation, and whatever
/// else its log records.
pub trait Measures: Clone + Debug + Serialize + DeserializeOwned {
    /// One training item, plural (`queries`, `pairs`): the log's `<items>_per_second`.
    const ITEMS: &'static str;
    /// The log's columns for these measures, in the order of [`Measures::csv`].
    const COLUMNS: &'static str;
    /// The title of the plot's loss panel.
    const LOSS: &'static str;
    /// The title of the plot's panel of validation accuracies.
    const ACCURACY: &'static str;
    /// The log's cells for these measures, comma-separated, in [`Measures::COLUMNS`]' order.
    fn csv(&self) -> String;
    /// The validation loss, where there is validation.
    fn val_loss(&self) -> Option<f64>;
    /// Named accuracies for the plot.
    fn accuracies(&self) -> Vec<(&'static str, Option<f64>)>;
    /// The score that picks the best epoch (higher is better; ties go to the earlier epoch);
    /// `None` without validation, when the latest epoch is the best.
    fn score(&self) -> Option<f64>;
    /// One line for people: validation loss and accuracies.
    fn summary(&self) -> String;
}

/// One finished epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Epoch<M> {
    /// The epoch (from 1).
    pub epoch: usize,
    /// The training loss over its steps, each weighted by its items.
    pub train_loss: f64,
    /// What validation measured after it.
    #[serde(flatten)]
    pub measured: M,
    /// Training items per second over the epoch's steps.
    pub items_per_second: f64,
    /// Its wall time, validation included.
    pub seconds: f64,
}

/// What one training task does; the loop does the rest.
pub trait Task {
    /// The module being trained, on the autodiff device.
    type Model: Module;
    /// The module as validation and checkpoints see it.
    type Plain;
    /// What validation measures.
    type Measures: Measures;
    /// What a checkpoint must share with the configuration to be resumed (kind, widths).
    type Identity: Serialize + DeserializeOwned;

    /// The autodiff device the model trains on.
    fn device(&self) -> &Device;
    /// This run's identity, stored in its checkpoints.
    fn identity(&self) -> Self::Identity;
    /// Why a checkpoint whose identity is `found` cannot be resumed here.
    fn refuse(&self, path: &Path, found: &Self::Identity) -> String;
    /// The model at the start of a fresh run.
    fn fresh(&mut self) -> Result<Self::Model>;
    /// The model a checkpoint holds.
    fn resumed(&mut self, state: &StateDict, path: &Path) -> Result<Self::Model>;
    /// Optimiser settings that depend on the data (per-element step scales).
    fn prepare(&self, _model: &Self::Model, _adam: &mut Adam) {}
    /// Draw an epoch's items, in training order; returns how many.
    fn begin_epoch(&mut self, seed: u64) -> Result<usize>;
    /// One Adam step on `items` of the epoch: the model after it and the batch's loss. A
    /// non-finite loss leaves the model as it was.
    fn step(
        &mut self,
        model: Self::Model,
        adam: &mut Adam,
        items: Range<usize>,
    ) -> Result<(Self::Model, f32)>;
    /// After an epoch's steps: the model and the optimiser's moments as the steps left them
    /// (a task whose steps keep their own state, as the host engine does, writes it back).
    fn sync(&mut self, model: Self::Model, _adam: &mut Adam) -> Result<Self::Model> {
        Ok(model)
    }
    /// The model without autodiff, for validation and checkpoints.
    fn plain(&self, model: &Self::Model) -> Result<Self::Plain>;
    /// Validate `plain`.
    fn measure(&self, plain: &Self::Plain) -> Result<Self::Measures>;
    /// What validation says of the starting model (fresh runs only), where it is worth knowing.
    fn initial(&self, _model: &Self::Model) -> Result<Option<Self::Measures>> {
        Ok(None)
    }
    /// Why training should stop now, said to the user, given every epoch so far (a guard
    /// against a run that has stopped learning); `None` goes on.
    fn halt(&self, _history: &[Epoch<Self::Measures>]) -> Option<String> {
        None
    }
    /// The module's tensors and metadata (kind, configuration) for a checkpoint.
    fn checkpoint(&self, plain: &Self::Plain) -> StateDict;
    /// Write the best model for inference: the release's keys, no optimiser state.
    fn export(&self, plain: &Self::Plain, path: &Path) -> Result<()>;
}

/// Callbacks for progress bars.
pub trait Progress<M> {
    /// The run begins at `first_epoch` of `epochs`, each of `batches` steps.
    fn start(&self, _first_epoch: usize, _epochs: usize, _batches: usize) {}
    /// A step ended with `loss`.
    fn batch(&self, _epoch: usize, _batch: usize, _loss: f32) {}
    /// An epoch ended, validated.
    fn epoch(&self, _metrics: &Epoch<M>) {}
    /// Something worth saying that does not stop the run (a plot that cannot be drawn).
    fn warn(&self, message: &str) {
        tracing::warn!("{message}");
    }
}

/// No progress output.
pub struct Silent;
impl<M> Progress<M> for Silent {}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct Trained<M> {
    /// Validation of the starting model, where the task measures it (fresh runs only).
    pub initial: Option<M>,
    /// The epoch validation chose (the last one without validation).
    pub best_epoch: usize,
    /// `best.bpk` (with the training state) and its export `best.safetensors`.
    pub best: PathBuf,
    /// The best model for inference, with the release's keys.
    pub exported: PathBuf,
    /// Every epoch of the run, resumed ones included.
    pub history: Vec<Epoch<M>>,
}

/// Where a run stands, in every checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunState<M> {
    epoch: usize,
    step: u64,
    seed: u64,
    best_epoch: Option<usize>,
    best_score: f64,
    history: Vec<Epoch<M>>,
}

impl<M: Clone> RunState<M> {
    fn new(seed: u64) -> Self {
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
    fn record(&mut self, step: u64, metrics: &Epoch<M>, score: f64) -> bool {
        let is_best = score > self.best_score;
        self.epoch = metrics.epoch;
        self.step = step;
        self.history.push(metrics.clone());
        if is_best {
            self.best_score = score;
            self.best_epoch = Some(metrics.epoch);
        }
        is_best
    }

    /// The best epoch, or the last when none scored.
    fn best(&self) -> usize {
        self.best_epoch.unwrap_or(self.epoch)
    }
}

/// The training state under [`TRAIN_KEY`]: the run and the task's identity, side by side.
#[derive(Serialize, Deserialize)]
#[serde(bound(
    serialize = "I: Serialize, M: Serialize",
    deserialize = "I: DeserializeOwned, M: DeserializeOwned"
))]
struct Saved<I, M> {
    #[serde(flatten)]
    run: RunState<M>,
    #[serde(flatten)]
    identity: I,
}

/// The best epoch a training checkpoint records (`best.bpk` of a finished run), if it records
/// one.
pub fn best_epoch_of(path: &Path) -> Option<usize> {
    let dict = StateDict::load(path).ok()?;
    let v: serde_json::Value = serde_json::from_str(dict.metadata.get(TRAIN_KEY)?).ok()?;
    v.get("best_epoch")?.as_u64().map(|e| e as usize)
}

fn epoch_seed(seed: u64, epoch: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (epoch as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

fn same<T: Serialize>(a: &T, b: &T) -> bool {
    serde_json::to_value(a).ok() == serde_json::to_value(b).ok()
}

/// Train `task` for `settings.epochs` epochs, or continue the run a checkpoint of it left.
pub fn run<T: Task>(
    task: &mut T,
    settings: &RunSettings,
    resume: Option<&Path>,
    progress: &dyn Progress<T::Measures>,
) -> Result<Trained<T::Measures>> {
    let mut adam = Adam::new(settings.adam);
    let (mut model, mut state) = match resume {
        Some(path) => {
            let dict = StateDict::load(path)?;
            let json = dict.metadata.get(TRAIN_KEY).ok_or_else(|| {
                TrainError::Resume(format!(
                    "{}: not a training checkpoint (its metadata has no `{TRAIN_KEY}`)",
                    path.display()
                ))
            })?;
            let saved: Saved<T::Identity, T::Measures> = serde_json::from_str(json)
                .map_err(|e| {
                    TrainError::Resume(format!(
                        "{}: `{TRAIN_KEY}` is not this trainer's state (a run of the other trainer?): {e}",
                        path.display()
                    ))
                })?;
            if !same(&saved.identity, &task.identity()) {
                return Err(TrainError::Resume(task.refuse(path, &saved.identity)));
            }
            if saved.run.epoch >= settings.epochs {
                return Err(TrainError::Resume(format!(
                    "{}: already at epoch {} of {}: raise --epochs to continue",
                    path.display(),
                    saved.run.epoch,
                    settings.epochs
                )));
            }
            let model = task.resumed(&dict, path)?;
            adam.load_moments(&dict, &parameter_sizes(&model), task.device())?;
            adam.step = saved.run.step;
            (model, saved.run)
        }
        None => (task.fresh()?, RunState::new(settings.seed)),
    };
    let _ = std::fs::remove_file(settings.stopped_marker());
    task.prepare(&model, &mut adam);
    std::fs::create_dir_all(&settings.out)
        .map_err(|e| TrainError::Config(format!("{}: {e}", settings.out.display())))?;
    write_atomic(
        &settings.out.join("config.toml"),
        settings.config_toml.as_bytes(),
    )?;
    let initial = match state.epoch {
        0 => task.initial(&model)?,
        _ => None,
    };

    let first = state.epoch + 1;
    let mut items = task.begin_epoch(epoch_seed(state.seed, first))?;
    progress.start(first, settings.epochs, items.div_ceil(settings.batch));
    let (best, exported) = (settings.best(), settings.exported());
    for epoch in first..=settings.epochs {
        let start = Instant::now();
        if epoch > first {
            items = task.begin_epoch(epoch_seed(state.seed, epoch))?;
        }
        let (mut total, mut count) = (0.0f64, 0usize);
        for (b, at) in (0..items).step_by(settings.batch).enumerate() {
            let batch = at..(at + settings.batch).min(items);
            let n = batch.len();
            let value;
            (model, value) = task.step(model, &mut adam, batch)?;
            if !value.is_finite() {
                return Err(TrainError::NonFinite {
                    epoch,
                    batch: b + 1,
                    loss: value,
                });
            }
            total += value as f64 * n as f64;
            count += n;
            progress.batch(epoch, b + 1, value);
        }
        model = task.sync(model, &mut adam)?;
        let train_seconds = start.elapsed().as_secs_f64();
        let plain = task.plain(&model)?;
        let measured = task.measure(&plain)?;
        let metrics = Epoch {
            epoch,
            train_loss: total / count.max(1) as f64,
            measured,
            items_per_second: count as f64 / train_seconds.max(1e-9),
            seconds: start.elapsed().as_secs_f64(),
        };
        let score = metrics.measured.score().unwrap_or(epoch as f64);
        let is_best = state.record(adam.step, &metrics, score);

        let mut dict = task.checkpoint(&plain);
        adam.to_state(&mut dict);
        let saved = Saved {
            run: state.clone(),
            identity: task.identity(),
        };
        dict.metadata.insert(
            TRAIN_KEY.into(),
            serde_json::to_string(&saved).map_err(|e| TrainError::Config(e.to_string()))?,
        );
        dict.save_burnpack(settings.epoch_checkpoint(epoch))?;
        if settings.keep_last > 0 && epoch > settings.keep_last {
            let _ = std::fs::remove_file(settings.epoch_checkpoint(epoch - settings.keep_last));
        }
        if is_best {
            dict.save_burnpack(&best)?;
            task.export(&plain, &exported)?;
        }
        write_log(&settings.out, &state.history)?;
        // A plot that cannot be drawn (no font) does not stop training.
        if let Err(e) = plot(&settings.out, &state.history, state.best_epoch) {
            progress.warn(&e.to_string());
        }
        progress.epoch(&metrics);
        if let Some(reason) = task.halt(&state.history) {
            if epoch == settings.epochs {
                // Nothing left to stop, but the checkpoint is no better for it.
                progress.warn(&format!("the run ended collapsed: {reason}"));
                break;
            }
            write_atomic(&settings.stopped_marker(), epoch.to_string().as_bytes())?;
            progress.warn(&format!(
                "stopped after epoch {epoch}: {reason} (best: epoch {})",
                state.best()
            ));
            break;
        }
        if settings
            .patience
            .is_some_and(|p| epoch >= state.best() + p && epoch < settings.epochs)
        {
            write_atomic(&settings.stopped_marker(), epoch.to_string().as_bytes())?;
            progress.warn(&format!(
                "stopped after epoch {epoch}: validation has not improved for {} epochs (best: epoch {})",
                epoch - state.best(),
                state.best()
            ));
            break;
        }
    }
    Ok(Trained {
        initial,
        best_epoch: state.best(),
        best,
        exported,
        history: state.history,
    })
}

fn write_log<M: Measures>(out: &Path, history: &[Epoch<M>]) -> Result<()> {
    let mut csv = format!(
        "epoch,train_loss,{},{}_per_second,seconds\n",
        M::COLUMNS,
        M::ITEMS
    );
    for m in history {
        csv.push_str(&format!(
            "{},{:.6},{},{:.1},{:.2}\n",
            m.epoch,
            m.train_loss,
            m.measured.csv(),
            m.items_per_second,
            m.seconds
        ));
    }
    write_atomic(&out.join("log.csv"), csv.as_bytes())?;
    Ok(())
}

/// A CSV cell of an optional value: empty when absent.
pub(crate) fn cell(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.6}")).unwrap_or_default()
}

fn plot<M: Measures>(out: &Path, history: &[Epoch<M>], best: Option<usize>) -> Result<()> {
    use airloc_infer::plot::{Panel, line_panels};
    let series = |name: &str, f: &dyn Fn(&Epoch<M>) -> Option<f64>| {
        let pts: Vec<(f64, f64)> = history
            .iter()
            .filter_map(|m| f(m).map(|v| (m.epoch as f64, v)))
            .collect();
        (!pts.is_empty()).then(|| (name.to_string(), pts))
    };
    let loss = Panel {
        title: M::LOSS,
        y_label: "loss",
        series: [
            series("train", &|m| Some(m.train_loss)),
            series("validation", &|m| m.measured.val_loss()),
        ]
        .into_iter()
        .flatten()
        .collect(),
    };
    let names: Vec<&'static str> = history
        .first()
        .map(|m| {
            m.measured
                .accuracies()
                .into_iter()
                .map(|(n, _)| n)
                .collect()
        })
        .unwrap_or_default();
    let acc = Panel {
        title: M::ACCURACY,
        y_label: "accuracy (%)",
        series: names
            .iter()
            .filter_map(|&name| {
                series(name, &|m| {
                    m.measured
                        .accuracies()
                        .into_iter()
                        .find(|(n, _)| *n == name)
                        .and_then(|(_, v)| v)
                        .map(|v| 100.0 * v)
                })
            })
            .collect(),
    };
    let panels: Vec<Panel> = [loss, acc]
        .into_iter()
        .filter(|p| !p.series.is_empty())
        .collect();
    let label = best.map(|b| format!("best epoch ({b})"));
    let mark = best.zip(label.as_deref()).map(|(b, l)| (b as f64, l));
    line_panels(&panels, "epoch", mark, &out.join("curves.png"))?;
    Ok(())
}
