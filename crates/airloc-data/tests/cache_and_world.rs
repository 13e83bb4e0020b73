//! The native cache round-trips the release's files, and the synthetic world is deterministic,
//! readable through the release's layout, and aliased the way Reloc110 is.

use std::path::PathBuf;

use airloc_data::assemble;
use airloc_data::scene::{Descriptors, Part, SceneData, cache_path};
use airloc_data::synth::{self, WorldConfig};

fn fixture() -> PathBuf {
    airloc_testkit::reloc_mini()
}

#[test]
fn the_cache_holds_exactly_what_the_release_files_hold() {
    let dir = tempfile::tempdir().unwrap();
    for scene in ["Mg6CBVoZT28", "oCRb3CgUXcf"] {
        let raw = SceneData::read_release(&fixture(), scene).unwrap();
        let path = cache_path(dir.path(), scene);
        raw.save_cache(&path).unwrap();
        let cached = SceneData::load_cache(&path).unwrap();
        assert_eq!(cached, raw, "{scene}");
        // Assembly from memory equals assembly from the files.
        for k in 1..=3 {
            let a = assemble::database_of(&cached, k).unwrap();
            let b = assemble::database(&fixture(), scene, k).unwrap();
            assert_eq!(a.places, b.places);
            assert_eq!(a.skipped, b.skipped);
        }
        let q = assemble::queries_from(&cached.queries, 2).unwrap();
        assert_eq!(
            q.places,
            assemble::queries(&fixture(), scene, 2).unwrap().places
        );
        // Without descriptors: the same scene with every object's descriptors empty.
        let lean = SceneData::load_cache_with(&path, Descriptors::Skip).unwrap();
        let mut stripped = raw.clone();
        for r in &mut stripped.rooms {
            for (_, img) in &mut r.images {
                img.objects.iter_mut().for_each(|o| o.descs.clear());
            }
        }
        for q in &mut stripped.queries {
            q.image.objects.iter_mut().for_each(|o| o.descs.clear());
        }
        assert_eq!(lean, stripped, "{scene}");
        // A part at a time: the rooms alone and the queries alone make up the whole.
        let rooms = SceneData::load_cache_part(&path, Descriptors::Load, Part::Rooms).unwrap();
        let queries = SceneData::load_cache_part(&path, Descriptors::Load, Part::Queries).unwrap();
        assert_eq!((&rooms.rooms, rooms.queries.len()), (&raw.rooms, 0));
        assert_eq!((queries.rooms.len(), &queries.queries), (0, &raw.queries));
        assert_eq!(
            SceneData::cache_query_images(&path).unwrap(),
            raw.queries.len()
        );
        // The queries with the descriptors of some images only: the others' are empty.
        let some = SceneData::load_cache_queries(&path, &|i| i % 2 == 0).unwrap();
        let mut expected = raw.queries.clone();
        for (i, q) in expected.iter_mut().enumerate() {
            if i % 2 == 1 {
                q.image.objects.iter_mut().for_each(|o| o.descs.clear());
            }
        }
        assert_eq!(some.queries, expected, "{scene}");
        // A room's first queries alone, read without the others' descriptors.
        let dataset = airloc_data::Dataset::open(dir.path()).unwrap();
        for n in [1, 2] {
            assert_eq!(
                dataset.load_first_queries(scene, Some(n)).unwrap(),
                raw.with_queries_per_room(n),
                "{scene}, {n} per room"
            );
        }
        // And from the release's layout, read whole.
        let release = airloc_data::Dataset::open(fixture()).unwrap();
        assert_eq!(
            release.load_first_queries(scene, Some(1)).unwrap(),
            raw.with_queries_per_room(1)
        );
        let q = release.load_queries(scene, &|i| i == 0).unwrap();
        assert_eq!(q.queries.len(), raw.queries.len());
        assert!(q.rooms.is_empty());
        // Queries a chunk at a time are the queries of the whole, pairs reaching across chunks.
        for per_query in 1..=2 {
            let whole = assemble::queries_from(&cached.queries, per_query).unwrap();
            let (mut places, mut skipped) = (Vec::new(), Vec::new());
            let n = cached.queries.len();
            for a in (0..n).step_by(2) {
                let part = assemble::queries_in(&cached.queries, per_query, a..(a + 2).min(n));
                let part = part.unwrap();
                places.extend(part.places);
                skipped.extend(part.skipped);
            }
            assert_eq!((&places, &skipped), (&whole.places, &whole.skipped));
            // The same when each chunk moves the descriptors out of a fresh copy of the images
            // (as a chunk read for itself does), whole or in chunks of 1 to 3; what it used is
            // left without objects, and nothing else is touched.
            for size in [1, 2, 3, n.max(1)] {
                let (mut places, mut skipped) = (Vec::new(), Vec::new());
                for a in (0..n).step_by(size) {
                    let mut images = cached.queries.clone();
                    let which = a..(a + size).min(n);
                    let part = assemble::queries_in_taking(&mut images, per_query, which.clone());
                    let part = part.unwrap();
                    let next = assemble::partners(&cached.queries, per_query);
                    for (j, (left, was)) in images.iter().zip(&cached.queries).enumerate() {
                        let used = which.contains(&j) || which.clone().any(|i| next[i] == Some(j));
                        assert_eq!(
                            left.image.objects.is_empty(),
                            used || was.image.objects.is_empty()
                        );
                        assert_eq!(
                            (&left.room_key, &left.image.name),
                            (&was.room_key, &was.image.name)
                        );
                    }
                    places.extend(part.places);
                    skipped.extend(part.skipped);
                }
                assert_eq!(
                    (&places, &skipped),
                    (&whole.places, &whole.skipped),
                    "{scene}: {per_query} per query, chunks of {size}"
                );
            }
        }
        assert!(
            raw.queries
                .iter()
                .any(|q| q.image.objects.iter().any(|o| !o.descs.is_empty()))
        );
    }
}

/// The validation buildings are generated after the others: with or without them, the training
/// and test buildings are the same bytes, so adding one moves no table that reads only those.
#[test]
fn validation_buildings_leave_the_training_and_test_buildings_unchanged() {
    let (with, without) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let cfg = WorldConfig::tiny(13);
    assert_eq!(cfg.val_buildings, 1);
    let w = synth::generate(with.path(), &cfg, &|_, _| {}).unwrap();
    let none = WorldConfig {
        val_buildings: 0,
        ..cfg.clone()
    };
    let n = synth::generate(without.path(), &none, &|_, _| {}).unwrap();
    assert!(n.val_scenes.is_empty());
    assert!(w.is(&cfg) && n.is(&none) && !n.is(&cfg));
    for scene in ["train00", "test00"] {
        let read = |d: &std::path::Path| std::fs::read(cache_path(&synth::cache_dir(d), scene));
        assert!(
            read(with.path()).unwrap() == read(without.path()).unwrap(),
            "{scene}"
        );
    }
    let val = SceneData::load_cache(&cache_path(&synth::cache_dir(with.path()), "val00")).unwrap();
    assert_eq!(val.rooms.len(), cfg.rooms_per_building);
    assert_eq!(
        val.queries.len(),
        cfg.rooms_per_building * cfg.test_query_images
    );
}

#[test]
fn the_synthetic_world_is_deterministic_and_reads_back_through_the_release_layout() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let cfg = WorldConfig::tiny(11);
    let world = synth::generate(a.path(), &cfg, &|_, _| {}).unwrap();
    synth::generate(b.path(), &cfg, &|_, _| {}).unwrap();
    assert_eq!(world.train_scenes, vec!["train00"]);
    assert_eq!(world.test_scenes, vec!["test00"]);
    assert_eq!(world.val_scenes, vec!["val00"]);
    assert_eq!(synth::read_world(a.path()).unwrap().config, cfg);
    // The world in memory is the one the files hold, building for building.
    let (in_memory, scenes) = synth::generate_in_memory(&cfg, &|_, _| {}).unwrap();
    assert_eq!(
        (
            &in_memory.train_scenes,
            &in_memory.test_scenes,
            &in_memory.val_scenes
        ),
        (&world.train_scenes, &world.test_scenes, &world.val_scenes)
    );
    let names = world
        .train_scenes
        .iter()
        .chain(&world.test_scenes)
        .chain(&world.val_scenes);
    assert_eq!(scenes.len(), names.clone().count());
    for (scene, memory) in names.zip(&scenes) {
        let cached =
            SceneData::load_cache(&cache_path(&synth::cache_dir(a.path()), scene)).unwrap();
        assert_eq!(&cached, memory, "{scene}: in memory as in the cache");
    }
    for scene in world
        .train_scenes
        .iter()
        .chain(&world.test_scenes)
        .chain(&world.val_scenes)
    {
        let cache_a = std::fs::read(cache_path(&synth::cache_dir(a.path()), scene)).unwrap();
        let cache_b = std::fs::read(cache_path(&synth::cache_dir(b.path()), scene)).unwrap();
        assert!(
            cache_a == cache_b,
            "{scene}: the same seed must give the same world"
        );
        // What the generator meant (its cache) is what the reader finds in the files it wrote.
        let cached =
            SceneData::load_cache(&cache_path(&synth::cache_dir(a.path()), scene)).unwrap();
        let raw = SceneData::read_release(a.path(), scene).unwrap();
        for (r, c) in raw.rooms.iter().zip(&cached.rooms) {
            for ((ia, a), (ib, b)) in r.images.iter().zip(&c.images) {
                assert_eq!(ia, ib);
                assert_eq!(a.name, b.name);
                for (oa, ob) in a.objects.iter().zip(&b.objects) {
                    assert_eq!(
                        (&oa.id, oa.points.len()),
                        (&ob.id, ob.points.len()),
                        "{scene} {}",
                        a.name
                    );
                }
                assert_eq!(a, b, "{scene} {}", a.name);
            }
        }
        assert_eq!(raw.queries, cached.queries, "{scene}");
        assert_eq!(raw, cached, "{scene}");
        assert_eq!(raw.rooms.len(), cfg.rooms_per_building);
        assert_eq!(raw.queries.len(), cfg.rooms_per_building * cfg.query_images);
        let db = assemble::database_of(&raw, cfg.database_images).unwrap();
        assert!(!db.places.is_empty());
        // The background (id 0) is an object like any other wherever enough of the walls is
        // seen (furniture against them and clutter in front may hide them in a small room).
        let with_walls = db
            .places
            .iter()
            .filter(|p| p.objects.iter().any(|o| o.id == "0"))
            .count();
        assert!(
            2 * with_walls >= db.places.len(),
            "{scene}: the background is an object in {with_walls} of {} places",
            db.places.len()
        );
        for p in &db.places {
            for o in &p.objects {
                for v in &o.views {
                    for d in v.descs.chunks(256) {
                        let n: f32 = d.iter().map(|x| x * x).sum::<f32>().sqrt();
                        assert!((n - 1.0).abs() < 1e-4, "descriptors are unit vectors");
                    }
                    for pt in &v.points {
                        assert!(pt[0] >= 0.0 && pt[0] < 1080.0 && pt[1] >= 0.0 && pt[1] < 1920.0);
                    }
                }
            }
        }
    }
    let other = tempfile::tempdir().unwrap();
    synth::generate(other.path(), &WorldConfig::tiny(12), &|_, _| {}).unwrap();
    assert!(
        std::fs::read(cache_path(&synth::cache_dir(other.path()), "train00")).unwrap()
            != std::fs::read(cache_path(&synth::cache_dir(a.path()), "train00")).unwrap(),
        "another seed gives another world"
    );
}

/// Rooms of one type share categories, so their objects look alike: a query object's nearest
/// descriptor is often in another room of the same type (perceptual aliasing), yet the true room
/// wins more often than chance.
#[test]
fn rooms_alias_but_remain_distinguishable() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = WorldConfig {
        train_buildings: 1,
        test_buildings: 0,
        rooms_per_building: 8,
        database_images: 3,
        query_images: 3,
        ..WorldConfig::default()
    };
    let world = synth::generate(dir.path(), &cfg, &|_, _| {}).unwrap();
    let scene = SceneData::load_cache(&cache_path(
        &synth::cache_dir(dir.path()),
        &world.train_scenes[0],
    ))
    .unwrap();
    // Mean descriptor per view as a crude appearance vector.
    let mean = |descs: &[f32]| -> Vec<f32> {
        let mut m = vec![0.0; 256];
        for d in descs.chunks(256) {
            for (a, b) in m.iter_mut().zip(d) {
                *a += b;
            }
        }
        let n = m.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        m.iter().map(|x| x / n).collect()
    };
    let db = assemble::database_of(&scene, 3).unwrap();
    let queries = assemble::queries_from(&scene.queries, 1).unwrap();
    let kind = |room: &str| {
        room.rsplit('_')
            .next()
            .unwrap_or("")
            .trim_end_matches(char::is_numeric)
            .to_string()
    };
    let (mut right, mut same_type_wrong, mut total) = (0, 0, 0);
    for q in &queries.places {
        for o in q.objects.iter().filter(|o| o.id != "0") {
            let v = mean(&o.views[0].descs);
            let mut best = (f32::MIN, String::new());
            for p in &db.places {
                for r in &p.objects {
                    let w = mean(&r.views[0].descs);
                    let s: f32 = v.iter().zip(&w).map(|(a, b)| a * b).sum();
                    if s > best.0 {
                        best = (s, p.room.clone());
                    }
                }
            }
            total += 1;
            if best.1 == q.room {
                right += 1;
            } else if kind(&best.1) == kind(&q.room) {
                same_type_wrong += 1;
            }
        }
    }
    let rooms = db.places.len() as f64;
    assert!(
        right as f64 / total as f64 > 1.5 / rooms,
        "objects should find their room more often than chance: {right}/{total}"
    );
    assert!(
        right < total,
        "some objects must be confused: the world must not be trivially separable"
    );
    eprintln!(
        "object nearest-neighbour: {right}/{total} in the true room, {same_type_wrong} in another room of its type"
    );
}

/// The difficulty rules show in what the generator writes: clutter instances of one view,
/// split objects, database photos of at least 5 objects, more queries in held-out rooms; and
/// a knob out of range is refused by name.
#[test]
fn the_difficulty_rules_show_in_the_images() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = WorldConfig {
        train_buildings: 1,
        test_buildings: 1,
        rooms_per_building: 6,
        database_images: 4,
        query_images: 2,
        test_query_images: 5,
        ..WorldConfig::default()
    };
    let world = synth::generate(dir.path(), &cfg, &|_, _| {}).unwrap();
    let load = |scene: &str| {
        SceneData::load_cache(&cache_path(&synth::cache_dir(dir.path()), scene)).unwrap()
    };
    let (train, test) = (load(&world.train_scenes[0]), load(&world.test_scenes[0]));
    assert_eq!(train.queries.len(), 6 * 2);
    assert_eq!(test.queries.len(), 6 * 5);
    let ids: Vec<u32> = test
        .queries
        .iter()
        .flat_map(|q| q.image.objects.iter().map(|o| o.id.parse::<u32>().unwrap()))
        .collect();
    let clutter = ids.iter().filter(|&&i| (20000..20100).contains(&i)).count();
    let split = ids.iter().filter(|&&i| i > 32768).count();
    assert!(
        clutter >= test.queries.len() * 3,
        "{clutter} clutter objects"
    );
    assert!(split > 0, "no object was split");
    // The database was photographed to show the room.
    let few = test
        .rooms
        .iter()
        .flat_map(|r| &r.images)
        .filter(|(_, img)| img.objects.len() < 5)
        .count();
    assert_eq!(few, 0, "database images with fewer than 5 objects");
    // Bad knobs name themselves.
    for (bad, name) in [
        (
            WorldConfig {
                object_split: 1.5,
                ..WorldConfig::default()
            },
            "object_split",
        ),
        (
            WorldConfig {
                query_yaw_spread: 200.0,
                ..WorldConfig::default()
            },
            "query_yaw_spread",
        ),
        (
            WorldConfig {
                furniture_models: 0,
                ..WorldConfig::default()
            },
            "furniture_models",
        ),
    ] {
        let e = synth::generate(dir.path(), &bad, &|_, _| {}).unwrap_err();
        assert!(e.to_string().contains(name), "{e}");
    }
}

/// A validation subset: the first `n` query images of each room, in file order, rooms untouched.
#[test]
fn a_scene_keeps_the_first_queries_of_each_room() {
    let raw = SceneData::read_release(&fixture(), "Mg6CBVoZT28").unwrap();
    let per_room = |s: &SceneData| {
        let mut m = std::collections::BTreeMap::<String, usize>::new();
        for q in &s.queries {
            *m.entry(q.room_key.clone()).or_default() += 1;
        }
        m
    };
    let all = per_room(&raw);
    assert!(all.values().any(|&c| c > 1), "{all:?}");
    let one = raw.with_queries_per_room(1);
    assert_eq!(one.rooms, raw.rooms);
    assert_eq!(
        per_room(&one).keys().collect::<Vec<_>>(),
        all.keys().collect::<Vec<_>>()
    );
    assert!(per_room(&one).values().all(|&c| c == 1));
    // Each kept query is its room's first.
    for q in &one.queries {
        let first = raw
            .queries
            .iter()
            .find(|r| r.room_key == q.room_key)
            .unwrap();
        assert_eq!(q, first);
    }
    assert_eq!(raw.with_queries_per_room(usize::MAX), raw);
}
