//! Evaluation that reads its scenes from the dataset a part at a time (one building's database
//! images, then its query images a chunk at a time) gives the report of the scenes in memory.

mod common;

use airloc_data::Dataset;
use airloc_data::scene::SceneData;
use airloc_data::synth::{self, WorldConfig};
use airloc_infer::eval::{FromDataset, QUERY_CHUNK};
use airloc_infer::{Ensemble, EvalOptions, Method, Report, Scope, evaluate, evaluate_scenes};

fn options(enc: &airloc_infer::Encoders, scope: Scope, query_images: usize) -> EvalOptions {
    EvalOptions {
        scope,
        ks: vec![1, 2],
        methods: Method::available(enc),
        query_images,
        ensembles: Ensemble::grid(&[0.1, 0.5], &[10.0]),
        predictions: true,
        ..EvalOptions::default()
    }
}

fn both(
    enc: &airloc_infer::Encoders,
    dataset: &Dataset,
    names: &[String],
    opts: &EvalOptions,
) -> (Report, Report) {
    let scenes: Vec<SceneData> = names.iter().map(|n| dataset.load(n).unwrap()).collect();
    let in_memory = evaluate(enc, &scenes, opts, &|_, _| {}).expect("evaluation runs");
    let totals = std::sync::Mutex::new(Vec::new());
    let streamed = evaluate_scenes(
        enc,
        &FromDataset { dataset, names },
        opts,
        &|done, total| totals.lock().unwrap().push((done, total)),
    )
    .expect("evaluation runs");
    // Progress counts every query image at every K, and ends at its total.
    let totals = totals.into_inner().unwrap();
    let expected: usize = scenes.iter().map(|s| s.queries.len()).sum::<usize>() * opts.ks.len();
    assert_eq!(totals.last(), Some(&(expected, expected)));
    (in_memory, streamed)
}

/// On the fixture every scene is one chunk: the two reports are the same to the bit.
#[test]
fn the_fixture_read_a_part_at_a_time_gives_the_same_report() {
    let enc = common::encoders();
    let dataset = Dataset::open(common::reloc_dir()).unwrap();
    let names: Vec<String> = airloc_data::reloc::scenes(&common::reloc_dir())
        .unwrap()
        .into_iter()
        .map(|(_, s)| s)
        .collect();
    for scope in Scope::ALL {
        for query_images in 1..=2 {
            let opts = options(&enc, scope, query_images);
            let (a, b) = both(&enc, &dataset, &names, &opts);
            let json = |r: &Report| {
                serde_json::to_value((&r.results, &r.skipped, &r.scenes, &r.predictions)).unwrap()
            };
            assert_eq!(json(&a), json(&b), "{scope:?}, {query_images} image(s)");
        }
    }
}

/// Buildings of more queries than a chunk, pairs reaching across chunks: every count, answer,
/// ranking and skip is the same; scores agree to float rounding.
#[test]
fn chunks_of_a_building_give_its_answers() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = WorldConfig {
        test_buildings: 2,
        test_query_images: 14,
        ..WorldConfig::tiny(11)
    };
    let world = synth::generate(dir.path(), &cfg, &|_, _| {}).unwrap();
    let dataset = Dataset::open(dir.path()).unwrap();
    let enc = common::encoders();
    for (scope, query_images) in [(Scope::All, 1), (Scope::Building, 2)] {
        let opts = options(&enc, scope, query_images);
        let (a, b) = both(&enc, &dataset, &world.test_scenes, &opts);
        let queries = a.results[0].queries + a.results[0].skipped;
        assert!(
            queries > 2 * QUERY_CHUNK,
            "{queries} queries: the test needs buildings of more than one chunk"
        );
        assert_eq!(a.results.len(), b.results.len());
        for (x, y) in a.results.iter().zip(&b.results) {
            let what = format!("{} K={} {:?} {scope:?}", x.method, x.k, x.ensemble);
            let counts = |r: &airloc_infer::eval::ResultRow| {
                (
                    r.queries,
                    r.skipped,
                    r.room_missing,
                    r.used_geometry,
                    r.accuracy,
                    r.chance,
                )
            };
            assert_eq!(counts(x), counts(y), "{what}");
            assert!((x.pr_auc - y.pr_auc).abs() < 1e-4, "{what}");
            assert!((x.max_score - y.max_score).abs() < 1e-5, "{what}");
        }
        assert_eq!(
            serde_json::to_value(&a.skipped).unwrap(),
            serde_json::to_value(&b.skipped).unwrap()
        );
        assert_eq!(a.predictions.len(), b.predictions.len());
        for (x, y) in a.predictions.iter().zip(&b.predictions) {
            let rooms = |p: &airloc_infer::eval::Prediction| {
                p.ranked.iter().map(|r| r.room.clone()).collect::<Vec<_>>()
            };
            assert_eq!(
                (&x.query, x.correct, x.used_geometry),
                (&y.query, y.correct, y.used_geometry)
            );
            assert_eq!(rooms(x)[0], rooms(y)[0], "{:?}", x.query);
            for r in &x.ranked {
                let t = y.ranked.iter().find(|t| t.room == r.room).unwrap();
                assert!((r.score - t.score).abs() < 1e-5, "{:?}", x.query);
            }
        }
    }
}
