//! The geometry module on host buffers, forward and backward by hand: the training engine on
//! the CPU backends.
//!
//! It computes what [`Geometry::forward`] computes (the node-space form of eqs. 4-7), one graph
//! at a time at its own size (no padding, no masks), with the products over every graph's
//! objects (the points encoder, the head transforms `u = g W`) batched into single GEMMs. The
//! backward pass is the chain rule through the same form. The parameters are burn's, in burn's
//! visit order and layout (`Linear` weights `[in, out]`), so that a [`Geometry`] converts both
//! ways without renaming and Adam's moments keep their indices.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use rayon::prelude::*;

use crate::Checkpoint;
use crate::geometry::{Dropout, Geometry, GeometryConfig, edge_pairs, object_counts};
use crate::host::{Threads, View, dot, matmul, product, widest};
use crate::nn::{tensor_from, to_vec};
use crate::{ModelError, Result};
use airloc_data::GEOMETRIC_FEATURES;

/// The geometry module's parameters as host vectors, in burn's visit order:
/// `points_encoder[l].{weight, bias}`, then per head `tran.weight, att1, att2`, then
/// `attn.{tran.weight, att1, att2}`, then `linear.{weight, bias}`.
#[derive(Debug, Clone)]
pub struct HostGeometry {
    /// Every parameter tensor, row-major, in the order above.
    pub params: Vec<Vec<f32>>,
    /// Widths of the points encoder, input first.
    dims: Vec<usize>,
    heads: usize,
    hidden: usize,
    nout: usize,
    slope: f32,
}

/// Everything the backward pass needs from one forward pass over `G` graphs.
pub struct Tape {
    /// Objects per graph and the offset of each graph's first object.
    sizes: Vec<usize>,
    offsets: Vec<usize>,
    /// Points encoder activations over all `N` objects: input, then each layer's output
    /// (after its ReLU; the last without).
    acts: Vec<Vec<f32>>,
    /// `g`, the unit object encodings `[N, node]`, and the norms they were divided by.
    g: Vec<f32>,
    g_norm: Vec<f32>,
    /// `u = g W` per head, `[H, N, D]`.
    u: Vec<f32>,
    graphs: Vec<GraphTape>,
    /// `[G, H·D]`: `cᵀ X` per graph, then `[G, nout]` after `W₂`, then the linear layer's
    /// output and its norms.
    pooled: Vec<f32>,
    projected: Vec<f32>,
    y_norm: Vec<f32>,
    /// The embeddings, `[G, nout]`, unit rows.
    pub embeddings: Vec<f32>,
    /// Products of weights made once per pass: `W a` per head (`[node, H]` for `att1` and
    /// `att2`), and `W₂ a` for layer 2 (`[H·D]` for `att1` and `att2`).
    v1: Vec<f32>,
    v2: Vec<f32>,
    w2a1: Vec<f32>,
    w2a2: Vec<f32>,
    /// Layer 1's dropout in this pass, if any: the backward pass draws the same scales.
    dropout: Option<Dropout>,
}

/// Products of weights a pass needs (`HostGeometry::products`).
#[derive(Debug, Clone)]
pub struct Products {
    v1: Vec<f32>,
    v2: Vec<f32>,
    w2a1: Vec<f32>,
    w2a2: Vec<f32>,
    /// `W₂ L`, for inference ([`HostGeometry::inference_products`]).
    w2l: Option<Vec<f32>>,
}

impl Products {
    /// The per-head products a pass keeps (not `W₂ L`, 16 MiB at the release's widths).
    fn clone_small(&self) -> Products {
        Products {
            v1: self.v1.clone(),
            v2: self.v2.clone(),
            w2a1: self.w2a1.clone(),
            w2a2: self.w2a2.clone(),
            w2l: None,
        }
    }
}

/// The objects' side of a pass over `G` graphs (eqs. 4-5 and the weight products).
struct Nodes {
    sizes: Vec<usize>,
    offsets: Vec<usize>,
    n: usize,
    acts: Vec<Vec<f32>>,
    g: Vec<f32>,
    g_norm: Vec<f32>,
    u: Vec<f32>,
    v1: Vec<f32>,
    v2: Vec<f32>,
    /// `[N, H]`: `g (W a₁)` and `g (W a₂)` per head, the layer-1 logits' node terms.
    r1: Vec<f32>,
    r2: Vec<f32>,
    w2a1: Vec<f32>,
    w2a2: Vec<f32>,
}

/// One graph's intermediate values.
struct GraphTape {
    pairs: Vec<(usize, usize)>,
    /// `[E, H]` logits of layer 1: `s1[e] = a1·h_e`, `s2[e] = a2·h_e`.
    s1: Vec<f32>,
    s2: Vec<f32>,
    /// `[H, E, Z]`: `B_h = A_h M`. Layer 1's output `X = leaky(B_h u_h)` (`[E, H·D]`, the
    /// largest value of a pass) is not kept: the backward pass makes it again while it is in
    /// cache, which costs less than reading it back from memory.
    b: Vec<f32>,
    /// `[E]` each: layer 2's logits and the column means of its attention.
    t1: Vec<f32>,
    t2: Vec<f32>,
    c: Vec<f32>,
}

#[inline(always)]
fn leaky(v: f32, slope: f32) -> f32 {
    if v > 0.0 { v } else { v * slope }
}

/// torch's derivative of the leaky ReLU: 1 above 0, the slope at and below.
fn leaky_grad(v: f32, slope: f32) -> f32 {
    if v > 0.0 { 1.0 } else { slope }
}

/// `x / max(|x|, 1e-12)` per row of `width` values (burn's and torch's `normalize`); the norms.
fn normalize_rows(x: &[f32], width: usize) -> (Vec<f32>, Vec<f32>) {
    let mut out = x.to_vec();
    let mut norms = Vec::with_capacity(x.len() / width.max(1));
    for row in out.chunks_exact_mut(width) {
        let n = row.iter().map(|v| v * v).sum::<f32>().max(1e-24).sqrt();
        row.iter_mut().for_each(|v| *v /= n);
        norms.push(n);
    }
    (out, norms)
}

/// The gradient through [`normalize_rows`]: `(d - y (y·d)) / n`, or `d / n` where the norm was
/// clamped.
fn normalize_rows_backward(y: &[f32], norms: &[f32], d: &[f32], width: usize) -> Vec<f32> {
    let mut out = d.to_vec();
    for ((row, yr), &n) in out
        .chunks_exact_mut(width)
        .zip(y.chunks_exact(width))
        .zip(norms)
    {
        let clamped = n <= 1e-12;
        let dot: f32 = if clamped {
            0.0
        } else {
            row.iter().zip(yr).map(|(a, b)| a * b).sum()
        };
        for (v, &yv) in row.iter_mut().zip(yr) {
            *v = (*v - yv * dot) / n;
        }
    }
    out
}

/// `x w` for `x` `[m, k]` and `w` `[k, n]`: GEMM, or for a few rows one pass over `w` per row
/// (GEMM would pack all of `w` first, which costs more than the product).
fn rows_times(x: &[f32], m: usize, k: usize, w: &[f32], n: usize) -> Vec<f32> {
    if m > 4 {
        return product(View::new(x, m, k), View::new(w, k, n), Threads::Pool);
    }
    let mut out = vec![0.0f32; m * n];
    rows_times_small(&mut out, x, k, w, n);
    out
}

#[inline(always)]
fn rows_times_small_inline(out: &mut [f32], x: &[f32], k: usize, w: &[f32], n: usize) {
    for (xr, or) in x.chunks_exact(k).zip(out.chunks_exact_mut(n)) {
        for (&xv, wr) in xr.iter().zip(w.chunks_exact(n)) {
            for t in 0..n {
                or[t] += xv * wr[t];
            }
        }
    }
}

widest! {
    /// `out += x w`, one pass over `w` per row of `x`.
    fn rows_times_small(out: &mut [f32], x: &[f32], k: usize, w: &[f32], n: usize) -> () = rows_times_small_inline;
}

fn add_bias(x: &mut [f32], bias: &[f32]) {
    for row in x.chunks_exact_mut(bias.len()) {
        row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    }
}

fn column_sums(x: &[f32], width: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; width];
    for row in x.chunks_exact(width) {
        out.iter_mut().zip(row).for_each(|(o, v)| *o += v);
    }
    out
}

impl HostGeometry {
    /// The parameters of `model`, copied to the host.
    pub fn from_geometry(model: &Geometry) -> Result<HostGeometry> {
        struct Collect(Vec<Vec<f32>>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                self.0.push(to_vec(param.val()));
            }
        }
        let mut c = Collect(Vec::new());
        model.visit(&mut c);
        let cfg = model.config();
        let host = HostGeometry {
            params: c.0,
            dims: cfg.points_encoder_dims.clone(),
            heads: cfg.nheads,
            hidden: cfg.hidden_dim,
            nout: cfg.nout,
            slope: cfg.slope as f32,
        };
        host.check_shapes()?;
        Ok(host)
    }

    /// The widths this module was built with.
    pub fn config(&self) -> GeometryConfig {
        GeometryConfig {
            points_encoder_dims: self.dims.clone(),
            hidden_dim: self.hidden,
            nheads: self.heads,
            nout: self.nout,
            slope: self.slope as f64,
        }
    }

    /// Parameter sizes in visit order, as [`HostGeometry::params`] must hold them.
    fn expected_sizes(&self) -> Vec<usize> {
        let mut s = Vec::new();
        for w in self.dims.windows(2) {
            s.push(w[0] * w[1]);
            s.push(w[1]);
        }
        let node = self.node();
        for _ in 0..self.heads {
            s.extend([node * self.hidden, self.hidden, self.hidden]);
        }
        s.extend([self.heads * self.hidden * self.nout, self.nout, self.nout]);
        s.extend([self.nout * self.nout, self.nout]);
        s
    }

    fn check_shapes(&self) -> Result<()> {
        let want = self.expected_sizes();
        let found: Vec<usize> = self.params.iter().map(Vec::len).collect();
        if want != found || self.dims.len() < 2 || self.heads == 0 {
            return Err(ModelError::Input(format!(
                "the host geometry module expects parameter sizes {want:?}, found {found:?}"
            )));
        }
        Ok(())
    }

    /// `template` with its parameters replaced, in visit order, by `values` (same shapes): the
    /// gradients of [`HostGeometry::backward`] as a module, for example.
    pub fn replace(template: Geometry, values: &[Vec<f32>], device: &Device) -> Geometry {
        struct Fill<'a> {
            values: &'a [Vec<f32>],
            index: usize,
            device: &'a Device,
        }
        impl ModuleMapper for Fill<'_> {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let (id, tensor, mapper) = param.consume();
                let dims = tensor.dims();
                let v = self.values[self.index].clone();
                self.index += 1;
                let fresh = tensor_from(v, dims, self.device);
                let fresh = if tensor.is_require_grad() {
                    fresh.require_grad()
                } else {
                    fresh
                };
                Param::from_mapped_value(id, fresh, mapper)
            }
        }
        template.map(&mut Fill {
            values,
            index: 0,
            device,
        })
    }

    fn node(&self) -> usize {
        *self.dims.last().unwrap_or(&GEOMETRIC_FEATURES)
    }

    fn layers(&self) -> usize {
        self.dims.len() - 1
    }

    /// Index of head `k`'s `tran.weight`; `att1`, `att2` follow.
    fn head(&self, k: usize) -> usize {
        2 * self.layers() + 3 * k
    }

    /// Index of `attn.tran.weight` (`W₂`); `attn.att1`, `attn.att2`, `linear.weight`,
    /// `linear.bias` follow.
    fn attn(&self) -> usize {
        2 * self.layers() + 3 * self.heads
    }

    /// Embeddings of `graphs` (each row-major `Z x 12`, `Z >= 2`), with the tape for
    /// [`HostGeometry::backward`]. `tape.embeddings` is `[G, nout]`.
    pub fn forward(&self, graphs: &[&[f32]]) -> Result<Tape> {
        self.forward_dropped(graphs, None)
    }

    /// [`HostGeometry::forward`] with `dropout` on layer 1's output (graph `k` of `graphs`
    /// draws `Dropout::scales` of index `k`): the training form with dropout.
    pub fn forward_dropped(&self, graphs: &[&[f32]], dropout: Option<Dropout>) -> Result<Tape> {
        let Nodes {
            sizes,
            offsets,
            n,
            acts,
            g,
            g_norm,
            u,
            v1,
            v2,
            r1,
            r2,
            w2a1,
            w2a2,
        } = self.nodes(graphs, &self.products())?;
        let hd = self.heads * self.hidden;

        // Eqs. 6-7 per graph, each with its own scratch for X.
        let per_graph: Vec<(GraphTape, Vec<f32>)> = (0..graphs.len())
            .into_par_iter()
            .map_init(Vec::new, |x, k| {
                let scales = dropout.map(|d| d.scales(k, edge_pairs(sizes[k]).len() * hd));
                self.graph_forward(
                    sizes[k],
                    offsets[k],
                    n,
                    &u,
                    (&r1, &r2),
                    (&w2a1, &w2a2),
                    scales.as_deref(),
                    x,
                )
            })
            .collect();
        let (graph_tapes, pooled_rows): (Vec<GraphTape>, Vec<Vec<f32>>) =
            per_graph.into_iter().unzip();
        let pooled = pooled_rows.concat();
        let (projected, embeddings, y_norm) = self.readout(&pooled, graphs.len());
        Ok(Tape {
            sizes,
            offsets,
            acts,
            g,
            g_norm,
            u,
            graphs: graph_tapes,
            pooled,
            projected,
            y_norm,
            embeddings,
            v1,
            v2,
            w2a1,
            w2a2,
            dropout,
        })
    }

    /// The products of weights both layers' logits need: `W a` per head, pulled back to the
    /// node space (`[node, H]` for `att1` and `att2`), and `W₂ a` for layer 2 (`[H·D]`). Made
    /// each training step, once for inference.
    pub(crate) fn products(&self) -> Products {
        let (nh, dh, node, nout) = (self.heads, self.hidden, self.node(), self.nout);
        let p = &self.params;
        let (mut v1, mut v2) = (vec![0.0f32; node * nh], vec![0.0f32; node * nh]);
        for k in 0..nh {
            let w = &p[self.head(k)];
            for (v, a) in [
                (&mut v1, &p[self.head(k) + 1]),
                (&mut v2, &p[self.head(k) + 2]),
            ] {
                matmul(
                    &mut v[k..],
                    nh,
                    View::new(w, node, dh),
                    View::new(a, dh, 1),
                    false,
                    Threads::One,
                );
            }
        }
        let a = self.attn();
        let w2a = |att: &[f32]| {
            product(
                View::new(&p[a], nh * dh, nout),
                View::new(att, nout, 1),
                Threads::One,
            )
        };
        Products {
            v1,
            v2,
            w2a1: w2a(&p[a + 1]),
            w2a2: w2a(&p[a + 2]),
            w2l: None,
        }
    }

    /// [`HostGeometry::products`] with `W₂` and the linear layer folded into one `[H·D, nout]`
    /// matrix, for inference: a room's readout then reads a third of the weights it read
    /// (one `[1, H·D]` row against 2 MiB, not 6 MiB, at the release's widths).
    pub(crate) fn inference_products(&self) -> Products {
        let (hd, nout, a, p) = (
            self.heads * self.hidden,
            self.nout,
            self.attn(),
            &self.params,
        );
        let w2l = product(
            View::new(&p[a], hd, nout),
            View::new(&p[a + 3], nout, nout),
            Threads::Pool,
        );
        Products {
            w2l: Some(w2l),
            ..self.products()
        }
    }

    /// Eqs. 4-5 over every object of `graphs` at once, with the weight `products`.
    fn nodes(&self, graphs: &[&[f32]], products: &Products) -> Result<Nodes> {
        let sizes = object_counts(graphs)?;
        let offsets: Vec<usize> = sizes
            .iter()
            .scan(0, |at, &z| {
                let o = *at;
                *at += z;
                Some(o)
            })
            .collect();
        let n: usize = sizes.iter().sum();
        let (nh, dh, node) = (self.heads, self.hidden, self.node());
        let p = &self.params;

        // A few objects (a small room) are fewer than the pool's wake-ups cost.
        let threads = if n >= 24 { Threads::Pool } else { Threads::One };
        // The points encoder over every object at once, then unit rows.
        let mut acts = vec![graphs.concat()];
        for l in 0..self.layers() {
            let (d_in, d_out) = (self.dims[l], self.dims[l + 1]);
            let mut y = product(
                View::new(&acts[l], n, d_in),
                View::new(&p[2 * l], d_in, d_out),
                threads,
            );
            add_bias(&mut y, &p[2 * l + 1]);
            if l + 1 < self.layers() {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            acts.push(y);
        }
        let (g, g_norm) = normalize_rows(&acts[self.layers()], node);

        // The head transforms, and the logits' node terms.
        let mut u = vec![0.0f32; nh * n * dh];
        for k in 0..nh {
            matmul(
                &mut u[k * n * dh..(k + 1) * n * dh],
                dh,
                View::new(&g, n, node),
                View::new(&p[self.head(k)], node, dh),
                false,
                threads,
            );
        }
        let Products {
            v1,
            v2,
            w2a1,
            w2a2,
            w2l: _,
        } = products.clone_small();
        let r1 = product(
            View::new(&g, n, node),
            View::new(&v1, node, nh),
            Threads::One,
        );
        let r2 = product(
            View::new(&g, n, node),
            View::new(&v2, node, nh),
            Threads::One,
        );
        Ok(Nodes {
            sizes,
            offsets,
            n,
            acts,
            g,
            g_norm,
            u,
            v1,
            v2,
            r1,
            r2,
            w2a1,
            w2a2,
        })
    }

    /// The pooled `cᵀ X` of `gn` graphs through `W₂` and the linear layer, to unit rows:
    /// `W₂`'s output, the embeddings and the norms they were divided by.
    fn readout(&self, pooled: &[f32], gn: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (hd, nout, a, p) = (
            self.heads * self.hidden,
            self.nout,
            self.attn(),
            &self.params,
        );
        let projected = rows_times(pooled, gn, hd, &p[a], nout);
        let mut y = rows_times(&projected, gn, nout, &p[a + 3], nout);
        add_bias(&mut y, &p[a + 4]);
        let (embeddings, y_norm) = normalize_rows(&y, nout);
        (projected, embeddings, y_norm)
    }

    /// Room embeddings `[G, nout]`, unit rows, for inference: what [`HostGeometry::forward`]
    /// computes, without the tape, and with both layers' attention sums in `O(E log E + E D)` per
    /// graph and head rather than `O(E² D)`. Each is `Σ_k leaky(s_k + s) v_k` over the `E` edges;
    /// the leaky ReLU is linear on either side of 0, so with the `s_k` sorted the sum is the
    /// suffix of `(s_k + s) v_k` plus the slope times its prefix, split at the first `s_k > -s`
    /// (the direct sum's own partition: a float sum is positive exactly when `s_k > -s`), read
    /// off running sums kept in f64.
    pub(crate) fn embed(&self, products: &Products, graphs: &[&[f32]]) -> Result<Vec<f32>> {
        let nodes = self.nodes(graphs, products)?;
        let pooled: Vec<f32> = (0..graphs.len())
            .into_par_iter()
            .flat_map_iter(|k| self.pooled(&nodes, k))
            .collect();
        let gn = graphs.len();
        Ok(match &products.w2l {
            Some(w2l) => {
                let (hd, nout) = (self.heads * self.hidden, self.nout);
                let mut y = rows_times(&pooled, gn, hd, w2l, nout);
                add_bias(&mut y, &self.params[self.attn() + 4]);
                normalize_rows(&y, nout).0
            }
            None => self.readout(&pooled, gn).1,
        })
    }

    /// Graph `k`'s pooled `cᵀ X` (eqs. 6-7), by [`layer1_head`] and [`LeakySums`].
    fn pooled(&self, nodes: &Nodes, k: usize) -> Vec<f32> {
        let (z, o, n) = (nodes.sizes[k], nodes.offsets[k], nodes.n);
        let (nh, dh, slope) = (self.heads, self.hidden, self.slope);
        let hd = nh * dh;
        let pairs = edge_pairs(z);
        let e = pairs.len();
        // Layer 1 per head by the split sums, and X_h's parts of layer 2's logits t = X W₂a
        // while each row is in cache.
        let head = |h: usize| {
            let at = |r: &[f32], i: usize| r[(o + i) * nh + h];
            let logits = |r: &[f32]| -> Vec<f32> {
                pairs.iter().map(|&(i, j)| at(r, j) - at(r, i)).collect()
            };
            let uh = &nodes.u[h * n * dh + o * dh..h * n * dh + (o + z) * dh];
            let w = (
                &nodes.w2a1[h * dh..(h + 1) * dh],
                &nodes.w2a2[h * dh..(h + 1) * dh],
            );
            layer1_head(
                &pairs,
                (&logits(&nodes.r1), &logits(&nodes.r2)),
                uh,
                dh,
                slope,
                w,
            )
        };
        let heads: Vec<HeadRows> = if e >= 64 {
            (0..nh).into_par_iter().map(head).collect()
        } else {
            (0..nh).map(head).collect()
        };
        // Layer 2: c_j = (1/E) Σ_i leaky(t1_j + t2_i), then the pooled cᵀ X.
        let (mut t1, mut t2) = (vec![0.0f32; e], vec![0.0f32; e]);
        for (_, _, t) in &heads {
            for (r, &(a, b)) in t.iter().enumerate() {
                t1[r] += a;
                t2[r] += b;
            }
        }
        let sums = LeakySums::new(&t2);
        let c: Vec<f32> = t1.iter().map(|&t| sums.at(t, slope) / e as f32).collect();
        let mut pooled = vec![0.0f32; hd];
        let pool = |(ph, (order, xh, _)): (&mut [f32], &HeadRows)| weighted_rows(ph, xh, order, &c);
        if e >= 64 {
            pooled.par_chunks_exact_mut(dh).zip(&heads).for_each(pool);
        } else {
            pooled.chunks_exact_mut(dh).zip(&heads).for_each(pool);
        }
        pooled
    }

    /// One graph of `z` objects from object `o` of the `n`: layer 1's attention (eq. 6) as
    /// `B_h = A_h M` and `X = leaky(B_h u_h)`, layer 2's logits and column means (eq. 7), and
    /// the pooled `cᵀ X`. `x` is scratch.
    #[allow(clippy::too_many_arguments)]
    fn graph_forward(
        &self,
        z: usize,
        o: usize,
        n: usize,
        u: &[f32],
        (r1, r2): (&[f32], &[f32]),
        (w2a1, w2a2): (&[f32], &[f32]),
        scales: Option<&[f32]>,
        x: &mut Vec<f32>,
    ) -> (GraphTape, Vec<f32>) {
        let (nh, dh, slope) = (self.heads, self.hidden, self.slope);
        let hd = nh * dh;
        let pairs = edge_pairs(z);
        let e = pairs.len();
        let (mut s1, mut s2) = (vec![0.0f32; e * nh], vec![0.0f32; e * nh]);
        for (k, &(i, j)) in pairs.iter().enumerate() {
            for h in 0..nh {
                s1[k * nh + h] = r1[(o + j) * nh + h] - r1[(o + i) * nh + h];
                s2[k * nh + h] = r2[(o + j) * nh + h] - r2[(o + i) * nh + h];
            }
        }
        let mut b = vec![0.0f32; nh * e * z];
        for h in 0..nh {
            let bh = &mut b[h * e * z..(h + 1) * e * z];
            for i in 0..e {
                let row = &mut bh[i * z..(i + 1) * z];
                let si = s2[i * nh + h];
                for (k, &(pi, pj)) in pairs.iter().enumerate() {
                    let av = leaky(s1[k * nh + h] + si, slope);
                    row[pj] += av;
                    row[pi] -= av;
                }
            }
        }
        self.layer1(&b, z, e, o, n, u, scales, x);
        // One pass over X's rows: layer 2's logits t = X W₂a.
        let (mut t1, mut t2) = (vec![0.0f32; e], vec![0.0f32; e]);
        for (r, row) in x.chunks_exact(hd).enumerate() {
            t1[r] = dot(row, w2a1);
            t2[r] = dot(row, w2a2);
        }
        let mut c = vec![0.0f32; e];
        for &ti in &t2 {
            for (cj, &tj) in c.iter_mut().zip(&t1) {
                *cj += leaky(tj + ti, slope);
            }
        }
        c.iter_mut().for_each(|v| *v /= e as f32);
        let mut pooled = vec![0.0f32; hd];
        for (row, &cr) in x.chunks_exact(hd).zip(&c) {
            pooled.iter_mut().zip(row).for_each(|(p, v)| *p += cr * v);
        }
        let tape = GraphTape {
            pairs,
            s1,
            s2,
            b,
            t1,
            t2,
            c,
        };
        (tape, pooled)
    }

    /// `x = leaky(B_h u_h)` for every head, `[E, H·D]`, times the dropout's `scales`.
    #[allow(clippy::too_many_arguments)]
    fn layer1(
        &self,
        b: &[f32],
        z: usize,
        e: usize,
        o: usize,
        n: usize,
        u: &[f32],
        scales: Option<&[f32]>,
        x: &mut Vec<f32>,
    ) {
        let (nh, dh, slope) = (self.heads, self.hidden, self.slope);
        let hd = nh * dh;
        x.resize(e * hd, 0.0);
        for h in 0..nh {
            let uh = &u[h * n * dh + o * dh..h * n * dh + (o + z) * dh];
            matmul(
                &mut x[h * dh..],
                hd,
                View::new(&b[h * e * z..(h + 1) * e * z], e, z),
                View::new(uh, z, dh),
                false,
                Threads::One,
            );
        }
        match scales {
            None => x.iter_mut().for_each(|v| *v = leaky(*v, slope)),
            Some(sc) => x
                .iter_mut()
                .zip(sc)
                .for_each(|(v, s)| *v = leaky(*v, slope) * s),
        }
    }

    /// Gradients of every parameter (visit order, burn's layout) given `d_embeddings`, the
    /// loss's gradient with respect to `tape.embeddings` (`[G, nout]`).
    pub fn backward(&self, tape: &Tape, d_embeddings: &[f32]) -> Vec<Vec<f32>> {
        let (nh, dh, node, nout) = (self.heads, self.hidden, self.node(), self.nout);
        let hd = nh * dh;
        let gn = tape.sizes.len();
        let n: usize = tape.sizes.iter().sum();
        let p = &self.params;
        let a = self.attn();
        // Every entry is assigned below.
        let mut grads: Vec<Vec<f32>> = vec![Vec::new(); p.len()];

        // The output: normalisation, `linear`, then `W₂`.
        let dy = normalize_rows_backward(&tape.embeddings, &tape.y_norm, d_embeddings, nout);
        grads[a + 3] = product(
            View::new(&tape.projected, gn, nout).t(),
            View::new(&dy, gn, nout),
            Threads::Pool,
        );
        grads[a + 4] = column_sums(&dy, nout);
        let dproj = product(
            View::new(&dy, gn, nout),
            View::new(&p[a + 3], nout, nout).t(),
            Threads::Pool,
        );
        let dpooled = product(
            View::new(&dproj, gn, nout),
            View::new(&p[a], hd, nout).t(),
            Threads::Pool,
        );

        // Per graph, back through eqs. 7 and 6 to the head transforms and the logits.
        let back: Vec<GraphGrads> = (0..gn)
            .into_par_iter()
            .map_init(
                || (Vec::new(), Vec::new()),
                |(x, dx), k| {
                    let e = tape.graphs[k].pairs.len();
                    let scales = tape.dropout.map(|d| d.scales(k, e * hd));
                    self.graph_backward(
                        scales.as_deref(),
                        &tape.graphs[k],
                        tape.sizes[k],
                        tape.offsets[k],
                        n,
                        &tape.u,
                        (&tape.w2a1, &tape.w2a2),
                        &dpooled[k * hd..(k + 1) * hd],
                        x,
                        dx,
                    )
                },
            )
            .collect();
        let mut du = vec![0.0f32; nh * n * dh];
        let (mut dr1, mut dr2) = (vec![0.0f32; n * nh], vec![0.0f32; n * nh]);
        let (mut dw2a1, mut dw2a2) = (vec![0.0f32; hd], vec![0.0f32; hd]);
        for (k, b) in back.iter().enumerate() {
            let (o, z) = (tape.offsets[k], tape.sizes[k]);
            for h in 0..nh {
                du[h * n * dh + o * dh..h * n * dh + (o + z) * dh]
                    .copy_from_slice(&b.du[h * z * dh..(h + 1) * z * dh]);
            }
            dr1[o * nh..(o + z) * nh].copy_from_slice(&b.dr1);
            dr2[o * nh..(o + z) * nh].copy_from_slice(&b.dr2);
            dw2a1.iter_mut().zip(&b.dw2a1).for_each(|(s, v)| *s += v);
            dw2a2.iter_mut().zip(&b.dw2a2).for_each(|(s, v)| *s += v);
        }

        // `W₂` gets the pooled rows' products and its logit directions' `W₂ a` in one GEMM:
        // `[pooled; d(W₂a1)ᵀ; d(W₂a2)ᵀ]ᵀ [dproj; a1ᵀ; a2ᵀ]`.
        let lhs = [tape.pooled.as_slice(), &dw2a1, &dw2a2].concat(); // [G + 2, H·D]
        let rhs = [dproj.as_slice(), &p[a + 1], &p[a + 2]].concat(); // [G + 2, nout]
        grads[a] = product(
            View::new(&lhs, gn + 2, hd).t(),
            View::new(&rhs, gn + 2, nout),
            Threads::Pool,
        );
        for (d, att) in [(&dw2a1, a + 1), (&dw2a2, a + 2)] {
            grads[att] = product(
                View::new(&p[a], hd, nout).t(),
                View::new(d, hd, 1),
                Threads::One,
            );
        }

        // The heads: `u_h = g W_h`, `r = g (W_h a)`.
        let g = View::new(&tape.g, n, node);
        let dv1 = product(g.t(), View::new(&dr1, n, nh), Threads::One); // [node, H]
        let dv2 = product(g.t(), View::new(&dr2, n, nh), Threads::One);
        let mut dg = product(
            View::new(&dr1, n, nh),
            View::new(&tape.v1, node, nh).t(),
            Threads::One,
        );
        matmul(
            &mut dg,
            node,
            View::new(&dr2, n, nh),
            View::new(&tape.v2, node, nh).t(),
            true,
            Threads::One,
        );
        for k in 0..nh {
            let wi = self.head(k);
            let duk = View::new(&du[k * n * dh..(k + 1) * n * dh], n, dh);
            matmul(
                &mut dg,
                node,
                duk,
                View::new(&p[wi], node, dh).t(),
                true,
                Threads::Pool,
            );
            let mut dw = product(g.t(), duk, Threads::Pool);
            for (dv, att) in [(&dv1, wi + 1), (&dv2, wi + 2)] {
                let col: Vec<f32> = (0..node).map(|r| dv[r * nh + k]).collect();
                matmul(
                    &mut dw,
                    dh,
                    View::new(&col, node, 1),
                    View::new(&p[att], 1, dh),
                    true,
                    Threads::One,
                );
                grads[att] = product(
                    View::new(&p[wi], node, dh).t(),
                    View::new(&col, node, 1),
                    Threads::One,
                );
            }
            grads[wi] = dw;
        }

        // Eqs. 4-5 backwards: the normalisation, then the points encoder.
        let mut dy = normalize_rows_backward(&tape.g, &tape.g_norm, &dg, node);
        for l in (0..self.layers()).rev() {
            let (d_in, d_out) = (self.dims[l], self.dims[l + 1]);
            if l + 1 < self.layers() {
                for (d, &v) in dy.iter_mut().zip(&tape.acts[l + 1]) {
                    if v <= 0.0 {
                        *d = 0.0;
                    }
                }
            }
            grads[2 * l] = product(
                View::new(&tape.acts[l], n, d_in).t(),
                View::new(&dy, n, d_out),
                Threads::Pool,
            );
            grads[2 * l + 1] = column_sums(&dy, d_out);
            if l > 0 {
                dy = product(
                    View::new(&dy, n, d_out),
                    View::new(&p[2 * l], d_in, d_out).t(),
                    Threads::Pool,
                );
            }
        }
        grads
    }

    /// One graph backwards from `dpooled`, the gradient of its `cᵀ X`; `x` and `dx` are
    /// scratch.
    #[allow(clippy::too_many_arguments)]
    fn graph_backward(
        &self,
        scales: Option<&[f32]>,
        t: &GraphTape,
        z: usize,
        o: usize,
        n: usize,
        u: &[f32],
        (w2a1, w2a2): (&[f32], &[f32]),
        dpooled: &[f32],
        x: &mut Vec<f32>,
        dx: &mut Vec<f32>,
    ) -> GraphGrads {
        let (nh, dh, slope) = (self.heads, self.hidden, self.slope);
        let hd = nh * dh;
        let e = t.pairs.len();
        self.layer1(&t.b, z, e, o, n, u, scales, x);
        // pooled = cᵀ X: dc = X dpooled.
        let dc: Vec<f32> = x.chunks_exact(hd).map(|row| dot(row, dpooled)).collect();
        // c[j] = mean_i leaky(t1[j] + t2[i]).
        let (mut dt1, mut dt2) = (vec![0.0f32; e], vec![0.0f32; e]);
        for i in 0..e {
            let mut acc = 0.0f32;
            for j in 0..e {
                let d = dc[j] / e as f32 * leaky_grad(t.t1[j] + t.t2[i], slope);
                dt1[j] += d;
                acc += d;
            }
            dt2[i] = acc;
        }
        // One pass over X's rows: dX = c dpooledᵀ + dt1 (W₂a1)ᵀ + dt2 (W₂a2)ᵀ through the
        // leaky ReLU (X and its input share their sign), and d(W₂a) = Xᵀ dt.
        dx.resize(e * hd, 0.0);
        let (mut dw2a1, mut dw2a2) = (vec![0.0f32; hd], vec![0.0f32; hd]);
        for (r, (xr, dr)) in x.chunks_exact(hd).zip(dx.chunks_exact_mut(hd)).enumerate() {
            let (cr, a1, a2) = (t.c[r], dt1[r], dt2[r]);
            for d in 0..hd {
                let g = cr * dpooled[d] + a1 * w2a1[d] + a2 * w2a2[d];
                dr[d] = g * leaky_grad(xr[d], slope);
                dw2a1[d] += a1 * xr[d];
                dw2a2[d] += a2 * xr[d];
            }
            // Through the dropout: a kept value's scale (X and its input share their sign).
            if let Some(sc) = scales {
                dr.iter_mut()
                    .zip(&sc[r * hd..(r + 1) * hd])
                    .for_each(|(v, s)| *v *= s);
            }
        }
        let mut du = vec![0.0f32; nh * z * dh];
        let (mut ds1, mut ds2) = (vec![0.0f32; e * nh], vec![0.0f32; e * nh]);
        let mut db = vec![0.0f32; e * z];
        for h in 0..nh {
            let dl = View::strided(&dx[h * dh..], e, dh, hd);
            let bh = View::new(&t.b[h * e * z..(h + 1) * e * z], e, z);
            let uh = View::new(&u[h * n * dh + o * dh..h * n * dh + (o + z) * dh], z, dh);
            // L_h = B_h u_h.
            matmul(&mut db, z, dl, uh.t(), false, Threads::One);
            matmul(
                &mut du[h * z * dh..(h + 1) * z * dh],
                dh,
                bh.t(),
                dl,
                false,
                Threads::One,
            );
            // B_h = A_h M with A_h[i, e'] = leaky(s1[e'] + s2[i]).
            for i in 0..e {
                let row = &db[i * z..(i + 1) * z];
                let si = t.s2[i * nh + h];
                let mut acc = 0.0f32;
                for (k, &(pi, pj)) in t.pairs.iter().enumerate() {
                    let d = (row[pj] - row[pi]) * leaky_grad(t.s1[k * nh + h] + si, slope);
                    ds1[k * nh + h] += d;
                    acc += d;
                }
                ds2[i * nh + h] = acc;
            }
        }
        // s = M r: dr = Mᵀ ds.
        let (mut dr1, mut dr2) = (vec![0.0f32; z * nh], vec![0.0f32; z * nh]);
        for (k, &(i, j)) in t.pairs.iter().enumerate() {
            for h in 0..nh {
                dr1[j * nh + h] += ds1[k * nh + h];
                dr1[i * nh + h] -= ds1[k * nh + h];
                dr2[j * nh + h] += ds2[k * nh + h];
                dr2[i * nh + h] -= ds2[k * nh + h];
            }
        }
        GraphGrads {
            du,
            dr1,
            dr2,
            dw2a1,
            dw2a2,
        }
    }
}

struct GraphGrads {
    /// `[H, Z, D]`.
    du: Vec<f32>,
    /// `[Z, H]` each.
    dr1: Vec<f32>,
    dr2: Vec<f32>,
    /// `[H·D]` each.
    dw2a1: Vec<f32>,
    dw2a2: Vec<f32>,
}

/// One head's layer-1 rows: the edges in the order of the rows, the rows `[E, D]`, and per edge
/// its parts of layer 2's logits.
type HeadRows = (Vec<usize>, Vec<f32>, Vec<(f32, f32)>);

/// Layer 1 of one head (eq. 6) and that head's part of layer 2's logits: `X_h = leaky(A_h M u_h)`,
/// `[E, D]` with its rows in the order of the edges returned first, and per edge
/// `(X_h·w1, X_h·w2)`. Row `i` of `A_h M u_h` is
/// `Σ_k leaky(s1_k + s2_i) d_k` with `d_k = u_j - u_i` for edge `k = (i, j)`. The leaky ReLU is
/// linear on either side of 0, so with the edges sorted by `s1` that sum is
/// `(T_s + s2_i T_d) - (1 - slope) (P_s + s2_i P_d)`, `T` the sums of `s1_k d_k` and `d_k` over
/// every edge (made on the Z objects) and `P` those over the edges on the slope side
/// (`s1_k <= -s2_i`, the direct sum's own partition). With the rows taken in increasing
/// `-s2_i` that side only grows: one pass over the edges and one over the rows, `O(E D)` in
/// f64, where the direct sum is `O(E² D)`.
#[inline(always)]
fn layer1_head_inline(
    pairs: &[(usize, usize)],
    (s1, s2): (&[f32], &[f32]),
    u: &[f32],
    dh: usize,
    slope: f32,
    (w1, w2): (&[f32], &[f32]),
) -> HeadRows {
    let e = pairs.len();
    let mut edges: Vec<usize> = (0..e).collect();
    edges.sort_by(|&a, &b| s1[a].total_cmp(&s1[b]));
    let mut rows: Vec<usize> = (0..e).collect();
    rows.sort_by(|&a, &b| s2[b].total_cmp(&s2[a]));
    // a = T_s - (1 - slope) P_s and b = T_d - (1 - slope) P_d, as the slope side grows.
    let (mut a, mut b) = (vec![0.0f64; dh], vec![0.0f64; dh]);
    // `a += scale s1_k d_k`, `b += scale d_k`.
    #[inline(always)]
    fn add((a, b): (&mut [f64], &mut [f64]), (uj, ui): (&[f32], &[f32]), s1: f32, scale: f64) {
        let s = s1 as f64 * scale;
        for t in 0..a.len() {
            let d = uj[t] as f64 - ui[t] as f64;
            a[t] += s * d;
            b[t] += scale * d;
        }
    }
    let ends = |k: usize| {
        let (first, second) = pairs[k];
        (&u[second * dh..][..dh], &u[first * dh..][..dh])
    };
    // The totals in node space: object z's row is added with `Σ ±s1_k` and `Σ ±1` over its
    // edges (+ where it is an edge's second object), Z rows rather than E.
    let z = u.len() / dh;
    let mut weights = vec![(0.0f64, 0.0f64); z];
    for (k, &(first, second)) in pairs.iter().enumerate() {
        let s = s1[k] as f64;
        weights[second].0 += s;
        weights[second].1 += 1.0;
        weights[first].0 -= s;
        weights[first].1 -= 1.0;
    }
    for (object, &(ws, wd)) in weights.iter().enumerate() {
        let row = &u[object * dh..][..dh];
        for t in 0..dh {
            a[t] += ws * row[t] as f64;
            b[t] += wd * row[t] as f64;
        }
    }
    let (cut, mut m) = (-(1.0 - slope as f64), 0);
    let mut x = Vec::with_capacity(e * dh);
    let mut logits = vec![(0.0f32, 0.0f32); e];
    for &i in &rows {
        while m < e && s1[edges[m]] <= -s2[i] {
            add((&mut a, &mut b), ends(edges[m]), s1[edges[m]], cut);
            m += 1;
        }
        let s = s2[i] as f64;
        let at = x.len();
        x.extend(
            a.iter()
                .zip(&b)
                .map(|(&a, &b)| leaky((a + s * b) as f32, slope)),
        );
        let row = &x[at..];
        logits[i] = (dot(row, w1), dot(row, w2));
    }
    (rows, x, logits)
}

widest! {
    /// [`layer1_head_inline`] at the CPU's widest vectors.
    fn layer1_head(
        pairs: &[(usize, usize)],
        s: (&[f32], &[f32]),
        u: &[f32],
        dh: usize,
        slope: f32,
        w: (&[f32], &[f32]),
    ) -> HeadRows = layer1_head_inline;
}

#[inline(always)]
fn weighted_rows_inline(out: &mut [f32], x: &[f32], order: &[usize], c: &[f32]) {
    let width = out.len();
    for (row, &i) in x.chunks_exact(width).zip(order) {
        let ci = c[i];
        for t in 0..width {
            out[t] += ci * row[t];
        }
    }
}

widest! {
    /// `out += Σ_i c_i x_i`, `x`'s row `r` being row `order[r]`, read in `x`'s order.
    fn weighted_rows(out: &mut [f32], x: &[f32], order: &[usize], c: &[f32]) -> () = weighted_rows_inline;
}

/// `Σ_k leaky(s_k + s)` for any `s`, over fixed `s_k`: the `s_k` sorted, with their counts and
/// sums from either end (f64).
struct LeakySums {
    sorted: Vec<f32>,
    /// `(count, sum)` of the first `m` sorted values, and of those from `m` on.
    lo: Vec<(f64, f64)>,
    hi: Vec<(f64, f64)>,
}

impl LeakySums {
    fn new(s: &[f32]) -> LeakySums {
        let mut sorted = s.to_vec();
        sorted.sort_by(f32::total_cmp);
        let k = sorted.len();
        let (mut lo, mut hi) = (vec![(0.0, 0.0); k + 1], vec![(0.0, 0.0); k + 1]);
        for (m, &v) in sorted.iter().enumerate() {
            lo[m + 1] = (lo[m].0 + 1.0, lo[m].1 + v as f64);
        }
        for (m, &v) in sorted.iter().enumerate().rev() {
            hi[m] = (hi[m + 1].0 + 1.0, hi[m + 1].1 + v as f64);
        }
        LeakySums { sorted, lo, hi }
    }

    /// The terms with `s_k + s > 0` as they are, the rest times `slope`.
    fn at(&self, s: f32, slope: f32) -> f32 {
        let m = self.sorted.partition_point(|&v| v <= -s);
        let (s, slope) = (s as f64, slope as f64);
        let above = self.hi[m].1 + s * self.hi[m].0;
        let below = self.lo[m].1 + s * self.lo[m].0;
        (above + slope * below) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::RoomBatch;

    fn rooms(sizes: &[usize]) -> Vec<Vec<f32>> {
        let mut lcg = crate::workload::Lcg(5);
        sizes.iter().map(|&z| lcg.values(z * 12, 50.0)).collect()
    }

    fn small() -> GeometryConfig {
        GeometryConfig::new()
            .with_points_encoder_dims(vec![12, 16, 24])
            .with_hidden_dim(8)
            .with_nheads(3)
            .with_nout(10)
    }

    #[test]
    fn forward_matches_the_node_space_form() {
        let device = Device::flex();
        let model = small().init(&device);
        let host = HostGeometry::from_geometry(&model).unwrap();
        let r = rooms(&[2, 5, 3, 7]);
        let refs: Vec<&[f32]> = r.iter().map(Vec::as_slice).collect();
        let want = to_vec(model.forward(&RoomBatch::new(&refs, &device).unwrap()));
        let got = host.forward(&refs).unwrap().embeddings;
        let err = crate::parity::max_abs_diff(&got, &want);
        assert!(err < 1e-5, "{err}");
    }

    /// The split sums against the direct `O(E²)` sums, at the release's widths and up to the
    /// 40 objects a room of the benchmarks has: both layers' partitions are the same, only the
    /// order of the additions differs.
    #[test]
    fn embed_matches_the_forward_pass() {
        let device = Device::flex();
        for (config, sizes) in [
            (small(), vec![2, 5, 3, 7, 13]),
            (GeometryConfig::new(), vec![2, 5, 10, 21, 40]),
        ] {
            let host = HostGeometry::from_geometry(&config.init(&device)).unwrap();
            let r = rooms(&sizes);
            let refs: Vec<&[f32]> = r.iter().map(Vec::as_slice).collect();
            let want = host.forward(&refs).unwrap().embeddings;
            let got = host.embed(&host.products(), &refs).unwrap();
            assert_eq!(got.len(), want.len());
            let err = crate::parity::max_abs_diff(&got, &want);
            assert!(err < 1e-6, "{sizes:?}: {err}");
        }
    }

    /// Ties at the split (`s_k + s = 0` exactly) fall on the slope's side, as the direct sum's.
    #[test]
    fn leaky_sums_put_zero_on_the_slope_side() {
        let s = [-1.0f32, 0.5, 2.0, -3.0, 0.5];
        let sums = LeakySums::new(&s);
        for q in [-2.0f32, -0.5, 0.0, 1.0, 3.0, -10.0, 10.0] {
            let want: f32 = s.iter().map(|&sk| leaky(sk + q, 0.2)).sum();
            let got = sums.at(q, 0.2);
            assert!((got - want).abs() < 1e-6, "s = {q}: {got} vs {want}");
        }
    }

    #[test]
    fn gradients_match_burns_autodiff() {
        let device = Device::flex().autodiff();
        let model = small().init(&device);
        let host = HostGeometry::from_geometry(&model).unwrap();
        let r = rooms(&[4, 2, 6]);
        let refs: Vec<&[f32]> = r.iter().map(Vec::as_slice).collect();
        // A loss linear in the embeddings: sum(E ⊙ W) for a fixed W.
        let w: Vec<f32> = (0..3 * 10)
            .map(|i| ((i * 7 % 11) as f32 - 5.0) / 5.0)
            .collect();
        let emb = model.forward(&RoomBatch::new(&refs, &device).unwrap());
        let loss = (emb * tensor_from(w.clone(), [3, 10], &device)).sum();
        let grads = loss.backward();
        let tape = host.forward(&refs).unwrap();
        let ours = host.backward(&tape, &w);
        let want = burn_grads(&model, &grads);
        assert_eq!(ours.len(), want.len());
        for (i, (a, b)) in ours.iter().zip(&want).enumerate() {
            let err = crate::parity::max_rel_diff(a, b);
            assert!(err < 1e-4, "parameter {i}: relative error {err}");
        }
    }

    /// With dropout: the host's forward and gradients equal burn's autodiff through the same
    /// scales, and about half of layer 1's values are dropped.
    #[test]
    fn dropout_matches_burns_autodiff_through_the_same_scales() {
        let device = Device::flex().autodiff();
        let model = small().init(&device);
        let host = HostGeometry::from_geometry(&model).unwrap();
        let sizes = [4, 2, 6];
        let r = rooms(&sizes);
        let refs: Vec<&[f32]> = r.iter().map(Vec::as_slice).collect();
        let d = Dropout { p: 0.5, seed: 9 };
        let s = d.scales(2, 15 * 24);
        let dropped = s.iter().filter(|&&v| v == 0.0).count() as f64 / s.len() as f64;
        assert!((0.4..0.6).contains(&dropped), "{dropped}");
        assert!(s.iter().all(|&v| v == 0.0 || v == 2.0));
        let w: Vec<f32> = (0..3 * 10)
            .map(|i| ((i * 7 % 11) as f32 - 5.0) / 5.0)
            .collect();
        let edges: Vec<usize> = sizes.iter().map(|&z| z * (z - 1) / 2).collect();
        let batch = RoomBatch::new(&refs, &device).unwrap();
        let scales = d.batch_scales(0, &edges, 15, 3, 8, &device);
        let emb = model.forward_dropped(&model.prepare(), &batch, Some(scales));
        let want_emb = to_vec(emb.clone());
        let loss = (emb * tensor_from(w.clone(), [3, 10], &device)).sum();
        let grads = loss.backward();
        let tape = host.forward_dropped(&refs, Some(d)).unwrap();
        let err = crate::parity::max_abs_diff(&tape.embeddings, &want_emb);
        assert!(err < 1e-5, "{err}");
        let plain = host.forward(&refs).unwrap();
        let ours = host.backward(&tape, &w);
        // What the dropout changes: the gradients (at initialisation the embeddings are mostly
        // the last layer's bias, and move little).
        let moved: Vec<f32> = host
            .backward(&plain, &w)
            .iter()
            .zip(&ours)
            .map(|(a, b)| crate::parity::max_rel_diff(a, b))
            .collect();
        assert!(
            moved.iter().all(|d| !d.is_nan()) && moved.iter().any(|&d| d > 0.1),
            "dropout changes the gradients: {moved:?}"
        );
        let want = burn_grads(&model, &grads);
        for (i, (a, b)) in ours.iter().zip(&want).enumerate() {
            let err = crate::parity::max_rel_diff(a, b);
            assert!(err < 1e-4, "parameter {i}: relative error {err}");
        }
    }

    pub(crate) fn burn_grads(model: &Geometry, grads: &burn::tensor::Gradients) -> Vec<Vec<f32>> {
        struct G<'a>(&'a burn::tensor::Gradients, Vec<Vec<f32>>);
        impl ModuleVisitor for G<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let n: usize = param.val().dims().iter().product();
                self.1.push(
                    param
                        .val()
                        .grad(self.0)
                        .map(to_vec)
                        .unwrap_or_else(|| vec![0.0; n]),
                );
            }
        }
        let mut g = G(grads, Vec::new());
        model.visit(&mut g);
        g.1
    }

    #[test]
    fn graphs_of_one_object_are_refused() {
        let model = small().init(&Device::flex());
        let host = HostGeometry::from_geometry(&model).unwrap();
        let err = host.forward(&[&[0.0; 12]]).err().unwrap().to_string();
        assert!(err.contains("Z >= 2"), "{err}");
    }
}
