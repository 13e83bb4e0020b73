//! A small, defensive pickle reader for the release's data files.
//!
//! It runs the pickle opcodes of protocols 2 to 5 (and the text opcodes of 0 and 1 that pickle
//! still emits) without executing anything: globals are names, and calls are kept as values,
//! except three the release's files rely on, which are interpreted:
//! - `torch.storage._load_from_bytes(b)`: `b` is a legacy-format `torch.save` of one storage;
//! - `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`: a strided view;
//! - `collections.OrderedDict()`: an empty dict.
//!
//! Every length is checked against the bytes that remain before anything is allocated, and every
//! tensor view against its storage, so a truncated or corrupted file is an error, never a panic.

use std::fmt;
use std::rc::Rc;

/// Element types of torch storages this reader accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    /// 32-bit float.
    F32,
    /// 64-bit float.
    F64,
    /// 16-bit float.
    F16,
    /// 64-bit integer.
    I64,
    /// 32-bit integer.
    I32,
    /// 16-bit integer.
    I16,
    /// Unsigned byte.
    U8,
    /// Signed byte.
    I8,
    /// Boolean, one byte.
    Bool,
}

impl DType {
    fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::I16 => 2,
            DType::U8 | DType::I8 | DType::Bool => 1,
        }
    }

    fn from_storage_class(name: &str) -> Option<DType> {
        Some(match name {
            "FloatStorage" => DType::F32,
            "DoubleStorage" => DType::F64,
            "HalfStorage" => DType::F16,
            "LongStorage" => DType::I64,
            "IntStorage" => DType::I32,
            "ShortStorage" => DType::I16,
            "ByteStorage" => DType::U8,
            "CharStorage" => DType::I8,
            "BoolStorage" => DType::Bool,
            _ => return None,
        })
    }
}

/// A torch storage: raw little-endian elements.
#[derive(Debug, Clone, PartialEq)]
pub struct Storage {
    pub(crate) dtype: DType,
    pub(crate) bytes: Rc<Vec<u8>>,
}

/// A tensor gathered into row-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct PickledTensor {
    /// Its element type.
    pub dtype: DType,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Row-major little-endian elements of `dtype` (shared: the memo's copy of a tensor is
    /// not a second copy of its data).
    pub(crate) bytes: Rc<Vec<u8>>,
}

impl PickledTensor {
    pub(crate) fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// The elements as f32 (float types exactly; integers by conversion).
    pub fn to_f32(&self) -> Vec<f32> {
        let b = &self.bytes;
        match self.dtype {
            DType::F32 => b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            DType::F64 => b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(arr8(c)) as f32)
                .collect(),
            DType::F16 => b
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            _ => self.to_i64().into_iter().map(|v| v as f32).collect(),
        }
    }

    /// The elements as f64.
    pub fn to_f64(&self) -> Vec<f64> {
        match self.dtype {
            DType::F64 => self
                .bytes
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(arr8(c)))
                .collect(),
            DType::F32 | DType::F16 => self.to_f32().into_iter().map(f64::from).collect(),
            _ => self.to_i64().into_iter().map(|v| v as f64).collect(),
        }
    }

    /// The elements as i64 (floats truncated toward zero).
    pub fn to_i64(&self) -> Vec<i64> {
        let b = &self.bytes;
        match self.dtype {
            DType::I64 => b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(arr8(c)))
                .collect(),
            DType::I32 => b
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
                .collect(),
            DType::I16 => b
                .chunks_exact(2)
                .map(|c| i16::from_le_bytes([c[0], c[1]]) as i64)
                .collect(),
            DType::U8 | DType::Bool => b.iter().map(|&v| v as i64).collect(),
            DType::I8 => b.iter().map(|&v| v as i8 as i64).collect(),
            DType::F32 | DType::F64 | DType::F16 => {
                self.to_f64().into_iter().map(|v| v as i64).collect()
            }
        }
    }

    /// Is this a floating-point tensor?
    pub(crate) fn is_float(&self) -> bool {
        matches!(self.dtype, DType::F32 | DType::F64 | DType::F16)
    }
}

fn arr8(c: &[u8]) -> [u8; 8] {
    [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]
}

/// A value of the pickle machine.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `None`.
    None,
    /// A boolean.
    Bool(bool),
    /// An integer.
    Int(i64),
    /// A float.
    Float(f64),
    /// A string.
    Str(Rc<str>),
    /// Bytes.
    Bytes(Rc<Vec<u8>>),
    /// A list.
    List(Vec<Value>),
    /// A tuple.
    Tuple(Vec<Value>),
    /// A dict, in insertion order.
    Dict(Vec<(Value, Value)>),
    /// A set.
    Set(Vec<Value>),
    /// `module.name`, not resolved.
    Global(Rc<str>, Rc<str>),
    /// A call the reader does not interpret.
    Call(Box<Value>, Box<Value>),
    /// An object with `BUILD` state.
    Build(Box<Value>, Box<Value>),
    /// A persistent id (legacy torch storages).
    PersId(Box<Value>),
    /// A torch storage.
    Storage(Storage),
    /// A torch tensor, rebuilt.
    Tensor(PickledTensor),
}

impl Value {
    /// The value under string key `key` of a dict.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items
                .iter()
                .find(|(k, _)| matches!(k, Value::Str(s) if &**s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// What kind of value this is, for messages.
    pub(crate) fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::List(_) => "list",
            Value::Tuple(_) => "tuple",
            Value::Dict(_) => "dict",
            Value::Set(_) => "set",
            Value::Global(..) => "global",
            Value::Call(..) => "object",
            Value::Build(..) => "object",
            Value::PersId(_) => "persistent id",
            Value::Storage(_) => "storage",
            Value::Tensor(_) => "tensor",
        }
    }

    /// The items of a list or tuple.
    pub fn items(&self) -> Option<&[Value]> {
        match self {
            Value::List(v) | Value::Tuple(v) => Some(v),
            _ => None,
        }
    }
}

/// A malformed pickle: where and what.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PickleError {
    pub(crate) offset: usize,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for PickleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "malformed pickle at byte {}: {}",
            self.offset, self.message
        )
    }
}

impl std::error::Error for PickleError {}

type Result<T> = std::result::Result<T, PickleError>;

/// Values copied out of the memo may add up to this many times the file's size: a guard
/// against pickles that reference themselves into exponential size.
const COPY_BUDGET_FACTOR: usize = 64;

/// Where a streaming read sends the items of one list: its key, and the callback that takes
/// each item with its index (an `Err` stops the read with that message).
type Sink<'s> = (
    &'s str,
    &'s mut dyn FnMut(usize, Value) -> std::result::Result<(), String>,
);

struct Machine<'a, 's> {
    data: &'a [u8],
    pos: usize,
    /// Where the current opcode started, for messages.
    at: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    /// By index: a map, so that what a streaming read forgets takes no room.
    memo: std::collections::HashMap<usize, Value>,
    /// One past the highest memo index stored (MEMOIZE's next index).
    memo_len: usize,
    /// Inside a legacy storage pickle, where persistent ids are expected.
    legacy: bool,
    /// Value nodes that memo reads may still copy.
    copy_budget: usize,
    /// A streaming read: the list's items go to the sink instead of the list.
    sink: Option<Sink<'s>>,
    /// Items sent to the sink so far.
    streamed: usize,
    /// Memo slots below this one have been checked for values to forget.
    memo_checked: usize,
}

/// Read one pickle from the start of `data`; returns the value and the bytes consumed.
pub fn read(data: &[u8]) -> Result<(Value, usize)> {
    let mut m = Machine::new(data, false);
    let v = m.run()?;
    Ok((v, m.pos))
}

/// Read a pickle that must span all of `data`.
pub fn read_all(data: &[u8]) -> Result<Value> {
    let (v, used) = read(data)?;
    whole(data, v, used)
}

fn whole(data: &[u8], v: Value, used: usize) -> Result<Value> {
    if used != data.len() {
        return Err(PickleError {
            offset: used,
            message: format!("{} bytes after the end of the pickle", data.len() - used),
        });
    }
    Ok(v)
}

/// Read a pickle that spans all of `data`, handing every item of the list stored under the
/// dict key `key` to `sink` (with its index) as soon as the pickle appends it, instead of
/// keeping it: that list is empty in the value returned. After each batch the memo forgets what
/// its items created but names and numbers (tensors, storages, bytes, containers), so memory
/// holds one batch (pickle appends up to 1,000 items at a time), not the file; a later
/// reference to a forgotten value is an error, not a wrong value.
pub fn read_streaming(
    data: &[u8],
    key: &str,
    sink: &mut dyn FnMut(usize, Value) -> std::result::Result<(), String>,
) -> Result<Value> {
    let mut m = Machine::new(data, false);
    m.sink = Some((key, sink));
    let v = m.run()?;
    let used = m.pos;
    whole(data, v, used)
}

/// Whether a memoised value is kept once the item that made it has been streamed: names and
/// numbers, which later items refer back to (a class, a dict key); tensors, storages, bytes
/// and containers belong to their item and are dropped.
fn kept_after_streaming(v: &Value) -> bool {
    matches!(
        v,
        Value::None
            | Value::Bool(_)
            | Value::Int(_)
            | Value::Float(_)
            | Value::Str(_)
            | Value::Global(..)
    )
}

impl<'a, 's> Machine<'a, 's> {
    fn new(data: &'a [u8], legacy: bool) -> Self {
        Machine {
            data,
            pos: 0,
            at: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: std::collections::HashMap::new(),
            memo_len: 0,
            legacy,
            copy_budget: COPY_BUDGET_FACTOR * (data.len() + 1),
            sink: None,
            streamed: 0,
            memo_checked: 0,
        }
    }

    fn err<T>(&self, message: impl Into<String>) -> Result<T> {
        Err(PickleError {
            offset: self.at,
            message: message.into(),
        })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        match self.pos.checked_add(n) {
            Some(end) if end <= self.data.len() => {
                let s = &self.data[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            _ => self.err(format!(
                "truncated: needs {n} more bytes, {} remain",
                self.data.len() - self.pos
            )),
        }
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(arr8(self.take(8)?)))
    }
    fn len64(&mut self) -> Result<usize> {
        let n = self.u64()?;
        usize::try_from(n).or_else(|_| self.err("length does not fit in memory"))
    }

    /// A newline-terminated text argument (protocol 0 opcodes).
    fn line(&mut self) -> Result<&'a str> {
        let rest = &self.data[self.pos..];
        let Some(n) = rest.iter().position(|&b| b == b'\n') else {
            return self.err("truncated: unterminated text argument");
        };
        let s =
            std::str::from_utf8(&rest[..n]).or_else(|_| self.err("text argument is not UTF-8"))?;
        self.pos += n + 1;
        Ok(s)
    }

    /// A protocol-0 memo index (PUT / GET), newline-terminated decimal.
    fn line_index(&mut self, op: &str) -> Result<usize> {
        let s = self.line()?;
        s.trim()
            .parse()
            .or_else(|_| self.err(format!("bad {op} index `{s}`")))
    }

    fn utf8(&self, b: &[u8]) -> Result<Value> {
        match std::str::from_utf8(b) {
            Ok(s) => Ok(Value::Str(Rc::from(s))),
            Err(_) => self.err("string is not UTF-8"),
        }
    }

    fn push(&mut self, v: Value) {
        self.stack.push(v);
    }

    fn pop(&mut self) -> Result<Value> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return self.err("stack underflow");
        }
        self.stack
            .pop()
            .map_or_else(|| self.err("stack underflow"), Ok)
    }

    fn top(&mut self) -> Result<&mut Value> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return self.err("stack underflow");
        }
        let at = self.at;
        self.stack.last_mut().ok_or(PickleError {
            offset: at,
            message: "stack underflow".into(),
        })
    }

    fn pop_mark(&mut self) -> Result<Vec<Value>> {
        let Some(mark) = self.marks.pop() else {
            return self.err("no MARK on the stack");
        };
        Ok(self.stack.split_off(mark))
    }

    fn memo_put(&mut self, index: usize) -> Result<()> {
        // Each memo slot is written by an opcode, so an index past the file's length is bogus.
        if index > self.data.len() {
            return self.err(format!("memo index {index} is too large"));
        }
        let v = self.top()?.clone();
        self.memo.insert(index, v);
        self.memo_len = self.memo_len.max(index + 1);
        Ok(())
    }

    /// Count a copied value against the copy budget.
    fn charge(&mut self, v: &Value) -> Result<()> {
        let w = weight(v, self.copy_budget);
        if w >= self.copy_budget {
            return self.err("references expand beyond any plausible size");
        }
        self.copy_budget -= w;
        Ok(())
    }

    fn memo_get(&mut self, index: usize) -> Result<()> {
        match self.memo.get(&index).cloned() {
            Some(v) => {
                self.charge(&v)?;
                self.push(v);
                Ok(())
            }
            None if self.sink.is_some() && index < self.memo_checked => self.err(format!(
                "memo index {index} refers back to a value of an item already streamed: this file needs a whole read"
            )),
            None => self.err(format!("memo index {index} was never stored")),
        }
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<()> {
        if items.len() % 2 != 0 {
            return self.err("SETITEMS with an odd number of items");
        }
        let at = self.at;
        match self.top()? {
            Value::Dict(d) => {
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    if let Some(slot) = d.iter_mut().find(|(old, _)| *old == k) {
                        slot.1 = v;
                    } else {
                        d.push((k, v));
                    }
                }
                Ok(())
            }
            other => Err(PickleError {
                offset: at,
                message: format!("SETITEM on a {}", other.kind()),
            }),
        }
    }

    /// Whether the list on top of the stack is the streamed one: directly above its key.
    fn appending_to_sink(&self) -> bool {
        let Some((key, _)) = &self.sink else {
            return false;
        };
        let n = self.stack.len();
        n >= 2
            && matches!(self.stack[n - 1], Value::List(_))
            && matches!(&self.stack[n - 2], Value::Str(k) if &**k == *key)
    }

    fn append(&mut self, items: Vec<Value>) -> Result<()> {
        if self.appending_to_sink() {
            let at = self.at;
            if let Some((_, sink)) = &mut self.sink {
                for item in items {
                    sink(self.streamed, item).map_err(|message| PickleError {
                        offset: at,
                        message,
                    })?;
                    self.streamed += 1;
                }
            }
            let checked = self.memo_checked;
            self.memo
                .retain(|&i, v| i < checked || kept_after_streaming(v));
            self.memo_checked = self.memo_len;
            return Ok(());
        }
        let at = self.at;
        match self.top()? {
            Value::List(l) => {
                l.extend(items);
                Ok(())
            }
            Value::Set(l) => {
                l.extend(items);
                Ok(())
            }
            other => Err(PickleError {
                offset: at,
                message: format!("APPEND on a {}", other.kind()),
            }),
        }
    }

    fn run(&mut self) -> Result<Value> {
        loop {
            self.at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    // PROTO
                    let p = self.u8()?;
                    if p > 5 {
                        return self.err(format!("pickle protocol {p} is not supported (0 to 5)"));
                    }
                }
                0x95 => {
                    // FRAME: a length hint; the bytes follow inline.
                    self.u64()?;
                }
                b'.' => {
                    // STOP
                    let v = self.pop()?;
                    if !self.marks.is_empty() {
                        return self.err("STOP inside an open MARK");
                    }
                    return Ok(v);
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?.clone();
                    self.charge(&v)?;
                    self.push(v);
                }
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                b'J' => {
                    let b = self.take(4)?;
                    self.push(Value::Int(
                        i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64
                    ));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(v as i64));
                }
                b'M' => {
                    let v = self.u16()?;
                    self.push(Value::Int(v as i64));
                }
                0x8a => {
                    // LONG1
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    self.push(long_value(b));
                }
                0x8b => {
                    // LONG4
                    let n = self.u32()? as usize;
                    let b = self.take(n)?;
                    self.push(long_value(b));
                }
                b'I' => {
                    let s = self.line()?;
                    let v = match s {
                        "00" => Value::Bool(false),
                        "01" => Value::Bool(true),
                        _ => Value::Int(
                            s.trim()
                                .parse()
                                .or_else(|_| self.err(format!("bad INT `{s}`")))?,
                        ),
                    };
                    self.push(v);
                }
                b'L' => {
                    let s = self.line()?.trim_end_matches('L');
                    let v = s
                        .parse()
                        .map(Value::Int)
                        .unwrap_or(Value::Float(s.parse().unwrap_or(f64::NAN)));
                    self.push(v);
                }
                b'G' => {
                    let v = f64::from_be_bytes(arr8(self.take(8)?));
                    self.push(Value::Float(v));
                }
                b'F' => {
                    let s = self.line()?;
                    let v = s
                        .trim()
                        .parse()
                        .or_else(|_| self.err(format!("bad FLOAT `{s}`")))?;
                    self.push(Value::Float(v));
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    let v = self.utf8(b)?;
                    self.push(v);
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let b = self.take(n)?;
                    let v = self.utf8(b)?;
                    self.push(v);
                }
                0x8d => {
                    let n = self.len64()?;
                    let b = self.take(n)?;
                    let v = self.utf8(b)?;
                    self.push(v);
                }
                b'V' => {
                    let s = self.line()?;
                    self.push(Value::Str(Rc::from(s)));
                }
                b'U' => {
                    // SHORT_BINSTRING (Python 2 str): kept as bytes.
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(Rc::new(b)));
                }
                b'T' => {
                    let n = self.u32()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(Rc::new(b)));
                }
                b'C' => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(Rc::new(b)));
                }
                b'B' => {
                    let n = self.u32()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(Rc::new(b)));
                }
                0x8e | 0x96 => {
                    // BINBYTES8, BYTEARRAY8
                    let n = self.len64()?;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(Rc::new(b)));
                }
                b'}' => self.push(Value::Dict(Vec::new())),
                b']' => self.push(Value::List(Vec::new())),
                b')' => self.push(Value::Tuple(Vec::new())),
                0x8f => self.push(Value::Set(Vec::new())),
                b'd' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Dict(Vec::new()));
                    self.set_items(items)?;
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(items));
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Tuple(items));
                }
                0x91 => {
                    // FROZENSET
                    let items = self.pop_mark()?;
                    self.push(Value::Set(items));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.push(Value::Tuple(items));
                }
                b'a' => {
                    let v = self.pop()?;
                    self.append(vec![v])?;
                }
                b'e' | 0x90 => {
                    // APPENDS, ADDITEMS
                    let items = self.pop_mark()?;
                    self.append(items)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?;
                }
                0x94 => {
                    // MEMOIZE
                    let index = self.memo_len;
                    self.memo_put(index)?;
                }
                b'q' => {
                    let i = self.u8()? as usize;
                    self.memo_put(i)?;
                }
                b'r' => {
                    let i = self.u32()? as usize;
                    self.memo_put(i)?;
                }
                b'p' => {
                    let i = self.line_index("PUT")?;
                    self.memo_put(i)?;
                }
                b'h' => {
                    let i = self.u8()? as usize;
                    self.memo_get(i)?;
                }
                b'j' => {
                    let i = self.u32()? as usize;
                    self.memo_get(i)?;
                }
                b'g' => {
                    let i = self.line_index("GET")?;
                    self.memo_get(i)?;
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.push(Value::Global(Rc::from(module), Rc::from(name)));
                }
                0x93 => {
                    // STACK_GLOBAL
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => self.push(Value::Global(m, n)),
                        _ => return self.err("STACK_GLOBAL needs two strings"),
                    }
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let v = self.call(callable, args)?;
                    self.push(v);
                }
                0x81 => {
                    // NEWOBJ
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    self.push(Value::Call(Box::new(cls), Box::new(args)));
                }
                0x92 => {
                    // NEWOBJ_EX
                    let kwargs = self.pop()?;
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    self.push(Value::Call(
                        Box::new(cls),
                        Box::new(Value::Tuple(vec![args, kwargs])),
                    ));
                }
                b'b' => {
                    let state = self.pop()?;
                    let obj = self.pop()?;
                    let v = match obj {
                        // An OrderedDict (or dict) restored with state items.
                        Value::Dict(mut d) => {
                            if let Value::Dict(extra) = state {
                                d.extend(extra);
                            }
                            Value::Dict(d)
                        }
                        other => Value::Build(Box::new(other), Box::new(state)),
                    };
                    self.push(v);
                }
                b'Q' => {
                    let pid = self.pop()?;
                    if !self.legacy {
                        return self.err("persistent id outside a torch storage");
                    }
                    self.push(Value::PersId(Box::new(pid)));
                }
                b'P' => return self.err("text persistent ids are not supported"),
                0x97 => return self.err("out-of-band buffers (NEXT_BUFFER) are not supported"),
                0x98 => {} // READONLY_BUFFER: no-op on an in-band buffer
                b'i' | b'o' => return self.err("protocol-0 INST/OBJ opcodes are not supported"),
                0x82..=0x84 => return self.err("EXT opcodes are not supported"),
                other => return self.err(format!("unknown opcode 0x{other:02x}")),
            }
        }
    }

    /// `REDUCE`: interpret the release's three callables, keep any other call as a value.
    fn call(&self, callable: Value, args: Value) -> Result<Value> {
        let Value::Global(module, name) = &callable else {
            return Ok(Value::Call(Box::new(callable), Box::new(args)));
        };
        let args_items = match &args {
            Value::Tuple(a) => a.as_slice(),
            _ => {
                return self.err(format!(
                    "{module}.{name} called with a {} for arguments",
                    args.kind()
                ));
            }
        };
        match (&**module, &**name) {
            ("torch.storage", "_load_from_bytes") => match args_items {
                [Value::Bytes(b)] => {
                    load_legacy_storage(b)
                        .map(Value::Storage)
                        .map_err(|e| PickleError {
                            offset: self.at,
                            message: format!(
                                "in the storage bytes (at their byte {}): {}",
                                e.offset, e.message
                            ),
                        })
                }
                _ => self.err("torch.storage._load_from_bytes expects one bytes argument"),
            },
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                rebuild_tensor(args_items)
                    .map(Value::Tensor)
                    .or_else(|m| self.err(m))
            }
            ("collections", "OrderedDict") if args_items.is_empty() => Ok(Value::Dict(Vec::new())),
            _ => Ok(Value::Call(Box::new(callable), Box::new(args))),
        }
    }
}

/// Nodes in `v`, counted up to `limit`.
fn weight(v: &Value, limit: usize) -> usize {
    let mut n = 1;
    let mut stack = vec![v];
    while let Some(v) = stack.pop() {
        if n >= limit {
            return limit;
        }
        match v {
            Value::List(items) | Value::Tuple(items) | Value::Set(items) => {
                n += items.len();
                stack.extend(items.iter());
            }
            Value::Dict(items) => {
                n += 2 * items.len();
                for (k, v) in items {
                    stack.push(k);
                    stack.push(v);
                }
            }
            Value::Call(a, b) | Value::Build(a, b) => {
                n += 2;
                stack.push(a);
                stack.push(b);
            }
            Value::PersId(a) => {
                n += 1;
                stack.push(a);
            }
            _ => {}
        }
    }
    n
}

/// A little-endian two's complement integer (LONG1 / LONG4); beyond 64 bits, kept as bytes.
fn long_value(b: &[u8]) -> Value {
    if b.is_empty() {
        return Value::Int(0);
    }
    if b.len() > 8 {
        return Value::Bytes(Rc::new(b.to_vec()));
    }
    let negative = b[b.len() - 1] & 0x80 != 0;
    let mut buf = [if negative { 0xff } else { 0 }; 8];
    buf[..b.len()].copy_from_slice(b);
    Value::Int(i64::from_le_bytes(buf))
}

fn as_usize(v: &Value, what: &str) -> std::result::Result<usize, String> {
    match v {
        Value::Int(i) if *i >= 0 => Ok(*i as usize),
        other => Err(format!(
            "{what}: expected a non-negative int, found {}",
            describe(other)
        )),
    }
}

fn describe(v: &Value) -> String {
    match v {
        Value::Int(i) => format!("int {i}"),
        other => other.kind().to_string(),
    }
}

fn usize_tuple(v: &Value, what: &str) -> std::result::Result<Vec<usize>, String> {
    match v {
        Value::Tuple(items) | Value::List(items) => {
            items.iter().map(|i| as_usize(i, what)).collect()
        }
        other => Err(format!("{what}: expected a tuple, found {}", other.kind())),
    }
}

/// `_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, hooks[, meta])`.
fn rebuild_tensor(args: &[Value]) -> std::result::Result<PickledTensor, String> {
    let [storage, offset, size, stride, ..] = args else {
        return Err(format!(
            "_rebuild_tensor_v2 expects at least 4 arguments, found {}",
            args.len()
        ));
    };
    let Value::Storage(storage) = storage else {
        return Err(format!(
            "_rebuild_tensor_v2: expected a storage, found {}",
            storage.kind()
        ));
    };
    let offset = as_usize(offset, "storage offset")?;
    let shape = usize_tuple(size, "tensor size")?;
    let stride = usize_tuple(stride, "tensor stride")?;
    if shape.len() != stride.len() {
        return Err(format!(
            "tensor size {shape:?} and stride {stride:?} differ in rank"
        ));
    }
    let es = storage.dtype.size();
    let elements = storage.bytes.len() / es;
    let numel = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("tensor size overflows")?;
    if numel == 0 {
        return Ok(PickledTensor {
            dtype: storage.dtype,
            shape,
            bytes: Rc::new(Vec::new()),
        });
    }
    // The furthest element the view reaches must lie inside the storage.
    let mut last = offset;
    for (&d, &s) in shape.iter().zip(&stride) {
        last = (d - 1)
            .checked_mul(s)
            .and_then(|x| x.checked_add(last))
            .ok_or("tensor view overflows")?;
    }
    if last >= elements {
        return Err(format!(
            "tensor of size {shape:?}, stride {stride:?}, offset {offset} reaches element {last} of a storage of {elements}"
        ));
    }
    let mut bytes = Vec::with_capacity(numel * es);
    let contiguous = {
        let mut expect = 1;
        let mut ok = true;
        for (&d, &s) in shape.iter().zip(&stride).rev() {
            if d > 1 && s != expect {
                ok = false;
            }
            expect *= d;
        }
        ok
    };
    if contiguous {
        bytes.extend_from_slice(&storage.bytes[offset * es..(offset + numel) * es]);
    } else {
        let mut index = vec![0usize; shape.len()];
        for _ in 0..numel {
            let e = offset + index.iter().zip(&stride).map(|(i, s)| i * s).sum::<usize>();
            bytes.extend_from_slice(&storage.bytes[e * es..(e + 1) * es]);
            for k in (0..shape.len()).rev() {
                index[k] += 1;
                if index[k] < shape[k] {
                    break;
                }
                index[k] = 0;
            }
        }
    }
    Ok(PickledTensor {
        dtype: storage.dtype,
        shape,
        bytes: Rc::new(bytes),
    })
}

/// A legacy-format `torch.save` of one storage: magic, protocol, system info, the storage's
/// persistent id, the list of storage keys, then per key an i64 element count and the bytes.
fn load_legacy_storage(b: &[u8]) -> Result<Storage> {
    let bad = |offset: usize, message: String| PickleError { offset, message };
    let (magic, mut pos) = read(b)?;
    let expected = 0x1950a86a20f9469cfc6c_u128.to_le_bytes();
    if !matches!(&magic, Value::Bytes(m) if m.as_slice() == &expected[..10]) {
        return Err(bad(0, "not a legacy torch.save: wrong magic number".into()));
    }
    let (protocol, used) = read(&b[pos..]).map_err(|e| shift(e, pos))?;
    if protocol != Value::Int(1001) {
        return Err(bad(
            pos,
            format!("legacy torch.save protocol {protocol:?}, expected 1001"),
        ));
    }
    pos += used;
    let (sys_info, used) = read(&b[pos..]).map_err(|e| shift(e, pos))?;
    if let Some(Value::Bool(false)) = sys_info.get("little_endian") {
        return Err(bad(pos, "big-endian torch files are not supported".into()));
    }
    pos += used;
    let mut m = Machine::new(&b[pos..], true);
    let obj = m.run().map_err(|e| shift(e, pos))?;
    pos += m.pos;
    let (keys, used) = read(&b[pos..]).map_err(|e| shift(e, pos))?;
    pos += used;
    let Value::PersId(pid) = obj else {
        return Err(bad(
            pos,
            format!("expected one storage, found a {}", obj.kind()),
        ));
    };
    let (dtype, key, numel) = match pid.items() {
        Some(
            [
                Value::Str(tag),
                Value::Global(_, class),
                Value::Str(key),
                _location,
                numel,
                view,
            ],
        ) if &**tag == "storage" => {
            if *view != Value::None {
                return Err(bad(pos, "storage views are not supported".into()));
            }
            let dtype = DType::from_storage_class(class)
                .ok_or_else(|| bad(pos, format!("storage type `{class}` is not supported")))?;
            (
                dtype,
                key.clone(),
                as_usize(numel, "storage size").map_err(|e| bad(pos, e))?,
            )
        }
        _ => return Err(bad(pos, "malformed storage persistent id".into())),
    };
    match keys.items() {
        Some([Value::Str(k)]) if *k == key => {}
        _ => {
            return Err(bad(
                pos,
                "storage key list does not match the storage".into(),
            ));
        }
    }
    let head = b
        .get(pos..pos + 8)
        .ok_or_else(|| bad(pos, "truncated before the storage size".into()))?;
    let count = u64::from_le_bytes(arr8(head));
    pos += 8;
    if count != numel as u64 {
        return Err(bad(
            pos,
            format!("storage holds {count} elements, its header says {numel}"),
        ));
    }
    let nbytes = numel
        .checked_mul(dtype.size())
        .ok_or_else(|| bad(pos, "storage size overflows".into()))?;
    let data = b.get(pos..pos + nbytes).ok_or_else(|| {
        bad(
            pos,
            format!(
                "truncated storage: {nbytes} bytes expected, {} remain",
                b.len().saturating_sub(pos)
            ),
        )
    })?;
    if pos + nbytes != b.len() {
        return Err(bad(pos + nbytes, "bytes after the storage data".into()));
    }
    Ok(Storage {
        dtype,
        bytes: Rc::new(data.to_vec()),
    })
}

fn shift(e: PickleError, by: usize) -> PickleError {
    PickleError {
        offset: e.offset + by,
        message: e.message,
    }
}
