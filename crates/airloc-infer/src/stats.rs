//! 95 % intervals for accuracies over queries: Wilson's score interval for one method, and the
//! paired (McNemar) interval for the difference of two methods asked the same queries.

use serde::Serialize;

/// The normal quantile of a two-sided 95 % interval.
const Z95: f64 = 1.959_963_984_540_054;

/// Wilson's 95 % score interval of a proportion `correct / n` (`[0, 1]` when `n` is 0).
pub fn wilson_interval(correct: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (n, p) = (n as f64, correct as f64 / n as f64);
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// How one method's accuracy differs from another's on the same queries.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PairedGain {
    /// Accuracy of the first minus the second (a fraction, as `accuracy`).
    pub gain: f64,
    /// Its 95 % interval (normal approximation to the paired difference).
    pub interval: [f64; 2],
    /// Queries the first answers right and the second wrong.
    pub won: usize,
    /// Queries the second answers right and the first wrong.
    pub lost: usize,
}

/// The paired difference of two methods' hits on the same queries, in the same order; `None`
/// when the lists differ in length or are empty.
pub(crate) fn paired_gain(first: &[bool], second: &[bool]) -> Option<PairedGain> {
    if first.len() != second.len() || first.is_empty() {
        return None;
    }
    let n = first.len() as f64;
    let won = first
        .iter()
        .zip(second)
        .filter(|(a, b)| **a && !**b)
        .count();
    let lost = first
        .iter()
        .zip(second)
        .filter(|(a, b)| !**a && **b)
        .count();
    let (w, l) = (won as f64, lost as f64);
    let gain = (w - l) / n;
    // Variance of the mean of per-query differences in {-1, 0, 1}.
    let var = ((w + l) / n - gain * gain) / n;
    let half = Z95 * var.max(0.0).sqrt();
    Some(PairedGain {
        gain,
        interval: [gain - half, gain + half],
        won,
        lost,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_the_textbook_values() {
        // 50 of 100: 0.4038 to 0.5962; 0 of 10: 0 to 0.2775; bounds stay in [0, 1].
        let [lo, hi] = wilson_interval(50, 100);
        assert!(
            (lo - 0.4038).abs() < 1e-4 && (hi - 0.5962).abs() < 1e-4,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson_interval(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-4, "{hi}");
        let [lo, hi] = wilson_interval(10, 10);
        assert!(
            (hi - 1.0).abs() < 1e-12 && (lo - 0.7225).abs() < 1e-4,
            "{lo}"
        );
        // About +-2.8 points at 74 % over 1,000 queries.
        let [lo, hi] = wilson_interval(741, 1000);
        assert!((hi - lo - 0.0541).abs() < 2e-3, "{}", hi - lo);
    }

    #[test]
    fn paired_gain_counts_disagreements_only() {
        // 1,000 queries, 30 won and 10 lost: +2 points, half-width 1.96 * sqrt((0.04 - 0.0004) / 1000).
        let mut a = vec![true; 1000];
        let mut b = vec![true; 1000];
        a[..10].iter_mut().for_each(|x| *x = false);
        b[10..40].iter_mut().for_each(|x| *x = false);
        let g = paired_gain(&a, &b).unwrap();
        assert_eq!((g.won, g.lost), (30, 10));
        assert!((g.gain - 0.02).abs() < 1e-12);
        let half = Z95 * ((0.04f64 - 0.0004) / 1000.0).sqrt();
        assert!((g.interval[1] - 0.02 - half).abs() < 1e-12);
        assert!(g.interval[0] > 0.0, "the interval excludes no change");
        // Equal hits: no gain and a zero-width interval; unequal lengths: no answer.
        let g = paired_gain(&a, &a).unwrap();
        assert!(g.gain == 0.0 && g.interval == [0.0, 0.0]);
        assert!(paired_gain(&a, &b[1..]).is_none());
    }
}
