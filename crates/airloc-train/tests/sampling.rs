//! What a training epoch draws beyond the release's: single images, database images as extra
//! queries, a K drawn per room, sampled negative rooms; and the guard that stops a collapsed run.

use std::path::Path;

use airloc_data::scene::SceneData;
use airloc_data::synth::{self, WorldConfig};
use airloc_model::loss::Margins;
use airloc_model::{Engine, GeometryConfig};
use airloc_train::config::GeometryTrainConfig;
use airloc_train::data::{Sampling, TrainingSet};
use airloc_train::geometry::{
    COLLAPSE_EPOCHS, GeometryMeasures, collapsed, constant_embedding_loss, train_geometry,
};
use airloc_train::run::{Epoch, Silent};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;

/// A world of two training buildings of 4 rooms, 6 database and 3 query images per room.
fn world(dir: &Path) -> (Vec<SceneData>, Vec<SceneData>) {
    let cfg = WorldConfig {
        train_buildings: 2,
        rooms_per_building: 4,
        database_images: 6,
        query_images: 3,
        ..WorldConfig::tiny(21)
    };
    let w = synth::generate(dir, &cfg, &|_, _| {}).unwrap();
    let dataset = airloc_data::Dataset::open(dir).unwrap();
    let load = |names: &[String]| -> Vec<SceneData> { dataset.load_all(names).unwrap() };
    (load(&w.train_scenes), load(&w.val_scenes))
}

fn sampling(k_max: usize, database_queries: bool, negatives: Option<usize>) -> Sampling {
    Sampling {
        k_max,
        database_queries,
        single: 0.0,
        negatives,
    }
}

#[test]
fn database_images_beyond_k_max_are_extra_queries_and_never_validation_queries() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, _) = world(dir.path());
    let plain = TrainingSet::new(&tr, 1).unwrap();
    let more = TrainingSet::with_sampling(&tr, 1, &sampling(3, true, None)).unwrap();
    assert_eq!(plain.keys, more.keys);
    assert_eq!(plain.rooms, more.rooms, "the room side at K is the same");
    // Every kept room gives its database images 3, 4, 5 as queries.
    let kept = plain.room_count();
    assert!(kept > 0);
    assert_eq!(more.image_count(), plain.image_count() + 3 * kept);
    assert_eq!(more.single_image_queries(), plain.single_image_queries());
    // Single images only: every query is one image's objects, and there are more of them.
    let alone = more.epoch_queries_with(5, 1.0);
    let pairs = more.epoch_queries_with(5, 0.0);
    assert_eq!(
        pairs,
        more.epoch_queries(5),
        "chance 0 draws the release's pairs"
    );
    let objects =
        |q: &[airloc_train::data::Sample]| q.iter().map(|s| s.features.len()).sum::<usize>();
    assert!(
        objects(&alone) < objects(&pairs),
        "a pair holds more objects than one image"
    );
}

#[test]
fn a_step_scores_against_its_queries_rooms_and_the_sampled_negatives() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, _) = world(dir.path());
    let set = TrainingSet::with_sampling(&tr, 1, &sampling(1, false, Some(2))).unwrap();
    let n = set.room_count();
    assert!(n >= 5, "{n} rooms");
    assert_eq!(
        set.step_rooms(
            &[],
            &Sampling::release(1),
            &mut ChaCha8Rng::seed_from_u64(0)
        ),
        None
    );
    let queries = set.epoch_queries(1);
    let batch = &queries[..3];
    let mut own: Vec<usize> = Vec::new();
    for q in batch {
        if !own.contains(&q.room) {
            own.push(q.room);
        }
    }
    let mut negatives_seen = std::collections::BTreeSet::new();
    for seed in 0..20 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let step = set
            .step_rooms(batch, &sampling(1, false, Some(2)), &mut rng)
            .unwrap();
        assert_eq!(step.rooms[..own.len()], own[..], "the queries' rooms first");
        assert_eq!(step.rooms.len(), own.len() + 2);
        let distinct: std::collections::BTreeSet<_> = step.rooms.iter().collect();
        assert_eq!(distinct.len(), step.rooms.len(), "no room twice");
        for (i, &r) in step.rooms.iter().enumerate() {
            assert_eq!(step.features[i], set.rooms[r], "K = 1 is the room at K = 1");
        }
        negatives_seen.extend(step.rooms[own.len()..].iter().copied());
        // The same generator draws the same rooms.
        let again = set
            .step_rooms(
                batch,
                &sampling(1, false, Some(2)),
                &mut ChaCha8Rng::seed_from_u64(seed),
            )
            .unwrap();
        assert_eq!(again, step);
    }
    assert_eq!(
        negatives_seen.len(),
        n - own.len(),
        "every other room is drawn sometime"
    );
    // More negatives than there are rooms: every room, the queries' first.
    let all = set
        .step_rooms(
            batch,
            &sampling(1, false, Some(100)),
            &mut ChaCha8Rng::seed_from_u64(3),
        )
        .unwrap();
    assert_eq!(all.rooms.len(), n);
}

#[test]
fn a_drawn_k_gives_each_room_its_first_k_images_for_some_k_in_range() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, _) = world(dir.path());
    let s = sampling(3, false, None);
    let set = TrainingSet::with_sampling(&tr, 1, &s).unwrap();
    let at: Vec<TrainingSet> = (1..=3).map(|k| TrainingSet::new(&tr, k).unwrap()).collect();
    let mut ks_seen = std::collections::BTreeSet::new();
    for seed in 0..10 {
        let step = set
            .step_rooms(&[], &s, &mut ChaCha8Rng::seed_from_u64(seed))
            .unwrap();
        assert_eq!(step.rooms, (0..set.room_count()).collect::<Vec<_>>());
        for (i, &r) in step.rooms.iter().enumerate() {
            let key = &set.keys[r];
            let k = (1..=3)
                .find(|&k| {
                    let t = &at[k - 1];
                    t.keys
                        .iter()
                        .position(|x| x == key)
                        .is_some_and(|p| t.rooms[p] == step.features[i])
                })
                .unwrap_or_else(|| panic!("{key}: features of no K in 1..=3"));
            ks_seen.insert(k);
        }
    }
    assert_eq!(ks_seen.len(), 3, "every K drawn: {ks_seen:?}");
}

/// Both engines train under every sampling option and with dropout, and agree to float
/// rounding; dropout changes the run.
#[test]
fn both_engines_train_with_sampled_rooms_and_dropout_alike() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(&dir.path().join("world"));
    let cfg = |engine: Engine| GeometryTrainConfig {
        scenes: tr.iter().map(|s| s.scene.clone()).collect(),
        val_scenes: val.iter().map(|s| s.scene.clone()).collect(),
        epochs: 2,
        batch: 4,
        seed: 3,
        k_max: Some(3),
        database_queries: true,
        single_images: 0.3,
        negatives: Some(2),
        dropout: 0.5,
        out: dir.path().join(format!("{engine:?}")),
        keep_last: 0,
        engine: Some(engine),
        model: GeometryConfig::new()
            .with_points_encoder_dims(vec![12, 16, 32])
            .with_hidden_dim(24)
            .with_nheads(3)
            .with_nout(40),
        ..GeometryTrainConfig::default()
    };
    let run = |c: GeometryTrainConfig| {
        train_geometry(&c, &tr, &val, None, &airloc_model::Device::flex(), &Silent)
            .unwrap()
            .run
    };
    let (host, burn) = (run(cfg(Engine::Host)), run(cfg(Engine::Burn)));
    let kept = run(GeometryTrainConfig {
        dropout: 0.0,
        out: dir.path().join("no-dropout"),
        ..cfg(Engine::Host)
    });
    assert_ne!(kept.history[0].train_loss, host.history[0].train_loss);
    assert_eq!(host.history.len(), 2);
    for (a, b) in host.history.iter().zip(&burn.history) {
        assert!(a.train_loss.is_finite() && a.train_loss > 0.0);
        let d = (a.train_loss - b.train_loss).abs();
        assert!(
            d < 1e-4,
            "epoch {}: {} against {}",
            a.epoch,
            a.train_loss,
            b.train_loss
        );
    }
}

fn epoch(n: usize, loss: f64) -> Epoch<GeometryMeasures> {
    Epoch {
        epoch: n,
        train_loss: loss,
        measured: GeometryMeasures {
            val_loss: None,
            val_geometry_accuracy: None,
            val_airloc_accuracy: None,
            val_appearance_accuracy: None,
        },
        items_per_second: 1.0,
        seconds: 1.0,
    }
}

#[test]
fn a_loss_at_the_constant_embeddings_value_stops_the_run_and_says_why() {
    let m = Margins::default();
    let c = constant_embedding_loss(m);
    assert!((c - 0.8).abs() < 1e-12, "{c}");
    let at = |losses: &[f64]| {
        let h: Vec<_> = losses
            .iter()
            .enumerate()
            .map(|(i, &l)| epoch(i + 1, l))
            .collect();
        collapsed(&h, m, COLLAPSE_EPOCHS)
    };
    assert_eq!(COLLAPSE_EPOCHS, 2);
    let why = at(&[0.5, 0.8001, 0.7999]).expect("two epochs at 0.8");
    assert!(why.contains("collapsed") && why.contains("0.8000"), "{why}");
    assert_eq!(at(&[0.8]), None, "one epoch is not enough");
    // A one-epoch run is judged on its one epoch when it ends.
    let one = [epoch(1, 0.8)];
    assert!(collapsed(&one, m, 1).is_some_and(|w| w.contains("1 epoch(s)")));
    assert_eq!(at(&[0.8, 0.79]), None, "a loss still moving");
    assert_eq!(at(&[0.8, 0.3]), None);
    // Other margins move the value: m⁺ = 1.5, m⁻ = 0.5 give 0.5 + 0.5.
    let wide = Margins {
        positive: 1.5,
        negative: 0.5,
    };
    assert!((constant_embedding_loss(wide) - 1.0).abs() < 1e-12);
}
