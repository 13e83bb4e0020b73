//! The layout signal (`airloc_data::layout`) on reloc110-mini's rooms, in the two cases whose
//! answer is known: queries that are their room's own first image, and rooms that all look
//! the same.

use airloc_data::layout::LayoutSignal;
use airloc_data::reloc::QueryImage;
use airloc_data::scene::SceneData;

fn scenes() -> Vec<SceneData> {
    let root = airloc_testkit::reloc_mini();
    airloc_data::reloc::scenes(&root)
        .unwrap()
        .iter()
        .map(|(_, s)| SceneData::read_release(&root, s).unwrap())
        .collect()
}

/// Each room's first database image, asked as a query of that room.
fn queries_are_the_rooms(mut s: SceneData) -> SceneData {
    s.queries = s
        .rooms
        .iter()
        .map(|r| QueryImage {
            room_key: s.room_key(&r.name),
            image: r.images[0].1.clone(),
            relative_distance: Vec::new(),
        })
        .collect();
    s
}

#[test]
fn a_query_that_is_its_rooms_image_separates_perfectly() {
    for s in scenes() {
        let l = LayoutSignal::of(&queries_are_the_rooms(s.clone()));
        // Rooms with no countable object are not asked; the others are at distance 0.
        assert!(l.queries >= 2, "{}: {l:?}", s.scene);
        assert_eq!(l.objects_auc, 1.0, "{}", s.scene);
        assert_eq!(l.pairs_auc, 1.0, "{}", s.scene);
        // Every instance seen twice with the same value: r = 1 wherever it is defined.
        assert!(l.view_pairs > 0);
        for r in l.view_correlation.iter().filter(|r| r.is_finite()) {
            assert!(
                (r - 1.0).abs() < 1e-9,
                "{}: {:?}",
                s.scene,
                l.view_correlation
            );
        }
    }
}

#[test]
fn rooms_that_look_alike_carry_no_signal() {
    for s in scenes() {
        let mut same = queries_are_the_rooms(s.clone());
        let first = same.rooms[0].images[0].1.clone();
        for r in &mut same.rooms {
            r.images[0].1 = first.clone();
        }
        for q in &mut same.queries {
            q.image = first.clone();
        }
        let l = LayoutSignal::of(&same);
        assert_eq!((l.objects_auc, l.pairs_auc), (0.5, 0.5), "{}", s.scene);
        // Pooling two scenes counts both scenes' queries and view pairs.
        let a = LayoutSignal::of(&queries_are_the_rooms(s.clone()));
        let both = LayoutSignal::pooled(&[a.clone(), l.clone()]);
        assert_eq!(both.queries, a.queries + l.queries);
        assert_eq!(both.view_pairs, a.view_pairs + l.view_pairs);
        let (qa, ql) = (a.queries as f64, l.queries as f64);
        let want = (a.objects_auc * qa + 0.5 * ql) / (qa + ql);
        assert!(
            (both.objects_auc - want).abs() < 1e-12,
            "{} against {want}",
            both.objects_auc
        );
    }
}

#[test]
fn the_fixtures_queries_are_measured() {
    for s in scenes() {
        let l = LayoutSignal::of(&s);
        assert!(l.queries > 0, "{}", s.scene);
        let [lo, hi] = l.objects_interval;
        assert!(lo <= l.objects_auc && l.objects_auc <= hi && (0.0..=1.0).contains(&l.objects_auc));
        assert_eq!(l.view_correlation.len(), 12);
    }
}

/// The keypoint signal (`airloc_data::keypoints`) in its known cases: a query that is its
/// room's first image finds every keypoint where it was (AUC 1 wherever descriptors differ),
/// and on generated worlds, tying a keypoint's look to its object's face (`part_words`) raises
/// the signal above a world whose keypoints draw any word.
#[test]
fn the_keypoint_signal_finds_keypoints_again_and_sees_parts() {
    use airloc_data::keypoints::KeypointSignal;
    for s in scenes() {
        let k = KeypointSignal::of(&queries_are_the_rooms(s.clone()));
        assert!(k.instances > 0, "{}", s.scene);
        assert!(k.position_auc > 0.99, "{}: {k:?}", s.scene);
        // Keypoints that share a position may take each other's place: almost every partner
        // is the keypoint itself.
        assert!(k.partner_similarity > 0.99, "{}: {k:?}", s.scene);
    }
    let signal = |part_words: bool| {
        let dir = tempfile::tempdir().unwrap();
        let cfg = airloc_data::synth::WorldConfig {
            part_words,
            test_query_images: 10,
            ..airloc_data::synth::WorldConfig::tiny(17)
        };
        let w = airloc_data::synth::generate(dir.path(), &cfg, &|_, _| {}).unwrap();
        let d = airloc_data::Dataset::open(dir.path()).unwrap();
        KeypointSignal::of(&d.load(&w.test_scenes[0]).unwrap())
    };
    let (parts, any) = (signal(true), signal(false));
    assert!(
        parts.instances > 50 && any.instances > 50,
        "{parts:?} {any:?}"
    );
    assert!(
        parts.position_interval[0] > any.position_interval[1],
        "parts {:.3} {:?} against any word {:.3} {:?}",
        parts.position_auc,
        parts.position_interval,
        any.position_auc,
        any.position_interval
    );
}
