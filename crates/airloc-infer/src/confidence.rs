//! How sure an answer is, and the verdict a person acts on: the probability that the answered
//! room is right ([`Calibration::judge`]), fitted on validation buildings only, and `unknown`
//! below the confidence that reaches a target precision there.
//!
//! A method's scores rank rooms; they do not carry from one database to another (a normalised
//! score shrinks as rooms are added). The confidence is a logistic model of what does carry
//! ([`evidence`]): per query object, how its best cosine in the answered room compares with its
//! best in any other room; per room, the answer's raw score over the median room's and its
//! margin over the second; the query's object count, K, the list's room count and whether
//! geometry decided. A list of one room has nothing to compare the answer with: it is not
//! judged.
//!
//! Validation answers are taken in lists of several sizes (smaller than a building, a building,
//! then one more pooled building at a time, distractors included: [`crate::EvalOptions`]), and
//! each again against the list without the query's own room ([`Sample`]): an unknown-room
//! answer, wrong by construction. The two kinds are weighted to the share of unknown-room
//! queries expected ([`Calibration::unknown_share`]).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::matching::{Decision, Ensemble};
use crate::methods::{Method, Raw};
use crate::stats::wilson_interval;
use crate::{InferError, Result};

/// The calibration file's format version (2: the per-object evidence).
pub(crate) const CALIBRATION_VERSION: u32 = 2;

/// The precision the verdict aims at when none is given.
pub const DEFAULT_PRECISION: f64 = 0.95;

/// The share of queries from rooms the database lacks that a calibration assumes by default.
pub const DEFAULT_UNKNOWN_SHARE: f64 = 0.25;

/// Inputs of the confidence model, in this order (the first is the intercept).
pub(crate) const EVIDENCE: [&str; EVIDENCE_LEN] = [
    "intercept",
    "share of objects whose best room is the answer",
    "object margin over the best other room, mean",
    "share of objects matched clearly (margin over 0.02)",
    "score over the median room, per object",
    "margin over the second room, per object",
    "sqrt of the margin",
    "ln objects",
    "ln K",
    "geometry decided",
    "ln rooms",
    "ln rooms x margin",
    "ln rooms x share of objects",
];

/// How many inputs the confidence model reads.
pub(crate) const EVIDENCE_LEN: usize = 13;

/// A query object's margin over the best other room above which it is matched clearly.
const CLEAR_MARGIN: f32 = 0.02;

/// Bins of the reliability diagram and of the expected calibration error.
pub(crate) const RELIABILITY_BINS: usize = 10;

/// Thresholds of the precision table a calibration keeps: `i / THRESHOLDS`.
const THRESHOLDS: usize = 1000;

/// The verdict on an answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// The answered room, at or above the calibrated threshold (or no calibration to judge by).
    Room,
    /// Below the threshold: a room the database does not hold, or one too unsure to name.
    Unknown,
}

/// What a query's answer is judged on: its column of raw scores over the rooms it was scored
/// against and, for an object-level method, the `[rooms, objects]` maxima they sum (room-major;
/// empty for the others).
#[derive(Debug, Clone, Copy)]
pub struct Columns<'a> {
    /// The raw scores, one a room.
    pub raw: &'a [f32],
    /// Each room's per-object best matches, room-major (empty but for object-level methods).
    pub maxima: &'a [f32],
}

impl Columns<'_> {
    /// These columns restricted to `rooms` (indices into them, in order).
    pub(crate) fn restricted(&self, rooms: &[usize]) -> (Vec<f32>, Vec<f32>) {
        let raw: Vec<f32> = rooms.iter().map(|&r| self.raw[r]).collect();
        let per = self.maxima.len() / self.raw.len().max(1);
        let maxima = rooms
            .iter()
            .flat_map(|&r| &self.maxima[r * per..(r + 1) * per])
            .copied()
            .collect();
        (raw, maxima)
    }
}

/// Per query object, the answered room's maximum against the best other room's: the share of
/// objects whose best room is the answer, their mean margin and the share matched clearly. An
/// image-level method reads its column as one object.
fn object_evidence(c: Columns, answer: usize) -> [f64; 3] {
    let rooms = c.raw.len();
    let (m, per) = match c.maxima.len() / rooms.max(1) {
        0 => (c.raw, 1),
        per => (c.maxima, per),
    };
    if rooms < 2 || per == 0 {
        return [1.0; 3];
    }
    let (mut votes, mut margin, mut clear) = (0usize, 0.0f64, 0usize);
    for o in 0..per {
        let mine = m[answer * per + o];
        let other = (0..rooms)
            .filter(|&r| r != answer)
            .map(|r| m[r * per + o])
            .fold(f32::NEG_INFINITY, f32::max);
        votes += (mine > other) as usize;
        clear += (mine - other > CLEAR_MARGIN) as usize;
        margin += (mine - other) as f64;
    }
    let n = per as f64;
    [votes as f64 / n, margin / n, clear as f64 / n]
}

/// The confidence model's inputs for the answer `answer` to a query of `objects` objects, from
/// its columns over the rooms it was scored against.
pub fn evidence(
    method: Method,
    c: Columns,
    answer: usize,
    objects: usize,
    k: usize,
    used_geometry: bool,
) -> [f64; EVIDENCE_LEN] {
    // Object matching sums one best cosine per query object; the other raw scores are bounded.
    let per = match method.facts().raw {
        Raw::Appearance | Raw::GcnObjects => objects.max(1) as f64,
        _ => 1.0,
    };
    let top = c.raw.get(answer).copied().unwrap_or(0.0) as f64 / per;
    let mut others: Vec<f64> = c
        .raw
        .iter()
        .enumerate()
        .filter(|&(r, _)| r != answer)
        .map(|(_, &s)| s as f64 / per)
        .collect();
    // One room: nothing to confuse it with, the largest margin the model knows.
    let (margin, over_median) = match others.len() {
        0 => (1.0, 1.0),
        n => {
            let second = others.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let (below, mid, _) = others.select_nth_unstable_by(n / 2, f64::total_cmp);
            let median = match n % 2 {
                1 => *mid,
                _ => 0.5 * (*mid + below.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
            };
            (
                (top - second).clamp(-1.0, 1.0),
                (top - median).clamp(-1.0, 1.0),
            )
        }
    };
    let [votes, object_margin, clear] = object_evidence(c, answer);
    let ln_rooms = (c.raw.len().max(1) as f64).ln();
    [
        1.0,
        votes,
        object_margin,
        clear,
        over_median,
        margin,
        margin.max(0.0).sqrt(),
        (objects.max(1) as f64).ln(),
        (k.max(1) as f64).ln(),
        used_geometry as u8 as f64,
        ln_rooms,
        ln_rooms * margin,
        ln_rooms * votes,
    ]
}

/// One validation answer: its evidence and whether the answered room was the query's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The K of the database it was scored against.
    pub k: usize,
    /// What its confidence is read from (`EVIDENCE`).
    pub evidence: [f64; EVIDENCE_LEN],
    /// Whether the answered room was the query's.
    pub right: bool,
    /// Scored against a database without the query's room (its answer wrong by construction).
    pub unknown: bool,
}

/// The validation answers of one method (and `airloc`'s ensemble) over the K it was scored at.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MethodSamples {
    /// The method (`None` before any answer).
    pub method: Option<Method>,
    /// `airloc`'s ensemble, for `airloc`.
    pub ensemble: Option<Ensemble>,
    /// The K of the validation databases.
    pub ks: Vec<usize>,
    /// The answers.
    pub samples: Vec<Sample>,
}

/// The query's answer against `rooms` of its list alone (a calibration's smaller databases, and
/// its unknown samples: the list without the query's room): the restricted columns, and the
/// method's decision on them.
pub(crate) fn decide_among(
    method: Method,
    c: Columns,
    geometry: Option<&[f32]>,
    rooms: &[usize],
    ensemble: Ensemble,
) -> (Vec<f32>, Vec<f32>, Decision) {
    let (r, m) = c.restricted(rooms);
    let g: Option<Vec<f32>> = geometry.map(|g| rooms.iter().map(|&i| g[i]).collect());
    let d = if method.facts().geometry {
        ensemble.decide(&r, g.as_deref())
    } else {
        Decision {
            room: crate::matching::argmax(&r),
            used_geometry: false,
            scores: Vec::new(),
        }
    };
    (r, m, d)
}

/// The confidence model of one method, and the precision its thresholds reached on validation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodCalibration {
    /// The method's name.
    pub method: String,
    /// `airloc`'s ensemble when fitted (the confidence of another ensemble's answers is read
    /// with this one's model).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) ensemble: Option<Ensemble>,
    /// The K the validation databases were built with.
    pub(crate) ks: Vec<usize>,
    /// The logistic model over `EVIDENCE`, standardised: `(x - mean) / scale`.
    pub(crate) mean: Vec<f64>,
    pub(crate) scale: Vec<f64>,
    pub(crate) weights: Vec<f64>,
    /// On validation (weighted to the unknown share), at confidence thresholds `i / 1000`: the
    /// precision of the answers accepted and the share accepted.
    pub(crate) precision_at: Vec<f64>,
    pub(crate) accepted_at: Vec<f64>,
    /// The threshold of the target precision over all K (`unknown` below it), for a database of
    /// a K not fitted.
    pub threshold: f64,
    /// Per K fitted, the same table and threshold on that K's answers alone: a database of that
    /// K is judged by its own.
    #[serde(default)]
    pub by_k: Vec<ByK>,
    /// Validation answers fitted whose room was right.
    pub right: usize,
    /// Those whose room was wrong.
    pub wrong: usize,
    /// Those of a room the database lacked.
    pub unknown: usize,
    /// The expected calibration error on validation.
    pub ece: f64,
}

/// One K's precision table and threshold ([`MethodCalibration::by_k`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ByK {
    /// The K.
    pub k: usize,
    /// Validation answers at this K.
    pub(crate) answers: usize,
    pub(crate) precision_at: Vec<f64>,
    pub(crate) accepted_at: Vec<f64>,
    /// The threshold of the target precision at this K.
    pub threshold: f64,
}

/// Validation answers a threshold must accept (weighted) for its precision to count.
const MIN_ACCEPTED: f64 = 10.0;

/// The lowest threshold `i / THRESHOLDS` whose accepted answers, [`MIN_ACCEPTED`] of the
/// `answers` or more, reach `precision` (1: refuse all).
fn threshold_of(precision_at: &[f64], accepted_at: &[f64], answers: usize, precision: f64) -> f64 {
    (0..precision_at.len())
        .find(|&i| accepted_at[i] * answers as f64 >= MIN_ACCEPTED && precision_at[i] >= precision)
        .map(|i| i as f64 / THRESHOLDS as f64)
        .unwrap_or(1.0)
}

/// Confidence models fitted on validation buildings, per method ([`Calibration::fit`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub(crate) version: u32,
    /// The buildings fitted on: never one a table reports ([`Calibration::check_buildings`]).
    pub buildings: Vec<String>,
    /// Buildings whose rooms stood beside the validation rooms as further rooms to answer with,
    /// their queries not asked (`airloc calibrate --distractors`): never one a table reports
    /// either.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub distractors: Vec<String>,
    /// The share of queries from rooms the database lacks the validation answers were weighted to.
    pub unknown_share: f64,
    /// The target precision of the accepted answers the thresholds were chosen for.
    pub precision: f64,
    /// One model per method.
    pub methods: Vec<MethodCalibration>,
}

/// An answer judged: its confidence and verdict, or that no calibration covers it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Judgement {
    /// The probability that the answered room is right; `None`: not calibrated.
    pub(crate) confidence: Option<f64>,
    pub(crate) verdict: Verdict,
}

impl Judgement {
    /// No calibration: the answered room, with no confidence.
    pub(crate) const UNCALIBRATED: Judgement = Judgement {
        confidence: None,
        verdict: Verdict::Room,
    };
}

fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

impl MethodCalibration {
    /// The probability that an answer with this evidence is right.
    pub(crate) fn confidence(&self, x: &[f64; EVIDENCE_LEN]) -> f64 {
        let z: f64 = x
            .iter()
            .zip(&self.mean)
            .zip(&self.scale)
            .zip(&self.weights)
            .map(|(((x, m), s), w)| w * (x - m) / s)
            .sum();
        sigmoid(z)
    }

    /// Every threshold set for `precision`: over all K and per K.
    fn set_thresholds(&mut self, precision: f64) {
        let all = self.right + self.wrong + self.unknown;
        self.threshold = threshold_of(&self.precision_at, &self.accepted_at, all, precision);
        for b in &mut self.by_k {
            b.threshold = threshold_of(&b.precision_at, &b.accepted_at, b.answers, precision);
        }
    }

    /// The threshold a database of `k` images per room is judged at.
    pub(crate) fn threshold_at(&self, k: usize) -> f64 {
        self.by_k
            .iter()
            .find(|b| b.k == k)
            .map_or(self.threshold, |b| b.threshold)
    }

    /// The weighted share of the validation answers its threshold accepts.
    pub fn accepted_share(&self) -> f64 {
        let at = (self.threshold * THRESHOLDS as f64).round() as usize;
        self.accepted_at
            .get(at.min(THRESHOLDS))
            .copied()
            .unwrap_or(0.0)
    }
}

/// A weighted logistic regression by Newton's method, a small ridge on all but the intercept:
/// returns the weights over standardised inputs, with the means and scales.
fn fit_logistic(
    xs: &[[f64; EVIDENCE_LEN]],
    ys: &[bool],
    ws: &[f64],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    const N: usize = EVIDENCE_LEN;
    let total: f64 = ws.iter().sum::<f64>().max(1e-12);
    let mut mean = vec![0.0; N];
    let mut scale = vec![1.0; N];
    for j in 1..N {
        mean[j] = xs.iter().zip(ws).map(|(x, w)| w * x[j]).sum::<f64>() / total;
        let var = xs
            .iter()
            .zip(ws)
            .map(|(x, w)| w * (x[j] - mean[j]).powi(2))
            .sum::<f64>()
            / total;
        scale[j] = if var > 1e-12 { var.sqrt() } else { 1.0 };
    }
    let z: Vec<[f64; N]> = xs
        .iter()
        .map(|x| std::array::from_fn(|j| (x[j] - mean[j]) / scale[j]))
        .collect();
    let ridge = 1e-3 * total;
    let mut beta = vec![0.0; N];
    for _ in 0..50 {
        let mut grad = [0.0; N];
        let mut hess = [[0.0; N]; N];
        for ((x, &y), &w) in z.iter().zip(ys).zip(ws) {
            let p = sigmoid(x.iter().zip(&beta).map(|(a, b)| a * b).sum());
            let r = w * (y as u8 as f64 - p);
            let h = w * (p * (1.0 - p)).max(1e-9);
            for a in 0..N {
                grad[a] += r * x[a];
                for b in 0..N {
                    hess[a][b] += h * x[a] * x[b];
                }
            }
        }
        for a in 1..N {
            grad[a] -= ridge * beta[a];
            hess[a][a] += ridge;
        }
        let Some(step) = solve(hess, grad) else { break };
        let size: f64 = step.iter().map(|s| s.abs()).fold(0.0, f64::max);
        for (b, s) in beta.iter_mut().zip(step) {
            *b += s;
        }
        if size < 1e-10 {
            break;
        }
    }
    // The intercept over standardised inputs: the means are folded in by `confidence`.
    (beta, mean, scale)
}

/// `a x = b` by Gaussian elimination with partial pivoting; `None` when singular.
fn solve<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N]) -> Option<[f64; N]> {
    for c in 0..N {
        let p = (c..N).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-12 {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        for r in c + 1..N {
            let f = a[r][c] / a[c][c];
            let pivot = a[c];
            for (x, p) in a[r][c..].iter_mut().zip(&pivot[c..]) {
                *x -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; N];
    for r in (0..N).rev() {
        let s: f64 = (r + 1..N).map(|k| a[r][k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    Some(x)
}

impl Calibration {
    /// Fit one model per method on validation `samples` (the right and wrong answers of
    /// validation queries and their unknown-room answers), weighted so that unknown-room answers
    /// are `unknown_share` of the whole; thresholds for `precision`.
    pub fn fit(
        buildings: &[String],
        samples: &[MethodSamples],
        unknown_share: f64,
        precision: f64,
    ) -> Result<Calibration> {
        check_share("the unknown share", unknown_share, false)?;
        check_share("the target precision", precision, true)?;
        let mut methods = Vec::new();
        for MethodSamples {
            method,
            ensemble,
            ks,
            samples: s,
        } in samples
        {
            let Some(method) = method else { continue };
            let unknown = s.iter().filter(|s| s.unknown).count();
            let known = s.len() - unknown;
            if known == 0 || (unknown == 0 && unknown_share > 0.0) {
                return Err(InferError::Input(format!(
                    "{}: too few validation answers to calibrate ({known} of known rooms, {unknown} of unknown ones)",
                    method.name()
                )));
            }
            // Mean weight 1: each kind's answers share its part of the whole.
            let n = s.len() as f64;
            let weight = |u: bool| {
                if u {
                    n * unknown_share / unknown.max(1) as f64
                } else {
                    n * (1.0 - unknown_share) / known as f64
                }
            };
            let xs: Vec<[f64; EVIDENCE_LEN]> = s.iter().map(|s| s.evidence).collect();
            let ys: Vec<bool> = s.iter().map(|s| s.right).collect();
            let ws: Vec<f64> = s.iter().map(|s| weight(s.unknown)).collect();
            let (weights, mean, scale) = fit_logistic(&xs, &ys, &ws);
            let mut m = MethodCalibration {
                method: method.name().to_string(),
                ensemble: *ensemble,
                ks: ks.clone(),
                mean,
                scale,
                weights,
                precision_at: Vec::new(),
                accepted_at: Vec::new(),
                threshold: 1.0,
                by_k: Vec::new(),
                right: s.iter().filter(|s| s.right).count(),
                wrong: s.iter().filter(|s| !s.right && !s.unknown).count(),
                unknown,
                ece: 0.0,
            };
            let conf: Vec<f64> = xs.iter().map(|x| m.confidence(x)).collect();
            (m.precision_at, m.accepted_at) = precision_table(&conf, &ys, &ws);
            for &k in ks {
                let of_k: Vec<usize> = (0..s.len()).filter(|&i| s[i].k == k).collect();
                let pick =
                    |v: &dyn Fn(usize) -> f64| of_k.iter().map(|&i| v(i)).collect::<Vec<f64>>();
                let (c, w) = (pick(&|i| conf[i]), pick(&|i| ws[i]));
                let y: Vec<bool> = of_k.iter().map(|&i| ys[i]).collect();
                let (precision_at, accepted_at) = precision_table(&c, &y, &w);
                m.by_k.push(ByK {
                    k,
                    answers: of_k.len(),
                    precision_at,
                    accepted_at,
                    threshold: 1.0,
                });
            }
            m.set_thresholds(precision);
            m.ece = reliability(&conf, &ys, &ws).1;
            methods.push(m);
        }
        let c = Calibration {
            version: CALIBRATION_VERSION,
            buildings: buildings.to_vec(),
            distractors: Vec::new(),
            unknown_share,
            precision,
            methods,
        };
        c.check("the calibration fitted")?;
        Ok(c)
    }

    /// The same models with thresholds for another target precision.
    pub fn with_precision(mut self, precision: f64) -> Result<Calibration> {
        check_share("the target precision", precision, true)?;
        self.precision = precision;
        for m in &mut self.methods {
            m.set_thresholds(precision);
        }
        Ok(self)
    }

    /// The model of `method`, if fitted.
    pub fn of(&self, method: Method) -> Option<&MethodCalibration> {
        self.methods.iter().find(|m| m.method == method.name())
    }

    /// An answer among `rooms` rooms of a database of `k` images per room judged by `method`'s
    /// model: uncalibrated where none was fitted, for a list of one room, or where the evidence
    /// is not finite. A threshold of 1 refuses every answer.
    pub fn judge(
        &self,
        method: Method,
        evidence: &[f64; EVIDENCE_LEN],
        k: usize,
        rooms: usize,
    ) -> Judgement {
        match self.of(method).filter(|_| rooms >= 2) {
            None => Judgement::UNCALIBRATED,
            Some(m) => {
                let c = m.confidence(evidence);
                if !c.is_finite() {
                    return Judgement::UNCALIBRATED;
                }
                let t = m.threshold_at(k);
                Judgement {
                    confidence: Some(c),
                    verdict: if c >= t && t < 1.0 {
                        Verdict::Room
                    } else {
                        Verdict::Unknown
                    },
                }
            }
        }
    }

    /// Refuse a calibration fitted on any of `reported` (the buildings a table reports).
    pub fn check_buildings(&self, reported: &[String], source: &str) -> Result<()> {
        let shared: Vec<&str> = self
            .buildings
            .iter()
            .chain(&self.distractors)
            .filter(|b| reported.contains(b))
            .map(String::as_str)
            .collect();
        if shared.is_empty() {
            return Ok(());
        }
        Err(InferError::Input(format!(
            "{source}: the calibration was fitted on {}, which this evaluation reports; fit it on validation buildings held out of the table (`airloc calibrate --building val00 --distractors train00`)",
            shared.join(", ")
        )))
    }

    /// Write it as JSON, atomically (a temporary file renamed into place).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| InferError::Input(format!("{}: {e}", path.display())))?;
        airloc_data::atomic::write_atomic(path, text.as_bytes())
            .map_err(|e| InferError::Input(format!("{}: {e}", path.display())))
    }

    /// Read a file written by [`Calibration::save`].
    pub fn read(path: &Path) -> Result<Calibration> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| InferError::Input(format!("{}: {e}", path.display())))?;
        let c: Calibration = serde_json::from_str(&text).map_err(|e| {
            InferError::Input(format!(
                "{}: not a calibration written by `airloc calibrate`: {e}",
                path.display()
            ))
        })?;
        c.check(&path.display().to_string())?;
        Ok(c)
    }

    /// Its numbers make sense: the version, one weight per input, thresholds in [0, 1].
    pub fn check(&self, source: &str) -> Result<()> {
        let bad = |what: String| Err(InferError::Input(format!("{source}: {what}")));
        if self.version != CALIBRATION_VERSION {
            return bad(format!(
                "calibration version {} (this build reads {CALIBRATION_VERSION}): run `airloc calibrate` again",
                self.version
            ));
        }
        check_share("the target precision", self.precision, true)
            .and_then(|()| check_share("the unknown share", self.unknown_share, false))
            .map_err(|e| InferError::Input(format!("{source}: {e}")))?;
        for (i, m) in self.methods.iter().enumerate() {
            Method::parse(&m.method).map_err(|e| InferError::Input(format!("{source}: {e}")))?;
            if self.methods[..i].iter().any(|o| o.method == m.method) {
                return bad(format!("{} is fitted twice", m.method));
            }
            let n = EVIDENCE.len();
            if m.weights.len() != n || m.mean.len() != n || m.scale.len() != n {
                return bad(format!(
                    "{}: expected {n} weights, means and scales",
                    m.method
                ));
            }
            let finite = m.weights.iter().chain(&m.mean).chain(&m.scale);
            if !finite.into_iter().all(|v| v.is_finite()) || m.scale.iter().any(|&s| s <= 0.0) {
                return bad(format!(
                    "{}: weights must be finite, scales positive",
                    m.method
                ));
            }
            let thresholds = std::iter::once(m.threshold).chain(m.by_k.iter().map(|b| b.threshold));
            if thresholds.into_iter().any(|t| !(0.0..=1.0).contains(&t)) {
                return bad(format!("{}: a threshold is not in [0, 1]", m.method));
            }
            let tables = std::iter::once((&m.precision_at, &m.accepted_at))
                .chain(m.by_k.iter().map(|b| (&b.precision_at, &b.accepted_at)));
            let bad_table = |(p, a): (&Vec<f64>, &Vec<f64>)| {
                p.len() != THRESHOLDS + 1
                    || a.len() != THRESHOLDS + 1
                    || !p.iter().chain(a).all(|v| v.is_finite())
            };
            if tables.into_iter().any(bad_table) {
                return bad(format!(
                    "{}: expected precision tables of {} thresholds",
                    m.method,
                    THRESHOLDS + 1
                ));
            }
        }
        Ok(())
    }
}

/// A probability option: finite, in (0, 1] (or [0, 1) when `top` is false).
pub fn check_share(what: &str, p: f64, top: bool) -> Result<()> {
    let ok = p.is_finite()
        && if top {
            p > 0.0 && p <= 1.0
        } else {
            (0.0..1.0).contains(&p)
        };
    if ok {
        Ok(())
    } else {
        Err(InferError::Input(format!(
            "{what} must be a number in {}, found {p}",
            if top { "(0, 1]" } else { "[0, 1)" }
        )))
    }
}

/// Precision and share accepted at thresholds `i / THRESHOLDS`, weighted.
fn precision_table(conf: &[f64], right: &[bool], w: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let total: f64 = w.iter().sum::<f64>().max(1e-12);
    let mut order: Vec<usize> = (0..conf.len()).collect();
    order.sort_by(|&a, &b| conf[b].total_cmp(&conf[a]));
    let (mut precision, mut accepted) = (vec![0.0; THRESHOLDS + 1], vec![0.0; THRESHOLDS + 1]);
    let (mut n, mut hit, mut at) = (0.0, 0.0, 0);
    for i in (0..=THRESHOLDS).rev() {
        let t = i as f64 / THRESHOLDS as f64;
        while at < order.len() && conf[order[at]] >= t {
            n += w[order[at]];
            hit += w[order[at]] * right[order[at]] as u8 as f64;
            at += 1;
        }
        precision[i] = if n > 0.0 { hit / n } else { 0.0 };
        accepted[i] = n / total;
    }
    (precision, accepted)
}

/// One bin of a reliability diagram.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bin {
    /// The bin's confidences: `[lo, hi)` (the last closed).
    pub(crate) range: [f64; 2],
    /// Answers in it (weighted).
    pub answers: f64,
    pub(crate) mean_confidence: f64,
    /// The share of its answered rooms that were right.
    pub(crate) accuracy: f64,
}

/// The reliability diagram over `RELIABILITY_BINS` equal bins and the expected calibration
/// error, `Σ_bins n_b / n |accuracy_b - confidence_b|`, weighted.
pub fn reliability(conf: &[f64], right: &[bool], w: &[f64]) -> (Vec<Bin>, f64) {
    let nb = RELIABILITY_BINS;
    let (mut n, mut c, mut a) = (vec![0.0; nb], vec![0.0; nb], vec![0.0; nb]);
    for ((&p, &r), &w) in conf.iter().zip(right).zip(w) {
        let b = ((p * nb as f64) as usize).min(nb - 1);
        n[b] += w;
        c[b] += w * p;
        a[b] += w * r as u8 as f64;
    }
    let total: f64 = n.iter().sum::<f64>().max(1e-12);
    let mut ece = 0.0;
    let bins = (0..nb)
        .map(|b| {
            let m = n[b].max(1e-12);
            ece += n[b] / total * (a[b] / m - c[b] / m).abs();
            Bin {
                range: [b as f64 / nb as f64, (b + 1) as f64 / nb as f64],
                answers: n[b],
                mean_confidence: if n[b] > 0.0 { c[b] / m } else { 0.0 },
                accuracy: if n[b] > 0.0 { a[b] / m } else { 0.0 },
            }
        })
        .collect();
    (bins, ece)
}

/// One query's verdict as evaluation counts it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Judged {
    pub(crate) confidence: f64,
    pub(crate) verdict: Verdict,
    /// The answered room is the query's.
    pub(crate) right: bool,
    /// The database holds the query's room (else the right verdict is `unknown`).
    pub(crate) known: bool,
}

/// What the verdicts of an evaluation came to ([`Verdicts::of`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdicts {
    /// The target precision the thresholds were chosen for on validation.
    pub(crate) target_precision: f64,
    /// Queries judged.
    pub queries: usize,
    /// Queries whose room the database does not hold.
    pub unknown_queries: usize,
    /// Answers accepted: `room`, not `unknown`.
    pub accepted: usize,
    /// The share of accepted answers whose room was right, with Wilson's 95 % interval.
    pub precision: f64,
    /// Its interval.
    pub precision_interval: [f64; 2],
    /// The share of right answers (the answered room the query's) accepted.
    pub right_accepted: f64,
    /// The share of unknown-room queries answered `unknown`.
    pub unknown_refused: f64,
    /// The share of queries whose verdict was right: the right room accepted, or `unknown` for
    /// a room the database lacks.
    pub verdict_accuracy: f64,
    /// The expected calibration error over all queries, and its reliability diagram.
    pub ece: f64,
    /// The reliability diagram's bins.
    pub reliability: Vec<Bin>,
    /// `(coverage, risk)`: the queries accepted by confidence, most confident first, against the
    /// share of their answered rooms that were wrong; 101 points.
    pub(crate) risk_coverage: Vec<[f64; 2]>,
}

impl Verdicts {
    /// The figures of `judged` at `target_precision`.
    pub fn of(judged: &[Judged], target_precision: f64) -> Verdicts {
        let n = judged.len();
        let count = |f: &dyn Fn(&Judged) -> bool| judged.iter().filter(|j| f(j)).count();
        let accepted = count(&|j| j.verdict == Verdict::Room);
        let hits = count(&|j| j.verdict == Verdict::Room && j.right);
        let right = count(&|j| j.right);
        let unknown = count(&|j| !j.known);
        let refused = count(&|j| !j.known && j.verdict == Verdict::Unknown);
        let correct_verdicts = hits + refused;
        let share = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let conf: Vec<f64> = judged.iter().map(|j| j.confidence).collect();
        let rights: Vec<bool> = judged.iter().map(|j| j.right).collect();
        let (reliability, ece) = reliability(&conf, &rights, &vec![1.0; n]);
        Verdicts {
            target_precision,
            queries: n,
            unknown_queries: unknown,
            accepted,
            precision: share(hits, accepted),
            precision_interval: wilson_interval(hits, accepted),
            right_accepted: share(hits, right),
            unknown_refused: share(refused, unknown),
            verdict_accuracy: share(correct_verdicts, n),
            ece,
            reliability,
            risk_coverage: risk_coverage(&conf, &rights),
        }
    }
}

/// Risk against coverage at 101 coverages (ties in confidence taken in the given order).
fn risk_coverage(conf: &[f64], right: &[bool]) -> Vec<[f64; 2]> {
    let mut order: Vec<usize> = (0..conf.len()).collect();
    order.sort_by(|&a, &b| conf[b].total_cmp(&conf[a]));
    let mut wrong_before = vec![0usize; order.len() + 1];
    for (i, &q) in order.iter().enumerate() {
        wrong_before[i + 1] = wrong_before[i] + !right[q] as usize;
    }
    (0..=100)
        .map(|c| {
            let cover = c as f64 / 100.0;
            let m = ((cover * order.len() as f64).round() as usize).min(order.len());
            let risk = if m == 0 {
                0.0
            } else {
                wrong_before[m] as f64 / m as f64
            };
            [cover, risk]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// splitmix64, for test data without a dependency.
    fn uniform(state: &mut u64) -> f64 {
        *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = *state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// The model's first inputs, the others 0.
    fn padded(head: [f64; 5]) -> [f64; EVIDENCE_LEN] {
        std::array::from_fn(|i| head.get(i).copied().unwrap_or(0.0))
    }

    /// Answers whose truth follows a known logistic law of the score: the fit finds it back,
    /// and its confidences are calibrated on fresh answers of the same law.
    #[test]
    fn the_fit_recovers_a_logistic_law_and_is_calibrated() {
        let law = |s: f64, m: f64| sigmoid(-4.0 + 6.0 * s + 3.0 * m);
        let mut state = 7;
        let mut draw = |n: usize, unknown: bool| -> Vec<Sample> {
            (0..n)
                .map(|_| {
                    let (s, m) = (uniform(&mut state), uniform(&mut state) * 0.5);
                    let p = if unknown { 0.0 } else { law(s, m) };
                    let right = uniform(&mut state) < p;
                    let mut e = padded([1.0, s, m, m.sqrt(), 2.0]);
                    e[4] += uniform(&mut state);
                    Sample {
                        k: 1,
                        evidence: e,
                        right,
                        unknown,
                    }
                })
                .collect()
        };
        let train: Vec<Sample> = draw(20000, false)
            .into_iter()
            .chain(draw(1, true))
            .collect();
        let c = Calibration::fit(
            &["val00".into()],
            &[MethodSamples {
                method: Some(Method::Appearance),
                ensemble: None,
                ks: vec![1],
                samples: train,
            }],
            0.0,
            0.9,
        )
        .expect("fit");
        let m = c.of(Method::Appearance).expect("appearance");
        let test = draw(20000, false);
        let judged: Vec<Judged> = test
            .iter()
            .map(|s| {
                let j = c.judge(Method::Appearance, &s.evidence, 1, 2);
                Judged {
                    confidence: j.confidence.expect("calibrated"),
                    verdict: j.verdict,
                    right: s.right,
                    known: true,
                }
            })
            .collect();
        let v = Verdicts::of(&judged, 0.9);
        assert!(v.ece < 0.03, "ece {}", v.ece);
        let at = (m.threshold * 1000.0) as usize;
        assert!(
            (v.precision - 0.9).abs() < 0.03,
            "precision {} threshold {} validation {:?} accepted {}",
            v.precision,
            m.threshold,
            &m.precision_at[at.saturating_sub(3)..at + 3],
            v.accepted
        );
        // The model's probability at a point, against the law's.
        let x = padded([1.0, 0.8, 0.3, 0.3f64.sqrt(), 2.5]);
        assert!((m.confidence(&x) - law(0.8, 0.3)).abs() < 0.05);
        // A stricter target raises the threshold.
        let strict = c.clone().with_precision(0.97).expect("precision");
        assert!(strict.methods[0].threshold > m.threshold);
    }

    /// A list of one room is not judged; a threshold of 1 (no confidence reached the target on
    /// validation) refuses every answer, even one of confidence 1.
    #[test]
    fn one_room_is_not_judged_and_a_threshold_of_one_refuses_all() {
        let m = MethodCalibration {
            method: "appearance".into(),
            ensemble: None,
            ks: vec![1],
            mean: vec![0.0; EVIDENCE_LEN],
            scale: vec![1.0; EVIDENCE_LEN],
            weights: vec![50.0; EVIDENCE_LEN],
            precision_at: vec![0.5; THRESHOLDS + 1],
            accepted_at: vec![1.0; THRESHOLDS + 1],
            threshold: 1.0,
            by_k: Vec::new(),
            right: 1,
            wrong: 1,
            unknown: 1,
            ece: 0.0,
        };
        let c = Calibration {
            version: CALIBRATION_VERSION,
            buildings: vec!["val00".into()],
            distractors: Vec::new(),
            unknown_share: 0.25,
            precision: 0.95,
            methods: vec![m],
        };
        c.check("test").expect("a valid calibration");
        let e = evidence(Method::Appearance, column(&[3.0, 1.0]), 0, 5, 1, false);
        let j = c.judge(Method::Appearance, &e, 1, 2);
        assert_eq!(j.confidence, Some(1.0));
        assert_eq!(j.verdict, Verdict::Unknown);
        let alone = evidence(Method::Appearance, column(&[3.0]), 0, 5, 1, false);
        assert_eq!(
            c.judge(Method::Appearance, &alone, 1, 1),
            Judgement::UNCALIBRATED
        );
        assert_eq!(c.judge(Method::Netvlad, &e, 1, 2), Judgement::UNCALIBRATED);
        // A table of the wrong length is refused, not indexed past its end.
        let mut broken = c.clone();
        broken.methods[0].accepted_at.pop();
        assert!(broken.check("broken").is_err());
    }

    #[test]
    fn verdicts_count_refusals_and_acceptances() {
        let j = |confidence, verdict, right, known| Judged {
            confidence,
            verdict,
            right,
            known,
        };
        let v = Verdicts::of(
            &[
                j(0.9, Verdict::Room, true, true),
                j(0.8, Verdict::Room, false, true),
                j(0.3, Verdict::Unknown, true, true),
                j(0.2, Verdict::Unknown, false, false),
                j(0.6, Verdict::Room, false, false),
            ],
            0.95,
        );
        assert_eq!((v.accepted, v.unknown_queries), (3, 2));
        assert!((v.precision - 1.0 / 3.0).abs() < 1e-12);
        assert!((v.right_accepted - 0.5).abs() < 1e-12);
        assert!((v.unknown_refused - 0.5).abs() < 1e-12);
        assert!((v.verdict_accuracy - 0.4).abs() < 1e-12);
        assert_eq!(v.risk_coverage[0], [0.0, 0.0]);
        assert_eq!(v.risk_coverage[100], [1.0, 0.6]);
    }

    fn column(raw: &[f32]) -> Columns<'_> {
        Columns { raw, maxima: &[] }
    }

    #[test]
    fn evidence_reads_per_object_scores_and_the_margin() {
        // Per object: the answer 0.8, the others 0.6 and 0.4 (median 0.5).
        let e = evidence(Method::Appearance, column(&[3.0, 4.0, 2.0]), 1, 5, 3, false);
        assert!((e[4] - 0.3).abs() < 1e-6 && (e[5] - 0.2).abs() < 1e-6);
        assert!((e[6] - 0.2f64.sqrt()).abs() < 1e-6);
        assert!((e[7] - 5f64.ln()).abs() < 1e-12 && (e[8] - 3f64.ln()).abs() < 1e-12);
        // One room: the largest margin; a geometry answer below the top: a negative margin.
        assert_eq!(
            evidence(Method::Appearance, column(&[3.0]), 0, 5, 1, false)[5],
            1.0
        );
        let below = evidence(Method::Airloc, column(&[3.0, 4.0]), 0, 5, 1, true);
        assert!(below[5] < 0.0 && below[9] == 1.0);
        assert!((below[10] - 2f64.ln()).abs() < 1e-12 && below[11] < 0.0);
    }

    /// Three objects over two rooms: the answer is the best room of two, one by more than
    /// the clear margin; the column read as one object where no maxima are given.
    #[test]
    fn evidence_reads_each_query_object_against_the_best_other_room() {
        let raw = [1.91f32, 1.63];
        let maxima = [0.81f32, 0.6, 0.5, 0.8, 0.61, 0.22];
        let c = Columns {
            raw: &raw,
            maxima: &maxima,
        };
        let e = evidence(Method::Appearance, c, 0, 3, 1, false);
        assert!((e[1] - 2.0 / 3.0).abs() < 1e-9, "votes {}", e[1]);
        assert!((e[2] - 0.28 / 3.0).abs() < 1e-6, "margin {}", e[2]);
        assert!((e[3] - 1.0 / 3.0).abs() < 1e-9, "clear {}", e[3]);
        let other = evidence(Method::Appearance, c, 1, 3, 1, false);
        assert!((other[1] - 1.0 / 3.0).abs() < 1e-9 && other[2] < 0.0);
        // The restriction to one room keeps that room's row of maxima.
        assert_eq!(c.restricted(&[1]), (vec![1.63], vec![0.8, 0.61, 0.22]));
        let image = evidence(Method::Netvlad, column(&[0.7, 0.6]), 0, 3, 1, false);
        assert_eq!(
            image[1..4]
                .iter()
                .map(|v| (v * 100.0).round())
                .collect::<Vec<_>>(),
            vec![100.0, 10.0, 100.0]
        );
    }

    #[test]
    fn a_calibration_fitted_on_a_reported_building_is_refused_by_name() {
        let c = Calibration {
            version: CALIBRATION_VERSION,
            buildings: vec!["val00".into(), "test01".into()],
            distractors: vec!["train00".into()],
            unknown_share: 0.25,
            precision: 0.95,
            methods: Vec::new(),
        };
        let e = c
            .check_buildings(&["test00".into(), "test01".into()], "c.json")
            .expect_err("refused");
        assert!(e.to_string().contains("test01"), "{e}");
        c.check_buildings(&["test00".into()], "c.json")
            .expect("held out");
        // A distractor's rooms were seen too: a table of that building is refused as well.
        let e = c
            .check_buildings(&["train00".into()], "c.json")
            .expect_err("refused");
        assert!(e.to_string().contains("train00"), "{e}");
    }
}
