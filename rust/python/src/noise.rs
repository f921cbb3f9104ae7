//! Noise models: built, validated, pickled, fingerprinted and sampled in the core, through its
//! one description of each model (`koopfast::identity::Spec`).

use koopfast::identity::noise_fingerprint;
use koopfast::noise::NoiseModel;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use crate::convert::{np1, np2};
use crate::errors::{run, to_py};
use crate::spec::{spec_from_py, spec_to_py};

/// The noise on the leading coordinates of `z` (the states, or states and inputs),
/// independent across snapshots.
#[pyclass(module = "koopfast._core", name = "NoiseModelCore", frozen)]
pub struct PyNoiseModel {
    pub inner: NoiseModel,
}

#[pymethods]
impl PyNoiseModel {
    /// The model of kind `kind` with parameters `params` (a dict), every parameter validated
    /// in the core (see `koopfast::noise::NoiseModel::from_spec` for the kinds).
    #[staticmethod]
    fn from_spec(kind: &str, params: &Bound<'_, PyDict>) -> PyResult<Self> {
        let spec = spec_from_py(kind, params)?;
        Ok(PyNoiseModel {
            inner: NoiseModel::from_spec(&spec).map_err(to_py)?,
        })
    }

    /// `(kind, {name: value})`: the description the model is built from.
    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        spec_to_py(py, &self.inner.spec())
    }

    /// A fingerprint of the kind and parameters (the same in every process).
    #[getter]
    fn fingerprint(&self) -> u64 {
        noise_fingerprint(&self.inner)
    }

    /// Number of noisy coordinates.
    #[getter]
    fn n(&self) -> usize {
        self.inner.nx()
    }

    /// `E[e]` (n,).
    #[getter]
    fn mean<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray1<f64>> {
        np1(py, self.inner.mean())
    }

    /// `Cov[e]` (n, n).
    #[getter]
    fn covariance<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.covariance().as_ref())
    }

    /// The same model on `n` coordinates (from one coordinate, or the same `n`).
    fn expand(&self, n: usize) -> PyResult<Self> {
        Ok(PyNoiseModel {
            inner: self.inner.expand(n).map_err(to_py)?,
        })
    }

    /// Independent draws, shape `shape + (n,)`, from the core's stream keyed by `seed`.
    fn sample<'py>(
        &self,
        py: Python<'py>,
        shape: Vec<i64>,
        seed: u64,
    ) -> PyResult<Bound<'py, PyAny>> {
        let m = &self.inner;
        let (dims, values) = run(py, || m.sample(&shape, seed))?;
        // Writable, as numpy's own draws are.
        let a = numpy::ndarray::ArrayD::from_shape_vec(numpy::ndarray::IxDyn(&dims), values)
            .map_err(|e| {
                crate::errors::ShapeError::new_err(format!("internal shape error: {e}"))
            })?;
        Ok(numpy::IntoPyArray::into_pyarray(a, py).into_any())
    }

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let ctor = py.get_type::<PyNoiseModel>().getattr("from_spec")?;
        Ok((ctor, spec_to_py(py, &self.inner.spec())?))
    }

    fn __repr__(&self) -> String {
        let s = self.inner.spec();
        let params: Vec<String> = s.params.iter().map(|(n, v)| format!("{n}={v:?}")).collect();
        format!("NoiseModel.from_spec({:?}, {})", s.kind, params.join(", "))
    }
}
