//! A host kernel for the appearance stage on CPU devices: every room object's cosine with every
//! query object, the max within each room. The room objects are laid out once per database
//! ([`RoomObjects`]) in tiles that a blocked product streams from memory once per call, whatever
//! the number of queries; the queries' registers stay in L1 while the rows go by. Each dot
//! product is defined one way (8 fused lanes over the row in order, the lanes summed in order,
//! the tail fused onto the sum), so a query's scores do not depend on its batch or on the
//! instruction set.

use std::ops::Range;

const LANES: usize = 8;
/// Floats of every row in one block (2 KiB).
const KBLOCK: usize = 512;
/// Room objects laid out together (a block of them is 128 KiB, in L2; the tile 2 MiB).
const TILE: usize = 64;
/// Queries whose accumulators are kept while a tile's blocks go by (96 KiB of them).
#[cfg(target_arch = "x86_64")]
const QTILE: usize = 48;

/// The unit room objects of a database as the kernel reads them, laid out once: the objects in
/// room order, [`TILE`] to a tile; in a tile of `t` objects, block `k0..k0 + kb` (of
/// [`KBLOCK`] floats, within the first `dim / 8 * 8`) of its `i`-th object at
/// `t * k0 + i * kb`, so a block of every object of the tile is contiguous; then each object's
/// last `dim % 8` floats.
#[derive(Debug, Clone)]
pub(crate) struct RoomObjects {
    dim: usize,
    rooms: usize,
    /// The room of each object.
    room_of: Vec<usize>,
    data: Vec<f32>,
}

impl RoomObjects {
    /// From row-major rows `[O, dim]`, room `r` owning rows `offsets[r]..offsets[r + 1]`, each
    /// made a unit row as [`unit_rows`](airloc_model::host::unit_rows) makes it.
    pub fn new(rows: &[f32], dim: usize, offsets: &[usize]) -> RoomObjects {
        let rows: Vec<&[f32]> = rows.chunks_exact(dim.max(1)).collect();
        let norms: Vec<f32> = rows
            .iter()
            .map(|r| airloc_model::host::unit_norm(r))
            .collect();
        let rooms = offsets.len().saturating_sub(1);
        let room_of = (0..rooms)
            .flat_map(|r| std::iter::repeat_n(r, offsets[r + 1] - offsets[r]))
            .collect();
        let blocks = dim / LANES * LANES;
        // Written in the layout's order, so that nothing is filled before it is written.
        let mut data = Vec::with_capacity(rows.len() * dim);
        for (tile, norms) in rows.chunks(TILE).zip(norms.chunks(TILE)) {
            let mut k0 = 0;
            while k0 < blocks {
                let kb = (blocks - k0).min(KBLOCK);
                for (row, &norm) in tile.iter().zip(norms) {
                    data.extend(row[k0..k0 + kb].iter().map(|x| x / norm));
                }
                k0 += kb;
            }
            for (row, &norm) in tile.iter().zip(norms) {
                data.extend(row[blocks..].iter().map(|x| x / norm));
            }
        }
        RoomObjects {
            dim,
            rooms,
            room_of,
            data,
        }
    }

    pub(crate) fn rooms(&self) -> usize {
        self.rooms
    }

    fn objects(&self) -> usize {
        self.room_of.len()
    }

    /// The floats of each object that go by blocks of 8 lanes.
    fn blocks(&self) -> usize {
        self.dim / LANES * LANES
    }

    /// Tile `k`'s first object, its objects and where its floats start.
    fn tile_span(&self, k: usize) -> (usize, usize, usize) {
        let first = k * TILE;
        (first, (self.objects() - first).min(TILE), first * self.dim)
    }

    /// The part of tile `k` within `objects`: `(first object, objects, the first's place in
    /// the tile, the tile's size, the tile's floats)`.
    fn tile_part(&self, k: usize, objects: &Range<usize>) -> TilePart<'_> {
        let (first, t, base) = self.tile_span(k);
        let lo = objects.start.max(first);
        let hi = objects.end.min(first + t);
        TilePart {
            first: lo,
            count: hi.saturating_sub(lo),
            at: lo - first,
            size: t,
            floats: &self.data[base..base + t * self.dim],
        }
    }

    /// Object `o`'s last `dim % 8` floats.
    fn tail(&self, o: usize) -> &[f32] {
        let (first, t, base) = self.tile_span(o / TILE);
        let tail = self.dim - self.blocks();
        &self.data[base + t * self.blocks() + (o - first) * tail..][..tail]
    }

    /// Object `o` as a row.
    fn row(&self, o: usize) -> Vec<f32> {
        let (first, t, base) = self.tile_span(o / TILE);
        let blocks = self.blocks();
        let mut row = Vec::with_capacity(self.dim);
        let mut k0 = 0;
        while k0 < blocks {
            let kb = (blocks - k0).min(KBLOCK);
            row.extend_from_slice(&self.data[base + t * k0 + (o - first) * kb..][..kb]);
            k0 += kb;
        }
        row.extend_from_slice(self.tail(o));
        row
    }

    /// The rooms of `objects` (a non-empty range).
    fn rooms_of(&self, objects: &Range<usize>) -> Range<usize> {
        self.room_of[objects.start]..self.room_of[objects.end - 1] + 1
    }
}

/// Some consecutive objects of one tile of [`RoomObjects`].
#[derive(Clone, Copy)]
struct TilePart<'a> {
    /// The first object, and how many.
    first: usize,
    count: usize,
    /// The first object's place in the tile, and the tile's objects.
    at: usize,
    size: usize,
    floats: &'a [f32],
}

impl TilePart<'_> {
    /// Where block `k0` (of `kb` floats) of the part's first object starts in `floats`; the
    /// part's next objects follow, `kb` floats apart.
    fn block(&self, k0: usize, kb: usize) -> usize {
        self.size * k0 + self.at * kb
    }
}

/// A dot product as the portable path computes it: 8 lanes over the row in order (a multiply
/// and an add, not fused), the lanes summed in order, then the tail.
fn dot_plain(row: &[f32], q: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let n = row.len() / LANES * LANES;
    for (a, b) in row[..n].chunks_exact(LANES).zip(q[..n].chunks_exact(LANES)) {
        for ((s, x), y) in acc.iter_mut().zip(a).zip(b) {
            *s += x * y;
        }
    }
    let mut s = acc.iter().sum::<f32>();
    for (x, y) in row[n..].iter().zip(&q[n..]) {
        s += x * y;
    }
    s
}

/// `best[(room - rooms.start) * nq + j] = max` over the objects `objs` of `row · query_j`, on
/// the portable path.
fn rooms_max_plain(
    objects: &RoomObjects,
    objs: Range<usize>,
    queries: &[f32],
    rooms: Range<usize>,
    best: &mut [f32],
) {
    let dim = objects.dim;
    let nq = queries.len() / dim;
    for o in objs {
        let row = objects.row(o);
        let out = &mut best[(objects.room_of[o] - rooms.start) * nq..][..nq];
        for (v, q) in out.iter_mut().zip(queries.chunks_exact(dim)) {
            *v = v.max(dot_plain(&row, q));
        }
    }
}

/// A dot product's 8 lanes summed in order, then its tail (the row's and the query's last
/// `dim % 8` floats) fused onto the sum.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn finish(acc: std::arch::x86_64::__m256, row_tail: &[f32], q_tail: &[f32]) -> f32 {
    let mut lanes = [0.0f32; LANES];
    // SAFETY: `lanes` holds 8 floats (an unaligned store needs nothing else).
    unsafe { std::arch::x86_64::_mm256_storeu_ps(lanes.as_mut_ptr(), acc) };
    let mut s = lanes.iter().sum::<f32>();
    for (a, b) in row_tail.iter().zip(q_tail) {
        s = a.mul_add(*b, s);
    }
    s
}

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
    /// A register of queries: `PER` queries' 8 floats from `q` on.
    ///
    /// # Safety
    /// `q` holds `8 * PER` floats; the CPU has the instructions.
    unsafe fn load_queries(q: *const f32) -> Self::Acc;
    /// A row's 8 floats from `r` on, beside each query of a register.
    ///
    /// # Safety
    /// `r` holds 8 floats; the CPU has the instructions.
    unsafe fn load_row(r: *const f32) -> Self::Acc;
    /// `a b + c`, fused, lane by lane.
    ///
    /// # Safety
    /// The CPU has the instructions.
    unsafe fn fmadd(a: Self::Acc, b: Self::Acc, c: Self::Acc) -> Self::Acc;
    /// `acc[(i + h) * na + a + g] += row_{i+h} · (register a + g's queries)` over one block of
    /// `kb` floats for `g < regs` and `h < rows` (`at = (i, a, na)`, `shape = (regs, rows)`),
    /// with `q` the block of the group of registers from `a` ([`pack_queries`]) and `r` row
    /// `i`'s (each row `kb` floats on).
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

/// `$f!(g, h)` for the register block `shape = (g, h)`, each of `g` and `h` one of its list
/// (largest first; the last, after `;`, also takes anything smaller), so that each block shape
/// is compiled with its sizes as constants.
#[cfg(target_arch = "x86_64")]
macro_rules! for_shape {
    ($f:ident, $shape:expr, [$($g:literal),*; $g1:literal], $hs:tt) => {
        match $shape.0 {
            $($g => for_shape!(@h $f, $g, $shape.1, $hs),)*
            _ => for_shape!(@h $f, $g1, $shape.1, $hs),
        }
    };
    (@h $f:ident, $g:literal, $h:expr, [$($hh:literal),*; $h1:literal]) => {
        match $h {
            $($hh => $f!($g, $hh),)*
            _ => $f!($g, $h1),
        }
    };
}

/// [`Block::dots`] for the block shapes `[gs] x [hs]` (as [`for_shape`] takes them).
#[cfg(target_arch = "x86_64")]
macro_rules! dots_for_shapes {
    ($gs:tt, $hs:tt) => {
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
                    unsafe { block_dots::<Self, $g, $h>(q, r, kb, acc, at) }
                };
            }
            for_shape!(dots, shape, $gs, $hs)
        }
    };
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
    unsafe fn load_queries(q: *const f32) -> Self::Acc {
        // SAFETY: as the caller promises.
        unsafe { std::arch::x86_64::_mm256_loadu_ps(q) }
    }
    #[inline(always)]
    unsafe fn load_row(r: *const f32) -> Self::Acc {
        // SAFETY: as the caller promises.
        unsafe { std::arch::x86_64::_mm256_loadu_ps(r) }
    }
    #[inline(always)]
    unsafe fn fmadd(a: Self::Acc, b: Self::Acc, c: Self::Acc) -> Self::Acc {
        // SAFETY: as the caller promises.
        unsafe { std::arch::x86_64::_mm256_fmadd_ps(a, b, c) }
    }
    dots_for_shapes!([3, 2; 1], [4, 3, 2; 1]);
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
    unsafe fn load_queries(q: *const f32) -> Self::Acc {
        // SAFETY: as the caller promises.
        unsafe { std::arch::x86_64::_mm512_loadu_ps(q) }
    }
    #[inline(always)]
    unsafe fn load_row(r: *const f32) -> Self::Acc {
        use std::arch::x86_64::*;
        // SAFETY: as the caller promises (avx512dq for the broadcast).
        unsafe { _mm512_broadcast_f32x8(_mm256_loadu_ps(r)) }
    }
    #[inline(always)]
    unsafe fn fmadd(a: Self::Acc, b: Self::Acc, c: Self::Acc) -> Self::Acc {
        // SAFETY: as the caller promises.
        unsafe { std::arch::x86_64::_mm512_fmadd_ps(a, b, c) }
    }
    dots_for_shapes!([4, 3, 2; 1], [6, 5, 4, 3, 2; 1]);
}

/// The queries' floats `0..dim/8*8` in the order [`rooms_max_tiled`] reads them with
/// `B`'s register block: block by block (of [`KBLOCK`] floats), a block of every query
/// contiguous (block `k0..k0 + kb` at `n * k0`, `n` the queries rounded up to `B::PER`, the
/// padding zeros); within it, query tile by query tile (of [`QTILE`]), then group by group of
/// `g <= B::QB` registers (`B::PER` queries each, the group of register `a` of the tile at
/// `(j0 + a * PER) * kb`), 8 floats of each of the group's queries after 8 floats, register by
/// register. So one step of a register block reads one run of `g * PER * 8` floats.
#[cfg(target_arch = "x86_64")]
fn pack_queries<B: Block>(queries: &[f32], dim: usize) -> Vec<f32> {
    let nq = queries.len() / dim.max(1);
    let n = nq.div_ceil(B::PER) * B::PER;
    let blocks = dim / LANES * LANES;
    let mut out = vec![0.0f32; n * blocks];
    let mut k0 = 0;
    while k0 < blocks {
        let kb = (blocks - k0).min(KBLOCK);
        for j0 in (0..nq).step_by(QTILE) {
            let na = (nq - j0).min(QTILE).div_ceil(B::PER);
            for a0 in (0..na).step_by(B::QB) {
                let g = (na - a0).min(B::QB);
                let base = n * k0 + (j0 + a0 * B::PER) * kb;
                for r in 0..g {
                    for t in 0..B::PER {
                        let j = j0 + (a0 + r) * B::PER + t;
                        if j >= nq {
                            continue;
                        }
                        let from = &queries[j * dim + k0..][..kb];
                        let at = base + (r * B::PER + t) * LANES;
                        for (s, lanes) in from.chunks_exact(LANES).enumerate() {
                            out[at + s * g * B::PER * LANES..][..LANES].copy_from_slice(lanes);
                        }
                    }
                }
            }
        }
        k0 += kb;
    }
    out
}

/// `acc[(i + h) * na + j + g] += row_{i+h} · (register j + g's queries)` over one block of `kb`
/// floats, with `q` the block of the group of `G` registers ([`pack_queries`]: 8 floats of each
/// query in turn) and `r` the first row's (each row `kb` floats on). Each lane is one fused
/// multiply-add a step, whatever `B`.
///
/// # Safety
/// `q` holds `G` registers' and `r` `H` rows' blocks of `kb` floats; the CPU has `B`'s
/// instructions.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
unsafe fn block_dots<B: Block, const G: usize, const H: usize>(
    q: *const f32,
    r: *const f32,
    kb: usize,
    acc: &mut [B::Acc],
    (i, j, na): (usize, usize, usize),
) {
    let mut x: [[B::Acc; H]; G] =
        std::array::from_fn(|g| std::array::from_fn(|h| acc[(i + h) * na + j + g]));
    // SAFETY (whole body): the caller's panels hold G registers' and H rows' blocks of kb
    // floats, and the CPU has B's instructions.
    unsafe {
        let mut k = 0;
        while k < kb {
            let v: [B::Acc; G] =
                std::array::from_fn(|g| B::load_queries(q.add(B::PER * (G * k + 8 * g))));
            for h in 0..H {
                let w = B::load_row(r.add(h * kb + k));
                for g in 0..G {
                    x[g][h] = B::fmadd(w, v[g], x[g][h]);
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

/// The maxima over the objects `objs` (rooms `rooms`, `best` `rooms.len() x nq`), as a blocked
/// product, tile by tile (the part of each within `objs`): for each tile of [`QTILE`] queries
/// every block of the room tile goes by, each group of `B::QB` registers of queries (held in
/// L1) meeting the tile's rows `B::RB` at a time, the accumulators kept between blocks, and the next block's lines (this tile's next
/// block, the next query tile's first or the next room tile's first) prefetched a few per call
/// while this one is multiplied. The database is read from memory once and the products run at
/// the multiply-add rate; each dot product is 8 fused lanes in order, then the lanes summed in
/// order, whatever the register block. `packed` is [`pack_queries`] at `B::PER`.
///
/// # Safety
/// The CPU has `B`'s instructions; `objs` and `rooms` lie within `objects`, `queries` holds
/// whole rows of `objects.dim` floats, `packed` is theirs and `best` is `rooms.len()` rows of
/// them.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn rooms_max_tiled<B: Block>(
    objects: &RoomObjects,
    objs: Range<usize>,
    packed: &[f32],
    queries: &[f32],
    rooms: Range<usize>,
    best: &mut [f32],
) {
    use std::arch::x86_64::*;
    if objs.is_empty() {
        return;
    }
    let dim = objects.dim;
    let nq = queries.len() / dim;
    let n = nq.div_ceil(B::PER) * B::PER;
    let blocks = objects.blocks();
    let mut acc = vec![B::zero(); TILE * QTILE.min(n).div_ceil(B::PER)];
    let tiles = objs.start / TILE..(objs.end - 1) / TILE + 1;
    for tile in tiles.clone() {
        let part = objects.tile_part(tile, &objs);
        let (first, t, panel) = (part.first, part.count, part.floats);
        let next_tile = (tile + 1 < tiles.end).then(|| objects.tile_part(tile + 1, &objs));
        let mut j0 = 0;
        while j0 < nq {
            let qt = (nq - j0).min(QTILE);
            let na = qt.div_ceil(B::PER);
            let acc = &mut acc[..t * na];
            acc.fill(B::zero());
            let mut k0 = 0;
            while k0 < blocks {
                let kb = (blocks - k0).min(KBLOCK);
                let (qs, rs) = (&packed[n * k0 + j0 * kb..], &panel[part.block(k0, kb)..]);
                // The next block's queries and rows, asked of memory a few lines a call: the
                // hardware's prefetcher alone leaves the first pass over a block waiting.
                let kb0 = blocks.min(KBLOCK);
                let (nq_ptr, nr_ptr, qlines, rlines) =
                    match (next_block(k0 + kb, j0, qt, nq, blocks), next_tile) {
                        (Some((k1, j1, q1, kb1)), _) => (
                            packed.as_ptr().wrapping_add(n * k1 + j1 * kb1),
                            panel.as_ptr().wrapping_add(part.block(k1, kb1)),
                            q1.div_ceil(B::PER) * B::PER * kb1 / 16,
                            t * kb1 / 16,
                        ),
                        (None, Some(next)) => (
                            packed.as_ptr(),
                            next.floats.as_ptr().wrapping_add(next.block(0, kb0)),
                            QTILE.min(nq).div_ceil(B::PER) * B::PER * kb0 / 16,
                            next.count * kb0 / 16,
                        ),
                        (None, None) => (packed.as_ptr(), panel.as_ptr(), 0, 0),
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
            for i in 0..t {
                let o = first + i;
                let row_tail = objects.tail(o);
                let out = &mut best[(objects.room_of[o] - rooms.start) * nq..][..nq];
                for j in 0..qt {
                    let q_tail = &queries[(j0 + j) * dim + blocks..][..dim - blocks];
                    let lanes = B::lanes(acc[i * na + j / B::PER], j % B::PER);
                    let v = finish(lanes, row_tail, q_tail);
                    out[j0 + j] = out[j0 + j].max(v);
                }
            }
            j0 += qt;
        }
    }
}

/// [`rooms_max_tiled`] on AVX2 and FMA.
///
/// # Safety
/// The CPU has AVX2 and FMA; the arguments are as [`rooms_max_tiled`] asks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rooms_max_tiled_avx2(
    objects: &RoomObjects,
    objs: Range<usize>,
    packed: &[f32],
    queries: &[f32],
    rooms: Range<usize>,
    best: &mut [f32],
) {
    // SAFETY: as the caller promises.
    unsafe { rooms_max_tiled::<Avx2>(objects, objs, packed, queries, rooms, best) }
}

/// [`rooms_max_tiled`] on AVX-512 (F and DQ).
///
/// # Safety
/// The CPU has AVX2, FMA, AVX-512F and AVX-512DQ; the arguments are as [`rooms_max_tiled`]
/// asks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f,avx512dq")]
unsafe fn rooms_max_tiled_avx512(
    objects: &RoomObjects,
    objs: Range<usize>,
    packed: &[f32],
    queries: &[f32],
    rooms: Range<usize>,
    best: &mut [f32],
) {
    // SAFETY: as the caller promises.
    unsafe { rooms_max_tiled::<Avx512>(objects, objs, packed, queries, rooms, best) }
}

/// The block after block `k1 - kb` of query tile `j0..j0 + qt`: `(k, first query, queries,
/// floats)`, the next query tile's first block after a tile's last, `None` after the last.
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

/// The instruction sets the kernel is written for, widest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Isa {
    /// Two queries a register (AVX-512 F and DQ).
    Avx512,
    /// AVX2 and FMA.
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

/// `[R, Q]` maxima of dot products between the room objects and the unit query objects
/// `queries` (`Q x dim`), the objects split across the available cores, on the widest
/// instruction set the CPU has (the x86 ones give the same bits).
pub(crate) fn room_max_dots(objects: &RoomObjects, queries: &[f32]) -> Vec<f32> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    room_max_dots_on(Isa::best(), objects, queries, cores)
}

/// [`room_max_dots`] on at most `cores` threads: the same values on any number (`airloc
/// bench` times one core reading the database).
#[cfg(any(test, feature = "bench"))]
pub(crate) fn room_max_dots_on_cores(
    objects: &RoomObjects,
    queries: &[f32],
    cores: usize,
) -> Vec<f32> {
    room_max_dots_on(Isa::best(), objects, queries, cores)
}

/// [`room_max_dots`] on `isa`, one of [`Isa::available`], on at most `cores` threads.
fn room_max_dots_on(isa: Isa, objects: &RoomObjects, queries: &[f32], cores: usize) -> Vec<f32> {
    let dim = objects.dim.max(1);
    let (rooms, nq) = (objects.rooms(), queries.len() / dim);
    if rooms == 0 || nq == 0 {
        return vec![0.0; rooms * nq];
    }
    let mut best = vec![f32::NEG_INFINITY; rooms * nq];
    let all = objects.objects();
    let threads = cores.min(all).max(1);
    let per = all.div_ceil(threads);
    #[cfg(target_arch = "x86_64")]
    let packed = match isa {
        Isa::Avx512 => pack_queries::<Avx512>(queries, dim),
        Isa::Avx2 => pack_queries::<Avx2>(queries, dim),
        Isa::Portable => Vec::new(),
    };
    // Each thread's maxima over its objects' rooms; a room split between two threads is merged
    // by max, which is exact.
    let part = |objs: Range<usize>| {
        let rooms = objects.rooms_of(&objs);
        let mut out = vec![f32::NEG_INFINITY; rooms.len() * nq];
        #[cfg(target_arch = "x86_64")]
        {
            let packed = &packed;
            // SAFETY: the CPU has the instructions of `isa` (`Isa::available`).
            match isa {
                Isa::Avx512 => unsafe {
                    rooms_max_tiled_avx512(objects, objs, packed, queries, rooms.clone(), &mut out)
                },
                Isa::Avx2 => unsafe {
                    rooms_max_tiled_avx2(objects, objs, packed, queries, rooms.clone(), &mut out)
                },
                Isa::Portable => rooms_max_plain(objects, objs, queries, rooms.clone(), &mut out),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = isa;
            rooms_max_plain(objects, objs, queries, rooms.clone(), &mut out);
        }
        (rooms, out)
    };
    let ranges: Vec<Range<usize>> = (0..threads)
        .map(|k| (k * per).min(all)..((k + 1) * per).min(all))
        .filter(|r| !r.is_empty())
        .collect();
    let parts: Vec<(Range<usize>, Vec<f32>)> = if ranges.len() == 1 {
        vec![part(ranges[0].clone())]
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = ranges
                .iter()
                .map(|r| {
                    let r = r.clone();
                    let part = &part;
                    s.spawn(move || part(r))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        })
    };
    for (rooms, out) in parts {
        let to = &mut best[rooms.start * nq..rooms.end * nq];
        for (b, v) in to.iter_mut().zip(out) {
            *b = b.max(v);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One dot product as the kernel defines it: 8 fused lanes in order, the lanes summed in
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

    /// The layout holds each object's unit row: read back, it is `unit_rows`' row bit for bit.
    #[test]
    fn the_layout_holds_the_unit_rows() {
        let mut state = 5u64;
        let mut next = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        for (dim, offsets) in [
            (8192usize, vec![0usize, 5, 7, 8]),
            (1037, (0..=150).step_by(3).collect::<Vec<_>>()),
            (3, vec![0, 2, 70]),
        ] {
            let n = offsets[offsets.len() - 1];
            let rows: Vec<f32> = (0..n * dim).map(|_| next()).collect();
            let objects = RoomObjects::new(&rows, dim, &offsets);
            let mut unit = rows.clone();
            airloc_model::host::unit_rows(&mut unit, dim);
            for o in 0..n {
                let got = objects.row(o);
                let want = &unit[o * dim..][..dim];
                assert!(
                    got.iter()
                        .zip(want)
                        .all(|(a, b)| a.to_bits() == b.to_bits())
                );
            }
            assert_eq!(objects.rooms(), offsets.len() - 1);
        }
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
        // The last: more room objects than a tile holds (rooms split between tiles and
        // threads).
        let many: Vec<usize> = (0..40).map(|r| 1 + r % 6).collect();
        for (dim, counts) in [
            (8192usize, vec![5usize, 2, 1, 4, 3]),
            (67, vec![5, 2, 1, 4, 3]),
            (3, vec![5, 2, 1, 4, 3]),
            (67, many),
        ] {
            let offsets: Vec<usize> = std::iter::once(0)
                .chain(counts.iter().scan(0, |s, c| {
                    *s += c;
                    Some(*s)
                }))
                .collect();
            let n = offsets[counts.len()];
            let rows: Vec<f32> = (0..n * dim).map(|_| next()).collect();
            let objects = RoomObjects::new(&rows, dim, &offsets);
            for nq in [1usize, 2, 3, 5, 10, 13, 17, 40, 50, 97] {
                let queries: Vec<f32> = (0..nq * dim).map(|_| next()).collect();
                for (isa, cores) in Isa::available().into_iter().flat_map(|i| [(i, 1), (i, 3)]) {
                    let got = room_max_dots_on(isa, &objects, &queries, cores);
                    for r in 0..counts.len() {
                        for j in 0..nq {
                            let q = &queries[j * dim..(j + 1) * dim];
                            let want = (offsets[r]..offsets[r + 1])
                                .map(|o| reference(&objects.row(o), q))
                                .fold(f32::NEG_INFINITY, f32::max);
                            let v = got[r * nq + j];
                            if isa != Isa::Portable {
                                let at = format!("{isa:?}, dim {dim}, {nq} queries, {cores} cores");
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
