//! Places (database rooms or queries) encoded once: NetVLAD object descriptors (mean over an
//! object's views), geometric features, and what the other methods need.

use airloc_data::GEOMETRIC_FEATURES;
use airloc_data::assemble::Place;
use airloc_data::reloc::ImageObjects;
use airloc_model::nn::{tensor_from, to_vec};
use burn::tensor::{Device, Tensor};

use crate::encoders::Encoders;
use crate::{InferError, Result};

/// What to compute besides the NetVLAD objects.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Wants {
    /// The geometry embedding of every place (database rooms; queries embed on demand).
    pub geometry: bool,
    /// One NetVLAD vector per image over all its keypoints, averaged over the place's images.
    pub image_vlad: bool,
    /// GCN object descriptors.
    pub gcn: bool,
}

impl Wants {
    /// What a query computes of these: all but its geometry, which the scorer embeds on demand
    /// (alone or with its batch, as the ensemble asks).
    pub(crate) fn for_queries(self) -> Wants {
        Wants {
            geometry: false,
            ..self
        }
    }
}

/// Encoded places of one scene.
#[derive(Debug, Clone)]
pub struct PlaceSet {
    /// Room key of each place.
    pub keys: Vec<String>,
    /// The images each place was made from.
    pub images: Vec<Vec<String>>,
    /// Place `p` owns objects `offsets[p]..offsets[p + 1]`.
    pub offsets: Vec<usize>,
    /// Per object, its instance id (empty where a database file predates them).
    pub(crate) object_ids: Vec<String>,
    /// `[O, K*D]`: per object, the mean of its views' NetVLAD vectors (not re-normalised).
    pub objects: Tensor<2>,
    /// Row-major `O x 12` geometric features.
    pub(crate) features: Vec<f32>,
    /// `[P, nout]` geometry embeddings, when asked for.
    pub geometry: Option<Tensor<2>>,
    /// `[P, K*D]` whole-image NetVLAD, when asked for.
    pub(crate) image_vlad: Option<Tensor<2>>,
    /// `[O, G]` GCN object descriptors (mean over views), when asked for.
    pub(crate) gcn: Option<Tensor<2>>,
}

/// Row means over consecutive groups of `sizes[g]` rows (sizes sum to the row count).
/// Groups of one are the common case for queries and stay on the device.
fn mean_groups(rows: Tensor<2>, sizes: &[usize], device: &Device) -> Tensor<2> {
    if sizes.iter().all(|&s| s == 1) {
        return rows;
    }
    let [_, d] = rows.dims();
    let mut offsets = vec![0];
    for &n in sizes {
        offsets.push(offsets[offsets.len() - 1] + n);
    }
    let out = crate::matching::mean_rows(&to_vec(rows), &offsets, d);
    tensor_from(out, [sizes.len(), d], device)
}

impl PlaceSet {
    /// Number of places.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Objects of place `p`.
    pub fn object_count(&self, p: usize) -> usize {
        self.offsets[p + 1] - self.offsets[p]
    }

    /// Row-major `Z x 12` features of place `p`.
    pub fn place_features(&self, p: usize) -> &[f32] {
        &self.features
            [self.offsets[p] * GEOMETRIC_FEATURES..self.offsets[p + 1] * GEOMETRIC_FEATURES]
    }

    /// Places `r` as a set of their own (`r` not empty).
    pub(crate) fn range(&self, r: std::ops::Range<usize>) -> PlaceSet {
        let (o0, o1) = (self.offsets[r.start], self.offsets[r.end]);
        let rows = |t: &Tensor<2>, a: usize, b: usize| t.clone().slice([a..b]);
        PlaceSet {
            keys: self.keys[r.clone()].to_vec(),
            images: self.images[r.clone()].to_vec(),
            offsets: self.offsets[r.start..=r.end]
                .iter()
                .map(|o| o - o0)
                .collect(),
            object_ids: self.object_ids[o0..o1].to_vec(),
            objects: rows(&self.objects, o0, o1),
            features: self.features[o0 * GEOMETRIC_FEATURES..o1 * GEOMETRIC_FEATURES].to_vec(),
            geometry: self.geometry.as_ref().map(|g| rows(g, r.start, r.end)),
            image_vlad: self.image_vlad.as_ref().map(|g| rows(g, r.start, r.end)),
            gcn: self.gcn.as_ref().map(|g| rows(g, o0, o1)),
        }
    }

    /// The places `keep` (ascending) as a set of their own.
    pub(crate) fn select(&self, keep: &[usize]) -> Result<PlaceSet> {
        let mut runs: Vec<std::ops::Range<usize>> = Vec::new();
        for &p in keep {
            match runs.last_mut() {
                Some(r) if r.end == p => r.end += 1,
                _ => runs.push(p..p + 1),
            }
        }
        PlaceSet::concat(runs.into_iter().map(|r| self.range(r)).collect())
    }

    /// The places of `sets` in order, as one set (their rooms' keys are distinct: they carry
    /// the scene). What every set has is kept; what one lacks is dropped.
    pub(crate) fn concat(sets: Vec<PlaceSet>) -> Result<PlaceSet> {
        let mut sets = sets;
        if sets.iter().any(|s| !s.is_empty()) {
            sets.retain(|s| !s.is_empty());
        } else {
            sets.truncate(1);
        }
        match sets.len() {
            0 => return Err(InferError::Input("no places to put together".into())),
            1 => return Ok(sets.remove(0)),
            _ => {}
        }
        let (has_geometry, has_vlad, has_gcn) = (
            sets.iter().all(|s| s.geometry.is_some()),
            sets.iter().all(|s| s.image_vlad.is_some()),
            sets.iter().all(|s| s.gcn.is_some()),
        );
        let mut out = PlaceSet {
            keys: Vec::new(),
            images: Vec::new(),
            offsets: vec![0],
            object_ids: Vec::new(),
            objects: Tensor::cat(sets.iter().map(|s| s.objects.clone()).collect(), 0),
            features: Vec::new(),
            geometry: None,
            image_vlad: None,
            gcn: None,
        };
        let cat = |f: &dyn Fn(&PlaceSet) -> Option<Tensor<2>>| -> Tensor<2> {
            Tensor::cat(sets.iter().filter_map(f).collect(), 0)
        };
        out.geometry = has_geometry.then(|| cat(&|s| s.geometry.clone()));
        out.image_vlad = has_vlad.then(|| cat(&|s| s.image_vlad.clone()));
        out.gcn = has_gcn.then(|| cat(&|s| s.gcn.clone()));
        for s in sets {
            let base = out.offsets[out.offsets.len() - 1];
            out.offsets.extend(s.offsets[1..].iter().map(|o| base + o));
            out.keys.extend(s.keys);
            out.object_ids.extend(s.object_ids);
            out.images.extend(s.images);
            out.features.extend(s.features);
        }
        Ok(out)
    }

    /// NetVLAD object descriptors of `places` (every view of every object in one batched call),
    /// then what `wants` adds; `images[p]` are place `p`'s images (read for `image_vlad` only).
    pub fn encode(
        enc: &Encoders,
        places: &[Place],
        images: &[Vec<&ImageObjects>],
        wants: Wants,
    ) -> Result<PlaceSet> {
        let mut set = Self::encode_objects(enc, places)?;
        set.add(enc, places, images, wants)?;
        Ok(set)
    }

    /// The NetVLAD object descriptors and features alone (the paper's node encoding).
    pub fn encode_objects(enc: &Encoders, places: &[Place]) -> Result<PlaceSet> {
        let device = enc.device();
        let mut offsets = vec![0];
        let mut views: Vec<&[f32]> = Vec::new();
        let mut view_counts = Vec::new();
        let mut features = Vec::new();
        for p in places {
            for o in &p.objects {
                views.extend(o.views.iter().map(|v| v.descs.as_slice()));
                view_counts.push(o.views.len());
                features.extend_from_slice(&o.features);
            }
            offsets.push(offsets[offsets.len() - 1] + p.objects.len());
        }
        let objects = mean_groups(enc.netvlad().encode(&views, device)?, &view_counts, device);
        Ok(PlaceSet {
            keys: places.iter().map(|p| p.room.clone()).collect(),
            images: places.iter().map(|p| p.images.clone()).collect(),
            offsets,
            object_ids: places
                .iter()
                .flat_map(|p| p.objects.iter().map(|o| o.id.clone()))
                .collect(),
            objects,
            features,
            geometry: None,
            image_vlad: None,
            gcn: None,
        })
    }

    /// Compute what `wants` asks for and this set lacks (`places` as given to encode).
    pub(crate) fn add(
        &mut self,
        enc: &Encoders,
        places: &[Place],
        images: &[Vec<&ImageObjects>],
        wants: Wants,
    ) -> Result<()> {
        let device = enc.device();
        if wants.geometry && self.geometry.is_none() {
            let all: Vec<usize> = (0..self.len()).collect();
            self.geometry = Some(self.embed_geometry(enc, &all)?);
        }
        if wants.image_vlad && self.image_vlad.is_none() {
            if images.len() != self.len() {
                return Err(InferError::Input(format!(
                    "whole-image NetVLAD: {} places but images for {}",
                    self.len(),
                    images.len()
                )));
            }
            let whole: Vec<Vec<f32>> = images
                .iter()
                .flatten()
                .map(|img| {
                    img.objects
                        .iter()
                        .flat_map(|o| o.descs.iter().copied())
                        .collect()
                })
                .collect();
            let refs: Vec<&[f32]> = whole.iter().map(Vec::as_slice).collect();
            let sizes: Vec<usize> = images.iter().map(Vec::len).collect();
            self.image_vlad = Some(mean_groups(
                enc.netvlad().encode(&refs, device)?,
                &sizes,
                device,
            ));
        }
        if wants.gcn && self.gcn.is_none() {
            let gcn = enc
                .gcn()
                .ok_or_else(|| InferError::Input("the gcn methods need --gcn weights".into()))?;
            let views: Vec<&airloc_data::assemble::View> = places
                .iter()
                .flat_map(|p| &p.objects)
                .flat_map(|o| &o.views)
                .collect();
            let flat: Vec<Vec<f32>> = views
                .iter()
                .map(|v| v.points.iter().flatten().copied().collect())
                .collect();
            let pairs: Vec<(&[f32], &[f32])> = views
                .iter()
                .zip(&flat)
                .map(|(v, pts)| (pts.as_slice(), v.descs.as_slice()))
                .collect();
            let counts: Vec<usize> = places
                .iter()
                .flat_map(|p| &p.objects)
                .map(|o| o.views.len())
                .collect();
            self.gcn = Some(mean_groups(gcn.encode(&pairs, device)?, &counts, device));
        }
        Ok(())
    }

    /// Geometry embeddings `[which.len(), nout]` of the places `which` (for queries, only those
    /// whose appearance gap calls for geometry).
    pub fn embed_geometry(&self, enc: &Encoders, which: &[usize]) -> Result<Tensor<2>> {
        let geo = enc.geometry().ok_or_else(|| {
            InferError::Input(
                "geometry embeddings need --geometry weights (the airloc and geometry methods)"
                    .into(),
            )
        })?;
        let rooms: Vec<&[f32]> = which.iter().map(|&p| self.place_features(p)).collect();
        Ok(match enc.embedder() {
            Some(e) => e.embed(geo, &rooms, enc.device())?,
            None => geo.embed_rooms(&rooms, enc.device())?,
        })
    }
}
