//! One training step of the geometry module (forward over every training room and a batch of
//! queries, room-matching loss, backward, Adam): the workload
//! `airloc_train::workload::step_case`, which `airloc bench` times too (batch 16 vs 32 rooms).
//! At the release's widths for batches of 16, 64 and 256 queries against 22 and 90 rooms
//! (Reloc110's training split has about 90), and at the synthetic configuration's widths, on
//! the host engine and on burn's autodiff (flex).
//!
//! Before criterion runs, a table: queries per second and the peak heap of one step (a counting
//! allocator around the system's, peak above what was live before the step).

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use airloc_model::{Device, Engine, GeometryConfig};
use airloc_train::config::GeometryTrainConfig;
use airloc_train::workload::{StepShape, step_case};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to the system allocator unchanged; only counters are added.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

type Shape = (&'static str, GeometryConfig, usize, usize);

fn shapes() -> Vec<Shape> {
    let synthetic = GeometryTrainConfig::from_toml_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/train_geometry_synthetic.toml"),
    )
    .expect("configs/train_geometry_synthetic.toml")
    .model;
    let mut cases = vec![("synthetic_config", synthetic, 32, 16)];
    for rooms in [22, 90] {
        for batch in [16, 64, 256] {
            cases.push(("release_widths", GeometryConfig::new(), rooms, batch));
        }
    }
    cases
}

fn case(shape: &Shape, engine: Engine) -> airloc_model::workload::Case<'static> {
    let (name, config, rooms, batch) = shape;
    let id = format!("{}/{name}/{rooms}rooms_batch{batch}", engine.name());
    let s = StepShape {
        rooms: *rooms,
        batch: *batch,
        objects: 10,
    };
    step_case(config, s, &id, name, &Device::flex(), engine).expect("a step")
}

/// Median seconds of a few steps (after one warm-up) and the peak heap of one.
fn measure(shape: &Shape, engine: Engine) -> (f64, usize) {
    let mut c = case(shape, engine);
    (c.run)();
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let mut times = Vec::new();
    for _ in 0..3 {
        let t = Instant::now();
        (c.run)();
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    (times[1], PEAK.load(Ordering::Relaxed) - base)
}

fn table() {
    println!("| widths | rooms | batch | engine | ms per step | queries/s | peak heap of a step |");
    println!("|---|---|---|---|---|---|---|");
    for shape in shapes() {
        for engine in [Engine::Host, Engine::Burn] {
            let (s, peak) = measure(&shape, engine);
            println!(
                "| {} | {} | {} | {} | {:.1} | {:.0} | {:.0} MB |",
                shape.0,
                shape.2,
                shape.3,
                engine.name(),
                s * 1e3,
                shape.3 as f64 / s,
                peak as f64 / 1e6
            );
        }
    }
}

fn bench(c: &mut Criterion) {
    if std::env::var_os("AIRLOC_STEP_TABLE_ONLY").is_some() {
        table();
        return;
    }
    table();
    let mut group = c.benchmark_group("training_step");
    group.sample_size(10);
    for shape in shapes() {
        for engine in [Engine::Host, Engine::Burn] {
            let mut case = case(&shape, engine);
            // Queries per second, as criterion's throughput.
            group.throughput(Throughput::Elements(shape.3 as u64));
            group.bench_function(case.id.clone(), |b| b.iter(|| (case.run)()));
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
