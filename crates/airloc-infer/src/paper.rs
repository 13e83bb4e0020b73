//! The paper's published accuracies on Reloc110 (test split, K = 1, 2, 3, 5, 10), the yardstick
//! the synthetic world is calibrated against. The numbers are each method's
//! [`Facts`](crate::methods::Facts).

use crate::methods::Method;

/// The K of the paper's Table I columns.
pub const KS: [usize; 5] = [1, 2, 3, 5, 10];

/// The paper's accuracy of `method` at `k` in percent, where it published one.
pub fn accuracy(method: Method, k: usize) -> Option<f64> {
    let i = KS.iter().position(|&x| x == k)?;
    method.facts().paper.get(i).copied()
}

/// How close the synthetic world is held to the paper at [`CALIBRATION_KS`] (points):
/// appearance and whole-image NetVLAD are the calibration targets.
pub fn calibration_tolerance(method: Method) -> Option<f64> {
    method.facts().calibration
}

/// The K at which the calibration is held.
pub const CALIBRATION_KS: [usize; 3] = [1, 2, 3];
