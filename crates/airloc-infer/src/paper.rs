//! The paper's published accuracies on Reloc110 (test split, K = 1, 2, 3, 5, 10), the yardstick
//! the synthetic world is calibrated against.

use crate::methods::Method;

/// The K of the paper's Table I columns.
pub const KS: [usize; 5] = [1, 2, 3, 5, 10];

/// Table I and, for `appearance`, the ablation's "AirLoc (w/o Geometry)" row (Table IV; K = 1,
/// 2, 3 only). Percent.
pub fn table_one(method: Method) -> &'static [f64] {
    match method {
        Method::Airloc => &[75.35, 87.26, 91.75, 94.35, 98.32],
        Method::Appearance => &[74.14, 85.86, 90.97],
        Method::Netvlad => &[58.01, 74.16, 79.89, 90.02, 95.37],
        Method::NetvladMean => &[40.64, 61.55, 69.88, 78.69, 84.81],
        Method::Gcn => &[61.31, 76.57, 86.30, 91.61, 96.62],
        Method::GcnMean => &[41.31, 49.14, 51.65, 61.67, 65.64],
    }
}

/// The paper's accuracy of `method` at `k`, where it published one.
pub fn accuracy(method: Method, k: usize) -> Option<f64> {
    let i = KS.iter().position(|&x| x == k)?;
    table_one(method).get(i).copied()
}

/// How close the synthetic world is held to the paper at K = 1, 2, 3 (points): appearance
/// and whole-image NetVLAD are the calibration targets.
pub fn calibration_tolerance(method: Method) -> Option<f64> {
    match method {
        Method::Appearance => Some(3.0),
        Method::Netvlad => Some(5.0),
        _ => None,
    }
}

/// The K at which the calibration is held.
pub const CALIBRATION_KS: [usize; 3] = [1, 2, 3];
