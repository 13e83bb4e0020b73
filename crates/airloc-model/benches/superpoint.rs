//! SuperPoint on a 480 x 640 frame: the whole front end on each engine (host GEMMs, the
//! default on CPU devices; burn's modules on flex, and on wgpu when an adapter answers), with
//! sparse descriptor reads (ours) and the dense upsampled map (the release's way); and first a
//! per-layer table, best of 3, printed, to show where the time goes. `superpoint_torch.py`
//! beside this file prints the same table for torch.

use std::time::Instant;

use airloc_model::host::conv::{Epilogue, Padded};
use airloc_model::host::superpoint::HostSuperPoint;
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::superpoint::{self, DescriptorPath, Engine, ExtractOptions, POOL_AFTER};
use airloc_model::workload::{superpoint_case, superpoint_frame};
use airloc_model::{Device, SuperPointConfig};
use burn::tensor::activation::relu;
use criterion::{Criterion, criterion_group, criterion_main};

/// Best of 3 wall times of `f`, in ms, after one warm-up.
fn best_ms<T>(mut f: impl FnMut() -> T) -> (f64, T) {
    let mut out = f();
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        out = f();
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
    }
    (best, out)
}

/// Per layer: burn's convolution (+ ReLU, + pooling) against the host engine's, flex.
fn layers(d: &Device) {
    let model = SuperPointConfig::new().init(d).unwrap();
    let host = HostSuperPoint::new(&model);
    let (h, w) = (480, 640);
    let input =
        superpoint::preprocess(&superpoint_frame(h, w), h, w, &ExtractOptions::new()).unwrap();
    let [ph, pw] = input.padded;
    let mut x = tensor_from(input.data.clone(), [1, 3, ph, pw], d);
    let mut hx = Padded::from_chw(&input.data, 3, ph, pw, 1);
    eprintln!("| layer | input | GFLOP | burn (flex) ms | GFLOP/s | host ms | GFLOP/s |");
    eprintln!("|---|---|---|---|---|---|---|");
    let (mut burn_total, mut host_total) = (0.0, 0.0);
    let mut row = |name: String, shape: String, gflop: f64, b: f64, hm: f64| {
        burn_total += b;
        host_total += hm;
        eprintln!(
            "| {name} | {shape} | {gflop:.2} | {b:.1} | {:.0} | {hm:.1} | {:.0} |",
            gflop / b * 1e3,
            gflop / hm * 1e3
        );
    };
    for (i, c) in model.vgg.iter().enumerate() {
        let pool = POOL_AFTER.contains(&i);
        let [_, ci, hh, ww] = x.dims();
        let co = c.weight.dims()[0];
        let gflop = 2.0 * (co * ci * 9 * hh * ww) as f64 / 1e9;
        let (b, y) = best_ms(|| {
            let mut y = relu(c.forward(x.clone()));
            if pool {
                y = model.pool.forward(y);
            }
            let _: f32 = y.clone().sum().into_scalar();
            y
        });
        let e = Epilogue { relu: true, pool };
        let (hm, hy) = best_ms(|| host.vgg[i].forward(&hx, e, 1));
        let name = format!(
            "vgg {}{}",
            superpoint::VGG_CONVS[i],
            if pool { " + pool" } else { "" }
        );
        row(name, format!("{ci} x {hh} x {ww}"), gflop, b, hm);
        (x, hx) = (y, hy);
    }
    let [_, ci, hh, ww] = x.dims();
    let heads_gflop = 2.0 * (2 * 256 * ci * 9 * hh * ww) as f64 / 1e9;
    let point_gflop = 2.0 * ((65 + 256) * 256 * hh * ww) as f64 / 1e9;
    let (b, _) = best_ms(|| {
        let a = model.bn_pa.forward(relu(model.conv_pa.forward(x.clone())));
        let dd = model.bn_da.forward(relu(model.conv_da.forward(x.clone())));
        let _: f32 = a.sum().into_scalar::<f32>() + dd.sum().into_scalar::<f32>();
    });
    let e = Epilogue {
        relu: true,
        pool: false,
    };
    let (hm, heads) = best_ms(|| host.heads.forward(&hx, e, 0));
    row(
        "convPa, convDa 3 x 3 (+ bnPa, bnDa on burn)".into(),
        format!("{ci} x {hh} x {ww}"),
        heads_gflop,
        b,
        hm,
    );
    let a = model.bn_pa.forward(relu(model.conv_pa.forward(x.clone())));
    let dd = model.bn_da.forward(relu(model.conv_da.forward(x.clone())));
    let (b, _) = best_ms(|| {
        let s = model.bn_pb.forward(model.conv_pb.forward(a.clone()));
        let r = model.bn_db.forward(model.conv_db.forward(dd.clone()));
        let _: f32 = s.sum().into_scalar::<f32>() + r.sum().into_scalar::<f32>();
    });
    let (hm, _) = best_ms(|| {
        (
            host.points.pointwise(&heads, 0),
            host.descriptors.pointwise(&heads, host.points.c_in),
        )
    });
    row(
        "convPb, convDb 1 x 1 (+ bnPb, bnDb; folded on host)".into(),
        format!("{} x {hh} x {ww}", 2 * 256),
        point_gflop,
        b,
        hm,
    );
    eprintln!("| network | | | {burn_total:.1} | | {host_total:.1} | |");
}

/// The steps after the network, once each (they are the same on every engine).
fn after_network(d: &Device, name: &str) {
    let model = SuperPointConfig::new().init(d).unwrap();
    let (h, w) = (480, 640);
    let input =
        superpoint::preprocess(&superpoint_frame(h, w), h, w, &ExtractOptions::new()).unwrap();
    let [ph, pw] = input.padded;
    let x = tensor_from(input.data.clone(), [1, 3, ph, pw], d);
    let out = model.forward(x);
    let t = Instant::now();
    let prob = to_vec(superpoint::keypoint_probability(out.semi));
    let softmax = t.elapsed().as_secs_f64() * 1e3;
    let raw = to_vec(out.desc_raw.clone());
    let t = Instant::now();
    let det = superpoint::detect(
        &prob,
        ph,
        pw,
        input.resized,
        &ExtractOptions::new().with_threshold(0.0),
    );
    let nms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let _ = superpoint::sample_descriptors(&raw, 256, ph / 8, pw / 8, &det);
    let sparse = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    // 315 MB at 480 x 640: more than a wgpu adapter may allocate at once.
    let dense = match superpoint::dense_descriptors(out.desc_raw).try_into_data() {
        Ok(_) => t.elapsed().as_secs_f64() * 1e3,
        Err(e) => {
            eprintln!("[{name}] dense map failed: {e:?}");
            f64::NAN
        }
    };
    eprintln!(
        "[{name}] softmax {softmax:.1} ms, threshold + NMS {nms:.1} ms ({} kept at threshold 0), sparse descriptors {sparse:.2} ms, dense map {dense:.1} ms",
        det.len()
    );
}

fn bench(c: &mut Criterion) {
    let flex = Device::flex();
    layers(&flex);
    after_network(&flex, "flex");
    // wgpu only with AIRLOC_BENCH_WGPU=1: on Mesa's software adapter one frame takes minutes.
    let mut runs = vec![
        ("flex", flex.clone(), Engine::Host),
        ("flex", flex, Engine::Burn),
    ];
    if std::env::var_os("AIRLOC_BENCH_WGPU").is_some()
        && let Some(g) = airloc_model::wgpu_if_available()
    {
        runs.push(("wgpu", g, Engine::Burn));
    }
    let mut group = c.benchmark_group("superpoint_480x640");
    group.sample_size(10);
    for (name, d, engine) in &runs {
        for path in [DescriptorPath::Sparse, DescriptorPath::Dense] {
            let mut case = superpoint_case(d, path, *engine).expect("SuperPoint");
            group.bench_function(format!("{name}/{}", case.id), |b| b.iter(|| (case.run)()));
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
