//! `airloc bench`: the benchmarks' figures as one table (medians of repeated runs, flex unless
//! `--device` says otherwise); `cargo bench` gives the same workloads with criterion's statistics.

use std::time::{Duration, Instant};

use airloc_infer::workload::{self, locate_cases};
use airloc_model::Engine;
use airloc_model::superpoint::DescriptorPath;
use airloc_model::workload::{Case, Limits, netvlad_cases, room_embedding_cases, superpoint_case};
use airloc_model::{Device, GeometryConfig};
use airloc_train::workload::{StepShape, step_case};
use anyhow::Result;
use clap::Args;

/// The database one core streams in `airloc bench`: rooms, and objects a room.
const STREAM_ROOMS: usize = 1000;
const STREAM_OBJECTS: usize = 10;

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub(crate) struct BenchArgs {
    #[command(subcommand)]
    pub(crate) command: Option<BenchCommand>,
    /// Seconds to spend on each measurement (at least 3 runs each).
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::NON_NEGATIVE))]
    pub(crate) seconds: f64,
    /// Leave out the SuperPoint frames (on 2 cores about 1 s a run on the host engine, 3 s on burn's).
    #[arg(long)]
    pub(crate) no_superpoint: bool,
    #[command(flatten)]
    pub(crate) json: crate::json::JsonArg,
}

#[derive(clap::Subcommand)]
pub(crate) enum BenchCommand {
    /// Drive `airloc serve` on loopback: queries/s, p50 / p99 latency and CPU at 20, 100 and
    /// 1,000 rooms, one client, saturation and 80 % of it (a build with `--features serve`).
    Serve(crate::serve::BenchServeArgs),
    /// `airloc serve` under queries and room writes, SIGKILLed and restarted every few seconds:
    /// fails unless every write answered 200 is in the file after each kill, and nothing else;
    /// reports memory and p99 (a build with `--features serve`).
    Soak(crate::soak::SoakArgs),
}

/// Median wall time of `f` over at least 3 runs and about `budget` (after one warm-up run).
fn median_ms(budget: Duration, f: &mut dyn FnMut()) -> (f64, usize) {
    f();
    let mut times = Vec::new();
    let start = Instant::now();
    while times.len() < 3 || (start.elapsed() < budget && times.len() < 200) {
        let t = Instant::now();
        f();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], times.len())
}

pub(crate) fn run(a: BenchArgs, backend: &str, device: &Device) -> Result<()> {
    let budget = Duration::from_secs_f64(a.seconds.max(0.0));
    let limits = Limits::measure();
    tracing::info!(
        "limits: peak {:.1} GFLOP/s, GEMM {:.1} GFLOP/s, memory read {:.1} GB/s",
        limits.peak_flops / 1e9,
        limits.gemm_flops / 1e9,
        limits.read_bytes / 1e9
    );
    let mut rows: Vec<Row> = Vec::new();
    let mut time = |mut case: Case, budget: Duration| {
        let (ms, n) = median_ms(budget, &mut case.run);
        tracing::info!("{}: {ms:.2} ms", case.label);
        let limit = case.work.map(|w| limits.seconds(&w) * 1e3);
        rows.push((case.label, ms, n, limit));
        ms
    };
    for case in netvlad_cases(device)? {
        time(case, budget);
    }
    for case in room_embedding_cases(device) {
        if case.id.starts_with("node_space/") || case.id.starts_with("host") {
            time(case, budget);
        }
    }
    let enc = workload::encoders(device.clone())?;
    for rooms in [20usize, 100, 1000] {
        let db = workload::database(&enc, rooms, 10)?;
        for case in locate_cases(&enc, &db, rooms, 10) {
            time(case, budget);
        }
    }
    // The host kernel's stream (CPU devices): rooms and bytes a second one core reads.
    let one_core = (Engine::for_device(device) == Engine::Host).then(|| {
        let case = workload::stream_case(STREAM_ROOMS, STREAM_OBJECTS);
        let bytes = case.work.map_or(0.0, |w| w.bytes);
        let seconds = time(case, budget) / 1e3;
        (STREAM_ROOMS as f64 / seconds, bytes / seconds)
    });
    // The device's engine; on CPU devices burn's autodiff too, for the comparison.
    for engine in Engine::available(device) {
        time(
            step_case(
                &GeometryConfig::new(),
                StepShape {
                    rooms: 32,
                    batch: 16,
                    objects: 10,
                },
                "release_widths",
                &format!(
                    "training step, batch 16 vs 32 rooms, release widths ({})",
                    engine.name()
                ),
                device,
                engine,
            )?,
            budget,
        );
    }
    if !a.no_superpoint {
        for engine in Engine::available(device) {
            time(
                superpoint_case(device, DescriptorPath::Sparse, engine)?,
                if engine == Engine::Host {
                    budget
                } else {
                    Duration::ZERO
                },
            );
        }
    }

    report(&a.json, backend, &limits, &rows, one_core)
}

/// A measured stage: its label, median ms, runs, and limit in ms where its work is counted.
type Row = (String, f64, usize, Option<f64>);

/// The table under its heading line, the limits' legend and the one-core rate; the JSON.
fn report(
    json: &crate::json::JsonArg,
    backend: &str,
    limits: &Limits,
    rows: &[Row],
    one_core: Option<(f64, f64)>,
) -> Result<()> {
    let ms = |ms: f64| {
        if ms >= 1000.0 {
            format!("{:.2} s", ms / 1e3)
        } else if ms >= 0.1 {
            format!("{ms:.2} ms")
        } else {
            format!("{:.1} µs", ms * 1e3)
        }
    };
    crate::json::say!(json, "{}\n", crate::machine::heading(backend));
    crate::json::say!(
        json,
        "| measurement ({backend}) | median | limit | median / limit | runs |"
    );
    crate::json::say!(json, "|---|---|---|---|---|");
    for (name, t, n, limit) in rows {
        let (l, ratio) = match limit {
            Some(l) => (ms(*l), format!("{:.1}x", t / l)),
            None => ("–".into(), "–".into()),
        };
        crate::json::say!(json, "| {name} | {} | {l} | {ratio} | {n} |", ms(*t));
    }
    crate::json::say!(
        json,
        "\nlimit: the stage's counted FLOPs at this machine's peak rate ({:.1} GFLOP/s, fused \
         multiply-adds in registers on every thread; a 1,024³ product through gemm reaches {:.1}) \
         or its bytes read once at its memory read rate ({:.1} GB/s, every thread summing \
         512 MiB), whichever is longer; – where the work is not counted.",
        limits.peak_flops / 1e9,
        limits.gemm_flops / 1e9,
        limits.read_bytes / 1e9
    );
    if let Some((rooms, bytes)) = one_core {
        crate::json::say!(
            json,
            "one core reads {rooms:.0} rooms a second ({:.1} GB/s) of a database of \
             {STREAM_ROOMS} rooms of {STREAM_OBJECTS} objects, laid out for the appearance kernel",
            bytes / 1e9
        );
    }
    json.write(&serde_json::json!({
        "device": backend,
        "one_core_rooms_per_s": one_core.map(|(rooms, _)| rooms),
        "one_core_read_gb_per_s": one_core.map(|(_, bytes)| bytes / 1e9),
        "peak_gflops": limits.peak_flops / 1e9,
        "gemm_gflops": limits.gemm_flops / 1e9,
        "read_gb_per_s": limits.read_bytes / 1e9,
        "rows": rows
            .iter()
            .map(|(name, ms, n, limit)| serde_json::json!({"measurement": name, "median_ms": ms, "limit_ms": limit, "runs": n}))
            .collect::<Vec<_>>(),
    }))?;
    Ok(())
}
