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
    airloc_data::fixtures::reloc_mini()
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

fn expect_err<T: std::fmt::Debug>(r: airloc_data::Result<T>, must_contain: &[&str]) {
    let msg = r.expect_err("expected an error").to_string();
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
    let r = reloc::read_points_file(&file);
    if let Err(e) = &r {
        assert!(e.to_string().contains("points/1.pkl"));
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
    fs::remove_file(room.join("raw_data/2_instance-seg.png")).unwrap();
    expect_err(
        reloc::read_database_image(&room, 2),
        &["2_instance-seg.png"],
    );
    expect_err(
        assemble::database(dir.path(), "nosuchscene", 1),
        &["no scene `nosuchscene`"],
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
