//! Photos for the SuperPoint front end: grey decoding as the release does it, the mask that goes
//! with a photo, and writing keypoints in the release's `points/<id>.pkl` form.

use std::path::{Path, PathBuf};

use crate::atomic::write_atomic;
use crate::pickle_write::{Py, TensorOut, dumps};
use crate::reloc::{DESC_DIM, Mask};
use crate::{DataError, Result};

/// An 8-bit grey image, row-major.
#[derive(Debug, Clone)]
pub struct GreyImage {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height x width` values, row-major.
    pub pixels: Vec<u8>,
}

/// OpenCV's `RGB2GRAY` for 8-bit images: `0.299 R + 0.587 G + 0.114 B` in 14-bit fixed point,
/// rounded.
pub(crate) fn grey_of_rgb(r: u8, g: u8, b: u8) -> u8 {
    const SHIFT: u32 = 14;
    let v = 4899 * u32::from(r) + 9617 * u32::from(g) + 1868 * u32::from(b) + (1 << (SHIFT - 1));
    (v >> SHIFT) as u8
}

/// Decode a photo (PNG or JPEG; grey, RGB or with alpha, which is ignored) to grey.
pub fn read_grey(path: &Path) -> Result<GreyImage> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_grey(&bytes, path)
}

/// [`read_grey`] of a photo's bytes; errors name `name`.
pub fn decode_grey(bytes: &[u8], name: &Path) -> Result<GreyImage> {
    let path = name;
    let img = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?
        .decode()
        .map_err(|e| {
            DataError::invalid(path, format!("not a readable image (PNG or JPEG): {e}"))
        })?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let pixels = if img.color().has_color() {
        img.to_rgb8()
            .pixels()
            .map(|p| grey_of_rgb(p[0], p[1], p[2]))
            .collect()
    } else {
        img.to_luma8().into_raw()
    };
    Ok(GreyImage {
        height,
        width,
        pixels,
    })
}

/// The instance mask of a photo: single-channel and of the photo's size.
pub fn read_mask_for(path: &Path, height: usize, width: usize) -> Result<Mask> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_mask_for(&bytes, path, height, width)
}

/// [`read_mask_for`] of a mask's bytes; errors name `path`.
pub fn decode_mask_for(bytes: &[u8], path: &Path, height: usize, width: usize) -> Result<Mask> {
    let mask = crate::reloc::decode_mask(bytes, path)?;
    if (mask.height, mask.width) != (height, width) {
        return Err(DataError::invalid(
            path,
            format!(
                "mask is {} x {} (rows x cols) but its image is {height} x {width}",
                mask.height, mask.width
            ),
        ));
    }
    Ok(mask)
}

/// `points/<id>.pkl`: `{"points": int64 N x 2 (row, col), "point_descs": f32 N x 256}` as the
/// release pickles it (torch tensors), written through a temporary file.
pub fn write_points_file(path: &Path, points: &[[i64; 2]], descs: &[f32]) -> Result<()> {
    if descs.len() != points.len() * DESC_DIM {
        return Err(DataError::invalid(
            path,
            format!(
                "{} keypoints need {} descriptor values, found {}",
                points.len(),
                points.len() * DESC_DIM,
                descs.len()
            ),
        ));
    }
    let n = points.len();
    let flat: Vec<i64> = points.iter().flatten().copied().collect();
    let pkl = dumps(
        &Py::Dict(vec![
            (Py::Str("points".into()), TensorOut::i64(&flat, &[n, 2])),
            (
                Py::Str("point_descs".into()),
                TensorOut::f32(descs, &[n, DESC_DIM]),
            ),
        ]),
        4,
    );
    write_atomic(path, &pkl)
}

/// The photos of a folder, as `(id, path)` sorted by id: the release's `<id>_rgb.<ext>` files
/// when there are any (ids without the suffix), else every PNG or JPEG file (ids = file stems).
pub fn photos_in(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut all = Vec::new();
    for e in entries {
        let p = e.map_err(|e| DataError::io(dir, e))?.path();
        let ext = p
            .extension()
            .map(|x| x.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        if !p.is_file() || !matches!(ext.as_str(), "png" | "jpg" | "jpeg") {
            continue;
        }
        let stem = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        all.push((stem, p));
    }
    let rgb: Vec<(String, PathBuf)> = all
        .iter()
        .filter_map(|(s, p)| s.strip_suffix("_rgb").map(|id| (id.to_string(), p.clone())))
        .collect();
    let mut out = if rgb.is_empty() { all } else { rgb };
    // Numeric ids in numeric order (the release's 0, 1, ..., 10), others after, by name.
    out.sort_by(|a, b| match (a.0.parse::<u64>(), b.0.parse::<u64>()) {
        (Ok(x), Ok(y)) => x.cmp(&y),
        (Ok(_), Err(_)) => std::cmp::Ordering::Less,
        (Err(_), Ok(_)) => std::cmp::Ordering::Greater,
        _ => a.0.cmp(&b.0),
    });
    if out.is_empty() {
        return Err(DataError::invalid(
            dir,
            "no PNG or JPEG images in this folder",
        ));
    }
    Ok(out)
}
