#![warn(missing_docs)]
//! Reloc110 as the release distributes it, read in pure Rust (REFERENCE.md section 6).
//!
//! - [`pickle`]: a defensive pickle reader for the release's `.pkl` files (torch tensors inside);
//! - [`reloc`]: the on-disk layout, `points/<id>.pkl` + `<id>_instance-seg.png` and `data/<scene>.pkl`;
//! - [`assemble`]: databases (first K images per room) and queries (one image or a pair);
//! - [`scene`]: a whole scene in memory and its native cache (one safetensors file);
//! - [`dataset`]: a dataset root opened once: its scenes, each loaded from the cache or the layout;
//! - [`synth`]: the deterministic synthetic Reloc-like world, the embedded default;
//! - [`features`]: the 12 geometric features of an object (pure f64 arithmetic);
//! - [`atomic`]: writing files through a temporary file and a rename;
//! - [`photo`]: photos for SuperPoint (grey as the release decodes them), their masks, and
//!   keypoints written as the release's `points/<id>.pkl`;
//! - [`pickle_write`]: pickles written as the release's preprocessing writes them;
//! - [`layout`] and [`keypoints`]: how much a world's layouts and keypoints carry, measured
//!   without learning (`airloc dataset stats`);
//! - [`error`]: [`DataError`], naming the file, the field and what was expected;
//!
//! No deep-learning stack: the model crate builds on this one.

pub mod assemble;
pub mod atomic;
pub mod dataset;
pub mod error;
pub mod features;
pub mod keypoints;
pub mod layout;
pub mod photo;
pub mod pickle;
pub mod pickle_write;
pub mod reloc;
pub mod scene;
pub mod synth;

pub use dataset::Dataset;
pub use error::{DataError, Result};
pub use features::{FeatureError, GEOMETRIC_FEATURES, geometric_features};
