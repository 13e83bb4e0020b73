//! Training end to end on a tiny generated world with a small geometry module: resume is exact,
//! bad input is refused with a message, and nothing saved is lost.

use airloc_model::Checkpoint;
use std::path::Path;

use airloc_data::scene::SceneData;
use airloc_data::synth::{self, WorldConfig};
use airloc_model::{Engine, GeometryConfig};
use airloc_train::TrainError;
use airloc_train::config::GeometryTrainConfig;
use airloc_train::geometry::{GeometryMeasures, train_geometry};
use airloc_train::run::{Silent, Trained};

/// The geometry trainer on flex, as `airloc train` runs it.
fn train(
    cfg: &GeometryTrainConfig,
    tr: &[SceneData],
    val: &[SceneData],
    resume: Option<&Path>,
    progress: &Silent,
) -> Result<Trained<GeometryMeasures>, TrainError> {
    train_geometry(
        cfg,
        tr,
        val,
        resume,
        &airloc_model::Device::flex(),
        progress,
    )
    .map(|t| t.run)
}

fn world(dir: &Path) -> (Vec<SceneData>, Vec<SceneData>) {
    let w = synth::generate(dir, &WorldConfig::tiny(3), &|_, _| {}).unwrap();
    let dataset = airloc_data::Dataset::open(dir).unwrap();
    let load = |names: &[String]| -> Vec<SceneData> { dataset.load_all(names).unwrap() };
    (load(&w.train_scenes), load(&w.test_scenes))
}

fn config(
    out: &Path,
    train: &[SceneData],
    val: &[SceneData],
    epochs: usize,
) -> GeometryTrainConfig {
    GeometryTrainConfig {
        scenes: train.iter().map(|s| s.scene.clone()).collect(),
        val_scenes: val.iter().map(|s| s.scene.clone()).collect(),
        epochs,
        batch: 4,
        seed: 11,
        out: out.to_path_buf(),
        keep_last: 0,
        adam: airloc_train::adam::AdamSettings {
            lr: 1e-3,
            ..Default::default()
        },
        model: GeometryConfig::new()
            .with_points_encoder_dims(vec![12, 16, 32])
            .with_hidden_dim(24)
            .with_nheads(3)
            .with_nout(40),
        ..GeometryTrainConfig::default()
    }
}

fn weights(path: &Path) -> Vec<(String, Vec<f32>)> {
    let s = airloc_model::state::StateDict::load(path).unwrap();
    s.tensors.into_iter().map(|(k, e)| (k, e.data)).collect()
}

/// Three epochs straight, and one epoch then a resume to three, on `engine`: the same weights,
/// moments and metrics.
fn resuming_continues_exactly_on(engine: Engine) {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(&dir.path().join("world"));
    let config =
        |out: &Path, tr: &[SceneData], val: &[SceneData], epochs: usize| GeometryTrainConfig {
            engine: Some(engine),
            ..config(out, tr, val, epochs)
        };
    let straight = dir.path().join("straight");
    let a = train(&config(&straight, &tr, &val, 3), &tr, &val, None, &Silent).unwrap();
    assert_eq!(a.history.len(), 3);
    assert!(
        a.history
            .iter()
            .all(|m| m.train_loss.is_finite() && m.measured.val_geometry_accuracy.is_some())
    );

    let split = dir.path().join("split");
    train(&config(&split, &tr, &val, 1), &tr, &val, None, &Silent).unwrap();
    let b = train(
        &config(&split, &tr, &val, 3),
        &tr,
        &val,
        Some(&split.join("epoch_001.bpk")),
        &Silent,
    )
    .unwrap();
    // Same weights and moments after epoch 3, same metrics for every epoch.
    assert_eq!(
        weights(&straight.join("epoch_003.bpk")),
        weights(&split.join("epoch_003.bpk"))
    );
    assert_eq!(a.history.len(), b.history.len(), "epochs in both histories");
    assert!(!a.history.is_empty());
    for (x, y) in a.history.iter().zip(&b.history) {
        assert_eq!(x.train_loss, y.train_loss, "epoch {}", x.epoch);
        assert_eq!(x.measured.val_loss, y.measured.val_loss);
    }
    let log = std::fs::read_to_string(split.join("log.csv")).unwrap();
    assert_eq!(log.lines().count(), 4, "{log}");
    // The best checkpoint loads as a geometry module for evaluation, in both formats.
    let d = airloc_model::Device::flex();
    for f in [a.best.clone(), a.exported.clone()] {
        let g = airloc_model::Geometry::load(&f, &d).unwrap();
        assert_eq!(g.config().nout, 40);
    }
    assert!(straight.join("curves.png").is_file());
    let svg = std::fs::read_to_string(straight.join("curves.svg")).unwrap();
    assert!(svg.contains("best epoch"), "the best epoch is marked");
}

#[test]
fn resuming_continues_exactly_on_the_host_engine() {
    resuming_continues_exactly_on(Engine::Host);
}

#[test]
fn resuming_continues_exactly_on_burns_autodiff() {
    resuming_continues_exactly_on(Engine::Burn);
}

/// A run started on one engine continues on the other: checkpoints hold the same state, and the
/// losses follow the other engine's own run to within float rounding.
#[test]
fn a_run_resumes_on_the_other_engine() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(&dir.path().join("world"));
    let with = |engine: Engine, out: &Path, epochs: usize| GeometryTrainConfig {
        engine: Some(engine),
        ..config(out, &tr, &val, epochs)
    };
    let host = dir.path().join("host");
    let a = train(&with(Engine::Host, &host, 3), &tr, &val, None, &Silent).unwrap();
    let mixed = dir.path().join("mixed");
    train(&with(Engine::Burn, &mixed, 1), &tr, &val, None, &Silent).unwrap();
    let b = train(
        &with(Engine::Host, &mixed, 3),
        &tr,
        &val,
        Some(&mixed.join("epoch_001.bpk")),
        &Silent,
    )
    .unwrap();
    assert_eq!(a.history.len(), b.history.len());
    for (x, y) in a.history.iter().zip(&b.history) {
        let d = (x.train_loss - y.train_loss).abs();
        assert!(
            d < 1e-4,
            "epoch {}: {} against {}",
            x.epoch,
            x.train_loss,
            y.train_loss
        );
    }
}

#[test]
fn resuming_with_other_widths_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(&dir.path().join("world"));
    let out = dir.path().join("run");
    train(&config(&out, &tr, &val, 1), &tr, &val, None, &Silent).unwrap();
    let mut other = config(&out, &tr, &val, 2);
    other.model.hidden_dim = 32;
    let err = train(&other, &tr, &val, Some(&out.join("epoch_001.bpk")), &Silent).unwrap_err();
    assert!(matches!(err, TrainError::Resume(_)), "{err}");
    assert!(
        err.to_string().contains("epoch_001.bpk") && err.to_string().contains("widths"),
        "{err}"
    );
}

#[test]
fn a_non_finite_loss_stops_with_epoch_and_batch_and_keeps_the_best() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(&dir.path().join("world"));
    let out = dir.path().join("run");
    train(&config(&out, &tr, &val, 1), &tr, &val, None, &Silent).unwrap();
    let best = std::fs::read(out.join("best.bpk")).unwrap();
    // A learning rate of 1e38 turns the weights infinite after one step: the loss of the
    // second batch of epoch 2 is not finite.
    let mut wild = config(&out, &tr, &val, 2);
    wild.adam.lr = 1e38;
    let err = train(&wild, &tr, &val, Some(&out.join("epoch_001.bpk")), &Silent).unwrap_err();
    match &err {
        TrainError::NonFinite { epoch, batch, .. } => assert_eq!((*epoch, *batch), (2, 2)),
        other => panic!("expected a non-finite loss, got {other}"),
    }
    assert!(err.to_string().contains("epoch 2, batch 2"), "{err}");
    assert_eq!(std::fs::read(out.join("best.bpk")).unwrap(), best);
    assert!(!out.join("epoch_002.bpk").exists());
}

#[test]
fn bad_configurations_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(&dir.path().join("world"));
    // No rooms with 5 or more objects.
    let mut empty = tr.clone();
    for r in &mut empty[0].rooms {
        for (_, img) in &mut r.images {
            img.objects.truncate(2);
        }
    }
    let err = train(
        &config(dir.path(), &empty, &val, 1),
        &empty,
        &val,
        None,
        &Silent,
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("no rooms with 5 or more objects"),
        "{err}"
    );
    // An unknown field in the TOML file.
    let toml = dir.path().join("bad.toml");
    std::fs::write(&toml, "epochs = 3\nlearning_rate = 0.1\n").unwrap();
    let err = GeometryTrainConfig::from_toml_file(&toml)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("bad.toml") && err.contains("learning_rate"),
        "{err}"
    );
    // The shipped configuration parses and carries the release's optimiser.
    let shipped = GeometryTrainConfig::from_toml_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/train_geometry.toml"),
    )
    .unwrap();
    assert_eq!(
        (
            shipped.adam.lr,
            shipped.adam.eps,
            shipped.batch,
            shipped.epochs
        ),
        (1e-4, 1e-8, 16, 35)
    );
    // The ensemble is one table: the shipped file's is the paper's; a partial table keeps the
    // paper's other setting; the flat keys of earlier files are refused by name.
    assert_eq!(shipped.ensemble, airloc_infer::Ensemble::default());
    std::fs::write(&toml, "[ensemble]\nt_diff = 0.3\n").unwrap();
    let partial = GeometryTrainConfig::from_toml_file(&toml).unwrap();
    assert_eq!(
        (partial.ensemble.t_diff, partial.ensemble.w),
        (0.3, airloc_infer::Ensemble::default().w)
    );
    std::fs::write(&toml, "t_diff = 0.3\n").unwrap();
    let err = GeometryTrainConfig::from_toml_file(&toml)
        .unwrap_err()
        .to_string();
    assert!(err.contains("bad.toml") && err.contains("t_diff"), "{err}");
    // The same scene for training and validation.
    let mut c = config(dir.path(), &tr, &val, 1);
    c.val_scenes = c.scenes.clone();
    assert!(
        c.check()
            .unwrap_err()
            .to_string()
            .contains("both a training and a validation building")
    );
}

/// With `patience`, a run whose validation stops improving ends early; the run counts as
/// finished (a rerun of the same configuration reuses it) and its best is the best epoch.
#[test]
fn patience_stops_a_run_that_no_longer_improves() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(dir.path());
    let mut cfg = config(&dir.path().join("run"), &tr, &val, 8);
    // A step too small to move any validation accuracy: epoch 1 stays the best.
    cfg.adam.lr = 1e-20;
    cfg.patience = Some(2);
    let run = train(&cfg, &tr, &val, None, &Silent).unwrap();
    assert_eq!(run.history.len(), 3, "stopped after epoch 1 + patience");
    assert_eq!(run.best_epoch, 1);
    assert_eq!(cfg.run().finished(), Some(run.best.clone()));
    // Without patience the same run goes on to its last epoch, from the same best epoch.
    cfg.patience = None;
    assert_eq!(cfg.run().finished(), None, "another configuration");
    let all = train(&cfg, &tr, &val, None, &Silent).unwrap();
    assert_eq!(all.history.len(), 8, "every epoch without patience");
    assert_eq!(all.best_epoch, 1);
    assert_eq!(
        all.history[..3]
            .iter()
            .map(|h| h.measured.clone())
            .collect::<Vec<_>>(),
        run.history
            .iter()
            .map(|h| h.measured.clone())
            .collect::<Vec<_>>(),
        "the first three epochs are the stopped run's"
    );
}

/// `val_queries_per_room` validates on each held-out room's first queries: as many as every
/// room has gives the full validation exactly; one per room measures another set; none is refused.
#[test]
fn validation_can_take_the_first_queries_of_each_room() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(dir.path());
    let measured = |n: Option<usize>, out: &str| {
        let mut cfg = config(&dir.path().join(out), &tr, &val, 1);
        cfg.val_queries_per_room = n;
        let run = train(&cfg, &tr, &val, None, &Silent).unwrap();
        run.history[0].measured.clone()
    };
    let all = measured(None, "all");
    assert_eq!(measured(Some(10_000), "many"), all);
    let one = measured(Some(1), "one");
    assert_ne!(one.val_loss, all.val_loss);
    assert!(one.val_loss.is_some_and(f64::is_finite));
    let mut cfg = config(&dir.path().join("none"), &tr, &val, 1);
    cfg.val_queries_per_room = Some(0);
    let err = cfg.check().unwrap_err().to_string();
    assert!(err.contains("val_queries_per_room"), "{err}");
}
