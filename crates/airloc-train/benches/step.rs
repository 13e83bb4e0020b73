//! One training step of the geometry module (forward over every training room and a batch of
//! queries, room-matching loss, backward, Adam) on flex with autodiff: the workload
//! `airloc_train::geometry::step_case`, which `airloc bench` times too (batch 16 vs 32 rooms).
//! At the release's widths for batches of 16, 64 and 256 queries against 22 and 90 rooms
//! (Reloc110's training split has about 90), and at the synthetic configuration's widths.

use std::path::Path;

use airloc_model::{Device, GeometryConfig};
use airloc_train::config::GeometryTrainConfig;
use airloc_train::geometry::{StepShape, step_case};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

fn bench(c: &mut Criterion) {
    let synthetic = GeometryTrainConfig::from_toml_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/train_geometry_synthetic.toml"),
    )
    .expect("configs/train_geometry_synthetic.toml")
    .model;
    let mut group = c.benchmark_group("training_step");
    group.sample_size(10);
    let mut cases = vec![("synthetic_config", synthetic, 32, 16)];
    for rooms in [22, 90] {
        for batch in [16, 64, 256] {
            cases.push(("release_widths", GeometryConfig::new(), rooms, batch));
        }
    }
    for (name, config, rooms, batch) in cases {
        let shape = StepShape {
            rooms,
            batch,
            objects: 10,
        };
        let id = format!("{name}/{rooms}rooms_batch{batch}");
        let mut case = step_case(&config, shape, &id, name, &Device::flex()).expect("a step");
        // Queries per second, as criterion's throughput.
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_function(id, |b| b.iter(|| (case.run)()));
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
