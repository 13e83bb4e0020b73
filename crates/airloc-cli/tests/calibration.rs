//! The worlds do what they are for. The embedded default stays calibrated: with k-means NetVLAD
//! from its training buildings, appearance alone and whole-image NetVLAD score on its held-out
//! test buildings, under the release's protocol, within the calibration distances of the
//! paper's rows at K = 1, 2, 3; a change to the world's rules that moves them further fails
//! here, not in a README. And on the control world, where rooms differ by arrangement, the
//! geometry module trained with the quickstart's recipe finds held-out rooms above chance.

use airloc_data::synth::{self, WorldConfig};
use airloc_infer::eval::EvalOptions;
use airloc_infer::{Encoders, Method, evaluate, paper};
use airloc_model::Device;
use airloc_train::kmeans::{KMeans, init_netvlad};

#[test]
fn the_default_world_scores_appearance_and_netvlad_within_the_calibration_distances() {
    // In memory: on disk the default world takes 5 GB.
    let cfg = WorldConfig::default();
    let (world, scenes) = synth::generate_in_memory(&cfg, &|_, _| {}).unwrap();
    let (train, rest) = scenes.split_at(world.train_scenes.len());
    let test = &rest[..world.test_scenes.len()];
    let device = Device::flex();
    let netvlad = init_netvlad(train, cfg.database_images, KMeans::default(), &device).unwrap();
    let enc = Encoders::new(device, netvlad, None, None);
    let opts = EvalOptions {
        ks: paper::CALIBRATION_KS.to_vec(),
        methods: vec![Method::Appearance, Method::Netvlad],
        ..EvalOptions::default()
    };
    let report = evaluate(&enc, test, &opts, &|_, _| {}).unwrap();
    let mut off = Vec::new();
    for m in [Method::Appearance, Method::Netvlad] {
        let tol = paper::calibration_tolerance(m).expect("a calibration target");
        for k in paper::CALIBRATION_KS {
            let ours = 100.0 * report.row(m, k, None).expect("a row").accuracy;
            let theirs = paper::accuracy(m, k).expect("the paper's number");
            if (ours - theirs).abs() > tol {
                off.push(format!(
                    "{} K={k}: {ours:.2} against {theirs:.2} (±{tol})",
                    m.name()
                ));
            }
        }
    }
    assert!(off.is_empty(), "off the calibration: {off:?}");
}

#[test]
fn on_the_control_world_geometry_alone_finds_held_out_rooms_above_chance() {
    use airloc_model::Checkpoint;
    use airloc_train::config::GeometryTrainConfig;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let control: WorldConfig =
        serde_json::from_slice(&std::fs::read(root.join("world_control.json")).unwrap()).unwrap();
    // Two test buildings instead of four, for time: 14 rooms in one list.
    let cfg = WorldConfig {
        test_buildings: 2,
        ..control
    };
    let dir = tempfile::tempdir().unwrap();
    let (world, scenes) = synth::generate_in_memory(&cfg, &|_, _| {}).unwrap();
    let (train, rest) = scenes.split_at(world.train_scenes.len());
    let (test, val) = rest.split_at(world.test_scenes.len());
    let device = Device::flex();
    let mut train_cfg: GeometryTrainConfig = toml::from_str(
        &std::fs::read_to_string(root.join("train_geometry_synthetic.toml")).unwrap(),
    )
    .unwrap();
    train_cfg.scenes = world.train_scenes.clone();
    train_cfg.val_scenes = world.val_scenes.clone();
    train_cfg.netvlad = None;
    train_cfg.out = dir.path().join("geometry");
    let trained = airloc_train::geometry::train_geometry(
        &train_cfg,
        train,
        val,
        None,
        &device,
        &airloc_train::run::Silent,
    )
    .unwrap();
    let geometry = airloc_model::Geometry::load(&trained.run.best, &device).unwrap();
    let netvlad = init_netvlad(train, 1, KMeans::default(), &device).unwrap();
    let enc = Encoders::new(device, netvlad, Some(geometry), None);
    let opts = EvalOptions {
        ks: vec![1],
        methods: vec![Method::Geometry],
        ..EvalOptions::default()
    };
    let report = evaluate(&enc, test, &opts, &|_, _| {}).unwrap();
    let row = report.row(Method::Geometry, 1, None).unwrap();
    eprintln!(
        "control world: geometry alone {:.2} % [{:.1}, {:.1}], chance {:.2} %",
        100.0 * row.accuracy,
        100.0 * row.accuracy_interval[0],
        100.0 * row.accuracy_interval[1],
        100.0 * row.chance
    );
    assert!(
        row.accuracy_interval[0] > row.chance,
        "geometry alone {:.2} % [{:.1}, {:.1}] against chance {:.2} %",
        100.0 * row.accuracy,
        100.0 * row.accuracy_interval[0],
        100.0 * row.accuracy_interval[1],
        100.0 * row.chance
    );
}
