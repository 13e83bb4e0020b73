//! Answering one query (an image or a pair) from a saved database.

use airloc_data::assemble::{self, MIN_OBJECTS_EXCLUSIVE, Place};
use airloc_data::reloc::ImageObjects;
use serde::Serialize;

use crate::database::RoomDatabase;
use crate::encoders::Encoders;
use crate::matching::geometry_scores;
use crate::matching::{Ensemble, HOST_KERNEL_MAX_OBJECTS, gap};
use crate::methods::{Method, raw_scores};
use crate::places::{PlaceSet, Wants};
use crate::{InferError, Result};

/// One room in the ranking.
#[derive(Debug, Clone, Serialize)]
pub struct RankedRoom {
    pub scene: String,
    pub room: String,
    /// The score precision/recall is measured on (see [`Ensemble::decide`]).
    pub score: f32,
    /// The method's raw score (for airloc: the appearance sum).
    pub raw: f32,
}

/// The answer to one query.
#[derive(Debug, Clone, Serialize)]
pub struct Located {
    pub method: String,
    /// Rooms, best first.
    pub ranked: Vec<RankedRoom>,
    pub used_geometry: bool,
    /// Appearance gap top1 - top2 (airloc and appearance).
    pub gap: Option<f32>,
    /// Objects of the query that counted (more than 3 keypoints).
    pub objects: usize,
}

/// One query of a batch: one image or a pair, scored with `method` against the rooms of
/// `scene` (every room of the database when `None`).
#[derive(Debug, Clone)]
pub struct Query {
    pub images: Vec<ImageObjects>,
    pub method: Method,
    pub ensemble: Ensemble,
    pub scene: Option<String>,
}

/// Rank the rooms of `db` (of `scene` only, when given) for a query made of `images`.
pub fn locate(
    db: &RoomDatabase,
    enc: &Encoders,
    images: &[ImageObjects],
    method: Method,
    ensemble: Ensemble,
    scene: Option<&str>,
) -> Result<Located> {
    let query = Query {
        images: images.to_vec(),
        method,
        ensemble,
        scene: scene.map(str::to_string),
    };
    locate_batch(db, enc, std::slice::from_ref(&query))
        .pop()
        .unwrap_or_else(|| Err(InferError::Input("no answer".into())))
}

/// A query checked against the database: its place and the scenes it is scored against.
struct Checked {
    place: Place,
    scenes: Vec<usize>,
}

fn check(db: &RoomDatabase, q: &Query) -> Result<Checked> {
    let images = &q.images;
    if images.is_empty() || images.len() > 2 {
        return Err(InferError::Input(format!(
            "a query is one image or a pair, found {} images",
            images.len()
        )));
    }
    let refs: Vec<&ImageObjects> = images.iter().collect();
    let place = assemble::assemble_place("query", &refs, (0..images.len()).collect());
    if place.objects.len() <= MIN_OBJECTS_EXCLUSIVE {
        return Err(InferError::Input(format!(
            "the query has {} objects with more than 3 keypoints; AirLoc needs {} or more",
            place.objects.len(),
            MIN_OBJECTS_EXCLUSIVE + 1
        )));
    }
    let scenes: Vec<usize> = (0..db.scenes.len())
        .filter(|&s| q.scene.as_deref().is_none_or(|n| db.scenes[s].scene == n))
        .collect();
    if scenes.is_empty() {
        let known: Vec<&str> = db.scenes.iter().map(|s| s.scene.as_str()).collect();
        return Err(InferError::Input(format!(
            "scene `{}` is not in the database (it holds {})",
            q.scene.as_deref().unwrap_or(""),
            known.join(", ")
        )));
    }
    let method = q.method;
    let have = db.wants;
    let wants = query_wants(method);
    if (wants.image_vlad && !have.image_vlad)
        || (wants.gcn && !have.gcn)
        || (method == Method::Airloc && !have.geometry)
    {
        return Err(InferError::Input(format!(
            "the database was built without what `{}` needs: rebuild it with --methods {}",
            method.name(),
            method.name()
        )));
    }
    Ok(Checked { place, scenes })
}

/// What a query of `method` computes besides its NetVLAD objects.
fn query_wants(method: Method) -> Wants {
    Wants {
        image_vlad: method == Method::Netvlad,
        gcn: matches!(method, Method::Gcn | Method::GcnMean),
        geometry: false,
    }
}

/// Answer `queries` together: the NetVLAD of all their objects in one batch, then appearance
/// scores for groups of queries with one pass over each building's rooms. A query's answer is
/// the one [`locate`] gives it alone, but for the NetVLAD padding of the batch (rounding).
pub fn locate_batch(db: &RoomDatabase, enc: &Encoders, queries: &[Query]) -> Vec<Result<Located>> {
    let mut out: Vec<Option<Result<Located>>> = queries.iter().map(|_| None).collect();
    let mut checked: Vec<Option<Checked>> = Vec::with_capacity(queries.len());
    for (i, q) in queries.iter().enumerate() {
        match check(db, q) {
            Ok(c) => checked.push(Some(c)),
            Err(e) => {
                out[i] = Some(Err(e));
                checked.push(None);
            }
        }
    }
    for method in Method::ALL {
        let group: Vec<usize> = (0..queries.len())
            .filter(|&i| checked[i].is_some() && queries[i].method == method)
            .collect();
        if group.is_empty() {
            continue;
        }
        let answers = locate_group(db, enc, queries, &checked, &group, method);
        match answers {
            Ok(answers) => {
                for (i, a) in group.iter().zip(answers) {
                    out[*i] = Some(a);
                }
            }
            Err(e) => {
                let msg = e.to_string();
                for i in group {
                    out[i] = Some(Err(InferError::Input(msg.clone())));
                }
            }
        }
    }
    out.into_iter()
        .map(|a| a.unwrap_or_else(|| Err(InferError::Input("no answer".into()))))
        .collect()
}

/// The queries `group` (all of `method`) encoded as one set and answered.
fn locate_group(
    db: &RoomDatabase,
    enc: &Encoders,
    queries: &[Query],
    checked: &[Option<Checked>],
    group: &[usize],
    method: Method,
) -> Result<Vec<Result<Located>>> {
    let chosen: Vec<&Checked> = group.iter().filter_map(|&i| checked[i].as_ref()).collect();
    let places: Vec<Place> = chosen.iter().map(|c| c.place.clone()).collect();
    let wants = query_wants(method);
    let images: Vec<Vec<&ImageObjects>> = if wants.image_vlad {
        group
            .iter()
            .map(|&i| queries[i].images.iter().collect())
            .collect()
    } else {
        Vec::new()
    };
    let q = PlaceSet::encode(enc, &places, &images, wants)?;
    // Raw scores per query and scene. Queries go through the appearance product in runs of at
    // most HOST_KERNEL_MAX_OBJECTS objects: on CPU devices the host kernel, whose every score is
    // the one a query alone gets.
    let n = group.len();
    let mut raw: Vec<Vec<Option<Vec<f32>>>> = vec![vec![None; db.scenes.len()]; n];
    let mut a = 0;
    while a < n {
        let mut b = a + 1;
        while b < n && q.offsets[b + 1] - q.offsets[a] <= HOST_KERNEL_MAX_OBJECTS {
            b += 1;
        }
        let sub = if a == 0 && b == n {
            q.clone()
        } else {
            q.range(a..b)
        };
        let mut scenes: Vec<usize> = (a..b)
            .flat_map(|j| chosen[j].scenes.iter().copied())
            .collect();
        scenes.sort_unstable();
        scenes.dedup();
        for s in scenes {
            let scores = raw_scores(method, &db.scenes[s], &sub, enc)?;
            for j in a..b {
                if chosen[j].scenes.contains(&s) {
                    raw[j][s] = Some(scores.column(j - a));
                }
            }
        }
        a = b;
    }
    let mut answers = Vec::with_capacity(n);
    for (j, c) in chosen.iter().enumerate() {
        let ensemble = queries[group[j]].ensemble;
        let mut r = Vec::new();
        let mut names = Vec::new();
        for &s in &c.scenes {
            r.extend(raw[j][s].take().unwrap_or_default());
            let sc = &db.scenes[s];
            names.extend(sc.rooms.keys.iter().map(|k| (sc.scene.clone(), k.clone())));
        }
        answers.push(rank(db, enc, &q, j, c, method, ensemble, r, names));
    }
    Ok(answers)
}

/// Query `j` of `q` ranked from its raw scores, geometry asked where appearance is ambiguous.
#[allow(clippy::too_many_arguments)]
fn rank(
    db: &RoomDatabase,
    enc: &Encoders,
    q: &PlaceSet,
    j: usize,
    c: &Checked,
    method: Method,
    ensemble: Ensemble,
    raw: Vec<f32>,
    names: Vec<(String, String)>,
) -> Result<Located> {
    let (scores, used_geometry) = match method {
        // The query's geometry embedding is computed only when its appearance gap is small.
        Method::Airloc if ensemble.ambiguous(&raw) => {
            let embedding = q.embed_geometry(enc, &[j])?;
            let mut geo = Vec::with_capacity(raw.len());
            for &s in &c.scenes {
                let rooms = db.scenes[s].rooms.geometry.clone().ok_or_else(|| {
                    InferError::Input("the database has no room geometry embeddings".into())
                })?;
                geo.extend(geometry_scores(rooms, embedding.clone()).column(0));
            }
            let d = ensemble.decide(&raw, Some(&geo));
            (d.scores, d.used_geometry)
        }
        m => (m.pr_scores(&raw), false),
    };
    let mut order: Vec<usize> = (0..raw.len()).collect();
    let key: &[f32] = if method == Method::Airloc && used_geometry {
        &scores
    } else {
        &raw
    };
    order.sort_by(|&a, &b| key[b].total_cmp(&key[a]).then(a.cmp(&b)));
    Ok(Located {
        method: method.name().to_string(),
        ranked: order
            .into_iter()
            .map(|i| RankedRoom {
                scene: names[i].0.clone(),
                room: names[i].1.clone(),
                score: scores[i],
                raw: raw[i],
            })
            .collect(),
        used_geometry,
        gap: matches!(method, Method::Airloc | Method::Appearance).then(|| gap(&raw)),
        objects: c.place.objects.len(),
    })
}
