//! Answering one query (an image or a pair) from a saved database.

use airloc_data::assemble::{self, MIN_OBJECTS_EXCLUSIVE};
use airloc_data::reloc::ImageObjects;
use serde::Serialize;

use crate::database::RoomDatabase;
use crate::encoders::Encoders;
use crate::matching::geometry_scores;
use crate::matching::{Ensemble, gap};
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

/// Rank the rooms of `db` (of `scene` only, when given) for a query made of `images`.
pub fn locate(
    db: &RoomDatabase,
    enc: &Encoders,
    images: &[ImageObjects],
    method: Method,
    ensemble: Ensemble,
    scene: Option<&str>,
) -> Result<Located> {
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
    let scenes: Vec<_> = db
        .scenes
        .iter()
        .filter(|s| scene.is_none_or(|n| s.scene == n))
        .collect();
    if scenes.is_empty() {
        let known: Vec<&str> = db.scenes.iter().map(|s| s.scene.as_str()).collect();
        return Err(InferError::Input(format!(
            "scene `{}` is not in the database (it holds {})",
            scene.unwrap_or(""),
            known.join(", ")
        )));
    }
    let wants = Wants {
        image_vlad: method == Method::Netvlad,
        gcn: matches!(method, Method::Gcn | Method::GcnMean),
        geometry: false,
    };
    let have = db.wants;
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
    let q = PlaceSet::encode(enc, std::slice::from_ref(&place), &[refs.clone()], wants)?;
    // Raw scores over every candidate room, scene after scene.
    let mut raw = Vec::new();
    let mut names = Vec::new();
    for s in &scenes {
        raw.extend(raw_scores(method, s, &q, enc)?.column(0));
        names.extend(s.rooms.keys.iter().map(|k| (s.scene.clone(), k.clone())));
    }
    let (scores, used_geometry) = match method {
        // The query's geometry embedding is computed only when its appearance gap is small.
        Method::Airloc if ensemble.ambiguous(&raw) => {
            let embedding = q.embed_geometry(enc, &[0])?;
            let mut geo = Vec::with_capacity(raw.len());
            for s in &scenes {
                let rooms = s.rooms.geometry.clone().ok_or_else(|| {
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
        objects: place.objects.len(),
    })
}
