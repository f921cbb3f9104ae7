//! The core's one error enum as one Python exception tree, created under `koopfast._core` (so
//! that exceptions pickle across processes), and the wrapper that runs core work without the GIL
//! and turns a panic into an exception.

use std::panic::{catch_unwind, AssertUnwindSafe};

use koopfast::KoopError;
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

create_exception!(
    koopfast._core,
    KoopfastError,
    PyValueError,
    "Base class of koopfast's errors (a ValueError)."
);
create_exception!(
    koopfast._core,
    ShapeError,
    KoopfastError,
    "An array has the wrong shape."
);
create_exception!(
    koopfast._core,
    NonFiniteError,
    KoopfastError,
    "An input or a result has NaN or infinite values."
);
create_exception!(
    koopfast._core,
    NotEnoughDataError,
    KoopfastError,
    "Too few snapshots or pairs."
);
create_exception!(
    koopfast._core,
    NearRepeatedEigenvaluesError,
    KoopfastError,
    "Eigenvalues too close for the modal formulas."
);
create_exception!(
    koopfast._core,
    NumericalError,
    KoopfastError,
    "A numerical routine failed."
);
create_exception!(
    koopfast._core,
    UnsupportedError,
    KoopfastError,
    "No estimator of the requested kind exists for this dictionary and noise model."
);
create_exception!(
    koopfast._core,
    ResourceLimitError,
    KoopfastError,
    "A computation would exceed the configured memory limit."
);

pub fn to_py(e: KoopError) -> PyErr {
    let msg = e.to_string();
    match e {
        KoopError::Shape(_) => ShapeError::new_err(msg),
        KoopError::NonFinite(_) => NonFiniteError::new_err(msg),
        KoopError::NotEnoughData(_) => NotEnoughDataError::new_err(msg),
        KoopError::InvalidArgument(_) => KoopfastError::new_err(msg),
        KoopError::NearRepeatedEigenvalues(_) => NearRepeatedEigenvaluesError::new_err(msg),
        KoopError::Numerical(_) => NumericalError::new_err(msg),
        KoopError::Unsupported(_) => UnsupportedError::new_err(msg),
        KoopError::ResourceLimit(_) => ResourceLimitError::new_err(msg),
    }
}

fn panic_message(p: Box<dyn std::any::Any + Send>) -> PyErr {
    let what = p
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default();
    KoopfastError::new_err(format!(
        "internal error in the Rust core (please report): {what}"
    ))
}

/// Runs core work without the GIL; a panic becomes a `KoopfastError`, never a crash.
pub fn run<T: Send, F: Send + FnOnce() -> koopfast::Result<T>>(
    py: Python<'_>,
    f: F,
) -> PyResult<T> {
    py.detach(|| catch_unwind(AssertUnwindSafe(f)))
        .map_err(panic_message)?
        .map_err(to_py)
}

/// The same for per-step work that is too short to be worth releasing the GIL.
pub fn run_held<T, F: FnOnce() -> koopfast::Result<T>>(f: F) -> PyResult<T> {
    catch_unwind(AssertUnwindSafe(f))
        .map_err(panic_message)?
        .map_err(to_py)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("KoopfastError", py.get_type::<KoopfastError>())?;
    m.add("ShapeError", py.get_type::<ShapeError>())?;
    m.add("NonFiniteError", py.get_type::<NonFiniteError>())?;
    m.add("NotEnoughDataError", py.get_type::<NotEnoughDataError>())?;
    m.add(
        "NearRepeatedEigenvaluesError",
        py.get_type::<NearRepeatedEigenvaluesError>(),
    )?;
    m.add("NumericalError", py.get_type::<NumericalError>())?;
    m.add("UnsupportedError", py.get_type::<UnsupportedError>())?;
    m.add("ResourceLimitError", py.get_type::<ResourceLimitError>())?;
    Ok(())
}
