//! SuperPoint on a 480 x 640 frame, flex (and wgpu when an adapter answers): the whole front
//! end with sparse descriptor reads (ours) and with the dense upsampled map (the release's way),
//! and each stage once, printed, to show where the time goes (flex, and wgpu when an adapter
//! answers).

use std::time::Instant;

use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::superpoint::{self, DescriptorPath, ExtractOptions};
use airloc_model::workload::{superpoint_case, superpoint_frame};
use airloc_model::{Device, SuperPointConfig};
use criterion::{Criterion, criterion_group, criterion_main};

fn stages(d: &Device, name: &str) {
    let model = SuperPointConfig::new().init(d).unwrap();
    let (h, w) = (480, 640);
    let input =
        superpoint::preprocess(&superpoint_frame(h, w), h, w, &ExtractOptions::new()).unwrap();
    let [ph, pw] = input.padded;
    let mut x = tensor_from(input.data.clone(), [1, 3, ph, pw], d);
    let _ = to_vec(model.forward(x.clone()).semi); // warm-up
    let mut total = 0.0;
    for (i, c) in model.vgg.iter().enumerate() {
        let t = Instant::now();
        x = burn::tensor::activation::relu(c.forward(x));
        if [1, 3, 6].contains(&i) {
            x = model.pool.forward(x);
        }
        let _: f32 = x.clone().sum().into_scalar();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        total += ms;
        let [_, co, hh, ww] = x.dims();
        eprintln!(
            "[{name}] vgg conv {} -> {co} x {hh} x {ww}: {ms:.1} ms",
            superpoint::VGG_CONVS[i]
        );
    }
    let t = Instant::now();
    let semi = model
        .bn_pb
        .forward(
            model
                .conv_pb
                .forward(model.bn_pa.forward(burn::tensor::activation::relu(
                    model.conv_pa.forward(x.clone()),
                ))),
        );
    let desc = model.bn_db.forward(
        model.conv_db.forward(
            model
                .bn_da
                .forward(burn::tensor::activation::relu(model.conv_da.forward(x))),
        ),
    );
    let prob = to_vec(superpoint::keypoint_probability(semi));
    let raw = to_vec(desc.clone());
    let heads = t.elapsed().as_secs_f64() * 1e3;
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
    let dense = match superpoint::dense_descriptors(desc).try_into_data() {
        Ok(_) => t.elapsed().as_secs_f64() * 1e3,
        Err(e) => {
            eprintln!("[{name}] dense map failed: {e:?}");
            f64::NAN
        }
    };
    eprintln!(
        "[{name}] backbone {total:.1} ms, heads + probability {heads:.1} ms, threshold + NMS {nms:.1} ms ({} kept at threshold 0), sparse descriptors {sparse:.2} ms, dense map {dense:.1} ms",
        det.len()
    );
}

fn bench(c: &mut Criterion) {
    // wgpu only with AIRLOC_BENCH_WGPU=1: on Mesa's software adapter one frame takes minutes.
    let mut devices = vec![("flex", Device::flex())];
    if std::env::var_os("AIRLOC_BENCH_WGPU").is_some()
        && let Some(g) = airloc_model::wgpu_if_available()
    {
        devices.push(("wgpu", g));
    }
    let mut group = c.benchmark_group("superpoint_480x640");
    group.sample_size(10);
    for (name, d) in &devices {
        stages(d, name);
    }
    for (name, d) in &devices {
        for path in [DescriptorPath::Sparse, DescriptorPath::Dense] {
            let mut case = superpoint_case(d, path).expect("SuperPoint");
            group.bench_function(format!("{name}/{}", case.id), |b| b.iter(|| (case.run)()));
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
