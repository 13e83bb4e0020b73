//! A host kernel for the appearance stage on CPU devices: every room object's cosine with every
//! query object, the max within each room, streaming the database once (it is memory-bound: a
//! general matrix product packs the database first, which costs more than the products).

/// Multiply-add, fused where the CPU has it.
trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

struct Fused;
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

struct Plain;
impl MulAdd for Plain {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

const LANES: usize = 8;
/// Query objects whose dot products share one pass over a room object.
const GROUP: usize = 4;

#[inline(always)]
fn dots<M: MulAdd, const G: usize>(row: &[f32], qs: [&[f32]; G]) -> [f32; G] {
    let mut acc = [[0.0f32; LANES]; G];
    let n = row.len() / LANES * LANES;
    for k in (0..n).step_by(LANES) {
        let a = &row[k..k + LANES];
        for g in 0..G {
            let b = &qs[g][k..k + LANES];
            for l in 0..LANES {
                acc[g][l] = M::mul_add(a[l], b[l], acc[g][l]);
            }
        }
    }
    let mut out = [0.0f32; G];
    for g in 0..G {
        let mut s = acc[g].iter().sum::<f32>();
        for k in n..row.len() {
            s = M::mul_add(row[k], qs[g][k], s);
        }
        out[g] = s;
    }
    out
}

/// `best[r * nq + j] = max_z (rows[r*Z + z] · queries[j])` over the real rows of room `r`
/// (`counts[r]` of them) for rooms `r0..r0 + best.len() / nq`.
#[inline(always)]
fn rooms_max<M: MulAdd>(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    queries: &[f32],
    dim: usize,
    r0: usize,
    best: &mut [f32],
) {
    let nq = queries.len() / dim;
    for (i, out) in best.chunks_mut(nq).enumerate() {
        let r = r0 + i;
        out.fill(f32::NEG_INFINITY);
        for z in 0..counts[r] {
            let row = &rows[(r * zmax + z) * dim..(r * zmax + z + 1) * dim];
            let mut j = 0;
            while j + GROUP <= nq {
                let qs: [&[f32]; GROUP] =
                    std::array::from_fn(|g| &queries[(j + g) * dim..(j + g + 1) * dim]);
                for (g, v) in dots::<M, GROUP>(row, qs).into_iter().enumerate() {
                    out[j + g] = out[j + g].max(v);
                }
                j += GROUP;
            }
            while j < nq {
                let [v] = dots::<M, 1>(row, [&queries[j * dim..(j + 1) * dim]]);
                out[j] = out[j].max(v);
                j += 1;
            }
        }
    }
}

/// Dot products of two rows with four queries (all equally long): 8 accumulators, 6 loads per
/// 8 fused multiply-adds.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dots2x4_avx2(a: &[f32], b: &[f32], q: [&[f32]; 4]) -> [[f32; 4]; 2] {
    use std::arch::x86_64::*;
    let n = a.len();
    let blocks = n / 8 * 8;
    // SAFETY (whole body): every load reads 8 floats at k with k + 8 <= n; all slices are n long.
    unsafe {
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let pq = [q[0].as_ptr(), q[1].as_ptr(), q[2].as_ptr(), q[3].as_ptr()];
        let mut acc = [_mm256_setzero_ps(); 8];
        let mut k = 0;
        while k < blocks {
            let x = _mm256_loadu_ps(pa.add(k));
            let y = _mm256_loadu_ps(pb.add(k));
            for g in 0..4 {
                let v = _mm256_loadu_ps(pq[g].add(k));
                acc[g] = _mm256_fmadd_ps(x, v, acc[g]);
                acc[g + 4] = _mm256_fmadd_ps(y, v, acc[g + 4]);
            }
            k += 8;
        }
        let mut out = [[0.0f32; 4]; 2];
        for g in 0..8 {
            let mut lanes = [0.0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), acc[g]);
            out[g / 4][g % 4] = lanes.iter().sum();
        }
        for k in blocks..n {
            for g in 0..4 {
                out[0][g] = a[k].mul_add(q[g][k], out[0][g]);
                out[1][g] = b[k].mul_add(q[g][k], out[1][g]);
            }
        }
        out
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rooms_max_avx2(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    queries: &[f32],
    dim: usize,
    r0: usize,
    best: &mut [f32],
) {
    let nq = queries.len() / dim;
    let query = |j: usize| &queries[j * dim..(j + 1) * dim];
    for (i, out) in best.chunks_mut(nq).enumerate() {
        let r = r0 + i;
        let row = |z: usize| &rows[(r * zmax + z) * dim..(r * zmax + z + 1) * dim];
        out.fill(f32::NEG_INFINITY);
        let n = counts[r];
        let mut z = 0;
        while z < n {
            let pair = z + 1 < n;
            let (a, b) = (row(z), row(if pair { z + 1 } else { z }));
            let mut j = 0;
            while j + 4 <= nq {
                let qs: [&[f32]; 4] = std::array::from_fn(|g| query(j + g));
                // SAFETY: avx2 and fma are enabled here; every slice is dim long.
                let v = unsafe { dots2x4_avx2(a, b, qs) };
                for g in 0..4 {
                    out[j + g] = out[j + g].max(v[0][g]).max(v[1][g]);
                }
                j += 4;
            }
            while j < nq {
                for x in [a, b] {
                    let [v] = dots::<Fused, 1>(x, [query(j)]);
                    out[j] = out[j].max(v);
                }
                j += 1;
            }
            z += 2;
        }
    }
}

fn rooms_max_best(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    queries: &[f32],
    dim: usize,
    r0: usize,
    best: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        unsafe { rooms_max_avx2(rows, zmax, counts, queries, dim, r0, best) };
        return;
    }
    rooms_max::<Plain>(rows, zmax, counts, queries, dim, r0, best)
}

/// `[R, Q]` maxima of dot products between the unit room objects `rows` (`R*Z x dim`, room `r`
/// owning rows `r*Z .. r*Z + counts[r]`) and the unit query objects `queries` (`Q x dim`),
/// rooms split across the available cores.
pub fn room_max_dots(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    queries: &[f32],
    dim: usize,
) -> Vec<f32> {
    let rooms = counts.len();
    let nq = queries.len() / dim.max(1);
    let mut best = vec![0.0f32; rooms * nq];
    if rooms == 0 || nq == 0 {
        return best;
    }
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(rooms);
    let per = rooms.div_ceil(threads);
    std::thread::scope(|s| {
        for (t, chunk) in best.chunks_mut(per * nq).enumerate() {
            s.spawn(move || rooms_max_best(rows, zmax, counts, queries, dim, t * per, chunk));
        }
    });
    best
}
