//! Broken files give errors that name the file and what was expected, never a panic, and never a
//! silently partial dataset.

use std::fs;
use std::path::{Path, PathBuf};

use airloc_data::assemble;
use airloc_data::pickle_write::{Py, TensorOut, dumps};
use airloc_data::reloc;
use airloc_data::scene::SceneData;
use airloc_data::synth::write_mask_png;

fn fixture() -> PathBuf {
    airloc_testkit::reloc_mini()
}

fn copy_dir(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for e in fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            fs::copy(e.path(), target).unwrap();
        }
    }
}

/// A writable copy of one fixture scene (database and query file).
fn scene_copy() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let scene = "oCRb3CgUXcf";
    copy_dir(
        &fixture().join("database_raw/mp3d").join(scene),
        &dir.path().join("database_raw/mp3d").join(scene),
    );
    fs::create_dir_all(dir.path().join("data")).unwrap();
    fs::copy(
        fixture().join("data").join(format!("{scene}.pkl")),
        dir.path().join(format!("data/{scene}.pkl")),
    )
    .unwrap();
    let room = reloc::room_dir(dir.path(), "mp3d", scene, "office");
    (dir, room)
}

fn expect_err<T>(r: airloc_data::Result<T>, must_contain: &[&str]) {
    let Err(e) = r else {
        panic!("expected an error mentioning {must_contain:?}, got a value");
    };
    let msg = e.to_string();
    for m in must_contain {
        assert!(msg.contains(m), "error `{msg}` should mention `{m}`");
    }
}

#[test]
fn truncated_and_corrupted_pickles() {
    let (dir, room) = scene_copy();
    let file = room.join("points/1.pkl");
    let bytes = fs::read(&file).unwrap();
    for cut in [0, 1, 50, 6000, bytes.len() / 2, bytes.len() - 1] {
        fs::write(&file, &bytes[..cut]).unwrap();
        expect_err(reloc::read_database_image(&room, 1), &["points/1.pkl"]);
    }
    let mut flipped = bytes.clone();
    flipped[6100] ^= 0xff; // inside the first storage's legacy header
    fs::write(&file, &flipped).unwrap();
    // Refused naming the file, or read as the file was before the flip (the byte carried no
    // number); anything else is a silent corruption.
    match reloc::read_points_file(&file) {
        Err(e) => assert!(e.to_string().contains("points/1.pkl"), "{e}"),
        Ok(read) => {
            let original = dir.path().join("original.pkl");
            fs::write(&original, &bytes).unwrap();
            let want = reloc::read_points_file(&original).unwrap();
            let bits = |(p, d): &(Vec<[f32; 2]>, Vec<f32>)| {
                (
                    p.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    d.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                )
            };
            assert_eq!(
                bits(&read),
                bits(&want),
                "a flipped header byte changed the numbers"
            );
        }
    }
    // Never a partial database: the room with the broken file fails the whole scene.
    fs::write(&file, &bytes[..100]).unwrap();
    expect_err(
        assemble::database(dir.path(), "oCRb3CgUXcf", 2),
        &["points/1.pkl"],
    );
    // K = 1 does not read image 1, so it still works.
    assert_eq!(
        assemble::database(dir.path(), "oCRb3CgUXcf", 1)
            .unwrap()
            .places
            .len()
            + assemble::database(dir.path(), "oCRb3CgUXcf", 1)
                .unwrap()
                .skipped
                .len(),
        3
    );
}

#[test]
fn pickles_of_the_wrong_shape() {
    let (_dir, room) = scene_copy();
    let file = room.join("points/0.pkl");
    let cases: Vec<(Py, Vec<&str>)> = vec![
        (Py::List(vec![]), vec!["expected a dict, found a list"]),
        (
            Py::Dict(vec![(
                Py::Str("point_descs".into()),
                TensorOut::f32(&[0.0; 256], &[1, 256]),
            )]),
            vec!["`points`", "missing"],
        ),
        (
            Py::Dict(vec![
                (
                    Py::Str("points".into()),
                    TensorOut::f32(&[1.0, 2.0], &[1, 2]),
                ),
                (
                    Py::Str("point_descs".into()),
                    TensorOut::f32(&[0.0; 256], &[1, 256]),
                ),
            ]),
            vec!["`points`", "integer pixel positions", "F32"],
        ),
        (
            Py::Dict(vec![
                (Py::Str("points".into()), TensorOut::i64(&[1, 2], &[2])),
                (
                    Py::Str("point_descs".into()),
                    TensorOut::f32(&[0.0; 256], &[1, 256]),
                ),
            ]),
            vec!["`points`", "N x 2", "[2]"],
        ),
        (
            Py::Dict(vec![
                (Py::Str("points".into()), TensorOut::i64(&[1, 2], &[1, 2])),
                (
                    Py::Str("point_descs".into()),
                    TensorOut::f32(&[0.0; 128], &[1, 128]),
                ),
            ]),
            vec!["`point_descs`", "N x 256", "[1, 128]"],
        ),
        (
            Py::Dict(vec![
                (
                    Py::Str("points".into()),
                    TensorOut::i64(&[1, 2, 3, 4], &[2, 2]),
                ),
                (
                    Py::Str("point_descs".into()),
                    TensorOut::f32(&[0.0; 256], &[1, 256]),
                ),
            ]),
            vec!["1 descriptors for 2 points"],
        ),
        (
            Py::Dict(vec![(Py::Str("points".into()), Py::Str("no".into()))]),
            vec!["`points`", "expected a tensor, found a str"],
        ),
    ];
    for (value, words) in cases {
        fs::write(&file, dumps(&value, 4)).unwrap();
        let mut must = vec!["points/0.pkl"];
        must.extend(words);
        expect_err(reloc::read_database_image(&room, 0), &must);
    }
}

#[test]
fn masks_that_do_not_fit() {
    let (_dir, room) = scene_copy();
    let mask = room.join("raw_data/0_instance-seg.png");
    write_mask_png(&mask, &vec![0u16; 100 * 50], 100, 50).unwrap();
    expect_err(
        reloc::read_database_image(&room, 0),
        &["0_instance-seg.png", "outside the 50 x 100 mask"],
    );
    fs::write(&mask, b"not a png").unwrap();
    expect_err(
        reloc::read_database_image(&room, 0),
        &["0_instance-seg.png", "not a readable PNG"],
    );
    // An 8-bit mask is accepted and read as ids.
    let img = image::GrayImage::from_pixel(1920, 1080, image::Luma([3u8]));
    img.save(&mask).unwrap();
    let objects = reloc::read_database_image(&room, 0).unwrap().objects;
    assert_eq!(objects.len(), 1);
    assert_eq!(objects[0].id, "3");
}

#[test]
fn missing_files_and_folders() {
    let (dir, room) = scene_copy();
    // An image whose points file is missing: named, for the image alone and for the scene.
    fs::remove_file(room.join("points/1.pkl")).unwrap();
    expect_err(reloc::read_database_image(&room, 1), &["points/1.pkl"]);
    expect_err(
        SceneData::read_release(dir.path(), "oCRb3CgUXcf"),
        &["points/1.pkl"],
    );
    fs::remove_file(room.join("raw_data/2_instance-seg.png")).unwrap();
    expect_err(
        reloc::read_database_image(&room, 2),
        &["2_instance-seg.png"],
    );
    expect_err(
        assemble::database(dir.path(), "nosuchscene", 1),
        &["no building `nosuchscene`"],
    );
    expect_err(
        assemble::queries(dir.path(), "Mg6CBVoZT28", 1),
        &["data/Mg6CBVoZT28.pkl"],
    );
    expect_err(
        reloc::read_query_file(&dir.path().join("data/missing.pkl")),
        &["missing.pkl"],
    );
    expect_err(
        SceneData::load_cache(&dir.path().join("nothing.safetensors")),
        &["nothing.safetensors"],
    );
    // A query file of another shape names the field.
    let q = dir.path().join("data/oCRb3CgUXcf.pkl");
    fs::write(
        &q,
        dumps(
            &Py::Dict(vec![(
                Py::Str("images".into()),
                Py::List(vec![Py::Dict(vec![])]),
            )]),
            4,
        ),
    )
    .unwrap();
    expect_err(
        reloc::read_query_file(&q),
        &["oCRb3CgUXcf.pkl", "images[0].points"],
    );
}

#[test]
fn a_corrupted_cache_is_refused() {
    let (dir, _) = scene_copy();
    let scene = SceneData::read_release(dir.path(), "oCRb3CgUXcf").unwrap();
    let path = dir.path().join("cache/oCRb3CgUXcf.safetensors");
    scene.save_cache(&path).unwrap();
    let bytes = fs::read(&path).unwrap();
    for cut in [0, 8, 100, bytes.len() / 3, bytes.len() - 4] {
        fs::write(&path, &bytes[..cut]).unwrap();
        expect_err(SceneData::load_cache(&path), &["oCRb3CgUXcf.safetensors"]);
    }
}

/// A `points/<id>.pkl` of `n` keypoints at `(row, col)`s, descriptors from `desc(i)`.
fn points_pickle(points: &[[i64; 2]], desc: impl Fn(usize) -> f32) -> Vec<u8> {
    let flat: Vec<i64> = points.iter().flatten().copied().collect();
    let descs: Vec<f32> = (0..points.len() * 256).map(desc).collect();
    dumps(
        &Py::Dict(vec![
            (
                Py::Str("points".into()),
                TensorOut::i64(&flat, &[points.len(), 2]),
            ),
            (
                Py::Str("point_descs".into()),
                TensorOut::f32(&descs, &[points.len(), 256]),
            ),
        ]),
        4,
    )
}

#[test]
fn non_finite_numbers_are_refused_where_they_are_read() {
    let (dir, room) = scene_copy();
    // A NaN descriptor: the file, the field and the first bad index (row, column).
    let file = room.join("points/0.pkl");
    fs::write(
        &file,
        points_pickle(&[[1, 2], [3, 4]], |i| if i == 300 { f32::NAN } else { 0.1 }),
    )
    .unwrap();
    expect_err(
        reloc::read_database_image(&room, 0),
        &[
            "points/0.pkl",
            "`point_descs`",
            "NaN at index 300",
            "row 1, column 44",
        ],
    );
    // An infinite one.
    fs::write(
        &file,
        points_pickle(&[[1, 2]], |i| if i == 7 { f32::INFINITY } else { 0.1 }),
    )
    .unwrap();
    expect_err(
        reloc::read_database_image(&room, 0),
        &[
            "points/0.pkl",
            "`point_descs`",
            "inf at index 7",
            "row 0, column 7",
        ],
    );
    // A negative position.
    fs::write(&file, points_pickle(&[[5, 6], [-1, 4]], |_| 0.1)).unwrap();
    expect_err(
        reloc::read_database_image(&room, 0),
        &[
            "points/0.pkl",
            "non-negative",
            "value -1 at index 2 (point 1, row)",
        ],
    );

    // The query file: descriptors and relative distances.
    let query = |descs: Vec<f32>, rel: [f64; 3]| {
        dumps(
            &Py::Dict(vec![(
                Py::Str("images".into()),
                Py::List(vec![Py::Dict(vec![
                    (
                        Py::Str("points".into()),
                        Py::List(vec![TensorOut::i64(&[1, 2], &[1, 2])]),
                    ),
                    (
                        Py::Str("descs".into()),
                        Py::List(vec![TensorOut::f32(&descs, &[1, 256])]),
                    ),
                    (Py::Str("ids".into()), Py::List(vec![Py::Str("3".into())])),
                    (
                        Py::Str("room_image_name".into()),
                        Py::List(vec![Py::Str("office".into()), Py::Str("0_rgb.png".into())]),
                    ),
                    (
                        Py::Str("relative_distance".into()),
                        Py::List(vec![Py::List(rel.iter().map(|&v| Py::Float(v)).collect())]),
                    ),
                ])]),
            )]),
            4,
        )
    };
    let qfile = dir.path().join("data/q.pkl");
    let mut descs = vec![0.1f32; 256];
    fs::write(&qfile, query(descs.clone(), [0.0, 1.0, 2.0])).unwrap();
    assert_eq!(reloc::read_query_file(&qfile).unwrap().len(), 1);
    descs[255] = f32::NEG_INFINITY;
    fs::write(&qfile, query(descs, [0.0, 1.0, 2.0])).unwrap();
    expect_err(
        reloc::read_query_file(&qfile),
        &["q.pkl", "`images[0].descs[0]`", "-inf at index 255"],
    );
    fs::write(&qfile, query(vec![0.1; 256], [0.0, f64::NAN, 2.0])).unwrap();
    expect_err(
        reloc::read_query_file(&qfile),
        &[
            "q.pkl",
            "`images[0].relative_distance[0]`",
            "NaN at index 1",
        ],
    );
}

#[test]
fn degenerate_objects_have_finite_features_or_are_left_out() {
    use airloc_data::features::{FeatureError, geometric_features};
    // Every keypoint on one pixel: no spread, one non-zero singular value; all finite.
    let f = geometric_features(&[[40.0, 70.0]; 6]).unwrap();
    assert!(f.iter().all(|v| v.is_finite()), "{f:?}");
    assert_eq!((f[2], f[3], f[6], f[7], f[11]), (0.0, 0.0, 0.0, 0.0, 0.0));
    assert!((f[10] - (6.0f32).sqrt() * (40.0f32.hypot(70.0))).abs() < 1e-3);
    // At the origin everything is zero, still finite.
    assert_eq!(geometric_features(&[[0.0, 0.0]; 4]).unwrap(), [0.0; 12]);
    // One keypoint has no spread to measure.
    assert_eq!(
        geometric_features(&[[1.0, 1.0]]),
        Err(FeatureError::TooFewKeypoints(1))
    );
    assert_eq!(
        geometric_features(&[[1.0, f64::NAN], [2.0, 2.0]]),
        Err(FeatureError::NonFinite)
    );

    // A place: objects of 3 keypoints or fewer are left out; two objects of one image with one
    // instance id are one object with two views (features averaged).
    let object = |id: &str, n: usize, at: f32| reloc::RawObject {
        id: id.into(),
        points: (0..n).map(|k| [at + k as f32, at]).collect(),
        descs: vec![0.1; n * 256],
    };
    let image = reloc::ImageObjects {
        name: "x".into(),
        objects: vec![
            object("1", 1, 5.0),
            object("2", 3, 5.0),
            object("3", 8, 10.0),
            object("3", 8, 30.0),
        ],
    };
    let place = assemble::assemble_place("room", &[&image], vec![0]);
    assert_eq!(place.objects.len(), 1);
    assert_eq!(place.objects[0].views.len(), 2);
    assert!(place.objects[0].features.iter().all(|v| v.is_finite()));

    // An image with no objects, and a room whose images have 4 objects or fewer: the room is
    // left out of the database and counted, not an error.
    let (dir, _) = scene_copy();
    let mut scene = SceneData::read_release(dir.path(), "oCRb3CgUXcf").unwrap();
    for (_, img) in &mut scene.rooms[0].images {
        img.objects.clear();
    }
    for (_, img) in scene.rooms[1].images.iter_mut() {
        img.objects.truncate(4);
    }
    let split = assemble::database_of(&scene, 2).unwrap();
    let left_out: Vec<&(String, usize)> = split.skipped.iter().take(2).collect();
    assert_eq!(left_out.len(), 2, "{:?}", split.skipped);
    assert!(left_out[0].1 == 0 && left_out[1].1 <= 4, "{left_out:?}");
}

#[test]
fn a_cache_whose_header_or_numbers_are_damaged_is_refused() {
    let (dir, _) = scene_copy();
    let scene = SceneData::read_release(dir.path(), "oCRb3CgUXcf").unwrap();
    let path = dir.path().join("cache/oCRb3CgUXcf.safetensors");
    scene.save_cache(&path).unwrap();
    let good = fs::read(&path).unwrap();
    // A header length larger than the file.
    let mut bytes = good.clone();
    bytes[..8].copy_from_slice(&(good.len() as u64 * 4).to_le_bytes());
    fs::write(&path, &bytes).unwrap();
    expect_err(SceneData::load_cache(&path), &["oCRb3CgUXcf.safetensors"]);
    // The last descriptor's last float turned into a NaN: named, with its index.
    let mut bytes = good.clone();
    let n = bytes.len();
    bytes[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
    fs::write(&path, &bytes).unwrap();
    let last_is_desc = SceneData::load_cache(&path);
    let msg = last_is_desc.expect_err("a NaN").to_string();
    // The tensor whose data ends the file, and its last element's index.
    let st = safetensors::SafeTensors::deserialize(&good).unwrap();
    let end = |v: &safetensors::tensor::TensorView| {
        v.data().as_ptr() as usize + v.data().len() - good.as_ptr() as usize
    };
    let (name, last) = st
        .tensors()
        .into_iter()
        .max_by_key(|(_, v)| end(v))
        .unwrap();
    assert_eq!(end(&last), good.len());
    let index = last.data().len() / 4 - 1;
    for says in [
        "oCRb3CgUXcf.safetensors".to_string(),
        name.clone(),
        format!("value NaN at index {index}"),
        "not finite".into(),
    ] {
        assert!(msg.contains(&says), "`{says}` in: {msg}");
    }
    // Flipped bits anywhere (a deterministic sweep): an error or a scene, never a panic, and a
    // scene that loads has only finite numbers.
    for (at, bytes) in airloc_testkit::bit_flips(&good, 300, 0x2545_f491_4f6c_dd1du64) {
        fs::write(&path, &bytes).unwrap();
        if let Ok(s) = SceneData::load_cache(&path) {
            let finite = s
                .rooms
                .iter()
                .flat_map(|r| r.images.iter().map(|(_, i)| i))
                .chain(s.queries.iter().map(|q| &q.image))
                .flat_map(|i| i.objects.iter())
                .all(|o| {
                    o.descs
                        .iter()
                        .chain(o.points.iter().flatten())
                        .all(|v| v.is_finite())
                });
            assert!(finite, "byte {at}: a non-finite value got through");
        }
    }
}

#[test]
fn a_partial_import_hides_no_scene() {
    let dir = tempfile::tempdir().unwrap();
    copy_dir(&fixture(), dir.path());
    let all = airloc_data::Dataset::open(dir.path())
        .unwrap()
        .scenes()
        .to_vec();
    assert!(all.len() >= 2, "{all:?}");
    // Import only the first scene into the cache.
    let first = SceneData::read_release(dir.path(), &all[0]).unwrap();
    first
        .save_cache(&airloc_data::scene::cache_path(
            &dir.path().join("cache"),
            &all[0],
        ))
        .unwrap();
    let ds = airloc_data::Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.scenes(), all.as_slice());
    // The other scene loads from the release's layout, and matches a fresh read.
    let other = ds.load(&all[1]).unwrap();
    assert_eq!(other, SceneData::read_release(dir.path(), &all[1]).unwrap());
    // A scene that is nowhere: named, with the list.
    let err = ds.load("NoSuchScene").unwrap_err().to_string();
    assert!(
        err.contains("unknown building `NoSuchScene`") && err.contains(&all[0]),
        "{err}"
    );
}
