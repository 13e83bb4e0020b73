//! How well an object's keypoints are predicted by another view of the same object, measured
//! without any learning: what an object encoder over keypoints (the GCN) could use beyond an
//! object's mean descriptor. For each instance seen in a room's first database image and in a
//! query image, every query keypoint's position is taken relative to the object's box in its
//! view (0..1 on each axis); the database keypoint at the nearest relative position is its
//! partner. The measure is the share of the object's other database keypoints whose descriptor
//! is less similar to the query keypoint's than the partner's is (an AUC: 0.5 is no relation
//! between where a keypoint lies on an object and what it looks like; 1, the keypoint found
//! again where it was).

use serde::Serialize;

use crate::assemble::MIN_KEYPOINTS_EXCLUSIVE;
use crate::reloc::RawObject;
use crate::scene::SceneData;

/// Query images per room measured (the first ones): the measure is a sample.
pub const QUERIES_PER_ROOM: usize = 10;

/// One scene's keypoint signal, or several scenes' pooled.
#[derive(Debug, Clone, Default, Serialize)]
pub struct KeypointSignal {
    /// Instances seen in both views, and query keypoints measured.
    pub instances: usize,
    /// Query keypoints measured.
    pub keypoints: usize,
    /// The AUC of the partner at the nearest relative position against the object's other
    /// keypoints, and its 95 % interval over instances.
    pub position_auc: f64,
    /// Its 95 % interval over instances.
    pub position_interval: [f64; 2],
    /// Mean cosine similarity of a query keypoint's descriptor to its partner's, and to every
    /// keypoint of the same object in the other view.
    pub partner_similarity: f64,
    /// The mean to the object's every keypoint in the other view.
    pub object_similarity: f64,
    #[serde(skip)]
    per_instance: Vec<f64>,
    #[serde(skip)]
    sums: [f64; 2],
}

/// Positions relative to the object's box in its view, and unit descriptors.
fn normalised(o: &RawObject) -> (Vec<[f64; 2]>, Vec<Vec<f64>>) {
    let n = o.points.len();
    let d = o.descs.len() / n.max(1);
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in &o.points {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a] as f64);
            hi[a] = hi[a].max(p[a] as f64);
        }
    }
    let pos = o
        .points
        .iter()
        .map(|p| std::array::from_fn(|a| (p[a] as f64 - lo[a]) / (hi[a] - lo[a]).max(1.0)))
        .collect();
    let descs = o
        .descs
        .chunks_exact(d.max(1))
        .map(|c| {
            let norm = c
                .iter()
                .map(|v| (*v as f64).powi(2))
                .sum::<f64>()
                .sqrt()
                .max(1e-12);
            c.iter().map(|v| *v as f64 / norm).collect()
        })
        .collect();
    (pos, descs)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl KeypointSignal {
    /// The signal of `scene`: the first [`QUERIES_PER_ROOM`] query images of each room against
    /// the room's first database image.
    pub fn of(scene: &SceneData) -> KeypointSignal {
        let mut s = KeypointSignal::default();
        let mut taken: std::collections::BTreeMap<&str, usize> = Default::default();
        for q in &scene.queries {
            let n = taken.entry(q.room_key.as_str()).or_default();
            if *n >= QUERIES_PER_ROOM {
                continue;
            }
            *n += 1;
            let Some(room) = scene
                .rooms
                .iter()
                .find(|r| scene.room_key(&r.name) == q.room_key)
            else {
                continue;
            };
            let Some((_, first)) = room.images.first() else {
                continue;
            };
            for a in &q.image.objects {
                // Instances only: the background (0) is every wall at once.
                if a.id == "0" || a.points.len() <= MIN_KEYPOINTS_EXCLUSIVE || a.descs.is_empty() {
                    continue;
                }
                let Some(b) = first.objects.iter().find(|b| b.id == a.id) else {
                    continue;
                };
                if b.points.len() <= MIN_KEYPOINTS_EXCLUSIVE || b.descs.is_empty() {
                    continue;
                }
                s.measure(a, b);
            }
        }
        s.finish();
        s
    }

    fn measure(&mut self, a: &RawObject, b: &RawObject) {
        let ((pa, da), (pb, db)) = (normalised(a), normalised(b));
        let mut aucs = 0.0;
        for (p, d) in pa.iter().zip(&da) {
            let near = (0..pb.len())
                .min_by(|&i, &j| {
                    let e = |k: usize| (pb[k][0] - p[0]).powi(2) + (pb[k][1] - p[1]).powi(2);
                    e(i).total_cmp(&e(j))
                })
                .unwrap_or(0);
            let sims: Vec<f64> = db.iter().map(|x| dot(d, x)).collect();
            let partner = sims[near];
            let below: f64 = sims
                .iter()
                .enumerate()
                .filter(|&(k, _)| k != near)
                .map(|(_, &v)| {
                    if v < partner {
                        1.0
                    } else if v == partner {
                        0.5
                    } else {
                        0.0
                    }
                })
                .sum();
            aucs += below / (sims.len() - 1).max(1) as f64;
            self.sums[0] += partner;
            self.sums[1] += sims.iter().sum::<f64>() / sims.len() as f64;
        }
        self.instances += 1;
        self.keypoints += pa.len();
        self.per_instance.push(aucs / pa.len().max(1) as f64);
    }

    /// Several scenes' signals as one.
    pub fn pooled(parts: &[KeypointSignal]) -> KeypointSignal {
        let mut s = KeypointSignal::default();
        for p in parts {
            s.instances += p.instances;
            s.keypoints += p.keypoints;
            s.per_instance.extend_from_slice(&p.per_instance);
            s.sums[0] += p.sums[0];
            s.sums[1] += p.sums[1];
        }
        s.finish();
        s
    }

    fn finish(&mut self) {
        let v = &self.per_instance;
        let n = v.len();
        let m = v.iter().sum::<f64>() / n.max(1) as f64;
        let sd = if n > 1 {
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        let h = 1.96 * sd / (n.max(1) as f64).sqrt();
        self.position_auc = if n > 0 { m } else { f64::NAN };
        self.position_interval = [m - h, m + h];
        let k = self.keypoints.max(1) as f64;
        self.partner_similarity = self.sums[0] / k;
        self.object_similarity = self.sums[1] / k;
    }
}
