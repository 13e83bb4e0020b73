//! `airloc bench`: the benchmarks' figures as one table (medians of repeated runs, flex unless
//! `--device` says otherwise); `cargo bench` gives the same workloads with criterion's statistics.

use std::time::{Duration, Instant};

use airloc_infer::workload::{self, locate_cases};
use airloc_model::Engine;
use airloc_model::superpoint::DescriptorPath;
use airloc_model::workload::{Case, netvlad_cases, room_embedding_cases, superpoint_case};
use airloc_model::{Device, GeometryConfig};
use airloc_train::workload::{StepShape, step_case};
use anyhow::Result;
use clap::Args;

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub command: Option<BenchCommand>,
    /// Seconds to spend on each measurement (at least 3 runs each).
    #[arg(long, default_value_t = 1.0)]
    pub seconds: f64,
    /// Leave out the SuperPoint frames (on 2 cores about 1 s a run on the host engine, 3 s on burn's).
    #[arg(long)]
    pub no_superpoint: bool,
    #[command(flatten)]
    pub json: crate::json::JsonArg,
}

#[derive(clap::Subcommand)]
pub enum BenchCommand {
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

pub fn run(a: BenchArgs, backend: &str, device: &Device) -> Result<()> {
    let budget = Duration::from_secs_f64(a.seconds.max(0.0));
    let mut rows: Vec<(String, f64, usize)> = Vec::new();
    let mut time = |mut case: Case, budget: Duration| {
        let (ms, n) = median_ms(budget, &mut case.run);
        tracing::info!("{}: {ms:.2} ms", case.label);
        rows.push((case.label, ms, n));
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

    let json = &a.json;
    crate::json::say!(json, "| measurement ({backend}) | median | runs |");
    crate::json::say!(json, "|---|---|---|");
    for (name, ms, n) in &rows {
        let t = if *ms >= 1000.0 {
            format!("{:.2} s", ms / 1e3)
        } else {
            format!("{ms:.2} ms")
        };
        crate::json::say!(json, "| {name} | {t} | {n} |");
    }
    json.write(&serde_json::json!({
        "device": backend,
        "rows": rows
            .iter()
            .map(|(name, ms, n)| serde_json::json!({"measurement": name, "median_ms": ms, "runs": n}))
            .collect::<Vec<_>>(),
    }))?;
    Ok(())
}
