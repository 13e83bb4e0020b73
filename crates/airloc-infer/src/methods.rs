//! The relocalization methods of the paper's Tables I and II, as raw room scores per query.

use std::time::{Duration, Instant};

use airloc_model::nn::to_vec;
use burn::tensor::Tensor;
use serde::Serialize;

use crate::database::SceneDatabase;
use crate::encoders::Encoders;
use crate::matching::{
    Ensemble, Scores, appearance_scores, colnorm, geometry_scores, mean_rows, one_minus_distance,
};
use crate::places::{PlaceSet, Wants};
use crate::{InferError, Result};

/// A relocalization method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Method {
    /// Appearance with geometry where the appearance gap is small (the paper's AirLoc).
    Airloc,
    /// Appearance alone ("AirLoc w/o geometry").
    Appearance,
    /// One NetVLAD vector per image over all its keypoints.
    Netvlad,
    /// The mean of the NetVLAD object vectors (Baseline 1).
    NetvladMean,
    /// Object-level matching with the GCN encoder.
    Gcn,
    /// The mean of the GCN object vectors (Baseline 2).
    GcnMean,
}

impl Method {
    pub const ALL: [Method; 6] = [
        Method::Airloc,
        Method::Appearance,
        Method::Netvlad,
        Method::NetvladMean,
        Method::Gcn,
        Method::GcnMean,
    ];

    /// The methods that weights allow, in table order: NetVLAD's always, `airloc` with geometry
    /// weights, the GCN's with GCN weights.
    pub fn available(geometry: bool, gcn: bool) -> Vec<Method> {
        Method::ALL
            .into_iter()
            .filter(|m| match m {
                Method::Airloc => geometry,
                Method::Gcn | Method::GcnMean => gcn,
                _ => true,
            })
            .collect()
    }

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Method::Airloc => "airloc",
            Method::Appearance => "appearance",
            Method::Netvlad => "netvlad",
            Method::NetvladMean => "netvlad-mean",
            Method::Gcn => "gcn",
            Method::GcnMean => "gcn-mean",
        }
    }

    pub fn parse(s: &str) -> Result<Method> {
        let s = s.trim().replace('_', "-");
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                InferError::Input(format!(
                    "unknown method `{s}`: expected one of {}",
                    Method::ALL.map(Method::name).join(", ")
                ))
            })
    }

    /// What the database needs for this method.
    pub fn wants(self) -> Wants {
        Wants {
            geometry: self == Method::Airloc,
            image_vlad: self == Method::Netvlad,
            gcn: matches!(self, Method::Gcn | Method::GcnMean),
        }
    }

    /// Does a score column of this method get normalised over rooms for precision/recall?
    /// (Object matching sums grow with the objects; `1 - distance` is already bounded.)
    pub fn normalises(self) -> bool {
        matches!(self, Method::Airloc | Method::Appearance | Method::Gcn)
    }

    /// The scores precision/recall is measured on, from a raw column (not for `airloc`, whose
    /// scores depend on the ensemble: see [`Ensemble::decide`]).
    pub fn pr_scores(self, raw: &[f32]) -> Vec<f32> {
        if self.normalises() {
            colnorm(raw)
        } else {
            raw.to_vec()
        }
    }
}

/// The union of what `methods` need.
pub fn wants_of(methods: &[Method]) -> Wants {
    methods.iter().fold(Wants::default(), |a, m| {
        let w = m.wants();
        Wants {
            geometry: a.geometry || w.geometry,
            image_vlad: a.image_vlad || w.image_vlad,
            gcn: a.gcn || w.gcn,
        }
    })
}

fn need<'a, T>(x: Option<&'a T>, what: &str) -> Result<&'a T> {
    x.ok_or_else(|| InferError::Input(format!("{what} were not computed for this database or query (build the database with the method's weights)")))
}

fn rows(t: &Tensor<2>) -> (Vec<f32>, usize) {
    let [_, d] = t.dims();
    (to_vec(t.clone()), d)
}

/// Raw `rooms x queries` scores of `method` (for `airloc`: the appearance scores).
pub fn raw_scores(
    method: Method,
    db: &SceneDatabase,
    q: &PlaceSet,
    enc: &Encoders,
) -> Result<Scores> {
    let dev = &enc.device;
    Ok(match method {
        Method::Airloc | Method::Appearance => {
            appearance_scores(&db.index, q.objects.clone(), &q.offsets, dev)
        }
        Method::Gcn => appearance_scores(
            need(db.gcn_index.as_ref(), "GCN room objects")?,
            need(q.gcn.as_ref(), "GCN query objects")?.clone(),
            &q.offsets,
            dev,
        ),
        Method::Netvlad => {
            let (a, d) = rows(need(db.rooms.image_vlad.as_ref(), "whole-image vectors")?);
            let (b, _) = rows(need(q.image_vlad.as_ref(), "whole-image query vectors")?);
            one_minus_distance(&a, &b, d)
        }
        Method::NetvladMean | Method::GcnMean => {
            let (ra, rb) = if method == Method::NetvladMean {
                (&db.rooms.objects, &q.objects)
            } else {
                (
                    need(db.rooms.gcn.as_ref(), "GCN room objects")?,
                    need(q.gcn.as_ref(), "GCN query objects")?,
                )
            };
            let (a, d) = rows(ra);
            let (b, _) = rows(rb);
            one_minus_distance(
                &mean_rows(&a, &db.rooms.offsets, d),
                &mean_rows(&b, &q.offsets, d),
                d,
            )
        }
    })
}

/// Geometry columns `G[:, q]` for the queries whose appearance gap is at most `t_max`
/// (`None` for the others), and the time it took: only those queries are embedded.
pub fn geometry_columns(
    db: &SceneDatabase,
    q: &PlaceSet,
    enc: &Encoders,
    appearance: &Scores,
    t_max: f32,
) -> Result<(Vec<Option<Vec<f32>>>, Duration)> {
    let start = Instant::now();
    let probe = Ensemble {
        t_diff: t_max,
        w: 0.0,
    };
    let which: Vec<usize> = (0..appearance.queries)
        .filter(|&i| probe.ambiguous(&appearance.column(i)))
        .collect();
    let mut cols = vec![None; appearance.queries];
    if !which.is_empty() {
        let rooms = need(db.rooms.geometry.as_ref(), "room geometry embeddings")?;
        let g = geometry_scores(rooms.clone(), q.embed_geometry(enc, &which)?);
        for (k, &i) in which.iter().enumerate() {
            cols[i] = Some(g.column(k));
        }
    }
    Ok((cols, start.elapsed()))
}
