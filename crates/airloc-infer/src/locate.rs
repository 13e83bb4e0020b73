//! Answering queries (an image or a pair each) from a saved database, through the one scoring
//! path ([`crate::score`]).

use airloc_data::assemble::{self, MIN_OBJECTS_EXCLUSIVE, Place};
use airloc_data::reloc::ImageObjects;
use serde::Serialize;

use crate::confidence::{Judgement, Verdict, evidence};
use crate::database::RoomDatabase;
use crate::encoders::Encoders;
use crate::matching::Ensemble;
use crate::methods::Method;
use crate::places::PlaceSet;
use crate::score::{Batch, Batching, Scorer};
use crate::{InferError, Result};

/// One room in the ranking.
#[derive(Debug, Clone, Serialize)]
pub struct RankedRoom {
    /// The room's building (the release's scene); `building` in the JSON, as in the API.
    #[serde(rename = "building")]
    pub scene: String,
    /// The room's key, `<dataset>_<building>_<room>`, as the release names it.
    pub room: String,
    /// The room's name within its building (`livingroom`).
    pub name: String,
    /// The score precision/recall is measured on (see [`Ensemble::decide`]).
    pub score: f32,
    /// The method's raw score (for airloc: the appearance sum).
    pub raw: f32,
    /// The geometry score `r_r · r_q` (paper eq. 8), where geometry decided the answer.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) geometry: Option<f32>,
}

/// A query object and the object of the answered room it matched best by appearance (the
/// NetVLAD cosine of eq. 2, whichever method ranked the rooms).
#[derive(Debug, Clone, Serialize)]
pub struct Match {
    /// The query object's instance id.
    pub object: String,
    /// The room object's instance id (empty for a database file that predates them) and the
    /// database images the room was made from.
    pub room_object: String,
    pub(crate) room_images: Vec<String>,
    /// Their cosine similarity (the object's term of eq. 3).
    pub cosine: f32,
}

/// The answer to one query.
#[derive(Debug, Clone, Serialize)]
pub struct Located {
    /// The method that answered.
    pub method: String,
    /// `room`: the first of `ranked` stands; `unknown`: its confidence is below the threshold of
    /// the calibrated precision, as for a room the database does not hold.
    pub verdict: Verdict,
    /// The probability that the first of `ranked` is right; `null` without a calibration
    /// covering the method, or for a list of one room.
    pub confidence: Option<f64>,
    /// Whether a calibration (`airloc calibrate`) judged this answer.
    pub calibrated: bool,
    /// Rooms, best first.
    pub ranked: Vec<RankedRoom>,
    /// Whether the geometry module decided the answer.
    pub used_geometry: bool,
    /// Appearance gap top1 - top2 (airloc and appearance).
    pub gap: Option<f32>,
    /// Objects of the query that counted (more than 3 keypoints).
    pub objects: usize,
    /// When asked: per query object its best match in the first room of `ranked`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matches: Option<Vec<Match>>,
}

/// One query of a batch: one image or a pair, scored with `method` against the rooms of
/// `scene` (every room of the database when `None`).
#[derive(Debug, Clone)]
pub struct Query {
    /// The query's image, or its two.
    pub images: Vec<ImageObjects>,
    /// The method to score with.
    pub method: Method,
    /// `airloc`'s `T_diff` and `w`.
    pub ensemble: Ensemble,
    /// The building to answer in (`None`: every room).
    pub scene: Option<String>,
    /// Answer with [`Located::matches`].
    pub matches: bool,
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
        matches: false,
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
            "building `{}` is not in the database (it holds {})",
            q.scene.as_deref().unwrap_or(""),
            known.join(", ")
        )));
    }
    let (wants, have) = (q.method.wants(), db.wants);
    if (wants.image_vlad && !have.image_vlad)
        || (wants.gcn && !have.gcn)
        || (wants.geometry && !have.geometry)
    {
        let mut give = Vec::new();
        if wants.geometry && !have.geometry {
            give.push("--geometry");
        }
        if wants.gcn && !have.gcn {
            give.push("--gcn");
        }
        let with = if give.is_empty() {
            "its image vectors (a database built by this version)".to_string()
        } else {
            give.join(" and ")
        };
        return Err(InferError::Input(format!(
            "the database was built without what `{}` needs: rebuild it with `airloc db build` given {with}",
            q.method.name(),
        )));
    }
    Ok(Checked { place, scenes })
}

/// Answer `queries` together: per method, the NetVLAD of all their objects in one batch, then
/// the scoring path with `Batching::Alone`, so a query's answer is the one [`locate`] gives it
/// alone, but for the NetVLAD padding of the batch (rounding).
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
        let group: Vec<(usize, &Checked)> = (0..queries.len())
            .filter(|&i| queries[i].method == method)
            .filter_map(|i| Some((i, checked[i].as_ref()?)))
            .collect();
        if group.is_empty() {
            continue;
        }
        match locate_group(db, enc, queries, &group, method) {
            Ok(answers) => {
                for ((i, _), a) in group.iter().zip(answers) {
                    out[*i] = Some(Ok(a));
                }
            }
            Err(e) => {
                let msg = e.to_string();
                for (i, _) in group {
                    out[i] = Some(Err(InferError::Input(msg.clone())));
                }
            }
        }
    }
    out.into_iter()
        .map(|a| a.unwrap_or_else(|| Err(InferError::Input("no answer".into()))))
        .collect()
}

/// The queries `group` (all of `method`) encoded as one set, scored and ranked.
fn locate_group(
    db: &RoomDatabase,
    enc: &Encoders,
    queries: &[Query],
    group: &[(usize, &Checked)],
    method: Method,
) -> Result<Vec<Located>> {
    let places: Vec<Place> = group.iter().map(|(_, c)| c.place.clone()).collect();
    let wants = method.query_wants();
    let images: Vec<Vec<&ImageObjects>> = if wants.image_vlad {
        group
            .iter()
            .map(|&(i, _)| queries[i].images.iter().collect())
            .collect()
    } else {
        Vec::new()
    };
    let q = PlaceSet::encode(enc, &places, &images, wants)?;
    let batch = Batch {
        databases: db.scenes.iter().collect(),
        queries: &q,
        against: group.iter().map(|(_, c)| c.scenes.clone()).collect(),
        batching: Batching::Alone,
        maxima: db.calibration.is_some(),
    };
    let ensembles: Vec<Ensemble> = group.iter().map(|&(i, _)| queries[i].ensemble).collect();
    let within: Vec<f32> = ensembles.iter().map(|e| e.t_diff).collect();
    let scored = Scorer::new(enc, batch).score(method, &within)?;
    group
        .iter()
        .enumerate()
        .map(|(j, &(i, c))| {
            // Each room of the query's list: its building and its place in that building.
            let rooms: Vec<(usize, usize)> = c
                .scenes
                .iter()
                .flat_map(|&s| (0..db.scenes[s].rooms.len()).map(move |p| (s, p)))
                .collect();
            let d = scored.decide(j, ensembles[j]);
            let Some(&answered) = rooms.get(d.room) else {
                return Err(InferError::Input(
                    "the buildings asked hold no room to answer with".into(),
                ));
            };
            let objects = c.place.objects.len();
            let ev = evidence(
                method,
                scored.columns(j),
                d.room,
                objects,
                db.k,
                d.used_geometry,
            );
            let judgement = db
                .calibration
                .as_ref()
                .map_or(Judgement::UNCALIBRATED, |cal| {
                    cal.judge(method, &ev, db.k, rooms.len())
                });
            let geometry = scored.geometry[j].as_ref().filter(|_| d.used_geometry);
            let matches = match queries[i].matches {
                true => Some(matches_of(db, &q, j, &c.place, answered)?),
                false => None,
            };
            Ok(Located {
                method: method.name().to_string(),
                verdict: judgement.verdict,
                confidence: judgement.confidence,
                calibrated: judgement.confidence.is_some(),
                ranked: scored
                    .ranking(j, &d)
                    .into_iter()
                    .map(|r| {
                        let (s, p) = rooms[r];
                        let (b, key) = (&db.scenes[s], &db.scenes[s].rooms.keys[p]);
                        RankedRoom {
                            scene: b.scene.clone(),
                            room: key.clone(),
                            name: b.room_name(key).to_string(),
                            score: d.scores[r],
                            raw: scored.raw[j][r],
                            geometry: geometry.map(|g| g[r]),
                        }
                    })
                    .collect(),
                used_geometry: d.used_geometry,
                gap: scored.gap(j),
                objects,
                matches,
            })
        })
        .collect()
}

/// Per object of query `j` of `q` (its place `place`), the object of room `(s, p)` with the
/// largest cosine.
fn matches_of(
    db: &RoomDatabase,
    q: &PlaceSet,
    j: usize,
    place: &Place,
    (s, p): (usize, usize),
) -> Result<Vec<Match>> {
    let room = &db.scenes[s].rooms;
    let unit = |set: &PlaceSet, a: usize, b: usize| -> (Vec<f32>, usize) {
        let t = set.objects.clone().narrow(0, a, b - a);
        let [_, d] = t.dims();
        let mut rows = airloc_model::nn::to_vec(t);
        airloc_model::host::unit_rows(&mut rows, d);
        (rows, d)
    };
    let (a, d) = unit(q, q.offsets[j], q.offsets[j + 1]);
    let (b, _) = unit(room, room.offsets[p], room.offsets[p + 1]);
    if place.objects.len() * d != a.len() || b.is_empty() {
        return Err(InferError::Input(format!(
            "room {}: no objects to match the query's with",
            room.keys[p]
        )));
    }
    Ok(place
        .objects
        .iter()
        .zip(a.chunks_exact(d))
        .map(|(o, x)| {
            let (best, cosine) = b
                .chunks_exact(d)
                .map(|y| x.iter().zip(y).map(|(u, v)| u * v).sum::<f32>())
                .enumerate()
                .fold(
                    (0, f32::NEG_INFINITY),
                    |m, (z, c)| if c > m.1 { (z, c) } else { m },
                );
            Match {
                object: o.id.clone(),
                room_object: room
                    .object_ids
                    .get(room.offsets[p] + best)
                    .cloned()
                    .unwrap_or_default(),
                room_images: room.images[p].clone(),
                cosine,
            }
        })
        .collect())
}
