//! A host kernel for the appearance stage on CPU devices: every room object's cosine with every
//! query object, the max within each room, reading the database once whatever the number of
//! queries. A few query objects (one query) are memory-bound: the rows stream by in chunks that
//! every query passes over. Many (a batch) are compute-bound: a blocked product that runs at the
//! multiply-add rate. Both define each dot product the same way (8 fused lanes over the row in
//! order, the lanes summed in order), so a query's scores do not depend on its batch.

/// Multiply-add, as the portable path does it.
trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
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
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn rooms_max<M: MulAdd>(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    queries: &[f32],
    dim: usize,
    stride: usize,
    r0: usize,
    best: &mut [f32],
) {
    let nq = queries.len() / stride;
    for (i, out) in best.chunks_mut(nq).enumerate() {
        let r = r0 + i;
        out.fill(f32::NEG_INFINITY);
        for z in 0..counts[r] {
            let row = &rows[(r * zmax + z) * dim..(r * zmax + z + 1) * dim];
            let mut j = 0;
            while j + GROUP <= nq {
                let qs: [&[f32]; GROUP] =
                    std::array::from_fn(|g| &queries[(j + g) * stride..][..dim]);
                for (g, v) in dots::<M, GROUP>(row, qs).into_iter().enumerate() {
                    out[j + g] = out[j + g].max(v);
                }
                j += GROUP;
            }
            while j < nq {
                let [v] = dots::<M, 1>(row, [&queries[j * stride..][..dim]]);
                out[j] = out[j].max(v);
                j += 1;
            }
        }
    }
}

/// Floats of a room object's row kept in L1 while every query passes over them.
#[cfg(target_arch = "x86_64")]
const CHUNK: usize = 256;
/// Queries up to which the rows go by chunks (16 chunks of 1 KiB fill half of L1); beyond,
/// the blocked product (measured faster from 17 query objects at 1,000 rooms).
#[cfg(target_arch = "x86_64")]
const CHUNKED_QUERIES: usize = 16;

/// `acc[0][g] += a · q_g` and `acc[1][g] += b · q_g` over floats `k0..k1` (multiples of 8),
/// one 8-lane accumulator each: 6 loads per 8 fused multiply-adds at `G = 4`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn pair_dots<const G: usize>(
    (a, b): (*const f32, *const f32),
    q: [*const f32; G],
    (k0, k1): (usize, usize),
    acc: &mut [[std::arch::x86_64::__m256; G]; 2],
) {
    use std::arch::x86_64::*;
    // SAFETY (whole body): the caller's pointers hold k1 floats, and avx2 and fma are enabled.
    unsafe {
        let (mut x0, mut x1) = (acc[0], acc[1]);
        let mut k = k0;
        while k < k1 {
            let x = _mm256_loadu_ps(a.add(k));
            let y = _mm256_loadu_ps(b.add(k));
            for g in 0..G {
                let v = _mm256_loadu_ps(q[g].add(k));
                x0[g] = _mm256_fmadd_ps(x, v, x0[g]);
                x1[g] = _mm256_fmadd_ps(y, v, x1[g]);
            }
            k += 8;
        }
        *acc = [x0, x1];
    }
}

/// Ask memory for the floats `k..k + CHUNK` of both rows (a hint: past a buffer's end it
/// faults nothing).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn prefetch_chunk((a, b): (*const f32, *const f32), k: usize) {
    use std::arch::x86_64::*;
    for line in (k..k + CHUNK).step_by(16) {
        // SAFETY: a prefetch reads nothing and cannot fault.
        unsafe {
            _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add(line) as *const i8);
            _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(line) as *const i8);
        }
    }
}

/// [`rooms_max`] two room objects at a time, every query passing over a chunk of both rows
/// while it is in L1 (the accumulators kept between chunks), so each row is read from memory
/// once: up to [`CHUNKED_QUERIES`] queries. Each dot product is 8 fused lanes over the row in
/// order, then the lanes summed in order.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn rooms_max_avx2(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    queries: &[f32],
    dim: usize,
    stride: usize,
    r0: usize,
    best: &mut [f32],
) {
    use std::arch::x86_64::*;
    let nq = queries.len() / stride;
    let blocks = dim / LANES * LANES;
    let query = |j: usize| &queries[j * stride..][..dim];
    let mut acc = vec![[_mm256_setzero_ps(); 2]; nq];
    for (i, out) in best.chunks_mut(nq).enumerate() {
        let r = r0 + i;
        let row = |z: usize| &rows[(r * zmax + z) * dim..(r * zmax + z + 1) * dim];
        out.fill(f32::NEG_INFINITY);
        let n = counts[r];
        let mut z = 0;
        while z < n {
            let pair = z + 1 < n;
            let (a, b) = (row(z), row(if pair { z + 1 } else { z }));
            let (pa, pb) = (a.as_ptr(), b.as_ptr());
            acc.fill([_mm256_setzero_ps(); 2]);
            let mut k0 = 0;
            while k0 < blocks {
                let k1 = (k0 + CHUNK).min(blocks);
                prefetch_chunk((pa, pb), k1);
                let mut j = 0;
                while j < nq {
                    let g = (nq - j).min(GROUP);
                    macro_rules! group {
                        ($g:literal) => {{
                            let q: [*const f32; $g] =
                                std::array::from_fn(|t| query(j + t).as_ptr());
                            let mut x: [[__m256; $g]; 2] = [
                                std::array::from_fn(|t| acc[j + t][0]),
                                std::array::from_fn(|t| acc[j + t][1]),
                            ];
                            // SAFETY: every row and query is dim >= k1 floats long.
                            unsafe { pair_dots::<$g>((pa, pb), q, (k0, k1), &mut x) };
                            for t in 0..$g {
                                acc[j + t] = [x[0][t], x[1][t]];
                            }
                        }};
                    }
                    match g {
                        4 => group!(4),
                        3 => group!(3),
                        2 => group!(2),
                        _ => group!(1),
                    }
                    j += g;
                }
                k0 = k1;
            }
            for (j, acc) in acc.iter().enumerate() {
                let q = query(j);
                let v = [finish(acc[0], a, q, blocks), finish(acc[1], b, q, blocks)];
                out[j] = out[j].max(v[0]).max(v[1]);
            }
            z += 2;
        }
    }
}

/// A dot product's 8 lanes summed in order, then the tail `blocks..` fused onto the sum.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn finish(acc: std::arch::x86_64::__m256, row: &[f32], q: &[f32], blocks: usize) -> f32 {
    let mut lanes = [0.0f32; LANES];
    // SAFETY: `lanes` holds 8 floats (an unaligned store needs nothing else).
    unsafe { std::arch::x86_64::_mm256_storeu_ps(lanes.as_mut_ptr(), acc) };
    let mut s = lanes.iter().sum::<f32>();
    for k in blocks..row.len() {
        s = row[k].mul_add(q[k], s);
    }
    s
}

/// Floats of every row in one block of the tiled kernel (2 KiB).
#[cfg(target_arch = "x86_64")]
const KBLOCK: usize = 512;
/// Room objects packed together (a block of them is 128 KiB, in L2; the tile 2 MiB).
#[cfg(target_arch = "x86_64")]
const TILE: usize = 64;
/// Queries whose accumulators are kept while a tile's blocks go by (96 KiB of them).
#[cfg(target_arch = "x86_64")]
const QTILE: usize = 48;

/// One instruction set's register block for [`rooms_max_tiled`]: a register holds the 8
/// lanes of [`Block::PER`] dot products side by side (one room object's with `PER` queries),
/// and one call multiplies up to [`Block::QB`] registers of queries by [`Block::RB`] rows.
#[cfg(target_arch = "x86_64")]
trait Block {
    type Acc: Copy;
    /// Queries in one register.
    const PER: usize;
    const QB: usize;
    const RB: usize;
    fn zero() -> Self::Acc;
    /// The 8 lanes of the `t`-th query in `acc`.
    fn lanes(acc: Self::Acc, t: usize) -> std::arch::x86_64::__m256;
    /// `acc[(i + h) * na + a + g] += row_{i+h} · (register a + g's queries)` over one block of
    /// `kb` floats for `g < regs` and `h < rows` (`at = (i, a, na)`, `shape = (regs, rows)`), with `q` the block of register `a` (register
    /// `a + g` is `g * PER * kb` floats on) and `r` row `i`'s (each row `kb` floats on).
    ///
    /// # Safety
    /// The panels hold `regs` registers' and `rows` rows' blocks; the CPU has the instructions.
    unsafe fn dots(
        q: *const f32,
        r: *const f32,
        kb: usize,
        acc: &mut [Self::Acc],
        at: (usize, usize, usize),
        shape: (usize, usize),
    );
}

/// AVX2: one query a register, 3 queries by 4 rows (12 accumulators).
#[cfg(target_arch = "x86_64")]
struct Avx2;

#[cfg(target_arch = "x86_64")]
impl Block for Avx2 {
    type Acc = std::arch::x86_64::__m256;
    const PER: usize = 1;
    const QB: usize = 3;
    const RB: usize = 4;
    #[inline(always)]
    fn zero() -> Self::Acc {
        // SAFETY: the callers are compiled with avx2.
        unsafe { std::arch::x86_64::_mm256_setzero_ps() }
    }
    #[inline(always)]
    fn lanes(acc: Self::Acc, _: usize) -> std::arch::x86_64::__m256 {
        acc
    }
    #[inline(always)]
    unsafe fn dots(
        q: *const f32,
        r: *const f32,
        kb: usize,
        acc: &mut [Self::Acc],
        at: (usize, usize, usize),
        shape: (usize, usize),
    ) {
        macro_rules! dots {
            ($g:literal, $h:literal) => {
                // SAFETY: as the caller promises.
                unsafe { block_dots::<$g, $h>(q, r, kb, acc, at) }
            };
        }
        match shape {
            (3, 4) => dots!(3, 4),
            (3, 3) => dots!(3, 3),
            (3, 2) => dots!(3, 2),
            (3, _) => dots!(3, 1),
            (2, 4) => dots!(2, 4),
            (2, 3) => dots!(2, 3),
            (2, 2) => dots!(2, 2),
            (2, _) => dots!(2, 1),
            (_, 4) => dots!(1, 4),
            (_, 3) => dots!(1, 3),
            (_, 2) => dots!(1, 2),
            (_, _) => dots!(1, 1),
        }
    }
}

/// AVX-512: two queries a register (each half the same 8 fused lanes as AVX2's), 4 registers
/// (8 queries) by 6 rows (24 accumulators); a row's 8 floats are broadcast to both halves.
#[cfg(target_arch = "x86_64")]
struct Avx512;

#[cfg(target_arch = "x86_64")]
impl Block for Avx512 {
    type Acc = std::arch::x86_64::__m512;
    const PER: usize = 2;
    const QB: usize = 4;
    const RB: usize = 6;
    #[inline(always)]
    fn zero() -> Self::Acc {
        // SAFETY: the callers are compiled with avx512f.
        unsafe { std::arch::x86_64::_mm512_setzero_ps() }
    }
    #[inline(always)]
    fn lanes(acc: Self::Acc, t: usize) -> std::arch::x86_64::__m256 {
        use std::arch::x86_64::*;
        // SAFETY: the callers are compiled with avx512f and avx512dq.
        unsafe {
            if t == 0 {
                _mm512_castps512_ps256(acc)
            } else {
                _mm512_extractf32x8_ps::<1>(acc)
            }
        }
    }
    #[inline(always)]
    unsafe fn dots(
        q: *const f32,
        r: *const f32,
        kb: usize,
        acc: &mut [Self::Acc],
        at: (usize, usize, usize),
        shape: (usize, usize),
    ) {
        macro_rules! dots {
            ($g:literal, $h:literal) => {
                // SAFETY: as the caller promises.
                unsafe { block_dots_paired::<$g, $h>(q, r, kb, acc, at) }
            };
        }
        match shape {
            (4, 6) => dots!(4, 6),
            (4, 5) => dots!(4, 5),
            (4, 4) => dots!(4, 4),
            (4, 3) => dots!(4, 3),
            (4, 2) => dots!(4, 2),
            (4, _) => dots!(4, 1),
            (3, 6) => dots!(3, 6),
            (3, 5) => dots!(3, 5),
            (3, 4) => dots!(3, 4),
            (3, 3) => dots!(3, 3),
            (3, 2) => dots!(3, 2),
            (3, _) => dots!(3, 1),
            (2, 6) => dots!(2, 6),
            (2, 5) => dots!(2, 5),
            (2, 4) => dots!(2, 4),
            (2, 3) => dots!(2, 3),
            (2, 2) => dots!(2, 2),
            (2, _) => dots!(2, 1),
            (_, 6) => dots!(1, 6),
            (_, 5) => dots!(1, 5),
            (_, 4) => dots!(1, 4),
            (_, 3) => dots!(1, 3),
            (_, 2) => dots!(1, 2),
            (_, _) => dots!(1, 1),
        }
    }
}

/// The queries' floats `0..dim/8*8`, block by block, `per` queries interleaved 8 floats at a
/// time (the last group padded with zeros): in block `k0..k0 + kb`, query `j`'s floats
/// `k0 + 8s..k0 + 8s + 8` at `n * k0 + (j / per) * per * kb + per * 8 * s + (j % per) * 8`, `n`
/// the queries rounded up to `per`. So a block of every query is contiguous, and a register's
/// queries are one load.
#[cfg(target_arch = "x86_64")]
fn pack_queries(queries: &[f32], dim: usize, per: usize) -> Vec<f32> {
    let nq = queries.len() / dim.max(1);
    let n = nq.div_ceil(per) * per;
    let blocks = dim / LANES * LANES;
    let mut out = vec![0.0f32; n * blocks];
    let mut k0 = 0;
    while k0 < blocks {
        let kb = (blocks - k0).min(KBLOCK);
        for j in 0..nq {
            let base = n * k0 + (j / per) * per * kb + (j % per) * LANES;
            let from = &queries[j * dim + k0..][..kb];
            for (s, lanes) in from.chunks_exact(LANES).enumerate() {
                out[base + per * LANES * s..][..LANES].copy_from_slice(lanes);
            }
        }
        k0 += kb;
    }
    out
}

/// `acc[(i + h) * nq + j + g] += row_{i+h} · query_{j+g}` over one block of `kb` floats, with
/// `q` and `r` the block's first query and row (each `kb` floats apart).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
unsafe fn block_dots<const G: usize, const H: usize>(
    q: *const f32,
    r: *const f32,
    kb: usize,
    acc: &mut [std::arch::x86_64::__m256],
    (i, j, nq): (usize, usize, usize),
) {
    use std::arch::x86_64::*;
    let mut x: [[__m256; H]; G] =
        std::array::from_fn(|g| std::array::from_fn(|h| acc[(i + h) * nq + j + g]));
    // SAFETY (whole body): the caller's panels hold G and H blocks of kb floats; avx2 and fma
    // are enabled.
    unsafe {
        let mut k = 0;
        while k < kb {
            let v: [__m256; G] = std::array::from_fn(|g| _mm256_loadu_ps(q.add(g * kb + k)));
            for h in 0..H {
                let w = _mm256_loadu_ps(r.add(h * kb + k));
                for g in 0..G {
                    x[g][h] = _mm256_fmadd_ps(w, v[g], x[g][h]);
                }
            }
            k += 8;
        }
    }
    for g in 0..G {
        for h in 0..H {
            acc[(i + h) * nq + j + g] = x[g][h];
        }
    }
}

/// [`block_dots`] with two queries a register: `q` the block of a pair of queries interleaved
/// 8 floats at a time (pairs `2 * kb` floats apart), each row's 8 floats broadcast to both
/// halves, so each half is the same fused multiply-add on the same lanes.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
unsafe fn block_dots_paired<const G: usize, const H: usize>(
    q: *const f32,
    r: *const f32,
    kb: usize,
    acc: &mut [std::arch::x86_64::__m512],
    (i, j, na): (usize, usize, usize),
) {
    use std::arch::x86_64::*;
    let mut x: [[__m512; H]; G] =
        std::array::from_fn(|g| std::array::from_fn(|h| acc[(i + h) * na + j + g]));
    // SAFETY (whole body): the caller's panels hold G pairs' and H rows' blocks of kb floats;
    // avx512f and avx512dq are enabled.
    unsafe {
        let mut k = 0;
        while k < kb {
            let v: [__m512; G] =
                std::array::from_fn(|g| _mm512_loadu_ps(q.add(g * 2 * kb + 2 * k)));
            for h in 0..H {
                let w = _mm512_broadcast_f32x8(_mm256_loadu_ps(r.add(h * kb + k)));
                for g in 0..G {
                    x[g][h] = _mm512_fmadd_ps(w, v[g], x[g][h]);
                }
            }
            k += 8;
        }
    }
    for g in 0..G {
        for h in 0..H {
            acc[(i + h) * na + j + g] = x[g][h];
        }
    }
}

/// [`rooms_max`] for many queries, as a blocked product: the rows of up to [`TILE`] room
/// objects are packed once, block of [`KBLOCK`] floats after block; for each tile of [`QTILE`]
/// queries every block goes by, each group of `B::QB` registers of queries (held in L1) meeting
/// the tile's rows `B::RB` at a time, the accumulators kept between blocks, and the next
/// block's lines prefetched a few per call while this one is multiplied. The database is read
/// from memory once and the products run at the multiply-add rate; each dot product is still 8
/// fused lanes in order, then the lanes summed in order, so the scores are bit for bit those of
/// [`rooms_max_avx2`] whatever the register block. `packed` is [`pack_queries`] at `B::PER`.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn rooms_max_tiled<B: Block>(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    packed: &[f32],
    queries: &[f32],
    dim: usize,
    r0: usize,
    best: &mut [f32],
) {
    use std::arch::x86_64::*;
    let nq = queries.len() / dim;
    let n = nq.div_ceil(B::PER) * B::PER;
    let blocks = dim / LANES * LANES;
    best.fill(f32::NEG_INFINITY);
    let here = best.len() / nq;
    // (room within `best`, row of `rows`) of every real room object, in order.
    let objects: Vec<(usize, usize)> = (0..here)
        .flat_map(|i| (0..counts[r0 + i]).map(move |z| (i, (r0 + i) * zmax + z)))
        .collect();
    // The tile's rows, block by block as the queries are packed; and the accumulators of one
    // tile of queries (in L2 beside a block of the rows).
    let mut panel = vec![0.0f32; TILE * blocks];
    let mut acc = vec![B::zero(); TILE * QTILE.min(n).div_ceil(B::PER)];
    for tile in objects.chunks(TILE) {
        let t = tile.len();
        let mut k0 = 0;
        while k0 < blocks {
            let kb = (blocks - k0).min(KBLOCK);
            for (i, &(_, row)) in tile.iter().enumerate() {
                panel[t * k0 + i * kb..][..kb].copy_from_slice(&rows[row * dim + k0..][..kb]);
            }
            k0 += kb;
        }
        let mut j0 = 0;
        while j0 < nq {
            let qt = (nq - j0).min(QTILE);
            let na = qt.div_ceil(B::PER);
            let acc = &mut acc[..t * na];
            acc.fill(B::zero());
            let mut k0 = 0;
            while k0 < blocks {
                let kb = (blocks - k0).min(KBLOCK);
                let (qs, rs) = (&packed[n * k0 + j0 * kb..], &panel[t * k0..]);
                // The next block's queries and rows (this tile's next block, or the next query
                // tile's first), asked of memory a few lines a call: the hardware's prefetcher
                // alone leaves the first pass over a block waiting on memory.
                let next = next_block(k0 + kb, j0, qt, nq, blocks);
                let (nq_ptr, nr_ptr, qlines, rlines) = match next {
                    Some((k1, j1, q1, kb1)) => (
                        packed.as_ptr().wrapping_add(n * k1 + j1 * kb1),
                        panel.as_ptr().wrapping_add(t * k1),
                        q1.div_ceil(B::PER) * B::PER * kb1 / 16,
                        t * kb1 / 16,
                    ),
                    None => (packed.as_ptr(), panel.as_ptr(), 0, 0),
                };
                let calls = t.div_ceil(B::RB) * na.div_ceil(B::QB);
                let per = (qlines + rlines).div_ceil(calls);
                let mut line = 0;
                let mut a = 0;
                while a < na {
                    let g = (na - a).min(B::QB);
                    let q = qs[a * B::PER * kb..].as_ptr();
                    let mut i = 0;
                    while i < t {
                        let h = (t - i).min(B::RB);
                        let r = rs[i * kb..].as_ptr();
                        let end = (line + per).min(qlines + rlines);
                        while line < end {
                            let p = if line < qlines {
                                nq_ptr.wrapping_add(line * 16)
                            } else {
                                nr_ptr.wrapping_add((line - qlines) * 16)
                            };
                            // SAFETY: a prefetch reads nothing and cannot fault.
                            unsafe { _mm_prefetch::<_MM_HINT_T1>(p as *const i8) };
                            line += 1;
                        }
                        // SAFETY: the panels hold g registers' and h rows' blocks here.
                        unsafe { B::dots(q, r, kb, acc, (i, a, na), (g, h)) };
                        i += h;
                    }
                    a += g;
                }
                k0 += kb;
            }
            for (i, &(room, row)) in tile.iter().enumerate() {
                let row = &rows[row * dim..][..dim];
                for j in 0..qt {
                    let q = &queries[(j0 + j) * dim..][..dim];
                    let lanes = B::lanes(acc[i * na + j / B::PER], j % B::PER);
                    let v = finish(lanes, row, q, blocks);
                    let out = &mut best[room * nq + j0 + j];
                    *out = out.max(v);
                }
            }
            j0 += qt;
        }
    }
}

/// [`rooms_max_tiled`] on AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn rooms_max_tiled_avx2(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    packed: &[f32],
    queries: &[f32],
    dim: usize,
    r0: usize,
    best: &mut [f32],
) {
    // SAFETY: as the caller promises.
    unsafe { rooms_max_tiled::<Avx2>(rows, zmax, counts, packed, queries, dim, r0, best) }
}

/// [`rooms_max_tiled`] on AVX-512 (F and DQ).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma,avx512f,avx512dq")]
unsafe fn rooms_max_tiled_avx512(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    packed: &[f32],
    queries: &[f32],
    dim: usize,
    r0: usize,
    best: &mut [f32],
) {
    // SAFETY: as the caller promises.
    unsafe { rooms_max_tiled::<Avx512>(rows, zmax, counts, packed, queries, dim, r0, best) }
}

/// The block after block `k1 - kb` of query tile `j0..j0 + qt`: `(k, first query, queries,
/// floats)`, the next tile's first block after a tile's last, `None` after the last tile.
#[cfg(target_arch = "x86_64")]
fn next_block(
    k1: usize,
    j0: usize,
    qt: usize,
    nq: usize,
    blocks: usize,
) -> Option<(usize, usize, usize, usize)> {
    if k1 < blocks {
        return Some((k1, j0, qt, (blocks - k1).min(KBLOCK)));
    }
    let j1 = j0 + qt;
    (j1 < nq).then(|| (0, j1, (nq - j1).min(QTILE), blocks.min(KBLOCK)))
}

/// The instruction sets the kernels are written for, widest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Isa {
    /// The tiled kernel two queries a register (AVX-512 F and DQ); the chunked one on AVX2
    /// (the memory-bound case: a version two queries a register measured no faster).
    Avx512,
    /// Both kernels on AVX2 and FMA.
    Avx2,
    Portable,
}

impl Isa {
    /// Every instruction set this CPU runs, widest first.
    fn available() -> Vec<Isa> {
        let mut out = Vec::new();
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512dq") {
                out.push(Isa::Avx512);
            }
            out.push(Isa::Avx2);
        }
        out.push(Isa::Portable);
        out
    }

    /// The widest this CPU runs.
    fn best() -> Isa {
        static BEST: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
        *BEST.get_or_init(|| Isa::available()[0])
    }
}

#[allow(clippy::too_many_arguments)]
fn rooms_max_chunked(
    isa: Isa,
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    queries: &[f32],
    dim: usize,
    stride: usize,
    r0: usize,
    best: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if isa != Isa::Portable {
        // SAFETY: `isa` is one the CPU has (`Isa::available`), with AVX2 and FMA.
        unsafe { rooms_max_avx2(rows, zmax, counts, queries, dim, stride, r0, best) };
        return;
    }
    let _ = isa;
    rooms_max::<Plain>(rows, zmax, counts, queries, dim, stride, r0, best)
}

/// `[R, Q]` maxima of dot products between the unit room objects `rows` (`R*Z x dim`, room `r`
/// owning rows `r*Z .. r*Z + counts[r]`) and the unit query objects `queries` (`Q x dim`),
/// rooms split across the available cores, on the widest instruction set the CPU has (every
/// one gives the same bits).
pub fn room_max_dots(
    rows: &[f32],
    zmax: usize,
    counts: &[usize],
    queries: &[f32],
    dim: usize,
) -> Vec<f32> {
    room_max_dots_on(Isa::best(), rows, zmax, counts, queries, dim)
}

/// [`room_max_dots`] on `isa`, one of [`Isa::available`].
fn room_max_dots_on(
    isa: Isa,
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
    #[cfg(target_arch = "x86_64")]
    if nq > CHUNKED_QUERIES && isa != Isa::Portable {
        let wide = isa == Isa::Avx512;
        let packed = pack_queries(queries, dim, if wide { Avx512::PER } else { Avx2::PER });
        let packed = &packed;
        std::thread::scope(|s| {
            for (t, chunk) in best.chunks_mut(per * nq).enumerate() {
                let r0 = t * per;
                // SAFETY: the CPU has the instructions of `isa` (`Isa::available`).
                s.spawn(move || unsafe {
                    if wide {
                        rooms_max_tiled_avx512(rows, zmax, counts, packed, queries, dim, r0, chunk)
                    } else {
                        rooms_max_tiled_avx2(rows, zmax, counts, packed, queries, dim, r0, chunk)
                    }
                });
            }
        });
        return best;
    }
    // Queries a whole number of 4 KiB apart share L1's sets; 64 bytes more between them spread
    // them over the sets, so that a chunk of every query stays in L1.
    let stride = if dim.is_multiple_of(1024) {
        dim + 16
    } else {
        dim
    };
    let mut spread = vec![0.0f32; nq * stride];
    for (to, from) in spread
        .chunks_exact_mut(stride)
        .zip(queries.chunks_exact(dim))
    {
        to[..dim].copy_from_slice(from);
    }
    let queries = &spread;
    std::thread::scope(|s| {
        for (t, chunk) in best.chunks_mut(per * nq).enumerate() {
            s.spawn(move || {
                rooms_max_chunked(
                    isa,
                    rows,
                    zmax,
                    counts,
                    queries,
                    dim,
                    stride,
                    t * per,
                    chunk,
                )
            });
        }
    });
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One dot product as the kernels define it: 8 fused lanes in order, the lanes summed in
    /// order, the tail fused onto the sum.
    fn reference(a: &[f32], q: &[f32]) -> f32 {
        let blocks = a.len() / LANES * LANES;
        let mut acc = [0.0f32; LANES];
        for k in 0..blocks {
            acc[k % LANES] = a[k].mul_add(q[k], acc[k % LANES]);
        }
        let mut s = acc.iter().sum::<f32>();
        for k in blocks..a.len() {
            s = a[k].mul_add(q[k], s);
        }
        s
    }

    /// On every instruction set the CPU has (the x86 ones bit for bit, the portable one, whose
    /// multiply-adds are not fused, within a tolerance).
    #[test]
    fn room_maxima_are_the_defined_dot_products_for_any_number_of_queries() {
        let mut state = 17u64;
        let mut next = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        // The last: more room objects than a tile holds, on any number of threads.
        let many: Vec<usize> = (0..40).map(|r| 1 + r % 6).collect();
        for (dim, zmax, counts) in [
            (8192usize, 5usize, vec![5usize, 2, 1, 4, 3]),
            (67, 5, vec![5, 2, 1, 4, 3]),
            (3, 5, vec![5, 2, 1, 4, 3]),
            (67, 6, many),
        ] {
            let rows: Vec<f32> = (0..counts.len() * zmax * dim).map(|_| next()).collect();
            for nq in [1usize, 2, 3, 5, 10, 13, 17, 40, 50, 97] {
                let queries: Vec<f32> = (0..nq * dim).map(|_| next()).collect();
                for &isa in &Isa::available() {
                    let got = room_max_dots_on(isa, &rows, zmax, &counts, &queries, dim);
                    for (r, &n) in counts.iter().enumerate() {
                        for j in 0..nq {
                            let q = &queries[j * dim..(j + 1) * dim];
                            let want = (0..n)
                                .map(|z| reference(&rows[(r * zmax + z) * dim..][..dim], q))
                                .fold(f32::NEG_INFINITY, f32::max);
                            let v = got[r * nq + j];
                            if isa != Isa::Portable {
                                let at = format!("{isa:?}, dim {dim}, {nq} queries");
                                assert_eq!(v.to_bits(), want.to_bits(), "{at}");
                            } else {
                                assert!((v - want).abs() <= 1e-4 * want.abs().max(1.0));
                            }
                        }
                    }
                }
            }
        }
    }
}
