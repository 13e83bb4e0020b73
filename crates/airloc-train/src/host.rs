//! The geometry module's training step on the host engine: forward and backward by hand
//! ([`HostGeometry`]), the room-matching loss and its gradient
//! ([`airloc_model::loss::room_matching_loss_and_gradient`]), and Adam as torch computes it,
//! over flat host buffers. Rooms and queries go through one batched forward pass.

use airloc_model::geometry::Dropout;
use airloc_model::host::geometry::HostGeometry;
use airloc_model::loss::{Margins, room_matching_loss_and_gradient};
use airloc_model::nn::to_vec;
use airloc_model::{Device, Geometry};

use rayon::prelude::*;

use crate::Result;
use crate::adam::Adam;

/// The trained state on the host: the parameters and Adam's moments. The step count, the
/// settings and the step scales stay in the [`Adam`] each step is given.
pub struct HostTrainer {
    pub(crate) model: HostGeometry,
    moments: Vec<Option<(Vec<f32>, Vec<f32>)>>,
    scales: Vec<(usize, Vec<f32>)>,
}

impl HostTrainer {
    /// From a model and the optimiser it trains with (moments and step scales copied).
    pub fn new(model: &Geometry, adam: &Adam) -> Result<HostTrainer> {
        let host = HostGeometry::from_geometry(model)?;
        let mut moments = adam.host_moments();
        moments.resize(host.params.len(), None);
        let scales = adam
            .scales
            .iter()
            .map(|(i, t)| (*i, to_vec(t.clone())))
            .collect();
        Ok(HostTrainer {
            model: host,
            moments,
            scales,
        })
    }

    /// The loss of `queries` against `rooms` (`conns` `[R, Q]`, row-major) and the gradients
    /// of every parameter, visit order; no step taken.
    pub fn loss_and_gradients(
        &self,
        rooms: &[&[f32]],
        queries: &[&[f32]],
        conns: &[f32],
        margins: Margins,
        dropout: Option<Dropout>,
    ) -> Result<(f32, Vec<Vec<f32>>)> {
        let graphs: Vec<&[f32]> = rooms.iter().chain(queries).copied().collect();
        let tape = self.model.forward_dropped(&graphs, dropout)?;
        let dim = self.model.config().nout;
        let (reference, anchor) = tape.embeddings.split_at(rooms.len() * dim);
        let (loss, d) = room_matching_loss_and_gradient(reference, anchor, conns, dim, margins);
        if !loss.is_finite() {
            return Ok((loss, Vec::new()));
        }
        Ok((loss, self.model.backward(&tape, &d)))
    }

    /// One Adam step of the room-matching loss; a non-finite loss leaves everything as it was.
    pub(crate) fn step(
        &mut self,
        adam: &mut Adam,
        rooms: &[&[f32]],
        queries: &[&[f32]],
        conns: &[f32],
        margins: Margins,
        dropout: Option<Dropout>,
    ) -> Result<f32> {
        let (loss, grads) = self.loss_and_gradients(rooms, queries, conns, margins, dropout)?;
        if loss.is_finite() {
            self.apply(adam, &grads);
        }
        Ok(loss)
    }

    /// Adam's update with `grads` (visit order), as `torch.optim.Adam` and [`Adam::step`].
    pub fn apply(&mut self, adam: &mut Adam, grads: &[Vec<f32>]) {
        adam.step += 1;
        let s = adam.settings;
        let t = adam.step as i32;
        let k = AdamConstants {
            b1: s.beta1 as f32,
            b2: s.beta2 as f32,
            c1: (1.0 - s.beta1) as f32,
            c2: (1.0 - s.beta2) as f32,
            bc2_sqrt: (1.0 - s.beta2.powi(t)).sqrt() as f32,
            step: (s.lr / (1.0 - s.beta1.powi(t))) as f32,
            eps: s.eps as f32,
        };
        for (i, (p, g)) in self.model.params.iter_mut().zip(grads).enumerate() {
            let (m, v) = self.moments[i].get_or_insert_with(|| {
                // torch starts both moments at zero: the first step is `(1 - β) g`.
                (vec![0.0f32; g.len()], vec![0.0f32; g.len()])
            });
            let scale = self.scales.iter().find(|(j, _)| *j == i).map(|(_, s)| s);
            p.par_chunks_mut(ADAM_CHUNK)
                .zip(g.par_chunks(ADAM_CHUNK))
                .zip(m.par_chunks_mut(ADAM_CHUNK))
                .zip(v.par_chunks_mut(ADAM_CHUNK))
                .enumerate()
                .for_each(|(c, (((p, g), m), v))| {
                    let sc = scale.map(|s| &s[c * ADAM_CHUNK..c * ADAM_CHUNK + p.len()]);
                    k.update(p, g, m, v, sc);
                });
        }
    }

    /// `model` (of these widths, on `device`) holding the trained parameters, and the moments
    /// written back into `adam`: what checkpoints and validation read.
    pub fn sync(&self, model: Geometry, adam: &mut Adam, device: &Device) -> Geometry {
        adam.set_host_moments(&self.moments, device);
        HostGeometry::replace(model, &self.model.params, device)
    }
}

/// Values per parallel piece of Adam's update (128 KB of each buffer).
const ADAM_CHUNK: usize = 1 << 15;

/// Adam's scalars for one step, in f32 as burn's scalar operations round them.
#[derive(Clone, Copy)]
struct AdamConstants {
    b1: f32,
    b2: f32,
    c1: f32,
    c2: f32,
    bc2_sqrt: f32,
    step: f32,
    eps: f32,
}

impl AdamConstants {
    /// `m = β₁m + (1-β₁)g`, `v = β₂v + (1-β₂)g²`,
    /// `p -= lr / (1-β₁ᵗ) · m / (√v / √(1-β₂ᵗ) + ε)` (times the step scale, where given).
    fn update(
        &self,
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
        scale: Option<&[f32]>,
    ) {
        let k = *self;
        let delta = |g: f32, m: &mut f32, v: &mut f32| -> f32 {
            *m = *m * k.b1 + g * k.c1;
            *v = *v * k.b2 + g * g * k.c2;
            *m / (v.sqrt() / k.bc2_sqrt + k.eps) * k.step
        };
        match scale {
            None => {
                for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                    *p -= delta(g, m, v);
                }
            }
            Some(sc) => {
                for ((((p, &g), m), v), &s) in p
                    .iter_mut()
                    .zip(g)
                    .zip(m.iter_mut())
                    .zip(v.iter_mut())
                    .zip(sc)
                {
                    *p -= delta(g, m, v) * s;
                }
            }
        }
    }
}
