//! The one scoring path. A batch of queries is scored against room lists by one method: raw
//! scores, then, for a method that asks geometry, the geometry column of each query whose
//! appearance gap is within the widest T_diff it will be decided at; then one
//! [`Decision`] per query and ensemble. [`crate::locate_batch`] (and through it the service)
//! and [`crate::evaluate`] both score through `Scorer`.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use airloc_model::nn::to_vec;
use burn::tensor::Tensor;

use crate::confidence::Columns;
use crate::database::SceneDatabase;
use crate::encoders::Encoders;
use crate::matching::{
    DEVICE_RUN_OBJECTS, Decision, Ensemble, Scores, appearance_scores_and_maxima, argmax, colnorm,
    gap, geometry_scores, mean_rows, one_minus_distance,
};
use crate::methods::{Method, Raw};
use crate::places::PlaceSet;
use crate::{InferError, Result};

/// How a batch goes through the products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Batching {
    /// Every query's scores are the ones it gets alone: on CPU devices the whole batch in one
    /// pass of the host kernel (exact per query), elsewhere the appearance product in runs of at
    /// most `DEVICE_RUN_OBJECTS` query objects; the geometry embedding one query at a time.
    /// `locate_batch` and the service.
    Alone,
    /// One appearance product and one geometry embedding for the whole batch: `evaluate`.
    Together,
}

fn need<'a, T>(x: Option<&'a T>, what: &str) -> Result<&'a T> {
    x.ok_or_else(|| InferError::Input(format!("{what} were not computed for this database or query (build the database with the method's weights)")))
}

fn rows(t: &Tensor<2>) -> (Vec<f32>, usize) {
    let [_, d] = t.dims();
    (to_vec(t.clone()), d)
}

/// Raw `rooms x queries` scores of kind `raw` of `q` against `db`'s rooms and, for the
/// object-level kinds when `keep`, the `[R, O]` per-object maxima they sum.
pub(crate) fn raw_scores(
    raw: Raw,
    db: &SceneDatabase,
    q: &PlaceSet,
    enc: &Encoders,
    keep: bool,
) -> Result<(Scores, Option<Vec<f32>>)> {
    let dev = enc.device();
    Ok(match raw {
        Raw::Appearance => {
            appearance_scores_and_maxima(&db.index, q.objects.clone(), &q.offsets, dev, keep)
        }
        Raw::GcnObjects => appearance_scores_and_maxima(
            need(db.gcn_index.as_ref(), "GCN room objects")?,
            need(q.gcn.as_ref(), "GCN query objects")?.clone(),
            &q.offsets,
            dev,
            keep,
        ),
        Raw::ImageVlad => {
            let (a, d) = rows(need(db.rooms.image_vlad.as_ref(), "whole-image vectors")?);
            let (b, _) = rows(need(q.image_vlad.as_ref(), "whole-image query vectors")?);
            (one_minus_distance(&a, &b, d), None)
        }
        Raw::Geometry => (
            geometry_scores(
                need(db.rooms.geometry.as_ref(), "room geometry embeddings")?.clone(),
                q.embed_geometry(enc, &(0..q.len()).collect::<Vec<_>>())?,
            ),
            None,
        ),
        Raw::NetvladMean | Raw::GcnMean => {
            let (ra, rb) = if raw == Raw::NetvladMean {
                (&db.rooms.objects, &q.objects)
            } else {
                (
                    need(db.rooms.gcn.as_ref(), "GCN room objects")?,
                    need(q.gcn.as_ref(), "GCN query objects")?,
                )
            };
            let (a, d) = rows(ra);
            let (b, _) = rows(rb);
            let means = one_minus_distance(
                &mean_rows(&a, &db.rooms.offsets, d),
                &mean_rows(&b, &q.offsets, d),
                d,
            );
            (means, None)
        }
    })
}

/// A batch of queries and the rooms each is scored against.
pub(crate) struct Batch<'a> {
    /// The room lists.
    pub(crate) databases: Vec<&'a SceneDatabase>,
    pub(crate) queries: &'a PlaceSet,
    /// Per query, the databases it is scored against: its rooms are theirs, in this order.
    pub(crate) against: Vec<Vec<usize>>,
    pub(crate) batching: Batching,
    /// Keep the per-object maxima of the object-level scores (`Scored::maxima`): a
    /// confidence will read them.
    pub(crate) maxima: bool,
}

impl<'a> Batch<'a> {
    /// Every query against the rooms of `db`.
    pub(crate) fn one_list(
        db: &'a SceneDatabase,
        queries: &'a PlaceSet,
        batching: Batching,
        maxima: bool,
    ) -> Self {
        Batch {
            databases: vec![db],
            queries,
            against: vec![vec![0]; queries.len()],
            batching,
            maxima,
        }
    }

    /// Whether scores of kind `raw` of a query are the same in a batch of any size: the host
    /// kernel's indexes, and the means and whole-image vectors (products on the host).
    fn any_batch(&self, raw: Raw) -> bool {
        self.databases.iter().all(|db| {
            let index = match raw {
                Raw::Appearance => Some(&db.index),
                Raw::GcnObjects => db.gcn_index.as_ref(),
                _ => None,
            };
            index.is_none_or(|i| i.scores_any_batch())
        })
    }

    /// The runs of queries that share one product of kind `raw`.
    fn runs(&self, raw: Raw) -> Vec<std::ops::Range<usize>> {
        let (n, off) = (self.queries.len(), &self.queries.offsets);
        let whole = self.batching == Batching::Together || self.any_batch(raw);
        let mut runs = Vec::new();
        let mut a = 0;
        while a < n {
            let mut b = a + 1;
            while b < n && (whole || off[b + 1] - off[a] <= DEVICE_RUN_OBJECTS) {
                b += 1;
            }
            runs.push(a..b);
            a = b;
        }
        runs
    }

    /// Per query, its column of raw scores of kind `raw` and, for the object-level kinds when
    /// [`Batch::maxima`] asks, its `[rooms, objects]` maxima (room-major; else empty).
    fn raw_columns(&self, raw: Raw, enc: &Encoders) -> Result<Kept> {
        let n = self.queries.len();
        if raw == Raw::Geometry {
            // Embedded as the ensemble embeds a query (alone, or the batch together).
            let sums = self.geometry_columns(&(0..n).collect::<Vec<_>>(), enc)?;
            return Ok((Arc::new(sums), Arc::new(vec![Vec::new(); n])));
        }
        let mut parts: Vec<BTreeMap<usize, Vec<f32>>> = vec![BTreeMap::new(); n];
        let mut maxima: Vec<BTreeMap<usize, Vec<f32>>> = vec![BTreeMap::new(); n];
        let off = &self.queries.offsets;
        for run in self.runs(raw) {
            let sub = if run.start == 0 && run.end == n {
                self.queries.clone()
            } else {
                self.queries.range(run.clone())
            };
            let mut dbs: Vec<usize> = run
                .clone()
                .flat_map(|j| self.against[j].iter().copied())
                .collect();
            dbs.sort_unstable();
            dbs.dedup();
            for d in dbs {
                let (scores, m) = raw_scores(raw, self.databases[d], &sub, enc, self.maxima)?;
                let all = off[run.end] - off[run.start];
                for j in run.clone().filter(|j| self.against[*j].contains(&d)) {
                    parts[j].insert(d, scores.column(j - run.start));
                    if let Some(m) = &m {
                        let (a, b) = (off[j] - off[run.start], off[j + 1] - off[run.start]);
                        let rows = (0..scores.rooms).flat_map(|r| &m[r * all + a..r * all + b]);
                        maxima[j].insert(d, rows.copied().collect());
                    }
                }
            }
        }
        let sums = self.concatenated(parts);
        Ok((Arc::new(sums), Arc::new(self.concatenated(maxima))))
    }

    /// Each query's columns joined in the order of its databases.
    fn concatenated(&self, mut parts: Vec<BTreeMap<usize, Vec<f32>>>) -> Vec<Vec<f32>> {
        self.against
            .iter()
            .zip(&mut parts)
            .map(|(dbs, p)| {
                dbs.iter()
                    .flat_map(|d| p.remove(d).unwrap_or_default())
                    .collect()
            })
            .collect()
    }

    /// Geometry columns `G[:, q]` of the queries `which`, against their rooms.
    fn geometry_columns(&self, which: &[usize], enc: &Encoders) -> Result<Vec<Vec<f32>>> {
        let mut parts: Vec<BTreeMap<usize, Vec<f32>>> = vec![BTreeMap::new(); self.queries.len()];
        let groups: Vec<Vec<usize>> = match self.batching {
            Batching::Alone => which.iter().map(|&i| vec![i]).collect(),
            Batching::Together if which.is_empty() => Vec::new(),
            Batching::Together => vec![which.to_vec()],
        };
        for group in groups {
            let embedding = self.queries.embed_geometry(enc, &group)?;
            let mut dbs: Vec<usize> = group
                .iter()
                .flat_map(|&j| self.against[j].iter().copied())
                .collect();
            dbs.sort_unstable();
            dbs.dedup();
            for d in dbs {
                let rooms = need(
                    self.databases[d].rooms.geometry.as_ref(),
                    "room geometry embeddings",
                )?;
                let g = geometry_scores(rooms.clone(), embedding.clone());
                for (k, &j) in group.iter().enumerate() {
                    if self.against[j].contains(&d) {
                        parts[j].insert(d, g.column(k));
                    }
                }
            }
        }
        let mut cols = self.concatenated(parts);
        Ok(which
            .iter()
            .map(|&i| std::mem::take(&mut cols[i]))
            .collect())
    }
}

/// A batch scored by one method.
#[derive(Debug, Clone)]
pub(crate) struct Scored {
    pub(crate) method: Method,
    /// Per query, its raw score for each of its rooms (for `airloc`: the appearance sums);
    /// shared with the other methods of the same raw score, not copied.
    pub(crate) raw: Arc<Vec<Vec<f32>>>,
    /// Per query of an object-level method, the `[rooms, objects]` maxima its raw scores sum
    /// (room-major) where [`Batch::maxima`] asked; empty for the others. What a confidence
    /// reads per object.
    pub(crate) maxima: Arc<Vec<Vec<f32>>>,
    /// Per query, its geometry column where its appearance gap asked for one.
    pub(crate) geometry: Vec<Option<Vec<f32>>>,
    /// The raw scores' time, when they were computed for this method (not reused).
    pub(crate) raw_time: Option<Duration>,
    pub(crate) geometry_time: Duration,
}

impl Scored {
    /// What query `i`'s confidence reads: its raw scores and per-object maxima.
    pub(crate) fn columns(&self, i: usize) -> Columns<'_> {
        Columns {
            raw: &self.raw[i],
            maxima: self.maxima.get(i).map_or(&[], Vec::as_slice),
        }
    }

    /// Query `i`'s answer under `ensemble` (which only `airloc` reads), with the scores
    /// precision/recall is measured on.
    pub fn decide(&self, i: usize, ensemble: Ensemble) -> Decision {
        let raw = &self.raw[i];
        let f = self.method.facts();
        if f.geometry {
            return ensemble.decide(raw, self.geometry[i].as_deref());
        }
        Decision {
            room: argmax(raw),
            used_geometry: false,
            scores: if f.normalises {
                colnorm(raw)
            } else {
                raw.clone()
            },
        }
    }

    /// Query `i`'s rooms, best first, for decision `d`: by the ensemble's scores where geometry
    /// was used, else by the raw scores; ties to the earlier room.
    pub(crate) fn ranking(&self, i: usize, d: &Decision) -> Vec<usize> {
        let key: &[f32] = if d.used_geometry {
            &d.scores
        } else {
            &self.raw[i]
        };
        let mut order: Vec<usize> = (0..key.len()).collect();
        order.sort_by(|&a, &b| key[b].total_cmp(&key[a]).then(a.cmp(&b)));
        order
    }

    /// The appearance gap `top1 - top2` of query `i`, for the methods that report it.
    pub(crate) fn gap(&self, i: usize) -> Option<f32> {
        self.method.reports_gap().then(|| gap(&self.raw[i]))
    }
}

/// Scores a batch by one method after another, computing each kind of raw score once.
pub(crate) struct Scorer<'a> {
    enc: &'a Encoders,
    batch: Batch<'a>,
    raw: BTreeMap<Raw, Kept>,
}

/// A kind of raw score computed once: per query, its sums and its per-object maxima.
type Kept = (Arc<Vec<Vec<f32>>>, Arc<Vec<Vec<f32>>>);

impl<'a> Scorer<'a> {
    pub fn new(enc: &'a Encoders, batch: Batch<'a>) -> Self {
        Scorer {
            enc,
            batch,
            raw: BTreeMap::new(),
        }
    }

    /// `method`'s scores; for a method that asks geometry, the geometry columns of the queries
    /// whose appearance gap is at most `within[i]` (the widest T_diff query `i` is decided at).
    pub(crate) fn score(&mut self, method: Method, within: &[f32]) -> Result<Scored> {
        let f = method.facts();
        let start = Instant::now();
        let raw_time = if self.raw.contains_key(&f.raw) {
            None
        } else {
            let kept = self.batch.raw_columns(f.raw, self.enc)?;
            self.raw.insert(f.raw, kept);
            Some(start.elapsed())
        };
        let (raw, maxima) = self.raw.get(&f.raw).cloned().unwrap_or_default();
        let start = Instant::now();
        let mut geometry = vec![None; raw.len()];
        if f.geometry {
            let which: Vec<usize> = (0..raw.len())
                .filter(|&i| within.get(i).is_some_and(|&t| gap(&raw[i]) <= t))
                .collect();
            for (i, col) in which
                .iter()
                .zip(self.batch.geometry_columns(&which, self.enc)?)
            {
                geometry[*i] = Some(col);
            }
        }
        Ok(Scored {
            method,
            raw,
            maxima,
            geometry,
            raw_time,
            geometry_time: start.elapsed(),
        })
    }
}
