//! Per-query cost of relocalization (paper Table III's stages) on flex: node encoding,
//! appearance, geometry and the whole `locate`, as rooms (20, 100, 1,000) and objects per image
//! (5 to 40) grow; and the appearance stage amortised over a batch of queries, as `eval` runs it.
//! Weights are freshly initialised at the release's widths (the cost does not depend on them).

use airloc_data::assemble::{Place, assemble_place};
use airloc_data::reloc::{ImageObjects, RawObject};
use airloc_infer::matching::{appearance_scores, geometry_scores};
use airloc_infer::places::{PlaceSet, Wants};
use airloc_infer::{Encoders, Ensemble, Method, RoomDatabase, SceneDatabase, locate};
use airloc_model::{Device, GeometryConfig, NetVladConfig};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};

const KEYPOINTS: usize = 60;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// An image of `z` objects with 60 keypoints each: unit descriptors, positions in 1080 x 1920.
fn image(rng: &mut Rng, z: usize, name: String) -> ImageObjects {
    let objects = (0..z)
        .map(|o| {
            let mut descs = Vec::with_capacity(KEYPOINTS * 256);
            for _ in 0..KEYPOINTS {
                let d: Vec<f32> = (0..256).map(|_| rng.next() - 0.5).collect();
                let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
                descs.extend(d.iter().map(|v| v / n));
            }
            let (cy, cx) = (rng.next() * 1000.0, rng.next() * 1800.0);
            let points = (0..KEYPOINTS)
                .map(|_| [cy + rng.next() * 80.0, cx + rng.next() * 120.0])
                .collect();
            RawObject {
                id: o.to_string(),
                points,
                descs,
            }
        })
        .collect();
    ImageObjects { name, objects }
}

fn encoders() -> Encoders {
    let d = Device::flex();
    let mut rng = Rng(99);
    let centroids: Vec<f32> = (0..32 * 256).map(|_| rng.next() - 0.5).collect();
    let netvlad = NetVladConfig::new()
        .init_from_centroids(&centroids, &d)
        .unwrap();
    Encoders::new(
        d.clone(),
        netvlad,
        Some(GeometryConfig::new().init(&d)),
        None,
    )
}

fn database(enc: &Encoders, rooms: usize, z: usize) -> RoomDatabase {
    let mut rng = Rng(rooms as u64 * 31 + z as u64);
    let images: Vec<ImageObjects> = (0..rooms)
        .map(|r| image(&mut rng, z, format!("room{r}/0")))
        .collect();
    let places: Vec<Place> = images
        .iter()
        .enumerate()
        .map(|(r, img)| assemble_place(&format!("bench_b_room{r}"), &[img], vec![0]))
        .collect();
    let wants = Wants {
        geometry: true,
        ..Wants::default()
    };
    let scene = SceneDatabase::from_places(enc, "bench", "b", &places, &[], wants).unwrap();
    RoomDatabase {
        k: 1,
        fingerprints: enc.fingerprints.clone(),
        wants,
        scenes: vec![scene],
    }
}

fn stages(c: &mut Criterion) {
    let enc = encoders();
    let mut group = c.benchmark_group("stages");
    group.sample_size(20);
    for (rooms, z) in [
        (20usize, 10usize),
        (100, 10),
        (1000, 10),
        (20, 5),
        (20, 20),
        (20, 40),
    ] {
        let db = database(&enc, rooms, z);
        let s = &db.scenes[0];
        let query = image(&mut Rng(7), z, "query".into());
        let place = assemble_place("query", &[&query], vec![0]);
        let q = PlaceSet::encode_objects(&enc, std::slice::from_ref(&place)).unwrap();
        let id = format!("{rooms}rooms_{z}objects");
        group.bench_function(BenchmarkId::new("node_encoding", &id), |b| {
            b.iter(|| {
                PlaceSet::encode_objects(&enc, std::slice::from_ref(&place))
                    .unwrap()
                    .objects
                    .into_data()
            })
        });
        group.bench_function(BenchmarkId::new("appearance", &id), |b| {
            b.iter(|| appearance_scores(&s.index, q.objects.clone(), &q.offsets, &enc.device))
        });
        let rooms_geo = s.rooms.geometry.clone().unwrap();
        group.bench_function(BenchmarkId::new("geometry", &id), |b| {
            b.iter(|| geometry_scores(rooms_geo.clone(), q.embed_geometry(&enc, &[0]).unwrap()))
        });
        for (name, t_diff) in [
            ("locate_clear", -1.0f32),
            ("locate_with_geometry", f32::INFINITY),
        ] {
            let ens = Ensemble { t_diff, w: 10.0 };
            group.bench_function(BenchmarkId::new(name, &id), |b| {
                b.iter(|| {
                    locate(
                        &db,
                        &enc,
                        std::slice::from_ref(&query),
                        Method::Airloc,
                        ens,
                        None,
                    )
                    .unwrap()
                })
            });
        }
    }
    group.finish();
}

/// The appearance stage over 100 queries at once, per query: the database is read once.
fn batched(c: &mut Criterion) {
    let enc = encoders();
    let mut group = c.benchmark_group("appearance_batch100");
    group.sample_size(10);
    for rooms in [20usize, 1000] {
        let db = database(&enc, rooms, 10);
        let mut rng = Rng(5);
        let images: Vec<ImageObjects> = (0..100)
            .map(|i| image(&mut rng, 10, format!("q{i}")))
            .collect();
        let places: Vec<Place> = images
            .iter()
            .map(|i| assemble_place("q", &[i], vec![0]))
            .collect();
        let q = PlaceSet::encode_objects(&enc, &places).unwrap();
        group.bench_function(BenchmarkId::new("rooms", rooms), |b| {
            b.iter(|| {
                appearance_scores(
                    &db.scenes[0].index,
                    q.objects.clone(),
                    &q.offsets,
                    &enc.device,
                )
            })
        });
    }
    group.finish();
}

criterion_group!(benches, stages, batched);
criterion_main!(benches);
