//! Benchmark workloads, defined once for `cargo bench` and `airloc bench`: inputs of a given
//! size from a small deterministic generator, modules freshly initialised at the release's
//! widths (the cost of every stage depends on sizes, not on the weights' values), each set up as
//! a [`Case`] whose `run` is one timed repetition. Higher crates add theirs (`airloc-infer`:
//! locate; `airloc-train`: a training step).

use crate::nn::tensor_from;
use crate::superpoint::{DescriptorPath, Engine, ExtractOptions, Network};
use crate::{Device, GeometryConfig, NetVladConfig, Result, SuperPointConfig};

/// A small deterministic generator (the workloads need no statistical quality).
#[derive(Debug, Clone)]
pub struct Lcg(pub u64);

impl Lcg {
    /// Uniform in [0, 1).
    pub fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }

    /// `n` values uniform in [0, scale).
    pub fn values(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.next() * scale).collect()
    }
}

/// One workload, set up: `run` is one repetition of what is timed.
pub struct Case<'a> {
    /// The criterion id (`name/parameter`).
    pub id: String,
    /// The `airloc bench` table's row.
    pub label: String,
    /// One repetition of what is timed.
    pub run: Box<dyn FnMut() + 'a>,
    /// What the stage must do at least, where it is counted: its limit on a machine is
    /// [`Limits::seconds`].
    pub work: Option<Work>,
}

impl<'a> Case<'a> {
    /// A case without its work counted.
    pub fn new(id: impl Into<String>, label: impl Into<String>, run: impl FnMut() + 'a) -> Self {
        Case {
            id: id.into(),
            label: label.into(),
            run: Box::new(run),
            work: None,
        }
    }

    /// The same case with its [`Work`] counted.
    pub fn with_work(self, work: Work) -> Self {
        Case {
            work: Some(work),
            ..self
        }
    }
}

/// The work a stage cannot avoid, as its stages run one after another: floating-point
/// operations (a multiply-add is 2; f64 counted as f32) and bytes read from memory once
/// (weights and database rows, which a cold cache must bring in).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Work {
    /// Floating-point operations.
    pub flops: f64,
    /// Bytes read from memory once.
    pub bytes: f64,
}

impl Work {
    /// Two stages, one after the other.
    pub fn then(self, next: Work) -> Work {
        Work {
            flops: self.flops + next.flops,
            bytes: self.bytes + next.bytes,
        }
    }

    /// NetVLAD over objects of `keypoints` keypoints in all (release widths: 32 clusters of 256):
    /// the soft assignment and the residual sums, each `N x 256 x 32` multiply-adds.
    pub fn netvlad(keypoints: usize) -> Work {
        let (k, d) = (32.0, 256.0);
        Work {
            flops: 4.0 * keypoints as f64 * d * k,
            bytes: 4.0 * (keypoints as f64 * d + 2.0 * k * d),
        }
    }

    /// One room's geometry embedding of `z` objects at the release's widths, by the split
    /// sums: the points encoder and the head transforms `u = g W` on the objects (linear in
    /// `z`), about 14 operations per value of layer 1's output `X` (`E x 4,096`: its rows, the
    /// leaky ReLU, layer 2's logits and the pooled `cᵀ X`), and the folded readout; reading the
    /// head weights (4 MiB) and the readout matrix (16 MiB).
    pub fn geometry(z: usize) -> Work {
        let cfg = GeometryConfig::new();
        let (z, e) = (z as f64, (z * z.saturating_sub(1) / 2) as f64);
        let dims = &cfg.points_encoder_dims;
        let encoder: f64 = dims.windows(2).map(|w| (w[0] * w[1]) as f64).sum();
        let node = *dims.last().unwrap_or(&256) as f64;
        let hd = (cfg.nheads * cfg.hidden_dim) as f64;
        let nout = cfg.nout as f64;
        Work {
            flops: 2.0 * z * (encoder + node * hd) + 14.0 * e * hd + 2.0 * (hd * nout + nout),
            bytes: 4.0 * (encoder + node * hd + hd * nout),
        }
    }

    /// SuperPoint's convolutions on one `h x w` frame (the release's layers: VGG up to `x3`,
    /// both heads), multiply-adds only.
    pub fn superpoint(h: usize, w: usize) -> Work {
        let px = |s: usize| (h / s * (w / s)) as f64;
        // (input channels, output channels, kernel side, scale)
        let convs = [
            (3, 64, 3, 1),
            (64, 64, 3, 1),
            (64, 128, 3, 2),
            (128, 128, 3, 2),
            (128, 256, 3, 4),
            (256, 256, 3, 4),
            (256, 256, 3, 4),
            (256, 256, 3, 8),
            (256, 256, 3, 8),
            (256, 65, 1, 8),
            (256, 256, 1, 8),
        ];
        let (mut flops, mut bytes) = (0.0, 0.0);
        for (cin, cout, k, s) in convs {
            let weights = (cin * cout * k * k) as f64;
            flops += 2.0 * weights * px(s);
            bytes += 4.0 * weights;
        }
        Work {
            flops,
            bytes: bytes + 4.0 * px(1),
        }
    }
}

/// This machine's rates for [`Work`]: its peak of fused multiply-adds, GEMM's (gemm, the
/// product every engine here calls, on rayon's threads) and a read of memory on every thread.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// FLOP/s of independent fused multiply-adds in registers at the CPU's vector width on
    /// every thread, best of 5: no single-precision product can go faster.
    pub peak_flops: f64,
    /// FLOP/s of a 1,024³ single-precision product, best of 5.
    pub gemm_flops: f64,
    /// Bytes/s summing a 512 MiB buffer on every thread, best of 5.
    pub read_bytes: f64,
}

impl Limits {
    /// Measure both rates (about a second).
    pub fn measure() -> Limits {
        use crate::host::{Threads, View, product};
        use rayon::prelude::*;
        let n = 1024;
        let mut rng = Lcg(3);
        let (a, b) = (rng.values(n * n, 1.0), rng.values(n * n, 1.0));
        let best = |f: &mut dyn FnMut()| {
            f();
            (0..5)
                .map(|_| {
                    let t = std::time::Instant::now();
                    f();
                    t.elapsed().as_secs_f64()
                })
                .fold(f64::INFINITY, f64::min)
        };
        let gemm = best(&mut || {
            std::hint::black_box(product(
                View::new(&a, n, n),
                View::new(&b, n, n),
                Threads::Pool,
            ));
        });
        let buffer = vec![1.0f32; 128 << 20];
        let read = best(&mut || {
            let s: f32 = buffer
                .par_chunks(1 << 16)
                .map(|c| {
                    let mut acc = [0.0f32; 16];
                    for block in c.chunks_exact(16) {
                        for (a, v) in acc.iter_mut().zip(block) {
                            *a += v;
                        }
                    }
                    acc.iter().sum::<f32>()
                })
                .sum();
            std::hint::black_box(s);
        });
        let threads = rayon::current_num_threads();
        let peak = best(&mut || {
            let s: f32 = (0..threads)
                .into_par_iter()
                .map(|_| fma_probe(PROBE_STEPS))
                .sum();
            std::hint::black_box(s);
        });
        Limits {
            peak_flops: (threads * PROBE_STEPS * PROBE_FLOPS) as f64 / peak,
            gemm_flops: 2.0 * (n * n * n) as f64 / gemm,
            read_bytes: (buffer.len() * 4) as f64 / read,
        }
    }

    /// The least time `work` can take here: its FLOPs at the peak rate or its bytes at the
    /// read rate, whichever is longer.
    pub fn seconds(&self, work: &Work) -> f64 {
        (work.flops / self.peak_flops).max(work.bytes / self.read_bytes)
    }
}

/// Iterations of [`fma_probe`] per thread, and the FLOPs of one 8-lane step of its 12 chains.
const PROBE_STEPS: usize = 10_000_000;
const PROBE_FLOPS: usize = 12 * 8 * 2;

/// `steps` rounds of 12 independent 8-lane fused multiply-adds (enough chains to hide the
/// latency), at the CPU's widest vectors (AVX-512 steps count twice: 16 lanes, half as many
/// steps); the lanes' sum, so that nothing is optimised away.
fn fma_probe(steps: usize) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") {
        #[target_feature(enable = "avx512f")]
        fn avx512(steps: usize) -> f32 {
            use std::arch::x86_64::*;
            let (x, y) = (_mm512_set1_ps(0.999_99), _mm512_set1_ps(1e-6));
            let mut a = [_mm512_set1_ps(1.0); 12];
            for _ in 0..steps / 2 {
                for v in a.iter_mut() {
                    *v = _mm512_fmadd_ps(*v, x, y);
                }
            }
            let sum = a
                .iter()
                .fold(_mm512_setzero_ps(), |s, v| _mm512_add_ps(s, *v));
            _mm512_reduce_add_ps(sum)
        }
        // SAFETY: the CPU has the feature the function is compiled for.
        return unsafe { avx512(steps) };
    }
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        #[target_feature(enable = "avx2,fma")]
        fn avx2(steps: usize) -> f32 {
            use std::arch::x86_64::*;
            let (x, y) = (_mm256_set1_ps(0.999_99), _mm256_set1_ps(1e-6));
            let mut a = [_mm256_set1_ps(1.0); 12];
            for _ in 0..steps {
                for v in a.iter_mut() {
                    *v = _mm256_fmadd_ps(*v, x, y);
                }
            }
            let mut lanes = [0.0f32; 8];
            let sum = a
                .iter()
                .fold(_mm256_setzero_ps(), |s, v| _mm256_add_ps(s, *v));
            // SAFETY: `lanes` holds 8 floats.
            unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sum) };
            lanes.iter().sum()
        }
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { avx2(steps) };
    }
    let mut a = [[1.0f32; 8]; 12];
    for _ in 0..steps {
        for v in a.iter_mut().flatten() {
            *v = v.mul_add(0.999_99, 1e-6);
        }
    }
    a.iter().flatten().sum()
}

/// NetVLAD at the release's widths (32 clusters, random centroids): one object of 60
/// keypoints, and a room of 10 objects of 15 to 150 keypoints; by the device's engine, and by
/// burn's modules where that is the host one.
pub fn netvlad_cases(device: &Device) -> Result<Vec<Case<'static>>> {
    let mut rng = Lcg(7);
    let model = NetVladConfig::new().init_from_centroids(&rng.values(32 * 256, 1.0), device)?;
    let one = rng.values(60 * 256, 1.0);
    let room: Vec<Vec<f32>> = (0..10)
        .map(|i| rng.values((15 + 15 * i) * 256, 1.0))
        .collect();
    let keypoints = room.iter().map(|o| o.len() / 256).sum();
    let mut cases = Vec::new();
    for engine in Engine::available(device) {
        let e = engine.name();
        let (m, d, one) = (model.clone(), device.clone(), one.clone());
        cases.push(
            Case::new(
                format!("{e}/one_object_60kp"),
                format!("NetVLAD, one object of 60 keypoints ({e})"),
                move || {
                    let _ = m
                        .encode_on(engine, &[one.as_slice()], &d)
                        .map(|t| t.into_data());
                },
            )
            .with_work(Work::netvlad(60)),
        );
        let (m, d, room) = (model.clone(), device.clone(), room.clone());
        cases.push(
            Case::new(
                format!("{e}/room_10_objects"),
                format!("NetVLAD, a room of 10 objects (15 to 150 keypoints) ({e})"),
                move || {
                    let refs: Vec<&[f32]> = room.iter().map(Vec::as_slice).collect();
                    let _ = m.encode_on(engine, &refs, &d).map(|t| t.into_data());
                },
            )
            .with_work(Work::netvlad(keypoints)),
        );
    }
    Ok(cases)
}

/// One room's geometry embedding at the release's widths for Z = 5, 10, 20, 40 objects: on a CPU
/// device the host engine's inference form (`host/Z`, what rooms and queries use there) and
/// its training forward (`host_direct/Z`, the direct sums); burn's node-space form with the
/// weight products made once (`node_space/Z`, what other devices use), without them
/// (`node_space_unprepared/Z`), the literal edge-space form (`edge_space/Z`, Z up to 20), and
/// 100 rooms of 5 to 20 objects in one call.
pub fn room_embedding_cases(device: &Device) -> Vec<Case<'static>> {
    let model = GeometryConfig::new().init(device);
    let prepared = model.prepare();
    let host = Some(crate::engine::RoomEmbedder::new(&model, device))
        .filter(|e| e.engine() == crate::Engine::Host);
    let mut rng = Lcg(5);
    let mut cases = Vec::new();
    for z in [5usize, 10, 20, 40] {
        let room = rng.values(z * 12, 500.0);
        if let Some(crate::engine::RoomEmbedder::Host(h, _)) = &host {
            let (h, r) = (h.clone(), room.clone());
            cases.push(Case::new(
                format!("host_direct/{z}"),
                format!("geometry embedding, Z = {z} (host, direct sums)"),
                move || {
                    let _ = h.forward(&[r.as_slice()]).map(|t| t.embeddings);
                },
            ));
        }
        if let Some(host) = &host {
            let (m, h, r, d) = (model.clone(), host.clone(), room.clone(), device.clone());
            cases.push(
                Case::new(
                    format!("host/{z}"),
                    format!("geometry embedding, Z = {z} (host, split sums)"),
                    move || {
                        let _ = h.embed(&m, &[r.as_slice()], &d).map(|t| t.into_data());
                    },
                )
                .with_work(Work::geometry(z)),
            );
        }
        let (m, p, r, d) = (
            model.clone(),
            prepared.clone(),
            room.clone(),
            device.clone(),
        );
        cases.push(
            Case::new(
                format!("node_space/{z}"),
                format!("geometry embedding, Z = {z} (burn)"),
                move || {
                    let _ = m
                        .embed_rooms_with(&p, &[r.as_slice()], &d)
                        .map(|t| t.into_data());
                },
            )
            .with_work(Work::geometry(z)),
        );
        let (m, r, d) = (model.clone(), room.clone(), device.clone());
        cases.push(Case::new(
            format!("node_space_unprepared/{z}"),
            format!("geometry embedding, Z = {z}, weight products each call"),
            move || {
                let _ = m.embed_rooms(&[r.as_slice()], &d).map(|t| t.into_data());
            },
        ));
        if z <= 20 {
            let (m, d) = (model.clone(), device.clone());
            cases.push(Case::new(
                format!("edge_space/{z}"),
                format!("geometry embedding, Z = {z}, the release's edge-space form"),
                move || {
                    let _ = m
                        .forward_edges(tensor_from(room.clone(), [z, 12], &d))
                        .into_data();
                },
            ));
        }
    }
    let rooms: Vec<Vec<f32>> = (0..100)
        .map(|i| rng.values((5 + i % 16) * 12, 500.0))
        .collect();
    let d = device.clone();
    cases.push(Case::new(
        "node_space_100_rooms_z5_to_20",
        "geometry embedding, 100 rooms of 5 to 20 objects in one call",
        move || {
            let refs: Vec<&[f32]> = rooms.iter().map(Vec::as_slice).collect();
            let _ = model
                .embed_rooms_with(&prepared, &refs, &d)
                .map(|t| t.into_data());
        },
    ));
    cases
}

/// A 480 x 640 grey frame of 16-pixel checks with a ramp: corners everywhere.
pub fn superpoint_frame(h: usize, w: usize) -> Vec<u8> {
    (0..h * w)
        .map(|i| {
            let (r, c) = (i / w, i % w);
            (((r / 16 + c / 16) % 2) as u8 * 160).wrapping_add(((r * 7 + c * 13) % 50) as u8)
        })
        .collect()
}

/// SuperPoint's whole front end on one 480 x 640 frame on `engine`, descriptors read sparsely
/// (ours) or from the dense upsampled map (the release's way).
pub fn superpoint_case(
    device: &Device,
    path: DescriptorPath,
    engine: Engine,
) -> Result<Case<'static>> {
    let model = Network::new(SuperPointConfig::new().init(device)?, engine);
    let (h, w) = (480usize, 640usize);
    let grey = superpoint_frame(h, w);
    let (name, how) = match path {
        DescriptorPath::Sparse => ("sparse", "sparse descriptors"),
        DescriptorPath::Dense => ("dense", "dense descriptor map"),
    };
    let e = engine.name();
    let d = device.clone();
    let o = ExtractOptions::new();
    Ok(Case::new(
        format!("{e}_{name}"),
        format!("SuperPoint, one 480 x 640 frame, {how}, {e} engine"),
        move || {
            let _ = model.extract(&grey, h, w, &o, path, &d);
        },
    )
    .with_work(Work::superpoint(h, w)))
}
