//! Room embedding (node-space rewrite vs the literal edge-space form) and NetVLAD, on flex: the
//! workloads of `airloc_model::workload`, which `airloc bench` times too.

use airloc_model::Device;
use airloc_model::workload::{Case, netvlad_cases, room_embedding_cases};
use criterion::{Criterion, criterion_group, criterion_main};

fn group(c: &mut Criterion, name: &str, samples: usize, cases: Vec<Case<'static>>) {
    let mut group = c.benchmark_group(name);
    group.sample_size(samples);
    for mut case in cases {
        group.bench_function(case.id.clone(), |b| b.iter(|| (case.run)()));
    }
    group.finish();
}

fn room_embedding(c: &mut Criterion) {
    group(
        c,
        "room_embedding",
        10,
        room_embedding_cases(&Device::flex()),
    );
}

fn netvlad(c: &mut Criterion) {
    let cases = netvlad_cases(&Device::flex()).expect("NetVLAD at the release's widths");
    group(c, "netvlad", 20, cases);
}

criterion_group!(benches, room_embedding, netvlad);
criterion_main!(benches);
