//! How much layout a scene carries, measured without any learning: can a query image's objects,
//! by their 12 geometric features alone (paper eq. 4), tell its own room from the building's
//! other rooms? If a model-free comparison cannot, the geometry module has nothing to learn.
//!
//! - Objects: the set distance from the query's objects to a room's (the mean over query
//!   objects of the distance to the nearest room object, features standardised over the scene).
//! - Pairs: the same over the differences of every ordered pair of objects within an image,
//!   which the graph-attention network reads: a new pose moves every object of the image, but
//!   keeps much of how they sit relative to each other.
//! - Views: per feature, the correlation of an instance's value in the room's first database
//!   image and in a query image that shows the same instance.
//!
//! Each query scores the share of the other rooms of its building that are farther than its
//! own (an AUC: 0.5 is no signal, 1 is a perfect separation); the interval is over queries.

use serde::Serialize;

use crate::assemble::MIN_KEYPOINTS_EXCLUSIVE;
use crate::features::{GEOMETRIC_FEATURES, geometric_features};
use crate::reloc::ImageObjects;
use crate::scene::SceneData;

const F: usize = GEOMETRIC_FEATURES;

/// One scene's layout signal, or several scenes' pooled.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LayoutSignal {
    /// Queries measured (those with objects whose own room has some).
    pub queries: usize,
    /// Own room against the others by the objects' features: mean AUC and its 95 % interval.
    pub objects_auc: f64,
    /// Its 95 % interval.
    pub objects_interval: [f64; 2],
    /// The same by the pairwise differences (queries of 2 objects or more).
    pub pairs_auc: f64,
    /// Its 95 % interval.
    pub pairs_interval: [f64; 2],
    /// Per feature, Pearson's r of an instance across two views (NaN where undefined).
    pub view_correlation: Vec<f64>,
    /// Instances seen in both views.
    pub view_pairs: usize,
    #[serde(skip)]
    per_query: [Vec<f64>; 2],
    /// Per feature: n, Σx, Σy, Σx², Σy², Σxy.
    #[serde(skip)]
    moments: Vec<[f64; 6]>,
}

/// The features of an image's objects that count (more than 3 keypoints), with their ids.
fn objects(image: &ImageObjects) -> Vec<(String, [f64; F])> {
    image
        .objects
        .iter()
        .filter(|o| o.points.len() > MIN_KEYPOINTS_EXCLUSIVE)
        .filter_map(|o| {
            let p: Vec<[f64; 2]> = o
                .points
                .iter()
                .map(|p| [p[0] as f64, p[1] as f64])
                .collect();
            let f = geometric_features(&p).ok()?;
            Some((o.id.clone(), f.map(|v| v as f64)))
        })
        .collect()
}

fn pairs(z: &[[f64; F]]) -> Vec<[f64; F]> {
    let mut out = Vec::with_capacity(z.len() * z.len().saturating_sub(1));
    for (i, a) in z.iter().enumerate() {
        for (j, b) in z.iter().enumerate() {
            if i != j {
                out.push(std::array::from_fn(|f| a[f] - b[f]));
            }
        }
    }
    out
}

/// Mean over `q` of the distance to the nearest of `r` (infinite when `r` is empty).
fn set_distance(q: &[[f64; F]], r: &[[f64; F]]) -> f64 {
    let d2 =
        |a: &[f64; F], b: &[f64; F]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>();
    let near = |a: &[f64; F]| {
        r.iter()
            .map(|b| d2(a, b))
            .fold(f64::INFINITY, f64::min)
            .sqrt()
    };
    q.iter().map(near).sum::<f64>() / q.len().max(1) as f64
}

/// The share of `others` farther than `own` (ties count half).
fn auc(own: f64, others: &[f64]) -> f64 {
    let s: f64 = others
        .iter()
        .map(|&o| {
            if own < o {
                1.0
            } else if own == o {
                0.5
            } else {
                0.0
            }
        })
        .sum();
    s / others.len() as f64
}

fn mean_interval(v: &[f64]) -> (f64, [f64; 2]) {
    let n = v.len();
    if n == 0 {
        return (f64::NAN, [f64::NAN; 2]);
    }
    let m = v.iter().sum::<f64>() / n as f64;
    let sd = if n > 1 {
        (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    let h = 1.96 * sd / (n as f64).sqrt();
    (m, [(m - h).max(0.0), (m + h).min(1.0)])
}

impl LayoutSignal {
    /// The signal of `scene`: each query against the first database image of every room of
    /// its building.
    pub fn of(scene: &SceneData) -> LayoutSignal {
        let rooms: Vec<(String, Vec<(String, [f64; F])>)> = scene
            .rooms
            .iter()
            .filter_map(|r| {
                let (_, img) = r.images.first()?;
                Some((scene.room_key(&r.name), objects(img)))
            })
            .collect();
        let queries: Vec<(&str, Vec<(String, [f64; F])>)> = scene
            .queries
            .iter()
            .map(|q| (q.room_key.as_str(), objects(&q.image)))
            .collect();
        // Standardise each feature over every object of the scene.
        let all: Vec<&[f64; F]> = rooms
            .iter()
            .flat_map(|(_, o)| o.iter().map(|x| &x.1))
            .chain(queries.iter().flat_map(|(_, o)| o.iter().map(|x| &x.1)))
            .collect();
        let n = all.len().max(1) as f64;
        let mean: [f64; F] = std::array::from_fn(|f| all.iter().map(|x| x[f]).sum::<f64>() / n);
        let sd: [f64; F] = std::array::from_fn(|f| {
            let v = all.iter().map(|x| (x[f] - mean[f]).powi(2)).sum::<f64>() / n;
            if v > 0.0 { v.sqrt() } else { 1.0 }
        });
        let z = |o: &[(String, [f64; F])]| -> Vec<[f64; F]> {
            o.iter()
                .map(|(_, x)| std::array::from_fn(|f| (x[f] - mean[f]) / sd[f]))
                .collect()
        };
        let room_z: Vec<Vec<[f64; F]>> = rooms.iter().map(|(_, o)| z(o)).collect();
        let room_pairs: Vec<Vec<[f64; F]>> = room_z.iter().map(|r| pairs(r)).collect();
        let mut s = LayoutSignal {
            moments: vec![[0.0; 6]; F],
            ..LayoutSignal::default()
        };
        for (key, objs) in &queries {
            let Some(own) = rooms.iter().position(|(k, _)| k == key) else {
                continue;
            };
            if objs.is_empty() || room_z[own].is_empty() || rooms.len() < 2 {
                continue;
            }
            s.queries += 1;
            let qz = z(objs);
            let others = |d: &dyn Fn(usize) -> f64| -> f64 {
                let o: Vec<f64> = (0..rooms.len()).filter(|&r| r != own).map(d).collect();
                auc(d(own), &o)
            };
            s.per_query[0].push(others(&|r| set_distance(&qz, &room_z[r])));
            let qp = pairs(&qz);
            if !qp.is_empty() && !room_pairs[own].is_empty() {
                s.per_query[1].push(others(&|r| set_distance(&qp, &room_pairs[r])));
            }
            // The same instance in the room's first image and in the query.
            for (id, x) in objs {
                if let Some((_, y)) = rooms[own].1.iter().find(|(i, _)| i == id) {
                    s.view_pairs += 1;
                    for f in 0..F {
                        let m = &mut s.moments[f];
                        let (a, b) = (y[f], x[f]);
                        m[0] += 1.0;
                        m[1] += a;
                        m[2] += b;
                        m[3] += a * a;
                        m[4] += b * b;
                        m[5] += a * b;
                    }
                }
            }
        }
        s.finish();
        s
    }

    /// Several scenes' signals as one: their queries and view pairs together.
    pub fn pooled(parts: &[LayoutSignal]) -> LayoutSignal {
        let mut s = LayoutSignal {
            moments: vec![[0.0; 6]; F],
            ..LayoutSignal::default()
        };
        for p in parts {
            s.queries += p.queries;
            s.view_pairs += p.view_pairs;
            for k in 0..2 {
                s.per_query[k].extend_from_slice(&p.per_query[k]);
            }
            for (m, o) in s.moments.iter_mut().zip(&p.moments) {
                for i in 0..6 {
                    m[i] += o[i];
                }
            }
        }
        s.finish();
        s
    }

    fn finish(&mut self) {
        (self.objects_auc, self.objects_interval) = mean_interval(&self.per_query[0]);
        (self.pairs_auc, self.pairs_interval) = mean_interval(&self.per_query[1]);
        self.view_correlation = self
            .moments
            .iter()
            .map(|&[n, sx, sy, sxx, syy, sxy]| {
                let cov = sxy - sx * sy / n;
                let (vx, vy) = (sxx - sx * sx / n, syy - sy * sy / n);
                if n < 3.0 || vx <= 0.0 || vy <= 0.0 {
                    f64::NAN
                } else {
                    cov / (vx * vy).sqrt()
                }
            })
            .collect();
    }

    /// The correlation across views of an object's horizontal position (feature 1, the
    /// column mean).
    pub fn horizontal_correlation(&self) -> f64 {
        self.view_correlation.get(1).copied().unwrap_or(f64::NAN)
    }

    /// The mean correlation across views over the features where it is defined.
    pub fn mean_view_correlation(&self) -> f64 {
        let v: Vec<f64> = self
            .view_correlation
            .iter()
            .copied()
            .filter(|r| r.is_finite())
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    }
}
