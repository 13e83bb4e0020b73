//! The release's on-disk layout (REFERENCE.md section 6).
//!
//! ```text
//! <root>/database_raw/<dataset>/<scene>/rooms/<room>/points/<id>.pkl
//! <root>/database_raw/<dataset>/<scene>/rooms/<room>/raw_data/<id>_instance-seg.png
//! <root>/data/<scene>.pkl
//! ```

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use crate::error::{first_non_finite, first_non_finite_f32, non_finite};
use crate::pickle::{self, PickledTensor, Value};
use crate::{DataError, Result};

/// SuperPoint descriptor width.
pub const DESC_DIM: usize = 256;

/// The release's split of Reloc110 by scene (building), as its configuration files name it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// The three scenes `config/eval_Airloc.yaml` (and `eval_airloc_prauc.yaml`) evaluate.
    Test,
    /// The eleven scenes commented out beside them in the release's configs: the training
    /// split. (As shipped, `config/train_airloc.yaml` names the test scenes as its `scenes`.)
    Train,
}

impl Split {
    /// The split's scenes, in the order the release's files list them.
    pub fn scenes(self) -> &'static [&'static str] {
        match self {
            Split::Test => &["RPmz2sHmrrY", "S9hNv5qa7GM", "ULsKaCPVFJR"],
            Split::Train => &[
                "8WUmhLawc2A",
                "i5noydFURQK",
                "jh4fc5c5qoQ",
                "mJXqzFtmKg4",
                "qoiz87JEwZ2",
                "wc2JMjhGNzB",
                "WYY7iVyf5p8",
                "X7HyMhZNoso",
                "YFuZgdQ5vWj",
                "yqstnuAEVhm",
                "VzqfbhrpDEA",
            ],
        }
    }
}

/// The keypoints of one instance in one image.
#[derive(Debug, Clone, PartialEq)]
pub struct RawObject {
    /// Instance id (the mask value for database images; the file's string for queries).
    pub id: String,
    /// Keypoint positions, (row, col) of the original image.
    pub points: Vec<[f32; 2]>,
    /// Row-major `N x 256` descriptors.
    pub descs: Vec<f32>,
}

/// One image's objects.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageObjects {
    /// Where it came from (`<room>/<id>` or the query's rgb path).
    pub name: String,
    /// Its objects, as the files group them.
    pub objects: Vec<RawObject>,
}

/// One image of a query file.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryImage {
    /// `<dataset>_<scene>_<room>`.
    pub room_key: String,
    /// Its objects.
    pub image: ImageObjects,
    /// Per instance, the file's `relative_distance` (3 values).
    pub relative_distance: Vec<[f64; 3]>,
}

/// An instance mask: ids per pixel, row-major.
#[derive(Debug, Clone)]
pub struct Mask {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `height x width` instance ids (0: background).
    pub ids: Vec<u16>,
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    fs::read(path).map_err(|e| DataError::io(path, e))
}

/// Parse a whole pickle file.
pub(crate) fn read_pickle(path: &Path) -> Result<Value> {
    let bytes = read_bytes(path)?;
    pickle::read_all(&bytes).map_err(|source| DataError::Pickle {
        path: path.to_path_buf(),
        source,
    })
}

/// A tensor field of rank `rank` whose last axis is `cols` (when given).
fn tensor_field<'a>(
    path: &Path,
    field: &str,
    v: Option<&'a Value>,
    cols: usize,
) -> Result<&'a PickledTensor> {
    match v {
        None => Err(DataError::field(path, field, "missing")),
        Some(Value::Tensor(t)) => {
            if t.shape.len() != 2 || t.shape[1] != cols {
                return Err(DataError::field(
                    path,
                    field,
                    format!(
                        "expected a tensor of shape N x {cols}, found shape {:?}",
                        t.shape
                    ),
                ));
            }
            Ok(t)
        }
        Some(other) => Err(DataError::field(
            path,
            field,
            format!("expected a tensor, found a {}", other.kind()),
        )),
    }
}

fn positions(path: &Path, field: &str, t: &PickledTensor) -> Result<Vec<[f32; 2]>> {
    let v = t.to_f64();
    if let Some(i) = v.iter().position(|x| !x.is_finite() || *x < 0.0) {
        return Err(DataError::field(
            path,
            field,
            format!(
                "keypoint positions must be finite and non-negative: value {} at index {i} (point {}, {})",
                v[i],
                i / 2,
                ["row", "column"][i % 2]
            ),
        ));
    }
    Ok(v.chunks_exact(2)
        .map(|p| [p[0] as f32, p[1] as f32])
        .collect())
}

fn descriptors(path: &Path, field: &str, t: &PickledTensor) -> Result<Vec<f32>> {
    if !t.is_float() {
        return Err(DataError::field(
            path,
            field,
            format!("expected float descriptors, found {:?}", t.dtype),
        ));
    }
    let v = t.to_f32();
    if let Some(i) = first_non_finite_f32(&v) {
        return Err(non_finite(path, field, i, DESC_DIM, v[i] as f64));
    }
    Ok(v)
}

/// `points/<id>.pkl`: `{"points": int64 N x 2 (row, col), "point_descs": f32 N x 256}`.
pub fn read_points_file(path: &Path) -> Result<(Vec<[f32; 2]>, Vec<f32>)> {
    let v = read_pickle(path)?;
    if !matches!(v, Value::Dict(_)) {
        return Err(DataError::invalid(
            path,
            format!("expected a dict, found a {}", v.kind()),
        ));
    }
    let p = tensor_field(path, "points", v.get("points"), 2)?;
    if p.is_float() {
        return Err(DataError::field(
            path,
            "points",
            format!("expected integer pixel positions, found {:?}", p.dtype),
        ));
    }
    let d = tensor_field(path, "point_descs", v.get("point_descs"), DESC_DIM)?;
    if p.shape[0] != d.shape[0] {
        return Err(DataError::field(
            path,
            "point_descs",
            format!("{} descriptors for {} points", d.shape[0], p.shape[0]),
        ));
    }
    Ok((
        positions(path, "points", p)?,
        descriptors(path, "point_descs", d)?,
    ))
}

/// An instance-segmentation PNG, 16-bit (as the release writes) or 8-bit grey.
pub fn read_mask(path: &Path) -> Result<Mask> {
    decode_mask(&read_bytes(path)?, path)
}

/// [`read_mask`] of a PNG's bytes; errors name `path`.
pub(crate) fn decode_mask(bytes: &[u8], path: &Path) -> Result<Mask> {
    let img = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?
        .decode()
        .map_err(|e| DataError::invalid(path, format!("not a readable PNG: {e}")))?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let ids = match img {
        image::DynamicImage::ImageLuma16(b) => b.into_raw(),
        image::DynamicImage::ImageLuma8(b) => b.into_raw().into_iter().map(u16::from).collect(),
        other => {
            return Err(DataError::invalid(
                path,
                format!(
                    "expected a 16-bit or 8-bit grey instance mask, found {:?}",
                    other.color()
                ),
            ));
        }
    };
    Ok(Mask { width, height, ids })
}

/// Group keypoints by the mask's id at (row, col); objects sorted by id, id 0 included.
pub fn group_by_mask(
    mask: &Mask,
    mask_path: &Path,
    points: &[[f32; 2]],
    descs: &[f32],
) -> Result<Vec<RawObject>> {
    let mut groups: BTreeMap<u16, RawObject> = BTreeMap::new();
    for (k, p) in points.iter().enumerate() {
        let (row, col) = (p[0] as usize, p[1] as usize);
        if row >= mask.height || col >= mask.width {
            return Err(DataError::invalid(
                mask_path,
                format!(
                    "keypoint {k} at (row {row}, col {col}) lies outside the {} x {} mask",
                    mask.height, mask.width
                ),
            ));
        }
        let id = mask.ids[row * mask.width + col];
        let o = groups.entry(id).or_insert_with(|| RawObject {
            id: id.to_string(),
            points: Vec::new(),
            descs: Vec::new(),
        });
        o.points.push(*p);
        o.descs
            .extend_from_slice(&descs[k * DESC_DIM..(k + 1) * DESC_DIM]);
    }
    Ok(groups.into_values().collect())
}

/// The folder of one database room.
pub fn room_dir(root: &Path, dataset: &str, scene: &str, room: &str) -> PathBuf {
    root.join("database_raw")
        .join(dataset)
        .join(scene)
        .join("rooms")
        .join(room)
}

/// One database image: `points/<id>.pkl` grouped by `raw_data/<id>_instance-seg.png`.
pub fn read_database_image(room_dir: &Path, id: u32) -> Result<ImageObjects> {
    let room = room_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    read_image(
        &room_dir.join("points").join(format!("{id}.pkl")),
        &room_dir
            .join("raw_data")
            .join(format!("{id}_instance-seg.png")),
        format!("{room}/{id}"),
    )
}

/// Any image in the release's form: a keypoints file (`{"points", "point_descs"}`) grouped
/// by its instance mask.
pub fn read_image(points_path: &Path, mask_path: &Path, name: String) -> Result<ImageObjects> {
    let (points, descs) = read_points_file(points_path)?;
    let mask = read_mask(mask_path)?;
    Ok(ImageObjects {
        name,
        objects: group_by_mask(&mask, mask_path, &points, &descs)?,
    })
}

/// Image ids of a room, ascending (from `points/<id>.pkl`).
pub fn room_image_ids(room_dir: &Path) -> Result<Vec<u32>> {
    numbered_files(&room_dir.join("points"), ".pkl")
}

/// Image ids of a room's masks, ascending (from `raw_data/<id>_instance-seg.png`; none when the
/// folder is absent).
pub(crate) fn room_mask_ids(room_dir: &Path) -> Result<Vec<u32>> {
    let dir = room_dir.join("raw_data");
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    numbered_files(&dir, "_instance-seg.png")
}

/// The numbers `<n>` of the files `<n><suffix>` in `dir`, ascending.
fn numbered_files(dir: &Path, suffix: &str) -> Result<Vec<u32>> {
    let mut ids = Vec::new();
    for e in fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let e = e.map_err(|e| DataError::io(dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(id) = name
            .strip_suffix(suffix)
            .and_then(|s| s.parse::<u32>().ok())
        {
            ids.push(id);
        }
    }
    ids.sort_unstable();
    Ok(ids)
}

/// Sorted names of the sub-folders of `dir`.
pub fn subdirs(dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for e in fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let e = e.map_err(|e| DataError::io(dir, e))?;
        if e.file_type()
            .map_err(|err| DataError::io(&e.path(), err))?
            .is_dir()
        {
            out.push(e.file_name().to_string_lossy().into_owned());
        }
    }
    out.sort();
    Ok(out)
}

/// The `(dataset, scene)` pairs under `<root>/database_raw`.
pub fn scenes(root: &Path) -> Result<Vec<(String, String)>> {
    let base = root.join("database_raw");
    let mut out = Vec::new();
    for dataset in subdirs(&base)? {
        for scene in subdirs(&base.join(&dataset))? {
            out.push((dataset.clone(), scene));
        }
    }
    Ok(out)
}

/// The dataset a scene belongs to.
pub fn dataset_of(root: &Path, scene: &str) -> Result<String> {
    let base = root.join("database_raw");
    scenes(root)?
        .into_iter()
        .find(|(_, s)| s == scene)
        .map(|(d, _)| d)
        .ok_or_else(|| {
            DataError::invalid(&base, format!("no building `{scene}` under any dataset"))
        })
}

fn str_field(path: &Path, field: &str, v: &Value) -> Result<String> {
    match v {
        Value::Str(s) => Ok(s.to_string()),
        other => Err(DataError::field(
            path,
            field,
            format!("expected a str, found a {}", other.kind()),
        )),
    }
}

fn list_field<'a>(path: &Path, field: &str, image: &'a Value) -> Result<&'a [Value]> {
    match image.get(field) {
        Some(v) => v.items().ok_or_else(|| {
            DataError::field(
                path,
                field,
                format!("expected a list, found a {}", v.kind()),
            )
        }),
        None => Err(DataError::field(path, field, "missing")),
    }
}

/// `data/<scene>.pkl`: `{"images": [{"points", "descs", "relative_distance", "ids",
/// "room_image_name"}, ...]}`, one list entry per instance.
pub fn read_query_file(path: &Path) -> Result<Vec<QueryImage>> {
    let mut out = Vec::new();
    for_each_query(path, |q| {
        out.push(q);
        Ok(())
    })?;
    Ok(out)
}

/// [`read_query_file`] one image at a time: the file is mapped, not read, and each image goes to
/// `f` as the pickle yields it (see [`pickle::read_streaming`]), so memory holds a batch of
/// images, not the scene. Returns how many images there were.
pub(crate) fn for_each_query(
    path: &Path,
    mut f: impl FnMut(QueryImage) -> Result<()>,
) -> Result<usize> {
    let file = fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    // SAFETY: the map is read-only and lives only in this function; a file changed underneath
    // gives a parse error or wrong values, never undefined behaviour in the safe code reading it.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| DataError::io(path, e))?;
    // Read once, front to back: the kernel may read ahead and drop what was read.
    let _ = map.advise(memmap2::Advice::Sequential);
    let mut failed: Option<DataError> = None;
    let mut count = 0;
    let mut sink = |i: usize, image: Value| -> std::result::Result<(), String> {
        match query_image(path, i, &image).and_then(&mut f) {
            Ok(()) => {
                count += 1;
                Ok(())
            }
            Err(e) => {
                let message = e.to_string();
                failed = Some(e);
                Err(message)
            }
        }
    };
    let read = pickle::read_streaming(&map, "images", &mut sink);
    if let Some(e) = failed {
        return Err(e);
    }
    let v = read.map_err(|source| DataError::Pickle {
        path: path.to_path_buf(),
        source,
    })?;
    match v.get("images") {
        Some(Value::List(_)) => Ok(count),
        Some(other) => Err(DataError::field(
            path,
            "images",
            format!("expected a list, found a {}", other.kind()),
        )),
        None => Err(DataError::field(path, "images", "missing")),
    }
}

/// Image `i` of a query file.
fn query_image(path: &Path, i: usize, image: &Value) -> Result<QueryImage> {
    let f = |name: &str| format!("images[{i}].{name}");
    if !matches!(image, Value::Dict(_)) {
        return Err(DataError::field(
            path,
            format!("images[{i}]"),
            format!("expected a dict, found a {}", image.kind()),
        ));
    }
    let points = list_field(path, "points", image)
        .map_err(|_| DataError::field(path, f("points"), "expected a list of tensors"))?;
    let descs = list_field(path, "descs", image)
        .map_err(|_| DataError::field(path, f("descs"), "expected a list of tensors"))?;
    let ids = list_field(path, "ids", image)
        .map_err(|_| DataError::field(path, f("ids"), "expected a list of str"))?;
    if points.len() != descs.len() || points.len() != ids.len() {
        return Err(DataError::field(
            path,
            format!("images[{i}]"),
            format!(
                "{} points, {} descs and {} ids: one entry per instance expected",
                points.len(),
                descs.len(),
                ids.len()
            ),
        ));
    }
    let name = match image.get("room_image_name").and_then(|v| v.items()) {
        Some([key, rgb, ..]) => (
            str_field(path, &f("room_image_name[0]"), key)?,
            str_field(path, &f("room_image_name[1]"), rgb)?,
        ),
        _ => {
            return Err(DataError::field(
                path,
                f("room_image_name"),
                "expected [room_key, rgb_path]",
            ));
        }
    };
    let mut objects = Vec::with_capacity(points.len());
    for k in 0..points.len() {
        let p = tensor_field(path, &f(&format!("points[{k}]")), Some(&points[k]), 2)?;
        let d = tensor_field(path, &f(&format!("descs[{k}]")), Some(&descs[k]), DESC_DIM)?;
        if p.shape[0] != d.shape[0] {
            return Err(DataError::field(
                path,
                f(&format!("descs[{k}]")),
                format!("{} descriptors for {} points", d.shape[0], p.shape[0]),
            ));
        }
        objects.push(RawObject {
            id: match &ids[k] {
                Value::Str(s) => s.to_string(),
                Value::Int(n) => n.to_string(),
                other => {
                    return Err(DataError::field(
                        path,
                        f(&format!("ids[{k}]")),
                        format!("expected a str, found a {}", other.kind()),
                    ));
                }
            },
            points: positions(path, &f(&format!("points[{k}]")), p)?,
            descs: descriptors(path, &f(&format!("descs[{k}]")), d)?,
        });
    }
    let mut relative_distance = Vec::new();
    if let Some(items) = image.get("relative_distance").and_then(|v| v.items()) {
        for (k, r) in items.iter().enumerate() {
            let vals = match r {
                Value::Tensor(t) if t.numel() == 3 => t.to_f64(),
                Value::List(l) | Value::Tuple(l) if l.len() == 3 => l
                    .iter()
                    .map(|x| match x {
                        Value::Float(f) => *f,
                        Value::Int(n) => *n as f64,
                        _ => f64::NAN,
                    })
                    .collect(),
                _ => {
                    return Err(DataError::field(
                        path,
                        f(&format!("relative_distance[{k}]")),
                        "expected 3 numbers",
                    ));
                }
            };
            if let Some(j) = first_non_finite(&vals) {
                return Err(non_finite(
                    path,
                    &f(&format!("relative_distance[{k}]")),
                    j,
                    3,
                    vals[j],
                ));
            }
            relative_distance.push([vals[0], vals[1], vals[2]]);
        }
    }
    Ok(QueryImage {
        room_key: name.0,
        image: ImageObjects {
            name: name.1,
            objects,
        },
        relative_distance,
    })
}
