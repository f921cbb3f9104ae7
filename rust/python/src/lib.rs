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
mod sensitivity;

use pyo3::prelude::*;

// Names the control binding uses.
pub(crate) use convert::slice2;
pub(crate) use dictionary::PyDictionary;
pub(crate) use errors::{run, to_py, ShapeError};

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
    control::register(m)?;
    Ok(())
}
