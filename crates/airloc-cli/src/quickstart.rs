//! `airloc quickstart`: from nothing to the paper's tables on the embedded synthetic world,
//! reusing whatever an earlier run left: world, k-means NetVLAD, trained object encoders (GCN,
//! fine-tuned NetVLAD), trained geometry module.

use airloc_model::Checkpoint;
use std::path::PathBuf;
use std::time::Instant;

use airloc_data::Dataset;
use airloc_data::scene::SceneData;
use airloc_data::synth;
use airloc_infer::eval::EvalOptions;
use airloc_infer::{Encoders, Method, evaluate_scenes};
use airloc_model::{Device, Gcn, Geometry, NetVlad};
use airloc_train::config::{ObjectEncoder, ObjectTrainConfig};
use airloc_train::data::PairSet;
use airloc_train::geometry::train_geometry_from;
use airloc_train::kmeans::{KMeans, init_netvlad};
use airloc_train::objects::{
    DescriptorMean, EncodesObjects, ObjectData, reidentify, train_objects_on,
};
use anyhow::{Context, Result};
use clap::Args;

use crate::dataset::WorldSize;
use crate::train::Bars;
use airloc_train::run::{Measures, Trained};
use indicatif::{MultiProgress, ProgressStyle};

const OBJECTS_CONFIG: &str = include_str!("../../../configs/train_objects_synthetic.toml");

/// Run `train` unless the same run finished before (`finished` names its best checkpoint);
/// returns the best checkpoint. Its bars go into `multi`, headed by `name`.
fn train_once<M: Measures>(
    name: &str,
    finished: Option<PathBuf>,
    epochs: usize,
    multi: &MultiProgress,
    train: impl FnOnce(&Bars) -> Result<Trained<M>>,
) -> Result<PathBuf> {
    if let Some(best) = finished {
        crate::log::status!("reusing {}", best.display());
        return Ok(best);
    }
    let t = Instant::now();
    let bars = Bars::within(multi, name, epochs);
    let trained = train(&bars)?;
    bars.finish();
    println!(
        "trained {name} {} epochs in {:.1} s; best epoch {} ({})",
        trained.history.len(),
        t.elapsed().as_secs_f64(),
        trained.best_epoch,
        trained.best.display()
    );
    Ok(trained.best)
}

#[derive(Args)]
pub(crate) struct QuickstartArgs {
    /// `default`: the embedded world, 4 training, 4 test and 1 validation buildings of 7 rooms;
    /// `tiny`: 1 + 1 + 1 buildings of 3 rooms, 3 geometry epochs and 1 object-encoder epoch (a smoke test).
    #[arg(long, value_enum, default_value_t = WorldSize::Default)]
    pub(crate) size: WorldSize,
    /// The world's folder: generated there unless a world of the same configuration is already there.
    #[arg(long, default_value = "datasets/synthetic", value_parser = crate::values::output_folder)]
    pub(crate) data: PathBuf,
    /// Where the trained NetVLAD, GCN and geometry checkpoints go.
    #[arg(long, default_value = "checkpoints", value_parser = crate::values::output_folder)]
    pub(crate) checkpoints: PathBuf,
    /// Where the tables (quickstart.json; quickstart-tiny.json for --size tiny) and the plots
    /// go.
    #[arg(long, default_value = "results", value_parser = crate::values::output_folder)]
    pub(crate) results: PathBuf,
    /// Geometry training epochs (default: the configuration's 25; tiny: 3).
    #[arg(long)]
    pub(crate) epochs: Option<usize>,
}

/// Each method's accuracy beside the paper's (Table I; appearance: the ablation's "w/o
/// geometry" row), and whether the calibration targets hold: on the world calibrated to the
/// paper only (`calibrated`), since another world's figures say nothing of Reloc110's.
fn print_beside_paper(report: &airloc_infer::eval::Report, opts: &EvalOptions, calibrated: bool) {
    use airloc_infer::paper;
    if !calibrated {
        println!(
            "\nBeside the paper's Reloc110 accuracies: not shown, this world is not the one calibrated to Reloc110's difficulty (the default world is)"
        );
        return;
    }
    println!(
        "\nBeside the paper's Reloc110 accuracies (ours [95 % interval] / paper / difference, points)"
    );
    let ks: Vec<usize> = (opts.ks.iter().copied())
        .filter(|&k| {
            opts.methods
                .iter()
                .any(|&m| paper::accuracy(m, k).is_some())
        })
        .collect();
    let head: Vec<String> = ks
        .iter()
        .map(|k| format!("{:>38}", format!("K={k}")))
        .collect();
    println!("{:<13}{}", "method", head.join(""));
    for &m in &opts.methods {
        let cells: Vec<String> = ks
            .iter()
            .map(|&k| {
                let ours = report.row(m, k, m.facts().geometry.then(|| opts.main_ensemble()));
                let cell = match (ours, paper::accuracy(m, k)) {
                    (Some(ours), Some(theirs)) => {
                        let [lo, hi] = ours.accuracy_interval;
                        format!(
                            "{:.2} [{:.1}, {:.1}] / {theirs:.2} / {:+.2}",
                            100.0 * ours.accuracy,
                            100.0 * lo,
                            100.0 * hi,
                            100.0 * ours.accuracy - theirs
                        )
                    }
                    _ => "-".to_string(),
                };
                format!("{cell:>38}")
            })
            .collect();
        if cells.iter().any(|c| c.trim() != "-") {
            println!("{:<13}{}", m.name(), cells.join(""));
        }
    }
    for &m in &opts.methods {
        let Some(tol) = paper::calibration_tolerance(m) else {
            continue;
        };
        let off: Vec<String> = paper::CALIBRATION_KS
            .iter()
            .filter_map(|&k| {
                let d = 100.0 * report.row(m, k, None)?.accuracy - paper::accuracy(m, k)?;
                (d.abs() > tol).then(|| format!("K={k} {d:+.2}"))
            })
            .collect();
        if off.is_empty() {
            println!(
                "  calibration: {} within {tol} points of the paper at K = 1, 2, 3",
                m.name()
            );
        } else {
            println!(
                "  calibration: {} further than {tol} points from the paper at {}",
                m.name(),
                off.join(", ")
            );
        }
    }
}

/// The seed of the test rooms the quickstart leaves out to be unknown.
const UNKNOWN_SEED: u64 = 0;

/// Calibrate every method on the validation buildings at every K of `ks`, then evaluate the test
/// buildings with a quarter of their rooms left out at K = 1 and 3: the verdicts' table, its
/// JSON and plots.
fn verdicts(
    enc: &Encoders,
    dataset: &Dataset,
    world: &synth::World,
    ks: &[usize],
    out: &std::path::Path,
) -> Result<()> {
    let opts = EvalOptions {
        ks: vec![1, 3],
        methods: Method::available(enc),
        ..EvalOptions::default()
    };
    // The validation building's queries, against its rooms and the training buildings'.
    let names: Vec<String> = world
        .val_scenes
        .iter()
        .chain(&world.train_scenes)
        .cloned()
        .collect();
    let val = airloc_infer::eval::FromDataset {
        dataset,
        names: &names,
    };
    let calibration = airloc_infer::eval::calibrate(
        enc,
        &val,
        &EvalOptions {
            ks: ks.to_vec(),
            distractors: world.train_scenes.clone(),
            ..opts.clone()
        },
        airloc_infer::confidence::DEFAULT_UNKNOWN_SHARE,
        airloc_infer::confidence::DEFAULT_PRECISION,
        &|_, _| {},
    )?;
    let path = out.with_extension("calibration.json");
    calibration.save(&path)?;
    println!(
        "calibrated on {} beside the rooms of {}: {}",
        calibration.buildings.join(", "),
        calibration.distractors.join(", "),
        path.display()
    );
    let opts = EvalOptions {
        calibration: Some(calibration),
        unknown_rooms: airloc_infer::eval::UnknownRooms::Share {
            share: 0.25,
            seed: UNKNOWN_SEED,
        },
        predictions: true,
        ..opts
    };
    let test = airloc_infer::eval::FromDataset {
        dataset,
        names: &world.test_scenes,
    };
    let report = evaluate_scenes(enc, &test, &opts, &|_, _| {})?;
    crate::reloc::print_verdicts(&report, &opts);
    println!(
        "  unknown rooms (seed {UNKNOWN_SEED}): {}",
        report.unknown_rooms.join(", ")
    );
    let json = out.with_extension("json");
    crate::json::write_document(&json, &report)?;
    crate::log::status!("wrote {}", json.display());
    for p in [
        airloc_infer::plot::reliability,
        airloc_infer::plot::risk_coverage,
    ]
    .iter()
    .zip(["reliability", "risk_coverage"])
    .map(|(draw, what)| {
        let p = out.with_file_name(format!(
            "{}_{what}.png",
            out.file_name().unwrap_or_default().to_string_lossy()
        ));
        draw(&report, &p).map(|()| p)
    }) {
        match p {
            Ok(p) => crate::log::status!("wrote {} (and .svg)", p.display()),
            Err(e) => tracing::warn!("{e}"),
        }
    }
    Ok(())
}

fn step(n: usize, what: &str) {
    println!("\n[{n}/6] {what}");
}

/// Generate the quickstart's world into `data`.
fn generate_world(
    data: &std::path::Path,
    config: &synth::WorldConfig,
    start: Instant,
) -> Result<synth::World> {
    let rooms = config.buildings() * config.rooms_per_building;
    let pb = crate::log::bar(rooms as u64).with_style(
        ProgressStyle::with_template("rooms [{bar:40}] {pos}/{len} {elapsed_precise}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let w = synth::generate(data, config, &|n, _| pb.set_position(n as u64))?;
    pb.finish_and_clear();
    crate::log::status!(
        "generated {} in {:.1} s",
        data.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(w)
}

/// The quickstart writes its world into an empty or missing folder, or over a world of its
/// own (`world.json`): never beside a dataset it did not make.
fn refuse_foreign_folder(data: &std::path::Path) -> Result<()> {
    let held = match std::fs::read_dir(data) {
        Ok(entries) => entries.flatten().count(),
        Err(_) => 0,
    };
    if held > 0 {
        anyhow::bail!(
            "{}: the folder holds {held} entries and no world.json it can read, so it is not a synthetic world; the quickstart writes its world only into a new or empty folder (give --data another)",
            data.display()
        );
    }
    Ok(())
}

/// The three trainings' configurations: the GCN baseline, NetVLAD fine-tuned from k-means,
/// and the geometry module's recommended recipe, on the world's buildings.
struct Recipes {
    /// The k-means NetVLAD the tables use and the fine-tuning starts from.
    netvlad: PathBuf,
    gcn: ObjectTrainConfig,
    tune: ObjectTrainConfig,
    geometry: airloc_train::config::GeometryTrainConfig,
}

/// What a world size decides for the quickstart: its files' suffix, the K of its tables and
/// the object encoders' and the geometry module's epochs (unless `--epochs`).
struct Plan {
    suffix: &'static str,
    ks: Vec<usize>,
    object_epochs: Option<usize>,
    geometry_epochs: usize,
}

impl Plan {
    fn of(size: WorldSize) -> Plan {
        match size {
            WorldSize::Default => Plan {
                suffix: "",
                ks: vec![1, 2, 3, 5, 10],
                object_epochs: None,
                geometry_epochs: 25,
            },
            WorldSize::Tiny => Plan {
                suffix: "-tiny",
                ks: vec![1, 2, 3],
                object_epochs: Some(1),
                geometry_epochs: 3,
            },
        }
    }
}

/// What the trainings wrote: each one's best checkpoint.
struct Checkpoints {
    gcn: PathBuf,
    tuned: PathBuf,
    geometry: PathBuf,
}

pub(crate) fn run(a: QuickstartArgs, device: &Device) -> Result<()> {
    let start = Instant::now();
    let plan = Plan::of(a.size);
    let world_config = a.size.config(7);
    let suffix = plan.suffix;

    step(1, "synthetic world");
    let world = open_world(&a.data, &world_config, start)?;
    let dataset = Dataset::open(&a.data)?;
    let mut train_scenes = dataset.load_all(&world.train_scenes)?;
    // Training chooses its epochs on the validation building; the test buildings are only
    // evaluated, and read one at a time when they are.
    let val_scenes = dataset.load_all(&world.val_scenes)?;

    step(2, "NetVLAD from k-means centroids");
    let netvlad_path = a.checkpoints.join(format!("netvlad-kmeans{suffix}.bpk"));
    let netvlad = kmeans_netvlad(
        &netvlad_path,
        &train_scenes,
        world_config.database_images,
        device,
    )?;

    step(
        3,
        "training the GCN | NetVLAD fine-tuning, then the geometry module (side by side)",
    );
    let recipes = recipes(&a, &world, &netvlad_path, &plan)?;
    // What the trainings need is drawn once and the scenes freed: the object encoders' pairs
    // (both encoders draw within the same limits), the training scenes without descriptors for
    // the geometry module, the validation building read again when geometry validates.
    let object_data = ObjectData::of(&recipes.gcn, &train_scenes, &val_scenes);
    drop(val_scenes);
    train_scenes
        .iter_mut()
        .for_each(SceneData::forget_descriptors);
    let val_source = airloc_infer::eval::FromDataset {
        dataset: &dataset,
        names: &world.val_scenes,
    };
    let trained = train_all(&recipes, &object_data, &train_scenes, &val_source, device)?;
    drop(train_scenes);

    step(4, "object re-identification");
    let gcn = Gcn::load(&trained.gcn, device)?;
    let tuned = NetVlad::load(&trained.tuned, device)?;
    let encoders: [(&str, &(dyn EncodesObjects + Sync)); 4] = [
        ("k-means NetVLAD", &netvlad),
        ("fine-tuned NetVLAD", &tuned),
        ("trained GCN", &gcn),
        ("descriptor mean (no learning)", &DescriptorMean),
    ];
    let ObjectData {
        set: train_pairs,
        val,
    } = object_data;
    drop(val);
    reidentification(
        &encoders,
        &recipes.gcn,
        train_pairs,
        &dataset,
        &world,
        device,
    )?;
    // The tables use the k-means NetVLAD, the fixed descriptor the world is calibrated with
    // (as the paper's NetVLAD was not trained on Reloc110); fine-tuning is reported above.
    println!(
        "appearance and whole-image NetVLAD use the k-means NetVLAD ({}); fine-tuned: {}",
        netvlad_path.display(),
        trained.tuned.display()
    );

    step(5, "evaluation on the held-out buildings");
    let geometry = Geometry::load(&trained.geometry, device)?;
    let enc = Encoders::new(device.clone(), netvlad, Some(geometry), Some(gcn));
    let opts = evaluate(&a, &enc, &dataset, &world, &plan, &recipes, &trained)?;

    step(
        6,
        "how sure: calibrated on the validation building, a quarter of the test rooms unknown",
    );
    verdicts(
        &enc,
        &dataset,
        &world,
        &opts.ks,
        &a.results.join(format!("quickstart{suffix}_verdicts")),
    )?;
    println!(
        "\nquickstart done in {:.1} s",
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Step 1: the world in `data`, unless the same one is there already.
fn open_world(
    data: &std::path::Path,
    config: &synth::WorldConfig,
    start: Instant,
) -> Result<synth::World> {
    match synth::read_world(data) {
        Ok(w) if w.is(config) => {
            crate::log::status!("reusing {}", data.display());
            Ok(w)
        }
        Ok(_) => generate_world(data, config, start),
        Err(_) => {
            refuse_foreign_folder(data)?;
            generate_world(data, config, start)
        }
    }
}

/// Step 2: NetVLAD by k-means over the training buildings' database descriptors, unless
/// `path` holds it already.
fn kmeans_netvlad(
    path: &std::path::Path,
    train: &[SceneData],
    database_images: usize,
    device: &Device,
) -> Result<NetVlad> {
    if path.is_file() {
        crate::log::status!("reusing {}", path.display());
        return Ok(NetVlad::load(path, device)?);
    }
    let t = Instant::now();
    let m = init_netvlad(train, database_images, KMeans::default(), device)?;
    m.save(path)?;
    crate::log::status!(
        "wrote {} in {:.1} s",
        path.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(m)
}

/// The quickstart's three recipes on `world`, their checkpoints under `a.checkpoints`.
fn recipes(
    a: &QuickstartArgs,
    world: &synth::World,
    netvlad: &std::path::Path,
    plan: &Plan,
) -> Result<Recipes> {
    let suffix = plan.suffix;
    let mut gcn: ObjectTrainConfig =
        toml::from_str(OBJECTS_CONFIG).context("the built-in object-encoder configuration")?;
    gcn.data = a.data.clone();
    gcn.scenes = world.train_scenes.clone();
    gcn.val_scenes = world.val_scenes.clone();
    if let Some(epochs) = plan.object_epochs {
        gcn.epochs = epochs;
    }
    gcn.out = a.checkpoints.join(format!("objects_gcn{suffix}"));
    let mut tune = gcn.clone();
    tune.encoder = ObjectEncoder::Netvlad;
    tune.netvlad = Some(netvlad.to_path_buf());
    tune.adam.lr = 1e-4;
    tune.out = a.checkpoints.join(format!("objects_netvlad{suffix}"));
    let mut geometry = crate::train::recommended_file()?;
    geometry.data = a.data.clone();
    geometry.scenes = world.train_scenes.clone();
    geometry.val_scenes = world.val_scenes.clone();
    geometry.netvlad = Some(netvlad.to_path_buf());
    geometry.epochs = a.epochs.unwrap_or(plan.geometry_epochs);
    geometry.out = a.checkpoints.join(format!("geometry{suffix}"));
    Ok(Recipes {
        netvlad: netvlad.to_path_buf(),
        gcn,
        tune,
        geometry,
    })
}

/// Step 3: three trainings on two threads, as each keeps about one core busy: the GCN
/// baseline on one; NetVLAD fine-tuned from k-means (reported beside it; the tables use
/// k-means), then the geometry module, on the other.
fn train_all(
    r: &Recipes,
    object_data: &ObjectData,
    train: &[SceneData],
    val: &airloc_infer::eval::FromDataset,
    device: &Device,
) -> Result<Checkpoints> {
    let multi = crate::log::multi();
    let objects = |c: &ObjectTrainConfig| {
        train_once(
            c.encoder.name(),
            c.run().finished(),
            c.epochs,
            &multi,
            |bars| Ok(train_objects_on(c, object_data, None, device, bars)?.run),
        )
    };
    let cfg = &r.geometry;
    std::thread::scope(|s| -> Result<_> {
        let gcn = s.spawn(|| objects(&r.gcn));
        let other = objects(&r.tune).and_then(|tuned| {
            let best = train_once(
                "geometry",
                cfg.run().finished(),
                cfg.epochs,
                &multi,
                |bars| Ok(train_geometry_from(cfg, train, val, None, device, bars)?.run),
            )?;
            Ok((tuned, best))
        });
        let gcn = gcn
            .join()
            .map_err(|_| anyhow::anyhow!("the GCN's training thread panicked"))?;
        let (tuned, geometry) = other?;
        Ok(Checkpoints {
            gcn: gcn?,
            tuned,
            geometry,
        })
    })
}

/// Step 4: object re-identification of the object encoders on the held-out and on the
/// training buildings (the pairs training validates on): the gap is overfitting.
fn reidentification(
    encoders: &[(&str, &(dyn EncodesObjects + Sync)); 4],
    cfg: &ObjectTrainConfig,
    train_pairs: PairSet,
    dataset: &Dataset,
    world: &synth::World,
    device: &Device,
) -> Result<()> {
    // The held-out pairs are drawn a building at a time (what all at once gives).
    let limits = cfg.pair_limits();
    let mut test_pairs = PairSet { rooms: Vec::new() };
    for name in &world.test_scenes {
        // The pairs read a room's first queries only: the others' descriptors stay on disk.
        let scene = dataset.load_first_queries(name, limits.queries_per_room)?;
        test_pairs
            .rooms
            .extend(PairSet::with_limits(std::slice::from_ref(&scene), limits).rooms);
    }
    let sets: Vec<(PairSet, Vec<_>)> = [test_pairs, train_pairs]
        .into_iter()
        .map(|pairs| {
            let (fixed, _) = pairs.fixed_pairs();
            (pairs, fixed)
        })
        .collect();
    let (n, jobs) = (encoders.len(), 2 * encoders.len());
    let pb = crate::reloc::bar(jobs, "re-id");
    // Two lanes, each running its jobs in turn: the NetVLAD encoders' (each holds every
    // object's 8,192 values at once) in one, the others in the other, so that no two of the
    // large ones are in memory together. Each job's result does not depend on its lane.
    let lanes: [Vec<usize>; 2] = [
        (0..jobs).filter(|j| j % n < 2).collect(),
        (0..jobs).filter(|j| j % n >= 2).collect(),
    ];
    let margins = cfg.margins();
    let done =
        airloc_infer::threads::on_threads(2, airloc_infer::threads::for_device(device), |l| {
            lanes[l]
                .iter()
                .map(|&j| {
                    let ((pairs, fixed), (_, e)) = (&sets[j / n], encoders[j % n]);
                    let (c, asked, _) = reidentify(e, pairs, fixed, margins, device)?;
                    pb.inc(1);
                    Ok::<_, anyhow::Error>((j, c as f64 / asked.max(1) as f64))
                })
                .collect::<Result<Vec<_>>>()
        })?;
    let mut rates = vec![0.0; jobs];
    for (j, rate) in done.into_iter().flatten() {
        rates[j] = rate;
    }
    pb.finish_and_clear();
    for (row, which) in ["held-out", "training"].into_iter().enumerate() {
        let parts: Vec<String> = encoders
            .iter()
            .zip(&rates[row * n..(row + 1) * n])
            .map(|((name, _), r)| format!("{name} {:.2}%", 100.0 * r))
            .collect();
        println!(
            "{which} buildings, object re-identification: {}",
            parts.join(", ")
        );
    }
    Ok(())
}

/// Step 5: every method with these weights on the held-out buildings, printed beside the
/// paper, its JSON and plots written; returns the options evaluated with.
fn evaluate(
    a: &QuickstartArgs,
    enc: &Encoders,
    dataset: &Dataset,
    world: &synth::World,
    plan: &Plan,
    recipes: &Recipes,
    trained: &Checkpoints,
) -> Result<EvalOptions> {
    let suffix = plan.suffix;
    let opts = EvalOptions {
        ks: plan.ks.clone(),
        methods: Method::available(enc),
        // The paper's ensemble first (the tables' main rows), then the sweeps of Tables V, VI;
        // the ensemble training chose on validation is among them.
        ensembles: airloc_infer::paper::ensemble_grid(),
        ..EvalOptions::default()
    };
    let chosen_path = recipes
        .geometry
        .out
        .join(airloc_train::geometry::ENSEMBLE_FILE);
    let chosen = airloc_train::geometry::ChosenEnsemble::read(&chosen_path).ok();
    let pb = crate::log::bar(0).with_style(
        ProgressStyle::with_template("queries [{bar:40}] {pos}/{len} {elapsed_precise}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let scenes = airloc_infer::eval::FromDataset {
        dataset,
        names: &world.test_scenes,
    };
    let report = evaluate_scenes(enc, &scenes, &opts, &|d, total| {
        pb.set_length(total as u64);
        pb.set_position(d as u64)
    })?;
    pb.finish_and_clear();
    crate::reloc::print_report(&report, &opts);
    if let Some(c) = &chosen {
        crate::reloc::print_chosen(&report, &opts, c, &chosen_path);
    }
    print_beside_paper(&report, &opts, a.size == WorldSize::Default);
    let json = a.results.join(format!("quickstart{suffix}.json"));
    let png = a.results.join(format!("quickstart{suffix}_pr.png"));
    let mut produced = crate::json::Produced::of(
        &recipes.netvlad,
        Some(&trained.geometry),
        Some(&trained.gcn),
        &report,
    )?;
    produced.chosen_ensemble = chosen;
    crate::json::write_document(&json, &produced)?;
    crate::log::status!("wrote {}", json.display());
    match airloc_infer::plot::all(&report, &png) {
        Ok(written) => {
            for p in written {
                crate::log::status!("wrote {} (and .svg)", p.display());
            }
        }
        Err(e) => tracing::warn!("{e}"),
    }
    Ok(opts)
}
