//! The SuperPoint front end on photos: keypoints for the release's `points/<id>.pkl` layout and
//! the objects of a photo given its instance mask (the paper's live demo).

use std::path::Path;

use airloc_data::photo::{GreyImage, decode_grey, decode_mask_for, read_grey, read_mask_for};
use airloc_data::reloc::{ImageObjects, group_by_mask};
use airloc_model::Device;
use airloc_model::superpoint::{DescriptorPath, ExtractOptions, Keypoints, Network};

use crate::{InferError, Result};

/// SuperPoint with its settings, on one device (the host engine on CPU devices).
#[derive(Debug)]
pub struct Extractor {
    /// SuperPoint, on its engine.
    pub model: Network,
    pub(crate) options: ExtractOptions,
    /// How descriptors are sampled at the keypoints.
    pub path: DescriptorPath,
    pub(crate) device: Device,
}

impl Extractor {
    /// Load `points_model.pth` (or an export of it); a file of another network is refused
    /// naming the file and the key it lacks.
    pub fn load(weights: &Path, options: ExtractOptions, device: Device) -> Result<Extractor> {
        if options.min_size == 0 || options.max_size == 0 {
            return Err(InferError::Input(format!(
                "--min-size and --max-size must be positive, found {} and {}",
                options.min_size, options.max_size
            )));
        }
        Ok(Extractor {
            model: Network::load(weights, &device)?,
            options,
            path: DescriptorPath::Sparse,
            device,
        })
    }

    /// Keypoints of one photo, `(row, col)` in its own pixels, strongest first.
    pub fn keypoints(&self, photo: &Path) -> Result<Keypoints> {
        let grey = read_grey(photo)?;
        self.extract(photo, &grey)
    }

    /// SuperPoint on a grey photo already read; errors name the photo.
    fn extract(&self, photo: &Path, grey: &GreyImage) -> Result<Keypoints> {
        let x = self
            .model
            .extract(
                &grey.pixels,
                grey.height,
                grey.width,
                &self.options,
                self.path,
                &self.device,
            )
            .map_err(|e| InferError::Input(format!("{}: {e}", photo.display())))?;
        Ok(x.keypoints)
    }

    /// The objects of a photo: its keypoints grouped by the instance mask (single-channel, the
    /// photo's size).
    pub fn objects(&self, photo: &Path, mask: &Path) -> Result<ImageObjects> {
        let grey = read_grey(photo)?;
        let mask_img = read_mask_for(mask, grey.height, grey.width)?;
        self.group(photo, &grey, &mask_img, mask)
    }

    /// [`Extractor::objects`] of a photo's and a mask's bytes (an upload); errors name
    /// `photo_name` and `mask_name`.
    pub fn objects_of_bytes(
        &self,
        photo: &[u8],
        photo_name: &Path,
        mask: &[u8],
        mask_name: &Path,
    ) -> Result<ImageObjects> {
        let grey = decode_grey(photo, photo_name)?;
        let mask_img = decode_mask_for(mask, mask_name, grey.height, grey.width)?;
        self.group(photo_name, &grey, &mask_img, mask_name)
    }

    fn group(
        &self,
        photo: &Path,
        grey: &GreyImage,
        mask_img: &airloc_data::reloc::Mask,
        mask: &Path,
    ) -> Result<ImageObjects> {
        let keypoints = self.extract(photo, grey)?;
        let points: Vec<[f32; 2]> = keypoints
            .points
            .iter()
            .map(|p| [p[0] as f32, p[1] as f32])
            .collect();
        Ok(ImageObjects {
            name: photo.display().to_string(),
            objects: group_by_mask(mask_img, mask, &points, &keypoints.descs)?,
        })
    }
}
