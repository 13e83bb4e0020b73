//! Training data. For the geometry module ([`TrainingSet`]): the database rooms of the training
//! scenes (first K images) and their query images, drawn in pairs each epoch as the release does
//! (an image and another of the same room at random, seeded); per-image object features are
//! computed once. For the object encoders ([`PairSet`]): every image of every room, drawn in
//! pairs of one room.

use airloc_data::GEOMETRIC_FEATURES;
use airloc_data::assemble::{self, MIN_OBJECTS_EXCLUSIVE};
use airloc_data::scene::SceneData;
use airloc_model::gcn::kept_keypoints;
use std::collections::BTreeSet;

use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};

use crate::{Result, TrainError};

/// A place's features: row-major `Z x 12`, and the index of its room.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Its room's index in the set.
    pub room: usize,
    /// Its objects' geometric features.
    pub features: Vec<f32>,
}

/// One query image's objects (more than 3 keypoints) with their features, by instance id.
#[derive(Debug, Clone)]
struct ImageFeatures {
    room: usize,
    objects: Vec<(String, [f32; GEOMETRIC_FEATURES])>,
    /// A database image beyond every room side's K, used as an extra training query.
    database: bool,
}

/// How a training epoch draws its queries and a step its rooms. The default is the release's:
/// every query image paired with another of its room, against every room at K database images.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sampling {
    /// The room side's K is drawn per room and step from `k..=k_max` (the set's K up to this).
    pub k_max: usize,
    /// Database images `k_max` and above are training queries too.
    pub database_queries: bool,
    /// The chance that a query is one image alone rather than a pair.
    pub single: f64,
    /// Rooms a step scores its queries against besides their own: drawn at random from the
    /// others (None: every training room).
    pub negatives: Option<usize>,
}

impl Sampling {
    /// The release's sampling at K = `k`.
    pub fn release(k: usize) -> Sampling {
        Sampling {
            k_max: k,
            database_queries: false,
            single: 0.0,
            negatives: None,
        }
    }
}

/// The rooms one step scores against: indices into the set's rooms and each one's features.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRooms {
    /// The rooms' indices in the set.
    pub rooms: Vec<usize>,
    /// Each room's features, row-major `Z x 12`.
    pub features: Vec<Vec<f32>>,
}

/// Rooms and query images of a set of scenes.
#[derive(Debug, Clone)]
pub struct TrainingSet {
    /// Room keys, in the order of `rooms`.
    pub keys: Vec<String>,
    /// Each room's `Z x 12` features from its first K images.
    pub rooms: Vec<Vec<f32>>,
    /// Each room's features from its first `K + 1`, ... `k_max` images (empty at the release's
    /// sampling).
    larger: Vec<Vec<Vec<f32>>>,
    /// Rooms left out (4 objects or fewer) and query images whose room is not kept.
    pub(crate) skipped_rooms: Vec<(String, usize)>,
    pub(crate) skipped_images: usize,
    images: Vec<ImageFeatures>,
    /// Query images of each room.
    by_room: Vec<Vec<usize>>,
}

impl TrainingSet {
    /// Build from `scenes` with K database images per room.
    pub fn new(scenes: &[SceneData], k: usize) -> Result<TrainingSet> {
        Self::with_sampling(scenes, k, &Sampling::release(k))
    }

    /// Build from `scenes` with K database images per room and what `sampling` needs: the
    /// rooms at every K up to `k_max`, and the database images above it as queries. A room
    /// with fewer than `k_max` database images is refused, naming it.
    pub fn with_sampling(
        scenes: &[SceneData],
        k: usize,
        sampling: &Sampling,
    ) -> Result<TrainingSet> {
        let k_max = sampling.k_max.max(k);
        let mut set = TrainingSet {
            keys: Vec::new(),
            rooms: Vec::new(),
            larger: Vec::new(),
            skipped_rooms: Vec::new(),
            skipped_images: 0,
            images: Vec::new(),
            by_room: Vec::new(),
        };
        for scene in scenes {
            let split = assemble::database_of(scene, k)?;
            set.skipped_rooms.extend(split.skipped);
            let larger: Vec<assemble::Split> = (k + 1..=k_max)
                .map(|kk| assemble::database_of(scene, kk))
                .collect::<std::result::Result<_, _>>()?;
            for p in split.places {
                // A room kept at K keeps its objects at every larger K.
                let at = |s: &assemble::Split| {
                    s.places
                        .iter()
                        .find(|q| q.room == p.room)
                        .map(|q| q.features())
                        .unwrap_or_else(|| p.features())
                };
                set.larger.push(larger.iter().map(at).collect());
                set.keys.push(p.room.clone());
                set.rooms.push(p.features());
                set.by_room.push(Vec::new());
            }
            if sampling.database_queries {
                for room in &scene.rooms {
                    let key = scene.room_key(&room.name);
                    let Some(r) = set.keys.iter().position(|k| *k == key) else {
                        continue;
                    };
                    for (id, image) in &room.images {
                        if (*id as usize) < k_max {
                            continue;
                        }
                        let place = assemble::assemble_place(&key, &[image], vec![*id as usize]);
                        set.by_room[r].push(set.images.len());
                        set.images.push(ImageFeatures {
                            room: r,
                            objects: place
                                .objects
                                .into_iter()
                                .map(|o| (o.id, o.features))
                                .collect(),
                            database: true,
                        });
                    }
                }
            }
            for (i, q) in scene.queries.iter().enumerate() {
                let Some(room) = set.keys.iter().position(|k| *k == q.room_key) else {
                    set.skipped_images += 1;
                    continue;
                };
                let place = assemble::assemble_place(&q.room_key, &[&q.image], vec![i]);
                set.by_room[room].push(set.images.len());
                set.images.push(ImageFeatures {
                    room,
                    objects: place
                        .objects
                        .into_iter()
                        .map(|o| (o.id, o.features))
                        .collect(),
                    database: false,
                });
            }
        }
        if set.rooms.is_empty() {
            return Err(TrainError::Config(format!(
                "no rooms with 5 or more objects in buildings {}",
                scenes
                    .iter()
                    .map(|s| s.scene.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        Ok(set)
    }

    /// Training rooms kept.
    pub fn room_count(&self) -> usize {
        self.rooms.len()
    }

    /// Query images kept.
    pub fn image_count(&self) -> usize {
        self.images.len()
    }

    /// Objects of image `a` and `b` grouped by id (first-seen order), features averaged.
    fn merge(&self, a: usize, b: Option<usize>) -> Vec<f32> {
        let mut objects: Vec<(&str, [f64; GEOMETRIC_FEATURES], usize)> = Vec::new();
        for &i in std::iter::once(&a).chain(b.as_ref()) {
            for (id, f) in &self.images[i].objects {
                match objects.iter_mut().find(|(o, _, _)| o == id) {
                    Some((_, acc, n)) => {
                        acc.iter_mut().zip(f).for_each(|(a, v)| *a += *v as f64);
                        *n += 1;
                    }
                    None => objects.push((id, f.map(f64::from), 1)),
                }
            }
        }
        objects
            .into_iter()
            .flat_map(|(_, acc, n)| acc.map(|v| (v / n as f64) as f32))
            .collect()
    }

    /// This epoch's queries: every image paired with another image of its room drawn at random
    /// (alone when its room has one), in a random order; queries with 4 objects or fewer are
    /// left out. Deterministic in `seed`.
    pub fn epoch_queries(&self, seed: u64) -> Vec<Sample> {
        self.epoch_queries_with(seed, 0.0)
    }

    /// [`TrainingSet::epoch_queries`] where each query is one image alone with chance `single`
    /// (0 draws exactly what `epoch_queries` draws).
    pub fn epoch_queries_with(&self, seed: u64, single: f64) -> Vec<Sample> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::with_capacity(self.images.len());
        for (i, img) in self.images.iter().enumerate() {
            let same = &self.by_room[img.room];
            let alone = single > 0.0 && rng.random_bool(single.min(1.0));
            let partner = if same.len() > 1 && !alone {
                let mut j = same[rng.random_range(0..same.len() - 1)];
                if j == i {
                    j = same[same.len() - 1];
                }
                Some(j)
            } else {
                None
            };
            let features = self.merge(i, partner);
            if features.len() / GEOMETRIC_FEATURES > MIN_OBJECTS_EXCLUSIVE {
                out.push(Sample {
                    room: img.room,
                    features,
                });
            }
        }
        // Fisher-Yates with the same generator.
        for i in (1..out.len()).rev() {
            let j = rng.random_range(0..=i);
            out.swap(i, j);
        }
        out
    }

    /// The validation queries: one query image each, in file order (the deterministic
    /// protocol); database images are never among them.
    pub fn single_image_queries(&self) -> Vec<Sample> {
        (0..self.images.len())
            .filter(|&i| !self.images[i].database)
            .map(|i| Sample {
                room: self.images[i].room,
                features: self.merge(i, None),
            })
            .filter(|s| s.features.len() / GEOMETRIC_FEATURES > MIN_OBJECTS_EXCLUSIVE)
            .collect()
    }
}

impl TrainingSet {
    /// The rooms a step of `queries` scores against under `sampling`: with `negatives`, the
    /// queries' own rooms (in order of first appearance) then that many others drawn at random;
    /// otherwise every room in order. Each room at a K drawn from `k..=k_max`. `None` when it
    /// is every room at the set's K, the release's step.
    pub fn step_rooms(
        &self,
        queries: &[Sample],
        sampling: &Sampling,
        rng: &mut ChaCha8Rng,
    ) -> Option<StepRooms> {
        let n = self.rooms.len();
        let rooms: Vec<usize> = match sampling.negatives {
            Some(m) => {
                let mut picked: Vec<usize> = Vec::new();
                for q in queries {
                    if !picked.contains(&q.room) {
                        picked.push(q.room);
                    }
                }
                let mut others: Vec<usize> = (0..n).filter(|r| !picked.contains(r)).collect();
                // A partial Fisher-Yates: the first `m` of a random order.
                let m = m.min(others.len());
                for i in 0..m {
                    let j = rng.random_range(i..others.len());
                    others.swap(i, j);
                }
                picked.extend_from_slice(&others[..m]);
                picked
            }
            None => (0..n).collect(),
        };
        let extra = self.larger.first().map_or(0, Vec::len);
        if extra == 0 && rooms.len() == n && sampling.negatives.is_none() {
            return None;
        }
        let features = rooms
            .iter()
            .map(|&r| match rng.random_range(0..=extra) {
                0 => self.rooms[r].clone(),
                x => self.larger[r][x - 1].clone(),
            })
            .collect();
        Some(StepRooms { rooms, features })
    }
}

/// One object of one image: its instance id, positions (row, col) and descriptors.
#[derive(Debug, Clone)]
pub struct TrainObject {
    /// Its instance id.
    pub id: String,
    /// Its keypoints, `(row, col)` pairs.
    pub points: Vec<f32>,
    /// Its descriptors, 256 a keypoint.
    pub descs: Vec<f32>,
}

/// What a [`PairSet`] takes of each room.
#[derive(Debug, Clone, Copy, Default)]
pub struct PairLimits {
    /// Query images per room (default: all).
    pub queries_per_room: Option<usize>,
    /// Keypoints per object: a larger object keeps an evenly strided subset (default: all).
    pub max_points: Option<usize>,
}

/// The images of every room of some scenes, objects with more than 3 keypoints only.
#[derive(Debug, Clone)]
pub struct PairSet {
    /// Per room, its images (database and query), each a list of objects.
    pub rooms: Vec<Vec<Vec<TrainObject>>>,
}

/// Two images of one room: `(room, image a, image b)`.
pub(crate) type Pair = (usize, usize, usize);

impl PairSet {
    /// The pairs of `scenes` at the default limits.
    pub fn new(scenes: &[SceneData]) -> PairSet {
        Self::with_limits(scenes, PairLimits::default())
    }

    /// As [`PairSet::new`], within `limits`.
    pub fn with_limits(scenes: &[SceneData], limits: PairLimits) -> PairSet {
        let mut rooms = Vec::new();
        for s in scenes {
            for room in &s.rooms {
                let key = s.room_key(&room.name);
                let objects = |img: &airloc_data::reloc::ImageObjects| -> Vec<TrainObject> {
                    img.objects
                        .iter()
                        .filter(|o| o.points.len() > 3)
                        .map(|o| {
                            let keep = kept_keypoints(o.points.len(), limits.max_points);
                            let d = o.descs.len() / o.points.len();
                            TrainObject {
                                id: o.id.clone(),
                                points: keep.iter().flat_map(|&i| o.points[i]).collect(),
                                descs: keep
                                    .iter()
                                    .flat_map(|&i| o.descs[i * d..(i + 1) * d].iter().copied())
                                    .collect(),
                            }
                        })
                        .collect()
                };
                let mut images: Vec<Vec<TrainObject>> =
                    room.images.iter().map(|(_, img)| objects(img)).collect();
                images.extend(
                    s.queries
                        .iter()
                        .filter(|q| q.room_key == key)
                        .take(limits.queries_per_room.unwrap_or(usize::MAX))
                        .map(|q| objects(&q.image)),
                );
                images.retain(|i| !i.is_empty());
                rooms.push(images);
            }
        }
        PairSet { rooms }
    }

    /// Images in every room.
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
