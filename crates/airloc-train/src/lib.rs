#![warn(missing_docs)]
//! Training AirLoc (paper Sec. III-C; REFERENCE.md section 4): the geometry module with the
//! room-matching loss, the object encoders with the object-matching loss, NetVLAD's k-means
//! initialisation without the release's weights.
//!
//! - [`run`]: the one training loop (seeded epochs, resume, checkpoints, log, plot, progress)
//!   and the [`run::Task`] each trainer plugs into it;
//! - [`geometry`]: the geometry module's task, [`geometry::train_geometry`];
//! - [`engine`]: the seam between the geometry module's training engines, chosen once;
//! - [`host`]: the geometry module's step on the host engine (CPU backends), same results;
//! - [`objects`]: the object encoders' task (GCN, NetVLAD), [`objects::train_objects`];
//! - [`config`]: both configurations (`configs/train_*.toml`);
//! - [`data`]: training rooms, queries and image pairs, features precomputed once;
//! - [`adam`]: Adam as torch computes it, with resumable moments;
//! - [`kmeans`]: NetVLAD's centroids from database descriptors;
//! - `workload` (feature `bench`): the training-step benchmark.

pub mod adam;
pub mod config;
pub mod data;
pub mod engine;
pub mod error;
pub mod geometry;
pub mod host;
pub mod kmeans;
pub mod objects;
pub mod run;
#[cfg(feature = "bench")]
pub mod workload;

pub use error::{Result, TrainError};
