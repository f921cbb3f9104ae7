//! Noise models: parameters validated once in the core, moments computed there.

use koopfast::noise::NoiseModel;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::convert::{matrix, np1, np2, npd, vector};
use crate::errors::{to_py, KoopfastError};

/// The noise on the leading coordinates of `z` (the states, or states and inputs),
/// independent across snapshots.
#[pyclass(module = "koopfast._core", name = "NoiseModel", frozen)]
pub struct PyNoiseModel {
    pub inner: NoiseModel,
}

fn checked(m: NoiseModel) -> PyResult<PyNoiseModel> {
    m.validate(m.nx()).map_err(to_py)?;
    Ok(PyNoiseModel { inner: m })
}

#[pymethods]
impl PyNoiseModel {
    /// Per coordinate uniform on `[low_i, high_i]`.
    #[staticmethod]
    fn uniform(low: &Bound<'_, PyAny>, high: &Bound<'_, PyAny>) -> PyResult<Self> {
        checked(NoiseModel::Uniform {
            low: vector(low, "low")?,
            high: vector(high, "high")?,
        })
    }

    /// Per coordinate Gaussian with `mean_i` and standard deviation `std_i`.
    #[staticmethod]
    fn gaussian(mean: &Bound<'_, PyAny>, std: &Bound<'_, PyAny>) -> PyResult<Self> {
        checked(NoiseModel::Gaussian {
            mean: vector(mean, "mean")?,
            std: vector(std, "std")?,
        })
    }

    /// The empirical distribution of `samples` (S, n): draws pick rows.
    #[staticmethod]
    fn samples(samples: &Bound<'_, PyAny>) -> PyResult<Self> {
        let m = matrix(samples, "samples")?;
        let (s, n) = (m.nrows(), m.ncols());
        if s == 0 || n == 0 {
            return Err(KoopfastError::new_err(format!(
                "samples must have shape (S, n) with S, n >= 1, got ({s}, {n})"
            )));
        }
        let rows = (0..s)
            .flat_map(|i| (0..n).map(move |j| (i, j)))
            .map(|(i, j)| m[(i, j)]);
        checked(NoiseModel::Samples {
            rows: rows.collect(),
            nx: n,
        })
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

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let t = py.get_type::<PyNoiseModel>();
        Ok(match &self.inner {
            NoiseModel::Uniform { low, high } => (
                t.getattr("uniform")?,
                (np1(py, low.clone()), np1(py, high.clone())).into_pyobject(py)?,
            ),
            NoiseModel::Gaussian { mean, std } => (
                t.getattr("gaussian")?,
                (np1(py, mean.clone()), np1(py, std.clone())).into_pyobject(py)?,
            ),
            NoiseModel::Samples { rows, nx } => (
                t.getattr("samples")?,
                (npd(py, &[rows.len() / nx, *nx], rows.clone())?,).into_pyobject(py)?,
            ),
        })
    }

    fn __repr__(&self) -> String {
        match &self.inner {
            NoiseModel::Uniform { low, high } => format!("NoiseModel.uniform({low:?}, {high:?})"),
            NoiseModel::Gaussian { mean, std } => format!("NoiseModel.gaussian({mean:?}, {std:?})"),
            NoiseModel::Samples { rows, nx } => {
                format!("NoiseModel.samples(<{} x {nx}>)", rows.len() / nx)
            }
        }
    }
}
