//! Thin pyo3 bindings of the koopfast core: borrow numpy arrays, release the GIL around real
//! work, map the core's one error enum to Python exceptions, wrap each core object in one
//! immutable Python class. No math lives here.

mod control;
mod convert;
mod deconvolution;
mod dictionary;
mod errors;
mod model;
mod noise;
mod noise_estimate;
mod sensitivity;
mod shared;
mod spec;

use pyo3::prelude::*;

// Names the control binding uses.
pub(crate) use convert::slice2;
pub(crate) use dictionary::PyDictionary;
pub(crate) use errors::{run, to_py, ShapeError};

/// Sets the process-wide memory limit of the core: bytes, or a size such as "8G" or "unlimited".
#[pyfunction]
fn set_memory_limit(limit: &Bound<'_, PyAny>) -> PyResult<()> {
    let type_error = || {
        pyo3::exceptions::PyTypeError::new_err(format!(
            "the memory limit must be a positive integer of bytes or a size string such as '8G', got {}",
            limit.repr().map_or_else(|_| "?".into(), |r| r.to_string())
        ))
    };
    let bytes = if let Ok(s) = limit.extract::<String>() {
        koopfast::guard::parse_memory_size(&s).map_err(to_py)?
    } else if limit.is_instance_of::<pyo3::types::PyBool>() {
        return Err(type_error());
    } else {
        // Python and numpy integers (anything with __index__); no float.
        let n = limit.call_method0("__index__").map_err(|_| type_error())?;
        if n.lt(1)? {
            return Err(errors::KoopfastError::new_err(format!(
                "the memory limit must be a positive number of bytes, got {n}"
            )));
        }
        // Beyond the address space: no limit (as the string 'unlimited').
        n.extract::<usize>().unwrap_or(usize::MAX)
    };
    koopfast::guard::set_memory_limit(bytes).map_err(to_py)
}

/// `(z, single)`: query points stacked as `z = [x, u]` rows (n, nx + nu), and whether one point
/// was given (the one place that builds `z` from `x` and `u`; a user dictionary evaluates it).
#[pyfunction]
#[pyo3(signature = (x, u, nx, nu))]
fn stack_points<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    u: Option<&Bound<'py, PyAny>>,
    nx: usize,
    nu: usize,
) -> PyResult<(Bound<'py, PyAny>, bool)> {
    let p = convert::Points::extract(x, u, nx, nu)?;
    errors::run_held(|| koopfast::error::check_finite("x or u", p.z.iter().copied()))?;
    let z = convert::npd(py, &[p.rows, nx + nu], p.z)?.into_any();
    Ok((z, p.single))
}

/// The memory limit in force, in bytes.
#[pyfunction]
fn memory_limit() -> PyResult<usize> {
    koopfast::guard::memory_limit().map_err(to_py)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    errors::register(m)?;
    m.add_class::<dictionary::PyDictionary>()?;
    m.add_class::<dictionary::PyPrecomputed>()?;
    m.add_class::<dictionary::PyEvaluation>()?;
    m.add_class::<model::PyFittedModel>()?;
    m.add_class::<model::PyDeltaKoopman>()?;
    m.add_class::<model::PyGramAccumulator>()?;
    m.add_class::<noise::PyNoiseModel>()?;
    m.add_class::<sensitivity::PyNoiseSensitivity>()?;
    m.add_class::<sensitivity::PyEigenSensitivity>()?;
    m.add_class::<sensitivity::PyOnline>()?;
    m.add_class::<deconvolution::PyDeconvolution>()?;
    m.add_class::<deconvolution::PyDeconvolvedAccumulator>()?;
    m.add_function(wrap_pyfunction!(deconvolution::fit_deconvolved, m)?)?;
    m.add_function(wrap_pyfunction!(set_memory_limit, m)?)?;
    m.add_function(wrap_pyfunction!(memory_limit, m)?)?;
    m.add_function(wrap_pyfunction!(stack_points, m)?)?;
    m.add_function(wrap_pyfunction!(model::regularization_of, m)?)?;
    m.add_function(wrap_pyfunction!(model::estimator_name, m)?)?;
    control::register(m)?;
    noise_estimate::register(m)?;
    Ok(())
}
