//! No code: this crate only asks for dependency features (see its manifest), so that
//! `cargo test --workspace` and `cargo build -p airloc-cli` build every shared crate alike.
