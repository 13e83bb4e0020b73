//! The pickle reader on pickles written the release's way, and on broken ones.

use airloc_data::pickle::{self, DType, Value};
use airloc_data::pickle_write::{Py, TensorOut, dumps};
use proptest::prelude::*;

fn sample() -> Py {
    Py::Dict(vec![
        (
            Py::Str("points".into()),
            TensorOut::i64(&[1, 2, 3, 4, 5, 6], &[3, 2]),
        ),
        (
            Py::Str("point_descs".into()),
            TensorOut::f32(&[0.5, -1.0, 2.0, 0.25], &[2, 2]),
        ),
        (
            Py::Str("names".into()),
            Py::List(vec![
                Py::Str("a".into()),
                Py::Int(70000),
                Py::Float(1.5),
                Py::None,
            ]),
        ),
    ])
}

fn tensor(v: &Value, key: &str) -> pickle::PickledTensor {
    match v.get(key) {
        Some(Value::Tensor(t)) => t.clone(),
        other => panic!("`{key}`: {other:?}"),
    }
}

#[test]
fn every_protocol_reads_back() {
    for protocol in 2..=5 {
        let v = pickle::read_all(&dumps(&sample(), protocol)).unwrap();
        let p = tensor(&v, "points");
        assert_eq!((p.dtype, p.shape.clone()), (DType::I64, vec![3, 2]));
        assert_eq!(p.to_i64(), vec![1, 2, 3, 4, 5, 6]);
        assert_eq!(
            tensor(&v, "point_descs").to_f32(),
            vec![0.5, -1.0, 2.0, 0.25]
        );
        match v.get("names") {
            Some(Value::List(items)) => {
                assert_eq!(items[1], Value::Int(70000));
                assert_eq!(items[2], Value::Float(1.5));
                assert_eq!(items[3], Value::None);
            }
            other => panic!("{other:?}"),
        }
    }
}

#[test]
fn storage_types_offsets_and_strides() {
    let halves: Vec<u8> = [1.0f32, -2.5, 0.125]
        .iter()
        .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
        .collect();
    let cases: Vec<(DType, Vec<u8>, Vec<f64>)> = vec![
        (
            DType::F32,
            [1.0f32, -2.5, 0.125]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![1.0, -2.5, 0.125],
        ),
        (
            DType::F64,
            [1.0f64, -2.5, 0.125]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![1.0, -2.5, 0.125],
        ),
        (DType::F16, halves, vec![1.0, -2.5, 0.125]),
        (
            DType::I64,
            [7i64, -8, 9].iter().flat_map(|v| v.to_le_bytes()).collect(),
            vec![7.0, -8.0, 9.0],
        ),
        (
            DType::I32,
            [7i32, -8, 9].iter().flat_map(|v| v.to_le_bytes()).collect(),
            vec![7.0, -8.0, 9.0],
        ),
    ];
    for (dtype, storage, values) in cases {
        let t = Py::Tensor(TensorOut {
            dtype,
            storage,
            offset: 0,
            shape: vec![3],
            stride: vec![1],
        });
        let v = pickle::read_all(&dumps(&Py::Dict(vec![(Py::Str("t".into()), t)]), 4)).unwrap();
        assert_eq!(tensor(&v, "t").to_f64(), values, "{dtype:?}");
    }
    // A transposed view with an offset: storage 0..8, offset 2, size (3, 2), stride (1, 3).
    let storage: Vec<u8> = (0..8).flat_map(|v| (v as f32).to_le_bytes()).collect();
    let t = Py::Tensor(TensorOut {
        dtype: DType::F32,
        storage,
        offset: 2,
        shape: vec![3, 2],
        stride: vec![1, 3],
    });
    let v = pickle::read_all(&dumps(&Py::Dict(vec![(Py::Str("t".into()), t)]), 2)).unwrap();
    assert_eq!(tensor(&v, "t").to_f32(), vec![2.0, 5.0, 3.0, 6.0, 4.0, 7.0]);
}

#[test]
fn a_view_beyond_its_storage_is_refused() {
    let storage: Vec<u8> = (0..4).flat_map(|v| (v as f32).to_le_bytes()).collect();
    let t = Py::Tensor(TensorOut {
        dtype: DType::F32,
        storage,
        offset: 1,
        shape: vec![2, 2],
        stride: vec![2, 1],
    });
    let err = pickle::read_all(&dumps(&t, 4)).unwrap_err();
    assert!(
        err.message.contains("reaches element 4 of a storage of 4"),
        "{err}"
    );
}

#[test]
fn every_truncation_is_an_error() {
    let bytes = dumps(&sample(), 4);
    for cut in 0..bytes.len() {
        assert!(
            pickle::read_all(&bytes[..cut]).is_err(),
            "a pickle cut at {cut} of {} was accepted",
            bytes.len()
        );
    }
    let mut long = bytes.clone();
    long.push(0);
    assert!(
        pickle::read_all(&long)
            .unwrap_err()
            .message
            .contains("after the end")
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]
    /// Byte flips never panic: each either reads or fails with an error.
    #[test]
    fn byte_flips_never_panic(flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6), protocol in 2u8..=5) {
        let mut bytes = dumps(&sample(), protocol);
        for (i, b) in flips {
            let at = i.index(bytes.len());
            bytes[at] = b;
        }
        let _ = pickle::read_all(&bytes);
    }
}

fn images(n: usize) -> Py {
    let image = |i: usize| {
        Py::Dict(vec![
            (Py::Str("index".into()), Py::Int(i as i64)),
            (
                Py::Str("descs".into()),
                TensorOut::f32(&vec![i as f32; 300], &[300]),
            ),
        ])
    };
    Py::Dict(vec![
        (Py::Str("version".into()), Py::Int(2)),
        (
            Py::Str("images".into()),
            Py::List((0..n).map(image).collect()),
        ),
    ])
}

#[test]
fn a_streamed_list_arrives_item_by_item_and_is_left_empty() {
    // 2,500 items: three batches as Python's pickler writes them (1,000 + 1,000 + 500).
    for protocol in 2..=5 {
        let bytes = dumps(&images(2500), protocol);
        let whole = pickle::read_all(&bytes).unwrap();
        let want = whole.get("images").and_then(|v| v.items()).unwrap();
        let mut got = Vec::new();
        let v = pickle::read_streaming(&bytes, "images", &mut |i, item| {
            assert_eq!(i, got.len());
            got.push(item);
            Ok(())
        })
        .unwrap();
        assert_eq!(got.as_slice(), want, "protocol {protocol}");
        assert_eq!(v.get("images").and_then(|v| v.items()), Some(&[][..]));
        assert_eq!(v.get("version"), Some(&Value::Int(2)));
        // The sink's error stops the read and is the error's message.
        let err = pickle::read_streaming(&bytes, "images", &mut |i, _| {
            if i == 1200 {
                Err("stop at 1200".into())
            } else {
                Ok(())
            }
        })
        .unwrap_err();
        assert!(err.message.contains("stop at 1200"), "{err}");
    }
}

#[test]
fn a_streamed_item_referring_back_to_a_dropped_value_is_an_error() {
    // {"images": [b, b]} where the second item is a memo reference to the first's 2,000 bytes,
    // appended in a second batch: a whole read has both, a streaming one refuses the reference.
    let mut p = vec![0x80, 3, b'}', b'X'];
    p.extend_from_slice(&6u32.to_le_bytes());
    p.extend_from_slice(b"images");
    p.extend_from_slice(&[b']', b'(', b'B']);
    p.extend_from_slice(&2000u32.to_le_bytes());
    p.extend(std::iter::repeat_n(7u8, 2000));
    p.extend_from_slice(&[b'q', 0, b'e', b'(', b'h', 0, b'e', b's', b'.']);
    let whole = pickle::read_all(&p).unwrap();
    assert_eq!(
        whole.get("images").and_then(|v| v.items()).map(|v| v.len()),
        Some(2)
    );
    let mut n = 0;
    let err = pickle::read_streaming(&p, "images", &mut |_, _| {
        n += 1;
        Ok(())
    })
    .unwrap_err();
    assert_eq!(n, 1);
    assert!(err.message.contains("refers back"), "{err}");
}
