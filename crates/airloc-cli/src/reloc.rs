//! `airloc db`, `airloc locate`, `airloc eval`: room databases, one query, the paper's tables.

use std::path::{Path, PathBuf};
use std::time::Instant;

use airloc_data::Dataset;
use airloc_data::reloc::read_image;
use airloc_data::scene::SceneData;
use airloc_infer::eval::{EvalOptions, Report, ResultRow, Scope};
use airloc_infer::methods::wants_of;
use airloc_infer::{Encoders, Ensemble, Method, RoomDatabase, evaluate_scenes, locate};
use airloc_model::Device;
use anyhow::{Context, Result};

use crate::json::{JsonArg, say};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

/// The weights every command takes.
#[derive(Args, Clone)]
pub struct Weights {
    /// NetVLAD weights: the release's .pth or ours (.bpk / .safetensors).
    #[arg(long)]
    pub netvlad: PathBuf,
    /// Geometry module weights (needed by `airloc`).
    #[arg(long)]
    pub geometry: Option<PathBuf>,
    /// GCN encoder weights (needed by `gcn`, `gcn-mean`).
    #[arg(long)]
    pub gcn: Option<PathBuf>,
}

impl Weights {
    pub fn load(&self, device: &Device) -> Result<Encoders> {
        Encoders::load(
            device.clone(),
            &self.netvlad,
            self.geometry.as_deref(),
            self.gcn.as_deref(),
        )
        .context("loading weights")
    }
}

#[derive(Subcommand)]
pub enum DbCommand {
    /// Build the room database of one or more buildings from K images per room.
    Build {
        /// Dataset root (release layout) or cache folder.
        #[arg(long)]
        data: PathBuf,
        #[command(flatten)]
        buildings: crate::buildings::Select,
        /// Database images per room (the paper's K).
        #[arg(long, default_value_t = 1)]
        k: usize,
        #[command(flatten)]
        weights: Weights,
        /// Output file (.safetensors).
        #[arg(long)]
        out: PathBuf,
    },
    /// Describe a database file.
    Info {
        /// The database file (`airloc db build`'s output).
        file: PathBuf,
        #[command(flatten)]
        json: JsonArg,
    },
}

#[derive(Args)]
pub struct LocateArgs {
    /// A database written by `airloc db build`.
    #[arg(long)]
    pub db: PathBuf,
    /// The query's keypoints file (`points/<id>.pkl`); twice for a pair.
    #[arg(long, required_unless_present = "image", conflicts_with = "image")]
    pub points: Vec<PathBuf>,
    /// The instance mask, one per --points or --image, in their order: the release's
    /// `<id>_instance-seg.png`, or any single-channel PNG of the photo's size.
    #[arg(long, alias = "seg", required = true)]
    pub mask: Vec<PathBuf>,
    /// A photo instead (PNG or JPEG): keypoints computed here with SuperPoint; twice for a pair.
    #[arg(long, requires = "superpoint")]
    pub image: Vec<PathBuf>,
    /// SuperPoint weights for --image (the release's `points_model.pth`).
    #[arg(long)]
    pub superpoint: Option<PathBuf>,
    #[command(flatten)]
    pub superpoint_settings: crate::extract::SuperPointArgs,
    #[command(flatten)]
    pub weights: Weights,
    /// How rooms are scored.
    #[arg(long, alias = "methods", value_enum, default_value_t = Method::Airloc)]
    pub method: Method,
    /// Only rooms of this building (default: every room of the database, all its buildings).
    #[arg(
        long = "building",
        alias = "scene",
        alias = "scenes",
        value_name = "NAME"
    )]
    pub scene: Option<String>,
    /// T_diff: geometry is consulted where the appearance gap between the best two rooms is
    /// below it (`airloc` only; the paper's Table V).
    #[arg(long, default_value_t = Ensemble::default().t_diff)]
    pub t_diff: f32,
    /// w: the geometry score's weight where it is consulted (`airloc` only; Table VI).
    #[arg(long, default_value_t = Ensemble::default().w)]
    pub w: f32,
    /// Rooms to print.
    #[arg(long, default_value_t = 5)]
    pub top: usize,
    #[command(flatten)]
    pub json: JsonArg,
}

#[derive(Args)]
pub struct EvalArgs {
    /// Dataset root (release layout) or cache folder.
    #[arg(long)]
    pub data: PathBuf,
    #[command(flatten)]
    pub buildings: crate::buildings::Select,
    /// Database images per room (the paper's K), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub k: Vec<usize>,
    /// Methods, comma-separated (default: those the given weights allow).
    #[arg(long = "method", alias = "methods", value_enum, value_delimiter = ',')]
    pub methods: Vec<Method>,
    #[command(flatten)]
    pub weights: Weights,
    /// Which rooms each query is scored against: `all` (the release's protocol: the rooms of
    /// every evaluated scene in one list) or `building` (only its own building's rooms).
    #[arg(long, value_enum, default_value_t = Scope::All)]
    pub scope: Scope,
    /// Images per query: 1, or 2 for pairs.
    #[arg(long, default_value_t = 1)]
    pub query_images: usize,
    /// T_diff values, comma-separated (several: the sweep of Table V).
    #[arg(long, value_delimiter = ',', default_values_t = [Ensemble::default().t_diff])]
    pub t_diff: Vec<f32>,
    /// w values, comma-separated (several: the sweep of Table VI).
    #[arg(long, value_delimiter = ',', default_values_t = [Ensemble::default().w])]
    pub w: Vec<f32>,
    /// The ensemble `airloc train` chose on validation (`ensemble.toml` beside its checkpoint):
    /// reported beside the main T_diff and w, which it does not replace.
    #[arg(long)]
    pub ensemble: Option<PathBuf>,
    #[command(flatten)]
    pub json: JsonArg,
    /// Write the PR curves (Fig. 6) as PNG here, an SVG beside it, and beside them (`<name>_*.png`)
    /// accuracy against K, the T_diff and w sweeps when several are given, and each
    /// building's confusion matrix.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write every query's answer here as JSON, for error analysis: per method and K (airloc at
    /// the main T_diff and w), the query's images, its room, whether it was right, whether
    /// geometry was consulted, and every room ranked with its score.
    #[arg(long, value_name = "FILE")]
    pub predictions: Option<PathBuf>,
    /// Worker threads over the scenes (default: the cores on CPU devices, one on wgpu). The
    /// results do not depend on it.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub threads: Option<u64>,
}

/// A bar of `len` steps labelled `what`.
pub fn bar(len: usize, what: &str) -> ProgressBar {
    crate::log::bar(len as u64)
        .with_style(
            ProgressStyle::with_template(
                "{msg:>10} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        )
        .with_message(what.to_string())
}

/// The named scenes of a dataset (all of them when none is named), loaded one by one with a bar.
pub fn load_scenes(data: &Path, names: &[String]) -> Result<Vec<SceneData>> {
    let dataset = Dataset::open(data)?;
    let names = dataset.scenes_or_all(names);
    let pb = bar(names.len(), "loading");
    let scenes = names
        .iter()
        .map(|s| {
            let scene = dataset.load(s);
            pb.inc(1);
            scene
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    pb.finish_and_clear();
    Ok(scenes)
}

pub fn run_db(cmd: DbCommand, device: &Device) -> Result<()> {
    match cmd {
        DbCommand::Build {
            data,
            buildings,
            k,
            weights,
            out,
        } => {
            let enc = weights.load(device)?;
            let scenes = load_scenes(&data, &buildings.names())?;
            let start = Instant::now();
            let pb = bar(scenes.len(), "encoding");
            let db = RoomDatabase::build_with_progress(
                &enc,
                &scenes,
                k,
                wants_of(&Method::available(&enc)),
                &|done, _| pb.set_position(done as u64),
            )?;
            pb.finish_and_clear();
            db.save(&out)?;
            for s in &db.scenes {
                for (room, n) in &s.skipped {
                    tracing::warn!("left out {room}: {n} objects (5 or more needed)");
                }
            }
            println!(
                "built {} rooms of {} scenes (K = {k}) in {:.2} s: {}",
                db.room_count(),
                db.scenes.len(),
                start.elapsed().as_secs_f64(),
                out.display()
            );
        }
        DbCommand::Info { file, json } => {
            let db = RoomDatabase::load(&file, device)?;
            say!(json, "K = {}", db.k);
            say!(
                json,
                "weights: netvlad {}, geometry {}, gcn {}",
                db.fingerprints.netvlad,
                db.fingerprints.geometry.as_deref().unwrap_or("-"),
                db.fingerprints.gcn.as_deref().unwrap_or("-")
            );
            say!(
                json,
                "{:<20} {:>6} {:>8} {:>8}",
                "scene",
                "rooms",
                "objects",
                "left out"
            );
            let mut scenes = Vec::new();
            for (scene, (rooms, objects, left_out)) in db.summary() {
                say!(json, "{scene:<20} {rooms:>6} {objects:>8} {left_out:>8}");
                scenes.push(serde_json::json!({
                    "scene": scene, "rooms": rooms, "objects": objects, "left_out": left_out
                }));
            }
            json.write(&serde_json::json!({
                "k": db.k, "fingerprints": db.fingerprints, "scenes": scenes
            }))?;
        }
    }
    Ok(())
}

/// A query is one image or a pair: `given` `what` (`--points` or `--image`), one `--mask` each.
pub(crate) fn check_pairs(what: &str, given: usize, masks: usize) -> Result<()> {
    if given != masks || given > 2 {
        return Err(crate::Usage(format!(
            "{what} and --mask come in pairs, one pair or two: {given} {what}, {masks} --mask"
        ))
        .into());
    }
    Ok(())
}

pub fn run_locate(a: LocateArgs, device: &Device) -> Result<()> {
    let (given, what) = if a.image.is_empty() {
        (a.points.len(), "--points")
    } else {
        (a.image.len(), "--image")
    };
    check_pairs(what, given, a.mask.len())?;
    let method = a.method;
    let enc = a.weights.load(device)?;
    let db = RoomDatabase::load(&a.db, enc.device())?;
    db.check_encoders(&enc, &a.db)?;
    // SuperPoint's weights load before the clock starts: the time is the photos'.
    let extractor = match &a.superpoint {
        Some(weights) if !a.image.is_empty() => {
            Some(a.superpoint_settings.extractor(weights, device)?)
        }
        _ => None,
    };
    let start = Instant::now();
    let images = match &extractor {
        Some(x) => a
            .image
            .iter()
            .zip(&a.mask)
            .map(|(p, m)| x.objects(p, m))
            .collect::<std::result::Result<Vec<_>, _>>()?,
        None => a
            .points
            .iter()
            .zip(&a.mask)
            .map(|(p, m)| read_image(p, m, p.display().to_string()))
            .collect::<std::result::Result<Vec<_>, _>>()?,
    };
    let keypoints_ms = start.elapsed().as_secs_f64() * 1e3;
    let start = Instant::now();
    let ens = Ensemble::with(Some(a.t_diff), Some(a.w)).map_err(anyhow::Error::msg)?;
    let answer = locate(&db, &enc, &images, method, ens, a.scene.as_deref())?;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    a.json.write(&answer)?;
    if a.json.on_stdout() {
        return Ok(());
    }
    if let Some(x) = &extractor {
        let n = a.image.len();
        println!(
            "keypoints and objects from {n} photo(s): {keypoints_ms:.0} ms ({:.2} frames/s, SuperPoint on the {} engine)",
            n as f64 / (keypoints_ms / 1e3).max(1e-9),
            x.model.engine().name()
        );
    }
    println!(
        "{} objects; method {}; geometry {}{}; {:.1} ms",
        answer.objects,
        answer.method,
        if answer.used_geometry {
            "used"
        } else {
            "not needed"
        },
        answer
            .gap
            .map(|g| format!(" (appearance gap {g:.3}, T_diff {})", a.t_diff))
            .unwrap_or_default(),
        ms
    );
    println!("{:>4}  {:<40} {:>8} {:>9}", "rank", "room", "score", "raw");
    for (i, r) in answer.ranked.iter().take(a.top).enumerate() {
        println!(
            "{:>4}  {:<40} {:>8.4} {:>9.4}",
            i + 1,
            r.room,
            r.score,
            r.raw
        );
    }
    Ok(())
}

/// The methods asked for, or those the weights allow.
fn methods_of(asked: &[Method], enc: &Encoders) -> Vec<Method> {
    if asked.is_empty() {
        Method::available(enc)
    } else {
        asked.to_vec()
    }
}

pub fn run_eval(a: EvalArgs, device: &Device) -> Result<()> {
    let enc = a.weights.load(device)?;
    let opts = EvalOptions {
        scope: a.scope,
        ks: a.k.clone(),
        methods: methods_of(&a.methods, &enc),
        query_images: a.query_images,
        ensembles: Ensemble::grid(&a.t_diff, &a.w),
        threads: a.threads.map(|t| t as usize),
        // The plots' confusion matrices are drawn from the predictions.
        predictions: a.predictions.is_some() || a.plot.is_some(),
    };
    let chosen = a
        .ensemble
        .as_deref()
        .map(airloc_train::geometry::ChosenEnsemble::read)
        .transpose()?;
    let mut opts = opts;
    if let Some(c) = &chosen
        && !opts.ensembles.contains(&c.ensemble)
    {
        opts.ensembles.push(c.ensemble);
    }
    // Scenes are read as evaluation reaches them: one building's images in memory at a time.
    let dataset = Dataset::open(&a.data)?;
    let names = dataset.scenes_or_all(&a.buildings.names());
    let scenes = airloc_infer::eval::FromDataset {
        dataset: &dataset,
        names: &names,
    };
    let pb = crate::log::bar(0);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg:>8} [{bar:40}] {pos}/{len} queries {elapsed_precise} eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_message("eval");
    let start = Instant::now();
    let report = evaluate_scenes(&enc, &scenes, &opts, &|done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64)
    })?;
    pb.finish_and_clear();
    if !a.json.on_stdout() {
        print_report(&report, &opts);
        if let (Some(c), Some(path)) = (&chosen, &a.ensemble) {
            print_chosen(&report, &opts, c, path);
        }
        println!(
            "evaluated in {:.1} s on {}",
            start.elapsed().as_secs_f64(),
            report.device
        );
    }
    let w = &a.weights;
    let mut produced =
        crate::json::Produced::of(&w.netvlad, w.geometry.as_deref(), w.gcn.as_deref(), &report)?;
    produced.chosen_ensemble = chosen;
    a.json.write(&produced)?;
    if let Some(path) = &a.predictions {
        crate::json::write_document(
            path,
            &serde_json::json!({
                "scope": report.scope,
                "scenes": report.scenes,
                "predictions": report.predictions,
            }),
        )?;
        say!(
            a.json,
            "wrote {} ({} predictions)",
            path.display(),
            report.predictions.len()
        );
    }
    if let Some(path) = &a.plot {
        for p in airloc_infer::plot::all(&report, path)? {
            say!(
                a.json,
                "wrote {} and {}",
                p.display(),
                airloc_infer::plot::svg_of(&p).display()
            );
        }
    }
    Ok(())
}

/// `airloc` with the ensemble chosen on validation, beside the main one, per K.
pub(crate) fn print_chosen(
    report: &Report,
    opts: &EvalOptions,
    c: &airloc_train::geometry::ChosenEnsemble,
    path: &Path,
) {
    let main = opts.main_ensemble();
    println!(
        "\nairloc with the ensemble chosen on validation ({}: T_diff {} w {}, on {} queries of {}), beside T_diff {} w {}:",
        path.display(),
        c.ensemble.t_diff,
        c.ensemble.w,
        c.val_queries,
        c.val_scenes.join(", "),
        main.t_diff,
        main.w
    );
    for &k in &opts.ks {
        let acc = |e| {
            report
                .row(Method::Airloc, k, Some(e))
                .map(|r| format!("{:.2}%", 100.0 * r.accuracy))
                .unwrap_or("-".into())
        };
        println!("  K={k}: chosen {}, main {}", acc(c.ensemble), acc(main));
    }
}

/// The row shown for a method in the main tables: airloc at the first T_diff and w.
fn main_row<'a>(r: &'a Report, m: Method, k: usize, opts: &EvalOptions) -> Option<&'a ResultRow> {
    r.row(m, k, m.facts().geometry.then(|| opts.main_ensemble()))
}

/// Print a table of `rows` labelled `labels`, one column per K, as wide as its widest cell.
fn print_grid(
    title: &str,
    corner: &str,
    labels: &[String],
    opts: &EvalOptions,
    cells: &[Vec<String>],
) {
    println!("\n{title}");
    let width = cells
        .iter()
        .flatten()
        .map(|c| c.chars().count())
        .chain([12])
        .max()
        .unwrap_or(12);
    print!("{corner:<14}");
    for k in &opts.ks {
        print!(" {:>width$}", format!("K={k}"));
    }
    println!();
    for (label, row) in labels.iter().zip(cells) {
        print!("{label:<14}");
        for c in row {
            print!(" {c:>width$}");
        }
        println!();
    }
}

fn table(title: &str, r: &Report, opts: &EvalOptions, cell: &dyn Fn(&ResultRow) -> String) {
    let labels: Vec<String> = opts.methods.iter().map(|m| m.name().to_string()).collect();
    let cells: Vec<Vec<String>> = opts
        .methods
        .iter()
        .map(|&m| main_cells(r, opts, m, &|x| Some(cell(x))))
        .collect();
    print_grid(title, "method", &labels, opts, &cells);
}

/// One cell per K of `method`'s main row (`-` where it has none or `cell` gives none).
fn main_cells(
    r: &Report,
    opts: &EvalOptions,
    method: Method,
    cell: &dyn Fn(&ResultRow) -> Option<String>,
) -> Vec<String> {
    opts.ks
        .iter()
        .map(|&k| {
            main_row(r, method, k, opts)
                .and_then(cell)
                .unwrap_or_else(|| "-".into())
        })
        .collect()
}

/// An accuracy with its 95 % interval, in percent: `74.14 [71.4, 76.7]`.
fn accuracy_cell(row: &ResultRow) -> String {
    let [lo, hi] = row.accuracy_interval;
    format!(
        "{:.2} [{:.1}, {:.1}]",
        100.0 * row.accuracy,
        100.0 * lo,
        100.0 * hi
    )
}

fn sweep(
    title: &str,
    r: &Report,
    opts: &EvalOptions,
    values: &[Ensemble],
    label: &dyn Fn(Ensemble) -> String,
) {
    let labels: Vec<String> = values.iter().map(|&e| label(e)).collect();
    let cells: Vec<Vec<String>> = values
        .iter()
        .map(|&e| {
            opts.ks
                .iter()
                .map(|&k| {
                    r.row(Method::Airloc, k, Some(e))
                        .map(accuracy_cell)
                        .unwrap_or_else(|| "-".into())
                })
                .collect()
        })
        .collect();
    print_grid(title, "", &labels, opts, &cells);
}

/// The paper's tables: accuracy (Table I), PR-AUC (Table II), best F1; sweeps (Tables V, VI).
pub fn print_report(r: &Report, opts: &EvalOptions) {
    println!(
        "scenes {}; scope {}: {}; {} image(s) per query; airloc at T_diff {} and w {}",
        r.scenes.join(", "),
        r.scope.name(),
        r.scope.describe(),
        r.query_images,
        opts.main_ensemble().t_diff,
        opts.main_ensemble().w
    );
    table(
        "Accuracy (%) [95 % interval], as Table I",
        r,
        opts,
        &accuracy_cell,
    );
    if opts.methods.contains(&Method::Airloc) && opts.methods.contains(&Method::Appearance) {
        let airloc =
            |f: &dyn Fn(&ResultRow) -> Option<String>| main_cells(r, opts, Method::Airloc, f);
        let cells = vec![airloc(&|x| {
            x.gain_over_appearance.map(|g| {
                format!(
                    "{:+.2} [{:+.1}, {:+.1}]",
                    100.0 * g.gain,
                    100.0 * g.interval[0],
                    100.0 * g.interval[1]
                )
            })
        })];
        print_grid(
            "Geometry's gain: airloc minus appearance, points [paired 95 % interval]",
            "",
            &["airloc".to_string()],
            opts,
            &cells,
        );
        // The same gain beside what no geometry and a perfect one give, on the same queries.
        let cells = vec![
            airloc(&|x| {
                x.gain_over_appearance
                    .map(|g| format!("{} won / {} lost", g.won, g.lost))
            }),
            airloc(&|x| {
                x.null_gain
                    .map(|n| format!("{:+.2} / {:+.2}", 100.0 * n.mean, 100.0 * n.p95))
            }),
            airloc(&|x| x.ceiling_gain.map(|c| format!("{:+.2}", 100.0 * c))),
        ];
        print_grid(
            &format!(
                "Geometry's gain against a null (room embeddings shuffled, {} draws: mean / 95th percentile) and the ceiling (the true room whenever within T_diff), points",
                airloc_infer::eval::NULL_DRAWS
            ),
            "",
            &[
                "queries".to_string(),
                "null".to_string(),
                "ceiling".to_string(),
            ],
            opts,
            &cells,
        );
    }
    if opts.methods.contains(&Method::Geometry) {
        let cells = vec![main_cells(r, opts, Method::Geometry, &|x| {
            Some(format!("{} vs {:.2}", accuracy_cell(x), 100.0 * x.chance))
        })];
        print_grid(
            "Geometry alone: accuracy (%) [95 % interval] against chance (%)",
            "",
            &["geometry".to_string()],
            opts,
            &cells,
        );
    }
    table("PR-AUC, as Table II", r, opts, &|row| {
        format!("{:.4}", row.pr_auc)
    });
    let below: Vec<String> = r
        .results
        .iter()
        .filter(|row| row.max_score <= 0.0)
        .map(|row| {
            format!(
                "{} at K = {} (largest {:.3})",
                row.method, row.k, row.max_score
            )
        })
        .collect();
    if !below.is_empty() {
        println!(
            "  PR-AUC 0: no pair scores above 0, the lowest of the release's thresholds (i/200 in [0, 1]), for {}; NetVLAD's score 1 - L2 distance is negative for vectors more than 1 apart, so no pair ever matches. Accuracy ranks and is unaffected.",
            below.join(", ")
        );
    }
    table("best F1 (precision / recall)", r, opts, &|row| {
        format!("{:.2} ({:.2}/{:.2})", row.f1, row.precision, row.recall)
    });
    table(
        "queries asked (of a left-out room) / left out / with geometry",
        r,
        opts,
        &|row| {
            format!(
                "{}({})/{}/{}",
                row.queries, row.room_missing, row.skipped, row.used_geometry
            )
        },
    );
    if opts.methods.contains(&Method::Airloc) {
        let main = opts.main_ensemble();
        let by_t = opts.sweep(true);
        if by_t.len() > 1 {
            sweep(
                &format!(
                    "airloc accuracy (%) by T_diff at w = {}, as Table V",
                    main.w
                ),
                r,
                opts,
                &by_t,
                &|e| format!("T_diff={}", e.t_diff),
            );
        }
        let by_w = opts.sweep(false);
        if by_w.len() > 1 {
            sweep(
                &format!(
                    "airloc accuracy (%) by w at T_diff = {}, as Table VI",
                    main.t_diff
                ),
                r,
                opts,
                &by_w,
                &|e| format!("w={}", e.w),
            );
        }
    }
    let t = &r.timing_ms_per_query;
    println!(
        "\nms per query, as Table III: node encoding {:.3}, appearance {:.3}, geometry {:.3}, overall {:.3}",
        t.node_encoding, t.appearance, t.geometry, t.overall
    );
    let s = &r.skipped;
    if !s.rooms.is_empty()
        || !s.queries_few_objects.is_empty()
        || !s.queries_room_missing.is_empty()
    {
        println!(
            "left out: {} database rooms (4 objects or fewer), {} queries (4 objects or fewer); asked and counted as misses: {} queries whose room the database left out",
            s.rooms.len(),
            s.queries_few_objects.len(),
            s.queries_room_missing.len()
        );
    }
}
