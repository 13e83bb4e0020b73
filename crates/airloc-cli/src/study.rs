//! `airloc study geometry`: what the geometry module adds, repeated over world seeds and
//! training seeds. Each world is generated, gets k-means NetVLAD from its training buildings and
//! one geometry module per training seed (chosen on its validation building); each module is
//! evaluated once on the test buildings: the paired gain over appearance, the shuffled null,
//! the ceiling, and geometry alone against chance. A gain inside the null's spread is none.

use std::path::PathBuf;

use airloc_data::Dataset;
use airloc_data::synth::{self, WorldConfig};
use airloc_infer::eval::{EvalOptions, Report};
use airloc_infer::{Encoders, Method, evaluate};
use airloc_model::{Checkpoint, Device, Geometry, NetVlad};
use airloc_train::config::GeometryTrainConfig;
use airloc_train::geometry::train_geometry;
use airloc_train::kmeans::{KMeans, init_netvlad};
use airloc_train::run::Silent;
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use serde::Serialize;

use crate::json::JsonArg;

#[derive(Subcommand)]
pub(crate) enum StudyCommand {
    /// Geometry's gain over world seeds x training seeds, against the null and the ceiling.
    Geometry(GeometryStudyArgs),
}

#[derive(Args)]
pub(crate) struct GeometryStudyArgs {
    /// World seeds, comma-separated: one generated world each.
    #[arg(long, value_delimiter = ',', default_values_t = [7u64, 8, 9])]
    pub(crate) world_seeds: Vec<u64>,
    /// Training seeds, comma-separated: one geometry module per world and seed.
    #[arg(long, value_delimiter = ',', default_values_t = [0u64, 1])]
    pub(crate) train_seeds: Vec<u64>,
    /// A JSON world configuration (as `dataset generate --config`; default: the embedded
    /// default world); each world seed replaces its seed. It needs validation buildings.
    #[arg(long)]
    pub(crate) world: Option<PathBuf>,
    /// The geometry training configuration (default: the quickstart's,
    /// configs/train_geometry_synthetic.toml); its data, buildings, NetVLAD, seed and out are the
    /// study's.
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// Database images per room, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [1usize, 2, 3])]
    pub(crate) k: Vec<usize>,
    /// Where worlds, NetVLAD and trained modules go (reused when already there).
    #[arg(long, default_value = "studies/geometry", value_parser = crate::values::output_folder)]
    pub(crate) out: PathBuf,
    #[command(flatten)]
    pub(crate) json: JsonArg,
}

/// One module's result at one K, in points (the gain and null) or percent (accuracies).
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Cell {
    pub(crate) k: usize,
    pub(crate) gain: f64,
    pub(crate) gain_interval: [f64; 2],
    pub(crate) won: usize,
    pub(crate) lost: usize,
    pub(crate) null_mean: f64,
    pub(crate) null_p95: f64,
    pub(crate) ceiling: f64,
    pub(crate) geometry_alone: f64,
    pub(crate) chance: f64,
}

#[derive(Debug, Clone, Serialize)]
pub(crate) struct StudyRow {
    pub(crate) world_seed: u64,
    pub(crate) train_seed: u64,
    pub(crate) best_epoch: usize,
    pub(crate) cells: Vec<Cell>,
}

fn cells(report: &Report, ks: &[usize]) -> Vec<Cell> {
    let pts = |v: f64| 100.0 * v;
    ks.iter()
        .filter_map(|&k| {
            let a = report.row(Method::Airloc, k, Some(Default::default()))?;
            let g = report.row(Method::Geometry, k, None)?;
            let gain = a.gain_over_appearance.as_ref()?;
            let null = a.null_gain.as_ref()?;
            Some(Cell {
                k,
                gain: pts(gain.gain),
                gain_interval: gain.interval.map(pts),
                won: gain.won,
                lost: gain.lost,
                null_mean: pts(null.mean),
                null_p95: pts(null.p95),
                ceiling: pts(a.ceiling_gain.unwrap_or(0.0)),
                geometry_alone: pts(g.accuracy),
                chance: pts(g.chance),
            })
        })
        .collect()
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, var.sqrt())
}

pub(crate) fn run(cmd: StudyCommand, device: &Device) -> Result<()> {
    let StudyCommand::Geometry(a) = cmd;
    let base: WorldConfig = match &a.world {
        Some(p) => serde_json::from_slice(
            &std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("{}: not a world configuration", p.display()))?,
        None => WorldConfig::default(),
    };
    if base.val_buildings == 0 {
        anyhow::bail!(
            "the world configuration has val_buildings = 0: the study chooses each module's epoch on a validation building, never on a test building"
        );
    }
    let train_cfg: GeometryTrainConfig = match &a.config {
        Some(p) => GeometryTrainConfig::from_toml_file(p)?,
        None => crate::train::recommended_file()?,
    };
    let runs = a.world_seeds.len() * a.train_seeds.len();
    let pb = crate::reloc::bar(runs, "study");
    let mut rows = Vec::new();
    for &ws in &a.world_seeds {
        let cfg = WorldConfig {
            seed: ws,
            ..base.clone()
        };
        let dir = a.out.join(format!("world-{ws}"));
        let world = match synth::read_world(&dir) {
            Ok(w) if w.is(&cfg) => w,
            _ => {
                pb.set_message(format!("world {ws}"));
                synth::generate(&dir, &cfg, &|_, _| {})?
            }
        };
        let dataset = Dataset::open(&dir)?;
        let train = dataset.load_all(&world.train_scenes)?;
        let nv_path = dir.join("netvlad-kmeans.bpk");
        let netvlad = if nv_path.is_file() {
            NetVlad::load(&nv_path, device)?
        } else {
            let m = init_netvlad(&train, cfg.database_images, KMeans::default(), device)?;
            m.save(&nv_path)?;
            m
        };
        let val = dataset.load_all(&world.val_scenes)?;
        let test = dataset.load_all(&world.test_scenes)?;
        for &ts in &a.train_seeds {
            pb.set_message(format!("{ws}/{ts}"));
            let mut c = train_cfg.clone();
            c.data = dir.clone();
            c.scenes = world.train_scenes.clone();
            c.val_scenes = world.val_scenes.clone();
            c.netvlad = Some(nv_path.clone());
            c.seed = ts;
            c.out = dir.join(format!("geometry-{ts}"));
            let (best, best_epoch) = match c.run().finished() {
                Some(best) => {
                    let epoch = airloc_train::run::best_epoch_of(&best).unwrap_or(0);
                    (best, epoch)
                }
                None => {
                    let t = train_geometry(&c, &train, &val, None, device, &Silent)?;
                    (t.run.best.clone(), t.run.best_epoch)
                }
            };
            let geometry = Geometry::load(&best, device)?;
            let enc = Encoders::new(device.clone(), netvlad.clone(), Some(geometry), None);
            let opts = EvalOptions {
                ks: a.k.clone(),
                methods: vec![Method::Airloc, Method::Appearance, Method::Geometry],
                ..EvalOptions::default()
            };
            let report = evaluate(&enc, &test, &opts, &|_, _| {})?;
            rows.push(StudyRow {
                world_seed: ws,
                train_seed: ts,
                best_epoch,
                cells: cells(&report, &a.k),
            });
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    if !a.json.on_stdout() {
        print_study(&rows, &a.k);
    }
    a.json.write(&serde_json::json!({
        "schema_version": 1,
        "airloc_version": env!("CARGO_PKG_VERSION"),
        "world": base,
        "train_config": toml::to_string(&train_cfg).unwrap_or_default(),
        "units": "gain, null and ceiling in points; accuracies and chance in percent",
        "rows": rows,
    }))?;
    Ok(())
}

fn print_study(rows: &[StudyRow], ks: &[usize]) {
    println!(
        "Geometry's gain over appearance on the test buildings, points [paired 95 % interval] (won/lost); null: room embeddings shuffled, mean / 95th percentile; ceiling: the true room whenever within T_diff; geometry alone against chance, %"
    );
    for r in rows {
        println!(
            "world {} seed {} (best epoch {}):",
            r.world_seed, r.train_seed, r.best_epoch
        );
        for c in &r.cells {
            println!(
                "  K={} gain {:+.2} [{:+.1}, {:+.1}] ({}/{})  null {:+.2} / {:+.2}  ceiling {:+.2}  geometry alone {:.2} vs {:.2}",
                c.k,
                c.gain,
                c.gain_interval[0],
                c.gain_interval[1],
                c.won,
                c.lost,
                c.null_mean,
                c.null_p95,
                c.ceiling,
                c.geometry_alone,
                c.chance
            );
        }
    }
    println!("\nOver {} modules: mean ± standard deviation", rows.len());
    for &k in ks {
        let pick = |f: fn(&Cell) -> f64| -> Vec<f64> {
            rows.iter()
                .filter_map(|r| r.cells.iter().find(|c| c.k == k).map(f))
                .collect()
        };
        let (g, gs) = mean_sd(&pick(|c| c.gain));
        let (n, ns) = mean_sd(&pick(|c| c.null_mean));
        let (p, _) = mean_sd(&pick(|c| c.null_p95));
        let (ce, _) = mean_sd(&pick(|c| c.ceiling));
        let (ga, gas) = mean_sd(&pick(|c| c.geometry_alone));
        let (ch, _) = mean_sd(&pick(|c| c.chance));
        let above = rows
            .iter()
            .filter(|r| r.cells.iter().any(|c| c.k == k && c.gain > c.null_p95))
            .count();
        let verdict = if g > p && above == rows.len() {
            "above the null's 95th percentile in every run"
        } else {
            "inside the null's spread: no gain"
        };
        println!(
            "  K={k}: gain {g:+.2} ± {gs:.2}, null {n:+.2} ± {ns:.2} (95th percentile {p:+.2}), ceiling {ce:+.2}; above the null's 95th percentile in {above} of {}: {verdict}; geometry alone {ga:.2} ± {gas:.2} vs chance {ch:.2}",
            rows.len()
        );
    }
}
