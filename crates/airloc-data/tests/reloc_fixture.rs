//! The reader against `tests/fixtures/reloc110-mini` (written by torch and Pillow).
//!
//! The expected values below were read from the fixture files by an independent reader
//! (Python's pickle machinery with stand-ins for torch's rebuild functions, and a zlib PNG
//! decoder), not by this crate.

use std::path::PathBuf;

use airloc_data::assemble;

/// The release's thresholds, written as REFERENCE.md section 6 gives them (not the crate's
/// constants, so that a wrong constant fails here): an object counts with more than 3
/// keypoints, a room or query with more than 4 objects.
const MIN_KEYPOINTS_EXCLUSIVE: usize = 3;
const MIN_OBJECTS_EXCLUSIVE: usize = 4;
use airloc_data::reloc;

fn fixture() -> PathBuf {
    airloc_testkit::reloc_mini()
}

/// (scene, room, image id, keypoints, [(instance id, keypoints)]).
const DATABASE: &[(&str, &str, u32, usize, &[(u16, usize)])] = &[
    (
        "Mg6CBVoZT28",
        "livingroom",
        0,
        451,
        &[
            (0, 19),
            (18, 178),
            (19, 27),
            (21, 33),
            (22, 2),
            (26, 74),
            (27, 118),
        ],
    ),
    (
        "Mg6CBVoZT28",
        "livingroom",
        1,
        188,
        &[
            (0, 8),
            (18, 101),
            (19, 37),
            (21, 20),
            (25, 1),
            (26, 4),
            (27, 17),
        ],
    ),
    (
        "Mg6CBVoZT28",
        "livingroom",
        2,
        919,
        &[
            (0, 24),
            (18, 29),
            (19, 248),
            (20, 58),
            (21, 489),
            (22, 19),
            (23, 20),
            (25, 31),
            (27, 1),
        ],
    ),
    (
        "Mg6CBVoZT28",
        "office",
        0,
        572,
        &[
            (0, 18),
            (1, 2),
            (2, 199),
            (3, 3),
            (5, 86),
            (7, 158),
            (8, 106),
        ],
    ),
    (
        "Mg6CBVoZT28",
        "office",
        1,
        409,
        &[(0, 11), (2, 8), (3, 12), (4, 374), (5, 4)],
    ),
    (
        "Mg6CBVoZT28",
        "office",
        2,
        534,
        &[
            (0, 10),
            (2, 14),
            (3, 400),
            (4, 72),
            (5, 3),
            (6, 12),
            (8, 23),
        ],
    ),
    (
        "Mg6CBVoZT28",
        "office1",
        0,
        478,
        &[
            (0, 20),
            (11, 10),
            (12, 85),
            (13, 93),
            (14, 160),
            (15, 65),
            (16, 15),
            (17, 30),
        ],
    ),
    (
        "Mg6CBVoZT28",
        "office1",
        1,
        883,
        &[(0, 14), (13, 24), (16, 751), (17, 94)],
    ),
    (
        "Mg6CBVoZT28",
        "office1",
        2,
        824,
        &[(0, 11), (12, 3), (13, 37), (14, 3), (16, 699), (17, 71)],
    ),
    (
        "oCRb3CgUXcf",
        "bathroom",
        0,
        352,
        &[(0, 10), (19, 11), (24, 296), (25, 12), (26, 23)],
    ),
    (
        "oCRb3CgUXcf",
        "bathroom",
        1,
        399,
        &[(0, 21), (19, 129), (20, 7), (23, 110), (24, 120), (26, 12)],
    ),
    (
        "oCRb3CgUXcf",
        "bathroom",
        2,
        427,
        &[
            (0, 20),
            (19, 62),
            (20, 13),
            (23, 22),
            (24, 65),
            (25, 243),
            (26, 2),
        ],
    ),
    (
        "oCRb3CgUXcf",
        "bedroom",
        0,
        292,
        &[(0, 19), (1, 3), (3, 132), (4, 88), (5, 38), (7, 12)],
    ),
    (
        "oCRb3CgUXcf",
        "bedroom",
        1,
        367,
        &[
            (0, 22),
            (1, 16),
            (3, 23),
            (4, 45),
            (5, 157),
            (6, 8),
            (8, 96),
        ],
    ),
    (
        "oCRb3CgUXcf",
        "bedroom",
        2,
        476,
        &[
            (0, 26),
            (1, 5),
            (2, 18),
            (3, 40),
            (4, 208),
            (5, 99),
            (7, 22),
            (8, 58),
        ],
    ),
    (
        "oCRb3CgUXcf",
        "office",
        0,
        419,
        &[(0, 12), (12, 335), (13, 46), (16, 26)],
    ),
    (
        "oCRb3CgUXcf",
        "office",
        1,
        358,
        &[(0, 11), (10, 323), (11, 6), (12, 1), (18, 17)],
    ),
    (
        "oCRb3CgUXcf",
        "office",
        2,
        529,
        &[(0, 13), (10, 4), (12, 439), (13, 42), (16, 31)],
    ),
];

/// (scene, image id, first keypoint (row, col), sum of all descriptor values).
const DATABASE_VALUES: &[(&str, &str, u32, [f32; 2], f64)] = &[
    (
        "Mg6CBVoZT28",
        "livingroom",
        0,
        [410.0, 279.0],
        -19.75892465372897,
    ),
    (
        "Mg6CBVoZT28",
        "office1",
        2,
        [649.0, 579.0],
        -8.631976238622372,
    ),
    (
        "oCRb3CgUXcf",
        "bathroom",
        1,
        [715.0, 420.0],
        54.075082194457494,
    ),
    (
        "oCRb3CgUXcf",
        "office",
        2,
        [515.0, 433.0],
        35.380058181162724,
    ),
];

/// (scene, room key, rgb path, [(id, keypoints)], sum of all descriptor values).
const QUERIES: &[(&str, &str, &str, &[(&str, usize)], f64)] = &[
    (
        "Mg6CBVoZT28",
        "mp3d_Mg6CBVoZT28_office",
        "office/query/0_rgb.png",
        &[
            ("0", 27),
            ("2", 65),
            ("3", 50),
            ("4", 294),
            ("5", 36),
            ("6", 79),
            ("7", 44),
            ("8", 100),
        ],
        -39.079207,
    ),
    (
        "Mg6CBVoZT28",
        "mp3d_Mg6CBVoZT28_office",
        "office/query/1_rgb.png",
        &[("0", 15), ("4", 412), ("5", 9), ("6", 89), ("8", 6)],
        -20.084272,
    ),
    (
        "Mg6CBVoZT28",
        "mp3d_Mg6CBVoZT28_office",
        "office/query/2_rgb.png",
        &[
            ("0", 24),
            ("2", 53),
            ("3", 28),
            ("4", 317),
            ("5", 28),
            ("6", 76),
            ("7", 32),
            ("8", 78),
        ],
        8.088513,
    ),
    (
        "Mg6CBVoZT28",
        "mp3d_Mg6CBVoZT28_office1",
        "office1/query/0_rgb.png",
        &[("0", 14), ("13", 199), ("14", 11), ("16", 489), ("17", 177)],
        -34.630483,
    ),
    (
        "Mg6CBVoZT28",
        "mp3d_Mg6CBVoZT28_office1",
        "office1/query/1_rgb.png",
        &[
            ("0", 21),
            ("9", 9),
            ("11", 5),
            ("13", 8),
            ("14", 2),
            ("15", 449),
            ("17", 27),
        ],
        -33.265199,
    ),
    (
        "Mg6CBVoZT28",
        "mp3d_Mg6CBVoZT28_office1",
        "office1/query/2_rgb.png",
        &[
            ("0", 24),
            ("11", 1),
            ("12", 64),
            ("13", 8),
            ("14", 69),
            ("15", 60),
            ("17", 105),
        ],
        -40.265881,
    ),
    (
        "Mg6CBVoZT28",
        "mp3d_Mg6CBVoZT28_livingroom",
        "livingroom/query/0_rgb.png",
        &[
            ("0", 22),
            ("18", 218),
            ("19", 26),
            ("20", 249),
            ("22", 106),
            ("24", 33),
            ("27", 44),
        ],
        -21.367440,
    ),
    (
        "Mg6CBVoZT28",
        "mp3d_Mg6CBVoZT28_livingroom",
        "livingroom/query/1_rgb.png",
        &[("0", 15), ("18", 198), ("19", 18), ("22", 308), ("24", 8)],
        -61.775003,
    ),
    (
        "Mg6CBVoZT28",
        "mp3d_Mg6CBVoZT28_livingroom",
        "livingroom/query/2_rgb.png",
        &[
            ("0", 31),
            ("18", 305),
            ("19", 108),
            ("20", 41),
            ("21", 44),
            ("22", 96),
            ("23", 36),
            ("24", 17),
            ("26", 74),
        ],
        -58.058919,
    ),
    (
        "oCRb3CgUXcf",
        "mp3d_oCRb3CgUXcf_bedroom",
        "bedroom/query/0_rgb.png",
        &[
            ("0", 20),
            ("2", 27),
            ("3", 50),
            ("4", 42),
            ("5", 60),
            ("7", 34),
            ("8", 337),
        ],
        23.333362,
    ),
    (
        "oCRb3CgUXcf",
        "mp3d_oCRb3CgUXcf_bedroom",
        "bedroom/query/1_rgb.png",
        &[
            ("0", 23),
            ("1", 1),
            ("2", 15),
            ("4", 85),
            ("6", 37),
            ("7", 11),
            ("8", 442),
            ("9", 9),
        ],
        49.231267,
    ),
    (
        "oCRb3CgUXcf",
        "mp3d_oCRb3CgUXcf_bedroom",
        "bedroom/query/2_rgb.png",
        &[
            ("0", 21),
            ("2", 43),
            ("3", 38),
            ("4", 67),
            ("5", 32),
            ("6", 21),
            ("7", 22),
            ("8", 243),
            ("9", 33),
        ],
        42.240601,
    ),
    (
        "oCRb3CgUXcf",
        "mp3d_oCRb3CgUXcf_office",
        "office/query/0_rgb.png",
        &[("0", 17), ("11", 39), ("12", 289), ("13", 57), ("16", 28)],
        -10.924613,
    ),
    (
        "oCRb3CgUXcf",
        "mp3d_oCRb3CgUXcf_office",
        "office/query/1_rgb.png",
        &[
            ("0", 13),
            ("10", 47),
            ("11", 248),
            ("12", 13),
            ("13", 2),
            ("14", 9),
            ("15", 48),
            ("17", 2),
            ("18", 29),
        ],
        -66.455103,
    ),
    (
        "oCRb3CgUXcf",
        "mp3d_oCRb3CgUXcf_office",
        "office/query/2_rgb.png",
        &[("0", 11), ("11", 4), ("12", 70), ("14", 28), ("16", 333)],
        -24.068028,
    ),
    (
        "oCRb3CgUXcf",
        "mp3d_oCRb3CgUXcf_bathroom",
        "bathroom/query/0_rgb.png",
        &[
            ("0", 18),
            ("19", 196),
            ("21", 3),
            ("24", 195),
            ("25", 87),
            ("26", 26),
        ],
        -23.071708,
    ),
    (
        "oCRb3CgUXcf",
        "mp3d_oCRb3CgUXcf_bathroom",
        "bathroom/query/1_rgb.png",
        &[
            ("0", 16),
            ("19", 35),
            ("20", 28),
            ("23", 2),
            ("24", 103),
            ("25", 0),
            ("26", 13),
        ],
        3.638861,
    ),
    (
        "oCRb3CgUXcf",
        "mp3d_oCRb3CgUXcf_bathroom",
        "bathroom/query/2_rgb.png",
        &[
            ("0", 13),
            ("19", 50),
            ("20", 34),
            ("21", 2),
            ("23", 16),
            ("24", 3),
            ("25", 279),
        ],
        25.799352,
    ),
];

fn desc_sum(objects: &[reloc::RawObject]) -> f64 {
    objects
        .iter()
        .flat_map(|o| o.descs.iter())
        .map(|&v| v as f64)
        .sum()
}

#[test]
fn the_layout_is_discovered() {
    let scenes = reloc::scenes(&fixture()).unwrap();
    assert_eq!(
        scenes,
        vec![
            ("mp3d".to_string(), "Mg6CBVoZT28".to_string()),
            ("mp3d".to_string(), "oCRb3CgUXcf".to_string())
        ]
    );
    for (ds, scene) in &scenes {
        let rooms = reloc::subdirs(
            &fixture()
                .join("database_raw")
                .join(ds)
                .join(scene)
                .join("rooms"),
        )
        .unwrap();
        assert_eq!(rooms.len(), 3);
        for room in rooms {
            assert_eq!(
                reloc::room_image_ids(&reloc::room_dir(&fixture(), ds, scene, &room)).unwrap(),
                vec![0, 1, 2]
            );
        }
    }
}

#[test]
fn database_images_group_keypoints_by_instance() {
    for &(scene, room, id, total, instances) in DATABASE {
        let image =
            reloc::read_database_image(&reloc::room_dir(&fixture(), "mp3d", scene, room), id)
                .unwrap();
        let got: Vec<(u16, usize)> = image
            .objects
            .iter()
            .map(|o| (o.id.parse().unwrap(), o.points.len()))
            .collect();
        assert_eq!(got, instances, "{scene}/{room}/{id}");
        assert_eq!(
            image.objects.iter().map(|o| o.points.len()).sum::<usize>(),
            total
        );
        for o in &image.objects {
            assert_eq!(o.descs.len(), o.points.len() * 256);
        }
    }
    for &(scene, room, id, first, sum) in DATABASE_VALUES {
        let dir = reloc::room_dir(&fixture(), "mp3d", scene, room);
        let (points, descs) =
            reloc::read_points_file(&dir.join("points").join(format!("{id}.pkl"))).unwrap();
        assert_eq!(points[0], first);
        let s: f64 = descs.iter().map(|&v| v as f64).sum();
        assert!((s - sum).abs() < 1e-6, "{scene}/{room}/{id}: {s} vs {sum}");
        let image = reloc::read_database_image(&dir, id).unwrap();
        assert!((desc_sum(&image.objects) - sum).abs() < 1e-6);
    }
}

#[test]
fn query_files_are_read_whole() {
    for scene in ["Mg6CBVoZT28", "oCRb3CgUXcf"] {
        let images =
            reloc::read_query_file(&fixture().join("data").join(format!("{scene}.pkl"))).unwrap();
        let expected: Vec<_> = QUERIES.iter().filter(|q| q.0 == scene).collect();
        assert_eq!(images.len(), expected.len());
        for (q, &&(_, key, rgb, objects, sum)) in images.iter().zip(&expected) {
            assert_eq!(q.room_key, key);
            assert_eq!(q.image.name, rgb);
            let got: Vec<(&str, usize)> = q
                .image
                .objects
                .iter()
                .map(|o| (o.id.as_str(), o.points.len()))
                .collect();
            assert_eq!(got, objects.to_vec());
            assert!((desc_sum(&q.image.objects) - sum).abs() < 1e-5, "{rgb}");
            assert_eq!(q.relative_distance.len(), objects.len());
            assert_eq!(q.relative_distance[0], [0.0, 0.0, 2.5]);
        }
    }
}

/// `airloc dataset import` streams the query file into the cache: the file it writes is the
/// one a whole read of the scene writes, byte for byte.
#[test]
fn a_streamed_import_writes_what_a_whole_read_writes() {
    let dir = tempfile::tempdir().unwrap();
    for scene in ["Mg6CBVoZT28", "oCRb3CgUXcf"] {
        let whole = dir.path().join(format!("whole/{scene}.safetensors"));
        let streamed = dir
            .path()
            .join(format!("streamed/{scene}/{scene}.safetensors"));
        let s = airloc_data::scene::SceneData::read_release(&fixture(), scene).unwrap();
        s.save_cache(&whole).unwrap();
        let n =
            airloc_data::scene::SceneData::import_release(&fixture(), scene, &streamed).unwrap();
        assert_eq!(n, s.queries.len());
        assert!(n > 0);
        assert_eq!(
            std::fs::read(&whole).unwrap(),
            std::fs::read(&streamed).unwrap(),
            "{scene}"
        );
        // Nothing but the cache is left beside it.
        let left: Vec<_> = std::fs::read_dir(streamed.parent().unwrap())
            .unwrap()
            .collect();
        assert_eq!(left.len(), 1);
    }
}

/// Objects per place by the rules: ids with more than 3 keypoints in any of the images.
fn expected_objects(per_image: &[&[(String, usize)]]) -> Vec<String> {
    let mut ids: Vec<String> = Vec::new();
    for image in per_image {
        for (id, n) in image.iter() {
            if *n > MIN_KEYPOINTS_EXCLUSIVE && !ids.contains(id) {
                ids.push(id.clone());
            }
        }
    }
    ids
}

/// The release's rule for a place: kept with its objects, or skipped with its count.
fn classify(
    key: String,
    ids: Vec<String>,
    kept: &mut Vec<(String, Vec<String>)>,
    skipped: &mut Vec<(String, usize)>,
) {
    if ids.len() > MIN_OBJECTS_EXCLUSIVE {
        kept.push((key, ids))
    } else {
        skipped.push((key, ids.len()))
    }
}

/// Room key and object ids of every place kept.
fn ids_by_place(split: &assemble::Split) -> Vec<(String, Vec<String>)> {
    split
        .places
        .iter()
        .map(|p| {
            (
                p.room.clone(),
                p.objects.iter().map(|o| o.id.clone()).collect(),
            )
        })
        .collect()
}

#[test]
fn databases_follow_the_release_rules() {
    for k in 1..=3u32 {
        for scene in ["Mg6CBVoZT28", "oCRb3CgUXcf"] {
            let split = assemble::database(&fixture(), scene, k as usize).unwrap();
            let mut rooms: Vec<&str> = DATABASE
                .iter()
                .filter(|d| d.0 == scene)
                .map(|d| d.1)
                .collect();
            rooms.dedup();
            let (mut kept, mut skipped) = (Vec::new(), Vec::new());
            for room in rooms {
                let images: Vec<Vec<(String, usize)>> = DATABASE
                    .iter()
                    .filter(|d| d.0 == scene && d.1 == room && d.2 < k)
                    .map(|d| d.4.iter().map(|(i, n)| (i.to_string(), *n)).collect())
                    .collect();
                let refs: Vec<&[(String, usize)]> = images.iter().map(|v| v.as_slice()).collect();
                let ids = expected_objects(&refs);
                classify(format!("mp3d_{scene}_{room}"), ids, &mut kept, &mut skipped);
            }
            let got = ids_by_place(&split);
            assert_eq!(got, kept, "{scene}, K = {k}");
            assert_eq!(split.skipped, skipped, "{scene}, K = {k}");
            for p in &split.places {
                assert_eq!(p.images.len(), k as usize);
                assert_eq!(p.features().len(), p.objects.len() * 12);
                for o in &p.objects {
                    assert!(
                        o.views
                            .iter()
                            .all(|v| v.points.len() > MIN_KEYPOINTS_EXCLUSIVE)
                    );
                    assert!(o.features.iter().all(|f| f.is_finite()));
                }
            }
        }
    }
    let err = assemble::database(&fixture(), "Mg6CBVoZT28", 4)
        .unwrap_err()
        .to_string();
    assert!(err.contains("3.pkl") && err.contains("K = 4"), "{err}");
}

#[test]
fn queries_single_and_paired() {
    for scene in ["Mg6CBVoZT28", "oCRb3CgUXcf"] {
        let expected: Vec<_> = QUERIES.iter().filter(|q| q.0 == scene).collect();
        let lists: Vec<Vec<(String, usize)>> = expected
            .iter()
            .map(|q| q.3.iter().map(|(i, n)| (i.to_string(), *n)).collect())
            .collect();
        for per in [1, 2] {
            let split = assemble::queries(&fixture(), scene, per).unwrap();
            let (mut kept, mut skipped) = (Vec::new(), Vec::new());
            for (i, q) in expected.iter().enumerate() {
                let mut group = vec![lists[i].as_slice()];
                if per == 2 {
                    let same: Vec<usize> = (0..expected.len())
                        .filter(|&j| expected[j].1 == q.1)
                        .collect();
                    let pos = same.iter().position(|&j| j == i).unwrap();
                    group.push(lists[same[(pos + 1) % same.len()]].as_slice());
                }
                let ids = expected_objects(&group);
                classify(q.1.to_string(), ids, &mut kept, &mut skipped);
            }
            let got = ids_by_place(&split);
            assert_eq!(got, kept, "{scene}, {per} per query");
            assert_eq!(split.skipped, skipped, "{scene}, {per} per query");
            assert!(split.places.iter().all(|p| p.images.len() == per));
        }
    }
}
