//! The service's JSON: requests checked field by field, answers as `airloc locate` gives them.

use airloc_data::reloc::{DESC_DIM, ImageObjects, RawObject};
use airloc_infer::Located;
use serde::{Deserialize, Serialize};

/// One image's objects as the release's query pickles hold them (REFERENCE.md section 6): one
/// list entry per instance, `points` as (row, col), `descs` N x 256.
/// Fields the service does not know are ignored (a newer client's extras); see the OpenAPI
/// document.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ImageJson {
    /// Where it came from (kept with a database image).
    #[serde(default)]
    pub(crate) name: Option<String>,
    pub(crate) ids: Vec<String>,
    pub(crate) points: Vec<Vec<[f32; 2]>>,
    /// Per instance, one 256-value list per keypoint (the release's layout)...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) descs: Option<Vec<Vec<Vec<f32>>>>,
    /// ...or, instead, per instance the base64 of its N x 256 little-endian f32 values (the
    /// compact form: a tenth of the parsing).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) descs_b64: Option<Vec<String>>,
}

/// `POST /v1/locate` with a JSON body; unknown fields are ignored.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LocateRequest {
    /// One image, or two for a pair.
    pub images: Vec<ImageJson>,
    /// Only rooms of this building (default: every room the service holds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub building: Option<String>,
    /// `airloc` (default), `appearance`, or a baseline the database was built for.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// Rooms to answer (default 5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub top: Option<usize>,
    /// The appearance gap within which geometry is asked (paper eq. 9; default: the database's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t_diff: Option<f32>,
    /// The weight of geometry's score where it is asked (default: the database's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub w: Option<f32>,
    /// Answer with each query object's best match in the answered room (`matches`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub explain: bool,
}

/// Milliseconds spent on a request.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Timing {
    /// Waiting for its batch.
    pub(crate) queue_ms: f64,
    /// Its batch's relocalization (shared by the batch's queries).
    pub(crate) compute_ms: f64,
    /// Keypoints from a photo (SuperPoint), when one was sent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) keypoints_ms: Option<f64>,
    /// From the request's arrival to the answer.
    pub(crate) total_ms: f64,
    /// Queries relocalized together.
    pub(crate) batch: usize,
}

/// The answer to `POST /v1/locate`: `airloc locate`'s answer, its ranking cut to `top`.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct LocateResponse {
    #[serde(flatten)]
    pub(crate) located: Located,
    pub(crate) timing: Timing,
}

/// A room as `GET /v1/buildings` and the write routes describe it. `room` is the key, as in
/// `/v1/locate`'s ranking; `name` the room's own name, as in the routes' paths.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub(crate) struct RoomInfo {
    pub(crate) room: String,
    pub(crate) name: String,
    pub(crate) images: usize,
    pub(crate) objects: usize,
}

/// A building (scene) of the service.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub(crate) struct BuildingInfo {
    pub(crate) building: String,
    pub(crate) dataset: String,
    /// The name of the database file it lives in (its folder on the server is not shown).
    pub(crate) file: String,
    /// Whether rooms can be given images (the file keeps them: version 2).
    pub(crate) updatable: bool,
    pub(crate) rooms: Vec<RoomInfo>,
}

/// An error answer: an RFC 9457 problem (`application/problem+json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct Problem {
    /// `about:blank`: the status says what kind of problem it is.
    #[serde(rename = "type")]
    pub(crate) kind: String,
    /// The status's reason phrase.
    pub(crate) title: String,
    pub(crate) status: u16,
    /// What was wrong, naming the field or the flag.
    pub(crate) detail: String,
}

/// A field of the request that is not what it must be, named by its path (`images[0].descs[3]`).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct FieldError {
    pub(crate) field: String,
    pub(crate) message: String,
}

impl std::fmt::Display for FieldError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}

fn bad(field: String, message: String) -> FieldError {
    FieldError { field, message }
}

impl ImageJson {
    /// The image's objects, every list checked: as many ids as point lists as descriptor lists,
    /// each keypoint with a 256-wide descriptor, every value finite. `at` names the image in
    /// errors (`images[0]`).
    pub(crate) fn to_objects(
        &self,
        at: &str,
        default_name: &str,
    ) -> Result<ImageObjects, FieldError> {
        let n = self.ids.len();
        let (field, count) = match (&self.descs, &self.descs_b64) {
            (Some(d), None) => ("descs", d.len()),
            (None, Some(d)) => ("descs_b64", d.len()),
            _ => {
                return Err(bad(
                    at.to_string(),
                    "give the descriptors as `descs` (lists of 256 numbers) or as `descs_b64` (base64 of little-endian f32), one of the two".into(),
                ));
            }
        };
        if self.points.len() != n || count != n {
            return Err(bad(
                at.to_string(),
                format!(
                    "one entry per instance in ids, points and {field}: found {n}, {} and {count}",
                    self.points.len(),
                ),
            ));
        }
        let mut objects = Vec::with_capacity(n);
        for (o, (id, points)) in self.ids.iter().zip(&self.points).enumerate() {
            for (k, p) in points.iter().enumerate() {
                if !(p[0].is_finite() && p[1].is_finite()) || p[0] < 0.0 || p[1] < 0.0 {
                    return Err(bad(
                        format!("{at}.points[{o}][{k}]"),
                        format!("expected (row, col) pixel coordinates, found {p:?}"),
                    ));
                }
            }
            let flat = match (&self.descs, &self.descs_b64) {
                (Some(d), _) => rows(&d[o], &format!("{at}.descs[{o}]"))?,
                (_, Some(d)) => decode_b64(&d[o], &format!("{at}.descs_b64[{o}]"))?,
                _ => Vec::new(),
            };
            let keypoints = flat.len() / DESC_DIM;
            if keypoints != points.len() {
                return Err(bad(
                    format!("{at}.{field}[{o}]"),
                    format!(
                        "{keypoints} descriptors for {} keypoints (points[{o}]): one per keypoint",
                        points.len()
                    ),
                ));
            }
            objects.push(RawObject {
                id: id.clone(),
                points: points.clone(),
                descs: flat,
            });
        }
        Ok(ImageObjects {
            name: self
                .name
                .clone()
                .unwrap_or_else(|| default_name.to_string()),
            objects,
        })
    }

    /// The JSON of `image` (for clients and tests), descriptors as lists.
    pub fn of(image: &ImageObjects) -> ImageJson {
        ImageJson {
            name: Some(image.name.clone()),
            ids: image.objects.iter().map(|o| o.id.clone()).collect(),
            points: image.objects.iter().map(|o| o.points.clone()).collect(),
            descs: Some(
                image
                    .objects
                    .iter()
                    .map(|o| o.descs.chunks(DESC_DIM).map(<[f32]>::to_vec).collect())
                    .collect(),
            ),
            descs_b64: None,
        }
    }

    /// [`ImageJson::of`] with the descriptors in base64 (`descs_b64`).
    pub fn compact(image: &ImageObjects) -> ImageJson {
        use base64::Engine;
        let b64 = |o: &RawObject| {
            let bytes: Vec<u8> = o.descs.iter().flat_map(|v| v.to_le_bytes()).collect();
            base64::engine::general_purpose::STANDARD.encode(bytes)
        };
        ImageJson {
            name: Some(image.name.clone()),
            ids: image.objects.iter().map(|o| o.id.clone()).collect(),
            points: image.objects.iter().map(|o| o.points.clone()).collect(),
            descs: None,
            descs_b64: Some(image.objects.iter().map(b64).collect()),
        }
    }
}

/// Check that `v` is finite, naming `field` when not.
fn finite(v: &[f32], field: &dyn Fn(usize) -> String) -> Result<(), FieldError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(j) => Err(bad(field(j), format!("{} is not a finite number", v[j]))),
        None => Ok(()),
    }
}

/// One instance's descriptor lists, each 256 finite values, flattened.
fn rows(descs: &[Vec<f32>], at: &str) -> Result<Vec<f32>, FieldError> {
    let mut flat = Vec::with_capacity(descs.len() * DESC_DIM);
    for (k, d) in descs.iter().enumerate() {
        if d.len() != DESC_DIM {
            return Err(bad(
                format!("{at}[{k}]"),
                format!(
                    "{} values, expected {DESC_DIM} (a SuperPoint descriptor)",
                    d.len()
                ),
            ));
        }
        finite(d, &|j| format!("{at}[{k}][{j}]"))?;
        flat.extend_from_slice(d);
    }
    Ok(flat)
}

/// One instance's base64 descriptors: N x 256 little-endian f32, finite.
fn decode_b64(text: &str, at: &str) -> Result<Vec<f32>, FieldError> {
    use base64::Engine;
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(text)
        .map_err(|e| bad(at.to_string(), format!("not base64: {e}")))?;
    let width = 4 * DESC_DIM;
    if bytes.len() % width != 0 {
        return Err(bad(
            at.to_string(),
            format!(
                "{} bytes: expected a multiple of {width} (N descriptors of {DESC_DIM} little-endian f32)",
                bytes.len()
            ),
        ));
    }
    let v: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    finite(&v, &|j| {
        format!(
            "{at} value {j} (descriptor {}, entry {})",
            j / DESC_DIM,
            j % DESC_DIM
        )
    })?;
    Ok(v)
}
