//! `airloc db`, `airloc locate`, `airloc eval`: room databases, one query, the paper's tables.

use std::path::{Path, PathBuf};
use std::time::Instant;

use airloc_data::Dataset;
use airloc_data::reloc::read_image;
use airloc_data::scene::SceneData;
use airloc_infer::confidence::{DEFAULT_PRECISION, DEFAULT_UNKNOWN_SHARE};
use airloc_infer::eval::UnknownRooms;
use airloc_infer::eval::{EvalOptions, Report, ResultRow, Scope};
use airloc_infer::locate::{Query, locate_batch};
use airloc_infer::methods::wants_of;
use airloc_infer::{
    Calibration, Encoders, Ensemble, Fingerprints, Method, RoomDatabase, Verdict, evaluate_scenes,
};
use airloc_model::Device;
use anyhow::{Context, Result};

use crate::json::{JsonArg, say};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

/// The weights every command takes.
#[derive(Args, Clone)]
pub(crate) struct Weights {
    /// NetVLAD weights: the release's .pth or ours (.bpk / .safetensors).
    #[arg(long)]
    pub(crate) netvlad: PathBuf,
    /// Geometry module weights (needed by `airloc`).
    #[arg(long)]
    pub(crate) geometry: Option<PathBuf>,
    /// GCN encoder weights (needed by `gcn`, `gcn-mean`).
    #[arg(long)]
    pub(crate) gcn: Option<PathBuf>,
}

impl Weights {
    pub(crate) fn load(&self, device: &Device) -> Result<Encoders> {
        Encoders::load(
            device.clone(),
            &self.netvlad,
            self.geometry.as_deref(),
            self.gcn.as_deref(),
        )
        .context("loading weights")
    }
}

/// How answers are judged: a calibration (`airloc calibrate`) and the precision it aims at.
#[derive(Args, Clone, Default)]
pub(crate) struct Judging {
    /// A calibration written by `airloc calibrate` (default: the one the database holds, if
    /// any). Every answer then carries a confidence (the probability that its room is right) and
    /// a verdict: `room`, or `unknown` below the threshold of the target precision.
    #[arg(long, value_name = "FILE")]
    pub(crate) calibration: Option<PathBuf>,
    /// The precision the accepted answers aim at, in (0, 1] (default: the calibration's own,
    /// 0.95 unless `airloc calibrate --precision` said otherwise).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::PROBABILITY))]
    pub(crate) precision: Option<f64>,
}

impl Judging {
    /// The calibration given, else `held` (the database's), at the precision given.
    pub(crate) fn resolve(&self, held: Option<Calibration>) -> Result<Option<Calibration>> {
        let c = match &self.calibration {
            Some(p) => Some(Calibration::read(p)?),
            None => held,
        };
        match (c, self.precision) {
            (Some(c), Some(p)) => Ok(Some(c.with_precision(p)?)),
            (None, Some(_)) => Err(crate::Usage(
                "--precision needs a calibration: --calibration FILE (written by `airloc calibrate`), or a database built with one".into(),
            )
            .into()),
            (c, None) => Ok(c),
        }
    }
}

/// `airloc calibrate`: fit the confidence of every method on validation buildings.
#[derive(Args)]
pub(crate) struct CalibrateArgs {
    /// Dataset root (release layout) or cache folder.
    #[arg(long)]
    pub(crate) data: PathBuf,
    /// The validation buildings (never one a table reports: `test*` and the release's test
    /// split are refused).
    #[command(flatten)]
    pub(crate) buildings: crate::buildings::Select,
    /// Buildings whose rooms join the validation rooms' list as further rooms to answer with,
    /// comma-separated (their queries are not asked): the validation answers are sampled in lists
    /// of every size from one building's to all of them, so that the confidence carries to
    /// larger databases. Take them from the training buildings. With `--split train` and no
    /// distractors: the split's last building is calibrated on (the one `airloc train --split
    /// train` holds out for validation), the other ten are the distractors.
    #[arg(long, value_name = "NAMES", value_delimiter = ',')]
    pub(crate) distractors: Vec<String>,
    /// Database images per room to calibrate at, comma-separated (K is one of the model's
    /// inputs, so the confidence carries to the K between them).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,5,10")]
    pub(crate) k: Vec<usize>,
    /// Methods, comma-separated (default: those the given weights allow).
    #[arg(long = "method", value_enum, value_delimiter = ',')]
    pub(crate) methods: Vec<Method>,
    #[command(flatten)]
    pub(crate) weights: Weights,
    /// T_diff of the `airloc` answers calibrated.
    #[arg(long, default_value_t = Ensemble::default().t_diff, allow_hyphen_values = true, value_parser = crate::values::number::<f32>(crate::values::NON_NEGATIVE))]
    pub(crate) t_diff: f32,
    /// w of the `airloc` answers calibrated.
    #[arg(long, default_value_t = Ensemble::default().w, allow_hyphen_values = true, value_parser = crate::values::number::<f32>(crate::values::NON_NEGATIVE))]
    pub(crate) w: f32,
    /// The precision the `room` verdicts aim at; `--precision` of locate, eval and serve
    /// changes it without fitting again.
    #[arg(long, default_value_t = DEFAULT_PRECISION, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::PROBABILITY))]
    pub(crate) precision: f64,
    /// The share of queries expected from rooms the database does not hold, in [0, 1): the
    /// validation answers against a database without their room are weighted to it.
    #[arg(long, default_value_t = DEFAULT_UNKNOWN_SHARE, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::CHANCE))]
    pub(crate) unknown_share: f64,
    /// The calibration file to write (.json).
    #[arg(long, value_parser = crate::values::output(&["json"], false))]
    pub(crate) out: PathBuf,
    #[command(flatten)]
    pub(crate) json: JsonArg,
}

#[derive(Subcommand)]
pub(crate) enum DbCommand {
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
        /// A calibration (`airloc calibrate`) to keep in the file: `locate` and `serve` then
        /// judge its answers without being given one.
        #[arg(long, value_name = "FILE")]
        calibration: Option<PathBuf>,
        /// Output file (.safetensors).
        #[arg(long, value_parser = crate::values::output(&["safetensors"], false))]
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
#[command(group(clap::ArgGroup::new("query").required(true).args(["points", "image"])))]
pub(crate) struct LocateArgs {
    /// A database written by `airloc db build`.
    #[arg(long)]
    pub(crate) db: PathBuf,
    /// The query's keypoints file (`points/<id>.pkl`); twice for a pair.
    #[arg(long, conflicts_with = "image")]
    pub(crate) points: Vec<PathBuf>,
    /// The instance mask, one per --points or --image, in their order: the release's
    /// `<id>_instance-seg.png`, or any single-channel PNG of the photo's size.
    #[arg(long, required = true)]
    pub(crate) mask: Vec<PathBuf>,
    /// A photo instead (PNG or JPEG): keypoints computed here with SuperPoint; twice for a pair.
    #[arg(long, requires = "superpoint")]
    pub(crate) image: Vec<PathBuf>,
    /// SuperPoint weights for --image (the release's `points_model.pth`).
    #[arg(long)]
    pub(crate) superpoint: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) superpoint_settings: crate::extract::SuperPointArgs,
    #[command(flatten)]
    pub(crate) weights: Weights,
    /// How rooms are scored.
    #[arg(long, value_enum, default_value_t = Method::Airloc)]
    pub(crate) method: Method,
    /// Only rooms of this building (default: every room of the database, all its buildings).
    #[arg(long = "building", value_name = "NAME")]
    pub(crate) scene: Option<String>,
    /// T_diff: geometry is consulted where the appearance gap between the best two rooms is
    /// below it (`airloc` only; the paper's Table V).
    #[arg(long, default_value_t = Ensemble::default().t_diff, allow_hyphen_values = true, value_parser = crate::values::number::<f32>(crate::values::NON_NEGATIVE))]
    pub(crate) t_diff: f32,
    /// w: the geometry score's weight where it is consulted (`airloc` only; Table VI).
    #[arg(long, default_value_t = Ensemble::default().w, allow_hyphen_values = true, value_parser = crate::values::number::<f32>(crate::values::NON_NEGATIVE))]
    pub(crate) w: f32,
    /// Rooms to print.
    #[arg(long, default_value_t = 5, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub(crate) top: usize,
    #[command(flatten)]
    pub(crate) judging: Judging,
    /// Also list, per query object, the object of the answered room it matched (instance id,
    /// cosine); in the JSON as `matches`.
    #[arg(long)]
    pub(crate) matches: bool,
    /// Draw why (.png): the query's mask, each object in the colour of the room object it
    /// matched, beside the answered room's database image with a line between matched objects.
    #[arg(long, value_name = "FILE.png", value_parser = crate::values::output(&["png"], false))]
    pub(crate) explain: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) json: JsonArg,
}

#[derive(Args)]
pub(crate) struct EvalArgs {
    /// Dataset root (release layout) or cache folder.
    #[arg(long)]
    pub(crate) data: PathBuf,
    #[command(flatten)]
    pub(crate) buildings: crate::buildings::Select,
    /// Database images per room (the paper's K), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub(crate) k: Vec<usize>,
    /// Methods, comma-separated (default: those the given weights allow).
    #[arg(long = "method", value_enum, value_delimiter = ',')]
    pub(crate) methods: Vec<Method>,
    #[command(flatten)]
    pub(crate) weights: Weights,
    /// Which rooms each query is scored against: `all` (the release's protocol: the rooms of
    /// every evaluated building in one list) or `building` (only its own building's rooms).
    #[arg(long, value_enum, default_value_t = Scope::All)]
    pub(crate) scope: Scope,
    /// Images per query: 1, or 2 for pairs.
    #[arg(long, default_value_t = 1)]
    pub(crate) query_images: usize,
    /// T_diff values, comma-separated (several: the sweep of Table V).
    #[arg(long, value_delimiter = ',', default_values_t = [Ensemble::default().t_diff], allow_hyphen_values = true, value_parser = crate::values::number::<f32>(crate::values::NON_NEGATIVE))]
    pub(crate) t_diff: Vec<f32>,
    /// w values, comma-separated (several: the sweep of Table VI).
    #[arg(long, value_delimiter = ',', default_values_t = [Ensemble::default().w], allow_hyphen_values = true, value_parser = crate::values::number::<f32>(crate::values::NON_NEGATIVE))]
    pub(crate) w: Vec<f32>,
    /// The ensemble `airloc train` chose on validation (`ensemble.toml` beside its checkpoint):
    /// reported beside the main T_diff and w, which it does not replace.
    #[arg(long)]
    pub(crate) ensemble: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) json: JsonArg,
    /// Write the PR curves (Fig. 6) as PNG here, an SVG beside it, and beside them (`<name>_*.png`)
    /// accuracy against K, the T_diff and w sweeps when several are given, and each
    /// building's confusion matrix.
    #[arg(long, value_parser = crate::values::output(&["png"], false))]
    pub(crate) plot: Option<PathBuf>,
    /// Write every query's answer here as JSON, for error analysis: per method and K (airloc at
    /// the main T_diff and w), the query's images, its room, whether it was right, whether
    /// geometry was consulted, and every room ranked with its score.
    #[arg(long, value_name = "FILE", value_parser = crate::values::output(&["json"], true))]
    pub(crate) predictions: Option<PathBuf>,
    /// Worker threads over the buildings (default: the cores on CPU devices, one on wgpu). The
    /// results do not depend on it.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub(crate) threads: Option<u64>,
    /// Judge every answer: verdicts, confidence and their figures (precision of the accepted
    /// answers, right answers accepted, unknown rooms refused, calibration error).
    #[command(flatten)]
    pub(crate) judging: Judging,
    /// Leave rooms out of the databases, so that their queries are right only when answered
    /// `unknown`: a share of each building's rooms in [0, 1) drawn by --seed (e.g. 0.25), or
    /// rooms named building/room, comma-separated.
    #[arg(long, value_name = "SHARE|ROOMS")]
    pub(crate) unknown_rooms: Option<String>,
    /// The seed of the rooms --unknown-rooms draws.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
}

/// `--unknown-rooms`: a share, or rooms by name.
pub(crate) fn unknown_rooms(given: Option<&str>, seed: u64) -> Result<UnknownRooms> {
    let Some(text) = given else {
        return Ok(UnknownRooms::None);
    };
    if let Ok(share) = text.trim().parse::<f64>() {
        airloc_infer::confidence::check_share("--unknown-rooms", share, false)
            .map_err(|e| crate::Usage(e.to_string()))?;
        return Ok(UnknownRooms::Share { share, seed });
    }
    let rooms: Vec<String> = text
        .split(',')
        .map(|r| r.trim().to_string())
        .filter(|r| !r.is_empty())
        .collect();
    if rooms.is_empty() {
        return Err(crate::Usage(
            "--unknown-rooms: give a share in [0, 1) or rooms as building/room".into(),
        )
        .into());
    }
    Ok(UnknownRooms::Rooms(rooms))
}

/// A bar of `len` steps labelled `what`.
pub(crate) fn bar(len: usize, what: &str) -> ProgressBar {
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
pub(crate) fn load_scenes(data: &Path, names: &[String]) -> Result<Vec<SceneData>> {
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

pub(crate) fn run_db(cmd: DbCommand, device: &Device) -> Result<()> {
    match cmd {
        DbCommand::Build {
            data,
            buildings,
            k,
            weights,
            calibration,
            out,
        } => {
            let calibration = calibration.as_deref().map(Calibration::read).transpose()?;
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
            let mut db = db;
            db.calibration = calibration;
            db.save(&out)?;
            for s in &db.scenes {
                for (room, n) in &s.skipped {
                    tracing::warn!("left out {room}: {n} objects (5 or more needed)");
                }
            }
            crate::log::status!(
                "built {} rooms of {} buildings (K = {k}) in {:.2} s: {}",
                db.room_count(),
                db.scenes.len(),
                start.elapsed().as_secs_f64(),
                out.display()
            );
        }
        DbCommand::Info { file, json } => {
            let db = RoomDatabase::load(&file, device)?;
            say!(json, "K = {}", db.k);
            let weights: Vec<String> = (db.fingerprints.modules().into_iter())
                .map(|(what, hash, file)| {
                    format!(
                        "{} {}",
                        what.to_lowercase(),
                        Fingerprints::named(hash, file)
                    )
                })
                .collect();
            say!(json, "weights: {}", weights.join(", "));
            say!(
                json,
                "{:<20} {:<20} {:>8} {:>7}",
                "building",
                "room",
                "objects",
                "images"
            );
            let mut buildings = Vec::new();
            for b in &db.scenes {
                let r = &b.rooms;
                let mut rooms = Vec::new();
                for (i, key) in r.keys.iter().enumerate() {
                    let (name, objects) = (b.room_name(key), r.offsets[i + 1] - r.offsets[i]);
                    say!(
                        json,
                        "{:<20} {name:<20} {objects:>8} {:>7}",
                        b.scene,
                        r.images[i].len()
                    );
                    rooms.push(serde_json::json!({
                        "room": name, "key": key, "objects": objects, "images": r.images[i].len()
                    }));
                }
                let left_out: Vec<_> = (b.skipped.iter())
                    .map(|(key, objects)| {
                        let name = b.room_name(key);
                        say!(
                            json,
                            "{:<20} {name:<20} {objects:>8}  left out: 4 objects or fewer",
                            b.scene
                        );
                        serde_json::json!({"room": name, "key": key, "objects": objects,
                            "why": "4 objects or fewer"})
                    })
                    .collect();
                buildings.push(serde_json::json!({
                    "building": b.scene, "rooms": rooms, "left_out": left_out
                }));
            }
            say!(
                json,
                "{} rooms of {} buildings, {} left out",
                db.room_count(),
                db.scenes.len(),
                db.scenes.iter().map(|b| b.skipped.len()).sum::<usize>()
            );
            match &db.calibration {
                Some(c) => say!(
                    json,
                    "calibration: fitted on {} for {} at precision {}",
                    c.buildings.join(", "),
                    c.methods
                        .iter()
                        .map(|m| m.method.as_str())
                        .collect::<Vec<_>>()
                        .join(", "),
                    c.precision
                ),
                None => say!(
                    json,
                    "calibration: none (answers carry no confidence; `airloc calibrate`, then `db build --calibration`)"
                ),
            }
            json.write(&serde_json::json!({
                "k": db.k, "weights": db.fingerprints, "buildings": buildings,
                "calibration": db.calibration.as_ref().map(|c| serde_json::json!({
                    "buildings": c.buildings, "distractors": c.distractors, "precision": c.precision,
                    "methods": c.methods.iter().map(|m| &m.method).collect::<Vec<_>>(),
                })),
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

pub(crate) fn run_locate(a: LocateArgs, device: &Device) -> Result<()> {
    let (given, what) = if a.image.is_empty() {
        (a.points.len(), "--points")
    } else {
        (a.image.len(), "--image")
    };
    check_pairs(what, given, a.mask.len())?;
    let method = a.method;
    let enc = a.weights.load(device)?;
    let mut db = RoomDatabase::load(&a.db, enc.device())?;
    db.check_encoders(&enc, &a.db)?;
    db.calibration = a.judging.resolve(db.calibration.take())?;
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
    let query = Query {
        images,
        method,
        ensemble: ens,
        scene: a.scene.clone(),
        matches: a.matches || a.explain.is_some(),
    };
    let answer = locate_batch(&db, &enc, std::slice::from_ref(&query))
        .pop()
        .unwrap_or_else(|| Err(airloc_infer::InferError::Input("no answer".into())))?;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    if let Some(path) = &a.explain {
        let mask = airloc_data::reloc::read_mask(&a.mask[0])?;
        airloc_infer::explain::explain(&answer, &query.images[0], &mask, &db, path)?;
    }
    a.json.write(&answer)?;
    if a.json.on_stdout() {
        return Ok(());
    }
    print_verdict(&answer, db.calibration.as_ref());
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
    print_ranking(&answer, a.top);
    if let Some(path) = &a.explain {
        crate::log::status!("wrote {}", path.display());
    }
    if let Some(matches) = &answer.matches {
        println!(
            "\nquery object -> object of {} (cosine):",
            answer.ranked.first().map_or("", |r| r.name.as_str())
        );
        for m in matches {
            println!(
                "  {:<12} -> {:<12} {:.4}",
                m.object,
                if m.room_object.is_empty() {
                    "?"
                } else {
                    &m.room_object
                },
                m.cosine
            );
        }
    }
    Ok(())
}

/// The answer a person acts on: the verdict, how sure, the room.
fn print_verdict(answer: &airloc_infer::Located, calibration: Option<&Calibration>) {
    let top = answer.ranked.first();
    let room = top.map_or("-".to_string(), |r| {
        format!("{} of building {}", r.name, r.scene)
    });
    match (answer.confidence, calibration) {
        (Some(c), Some(cal)) => {
            let verdict = match answer.verdict {
                Verdict::Room => format!("room {room}"),
                Verdict::Unknown => format!(
                    "unknown: not a room this database holds, or too unsure to say (best guess {room})"
                ),
            };
            println!(
                "{verdict}\nconfidence {:.1} % that the room is right (calibrated on {}; `unknown` below the threshold of {:.0} % precision)",
                100.0 * c,
                cal.buildings.join(", "),
                100.0 * cal.precision
            );
        }
        _ => println!(
            "room {room}\nconfidence: not calibrated for {} (run `airloc calibrate` on validation buildings, then pass --calibration); the scores below rank rooms and are not probabilities",
            answer.method
        ),
    }
}

/// The ranking, with what its columns mean.
fn print_ranking(answer: &airloc_infer::Located, top: usize) {
    let width = |f: fn(&airloc_infer::locate::RankedRoom) -> usize| {
        answer.ranked.iter().take(top).map(f).max().unwrap_or(0)
    };
    let (wb, wr) = (
        width(|r| r.scene.len()).max(8),
        width(|r| r.name.len()).max(4),
    );
    println!(
        "{:>4}  {:<wb$}  {:<wr$} {:>8} {:>9}",
        "rank", "building", "room", "score", "raw"
    );
    for (i, r) in answer.ranked.iter().take(top).enumerate() {
        println!(
            "{:>4}  {:<wb$}  {:<wr$} {:>8.4} {:>9.4}",
            i + 1,
            r.scene,
            r.name,
            r.score,
            r.raw
        );
    }
    println!(
        "score: the room's share of the query's scores over the rooms ranked (geometry blended in where it decided); raw: the method's own score (for airloc and appearance, the sum over query objects of the best cosine in the room)"
    );
}

/// The methods asked for, or those the weights allow.
fn methods_of(asked: &[Method], enc: &Encoders) -> Vec<Method> {
    if asked.is_empty() {
        Method::available(enc)
    } else {
        asked.to_vec()
    }
}

pub(crate) fn run_eval(mut a: EvalArgs, device: &Device) -> Result<()> {
    // Each output path is checked by its value parser; standard output goes to one at most.
    let predictions_on_stdout = a
        .predictions
        .as_deref()
        .is_some_and(|p| p.as_os_str() == "-");
    if predictions_on_stdout && a.json.on_stdout() {
        return Err(crate::Usage(
            "--json - and --predictions - both ask for standard output; name a file for one".into(),
        )
        .into());
    }
    a.json.other_on_stdout = predictions_on_stdout;
    let calibration = a.judging.resolve(None)?;
    let unknown = unknown_rooms(a.unknown_rooms.as_deref(), a.seed)?;
    let enc = a.weights.load(device)?;
    let opts = EvalOptions {
        calibration,
        unknown_rooms: unknown,
        scope: a.scope,
        ks: a.k.clone(),
        methods: methods_of(&a.methods, &enc),
        query_images: a.query_images,
        ensembles: Ensemble::grid(&a.t_diff, &a.w),
        threads: a.threads.map(|t| t as usize),
        // The plots' confusion matrices are drawn from the predictions.
        predictions: a.predictions.is_some() || a.plot.is_some(),
        ..EvalOptions::default()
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
    if let (Some(c), Some(path)) = (&opts.calibration, &a.judging.calibration) {
        c.check_buildings(&names, &path.display().to_string())?;
    }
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
        crate::log::status!(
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
        // Serialised as the structs are (a `serde_json::Value` would widen every f32).
        #[derive(serde::Serialize)]
        struct Predictions<'a> {
            scope: &'a Scope,
            scenes: &'a [String],
            predictions: &'a [airloc_infer::eval::Prediction],
        }
        let predictions = Predictions {
            scope: &report.scope,
            scenes: &report.scenes,
            predictions: &report.predictions,
        };
        if path.as_os_str() == "-" {
            println!("{}", crate::json::document(&predictions)?);
        } else {
            crate::json::write_document(path, &predictions)?;
            crate::log::status!(
                "wrote {} ({} predictions)",
                path.display(),
                report.predictions.len()
            );
        }
    }
    if let Some(path) = &a.plot {
        for p in airloc_infer::plot::all(&report, path)? {
            crate::log::status!(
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

/// The verdicts' figures per method and K, when a calibration judged the answers.
pub(crate) fn print_verdicts(r: &Report, opts: &EvalOptions) {
    let Some(on) = &r.calibrated_on else { return };
    let methods: Vec<Method> = opts
        .methods
        .iter()
        .copied()
        .filter(|&m| {
            opts.ks
                .iter()
                .any(|&k| main_row(r, m, k, opts).is_some_and(|x| x.verdicts.is_some()))
        })
        .collect();
    if methods.is_empty() {
        println!("\nverdicts: the calibration covers none of the methods evaluated");
        return;
    }
    let labels: Vec<String> = methods.iter().map(|m| m.name().to_string()).collect();
    let grid = |title: &str, cell: &dyn Fn(&airloc_infer::Verdicts) -> String| {
        let cells: Vec<Vec<String>> = methods
            .iter()
            .map(|&m| main_cells(r, opts, m, &|x| x.verdicts.as_ref().map(cell)))
            .collect();
        print_grid(title, "method", &labels, opts, &cells);
    };
    let pct = |x: f64| format!("{:.1}", 100.0 * x);
    println!(
        "\nVerdicts: `room` at or above the confidence of {} % precision on {} (calibrated there), else `unknown`; {} rooms left out of the databases ({})",
        pct(on.target_precision),
        on.buildings.join(", "),
        r.unknown_rooms.len(),
        if r.unknown_rooms.is_empty() {
            "--unknown-rooms to measure refusals".to_string()
        } else {
            "their queries are right only when refused".to_string()
        }
    );
    grid(
        "accepted answers: precision (%) [95 % interval], accepted / queries",
        &|v| {
            let [lo, hi] = v.precision_interval;
            format!(
                "{} [{}, {}] {}/{}",
                pct(v.precision),
                pct(lo),
                pct(hi),
                v.accepted,
                v.queries
            )
        },
    );
    grid(
        "right answers accepted (%) / unknown-room queries refused (%)",
        &|v| {
            let refused = if v.unknown_queries == 0 {
                "-".to_string()
            } else {
                pct(v.unknown_refused)
            };
            format!("{} / {}", pct(v.right_accepted), refused)
        },
    );
    grid("verdicts right (%) / expected calibration error", &|v| {
        format!("{} / {:.3}", pct(v.verdict_accuracy), v.ece)
    });
}

/// The paper's tables: accuracy (Table I), PR-AUC (Table II), best F1; sweeps (Tables V, VI).
pub(crate) fn print_report(r: &Report, opts: &EvalOptions) {
    println!(
        "buildings {}; scope {}: {}; {} image(s) per query; airloc at T_diff {} and w {}",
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
    print_verdicts(r, opts);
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

/// `airloc calibrate`: every method's confidence fitted on validation buildings, written as one
/// file that `locate`, `eval`, `serve` and `db build --calibration` read.
pub(crate) fn run_calibrate(a: CalibrateArgs, device: &Device) -> Result<()> {
    let (buildings, distractors) = crate::buildings::calibration(&a.buildings, &a.distractors)?;
    let enc = a.weights.load(device)?;
    let dataset = Dataset::open(&a.data)?;
    let names: Vec<String> = dataset
        .scenes_or_all(&buildings)
        .into_iter()
        .chain(distractors.iter().cloned())
        .collect();
    let scenes = airloc_infer::eval::FromDataset {
        dataset: &dataset,
        names: &names,
    };
    let opts = EvalOptions {
        ks: a.k.clone(),
        methods: methods_of(&a.methods, &enc),
        ensembles: vec![Ensemble::with(Some(a.t_diff), Some(a.w)).map_err(anyhow::Error::msg)?],
        distractors,
        ..EvalOptions::default()
    };
    let pb = crate::log::bar(0);
    pb.set_message("calibrate");
    let c = airloc_infer::eval::calibrate(
        &enc,
        &scenes,
        &opts,
        a.unknown_share,
        a.precision,
        &|done, total| {
            pb.set_length(total as u64);
            pb.set_position(done as u64)
        },
    )?;
    pb.finish_and_clear();
    c.save(&a.out)?;
    say!(
        a.json,
        "calibrated on {}{} (K = {}), unknown-room share {}, target precision {}:",
        c.buildings.join(", "),
        match c.distractors.is_empty() {
            true => String::new(),
            false => format!(" beside the rooms of {}", c.distractors.join(", ")),
        },
        a.k.iter()
            .map(|k| k.to_string())
            .collect::<Vec<_>>()
            .join(", "),
        c.unknown_share,
        c.precision
    );
    say!(
        a.json,
        "{:<14} {:>7} {:>7} {:>8} {:>10} {:>9} {:>7}",
        "method",
        "right",
        "wrong",
        "unknown",
        "threshold",
        "accepted",
        "ECE"
    );
    for m in &c.methods {
        say!(
            a.json,
            "{:<14} {:>7} {:>7} {:>8} {:>10.3} {:>8.1}% {:>7.3}",
            m.method,
            m.right,
            m.wrong,
            m.unknown,
            m.threshold,
            100.0 * m.accepted_share(),
            m.ece
        );
    }
    say!(
        a.json,
        "thresholds by K (a database of a K fitted is judged at its own):"
    );
    for m in &c.methods {
        let by: Vec<String> = m
            .by_k
            .iter()
            .map(|b| format!("K={} {:.3}", b.k, b.threshold))
            .collect();
        say!(a.json, "  {:<12} {}", m.method, by.join(", "));
    }
    crate::log::status!("wrote {}", a.out.display());
    a.json.write(&c)?;
    Ok(())
}
