//! Room embedding (node-space rewrite vs the literal edge-space form) and NetVLAD, on flex.

use airloc_model::nn::tensor_from;
use airloc_model::{Device, GeometryConfig, NetVladConfig};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};

fn pseudo_random(n: usize, scale: f32, mut seed: u64) -> Vec<f32> {
    (0..n)
        .map(|_| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f32 / (1u64 << 31) as f32) * scale
        })
        .collect()
}

fn room_embedding(c: &mut Criterion) {
    let d = Device::flex();
    let model = GeometryConfig::new().init(&d);
    let prepared = model.prepare();
    let mut group = c.benchmark_group("room_embedding");
    group.sample_size(10);
    for z in [5usize, 10, 20, 40] {
        let room = pseudo_random(z * 12, 500.0, z as u64);
        // The weight products made once, as a database or a query stream uses the module.
        group.bench_with_input(BenchmarkId::new("node_space", z), &room, |b, room| {
            b.iter(|| {
                model
                    .embed_rooms_with(&prepared, &[room.as_slice()], &d)
                    .unwrap()
                    .into_data()
            })
        });
        group.bench_with_input(
            BenchmarkId::new("node_space_unprepared", z),
            &room,
            |b, room| {
                b.iter(|| {
                    model
                        .embed_rooms(&[room.as_slice()], &d)
                        .unwrap()
                        .into_data()
                })
            },
        );
        if z <= 20 {
            group.bench_with_input(BenchmarkId::new("edge_space", z), &room, |b, room| {
                b.iter(|| {
                    model
                        .forward_edges(tensor_from(room.clone(), [z, 12], &d))
                        .into_data()
                })
            });
        }
    }
    // Many rooms in one call: the batched form a database build uses.
    let rooms: Vec<Vec<f32>> = (0..100)
        .map(|i| pseudo_random((5 + i % 16) * 12, 500.0, i as u64))
        .collect();
    let refs: Vec<&[f32]> = rooms.iter().map(|r| r.as_slice()).collect();
    group.bench_function("node_space_100_rooms_z5_to_20", |b| {
        b.iter(|| {
            model
                .embed_rooms_with(&prepared, &refs, &d)
                .unwrap()
                .into_data()
        })
    });
    group.finish();
}

fn netvlad(c: &mut Criterion) {
    let d = Device::flex();
    let cfg = NetVladConfig::new();
    let model = cfg
        .init_from_centroids(&pseudo_random(32 * 256, 1.0, 7), &d)
        .unwrap();
    let mut group = c.benchmark_group("netvlad");
    group.sample_size(20);
    let one = pseudo_random(60 * 256, 1.0, 1);
    group.bench_function("one_object_60kp", |b| {
        b.iter(|| model.encode(&[one.as_slice()], &d).unwrap().into_data())
    });
    // A room: 10 objects of 15..150 keypoints.
    let objects: Vec<Vec<f32>> = (0..10)
        .map(|i| pseudo_random((15 + 15 * i) * 256, 1.0, i as u64))
        .collect();
    let refs: Vec<&[f32]> = objects.iter().map(|o| o.as_slice()).collect();
    group.bench_function("room_10_objects", |b| {
        b.iter(|| model.encode(&refs, &d).unwrap().into_data())
    });
    group.finish();
}

criterion_group!(benches, room_embedding, netvlad);
criterion_main!(benches);
