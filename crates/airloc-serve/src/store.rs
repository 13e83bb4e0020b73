//! The buildings a service holds: database files loaded once, read from memory, and rewritten
//! atomically (temporary file, fsync, rename) before a room update is answered.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};

use airloc_data::reloc::ImageObjects;
use airloc_infer::{Calibration, Encoders, InferError, RoomDatabase, SceneDatabase};

use crate::api::{BuildingInfo, RoomInfo};

/// Dataset name given to buildings created by the service.
pub(crate) const NEW_DATASET: &str = "airloc";

/// What a write or a reload could not do.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// No such building or room.
    #[error("{0}")]
    NotFound(String),
    /// The request cannot be applied (a room left with too few objects, a version 1 file).
    #[error("{0}")]
    Refused(String),
    /// A database file could not be read or written; memory is unchanged.
    #[error("{0}")]
    File(String),
}

/// Every database of the service as one [`RoomDatabase`], with the file of each building.
#[derive(Debug, Clone)]
pub struct Snapshot {
    /// Every building's rooms, in one database.
    pub db: RoomDatabase,
    /// `owner[s]`: index in the store's files of the file holding building `s`.
    pub(crate) owner: Vec<usize>,
    /// K of each file's header.
    ks: Vec<usize>,
    /// The calibration each file holds (kept when the file is rewritten); the answers are
    /// judged by `db.calibration`: the service's, else that of the first file holding one.
    calibrations: Vec<Option<Calibration>>,
}

/// The databases: the current snapshot is read without waiting; writes take turns.
pub struct Store {
    files: Vec<PathBuf>,
    current: RwLock<Arc<Snapshot>>,
    writer: Mutex<()>,
    enc: Arc<Encoders>,
    /// The calibration answers are judged by in place of the files' ([`Store::judge_by`]),
    /// kept across reloads.
    judging: Mutex<Option<Calibration>>,
}

/// Read `files` and check they fit `enc` and each other.
fn load(files: &[PathBuf], enc: &Encoders) -> Result<Snapshot, StoreError> {
    let file_err = |e: InferError| StoreError::File(e.to_string());
    let mut merged: Option<RoomDatabase> = None;
    let (mut owner, mut ks, mut calibrations) = (Vec::new(), Vec::new(), Vec::new());
    for (i, path) in files.iter().enumerate() {
        let db = RoomDatabase::load(path, enc.device()).map_err(file_err)?;
        db.check_encoders(enc, path).map_err(file_err)?;
        ks.push(db.k);
        calibrations.push(db.calibration.clone());
        match &mut merged {
            None => {
                owner.extend(std::iter::repeat_n(i, db.scenes.len()));
                merged = Some(db);
            }
            Some(m) => {
                if m.wants != db.wants {
                    return Err(StoreError::File(format!(
                        "{}: built for other methods than {} ({:?} against {:?}): build every database with the same weights",
                        path.display(),
                        files[0].display(),
                        db.wants,
                        m.wants
                    )));
                }
                for s in db.scenes {
                    if m.scenes.iter().any(|t| t.scene == s.scene) {
                        return Err(StoreError::File(format!(
                            "{}: building {} is also in another database file",
                            path.display(),
                            s.scene
                        )));
                    }
                    owner.push(i);
                    m.scenes.push(s);
                }
                if m.calibration.is_none() {
                    m.calibration = db.calibration;
                }
            }
        }
    }
    let db = merged.ok_or_else(|| StoreError::File("no database file given (--db)".into()))?;
    Ok(Snapshot {
        db,
        owner,
        ks,
        calibrations,
    })
}

/// A calibration judges answers at one K: refuse one over files of several.
fn check_one_k(snap: &Snapshot, files: &[PathBuf]) -> Result<(), StoreError> {
    let other = snap.ks.iter().position(|&k| k != snap.db.k);
    match other.filter(|_| snap.db.calibration.is_some()) {
        None => Ok(()),
        Some(i) => Err(StoreError::File(format!(
            "{} has K = {} and {} K = {}: answers are judged at one K, so serve files of one K with a calibration",
            files[0].display(),
            snap.db.k,
            files[i].display(),
            snap.ks[i]
        ))),
    }
}

impl Store {
    /// Load the database files (`--db`, one or more). Temporary files a killed service left
    /// beside them (`.<name>.<pid>.tmp`, never renamed into place) are removed.
    pub(crate) fn open(files: Vec<PathBuf>, enc: Arc<Encoders>) -> Result<Store, StoreError> {
        for f in &files {
            remove_stale_temporaries(f);
        }
        let snap = load(&files, &enc)?;
        check_one_k(&snap, &files)?;
        Ok(Store {
            files,
            current: RwLock::new(Arc::new(snap)),
            writer: Mutex::new(()),
            enc,
            judging: Mutex::new(None),
        })
    }

    /// Judge every answer by `calibration`, now and after every reload (the files' own stay as
    /// they are).
    pub fn judge_by(&self, calibration: Calibration) -> Result<(), StoreError> {
        let _turn = self.turn();
        let mut snap = (*self.current()).clone();
        snap.db.calibration = Some(calibration.clone());
        check_one_k(&snap, &self.files)?;
        match self.judging.lock() {
            Ok(mut g) => *g = Some(calibration),
            Err(p) => *p.into_inner() = Some(calibration),
        }
        self.publish(snap);
        Ok(())
    }

    /// The databases as they are now.
    pub fn current(&self) -> Arc<Snapshot> {
        match self.current.read() {
            Ok(g) => g.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }

    fn publish(&self, snap: Snapshot) {
        let mut g = match self.current.write() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        *g = Arc::new(snap);
    }

    fn turn(&self) -> std::sync::MutexGuard<'_, ()> {
        match self.writer.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        }
    }

    /// Rewrite file `f` with its buildings in `snap`.
    fn write(&self, snap: &Snapshot, f: usize) -> Result<(), StoreError> {
        let db = RoomDatabase {
            k: snap.ks[f],
            fingerprints: snap.db.fingerprints.clone(),
            wants: snap.db.wants,
            scenes: snap
                .db
                .scenes
                .iter()
                .zip(&snap.owner)
                .filter(|(_, o)| **o == f)
                .map(|(s, _)| s.clone())
                .collect(),
            calibration: snap.calibrations[f].clone(),
        };
        db.save(&self.files[f])
            .map_err(|e| StoreError::File(format!("writing the database: {e}")))
    }

    /// Give room `room` of `building` the image `image` (creating both as needed); the room is
    /// encoded again and its file rewritten before this returns.
    pub(crate) fn add_image(
        &self,
        building: &str,
        room: &str,
        image: ImageObjects,
    ) -> Result<RoomInfo, StoreError> {
        check_name("building", building)?;
        check_name("room", room)?;
        let _turn = self.turn();
        let mut snap = (*self.current()).clone();
        let wants = snap.db.wants;
        let refused = |e: InferError| StoreError::Refused(e.to_string());
        let at = snap.db.scenes.iter().position(|s| s.scene == building);
        let (s, key) = match at {
            Some(s) => {
                let scene = &snap.db.scenes[s];
                let key = scene.room_key(room);
                snap.db.scenes[s] = scene
                    .with_image(&self.enc, wants, &key, image)
                    .map_err(refused)?;
                (s, key)
            }
            None => {
                let key = format!("{NEW_DATASET}_{building}_{room}");
                let scene = SceneDatabase::of_room(
                    &self.enc,
                    wants,
                    NEW_DATASET,
                    building,
                    &key,
                    vec![image],
                )
                .map_err(refused)?;
                snap.db.scenes.push(scene);
                snap.owner.push(0);
                (snap.db.scenes.len() - 1, key)
            }
        };
        self.write(&snap, snap.owner[s])?;
        let info = room_info(&snap.db.scenes[s], &key);
        self.publish(snap);
        info.ok_or_else(|| StoreError::NotFound(format!("room {key} vanished")))
    }

    /// Delete room `room` of `building` (and the building with its last room).
    pub(crate) fn delete_room(&self, building: &str, room: &str) -> Result<String, StoreError> {
        let _turn = self.turn();
        let mut snap = (*self.current()).clone();
        let s = snap
            .db
            .scenes
            .iter()
            .position(|s| s.scene == building)
            .ok_or_else(|| StoreError::NotFound(unknown_building(&snap, building)))?;
        let scene = &snap.db.scenes[s];
        let key = scene.room_key(room);
        if scene.room_index(&key).is_none() {
            return Err(StoreError::NotFound(format!(
                "building {building} has no room {room}"
            )));
        }
        let f = snap.owner[s];
        match scene
            .without_room(&key, self.enc.device())
            .map_err(|e| StoreError::Refused(e.to_string()))?
        {
            Some(rest) => snap.db.scenes[s] = rest,
            None => {
                snap.db.scenes.remove(s);
                snap.owner.remove(s);
            }
        }
        self.write(&snap, f)?;
        self.publish(snap);
        Ok(key)
    }

    /// Read every file again; a file that does not load (truncated, replaced by something
    /// else) is refused with the reason and the databases in memory stay as they were.
    pub(crate) fn reload(&self) -> Result<usize, StoreError> {
        let _turn = self.turn();
        let mut snap = load(&self.files, &self.enc)?;
        let judging = match self.judging.lock() {
            Ok(g) => g.clone(),
            Err(p) => p.into_inner().clone(),
        };
        if judging.is_some() {
            snap.db.calibration = judging;
        }
        check_one_k(&snap, &self.files)?;
        let rooms = snap.db.room_count();
        self.publish(snap);
        Ok(rooms)
    }

    /// The buildings and their rooms.
    pub(crate) fn buildings(&self) -> Vec<BuildingInfo> {
        let snap = self.current();
        snap.db
            .scenes
            .iter()
            .zip(&snap.owner)
            .map(|(s, &f)| BuildingInfo {
                building: s.scene.clone(),
                dataset: s.dataset.clone(),
                file: self.files[f]
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                updatable: s.sources.is_some(),
                rooms: s
                    .rooms
                    .keys
                    .iter()
                    .filter_map(|k| room_info(s, k))
                    .collect(),
            })
            .collect()
    }
}

fn room_info(s: &SceneDatabase, key: &str) -> Option<RoomInfo> {
    let p = s.room_index(key)?;
    Some(RoomInfo {
        room: key.to_string(),
        name: s.room_name(key).to_string(),
        images: s.rooms.images[p].len(),
        objects: s.rooms.object_count(p),
    })
}

/// A building or room name as a path segment and a file's tensor names can hold it.
fn check_name(what: &str, name: &str) -> Result<(), StoreError> {
    let ok = !name.is_empty()
        && name.len() <= 128
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        && !name.starts_with('.');
    if ok {
        Ok(())
    } else {
        Err(StoreError::Refused(format!(
            "{what} name `{name}`: expected 1 to 128 of A-Z a-z 0-9 - _ . (not starting with .)"
        )))
    }
}

/// The message for a building the service does not hold.
pub(crate) fn unknown_building(snap: &Snapshot, building: &str) -> String {
    let known: Vec<&str> = snap.db.scenes.iter().map(|s| s.scene.as_str()).collect();
    format!(
        "unknown building `{building}` (this service holds {})",
        known.join(", ")
    )
}

/// Remove the temporary siblings of `file` that `write_atomic` leaves when killed before its
/// rename ([`airloc_data::atomic::is_left_temporary`]).
pub(crate) fn remove_stale_temporaries(file: &Path) -> usize {
    let Some(dir) = file.parent() else {
        return 0;
    };
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        if airloc_data::atomic::is_left_temporary(file, &n)
            && std::fs::remove_file(e.path()).is_ok()
        {
            removed += 1;
        }
    }
    removed
}
