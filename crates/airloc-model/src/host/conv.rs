//! Convolutions of one image on host buffers, for the CPU backends: each layer is one GEMM per
//! tile of output rows over a reused im2col buffer, with bias, ReLU and 2 x 2 max pooling done
//! while the tile is in cache, and the output written straight into the next layer's padded
//! input. [`crate::host::superpoint::HostSuperPoint`] runs the network on it.
//!
//! Layout: a [`Padded`] image is `C x (H + 2p) x (W + 2p)` with a zero border of `p` and `2p`
//! spare values at the end (the last row's last tap reads `2p - 1` past the plane), so that a `k x k` tap at `(dy, dx)` of output position `(r, c)` is
//! the flat input `(r * Wp + c) + dy * Wp + dx` (Wp = W + 2p): a contiguous run per channel.
//! Output columns `W..Wp` of that flat grid are computed and dropped.

use rayon::prelude::*;

/// `C x H x W` with a zero border of `pad` (see the module's layout note).
#[derive(Debug, Clone)]
pub struct Padded {
    pub(crate) channels: usize,
    pub(crate) height: usize,
    pub(crate) width: usize,
    pub(crate) pad: usize,
    pub(crate) data: Vec<f32>,
}

impl Padded {
    /// All zeros.
    pub(crate) fn zeros(channels: usize, height: usize, width: usize, pad: usize) -> Padded {
        let (hp, wp) = (height + 2 * pad, width + 2 * pad);
        Padded {
            channels,
            height,
            width,
            pad,
            data: vec![0.0; channels * hp * wp + 2 * pad],
        }
    }

    /// From `C x H x W` row-major values.
    pub fn from_chw(
        values: &[f32],
        channels: usize,
        height: usize,
        width: usize,
        pad: usize,
    ) -> Padded {
        let mut p = Padded::zeros(channels, height, width, pad);
        for c in 0..channels {
            for r in 0..height {
                let src = &values[(c * height + r) * width..][..width];
                let at = p.index(c, r, 0);
                p.data[at..at + width].copy_from_slice(src);
            }
        }
        p
    }

    fn padded_width(&self) -> usize {
        self.width + 2 * self.pad
    }

    fn plane(&self) -> usize {
        (self.height + 2 * self.pad) * self.padded_width()
    }

    /// Flat index of interior value `(c, r, col)`.
    fn index(&self, c: usize, r: usize, col: usize) -> usize {
        c * self.plane() + (r + self.pad) * self.padded_width() + col + self.pad
    }

    /// The interior as `C x H x W` row-major values.
    #[cfg(test)]
    fn to_chw(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.channels * self.height * self.width);
        for c in 0..self.channels {
            for r in 0..self.height {
                let at = self.index(c, r, 0);
                out.extend_from_slice(&self.data[at..at + self.width]);
            }
        }
        out
    }
}

/// What follows the convolution inside its epilogue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Epilogue {
    /// A ReLU on every output value.
    pub relu: bool,
    /// 2 x 2 max pooling, stride 2 (H and W even).
    pub pool: bool,
}

/// A `k x k` convolution, stride 1, padding `k / 2`, `C_out x (C_in k k)` weights as torch
/// stores them.
#[derive(Debug, Clone)]
pub struct HostConv {
    /// Input channels.
    pub c_in: usize,
    pub(crate) c_out: usize,
    pub(crate) k: usize,
    pub(crate) weight: Vec<f32>,
    pub(crate) bias: Vec<f32>,
}

/// A raw pointer that tiles writing disjoint rows may share.
#[derive(Clone, Copy)]
struct Shared(*mut f32);
// SAFETY: every tile writes only its own output rows (see `HostConv::forward`).
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}

impl HostConv {
    /// Output rows per tile: about `target` flat output columns, even when pooling.
    fn tile_rows(&self, height: usize, wp: usize, pool: bool) -> usize {
        // Measured on a frame: minimums of 256 to 1024 columns within 2 %; 4096, 20 % slower.
        let target = (16384 / self.c_out.max(1)).clamp(512, 4096);
        let mut rows = (target / wp).max(1);
        if pool {
            rows = rows.max(2) & !1;
        }
        rows.min(height)
    }

    /// `x` (padding `k / 2`) to the output written into a fresh [`Padded`] with border
    /// `out_pad`, ReLU and pooling applied as `e` says.
    pub fn forward(&self, x: &Padded, e: Epilogue, out_pad: usize) -> Padded {
        let rows = self.tile_rows(x.height, x.padded_width(), e.pool);
        self.forward_tiled(x, e, out_pad, rows)
    }

    /// [`HostConv::forward`] with `rows` output rows per tile (even when pooling).
    fn forward_tiled(&self, x: &Padded, e: Epilogue, out_pad: usize, rows: usize) -> Padded {
        let (k, p) = (self.k, self.k / 2);
        assert!(
            !e.pool || (rows % 2 == 0 && x.height % 2 == 0 && x.width % 2 == 0),
            "pooling takes even sizes and tiles"
        );
        assert_eq!(x.pad, p, "input padding must be k / 2");
        assert_eq!(x.channels, self.c_in, "input channels");
        let (h, w, wp) = (x.height, x.width, x.padded_width());
        let (oh, ow) = if e.pool { (h / 2, w / 2) } else { (h, w) };
        let mut out = Padded::zeros(self.c_out, oh, ow, out_pad);
        let tiles = h.div_ceil(rows);
        let depth = self.c_in * k * k;
        let plane = x.plane();
        let (out_plane, out_wp) = (out.plane(), out.padded_width());
        let dst = Shared(out.data.as_mut_ptr());
        let dst_len = out.data.len();
        (0..tiles).into_par_iter().for_each_init(
            || (Vec::<f32>::new(), Vec::<f32>::new()),
            |(col, acc), t| {
                let r0 = t * rows;
                let nr = rows.min(h - r0);
                let n = nr * wp;
                let start = r0 * wp;
                // im2col: row (ci, dy, dx) of `col` is the input run at the tap's offset.
                col.resize(depth * n, 0.0);
                for ci in 0..self.c_in {
                    for dy in 0..k {
                        for dx in 0..k {
                            let row = (ci * k + dy) * k + dx;
                            let from = ci * plane + start + dy * wp + dx;
                            col[row * n..(row + 1) * n].copy_from_slice(&x.data[from..from + n]);
                        }
                    }
                }
                acc.resize(self.c_out * n, 0.0);
                // SAFETY: `acc` is c_out x n, `weight` c_out x depth, `col` depth x n, all
                // row-major and sized above.
                unsafe {
                    gemm::gemm(
                        self.c_out,
                        n,
                        depth,
                        acc.as_mut_ptr(),
                        1,
                        n as isize,
                        false,
                        self.weight.as_ptr(),
                        1,
                        depth as isize,
                        col.as_ptr(),
                        1,
                        n as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                let dst = dst;
                // SAFETY: rows `r0..r0 + nr` (pooled: half of them) of every channel belong to
                // this tile only, and each row lies inside `out.data`.
                let out_row = |co: usize, row: usize, len: usize| unsafe {
                    let at = co * out_plane + (row + out_pad) * out_wp + out_pad;
                    debug_assert!(at + len <= dst_len);
                    std::slice::from_raw_parts_mut(dst.0.add(at), len)
                };
                for co in 0..self.c_out {
                    let b = self.bias[co];
                    let a = &acc[co * n..(co + 1) * n];
                    let rows_out = if e.pool { nr / 2 } else { nr };
                    for r in 0..rows_out {
                        let o = out_row(co, if e.pool { r0 / 2 + r } else { r0 + r }, ow);
                        if e.pool {
                            // max commutes with the bias and the ReLU: pooled first, exactly.
                            let (top, bottom) =
                                (&a[2 * r * wp..][..w], &a[(2 * r + 1) * wp..][..w]);
                            for ((d, t), u) in o
                                .iter_mut()
                                .zip(top.chunks_exact(2))
                                .zip(bottom.chunks_exact(2))
                            {
                                *d = t[0].max(t[1]).max(u[0].max(u[1]));
                            }
                        } else {
                            o.copy_from_slice(&a[r * wp..][..w]);
                        }
                        if e.relu {
                            o.iter_mut().for_each(|v| *v = (*v + b).max(0.0));
                        } else {
                            o.iter_mut().for_each(|v| *v += b);
                        }
                    }
                }
            },
        );
        out
    }
}

impl HostConv {
    /// A 1 x 1 convolution over channels `first..first + c_in` of `x` (no border), plus the
    /// bias: `C_out x H x W` row-major.
    pub fn pointwise(&self, x: &Padded, first: usize) -> Vec<f32> {
        assert_eq!(self.k, 1, "pointwise takes a 1 x 1 convolution");
        assert_eq!(x.pad, 0, "pointwise input has no border");
        assert!(first + self.c_in <= x.channels, "input channels");
        let n = x.height * x.width;
        let mut out = vec![0.0f32; self.c_out * n];
        // SAFETY: `out` is c_out x n; `weight` c_out x c_in; the rhs reads c_in rows of n values
        // starting at channel `first`, inside `x.data` (checked above).
        unsafe {
            gemm::gemm(
                self.c_out,
                n,
                self.c_in,
                out.as_mut_ptr(),
                1,
                n as isize,
                false,
                self.weight.as_ptr(),
                1,
                self.c_in as isize,
                x.data.as_ptr().add(first * x.plane()),
                1,
                x.plane() as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::Rayon(0),
            );
        }
        for (row, &b) in out.chunks_exact_mut(n).zip(&self.bias) {
            row.iter_mut().for_each(|v| *v += b);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 40) as f32 / 16777216.0 - 0.5
            })
            .collect()
    }

    /// The definition: zero padding k / 2, then bias, ReLU, 2 x 2 max pooling; `C x H x W`.
    fn direct(conv: &HostConv, x: &[f32], h: usize, w: usize, e: Epilogue) -> Vec<f32> {
        let (k, p) = (conv.k as isize, (conv.k / 2) as isize);
        let mut y = vec![0.0f32; conv.c_out * h * w];
        for o in 0..conv.c_out {
            for r in 0..h as isize {
                for c in 0..w as isize {
                    let mut v = f64::from(conv.bias[o]);
                    for i in 0..conv.c_in {
                        for dy in 0..k {
                            for dx in 0..k {
                                let (rr, cc) = (r + dy - p, c + dx - p);
                                if rr < 0 || cc < 0 || rr >= h as isize || cc >= w as isize {
                                    continue;
                                }
                                let wt = conv.weight[((o * conv.c_in + i) * conv.k + dy as usize)
                                    * conv.k
                                    + dx as usize];
                                v += f64::from(wt)
                                    * f64::from(x[(i * h + rr as usize) * w + cc as usize]);
                            }
                        }
                    }
                    let v = v as f32;
                    y[(o * h + r as usize) * w + c as usize] = if e.relu { v.max(0.0) } else { v };
                }
            }
        }
        if !e.pool {
            return y;
        }
        let (oh, ow) = (h / 2, w / 2);
        let mut pooled = Vec::with_capacity(conv.c_out * oh * ow);
        for o in 0..conv.c_out {
            for r in 0..oh {
                for c in 0..ow {
                    let at = |rr: usize, cc: usize| y[(o * h + rr) * w + cc];
                    pooled.push(
                        at(2 * r, 2 * c)
                            .max(at(2 * r, 2 * c + 1))
                            .max(at(2 * r + 1, 2 * c))
                            .max(at(2 * r + 1, 2 * c + 1)),
                    );
                }
            }
        }
        pooled
    }

    // The project's NaN-safe comparison: infinite on a NaN, an infinity or a length mismatch.
    use crate::parity::max_abs_diff as worst;

    #[test]
    fn tiled_convolutions_equal_the_definition() {
        let (c_in, c_out, h, w) = (5, 7, 6, 10);
        let conv = HostConv {
            c_in,
            c_out,
            k: 3,
            weight: values(c_out * c_in * 9, 1),
            bias: values(c_out, 2),
        };
        let x = values(c_in * h * w, 3);
        let input = Padded::from_chw(&x, c_in, h, w, 1);
        for (relu, pool) in [(false, false), (true, false), (true, true), (false, true)] {
            let e = Epilogue { relu, pool };
            let want = direct(&conv, &x, h, w, e);
            // One tile, tiles that split the image unevenly, and one row per tile.
            for rows in [6, 4, 2, 1] {
                if pool && rows % 2 == 1 {
                    continue;
                }
                for out_pad in [0, 1] {
                    let got = conv.forward_tiled(&input, e, out_pad, rows);
                    assert_eq!((got.channels, got.pad), (c_out, out_pad));
                    // The border stays zero: the next layer's padding.
                    let interior = got.to_chw();
                    let sum_all: f32 = got.data.iter().map(|v| v.abs()).sum();
                    let sum_in: f32 = interior.iter().map(|v| v.abs()).sum();
                    assert!(
                        (sum_all - sum_in).abs() < 1e-4,
                        "non-zero border: {relu} {pool} {rows}"
                    );
                    let err = worst(&interior, &want);
                    assert!(
                        err < 1e-5,
                        "relu {relu} pool {pool} rows {rows} pad {out_pad}: {err}"
                    );
                }
            }
        }
    }

    #[test]
    fn pointwise_reads_the_channels_it_is_given() {
        let (c_all, first, c_in, c_out, h, w) = (9, 4, 5, 3, 3, 7);
        let conv = HostConv {
            c_in,
            c_out,
            k: 1,
            weight: values(c_out * c_in, 4),
            bias: values(c_out, 5),
        };
        let x = values(c_all * h * w, 6);
        let got = conv.pointwise(&Padded::from_chw(&x, c_all, h, w, 0), first);
        let want = direct(
            &conv,
            &x[first * h * w..(first + c_in) * h * w],
            h,
            w,
            Epilogue {
                relu: false,
                pool: false,
            },
        );
        assert!(worst(&got, &want) < 1e-5);
    }
}
