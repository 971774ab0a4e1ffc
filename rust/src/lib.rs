//! gearcap: acceleration capacity and optimal gear ratios of geared robotic mechanisms
//! (Chen & Tsai, the generalized principle of inertia match).
//!
//! The kernels are plain Rust over nalgebra matrices and slices, testable with `cargo test`; the
//! Python binding is a thin layer in `python_api`, compiled only with the `python` feature.

// `!(x > 0.0)` is deliberate throughout: unlike `x <= 0.0` it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Index loops over small matrices read like the formulas they implement.
#![allow(clippy::needless_range_loop)]

pub mod broadcast;
pub mod capacity;
pub mod dispatch;
pub mod error;
pub mod fdlog;
pub mod linalg;
pub mod mechanism;
pub mod optimize;
pub mod patterns;
pub mod pool;
pub mod shapes;
#[cfg(test)]
mod test_rng;

#[cfg(feature = "python")]
mod python_api;

pub use error::{Error, ErrorKind, Result};
