//! Room scores and the appearance + geometry ensemble (paper Sec. III-D; REFERENCE.md section 7).

use crate::kernel::RoomObjects;
use airloc_model::Engine;
use airloc_model::host::unit_rows;
use airloc_model::nn::{l2_normalize, tensor_from, to_vec};
use burn::tensor::{Device, Int, Tensor, TensorData};

/// A `rooms x queries` score matrix, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Scores {
    /// Rows.
    pub rooms: usize,
    /// Columns.
    pub queries: usize,
    /// The scores, row-major.
    pub data: Vec<f32>,
}

impl Scores {
    /// An `[R, Q]` tensor read back.
    pub(crate) fn from_tensor(t: Tensor<2>) -> Scores {
        let [rooms, queries] = t.dims();
        Scores {
            rooms,
            queries,
            data: to_vec(t),
        }
    }

    /// The scores of query `q` against every room.
    pub fn column(&self, q: usize) -> Vec<f32> {
        (0..self.rooms)
            .map(|r| self.data[r * self.queries + q])
            .collect()
    }
}

/// Room objects laid out for the segmented max: room `r`'s unit object vectors in rows
/// `r*Z .. r*Z + n_r` of one `[R*Z, D]` matrix; padding rows get a bias that no cosine reaches.
/// Built once per database.
#[derive(Debug, Clone)]
pub struct ObjectIndex {
    /// `[R*Z, D]` unit rows on the device; on CPU devices only [`ObjectIndex::host`] is kept
    /// (the host kernel scores every batch there).
    padded: Option<Tensor<2>>,
    dim: usize,
    /// `[R*Z, 1]`: 0 for a real object, [`PAD`] for padding.
    bias: Tensor<2>,
    rooms: usize,
    zmax: usize,
    /// On CPU devices, the unit rows laid out for [`crate::kernel::room_max_dots`].
    host: Option<std::sync::Arc<RoomObjects>>,
}

/// The CPU devices (the host engine's, [`Engine::for_device`]): the host kernel serves them.
fn is_host(device: &Device) -> bool {
    Engine::for_device(device) == Engine::Host
}

/// Below any cosine similarity: a padding row never wins the max.
const PAD: f32 = -4.0;

/// Query objects per appearance product of a batch scored alone, against an index on a device
/// other than the CPU's (the host kernel takes any batch: [`ObjectIndex::scores_any_batch`]).
pub(crate) const DEVICE_RUN_OBJECTS: usize = 64;

/// Upper bound on `query objects x padded room objects` similarities in one product.
const SIMILARITY_BUDGET: usize = 8 << 20;

impl ObjectIndex {
    /// `objects` `[O, D]` (any length), `offsets` of the rooms (each owning one object or more).
    pub fn new(objects: Tensor<2>, offsets: &[usize], device: &Device) -> ObjectIndex {
        let rooms = offsets.len().saturating_sub(1);
        let zmax = (0..rooms)
            .map(|r| offsets[r + 1] - offsets[r])
            .max()
            .unwrap_or(1)
            .max(1);
        let mut index = vec![0i64; rooms * zmax];
        let mut bias = vec![PAD; rooms * zmax];
        for r in 0..rooms {
            for (z, o) in (offsets[r]..offsets[r + 1]).enumerate() {
                index[r * zmax + z] = o as i64;
                bias[r * zmax + z] = 0.0;
            }
        }
        let [_, dim] = objects.dims();
        if is_host(device) {
            return Self::from_rows(&to_vec(objects), dim, offsets, device);
        }
        let unit = l2_normalize(objects, 1);
        let padded = if rooms == 0 {
            unit
        } else {
            unit.select(
                0,
                Tensor::<1, Int>::from_data(TensorData::new(index, [rooms * zmax]), device),
            )
        };
        ObjectIndex {
            padded: Some(padded),
            dim,
            bias: tensor_from(bias, [rooms * zmax, 1], device),
            rooms,
            zmax,
            host: None,
        }
    }

    /// From row-major object rows `[O, dim]`. On CPU devices the unit rows ([`unit_rows`], as
    /// the queries' in [`appearance_scores`]) are laid out on the host only (`RoomObjects`);
    /// elsewhere as [`ObjectIndex::new`].
    pub(crate) fn from_rows(
        rows: &[f32],
        dim: usize,
        offsets: &[usize],
        device: &Device,
    ) -> ObjectIndex {
        if !is_host(device) {
            let n = rows.len() / dim.max(1);
            return Self::new(
                tensor_from(rows.to_vec(), [n, dim], device),
                offsets,
                device,
            );
        }
        let rooms = offsets.len().saturating_sub(1);
        let counts: Vec<usize> = (0..rooms).map(|r| offsets[r + 1] - offsets[r]).collect();
        let zmax = counts.iter().copied().max().unwrap_or(1).max(1);
        let mut bias = vec![PAD; rooms * zmax];
        for (r, &n) in counts.iter().enumerate() {
            bias[r * zmax..r * zmax + n].fill(0.0);
        }
        let objects = RoomObjects::new(&rows[..offsets[rooms] * dim], dim, offsets);
        ObjectIndex {
            padded: None,
            dim,
            bias: tensor_from(bias, [rooms * zmax, 1], device),
            rooms,
            zmax,
            host: Some(std::sync::Arc::new(objects)),
        }
    }

    /// Whether [`appearance_scores`] scores any number of queries against this index in one
    /// pass, each query's scores bit for bit the ones it gets alone: the host kernel's rows
    /// (an index built on a CPU device).
    pub(crate) fn scores_any_batch(&self) -> bool {
        self.host.is_some()
    }
}

/// Appearance scores `R[r,q] = Σ_{o_q} max_{o_r} cos(o_r, o_q)` (paper eq. 3, over the cosines of eq. 2): one matrix
/// product of every room object with the query objects, a max within each room's rows, and a
/// sum over each query's objects (one product with the query incidence matrix). The room
/// matrix is the left operand as stored, so nothing of the database's size is copied.
pub fn appearance_scores(
    index: &ObjectIndex,
    queries: Tensor<2>,
    offsets: &[usize],
    device: &Device,
) -> Scores {
    appearance_scores_and_maxima(index, queries, offsets, device, false).0
}

/// [`appearance_scores`] and, when `keep`, the `[R, O]` maxima it sums: row `r` holds
/// `max_{o_r} cos(o_r, o_q)` for every query object `o_q` (the evidence of a confidence).
pub(crate) fn appearance_scores_and_maxima(
    index: &ObjectIndex,
    queries: Tensor<2>,
    offsets: &[usize],
    device: &Device,
    keep: bool,
) -> (Scores, Option<Vec<f32>>) {
    let nq = offsets.len().saturating_sub(1);
    let (r, z) = (index.rooms, index.zmax);
    // On CPU devices the host kernel, whatever the number of queries
    // ([`ObjectIndex::scores_any_batch`]).
    if let Some(objects) = index.host.as_ref() {
        let [_, dim] = queries.dims();
        let mut unit = to_vec(queries);
        unit_rows(&mut unit, dim);
        let best = crate::kernel::room_max_dots(objects, &unit);
        let no = offsets[nq];
        let mut data = vec![0.0f32; r * nq];
        for room in 0..r {
            for q in 0..nq {
                data[room * nq + q] = best[room * no + offsets[q]..room * no + offsets[q + 1]]
                    .iter()
                    .sum();
            }
        }
        let scores = Scores {
            rooms: r,
            queries: nq,
            data,
        };
        return (scores, keep.then_some(best));
    }
    let unit = l2_normalize(queries, 1);
    let mut data = vec![0.0f32; r * nq];
    // Off the CPU devices the index holds the device matrix (the host rows returned above).
    let padded = match &index.padded {
        Some(p) => p.clone(),
        None => Tensor::zeros([r * z, index.dim], device),
    };
    let all = offsets[nq];
    let mut maxima = keep.then(|| vec![0.0f32; r * all]);
    let per_chunk = (SIMILARITY_BUDGET / (r * z).max(1)).max(1);
    let mut q0 = 0;
    while q0 < nq && r > 0 {
        // As many queries as fit the budget, at least one.
        let mut q1 = q0 + 1;
        while q1 < nq && offsets[q1 + 1] - offsets[q0] <= per_chunk {
            q1 += 1;
        }
        let (o0, o1) = (offsets[q0], offsets[q1]);
        let no = o1 - o0;
        let q = unit.clone().slice([o0..o1]).transpose(); // [D, O_q]: small
        let sims = padded.clone().matmul(q) + index.bias.clone(); // [R*Z, O_q]
        let best = sims.reshape([r, z, no]).max_dim(1).reshape([r, no]); // [R, O_q]
        if let Some(m) = maxima.as_mut() {
            let b = to_vec(best.clone());
            for room in 0..r {
                m[room * all + o0..room * all + o1].copy_from_slice(&b[room * no..(room + 1) * no]);
            }
        }
        let mut inc = vec![0.0f32; no * (q1 - q0)];
        for (qi, qq) in (q0..q1).enumerate() {
            for o in offsets[qq]..offsets[qq + 1] {
                inc[(o - o0) * (q1 - q0) + qi] = 1.0;
            }
        }
        let sums = to_vec(best.matmul(tensor_from(inc, [no, q1 - q0], device))); // [R, Qc]
        let qc = q1 - q0;
        for room in 0..r {
            data[room * nq + q0..room * nq + q1].copy_from_slice(&sums[room * qc..(room + 1) * qc]);
        }
        q0 = q1;
    }
    let scores = Scores {
        rooms: r,
        queries: nq,
        data,
    };
    (scores, maxima)
}

/// Geometry scores `G[r,q] = r_r · r_q` (paper eq. 8) of unit embeddings `[R, n]`, `[Q, n]`.
pub fn geometry_scores(rooms: Tensor<2>, queries: Tensor<2>) -> Scores {
    Scores::from_tensor(rooms.matmul(queries.transpose()))
}

/// `1 - |a_r - b_q|` for the vector baselines (`netvlad`, `netvlad-mean`, `gcn-mean`), in f64.
pub(crate) fn one_minus_distance(rooms: &[f32], queries: &[f32], dim: usize) -> Scores {
    let (nr, nq) = (rooms.len() / dim.max(1), queries.len() / dim.max(1));
    let mut data = vec![0.0f32; nr * nq];
    for r in 0..nr {
        let a = &rooms[r * dim..(r + 1) * dim];
        for q in 0..nq {
            let b = &queries[q * dim..(q + 1) * dim];
            let d2: f64 = a
                .iter()
                .zip(b)
                .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
                .sum();
            data[r * nq + q] = (1.0 - d2.sqrt()) as f32;
        }
    }
    Scores {
        rooms: nr,
        queries: nq,
        data,
    }
}

/// Rows `0..n` means of consecutive groups given by `offsets` (objects to places), row-major.
pub(crate) fn mean_rows(rows: &[f32], offsets: &[usize], dim: usize) -> Vec<f32> {
    let n = offsets.len().saturating_sub(1);
    let mut out = vec![0.0f32; n * dim];
    for p in 0..n {
        let acc = &mut out[p * dim..(p + 1) * dim];
        for o in offsets[p]..offsets[p + 1] {
            for (a, v) in acc.iter_mut().zip(&rows[o * dim..(o + 1) * dim]) {
                *a += v;
            }
        }
        let c = (offsets[p + 1] - offsets[p]).max(1) as f32;
        acc.iter_mut().for_each(|a| *a /= c);
    }
    out
}

/// A column divided by its L2 norm (`F.normalize` over rooms, eps 1e-12).
pub(crate) fn colnorm(col: &[f32]) -> Vec<f32> {
    let n = col.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
    col.iter().map(|v| v / n).collect()
}

/// Index of the first largest value.
pub(crate) fn argmax(col: &[f32]) -> usize {
    let mut best = 0;
    for (i, v) in col.iter().enumerate() {
        if *v > col[best] {
            best = i;
        }
    }
    best
}

/// `top1 - top2` of a column; infinite with a single room (nothing to confuse it with).
pub(crate) fn gap(col: &[f32]) -> f32 {
    let mut s: Vec<f32> = col.to_vec();
    s.sort_by(|a, b| b.total_cmp(a));
    match s.as_slice() {
        [a, b, ..] => a - b,
        _ => f32::INFINITY,
    }
}

/// The ensemble's two settings: the appearance gap below which geometry is asked (`T_diff`), and
/// the weight `w` of appearance against it. The default is the paper's, T_diff 0.1 and w 10, and
/// every default elsewhere is this one. Carried whole by configurations, options, results and
/// the service; equal, ordered and hashed by value (bit for bit, `total_cmp` order), so it keys
/// results itself.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ensemble {
    /// The appearance gap within which geometry is asked (paper eq. 9).
    pub t_diff: f32,
    /// The weight of appearance beside geometry where it is asked.
    pub w: f32,
}

impl Default for Ensemble {
    fn default() -> Self {
        Ensemble {
            t_diff: 0.1,
            w: 10.0,
        }
    }
}

impl PartialEq for Ensemble {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other).is_eq()
    }
}

impl Eq for Ensemble {}

impl PartialOrd for Ensemble {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Ensemble {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.t_diff
            .total_cmp(&other.t_diff)
            .then(self.w.total_cmp(&other.w))
    }
}

impl std::hash::Hash for Ensemble {
    fn hash<H: std::hash::Hasher>(&self, h: &mut H) {
        (self.t_diff.to_bits(), self.w.to_bits()).hash(h);
    }
}

impl Ensemble {
    /// The paper's ensemble with the settings given replacing its own; both must be finite.
    pub fn with(t_diff: Option<f32>, w: Option<f32>) -> Result<Ensemble, String> {
        let paper = Ensemble::default();
        let e = Ensemble {
            t_diff: t_diff.unwrap_or(paper.t_diff),
            w: w.unwrap_or(paper.w),
        };
        if e.t_diff.is_finite() && e.w.is_finite() {
            Ok(e)
        } else {
            Err(format!(
                "t_diff and w must be finite numbers, found {} and {}",
                e.t_diff, e.w
            ))
        }
    }

    /// Every `T_diff` with every `w`, `T_diff` first (the first of each: the main ensemble,
    /// first in the list; the others: the sweeps of Tables V and VI).
    pub fn grid(t_diffs: &[f32], ws: &[f32]) -> Vec<Ensemble> {
        t_diffs
            .iter()
            .flat_map(|&t_diff| ws.iter().map(move |&w| Ensemble { t_diff, w }))
            .collect()
    }

    /// Does a query with this appearance column need geometry?
    pub(crate) fn ambiguous(&self, r: &[f32]) -> bool {
        gap(r) <= self.t_diff
    }

    /// `w R/|R| + G/|G|` (paper eq. 9, each column normalised; before the division by `1 + w`).
    pub fn combine(&self, r: &[f32], g: &[f32]) -> Vec<f32> {
        colnorm(r)
            .iter()
            .zip(colnorm(g))
            .map(|(a, b)| self.w * a + b)
            .collect()
    }

    /// The answer for one query: the appearance argmax when its gap is clear (or no geometry
    /// column is given), else the argmax of the ensemble.
    pub fn decide(&self, r: &[f32], g: Option<&[f32]>) -> Decision {
        match g.filter(|_| self.ambiguous(r)) {
            None => {
                let scores = colnorm(r);
                Decision {
                    room: argmax(r),
                    used_geometry: false,
                    scores,
                }
            }
            Some(g) => {
                let combined = self.combine(r, g);
                let room = argmax(&combined);
                Decision {
                    room,
                    used_geometry: true,
                    scores: combined.iter().map(|v| v / (1.0 + self.w)).collect(),
                }
            }
        }
    }
}

/// One query's answer with the scores precision/recall is measured on.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The answered room's index.
    pub room: usize,
    /// Whether the geometry module decided it.
    pub used_geometry: bool,
    /// Per room: `R/|R|` for a clear query, `(w R/|R| + G/|G|)/(1 + w)` for an ambiguous one.
    pub scores: Vec<f32>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three rooms of 2, 3 and 1 objects; two queries of 2 and 3 objects (rows of dimension 4).
    fn maxima_on(device: &Device) -> (Scores, Vec<f32>) {
        let mut state = 3u32;
        let mut next = || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let rooms: Vec<f32> = (0..6 * 4).map(|_| next()).collect();
        let queries: Vec<f32> = (0..5 * 4).map(|_| next()).collect();
        let index = ObjectIndex::new(tensor_from(rooms, [6, 4], device), &[0, 2, 5, 6], device);
        let (s, m) = appearance_scores_and_maxima(
            &index,
            tensor_from(queries, [5, 4], device),
            &[0, 2, 5],
            device,
            true,
        );
        (s, m.expect("kept"))
    }

    /// Each query's score for a room is the sum of its objects' maxima in that room's row, on
    /// the host kernel and on the device product alike.
    #[test]
    fn the_kept_maxima_sum_to_the_appearance_scores() {
        let (s, m) = maxima_on(&Device::flex());
        assert_eq!((s.rooms, s.queries, m.len()), (3, 2, 3 * 5));
        for r in 0..3 {
            let sums = [
                m[r * 5..r * 5 + 2].iter().sum::<f32>(),
                m[r * 5 + 2..r * 5 + 5].iter().sum(),
            ];
            for (q, sum) in sums.iter().enumerate() {
                assert!((s.data[r * 2 + q] - sum).abs() < 1e-5, "room {r} query {q}");
            }
        }
        assert!(m.iter().all(|v| (-1.0..=1.0 + 1e-6).contains(v)));
        if let Some(w) = airloc_testkit::wgpu_or_skip("the maxima on wgpu") {
            let (_, on_gpu) = maxima_on(&w);
            let err = airloc_model::parity::max_abs_diff(&m, &on_gpu);
            assert!(err <= 1e-5, "flex and wgpu maxima differ by {err}");
        }
    }
}
