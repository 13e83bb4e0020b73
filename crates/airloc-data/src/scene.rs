//! A whole scene in memory, read from the release's layout or from the native cache.
//!
//! The native cache is one safetensors file per scene, `<dir>/<scene>.safetensors`:
//!
//! | tensor | shape | what |
//! |---|---|---|
//! | `points` | `P x 2` f32 | keypoint (row, col), every object of every image back to back |
//! | `descs` | `P x 256` f32 | their descriptors |
//! | `object_offsets` | `O + 1` i64 | where each object's keypoints start in `points` |
//! | `image_offsets` | `I + 1` i64 | where each image's objects start |
//! | `relative_distance` | `O x 3` f64 | the query files' per-instance field (zero for database images) |
//!
//! and in the metadata one key, `airloc.cache`, a JSON header: `version`, `dataset`, `scene`,
//! `images` (a list of `{kind, room, name, id}`) and `object_ids` (a list of strings). Loading maps the
//! file and copies each tensor once: memory bandwidth, not parsing, bounds it.

use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{first_non_finite, first_non_finite_f32, non_finite};
use crate::reloc::{self, DESC_DIM, ImageObjects, QueryImage, RawObject};
use crate::{DataError, Result};

/// Version written to `airloc.cache`.
pub(crate) const CACHE_VERSION: &str = "1";

/// Whether loading a scene reads its keypoints' descriptors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Descriptors {
    /// Read them.
    Load,
    /// Keypoints and instance ids only (objects' `descs` empty).
    Skip,
}

/// Which images of a scene loading reads: evaluation holds a building's database images while
/// it encodes them, then its query images while it scores them, never both.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Part {
    /// Every image.
    #[default]
    Whole,
    /// The database rooms (`queries` empty).
    Rooms,
    /// The query images (`rooms` empty).
    Queries,
}

impl Part {
    fn reads(self, kind: &str) -> bool {
        match self {
            Part::Whole => true,
            Part::Rooms => kind == "db",
            Part::Queries => kind == "query",
        }
    }
}

/// One database room with its images by id.
#[derive(Debug, Clone, PartialEq)]
pub struct Room {
    /// Its name (`livingroom`).
    pub name: String,
    /// `(image id, objects)`, ascending ids.
    pub images: Vec<(u32, ImageObjects)>,
}

/// A scene: its database rooms and its query images.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneData {
    /// The dataset it belongs to (`mp3d`, `synthetic`).
    pub dataset: String,
    /// The building's name.
    pub scene: String,
    /// Its database rooms, by name.
    pub rooms: Vec<Room>,
    /// Its query images, in the file's order.
    pub queries: Vec<QueryImage>,
}

/// The metadata key holding the cache's header.
const CACHE_KEY: &str = "airloc.cache";

#[derive(Deserialize)]
struct CacheHeader {
    version: String,
    dataset: String,
    scene: String,
    images: Vec<ImageMeta>,
    object_ids: Vec<String>,
}

#[derive(Serialize, Deserialize)]
struct ImageMeta {
    kind: String,
    room: String,
    name: String,
    id: u32,
}

impl SceneData {
    /// `<dataset>_<scene>_<room>`.
    pub fn room_key(&self, room: &str) -> String {
        format!("{}_{}_{}", self.dataset, self.scene, room)
    }

    /// Free every object's descriptors (what [`Descriptors::Skip`] would have loaded).
    pub fn forget_descriptors(&mut self) {
        let images = self
            .rooms
            .iter_mut()
            .flat_map(|r| r.images.iter_mut().map(|(_, i)| i));
        for img in images.chain(self.queries.iter_mut().map(|q| &mut q.image)) {
            img.objects.iter_mut().for_each(|o| o.descs = Vec::new());
        }
    }

    /// The same scene with only the first `n` query images of each room (in file order).
    pub fn with_queries_per_room(&self, n: usize) -> SceneData {
        let first = first_of_each_room(&self.queries, n);
        let queries = self
            .queries
            .iter()
            .zip(first)
            .filter_map(|(q, keep)| keep.then(|| q.clone()))
            .collect();
        SceneData {
            dataset: self.dataset.clone(),
            scene: self.scene.clone(),
            rooms: self.rooms.clone(),
            queries,
        }
    }

    /// Read every database image and the query file of `scene` from the release's layout.
    /// A scene without `data/<scene>.pkl` has no queries.
    pub fn read_release(root: &Path, scene: &str) -> Result<SceneData> {
        let mut s = Self::read_rooms(root, scene, None)?;
        let qpath = root.join("data").join(format!("{scene}.pkl"));
        if qpath.exists() {
            s.queries = reloc::read_query_file(&qpath)?;
        }
        Ok(s)
    }

    /// Read only images 0..k-1 of every room (no queries); a missing one is an error naming it.
    pub(crate) fn read_database(root: &Path, scene: &str, k: usize) -> Result<SceneData> {
        Self::read_rooms(root, scene, Some(k))
    }

    fn read_rooms(root: &Path, scene: &str, first: Option<usize>) -> Result<SceneData> {
        let dataset = reloc::dataset_of(root, scene)?;
        let rooms_dir = root
            .join("database_raw")
            .join(&dataset)
            .join(scene)
            .join("rooms");
        let mut rooms = Vec::new();
        for name in reloc::subdirs(&rooms_dir)? {
            let dir = rooms_dir.join(&name);
            let have = reloc::room_image_ids(&dir)?;
            let ids: Vec<u32> = match first {
                // Every image of the room: numbered 0..n-1 by the masks and the points files
                // together, so an image with one of its two files missing is named, not skipped.
                None => {
                    let masks = reloc::room_mask_ids(&dir)?;
                    let n: u32 = have.iter().chain(&masks).max().map_or(0, |m| m + 1);
                    if let Some(id) = (0..n).find(|id| !have.contains(id)) {
                        return Err(DataError::invalid(
                            &dir.join("points").join(format!("{id}.pkl")),
                            format!(
                                "missing: room `{name}` has images up to {} (its masks and points files are numbered 0..{})",
                                n - 1,
                                n - 1
                            ),
                        ));
                    }
                    (0..n).collect()
                }
                Some(k) => {
                    if let Some(id) = (0..k as u32).find(|id| !have.contains(id)) {
                        return Err(DataError::invalid(
                            &dir.join("points").join(format!("{id}.pkl")),
                            format!(
                                "a database of K = {k} needs images 0..{} of room `{name}`; this one is missing",
                                k - 1
                            ),
                        ));
                    }
                    (0..k as u32).collect()
                }
            };
            let images = ids
                .into_iter()
                .map(|id| Ok((id, reloc::read_database_image(&dir, id)?)))
                .collect::<Result<Vec<_>>>()?;
            rooms.push(Room { name, images });
        }
        Ok(SceneData {
            dataset,
            scene: scene.to_string(),
            rooms,
            queries: Vec::new(),
        })
    }

    /// Images, database first, with their metadata.
    fn images(&self) -> Vec<(ImageMeta, &ImageObjects, Option<&[[f64; 3]]>)> {
        let mut out = Vec::new();
        for room in &self.rooms {
            for (id, image) in &room.images {
                out.push((
                    ImageMeta {
                        kind: "db".into(),
                        room: room.name.clone(),
                        name: image.name.clone(),
                        id: *id,
                    },
                    image,
                    None,
                ));
            }
        }
        for (i, q) in self.queries.iter().enumerate() {
            out.push((
                ImageMeta {
                    kind: "query".into(),
                    room: q.room_key.clone(),
                    name: q.image.name.clone(),
                    id: i as u32,
                },
                &q.image,
                Some(q.relative_distance.as_slice()),
            ));
        }
        out
    }

    /// Write the native cache file, atomically (a temporary file, then a rename).
    pub fn save_cache(&self, path: &Path) -> Result<()> {
        let mut w = CacheWriter::new(path, &self.dataset, &self.scene)?;
        for (meta, image, distances) in self.images() {
            w.add(meta, image, distances)?;
        }
        w.finish()
    }

    /// Import `scene` from the release's layout into the cache file `path` with the query file
    /// streamed (see `reloc::for_each_query`): memory holds the database images and a batch
    /// of queries, never the scene's queries whole. Returns the number of query images.
    pub fn import_release(root: &Path, scene: &str, path: &Path) -> Result<usize> {
        let s = Self::read_rooms(root, scene, None)?;
        let mut w = CacheWriter::new(path, &s.dataset, &s.scene)?;
        for (meta, image, distances) in s.images() {
            w.add(meta, image, distances)?;
        }
        let qpath = root.join("data").join(format!("{scene}.pkl"));
        let mut n = 0;
        if qpath.exists() {
            reloc::for_each_query(&qpath, |q| {
                let meta = ImageMeta {
                    kind: "query".into(),
                    room: q.room_key.clone(),
                    name: q.image.name.clone(),
                    id: n as u32,
                };
                n += 1;
                w.add(meta, &q.image, Some(&q.relative_distance))
            })?;
        }
        w.finish()?;
        Ok(n)
    }

    /// Load a native cache file written by [`SceneData::save_cache`].
    pub fn load_cache(path: &Path) -> Result<SceneData> {
        Self::load_cache_with(path, Descriptors::Load)
    }

    /// [`SceneData::load_cache`], the descriptors read or left in the file (each object's
    /// `descs` then empty): training the geometry module needs keypoints and instance ids only,
    /// and the descriptors are most of a scene.
    pub fn load_cache_with(path: &Path, descriptors: Descriptors) -> Result<SceneData> {
        Self::load_cache_part(path, descriptors, Part::Whole)
    }

    /// The number of query images of a native cache file, from its header alone.
    pub fn cache_query_images(path: &Path) -> Result<usize> {
        let file = fs::File::open(path).map_err(|e| DataError::io(path, e))?;
        // SAFETY: as in `load_cache_part`; only the header is read.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| DataError::io(path, e))?;
        let header = read_header(path, &map)?;
        Ok(header.images.iter().filter(|m| m.kind == "query").count())
    }

    /// [`SceneData::load_cache_with`], reading only the images of `part`: the others' values
    /// are neither copied nor paged in.
    pub fn load_cache_part(path: &Path, descriptors: Descriptors, part: Part) -> Result<SceneData> {
        let all = descriptors == Descriptors::Load;
        Self::load_cache_selected(path, part, &|_, _| all)
    }

    /// The query images of a native cache file, the descriptors read only for the query images
    /// `i` (in file order) where `descriptors_of(i)` (the others' objects have empty `descs`):
    /// a chunk of a building's queries, with everything else about them.
    pub fn load_cache_queries(
        path: &Path,
        descriptors_of: &dyn Fn(usize) -> bool,
    ) -> Result<SceneData> {
        Self::load_cache_selected(path, Part::Queries, &|query, i| query && descriptors_of(i))
    }

    /// The images of `part`, the descriptors read where `descriptors_of(query, n)` for the `n`-th
    /// query image (`query`) or database image (in file order).
    pub(crate) fn load_cache_selected(
        path: &Path,
        part: Part,
        descriptors_of: &dyn Fn(bool, usize) -> bool,
    ) -> Result<SceneData> {
        let file = fs::File::open(path).map_err(|e| DataError::io(path, e))?;
        // SAFETY: the map is read-only and dropped before this function returns; a file changed
        // underneath would give wrong values, which the offset checks below then catch or not,
        // but never undefined behaviour in safe code reading the copied vectors.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| DataError::io(path, e))?;
        let bad = |m: String| DataError::invalid(path, m);
        let header = read_header(path, &map)?;
        let st = safetensors::SafeTensors::deserialize(&map)
            .map_err(|e| bad(format!("not a native cache: {e}")))?;
        let (images, ids) = (header.images, header.object_ids);
        let tensor = |name: &str, dtype: safetensors::Dtype, cols: Option<usize>| {
            let t = st
                .tensor(name)
                .map_err(|_| DataError::field(path, name, "missing"))?;
            if t.dtype() != dtype {
                return Err(DataError::field(
                    path,
                    name,
                    format!("dtype {:?}, expected {dtype:?}", t.dtype()),
                ));
            }
            if let Some(c) = cols
                && (t.shape().len() != 2 || t.shape()[1] != c)
            {
                return Err(DataError::field(
                    path,
                    name,
                    format!("shape {:?}, expected N x {c}", t.shape()),
                ));
            }
            Ok(t.data())
        };
        let f32s = |b: &[u8]| -> Vec<f32> {
            let n = b.len() / 4;
            if cfg!(target_endian = "big") {
                return b
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect();
            }
            // The file's little-endian floats are this machine's: one copy onto fresh memory
            // where the map's tensors are 4-byte aligned (they are), else a copy into zeros.
            match bytemuck::try_cast_slice::<u8, f32>(&b[..4 * n]) {
                Ok(floats) => floats.to_vec(),
                Err(_) => {
                    let mut v = vec![0.0f32; n];
                    bytemuck::cast_slice_mut::<f32, u8>(&mut v).copy_from_slice(&b[..4 * n]);
                    v
                }
            }
        };
        let i64s = |b: &[u8]| -> Vec<i64> {
            b.chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                .collect()
        };
        // Points and descriptors are decoded object by object straight from the map: one pass.
        let points = tensor("points", safetensors::Dtype::F32, Some(2))?;
        let descs = tensor("descs", safetensors::Dtype::F32, Some(DESC_DIM))?;
        let object_offsets = i64s(tensor("object_offsets", safetensors::Dtype::I64, None)?);
        let image_offsets = i64s(tensor("image_offsets", safetensors::Dtype::I64, None)?);
        let rel: Vec<f64> = tensor("relative_distance", safetensors::Dtype::F64, Some(3))?
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect();
        let npoints = points.len() / 8;
        if descs.len() != npoints * DESC_DIM * 4
            || object_offsets.len() != ids.len() + 1
            || image_offsets.len() != images.len() + 1
            || rel.len() != ids.len() * 3
            || !monotone(&object_offsets, npoints)
            || !monotone(&image_offsets, ids.len())
        {
            return Err(bad(
                "the cache's tensors and index disagree: the file is corrupt".into(),
            ));
        }
        if let Some(i) = first_non_finite(&rel) {
            return Err(non_finite(path, "relative_distance", i, 3, rel[i]));
        }
        let mut scene = SceneData {
            dataset: header.dataset,
            scene: header.scene,
            rooms: Vec::new(),
            queries: Vec::new(),
        };
        // A flipped bit can make any float NaN: nothing non-finite leaves the cache. Values are
        // checked as they are decoded, an image at a time, and its pages then leave the map.
        let decode = |name: &str, bytes: &[u8], first: usize, cols: usize| -> Result<Vec<f32>> {
            let v = f32s(bytes);
            match first_non_finite_f32(&v) {
                Some(i) => Err(non_finite(path, name, first + i, cols, v[i] as f64)),
                None => Ok(v),
            }
        };
        let base = points.as_ptr() as usize - map.as_ptr() as usize;
        let descs_base = descs.as_ptr() as usize - map.as_ptr() as usize;
        let mut nth = [0usize; 2];
        for (i, m) in images.into_iter().enumerate() {
            if !part.reads(&m.kind) {
                continue;
            }
            let kind = (m.kind == "query") as usize;
            let descriptors = match descriptors_of(kind == 1, nth[kind]) {
                true => Descriptors::Load,
                false => Descriptors::Skip,
            };
            nth[kind] += 1;
            let (o0, o1) = (image_offsets[i] as usize, image_offsets[i + 1] as usize);
            let objects: Vec<RawObject> = (o0..o1)
                .map(|o| {
                    let (p0, p1) = (object_offsets[o] as usize, object_offsets[o + 1] as usize);
                    Ok(RawObject {
                        id: ids[o].clone(),
                        points: decode("points", &points[8 * p0..8 * p1], 2 * p0, 2)?
                            .chunks_exact(2)
                            .map(|p| [p[0], p[1]])
                            .collect(),
                        descs: match descriptors {
                            Descriptors::Load => decode(
                                "descs",
                                &descs[4 * DESC_DIM * p0..4 * DESC_DIM * p1],
                                DESC_DIM * p0,
                                DESC_DIM,
                            )?,
                            Descriptors::Skip => Vec::new(),
                        },
                    })
                })
                .collect::<Result<_>>()?;
            let (p0, p1) = (
                object_offsets[o0] as usize,
                object_offsets[o1.max(o0)] as usize,
            );
            forget_pages(&map, base + 8 * p0, 8 * (p1 - p0));
            forget_pages(
                &map,
                descs_base + 4 * DESC_DIM * p0,
                4 * DESC_DIM * (p1 - p0),
            );
            let image = ImageObjects {
                name: m.name,
                objects,
            };
            match m.kind.as_str() {
                "db" => {
                    if scene.rooms.last().map(|r| r.name != m.room).unwrap_or(true) {
                        scene.rooms.push(Room {
                            name: m.room.clone(),
                            images: Vec::new(),
                        });
                    }
                    if let Some(r) = scene.rooms.last_mut() {
                        r.images.push((m.id, image));
                    }
                }
                "query" => scene.queries.push(QueryImage {
                    room_key: m.room,
                    relative_distance: (o0..o1)
                        .map(|o| [rel[3 * o], rel[3 * o + 1], rel[3 * o + 2]])
                        .collect(),
                    image,
                }),
                other => {
                    return Err(DataError::field(
                        path,
                        "images",
                        format!("unknown image kind `{other}`"),
                    ));
                }
            }
        }
        Ok(scene)
    }
}

/// The header of a native cache (its `airloc.cache` metadata), its version checked.
fn read_header(path: &Path, map: &[u8]) -> Result<CacheHeader> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(map)
        .map_err(|e| DataError::invalid(path, format!("not a native cache (safetensors): {e}")))?;
    let md = meta.metadata().clone().unwrap_or_default();
    let header: CacheHeader = md
        .get(CACHE_KEY)
        .ok_or_else(|| {
            DataError::field(
                path,
                CACHE_KEY,
                "missing from the metadata: not a native cache",
            )
        })
        .and_then(|h| {
            serde_json::from_str(h).map_err(|e| {
                DataError::field(path, CACHE_KEY, format!("malformed cache header: {e}"))
            })
        })?;
    if header.version != CACHE_VERSION {
        return Err(DataError::field(
            path,
            "version",
            format!("cache version {}, expected {CACHE_VERSION}", header.version),
        ));
    }
    Ok(header)
}

/// Whether each of `queries` is one of the first `n` of its room (in order).
pub(crate) fn first_of_each_room(queries: &[QueryImage], n: usize) -> Vec<bool> {
    let mut seen: std::collections::HashMap<&str, usize> = Default::default();
    queries
        .iter()
        .map(|q| {
            let c = seen.entry(q.room_key.as_str()).or_default();
            *c += 1;
            *c <= n
        })
        .collect()
}

/// Drop the pages of `map[offset..offset + len]` from this process's resident set: read once,
/// they would otherwise count against it until the map is dropped (the file stays cached).
fn forget_pages(map: &memmap2::Mmap, offset: usize, len: usize) {
    if len == 0 {
        return;
    }
    // SAFETY: the map is a read-only, shared map of a file: MADV_DONTNEED only drops pages that
    // are read back from the file on the next touch. A failure leaves the pages resident.
    let _ = unsafe { map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, offset, len) };
}

fn monotone(offsets: &[i64], end: usize) -> bool {
    offsets.first() == Some(&0)
        && offsets.windows(2).all(|w| w[0] <= w[1])
        && offsets.last() == Some(&(end as i64))
}

/// The cache file of `scene` in `dir`.
pub fn cache_path(dir: &Path, scene: &str) -> PathBuf {
    dir.join(format!("{scene}.safetensors"))
}

/// Writes a native cache one image at a time. Keypoints and descriptors go to two temporary
/// files beside the target as they come; the per-object index (offsets, relative distances,
/// ids) and the header stay in memory. [`CacheWriter::finish`] writes the safetensors header and
/// then the data into a temporary file and renames it over the target, so a failure at any
/// point leaves what was there.
pub(crate) struct CacheWriter {
    path: PathBuf,
    dataset: String,
    scene: String,
    points: Spool,
    descs: Spool,
    npoints: usize,
    object_offsets: Vec<i64>,
    image_offsets: Vec<i64>,
    rel: Vec<u8>,
    ids: Vec<String>,
    metas: Vec<ImageMeta>,
}

/// A temporary file beside its target written through a buffer, removed when dropped unless
/// persisted.
struct Spool {
    path: PathBuf,
    out: Option<std::io::BufWriter<fs::File>>,
    tmp: Option<tempfile::TempPath>,
}

impl Spool {
    fn new(target: &Path, what: &str) -> Result<Spool> {
        let tmp = crate::atomic::temp_beside(target, what, ".tmp")
            .map_err(|(p, e)| DataError::io(&p, e))?;
        let (file, tmp) = tmp.into_parts();
        Ok(Spool {
            out: Some(std::io::BufWriter::with_capacity(1 << 20, file)),
            path: tmp.to_path_buf(),
            tmp: Some(tmp),
        })
    }

    /// Closed and renamed onto `target` ([`crate::atomic::persist`]).
    fn persist(mut self, target: &Path) -> Result<()> {
        self.close()?;
        match self.tmp.take() {
            Some(tmp) => crate::atomic::persist(tmp, target).map_err(|(p, e)| DataError::io(&p, e)),
            None => Ok(()),
        }
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        use std::io::Write;
        match &mut self.out {
            Some(o) => o.write_all(bytes).map_err(|e| DataError::io(&self.path, e)),
            None => Ok(()),
        }
    }

    /// Flush and close the file.
    fn close(&mut self) -> Result<()> {
        use std::io::Write;
        match self.out.take() {
            Some(mut o) => o.flush().map_err(|e| DataError::io(&self.path, e)),
            None => Ok(()),
        }
    }

    /// Copy what `other` holds to the end of this file.
    fn append(&mut self, other: &mut Spool) -> Result<()> {
        other.close()?;
        let mut r = fs::File::open(&other.path).map_err(|e| DataError::io(&other.path, e))?;
        match &mut self.out {
            Some(o) => std::io::copy(&mut r, o)
                .map(|_| ())
                .map_err(|e| DataError::io(&self.path, e)),
            None => Ok(()),
        }
    }
}

impl CacheWriter {
    /// A writer for the cache file `path` of `dataset`'s `scene` (its folder is created).
    pub fn new(path: &Path, dataset: &str, scene: &str) -> Result<CacheWriter> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        }
        Ok(CacheWriter {
            path: path.to_path_buf(),
            dataset: dataset.to_string(),
            scene: scene.to_string(),
            points: Spool::new(path, "points")?,
            descs: Spool::new(path, "descs")?,
            npoints: 0,
            object_offsets: vec![0],
            image_offsets: vec![0],
            rel: Vec::new(),
            ids: Vec::new(),
            metas: Vec::new(),
        })
    }

    fn add(
        &mut self,
        meta: ImageMeta,
        image: &ImageObjects,
        distances: Option<&[[f64; 3]]>,
    ) -> Result<()> {
        let mut buf = Vec::new();
        for (k, o) in image.objects.iter().enumerate() {
            buf.clear();
            buf.extend(
                o.points
                    .iter()
                    .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())),
            );
            self.points.write(&buf)?;
            buf.clear();
            buf.extend(o.descs.iter().flat_map(|v| v.to_le_bytes()));
            self.descs.write(&buf)?;
            self.npoints += o.points.len();
            self.object_offsets.push(self.npoints as i64);
            let r = distances
                .and_then(|d| d.get(k))
                .copied()
                .unwrap_or([0.0; 3]);
            self.rel.extend(r.iter().flat_map(|v| v.to_le_bytes()));
            self.ids.push(o.id.clone());
        }
        self.image_offsets.push(self.ids.len() as i64);
        self.metas.push(meta);
        Ok(())
    }

    /// Write the file: the header, then the tensors in the order `safetensors::serialize` puts
    /// them (by dtype, widest first, then by name: image and object offsets, relative
    /// distances, descriptors, points), so the bytes are what it would write.
    pub(crate) fn finish(mut self) -> Result<()> {
        let (np, no, ni) = (self.npoints, self.ids.len(), self.metas.len());
        let le = |v: &[i64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let (oo, io) = (le(&self.object_offsets), le(&self.image_offsets));
        // One metadata entry: a single key is what makes the same scene give the same bytes.
        let cache = serde_json::json!({
            "version": CACHE_VERSION,
            "dataset": self.dataset,
            "scene": self.scene,
            "images": self.metas,
            "object_ids": self.ids,
        });
        let metadata: std::collections::BTreeMap<&str, String> =
            [(CACHE_KEY, cache.to_string())].into_iter().collect();
        let mut json = format!(
            "{{\"__metadata__\":{}",
            serde_json::to_string(&metadata).unwrap_or_default()
        );
        let mut at = 0;
        for (name, dtype, shape, n) in [
            ("image_offsets", "I64", vec![ni + 1], io.len()),
            ("object_offsets", "I64", vec![no + 1], oo.len()),
            ("relative_distance", "F64", vec![no, 3], self.rel.len()),
            ("descs", "F32", vec![np, DESC_DIM], np * DESC_DIM * 4),
            ("points", "F32", vec![np, 2], np * 8),
        ] {
            json += &format!(
                ",\"{name}\":{{\"dtype\":\"{dtype}\",\"shape\":{},\"data_offsets\":[{at},{}]}}",
                serde_json::to_string(&shape).unwrap_or_default(),
                at + n
            );
            at += n;
        }
        json.push('}');
        let mut json = json.into_bytes();
        // safetensors aligns the data to 8 bytes with trailing spaces in the header.
        while json.len() % 8 != 0 {
            json.push(b' ');
        }
        let path = self.path.clone();
        let mut out = Spool::new(&path, "cache")?;
        out.write(&(json.len() as u64).to_le_bytes())?;
        out.write(&json)?;
        out.write(&io)?;
        out.write(&oo)?;
        out.write(&self.rel)?;
        out.append(&mut self.descs)?;
        out.append(&mut self.points)?;
        out.persist(&path)
    }
}
