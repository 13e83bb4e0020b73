//! Room databases saved and loaded, one query answered from files, and the errors users meet.

mod common;

use airloc_data::reloc::{read_image, room_dir};
use airloc_infer::eval::{EvalOptions, Scope};
use airloc_infer::methods::wants_of;
use airloc_infer::{
    Encoders, Ensemble, InferError, Method, RoomDatabase, SceneDatabase, evaluate, locate,
};
use airloc_model::{Device, NetVladConfig};
use common::*;

/// `locate` on every query of a saved database answers as `evaluate` counts, in both scopes:
/// all rooms of the database (the release's protocol) or the query's own building's.
#[test]
fn a_saved_database_answers_as_the_evaluation_does() {
    let enc = encoders();
    let scenes = scenes();
    let wants = wants_of(&Method::ALL);
    let db = RoomDatabase::build(&enc, &scenes, 2, wants).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    db.save(&path).unwrap();
    let loaded = RoomDatabase::load(&path, &Device::flex()).unwrap();
    loaded.check_encoders(&enc, &path).unwrap();
    assert_eq!(loaded.k, 2);
    assert_eq!(loaded.room_count(), db.room_count());

    for scope in Scope::ALL {
        let opts = EvalOptions {
            scope,
            ks: vec![2],
            methods: Method::ALL.to_vec(),
            ..EvalOptions::default()
        };
        let report = evaluate(&enc, &scenes, &opts, &|_, _| {}).unwrap();
        for method in Method::ALL {
            let (mut correct, mut asked, mut geometry) = (0, 0, 0);
            for s in &scenes {
                let only = (scope == Scope::Building).then_some(s.scene.as_str());
                for q in &s.queries {
                    let Ok(a) = locate(
                        &loaded,
                        &enc,
                        &[q.image.clone()],
                        method,
                        Ensemble::default(),
                        only,
                    ) else {
                        continue; // 4 objects or fewer: left out by the evaluation too
                    };
                    // A query whose room the database left out is asked: never correct.
                    asked += 1;
                    correct += (a.ranked[0].room == q.room_key) as usize;
                    geometry += a.used_geometry as usize;
                }
            }
            let ens = (method == Method::Airloc).then(Ensemble::default);
            let row = report.row(method, 2, ens).unwrap();
            eprintln!(
                "scope {}, {}: locate {correct}/{asked}, eval accuracy {:.4}",
                scope.name(),
                method.name(),
                row.accuracy
            );
            assert_eq!(asked, row.queries, "{}", method.name());
            assert_eq!(
                correct as f64 / asked as f64,
                row.accuracy,
                "{}",
                method.name()
            );
            assert_eq!(geometry, row.used_geometry, "{}", method.name());
        }
    }
}

#[test]
fn a_database_image_located_from_its_files_finds_its_own_room() {
    let enc = encoders();
    let s = one_scene();
    let db = RoomDatabase::build(
        &enc,
        std::slice::from_ref(&s),
        1,
        wants_of(&[Method::Airloc]),
    )
    .unwrap();
    for room in &db.scenes[0].rooms.keys {
        let name = room.rsplit('_').next().unwrap();
        let dir = room_dir(&reloc_dir(), &s.dataset, &s.scene, name);
        let image = read_image(
            &dir.join("points/0.pkl"),
            &dir.join("raw_data/0_instance-seg.png"),
            "0".into(),
        )
        .unwrap();
        let a = locate(
            &db,
            &enc,
            &[image],
            Method::Airloc,
            Ensemble::default(),
            None,
        )
        .unwrap();
        assert_eq!(&a.ranked[0].room, room);
        // Every object matches itself: the raw score is the object count.
        assert!(
            (a.ranked[0].raw - a.objects as f32).abs() < 1e-4,
            "{:?}",
            a.ranked[0]
        );
    }
}

#[test]
fn a_database_refuses_other_weights() {
    let enc = encoders();
    let s = one_scene();
    let db = RoomDatabase::build(
        &enc,
        std::slice::from_ref(&s),
        1,
        wants_of(&[Method::Airloc]),
    )
    .unwrap();
    // The same weights from the DataParallel file are accepted.
    let p = parity_dir();
    let same = Encoders::load(
        Device::flex(),
        &p.join("netvlad_dataparallel.pth"),
        Some(&p.join("geometry_dataparallel.pth")),
        None,
    )
    .unwrap();
    db.check_encoders(&same, "db".as_ref()).unwrap();
    // Fresh weights (the release's initialisation from the same centroids) are not.
    let cfg = NetVladConfig::new();
    let fresh = cfg
        .init_from_centroids(&enc.netvlad().centroids_vec(), &Device::flex())
        .unwrap();
    let other = Encoders::new(Device::flex(), fresh, None, None);
    let err = db
        .check_encoders(&other, "db.safetensors".as_ref())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("db.safetensors") && err.contains("NetVLAD weights"),
        "{err}"
    );
}

#[test]
fn bad_requests_name_what_is_wrong() {
    let enc = encoders();
    let s = one_scene();
    // K larger than the 3 images a room has.
    let err = SceneDatabase::build(&enc, &s, 4, Default::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("K = 4") && err.contains("image 3"), "{err}");
    // A checkpoint is not a database.
    let err = RoomDatabase::load(&parity_dir().join("netvlad.pth"), &Device::flex())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("netvlad.pth") && err.contains("not a room database"),
        "{err}"
    );
    // A geometry checkpoint given as NetVLAD.
    let err = Encoders::load(
        Device::flex(),
        &parity_dir().join("geometry_small.pth"),
        None,
        None,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        err.contains("geometry_small.pth") && err.contains("this is a geometry-module checkpoint"),
        "{err}"
    );
    // airloc without geometry weights.
    let no_geo = Encoders::load(
        Device::flex(),
        &parity_dir().join("netvlad.pth"),
        None,
        None,
    )
    .unwrap();
    let opts = EvalOptions::default();
    let err = evaluate(&no_geo, &[s.clone()], &opts, &|_, _| {}).unwrap_err();
    assert!(
        matches!(err, InferError::Input(_)) && err.to_string().contains("--geometry"),
        "{err}"
    );
    // A query with too few objects.
    let mut q = s.queries[0].image.clone();
    q.objects.truncate(2);
    let db = RoomDatabase::build(&no_geo, &[s], 1, Default::default()).unwrap();
    let err = locate(
        &db,
        &no_geo,
        &[q],
        Method::Appearance,
        Ensemble::default(),
        None,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("objects with more than 3 keypoints"), "{err}");
}

/// Bit flips in a saved database: each load gives an error or a database, never a panic, and a
/// database that loads holds only finite numbers (a deterministic sweep).
#[test]
fn flipped_bits_in_a_database_never_panic() {
    let enc = encoders();
    let db = RoomDatabase::build(&enc, &[one_scene()], 1, wants_of(&[Method::Airloc])).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    db.save(&path).unwrap();
    let good = std::fs::read(&path).unwrap();
    for (at, bytes) in airloc_testkit::bit_flips(&good, 200, 0x853c_49e6_748f_ea9bu64) {
        std::fs::write(&path, &bytes).unwrap();
        if let Ok(loaded) = RoomDatabase::load(&path, &Device::flex()) {
            for s in &loaded.scenes {
                let v = airloc_model::nn::to_vec(s.rooms.objects.clone());
                assert!(v.iter().all(|x| x.is_finite()), "byte {at}: NaN loaded");
            }
        }
    }
}
