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
    pub run: Box<dyn FnMut() + 'a>,
}

impl<'a> Case<'a> {
    pub fn new(id: impl Into<String>, label: impl Into<String>, run: impl FnMut() + 'a) -> Self {
        Case {
            id: id.into(),
            label: label.into(),
            run: Box::new(run),
        }
    }
}

/// NetVLAD at the release's widths (32 clusters, random centroids): one object of 60
/// keypoints, and a room of 10 objects of 15 to 150 keypoints.
pub fn netvlad_cases(device: &Device) -> Result<Vec<Case<'static>>> {
    let mut rng = Lcg(7);
    let model = NetVladConfig::new().init_from_centroids(&rng.values(32 * 256, 1.0), device)?;
    let one = rng.values(60 * 256, 1.0);
    let room: Vec<Vec<f32>> = (0..10)
        .map(|i| rng.values((15 + 15 * i) * 256, 1.0))
        .collect();
    let (m, d) = (model.clone(), device.clone());
    let first = Case::new(
        "one_object_60kp",
        "NetVLAD, one object of 60 keypoints",
        move || {
            let _ = m.encode(&[one.as_slice()], &d).map(|t| t.into_data());
        },
    );
    let d = device.clone();
    let second = Case::new(
        "room_10_objects",
        "NetVLAD, a room of 10 objects (15 to 150 keypoints)",
        move || {
            let refs: Vec<&[f32]> = room.iter().map(Vec::as_slice).collect();
            let _ = model.encode(&refs, &d).map(|t| t.into_data());
        },
    );
    Ok(vec![first, second])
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
            cases.push(Case::new(
                format!("host/{z}"),
                format!("geometry embedding, Z = {z} (host, split sums)"),
                move || {
                    let _ = h.embed(&m, &[r.as_slice()], &d).map(|t| t.into_data());
                },
            ));
        }
        let (m, p, r, d) = (
            model.clone(),
            prepared.clone(),
            room.clone(),
            device.clone(),
        );
        cases.push(Case::new(
            format!("node_space/{z}"),
            format!("geometry embedding, Z = {z} (burn)"),
            move || {
                let _ = m
                    .embed_rooms_with(&p, &[r.as_slice()], &d)
                    .map(|t| t.into_data());
            },
        ));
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
    ))
}
