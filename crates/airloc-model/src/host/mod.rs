//! The host engines: the networks on host buffers over `gemm` (the GEMM burn's flex backend
//! calls), on the CPU devices ([`crate::Engine::Host`]). Here, matrix products over a
//! bounds-checked strided [`View`]; [`conv`], SuperPoint's convolutions as tiled im2col + GEMM;
//! [`superpoint`], the network on them; [`geometry`], the geometry module forward and backward
//! by hand (the training engine) and by running sums (inference). Which form runs where, and
//! which test holds each to burn's reference: [`crate::engine`].

pub mod conv;
pub mod geometry;
pub mod netvlad;
pub mod superpoint;

/// `fn $name(args) -> R` running `$body` (an `#[inline(always)]` function of the same
/// arguments) compiled for AVX-512 or AVX2 where the CPU has them, so that plain loops
/// vectorise at the width the CPU has. Rust neither reorders nor fuses float operations, so
/// every width gives the same bits.
macro_rules! widest {
    ($(#[$m:meta])* $v:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty = $body:ident;) => {
        $(#[$m])*
        $v fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn avx512($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                fn avx2($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the feature the function is compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use widest;

/// `a · b` in eight running sums, so that the loop vectorises (a float sum in order waits on
/// each add).
#[inline(always)]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Each `dim`-wide row of `rows` divided by its length (at least 1e-12): the unit rows that
/// cosine similarities are dot products of, with the length from `dot`'s eight running sums.
pub fn unit_rows(rows: &mut [f32], dim: usize) {
    for row in rows.chunks_exact_mut(dim.max(1)) {
        let norm = unit_norm(row);
        row.iter_mut().for_each(|v| *v /= norm);
    }
}

/// The length [`unit_rows`] divides a row by.
pub fn unit_norm(row: &[f32]) -> f32 {
    dot(row, row).sqrt().max(1e-12)
}

/// A strided `rows x cols` matrix over a slice: element `(r, c)` is `data[r * rs + c * cs]`.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// Row-major, `rows x cols` from the start of `data`.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> View<'a> {
        View::strided(data, rows, cols, cols)
    }

    /// Row-major with `row_stride` values between rows (a block of columns of a wider matrix).
    pub(crate) fn strided(
        data: &'a [f32],
        rows: usize,
        cols: usize,
        row_stride: usize,
    ) -> View<'a> {
        let v = View {
            data,
            rows,
            cols,
            rs: row_stride,
            cs: 1,
        };
        v.check();
        v
    }

    /// The transpose (no copy).
    pub(crate) fn t(self) -> View<'a> {
        View {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }

    fn check(&self) {
        if self.rows > 0 && self.cols > 0 {
            let last = (self.rows - 1) * self.rs + (self.cols - 1) * self.cs;
            assert!(
                last < self.data.len(),
                "matrix view {}x{} past its buffer",
                self.rows,
                self.cols
            );
        }
    }
}

/// How a product runs: on the calling thread, or over rayon's pool.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Threads {
    One,
    Pool,
}

/// `dst = a b` (or `dst += a b` when `accumulate`), `dst` row-major with `dst_stride` values
/// between rows.
pub(crate) fn matmul(
    dst: &mut [f32],
    dst_stride: usize,
    a: View,
    b: View,
    accumulate: bool,
    threads: Threads,
) {
    assert_eq!(a.cols, b.rows, "inner dimensions");
    let (m, n, k) = (a.rows, b.cols, a.cols);
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        (m - 1) * dst_stride + n <= dst.len(),
        "product {m}x{n} past its buffer"
    );
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst[r * dst_stride..r * dst_stride + n].fill(0.0);
            }
        }
        return;
    }
    let par = match threads {
        Threads::One => gemm::Parallelism::None,
        Threads::Pool => gemm::Parallelism::Rayon(0),
    };
    // SAFETY: the views and `dst` were checked to hold every element the product touches.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_stride as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// `a b` as a fresh row-major `rows(a) x cols(b)` buffer.
pub(crate) fn product(a: View, b: View, threads: Threads) -> Vec<f32> {
    let mut out = vec![0.0f32; a.rows * b.cols];
    matmul(&mut out, b.cols, a, b, false, threads);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum();
            }
        }
        out
    }

    #[test]
    fn unit_rows_are_the_exact_unit_rows_to_rounding_and_leave_zero_rows_zero() {
        let dim = 8195; // eight-lane blocks and a tail
        let mut rows: Vec<f32> = (0..3 * dim)
            .map(|i| ((i as f32) * 0.731).sin() * 40.0)
            .collect();
        rows[2 * dim..].fill(0.0);
        let exact: Vec<f64> = rows
            .chunks(dim)
            .flat_map(|r| {
                let n = r
                    .iter()
                    .map(|&v| v as f64 * v as f64)
                    .sum::<f64>()
                    .sqrt()
                    .max(1e-12);
                r.iter().map(move |&v| v as f64 / n)
            })
            .collect();
        // burn's l2_normalize agrees as closely as its own sum allows.
        let device = burn::tensor::Device::flex();
        let burn = crate::nn::to_vec(crate::nn::l2_normalize(
            crate::nn::tensor_from(rows.clone(), [3, dim], &device),
            1,
        ));
        unit_rows(&mut rows, dim);
        for (i, ((&a, &b), &e)) in rows.iter().zip(&burn).zip(&exact).enumerate() {
            let tol = e.abs().max(1e-4);
            assert!((a as f64 - e).abs() <= 1e-6 * tol, "{i}: {a} against {e}");
            assert!(
                (b as f64 - e).abs() <= 1e-5 * tol,
                "{i}: burn's {b} against {e}"
            );
        }
        assert!(rows[2 * dim..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn products_of_views_match_the_definition() {
        let (m, k, n) = (7, 5, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.91).cos()).collect();
        let want = naive(&a, &b, m, k, n);
        let got = product(View::new(&a, m, k), View::new(&b, k, n), Threads::One);
        for (x, y) in got.iter().zip(&want) {
            assert!((x - y).abs() < 1e-5);
        }
        // (bᵀ aᵀ)ᵀ through transposed views, accumulated twice into a strided block.
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect(); // [k, m]
        let mut wide = vec![0.0f32; m * (n + 2)];
        for _ in 0..2 {
            matmul(
                &mut wide,
                n + 2,
                View::new(&at, k, m).t(),
                View::new(&b, k, n),
                true,
                Threads::Pool,
            );
        }
        for i in 0..m {
            for j in 0..n {
                assert!((wide[i * (n + 2) + j] - 2.0 * want[i * n + j]).abs() < 1e-5);
            }
            assert_eq!(wide[i * (n + 2) + n], 0.0);
        }
    }

    #[test]
    #[should_panic(expected = "past its buffer")]
    fn a_view_past_its_buffer_is_refused() {
        View::new(&[0.0; 5], 2, 3);
    }
}
