//! SuperPoint against the release (`superpoint_*` fixtures): preprocessed input, logits,
//! probabilities, raw descriptors, keypoints and their descriptors, on every device.

mod common;

use airloc_model::Device;
use airloc_model::parity::{self, Check, Tolerances};
use airloc_model::superpoint::{self, DescriptorPath, Detection, Engine, ExtractOptions};
use common::*;

/// The tolerances on the CPU backends and on wgpu.
const SUPERPOINT_CPU: Tolerances = Tolerances::CPU;
#[cfg(feature = "wgpu")]
const SUPERPOINT_WGPU: Tolerances = Tolerances::WGPU;

fn grey_image() -> (Vec<u8>, [usize; 2]) {
    let img = image::open(fixture("superpoint_image.png")).expect("test image decodes");
    let g = img.to_luma8();
    let size = [g.height() as usize, g.width() as usize];
    (g.into_raw(), size)
}

fn run(device: &Device, path: DescriptorPath, engine: Engine, tol: Tolerances) -> Vec<Check> {
    let (grey, size) = grey_image();
    let checks = parity::superpoint(&fixtures(), &grey, size, device, path, engine, tol).unwrap();
    for c in &checks {
        eprintln!(
            "{}: max error {:e} (tolerance {:e})",
            c.name, c.max_error, c.tolerance
        );
    }
    checks
}

fn assert_all(checks: &[Check]) {
    for c in checks {
        assert!(
            c.passed(),
            "{}: max error {} > {}",
            c.name,
            c.max_error,
            c.tolerance
        );
    }
}

#[test]
fn superpoint_matches_the_release_on_the_host_engine_sparse_and_dense() {
    // The default on CPU devices: host GEMMs, batch norms folded, heads stacked.
    let d = Device::flex();
    assert_eq!(Engine::for_device(&d), Engine::Host);
    assert_all(&run(
        &d,
        DescriptorPath::Sparse,
        Engine::Host,
        SUPERPOINT_CPU,
    ));
    assert_all(&run(
        &d,
        DescriptorPath::Dense,
        Engine::Host,
        SUPERPOINT_CPU,
    ));
}

#[test]
fn superpoint_matches_the_release_on_flex_sparse_and_dense() {
    let d = Device::flex();
    assert_all(&run(
        &d,
        DescriptorPath::Sparse,
        Engine::Burn,
        SUPERPOINT_CPU,
    ));
    assert_all(&run(
        &d,
        DescriptorPath::Dense,
        Engine::Burn,
        SUPERPOINT_CPU,
    ));
}

#[cfg(feature = "ndarray")]
#[test]
fn superpoint_matches_the_release_on_ndarray() {
    #[allow(deprecated)]
    let d = Device::ndarray();
    assert_all(&run(
        &d,
        DescriptorPath::Sparse,
        Engine::Burn,
        SUPERPOINT_CPU,
    ));
}

#[cfg(feature = "wgpu")]
#[test]
fn superpoint_matches_the_release_on_wgpu() {
    if let Some(d) = wgpu() {
        // Same positions and order; float tolerances as the other wgpu parity tests.
        assert_eq!(Engine::for_device(&d), Engine::Burn);
        assert_all(&run(
            &d,
            DescriptorPath::Sparse,
            Engine::Burn,
            SUPERPOINT_WGPU,
        ));
    }
}

#[test]
fn resize_rule_follows_the_release() {
    // Short side to 480 unless the long side would pass 640.
    assert_eq!(superpoint::resized_size(480, 640, 480, 640), [480, 640]);
    assert_eq!(superpoint::resized_size(960, 1280, 480, 640), [480, 640]);
    assert_eq!(superpoint::resized_size(400, 1000, 480, 640), [256, 640]);
    assert_eq!(superpoint::resized_size(150, 200, 120, 160), [120, 160]);
    assert_eq!(superpoint::resized_size(1000, 500, 480, 640), [640, 320]);
}

#[test]
fn nms_keeps_the_strongest_and_clears_its_square() {
    let (h, w) = (32, 32);
    let mut prob = vec![0.0f32; h * w];
    prob[10 * w + 10] = 0.9; // kept
    prob[12 * w + 13] = 0.8; // within 4 of the first: suppressed
    prob[10 * w + 15] = 0.7; // 5 columns away: kept
    prob[2 * w + 20] = 0.95; // inside the border: removed after NMS
    prob[20 * w + 20] = 0.1; // below the threshold
    let o = ExtractOptions::new();
    let d = superpoint::detect(&prob, h, w, [h, w], &o);
    let at: Vec<(usize, usize)> = d.iter().map(|d: &Detection| (d.row, d.col)).collect();
    assert_eq!(at, vec![(10, 10), (10, 15)]);
}

#[test]
fn sparse_descriptors_equal_the_dense_map() {
    // Random raw descriptors; every pixel of the 16 x 24 grid read both ways.
    let (dim, hc, wc) = (7, 2, 3);
    let raw: Vec<f32> = (0..dim * hc * wc)
        .map(|i| ((i * 37 % 11) as f32 - 5.0) / 3.0)
        .collect();
    let d = Device::flex();
    let t = airloc_model::nn::tensor_from(raw.clone(), [1, dim, hc, wc], &d);
    let dense = airloc_model::nn::to_vec(superpoint::dense_descriptors(t));
    let (h, w) = (hc * 8, wc * 8);
    let points: Vec<Detection> = (0..h * w)
        .map(|i| Detection {
            row: i / w,
            col: i % w,
            score: 1.0,
        })
        .collect();
    let sparse = superpoint::sample_descriptors(&raw, dim, hc, wc, &points);
    let dense_at: Vec<f32> = points
        .iter()
        .flat_map(|p| {
            let dense = &dense;
            (0..dim).map(move |c| dense[c * h * w + p.row * w + p.col])
        })
        .collect();
    let worst = airloc_model::parity::max_abs_diff(&sparse, &dense_at);
    assert!(worst < 1e-6, "sparse vs dense: {worst}");
}

#[test]
fn a_checkpoint_of_another_architecture_is_refused_naming_the_file() {
    let err = airloc_model::SuperPoint::load(fixture("netvlad.pth"), &Device::flex())
        .expect_err("NetVLAD weights are not SuperPoint");
    let msg = err.to_string();
    assert!(
        msg.contains("netvlad.pth") && msg.contains("this is a NetVLAD checkpoint"),
        "{msg}"
    );
}
