//! Writing pickles the way the release's preprocessing does (`pickle.dump` of dicts holding torch
//! tensors), so that files this project generates read in the release's own code, and so that
//! the reader can be tested on every shape of input it claims to accept.

use crate::pickle::DType;

/// A Python value to pickle.
#[derive(Debug, Clone)]
pub enum Py {
    /// `None`.
    None,
    /// A boolean.
    Bool(bool),
    /// An integer.
    Int(i64),
    /// A float.
    Float(f64),
    /// A string.
    Str(String),
    /// A list.
    List(Vec<Py>),
    /// A dict, in this order.
    Dict(Vec<(Py, Py)>),
    /// A torch tensor.
    Tensor(TensorOut),
}

/// A torch tensor as `_rebuild_tensor_v2(storage, offset, size, stride)` over `storage`.
#[derive(Debug, Clone)]
pub struct TensorOut {
    /// Its element type.
    pub dtype: DType,
    /// Little-endian elements of the whole storage.
    pub storage: Vec<u8>,
    /// Its first element's index in the storage.
    pub offset: usize,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its strides, in elements.
    pub stride: Vec<usize>,
}

impl TensorOut {
    /// A contiguous f32 tensor.
    pub fn f32(data: &[f32], shape: &[usize]) -> Py {
        Py::Tensor(TensorOut {
            dtype: DType::F32,
            storage: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            offset: 0,
            shape: shape.to_vec(),
            stride: contiguous_stride(shape),
        })
    }

    /// A contiguous i64 tensor.
    pub fn i64(data: &[i64], shape: &[usize]) -> Py {
        Py::Tensor(TensorOut {
            dtype: DType::I64,
            storage: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            offset: 0,
            shape: shape.to_vec(),
            stride: contiguous_stride(shape),
        })
    }

    /// A contiguous f64 tensor.
    pub(crate) fn f64(data: &[f64], shape: &[usize]) -> Py {
        Py::Tensor(TensorOut {
            dtype: DType::F64,
            storage: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            offset: 0,
            shape: shape.to_vec(),
            stride: contiguous_stride(shape),
        })
    }
}

/// Row-major strides of `shape`.
pub(crate) fn contiguous_stride(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for k in (0..shape.len().saturating_sub(1)).rev() {
        s[k] = s[k + 1] * shape[k + 1];
    }
    s
}

fn storage_class(d: DType) -> &'static str {
    match d {
        DType::F32 => "FloatStorage",
        DType::F64 => "DoubleStorage",
        DType::F16 => "HalfStorage",
        DType::I64 => "LongStorage",
        DType::I32 => "IntStorage",
        DType::I16 => "ShortStorage",
        DType::U8 => "ByteStorage",
        DType::I8 => "CharStorage",
        DType::Bool => "BoolStorage",
    }
}

fn elem_size(d: DType) -> usize {
    match d {
        DType::F64 | DType::I64 => 8,
        DType::F32 | DType::I32 => 4,
        DType::F16 | DType::I16 => 2,
        _ => 1,
    }
}

struct Writer {
    out: Vec<u8>,
    protocol: u8,
    /// Next memo slot; memoising exercises the reader's BINPUT/BINGET paths.
    memo: u32,
    key: u64,
}

impl Writer {
    /// A pickle of `protocol` (2 to 5) begun: its PROTO opcode written.
    fn new(protocol: u8) -> Writer {
        let protocol = protocol.clamp(2, 5);
        Writer {
            out: vec![0x80, protocol],
            protocol,
            memo: 0,
            key: 0,
        }
    }

    fn str(&mut self, s: &str) {
        let b = s.as_bytes();
        if self.protocol >= 4 && b.len() < 256 {
            self.out.push(0x8c);
            self.out.push(b.len() as u8);
        } else {
            self.out.push(b'X');
            self.out.extend_from_slice(&(b.len() as u32).to_le_bytes());
        }
        self.out.extend_from_slice(b);
        self.put();
    }

    fn put(&mut self) {
        if self.protocol >= 4 {
            self.out.push(0x94);
        } else if self.memo < 256 {
            self.out.push(b'q');
            self.out.push(self.memo as u8);
        } else {
            self.out.push(b'r');
            self.out.extend_from_slice(&self.memo.to_le_bytes());
        }
        self.memo += 1;
    }

    fn global(&mut self, module: &str, name: &str) {
        if self.protocol >= 4 {
            self.str(module);
            self.str(name);
            self.out.push(0x93);
        } else {
            self.out.push(b'c');
            self.out.extend_from_slice(module.as_bytes());
            self.out.push(b'\n');
            self.out.extend_from_slice(name.as_bytes());
            self.out.push(b'\n');
        }
        self.put();
    }

    fn int(&mut self, v: i64) {
        if (0..256).contains(&v) {
            self.out.push(b'K');
            self.out.push(v as u8);
        } else if (0..65536).contains(&v) {
            self.out.push(b'M');
            self.out.extend_from_slice(&(v as u16).to_le_bytes());
        } else if i32::try_from(v).is_ok() {
            self.out.push(b'J');
            self.out.extend_from_slice(&(v as i32).to_le_bytes());
        } else {
            self.out.push(0x8a);
            self.out.push(8);
            self.out.extend_from_slice(&v.to_le_bytes());
        }
    }

    fn usize_tuple(&mut self, v: &[usize]) {
        match v.len() {
            0 => self.out.push(b')'),
            1..=3 => {
                for &x in v {
                    self.int(x as i64);
                }
                self.out.push(0x84 + v.len() as u8);
            }
            _ => {
                self.out.push(b'(');
                for &x in v {
                    self.int(x as i64);
                }
                self.out.push(b't');
            }
        }
        self.put();
    }

    fn value(&mut self, v: &Py) {
        match v {
            Py::None => self.out.push(b'N'),
            Py::Bool(b) => self.out.push(if *b { 0x88 } else { 0x89 }),
            Py::Int(i) => self.int(*i),
            Py::Float(f) => {
                self.out.push(b'G');
                self.out.extend_from_slice(&f.to_be_bytes());
            }
            Py::Str(s) => self.str(s),
            Py::List(items) => {
                self.out.push(b']');
                self.put();
                // As Python's pickler batches them: APPENDS of up to 1,000 items, APPEND for one.
                for batch in items.chunks(1000) {
                    if let [one] = batch {
                        self.value(one);
                        self.out.push(b'a');
                    } else {
                        self.out.push(b'(');
                        for i in batch {
                            self.value(i);
                        }
                        self.out.push(b'e');
                    }
                }
            }
            Py::Dict(items) => {
                self.out.push(b'}');
                self.put();
                if !items.is_empty() {
                    self.out.push(b'(');
                    for (k, v) in items {
                        self.value(k);
                        self.value(v);
                    }
                    self.out.push(b'u');
                }
            }
            Py::Tensor(t) => self.tensor(t),
        }
    }

    fn tensor(&mut self, t: &TensorOut) {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.out.push(b'(');
        self.global("torch.storage", "_load_from_bytes");
        self.key += 1;
        let bytes = legacy_storage_bytes(t.dtype, &t.storage, self.key);
        self.out.push(b'B');
        self.out
            .extend_from_slice(&(bytes.len() as u32).to_le_bytes());
        self.out.extend_from_slice(&bytes);
        self.put();
        self.out.push(0x85);
        self.put();
        self.out.push(b'R');
        self.put();
        self.rebuild_args(t.offset, &t.shape, &t.stride);
    }

    /// The rest of `_rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())`
    /// after the storage (the MARK and the storage are on the stack), and the call.
    fn rebuild_args(&mut self, offset: usize, shape: &[usize], stride: &[usize]) {
        self.int(offset as i64);
        self.usize_tuple(shape);
        self.usize_tuple(stride);
        self.out.push(0x89);
        self.global("collections", "OrderedDict");
        self.out.push(b')');
        self.out.push(b'R');
        self.put();
        self.out.push(b't');
        self.put();
        self.out.push(b'R');
        self.put();
    }
}

/// `torch.save(storage, _use_new_zipfile_serialization=False)` of one storage.
fn legacy_storage_bytes(dtype: DType, data: &[u8], key: u64) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + 256);
    // magic number, protocol version, system info: three protocol-2 pickles.
    out.extend_from_slice(&[0x80, 0x02, 0x8a, 0x0a]);
    out.extend_from_slice(&0x1950a86a20f9469cfc6c_u128.to_le_bytes()[..10]);
    out.push(b'.');
    out.extend_from_slice(&[0x80, 0x02, b'M']);
    out.extend_from_slice(&1001u16.to_le_bytes());
    out.push(b'.');
    let mut w = Writer {
        out: Vec::new(),
        protocol: 2,
        memo: 0,
        key: 0,
    };
    w.out.extend_from_slice(&[0x80, 0x02]);
    w.value(&Py::Dict(vec![
        (Py::Str("protocol_version".into()), Py::Int(1001)),
        (Py::Str("little_endian".into()), Py::Bool(true)),
        (
            Py::Str("type_sizes".into()),
            Py::Dict(vec![
                (Py::Str("short".into()), Py::Int(2)),
                (Py::Str("int".into()), Py::Int(4)),
                (Py::Str("long".into()), Py::Int(4)),
            ]),
        ),
    ]));
    w.out.push(b'.');
    out.extend_from_slice(&w.out);
    let key = format!("{}", 94_000_000_000_000u64 + key);
    let numel = data.len() / elem_size(dtype);
    let mut w = Writer {
        out: Vec::new(),
        protocol: 2,
        memo: 0,
        key: 0,
    };
    w.out.extend_from_slice(&[0x80, 0x02, b'(']);
    w.str("storage");
    w.global("torch", storage_class(dtype));
    w.str(&key);
    w.str("cpu");
    w.int(numel as i64);
    w.out.push(b'N');
    w.out.push(b't');
    w.put();
    w.out.push(b'Q');
    w.out.push(b'.');
    w.out.extend_from_slice(&[0x80, 0x02, b']']);
    w.put();
    w.str(&key);
    w.out.push(b'a');
    w.out.push(b'.');
    out.extend_from_slice(&w.out);
    out.extend_from_slice(&(numel as u64).to_le_bytes());
    out.extend_from_slice(data);
    out
}

/// One tensor of a `torch.save` zip archive: its key in the state dict, and its storage (record
/// `data/<storage>` of the archive), contiguous.
#[derive(Debug, Clone)]
pub struct ZipTensor {
    /// Its key.
    pub key: String,
    /// Its element type.
    pub dtype: DType,
    /// Its shape.
    pub shape: Vec<usize>,
    /// The name of its storage's record.
    pub storage: String,
}

/// `data.pkl` of a `torch.save(state_dict)` zip archive (protocol 2, as torch writes it): an
/// `OrderedDict` of `_rebuild_tensor_v2` calls whose storages are persistent ids
/// `('storage', torch.<T>Storage, key, 'cpu', numel)`, resolved by the archive's `data/<key>`.
pub fn torch_state_dict_pickle(tensors: &[ZipTensor]) -> Vec<u8> {
    let mut w = Writer {
        out: vec![0x80, 2],
        protocol: 2,
        memo: 0,
        key: 0,
    };
    w.global("collections", "OrderedDict");
    w.out.push(b')');
    w.out.push(b'R');
    w.put();
    if !tensors.is_empty() {
        w.out.push(b'(');
        for t in tensors {
            w.str(&t.key);
            w.global("torch._utils", "_rebuild_tensor_v2");
            w.out.push(b'(');
            // The persistent id of the storage.
            w.out.push(b'(');
            w.str("storage");
            w.global("torch", storage_class(t.dtype));
            w.str(&t.storage);
            w.str("cpu");
            w.int(t.shape.iter().product::<usize>() as i64);
            w.out.push(b't');
            w.put();
            w.out.push(b'Q');
            w.rebuild_args(0, &t.shape, &contiguous_stride(&t.shape));
        }
        w.out.push(b'u');
    }
    w.out.push(b'.');
    w.out
}

/// `dumps(&Py::Dict(vec![(Py::Str(key), Py::List(items))]), protocol)` written to `out` an item
/// at a time, `item(i)` making the `i`-th of `n` when it is written: the same bytes, with one
/// item in memory (a building's query file, written as it is generated).
pub(crate) fn dump_dict_of_list(
    out: &mut impl std::io::Write,
    key: &str,
    n: usize,
    mut item: impl FnMut(usize) -> Py,
    protocol: u8,
) -> std::io::Result<()> {
    let mut w = Writer::new(protocol);
    // As `value` writes a dict of one item whose value is a list.
    w.out.push(b'}');
    w.put();
    w.out.push(b'(');
    w.value(&Py::Str(key.into()));
    w.out.push(b']');
    w.put();
    for start in (0..n).step_by(1000) {
        let end = (start + 1000).min(n);
        if end - start == 1 {
            w.value(&item(start));
            w.out.push(b'a');
        } else {
            w.out.push(b'(');
            for i in start..end {
                w.value(&item(i));
                out.write_all(&w.out)?;
                w.out.clear();
            }
            w.out.push(b'e');
        }
    }
    w.out.extend_from_slice(b"u.");
    out.write_all(&w.out)
}

/// `pickle.dump(value, f, protocol)` (protocols 2 to 5; 4 is what Python 3.8+ uses by default).
pub fn dumps(value: &Py, protocol: u8) -> Vec<u8> {
    let mut w = Writer::new(protocol);
    w.value(value);
    w.out.push(b'.');
    w.out
}

#[cfg(test)]
mod streaming {
    use super::*;

    /// Written an item at a time, a dict of one list is the bytes `dumps` gives, across the
    /// batches of 1,000 (one item alone is an APPEND), at every protocol.
    #[test]
    fn a_list_written_an_item_at_a_time_is_the_whole_pickle() {
        let item = |i: usize| {
            Py::Dict(vec![
                (
                    Py::Str("ids".into()),
                    Py::List(vec![Py::Str(format!("{i}"))]),
                ),
                (Py::Str("x".into()), TensorOut::f32(&[i as f32, 0.5], &[2])),
            ])
        };
        for protocol in [2, 4, 5] {
            for n in [0, 1, 2, 999, 1000, 1001, 2003] {
                let whole = dumps(
                    &Py::Dict(vec![(
                        Py::Str("images".into()),
                        Py::List((0..n).map(item).collect()),
                    )]),
                    protocol,
                );
                let mut streamed = Vec::new();
                dump_dict_of_list(&mut streamed, "images", n, item, protocol).unwrap();
                assert!(streamed == whole, "protocol {protocol}, {n} items");
            }
        }
    }
}
