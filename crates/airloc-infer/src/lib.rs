#![warn(missing_docs)]
//! AirLoc relocalization (Aryan et al., 2023): room databases built once, queries answered by
//! appearance with geometry where appearance is ambiguous, and the paper's evaluation.
//!
//! - [`encoders`]: the networks on one device, with fingerprints of their weights;
//! - [`places`]: database rooms and queries encoded (NetVLAD objects, features, extras);
//! - [`database`]: [`RoomDatabase`] (K images per room; saved and loaded) and `QuerySet`;
//! - [`matching`]: appearance and geometry scores, the ensemble (REFERENCE.md section 7);
//! - [`methods`]: AirLoc and the baselines of Tables I and II, each method's facts in one table;
//! - [`score`]: the one scoring path (raw scores, geometry where asked, a decision per
//!   ensemble) under [`eval`] (the tables) and [`locate`](mod@locate) (queries from a saved database);
//! - [`confidence`]: how sure an answer is and the `room` / `unknown` verdict, fitted on
//!   validation buildings ([`Calibration`]);
//! - [`pr`]: precision-recall, PR-AUC, F1;
//! - [`plot`]: PR curves and training curves as PNG;
//! - [`extract`]: SuperPoint keypoints of photos, and the objects of a photo with its mask;
//! - [`explain`]: the picture of an answer's matches (`locate --explain`);
//! - [`paper`]: the paper's published accuracies, the yardstick beside every table;
//! - [`stats`]: Wilson's interval for an accuracy and the paired interval of a difference;
//! - [`threads`]: independent jobs on worker threads, results in job order;
//! - [`error`]: [`InferError`], naming the file and the field;
//! - `workload` (feature `bench`): the benchmark workloads of `cargo bench` and `airloc bench`.

pub mod confidence;
pub mod database;
pub mod encoders;
pub mod error;
pub mod eval;
pub mod explain;
pub mod extract;
mod kernel;
pub mod locate;
pub mod matching;
pub mod methods;
pub mod paper;
pub mod places;
pub mod plot;
pub mod pr;
pub mod score;
pub mod stats;
pub mod threads;
#[cfg(any(test, feature = "bench"))]
pub mod workload;

pub use confidence::{Calibration, Verdict, Verdicts};
pub use database::{RoomDatabase, SceneDatabase};
pub use encoders::{Encoders, Fingerprints};
pub use error::{InferError, Result};
pub use eval::{EvalOptions, Report, Scope, evaluate, evaluate_scenes};
pub use locate::{Located, Query, locate, locate_batch};
pub use matching::Ensemble;
pub use methods::Method;
