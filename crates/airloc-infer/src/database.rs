//! Room databases: K images per room encoded once, saved to one file, loaded again to answer
//! queries without the dataset (REFERENCE.md section 6).

use std::path::Path;
use std::sync::Arc;

use airloc_data::GEOMETRIC_FEATURES;
use airloc_data::assemble::MIN_OBJECTS_EXCLUSIVE;
use airloc_data::assemble::{self, Place};
use airloc_data::reloc::{DESC_DIM, ImageObjects, RawObject};
use airloc_data::scene::SceneData;
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::state::{Entry, StateDict};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::confidence::Calibration;
use crate::encoders::{Encoders, Fingerprints};
use crate::matching::ObjectIndex;
use crate::places::{PlaceSet, Wants};
use crate::{InferError, Result};

/// Metadata key of a database file's header.
pub(crate) const DATABASE_KEY: &str = "airloc.database";
/// Version written to the header. Version 2 keeps the images each room was made from (so that
/// a room can be re-encoded with an image more); version 1 files are read, their rooms fixed.
pub(crate) const DATABASE_VERSION: u32 = 2;

/// The database of one scene (building).
#[derive(Debug, Clone)]
pub struct SceneDatabase {
    /// The dataset it belongs to.
    pub dataset: String,
    /// The building's name.
    pub scene: String,
    /// Its rooms, each from its first K images.
    pub rooms: PlaceSet,
    /// Rooms left out (4 objects or fewer) with their object counts.
    pub skipped: Vec<(String, usize)>,
    /// NetVLAD room objects laid out for matching.
    pub index: ObjectIndex,
    /// GCN room objects laid out for matching, when the database has them.
    pub(crate) gcn_index: Option<ObjectIndex>,
    /// The images each room was made from, when kept (databases written to a file).
    pub sources: Option<Vec<Arc<Vec<ImageObjects>>>>,
}

/// Databases of one or more scenes, built with one set of weights and one K.
#[derive(Debug, Clone)]
pub struct RoomDatabase {
    /// Database images per room.
    pub k: usize,
    /// The weights it was built with.
    pub fingerprints: Fingerprints,
    /// What its rooms were encoded for (geometry embeddings, GCN objects).
    pub wants: Wants,
    /// One database per building.
    pub scenes: Vec<SceneDatabase>,
    /// The confidence models its answers are judged by (`airloc db build --calibration`), kept
    /// in the file.
    pub calibration: Option<Calibration>,
}

#[derive(Serialize, Deserialize)]
struct Header {
    version: u32,
    k: usize,
    fingerprints: Fingerprints,
    image_vlad: bool,
    gcn: bool,
    geometry: bool,
    scenes: Vec<SceneHeader>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    calibration: Option<Calibration>,
}

#[derive(Serialize, Deserialize)]
struct SceneHeader {
    dataset: String,
    scene: String,
    rooms: Vec<RoomHeader>,
    skipped: Vec<(String, usize)>,
}

#[derive(Serialize, Deserialize)]
struct RoomHeader {
    key: String,
    images: Vec<String>,
    objects: usize,
    /// Its objects' instance ids, in row order (absent from files that predate them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    object_ids: Option<Vec<String>>,
    /// Version 2: the room's images, their objects as (instance id, keypoints) in the order of
    /// the scene's `source_points` and `source_descs` rows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    sources: Option<Vec<SourceHeader>>,
}

#[derive(Serialize, Deserialize)]
struct SourceHeader {
    name: String,
    objects: Vec<(String, usize)>,
}

/// The images of database place `p` (its ids 0..K-1 in the scene).
fn room_images<'a>(scene: &'a SceneData, place: &Place) -> Result<Vec<&'a ImageObjects>> {
    let room = scene
        .rooms
        .iter()
        .find(|r| scene.room_key(&r.name) == place.room)
        .ok_or_else(|| InferError::Input(format!("room {} is not in its building", place.room)))?;
    place
        .sources
        .iter()
        .map(|&id| {
            room.images
                .iter()
                .find(|(i, _)| *i as usize == id)
                .map(|(_, img)| img)
                .ok_or_else(|| InferError::Input(format!("{}: image {id} is missing", place.room)))
        })
        .collect()
}

/// The rooms of a scene encoded, the images of each, and the rooms left out.
type Encoded<'a> = (PlaceSet, Vec<Vec<&'a ImageObjects>>, Vec<(String, usize)>);

/// The first `k` images of every room of `scene`, encoded, and the rooms left out.
fn encode_rooms<'a>(
    enc: &Encoders,
    scene: &'a SceneData,
    k: usize,
    wants: Wants,
) -> Result<Encoded<'a>> {
    if k == 0 {
        return Err(InferError::Input("K must be 1 or more".into()));
    }
    let split = assemble::database_of(scene, k)?;
    let images = split
        .places
        .iter()
        .map(|p| room_images(scene, p))
        .collect::<Result<Vec<_>>>()?;
    let vlad_images: &[Vec<&ImageObjects>] = if wants.image_vlad { &images } else { &[] };
    let rooms = PlaceSet::encode(enc, &split.places, vlad_images, wants)?;
    Ok((rooms, images, split.skipped))
}

/// One scene's database rooms at one K, encoded and not yet indexed: a building alone
/// ([`SceneDatabase::alone`]) or one of a pool ([`SceneDatabase::pool`]).
pub(crate) struct EncodedRooms {
    pub(crate) dataset: String,
    pub(crate) scene: String,
    pub(crate) rooms: PlaceSet,
    /// Rooms left out (4 objects or fewer) with their object counts.
    pub(crate) skipped: Vec<(String, usize)>,
}

impl EncodedRooms {
    /// Leave the rooms `keys` out (as if the building lacked them); refused where none is left.
    pub(crate) fn leave_out(&mut self, keys: &[String]) -> Result<()> {
        let keep: Vec<usize> = (0..self.rooms.len())
            .filter(|&r| !keys.contains(&self.rooms.keys[r]))
            .collect();
        if keep.len() == self.rooms.len() {
            return Ok(());
        }
        if keep.is_empty() {
            return Err(InferError::Input(format!(
                "leaving out the unknown rooms leaves building {} with no room to answer",
                self.scene
            )));
        }
        self.rooms = self.rooms.select(&keep)?;
        Ok(())
    }

    pub fn of(enc: &Encoders, scene: &SceneData, k: usize, wants: Wants) -> Result<Self> {
        let (rooms, _, skipped) = encode_rooms(enc, scene, k, wants)?;
        Ok(EncodedRooms {
            dataset: scene.dataset.clone(),
            scene: scene.scene.clone(),
            rooms,
            skipped,
        })
    }
}

/// A room made of `images` encoded as a database room, refused with 4 objects or fewer.
fn encode_room(
    enc: &Encoders,
    wants: Wants,
    key: &str,
    images: &[ImageObjects],
) -> Result<PlaceSet> {
    let refs: Vec<&ImageObjects> = images.iter().collect();
    let place = assemble::assemble_place(key, &refs, (0..images.len()).collect());
    let n = place.objects.len();
    if n <= MIN_OBJECTS_EXCLUSIVE {
        return Err(InferError::Input(format!(
            "room {key} would have {n} objects with more than 3 keypoints; a room needs {} or more",
            MIN_OBJECTS_EXCLUSIVE + 1
        )));
    }
    let vlad_images = if wants.image_vlad {
        vec![refs]
    } else {
        Vec::new()
    };
    PlaceSet::encode(enc, std::slice::from_ref(&place), &vlad_images, wants)
}

impl SceneDatabase {
    /// The first `k` images of every room of `scene`, encoded.
    pub fn build(enc: &Encoders, scene: &SceneData, k: usize, wants: Wants) -> Result<Self> {
        Ok(Self::alone(enc, EncodedRooms::of(enc, scene, k, wants)?))
    }

    /// [`SceneDatabase::build`], keeping each room's images (for a file that can be updated).
    pub(crate) fn build_keeping_images(
        enc: &Encoders,
        scene: &SceneData,
        k: usize,
        wants: Wants,
    ) -> Result<Self> {
        let (rooms, images, skipped) = encode_rooms(enc, scene, k, wants)?;
        let mut db = Self::indexed(
            scene.dataset.clone(),
            scene.scene.clone(),
            rooms,
            skipped,
            enc.device(),
        );
        db.sources = Some(
            images
                .into_iter()
                .map(|imgs| Arc::new(imgs.into_iter().cloned().collect()))
                .collect(),
        );
        Ok(db)
    }

    /// A building of one room, `key`, made of `images` (the room keys of a building are
    /// `<dataset>_<scene>_<room>`).
    pub fn of_room(
        enc: &Encoders,
        wants: Wants,
        dataset: &str,
        scene: &str,
        key: &str,
        images: Vec<ImageObjects>,
    ) -> Result<Self> {
        let rooms = encode_room(enc, wants, key, &images)?;
        let mut db = Self::indexed(
            dataset.to_string(),
            scene.to_string(),
            rooms,
            Vec::new(),
            enc.device(),
        );
        db.sources = Some(vec![Arc::new(images)]);
        Ok(db)
    }

    /// This building with room `key` made of its images and `image` (a new room at the end
    /// when there is none), the room encoded as `db build` encodes one and the building
    /// indexed again. Refused when the building's rooms were stored without their images.
    pub fn with_image(
        &self,
        enc: &Encoders,
        wants: Wants,
        key: &str,
        image: ImageObjects,
    ) -> Result<Self> {
        let sources = self.sources.as_ref().ok_or_else(|| {
            InferError::Input(format!(
                "building {} was stored without its rooms' images (a version 1 database): rebuild it with `airloc db build` to add images",
                self.scene
            ))
        })?;
        let at = self.room_index(key);
        let mut images: Vec<ImageObjects> = at.map(|p| sources[p].to_vec()).unwrap_or_default();
        images.push(image);
        let room = encode_room(enc, wants, key, &images)?;
        let n = self.rooms.len();
        let mut sources = sources.clone();
        let parts = match at {
            Some(p) => {
                sources[p] = Arc::new(images);
                [
                    (p > 0).then(|| self.rooms.range(0..p)),
                    Some(room),
                    (p + 1 < n).then(|| self.rooms.range(p + 1..n)),
                ]
            }
            None => {
                sources.push(Arc::new(images));
                [(n > 0).then(|| self.rooms.range(0..n)), Some(room), None]
            }
        };
        let rooms = PlaceSet::concat(parts.into_iter().flatten().collect())?;
        let skipped = self
            .skipped
            .iter()
            .filter(|(k, _)| k != key)
            .cloned()
            .collect();
        let mut db = Self::indexed(
            self.dataset.clone(),
            self.scene.clone(),
            rooms,
            skipped,
            enc.device(),
        );
        db.sources = Some(sources);
        Ok(db)
    }

    /// This building without room `key`; `None` when it was the building's last room.
    pub fn without_room(&self, key: &str, device: &Device) -> Result<Option<Self>> {
        let p = self.room_index(key).ok_or_else(|| {
            InferError::Input(format!("building {} has no room {key}", self.scene))
        })?;
        let n = self.rooms.len();
        let parts: Vec<PlaceSet> = [
            (p > 0).then(|| self.rooms.range(0..p)),
            (p + 1 < n).then(|| self.rooms.range(p + 1..n)),
        ]
        .into_iter()
        .flatten()
        .collect();
        if parts.is_empty() {
            return Ok(None);
        }
        let rooms = PlaceSet::concat(parts)?;
        let mut db = Self::indexed(
            self.dataset.clone(),
            self.scene.clone(),
            rooms,
            self.skipped.clone(),
            device,
        );
        db.sources = self.sources.as_ref().map(|s| {
            let mut s = s.clone();
            s.remove(p);
            s
        });
        Ok(Some(db))
    }

    /// The rooms of `parts` (one scene's each, encoded apart) as one list, indexed once: the list
    /// the release scores a query against (REFERENCE.md section 7), with no two scenes in memory
    /// at once. Its scene is the scenes' names joined by `+`.
    pub(crate) fn pool(enc: &Encoders, parts: Vec<EncodedRooms>) -> Result<Self> {
        let name = |f: &dyn Fn(&EncodedRooms) -> &str| {
            let mut names: Vec<&str> = parts.iter().map(f).collect();
            names.dedup();
            names.join("+")
        };
        let (dataset, scene) = (name(&|p| &p.dataset), name(&|p| &p.scene));
        let (mut sets, mut skipped) = (Vec::new(), Vec::new());
        for p in parts {
            sets.push(p.rooms);
            skipped.extend(p.skipped);
        }
        Ok(Self::indexed(
            dataset,
            scene,
            PlaceSet::concat(sets)?,
            skipped,
            enc.device(),
        ))
    }

    /// The database of one scene's encoded rooms: [`SceneDatabase::build`] of its scene.
    pub(crate) fn alone(enc: &Encoders, part: EncodedRooms) -> Self {
        Self::indexed(
            part.dataset,
            part.scene,
            part.rooms,
            part.skipped,
            enc.device(),
        )
    }

    /// A database from places assembled elsewhere (the benchmarks' synthetic buildings).
    #[cfg(any(test, feature = "bench"))]
    pub(crate) fn from_places(
        enc: &Encoders,
        dataset: &str,
        scene: &str,
        places: &[Place],
        images: &[Vec<&ImageObjects>],
        wants: Wants,
    ) -> Result<Self> {
        let rooms = PlaceSet::encode(enc, places, images, wants)?;
        Ok(Self::indexed(
            dataset.to_string(),
            scene.to_string(),
            rooms,
            Vec::new(),
            enc.device(),
        ))
    }

    fn indexed(
        dataset: String,
        scene: String,
        rooms: PlaceSet,
        skipped: Vec<(String, usize)>,
        device: &Device,
    ) -> Self {
        let index = ObjectIndex::new(rooms.objects.clone(), &rooms.offsets, device);
        Self::with_index(dataset, scene, rooms, skipped, index, device)
    }

    fn with_index(
        dataset: String,
        scene: String,
        rooms: PlaceSet,
        skipped: Vec<(String, usize)>,
        index: ObjectIndex,
        device: &Device,
    ) -> Self {
        let gcn_index = rooms
            .gcn
            .clone()
            .map(|g| ObjectIndex::new(g, &rooms.offsets, device));
        SceneDatabase {
            dataset,
            scene,
            rooms,
            skipped,
            index,
            gcn_index,
            sources: None,
        }
    }

    /// The key of room `room` of this building: `<dataset>_<scene>_<room>`, as
    /// [`SceneData::room_key`] makes it.
    pub fn room_key(&self, room: &str) -> String {
        format!("{}_{}_{room}", self.dataset, self.scene)
    }

    /// The room's name in a key [`SceneDatabase::room_key`] made (the key itself otherwise).
    pub fn room_name<'a>(&self, key: &'a str) -> &'a str {
        key.strip_prefix(&self.room_key("")).unwrap_or(key)
    }

    /// Index of the room with key `key`.
    pub fn room_index(&self, key: &str) -> Option<usize> {
        self.rooms.keys.iter().position(|k| k == key)
    }
}

impl RoomDatabase {
    /// Databases of `scenes` from their first `k` images per room.
    pub fn build(enc: &Encoders, scenes: &[SceneData], k: usize, wants: Wants) -> Result<Self> {
        Self::build_with_progress(enc, scenes, k, wants, &|_, _| {})
    }

    /// [`RoomDatabase::build`], calling `progress(scenes done, scenes)` after each scene.
    pub fn build_with_progress(
        enc: &Encoders,
        scenes: &[SceneData],
        k: usize,
        wants: Wants,
        progress: &dyn Fn(usize, usize),
    ) -> Result<Self> {
        let scenes = scenes
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let db = SceneDatabase::build_keeping_images(enc, s, k, wants);
                progress(i + 1, scenes.len());
                db
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(RoomDatabase {
            k,
            fingerprints: enc.fingerprints().clone(),
            wants,
            scenes,
            calibration: None,
        })
    }

    /// The first way `self` differs from `other`, if any: K, contents, and per scene the room
    /// keys, images, offsets, left-out rooms, source images, features and every tensor, to the
    /// bit. What a reader of the file would see; fingerprints are left to
    /// [`RoomDatabase::check_encoders`].
    pub fn difference(&self, other: &RoomDatabase) -> Option<String> {
        fn bits(t: Option<&Tensor<2>>) -> Option<Vec<u32>> {
            t.map(|t| to_vec(t.clone()).iter().map(|x| x.to_bits()).collect())
        }
        if (self.k, self.wants) != (other.k, other.wants) {
            return Some(format!(
                "K {} and {:?} against K {} and {:?}",
                self.k, self.wants, other.k, other.wants
            ));
        }
        if self.calibration != other.calibration {
            return Some("the calibrations differ".into());
        }
        if self.scenes.len() != other.scenes.len() {
            return Some(format!(
                "{} buildings against {}",
                self.scenes.len(),
                other.scenes.len()
            ));
        }
        for (a, b) in self.scenes.iter().zip(&other.scenes) {
            let (x, y) = (&a.rooms, &b.rooms);
            let differs = [
                ("building", (&a.dataset, &a.scene) != (&b.dataset, &b.scene)),
                ("room keys", x.keys != y.keys),
                ("images", x.images != y.images),
                ("offsets", x.offsets != y.offsets),
                ("object ids", x.object_ids != y.object_ids),
                ("left-out rooms", a.skipped != b.skipped),
                ("source images", a.sources != b.sources),
                (
                    "features",
                    x.features
                        .iter()
                        .map(|v| v.to_bits())
                        .ne(y.features.iter().map(|v| v.to_bits())),
                ),
                ("objects", bits(Some(&x.objects)) != bits(Some(&y.objects))),
                (
                    "geometry",
                    bits(x.geometry.as_ref()) != bits(y.geometry.as_ref()),
                ),
                (
                    "image VLADs",
                    bits(x.image_vlad.as_ref()) != bits(y.image_vlad.as_ref()),
                ),
                ("GCN rows", bits(x.gcn.as_ref()) != bits(y.gcn.as_ref())),
            ];
            if let Some((what, _)) = differs.iter().find(|d| d.1) {
                let rooms = if x.keys == y.keys {
                    format!("the same {} rooms", x.len())
                } else {
                    format!("rooms {:?} against {:?}", x.keys, y.keys)
                };
                return Some(format!("building {}: {what} differ ({rooms})", a.scene));
            }
        }
        None
    }

    /// Rooms kept over all scenes.
    pub fn room_count(&self) -> usize {
        self.scenes.iter().map(|s| s.rooms.len()).sum()
    }

    /// Refuse `enc` unless it holds the weights this database was built with (and those a
    /// method needs).
    pub fn check_encoders(&self, enc: &Encoders, source: &Path) -> Result<()> {
        let theirs = enc.fingerprints().modules();
        for ((what, a, af), (_, b, bf)) in self.fingerprints.modules().into_iter().zip(theirs) {
            if let (Some(x), Some(y)) = (a, b)
                && x != y
            {
                return Err(InferError::database(
                    source,
                    format!(
                        "built with {what} weights {} but the given {what} weights are {}: rebuild the database or pass the weights it was built with",
                        Fingerprints::named(a, af),
                        Fingerprints::named(b, bf)
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Write the database (safetensors with a JSON header in its metadata), atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut state = StateDict::new(path);
        let mut scenes = Vec::new();
        for s in &self.scenes {
            let r = &s.rooms;
            let put = |state: &mut StateDict, name: &str, t: &Tensor<2>| {
                state.insert(format!("{}/{name}", s.scene), t.clone());
            };
            put(&mut state, "objects", &r.objects);
            let o = r.offsets[r.offsets.len() - 1];
            state.tensors.insert(
                format!("{}/features", s.scene),
                Entry {
                    shape: vec![o, GEOMETRIC_FEATURES],
                    data: r.features.clone(),
                },
            );
            if let Some(g) = &r.geometry {
                put(&mut state, "geometry", g);
            }
            if let Some(g) = &r.image_vlad {
                put(&mut state, "image_vlad", g);
            }
            if let Some(g) = &r.gcn {
                put(&mut state, "gcn", g);
            }
            let mut sources = s
                .sources
                .as_ref()
                .map(|rooms| put_sources(&mut state, &s.scene, rooms).into_iter());
            scenes.push(SceneHeader {
                dataset: s.dataset.clone(),
                scene: s.scene.clone(),
                rooms: (0..r.len())
                    .map(|p| RoomHeader {
                        key: r.keys[p].clone(),
                        images: r.images[p].clone(),
                        objects: r.object_count(p),
                        object_ids: Some(r.object_ids[r.offsets[p]..r.offsets[p + 1]].to_vec()),
                        sources: sources.as_mut().and_then(Iterator::next),
                    })
                    .collect(),
                skipped: s.skipped.clone(),
            });
        }
        let header = Header {
            version: DATABASE_VERSION,
            k: self.k,
            fingerprints: self.fingerprints.clone(),
            image_vlad: self.wants.image_vlad,
            gcn: self.wants.gcn,
            geometry: self.wants.geometry,
            scenes,
            calibration: self.calibration.clone(),
        };
        let json = serde_json::to_string(&header)
            .map_err(|e| InferError::database(path, format!("cannot write the header: {e}")))?;
        state.metadata.insert(DATABASE_KEY.into(), json);
        Ok(state.save_safetensors(path)?)
    }

    /// Read a database written by [`RoomDatabase::save`].
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let mut state = StateDict::load(path)?;
        let json = state.metadata.get(DATABASE_KEY).ok_or_else(|| {
            InferError::database(
                path,
                format!("not a room database: its metadata has no `{DATABASE_KEY}` (build one with `airloc db build`)"),
            )
        })?;
        let header: Header = serde_json::from_str(json)
            .map_err(|e| InferError::database(path, format!("metadata `{DATABASE_KEY}`: {e}")))?;
        if !(1..=DATABASE_VERSION).contains(&header.version) {
            return Err(InferError::database(
                path,
                format!(
                    "database version {} (this build reads versions 1 to {DATABASE_VERSION}): rebuild it",
                    header.version
                ),
            ));
        }
        let mut scenes = Vec::new();
        for s in header.scenes {
            let objects: usize = s.rooms.iter().map(|r| r.objects).sum();
            let n = s.rooms.len();
            // Each tensor's data moves out of the file's dict: nothing database-sized is copied.
            let mut take = |name: &str, rows: usize| -> Result<(Vec<f32>, [usize; 2])> {
                let key = format!("{}/{name}", s.scene);
                let e = state
                    .tensors
                    .remove(&key)
                    .ok_or_else(|| InferError::database(path, format!("missing tensor `{key}`")))?;
                match e.shape[..] {
                    [r, d] if r == rows => Ok((e.data, [r, d])),
                    _ => Err(InferError::database(
                        path,
                        format!(
                            "tensor `{key}` has shape {:?}, expected {rows} rows as the header lists",
                            e.shape
                        ),
                    )),
                }
            };
            let mut tensor = |name: &str, rows: usize| -> Result<Tensor<2>> {
                let (data, shape) = take(name, rows)?;
                Ok(tensor_from(data, shape, device))
            };
            let features = to_vec(tensor("features", objects)?);
            let mut offsets = vec![0];
            for r in &s.rooms {
                offsets.push(offsets[offsets.len() - 1] + r.objects);
            }
            let geometry = header.geometry.then(|| tensor("geometry", n)).transpose()?;
            let image_vlad = header
                .image_vlad
                .then(|| tensor("image_vlad", n))
                .transpose()?;
            let gcn = header.gcn.then(|| tensor("gcn", objects)).transpose()?;
            let sources = read_sources(path, &s, &mut take)?;
            let (object_rows, shape) = take("objects", objects)?;
            let index = ObjectIndex::from_rows(&object_rows, shape[1], &offsets, device);
            let mut object_ids = Vec::with_capacity(objects);
            for r in &s.rooms {
                match &r.object_ids {
                    Some(ids) if ids.len() == r.objects => object_ids.extend(ids.iter().cloned()),
                    Some(ids) => {
                        return Err(InferError::database(
                            path,
                            format!(
                                "room {}: {} object ids for {} objects",
                                r.key,
                                ids.len(),
                                r.objects
                            ),
                        ));
                    }
                    None => object_ids.extend((0..r.objects).map(|_| String::new())),
                }
            }
            let rooms = PlaceSet {
                object_ids,
                keys: s.rooms.iter().map(|r| r.key.clone()).collect(),
                images: s.rooms.iter().map(|r| r.images.clone()).collect(),
                offsets,
                objects: tensor_from(object_rows, shape, device),
                features,
                geometry,
                image_vlad,
                gcn,
            };
            let mut scene =
                SceneDatabase::with_index(s.dataset, s.scene, rooms, s.skipped, index, device);
            scene.sources = sources;
            scenes.push(scene);
        }
        Ok(RoomDatabase {
            k: header.k,
            fingerprints: header.fingerprints,
            wants: Wants {
                geometry: header.geometry,
                image_vlad: header.image_vlad,
                gcn: header.gcn,
            },
            scenes,
            calibration: header
                .calibration
                .map(|c| c.check(&path.display().to_string()).map(|()| c))
                .transpose()?,
        })
    }
}

/// Write the rooms' images of `scene` as its `source_points` and `source_descs` rows; each
/// room's header entries, in that order.
fn put_sources(
    state: &mut StateDict,
    scene: &str,
    rooms: &[Arc<Vec<ImageObjects>>],
) -> Vec<Vec<SourceHeader>> {
    let (mut points, mut descs) = (Vec::new(), Vec::new());
    let headers = rooms
        .iter()
        .map(|room| {
            room.iter()
                .map(|img| {
                    for o in &img.objects {
                        points.extend(o.points.iter().flatten());
                        descs.extend_from_slice(&o.descs);
                    }
                    SourceHeader {
                        name: img.name.clone(),
                        objects: img
                            .objects
                            .iter()
                            .map(|o| (o.id.clone(), o.points.len()))
                            .collect(),
                    }
                })
                .collect()
        })
        .collect();
    let n = points.len() / 2;
    if n > 0 {
        for (name, data, width) in [
            ("source_points", points, 2),
            ("source_descs", descs, DESC_DIM),
        ] {
            state.tensors.insert(
                format!("{scene}/{name}"),
                Entry {
                    shape: vec![n, width],
                    data,
                },
            );
        }
    }
    headers
}

/// The rooms' images of a scene as its header lists them and its `source_*` tensors hold
/// them; `None` when the header lists none (a version 1 file).
fn read_sources(
    path: &Path,
    s: &SceneHeader,
    take: &mut dyn FnMut(&str, usize) -> Result<(Vec<f32>, [usize; 2])>,
) -> Result<Option<Vec<Arc<Vec<ImageObjects>>>>> {
    let Some(rooms) = s
        .rooms
        .iter()
        .map(|r| r.sources.as_ref())
        .collect::<Option<Vec<_>>>()
    else {
        return Ok(None);
    };
    let total: usize = rooms
        .iter()
        .flat_map(|r| r.iter())
        .flat_map(|i| &i.objects)
        .map(|o| o.1)
        .sum();
    let (points, descs) = if total > 0 {
        let (p, ps) = take("source_points", total)?;
        let (d, ds) = take("source_descs", total)?;
        if ps[1] != 2 || ds[1] != DESC_DIM {
            return Err(InferError::database(
                path,
                format!(
                    "building {}: source tensors are {ps:?} and {ds:?}, expected [{total}, 2] and [{total}, {DESC_DIM}]",
                    s.scene
                ),
            ));
        }
        (p, d)
    } else {
        (Vec::new(), Vec::new())
    };
    let mut at = 0;
    let out = rooms
        .into_iter()
        .map(|images| {
            Arc::new(
                images
                    .iter()
                    .map(|img| ImageObjects {
                        name: img.name.clone(),
                        objects: img
                            .objects
                            .iter()
                            .map(|(id, n)| {
                                let o = RawObject {
                                    id: id.clone(),
                                    points: points[2 * at..2 * (at + n)]
                                        .chunks_exact(2)
                                        .map(|c| [c[0], c[1]])
                                        .collect(),
                                    descs: descs[DESC_DIM * at..DESC_DIM * (at + n)].to_vec(),
                                };
                                at += n;
                                o
                            })
                            .collect(),
                    })
                    .collect(),
            )
        })
        .collect();
    Ok(Some(out))
}

/// Queries of one scene, encoded.
#[derive(Debug, Clone)]
pub(crate) struct QuerySet {
    pub(crate) places: PlaceSet,
    /// Queries left out (4 objects or fewer) with their object counts.
    pub(crate) skipped: Vec<(String, usize)>,
    /// Time spent on the node encoding (NetVLAD of every query object).
    pub(crate) node_encoding: std::time::Duration,
}

impl QuerySet {
    /// The queries of `scene` (one image each, or pairs) whose first image is one of `which`, with
    /// what `wants` adds: a scene's
    /// queries a chunk at a time, each query as it is in the whole set.
    pub(crate) fn build_range(
        enc: &Encoders,
        scene: &SceneData,
        per_query: usize,
        wants: Wants,
        which: std::ops::Range<usize>,
    ) -> Result<QuerySet> {
        let split = assemble::queries_in(&scene.queries, per_query, which)?;
        let images: Vec<Vec<&ImageObjects>> = if wants.image_vlad {
            split
                .places
                .iter()
                .map(|p| p.sources.iter().map(|&i| &scene.queries[i].image).collect())
                .collect()
        } else {
            Vec::new()
        };
        Self::encode(enc, split, &images, wants)
    }

    /// [`QuerySet::build_range`] that moves the queries' descriptors out of `scene` rather than
    /// copying them (unless `wants` needs the whole images): the queries of `which` and their
    /// partners are left without objects.
    pub(crate) fn build_range_taking(
        enc: &Encoders,
        scene: &mut SceneData,
        per_query: usize,
        wants: Wants,
        which: std::ops::Range<usize>,
    ) -> Result<QuerySet> {
        if wants.image_vlad {
            return Self::build_range(enc, scene, per_query, wants, which);
        }
        let split = assemble::queries_in_taking(&mut scene.queries, per_query, which)?;
        Self::encode(enc, split, &[], wants)
    }

    /// The node encoding of `split`'s places, timed, with what `wants` adds (`images`: each
    /// place's whole images, where `wants` asks for their vectors).
    fn encode(
        enc: &Encoders,
        split: assemble::Split,
        images: &[Vec<&ImageObjects>],
        wants: Wants,
    ) -> Result<QuerySet> {
        let start = std::time::Instant::now();
        let mut places = PlaceSet::encode_objects(enc, &split.places)?;
        // Reading one value back waits for the device to finish.
        let _ = to_vec(
            places
                .objects
                .clone()
                .slice([0..places.objects.dims()[0].min(1), 0..1]),
        );
        let node_encoding = start.elapsed();
        places.add(enc, &split.places, images, wants)?;
        Ok(QuerySet {
            places,
            skipped: split.skipped,
            node_encoding,
        })
    }
}
