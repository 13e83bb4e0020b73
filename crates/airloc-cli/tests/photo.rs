//! The SuperPoint front end through the binary: `airloc extract` writes the release's
//! `points/<id>.pkl`, `airloc locate --image --seg` answers from a photo, bad input is refused.

use std::path::{Path, PathBuf};
mod common;
use common::{airloc, failed, text};

use airloc_data::reloc::read_points_file;
use airloc_model::parity::max_abs_diff;
use airloc_model::state::StateDict;

fn parity(name: &str) -> PathBuf {
    airloc_testkit::parity().join(name)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The SuperPoint settings the fixture was written with (`superpoint_manifest.json`): its
/// resize bounds and detection threshold, as `extract` / `locate` flags.
fn fixture_settings() -> Vec<String> {
    let path = parity("superpoint_manifest.json");
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let number = |v: &serde_json::Value, key: &str| {
        v.as_f64()
            .unwrap_or_else(|| panic!("{}: `{key}` is not a number", path.display()))
    };
    let pre = &m["preprocess"];
    vec![
        "--min-size".into(),
        (number(&pre["min_size"], "preprocess.min_size") as u64).to_string(),
        "--max-size".into(),
        (number(&pre["max_size"], "preprocess.max_size") as u64).to_string(),
        "--threshold".into(),
        // Printed with all its digits: the threshold must reach the binary exactly.
        format!("{:?}", number(&m["threshold"], "threshold")),
    ]
}

/// Height and width of the fixture's photo.
fn photo_size() -> (u32, u32) {
    let img = image::open(parity("superpoint_image.png")).unwrap();
    (img.height(), img.width())
}

fn write_stripes_mask(path: &Path, height: u32, width: u32, stripes: u32, flip: bool) {
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(width, height, |x, _| {
        let x = if flip { width - 1 - x } else { x };
        image::Luma([(x * stripes / width + 1) as u16])
    });
    img.save(path).unwrap();
}

#[test]
fn extract_writes_the_release_keypoints_in_the_release_layout() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("room/raw_data");
    std::fs::create_dir_all(&raw).unwrap();
    std::fs::copy(parity("superpoint_image.png"), raw.join("0_rgb.png")).unwrap();
    // Files that are not `_rgb` photos are left alone when `_rgb` photos exist.
    let (h, w) = photo_size();
    write_stripes_mask(&raw.join("0_instance-seg.png"), h, w, 6, false);
    let weights = parity("superpoint_dataparallel.pth");
    let settings = fixture_settings();
    let mut args = vec!["extract", "--image", s(&raw), "--superpoint", s(&weights)];
    args.extend(settings.iter().map(String::as_str));
    let o = airloc(&args);
    assert!(o.status.success(), "{}", text(&o));
    let out = dir.path().join("room/points");
    let files: Vec<_> = std::fs::read_dir(&out).unwrap().collect();
    assert_eq!(files.len(), 1, "one photo, one keypoints file");
    let (points, descs) = read_points_file(&out.join("0.pkl")).unwrap();
    let cases = StateDict::load(parity("superpoint_cases.safetensors")).unwrap();
    let expected = &cases.tensors["points"].data;
    let expected_descs = &cases.tensors["point_descs"].data;
    assert_eq!(points.len(), expected.len() / 2);
    assert!(!points.is_empty(), "the fixture's photo gives keypoints");
    // Same positions (order within the fixture's one near-tie aside), same descriptors.
    for (k, p) in points.iter().enumerate() {
        let e = (0..expected.len() / 2)
            .find(|&e| expected[2 * e] == p[0] && expected[2 * e + 1] == p[1])
            .unwrap_or_else(|| panic!("keypoint {p:?} is not the release's"));
        let worst = max_abs_diff(
            &descs[k * 256..(k + 1) * 256],
            &expected_descs[e * 256..(e + 1) * 256],
        );
        assert!(worst <= 1e-4, "keypoint {k}: descriptor error {worst}");
    }
    // A second run keeps the file; --overwrite rewrites it.
    let o = airloc(&args);
    assert!(
        text(&o).contains("0 images extracted") && text(&o).contains("1 already there"),
        "{}",
        text(&o)
    );
    args.push("--overwrite");
    let o = airloc(&args);
    assert!(text(&o).contains("1 images extracted"), "{}", text(&o));
    // One photo named by its path: the same file, beside the photo's folder, its id without
    // `_rgb`.
    let again = std::fs::read(out.join("0.pkl")).unwrap();
    std::fs::remove_file(out.join("0.pkl")).unwrap();
    let photo = raw.join("0_rgb.png");
    let mut args = vec!["extract", "--image", s(&photo), "--superpoint", s(&weights)];
    args.extend(settings.iter().map(String::as_str));
    let o = airloc(&args);
    assert!(text(&o).contains("1 images extracted"), "{}", text(&o));
    assert_eq!(std::fs::read(out.join("0.pkl")).unwrap(), again);
}

#[test]
fn locate_answers_from_a_photo_and_its_segmentation() {
    // A building of two rooms: the test image, and its mirror image, each with its own stripes.
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let src = image::open(parity("superpoint_image.png"))
        .unwrap()
        .to_luma8();
    let flipped = image::imageops::flip_horizontal(&src);
    let weights = parity("superpoint_dataparallel.pth");
    let settings = fixture_settings();
    let (h, w) = (src.height(), src.width());
    for (room, img, flip) in [("plain", &src, false), ("mirror", &flipped, true)] {
        let raw = data.join(format!(
            "database_raw/synthetic/building/rooms/{room}/raw_data"
        ));
        std::fs::create_dir_all(&raw).unwrap();
        for id in 0..2 {
            img.save(raw.join(format!("{id}_rgb.png"))).unwrap();
            write_stripes_mask(&raw.join(format!("{id}_instance-seg.png")), h, w, 6, flip);
        }
        let mut args = vec!["extract", "--image", s(&raw), "--superpoint", s(&weights)];
        args.extend(settings.iter().map(String::as_str));
        let o = airloc(&args);
        assert!(o.status.success(), "{}", text(&o));
    }
    let db = dir.path().join("db.safetensors");
    let nv = parity("netvlad.pth");
    let o = airloc(&[
        "db",
        "build",
        "--data",
        s(&data),
        "--k",
        "2",
        "--netvlad",
        s(&nv),
        "--out",
        s(&db),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let raw = data.join("database_raw/synthetic/building/rooms/mirror/raw_data");
    let (photo, seg) = (raw.join("0_rgb.png"), raw.join("0_instance-seg.png"));
    let mut args = vec![
        "locate",
        "--db",
        s(&db),
        "--netvlad",
        s(&nv),
        "--method",
        "appearance",
        "--image",
        s(&photo),
        "--mask",
        s(&seg),
        "--superpoint",
        s(&weights),
        "--json",
        "-",
    ];
    args.extend(settings.iter().map(String::as_str));
    let o = airloc(&args);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["ranked"][0]["room"], "synthetic_building_mirror", "{v}");
    // A database photo matches its own room object for object: raw score = object count.
    let raw_score = v["ranked"][0]["raw"].as_f64().unwrap();
    let objects = v["objects"].as_f64().unwrap();
    assert!((raw_score - objects).abs() < 1e-3, "{v}");

    // Bad input: a mask of another size, an RGB mask, a photo that is not an image, another
    // network's weights. Each names the file.
    let small = dir.path().join("small.png");
    write_stripes_mask(&small, 100, 100, 6, false);
    let rgb = dir.path().join("rgb.png");
    image::RgbImage::new(w, h).save(&rgb).unwrap();
    let junk = dir.path().join("junk.png");
    std::fs::write(&junk, b"not a png").unwrap();
    for (p, m, w, says) in [
        (&photo, &small, &weights, "mask is 100 x 100"),
        (&photo, &rgb, &weights, "grey instance mask"),
        (&junk, &seg, &weights, "not a readable image"),
        (&photo, &seg, &nv, "this is a NetVLAD checkpoint"),
    ] {
        let o = airloc(&[
            "locate",
            "--db",
            s(&db),
            "--netvlad",
            s(&nv),
            "--image",
            s(p),
            "--mask",
            s(m),
            "--superpoint",
            s(w),
        ]);
        let t = failed(&o, 1);
        assert!(t.contains(says), "expected `{says}` in: {t}");
        let named = [p, m, w]
            .iter()
            .any(|f| t.contains(f.file_name().unwrap().to_str().unwrap()));
        assert!(named, "no file named in: {t}");
    }
}
