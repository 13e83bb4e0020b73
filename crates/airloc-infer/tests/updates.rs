//! Rooms updated in place (an image more, a room deleted) and queries answered in batches: what
//! `airloc serve` does between requests.

mod common;

use airloc_infer::methods::wants_of;
use airloc_infer::{Ensemble, Method, Query, RoomDatabase, locate, locate_batch};
use airloc_model::Device;
use airloc_model::nn::to_vec;
use common::*;

// The project's NaN-safe comparison: infinite on a NaN, an infinity or a length mismatch.
use airloc_model::parity::max_abs_diff as max_diff;

/// A database keeps its rooms' images through a save; a room given its second image is the
/// room a K = 2 build makes (NetVLAD batched differently: rounding), and the file written
/// after the update reads back as it was written.
#[test]
fn a_room_given_an_image_more_is_the_room_built_with_both() {
    let enc = encoders();
    let s = one_scene();
    let wants = wants_of(&Method::ALL);
    let one = RoomDatabase::build(&enc, std::slice::from_ref(&s), 1, wants).unwrap();
    let two = RoomDatabase::build(&enc, std::slice::from_ref(&s), 2, wants).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.safetensors");
    one.save(&path).unwrap();
    let loaded = RoomDatabase::load(&path, &Device::flex()).unwrap();
    let (a, b) = (&one.scenes[0], &loaded.scenes[0]);
    assert_eq!(a.sources, b.sources, "the rooms' images survive a save");
    let room = &s.rooms[0];
    let key = s.room_key(&room.name);
    let first = &b.sources.as_ref().unwrap()[b.room_index(&key).unwrap()];
    assert_eq!(first.len(), 1);
    assert_eq!(first[0], room.images[0].1);

    let updated = b
        .with_image(&enc, wants, &key, room.images[1].1.clone())
        .unwrap();
    let (p, q) = (
        updated.room_index(&key).unwrap(),
        two.scenes[0].room_index(&key).unwrap(),
    );
    assert_eq!(updated.rooms.len(), b.rooms.len());
    assert_eq!(
        updated.rooms.place_features(p),
        two.scenes[0].rooms.place_features(q),
        "the features are the mean over both images"
    );
    let rows = |db: &airloc_infer::SceneDatabase, p: usize| {
        let d = db.rooms.objects.dims()[1];
        let all = to_vec(db.rooms.objects.clone());
        all[db.rooms.offsets[p] * d..db.rooms.offsets[p + 1] * d].to_vec()
    };
    let err = max_diff(&rows(&updated, p), &rows(&two.scenes[0], q));
    eprintln!("updated room vs K = 2 build: NetVLAD objects differ by {err:.2e}");
    assert!(err < 1e-5, "{err}");
    // The other rooms are untouched.
    for r in 0..b.rooms.len() {
        if r != p {
            assert_eq!(rows(&updated, r), rows(b, r));
        }
    }
    let mut db = loaded.clone();
    db.scenes[0] = updated;
    db.save(&path).unwrap();
    let again = RoomDatabase::load(&path, &Device::flex()).unwrap();
    assert_eq!(again.scenes[0].sources, db.scenes[0].sources);
    assert_eq!(
        to_vec(again.scenes[0].rooms.objects.clone()),
        to_vec(db.scenes[0].rooms.objects.clone())
    );
    assert_eq!(
        to_vec(again.scenes[0].rooms.geometry.clone().unwrap()),
        to_vec(db.scenes[0].rooms.geometry.clone().unwrap())
    );
}

/// Deleting rooms one by one leaves the others as they were; the last one takes the building.
#[test]
fn rooms_deleted_one_by_one_leave_the_others() {
    let enc = encoders();
    let s = one_scene();
    let db = RoomDatabase::build(
        &enc,
        std::slice::from_ref(&s),
        1,
        wants_of(&[Method::Airloc]),
    )
    .unwrap();
    let mut scene = db.scenes[0].clone();
    let keys = scene.rooms.keys.clone();
    for (i, key) in keys.iter().enumerate() {
        match scene.without_room(key, enc.device()).unwrap() {
            Some(next) => {
                assert_eq!(next.rooms.keys, keys[i + 1..].to_vec());
                assert_eq!(next.sources.as_ref().unwrap().len(), keys.len() - i - 1);
                let g = to_vec(next.rooms.geometry.clone().unwrap());
                let all = to_vec(db.scenes[0].rooms.geometry.clone().unwrap());
                let n = g.len() / next.rooms.len();
                assert_eq!(g, all[(i + 1) * n..].to_vec());
                scene = next;
            }
            None => assert_eq!(i, keys.len() - 1, "only the last room takes the building"),
        }
    }
    let err = db.scenes[0]
        .without_room("no_such_room", enc.device())
        .unwrap_err();
    assert!(err.to_string().contains("no_such_room"), "{err}");
}

/// Queries answered in one batch (mixed methods and scopes, one bad) get the answers they get
/// alone, up to the rounding of NetVLAD's padded batch; the bad one gets its error alone.
#[test]
fn a_batch_answers_as_its_queries_alone() {
    let enc = encoders();
    let scenes = scenes();
    let db = RoomDatabase::build(&enc, &scenes, 1, wants_of(&Method::ALL)).unwrap();
    let mut queries = Vec::new();
    for (i, q) in scenes.iter().flat_map(|s| &s.queries).enumerate() {
        queries.push(Query {
            images: vec![q.image.clone()],
            method: [Method::Airloc, Method::Appearance, Method::Gcn][i % 3],
            ensemble: Ensemble::default(),
            scene: (i % 2 == 0).then(|| scenes[0].scene.clone()),
            matches: false,
        });
    }
    queries.push(Query {
        scene: Some("nowhere".into()),
        matches: false,
        ..queries[0].clone()
    });
    let batch = locate_batch(&db, &enc, &queries);
    assert_eq!(batch.len(), queries.len());
    let (mut worst, mut answered) = (0.0f32, 0);
    for (q, b) in queries.iter().zip(&batch) {
        let alone = locate(
            &db,
            &enc,
            &q.images,
            q.method,
            q.ensemble,
            q.scene.as_deref(),
        );
        match (alone, b) {
            (Ok(a), Ok(b)) => {
                answered += 1;
                assert_eq!(a.used_geometry, b.used_geometry);
                assert_eq!(a.objects, b.objects);
                let names = |l: &airloc_infer::Located| {
                    l.ranked.iter().map(|r| r.room.clone()).collect::<Vec<_>>()
                };
                let scores = |l: &airloc_infer::Located| {
                    l.ranked.iter().map(|r| r.score).collect::<Vec<_>>()
                };
                worst = worst.max(max_diff(&scores(&a), &scores(b)));
                assert_eq!(names(&a)[0], names(b)[0]);
            }
            (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string()),
            (a, b) => panic!("alone {a:?}, in the batch {b:?}"),
        }
    }
    eprintln!("{answered} queries answered; scores in the batch differ by at most {worst:.2e}");
    assert!(answered > 10);
    assert!(worst < 1e-4, "{worst}");
    assert!(
        batch
            .last()
            .unwrap()
            .as_ref()
            .is_err_and(|e| e.to_string().contains("nowhere"))
    );
}
