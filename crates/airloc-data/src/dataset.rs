//! A dataset on disk, opened once: the release's layout (`database_raw/`, `data/`), a native
//! cache folder, or a root holding both (`<root>/cache`). Every command that takes `--data`
//! resolves its scenes here.

use std::path::{Path, PathBuf};

use crate::scene::{Descriptors, SceneData, cache_path};
use crate::{DataError, Result, reloc};

/// A dataset root and the scenes it holds.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    cache: PathBuf,
    scenes: Vec<String>,
}

impl Dataset {
    /// Open `root`: its scenes are the release layout's (`database_raw/<dataset>/<scene>`) and
    /// the cache's files together, so a partial import hides nothing; the cache only makes a
    /// scene load faster. A root with neither is an error.
    pub fn open(root: impl AsRef<Path>) -> Result<Dataset> {
        let root = root.as_ref().to_path_buf();
        let cache = if root.join("cache").is_dir() {
            root.join("cache")
        } else {
            root.clone()
        };
        let entries = std::fs::read_dir(&cache).map_err(|e| DataError::io(&cache, e))?;
        let mut scenes: Vec<String> = entries
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                e.file_name()
                    .to_str()
                    .and_then(|n| n.strip_suffix(".safetensors"))
                    .map(str::to_string)
            })
            .collect();
        if root.join("database_raw").is_dir() {
            scenes.extend(reloc::scenes(&root)?.into_iter().map(|(_, s)| s));
        }
        scenes.sort();
        scenes.dedup();
        if scenes.is_empty() {
            return Err(DataError::invalid(
                &root,
                "no scenes (expected cache files or a database_raw/ folder)",
            ));
        }
        Ok(Dataset {
            root,
            cache,
            scenes,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The scenes, sorted.
    pub fn scenes(&self) -> &[String] {
        &self.scenes
    }

    /// `names`, or every scene when `names` is empty.
    pub fn scenes_or_all(&self, names: &[String]) -> Vec<String> {
        if names.is_empty() {
            self.scenes.clone()
        } else {
            names.to_vec()
        }
    }

    /// Load `scene` from the cache when it has the scene, else from the release's layout.
    pub fn load(&self, scene: &str) -> Result<SceneData> {
        self.load_with(scene, Descriptors::Load)
    }

    /// [`Dataset::load`], reading descriptors or not (a scene from the cache only; the release's
    /// layout is read whole).
    pub fn load_with(&self, scene: &str, descriptors: Descriptors) -> Result<SceneData> {
        if !self.scenes.iter().any(|s| s == scene) {
            return Err(DataError::invalid(
                &self.root,
                format!(
                    "unknown scene `{scene}`: the dataset has {}{}",
                    self.scenes.join(", "),
                    if self.root.join("database_raw").is_dir() {
                        ""
                    } else {
                        " (a cache folder: `airloc dataset import` adds a scene from the release's layout)"
                    }
                ),
            ));
        }
        let cached = cache_path(&self.cache, scene);
        if cached.is_file() {
            return SceneData::load_cache_with(&cached, descriptors);
        }
        if self.root.join("database_raw").is_dir() {
            return SceneData::read_release(&self.root, scene);
        }
        Err(DataError::invalid(
            &self.root,
            format!(
                "no cache file {} and no database_raw/ folder",
                cached.display()
            ),
        ))
    }

    /// Load each of `scenes`, in order.
    pub fn load_all(&self, scenes: &[String]) -> Result<Vec<SceneData>> {
        self.load_all_with(scenes, Descriptors::Load)
    }

    /// [`Dataset::load_all`], reading descriptors or not.
    pub fn load_all_with(
        &self,
        scenes: &[String],
        descriptors: Descriptors,
    ) -> Result<Vec<SceneData>> {
        scenes
            .iter()
            .map(|s| self.load_with(s, descriptors))
            .collect()
    }
}
