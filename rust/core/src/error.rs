//! The one error type of the core. The binding maps every variant to a Python exception
//! (a `ValueError` subclass), so each message names the argument at fault.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum KoopError {
    /// An array has the wrong shape; the message names the argument and the expected shape.
    Shape(String),
    /// NaN or infinity in an input argument.
    NonFinite(String),
    /// Not enough data (e.g. no trajectory with at least two snapshots).
    NotEnoughData(String),
    /// An option or hyperparameter is out of range or unknown.
    InvalidArgument(String),
    /// Eigenvalues too close for the modal (eigen-sensitivity) formulas.
    NearRepeatedEigenvalues(String),
    /// A numerical routine failed to converge or produced non-finite output.
    Numerical(String),
    /// No estimator of the requested kind exists for this dictionary and noise model (e.g. no
    /// unbiased estimator of a thin-plate spline); callers may fall back to another estimator.
    Unsupported(String),
    /// A computation would need more memory (or work) than the configured limit allows; the
    /// message names the size, the parameter that causes it and the limit.
    ResourceLimit(String),
}

impl fmt::Display for KoopError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KoopError::Shape(m) => write!(f, "shape error: {m}"),
            KoopError::NonFinite(m) => write!(f, "non-finite input: {m}"),
            KoopError::NotEnoughData(m) => write!(f, "not enough data: {m}"),
            KoopError::InvalidArgument(m) => write!(f, "invalid argument: {m}"),
            KoopError::NearRepeatedEigenvalues(m) => write!(f, "near-repeated eigenvalues: {m}"),
            KoopError::Numerical(m) => write!(f, "numerical failure: {m}"),
            KoopError::Unsupported(m) => write!(f, "unsupported: {m}"),
            KoopError::ResourceLimit(m) => write!(f, "resource limit: {m}"),
        }
    }
}

impl std::error::Error for KoopError {}

pub type Result<T> = std::result::Result<T, KoopError>;

/// Fails with `NonFinite` naming `what` if any value is NaN or infinite.
pub fn check_finite(what: &str, values: impl IntoIterator<Item = f64>) -> Result<()> {
    for (i, v) in values.into_iter().enumerate() {
        if !v.is_finite() {
            return Err(KoopError::NonFinite(format!(
                "{what} has a NaN or infinite value at flat index {i}"
            )));
        }
    }
    Ok(())
}
