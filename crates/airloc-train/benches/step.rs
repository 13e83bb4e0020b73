//! One training step of the geometry module (forward over every training room and a batch of 16
//! queries, room-matching loss, backward, Adam) at the release's widths and at the synthetic
//! configuration's, on flex with autodiff: the workload `airloc_train::geometry::step_case`,
//! which `airloc bench` times too.

use std::path::Path;

use airloc_model::{Device, GeometryConfig};
use airloc_train::config::GeometryTrainConfig;
use airloc_train::geometry::step_case;
use criterion::{Criterion, criterion_group, criterion_main};

fn bench(c: &mut Criterion) {
    let synthetic = GeometryTrainConfig::from_toml_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/train_geometry_synthetic.toml"),
    )
    .expect("configs/train_geometry_synthetic.toml")
    .model;
    let mut group = c.benchmark_group("training_step_batch16");
    group.sample_size(10);
    for (name, config) in [
        ("release_widths", GeometryConfig::new()),
        ("synthetic_config", synthetic),
    ] {
        let id = format!("{name}/32");
        let mut case = step_case(&config, &id, name, &Device::flex()).expect("a training step");
        group.bench_function(id, |b| b.iter(|| (case.run)()));
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
