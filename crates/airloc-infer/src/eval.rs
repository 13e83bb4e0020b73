//! Evaluation as in the paper's Tables I, II, V and VI: accuracy, precision-recall, PR-AUC and
//! best F1 per method and K, sweeps over T_diff and w, and the per-stage timing of Table III.

use std::collections::BTreeMap;
use std::ops::Range;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use std::borrow::Cow;

use airloc_data::Dataset;
use airloc_data::scene::{Descriptors, Part, SceneData};
use serde::Serialize;

use crate::confidence::Judgement;
use crate::confidence::{
    Calibration, Columns, Judged, MethodSamples, Sample, Verdict, Verdicts, decide_among, evidence,
};
use crate::database::{EncodedRooms, QuerySet, SceneDatabase};
use crate::encoders::Encoders;
use crate::matching::Decision;
use crate::matching::Ensemble;
use crate::methods::{Method, wants_of};
use crate::pr::{PrCurve, precision_recall};
use crate::score::{Batch, Batching, Scored, Scorer};
use crate::stats::{PairedGain, paired_gain, wilson_interval};
use crate::{InferError, Result};

/// Where an evaluation reads its scenes: already in memory (a slice), or from a dataset a part
/// at a time ([`FromDataset`]), so that only one building's images are held at once.
pub trait Scenes: Sync {
    /// How many scenes.
    fn count(&self) -> usize;
    /// The query images of scene `i` (for progress totals).
    fn query_images(&self, i: usize) -> Result<usize>;
    /// Scene `i`, or only its database rooms or its query images.
    fn scene(&self, i: usize, part: Part) -> Result<Cow<'_, SceneData>>;
    /// The query images of scene `i`, their descriptors read for the images `j` where
    /// `descriptors_of(j)` (or for all of them).
    fn queries(
        &self,
        i: usize,
        descriptors_of: &dyn Fn(usize) -> bool,
    ) -> Result<Cow<'_, SceneData>>;
    /// Scene `i` with only the first `per_room` query images of each room.
    fn first_queries(&self, i: usize, per_room: usize) -> Result<SceneData> {
        Ok(self.scene(i, Part::Whole)?.with_queries_per_room(per_room))
    }
    /// Every scene, when they are in memory already.
    fn loaded(&self) -> Option<&[SceneData]> {
        None
    }
}

/// Scenes already in memory.
pub struct Loaded<'a>(pub &'a [SceneData]);

impl Scenes for Loaded<'_> {
    fn count(&self) -> usize {
        self.0.len()
    }

    fn query_images(&self, i: usize) -> Result<usize> {
        Ok(self.0[i].queries.len())
    }

    fn scene(&self, i: usize, _: Part) -> Result<Cow<'_, SceneData>> {
        Ok(Cow::Borrowed(&self.0[i]))
    }

    fn queries(&self, i: usize, _: &dyn Fn(usize) -> bool) -> Result<Cow<'_, SceneData>> {
        Ok(Cow::Borrowed(&self.0[i]))
    }

    fn loaded(&self) -> Option<&[SceneData]> {
        Some(self.0)
    }
}

/// Scenes of a dataset, loaded when evaluation reaches them and dropped when it is done.
pub struct FromDataset<'a> {
    /// The dataset.
    pub dataset: &'a Dataset,
    /// The buildings to evaluate, in order.
    pub names: &'a [String],
}

impl Scenes for FromDataset<'_> {
    fn count(&self) -> usize {
        self.names.len()
    }

    fn query_images(&self, i: usize) -> Result<usize> {
        Ok(self.dataset.query_images(&self.names[i])?)
    }

    fn scene(&self, i: usize, part: Part) -> Result<Cow<'_, SceneData>> {
        let scene = self
            .dataset
            .load_part(&self.names[i], Descriptors::Load, part)?;
        Ok(Cow::Owned(scene))
    }

    fn queries(
        &self,
        i: usize,
        descriptors_of: &dyn Fn(usize) -> bool,
    ) -> Result<Cow<'_, SceneData>> {
        let scene = self.dataset.load_queries(&self.names[i], descriptors_of)?;
        Ok(Cow::Owned(scene))
    }

    fn first_queries(&self, i: usize, per_room: usize) -> Result<SceneData> {
        Ok(self
            .dataset
            .load_first_queries(&self.names[i], Some(per_room))?)
    }
}

/// Query images scored together: a scene's queries are read, encoded and scored this many at a
/// time (with their partners), so that memory does not grow with a building's queries. The
/// answers are those of the whole scene at once; a score may differ from that in its last bits
/// (NetVLAD's padded batches and the products' blocks are not the same).
pub const QUERY_CHUNK: usize = 32;

/// Which rooms a query is scored against.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Scope {
    /// The release's protocol (`eval_airloc.py`): the rooms of all evaluated buildings form one
    /// list and every query is scored against all of them.
    #[default]
    All,
    /// Each building's queries against its own rooms only.
    Building,
}

impl Scope {
    /// Every scope.
    pub const ALL: [Scope; 2] = [Scope::All, Scope::Building];

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Scope::All => "all",
            Scope::Building => "building",
        }
    }

    /// What the scope means, for reports.
    pub fn describe(self) -> &'static str {
        match self {
            Scope::All => {
                "every query against the rooms of all evaluated buildings (the release's protocol)"
            }
            Scope::Building => "each query against the rooms of its own building",
        }
    }
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Which rooms each query is scored against.
    pub scope: Scope,
    /// Database images per room.
    pub ks: Vec<usize>,
    /// The methods to evaluate.
    pub methods: Vec<Method>,
    /// Images per query: 1, or 2 for pairs.
    pub query_images: usize,
    /// The ensembles `airloc` is decided at: the first is the main tables' (more: the sweeps
    /// of Tables V and VI, see [`Ensemble::grid`]).
    pub ensembles: Vec<Ensemble>,
    /// Worker threads over the scenes; `None`: the cores on CPU devices, one elsewhere. The
    /// report does not depend on it.
    pub threads: Option<usize>,
    /// Keep every query's answer and ranking ([`Report::predictions`]): `airloc` at the main
    /// ensemble and every other method, at every K.
    pub predictions: bool,
    /// Judge every answer with this calibration (its target precision set): each row's
    /// [`ResultRow::verdicts`], each prediction's confidence and verdict. Refused when it was
    /// fitted on a building evaluated here.
    pub calibration: Option<Calibration>,
    /// Rooms left out of every database: their queries are right only when answered `unknown`.
    pub unknown_rooms: UnknownRooms,
    /// Keep the validation answers a calibration is fitted on (`Report::samples`): each query's
    /// answer, and its answer against the database without its room, in the query's own
    /// building's list and in each larger list the pooled buildings make (its own, then one more
    /// building at a time, in the order given).
    pub calibration_samples: bool,
    /// Buildings whose rooms join the pooled list but whose queries are not asked: further rooms
    /// to answer with (a calibration's distractors, under `Scope::All`).
    pub distractors: Vec<String>,
}

/// Rooms an evaluation leaves out of its databases, to measure the `unknown` verdict.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum UnknownRooms {
    /// Every room is in the databases.
    #[default]
    None,
    /// These rooms: keys (`<dataset>_<building>_<room>`) or `building/room`.
    Rooms(Vec<String>),
    /// This share of each building's rooms the first K's database holds (rounded, at least one
    /// where the share is above 0, never all), drawn by `seed`.
    Share {
        /// The share, in `[0, 1)`.
        share: f64,
        /// The seed of the draw.
        seed: u64,
    },
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            scope: Scope::All,
            ks: vec![1],
            methods: vec![Method::Airloc, Method::Appearance],
            query_images: 1,
            ensembles: vec![Ensemble::default()],
            threads: None,
            predictions: false,
            calibration: None,
            unknown_rooms: UnknownRooms::None,
            calibration_samples: false,
            distractors: Vec::new(),
        }
    }
}

/// One row of the results: a method at one K (and for `airloc` one `T_diff` and `w`).
#[derive(Debug, Clone, Serialize)]
pub struct ResultRow {
    /// The method's name.
    pub method: String,
    /// Database images per room.
    pub k: usize,
    /// The ensemble of an `airloc` row (its `t_diff`, `w` in the JSON); none for the others.
    #[serde(flatten)]
    pub ensemble: Option<Ensemble>,
    /// Queries asked (accuracy = correct / queries), those of a room the database left out
    /// included.
    pub queries: usize,
    /// Queries left out: 4 objects or fewer (the release skips them).
    pub skipped: usize,
    /// Queries asked whose room the database left out (4 objects or fewer in its K images):
    /// each is a miss, and its PR column holds no positive.
    pub room_missing: usize,
    /// Queries whose answer the geometry module decided (within `T_diff`).
    pub used_geometry: usize,
    /// The share of queries whose best room was theirs (paper Table I).
    pub accuracy: f64,
    /// Wilson's 95 % interval of `accuracy` over the queries asked.
    pub accuracy_interval: [f64; 2],
    /// For an `airloc` row: its accuracy minus `appearance`'s at the same K on the same
    /// queries, with the paired 95 % interval (what the geometry module adds).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gain_over_appearance: Option<PairedGain>,
    /// For an `airloc` row of the main ensemble: the gain over appearance of a geometry that
    /// knows nothing, the room embeddings shuffled among the rooms ([`NULL_DRAWS`] draws). A
    /// gain inside its spread is no gain.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub null_gain: Option<NullGain>,
    /// For an `airloc` row: the gain over appearance of a perfect geometry, one that picks the
    /// true room whenever its appearance score is within `T_diff` of the best (what the
    /// ensemble can reach).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ceiling_gain: Option<f64>,
    /// The accuracy of a room drawn at random: the mean of one over the rooms each query is
    /// scored against.
    pub chance: f64,
    /// The area under the precision-recall curve (paper Table II).
    pub pr_auc: f64,
    /// The best F1 on the curve.
    pub f1: f64,
    /// The precision at the best F1.
    pub precision: f64,
    /// The recall at the best F1.
    pub recall: f64,
    /// The largest score of any (room, query) pair. The thresholds are `i / 200` in [0, 1], so
    /// at 0 or below no pair ever matches and PR-AUC is 0 whatever the accuracy (NetVLAD's
    /// `1 - L2 distance` is negative for vectors more than 1 apart).
    pub max_score: f32,
    /// The whole curve: `(precision, recall)` at the 201 thresholds, so a plot can be redrawn.
    pub(crate) curve: PrCurve,
    /// The verdicts under the evaluation's calibration, when one was given and covers the method.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub verdicts: Option<Verdicts>,
}

/// Draws of the shuffled-geometry null per `airloc` row.
pub const NULL_DRAWS: usize = 200;

/// The gain over appearance of a geometry of shuffled room embeddings, over its draws.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NullGain {
    /// The mean gain over the draws.
    pub mean: f64,
    /// The 95th percentile: a real gain above it is unlikely to be a null's.
    pub p95: f64,
    /// Draws made.
    pub draws: usize,
}

/// `n` indices shuffled by splitmix64 from `seed` (Fisher-Yates).
fn shuffled(n: usize, seed: u64) -> Vec<usize> {
    let mut state = seed;
    let mut next = || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    };
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        v.swap(i, (next() % (i as u64 + 1)) as usize);
    }
    v
}

/// Milliseconds per query of each stage of the `airloc` method (paper Table III).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Timing {
    /// NetVLAD of every query object.
    pub node_encoding: f64,
    /// Matching the objects against every room.
    pub appearance: f64,
    /// The geometry module, where asked.
    pub geometry: f64,
    /// All of it.
    pub overall: f64,
}

/// What was left out, and the queries of left-out rooms.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Skipped {
    /// `(K, room, objects)`: database rooms with 4 objects or fewer.
    pub rooms: Vec<(usize, String, usize)>,
    /// `(room, objects)`: queries with 4 objects or fewer, not asked.
    pub queries_few_objects: Vec<(String, usize)>,
    /// `(K, room)`: queries asked whose room the database left out (each a miss).
    pub queries_room_missing: Vec<(usize, String)>,
}

/// An evaluation's results.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// One row per method, K and ensemble.
    pub results: Vec<ResultRow>,
    /// Milliseconds per query of each stage.
    pub timing_ms_per_query: Timing,
    /// The device it ran on.
    pub device: String,
    /// Which rooms each query was scored against.
    pub scope: Scope,
    /// The buildings evaluated.
    pub scenes: Vec<String>,
    /// Images per query.
    pub query_images: usize,
    /// What was left out.
    pub skipped: Skipped,
    /// The ensembles `airloc` was decided at, the main one first.
    pub(crate) ensembles: Vec<Ensemble>,
    /// Per query, when [`EvalOptions::predictions`] asked for them (written apart: `eval
    /// --predictions FILE`), in the order of `results` and, within one, of the queries.
    #[serde(skip)]
    pub predictions: Vec<Prediction>,
    /// The rooms left out of the databases to be unknown ([`EvalOptions::unknown_rooms`]).
    pub unknown_rooms: Vec<String>,
    /// The calibration the verdicts were judged by: its buildings and target precision.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibrated_on: Option<CalibratedOn>,
    /// Per method (and `airloc`'s main ensemble): the K and validation answers, when
    /// [`EvalOptions::calibration_samples`] asked for them.
    #[serde(skip)]
    pub(crate) samples: Vec<MethodSamples>,
}

/// Which calibration judged an evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct CalibratedOn {
    /// The buildings it was fitted on.
    pub buildings: Vec<String>,
    /// The precision its thresholds were chosen for.
    pub target_precision: f64,
}

/// One query's answer under one method and K, for error analysis.
#[derive(Debug, Clone, Serialize)]
pub struct Prediction {
    /// The method's name.
    pub method: String,
    pub(crate) k: usize,
    /// `airloc`'s ensemble (`t_diff`, `w`); none for the other methods.
    #[serde(flatten)]
    pub(crate) ensemble: Option<Ensemble>,
    /// The query's building and images (one, or two for a pair; named within the building).
    pub building: String,
    /// Its images.
    pub query: Vec<String>,
    /// The room it was taken in.
    pub(crate) truth: String,
    /// Whether the database holds that room (a room left out makes the query a miss).
    pub truth_in_database: bool,
    /// Whether the answered room was the query's.
    pub correct: bool,
    /// Whether the geometry module decided the answer.
    pub used_geometry: bool,
    /// The probability that the answered room is right, under the evaluation's calibration
    /// (`null`: none given, or none covering the method or a list of one room).
    pub confidence: Option<f64>,
    /// `room` (the answer stands) or `unknown` (below the calibrated threshold).
    pub verdict: Verdict,
    /// Every room the query was scored against, best first (the answer first), with the score
    /// the PR curves are measured on.
    pub ranked: Vec<RankedRoom>,
}

/// A room and its score in a [`Prediction`].
#[derive(Debug, Clone, Serialize)]
pub struct RankedRoom {
    /// The room's key (`<dataset>_<building>_<room>`).
    pub room: String,
    /// Its score, as the decision ranked it.
    pub score: f32,
}

impl Prediction {
    fn of(
        key: &Key,
        (building, query): (&str, &[String]),
        truth: &str,
        rooms: &[String],
        d: &crate::matching::Decision,
        judgement: crate::confidence::Judgement,
    ) -> Prediction {
        let mut order: Vec<usize> = (0..d.scores.len()).collect();
        order.sort_by(|&a, &b| {
            (b == d.room)
                .cmp(&(a == d.room))
                .then(d.scores[b].total_cmp(&d.scores[a]))
        });
        Prediction {
            method: key.0.name().to_string(),
            k: key.1,
            ensemble: key.2,
            building: building.to_string(),
            query: query.to_vec(),
            truth: truth.to_string(),
            truth_in_database: rooms.iter().any(|r| r == truth),
            correct: rooms.get(d.room).is_some_and(|r| r == truth),
            used_geometry: d.used_geometry,
            confidence: judgement.confidence,
            verdict: judgement.verdict,
            ranked: order
                .into_iter()
                .map(|r| RankedRoom {
                    room: rooms[r].clone(),
                    score: d.scores[r],
                })
                .collect(),
        }
    }
}

impl EvalOptions {
    /// The ensemble of the main tables: the first (the paper's when none is given).
    pub fn main_ensemble(&self) -> Ensemble {
        self.ensembles.first().copied().unwrap_or_default()
    }

    /// The sweep of Table V or VI: see `sweep_of`.
    pub fn sweep(&self, over_t_diff: bool) -> Vec<Ensemble> {
        sweep_of(&self.ensembles, over_t_diff)
    }
}

/// The sweep of Table V (`T_diff` varied at the main `w`) or VI (`w` at the main `T_diff`):
/// the ensembles that share the main one's (the first's) other setting, in order.
pub(crate) fn sweep_of(ensembles: &[Ensemble], over_t_diff: bool) -> Vec<Ensemble> {
    let main = ensembles.first().copied().unwrap_or_default();
    let mut out: Vec<Ensemble> = Vec::new();
    for &e in ensembles {
        let keeps = if over_t_diff {
            e.w.total_cmp(&main.w).is_eq()
        } else {
            e.t_diff.total_cmp(&main.t_diff).is_eq()
        };
        if keeps && !out.contains(&e) {
            out.push(e);
        }
    }
    out
}

impl Report {
    /// The ensemble of the main tables (the first evaluated).
    pub fn main_ensemble(&self) -> Ensemble {
        self.ensembles.first().copied().unwrap_or_default()
    }

    /// The sweep of Table V or VI among the ensembles evaluated: see `sweep_of`.
    pub fn sweep(&self, over_t_diff: bool) -> Vec<Ensemble> {
        sweep_of(&self.ensembles, over_t_diff)
    }

    /// The row of `method` at `k` (and, for `airloc`, at `t_diff`, `w`).
    pub fn row(&self, method: Method, k: usize, ens: Option<Ensemble>) -> Option<&ResultRow> {
        self.results
            .iter()
            .find(|r| r.method == method.name() && r.k == k && (ens.is_none() || r.ensemble == ens))
    }
}

#[derive(Default)]
struct Acc {
    correct: usize,
    queries: usize,
    skipped: usize,
    room_missing: usize,
    used_geometry: usize,
    /// Per query asked, in order: answered right?
    hits: Vec<bool>,
    /// For `airloc`: the same under the perfect geometry, and under each null draw.
    ceiling_hits: Vec<bool>,
    null_hits: Vec<Vec<bool>>,
    /// One over the rooms of each query asked, in order; a scene's are summed when it is done
    /// (so that chance does not depend on how a scene's queries were split).
    chance: Vec<f64>,
    scores: Vec<f32>,
    positive: Vec<bool>,
    predictions: Vec<Prediction>,
    /// Per query asked, under a calibration: its verdict.
    judged: Vec<Judged>,
    /// Validation answers for a calibration (the main ensemble's only).
    samples: Vec<Sample>,
}

impl Acc {
    /// One query asked: its answer, its true room (`None`: the database left it out, a miss
    /// whose column holds no positive), its PR scores.
    fn add(&mut self, answer: usize, truth: Option<usize>, scores: &[f32], used_geometry: bool) {
        self.queries += 1;
        self.chance.push(1.0 / scores.len().max(1) as f64);
        self.correct += (Some(answer) == truth) as usize;
        self.hits.push(Some(answer) == truth);
        self.room_missing += truth.is_none() as usize;
        self.used_geometry += used_geometry as usize;
        self.scores.extend_from_slice(scores);
        self.positive
            .extend((0..scores.len()).map(|r| Some(r) == truth));
    }

    /// `other`'s queries after this one's (scenes evaluated apart, merged in order).
    fn append(&mut self, mut other: Acc) {
        self.correct += other.correct;
        self.queries += other.queries;
        self.skipped += other.skipped;
        self.room_missing += other.room_missing;
        self.used_geometry += other.used_geometry;
        self.hits.append(&mut other.hits);
        self.ceiling_hits.append(&mut other.ceiling_hits);
        self.chance.append(&mut other.chance);
        if self.null_hits.is_empty() {
            self.null_hits = std::mem::take(&mut other.null_hits);
        } else {
            for (mine, theirs) in self.null_hits.iter_mut().zip(&mut other.null_hits) {
                mine.append(theirs);
            }
        }
        self.scores.append(&mut other.scores);
        self.positive.append(&mut other.positive);
        self.predictions.append(&mut other.predictions);
        self.judged.append(&mut other.judged);
        self.samples.append(&mut other.samples);
    }
}

type Key = (Method, usize, Option<Ensemble>);

/// One scene's share of an evaluation.
#[derive(Default)]
struct ScenePart {
    accs: BTreeMap<Key, Acc>,
    skipped: Skipped,
    node: Duration,
    appearance_time: Duration,
    geometry_time: Duration,
    decide_time: Duration,
    encoded: usize,
    matched: usize,
}

impl ScenePart {
    /// `other`'s scene after this one's.
    fn append(&mut self, other: ScenePart) {
        for (key, acc) in other.accs {
            self.accs.entry(key).or_default().append(acc);
        }
        let (mine, theirs) = (&mut self.skipped, other.skipped);
        mine.queries_few_objects.extend(theirs.queries_few_objects);
        mine.queries_room_missing
            .extend(theirs.queries_room_missing);
        self.node += other.node;
        self.appearance_time += other.appearance_time;
        self.geometry_time += other.geometry_time;
        self.decide_time += other.decide_time;
        self.encoded += other.encoded;
        self.matched += other.matched;
    }
}

/// What every scene of an evaluation is scored with.
struct SceneWork<'a> {
    enc: &'a Encoders,
    opts: &'a EvalOptions,
    /// Per K: one database per scene, or one pooled over the scenes.
    databases: &'a [Vec<SceneDatabase>],
    ensembles: &'a [Ensemble],
    /// What each query computes besides its NetVLAD objects.
    wants: crate::places::Wants,
    /// Per K, the rooms of each building in the pooled list (`Scope::All`; empty otherwise).
    blocks: &'a [Vec<Range<usize>>],
}

impl SceneWork<'_> {
    /// The widest `T_diff`: a query is embedded once if any ensemble asks its geometry.
    fn t_max(&self) -> f32 {
        self.ensembles
            .iter()
            .map(|e| e.t_diff)
            .fold(f32::NEG_INFINITY, f32::max)
    }

    /// Every method at every K on the queries of scene `scene_index` whose first image is one
    /// of `which`. `tick(n)` after each K: `n` query images done.
    fn score_queries(
        &self,
        scene_index: usize,
        scene: Cow<'_, SceneData>,
        which: Range<usize>,
        tick: &(dyn Fn(usize) + Sync),
    ) -> Result<ScenePart> {
        let (enc, opts) = (self.enc, self.opts);
        let mut part = ScenePart::default();
        let images = which.len();
        let building = scene.scene.clone();
        // A chunk read for this call gives its descriptors up; scenes in memory lend them.
        let (per, wants) = (opts.query_images, self.wants);
        let queries = match scene {
            Cow::Owned(mut s) => QuerySet::build_range_taking(enc, &mut s, per, wants, which)?,
            Cow::Borrowed(s) => QuerySet::build_range(enc, s, per, wants, which)?,
        };
        part.node += queries.node_encoding;
        part.encoded += queries.places.len();
        part.skipped
            .queries_few_objects
            .extend(queries.skipped.iter().cloned());
        let few = queries.skipped.len();
        let q = &queries.places;
        for (k_index, &k) in opts.ks.iter().enumerate() {
            let db = match opts.scope {
                Scope::Building => &self.databases[k_index][scene_index],
                Scope::All => &self.databases[k_index][0],
            };
            // The true room of each query, or None when the database left it out.
            let truth: Vec<Option<usize>> = q.keys.iter().map(|key| db.room_index(key)).collect();
            for (i, t) in truth.iter().enumerate() {
                if t.is_none() {
                    part.skipped
                        .queries_room_missing
                        .push((k, q.keys[i].clone()));
                }
            }
            // Maxima for the confidence only where answers are judged or sampled (`judge`).
            let maxima = opts.calibration.is_some() || opts.calibration_samples;
            let batch = Batch::one_list(db, q, Batching::Together, maxima);
            let mut scorer = Scorer::new(enc, batch);
            // A calibration's unknown samples decide without the query's room: any may need geometry.
            let t_max = match opts.calibration_samples {
                true => f32::INFINITY,
                false => self.t_max(),
            };
            let within = vec![t_max; q.len()];
            for &method in &opts.methods {
                let scored = scorer.score(method, &within)?;
                if let Some(t) = scored.raw_time.filter(|_| method.reports_gap()) {
                    part.appearance_time += t;
                    part.matched += q.len();
                }
                if method.facts().geometry {
                    part.geometry_time += scored.geometry_time;
                }
                // Only `airloc` is decided at every ensemble; its rows are keyed by each.
                let ensembles: Vec<Option<Ensemble>> = if method.facts().geometry {
                    self.ensembles.iter().copied().map(Some).collect()
                } else {
                    vec![None]
                };
                for (e_i, e) in ensembles.into_iter().enumerate() {
                    let start = Instant::now();
                    let key = (method, k, e);
                    let acc = part.accs.entry(key).or_default();
                    acc.skipped += few;
                    let keep = opts.predictions && e_i == 0;
                    for (i, t) in truth.iter().enumerate() {
                        let d = scored.decide(i, e.unwrap_or_default());
                        acc.add(d.room, *t, &d.scores, d.used_geometry);
                        let asked = Asked {
                            i,
                            k,
                            k_index,
                            scene: scene_index,
                            objects: q.object_count(i),
                            truth: *t,
                            ensemble: e,
                            main: e_i == 0,
                        };
                        let judgement = self.judge(&scored, &asked, &d, acc);
                        if keep {
                            acc.predictions.push(Prediction::of(
                                &key,
                                (&building, &q.images[i]),
                                &q.keys[i],
                                &db.rooms.keys,
                                &d,
                                judgement,
                            ));
                        }
                    }
                    // Decision time of the first setting of airloc: what one query costs (the
                    // reports below are not part of it).
                    if e_i == 0 && method.facts().geometry {
                        part.decide_time += start.elapsed();
                    }
                    if let Some(e) = e {
                        acc.ceiling_hits
                            .extend(truth.iter().enumerate().map(|(i, t)| {
                                let r = &scored.raw[i];
                                match t {
                                    Some(t) if e.ambiguous(r) => {
                                        let best =
                                            r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                                        best - r[*t] <= e.t_diff
                                    }
                                    Some(t) => crate::matching::argmax(r) == *t,
                                    None => false,
                                }
                            }));
                    }
                    // The null, for the main ensemble (the sweeps need none): each draw gives
                    // every query of this database list the geometry column of a fixed shuffle
                    // of its rooms.
                    if let Some(e) = e.filter(|_| e_i == 0) {
                        let rooms = db.rooms.len();
                        // One shuffle per draw of each database list (the pooled one is shared).
                        let list = match opts.scope {
                            Scope::All => 0,
                            Scope::Building => scene_index as u64,
                        };
                        let draws: Vec<Vec<bool>> = (0..NULL_DRAWS)
                            .map(|draw| {
                                let seed = ((draw as u64) << 32) ^ ((k as u64) << 16) ^ list;
                                let perm = shuffled(rooms, seed);
                                truth
                                    .iter()
                                    .enumerate()
                                    .map(|(i, t)| {
                                        let g = scored.geometry[i].as_ref().map(|g| {
                                            perm.iter().map(|&p| g[p]).collect::<Vec<f32>>()
                                        });
                                        let d = e.decide(&scored.raw[i], g.as_deref());
                                        Some(d.room) == *t
                                    })
                                    .collect()
                            })
                            .collect();
                        if acc.null_hits.is_empty() {
                            acc.null_hits = draws;
                        } else {
                            for (mine, mut theirs) in acc.null_hits.iter_mut().zip(draws) {
                                mine.append(&mut theirs);
                            }
                        }
                    }
                }
            }
            tick(images);
        }
        Ok(part)
    }
}

/// One query asked of one database: what its verdict is judged on.
struct Asked {
    i: usize,
    k: usize,
    k_index: usize,
    scene: usize,
    objects: usize,
    /// Its room in the database, `None` where the database lacks it.
    truth: Option<usize>,
    ensemble: Option<Ensemble>,
    /// At the main ensemble (a calibration's samples are taken there).
    main: bool,
}

impl SceneWork<'_> {
    /// The verdict on query `a.i`'s answer `d` under the evaluation's calibration (kept in
    /// `acc`); for a calibration to be fitted, its answers in each list of [`Self::ladder`],
    /// and each without its room.
    fn judge(&self, scored: &Scored, a: &Asked, d: &Decision, acc: &mut Acc) -> Judgement {
        // Neither judged nor fitted: no evidence to gather.
        if self.opts.calibration.is_none() && !self.opts.calibration_samples {
            return Judgement::UNCALIBRATED;
        }
        let (method, c) = (scored.method, scored.columns(a.i));
        if self.opts.calibration_samples && a.main {
            for rooms in self.ladder(a, c.raw.len()) {
                self.sample(scored, a, &rooms, acc);
            }
        }
        let Some(cal) = &self.opts.calibration else {
            return Judgement::UNCALIBRATED;
        };
        let ev = evidence(method, c, d.room, a.objects, a.k, d.used_geometry);
        let j = cal.judge(method, &ev, a.k, c.raw.len());
        if let Some(confidence) = j.confidence {
            acc.judged.push(Judged {
                confidence,
                verdict: j.verdict,
                right: Some(d.room) == a.truth,
                known: a.truth.is_some(),
            });
        }
        j
    }

    /// The lists a calibration samples query `a` in: see [`ladder`].
    fn ladder(&self, a: &Asked, rooms: usize) -> Vec<Vec<usize>> {
        // The pooled list's buildings; none (one list) under `Scope::Building`.
        let blocks: &[Range<usize>] = match self.blocks.get(a.k_index) {
            Some(b) if b.len() > 1 && b.last().map(|r| r.end) == Some(rooms) => b,
            _ => &[],
        };
        ladder(blocks, a.scene, a.truth, rooms)
    }

    /// Query `a`'s validation answers among `rooms`: its answer there, and its answer without
    /// its room (wrong by construction).
    fn sample(&self, scored: &Scored, a: &Asked, rooms: &[usize], acc: &mut Acc) {
        let (method, e, c) = (
            scored.method,
            a.ensemble.unwrap_or_default(),
            scored.columns(a.i),
        );
        let g = scored.geometry[a.i].as_deref();
        let truth = a.truth.and_then(|t| rooms.iter().position(|&r| r == t));
        let mut push = |rooms: &[usize], truth: Option<usize>| {
            let (raw, maxima, d) = decide_among(method, c, g, rooms, e);
            let within = Columns {
                raw: &raw,
                maxima: &maxima,
            };
            acc.samples.push(Sample {
                k: a.k,
                evidence: evidence(method, within, d.room, a.objects, a.k, d.used_geometry),
                right: Some(d.room) == truth,
                unknown: truth.is_none(),
            });
        };
        push(rooms, truth);
        if let Some(t) = truth.filter(|_| rooms.len() > 2) {
            let without: Vec<usize> = rooms.iter().copied().filter(|&r| r != rooms[t]).collect();
            push(&without, None);
        }
    }
}

/// The lists a calibration samples a query of building `scene` in, among `rooms` pooled from
/// `blocks` (one range of rooms per building; none for a single list): its room (`truth`) with
/// the next 3 and 4 of its building's rooms, its building's rooms, then one more building's
/// rooms at a time, in building order, up to all `rooms`. The small lists exist only where
/// the building holds the query's room and more rooms than the list. (Lists that double in
/// length instead were tried twice on validation worlds: at 1,000 rooms and K = 3 they accept
/// fewer answers.)
fn ladder(
    blocks: &[Range<usize>],
    scene: usize,
    truth: Option<usize>,
    rooms: usize,
) -> Vec<Vec<usize>> {
    let own = match blocks.is_empty() {
        true => 0..rooms,
        false => blocks.get(scene).cloned().unwrap_or(0..0),
    };
    let mut lists = Vec::new();
    if let Some(t) = truth.filter(|t| own.contains(t)) {
        for m in SMALL_LISTS.iter().filter(|&&m| m < own.len()) {
            let at = |j: usize| own.start + (t - own.start + j) % own.len();
            let mut list: Vec<usize> = (0..*m).map(at).collect();
            list.sort_unstable();
            lists.push(list);
        }
    }
    let mut list: Vec<usize> = own.clone().collect();
    lists.push(list.clone());
    let others = (0..blocks.len()).filter(|&b| b != scene);
    for b in others {
        list.extend(blocks[b].clone());
        list.sort_unstable();
        lists.push(list.clone());
    }
    lists.retain(|l| l.len() >= 2);
    lists
}

/// The sizes of a calibration's lists smaller than a building: the query's room and the next
/// rooms of its building.
const SMALL_LISTS: [usize; 2] = [4, 5];

/// Distractors are pooled buildings of the evaluation, and leave a building to ask.
fn check_distractors(opts: &EvalOptions, names: &[String]) -> Result<()> {
    if opts.distractors.is_empty() {
        return Ok(());
    }
    if opts.scope != Scope::All {
        return Err(InferError::Input(
            "distractors join the pooled list of rooms: they need the scope `all`".into(),
        ));
    }
    if let Some(d) = opts.distractors.iter().find(|d| !names.contains(d)) {
        return Err(InferError::Input(format!(
            "distractor {d} is not a building of this evaluation (it has {})",
            names.join(", ")
        )));
    }
    if names.iter().all(|b| opts.distractors.contains(b)) {
        return Err(InferError::Input(
            "every building is a distractor: no queries are left to ask".into(),
        ));
    }
    Ok(())
}

/// The rooms of each building's part in the list their pool makes, in order.
fn room_blocks(parts: &[EncodedRooms]) -> Vec<Range<usize>> {
    let mut at = 0;
    parts
        .iter()
        .map(|p| {
            let r = at..at + p.rooms.len();
            at = r.end;
            r
        })
        .collect()
}

fn check(enc: &Encoders, opts: &EvalOptions, scenes: &dyn Scenes) -> Result<()> {
    if opts.ks.is_empty() || opts.ks.contains(&0) {
        return Err(InferError::Input(format!(
            "K must be a list of values of 1 or more, found {:?}",
            opts.ks
        )));
    }
    if opts.methods.is_empty() {
        return Err(InferError::Input("no methods to evaluate".into()));
    }
    if !(1..=2).contains(&opts.query_images) {
        return Err(InferError::Input(format!(
            "images per query must be 1 or 2, found {}",
            opts.query_images
        )));
    }
    for m in &opts.methods {
        m.check_weights(enc)?;
        if m.facts().geometry && opts.ensembles.is_empty() {
            return Err(InferError::Input(format!(
                "{} needs an ensemble (a T_diff and a w)",
                m.name()
            )));
        }
    }
    if scenes.count() == 0 {
        return Err(InferError::Input("no buildings to evaluate".into()));
    }
    Ok(())
}

/// Evaluate `opts.methods` on `scenes` under `opts.scope`: every query against the rooms of
/// all scenes (the release's protocol) or of its own building. `progress(done, total)` counts
/// query images.
pub fn evaluate(
    enc: &Encoders,
    scenes: &[SceneData],
    opts: &EvalOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Report> {
    evaluate_scenes(enc, &Loaded(scenes), opts, progress)
}

/// [`evaluate`] of scenes read from `scenes` a part at a time: one building's database images
/// while its rooms are encoded, then one building's query images while they are scored.
pub fn evaluate_scenes(
    enc: &Encoders,
    scenes: &dyn Scenes,
    opts: &EvalOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Report> {
    check(enc, opts, scenes)?;
    let wants = wants_of(&opts.methods);
    let n = scenes.count();
    let query_images = (0..n)
        .map(|i| scenes.query_images(i))
        .collect::<Result<Vec<usize>>>()?;
    let mut skipped = Skipped::default();

    // The databases, built once per K, one scene's rooms in memory at a time: per scene, or
    // pooled over the scenes.
    let mut parts: Vec<Vec<EncodedRooms>> = opts.ks.iter().map(|_| Vec::new()).collect();
    let mut names = Vec::with_capacity(n);
    for i in 0..n {
        let scene = scenes.scene(i, Part::Rooms)?;
        if let Some(c) = &opts.calibration {
            c.check_buildings(std::slice::from_ref(&scene.scene), "the calibration")?;
        }
        names.push(scene.scene.clone());
        for (k_index, &k) in opts.ks.iter().enumerate() {
            let with_k = |e: InferError| match e {
                InferError::Data(d) => InferError::Input(format!("K = {k}: {d}")),
                other => other,
            };
            parts[k_index].push(EncodedRooms::of(enc, &scene, k, wants).map_err(with_k)?);
        }
    }
    check_distractors(opts, &names)?;
    let asked = |i: &usize| !opts.distractors.contains(&names[*i]);
    let total = (0..n).filter(asked).map(|i| query_images[i]).sum::<usize>() * opts.ks.len();
    let unknown_rooms = unknown_keys(&opts.unknown_rooms, &parts[0])?;
    if !unknown_rooms.is_empty() {
        for part in parts.iter_mut().flatten() {
            part.leave_out(&unknown_rooms)?;
        }
    }
    let blocks: Vec<Vec<Range<usize>>> = match opts.scope {
        Scope::All => parts.iter().map(|p| room_blocks(p)).collect(),
        Scope::Building => Vec::new(),
    };
    let mut databases: Vec<Vec<SceneDatabase>> = Vec::with_capacity(opts.ks.len());
    for (k_parts, &k) in parts.into_iter().zip(&opts.ks) {
        let dbs = match opts.scope {
            Scope::Building => k_parts
                .into_iter()
                .map(|p| SceneDatabase::alone(enc, p))
                .collect(),
            Scope::All => vec![SceneDatabase::pool(enc, k_parts)?],
        };
        for db in &dbs {
            skipped
                .rooms
                .extend(db.skipped.iter().map(|(r, n)| (k, r.clone(), *n)));
            if db.rooms.is_empty() {
                return Err(InferError::Input(format!(
                    "K = {k}: no room of {} has 5 or more objects, so its queries have nothing to be scored against",
                    db.scene
                )));
            }
        }
        databases.push(dbs);
    }

    // Queries one scene at a time (a scene's query set is the large part), scenes on worker
    // threads; merged in scene order, so the report is the one a single thread gives.
    let done = Mutex::new(0usize);
    let tick = |n: usize| {
        // Under the lock, so the count never goes back.
        if let Ok(mut d) = done.lock() {
            *d += n;
            progress(*d, total);
        }
    };
    // Each ensemble once, in the order given (a repeated one would count its queries twice).
    let mut ensembles: Vec<Ensemble> = Vec::with_capacity(opts.ensembles.len());
    for &e in &opts.ensembles {
        if !ensembles.contains(&e) {
            ensembles.push(e);
        }
    }
    let work = SceneWork {
        enc,
        opts,
        databases: &databases,
        ensembles: &ensembles,
        wants: wants.for_queries(),
        blocks: &blocks,
    };
    let threads = opts
        .threads
        .unwrap_or_else(|| crate::threads::for_device(enc.device()))
        .max(1);
    // The databases' skipped rooms first, then each scene's skipped queries.
    let mut all = ScenePart {
        skipped,
        ..ScenePart::default()
    };
    for i in (0..n).filter(asked) {
        // Pairs: which image pairs with which, from the keypoints alone. Then each chunk reads
        // the descriptors of its own images and their partners only.
        let nq = query_images[i];
        let partner = match opts.query_images {
            1 => vec![None; nq],
            _ => airloc_data::assemble::partners(
                &scenes.queries(i, &|_| false)?.queries,
                opts.query_images,
            ),
        };
        let chunks: Vec<Range<usize>> = (0..nq)
            .step_by(QUERY_CHUNK)
            .map(|a| a..(a + QUERY_CHUNK).min(nq))
            .collect();
        let parts = crate::threads::on_threads(chunks.len(), threads.min(chunks.len()), |c| {
            let mut wanted = vec![false; nq];
            for j in chunks[c].clone() {
                wanted[j] = true;
                if let Some(p) = partner[j] {
                    wanted[p] = true;
                }
            }
            let scene = scenes.queries(i, &|j| wanted.get(j).copied().unwrap_or(false))?;
            work.score_queries(i, scene, chunks[c].clone(), &tick)
        })?;
        let mut of_scene = ScenePart::default();
        for part in parts {
            of_scene.append(part);
        }
        // Chunks list their queries of a missing room K by K: per scene, K first, as the whole
        // scene at once lists them (a stable sort keeps the queries' order within one K).
        let k_at = |k: &usize| opts.ks.iter().position(|x| x == k);
        of_scene
            .skipped
            .queries_room_missing
            .sort_by_key(|(k, _)| k_at(k));
        // Chance sums a scene's queries in order, then the scenes' sums in order.
        for acc in of_scene.accs.values_mut() {
            acc.chance = vec![acc.chance.iter().sum()];
        }
        all.append(of_scene);
    }
    let ScenePart {
        accs,
        skipped,
        node,
        appearance_time,
        geometry_time,
        decide_time,
        encoded,
        matched,
    } = all;

    let per = |d: Duration, n: usize| d.as_secs_f64() * 1e3 / n.max(1) as f64;
    let timing = Timing {
        node_encoding: per(node, encoded),
        appearance: per(appearance_time, matched),
        geometry: per(geometry_time, matched),
        overall: per(node, encoded) + per(appearance_time + geometry_time + decide_time, matched),
    };
    let appearance_hits: BTreeMap<usize, Vec<bool>> = accs
        .iter()
        .filter(|((m, _, _), _)| *m == Method::Appearance)
        .map(|((_, k, _), acc)| (*k, acc.hits.clone()))
        .collect();
    let mut predictions = Vec::new();
    let mut samples: Vec<MethodSamples> = Vec::new();
    let results = accs
        .into_iter()
        .map(|((method, k, ens), mut acc)| {
            predictions.append(&mut acc.predictions);
            if !acc.samples.is_empty() {
                let at = samples
                    .iter()
                    .position(|s| s.method == Some(method) && s.ensemble == ens);
                let at = at.unwrap_or_else(|| {
                    samples.push(MethodSamples {
                        method: Some(method),
                        ensemble: ens,
                        ..MethodSamples::default()
                    });
                    samples.len() - 1
                });
                samples[at].ks.push(k);
                samples[at].samples.append(&mut acc.samples);
            }
            let verdicts = opts
                .calibration
                .as_ref()
                .filter(|_| !acc.judged.is_empty())
                .map(|c| Verdicts::of(&acc.judged, c.precision));
            let curve = precision_recall(&acc.scores, &acc.positive);
            let appearance = appearance_hits.get(&k).filter(|_| method.facts().geometry);
            let gain_over_appearance = appearance.and_then(|a| paired_gain(&acc.hits, a));
            let rate = |hits: &[bool]| {
                hits.iter().filter(|&&h| h).count() as f64 / hits.len().max(1) as f64
            };
            let ceiling_gain = appearance
                .filter(|a| a.len() == acc.ceiling_hits.len())
                .map(|a| rate(&acc.ceiling_hits) - rate(a));
            let null_gain = appearance
                .filter(|a| {
                    acc.null_hits.iter().all(|d| d.len() == a.len()) && !acc.null_hits.is_empty()
                })
                .map(|a| {
                    let mut gains: Vec<f64> =
                        acc.null_hits.iter().map(|d| rate(d) - rate(a)).collect();
                    gains.sort_by(f64::total_cmp);
                    let n = gains.len();
                    NullGain {
                        mean: gains.iter().sum::<f64>() / n as f64,
                        p95: gains[((0.95 * n as f64).ceil() as usize).clamp(1, n) - 1],
                        draws: n,
                    }
                });
            ResultRow {
                method: method.name().to_string(),
                k,
                ensemble: ens,
                queries: acc.queries,
                skipped: acc.skipped,
                room_missing: acc.room_missing,
                used_geometry: acc.used_geometry,
                accuracy: acc.correct as f64 / acc.queries.max(1) as f64,
                accuracy_interval: wilson_interval(acc.correct, acc.queries),
                gain_over_appearance,
                null_gain,
                ceiling_gain,
                chance: acc.chance.iter().sum::<f64>() / acc.queries.max(1) as f64,
                pr_auc: curve.auc,
                max_score: acc.scores.iter().copied().fold(f32::NEG_INFINITY, f32::max),
                f1: curve.f1,
                precision: curve.precision,
                recall: curve.recall,
                curve,
                verdicts,
            }
        })
        .collect();
    Ok(Report {
        results,
        timing_ms_per_query: timing,
        device: airloc_model::device_name(enc.device()),
        scope: opts.scope,
        scenes: names,
        query_images: opts.query_images,
        skipped,
        ensembles,
        predictions,
        unknown_rooms,
        calibrated_on: opts.calibration.as_ref().map(|c| CalibratedOn {
            buildings: c.buildings.clone(),
            target_precision: c.precision,
        }),
        samples,
    })
}

/// The room keys `which` names among the rooms of `parts` (one per building, the first K's).
fn unknown_keys(which: &UnknownRooms, parts: &[EncodedRooms]) -> Result<Vec<String>> {
    let rooms_of = |p: &EncodedRooms| -> Vec<String> {
        let mut keys = p.rooms.keys.clone();
        keys.extend(p.skipped.iter().map(|(k, _)| k.clone()));
        keys
    };
    match which {
        UnknownRooms::None => Ok(Vec::new()),
        UnknownRooms::Rooms(names) => names
            .iter()
            .map(|name| {
                let key_of = |p: &EncodedRooms| match name.split_once('/') {
                    Some((b, r)) if b == p.scene => format!("{}_{}_{}", p.dataset, b, r),
                    _ => name.clone(),
                };
                parts
                    .iter()
                    .map(|p| (key_of(p), rooms_of(p)))
                    .find_map(|(key, keys)| keys.contains(&key).then_some(key))
                    .ok_or_else(|| {
                        InferError::Input(format!(
                            "--unknown-rooms: no room `{name}` in the evaluated buildings (name a room as building/room, e.g. {})",
                            parts.first().and_then(|p| p.rooms.keys.first().map(|k| format!(
                                "{}/{}",
                                p.scene,
                                k.strip_prefix(&format!("{}_{}_", p.dataset, p.scene)).unwrap_or(k)
                            ))).unwrap_or_default()
                        ))
                    })
            })
            .collect(),
        UnknownRooms::Share { share, seed } => {
            crate::confidence::check_share("--unknown-rooms", *share, false)?;
            let mut out = Vec::new();
            // Drawn among the rooms the database holds (a left-out room is unknown already).
            for p in parts {
                let keys = &p.rooms.keys;
                let n = keys.len();
                let take = ((share * n as f64).round() as usize)
                    .max((*share > 0.0) as usize)
                    .min(n.saturating_sub(1));
                let building = p.scene.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
                    (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
                });
                let order = shuffled(n, seed ^ building);
                out.extend(order[..take].iter().map(|&i| keys[i].clone()));
            }
            Ok(out)
        }
    }
}

/// Fit a [`Calibration`] on `scenes` (validation buildings): every method of `opts` at every K
/// of it, each query's answer and its answer against the database without its room, weighted to
/// `unknown_share`, thresholds for `precision`.
pub fn calibrate(
    enc: &Encoders,
    scenes: &dyn Scenes,
    opts: &EvalOptions,
    unknown_share: f64,
    precision: f64,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Calibration> {
    let opts = EvalOptions {
        calibration_samples: true,
        calibration: None,
        unknown_rooms: UnknownRooms::None,
        ..opts.clone()
    };
    let report = evaluate_scenes(enc, scenes, &opts, progress)?;
    let asked: Vec<String> = report
        .scenes
        .iter()
        .filter(|b| !opts.distractors.contains(b))
        .cloned()
        .collect();
    let mut c = Calibration::fit(&asked, &report.samples, unknown_share, precision)?;
    c.distractors = opts.distractors.clone();
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sizes(lists: &[Vec<usize>]) -> Vec<usize> {
        lists.iter().map(Vec::len).collect()
    }

    #[test]
    fn the_ladder_pools_one_more_building_at_a_time_up_to_all() {
        let blocks: Vec<Range<usize>> = (0..10).map(|b| b * 7..b * 7 + 7).collect();
        let lists = ladder(&blocks, 3, Some(26), 70);
        assert_eq!(sizes(&lists), [4, 5, 7, 14, 21, 28, 35, 42, 49, 56, 63, 70]);
        // The small lists start at the query's room and wrap round its building.
        assert_eq!(lists[0], [21, 22, 26, 27]);
        assert_eq!(lists[2], (21..28).collect::<Vec<_>>());
        for l in &lists {
            assert!(
                l.contains(&26) && l.windows(2).all(|w| w[0] < w[1]),
                "{l:?}"
            );
        }
        // Pooled in building order, its own building skipped: 3, then 0, then 1, ...
        assert_eq!(lists[3], (0..7).chain(21..28).collect::<Vec<_>>());
        assert_eq!(lists[4], (0..14).chain(21..28).collect::<Vec<_>>());
    }

    #[test]
    fn a_single_list_or_an_unknown_room_has_no_pooled_or_small_lists() {
        assert_eq!(sizes(&ladder(&[], 0, Some(5), 7)), [4, 5, 7]);
        assert_eq!(sizes(&ladder(&[], 0, Some(1), 3)), [3]);
        let blocks: Vec<Range<usize>> = (0..3).map(|b| b * 7..b * 7 + 7).collect();
        assert_eq!(sizes(&ladder(&blocks, 1, None, 21)), [7, 14, 21]);
        assert!(ladder(&[], 0, None, 1).is_empty());
    }
}
