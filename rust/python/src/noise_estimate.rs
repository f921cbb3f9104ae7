//! The measurement-noise estimator: its mergeable accumulator and its result.

use std::sync::Mutex;

use koopfast::noise_estimate::{NoiseEstimate, NoiseEstimateAccumulator, NoiseShape};
use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::convert::{data, np1, vector, Rows2};
use crate::errors::{run, to_py};
use crate::noise::PyNoiseModel;

/// The estimated noise of each state coordinate and its diagnostics (immutable).
#[pyclass(module = "koopfast._core", name = "NoiseEstimate", frozen)]
pub struct PyNoiseEstimate {
    inner: NoiseEstimate,
}

#[pymethods]
impl PyNoiseEstimate {
    /// The noise model (the given mean, the estimated variance, the assumed shape).
    #[getter]
    fn noise(&self) -> PyNoiseModel {
        PyNoiseModel {
            inner: self.inner.model.clone(),
        }
    }
    #[getter]
    fn shape(&self) -> &'static str {
        self.inner.shape.name()
    }
    #[getter]
    fn order(&self) -> usize {
        self.inner.order
    }
    #[getter]
    fn variance<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        np1(py, self.inner.variance.clone())
    }
    #[getter]
    fn variance_next_order<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        np1(py, self.inner.variance_next_order.clone())
    }
    #[getter]
    fn std<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        np1(py, self.inner.std.clone())
    }
    #[getter]
    fn std_error<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        np1(py, self.inner.std_error())
    }
    #[getter]
    fn relative_std_error(&self) -> f64 {
        self.inner.relative_std_error
    }
    #[getter]
    fn discrepancy<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        np1(py, self.inner.discrepancy.clone())
    }
    #[getter]
    fn discrepancy_error(&self) -> f64 {
        self.inner.discrepancy_error
    }
    #[getter]
    fn lag_correlation<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        np1(py, self.inner.lag_correlation.clone())
    }
    #[getter]
    fn lag_correlation_white(&self) -> f64 {
        self.inner.lag_correlation_white
    }
    #[getter]
    fn lag_correlation_error(&self) -> f64 {
        self.inner.lag_correlation_error
    }
    #[getter]
    fn n_differences(&self) -> usize {
        self.inner.n_differences
    }
    #[getter]
    fn n_trajectories(&self) -> usize {
        self.inner.n_trajectories
    }
    #[getter]
    fn n_short(&self) -> usize {
        self.inner.n_short
    }
    /// Coordinates whose white-noise diagnostic fails (see the core's `NoiseEstimate::suspect`).
    fn suspect(&self, z: f64, rel: f64, floor: f64) -> Vec<usize> {
        self.inner.suspect(z, rel, floor)
    }
}

/// Mergeable sums of the noise estimator; safe to share between threads; pickles.
#[pyclass(module = "koopfast._core", name = "NoiseEstimateAccumulator", frozen)]
pub struct PyNoiseEstimateAccumulator {
    inner: Mutex<NoiseEstimateAccumulator>,
}

#[pymethods]
impl PyNoiseEstimateAccumulator {
    #[new]
    fn new(nx: usize, nu: usize, order: usize) -> PyResult<Self> {
        let acc = NoiseEstimateAccumulator::new(nx, nu, order).map_err(to_py)?;
        Ok(PyNoiseEstimateAccumulator {
            inner: Mutex::new(acc),
        })
    }

    /// Adds the (noisy) trajectories `xs[k]` (T_k, nx), `us[k]` (T_k, nu).
    fn accumulate(&self, py: Python<'_>, xs: Vec<Rows2<'_>>, us: Vec<Rows2<'_>>) -> PyResult<()> {
        let d = data(&xs, &us)?;
        run(py, || {
            let mut part = crate::shared::lock(&self.inner).empty_like();
            part.accumulate(&d)?;
            crate::shared::lock(&self.inner).merge(&part)
        })
    }

    /// Adds another accumulator's sums.
    fn merge(&self, py: Python<'_>, other: &Bound<'_, PyNoiseEstimateAccumulator>) -> PyResult<()> {
        crate::shared::merge_into(py, &self.inner, &other.get().inner, |a, b| a.merge(b))
    }

    #[getter]
    fn n_differences(&self) -> usize {
        crate::shared::lock(&self.inner).n_differences()
    }
    #[getter]
    fn nx(&self) -> usize {
        crate::shared::lock(&self.inner).nx()
    }
    #[getter]
    fn nu(&self) -> usize {
        crate::shared::lock(&self.inner).nu()
    }
    #[getter]
    fn order(&self) -> usize {
        crate::shared::lock(&self.inner).order()
    }

    /// The estimate with the noise mean `mean` (nx) and shape ('gaussian' or 'uniform').
    fn estimate(&self, mean: &Bound<'_, PyAny>, shape: &str) -> PyResult<PyNoiseEstimate> {
        let mean = vector(mean, "mean")?;
        let shape = NoiseShape::parse(shape).map_err(to_py)?;
        let inner = crate::shared::lock(&self.inner)
            .estimate(&mean, shape)
            .map_err(to_py)?;
        Ok(PyNoiseEstimate { inner })
    }

    #[staticmethod]
    fn _from_state(state: Vec<f64>) -> PyResult<Self> {
        let acc = NoiseEstimateAccumulator::from_state(&state).map_err(to_py)?;
        Ok(PyNoiseEstimateAccumulator {
            inner: Mutex::new(acc),
        })
    }

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let state = crate::shared::lock(&self.inner).state();
        Ok((
            py.get_type::<PyNoiseEstimateAccumulator>()
                .getattr("_from_state")?,
            (state,).into_pyobject(py)?,
        ))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyNoiseEstimate>()?;
    m.add_class::<PyNoiseEstimateAccumulator>()?;
    Ok(())
}
