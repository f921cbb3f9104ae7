//! koopfast core: EDMD with control (EDMDc) on faer, and the first/second-order sensitivity of the
//! Koopman operator, its spectrum and its predictions to noise in the training data.
//!
//! Conventions (see method.md): snapshots are rows, `z = [x, u]`, `Psi(z)` is a row of length `Q`,
//! `G = PsiX^T PsiX / M`, `A = PsiX^T PsiY / M`, `K = pinv(G) A`, prediction `Psi(z) K B`.

// Numerical kernels index several arrays in lockstep; iterator chains would hide the math.
#![allow(clippy::needless_range_loop)]

pub mod control;
pub mod data;
pub mod deconvolution;
pub mod dictionary;
pub mod edmd;
pub mod eigen_sensitivity;
pub mod error;
pub mod features;
pub mod guard;
pub mod identity;
pub mod linalg;
pub mod model;
pub mod noise;
pub mod noise_estimate;
pub mod noise_sensitivity;
pub mod online;
pub mod schedule;
pub mod sensitivity;
pub mod spectrum;
#[cfg(test)]
mod testing;
pub mod trust;
pub mod vmath;

pub use error::{KoopError, Result};
