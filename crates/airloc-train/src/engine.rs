//! The seam between the geometry module's two training engines: one Adam step of the
//! room-matching loss (paper eq. 10) of a batch of queries against every training room, by
//! burn's autodiff ([`BurnSteps`]) or by hand on host buffers ([`HostSteps`]). Which one runs is
//! chosen once, by [`steps_for`]; the trainer and the benchmark only see [`GeometrySteps`].

use airloc_model::geometry::RoomBatch;
use airloc_model::loss::{Margins, room_matching_loss};
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::{Device, Engine, Geometry};
use burn::tensor::Tensor;

use crate::Result;
use crate::adam::Adam;
use crate::host::HostTrainer;

/// A training engine of the geometry module, holding the training rooms in its own form.
pub trait GeometrySteps {
    /// One Adam step of `queries` (each a `Z x 12` feature block) against every training room,
    /// or against `rooms` where given (sampled rooms, a drawn K), `conns` `[R, Q]` row-major
    /// with 1 where query q is of room r. Returns the model after the step and the batch's
    /// loss; a non-finite loss leaves the model as it was.
    fn step(
        &mut self,
        model: Geometry,
        adam: &mut Adam,
        rooms: Option<&[&[f32]]>,
        queries: &[&[f32]],
        conns: &[f32],
        margins: Margins,
    ) -> Result<(Geometry, f32)>;

    /// `model` with the trained parameters, and Adam's moments written back into `adam`: what
    /// checkpoints and validation read.
    fn sync(&mut self, model: Geometry, adam: &mut Adam) -> Geometry;

    fn engine(&self) -> Engine;
}

/// The engine `engine` over `rooms` on `device` (an autodiff device).
pub fn steps_for(
    engine: Engine,
    rooms: &[&[f32]],
    device: &Device,
) -> Result<Box<dyn GeometrySteps>> {
    Ok(match engine {
        Engine::Burn => Box::new(BurnSteps {
            rooms: RoomBatch::new(rooms, device)?,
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
pub struct BurnSteps {
    rooms: RoomBatch,
    count: usize,
    device: Device,
}

/// One Adam step of the room-matching loss (eq. 10) on burn's tensors.
pub fn training_step(
    model: Geometry,
    adam: &mut Adam,
    rooms: &RoomBatch,
    batch: &RoomBatch,
    connections: Tensor<2>,
    margins: Margins,
) -> (Geometry, f32) {
    let loss = room_matching_loss(
        model.forward(rooms),
        model.forward(batch),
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
    ) -> Result<(Geometry, f32)> {
        let batch = RoomBatch::new(queries, &self.device)?;
        let these = rooms.map(|r| RoomBatch::new(r, &self.device)).transpose()?;
        let count = rooms.map_or(self.count, <[_]>::len);
        let conns = tensor_from(conns.to_vec(), [count, queries.len()], &self.device);
        Ok(training_step(
            model,
            adam,
            these.as_ref().unwrap_or(&self.rooms),
            &batch,
            conns,
            margins,
        ))
    }

    fn sync(&mut self, model: Geometry, _adam: &mut Adam) -> Geometry {
        model
    }

    fn engine(&self) -> Engine {
        Engine::Burn
    }
}

/// The host engine: forward and backward by hand ([`HostTrainer`]); its parameters live on the
/// host from the first step on and are written back by [`GeometrySteps::sync`].
pub struct HostSteps {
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
        let loss = trainer.step(adam, rooms, queries, conns, margins)?;
        Ok((model, loss))
    }

    fn sync(&mut self, model: Geometry, adam: &mut Adam) -> Geometry {
        match &self.trainer {
            Some(t) => t.sync(model, adam, &self.device),
            None => model,
        }
    }

    fn engine(&self) -> Engine {
        Engine::Host
    }
}
