//! The seam between the geometry module's two training engines: one Adam step of the
//! room-matching loss (paper eq. 10) of a batch of queries against every training room, by
//! burn's autodiff (`BurnSteps`) or by hand on host buffers (`HostSteps`). Which one runs is
//! chosen once, by `steps_for`; the trainer and the benchmark only see `GeometrySteps`.

use airloc_model::geometry::{Dropout, RoomBatch};
use airloc_model::loss::{Margins, room_matching_loss};
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::{Device, Engine, Geometry};
use burn::tensor::Tensor;

use crate::Result;
use crate::adam::Adam;
use crate::host::HostTrainer;

/// A training engine of the geometry module, holding the training rooms in its own form.
pub(crate) trait GeometrySteps {
    /// One Adam step of `queries` (each a `Z x 12` feature block) against every training room,
    /// or against `rooms` where given (sampled rooms, a drawn K), `conns` `[R, Q]` row-major
    /// with 1 where query q is of room r. Returns the model after the step and the batch's
    /// loss; a non-finite loss leaves the model as it was. `dropout` drops layer 1's values
    /// (rooms are graphs `0..R` of the step, queries `R..R + Q`).
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        model: Geometry,
        adam: &mut Adam,
        rooms: Option<&[&[f32]]>,
        queries: &[&[f32]],
        conns: &[f32],
        margins: Margins,
        dropout: Option<Dropout>,
    ) -> Result<(Geometry, f32)>;

    /// `model` with the trained parameters, and Adam's moments written back into `adam`: what
    /// checkpoints and validation read.
    fn sync(&mut self, model: Geometry, adam: &mut Adam) -> Geometry;
}

/// The engine `engine` over `rooms` on `device` (an autodiff device).
pub(crate) fn steps_for(
    engine: Engine,
    rooms: &[&[f32]],
    device: &Device,
) -> Result<Box<dyn GeometrySteps>> {
    Ok(match engine {
        Engine::Burn => Box::new(BurnSteps {
            rooms: RoomBatch::new(rooms, device)?,
            features: rooms.iter().map(|r| r.to_vec()).collect(),
            count: rooms.len(),
            device: device.clone(),
        }),
        Engine::Host => Box::new(HostSteps {
            rooms: rooms.iter().map(|r| r.to_vec()).collect(),
            trainer: None,
            device: device.clone(),
        }),
    })
}

/// burn's modules and autodiff on the device.
pub(crate) struct BurnSteps {
    rooms: RoomBatch,
    /// The rooms' features, for the dropout's scales (their edge counts).
    features: Vec<Vec<f32>>,
    count: usize,
    device: Device,
}

/// One Adam step of the room-matching loss (eq. 10) on burn's tensors; `dropout` holds the
/// rooms' and the queries' layer-1 scales ([`Dropout::batch_scales`]).
pub(crate) fn training_step(
    model: Geometry,
    adam: &mut Adam,
    rooms: &RoomBatch,
    batch: &RoomBatch,
    connections: Tensor<2>,
    margins: Margins,
    dropout: Option<(Tensor<4>, Tensor<4>)>,
) -> (Geometry, f32) {
    // Each forward makes its own weight products, as without dropout: one shared product would
    // sum its two gradients in another order.
    let (dr, dq) = match dropout {
        Some((r, q)) => (Some(r), Some(q)),
        None => (None, None),
    };
    let loss = room_matching_loss(
        model.forward_dropped(&model.prepare(), rooms, dr),
        model.forward_dropped(&model.prepare(), batch, dq),
        connections,
        margins,
    );
    let value = to_vec(loss.clone())[0];
    if !value.is_finite() {
        return (model, value);
    }
    let grads = loss.backward();
    (adam.step(model, &grads), value)
}

impl GeometrySteps for BurnSteps {
    fn step(
        &mut self,
        model: Geometry,
        adam: &mut Adam,
        rooms: Option<&[&[f32]]>,
        queries: &[&[f32]],
        conns: &[f32],
        margins: Margins,
        dropout: Option<Dropout>,
    ) -> Result<(Geometry, f32)> {
        let batch = RoomBatch::new(queries, &self.device)?;
        let these = rooms.map(|r| RoomBatch::new(r, &self.device)).transpose()?;
        let count = rooms.map_or(self.count, <[_]>::len);
        let conns = tensor_from(conns.to_vec(), [count, queries.len()], &self.device);
        let scales = dropout.map(|d| {
            let all: Vec<&[f32]>;
            let room_graphs = match rooms {
                Some(r) => r,
                None => {
                    all = self.features.iter().map(Vec::as_slice).collect();
                    &all
                }
            };
            let heads = model.heads.len();
            let dim = model.heads[0].tran.weight.dims()[1];
            let of = |first: usize, graphs: &[&[f32]]| {
                let edges: Vec<usize> = graphs
                    .iter()
                    .map(|g| {
                        let z = g.len() / airloc_data::GEOMETRIC_FEATURES;
                        z * z.saturating_sub(1) / 2
                    })
                    .collect();
                let emax = edges.iter().copied().max().unwrap_or(1).max(1);
                d.batch_scales(first, &edges, emax, heads, dim, &self.device)
            };
            (of(0, room_graphs), of(count, queries))
        });
        Ok(training_step(
            model,
            adam,
            these.as_ref().unwrap_or(&self.rooms),
            &batch,
            conns,
            margins,
            scales,
        ))
    }

    fn sync(&mut self, model: Geometry, _adam: &mut Adam) -> Geometry {
        model
    }
}

/// The host engine: forward and backward by hand ([`HostTrainer`]); its parameters live on the
/// host from the first step on and are written back by `GeometrySteps::sync`.
pub(crate) struct HostSteps {
    rooms: Vec<Vec<f32>>,
    trainer: Option<HostTrainer>,
    device: Device,
}

impl GeometrySteps for HostSteps {
    fn step(
        &mut self,
        model: Geometry,
        adam: &mut Adam,
        rooms: Option<&[&[f32]]>,
        queries: &[&[f32]],
        conns: &[f32],
        margins: Margins,
        dropout: Option<Dropout>,
    ) -> Result<(Geometry, f32)> {
        let trainer = match &mut self.trainer {
            Some(t) => t,
            None => self.trainer.insert(HostTrainer::new(&model, adam)?),
        };
        let all: Vec<&[f32]>;
        let rooms = match rooms {
            Some(r) => r,
            None => {
                all = self.rooms.iter().map(Vec::as_slice).collect();
                &all
            }
        };
        let loss = trainer.step(adam, rooms, queries, conns, margins, dropout)?;
        Ok((model, loss))
    }

    fn sync(&mut self, model: Geometry, adam: &mut Adam) -> Geometry {
        match &self.trainer {
            Some(t) => t.sync(model, adam, &self.device),
            None => model,
        }
    }
}
