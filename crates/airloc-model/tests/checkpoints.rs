//! Checkpoint import and export: the release's files, our formats, and bad input.

mod common;

use airloc_model::Checkpoint;
use std::collections::BTreeMap;
use std::fs;

use airloc_model::geometry::RoomBatch;
use airloc_model::loss::{Margins, room_matching_loss};
use airloc_model::nn::{tensor_from, to_vec};
use airloc_model::state::StateDict;
use airloc_model::{Device, Gcn, Geometry, GeometryConfig, ModelError, NetVlad};
use common::*;

/// The zip pin guard: zip 9.9 refuses this very file ("Invalid Central Directory header").
#[test]
fn geometry_dataparallel_pth_opens() {
    let s = StateDict::load(fixture("geometry_dataparallel.pth"))
        .expect("the DataParallel checkpoint must open");
    assert_eq!(s.tensors["gnn.attn.tran.weight"].shape, vec![1024, 4096]);
    // Every key of the manifest, with DataParallel's prefix dropped.
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture("manifest.json")).unwrap()).unwrap();
    let mut expected: Vec<String> = manifest["files"]["geometry_dataparallel.pth"]["keys"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| {
            k.as_str()
                .unwrap()
                .trim_start_matches("module.")
                .to_string()
        })
        .collect();
    expected.sort();
    assert_eq!(s.tensors.keys().cloned().collect::<Vec<_>>(), expected);
}

#[test]
fn a_pth_of_other_widths_loads_with_its_widths_read_off_the_keys() {
    let d = Device::flex();
    let m = Geometry::load(fixture("geometry_small.pth"), &d).unwrap();
    let c = m.config();
    // manifest.json: points_encoder_dims [12, 16, 32], hidden 24, nheads 3, nout 40.
    assert_eq!(c.points_encoder_dims, vec![12, 16, 32]);
    assert_eq!((c.hidden_dim, c.nheads, c.nout), (24, 3, 40));
    let g = Gcn::load(fixture("gcn_small.pth"), &d).unwrap();
    let gc = g.config();
    assert_eq!(gc.points_encoder_dims, vec![2, 4, 8, 16]);
    assert_eq!(
        (gc.descriptor_dim, gc.hidden_dim, gc.nheads, gc.nout),
        (256, 48, 2, 96)
    );
    assert_eq!(g.output_dim(), 96);
}

#[test]
fn a_checkpoint_of_other_widths_is_refused_with_key_and_shapes() {
    let state = StateDict::load(fixture("geometry_small.pth")).unwrap();
    let err = GeometryConfig::new()
        .init_from_state(&state, &Device::flex())
        .unwrap_err();
    match &err {
        ModelError::Shape {
            key,
            expected,
            found,
            ..
        } => {
            assert_eq!(key, "points_encoder.point_encoder0.weight");
            assert_eq!(expected, &vec![32, 12]);
            assert_eq!(found, &vec![16, 12]);
        }
        other => panic!("expected a shape error, got {other}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains("geometry_small.pth") && msg.contains("[16, 12]") && msg.contains("[32, 12]"),
        "{msg}"
    );
}

/// A checkpoint of one module given for another is named for what it is: the release's files
/// by their keys, ours by their tag; the error names the file.
#[test]
fn a_checkpoint_of_another_module_is_named_for_what_it_is() {
    let d = Device::flex();
    let say = |e: ModelError| e.to_string();
    let netvlad = fixture("netvlad.pth");
    let e = say(Geometry::load(&netvlad, &d).unwrap_err());
    assert!(
        e.contains("netvlad.pth")
            && e.contains(
                "this is a NetVLAD checkpoint (by its keys), expected a geometry-module one"
            ),
        "{e}"
    );
    let e = say(NetVlad::load(fixture("gcn_small.pth"), &d).unwrap_err());
    assert!(e.contains("this is a GCN checkpoint"), "{e}");
    let e = say(
        airloc_model::superpoint::SuperPoint::load(fixture("geometry_small.pth"), &d).unwrap_err(),
    );
    assert!(e.contains("this is a geometry-module checkpoint"), "{e}");
    let e = say(Gcn::load(fixture("superpoint_dataparallel.pth"), &d).unwrap_err());
    assert!(e.contains("this is a SuperPoint checkpoint"), "{e}");
    // Ours carry their kind.
    let dir = tempfile::tempdir().unwrap();
    let ours = dir.path().join("netvlad.bpk");
    NetVlad::load(&netvlad, &d).unwrap().save(&ours).unwrap();
    let e = say(Geometry::load(&ours, &d).unwrap_err());
    assert!(
        e.contains("this is a NetVLAD checkpoint (by its tag)"),
        "{e}"
    );
    let state = StateDict::load(&ours).unwrap();
    assert_eq!(
        airloc_model::checkpoint::recognised(&state),
        Some("netvlad")
    );
}

#[test]
fn bad_files_give_errors_that_name_them() {
    let dir = tempfile::tempdir().unwrap();
    let d = Device::flex();
    let missing = dir.path().join("nope.pth");
    let err = NetVlad::load(&missing, &d).unwrap_err();
    assert!(
        matches!(err, ModelError::Io { .. }) && err.to_string().contains("nope.pth"),
        "{err}"
    );

    let text = dir.path().join("notes.pth");
    fs::write(&text, "these are not weights").unwrap();
    let err = NetVlad::load(&text, &d).unwrap_err();
    assert!(
        matches!(err, ModelError::Format { .. }) && err.to_string().contains("notes.pth"),
        "{err}"
    );

    let bytes = fs::read(fixture("geometry_dataparallel.pth")).unwrap();
    for cut in [10, 1000, bytes.len() / 2, bytes.len() - 30] {
        let truncated = dir.path().join(format!("cut{cut}.pth"));
        fs::write(&truncated, &bytes[..cut]).unwrap();
        let err = Geometry::load(&truncated, &d).unwrap_err();
        assert!(err.to_string().contains(&format!("cut{cut}.pth")), "{err}");
    }

    // A truncated safetensors file (tensors are read one at a time from the file).
    let good = dir.path().join("good.safetensors");
    StateDict::load(fixture("netvlad.pth"))
        .unwrap()
        .save_safetensors(&good)
        .unwrap();
    let st = fs::read(&good).unwrap();
    assert_eq!(
        StateDict::load(&good).unwrap().tensors.len(),
        StateDict::load(fixture("netvlad.pth"))
            .unwrap()
            .tensors
            .len()
    );
    for cut in [12, 200, st.len() / 2, st.len() - 4] {
        let truncated = dir.path().join(format!("cut{cut}.safetensors"));
        fs::write(&truncated, &st[..cut]).unwrap();
        let err = StateDict::load(&truncated).unwrap_err();
        assert!(
            err.to_string().contains(&format!("cut{cut}.safetensors")),
            "{err}"
        );
    }

    // A checkpoint of another module: a_checkpoint_of_another_module_is_named_for_what_it_is.
    // One key removed from an otherwise good file.
    let mut s = StateDict::load(fixture("netvlad.pth")).unwrap();
    s.tensors.remove("netvlad.centroids");
    let partial = dir.path().join("partial.safetensors");
    s.save_safetensors(&partial).unwrap();
    match NetVlad::load(&partial, &d).unwrap_err() {
        ModelError::MissingKey { key, path } => {
            assert_eq!(key, "netvlad.centroids");
            assert_eq!(path, partial);
        }
        other => panic!("expected a missing key, got {other}"),
    }
}

/// Export keeps the release's keys and values exactly (duplicates included), in both formats.
#[test]
fn exports_round_trip_with_the_release_keys() {
    let dir = tempfile::tempdir().unwrap();
    let d = Device::flex();
    let original = StateDict::load(fixture("geometry_dataparallel.pth")).unwrap();
    let model = Geometry::load(fixture("geometry_dataparallel.pth"), &d).unwrap();
    for name in ["geometry.safetensors", "geometry.bpk"] {
        let path = dir.path().join(name);
        model.save(&path).unwrap();
        let back = StateDict::load(&path).unwrap();
        assert_eq!(
            back.tensors.keys().collect::<Vec<_>>(),
            original.tensors.keys().collect::<Vec<_>>(),
            "{name}"
        );
        for (k, e) in &original.tensors {
            assert_eq!(&back.tensors[k], e, "{name}: `{k}` differs");
        }
        // Our file carries its configuration, and loads with it.
        let reloaded = Geometry::load(&path, &d).unwrap();
        assert_eq!(reloaded.config().hidden_dim, 512);
    }

    let original = StateDict::load(fixture("netvlad_dataparallel.pth")).unwrap();
    let nv = NetVlad::load(fixture("netvlad_dataparallel.pth"), &d).unwrap();
    let path = dir.path().join("netvlad.safetensors");
    nv.save(&path).unwrap();
    let back = StateDict::load(&path).unwrap();
    assert_eq!(back.tensors, original.tensors);

    let original = StateDict::load(fixture("gcn_small.pth")).unwrap();
    let gcn = Gcn::load(fixture("gcn_small.pth"), &d).unwrap();
    let path = dir.path().join("gcn.bpk");
    gcn.save(&path).unwrap();
    let back = StateDict::load(&path).unwrap();
    assert_eq!(
        back.tensors.keys().collect::<Vec<_>>(),
        original.tensors.keys().collect::<Vec<_>>()
    );
    for (k, e) in &original.tensors {
        if !k.ends_with("num_batches_tracked") {
            assert_eq!(&back.tensors[k], e, "gcn `{k}` differs");
        }
    }
    let stored = Gcn::load(&path, &d).unwrap().config();
    assert_eq!((stored.hidden_dim, stored.nheads, stored.nout), (48, 2, 96));
}

/// The literal edge-space form and the node-space rewrite agree on rooms of every size.
#[test]
fn node_space_rewrite_equals_edge_space_form() {
    let d = Device::flex();
    let model = GeometryConfig::new().init(&d);
    let mut seed = 12345u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 33) as f32 / (1u64 << 31) as f32) * 400.0
    };
    let rooms: Vec<Vec<f32>> = (2..=14)
        .map(|z| (0..z * 12).map(|_| next()).collect())
        .collect();
    let refs: Vec<&[f32]> = rooms.iter().map(|r| r.as_slice()).collect();
    let batched = to_vec(model.embed_rooms(&refs, &d).unwrap());
    for (r, room) in rooms.iter().enumerate() {
        let plain =
            to_vec(model.forward_edges(tensor_from(room.clone(), [room.len() / 12, 12], &d)));
        let err = max_abs_diff(&plain, &batched[r * 1024..(r + 1) * 1024]);
        assert!(err <= 1e-5, "Z = {}: {err}", room.len() / 12);
    }
    assert!(
        model.embed_rooms(&[&rooms[0][..12]], &d).is_err(),
        "one object has no edge"
    );
}

/// The room-matching loss of the small geometry model on the training batch (step 0).
#[test]
fn room_matching_loss_matches_the_release() {
    let d = Device::flex();
    let model = Geometry::load(fixture("geometry_small.pth"), &d).unwrap();
    let g = cases("geometry_cases.safetensors");
    let t = cases("training_cases.safetensors");
    let db: Vec<&[f32]> = (0..4)
        .map(|r| entry(&g, &format!("room_{r}_features")).data.as_slice())
        .collect();
    let q: Vec<&[f32]> = (0..6)
        .map(|r| entry(&t, &format!("query_{r}_features")).data.as_slice())
        .collect();
    let reference = model.forward(&RoomBatch::new(&db, &d).unwrap());
    let anchor = model.forward(&RoomBatch::new(&q, &d).unwrap());
    let conns = entry(&t, "conns");
    let conns = tensor_from(conns.data.clone(), [4, 6], &d);
    let loss = to_vec(room_matching_loss(
        reference,
        anchor,
        conns,
        Margins::default(),
    ))[0];
    let expected = entry(&t, "losses").data[0];
    assert!(
        (loss - expected).abs() <= 1e-5,
        "loss {loss} vs the release's {expected}"
    );
}

/// Weights that are NaN or infinite, and tensors of the right keys but absurd shapes: a clear
/// error naming the file and the tensor, never a panic or a model that answers NaN.
#[test]
fn non_finite_weights_and_absurd_shapes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = Device::flex();
    let good = StateDict::load(fixture("netvlad.pth")).unwrap();
    for (ext, value) in [("safetensors", f32::NAN), ("bpk", f32::INFINITY)] {
        let mut s = good.clone();
        s.tensors.get_mut("netvlad.centroids").unwrap().data[5] = value;
        let path = dir.path().join(format!("bad.{ext}"));
        match ext {
            "bpk" => s.save_burnpack(&path).unwrap(),
            _ => s.save_safetensors(&path).unwrap(),
        }
        let err = NetVlad::load(&path, &d).unwrap_err().to_string();
        assert!(
            err.contains(&format!("bad.{ext}"))
                && err.contains("`netvlad.centroids`")
                && err.contains("index 5")
                && err.contains("not finite"),
            "{err}"
        );
    }
    // The right keys with absurd shapes: no clusters, no width, and a row too many.
    let centroids = good.tensors["netvlad.centroids"].clone();
    // Each names the file and the tensor found wrong: the centroids themselves, or (a row too
    // many) the conv weight that no longer agrees with them, with both shapes.
    for (shape, says) in [
        (vec![0, 256], vec!["`netvlad.centroids`", "[0, 256]"]),
        (vec![32, 0], vec!["`netvlad.centroids`", "[32, 0]"]),
        (
            vec![33, 256],
            vec![
                "`netvlad.conv.weight`",
                "[32, 256, 1, 1]",
                "[33, 256, 1, 1]",
            ],
        ),
        (
            vec![32, 256, 1],
            vec!["`netvlad.centroids`", "[32, 256, 1]"],
        ),
    ] {
        let mut s = good.clone();
        let n: usize = shape.iter().product();
        s.tensors.insert(
            "netvlad.centroids".into(),
            airloc_model::state::Entry {
                shape: shape.clone(),
                data: centroids.data.iter().copied().cycle().take(n).collect(),
            },
        );
        let path = dir.path().join("shape.safetensors");
        s.save_safetensors(&path).unwrap();
        let err = NetVlad::load(&path, &d).expect_err(&format!("{shape:?} must be refused"));
        let err = err.to_string();
        for s in std::iter::once(&"shape.safetensors").chain(&says) {
            assert!(err.contains(s), "{shape:?}: `{s}` in: {err}");
        }
    }
    let mut s = StateDict::load(fixture("geometry_small.pth")).unwrap();
    s.tensors.get_mut("gnn.attn.tran.weight").unwrap().shape = vec![1, 40 * 24 * 3];
    let path = dir.path().join("geometry.safetensors");
    s.save_safetensors(&path).unwrap();
    let err = Geometry::load(&path, &d).unwrap_err().to_string();
    assert!(
        err.contains("geometry.safetensors") && err.contains("gnn.attn.tran.weight"),
        "the file and the tensor: {err}"
    );
}

/// Bit flips in our checkpoint formats: each load gives an error or a model, never a panic, and
/// a model that loads has finite weights (a deterministic sweep over both formats).
#[test]
fn flipped_bits_in_a_checkpoint_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let d = Device::flex();
    let model = Geometry::load(fixture("geometry_small.pth"), &d).unwrap();
    for (ext, seed) in [
        ("safetensors", 0x9e37_79b9_7f4a_7c15u64),
        ("bpk", 0x6a09_e667_f3bc_c908),
    ] {
        let path = dir.path().join(format!("g.{ext}"));
        model.save(&path).unwrap();
        let good = fs::read(&path).unwrap();
        for (at, bytes) in airloc_testkit::bit_flips(&good, 150, seed) {
            fs::write(&path, &bytes).unwrap();
            if let Ok(g) = Geometry::load(&path, &d) {
                let w = g.to_state();
                assert!(
                    w.tensors
                        .values()
                        .all(|e| e.data.iter().all(|v| v.is_finite())),
                    "{ext}, byte {at}: non-finite weights loaded"
                );
            }
        }
    }
}

/// `save_pth` writes the zip archive `torch.save` writes: read back by the project's own `.pth`
/// reader, every key and value is the release's, with or without DataParallel's `module.`.
#[test]
fn pth_exports_read_back_with_the_release_keys() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["netvlad.pth", "geometry_dataparallel.pth", "gcn_small.pth"] {
        let original = StateDict::load(fixture(name)).unwrap();
        for prefix in ["", "module."] {
            let path = dir.path().join(format!("{prefix}{name}"));
            original.save_pth(&path, prefix).unwrap();
            let bytes = fs::read(&path).unwrap();
            assert_eq!(&bytes[..2], b"PK", "{name}: a zip archive");
            // Our reader strips `module.` as it does for the release's DataParallel files.
            let back = StateDict::load(&path).unwrap();
            assert_eq!(back.tensors, original.tensors, "{name} with `{prefix}`");
        }
    }
    // The prefix is in the file: the archive's pickle names `module.` keys.
    let path = dir.path().join("module.netvlad.pth");
    let mut archive = zip_entries(&path);
    archive.sort();
    assert_eq!(
        archive,
        [
            "archive/byteorder",
            "archive/data.pkl",
            "archive/data/0",
            "archive/data/1",
            "archive/data/2",
            "archive/version"
        ]
    );
    let bytes = fs::read(&path).unwrap();
    let key = b"module.netvlad.centroids";
    assert!(bytes.windows(key.len()).any(|w| w == key));
}

/// The names of a zip archive's entries, from its central directory.
fn zip_entries(path: &std::path::Path) -> Vec<String> {
    let bytes = fs::read(path).unwrap();
    let mut names = Vec::new();
    let mut i = 0;
    while i + 46 <= bytes.len() {
        if bytes[i..i + 4] == [0x50, 0x4b, 0x01, 0x02] {
            let n = u16::from_le_bytes([bytes[i + 28], bytes[i + 29]]) as usize;
            names.push(String::from_utf8_lossy(&bytes[i + 46..i + 46 + n]).into_owned());
        }
        i += 1;
    }
    names
}

/// Bit flips in the release's `.pth` (zip and pickle, read by burn-store's reader): an error or
/// a checkpoint, never a panic (a deterministic sweep).
#[test]
fn flipped_bits_in_a_pth_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let d = Device::flex();
    let good = fs::read(fixture("netvlad.pth")).unwrap();
    let path = dir.path().join("flipped.pth");
    for (at, bytes) in airloc_testkit::bit_flips(&good, 300, 0xd1b5_4a32_d192_ed03) {
        fs::write(&path, &bytes).unwrap();
        if let Ok(m) = NetVlad::load(&path, &d) {
            let w = m.to_state();
            assert!(
                w.tensors
                    .values()
                    .all(|e| e.data.iter().all(|v| v.is_finite())),
                "byte {at}: non-finite weights loaded"
            );
        }
    }
}

/// A GCN trained within a keypoint limit keeps it through its checkpoint and encodes a large
/// object from exactly the strided subset training saw; the release's files have no limit.
#[test]
fn a_gcns_keypoint_limit_survives_its_checkpoint_and_picks_the_training_subset() {
    use airloc_model::GcnConfig;
    use airloc_model::gcn::kept_keypoints;
    let d = Device::flex();
    let full = Gcn::load(fixture("gcn_small.pth"), &d).unwrap();
    assert_eq!(full.config().max_points, None);
    let state = StateDict::load(fixture("gcn_small.pth")).unwrap();
    let limited = GcnConfig {
        max_points: Some(8),
        ..full.config()
    }
    .init_from_state(&state, &d)
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("limited.bpk");
    limited.save(&path).unwrap();
    let limited = Gcn::load(&path, &d).unwrap();
    assert_eq!(limited.config().max_points, Some(8));

    // A 30-keypoint object (8 kept: every 4th) and a 5-keypoint one (all kept).
    let mut seed = 99u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 33) as f32 / (1u64 << 31) as f32
    };
    let object = |n: usize, next: &mut dyn FnMut() -> f32| -> (Vec<f32>, Vec<f32>) {
        let p = (0..2 * n).map(|_| 480.0 * next()).collect();
        let x = (0..256 * n).map(|_| next() - 0.5).collect();
        (p, x)
    };
    let (big, small) = (object(30, &mut next), object(5, &mut next));
    let keep = kept_keypoints(30, Some(8));
    assert_eq!(keep, vec![0, 4, 8, 12, 16, 20, 24, 28]);
    let subset = (
        keep.iter()
            .flat_map(|&i| big.0[2 * i..2 * i + 2].to_vec())
            .collect::<Vec<f32>>(),
        keep.iter()
            .flat_map(|&i| big.1[256 * i..256 * (i + 1)].to_vec())
            .collect::<Vec<f32>>(),
    );
    let enc = |g: &Gcn, objs: &[(&Vec<f32>, &Vec<f32>)]| {
        let o: Vec<(&[f32], &[f32])> = objs
            .iter()
            .map(|(p, x)| (p.as_slice(), x.as_slice()))
            .collect();
        to_vec(g.encode(&o, &d).unwrap())
    };
    let got = enc(&limited, &[(&big.0, &big.1), (&small.0, &small.1)]);
    let want = enc(&full, &[(&subset.0, &subset.1), (&small.0, &small.1)]);
    let everything = enc(&full, &[(&big.0, &big.1)]);
    // NaN-safe, and infinite on a length mismatch (a zip would hide one).
    let diff = airloc_model::parity::max_abs_diff;
    assert!(diff(&got, &want) < 1e-5, "{}", diff(&got, &want));
    assert!(
        diff(&got[..96], &everything) > 1e-3,
        "the limit changed nothing"
    );
}

/// A safetensors file whose header length starts with the byte 0x80 (a legacy pickle's first
/// byte) or the bytes `PK` (a zip's) is still read as safetensors: every header length from 0
/// to 2 KiB, and those around 0x4B50 (19,280: the little-endian length whose bytes are `PK`).
#[test]
fn safetensors_whose_header_length_looks_like_torch_still_open() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.safetensors");
    let mut seen = std::collections::BTreeSet::new();
    for pad in (0..2048).chain(19_000..19_400) {
        let mut s = StateDict::new(&path);
        s.insert("w", tensor_from(vec![1.0, 2.0], [1, 2], &Device::flex()));
        s.metadata.insert("pad".into(), "x".repeat(pad));
        s.save_safetensors(&path).unwrap();
        let head = fs::read(&path).unwrap();
        let kind = match (head[0], head[1]) {
            (0x80, _) => "0x80",
            (b'P', b'K') => "PK",
            _ => continue,
        };
        let back = StateDict::load(&path).unwrap_or_else(|e| panic!("{kind}: {e}"));
        assert_eq!(back.tensors["w"].data, vec![1.0, 2.0]);
        seen.insert(kind);
    }
    assert!(seen.contains("0x80") && seen.contains("PK"), "{seen:?}");
}

/// A pickle value, as far as a torch state dict needs: read by the small machine below, which
/// shares nothing with the project's readers (burn-store's for `.pth`, airloc-data's pickles).
#[derive(Debug, Clone, PartialEq)]
enum Pk {
    Mark,
    None,
    Bool(bool),
    Int(i64),
    Str(String),
    Global(String),
    Tuple(Vec<Pk>),
    Dict(Vec<(Pk, Pk)>),
    Pers(Box<Pk>),
    Call(Box<Pk>, Box<Pk>),
}

/// The protocol-2 opcodes `torch.save` writes for a state dict.
fn unpickle(b: &[u8]) -> Pk {
    let (mut stack, mut memo, mut i) = (Vec::<Pk>::new(), BTreeMap::<u32, Pk>::new(), 0usize);
    let take = |i: &mut usize, n: usize| {
        let s = &b[*i..*i + n];
        *i += n;
        s
    };
    let u32_at = |s: &[u8]| u32::from_le_bytes([s[0], s[1], s[2], s[3]]);
    let pop_mark = |stack: &mut Vec<Pk>| {
        let at = stack.iter().rposition(|v| *v == Pk::Mark).expect("a mark");
        let items = stack.split_off(at + 1);
        stack.pop();
        items
    };
    loop {
        let op = b[i];
        i += 1;
        match op {
            0x80 => i += 1,
            b'}' => stack.push(Pk::Dict(Vec::new())),
            b')' => stack.push(Pk::Tuple(Vec::new())),
            b'(' => stack.push(Pk::Mark),
            b'N' => stack.push(Pk::None),
            0x88 => stack.push(Pk::Bool(true)),
            0x89 => stack.push(Pk::Bool(false)),
            b'K' => stack.push(Pk::Int(take(&mut i, 1)[0] as i64)),
            b'M' => {
                let s = take(&mut i, 2);
                stack.push(Pk::Int(u16::from_le_bytes([s[0], s[1]]) as i64))
            }
            b'J' => stack.push(Pk::Int(u32_at(take(&mut i, 4)) as i32 as i64)),
            b'X' => {
                let n = u32_at(take(&mut i, 4)) as usize;
                stack.push(Pk::Str(
                    String::from_utf8(take(&mut i, n).to_vec()).unwrap(),
                ))
            }
            b'c' => {
                let mut parts = Vec::new();
                for _ in 0..2 {
                    let end = i + b[i..].iter().position(|&c| c == b'\n').unwrap();
                    parts.push(String::from_utf8(b[i..end].to_vec()).unwrap());
                    i = end + 1;
                }
                stack.push(Pk::Global(parts.join(".")))
            }
            b'q' => {
                let k = take(&mut i, 1)[0] as u32;
                memo.insert(k, stack.last().unwrap().clone());
            }
            b'r' => {
                let k = u32_at(take(&mut i, 4));
                memo.insert(k, stack.last().unwrap().clone());
            }
            b'h' => stack.push(memo[&(take(&mut i, 1)[0] as u32)].clone()),
            b'j' => stack.push(memo[&u32_at(take(&mut i, 4))].clone()),
            b't' => {
                let items = pop_mark(&mut stack);
                stack.push(Pk::Tuple(items))
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let items = stack.split_off(stack.len() - n);
                stack.push(Pk::Tuple(items))
            }
            b'Q' => {
                let id = stack.pop().unwrap();
                stack.push(Pk::Pers(Box::new(id)))
            }
            b'R' => {
                let args = stack.pop().unwrap();
                let f = stack.pop().unwrap();
                // An empty OrderedDict is a dict for what follows.
                stack.push(match (&f, &args) {
                    (Pk::Global(g), Pk::Tuple(a))
                        if g == "collections.OrderedDict" && a.is_empty() =>
                    {
                        Pk::Dict(Vec::new())
                    }
                    _ => Pk::Call(Box::new(f), Box::new(args)),
                })
            }
            b'u' => {
                let items = pop_mark(&mut stack);
                let Some(Pk::Dict(d)) = stack.last_mut() else {
                    panic!("SETITEMS on a non-dict")
                };
                for kv in items.chunks_exact(2) {
                    d.push((kv[0].clone(), kv[1].clone()));
                }
            }
            b'.' => return stack.pop().unwrap(),
            other => panic!(
                "opcode {other:#04x} at byte {} is not one torch writes here",
                i - 1
            ),
        }
    }
}

/// Per key: (storage dtype, elements, offset, size, stride, requires_grad) and the storage's
/// record name, from a state dict's `data.pkl`.
type Layout = BTreeMap<String, ((String, i64, i64, Vec<i64>, Vec<i64>, bool), String)>;

fn torch_layout(pkl: &[u8]) -> Layout {
    let ints = |v: &Pk| match v {
        Pk::Tuple(t) => t
            .iter()
            .map(|x| match x {
                Pk::Int(n) => *n,
                o => panic!("{o:?}"),
            })
            .collect::<Vec<_>>(),
        o => panic!("{o:?}"),
    };
    let Pk::Dict(items) = unpickle(pkl) else {
        panic!("data.pkl is not a dict")
    };
    items
        .into_iter()
        .map(|(k, v)| {
            let Pk::Str(key) = k else { panic!("{k:?}") };
            let Pk::Call(f, args) = v else {
                panic!("{key}: not a rebuilt tensor")
            };
            assert_eq!(
                *f,
                Pk::Global("torch._utils._rebuild_tensor_v2".into()),
                "{key}"
            );
            let Pk::Tuple(a) = *args else { panic!("{key}") };
            let Pk::Pers(id) = &a[0] else {
                panic!("{key}: no storage")
            };
            let Pk::Tuple(id) = &**id else {
                panic!("{key}")
            };
            let (Pk::Str(tag), Pk::Global(dtype), Pk::Str(record), Pk::Str(loc), Pk::Int(numel)) =
                (&id[0], &id[1], &id[2], &id[3], &id[4])
            else {
                panic!("{key}: storage id {id:?}")
            };
            assert_eq!((tag.as_str(), loc.as_str()), ("storage", "cpu"), "{key}");
            let Pk::Int(offset) = a[1] else {
                panic!("{key}")
            };
            let Pk::Bool(grad) = a[4] else {
                panic!("{key}")
            };
            (
                key,
                (
                    (
                        dtype.clone(),
                        *numel,
                        offset,
                        ints(&a[2]),
                        ints(&a[3]),
                        grad,
                    ),
                    record.clone(),
                ),
            )
        })
        .collect()
}

/// `save_pth` lays its archive out as `torch.save` did the release-format fixtures (written by
/// torch): read with the `zip` crate and the pickle machine above, not the project's readers.
/// The same `byteorder` and `version` records, every record stored uncompressed and its data
/// 64-byte aligned, and per key the same storage type, element count, offset, size, stride and
/// flag in `data.pkl`, and storage bytes identical to torch's.
#[test]
fn pth_exports_are_laid_out_as_torch_lays_them_out() {
    use std::io::Read;
    let dir = tempfile::tempdir().unwrap();
    for name in ["netvlad.pth", "geometry_dataparallel.pth", "gcn_small.pth"] {
        let ours = dir.path().join(name);
        StateDict::load(fixture(name))
            .unwrap()
            .save_pth(
                &ours,
                if name.contains("dataparallel") {
                    "module."
                } else {
                    ""
                },
            )
            .unwrap();
        let open = |p: &std::path::Path| zip::ZipArchive::new(fs::File::open(p).unwrap()).unwrap();
        let (mut a, mut t) = (open(&ours), open(&fixture(name)));
        let folder = |z: &zip::ZipArchive<fs::File>| {
            let first = z.file_names().next().unwrap().unwrap().to_string();
            first.split('/').next().unwrap().to_string()
        };
        let (fa, ft) = (folder(&a), folder(&t));
        let read = |z: &mut zip::ZipArchive<fs::File>, entry: &str, aligned: bool| {
            let mut f = z
                .by_name(entry)
                .unwrap_or_else(|e| panic!("{name}: {entry}: {e}"));
            assert_eq!(
                f.compression(),
                zip::CompressionMethod::Stored,
                "{name}: {entry}"
            );
            if aligned {
                assert_eq!(
                    f.data_start().unwrap() % 64,
                    0,
                    "{name}: {entry} not 64-aligned"
                );
            }
            let mut v = Vec::new();
            f.read_to_end(&mut v).unwrap();
            v
        };
        for rec in ["byteorder", "version"] {
            assert_eq!(
                read(&mut a, &format!("{fa}/{rec}"), false),
                read(&mut t, &format!("{ft}/{rec}"), false),
                "{name}: {rec}"
            );
        }
        let la = torch_layout(&read(&mut a, &format!("{fa}/data.pkl"), false));
        let lt = torch_layout(&read(&mut t, &format!("{ft}/data.pkl"), false));
        assert!(!lt.is_empty(), "{name}: torch's file holds tensors");
        assert_eq!(
            la.keys().collect::<Vec<_>>(),
            lt.keys().collect::<Vec<_>>(),
            "{name}: keys"
        );
        for (key, (layout, record)) in &la {
            let (want, torch_record) = &lt[key];
            assert_eq!(layout, want, "{name}: {key}");
            let bytes = read(&mut a, &format!("{fa}/data/{record}"), true);
            assert_eq!(
                bytes,
                read(&mut t, &format!("{ft}/data/{torch_record}"), true),
                "{name}: {key}'s storage"
            );
            assert_eq!(
                bytes.len() as i64,
                layout.1 * 4 * (1 + (layout.0 == "torch.LongStorage") as i64),
                "{name}: {key}"
            );
        }
    }
}

/// A GCN reading positions in the object's frame keeps the frame through its checkpoint; the
/// frame is the same wherever the view puts the object and at whatever scale, padded keypoints
/// aside; the image's frame (the release's, and the default of its files) is the pixels as they
/// are, and a GCN that reads no positions is moved by descriptors alone.
#[test]
fn a_gcns_position_frame_survives_its_checkpoint_and_ignores_where_the_object_lies() {
    use airloc_model::gcn::in_frame;
    use airloc_model::nn::tensor_from;
    use airloc_model::{GcnConfig, Positions};
    let d = Device::flex();
    let image = Gcn::load(fixture("gcn_small.pth"), &d).unwrap();
    assert_eq!(image.config().positions, Positions::Image);
    let dir = tempfile::tempdir().unwrap();
    for positions in [Positions::Object, Positions::None] {
        let g = GcnConfig {
            positions,
            ..image.config()
        }
        .init(&d)
        .unwrap();
        let path = dir.path().join(format!("{positions:?}.bpk"));
        g.save(&path).unwrap();
        assert_eq!(Gcn::load(&path, &d).unwrap().config().positions, positions);
    }
    // A checkpoint written before the field existed reads the frame it was trained in, the image's.
    let path = dir.path().join("Object.bpk");
    let mut old = StateDict::load(&path).unwrap();
    let key = airloc_model::checkpoint::CONFIG_KEY;
    let mut config: serde_json::Value = serde_json::from_str(&old.metadata[key]).unwrap();
    assert!(
        config
            .as_object_mut()
            .unwrap()
            .remove("positions")
            .is_some()
    );
    old.metadata.insert(key.into(), config.to_string());
    let older = dir.path().join("older.bpk");
    old.save_burnpack(&older).unwrap();
    assert_eq!(
        Gcn::load(&older, &d).unwrap().config().positions,
        Positions::Image
    );

    let mut seed = 7u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 33) as f32 / (1u64 << 31) as f32
    };
    // Two objects of 12 and 7 keypoints, padded to 12.
    let n = 12;
    let p: Vec<f32> = (0..2 * 2 * n).map(|_| 100.0 + 60.0 * next()).collect();
    let mask: Vec<f32> = (0..2 * n).map(|i| (i < n + 7) as u8 as f32).collect();
    // The same objects further right and down, at 1.7 times the size; padding moved anyhow.
    let moved: Vec<f32> = p
        .iter()
        .enumerate()
        .map(|(i, v)| {
            1.7 * v + if i % 2 == 0 { 210.0 } else { 95.0 } + 50.0 * (i >= 2 * (n + 7)) as u8 as f32
        })
        .collect();
    let frame = |p: &[f32], positions| {
        to_vec(in_frame(
            tensor_from(p.to_vec(), [2, n, 2], &d),
            &tensor_from(mask.clone(), [2, n, 1], &d),
            positions,
        ))
    };
    let diff = airloc_model::parity::max_abs_diff;
    let (a, b) = (
        frame(&p, Positions::Object),
        frame(&moved, Positions::Object),
    );
    assert!(
        diff(&a, &b) < 1e-5,
        "the object's frame moved with the view: {}",
        diff(&a, &b)
    );
    // Centred on the real keypoints, at unit RMS distance from their centroid; padding at 0.
    for (o, k) in [(0, n), (1, 7)] {
        let pts = &a[2 * n * o..2 * n * o + 2 * k];
        let (cx, cy) = (0..k).fold((0.0, 0.0), |(x, y), i| (x + pts[2 * i], y + pts[2 * i + 1]));
        let rms = (pts.iter().map(|v| v * v).sum::<f32>() / k as f32).sqrt();
        assert!(
            cx.abs() < 1e-4 && cy.abs() < 1e-4 && (rms - 1.0).abs() < 1e-4,
            "object {o}"
        );
    }
    assert!(
        a[2 * (n + 7)..].iter().all(|&v| v == 0.0),
        "padding kept a position"
    );
    assert_eq!(frame(&p, Positions::Image), p);
    assert!(frame(&p, Positions::None).iter().all(|&v| v == 0.0));

    // Without positions, other positions change nothing at all.
    let none = GcnConfig {
        positions: Positions::None,
        ..image.config()
    }
    .init_from_state(&StateDict::load(fixture("gcn_small.pth")).unwrap(), &d)
    .unwrap();
    let dim = image.descriptor_dim();
    let x: Vec<f32> = (0..dim * n).map(|_| next() - 0.5).collect();
    let other: Vec<f32> = (0..2 * n).map(|_| 480.0 * next()).collect();
    let enc = |g: &Gcn, p: &[f32]| to_vec(g.encode(&[(p, x.as_slice())], &d).unwrap());
    assert_eq!(enc(&none, &p[..2 * n]), enc(&none, &other));
    assert!(
        diff(&enc(&image, &p[..2 * n]), &enc(&image, &other)) > 1e-4,
        "the image's frame ignored where the keypoints lie"
    );
}
