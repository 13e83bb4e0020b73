//! Per-query cost of relocalization (paper Table III's stages) on flex: node encoding,
//! appearance, geometry and the whole `locate`, as rooms (20, 100, 1,000) and objects per image
//! (5 to 40) grow; and the appearance stage amortised over a batch of queries, as `eval` runs it.
//! Weights are freshly initialised at the release's widths (the cost does not depend on them).

use airloc_data::assemble::{Place, assemble_place};
use airloc_data::reloc::ImageObjects;
use airloc_infer::confidence::{Columns, MethodSamples, Sample, evidence};
use airloc_infer::matching::{appearance_scores, geometry_scores};
use airloc_infer::places::PlaceSet;
use airloc_infer::workload::{image, locate_cases};
use airloc_infer::{Calibration, Encoders, Ensemble, Method, RoomDatabase, locate, workload};
use airloc_model::Device;
use airloc_model::workload::Lcg as Rng;

fn encoders() -> Encoders {
    workload::encoders(Device::flex()).unwrap()
}

fn database(enc: &Encoders, rooms: usize, z: usize) -> RoomDatabase {
    workload::database(enc, rooms, z).unwrap()
}
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};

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
            b.iter(|| appearance_scores(&s.index, q.objects.clone(), &q.offsets, enc.device()))
        });
        let rooms_geo = s.rooms.geometry.clone().unwrap();
        group.bench_function(BenchmarkId::new("geometry", &id), |b| {
            b.iter(|| geometry_scores(rooms_geo.clone(), q.embed_geometry(&enc, &[0]).unwrap()))
        });
        for mut case in locate_cases(&enc, &db, rooms, z) {
            group.bench_function(case.id.clone(), |b| b.iter(|| (case.run)()));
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
                    enc.device(),
                )
            })
        });
    }
    group.finish();
}

/// One core reading a database of 1,000 rooms of 10 objects (one query object).
fn stream(c: &mut Criterion) {
    let mut group = c.benchmark_group("stream");
    group.sample_size(10);
    let mut case = workload::stream_case(1000, 10);
    group.bench_function(case.id.clone(), |b| b.iter(|| (case.run)()));
    group.finish();
}

fn columns<'a>(raw: &'a [f32], maxima: &'a [f32]) -> Columns<'a> {
    Columns { raw, maxima }
}

/// A calibration of `airloc` fitted on made-up answers (the cost does not depend on its fit).
fn calibration() -> Calibration {
    let mut rng = Rng(3);
    let samples: Vec<Sample> = (0..400)
        .map(|i| {
            let raw: Vec<f32> = (0..7).map(|_| rng.next()).collect();
            let answer = i % 7;
            Sample {
                k: 1,
                evidence: evidence(Method::Airloc, columns(&raw, &[]), answer, 10, 1, false),
                right: i % 3 == 0,
                unknown: i % 4 == 0,
            }
        })
        .collect();
    let set = MethodSamples {
        method: Some(Method::Airloc),
        ensemble: Some(Ensemble::default()),
        ks: vec![1],
        samples,
    };
    Calibration::fit(&["val".into()], &[set], 0.25, 0.95).unwrap()
}

/// What the verdict costs at 1,000 rooms: `locate` with and without a calibration on the
/// database, side by side, and one answer's evidence and judgement alone.
fn verdict(c: &mut Criterion) {
    let enc = encoders();
    let mut db = database(&enc, 1000, 10);
    let query = image(&mut Rng(9), 10, "query".into());
    let cal = calibration();
    let mut group = c.benchmark_group("verdict_1000rooms");
    group.sample_size(20);
    for calibrated in [false, true] {
        db.calibration = calibrated.then(|| cal.clone());
        let id = if calibrated {
            "calibrated"
        } else {
            "uncalibrated"
        };
        let images = std::slice::from_ref(&query);
        group.bench_function(BenchmarkId::new("locate", id), |b| {
            b.iter(|| locate(&db, &enc, images, Method::Airloc, Ensemble::default(), None))
        });
    }
    // 1,000 rooms and a query of 10 objects: its raw scores and the per-object maxima they sum.
    let maxima: Vec<f32> = (0..1000 * 10).map(|i| (i as f32 * 0.37).sin()).collect();
    let raw: Vec<f32> = maxima.chunks(10).map(|m| m.iter().sum()).collect();
    group.bench_function("evidence_and_judge", |b| {
        b.iter(|| {
            let e = evidence(Method::Airloc, columns(&raw, &maxima), 3, 10, 1, false);
            cal.judge(Method::Airloc, &e, 1, raw.len())
        })
    });
    group.finish();
}

criterion_group!(benches, stages, batched, stream, verdict);
criterion_main!(benches);
