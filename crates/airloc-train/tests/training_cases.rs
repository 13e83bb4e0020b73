//! Autodiff parity with the release: from `geometry_small.pth`, three Adam steps (lr 1e-3) on
//! the batch of `training_cases.safetensors` reproduce the losses, the step-0 gradients and the
//! weights after three steps (manifest.json, `training_cases.safetensors`).

use airloc_model::geometry::RoomBatch;
use airloc_model::loss::{Margins, room_matching_loss};
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::state::StateDict;
use airloc_model::{Device, Geometry, GeometryConfig};
use airloc_train::adam::{Adam, AdamSettings, gradients_of};

fn fixtures() -> std::path::PathBuf {
    airloc_data::fixtures::parity()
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

fn run(device: &Device) {
    let train = StateDict::load(fixtures().join("training_cases.safetensors")).unwrap();
    let geo_cases = StateDict::load(fixtures().join("geometry_cases.safetensors")).unwrap();
    let start = StateDict::load(fixtures().join("geometry_small.pth")).unwrap();
    let config = GeometryConfig::new().infer_from_state(&start).unwrap();
    let mut model: Geometry = config.init_from_state(&start, device).unwrap();

    let rooms = features(&geo_cases, "room", 4);
    let queries = features(&train, "query", 6);
    let conns = &train.tensors["conns"];
    let r: Vec<&[f32]> = rooms.iter().map(Vec::as_slice).collect();
    let q: Vec<&[f32]> = queries.iter().map(Vec::as_slice).collect();
    let rooms = RoomBatch::new(&r, device).unwrap();
    let queries = RoomBatch::new(&q, device).unwrap();
    let conns = tensor_from(conns.data.clone(), [4, 6], device);
    let losses = &train.tensors["losses"].data;

    let mut adam = Adam::new(AdamSettings {
        lr: 1e-3,
        ..AdamSettings::default()
    });
    for step in 0..3 {
        let loss = room_matching_loss(
            model.forward(&rooms),
            model.forward(&queries),
            conns.clone(),
            Margins::default(),
        );
        let value = to_vec(loss.clone())[0];
        let err = (value - losses[step]).abs();
        eprintln!(
            "step {step}: loss ours {value} release {} (|diff| {err:.2e})",
            losses[step]
        );
        assert!(err <= 1e-5, "loss at step {step}");
        let grads = loss.backward();
        if step == 0 {
            let g = gradients_of(model.clone(), &grads).to_state();
            let mut checked = 0;
            for (key, expected) in train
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
        model = adam.step(model, &grads);
    }
    let after = model.to_state();
    let (mut checked, mut worst) = (0, 0.0f32);
    for (key, expected) in train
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

#[test]
fn three_adam_steps_match_the_release_on_flex() {
    run(&Device::flex().autodiff());
}

#[test]
#[allow(deprecated)]
fn three_adam_steps_match_the_release_on_ndarray() {
    run(&Device::ndarray().autodiff());
}

#[cfg(feature = "wgpu")]
#[test]
fn three_adam_steps_match_the_release_on_wgpu() {
    if let Some(d) = airloc_model::wgpu_or_skip("three Adam steps on wgpu") {
        run(&d.autodiff());
    }
}
