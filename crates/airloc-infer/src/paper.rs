//! The paper's published accuracies on Reloc110 (test split, K = 1, 2, 3, 5, 10), the yardstick
//! the synthetic world is calibrated against. The numbers are each method's
//! [`Facts`](crate::methods::Facts).

use crate::methods::Method;

/// The K of the paper's Table I columns.
pub(crate) const KS: [usize; 5] = [1, 2, 3, 5, 10];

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

/// The values of the paper's sweeps: `T_diff` in Table V (at w = 10) and `w` in Table VI (at
/// `T_diff` = 0.1). Its chosen 0.1 and 10 are [`crate::Ensemble::default`].
pub(crate) const T_DIFF_SWEEP: [f32; 6] = [0.01, 0.05, 0.1, 0.2, 0.35, 0.5];
pub(crate) const W_SWEEP: [f32; 5] = [1.0, 5.0, 10.0, 20.0, 50.0];

/// The paper's ensemble first, then every other of the sweeps' grid: what the quickstart
/// evaluates and what training chooses its ensemble from.
pub fn ensemble_grid() -> Vec<crate::Ensemble> {
    let main = crate::Ensemble::default();
    let mut out = vec![main];
    out.extend(
        crate::Ensemble::grid(&T_DIFF_SWEEP, &W_SWEEP)
            .into_iter()
            .filter(|e| *e != main),
    );
    out
}
