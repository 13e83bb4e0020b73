//! A dataset on disk, opened once: the release's layout (`database_raw/`, `data/`), a native
//! cache folder, or a root holding both (`<root>/cache`). Every command that takes `--data`
//! resolves its scenes here.

use std::path::{Path, PathBuf};

use crate::scene::{Descriptors, Part, SceneData, cache_path};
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
                "no buildings (expected cache files or a database_raw/ folder)",
            ));
        }
        Ok(Dataset {
            root,
            cache,
            scenes,
        })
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
    pub(crate) fn load_with(&self, scene: &str, descriptors: Descriptors) -> Result<SceneData> {
        self.load_part(scene, descriptors, Part::Whole)
    }

    /// `Dataset::load_with`, only the images of `part` (from the release's layout the scene is
    /// read whole and the rest dropped).
    pub fn load_part(
        &self,
        scene: &str,
        descriptors: Descriptors,
        part: Part,
    ) -> Result<SceneData> {
        self.check_scene(scene)?;
        let cached = cache_path(&self.cache, scene);
        if cached.is_file() {
            return SceneData::load_cache_part(&cached, descriptors, part);
        }
        if self.root.join("database_raw").is_dir() {
            let mut whole = SceneData::read_release(&self.root, scene)?;
            match part {
                Part::Whole => {}
                Part::Rooms => whole.queries = Vec::new(),
                Part::Queries => whole.rooms = Vec::new(),
            }
            return Ok(whole);
        }
        Err(DataError::invalid(
            &self.root,
            format!(
                "no cache file {} and no database_raw/ folder",
                cached.display()
            ),
        ))
    }

    /// The query images of `scene`, descriptors read only for those `i` where
    /// `descriptors_of(i)` (see [`SceneData::load_cache_queries`]; from the release's layout the
    /// scene is read whole and the other descriptors dropped).
    pub fn load_queries(
        &self,
        scene: &str,
        descriptors_of: &dyn Fn(usize) -> bool,
    ) -> Result<SceneData> {
        self.check_scene(scene)?;
        let cached = cache_path(&self.cache, scene);
        if cached.is_file() {
            return SceneData::load_cache_queries(&cached, descriptors_of);
        }
        let mut s = self.load_part(scene, Descriptors::Load, Part::Queries)?;
        for (i, q) in s.queries.iter_mut().enumerate() {
            if !descriptors_of(i) {
                q.image
                    .objects
                    .iter_mut()
                    .for_each(|o| o.descs = Vec::new());
            }
        }
        Ok(s)
    }

    /// `scene` with only the first `per_room` query images of each room (all: `None`), the
    /// others' descriptors never read ([`SceneData::with_queries_per_room`] of the whole scene).
    pub fn load_first_queries(&self, scene: &str, per_room: Option<usize>) -> Result<SceneData> {
        let Some(n) = per_room else {
            return self.load(scene);
        };
        self.check_scene(scene)?;
        let cached = cache_path(&self.cache, scene);
        if !cached.is_file() {
            return Ok(self.load(scene)?.with_queries_per_room(n));
        }
        // Which query images are their room's first n, from the keypoints alone.
        let light = SceneData::load_cache_part(&cached, Descriptors::Skip, Part::Queries)?;
        let first = crate::scene::first_of_each_room(&light.queries, n);
        let scene = SceneData::load_cache_selected(&cached, Part::Whole, &|query, i| {
            !query || first.get(i).copied().unwrap_or(false)
        })?;
        Ok(scene.with_queries_per_room(n))
    }

    /// The number of query images of `scene`: from the cache's header, or by reading the
    /// release's layout.
    pub fn query_images(&self, scene: &str) -> Result<usize> {
        self.check_scene(scene)?;
        let cached = cache_path(&self.cache, scene);
        if cached.is_file() {
            return SceneData::cache_query_images(&cached);
        }
        Ok(self
            .load_part(scene, Descriptors::Skip, Part::Queries)?
            .queries
            .len())
    }

    fn check_scene(&self, scene: &str) -> Result<()> {
        if !self.scenes.iter().any(|s| s == scene) {
            return Err(DataError::invalid(
                &self.root,
                format!(
                    "unknown building `{scene}`: the dataset has {}{}",
                    self.scenes.join(", "),
                    if self.root.join("database_raw").is_dir() {
                        ""
                    } else {
                        " (a cache folder: `airloc dataset import` adds a building from the release's layout)"
                    }
                ),
            ));
        }
        Ok(())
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
