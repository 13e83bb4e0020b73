//! One training step of the geometry module (forward over every training room and a batch of 16
//! queries, room-matching loss, backward, Adam) at the release's widths and at the synthetic
//! config's, on flex with autodiff. 32 training rooms (4 buildings of 8), 10 objects each.

use airloc_model::geometry::RoomBatch;
use airloc_model::loss::Margins;
use airloc_model::nn::tensor_from;
use airloc_model::{Device, GeometryConfig};
use airloc_train::adam::{Adam, AdamSettings};
use airloc_train::training::training_step;
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};

fn features(n: usize, z: usize, mut seed: u64) -> Vec<Vec<f32>> {
    (0..n)
        .map(|_| {
            (0..z * 12)
                .map(|_| {
                    seed = seed
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (seed >> 40) as f32 / (1u64 << 24) as f32 * 500.0
                })
                .collect()
        })
        .collect()
}

fn refs(v: &[Vec<f32>]) -> Vec<&[f32]> {
    v.iter().map(Vec::as_slice).collect()
}

fn bench(c: &mut Criterion) {
    let d = Device::flex().autodiff();
    let (rooms_n, batch_n, z) = (32, 16, 10);
    let rooms = features(rooms_n, z, 1);
    let queries = features(batch_n, z, 2);
    let rooms = RoomBatch::new(&refs(&rooms), &d).unwrap();
    let batch = RoomBatch::new(&refs(&queries), &d).unwrap();
    let mut conns = vec![0.0f32; rooms_n * batch_n];
    for q in 0..batch_n {
        conns[(q % rooms_n) * batch_n + q] = 1.0;
    }
    let margins = Margins {
        positive: 1.0,
        negative: 0.2,
    };
    let mut group = c.benchmark_group("training_step_batch16");
    group.sample_size(10);
    for (name, cfg) in [
        ("release_widths", GeometryConfig::new()),
        (
            "synthetic_config",
            GeometryConfig::new()
                .with_points_encoder_dims(vec![12, 32, 64, 128])
                .with_hidden_dim(128)
                .with_nout(256),
        ),
    ] {
        let mut model = cfg.init(&d);
        let mut adam = Adam::new(AdamSettings::default());
        group.bench_function(BenchmarkId::new(name, rooms_n), |b| {
            b.iter(|| {
                let conns = tensor_from(conns.clone(), [rooms_n, batch_n], &d);
                let loss;
                (model, loss) =
                    training_step(model.clone(), &mut adam, &rooms, &batch, conns, margins);
                loss
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
