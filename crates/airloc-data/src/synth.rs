//! A deterministic, Reloc-like synthetic world: the embedded default dataset.
//!
//! The world model (see the crate README for the long form):
//! - **Buildings** (scenes) hold **rooms** of shared **types** (bedroom, office, kitchen, ...).
//!   A type draws its furniture from a category list, so rooms of one type look alike within
//!   and across buildings: the perceptual aliasing AirLoc's geometry module is for.
//! - An **object instance** is a box of its category's size, placed in the room, carrying 3D
//!   keypoints on its faces. A keypoint's descriptor is a unit vector near one of its furniture
//!   model's words (a catalogue shared by every building, drawn from one pool of generic words),
//!   perturbed per instance and per view (a detector never sees the same descriptor twice). The
//!   walls carry background keypoints: instance id 0, an object like any other.
//! - A **camera** with the Reloc110 intrinsics (fx = fy = 960, cx = 960.5, cy = 540.4,
//!   1920 x 1080) stands where a person would (a database camera near a wall, a query further
//!   in, 1.2 to 1.7 m high) and looks into the room, level give or take a few degrees.
//! - **Rendering** projects every keypoint; objects are painted far to near into the instance
//!   mask (their projected boxes), a keypoint survives when the mask shows its own instance at
//!   its pixel (occlusion) and the detector keeps it (drop-out, fewer with distance); the
//!   detector also misses and splits objects, and every view has clutter of its own.
//!   `WorldConfig`'s fields are the knobs; the crate README says what each models.
//!
//! Generation writes the release's layout, so the reader runs end to end, and the native cache.

use std::path::{Path, PathBuf};

use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::pickle_write::{Py, TensorOut, dump_dict_of_list, dumps};
use crate::reloc::{DESC_DIM, ImageObjects, QueryImage, RawObject};
use crate::scene::{Room, SceneData, cache_path};
use crate::{DataError, Result};

/// Image size and intrinsics of Reloc110.
pub(crate) const WIDTH: usize = 1920;
pub(crate) const HEIGHT: usize = 1080;
pub(crate) const FX: f64 = 960.0;
pub(crate) const FY: f64 = 960.0;
pub(crate) const CX: f64 = 960.5;
pub(crate) const CY: f64 = 540.4;

/// Sizes and difficulty of a synthetic world. Each difficulty knob models one thing that makes
/// Reloc110 hard (crate README, "What makes it hard"); every method sees the same world.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct WorldConfig {
    /// Everything is drawn from it: the same seed, the same world.
    pub seed: u64,
    /// Buildings for training.
    pub train_buildings: usize,
    /// Buildings held out for testing (whole buildings, as Reloc110 holds out scenes).
    pub test_buildings: usize,
    /// Buildings held out of both for validation (`val00`, ...): training chooses its epoch and
    /// settings there, so that the test buildings are only evaluated. They are generated after
    /// the others, which therefore do not change with this number.
    pub val_buildings: usize,
    /// Rooms of every building.
    pub rooms_per_building: usize,
    /// Database images per room (ids 0..n-1).
    pub database_images: usize,
    /// Query images per room of a training building.
    pub query_images: usize,
    /// Query images per room of a held-out building (the evaluation's queries).
    pub test_query_images: usize,
    /// Objects per room, at least.
    pub objects_min: usize,
    /// Objects per room, at most.
    pub objects_max: usize,
    /// Keypoints on one object instance, at least.
    pub keypoints_min: usize,
    /// Keypoints on one object instance, at most.
    pub keypoints_max: usize,
    /// Background (wall) keypoints per room.
    pub wall_keypoints: usize,
    /// Size of the pool of local patterns (visual words) every category draws its 6 from; 0
    /// gives each category words of its own.
    pub texture_words: usize,
    /// Clutter objects per view (people, bags, small things): in one image only, in front of
    /// the room, each with keypoints near any word of the vocabulary.
    pub clutter_objects: usize,
    /// Keypoints on one clutter object: half this to this.
    pub clutter_keypoints: usize,
    /// Furniture models per category, shared by every building (perceptual aliasing: two rooms
    /// may hold the same wardrobe).
    pub furniture_models: usize,
    /// Probability that a room of a type its building already has is furnished as the first
    /// one (the same furniture models, placed anew): identical offices or bedrooms.
    pub twin_rooms: f64,
    /// Spread of a furniture model's descriptors around its category's words.
    pub model_noise: f64,
    /// Spread of an instance's descriptors around its model's.
    pub instance_noise: f64,
    /// Spread of one view's descriptors around the instance's.
    pub view_noise: f64,
    /// Probability that the detector misses a visible keypoint.
    pub dropout: f64,
    /// Metres beyond which a keypoint is found less often, in proportion to its distance (a far
    /// object is small in the image, and SuperPoint finds less on it); 0 turns it off.
    pub detail_distance: f64,
    /// Probability that the detector misses a visible object in one view (its keypoints vanish).
    pub object_miss: f64,
    /// Probability that the detector splits a visible object in two in one view.
    pub object_split: f64,
    /// Room footprints are drawn from 3.5-7 m x 3-6 m times this.
    pub room_scale: f64,
    /// A database camera's heading, in degrees either side of facing the room's middle.
    pub database_yaw_spread: f64,
    /// How far into the room a query camera may stand: 0 where database cameras stand (0.3 to
    /// 1 m from a wall), 1 anywhere up to the room's middle (viewpoint and scale change).
    pub query_depth: f64,
    /// A query camera's heading, in degrees either side of facing the room's middle (database
    /// cameras: 30); large values make queries see only part of a room.
    pub query_yaw_spread: f64,
    /// Arrange each room type's furniture group against one wall, as people do (a bed between
    /// nightstands, a desk with its chair and monitor, a sofa facing a table and the
    /// television on the opposite wall, a kitchen's appliances in a row, a washbasin under its
    /// mirror beside the toilet); off, every object stands anywhere (the world before).
    pub furniture_groups: bool,
    /// Give each image's clutter ids of its own (a transient object is never the same instance
    /// in two images, as Reloc110's masks are persistent instances); off, every image numbers
    /// its clutter from the same id (the world before).
    pub clutter_ids_per_image: bool,
    /// Every view of a room from one spot drawn per room, moved by up to this many metres (and
    /// turned by the stance's yaw spread): views that share a vantage. Unset: every view from
    /// a random pose a person could take, as in Reloc110.
    pub vantage: Option<f64>,
    /// Tie a keypoint's look to where it lies on its object: each face of a furniture model
    /// shows one of the model's words (a chair's seat is not its legs); off, every keypoint
    /// draws any of the model's words.
    pub part_words: bool,
}

impl Default for WorldConfig {
    /// The embedded default, calibrated so that appearance alone and whole-image NetVLAD (k-means)
    /// score on its held-out buildings about what the paper reports on Reloc110 (crate README).
    fn default() -> Self {
        WorldConfig {
            seed: 7,
            train_buildings: 4,
            test_buildings: 4,
            val_buildings: 1,
            rooms_per_building: 7,
            database_images: 10,
            query_images: 4,
            test_query_images: 40,
            objects_min: 14,
            objects_max: 22,
            keypoints_min: 30,
            keypoints_max: 150,
            wall_keypoints: 60,
            clutter_objects: 6,
            clutter_keypoints: 300,
            texture_words: 32,
            furniture_models: 3,
            twin_rooms: 0.3,
            model_noise: 0.35,
            instance_noise: 0.15,
            view_noise: 0.25,
            dropout: 0.2,
            detail_distance: 2.0,
            object_miss: 0.1,
            object_split: 0.1,
            room_scale: 1.0,
            database_yaw_spread: 15.0,
            query_depth: 0.4,
            query_yaw_spread: 55.0,
            furniture_groups: true,
            clutter_ids_per_image: true,
            vantage: None,
            part_words: true,
        }
    }
}

impl WorldConfig {
    /// A small world for tests and quick runs.
    pub fn tiny(seed: u64) -> Self {
        WorldConfig {
            seed,
            train_buildings: 1,
            test_buildings: 1,
            rooms_per_building: 3,
            database_images: 3,
            query_images: 2,
            test_query_images: 2,
            ..Default::default()
        }
    }

    /// Every building: training, then test, then validation.
    pub fn buildings(&self) -> usize {
        self.train_buildings + self.test_buildings + self.val_buildings
    }

    /// Query images per room of building `b` (training buildings first): the held-out ones,
    /// test and validation alike, get `test_query_images`.
    pub(crate) fn queries_of_building(&self, b: usize) -> usize {
        if b < self.train_buildings {
            self.query_images
        } else {
            self.test_query_images
        }
    }

    /// The scene name of building `b`.
    fn building_name(&self, b: usize) -> String {
        let (train, test) = (self.train_buildings, self.test_buildings);
        if b < train {
            format!("train{b:02}")
        } else if b < train + test {
            format!("test{:02}", b - train)
        } else {
            format!("val{:02}", b - train - test)
        }
    }

    fn check(&self) -> Result<()> {
        let bad = |m: &str| Err(DataError::invalid(Path::new("world config"), m));
        if self.buildings() == 0 || self.rooms_per_building == 0 {
            return bad("a world needs at least one building with one room");
        }
        if self.objects_min < 1 || self.objects_min > self.objects_max {
            return bad("objects_min must be between 1 and objects_max");
        }
        if self.objects_max >= CLUTTER_ID as usize {
            return bad("objects_max must be below 20000");
        }
        if self.clutter_objects > 100 {
            return bad("clutter_objects must be 100 or fewer");
        }
        if self.clutter_objects > 0 && self.clutter_keypoints < 2 {
            return bad("clutter_keypoints must be at least 2");
        }
        if self.keypoints_min < 4 || self.keypoints_min > self.keypoints_max {
            return bad("keypoints_min must be between 4 and keypoints_max");
        }
        if self.database_images == 0 {
            return bad("database_images must be at least 1");
        }
        if self.furniture_models == 0 {
            return bad("furniture_models must be at least 1");
        }
        for (name, p) in [
            ("dropout", self.dropout),
            ("object_miss", self.object_miss),
            ("object_split", self.object_split),
            ("twin_rooms", self.twin_rooms),
        ] {
            if !(0.0..1.0).contains(&p) {
                return bad(&format!("{name} must be in [0, 1), found {p}"));
            }
        }
        if !(self.detail_distance >= 0.0 && self.detail_distance.is_finite()) {
            return bad("detail_distance must be a finite distance of 0 or more metres");
        }
        if !(0.0..=1.0).contains(&self.query_depth) {
            return bad("query_depth must be in [0, 1]");
        }
        for (name, v) in [
            ("query_yaw_spread", self.query_yaw_spread),
            ("database_yaw_spread", self.database_yaw_spread),
        ] {
            if !(0.0..=180.0).contains(&v) {
                return bad(&format!("{name} must be in [0, 180] degrees, found {v}"));
            }
        }
        if self.vantage.is_some_and(|v| !(v >= 0.0 && v.is_finite())) {
            return bad("vantage must be a finite distance of 0 or more metres");
        }
        if !(self.room_scale >= 1.0 && self.room_scale <= 4.0) {
            return bad("room_scale must be in [1, 4]");
        }
        for (name, v) in [
            ("model_noise", self.model_noise),
            ("instance_noise", self.instance_noise),
            ("view_noise", self.view_noise),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(&format!(
                    "{name} must be a finite value of 0 or more, found {v}"
                ));
            }
        }
        Ok(())
    }
}

/// Mask value of the second piece of a split object: its instance id plus this.
const SPLIT_ID: u16 = 32768;
/// Mask value of a view's first clutter object (the next ones follow).
const CLUTTER_ID: u16 = 20000;
/// Mask value painted where the detector missed an object (written as background, 0).
const MISSED: u16 = u16::MAX;

/// (name, size in metres (w, d, h), on a wall?).
const CATEGORIES: &[(&str, [f64; 3], bool)] = &[
    ("bed", [1.6, 2.0, 0.6], false),
    ("wardrobe", [1.2, 0.6, 2.0], true),
    ("nightstand", [0.5, 0.4, 0.55], false),
    ("lamp", [0.3, 0.3, 1.5], false),
    ("desk", [1.4, 0.7, 0.75], true),
    ("chair", [0.5, 0.5, 0.9], false),
    ("monitor", [0.6, 0.2, 0.45], false),
    ("shelf", [1.0, 0.35, 1.8], true),
    ("sofa", [2.0, 0.9, 0.85], true),
    ("tv", [1.2, 0.15, 0.7], true),
    ("table", [1.2, 0.8, 0.75], false),
    ("plant", [0.5, 0.5, 1.1], false),
    ("fridge", [0.7, 0.7, 1.8], true),
    ("oven", [0.6, 0.6, 0.9], true),
    ("sink", [0.8, 0.5, 0.9], true),
    ("toilet", [0.4, 0.7, 0.8], true),
    ("bathtub", [0.8, 1.7, 0.6], true),
    ("mirror", [0.6, 0.05, 0.9], true),
    ("painting", [0.8, 0.05, 0.6], true),
    ("door", [0.9, 0.08, 2.1], true),
    ("window", [1.2, 0.08, 1.2], true),
    ("cabinet", [0.8, 0.45, 1.0], true),
];

/// Room types and the categories they draw from (indices into [`CATEGORIES`]).
const ROOM_TYPES: &[(&str, &[usize])] = &[
    ("bedroom", &[0, 1, 2, 3, 5, 18, 19, 20, 7]),
    ("office", &[4, 5, 6, 7, 11, 18, 19, 20, 21]),
    ("livingroom", &[8, 9, 10, 5, 11, 3, 18, 19, 20, 7]),
    ("kitchen", &[12, 13, 14, 10, 5, 21, 19, 20]),
    ("bathroom", &[14, 15, 16, 17, 21, 19, 20]),
];

/// One object of a room type's furniture group, placed relative to the group's wall.
struct Member {
    category: usize,
    /// Metres along the wall from the group's middle to the object's middle.
    along: f64,
    /// Metres out from the wall to the object's back.
    out: f64,
    /// Height of the object's base (a monitor on its desk, a mirror above the washbasin).
    base: f64,
    /// Against the opposite wall, facing the group (the television across from the sofa).
    opposite: bool,
}

const fn member(category: usize, along: f64, out: f64, base: f64) -> Member {
    Member {
        category,
        along,
        out,
        base,
        opposite: false,
    }
}

/// Each room type's furniture group (indices into [`CATEGORIES`]), in [`ROOM_TYPES`] order.
const GROUPS: &[&[Member]] = &[
    // bedroom: the bed's head against the wall between two nightstands, a lamp beside one.
    &[
        member(0, 0.0, 0.0, 0.0),
        member(2, -1.1, 0.0, 0.0),
        member(2, 1.1, 0.0, 0.0),
        member(3, 1.6, 0.0, 0.0),
    ],
    // office: the desk against the wall, its monitor on it, its chair in front.
    &[
        member(4, 0.0, 0.0, 0.0),
        member(6, 0.0, 0.1, 0.75),
        member(5, 0.0, 0.8, 0.0),
    ],
    // livingroom: the sofa against the wall, a table in front, the television across.
    &[
        member(8, 0.0, 0.0, 0.0),
        member(10, 0.0, 1.5, 0.0),
        Member {
            category: 9,
            along: 0.0,
            out: 0.0,
            base: 0.5,
            opposite: true,
        },
    ],
    // kitchen: fridge, oven, sink and a cabinet in one row.
    &[
        member(12, -1.2, 0.0, 0.0),
        member(13, -0.45, 0.0, 0.0),
        member(14, 0.3, 0.0, 0.0),
        member(21, 1.1, 0.0, 0.0),
    ],
    // bathroom: the washbasin under its mirror, the toilet beside it.
    &[
        member(14, 0.0, 0.0, 0.0),
        member(17, 0.0, 0.0, 1.2),
        member(15, 0.9, 0.0, 0.0),
    ],
];

/// Half extents of a category's box (`dims` scaled by `s`) against wall `wall`: its width
/// runs along the wall, its depth out from it.
fn wall_half(dims: [f64; 3], s: f64, wall: usize) -> [f64; 3] {
    let (w, d, h) = (dims[0] * s / 2.0, dims[1] * s / 2.0, dims[2] * s / 2.0);
    if wall < 2 { [w, d, h] } else { [d, w, h] }
}

/// A point `along` metres along wall `wall` and `out` metres into the room from it (walls 0
/// and 1 at y = 0 and y = depth run along x; walls 2 and 3 at x = 0 and x = width along y).
fn on_wall(size: [f64; 3], wall: usize, along: f64, out: f64) -> [f64; 2] {
    match wall {
        0 => [along, out],
        1 => [along, size[1] - out],
        2 => [out, along],
        _ => [size[0] - out, along],
    }
}

/// Centres and half extents of a room's furniture group (`scales` per member): one wall drawn
/// at random, the group's middle at a random place along it where the group fits.
fn place_group(
    rng: &mut ChaCha8Rng,
    size: [f64; 3],
    group: &[Member],
    scales: &[f64],
) -> Vec<([f64; 3], [f64; 3])> {
    let wall = rng.random_range(0..4);
    let length = if wall < 2 { size[0] } else { size[1] };
    let reach = |m: &Member, s: f64| CATEGORIES[m.category].1[0] * s / 2.0;
    let lo = group
        .iter()
        .zip(scales)
        .map(|(m, &s)| m.along - reach(m, s))
        .fold(0.0f64, f64::min);
    let hi = group
        .iter()
        .zip(scales)
        .map(|(m, &s)| m.along + reach(m, s))
        .fold(0.0f64, f64::max);
    let (from, to) = (0.05 - lo, length - 0.05 - hi);
    let middle = if from < to {
        rng.random_range(from..to)
    } else {
        length / 2.0
    };
    group
        .iter()
        .zip(scales)
        .map(|(m, &s)| {
            let w = if m.opposite { wall ^ 1 } else { wall };
            let half = wall_half(CATEGORIES[m.category].1, s, w);
            let depth = CATEGORIES[m.category].1[1] * s / 2.0;
            let along_half = if w < 2 { half[0] } else { half[1] };
            let along = (middle + m.along).clamp(along_half, length - along_half);
            let [x, y] = on_wall(size, w, along, m.out + depth + 0.02);
            let clamp = |v: f64, h: f64, l: f64| {
                if 2.0 * h < l {
                    v.clamp(h, l - h)
                } else {
                    l / 2.0
                }
            };
            (
                [
                    clamp(x, half[0], size[0]),
                    clamp(y, half[1], size[1]),
                    m.base + half[2],
                ],
                half,
            )
        })
        .collect()
}

/// Visual words per category, and for the walls.
const WORDS_PER_CATEGORY: usize = 6;
const WALL_WORDS: usize = 10;

struct Vocabulary {
    /// `[category][word]` unit vectors; the last category is the wall.
    words: Vec<Vec<Vec<f32>>>,
    /// `[category][model][word]`: the furniture catalogue every building draws from.
    models: Vec<Vec<Vec<Vec<f32>>>>,
}

fn unit(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

fn gaussian_vec(rng: &mut ChaCha8Rng, n: usize, sigma: f64) -> Vec<f32> {
    let normal = Normal::new(0.0, sigma.max(1e-12))
        .unwrap_or_else(|_| Normal::new(0.0, 1.0).expect("unit normal"));
    (0..n).map(|_| normal.sample(rng) as f32).collect()
}

impl Vocabulary {
    fn new(rng: &mut ChaCha8Rng, cfg: &WorldConfig) -> Self {
        let random_word = |rng: &mut ChaCha8Rng| {
            let mut v = gaussian_vec(rng, DESC_DIM, 1.0);
            unit(&mut v);
            v
        };
        // Local patterns are generic: with a shared pool, every category draws its words from
        // it, and objects differ by which words they mix and how their model bends them.
        let pool: Vec<Vec<f32>> = (0..cfg.texture_words).map(|_| random_word(rng)).collect();
        let mut words: Vec<Vec<Vec<f32>>> = Vec::new();
        for c in 0..=CATEGORIES.len() {
            let n = if c == CATEGORIES.len() {
                WALL_WORDS
            } else {
                WORDS_PER_CATEGORY
            };
            if pool.is_empty() {
                words.push((0..n).map(|_| random_word(rng)).collect());
            } else {
                let mut picked: Vec<usize> = Vec::new();
                while picked.len() < n.min(pool.len()) {
                    let i = rng.random_range(0..pool.len());
                    if !picked.contains(&i) {
                        picked.push(i);
                    }
                }
                words.push(picked.into_iter().map(|i| pool[i].clone()).collect());
            }
        }
        let models = words[..CATEGORIES.len()]
            .iter()
            .map(|category| {
                (0..cfg.furniture_models)
                    .map(|_| {
                        category
                            .iter()
                            .map(|w| descriptor(rng, w, cfg.model_noise))
                            .collect()
                    })
                    .collect()
            })
            .collect();
        Vocabulary { words, models }
    }
}

/// A 3D keypoint with its instance-level descriptor.
struct Keypoint {
    pos: [f64; 3],
    desc: Vec<f32>,
}

struct Instance {
    id: u16,
    /// Box centre and half extents, axis-aligned.
    centre: [f64; 3],
    half: [f64; 3],
    keypoints: Vec<Keypoint>,
}

struct RoomModel {
    size: [f64; 3],
    /// Background first (id 0, no box), then the objects.
    walls: Vec<Keypoint>,
    objects: Vec<Instance>,
    /// `(category, furniture model)` of each object.
    picks: Vec<(usize, usize)>,
}

fn descriptor(rng: &mut ChaCha8Rng, word: &[f32], noise: f64) -> Vec<f32> {
    let mut d = gaussian_vec(rng, DESC_DIM, noise / (DESC_DIM as f64).sqrt());
    for (x, w) in d.iter_mut().zip(word) {
        *x += w;
    }
    unit(&mut d);
    d
}

fn build_room(
    rng: &mut ChaCha8Rng,
    vocab: &Vocabulary,
    cfg: &WorldConfig,
    kind: usize,
    twin_of: Option<&[(usize, usize)]>,
) -> RoomModel {
    let size = [
        rng.random_range(3.5..7.0) * cfg.room_scale,
        rng.random_range(3.0..6.0) * cfg.room_scale,
        rng.random_range(2.5..3.0),
    ];
    let mut walls = Vec::with_capacity(cfg.wall_keypoints);
    let wall = &vocab.words[CATEGORIES.len()];
    for _ in 0..cfg.wall_keypoints {
        let t: f64 = rng.random_range(0.0..1.0);
        let z = rng.random_range(0.1..size[2] - 0.1);
        let pos = match rng.random_range(0..4) {
            0 => [t * size[0], 0.0, z],
            1 => [t * size[0], size[1], z],
            2 => [0.0, t * size[1], z],
            _ => [size[0], t * size[1], z],
        };
        let w = &wall[rng.random_range(0..WALL_WORDS)];
        walls.push(Keypoint {
            pos,
            desc: descriptor(rng, w, cfg.instance_noise),
        });
    }
    let cats = ROOM_TYPES[kind].1;
    let group: &[Member] = if cfg.furniture_groups {
        GROUPS[kind]
    } else {
        &[]
    };
    // A twin holds its namesake's furniture (category and model), placed anew; the group comes
    // first, then furniture drawn from the type's categories up to the room's count.
    let picks: Vec<(usize, usize)> = match twin_of {
        Some(picks) => picks.to_vec(),
        None => {
            let n = rng.random_range(cfg.objects_min..=cfg.objects_max);
            let mut picks: Vec<(usize, usize)> = group
                .iter()
                .take(n)
                .map(|m| (m.category, rng.random_range(0..cfg.furniture_models)))
                .collect();
            while picks.len() < n {
                picks.push((
                    cats[rng.random_range(0..cats.len())],
                    rng.random_range(0..cfg.furniture_models),
                ));
            }
            picks
        }
    };
    let grouped = group.len().min(picks.len());
    let scales: Vec<f64> = (0..grouped).map(|_| rng.random_range(0.85..1.15)).collect();
    let placed = if grouped > 0 {
        place_group(rng, size, &group[..grouped], &scales)
    } else {
        Vec::new()
    };
    let mut objects = Vec::with_capacity(picks.len());
    for (k, &(c, m)) in picks.iter().enumerate() {
        let (_, dims, on_wall) = CATEGORIES[c];
        let s: f64 = if k < grouped {
            scales[k]
        } else {
            rng.random_range(0.85..1.15)
        };
        let mut half = [dims[0] * s / 2.0, dims[1] * s / 2.0, dims[2] * s / 2.0];
        let centre = if k < grouped {
            half = placed[k].1;
            placed[k].0
        } else if on_wall {
            // Against one of the four walls.
            let t = rng.random_range(0.15..0.85);
            let z = if CATEGORIES[c].0 == "painting"
                || CATEGORIES[c].0 == "mirror"
                || CATEGORIES[c].0 == "window"
            {
                1.5
            } else {
                half[2]
            };
            match rng.random_range(0..4) {
                0 => [t * size[0], half[1] + 0.02, z],
                1 => [t * size[0], size[1] - half[1] - 0.02, z],
                2 => [half[1] + 0.02, t * size[1], z],
                _ => [size[0] - half[1] - 0.02, t * size[1], z],
            }
        } else {
            [
                rng.random_range(0.8..size[0] - 0.8),
                rng.random_range(0.8..size[1] - 0.8),
                half[2],
            ]
        };
        // The instance's own version of its furniture model's words.
        let model = &vocab.models[c][m];
        let words: Vec<Vec<f32>> = model
            .iter()
            .map(|w| descriptor(rng, w, cfg.instance_noise))
            .collect();
        let m = rng.random_range(cfg.keypoints_min..=cfg.keypoints_max);
        let keypoints = (0..m)
            .map(|_| {
                // A point on the box surface: pick a face, then a point on it.
                let axis = rng.random_range(0..3);
                let sign = if rng.random_range(0..2) == 0 {
                    -1.0
                } else {
                    1.0
                };
                let mut p = [0.0; 3];
                for a in 0..3 {
                    p[a] = centre[a]
                        + if a == axis {
                            sign * half[a]
                        } else {
                            rng.random_range(-half[a]..half[a])
                        };
                }
                // A part's look: with `part_words`, the word of the face the point lies on.
                let w = if cfg.part_words {
                    &words[(2 * axis + (sign > 0.0) as usize) % words.len()]
                } else {
                    &words[rng.random_range(0..words.len())]
                };
                Keypoint {
                    pos: p,
                    desc: descriptor(rng, w, cfg.instance_noise * 0.5),
                }
            })
            .collect();
        objects.push(Instance {
            id: (k + 1) as u16,
            centre,
            half,
            keypoints,
        });
    }
    RoomModel {
        size,
        walls,
        objects,
        picks,
    }
}

/// A camera pose: world-to-camera rotation rows and the centre.
struct Camera {
    rot: [[f64; 3]; 3],
    centre: [f64; 3],
}

/// Where cameras of one kind stand and look: database cameras as `Stance::database`, queries
/// as the world's `query_depth` and `query_yaw_spread` say.
#[derive(Clone, Copy)]
struct Stance {
    /// 0: 0.3 to 1 m from a wall; 1: anywhere up to the room's middle.
    depth: f64,
    /// Radians either side of facing the room's middle.
    yaw_spread: f64,
}

impl Stance {
    fn database(cfg: &WorldConfig) -> Stance {
        Stance {
            depth: 0.0,
            yaw_spread: cfg.database_yaw_spread.to_radians(),
        }
    }

    fn query(cfg: &WorldConfig) -> Stance {
        Stance {
            depth: cfg.query_depth,
            yaw_spread: cfg.query_yaw_spread.to_radians(),
        }
    }
}

impl Camera {
    fn random(rng: &mut ChaCha8Rng, room: &RoomModel, stance: Stance) -> Camera {
        let [x, y] = Camera::spot(rng, room, stance);
        Camera::looking(rng, room, stance, x, y)
    }

    /// A view from within `jitter` metres of `spot` (kept 0.3 m inside the walls).
    fn near(
        rng: &mut ChaCha8Rng,
        room: &RoomModel,
        stance: Stance,
        spot: [f64; 2],
        jitter: f64,
    ) -> Camera {
        let mut moved = [0.0; 2];
        for a in 0..2 {
            let d = if jitter > 0.0 {
                rng.random_range(-jitter..=jitter)
            } else {
                0.0
            };
            moved[a] = (spot[a] + d).clamp(0.3, (room.size[a] - 0.3).max(0.3));
        }
        Camera::looking(rng, room, stance, moved[0], moved[1])
    }

    /// Where a person stands to photograph a room: near a wall or the door, facing into it; a
    /// query may stand further in.
    fn spot(rng: &mut ChaCha8Rng, room: &RoomModel, stance: Stance) -> [f64; 2] {
        let [w, d, _] = room.size;
        let along = rng.random_range(0.2..0.8);
        let wall = rng.random_range(0..4);
        let depth_room = if wall < 2 { d } else { w } / 2.0;
        let far = 1.0 + stance.depth * (depth_room - 1.0).max(0.0);
        let off = rng.random_range(0.3..far);
        match wall {
            0 => [along * w, off],
            1 => [along * w, d - off],
            2 => [off, along * d],
            _ => [w - off, along * d],
        }
    }

    /// A camera at `(x, y)`, at a person's height, facing the room's middle give or take the
    /// stance's yaw spread, pitched slightly down.
    fn looking(rng: &mut ChaCha8Rng, room: &RoomModel, stance: Stance, x: f64, y: f64) -> Camera {
        let [w, d, _] = room.size;
        let centre = [x, y, rng.random_range(1.2..1.7)];
        let towards = (d / 2.0 - y).atan2(w / 2.0 - x);
        let yaw: f64 = towards + rng.random_range(-stance.yaw_spread..=stance.yaw_spread);
        let pitch: f64 = Normal::new(-0.12, 0.06)
            .map(|n| n.sample(rng))
            .unwrap_or(-0.12);
        // Camera axes in world coordinates: x right, y down, z forward.
        let f = [
            yaw.cos() * pitch.cos(),
            yaw.sin() * pitch.cos(),
            pitch.sin(),
        ];
        let r = [yaw.sin(), -yaw.cos(), 0.0];
        let d = [
            f[1] * r[2] - f[2] * r[1],
            f[2] * r[0] - f[0] * r[2],
            f[0] * r[1] - f[1] * r[0],
        ];
        Camera {
            rot: [r, d, f],
            centre,
        }
    }

    /// Camera coordinates of a world point.
    fn to_camera(&self, p: [f64; 3]) -> [f64; 3] {
        let q = [
            p[0] - self.centre[0],
            p[1] - self.centre[1],
            p[2] - self.centre[2],
        ];
        let dot = |r: [f64; 3]| r[0] * q[0] + r[1] * q[1] + r[2] * q[2];
        [dot(self.rot[0]), dot(self.rot[1]), dot(self.rot[2])]
    }

    /// Pixel (row, col) of a camera-frame point in front of the camera.
    fn project(&self, c: [f64; 3]) -> Option<(f64, f64)> {
        if c[2] < 0.1 {
            return None;
        }
        let col = FX * c[0] / c[2] + CX;
        let row = FY * c[1] / c[2] + CY;
        (row >= 0.0 && col >= 0.0 && row < HEIGHT as f64 && col < WIDTH as f64)
            .then_some((row, col))
    }
}

/// A clutter object of one view: its mask id, image box and centre in the camera frame.
struct Clutter {
    id: u16,
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
    centre: [f64; 3],
}

/// One rendered view: the instance mask (row-major) and the objects with visible keypoints.
struct View {
    mask: Vec<u16>,
    objects: Vec<RawObject>,
    /// Per object, the instance centre in the camera frame.
    relative: Vec<[f64; 3]>,
}

/// Clutter ids run from [`CLUTTER_ID`] up to below [`SPLIT_ID`].
const CLUTTER_SPAN: usize = (SPLIT_ID - CLUTTER_ID) as usize;

/// The mask id of clutter object `j` of view `view` of a room: with `clutter_ids_per_image`,
/// ids no other image of the room uses (for 12,768 / `clutter_objects` images).
fn clutter_id(cfg: &WorldConfig, view: usize, j: usize) -> u16 {
    let n = if cfg.clutter_ids_per_image {
        (view * cfg.clutter_objects + j) % CLUTTER_SPAN
    } else {
        j
    };
    CLUTTER_ID + n as u16
}

/// Render view number `view` of a room (database images first, then queries) from `cam`.
fn render(
    rng: &mut ChaCha8Rng,
    vocab: &Vocabulary,
    room: &RoomModel,
    cam: &Camera,
    cfg: &WorldConfig,
    view: usize,
) -> View {
    let mut mask = vec![0u16; WIDTH * HEIGHT];
    // Paint far to near: nearer objects cover farther ones.
    let mut order: Vec<(f64, usize)> = room
        .objects
        .iter()
        .enumerate()
        .map(|(i, o)| (cam.to_camera(o.centre)[2], i))
        .collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    for &(_, i) in &order {
        let o = &room.objects[i];
        let mut corners = Vec::with_capacity(8);
        let mut behind = false;
        for k in 0..8 {
            let p = [
                o.centre[0] + if k & 1 == 0 { -o.half[0] } else { o.half[0] },
                o.centre[1] + if k & 2 == 0 { -o.half[1] } else { o.half[1] },
                o.centre[2] + if k & 4 == 0 { -o.half[2] } else { o.half[2] },
            ];
            let c = cam.to_camera(p);
            if c[2] < 0.1 {
                behind = true;
                break;
            }
            corners.push((FY * c[1] / c[2] + CY, FX * c[0] / c[2] + CX));
        }
        if behind {
            continue;
        }
        let lo = |f: fn(&(f64, f64)) -> f64| corners.iter().map(f).fold(f64::MAX, f64::min);
        let hi = |f: fn(&(f64, f64)) -> f64| corners.iter().map(f).fold(f64::MIN, f64::max);
        let (rmin, rmax, cmin, cmax) = (lo(|c| c.0), hi(|c| c.0), lo(|c| c.1), hi(|c| c.1));
        if rmax < 0.0 || cmax < 0.0 || rmin > HEIGHT as f64 - 1.0 || cmin > WIDTH as f64 - 1.0 {
            continue; // entirely outside the image
        }
        let (r0, r1) = (
            rmin.max(0.0) as usize,
            rmax.min(HEIGHT as f64 - 1.0) as usize,
        );
        let (c0, c1) = (
            cmin.max(0.0) as usize,
            cmax.min(WIDTH as f64 - 1.0) as usize,
        );
        // The detector may miss the object, or report it as two (split along its longer side).
        let u: f64 = rng.random_range(0.0..1.0);
        let (first, second) = if u < cfg.object_miss {
            (MISSED, MISSED)
        } else if u < cfg.object_miss + cfg.object_split {
            (o.id, o.id + SPLIT_ID)
        } else {
            (o.id, o.id)
        };
        let t: f64 = rng.random_range(0.3..0.7);
        let (split_r, split_c) = if c1 - c0 >= r1 - r0 {
            (usize::MAX, c0 + ((c1 - c0) as f64 * t) as usize)
        } else {
            (r0 + ((r1 - r0) as f64 * t) as usize, usize::MAX)
        };
        for r in r0..=r1 {
            let row = &mut mask[r * WIDTH..(r + 1) * WIDTH];
            if r >= split_r {
                row[c0..=c1].fill(second);
            } else if split_c <= c1 {
                row[c0..split_c].fill(first);
                row[split_c..=c1].fill(second);
            } else {
                row[c0..=c1].fill(first);
            }
        }
    }
    // Clutter in front of everything: people, bags, small things, in this view alone.
    let clutter: Vec<Clutter> = (0..cfg.clutter_objects)
        .map(|j| {
            let (h, w) = (rng.random_range(80..400), rng.random_range(60..300));
            let (r0, c0) = (
                rng.random_range(0..HEIGHT - h),
                rng.random_range(0..WIDTH - w),
            );
            let depth: f64 = rng.random_range(1.0..4.0);
            let (rc, cc) = ((r0 + h / 2) as f64, (c0 + w / 2) as f64);
            Clutter {
                id: clutter_id(cfg, view, j),
                rows: r0..r0 + h,
                cols: c0..c0 + w,
                centre: [(cc - CX) / FX * depth, (rc - CY) / FY * depth, depth],
            }
        })
        .collect();
    for c in &clutter {
        for r in c.rows.clone() {
            mask[r * WIDTH + c.cols.start..r * WIDTH + c.cols.end].fill(c.id);
        }
    }
    let noise = cfg.view_noise;
    let mut objects = Vec::new();
    let mut relative = Vec::new();
    let sources = std::iter::once((
        0u16,
        &room.walls,
        [room.size[0] / 2.0, room.size[1] / 2.0, room.size[2] / 2.0],
    ))
    .chain(room.objects.iter().map(|o| (o.id, &o.keypoints, o.centre)));
    for (id, keypoints, centre) in sources {
        // The object as the detector reports it: one piece, or two when it was split.
        let ids = if id == 0 { [0, 0] } else { [id, id + SPLIT_ID] };
        let mut pieces: [(RawObject, [f64; 3]); 2] = ids.map(|i| {
            (
                RawObject {
                    id: i.to_string(),
                    points: Vec::new(),
                    descs: Vec::new(),
                },
                [0.0; 3],
            )
        });
        for kp in keypoints {
            let c = cam.to_camera(kp.pos);
            let Some((row, col)) = cam.project(c) else {
                continue;
            };
            let (row, col) = (
                row.round().min(HEIGHT as f64 - 1.0),
                col.round().min(WIDTH as f64 - 1.0),
            );
            let seen = mask[row as usize * WIDTH + col as usize];
            let Some(piece) = ids.iter().position(|&i| i == seen) else {
                continue;
            };
            let keep = if cfg.detail_distance > 0.0 {
                (1.0 - cfg.dropout) * (cfg.detail_distance / c[2]).min(1.0)
            } else {
                1.0 - cfg.dropout
            };
            if rng.random_range(0.0..1.0) >= keep {
                continue;
            }
            let (o, sum) = &mut pieces[piece];
            o.points.push([row as f32, col as f32]);
            o.descs.extend(descriptor(rng, &kp.desc, noise));
            (0..3).for_each(|a| sum[a] += c[a]);
        }
        let split = !pieces[1].0.points.is_empty() && id != 0;
        for (k, (o, sum)) in pieces.into_iter().enumerate() {
            if o.points.is_empty() || (id == 0 && k == 1) {
                continue;
            }
            // A split piece's centre is its keypoints' mean; a whole object's is the box's.
            relative.push(if split {
                let n = o.points.len() as f64;
                sum.map(|x| x / n)
            } else {
                cam.to_camera(centre)
            });
            objects.push(o);
        }
    }
    for c in &clutter {
        let mut o = RawObject {
            id: c.id.to_string(),
            points: Vec::new(),
            descs: Vec::new(),
        };
        let n = rng.random_range(cfg.clutter_keypoints / 2..=cfg.clutter_keypoints);
        for _ in 0..n {
            let (row, col) = (
                rng.random_range(c.rows.clone()),
                rng.random_range(c.cols.clone()),
            );
            if mask[row * WIDTH + col] != c.id || rng.random_range(0.0..1.0) < cfg.dropout {
                continue;
            }
            let category = &vocab.words[rng.random_range(0..vocab.words.len())];
            let word = &category[rng.random_range(0..category.len())];
            o.points.push([row as f32, col as f32]);
            o.descs
                .extend(descriptor(rng, word, cfg.instance_noise + cfg.view_noise));
        }
        if !o.points.is_empty() {
            objects.push(o);
            relative.push(c.centre);
        }
    }
    View {
        mask,
        objects,
        relative,
    }
}

/// What was generated: where, and which scenes are for training, testing and validation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct World {
    /// The configuration it was generated from.
    pub config: WorldConfig,
    pub(crate) dataset: String,
    /// The training buildings.
    pub train_scenes: Vec<String>,
    /// The test buildings.
    pub test_scenes: Vec<String>,
    /// Absent from worlds written before validation buildings existed.
    #[serde(default)]
    pub val_scenes: Vec<String>,
}

impl World {
    /// Whether this world is the one `config` generates, with every building it names (a world
    /// written before `val_buildings` existed parses with the default's count but lacks them).
    pub fn is(&self, config: &WorldConfig) -> bool {
        self.config == *config
            && self.train_scenes.len() + self.test_scenes.len() + self.val_scenes.len()
                == config.buildings()
    }
}

/// Name of the dataset folder the generator writes under `database_raw/`.
pub(crate) const DATASET: &str = "synthetic";

/// Generate a world into `out` (the release's layout, the native cache under `out/cache`, and
/// `out/world.json`). Deterministic in `config.seed`. `progress` is called once per room.
pub fn generate(
    out: &Path,
    config: &WorldConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<World> {
    let (world, _) = generate_buildings(Some(out), config, progress)?;
    let json =
        serde_json::to_vec_pretty(&world).map_err(|e| DataError::invalid(out, e.to_string()))?;
    write_atomic(&out.join("world.json"), &json)?;
    Ok(world)
}

/// The world [`generate`] writes, in memory and nowhere else: its buildings' scenes in the
/// world's order (training, test, validation), equal to what its cache would load.
pub fn generate_in_memory(
    config: &WorldConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(World, Vec<SceneData>)> {
    generate_buildings(None, config, progress)
}

/// Every building, in parallel (each from its own seed, so identically): written under `out`
/// where there is one, kept in memory where not.
fn generate_buildings(
    out: Option<&Path>,
    config: &WorldConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(World, Vec<SceneData>)> {
    config.check()?;
    let total = config.buildings();
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let vocab = Vocabulary::new(&mut rng, config);
    let names: Vec<String> = (0..total).map(|b| config.building_name(b)).collect();
    let seeds: Vec<u64> = (0..total).map(|_| rng.random()).collect();
    let rooms_total = total * config.rooms_per_building;
    let done = std::sync::atomic::AtomicUsize::new(0);
    let workers = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(total);
    let results: Vec<Result<Vec<(usize, SceneData)>>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let (vocab, names, seeds, done) = (&vocab, &names, &seeds, &done);
                s.spawn(move || -> Result<Vec<(usize, SceneData)>> {
                    let mut kept = Vec::new();
                    for b in (w..total).step_by(workers) {
                        let queries = config.queries_of_building(b);
                        let scene =
                            building(out, config, vocab, &names[b], seeds[b], queries, &|| {
                                let n = done.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
                                progress(n, rooms_total);
                            })?;
                        kept.extend(scene.map(|s| (b, s)));
                    }
                    Ok(kept)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|_| {
                    Err(DataError::invalid(
                        out.unwrap_or(Path::new("(memory)")),
                        "a generator thread panicked",
                    ))
                })
            })
            .collect()
    });
    let mut scenes: Vec<(usize, SceneData)> = results
        .into_iter()
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .flatten()
        .collect();
    scenes.sort_by_key(|(b, _)| *b);
    let world = World {
        config: config.clone(),
        dataset: DATASET.into(),
        train_scenes: names[..config.train_buildings].to_vec(),
        test_scenes: names[config.train_buildings..config.train_buildings + config.test_buildings]
            .to_vec(),
        val_scenes: names[config.train_buildings + config.test_buildings..].to_vec(),
    };
    Ok((world, scenes.into_iter().map(|(_, s)| s).collect()))
}

/// Read `world.json` of a generated world.
pub fn read_world(dir: &Path) -> Result<World> {
    let path = dir.join("world.json");
    let bytes = std::fs::read(&path).map_err(|e| DataError::io(&path, e))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| DataError::invalid(&path, format!("not a world description: {e}")))
}

/// One building: written under `out` (returning nothing), or returned where there is none.
fn building(
    out: Option<&Path>,
    cfg: &WorldConfig,
    vocab: &Vocabulary,
    scene: &str,
    seed: u64,
    queries_per_room: usize,
    tick: &dyn Fn(),
) -> Result<Option<SceneData>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut counts = vec![0usize; ROOM_TYPES.len()];
    let mut rooms = Vec::new();
    let mut queries = Vec::new();
    let mut furnished: Vec<Vec<(usize, usize)>> = vec![Vec::new(); ROOM_TYPES.len()];
    for r in 0..cfg.rooms_per_building {
        // Every type once before any repeats; repeats get a suffix, as Reloc110's "office1".
        let kind = if r < ROOM_TYPES.len() {
            r
        } else {
            rng.random_range(0..ROOM_TYPES.len())
        };
        let name = match counts[kind] {
            0 => ROOM_TYPES[kind].0.to_string(),
            n => format!("{}{n}", ROOM_TYPES[kind].0),
        };
        counts[kind] += 1;
        // A repeated type may furnish the room as its namesake (a building's identical offices).
        let twin = counts[kind] > 1 && rng.random_range(0.0..1.0) < cfg.twin_rooms;
        let model = build_room(
            &mut rng,
            vocab,
            cfg,
            kind,
            twin.then(|| furnished[kind].as_slice()),
        );
        if counts[kind] == 1 {
            furnished[kind] = model.picks.clone();
        }
        let dir = out.map(|out| {
            out.join("database_raw")
                .join(DATASET)
                .join(scene)
                .join("rooms")
                .join(&name)
        });
        // Views that share a vantage stand near one spot of the room's.
        let spot = cfg
            .vantage
            .map(|j| (Camera::spot(&mut rng, &model, Stance::database(cfg)), j));
        let camera = |rng: &mut ChaCha8Rng, stance: Stance| match spot {
            Some((at, j)) => Camera::near(rng, &model, stance, at, j),
            None => Camera::random(rng, &model, stance),
        };
        let mut images = Vec::new();
        for id in 0..cfg.database_images as u32 {
            // Whoever builds the database photographs the room, not a wall: a view that shows
            // fewer than 5 objects is taken again (up to 20 times).
            let mut view = None;
            for _ in 0..20 {
                let cam = camera(&mut rng, Stance::database(cfg));
                let v = render(&mut rng, vocab, &model, &cam, cfg, id as usize);
                let enough = v.objects.len() >= 5;
                view = Some(v);
                if enough {
                    break;
                }
            }
            let Some(view) = view else { continue };
            if let Some(dir) = &dir {
                write_database_image(dir, id, &view)?;
            }
            images.push((
                id,
                ImageObjects {
                    name: format!("{name}/{id}"),
                    objects: regroup(&view),
                },
            ));
        }
        for q in 0..queries_per_room {
            let cam = camera(&mut rng, Stance::query(cfg));
            let view = render(&mut rng, vocab, &model, &cam, cfg, cfg.database_images + q);
            queries.push(QueryImage {
                room_key: format!("{DATASET}_{scene}_{name}"),
                image: ImageObjects {
                    name: format!("{name}/query/{q}_rgb.png"),
                    objects: view.objects,
                },
                relative_distance: view.relative,
            });
        }
        rooms.push(Room { name, images });
        tick();
    }
    rooms.sort_by(|a, b| a.name.cmp(&b.name));
    let scene_data = SceneData {
        dataset: DATASET.into(),
        scene: scene.into(),
        rooms,
        queries,
    };
    let Some(out) = out else {
        return Ok(Some(scene_data));
    };
    write_query_file(
        &out.join("data").join(format!("{scene}.pkl")),
        &scene_data.queries,
    )?;
    scene_data.save_cache(&cache_path(&out.join("cache"), scene))?;
    Ok(None)
}

/// The objects as the reader will regroup them from the files: sorted by instance id.
fn regroup(view: &View) -> Vec<RawObject> {
    let mut objects = view.objects.clone();
    objects.sort_by_key(|o| o.id.parse::<u16>().unwrap_or(0));
    objects
}

fn write_database_image(dir: &Path, id: u32, view: &View) -> Result<()> {
    let points: Vec<i64> = view
        .objects
        .iter()
        .flat_map(|o| o.points.iter().flat_map(|p| [p[0] as i64, p[1] as i64]))
        .collect();
    let descs: Vec<f32> = view
        .objects
        .iter()
        .flat_map(|o| o.descs.iter().copied())
        .collect();
    let n = points.len() / 2;
    let pkl = dumps(
        &Py::Dict(vec![
            (Py::Str("points".into()), TensorOut::i64(&points, &[n, 2])),
            (
                Py::Str("point_descs".into()),
                TensorOut::f32(&descs, &[n, DESC_DIM]),
            ),
        ]),
        4,
    );
    write_atomic(&dir.join("points").join(format!("{id}.pkl")), &pkl)?;
    let path = dir.join("raw_data").join(format!("{id}_instance-seg.png"));
    // Where the detector missed an object, the mask shows background (no keypoint is there).
    let mask: Vec<u16> = view
        .mask
        .iter()
        .map(|&v| if v == MISSED { 0 } else { v })
        .collect();
    write_mask_png(&path, &mask, WIDTH, HEIGHT)
}

/// A 16-bit grey PNG, written atomically.
pub fn write_mask_png(path: &Path, mask: &[u16], width: usize, height: usize) -> Result<()> {
    use image::ImageEncoder;
    let mut bytes = Vec::new();
    // The encoder takes native-endian samples and writes PNG's big-endian itself.
    let raw: Vec<u8> = mask.iter().flat_map(|v| v.to_ne_bytes()).collect();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut bytes,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(
        &raw,
        width as u32,
        height as u32,
        image::ExtendedColorType::L16,
    )
    .map_err(|e| DataError::invalid(path, format!("cannot encode the mask: {e}")))?;
    write_atomic(path, &bytes)
}

fn write_query_file(path: &Path, queries: &[QueryImage]) -> Result<()> {
    let image = |q: &QueryImage| {
        let o = &q.image.objects;
        Py::Dict(vec![
            (
                Py::Str("points".into()),
                Py::List(
                    o.iter()
                        .map(|o| TensorOut::f32(&o.points.concat(), &[o.points.len(), 2]))
                        .collect(),
                ),
            ),
            (
                Py::Str("descs".into()),
                Py::List(
                    o.iter()
                        .map(|o| TensorOut::f32(&o.descs, &[o.points.len(), DESC_DIM]))
                        .collect(),
                ),
            ),
            (
                Py::Str("relative_distance".into()),
                Py::List(
                    q.relative_distance
                        .iter()
                        .map(|r| TensorOut::f64(r, &[3]))
                        .collect(),
                ),
            ),
            (
                Py::Str("ids".into()),
                Py::List(o.iter().map(|o| Py::Str(o.id.clone())).collect()),
            ),
            (
                Py::Str("room_image_name".into()),
                Py::List(vec![
                    Py::Str(q.room_key.clone()),
                    Py::Str(q.image.name.clone()),
                ]),
            ),
        ])
    };
    // One query's pickle in memory at a time, through a temporary file and a rename.
    let mut tmp =
        crate::atomic::temp_beside(path, "", ".tmp").map_err(|(p, e)| DataError::io(&p, e))?;
    let written = {
        let mut out = std::io::BufWriter::new(tmp.as_file_mut());
        dump_dict_of_list(&mut out, "images", queries.len(), |i| image(&queries[i]), 4)
            .and_then(|()| std::io::Write::flush(&mut out))
    };
    written.map_err(|e| DataError::io(tmp.path(), e))?;
    crate::atomic::persist(tmp.into_temp_path(), path).map_err(|(p, e)| DataError::io(&p, e))
}

/// Where a world's cache lives.
pub fn cache_dir(world_dir: &Path) -> PathBuf {
    world_dir.join("cache")
}
