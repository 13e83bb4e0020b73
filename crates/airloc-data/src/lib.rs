//! Reloc110 as the release distributes it, read in pure Rust (REFERENCE.md section 6).
//!
//! - [`pickle`]: a defensive pickle reader for the release's `.pkl` files (torch tensors inside);
//! - [`reloc`]: the on-disk layout, `points/<id>.pkl` + `<id>_instance-seg.png` and `data/<scene>.pkl`;
//! - [`assemble`]: databases (first K images per room) and queries (one image or a pair);
//! - [`scene`]: a whole scene in memory and its native cache (one safetensors file);
//! - [`synth`]: the deterministic synthetic Reloc-like world, the embedded default.

pub mod assemble;
pub mod error;
pub mod photo;
pub mod pickle;
pub mod pickle_write;
pub mod reloc;
pub mod scene;
pub mod synth;

pub use error::{DataError, Result};
