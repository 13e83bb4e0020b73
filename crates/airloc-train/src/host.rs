//! The geometry module's training step on the host engine: forward and backward by hand
//! ([`HostGeometry`]), the room-matching loss and its gradient, and Adam as torch computes it,
//! over flat host buffers. Rooms and queries go through one batched forward pass.

use airloc_model::geometry_host::HostGeometry;
use airloc_model::loss::Margins;
use airloc_model::nn::to_vec;
use airloc_model::{Device, Geometry};

use rayon::prelude::*;

use crate::Result;
use crate::adam::Adam;

/// The room-matching loss (paper eq. 10, as [`airloc_model::loss::room_matching_loss`]) of
/// `reference` `[R, D]` against `anchor` `[Q, D]` with `conns` `[R, Q]`, and its gradient with
/// respect to both (`[R, D]` then `[Q, D]`, one buffer).
pub fn room_matching_loss_and_gradient(
    reference: &[f32],
    anchor: &[f32],
    conns: &[f32],
    dim: usize,
    m: Margins,
) -> (f32, Vec<f32>) {
    let (r, q) = (reference.len() / dim, anchor.len() / dim);
    let (mp, mn) = (m.positive as f32, m.negative as f32);
    let positives: f32 = conns.iter().sum();
    let negatives: f32 = conns.iter().map(|c| 1.0 - c).sum();
    let (cp, cn) = (positives.max(1.0), negatives.max(1.0));
    let (mut pos, mut neg) = (0.0f32, 0.0f32);
    let mut ds = vec![0.0f32; r * q];
    for i in 0..r {
        let ri = &reference[i * dim..(i + 1) * dim];
        for j in 0..q {
            let s: f32 = ri
                .iter()
                .zip(&anchor[j * dim..(j + 1) * dim])
                .map(|(a, b)| a * b)
                .sum();
            let c = conns[i * q + j];
            // As torch's relu, a NaN similarity makes the loss NaN.
            if s.is_nan() {
                pos = f32::NAN;
            }
            if mp - s > 0.0 {
                pos += c * (mp - s);
                ds[i * q + j] -= c / cp;
            }
            if s - mn > 0.0 {
                neg += (1.0 - c) * (s - mn);
                ds[i * q + j] += (1.0 - c) / cn;
            }
        }
    }
    let mut grad = vec![0.0f32; (r + q) * dim];
    let (dref, danc) = grad.split_at_mut(r * dim);
    for i in 0..r {
        for j in 0..q {
            let d = ds[i * q + j];
            if d == 0.0 {
                continue;
            }
            let (ri, aj) = (
                &reference[i * dim..(i + 1) * dim],
                &anchor[j * dim..(j + 1) * dim],
            );
            dref[i * dim..(i + 1) * dim]
                .iter_mut()
                .zip(aj)
                .for_each(|(g, a)| *g += d * a);
            danc[j * dim..(j + 1) * dim]
                .iter_mut()
                .zip(ri)
                .for_each(|(g, a)| *g += d * a);
        }
    }
    (pos / cp + neg / cn, grad)
}

/// The trained state on the host: the parameters and Adam's moments. The step count, the
/// settings and the step scales stay in the [`Adam`] each step is given.
pub struct HostTrainer {
    pub model: HostGeometry,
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
    ) -> Result<(f32, Vec<Vec<f32>>)> {
        let graphs: Vec<&[f32]> = rooms.iter().chain(queries).copied().collect();
        let tape = self.model.forward(&graphs)?;
        let dim = self.model.config().nout;
        let (reference, anchor) = tape.embeddings.split_at(rooms.len() * dim);
        let (loss, d) = room_matching_loss_and_gradient(reference, anchor, conns, dim, margins);
        if !loss.is_finite() {
            return Ok((loss, Vec::new()));
        }
        Ok((loss, self.model.backward(&tape, &d)))
    }

    /// One Adam step of the room-matching loss; a non-finite loss leaves everything as it was.
    pub fn step(
        &mut self,
        adam: &mut Adam,
        rooms: &[&[f32]],
        queries: &[&[f32]],
        conns: &[f32],
        margins: Margins,
    ) -> Result<f32> {
        let (loss, grads) = self.loss_and_gradients(rooms, queries, conns, margins)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use airloc_model::loss::room_matching_loss;
    use airloc_model::nn::tensor_from;

    #[test]
    fn the_loss_and_its_gradient_match_burns() {
        let device = Device::flex().autodiff();
        let (r, q, d) = (3, 4, 5);
        let unit = |n: usize, seed: usize| -> Vec<f32> {
            let mut v: Vec<f32> = (0..n * d)
                .map(|i| ((i * 7 + seed * 13) % 17) as f32 - 8.0)
                .collect();
            for row in v.chunks_exact_mut(d) {
                let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
                row.iter_mut().for_each(|x| *x /= norm);
            }
            v
        };
        let (reference, anchor) = (unit(r, 1), unit(q, 2));
        let conns: Vec<f32> = (0..r * q).map(|i| (i % 5 == 0) as u8 as f32).collect();
        let (loss, grad) =
            room_matching_loss_and_gradient(&reference, &anchor, &conns, d, Margins::default());
        let rt = tensor_from(reference.clone(), [r, d], &device).require_grad();
        let at = tensor_from(anchor.clone(), [q, d], &device).require_grad();
        let l = room_matching_loss(
            rt.clone(),
            at.clone(),
            tensor_from(conns.clone(), [r, q], &device),
            Margins::default(),
        );
        let want = to_vec(l.clone())[0];
        let g = l.backward();
        let mut want_grad = to_vec(rt.grad(&g).unwrap());
        want_grad.extend(to_vec(at.grad(&g).unwrap()));
        assert!((loss - want).abs() < 1e-6, "{loss} {want}");
        assert!(airloc_model::parity::max_abs_diff(&grad, &want_grad) < 1e-6);

        let mut broken = anchor.clone();
        broken[3] = f32::NAN;
        let (nan, _) =
            room_matching_loss_and_gradient(&reference, &broken, &conns, d, Margins::default());
        assert!(nan.is_nan());
    }
}
