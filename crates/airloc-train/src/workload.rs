//! The training-step benchmark workload, for `cargo bench -p airloc-train` and `airloc bench`
//! alike: random rooms and queries of the given sizes, one step through the engine seam.

use airloc_model::loss::Margins;
use airloc_model::workload::{Case, Lcg};
use airloc_model::{Device, Engine, GeometryConfig};

use crate::Result;
use crate::adam::{Adam, AdamSettings};
use crate::engine::steps_for;

/// The shape of one training step: training rooms, queries per batch, objects per room.
#[derive(Debug, Clone, Copy)]
pub struct StepShape {
    /// Training rooms.
    pub rooms: usize,
    /// Queries per batch.
    pub batch: usize,
    /// Objects per room.
    pub objects: usize,
}

/// One step of a batch of queries against every training room, `shape`'s sizes, `config`'s
/// widths, by `engine` (burn: on `device`'s autodiff form).
pub fn step_case(
    config: &GeometryConfig,
    shape: StepShape,
    id: &str,
    label: &str,
    device: &Device,
    engine: Engine,
) -> Result<Case<'static>> {
    let d = device.clone().autodiff();
    let (rooms_n, batch_n, z) = (shape.rooms, shape.batch, shape.objects);
    let mut rng = Lcg(1);
    let mut places =
        |n: usize| -> Vec<Vec<f32>> { (0..n).map(|_| rng.values(z * 12, 500.0)).collect() };
    let (r, q) = (places(rooms_n), places(batch_n));
    let mut conns = vec![0.0f32; rooms_n * batch_n];
    for k in 0..batch_n {
        conns[(k % rooms_n) * batch_n + k] = 1.0;
    }
    let mut adam = Adam::new(AdamSettings::default());
    let rooms: Vec<&[f32]> = r.iter().map(Vec::as_slice).collect();
    let mut steps = steps_for(engine, &rooms, &d)?;
    let mut model = Some(config.init(&d));
    Ok(Case::new(id, label, move || {
        let batch: Vec<&[f32]> = q.iter().map(Vec::as_slice).collect();
        if let Some(m) = model.take() {
            // The workload's own inputs are valid: a failure here is a bug, not bad input.
            let (m, _) = steps
                .step(m, &mut adam, None, &batch, &conns, Margins::default(), None)
                .expect("a step on the benchmark's rooms");
            model = Some(m);
        }
    }))
}
