//! Autodiff parity with the release: from `geometry_small.pth`, three Adam steps (lr 1e-3) on
//! the batch of `training_cases.safetensors` reproduce the losses, the step-0 gradients and the
//! weights after three steps (manifest.json, `training_cases.safetensors`), with burn's
//! autodiff on every backend and with the host engine.

use airloc_model::Checkpoint;
use airloc_model::geometry::RoomBatch;
use airloc_model::host::geometry::HostGeometry;
use airloc_model::loss::{Margins, room_matching_loss};
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::state::StateDict;
use airloc_model::{Device, Geometry, GeometryConfig};
use airloc_train::adam::{Adam, AdamSettings, gradients_of};
use airloc_train::host::HostTrainer;

fn fixtures() -> std::path::PathBuf {
    airloc_testkit::parity()
}

fn features(cases: &StateDict, prefix: &str, n: usize) -> Vec<Vec<f32>> {
    (0..n)
        .map(|i| {
            cases.tensors[&format!("{prefix}_{i}_features")]
                .data
                .clone()
        })
        .collect()
}

use airloc_model::parity::{max_abs_diff, max_rel_diff as rel_err};

struct Case {
    train: StateDict,
    start: StateDict,
    config: GeometryConfig,
    rooms: Vec<Vec<f32>>,
    queries: Vec<Vec<f32>>,
    conns: Vec<f32>,
}

fn case() -> Case {
    let train = StateDict::load(fixtures().join("training_cases.safetensors")).unwrap();
    let geo_cases = StateDict::load(fixtures().join("geometry_cases.safetensors")).unwrap();
    let start = StateDict::load(fixtures().join("geometry_small.pth")).unwrap();
    let config = GeometryConfig::new().infer_from_state(&start).unwrap();
    Case {
        rooms: features(&geo_cases, "room", 4),
        queries: features(&train, "query", 6),
        conns: train.tensors["conns"].data.clone(),
        train,
        start,
        config,
    }
}

fn adam() -> Adam {
    Adam::new(AdamSettings {
        lr: 1e-3,
        ..AdamSettings::default()
    })
}

impl Case {
    fn check_loss(&self, step: usize, value: f32) {
        let want = self.train.tensors["losses"].data[step];
        let err = (value - want).abs();
        eprintln!("step {step}: loss ours {value} release {want} (|diff| {err:.2e})");
        assert!(err <= 1e-5, "loss at step {step}");
    }

    fn check_gradients(&self, g: &StateDict) {
        let mut checked = 0;
        for (key, expected) in self
            .train
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with("grad0."))
        {
            let name = &key["grad0.".len()..];
            let ours = g
                .tensors
                .get(name)
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            let e = rel_err(&ours.data, &expected.data);
            eprintln!("grad0 {name}: relative error {e:.2e}");
            assert!(e <= 1e-5, "grad0 {name}: {e}");
            checked += 1;
        }
        assert!(checked >= 9, "{checked} gradients checked");
    }

    fn check_after(&self, after: &StateDict) {
        let (mut checked, mut worst) = (0, 0.0f32);
        for (key, expected) in self
            .train
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with("after3."))
        {
            let name = &key["after3.".len()..];
            let ours = after
                .tensors
                .get(name)
                .unwrap_or_else(|| panic!("no weight {name}"));
            let e = max_abs_diff(&ours.data, &expected.data);
            assert!(e <= 1e-5, "after3 {name}: {e}");
            worst = worst.max(e);
            checked += 1;
        }
        eprintln!("after3: {checked} tensors, largest |ours - release| {worst:.2e}");
        assert!(checked >= 20);
    }
}

/// burn's modules and autodiff on `device`.
fn run(device: &Device) {
    let c = case();
    let mut model: Geometry = c.config.init_from_state(&c.start, device).unwrap();
    let r: Vec<&[f32]> = c.rooms.iter().map(Vec::as_slice).collect();
    let q: Vec<&[f32]> = c.queries.iter().map(Vec::as_slice).collect();
    let rooms = RoomBatch::new(&r, device).unwrap();
    let queries = RoomBatch::new(&q, device).unwrap();
    let conns = tensor_from(c.conns.clone(), [4, 6], device);
    let mut adam = adam();
    for step in 0..3 {
        let loss = room_matching_loss(
            model.forward(&rooms),
            model.forward(&queries),
            conns.clone(),
            Margins::default(),
        );
        c.check_loss(step, to_vec(loss.clone())[0]);
        let grads = loss.backward();
        if step == 0 {
            c.check_gradients(&gradients_of(model.clone(), &grads).to_state());
        }
        model = adam.step(model, &grads);
    }
    c.check_after(&model.to_state());
}

/// The host engine: forward and backward by hand, Adam over host buffers, and the moments
/// written back to burn's optimiser through `sync` as the training loop does each epoch.
#[test]
fn three_adam_steps_match_the_release_on_the_host_engine() {
    let c = case();
    let device = Device::flex().autodiff();
    let model: Geometry = c.config.init_from_state(&c.start, &device).unwrap();
    let r: Vec<&[f32]> = c.rooms.iter().map(Vec::as_slice).collect();
    let q: Vec<&[f32]> = c.queries.iter().map(Vec::as_slice).collect();
    let mut adam = adam();
    let mut host = HostTrainer::new(&model, &adam).unwrap();
    for step in 0..3 {
        if step == 2 {
            // Round trip through burn's optimiser between steps, as at an epoch's end.
            let synced = host.sync(model.clone(), &mut adam, &device);
            host = HostTrainer::new(&synced, &adam).unwrap();
        }
        let (loss, grads) = host
            .loss_and_gradients(&r, &q, &c.conns, Margins::default(), None)
            .unwrap();
        c.check_loss(step, loss);
        if step == 0 {
            let g = HostGeometry::replace(model.clone(), &grads, &device);
            c.check_gradients(&g.to_state());
        }
        host.apply(&mut adam, &grads);
    }
    assert_eq!(adam.step, 3);
    c.check_after(&host.sync(model, &mut adam, &device).to_state());
}

#[test]
fn three_adam_steps_match_the_release_on_flex() {
    run(&Device::flex().autodiff());
}

#[cfg(feature = "ndarray")]
#[test]
#[allow(deprecated)]
fn three_adam_steps_match_the_release_on_ndarray() {
    run(&Device::ndarray().autodiff());
}

#[cfg(feature = "wgpu")]
#[test]
fn three_adam_steps_match_the_release_on_wgpu() {
    if let Some(d) = airloc_testkit::wgpu_or_skip("three Adam steps on wgpu") {
        run(&d.autodiff());
    }
}
