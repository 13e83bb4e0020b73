//! The GCN in training mode: a padded batch normalises each object by its own keypoints (as the
//! release, which runs one object at a time), and its running statistics equal those of the
//! objects run one by one in the same order.

use airloc_model::Checkpoint;
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::{Device, Gcn, GcnConfig};
use burn::tensor::Tensor;

fn objects() -> Vec<(Vec<f32>, Vec<f32>)> {
    let mut seed = 5u64;
    let mut next = move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 40) as f32 / (1u64 << 24) as f32
    };
    [6usize, 11, 4]
        .iter()
        .map(|&n| {
            let p = (0..n * 2).map(|_| next() * 300.0).collect();
            let d = (0..n * 32).map(|_| next() - 0.5).collect();
            (p, d)
        })
        .collect()
}

/// The widths both tests train at (descriptors of 32).
fn small() -> GcnConfig {
    GcnConfig::new()
        .with_descriptor_dim(32)
        .with_hidden_dim(24)
        .with_nheads(2)
        .with_nout(40)
}

/// `model.forward` over `objs` as one padded batch, `pad` keypoints longer than the longest.
fn forward_padded(model: &Gcn, objs: &[(Vec<f32>, Vec<f32>)], pad: usize, d: &Device) -> Vec<f32> {
    let (b, n) = (
        objs.len(),
        objs.iter().map(|o| o.0.len() / 2).max().unwrap() + pad,
    );
    let (mut pts, mut ds, mut mask) = (
        vec![0.0; b * n * 2],
        vec![0.0; b * n * 32],
        vec![0.0; b * n],
    );
    for (k, (p, x)) in objs.iter().enumerate() {
        pts[k * n * 2..k * n * 2 + p.len()].copy_from_slice(p);
        ds[k * n * 32..k * n * 32 + x.len()].copy_from_slice(x);
        mask[k * n..k * n + p.len() / 2].fill(1.0);
    }
    to_vec(model.forward(
        tensor_from(pts, [b, n, 2], d),
        tensor_from(ds, [b, n, 32], d),
        tensor_from(mask, [b, n], d),
    ))
}

#[test]
fn batched_training_forward_equals_objects_one_at_a_time() {
    let d = Device::flex().autodiff();
    let cfg = small();
    let state = cfg.init(&d).unwrap().to_state();
    let one = cfg.init_from_state(&state, &d).unwrap();
    let batched = cfg.init_from_state(&state, &d).unwrap();
    let objs = objects();
    let mut singles = Vec::new();
    for (p, x) in &objs {
        let n = p.len() / 2;
        singles.extend(to_vec(one.forward(
            tensor_from(p.clone(), [1, n, 2], &d),
            tensor_from(x.clone(), [1, n, 32], &d),
            Tensor::ones([1, n], &d),
        )));
    }
    let out = forward_padded(&batched, &objs, 0, &d);
    let worst = airloc_model::parity::max_abs_diff(&out, &singles);
    assert!(worst < 1e-5, "batched vs one at a time: {worst}");
    // Running statistics: the same sequence of updates.
    let (a, b) = (one.to_state(), batched.to_state());
    let mut compared = 0;
    for (k, e) in &a.tensors {
        if k.contains("running_") {
            // Relative: positions in pixels give variances in the thousands.
            let diff = airloc_model::parity::max_rel_diff(&b.tensors[k].data, &e.data);
            assert!(diff < 1e-6, "{k}: relative {diff}");
            compared += 1;
        }
    }
    assert_eq!(compared, 2 * 6, "running mean and var of the 6 BatchNorms");
    // And they moved from their initial values: training mode ran.
    assert_ne!(
        a.tensors["gcn.atten1.bn1.running_mean"].data,
        state.tensors["gcn.atten1.bn1.running_mean"].data
    );
}

/// `BatchStatistics::Batch`: every real keypoint of the batch in one set of statistics. The
/// first BatchNorm's running mean moves by momentum times the mean of its input over all real
/// keypoints; padding changes nothing; and the output differs from per-object statistics.
#[test]
fn batch_statistics_pool_every_real_keypoint_of_the_batch() {
    use airloc_model::BatchStatistics;
    let d = Device::flex().autodiff();
    let cfg = small();
    let state = cfg.init(&d).unwrap().to_state();
    let objs = objects();
    let run = |statistics: BatchStatistics, pad: usize| {
        let model = GcnConfig {
            batch_statistics: statistics,
            ..cfg.clone()
        }
        .init_from_state(&state, &d)
        .unwrap();
        let out = forward_padded(&model, &objs, pad, &d);
        (out, model.to_state())
    };
    let (out, after) = run(BatchStatistics::Batch, 0);
    // Linear 2 -> 4 (torch layout [out, in]) of the mean position over all 21 keypoints.
    let all: Vec<f32> = objs.iter().flat_map(|o| o.0.iter().copied()).collect();
    let count = (all.len() / 2) as f32;
    let mean_p = [
        all.iter().step_by(2).sum::<f32>() / count,
        all.iter().skip(1).step_by(2).sum::<f32>() / count,
    ];
    let w = &state.tensors["points_encoder.point_encoder0.weight"].data;
    let b = &state.tensors["points_encoder.point_encoder0.bias"].data;
    let expected: Vec<f32> = (0..4)
        .map(|j| 0.1 * (w[2 * j] * mean_p[0] + w[2 * j + 1] * mean_p[1] + b[j]))
        .collect();
    let got = &after.tensors["points_encoder.point_encoder1.running_mean"].data;
    let diff = airloc_model::parity::max_rel_diff(got, &expected);
    assert!(diff < 1e-4, "{got:?} vs {expected:?}: {diff}");
    let (padded, padded_state) = run(BatchStatistics::Batch, 7);
    assert!(airloc_model::parity::max_abs_diff(&out, &padded) < 1e-5);
    for (k, e) in &after.tensors {
        if k.contains("running_") {
            let diff = airloc_model::parity::max_rel_diff(&padded_state.tensors[k].data, &e.data);
            assert!(diff < 1e-5, "{k}: {diff}");
        }
    }
    let (per_object, _) = run(BatchStatistics::PerObject, 0);
    assert!(airloc_model::parity::max_abs_diff(&out, &per_object) > 1e-3);
}
