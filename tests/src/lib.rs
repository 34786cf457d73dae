//! Support for the end-to-end tests (tests/tests/) and the benchmark report: the plots
//! that `bench-report` and the MMA benchmark draw (the pipeline library does not link
//! plotters; only this crate does), and where `../shared` is.

pub mod graph_index;
pub mod plot;
mod shared_dir;

pub use shared_dir::shared_dir;
