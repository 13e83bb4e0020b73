//! Training AirLoc's geometry module (paper Sec. III-C; REFERENCE.md section 4) and
//! initialising NetVLAD without the release's weights.
//!
//! - [`adam`]: Adam as torch computes it, with resumable moments;
//! - [`config`]: the training configuration (`configs/train_geometry.toml`);
//! - [`data`]: training rooms and queries, features precomputed once;
//! - [`training`]: epochs, validation, checkpoints, resume, logs and plots;
//! - [`kmeans`]: NetVLAD's centroids from database descriptors.

pub mod adam;
pub mod config;
pub mod data;
pub mod error;
pub mod kmeans;
pub mod objects;
pub mod training;

pub use error::{Result, TrainError};
