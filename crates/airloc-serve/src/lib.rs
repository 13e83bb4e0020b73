#![warn(missing_docs)]
//! `airloc serve`: AirLoc relocalization as a long-running HTTP service. Databases and weights
//! load once; queries are micro-batched; rooms are given images or deleted while it runs,
//! each update written to its database file atomically before it is answered.
//!
//! - [`api`]: the JSON of requests and answers, checked field by field;
//! - [`store`]: the databases in memory and on disk;
//! - [`batch`]: the bounded queue and the batch workers;
//! - [`service`]: the routes, limits, token and graceful shutdown;
//! - [`metrics`]: Prometheus text for `GET /metrics`;
//! - [`client`]: a minimal HTTP/1.1 client over one connection, and [`load`]: the load
//!   generator of `airloc bench serve`.

pub mod api;
pub mod batch;
pub mod client;
pub mod load;
pub mod metrics;
pub mod service;
pub mod store;

pub use batch::BatchOptions;
pub use service::{ServeOptions, Service, router, run, serve};
