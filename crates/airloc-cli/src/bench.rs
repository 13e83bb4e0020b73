//! `airloc bench`: the benchmarks' figures as one table (medians of repeated runs, flex unless
//! `--device` says otherwise); `cargo bench` gives the same workloads with criterion's statistics.

use std::time::{Duration, Instant};

use airloc_data::assemble::assemble_place;
use airloc_infer::workload::{self, Lcg};
use airloc_infer::{Ensemble, Method, locate};
use airloc_model::geometry::RoomBatch;
use airloc_model::loss::Margins;
use airloc_model::nn::tensor_from;
use airloc_model::superpoint::{DescriptorPath, ExtractOptions};
use airloc_model::{GeometryConfig, SuperPointConfig, device_from_name};
use airloc_train::adam::{Adam, AdamSettings};
use airloc_train::training::training_step;
use anyhow::Result;
use clap::Args;

#[derive(Args)]
pub struct BenchArgs {
    /// flex (default), ndarray, or wgpu (in a build with `--features wgpu`).
    #[arg(long, default_value = "flex")]
    pub device: String,
    /// Seconds to spend on each measurement (at least 3 runs each).
    #[arg(long, default_value_t = 1.0)]
    pub seconds: f64,
    /// Leave out the SuperPoint frame (about 5 s a run on 2 cores).
    #[arg(long)]
    pub no_superpoint: bool,
}

fn refs(v: &[Vec<f32>]) -> Vec<&[f32]> {
    v.iter().map(Vec::as_slice).collect()
}

/// Median wall time of `f` over at least 3 runs and about `budget` (after one warm-up run).
fn median_ms(budget: Duration, mut f: impl FnMut()) -> (f64, usize) {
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

pub fn run(a: BenchArgs) -> Result<()> {
    let device = device_from_name(&a.device)?;
    let budget = Duration::from_secs_f64(a.seconds.max(0.0));
    let mut rows: Vec<(String, f64, usize)> = Vec::new();
    let mut row = |name: String, (ms, n): (f64, usize)| {
        eprintln!("{name}: {ms:.2} ms");
        rows.push((name, ms, n));
    };
    let enc = workload::encoders(device.clone())?;
    let mut rng = Lcg(3);

    let one = workload::image(&mut rng, 1, "one".into());
    let room = workload::image(&mut rng, 10, "room".into());
    let descs = |img: &airloc_data::reloc::ImageObjects| -> Vec<Vec<f32>> {
        img.objects.iter().map(|o| o.descs.clone()).collect()
    };
    let (one_d, room_d) = (descs(&one), descs(&room));
    row(
        "NetVLAD, one object of 60 keypoints".into(),
        median_ms(budget, || {
            let _ = enc
                .netvlad
                .encode(&refs(&one_d), &device)
                .map(|t| t.into_data());
        }),
    );
    row(
        "NetVLAD, a room of 10 objects".into(),
        median_ms(budget, || {
            let _ = enc
                .netvlad
                .encode(&refs(&room_d), &device)
                .map(|t| t.into_data());
        }),
    );

    if let Some(geometry) = &enc.geometry {
        let prepared = geometry.prepare();
        for z in [5usize, 10, 20, 40] {
            let feats: Vec<f32> = (0..z * 12).map(|_| rng.next() * 500.0).collect();
            row(
                format!("geometry embedding, Z = {z}"),
                median_ms(budget, || {
                    let _ = geometry
                        .embed_rooms_with(&prepared, &[feats.as_slice()], &device)
                        .map(|t| t.into_data());
                }),
            );
        }
    }

    for rooms in [20usize, 100, 1000] {
        let db = workload::database(&enc, rooms, 10)?;
        let query = workload::image(&mut Lcg(7), 10, "query".into());
        let _ = assemble_place("query", &[&query], vec![0]);
        for (label, t_diff) in [("gap clear", -1.0f32), ("geometry needed", f32::INFINITY)] {
            let ens = Ensemble { t_diff, w: 10.0 };
            row(
                format!("locate, {rooms} rooms, {label}"),
                median_ms(budget, || {
                    let _ = locate(
                        &db,
                        &enc,
                        std::slice::from_ref(&query),
                        Method::Airloc,
                        ens,
                        None,
                    );
                }),
            );
        }
    }

    {
        let d = device.clone().autodiff();
        let (rooms_n, batch_n, z) = (32usize, 16usize, 10usize);
        let feats = |n: usize, rng: &mut Lcg| -> Vec<Vec<f32>> {
            (0..n)
                .map(|_| (0..z * 12).map(|_| rng.next() * 500.0).collect())
                .collect()
        };
        let (r, q) = (feats(rooms_n, &mut rng), feats(batch_n, &mut rng));
        let rooms = RoomBatch::new(&refs(&r), &d)?;
        let batch = RoomBatch::new(&refs(&q), &d)?;
        let mut conns = vec![0.0f32; rooms_n * batch_n];
        for k in 0..batch_n {
            conns[(k % rooms_n) * batch_n + k] = 1.0;
        }
        let margins = Margins {
            positive: 1.0,
            negative: 0.2,
        };
        let mut model = Some(GeometryConfig::new().init(&d));
        let mut adam = Adam::new(AdamSettings::default());
        row(
            format!("training step, batch 16 vs {rooms_n} rooms, release widths"),
            median_ms(budget, || {
                if let Some(m) = model.take() {
                    let c = tensor_from(conns.clone(), [rooms_n, batch_n], &d);
                    model = Some(training_step(m, &mut adam, &rooms, &batch, c, margins).0);
                }
            }),
        );
    }

    if !a.no_superpoint {
        let sp = SuperPointConfig::new().init(&device)?;
        let (h, w) = (480usize, 640usize);
        let grey: Vec<u8> = (0..h * w)
            .map(|i| ((i * 31 + i / w * 17) % 251) as u8)
            .collect();
        let o = ExtractOptions::new();
        row(
            "SuperPoint, one 480 x 640 frame".into(),
            median_ms(Duration::ZERO, || {
                let _ = sp.extract(&grey, h, w, &o, DescriptorPath::Sparse, &device);
            }),
        );
    }

    println!("| measurement ({}) | median | runs |", a.device);
    println!("|---|---|---|");
    for (name, ms, n) in rows {
        let t = if ms >= 1000.0 {
            format!("{:.2} s", ms / 1e3)
        } else {
            format!("{ms:.2} ms")
        };
        println!("| {name} | {t} | {n} |");
    }
    Ok(())
}
