//! Object-encoder training on a tiny generated world: NetVLAD fine-tuning lowers the held-out
//! object-matching loss from its k-means start, the GCN trains and resumes exactly, bad
//! input is refused with a message.

use airloc_model::Checkpoint;
use std::path::Path;

use airloc_data::scene::SceneData;
use airloc_data::synth::{self, WorldConfig};
use airloc_model::GcnConfig;
use airloc_train::TrainError;
use airloc_train::config::{ObjectEncoder, ObjectTrainConfig};
use airloc_train::data::PairSet;
use airloc_train::kmeans::{KMeans, init_netvlad};
use airloc_train::objects::ObjectMeasures;
use airloc_train::run::{Silent, Trained};

/// The object-encoder trainer on flex, as `airloc train objects` runs it.
fn train_objects(
    cfg: &ObjectTrainConfig,
    tr: &[SceneData],
    val: &[SceneData],
    resume: Option<&Path>,
    progress: &Silent,
) -> Result<Trained<ObjectMeasures>, TrainError> {
    airloc_train::objects::train_objects(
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
    let w = synth::generate(dir, &WorldConfig::tiny(5), &|_, _| {}).unwrap();
    let dataset = airloc_data::Dataset::open(dir).unwrap();
    let load = |names: &[String]| -> Vec<SceneData> { dataset.load_all(names).unwrap() };
    (load(&w.train_scenes), load(&w.test_scenes))
}

fn config(
    out: &Path,
    train: &[SceneData],
    val: &[SceneData],
    encoder: ObjectEncoder,
    epochs: usize,
) -> ObjectTrainConfig {
    ObjectTrainConfig {
        scenes: train.iter().map(|s| s.scene.clone()).collect(),
        val_scenes: val.iter().map(|s| s.scene.clone()).collect(),
        encoder,
        epochs,
        batch: 4,
        out: out.to_path_buf(),
        keep_last: 0,
        adam: airloc_train::adam::AdamSettings {
            lr: 1e-3,
            ..Default::default()
        },
        gcn: GcnConfig::new()
            .with_points_encoder_dims(vec![2, 4, 8, 16])
            .with_hidden_dim(16)
            .with_nheads(2)
            .with_nout(32),
        max_points: Some(16),
        ..ObjectTrainConfig::default()
    }
}

fn weights(path: &Path) -> Vec<(String, Vec<f32>)> {
    let s = airloc_model::state::StateDict::load(path).unwrap();
    s.tensors.into_iter().map(|(k, e)| (k, e.data)).collect()
}

#[test]
fn netvlad_fine_tuning_lowers_the_held_out_loss_from_kmeans() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(&dir.path().join("world"));
    let start = dir.path().join("kmeans.bpk");
    let kmeans = init_netvlad(
        &tr,
        10,
        KMeans {
            clusters: 8,
            samples: 4000,
            seed: 1,
            ..KMeans::default()
        },
        &airloc_model::Device::flex(),
    )
    .unwrap();
    kmeans.save(&start).unwrap();
    let mut cfg = config(&dir.path().join("nv"), &tr, &val, ObjectEncoder::Netvlad, 3);
    cfg.netvlad = Some(start);
    let done = train_objects(&cfg, &tr, &val, None, &Silent).unwrap();
    let initial = done.initial.as_ref().unwrap();
    let before = initial.val_reid_accuracy.unwrap();
    let kmeans_loss = initial.val_loss.unwrap();
    let losses: Vec<f64> = done
        .history
        .iter()
        .map(|m| m.measured.val_loss.unwrap())
        .collect();
    let reid: Vec<f64> = done
        .history
        .iter()
        .map(|m| m.measured.val_reid_accuracy.unwrap())
        .collect();
    eprintln!(
        "k-means re-identification {before:.4}; per epoch {reid:?}; held-out loss {kmeans_loss:.4} at k-means, {losses:?} per epoch"
    );
    // Below the k-means start, measured on the same held-out pairs before the first step.
    let last = *losses.last().unwrap();
    assert!(
        last < kmeans_loss,
        "the held-out object-matching loss did not fall from k-means' {kmeans_loss}: {losses:?}"
    );
    // Fine-tuning keeps what k-means re-identifies (the world is hard: a collapse would fall
    // far below it).
    assert!(
        reid.iter().all(|&r| r > before - 0.05),
        "re-identification collapsed from {before}: {reid:?}"
    );
    assert!(done.exported.is_file() && done.best.is_file());
    // The export loads as a NetVLAD for the rest of the pipeline.
    airloc_model::NetVlad::load(&done.exported, &airloc_model::Device::flex()).unwrap();
}

#[test]
fn gcn_training_resumes_exactly_and_refuses_the_other_encoder() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(&dir.path().join("world"));
    let straight = dir.path().join("straight");
    let a = train_objects(
        &config(&straight, &tr, &val, ObjectEncoder::Gcn, 2),
        &tr,
        &val,
        None,
        &Silent,
    )
    .unwrap();
    assert_eq!(a.history.len(), 2);
    assert!(
        a.history
            .iter()
            .all(|m| m.train_loss.is_finite() && m.measured.val_reid_accuracy.is_some())
    );
    let split = dir.path().join("split");
    train_objects(
        &config(&split, &tr, &val, ObjectEncoder::Gcn, 1),
        &tr,
        &val,
        None,
        &Silent,
    )
    .unwrap();
    let b = train_objects(
        &config(&split, &tr, &val, ObjectEncoder::Gcn, 2),
        &tr,
        &val,
        Some(&split.join("epoch_001.bpk")),
        &Silent,
    )
    .unwrap();
    assert_eq!(
        weights(&straight.join("epoch_002.bpk")),
        weights(&split.join("epoch_002.bpk"))
    );
    assert_eq!(a.history.len(), b.history.len(), "epochs in both histories");
    assert!(!a.history.is_empty());
    for (x, y) in a.history.iter().zip(&b.history) {
        assert_eq!(
            (
                x.epoch,
                x.train_loss,
                x.measured.val_loss,
                x.measured.val_reid_accuracy
            ),
            (
                y.epoch,
                y.train_loss,
                y.measured.val_loss,
                y.measured.val_reid_accuracy
            )
        );
    }
    // The trained GCN loads for evaluation, BatchNorm running statistics included.
    let g = airloc_model::Gcn::load(&a.exported, &airloc_model::Device::flex()).unwrap();
    assert_eq!(g.output_dim(), 32);
    // It keeps the keypoint limit it was trained within, and encodes within it.
    assert_eq!(g.config().max_points, Some(16));
    let mut in_table = config(&dir.path().join("t"), &tr, &val, ObjectEncoder::Gcn, 1);
    in_table.gcn.max_points = Some(16);
    let err = train_objects(&in_table, &tr, &val, None, &Silent)
        .unwrap_err()
        .to_string();
    assert!(err.contains("[gcn] max_points"), "{err}");

    // A GCN checkpoint resumed as NetVLAD training: refused, naming the file and both encoders.
    let mut nv = config(&dir.path().join("nv"), &tr, &val, ObjectEncoder::Netvlad, 3);
    nv.netvlad = Some(a.exported.clone());
    let err = train_objects(
        &nv,
        &tr,
        &val,
        Some(&straight.join("epoch_002.bpk")),
        &Silent,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("epoch_002.bpk") && err.contains("gcn") && err.contains("netvlad"),
        "{err}"
    );
    // An encoder name that does not exist.
    assert!(
        ObjectEncoder::parse("transformer")
            .unwrap_err()
            .to_string()
            .contains("gcn or netvlad")
    );
    // NetVLAD fine-tuning without its start.
    let no_start = config(
        &dir.path().join("nv2"),
        &tr,
        &val,
        ObjectEncoder::Netvlad,
        1,
    );
    assert!(
        train_objects(&no_start, &tr, &val, None, &Silent)
            .unwrap_err()
            .to_string()
            .contains("--netvlad")
    );
}

#[test]
fn pairs_without_a_common_instance_are_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let (tr, _) = world(&dir.path().join("world"));
    let mut set = PairSet::new(&tr);
    let (all, skipped) = set.fixed_pairs();
    assert_eq!(skipped, 0);
    // Rename every instance of the first room's first image: its pairs share nothing.
    for o in &mut set.rooms[0][0] {
        o.id = format!("renamed-{}", o.id);
    }
    let (some, skipped) = set.fixed_pairs();
    assert_eq!(
        skipped, 2,
        "image 0 with image 1, and the last image with image 0"
    );
    assert_eq!(some.len(), all.len() - 2);
    let (epoch, skipped) = set.epoch_pairs(3);
    assert!(
        skipped >= 1
            && epoch
                .iter()
                .all(|&(r, a, b)| !(r == 0 && (a == 0 || b == 0)))
    );
}

/// The no-learning floor: an object's mean descriptor re-identifies held-out objects far above
/// a guess among an image's objects, and moving one object's descriptors moves only its row.
#[test]
fn the_descriptor_mean_re_identifies_above_a_guess() {
    use airloc_train::objects::{DescriptorMean, EncodesObjects, reidentify};
    let dir = tempfile::tempdir().unwrap();
    let (_, test) = world(dir.path());
    let set = PairSet::new(&test);
    let (pairs, _) = set.fixed_pairs();
    let device = airloc_model::Device::flex();
    let (correct, asked, _) = reidentify(
        &DescriptorMean,
        &set,
        &pairs,
        airloc_model::loss::Margins::default(),
        &device,
    )
    .unwrap();
    let objects: usize = pairs.iter().map(|&(r, _, b)| set.rooms[r][b].len()).sum();
    let guess = pairs.len() as f64 / objects as f64;
    let rate = correct as f64 / asked as f64;
    assert!(
        asked > 20 && rate > 3.0 * guess,
        "{correct}/{asked} against a guess of {guess:.3}"
    );
    // Each row is its object's own mean, unit length.
    let image = &set.rooms[0][0];
    let rows = airloc_model::nn::to_vec(DescriptorMean.encode(image, &device).unwrap());
    let d = rows.len() / image.len();
    let o = &image[0];
    let n = o.descs.len() / d;
    let mean: Vec<f32> = (0..d)
        .map(|j| (0..n).map(|k| o.descs[k * d + j]).sum::<f32>() / n as f32)
        .collect();
    let norm = mean.iter().map(|v| v * v).sum::<f32>().sqrt();
    for j in 0..d {
        assert!((rows[j] - mean[j] / norm).abs() < 1e-5, "value {j}");
    }
}

/// The trainer reports the floor beside its own validation: the descriptor mean's
/// re-identification on exactly the validation pairs it measures the encoder on.
#[test]
fn the_trainer_reports_the_descriptor_means_validation_floor() {
    use airloc_train::objects::{DescriptorMean, reidentify};
    let dir = tempfile::tempdir().unwrap();
    let (tr, val) = world(&dir.path().join("world"));
    let cfg = config(&dir.path().join("gcn"), &tr, &val, ObjectEncoder::Gcn, 1);
    let device = airloc_model::Device::flex();
    let done =
        airloc_train::objects::train_objects(&cfg, &tr, &val, None, &device, &Silent).unwrap();
    let set = PairSet::with_limits(&val, cfg.pair_limits());
    let (pairs, _) = set.fixed_pairs();
    let (c, n, _) = reidentify(&DescriptorMean, &set, &pairs, cfg.margins(), &device).unwrap();
    assert!(n > 20, "{n} objects asked");
    assert_eq!(done.val_floor, Some(c as f64 / n as f64));
    let no_val = ObjectTrainConfig {
        out: dir.path().join("no_val"),
        val_scenes: Vec::new(),
        ..cfg
    };
    let done =
        airloc_train::objects::train_objects(&no_val, &tr, &[], None, &device, &Silent).unwrap();
    assert_eq!(done.val_floor, None);
}
