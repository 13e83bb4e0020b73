//! Native cache load speed on a scene of Reloc110's shape (10 objects per image, 256-d
//! descriptors), scaled to about 0.5 GB so it fits a small machine; report seconds per GB.

use airloc_data::reloc::{ImageObjects, RawObject};
use airloc_data::scene::{Room, SceneData};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

fn scene(images: usize, objects: usize, keypoints: usize) -> SceneData {
    let rooms = (0..images / 100)
        .map(|r| Room {
            name: format!("room{r}"),
            images: (0..100u32)
                .map(|id| {
                    let objects = (0..objects)
                        .map(|o| RawObject {
                            id: o.to_string(),
                            points: (0..keypoints).map(|k| [k as f32, o as f32]).collect(),
                            descs: (0..keypoints * 256)
                                .map(|v| (v % 97) as f32 / 97.0)
                                .collect(),
                        })
                        .collect();
                    (
                        id,
                        ImageObjects {
                            name: format!("room{r}/{id}"),
                            objects,
                        },
                    )
                })
                .collect(),
        })
        .collect();
    SceneData {
        dataset: "bench".into(),
        scene: "bench".into(),
        rooms,
        queries: Vec::new(),
    }
}

fn load(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("bench.safetensors");
    scene(2000, 10, 25).save_cache(&path).expect("save");
    let bytes = std::fs::metadata(&path).expect("size").len();
    let mut group = c.benchmark_group("cache");
    group.sample_size(10);
    group.throughput(Throughput::Bytes(bytes));
    group.bench_function(format!("load_{}MB", bytes >> 20), |b| {
        b.iter(|| SceneData::load_cache(&path).expect("load"))
    });
    group.finish();
}

criterion_group!(benches, load);
criterion_main!(benches);
