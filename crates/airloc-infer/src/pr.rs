//! Precision and recall over the 201 thresholds, PR-AUC and the best F1 (REFERENCE.md section 7).

use serde::Serialize;

/// Thresholds `i / STEPS`, `i = 0..=STEPS`.
pub(crate) const STEPS: usize = 200;

/// A precision-recall curve and what is read off it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrCurve {
    /// `(precision, recall)` at thresholds `i / 200`.
    pub points: Vec<[f64; 2]>,
    /// Trapezoid area under precision over recall.
    pub auc: f64,
    /// The best F1 over the thresholds, with its precision, recall and threshold.
    pub(crate) f1: f64,
    pub(crate) precision: f64,
    pub(crate) recall: f64,
    pub(crate) threshold: f64,
}

/// The curve of `scores` (one per (room, query) pair) against `positive` (the query is of that
/// room): a pair matches when its score is above the threshold; precision is 1 when nothing
/// matches. Thresholds compare in f32, as a float32 tensor against a Python float does.
pub fn precision_recall(scores: &[f32], positive: &[bool]) -> PrCurve {
    let positives = positive.iter().filter(|p| **p).count() as f64;
    let mut points = Vec::with_capacity(STEPS + 1);
    let (mut f1, mut best) = (-1.0f64, (1.0, 0.0, 0.0));
    for i in 0..=STEPS {
        let thr = (i as f64 / STEPS as f64) as f32;
        let (mut matches, mut tp) = (0usize, 0usize);
        for (s, p) in scores.iter().zip(positive) {
            if *s > thr {
                matches += 1;
                tp += *p as usize;
            }
        }
        let precision = if matches == 0 {
            1.0
        } else {
            tp as f64 / matches as f64
        };
        let recall = if positives == 0.0 {
            0.0
        } else {
            tp as f64 / positives
        };
        let f = if precision + recall > 0.0 {
            2.0 * precision * recall / (precision + recall)
        } else {
            0.0
        };
        if f > f1 {
            f1 = f;
            best = (precision, recall, i as f64 / STEPS as f64);
        }
        points.push([precision, recall]);
    }
    PrCurve {
        auc: trapezoid_area(&points),
        points,
        f1: f1.max(0.0),
        precision: best.0,
        recall: best.1,
        threshold: best.2,
    }
}

/// `|∫ precision d(recall)|` by the trapezoid rule in threshold order.
pub(crate) fn trapezoid_area(points: &[[f64; 2]]) -> f64 {
    points
        .windows(2)
        .map(|w| (w[1][1] - w[0][1]) * (w[0][0] + w[1][0]) / 2.0)
        .sum::<f64>()
        .abs()
}
