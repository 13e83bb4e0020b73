//! `airloc extract`: SuperPoint keypoints of a folder of photos, in the release's layout.

use std::path::{Path, PathBuf};
use std::time::Instant;

use airloc_data::photo::{photos_in, write_points_file};
use airloc_infer::extract::Extractor;
use airloc_model::Device;
use airloc_model::superpoint::{DescriptorPath, ExtractOptions};
use anyhow::{Context, Result};
use clap::Args;
use indicatif::ProgressStyle;

/// SuperPoint settings shared by `extract` and `locate --image`.
#[derive(Args, Clone)]
pub(crate) struct SuperPointArgs {
    /// Keypoint probability threshold.
    #[arg(long, default_value_t = 0.15, allow_hyphen_values = true, value_parser = crate::values::number::<f64>(crate::values::UNIT))]
    pub(crate) threshold: f64,
    /// The shorter side is resized to this...
    #[arg(long, default_value_t = 480)]
    pub(crate) min_size: usize,
    /// ...unless the longer side would pass this.
    #[arg(long, default_value_t = 640)]
    pub(crate) max_size: usize,
    /// Non-maximum suppression radius (pixels of the resized image).
    #[arg(long, default_value_t = 4)]
    pub(crate) nms_radius: usize,
    /// Border removed (pixels of the resized image).
    #[arg(long, default_value_t = 4)]
    pub(crate) border: usize,
    /// Upsample the whole descriptor map (the release's way; slower, same result).
    #[arg(long)]
    pub(crate) dense: bool,
}

impl SuperPointArgs {
    pub(crate) fn extractor(
        &self,
        weights: &std::path::Path,
        device: &Device,
    ) -> Result<Extractor> {
        let options = ExtractOptions::new()
            .with_threshold(self.threshold)
            .with_min_size(self.min_size)
            .with_max_size(self.max_size)
            .with_nms_radius(self.nms_radius)
            .with_border(self.border);
        let mut x = Extractor::load(weights, options, device.clone())
            .with_context(|| format!("loading SuperPoint weights {}", weights.display()))?;
        if self.dense {
            x.path = DescriptorPath::Dense;
        }
        Ok(x)
    }
}

#[derive(Args)]
pub(crate) struct ExtractArgs {
    /// A photo (PNG or JPEG), or a folder of them: the release's `raw_data` (`<id>_rgb.png`), or
    /// any PNG / JPEG files.
    #[arg(long)]
    pub(crate) image: PathBuf,
    /// SuperPoint weights (the release's `points_model.pth`).
    #[arg(long)]
    pub(crate) superpoint: PathBuf,
    /// Where `<id>.pkl` files go (default: `points/` beside the photos' folder).
    #[arg(long, value_parser = crate::values::output_folder)]
    pub(crate) out: Option<PathBuf>,
    /// Recompute files that already exist (default: keep them).
    #[arg(long)]
    pub(crate) overwrite: bool,
    #[command(flatten)]
    pub(crate) settings: SuperPointArgs,
}

pub(crate) fn run(a: ExtractArgs, device: &Device) -> Result<()> {
    let (photos, folder) = if a.image.is_file() {
        let stem = a
            .image
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let id = stem.strip_suffix("_rgb").unwrap_or(&stem).to_string();
        let folder = a.image.parent().map(Path::to_path_buf).unwrap_or_default();
        (vec![(id, a.image.clone())], folder)
    } else {
        (photos_in(&a.image)?, a.image.clone())
    };
    let folder = if folder.as_os_str().is_empty() {
        PathBuf::from(".")
    } else {
        folder
    };
    let out = match &a.out {
        Some(o) => o.clone(),
        None => folder
            .canonicalize()
            .with_context(|| format!("{}", folder.display()))?
            .parent()
            .map(|p| p.join("points"))
            .unwrap_or_else(|| PathBuf::from("points")),
    };
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let x = a.settings.extractor(&a.superpoint, device)?;
    let bar = crate::log::bar(photos.len() as u64).with_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} images, {per_sec}, ETA {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let start = Instant::now();
    let (mut done, mut kept, mut points) = (0usize, 0usize, 0usize);
    for (id, photo) in &photos {
        let target = out.join(format!("{id}.pkl"));
        if target.exists() && !a.overwrite {
            kept += 1;
            bar.inc(1);
            continue;
        }
        let k = x.keypoints(photo)?;
        write_points_file(&target, &k.points, &k.descs)?;
        points += k.points.len();
        done += 1;
        bar.set_message(format!("{} keypoints in {id}", k.points.len()));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let (fps, per) = if done > 0 {
        (done as f64 / secs.max(1e-9), secs / done as f64)
    } else {
        (0.0, 0.0)
    };
    crate::log::status!(
        "{done} images extracted ({points} keypoints, {fps:.2} frames/s, {per:.2} s per image, SuperPoint on the {} engine), {kept} already there: {}",
        x.model.engine().name(),
        out.display()
    );
    Ok(())
}
