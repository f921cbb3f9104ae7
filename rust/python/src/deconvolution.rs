//! The deconvolved fit: its details, and its mergeable accumulator.

use std::sync::{Arc, Mutex};

use koopfast::deconvolution::{DeconvolvedAccumulator, DeconvolvedFit};
use koopfast::model::{regularization, Features, FittedModel};
use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::convert::{data, matrix, np1, np2, np3, Rows2};
use crate::dictionary::PyDictionary;
use crate::errors::{run, to_py};
use crate::model::PyFittedModel;
use crate::noise::PyNoiseModel;

/// Details of a deconvolved fit: `K_dec`, `G_dec`, `A_dec` (Q, Q), the leave-one-block-out
/// operators (J, Q, Q), the pairs per block and the dropped non-positive eigenvalues of `G_dec`.
#[pyclass(module = "koopfast._core", name = "Deconvolution", frozen)]
pub struct PyDeconvolution {
    pub inner: DeconvolvedFit,
}

#[pymethods]
impl PyDeconvolution {
    #[getter]
    fn koopman_operator<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.k.as_ref())
    }
    #[getter]
    fn gram<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.g.as_ref())
    }
    #[getter]
    fn cross<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.a.as_ref())
    }
    #[getter]
    fn jackknife<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray3<f64>> {
        let q = self.inner.k.nrows();
        np3(py, &self.inner.jackknife, q, q)
    }
    #[getter]
    fn block_pairs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u64>> {
        np1(
            py,
            self.inner.block_pairs.iter().map(|&n| n as u64).collect(),
        )
    }
    #[getter]
    fn n_dropped(&self) -> usize {
        self.inner.n_dropped
    }
    #[getter]
    fn n_pairs(&self) -> usize {
        self.inner.n_pairs
    }
    /// A caution about the fit (an indefinite `G_dec`), or None.
    #[getter]
    fn note(&self) -> Option<String> {
        self.inner.note()
    }

    #[staticmethod]
    #[allow(clippy::too_many_arguments)]
    fn _from_parts(
        koopman_operator: &Bound<'_, PyAny>,
        gram: &Bound<'_, PyAny>,
        cross: &Bound<'_, PyAny>,
        jackknife: Vec<Bound<'_, PyAny>>,
        block_pairs: Vec<usize>,
        rcond: Option<f64>,
        alpha: Option<f64>,
        identity: u64,
        z_sum: Vec<f64>,
    ) -> PyResult<Self> {
        let reg = regularization(rcond, alpha).map_err(to_py)?;
        let jk = jackknife
            .iter()
            .map(|m| matrix(m, "jackknife"))
            .collect::<PyResult<Vec<_>>>()?;
        let inner = DeconvolvedFit::from_parts(
            matrix(koopman_operator, "koopman_operator")?,
            matrix(gram, "gram")?,
            matrix(cross, "cross")?,
            jk,
            block_pairs,
            reg,
            identity,
            z_sum,
        )
        .map_err(to_py)?;
        Ok(PyDeconvolution { inner })
    }

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let d = &self.inner;
        let (rcond, alpha) = match d.inverse.regularization {
            koopfast::linalg::Regularization::Pinv { rcond } => (Some(rcond), None),
            koopfast::linalg::Regularization::Tikhonov { alpha } => (None, Some(alpha)),
        };
        let jk: Vec<_> = d.jackknife.iter().map(|m| np2(py, m.as_ref())).collect();
        let args = (
            np2(py, d.k.as_ref()),
            np2(py, d.g.as_ref()),
            np2(py, d.a.as_ref()),
            jk,
            d.block_pairs.clone(),
            rcond,
            alpha,
            d.identity,
            d.z_sum.clone(),
        )
            .into_pyobject(py)?;
        Ok((
            py.get_type::<PyDeconvolution>().getattr("_from_parts")?,
            args,
        ))
    }
}

/// Fits the deconvolved model of noisy trajectories: `(model, details)`.
#[pyfunction]
#[pyo3(signature = (dictionary, xs, us, noise, n_blocks, rcond = None, alpha = None))]
#[allow(clippy::too_many_arguments)]
pub fn fit_deconvolved(
    py: Python<'_>,
    dictionary: PyDictionary,
    xs: Vec<Rows2<'_>>,
    us: Vec<Rows2<'_>>,
    noise: PyRef<'_, PyNoiseModel>,
    n_blocks: usize,
    rcond: Option<f64>,
    alpha: Option<f64>,
) -> PyResult<(PyFittedModel, PyDeconvolution)> {
    let reg = regularization(rcond, alpha).map_err(to_py)?;
    let d = data(&xs, &us)?;
    let noise = noise.inner.clone();
    let (m, dec) = run(py, || {
        FittedModel::fit_deconvolved(
            Features::Dictionary(dictionary.inner),
            &d,
            &noise,
            reg,
            n_blocks,
        )
    })?;
    Ok((
        PyFittedModel { inner: Arc::new(m) },
        PyDeconvolution { inner: dec },
    ))
}

/// Mergeable sums of a deconvolved fit, per jackknife block; safe to share between threads.
/// The core accumulator holds its dictionary, noise model, `nx` and `nu`.
#[pyclass(module = "koopfast._core", name = "DeconvolvedAccumulatorCore", frozen)]
pub struct PyDeconvolvedAccumulator {
    inner: Mutex<DeconvolvedAccumulator>,
}

impl PyDeconvolvedAccumulator {
    fn lock(&self) -> std::sync::MutexGuard<'_, DeconvolvedAccumulator> {
        crate::shared::lock(&self.inner)
    }
}

#[pymethods]
impl PyDeconvolvedAccumulator {
    #[new]
    #[pyo3(signature = (dictionary, noise, nx, nu, n_blocks))]
    fn new(
        dictionary: PyDictionary,
        noise: PyRef<'_, PyNoiseModel>,
        nx: usize,
        nu: usize,
        n_blocks: usize,
    ) -> PyResult<Self> {
        let acc = DeconvolvedAccumulator::new(&dictionary.inner, &noise.inner, nx, nu, n_blocks)
            .map_err(to_py)?;
        Ok(PyDeconvolvedAccumulator {
            inner: Mutex::new(acc),
        })
    }

    /// Adds every snapshot pair of the (noisy) trajectories `xs[k]` (T_k, nx), `us[k]` (T_k, nu).
    fn accumulate(&self, py: Python<'_>, xs: Vec<Rows2<'_>>, us: Vec<Rows2<'_>>) -> PyResult<()> {
        let d = data(&xs, &us)?;
        run(py, || {
            // The chunk's sums are formed without the lock; only the merge holds it.
            let mut part = self.lock().empty_like();
            part.accumulate(&d)?;
            self.lock().merge(&part)
        })
    }

    /// Adds another accumulator's sums, block by block.
    fn merge(&self, py: Python<'_>, other: &Bound<'_, PyDeconvolvedAccumulator>) -> PyResult<()> {
        crate::shared::merge_into(py, &self.inner, &other.get().inner, |a, b| a.merge(b))
    }

    #[getter]
    fn n_pairs(&self) -> usize {
        self.lock().n_pairs()
    }

    #[getter]
    fn n_blocks(&self) -> usize {
        self.lock().n_blocks()
    }

    /// `(model, details)` of the sums; `xs`, `us` (the chunks' union), if given, are kept on it.
    #[pyo3(signature = (rcond = None, alpha = None, xs = None, us = None))]
    fn to_model(
        &self,
        py: Python<'_>,
        rcond: Option<f64>,
        alpha: Option<f64>,
        xs: Option<Vec<Rows2<'_>>>,
        us: Option<Vec<Rows2<'_>>>,
    ) -> PyResult<(PyFittedModel, PyDeconvolution)> {
        let reg = regularization(rcond, alpha).map_err(to_py)?;
        let (xs, us) = (xs.unwrap_or_default(), us.unwrap_or_default());
        let d = if xs.is_empty() {
            None
        } else {
            Some(data(&xs, &us)?)
        };
        let acc = self.lock().clone();
        let (m, dec) = run(py, || acc.to_model(reg, d.as_ref()))?;
        Ok((
            PyFittedModel { inner: Arc::new(m) },
            PyDeconvolution { inner: dec },
        ))
    }

    #[staticmethod]
    fn _from_state(
        dictionary: PyDictionary,
        noise: PyRef<'_, PyNoiseModel>,
        nx: usize,
        nu: usize,
        state: Vec<f64>,
    ) -> PyResult<Self> {
        let acc =
            DeconvolvedAccumulator::from_state(&dictionary.inner, &noise.inner, nx, nu, &state)
                .map_err(to_py)?;
        Ok(PyDeconvolvedAccumulator {
            inner: Mutex::new(acc),
        })
    }

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let (dictionary, noise, (nx, nu), state) = {
            let acc = self.lock();
            (
                acc.dictionary().clone(),
                acc.noise().clone(),
                acc.dims(),
                acc.state(),
            )
        };
        let noise = Bound::new(py, PyNoiseModel { inner: noise })?;
        let dictionary = PyDictionary { inner: dictionary };
        let args = (dictionary, noise, nx, nu, state).into_pyobject(py)?;
        Ok((
            py.get_type::<PyDeconvolvedAccumulator>()
                .getattr("_from_state")?,
            args,
        ))
    }
}
