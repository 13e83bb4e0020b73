//! Training the object encoders (the GCN baseline, or NetVLAD fine-tuned from its k-means
//! initialisation) with the object-matching loss: two images of one room, the objects that share
//! an instance id are the positives, every other pair a negative. Validation measures
//! nearest-object re-identification on fixed pairs of the held-out scenes.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

use airloc_data::scene::SceneData;
use airloc_model::Checkpoint;
use airloc_model::loss::{Margins, room_matching_loss};
use airloc_model::nn::{l2_normalize, tensor_from, to_vec};
use airloc_model::state::StateDict;
use airloc_model::{Device, Gcn, NetVlad, NetVladConfig};
use burn::module::Module;
use burn::tensor::Tensor;
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::adam::Adam;
use crate::config::{ObjectEncoder, ObjectTrainConfig};
use crate::data::{Pair, PairSet, TrainObject};
use crate::run::{self, Measures, Progress, Task, Trained, cell};
use crate::{Result, TrainError};

/// A module that encodes the objects of images into unit descriptors.
pub trait EncodesObjects {
    /// Unit descriptors `[objects, D]` of each image's objects, all objects in one batched call
    /// (GCN objects padded: in training each is normalised by its own keypoints' statistics, as
    /// the release, which runs one object at a time).
    fn encode_images(&self, images: &[&[TrainObject]], device: &Device) -> Result<Vec<Tensor<2>>>;

    /// Unit descriptors `[objects, D]` of one image's objects.
    fn encode(&self, objects: &[TrainObject], device: &Device) -> Result<Tensor<2>> {
        Ok(self.encode_images(&[objects], device)?.remove(0))
    }
}

/// One descriptor row per object of `images`, split back by image.
fn split_rows(rows: Tensor<2>, images: &[&[TrainObject]]) -> Vec<Tensor<2>> {
    let mut out = Vec::with_capacity(images.len());
    let mut at = 0;
    for i in images {
        out.push(rows.clone().narrow(0, at, i.len()));
        at += i.len();
    }
    out
}

fn all_objects<'a>(images: &[&'a [TrainObject]]) -> Vec<&'a TrainObject> {
    images.iter().flat_map(|i| i.iter()).collect()
}

impl EncodesObjects for NetVlad {
    fn encode_images(&self, images: &[&[TrainObject]], device: &Device) -> Result<Vec<Tensor<2>>> {
        let d: Vec<&[f32]> = all_objects(images)
            .iter()
            .map(|o| o.descs.as_slice())
            .collect();
        Ok(split_rows(
            l2_normalize(self.encode(&d, device)?, 1),
            images,
        ))
    }
}

impl EncodesObjects for Gcn {
    fn encode_images(&self, images: &[&[TrainObject]], device: &Device) -> Result<Vec<Tensor<2>>> {
        let d: Vec<(&[f32], &[f32])> = all_objects(images)
            .iter()
            .map(|o| (o.points.as_slice(), o.descs.as_slice()))
            .collect();
        Ok(split_rows(self.encode(&d, device)?, images))
    }
}

/// No learning at all: an object's mean descriptor, unit length. The floor a learned object
/// encoder must clear on re-identification.
pub struct DescriptorMean;

impl EncodesObjects for DescriptorMean {
    fn encode_images(&self, images: &[&[TrainObject]], device: &Device) -> Result<Vec<Tensor<2>>> {
        let objects = all_objects(images);
        let d = objects
            .first()
            .map_or(1, |o| o.descs.len() / (o.points.len() / 2).max(1));
        let mut rows = vec![0.0f32; objects.len() * d];
        for (o, row) in objects.iter().zip(rows.chunks_exact_mut(d)) {
            let n = (o.descs.len() / d).max(1);
            for k in o.descs.chunks_exact(d) {
                row.iter_mut().zip(k).for_each(|(r, v)| *r += v / n as f32);
            }
        }
        let t = airloc_model::nn::tensor_from(rows, [objects.len(), d], device);
        Ok(split_rows(l2_normalize(t, 1), images))
    }
}

/// An object encoder the trainer can train: how it starts, resumes and leaves the autodiff
/// device; saved and loaded as a [`Checkpoint`].
pub(crate) trait TrainableEncoder: EncodesObjects + Module + Checkpoint {
    const ENCODER: ObjectEncoder;
    fn fresh(cfg: &ObjectTrainConfig, device: &Device) -> Result<Self>;
    fn resumed(
        cfg: &ObjectTrainConfig,
        state: &StateDict,
        path: &Path,
        device: &Device,
    ) -> Result<Self>;
    /// The encoder on the plain device, BatchNorm running statistics synchronised.
    fn plain(&self, cfg: &ObjectTrainConfig, device: &Device) -> Result<Self>;
}

impl TrainableEncoder for Gcn {
    const ENCODER: ObjectEncoder = ObjectEncoder::Gcn;

    fn fresh(cfg: &ObjectTrainConfig, device: &Device) -> Result<Gcn> {
        seeded_gcn(cfg, device)
    }

    fn resumed(
        cfg: &ObjectTrainConfig,
        state: &StateDict,
        _: &Path,
        device: &Device,
    ) -> Result<Gcn> {
        Ok(cfg.gcn_config().init_from_state(state, device)?)
    }

    fn plain(&self, cfg: &ObjectTrainConfig, device: &Device) -> Result<Gcn> {
        Ok(cfg
            .gcn_config()
            .init_from_state(&Gcn::to_state(self), device)?)
    }
}

impl TrainableEncoder for NetVlad {
    const ENCODER: ObjectEncoder = ObjectEncoder::Netvlad;

    fn fresh(cfg: &ObjectTrainConfig, device: &Device) -> Result<NetVlad> {
        let path = cfg
            .netvlad
            .as_ref()
            .ok_or_else(|| TrainError::Config("--encoder netvlad needs --netvlad".into()))?;
        Ok(NetVlad::load(path, device)?)
    }

    fn resumed(
        _: &ObjectTrainConfig,
        state: &StateDict,
        path: &Path,
        device: &Device,
    ) -> Result<NetVlad> {
        let c = NetVladConfig::new().infer_from_state(state)?;
        c.init_from_state(state, device)
            .map_err(|e| TrainError::Resume(format!("{}: {e}", path.display())))
    }

    fn plain(&self, _: &ObjectTrainConfig, _: &Device) -> Result<NetVlad> {
        Ok(self.valid())
    }
}

/// `C[i, j] = 1` where object i of image a and object j of image b have one instance id.
fn same_instance(a: &[TrainObject], b: &[TrainObject], device: &Device) -> Tensor<2> {
    let c: Vec<f32> = a
        .iter()
        .flat_map(|x| b.iter().map(move |y| (x.id == y.id) as u8 as f32))
        .collect();
    tensor_from(c, [a.len(), b.len()], device)
}

/// The object-matching loss of one pair: `S = O_a O_bᵀ`, the same form and margins as the
/// room-matching loss (eq. 10) with `C` the instance identity.
pub(crate) fn object_matching_loss(
    oa: Tensor<2>,
    ob: Tensor<2>,
    a: &[TrainObject],
    b: &[TrainObject],
    margins: Margins,
    device: &Device,
) -> Tensor<1> {
    room_matching_loss(oa, ob, same_instance(a, b, device), margins)
}

/// Re-identification over pairs: each object of image a whose instance is in image b, matched to
/// its most similar object of b; returns (correct, asked) and the mean loss.
pub fn reidentify<E: EncodesObjects + ?Sized>(
    enc: &E,
    set: &PairSet,
    pairs: &[Pair],
    margins: Margins,
    device: &Device,
) -> Result<(usize, usize, f64)> {
    // Every image the pairs name, encoded once, in batched calls over all their objects.
    let mut slot: BTreeMap<(usize, usize), usize> = BTreeMap::new();
    for &(r, a, b) in pairs {
        for i in [a, b] {
            let next = slot.len();
            slot.entry((r, i)).or_insert(next);
        }
    }
    let mut images: Vec<&[TrainObject]> = vec![&[]; slot.len()];
    for (&(r, i), &k) in &slot {
        images[k] = &set.rooms[r][i];
    }
    let encoded = enc.encode_images(&images, device)?;
    let (mut correct, mut asked, mut loss) = (0usize, 0usize, 0.0f64);
    for &(r, a, b) in pairs {
        let (ia, ib) = (&set.rooms[r][a], &set.rooms[r][b]);
        let oa = encoded[slot[&(r, a)]].clone();
        let ob = encoded[slot[&(r, b)]].clone();
        let s = to_vec(oa.clone().matmul(ob.clone().transpose()));
        loss += to_vec(object_matching_loss(oa, ob, ia, ib, margins, device))[0] as f64;
        for (i, x) in ia.iter().enumerate() {
            if !ib.iter().any(|y| y.id == x.id) {
                continue;
            }
            let row = &s[i * ib.len()..(i + 1) * ib.len()];
            let best = (0..ib.len()).max_by(|&p, &q| row[p].total_cmp(&row[q]).then(q.cmp(&p)));
            asked += 1;
            correct += best.is_some_and(|j| ib[j].id == x.id) as usize;
        }
    }
    Ok((correct, asked, loss / pairs.len().max(1) as f64))
}

/// What an epoch measured beside the training loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectMeasures {
    /// The object-matching loss on the validation pairs.
    pub val_loss: Option<f64>,
    /// Nearest-object re-identification accuracy on the validation pairs.
    pub val_reid_accuracy: Option<f64>,
    /// Training pairs left out this epoch (no common instance).
    pub(crate) pairs_skipped: usize,
}

impl Measures for ObjectMeasures {
    const ITEMS: &'static str = "pairs";
    const COLUMNS: &'static str = "val_loss,val_reid_accuracy,pairs_skipped";
    const LOSS: &'static str = "object-matching loss";
    const ACCURACY: &'static str = "validation re-identification";

    fn csv(&self) -> String {
        format!(
            "{},{},{}",
            cell(self.val_loss),
            cell(self.val_reid_accuracy),
            self.pairs_skipped
        )
    }

    fn val_loss(&self) -> Option<f64> {
        self.val_loss
    }

    fn accuracies(&self) -> Vec<(&'static str, Option<f64>)> {
        vec![("nearest object", self.val_reid_accuracy)]
    }

    fn score(&self) -> Option<f64> {
        self.val_reid_accuracy
    }

    fn summary(&self) -> String {
        format!(
            "val loss {}, val re-identification {}, {} pairs left out (no common instance)",
            self.val_loss
                .map(|v| format!("{v:.4}"))
                .unwrap_or("-".into()),
            self.val_reid_accuracy
                .map(|x| format!("{:.1}%", 100.0 * x))
                .unwrap_or("-".into()),
            self.pairs_skipped
        )
    }
}

/// A finished run of an object encoder.
pub struct TrainedObjects {
    /// The run's epochs and checkpoints.
    pub run: Trained<ObjectMeasures>,
    /// Images of the training rooms.
    pub images: usize,
    /// Validation re-identification of [`DescriptorMean`], which learns nothing: the floor a
    /// trained encoder must clear (none without validation).
    pub val_floor: Option<f64>,
}

/// An object encoder's training: the loop's [`Task`].
struct ObjectTask<'a, E> {
    cfg: &'a ObjectTrainConfig,
    plain: Device,
    device: Device,
    set: &'a PairSet,
    val: Option<(&'a PairSet, Vec<Pair>)>,
    pairs: Vec<Pair>,
    skipped: usize,
    _encoder: std::marker::PhantomData<E>,
}

#[derive(Serialize, Deserialize)]
struct ObjectIdentity {
    encoder: ObjectEncoder,
    gcn: Option<airloc_model::GcnConfig>,
}

impl<E: TrainableEncoder> ObjectTask<'_, E> {
    fn reid(&self, enc: &E) -> Result<(Option<f64>, Option<f64>)> {
        Ok(match &self.val {
            Some((v, vp)) => {
                let (c, n, l) = reidentify(enc, v, vp, self.cfg.margins(), &self.plain)?;
                (Some(l), Some(c as f64 / n.max(1) as f64))
            }
            None => (None, None),
        })
    }
}

impl<E: TrainableEncoder> Task for ObjectTask<'_, E> {
    type Model = E;
    type Plain = E;
    type Measures = ObjectMeasures;
    type Identity = ObjectIdentity;

    fn device(&self) -> &Device {
        &self.device
    }

    fn identity(&self) -> ObjectIdentity {
        ObjectIdentity {
            encoder: E::ENCODER,
            gcn: (E::ENCODER == ObjectEncoder::Gcn).then(|| self.cfg.gcn_config()),
        }
    }

    fn refuse(&self, path: &Path, found: &ObjectIdentity) -> String {
        if found.encoder != E::ENCODER {
            format!(
                "{}: a checkpoint of the {} encoder, but --encoder is {}",
                path.display(),
                found.encoder.name(),
                E::ENCODER.name()
            )
        } else {
            format!(
                "{}: trained with GCN settings {:?} (widths, keypoint limit, BatchNorm statistics), the configuration asks for {:?}",
                path.display(),
                found.gcn,
                self.cfg.gcn_config()
            )
        }
    }

    fn fresh(&mut self) -> Result<E> {
        E::fresh(self.cfg, &self.device)
    }

    fn resumed(&mut self, state: &StateDict, path: &Path) -> Result<E> {
        E::resumed(self.cfg, state, path, &self.device)
    }

    fn begin_epoch(&mut self, seed: u64) -> Result<usize> {
        let (pairs, skipped) = self.set.epoch_pairs(seed);
        if pairs.is_empty() {
            return Err(TrainError::Config(format!(
                "no training pair shares an instance ({skipped} pairs left out): nothing to learn from"
            )));
        }
        (self.pairs, self.skipped) = (pairs, skipped);
        Ok(self.pairs.len())
    }

    fn step(&mut self, enc: E, adam: &mut Adam, items: Range<usize>) -> Result<(E, f32)> {
        let set = self.set;
        let images: Vec<&[TrainObject]> = self.pairs[items]
            .iter()
            .flat_map(|&(r, a, b)| [set.rooms[r][a].as_slice(), set.rooms[r][b].as_slice()])
            .collect();
        let encoded = enc.encode_images(&images, &self.device)?;
        let margins = self.cfg.margins();
        let losses: Vec<Tensor<1>> = images
            .chunks(2)
            .zip(encoded.chunks(2))
            .map(|(i, o)| {
                object_matching_loss(
                    o[0].clone(),
                    o[1].clone(),
                    i[0],
                    i[1],
                    margins,
                    &self.device,
                )
            })
            .collect();
        let loss = Tensor::cat(losses, 0).mean();
        let value = to_vec(loss.clone())[0];
        if !value.is_finite() {
            return Ok((enc, value));
        }
        let grads = loss.backward();
        Ok((adam.step(enc, &grads), value))
    }

    fn plain(&self, enc: &E) -> Result<E> {
        enc.plain(self.cfg, &self.plain)
    }

    fn measure(&self, enc: &E) -> Result<ObjectMeasures> {
        let (val_loss, val_reid_accuracy) = self.reid(enc)?;
        Ok(ObjectMeasures {
            val_loss,
            val_reid_accuracy,
            pairs_skipped: self.skipped,
        })
    }

    /// The starting encoder's validation re-identification (k-means NetVLAD, or a fresh GCN).
    fn initial(&self, enc: &E) -> Result<Option<ObjectMeasures>> {
        if self.val.is_none() {
            return Ok(None);
        }
        let (val_loss, val_reid_accuracy) = self.reid(&enc.plain(self.cfg, &self.plain)?)?;
        Ok(Some(ObjectMeasures {
            val_loss,
            val_reid_accuracy,
            pairs_skipped: 0,
        }))
    }

    fn checkpoint(&self, enc: &E) -> StateDict {
        enc.tagged_state()
    }

    fn export(&self, enc: &E, path: &Path) -> Result<()> {
        Ok(Checkpoint::save(enc, path)?)
    }
}

/// The images object encoders train and validate on: pairs of views of one room, within a
/// configuration's limits. Built once, they serve every encoder of the same limits, and the
/// scenes they were drawn from can go.
pub struct ObjectData {
    /// The training pairs.
    pub set: PairSet,
    /// The validation pairs, when there are validation scenes.
    pub val: Option<PairSet>,
}

impl ObjectData {
    /// The pairs of `train_scenes` and `val_scenes` within `cfg`'s limits.
    pub fn of(
        cfg: &ObjectTrainConfig,
        train_scenes: &[SceneData],
        val_scenes: &[SceneData],
    ) -> ObjectData {
        ObjectData {
            set: PairSet::with_limits(train_scenes, cfg.pair_limits()),
            val: (!val_scenes.is_empty())
                .then(|| PairSet::with_limits(val_scenes, cfg.pair_limits())),
        }
    }
}

/// Train (or resume) an object encoder on `train_scenes`, validating on `val_scenes`, on
/// `device` (its autodiff form for the steps).
pub fn train_objects(
    cfg: &ObjectTrainConfig,
    train_scenes: &[SceneData],
    val_scenes: &[SceneData],
    resume: Option<&Path>,
    device: &Device,
    progress: &dyn Progress<ObjectMeasures>,
) -> Result<TrainedObjects> {
    cfg.check()?;
    let data = ObjectData::of(cfg, train_scenes, val_scenes);
    train_objects_on(cfg, &data, resume, device, progress)
}

/// [`train_objects`] on pairs drawn already (`data`, drawn within `cfg`'s limits).
pub fn train_objects_on(
    cfg: &ObjectTrainConfig,
    data: &ObjectData,
    resume: Option<&Path>,
    device: &Device,
    progress: &dyn Progress<ObjectMeasures>,
) -> Result<TrainedObjects> {
    cfg.check()?;
    let set = &data.set;
    let images = set.image_count();
    let val = data.val.as_ref().map(|v| {
        let (pairs, _) = v.fixed_pairs();
        (v, pairs)
    });
    let val_floor = match &val {
        Some((v, pairs)) => {
            let (c, n, _) = reidentify(&DescriptorMean, v, pairs, cfg.margins(), device)?;
            Some(c as f64 / n.max(1) as f64)
        }
        None => None,
    };
    fn go<E: TrainableEncoder>(
        cfg: &ObjectTrainConfig,
        set: &PairSet,
        val: Option<(&PairSet, Vec<Pair>)>,
        resume: Option<&Path>,
        device: &Device,
        progress: &dyn Progress<ObjectMeasures>,
    ) -> Result<Trained<ObjectMeasures>> {
        let mut task = ObjectTask::<E> {
            cfg,
            plain: device.clone(),
            device: device.clone().autodiff(),
            set,
            val,
            pairs: Vec::new(),
            skipped: 0,
            _encoder: std::marker::PhantomData,
        };
        run::run(&mut task, &cfg.run(), resume, progress)
    }
    let run = match cfg.encoder {
        ObjectEncoder::Gcn => go::<Gcn>(cfg, set, val, resume, device, progress)?,
        ObjectEncoder::Netvlad => go::<NetVlad>(cfg, set, val, resume, device, progress)?,
    };
    Ok(TrainedObjects {
        run,
        images,
        val_floor,
    })
}

/// A GCN whose linear layers are drawn as torch initialises them (uniform in `±1/sqrt(fan_in)`)
/// from a generator of our own, seeded (BatchNorm at identity): two runs start alike.
fn seeded_gcn(cfg: &ObjectTrainConfig, device: &Device) -> Result<Gcn> {
    let config = &cfg.gcn_config();
    let mut state = config.init(device)?.to_state();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x6763_6e5f_696e_6974);
    let linear_in = |state: &StateDict, weight: &str| -> Option<usize> {
        state
            .tensors
            .get(weight)
            .filter(|e| e.shape.len() == 2)
            .map(|e| e.shape[1])
    };
    let keys: Vec<String> = state.tensors.keys().cloned().collect();
    for k in keys {
        let fan_in = if k.ends_with(".weight") {
            linear_in(&state, &k)
        } else if let Some(stem) = k.strip_suffix(".bias") {
            linear_in(&state, &format!("{stem}.weight"))
        } else {
            None
        };
        if let (Some(fan_in), Some(e)) = (fan_in, state.tensors.get_mut(&k)) {
            let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
            e.data
                .iter_mut()
                .for_each(|v| *v = rng.random_range(-bound..bound) as f32);
        }
    }
    Ok(config.init_from_state(&state, device)?)
}
