//! A flat map of named f32 tensors: what every checkpoint format reads into and writes from.
//!
//! The release's `.pth` files, our safetensors exports and our burnpack checkpoints all become a
//! [`StateDict`] keyed by the release's names (without the DataParallel `module.` prefix); each
//! module builds itself from one with shape checks that name the offending key.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};

use crate::error::{ModelError, Result};

/// Checkpoint formats this crate reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Format {
    /// `torch.save` (zip or legacy), as the release writes.
    Pytorch,
    /// safetensors, as `airloc` exports for the release.
    Safetensors,
    /// burnpack, the project's own checkpoints.
    Burnpack,
}

impl Format {
    /// Tell the format from the file's first bytes (not its name).
    pub(crate) fn sniff(path: &Path) -> Result<Format> {
        use std::io::Read;
        let mut head = [0u8; 16];
        let mut file = fs::File::open(path).map_err(|e| ModelError::io(path, e))?;
        let n = file.read(&mut head).map_err(|e| ModelError::io(path, e))?;
        let head = &head[..n];
        if head.starts_with(b"BURN") || head.starts_with(&[0x4E, 0x52, 0x55, 0x42]) {
            return Ok(Format::Burnpack);
        }
        // safetensors: u64 header length, then a JSON object within the file. First: the
        // length's low byte may be 0x80 or the bytes `PK`, which alone would read as torch's.
        if n >= 9 && head[8] == b'{' {
            let len = u64::from_le_bytes([
                head[0], head[1], head[2], head[3], head[4], head[5], head[6], head[7],
            ]);
            let size = file.metadata().map_err(|e| ModelError::io(path, e))?.len();
            if len.checked_add(8).is_some_and(|end| end <= size) {
                return Ok(Format::Safetensors);
            }
        }
        // zip archives (torch >= 1.6) or a legacy pickle (protocol 2 starts with 0x80 0x02).
        if head.starts_with(b"PK") || head.first() == Some(&0x80) {
            return Ok(Format::Pytorch);
        }
        Err(ModelError::Format {
            path: path.to_path_buf(),
            message: "not a checkpoint: expected a torch .pth, a safetensors or a burnpack file"
                .into(),
        })
    }
}

/// One tensor of a checkpoint, row-major f32.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// Its shape, as torch stores it.
    pub shape: Vec<usize>,
    /// Its values, row-major.
    pub data: Vec<f32>,
}

/// Named tensors plus string metadata, and the file they came from (for error messages).
#[derive(Debug, Clone, Default)]
pub struct StateDict {
    /// The file it was read from (empty for one made in memory).
    pub source: PathBuf,
    /// Prefix of this view's keys in the file (set by [`StateDict::scope`]), for messages.
    pub(crate) prefix: String,
    /// The tensors by key (the release's keys).
    pub tensors: BTreeMap<String, Entry>,
    /// String metadata (the module's kind and configuration, among others).
    pub metadata: BTreeMap<String, String>,
}

impl StateDict {
    /// An empty dict that will name `source` in its errors.
    pub fn new(source: impl Into<PathBuf>) -> Self {
        Self {
            source: source.into(),
            ..Default::default()
        }
    }

    /// Read any supported checkpoint; a leading `module.` (DataParallel) is dropped from keys.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        if !path.is_file() {
            return Err(ModelError::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
            ));
        }
        let mut dict = match Format::sniff(path)? {
            Format::Pytorch => Self::read_pytorch(path)?,
            Format::Safetensors => Self::read_safetensors(path)?,
            Format::Burnpack => Self::read_burnpack(path)?,
        };
        dict.strip_prefix("module.");
        // Weights that are NaN or infinite would poison every score silently.
        for (key, e) in &dict.tensors {
            if let Some(i) = airloc_data::error::first_non_finite_f32(&e.data) {
                return Err(ModelError::Format {
                    path: path.to_path_buf(),
                    message: format!(
                        "tensor `{key}` (shape {:?}): value {} at index {i} is not finite",
                        e.shape, e.data[i]
                    ),
                });
            }
        }
        Ok(dict)
    }

    fn read_pytorch(path: &Path) -> Result<Self> {
        let reader = pytorch_reader::PytorchReader::new(path).map_err(|e| ModelError::Format {
            path: path.to_path_buf(),
            message: format!("cannot read as a torch checkpoint: {e}"),
        })?;
        let mut dict = Self::new(path);
        for (name, tensor) in reader.into_tensors() {
            let bytes = tensor.read().map_err(|e| ModelError::io(path, e))?;
            let data = match tensor.dtype() {
                pytorch_reader::DType::F32 => bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
                pytorch_reader::DType::F64 => bytes
                    .chunks_exact(8)
                    .map(|b| f64::from_ne_bytes(b.try_into().unwrap_or([0; 8])) as f32)
                    .collect(),
                pytorch_reader::DType::I64 => bytes
                    .chunks_exact(8)
                    .map(|b| i64::from_ne_bytes(b.try_into().unwrap_or([0; 8])) as f32)
                    .collect(),
                other => {
                    return Err(ModelError::Format {
                        path: path.to_path_buf(),
                        message: format!("tensor `{name}` has dtype {other:?}; expected f32"),
                    });
                }
            };
            dict.tensors.insert(
                name,
                Entry {
                    shape: tensor.shape().to_vec(),
                    data,
                },
            );
        }
        Ok(dict)
    }

    /// Tensors are read one at a time from the file (the crate's reader wants the whole file in
    /// memory: a 74 MB database would be held twice while it loads).
    fn read_safetensors(path: &Path) -> Result<Self> {
        use std::io::{Read, Seek, SeekFrom};
        let bad = |message: String| ModelError::Format {
            path: path.to_path_buf(),
            message,
        };
        let mut file = fs::File::open(path).map_err(|e| ModelError::io(path, e))?;
        let size = file.metadata().map_err(|e| ModelError::io(path, e))?.len();
        let mut len = [0u8; 8];
        file.read_exact(&mut len)
            .map_err(|e| ModelError::io(path, e))?;
        let n = u64::from_le_bytes(len);
        if n > 100_000_000 || 8 + n > size {
            return Err(bad(format!(
                "cannot read as safetensors: header length {n} in a {size}-byte file"
            )));
        }
        let mut header = vec![0u8; n as usize];
        file.read_exact(&mut header)
            .map_err(|e| ModelError::io(path, e))?;
        let meta: safetensors::tensor::Metadata = serde_json::from_slice(&header)
            .map_err(|e| bad(format!("cannot read as safetensors: header: {e}")))?;
        let data_start = 8 + n;
        let mut dict = Self::new(path);
        if let Some(m) = meta.metadata() {
            dict.metadata = m.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        }
        let mut chunk = vec![0u8; 1 << 20];
        for (name, info) in meta.tensors() {
            let (b, e) = info.data_offsets;
            let numel: usize = info.shape.iter().product();
            let width = info.dtype.bitsize() / 8;
            if e < b || data_start + e as u64 > size || e - b != numel * width {
                return Err(bad(format!(
                    "tensor `{name}`: offsets {b}..{e} do not hold {numel} values of {:?} in a {size}-byte file",
                    info.dtype
                )));
            }
            file.seek(SeekFrom::Start(data_start + b as u64))
                .map_err(|e| ModelError::io(path, e))?;
            let mut data = Vec::with_capacity(numel);
            let mut left = e - b;
            while left > 0 {
                let take = left.min(chunk.len() / width * width);
                file.read_exact(&mut chunk[..take])
                    .map_err(|e| ModelError::io(path, e))?;
                data.extend(decode_le(info.dtype, &chunk[..take]).ok_or_else(|| {
                    bad(format!(
                        "tensor `{name}` has dtype {:?}; expected f32",
                        info.dtype
                    ))
                })?);
                left -= take;
            }
            if numel == 0 && decode_le(info.dtype, &[]).is_none() {
                return Err(bad(format!(
                    "tensor `{name}` has dtype {:?}; expected f32",
                    info.dtype
                )));
            }
            dict.tensors.insert(
                name,
                Entry {
                    shape: info.shape.clone(),
                    data,
                },
            );
        }
        Ok(dict)
    }

    fn read_burnpack(path: &Path) -> Result<Self> {
        let bad = |message: String| ModelError::Format {
            path: path.to_path_buf(),
            message,
        };
        let reader = burn_pack::Reader::from_file(path)
            .map_err(|e| bad(format!("cannot read as burnpack: {e}")))?;
        let mut dict = Self::new(path);
        dict.metadata = reader.metadata().clone();
        for tensor in reader
            .into_tensors()
            .map_err(|e| bad(format!("cannot read burnpack tensors: {e}")))?
        {
            if tensor.dtype != burn_pack::DType::F32 {
                return Err(bad(format!(
                    "tensor `{}` has dtype {:?}; expected f32",
                    tensor.name, tensor.dtype
                )));
            }
            let bytes = tensor
                .to_bytes()
                .map_err(|e| bad(format!("tensor `{}`: {e}", tensor.name)))?;
            let data = bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            dict.tensors.insert(
                tensor.name.clone(),
                Entry {
                    shape: tensor.shape.to_vec(),
                    data,
                },
            );
        }
        Ok(dict)
    }

    /// Drop `prefix` from every key that has it.
    pub(crate) fn strip_prefix(&mut self, prefix: &str) {
        if self.tensors.keys().any(|k| k.starts_with(prefix)) {
            self.tensors = std::mem::take(&mut self.tensors)
                .into_iter()
                .map(|(k, v)| match k.strip_prefix(prefix) {
                    Some(rest) => (rest.to_string(), v),
                    None => (k, v),
                })
                .collect();
        }
    }

    /// The keys under `prefix.` (with the prefix removed), as a dict of its own.
    pub(crate) fn scope(&self, prefix: &str) -> StateDict {
        let p = format!("{prefix}.");
        StateDict {
            source: self.source.clone(),
            prefix: format!("{}{p}", self.prefix),
            metadata: self.metadata.clone(),
            tensors: self
                .tensors
                .iter()
                .filter_map(|(k, v)| k.strip_prefix(&p).map(|r| (r.to_string(), v.clone())))
                .collect(),
        }
    }

    /// Is there a tensor named `key`?
    pub(crate) fn contains(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// The tensor `key`, which must have exactly `shape`.
    pub fn get(&self, key: &str, shape: &[usize]) -> Result<&Entry> {
        let entry = self
            .tensors
            .get(key)
            .ok_or_else(|| ModelError::MissingKey {
                path: self.source.clone(),
                key: format!("{}{key}", self.prefix),
            })?;
        if entry.shape != shape {
            return Err(ModelError::Shape {
                path: self.source.clone(),
                key: format!("{}{key}", self.prefix),
                expected: shape.to_vec(),
                found: entry.shape.clone(),
            });
        }
        Ok(entry)
    }

    /// The tensor `key` of `shape`, on `device`.
    pub(crate) fn tensor<const D: usize>(
        &self,
        key: &str,
        shape: [usize; D],
        device: &Device,
    ) -> Result<Tensor<D>> {
        let e = self.get(key, &shape)?;
        Ok(Tensor::from_data(
            TensorData::new(e.data.clone(), shape),
            device,
        ))
    }

    /// A torch `Linear.weight` `[out, in]`, transposed to burn's `[in, out]`.
    pub(crate) fn linear_weight(
        &self,
        key: &str,
        d_in: usize,
        d_out: usize,
        device: &Device,
    ) -> Result<Tensor<2>> {
        let e = self.get(key, &[d_out, d_in])?;
        Ok(Tensor::from_data(
            TensorData::new(transpose(&e.data, d_out, d_in), [d_in, d_out]),
            device,
        ))
    }

    /// Insert a tensor read back from the device.
    pub fn insert<const D: usize>(&mut self, key: impl Into<String>, tensor: Tensor<D>) {
        let shape = tensor.dims().to_vec();
        let data = tensor
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        self.tensors.insert(key.into(), Entry { shape, data });
    }

    /// Insert a burn `[in, out]` linear weight as torch's `[out, in]`.
    pub(crate) fn insert_linear_weight(&mut self, key: impl Into<String>, weight: Tensor<2>) {
        self.insert(key, weight.transpose());
    }

    /// Write as safetensors (the release's keys), atomically: a temporary file, then a rename.
    pub fn save_safetensors(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = self
            .tensors
            .iter()
            .map(|(k, e)| {
                let b = e.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                (k.clone(), b, e.shape.clone())
            })
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
            .iter()
            .map(|(k, b, s)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .map(|v| (k.clone(), v))
                    .map_err(|e| ModelError::Format {
                        path: path.to_path_buf(),
                        message: format!("tensor `{k}`: {e}"),
                    })
            })
            .collect::<Result<_>>()?;
        let meta = (!self.metadata.is_empty()).then(|| self.metadata.clone().into_iter().collect());
        let out = safetensors::serialize(views, meta).map_err(|e| ModelError::Format {
            path: path.to_path_buf(),
            message: format!("cannot serialise: {e}"),
        })?;
        write_atomic(path, &out)
    }

    /// Write a real PyTorch checkpoint: the zip archive `torch.save(state_dict)` writes
    /// (`archive/data.pkl`, `archive/data/<n>`, `archive/version`; records stored, 64-byte
    /// aligned), keys as they are with `prefix` before each (`module.` is what the release's
    /// `DataParallel` models expect), `num_batches_tracked` as int64 as torch keeps it, every
    /// other tensor f32. The metadata is not written: torch has no place for it. Atomic.
    pub fn save_pth(&self, path: impl AsRef<Path>, prefix: &str) -> Result<()> {
        use airloc_data::pickle::DType;
        use airloc_data::pickle_write::{ZipTensor, torch_state_dict_pickle};
        use std::io::Write;
        let path = path.as_ref();
        let zip_err = |e: zip::result::ZipError| ModelError::Format {
            path: path.to_path_buf(),
            message: format!("writing the zip archive: {e}"),
        };
        let io_err = |e: std::io::Error| ModelError::io(path, e);
        let mut records = Vec::with_capacity(self.tensors.len());
        let mut zipped = Vec::with_capacity(self.tensors.len());
        for (i, (key, e)) in self.tensors.iter().enumerate() {
            let counter = key.ends_with("num_batches_tracked");
            let (dtype, bytes): (DType, Vec<u8>) = if counter {
                let v = e
                    .data
                    .iter()
                    .flat_map(|&x| (x as i64).to_le_bytes())
                    .collect();
                (DType::I64, v)
            } else {
                (
                    DType::F32,
                    e.data.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )
            };
            zipped.push(ZipTensor {
                key: format!("{prefix}{key}"),
                dtype,
                shape: e.shape.clone(),
                storage: i.to_string(),
            });
            records.push((i.to_string(), bytes));
        }
        let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
        let stored = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .with_alignment(64)
            .large_file(true);
        zip.start_file("archive/data.pkl", stored)
            .map_err(zip_err)?;
        zip.write_all(&torch_state_dict_pickle(&zipped))
            .map_err(io_err)?;
        zip.start_file("archive/byteorder", stored)
            .map_err(zip_err)?;
        zip.write_all(b"little").map_err(io_err)?;
        for (name, bytes) in &records {
            zip.start_file(format!("archive/data/{name}"), stored)
                .map_err(zip_err)?;
            zip.write_all(bytes).map_err(io_err)?;
        }
        zip.start_file("archive/version", stored).map_err(zip_err)?;
        zip.write_all(b"3\n").map_err(io_err)?;
        let bytes = zip.finish().map_err(zip_err)?.into_inner();
        write_atomic(path, &bytes)
    }

    /// Write as burnpack with the metadata, atomically.
    pub fn save_burnpack(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let tensors = self
            .tensors
            .iter()
            .map(|(k, e)| {
                let raw: Vec<u8> = e.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                burn_pack::Tensor::new(
                    k.clone(),
                    burn_pack::DType::F32,
                    e.shape.clone(),
                    None,
                    burn_pack::Bytes::from_bytes_vec(raw),
                )
            })
            .collect();
        let mut writer = burn_pack::Writer::new(tensors).auto_extension(false);
        for (k, v) in &self.metadata {
            writer = writer.with_metadata(k, v);
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
        }
        writer.write_to_file(path).map_err(|e| ModelError::Format {
            path: path.to_path_buf(),
            message: format!("cannot write burnpack: {e}"),
        })
    }
}

/// Decode little-endian float bytes of a safetensors view to f32.
fn decode_le(dtype: safetensors::Dtype, b: &[u8]) -> Option<Vec<f32>> {
    use safetensors::Dtype as T;
    Some(match dtype {
        T::F32 => b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        T::F64 => b
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect(),
        // Integer tensors (indices, counters) are read as f32 too.
        T::I64 => b
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect(),
        _ => return None,
    })
}

/// Row-major `[rows, cols]` to `[cols, rows]`.
pub(crate) fn transpose(data: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    // In 32 x 32 tiles, so that neither side strides through memory a float at a time.
    const T: usize = 32;
    let mut out = vec![0.0; data.len()];
    for r0 in (0..rows).step_by(T) {
        for c0 in (0..cols).step_by(T) {
            for r in r0..(r0 + T).min(rows) {
                for c in c0..(c0 + T).min(cols) {
                    out[c * rows + r] = data[r * cols + c];
                }
            }
        }
    }
    out
}

/// The project's atomic writer with this crate's error.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    airloc_data::atomic::write_file_atomic(path, bytes).map_err(|(p, e)| ModelError::io(&p, e))
}

#[cfg(test)]
mod tests {
    use super::transpose;

    #[test]
    fn tiled_transpose_is_the_transpose() {
        for (rows, cols) in [(1, 1), (3, 70), (33, 31), (64, 96), (100, 1)] {
            let data: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
            let t = transpose(&data, rows, cols);
            for r in 0..rows {
                for c in 0..cols {
                    assert_eq!(
                        t[c * rows + r],
                        data[r * cols + c],
                        "{rows} x {cols} at {r}, {c}"
                    );
                }
            }
        }
    }
}
