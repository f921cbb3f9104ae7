//! The fitted model, its first-order perturbation result, and the chunk accumulator.

use std::sync::{Arc, Mutex};

use faer::Mat;
use koopfast::edmd::GramAccumulator;
use koopfast::eigen_sensitivity::paper_tensors;
use koopfast::identity::AccumulatorIdentity;
use koopfast::linalg::Regularization;
use koopfast::model::{regularization, FittedModel, TrainingSet};
use koopfast::sensitivity::{self, DeltaKoopman};
use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::convert::{data, mat_ref, matrix, np1, np2, np2c, npd, slice2, Points, Rows2, Values};
use crate::dictionary::{features, PyDictionary};
use crate::errors::{run, run_held, to_py, ShapeError};

/// Above this many query points the GIL is released while the core evaluates.
const DETACH_ROWS: usize = 64;

fn reg_parts(r: Regularization) -> (Option<f64>, Option<f64>) {
    match r {
        Regularization::Pinv { rcond } => (Some(rcond), None),
        Regularization::Tikhonov { alpha } => (None, Some(alpha)),
    }
}

/// The regularization of the inverse of `G` as the core reads it, `(rcond, alpha)` (one of them
/// None): checked once (`model::regularization`), so estimators refuse a bad value before any
/// data pass.
#[pyfunction]
#[pyo3(signature = (rcond, alpha))]
pub fn regularization_of(
    rcond: Option<f64>,
    alpha: Option<f64>,
) -> PyResult<(Option<f64>, Option<f64>)> {
    Ok(reg_parts(regularization(rcond, alpha).map_err(to_py)?))
}

/// The estimator's canonical name, or the core's error naming `estimator`.
#[pyfunction]
pub fn estimator_name(estimator: &str) -> PyResult<&'static str> {
    let e: koopfast::model::Estimator = estimator.parse().map_err(to_py)?;
    Ok(e.name())
}

/// Lists of state and input arrays, one per trajectory.
type Arrays<'py> = (Vec<Bound<'py, PyAny>>, Vec<Bound<'py, PyAny>>);

fn training_arrays<'py>(py: Python<'py>, t: &TrainingSet) -> PyResult<Arrays<'py>> {
    let d = t.data();
    let (mut xs, mut us) = (Vec::new(), Vec::new());
    for tr in &d.trajectories {
        xs.push(npd(py, &[tr.len, d.nx], tr.x.to_vec())?.into_any());
        us.push(npd(py, &[tr.len, d.nu], tr.u.to_vec())?.into_any());
    }
    Ok((xs, us))
}

/// A fitted EDMDc model (immutable; shared safely between threads).
#[pyclass(module = "koopfast._core", name = "FittedModel", frozen)]
pub struct PyFittedModel {
    pub inner: Arc<FittedModel>,
}

impl PyFittedModel {
    fn points(&self, x: &Bound<'_, PyAny>, u: Option<&Bound<'_, PyAny>>) -> PyResult<Points> {
        Points::extract(x, u, self.inner.nx(), self.inner.nu())
    }

    /// Evaluates `f` on the points, without the GIL for large batches.
    fn on_points<'py, F>(
        &self,
        py: Python<'py>,
        p: &Points,
        k: usize,
        f: F,
    ) -> PyResult<Bound<'py, PyAny>>
    where
        F: Send + FnOnce(&FittedModel, &[f64], usize, &mut [f64]) -> koopfast::Result<()>,
    {
        let m = &*self.inner;
        let mut out = vec![0.0; p.rows * k];
        if p.rows >= DETACH_ROWS {
            out = run(py, || {
                f(m, &p.z, p.rows, &mut out)?;
                Ok(out)
            })?;
        } else {
            run_held(|| f(m, &p.z, p.rows, &mut out))?;
        }
        Ok(p.output(py, out, k))
    }
}

#[pymethods]
impl PyFittedModel {
    /// Fits EDMDc: `xs[k]` (T_k, nx), `us[k]` (T_k, nu); the data are copied.
    #[staticmethod]
    #[pyo3(signature = (features, xs, us, rcond = None, alpha = None))]
    fn fit(
        py: Python<'_>,
        features: &Bound<'_, PyAny>,
        xs: Vec<Rows2<'_>>,
        us: Vec<Rows2<'_>>,
        rcond: Option<f64>,
        alpha: Option<f64>,
    ) -> PyResult<Self> {
        let reg = regularization(rcond, alpha).map_err(to_py)?;
        let f = self::features(features)?;
        let d = data(&xs, &us)?;
        if let koopfast::model::Features::Precomputed(p) = &f {
            for (k, t) in d.trajectories.iter().enumerate() {
                if p.rows(k) != t.len {
                    return Err(ShapeError::new_err(format!(
                        "precomputed features of trajectory {k} have {} rows, X has {}",
                        p.rows(k),
                        t.len
                    )));
                }
            }
        }
        let m = run(py, || FittedModel::fit(f, &d, reg))?;
        Ok(PyFittedModel { inner: Arc::new(m) })
    }

    /// Rebuilds a pickled model.
    #[staticmethod]
    #[pyo3(signature = (features, xs, us, nx, nu, gram, cross, n_pairs, rcond, alpha, koopman_operator))]
    #[allow(clippy::too_many_arguments)]
    fn _from_parts(
        py: Python<'_>,
        features: &Bound<'_, PyAny>,
        xs: Option<Vec<Rows2<'_>>>,
        us: Option<Vec<Rows2<'_>>>,
        nx: usize,
        nu: usize,
        gram: &Bound<'_, PyAny>,
        cross: &Bound<'_, PyAny>,
        n_pairs: usize,
        rcond: Option<f64>,
        alpha: Option<f64>,
        koopman_operator: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let reg = regularization(rcond, alpha).map_err(to_py)?;
        let f = self::features(features)?;
        let (g, a, k) = (
            matrix(gram, "gram")?,
            matrix(cross, "cross")?,
            matrix(koopman_operator, "koopman_operator")?,
        );
        let (xs, us) = (xs.unwrap_or_default(), us.unwrap_or_default());
        let d = if xs.is_empty() {
            None
        } else {
            Some(data(&xs, &us)?)
        };
        let m = run(py, || {
            FittedModel::from_parts(f, d.as_ref(), nx, nu, (g, a, n_pairs), reg, k)
        })?;
        Ok(PyFittedModel { inner: Arc::new(m) })
    }

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let m = &*self.inner;
        let feats: Bound<'py, PyAny> = match m.features() {
            koopfast::model::Features::Dictionary(d) => {
                Bound::new(py, PyDictionary { inner: d.clone() })?.into_any()
            }
            koopfast::model::Features::Precomputed(p) => {
                Bound::new(py, crate::dictionary::PyPrecomputed { inner: p.clone() })?.into_any()
            }
        };
        let (xs, us) = match m.training() {
            Some(t) => {
                let (x, u) = training_arrays(py, t)?;
                (Some(x), Some(u))
            }
            None => (None, None),
        };
        let fit = m.fit_result();
        let (rcond, alpha) = reg_parts(fit.inverse.regularization);
        let args = (
            feats,
            xs,
            us,
            m.nx(),
            m.nu(),
            np2(py, fit.g.as_ref()),
            np2(py, fit.a.as_ref()),
            fit.n_pairs,
            rcond,
            alpha,
            np2(py, m.koopman().as_ref()),
        )
            .into_pyobject(py)?;
        Ok((py.get_type::<PyFittedModel>().getattr("_from_parts")?, args))
    }

    /// The same model with another Koopman operator `K` (Q, Q).
    fn with_koopman_operator(&self, koopman_operator: &Bound<'_, PyAny>) -> PyResult<Self> {
        let k = matrix(koopman_operator, "koopman_operator")?;
        Ok(PyFittedModel {
            inner: Arc::new(self.inner.with_koopman(k).map_err(to_py)?),
        })
    }

    #[getter]
    fn koopman_operator<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.koopman().as_ref())
    }
    #[getter]
    fn gram<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.fit_result().g.as_ref())
    }
    #[getter]
    fn cross<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.fit_result().a.as_ref())
    }
    #[getter]
    fn rank(&self) -> usize {
        self.inner.fit_result().inverse.rank
    }
    #[getter]
    fn singular_values<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        np1(py, self.inner.fit_result().inverse.singular_values.clone())
    }
    #[getter]
    fn n_pairs(&self) -> usize {
        self.inner.fit_result().n_pairs
    }
    #[getter]
    fn n_features(&self) -> usize {
        self.inner.n_features()
    }
    #[getter]
    fn nx(&self) -> usize {
        self.inner.nx()
    }
    #[getter]
    fn nu(&self) -> usize {
        self.inner.nu()
    }
    #[getter]
    fn selection(&self) -> Vec<usize> {
        self.inner.selection().to_vec()
    }
    /// `(rcond, alpha)`: one of them is None.
    #[getter]
    fn regularization(&self) -> (Option<f64>, Option<f64>) {
        reg_parts(self.inner.fit_result().inverse.regularization)
    }
    #[getter]
    fn has_training_data(&self) -> bool {
        self.inner.training().is_some()
    }
    #[getter]
    fn dictionary(&self) -> Option<PyDictionary> {
        self.inner
            .features()
            .dictionary()
            .map(|d| PyDictionary { inner: d.clone() })
    }

    /// Copies of the training trajectories: `(list of X (T_k, nx), list of U (T_k, nu))`.
    fn training_data<'py>(&self, py: Python<'py>) -> PyResult<Arrays<'py>> {
        match self.inner.training() {
            Some(t) => training_arrays(py, t),
            None => Ok((Vec::new(), Vec::new())),
        }
    }

    // -- spectrum (computed once, on first use) -------------------------------------------------
    #[getter]
    fn eigenvalues<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<faer::c64>>> {
        let s = self.inner.spectrum().map_err(to_py)?;
        Ok(np1(py, s.eigenvalues.clone()))
    }
    #[getter]
    fn eigenvectors<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<Bound<'py, numpy::PyArray2<faer::c64>>> {
        Ok(np2c(py, self.inner.spectrum().map_err(to_py)?.xi.as_ref()))
    }
    #[getter]
    fn left_eigenvectors<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<Bound<'py, numpy::PyArray2<faer::c64>>> {
        Ok(np2c(py, self.inner.spectrum().map_err(to_py)?.w.as_ref()))
    }
    #[getter]
    fn min_gap(&self) -> PyResult<f64> {
        Ok(self.inner.spectrum().map_err(to_py)?.min_gap)
    }
    #[getter]
    fn condition(&self) -> PyResult<f64> {
        Ok(self.inner.spectrum().map_err(to_py)?.condition)
    }

    // -- evaluation -----------------------------------------------------------------------------
    /// Next state `Psi(z) K B[:, :nx]`: (nx,) for one point, (n, nx) for a batch.
    #[pyo3(signature = (x, u = None))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = self.points(x, u)?;
        let nx = self.inner.nx();
        self.on_points(py, &p, nx, |m, z, r, out| m.predict(z, r, nx, out))
    }

    /// The whole one-step prediction `Psi(z) K B`: (nz,) or (n, nz).
    #[pyo3(signature = (x, u = None))]
    fn predict_lifted<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = self.points(x, u)?;
        let nz = self.inner.nz();
        self.on_points(py, &p, nz, |m, z, r, out| m.predict(z, r, nz, out))
    }

    /// Dictionary values `Psi(z)`: (Q,) or (n, Q).
    #[pyo3(signature = (x, u = None))]
    fn transform<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = self.points(x, u)?;
        let q = self.inner.n_features();
        self.on_points(py, &p, q, |m, z, r, out| m.transform(z, r, out))
    }

    /// The change of the one-step state prediction when `K` changes by `delta_koopman` (Q, Q):
    /// `Psi(z) dK B[:, :nx]`, (nx,) or (n, nx).
    #[pyo3(signature = (x, u, delta_koopman))]
    fn prediction_error<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: Option<&Bound<'py, PyAny>>,
        delta_koopman: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = self.points(x, u)?;
        let dk = matrix(delta_koopman, "delta_koopman")?;
        let d = self
            .inner
            .selected_columns(dk.as_ref(), "delta_koopman")
            .map_err(to_py)?;
        let (nx, nz) = (self.inner.nx(), self.inner.nz());
        self.on_points(py, &p, nx, |m, z, r, out| m.apply(z, r, &d, nz, nx, out))
    }

    /// The first `outputs` columns of the one-step prediction `Psi K B` for features `psi`
    /// (n, Q) or (Q,) a user dictionary evaluated; with `delta_koopman` (Q, Q), of its change
    /// `Psi dK B`: (n, outputs) or (outputs,).
    #[pyo3(signature = (psi, outputs, delta_koopman = None))]
    fn apply_features<'py>(
        &self,
        py: Python<'py>,
        psi: &Bound<'py, PyAny>,
        outputs: usize,
        delta_koopman: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (q, nz) = (self.inner.n_features(), self.inner.nz());
        let p = Points::extract(psi, None, q, 0)?;
        let m = &*self.inner;
        let own;
        let coef: &[f64] = match delta_koopman {
            None => m.prediction_coefficients(),
            Some(dk) => {
                let dk = matrix(dk, "delta_koopman")?;
                own = m
                    .selected_columns(dk.as_ref(), "delta_koopman")
                    .map_err(to_py)?;
                &own
            }
        };
        // `outputs` is the Python layer's (nx or nx + nu); the core checks it against nz.
        let mut out = vec![0.0; p.rows * outputs.min(nz)];
        run(py, || {
            m.apply_features(&p.z, p.rows, coef, nz, outputs, &mut out)
        })?;
        Ok(p.output(py, out, outputs))
    }

    /// Rollout from `x0` (nx,) under `U` (T, nu): (T + 1, nx).
    fn simulate<'py>(
        &self,
        py: Python<'py>,
        x0: &Bound<'py, PyAny>,
        u: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (nx, nu) = (self.inner.nx(), self.inner.nu());
        let x0 = Values::extract(x0, "x0")?;
        if x0.shape() != [nx] {
            return Err(ShapeError::new_err(format!(
                "x0 must have shape ({nx},), got {:?}",
                x0.shape()
            )));
        }
        let uv = Values::extract(u, "U")?;
        let steps = match uv.shape() {
            [t] if nu == 1 => *t,
            [t, c] if *c == nu => *t,
            s => {
                return Err(ShapeError::new_err(format!(
                    "U must have shape (T, {nu}), got {s:?}"
                )))
            }
        };
        let mut out = vec![0.0; (steps + 1) * nx];
        let m = &*self.inner;
        let (x0s, us) = (x0.slice(), uv.slice());
        let out = run(py, || {
            m.simulate(x0s, us, steps, &mut out)?;
            Ok(out)
        })?;
        Ok(npd(py, &[steps + 1, nx], out)?.into_any())
    }

    /// First-order `dK` for perturbations `dxs[k]` (T_k, nx) of the training states (or
    /// (T_k, nx + nu): states and inputs).
    fn delta_koopman(&self, py: Python<'_>, dxs: Vec<Rows2<'_>>) -> PyResult<PyDeltaKoopman> {
        let m = &*self.inner;
        let d: Vec<&[f64]> = dxs
            .iter()
            .map(|a| slice2(&a.0, "dX"))
            .collect::<PyResult<_>>()?;
        let r = run(py, || {
            let data = m.training_data()?;
            sensitivity::delta_koopman(m.features().as_map(), &data, m.fit_result(), &d)
        })?;
        Ok(PyDeltaKoopman {
            inner: r,
            rank: m.fit_result().inverse.rank,
        })
    }

    /// The paper's per-element tensors (c_lambda (Q, Q, Q), c_xi (Q, Q, Q, Q), c_w (Q, Q, Q, Q)),
    /// indexed [q, a, b(, r)]; refused for Q > max_q.
    #[pyo3(signature = (max_q = 24))]
    #[allow(clippy::type_complexity)]
    fn paper_tensors<'py>(
        &self,
        py: Python<'py>,
        max_q: usize,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let m = &*self.inner;
        let q = m.n_features();
        let (cl, cx, cw) = run(py, || paper_tensors(m.spectrum()?, max_q, 1e-8))?;
        Ok((
            npd(py, &[q, q, q], cl)?.into_any(),
            npd(py, &[q, q, q, q], cx)?.into_any(),
            npd(py, &[q, q, q, q], cw)?.into_any(),
        ))
    }

    fn __repr__(&self) -> String {
        format!(
            "FittedModel(Q={}, nx={}, nu={}, M={})",
            self.inner.n_features(),
            self.inner.nx(),
            self.inner.nu(),
            self.inner.fit_result().n_pairs
        )
    }
}

/// The first-order change of a fit under an explicit perturbation of its training data.
#[pyclass(module = "koopfast._core", name = "DeltaKoopman", frozen)]
pub struct PyDeltaKoopman {
    inner: DeltaKoopman,
    rank: usize,
}

#[pymethods]
impl PyDeltaKoopman {
    /// `dK` (Q, Q).
    #[getter]
    fn delta_koopman<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.dk.as_ref())
    }
    /// `dG` (Q, Q).
    #[getter]
    fn delta_gram<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.dg.as_ref())
    }
    /// `dA` (Q, Q).
    #[getter]
    fn delta_cross<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        np2(py, self.inner.da.as_ref())
    }
    /// Rank of the perturbed Gram matrix under the fit's truncation rule.
    #[getter]
    fn perturbed_rank(&self) -> usize {
        self.inner.perturbed_rank
    }
    /// Rank of the fit's Gram matrix.
    #[getter]
    fn rank(&self) -> usize {
        self.rank
    }
}

/// Mergeable sums of a fit over chunks of a data set; safe to share between threads.
/// The core accumulator holds its dictionary, `nx` and `nu`.
#[pyclass(module = "koopfast._core", name = "GramAccumulatorCore", frozen)]
pub struct PyGramAccumulator {
    inner: Mutex<GramAccumulator>,
}

impl PyGramAccumulator {
    fn lock(&self) -> std::sync::MutexGuard<'_, GramAccumulator> {
        crate::shared::lock(&self.inner)
    }
}

#[pymethods]
impl PyGramAccumulator {
    #[new]
    fn new(dictionary: PyDictionary, nx: usize, nu: usize) -> PyResult<Self> {
        let acc = GramAccumulator::new(&dictionary.inner, nx, nu).map_err(to_py)?;
        Ok(PyGramAccumulator {
            inner: Mutex::new(acc),
        })
    }

    /// Adds every snapshot pair of the trajectories `xs[k]` (T_k, nx), `us[k]` (T_k, nu).
    fn accumulate(&self, py: Python<'_>, xs: Vec<Rows2<'_>>, us: Vec<Rows2<'_>>) -> PyResult<()> {
        let d = data(&xs, &us)?;
        run(py, || {
            // The chunk's sums are formed without the lock; only the merge holds it.
            let mut part = self.lock().empty_like()?;
            part.accumulate(&d)?;
            self.lock().merge(&part)
        })
    }

    /// Adds another accumulator's sums (another chunk of the same data set).
    fn merge(&self, py: Python<'_>, other: &Bound<'_, PyGramAccumulator>) -> PyResult<()> {
        crate::shared::merge_into(py, &self.inner, &other.get().inner, |a, b| a.merge(b))
    }

    #[getter]
    fn n_pairs(&self) -> usize {
        self.lock().n_pairs()
    }

    /// The fitted model of the sums; `xs`, `us` (the chunks' union) are kept on it for the
    /// sensitivities, and must hold exactly the accumulated pairs.
    #[pyo3(signature = (rcond = None, alpha = None, xs = None, us = None))]
    fn to_model(
        &self,
        py: Python<'_>,
        rcond: Option<f64>,
        alpha: Option<f64>,
        xs: Option<Vec<Rows2<'_>>>,
        us: Option<Vec<Rows2<'_>>>,
    ) -> PyResult<PyFittedModel> {
        let reg = regularization(rcond, alpha).map_err(to_py)?;
        let (xs, us) = (xs.unwrap_or_default(), us.unwrap_or_default());
        let d = if xs.is_empty() {
            None
        } else {
            Some(data(&xs, &us)?)
        };
        let acc = self.lock().clone();
        let m = run(py, || acc.to_model(reg, d.as_ref()))?;
        Ok(PyFittedModel { inner: Arc::new(m) })
    }

    #[staticmethod]
    #[pyo3(signature = (dictionary, nx, nu, g_sum, a_sum, n_pairs, identity = None))]
    fn _from_state(
        dictionary: PyDictionary,
        nx: usize,
        nu: usize,
        g_sum: Rows2<'_>,
        a_sum: Rows2<'_>,
        n_pairs: usize,
        identity: Option<(Option<u64>, usize, usize, usize)>,
    ) -> PyResult<Self> {
        let g: Mat<f64> = mat_ref(&g_sum.0, "g_sum")?.to_owned();
        let a: Mat<f64> = mat_ref(&a_sum.0, "a_sum")?.to_owned();
        let identity = identity.map(|(dictionary, n_features, nx, nu)| AccumulatorIdentity {
            dictionary,
            n_features,
            nx,
            nu,
        });
        let acc = GramAccumulator::from_state(&dictionary.inner, nx, nu, g, a, n_pairs, identity)
            .map_err(to_py)?;
        Ok(PyGramAccumulator {
            inner: Mutex::new(acc),
        })
    }

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let acc = self.lock().clone();
        let ((nx, nu), s) = (acc.dims(), acc.sums());
        let args = (
            PyDictionary {
                inner: acc.dictionary().clone(),
            },
            nx,
            nu,
            np2(py, s.g_sum.as_ref()),
            np2(py, s.a_sum.as_ref()),
            s.n_pairs,
            s.identity.map(|i| (i.dictionary, i.n_features, i.nx, i.nu)),
        )
            .into_pyobject(py)?;
        Ok((
            py.get_type::<PyGramAccumulator>().getattr("_from_state")?,
            args,
        ))
    }
}
