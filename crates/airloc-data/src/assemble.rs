//! Databases and queries as the release assembles them (REFERENCE.md section 6): objects with
//! more than 3 keypoints, grouped by instance id across a place's images, places with 4 objects
//! or fewer left out and counted.

use std::path::Path;

use crate::features::{GEOMETRIC_FEATURES, geometric_features};

use std::borrow::Cow;

use crate::reloc::{self, ImageObjects, QueryImage, RawObject};
use crate::scene::SceneData;
use crate::{DataError, Result};

/// An object counts when it has more than this many keypoints in an image.
pub(crate) const MIN_KEYPOINTS_EXCLUSIVE: usize = 3;
/// A place counts when it has more than this many objects.
pub const MIN_OBJECTS_EXCLUSIVE: usize = 4;

/// One view of an object: its keypoints in one image.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// Keypoint positions, `(row, col)`.
    pub points: Vec<[f32; 2]>,
    /// Row-major `N x 256`.
    pub descs: Vec<f32>,
}

/// An object of a place: its views and the mean of their geometric features.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaceObject {
    /// Its instance id.
    pub id: String,
    /// One view per image that shows it.
    pub views: Vec<View>,
    /// The mean of its views' geometric features.
    pub features: [f32; GEOMETRIC_FEATURES],
}

/// A room's database entry or a query: objects of one or more images of one room.
#[derive(Debug, Clone, PartialEq)]
pub struct Place {
    /// `<dataset>_<scene>_<room>`.
    pub room: String,
    /// The images it was made from.
    pub images: Vec<String>,
    /// Where those images are: image ids for a database room, positions in the query file
    /// for a query.
    pub sources: Vec<usize>,
    /// Its objects, by instance id.
    pub objects: Vec<PlaceObject>,
}

impl Place {
    /// Row-major `Z x 12` geometric features.
    pub fn features(&self) -> Vec<f32> {
        self.objects.iter().flat_map(|o| o.features).collect()
    }
}

/// Places kept, and the ones left out with their object counts.
#[derive(Debug, Clone, Default)]
pub struct Split {
    /// The places kept.
    pub places: Vec<Place>,
    /// The places left out (4 objects or fewer), with their object counts.
    pub skipped: Vec<(String, usize)>,
}

/// Group the objects of `images` by instance id (first-seen order), keeping views with more
/// than 3 keypoints; each object's features are the mean of its views' features.
pub fn assemble_place(room: &str, images: &[&ImageObjects], sources: Vec<usize>) -> Place {
    assemble_cows(
        room,
        images.iter().map(|&i| Cow::Borrowed(i)).collect(),
        sources,
    )
}

/// [`assemble_place`] of images given or lent: a given image's keypoints and descriptors move
/// into the place, a lent one's are copied.
fn assemble_cows(room: &str, images: Vec<Cow<'_, ImageObjects>>, sources: Vec<usize>) -> Place {
    let names = images.iter().map(|i| i.name.clone()).collect();
    let mut objects: Vec<(String, Vec<View>)> = Vec::new();
    for image in images {
        let raw: Vec<Cow<'_, RawObject>> = match image {
            Cow::Borrowed(i) => i.objects.iter().map(Cow::Borrowed).collect(),
            Cow::Owned(i) => i.objects.into_iter().map(Cow::Owned).collect(),
        };
        for o in raw {
            if o.points.len() <= MIN_KEYPOINTS_EXCLUSIVE {
                continue;
            }
            let RawObject { id, points, descs } = o.into_owned();
            let view = View { points, descs };
            match objects.iter_mut().find(|(known, _)| *known == id) {
                Some((_, views)) => views.push(view),
                None => objects.push((id, vec![view])),
            }
        }
    }
    let objects = objects
        .into_iter()
        .map(|(id, views)| {
            let mut mean = [0.0f64; GEOMETRIC_FEATURES];
            for v in &views {
                let p: Vec<[f64; 2]> = v
                    .points
                    .iter()
                    .map(|p| [p[0] as f64, p[1] as f64])
                    .collect();
                // More than 3 keypoints, finite: the features exist.
                if let Ok(f) = geometric_features(&p) {
                    for (m, x) in mean.iter_mut().zip(f) {
                        *m += x as f64;
                    }
                }
            }
            let n = views.len() as f64;
            let mut features = [0.0f32; GEOMETRIC_FEATURES];
            for (f, m) in features.iter_mut().zip(mean) {
                *f = (m / n) as f32;
            }
            PlaceObject {
                id,
                views,
                features,
            }
        })
        .collect();
    Place {
        room: room.to_string(),
        images: names,
        sources,
        objects,
    }
}

fn keep(split: &mut Split, place: Place) {
    if place.objects.len() > MIN_OBJECTS_EXCLUSIVE {
        split.places.push(place);
    } else {
        split
            .skipped
            .push((place.room.clone(), place.objects.len()));
    }
}

/// The database of a scene: for each room (sorted by name), its first `k` images (ids 0..k-1),
/// reading only those files.
pub fn database(root: &Path, scene: &str, k: usize) -> Result<Split> {
    database_of(&SceneData::read_database(root, scene, k)?, k)
}

/// Each image's partner in a query of `per_query` images: with 2, the next image of its room in
/// file order, wrapping (a room of one image pairs it with nothing rather than with itself).
pub fn partners(images: &[QueryImage], per_query: usize) -> Vec<Option<usize>> {
    let mut next = vec![None; images.len()];
    if per_query == 2 {
        let mut by_room: std::collections::HashMap<&str, Vec<usize>> = Default::default();
        for (i, q) in images.iter().enumerate() {
            by_room.entry(q.room_key.as_str()).or_default().push(i);
        }
        for same in by_room.values() {
            if same.len() > 1 {
                for (k, &i) in same.iter().enumerate() {
                    next[i] = Some(same[(k + 1) % same.len()]);
                }
            }
        }
    }
    next
}

/// Queries from `images` (one file's images, in file order): one image each, or with
/// `per_query == 2` the image and the next image of the same room (wrapping to its first).
pub fn queries_from(images: &[QueryImage], per_query: usize) -> Result<Split> {
    queries_in(images, per_query, 0..images.len())
}

fn check_per_query(per_query: usize) -> Result<()> {
    if !(1..=2).contains(&per_query) {
        return Err(DataError::Invalid {
            path: Default::default(),
            message: format!("images per query must be 1 or 2, found {per_query}"),
        });
    }
    Ok(())
}

/// The queries of [`queries_from`] whose first image is one of `which` (a partner may lie
/// outside it): a scene's queries a chunk at a time.
pub fn queries_in(
    images: &[QueryImage],
    per_query: usize,
    which: std::ops::Range<usize>,
) -> Result<Split> {
    check_per_query(per_query)?;
    let next = partners(images, per_query);
    let mut split = Split::default();
    for (i, q) in images.iter().enumerate().take(which.end).skip(which.start) {
        let mut group = vec![&q.image];
        let mut sources = vec![i];
        if let Some(j) = next[i] {
            group.push(&images[j].image);
            sources.push(j);
        }
        keep(&mut split, assemble_place(&q.room_key, &group, sources));
    }
    Ok(split)
}

/// [`queries_in`] that moves each image's keypoints and descriptors into the last query using
/// it (copying them for an earlier one), so that the images are read once and not copied: those
/// of `which` and their partners are left without objects.
pub fn queries_in_taking(
    images: &mut [QueryImage],
    per_query: usize,
    which: std::ops::Range<usize>,
) -> Result<Split> {
    check_per_query(per_query)?;
    let which = which.start.min(images.len())..which.end.min(images.len());
    let next = partners(images, per_query);
    let mut last = vec![usize::MAX; images.len()];
    for i in which.clone() {
        last[i] = i;
        if let Some(j) = next[i] {
            last[j] = i;
        }
    }
    let mut split = Split::default();
    for i in which {
        let mut group = Vec::with_capacity(2);
        let mut sources = Vec::with_capacity(2);
        for j in std::iter::once(i).chain(next[i]) {
            let image = &mut images[j].image;
            group.push(Cow::Owned(if last[j] == i {
                ImageObjects {
                    name: image.name.clone(),
                    objects: std::mem::take(&mut image.objects),
                }
            } else {
                image.clone()
            }));
            sources.push(j);
        }
        let room = images[i].room_key.clone();
        keep(&mut split, assemble_cows(&room, group, sources));
    }
    Ok(split)
}

/// The database of a scene in memory: for each room, its images 0..k-1.
pub fn database_of(scene: &SceneData, k: usize) -> Result<Split> {
    let mut split = Split::default();
    for room in &scene.rooms {
        let mut images = Vec::with_capacity(k);
        for id in 0..k as u32 {
            match room.images.iter().find(|(i, _)| *i == id) {
                Some((_, image)) => images.push(image),
                None => {
                    return Err(DataError::Invalid {
                        path: format!("{}/{}", scene.scene, room.name).into(),
                        message: format!(
                            "a database of K = {k} needs images 0..{}; image {id} is missing",
                            k - 1
                        ),
                    });
                }
            }
        }
        keep(
            &mut split,
            assemble_place(&scene.room_key(&room.name), &images, (0..k).collect()),
        );
    }
    Ok(split)
}

/// The queries of a scene, from `<root>/data/<scene>.pkl`.
pub fn queries(root: &Path, scene: &str, per_query: usize) -> Result<Split> {
    let path = root.join("data").join(format!("{scene}.pkl"));
    queries_from(&reloc::read_query_file(&path)?, per_query).map_err(|e| match e {
        DataError::Invalid { message, .. } => DataError::invalid(&path, message),
        other => other,
    })
}
