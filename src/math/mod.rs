//! Pure, synchronous maths of codemerge: the pinned PRNG, projections, ridge leverage scores,
//! selection strategies, dtype conversion and the per-element merge kernels.
//!
//! This module never imports axum, tokio or sled, nor the crate's `http`, `codebook` or `store`:
//! it is called by the domain layer with plain slices and returns plain values or a
//! [`MathError`]. The runtime choice of instruction set for its kernels is `simd`.

pub mod dtype;
pub mod incremental;
pub mod leverage;
pub mod merge;
pub mod projection;
pub mod rng;
pub mod select;
mod simd;

use thiserror::Error;

/// Everything that can go wrong in the maths. Messages name the offending parameter and say
/// what would be accepted, because most of them end up in a 4xx body.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MathError {
    /// Two slices that must agree in length do not.
    #[error("{what}: expected {expected} values, got {actual}")]
    LengthMismatch {
        what: &'static str,
        expected: usize,
        actual: usize,
    },
    /// A parameter is outside its accepted range.
    #[error("invalid {name} = {value}: {expected}")]
    InvalidParameter {
        name: &'static str,
        value: String,
        expected: &'static str,
    },
    /// The dense Gaussian projection matrix would exceed the configured memory cap.
    #[error(
        "a gaussian projection of {fingerprint_dim} x {feature_dim} needs {bytes} bytes, over the \
         cap of {max_bytes} bytes (max_matrix_bytes); use projection \"srht\", which stores no \
         matrix, or raise the cap"
    )]
    MatrixTooLarge {
        fingerprint_dim: usize,
        feature_dim: usize,
        bytes: usize,
        max_bytes: usize,
    },
    /// Cholesky failed: with lambda > 0 this only happens through overflow or non-finite input.
    #[error(
        "the regularised matrix Z^T Z / c + lambda I is not numerically positive definite \
         (lambda = {lambda}); check the fingerprints for huge or non-finite values, or increase lambda"
    )]
    NotPositiveDefinite { lambda: f64 },
    /// `ties` was asked for without a base checkpoint.
    #[error(
        "the ties merge needs a base checkpoint (theta_0); set the codebook's base or use \
         method sign_consistent or linear"
    )]
    MissingBase,
    /// A value that must be finite is NaN or infinite.
    #[error("{what} contains a NaN or infinite value at index {index}")]
    NonFinite { what: &'static str, index: usize },
    /// A streaming helper was used out of order (a programming error in the caller).
    #[error("{0}")]
    Protocol(&'static str),
}
