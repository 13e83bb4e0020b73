//! `airloc dataset`: generate the synthetic world, import Reloc110 into the native cache, stats.

use std::path::PathBuf;
use std::time::Instant;

use airloc_data::scene::{SceneData, cache_path};
use airloc_data::synth::{self, WorldConfig};
use airloc_data::{Dataset, reloc};
use anyhow::{Context, Result};
use clap::{Subcommand, ValueEnum};

use crate::json::{JsonArg, say};
use crate::reloc::bar;

/// The synthetic world's two built-in sizes (`dataset generate`, `quickstart`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(crate) enum WorldSize {
    Default,
    Tiny,
}

impl WorldSize {
    pub(crate) fn config(self, seed: u64) -> WorldConfig {
        match self {
            WorldSize::Default => WorldConfig {
                seed,
                ..WorldConfig::default()
            },
            WorldSize::Tiny => WorldConfig::tiny(seed),
        }
    }
}

#[derive(Subcommand)]
pub(crate) enum DatasetCommand {
    /// Generate the deterministic synthetic world (release layout + native cache).
    Generate {
        /// Output folder.
        #[arg(long, default_value = "datasets/synthetic", value_parser = crate::values::output_folder)]
        out: PathBuf,
        /// The world's seed: one seed, one world, byte for byte (7 is the quickstart's).
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// `default`: 4 train + 4 test + 1 validation buildings of 7 rooms, 40 queries per held-out room; `tiny`: 1 + 1 + 1 of 3 rooms.
        #[arg(long, value_enum, default_value_t = WorldSize::Default)]
        size: WorldSize,
        /// A JSON world configuration (overrides --size; --seed still applies).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Convert buildings of the release's layout into the native cache.
    Import {
        /// The dataset root (holding database_raw/ and data/).
        #[arg(long)]
        data: PathBuf,
        #[command(flatten)]
        buildings: crate::buildings::Select,
        /// Where the cache files go (default: DATA/cache).
        #[arg(long, value_parser = crate::values::output_folder)]
        out: Option<PathBuf>,
    },
    /// Buildings, rooms, images, objects per image and keypoints per object.
    Stats {
        /// A dataset root (release layout) or a cache folder.
        #[arg(long)]
        data: PathBuf,
        #[command(flatten)]
        buildings: crate::buildings::Select,
        #[command(flatten)]
        json: JsonArg,
    },
}

pub(crate) fn run(cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Generate {
            out,
            seed,
            size,
            config,
        } => generate(&out, seed, size, config.as_deref()),
        DatasetCommand::Import {
            data,
            buildings,
            out,
        } => import(&data, &buildings, out),
        DatasetCommand::Stats {
            data,
            buildings,
            json,
        } => stats(&data, &buildings, &json),
    }
}

/// `dataset generate`: the world of `config` (a JSON file) or of `size`, at `seed`, in `out`.
fn generate(
    out: &std::path::Path,
    seed: u64,
    size: WorldSize,
    config: Option<&std::path::Path>,
) -> Result<()> {
    let mut cfg = match &config {
        Some(p) => serde_json::from_slice(
            &std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("{}: not a world configuration", p.display()))?,
        None => size.config(seed),
    };
    cfg.seed = seed;
    let rooms = cfg.buildings() * cfg.rooms_per_building;
    let pb = bar(rooms, "rooms");
    let start = Instant::now();
    let world = synth::generate(out, &cfg, &|n, _| pb.set_position(n as u64))?;
    pb.finish();
    crate::log::status!(
        "generated {} train, {} test and {} validation buildings in {:.1} s under {}",
        world.train_scenes.len(),
        world.test_scenes.len(),
        world.val_scenes.len(),
        start.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}

/// `dataset import`: `buildings` of the release's layout at `data` (all when none are named)
/// into the native cache in `out` (`data/cache` by default).
fn import(
    data: &std::path::Path,
    buildings: &crate::buildings::Select,
    out: Option<PathBuf>,
) -> Result<()> {
    let scenes = buildings.names();
    let scenes = if scenes.is_empty() {
        reloc::scenes(&data)?.into_iter().map(|(_, s)| s).collect()
    } else {
        scenes
    };
    let out = out.unwrap_or_else(|| data.join("cache"));
    let pb = bar(scenes.len(), "buildings");
    for scene in &scenes {
        pb.set_message(scene.clone());
        SceneData::import_release(data, scene, &cache_path(&out, scene))?;
        pb.inc(1);
    }
    pb.finish();
    crate::log::status!("imported {} buildings into {}", scenes.len(), out.display());
    Ok(())
}

/// One building's row of `dataset stats`, printed, and its layout and keypoint signals.
fn building_stats(
    dataset: &Dataset,
    scene: &str,
    json: &JsonArg,
) -> Result<(
    serde_json::Value,
    airloc_data::layout::LayoutSignal,
    airloc_data::keypoints::KeypointSignal,
)> {
    let start = Instant::now();
    let s = dataset.load(scene)?;
    let images: Vec<&reloc::ImageObjects> = s
        .rooms
        .iter()
        .flat_map(|r| r.images.iter().map(|(_, i)| i))
        .chain(s.queries.iter().map(|q| &q.image))
        .collect();
    let objects: usize = images.iter().map(|i| i.objects.len()).sum();
    let keypoints: usize = images
        .iter()
        .flat_map(|i| i.objects.iter())
        .map(|o| o.points.len())
        .sum();
    let rooms = s.rooms.len();
    let database_images: usize = s.rooms.iter().map(|r| r.images.len()).sum();
    let per_image = objects as f64 / images.len().max(1) as f64;
    let per_object = keypoints as f64 / objects.max(1) as f64;
    say!(
        json,
        "{:<16} {:>6} {:>8} {:>8} {:>14.2} {:>18.2}   (loaded in {:.0} ms)",
        scene,
        rooms,
        database_images,
        s.queries.len(),
        per_image,
        per_object,
        start.elapsed().as_secs_f64() * 1e3
    );
    let layout = airloc_data::layout::LayoutSignal::of(&s);
    let keypoints = airloc_data::keypoints::KeypointSignal::of(&s);
    let row = serde_json::json!({
        "building": scene,
        "rooms": rooms,
        "database_images": database_images,
        "queries": s.queries.len(),
        "objects_per_image": per_image,
        "keypoints_per_object": per_object,
        "layout": layout,
        "keypoints": keypoints,
    });
    Ok((row, layout, keypoints))
}

/// `dataset stats`: per building, its rooms, images, objects and keypoints, and the layout
/// and keypoint signals there are without learning.
fn stats(
    data: &std::path::Path,
    buildings: &crate::buildings::Select,
    json: &JsonArg,
) -> Result<()> {
    let scenes = buildings.names();
    let dataset = Dataset::open(data)?;
    let scenes = dataset.scenes_or_all(&scenes);
    say!(
        json,
        "{:<16} {:>6} {:>8} {:>8} {:>14} {:>18}",
        "building",
        "rooms",
        "db imgs",
        "queries",
        "objects/image",
        "keypoints/object"
    );
    let mut rows = Vec::new();
    let mut layouts = Vec::new();
    let mut keypoint_signals = Vec::new();
    for scene in scenes {
        let (row, layout, keypoints) = building_stats(&dataset, &scene, json)?;
        rows.push(row);
        layouts.push((scene, layout));
        keypoint_signals.push(keypoints);
    }
    let pooled = airloc_data::layout::LayoutSignal::pooled(
        &layouts.iter().map(|(_, l)| l.clone()).collect::<Vec<_>>(),
    );
    say!(
        json,
        "\nLayout signal without learning: own room against the building's others by the objects' 12 features and by their pairwise differences (AUC; 0.5 is none) [95 % interval over queries]; an instance's features across two views (Pearson r)"
    );
    say!(
        json,
        "{:<16} {:>8} {:>22} {:>22} {:>12} {:>10}",
        "building",
        "queries",
        "objects AUC",
        "pairs AUC",
        "r(column)",
        "mean r"
    );
    let auc = |m: f64, [lo, hi]: [f64; 2]| format!("{m:.3} [{lo:.3}, {hi:.3}]");
    for (scene, l) in layouts
        .iter()
        .map(|(s, l)| (s.as_str(), l))
        .chain([("all", &pooled)])
    {
        say!(
            json,
            "{:<16} {:>8} {:>22} {:>22} {:>12.3} {:>10.3}",
            scene,
            l.queries,
            auc(l.objects_auc, l.objects_interval),
            auc(l.pairs_auc, l.pairs_interval),
            l.horizontal_correlation(),
            l.mean_view_correlation()
        );
    }
    let kp = airloc_data::keypoints::KeypointSignal::pooled(&keypoint_signals);
    say!(
        json,
        "\nKeypoints without learning ({} instances, {} keypoints; the first {} queries of each room against its first database image): the keypoint at the nearest place on the object in the other view against the object's other keypoints, by descriptor (AUC; 0.5 is none) {:.3} [{:.3}, {:.3}]; cosine similarity to that keypoint {:.3}, to the object's keypoints on average {:.3}",
        kp.instances,
        kp.keypoints,
        airloc_data::keypoints::QUERIES_PER_ROOM,
        kp.position_auc,
        kp.position_interval[0],
        kp.position_interval[1],
        kp.partner_similarity,
        kp.object_similarity
    );
    json.write(&serde_json::json!({ "scenes": rows, "layout": pooled, "keypoints": kp }))?;
    Ok(())
}
