//! The 12 geometric features of an object (paper eq. 4; REFERENCE.md section 2).

/// Why an object has no features.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FeatureError {
    /// Fewer than 2 keypoints (the count).
    #[error("geometric features need at least 2 keypoints, found {0}")]
    TooFewKeypoints(usize),
    /// A keypoint position is NaN or infinite.
    #[error("keypoint positions must be finite")]
    NonFinite,
    /// One object of several failed.
    #[error("object {object}: {source}")]
    Object {
        /// Its index.
        object: usize,
        /// Why.
        #[source]
        source: Box<FeatureError>,
    },
}

type Result<T, E = FeatureError> = std::result::Result<T, E>;

/// Number of geometric features per object.
pub const GEOMETRIC_FEATURES: usize = 12;

/// `[mean(2), std(2, unbiased), m1(2) = 0, m2(2), m3(2), s(2)]` of keypoint positions `P: N x 2`
/// (the order the file stores them, (row, col) in the release), computed in f64, stored f32.
/// `m2`, `m3` are biased central moments per column; `s` are the singular values of `P` itself.
pub fn geometric_features(points: &[[f64; 2]]) -> Result<[f32; GEOMETRIC_FEATURES]> {
    let n = points.len();
    if n < 2 {
        return Err(FeatureError::TooFewKeypoints(n));
    }
    if points
        .iter()
        .any(|p| !p[0].is_finite() || !p[1].is_finite())
    {
        return Err(FeatureError::NonFinite);
    }
    let nf = n as f64;
    let mut out = [0.0f32; GEOMETRIC_FEATURES];
    for c in 0..2 {
        let mean = points.iter().map(|p| p[c]).sum::<f64>() / nf;
        let (mut m2, mut m3) = (0.0, 0.0);
        for p in points {
            let d = p[c] - mean;
            m2 += d * d;
            m3 += d * d * d;
        }
        out[c] = mean as f32;
        out[2 + c] = (m2 / (nf - 1.0)).sqrt() as f32;
        out[4 + c] = 0.0; // the first central moment, zero by definition
        out[6 + c] = (m2 / nf) as f32;
        out[8 + c] = (m3 / nf) as f32;
    }
    let [s1, s2] = singular_values(points);
    out[10] = s1 as f32;
    out[11] = s2 as f32;
    Ok(out)
}

/// Singular values of an `N x 2` matrix, largest first: square roots of the eigenvalues of
/// `PᵀP`, the smaller one as `det / λ_max` to keep its precision.
fn singular_values(points: &[[f64; 2]]) -> [f64; 2] {
    let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
    for p in points {
        a += p[0] * p[0];
        b += p[0] * p[1];
        c += p[1] * p[1];
    }
    let half_trace = 0.5 * (a + c);
    let disc = (0.25 * (a - c) * (a - c) + b * b).sqrt();
    let big = half_trace + disc;
    let small = if big > 0.0 {
        ((a * c - b * b) / big).max(0.0)
    } else {
        0.0
    };
    [big.sqrt(), small.sqrt()]
}
