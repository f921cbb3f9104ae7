//! The noise sensitivity of a fitted model, its eigen-sensitivities and the online estimator.

use std::sync::Arc;

use koopfast::model::{ErrorMethod, Outputs};
use koopfast::noise_sensitivity::{NoiseSensitivity, Points as At};
use koopfast::online::OnlineEstimator;
use numpy::{PyArray1, PyArray2, PyArrayMethods};
use pyo3::prelude::*;

use crate::convert::{array1, fresh1, np1, np2, np2c, np3, Points};
use crate::deconvolution::PyDeconvolution;
use crate::errors::{run, run_held, to_py, ShapeError};
use crate::model::PyFittedModel;
use crate::noise::PyNoiseModel;

/// An estimate of `dK = K_fitted - K_clean` from a noise model, with its band (immutable).
#[pyclass(module = "koopfast._core", name = "NoiseSensitivityCore", frozen)]
pub struct PyNoiseSensitivity {
    inner: NoiseSensitivity,
}

impl PyNoiseSensitivity {
    pub fn new(inner: NoiseSensitivity) -> Self {
        PyNoiseSensitivity { inner }
    }

    /// The core estimate (for the Koopman layer built from it).
    pub(crate) fn core(&self) -> &NoiseSensitivity {
        &self.inner
    }
}

fn method(m: &str, n_modes: Option<usize>) -> PyResult<ErrorMethod> {
    ErrorMethod::parse(m, n_modes).map_err(to_py)
}

impl PyNoiseSensitivity {
    fn error_at<'py>(
        &self,
        py: Python<'py>,
        p: &Points,
        features: bool,
        method: &str,
        n_modes: Option<usize>,
        horizon: u64,
    ) -> PyResult<(Bound<'py, PyAny>, Option<String>)> {
        let mth = self::method(method, n_modes)?;
        let (m, s) = (&*self.inner.model, &self.inner);
        let nx = m.nx();
        let at = if features {
            At::Features(&p.z)
        } else {
            At::Z(&p.z)
        };
        let mut out = vec![0.0; p.rows * nx];
        let (out, note) = run(py, || {
            let note = s.prediction_error(at, p.rows, nx, mth, horizon, &mut out)?;
            Ok((out, note))
        })?;
        Ok((p.output(py, out, nx), note))
    }

    fn std_at<'py>(
        &self,
        py: Python<'py>,
        p: &Points,
        features: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (m, s) = (&*self.inner.model, &self.inner);
        let nx = m.nx();
        let at = if features {
            At::Features(&p.z)
        } else {
            At::Z(&p.z)
        };
        let mut out = vec![0.0; p.rows * nx];
        let out = run(py, || {
            s.prediction_std(at, p.rows, nx, &mut out)?;
            Ok(out)
        })?;
        Ok(p.output(py, out, nx))
    }
}

#[pymethods]
impl PyNoiseSensitivity {
    /// The noise sensitivity of `model` (see `koopfast.NoiseSensitivity`).
    #[staticmethod]
    #[pyo3(signature = (model, noise, estimator, n_samples, seed, n_blocks, gap_tol))]
    #[allow(clippy::too_many_arguments)]
    fn of_model(
        py: Python<'_>,
        model: PyRef<'_, PyFittedModel>,
        noise: PyRef<'_, PyNoiseModel>,
        estimator: &str,
        n_samples: usize,
        seed: u64,
        n_blocks: usize,
        gap_tol: f64,
    ) -> PyResult<Self> {
        let opts = koopfast::noise_sensitivity::SensitivityOptions {
            estimator: estimator.parse().map_err(to_py)?,
            n_samples,
            seed,
            n_blocks,
            gap_tol,
        };
        let m = Arc::clone(&model.inner);
        let noise = noise.inner.clone();
        let s = run(py, || m.noise_sensitivity(&noise, &opts))?;
        Ok(Self::new(s))
    }

    /// The deconvolved estimate of `model` from a deconvolved fit of its training data made
    /// elsewhere (e.g. merged from chunks).
    #[staticmethod]
    #[pyo3(signature = (model, deconvolution, noise, gap_tol))]
    fn of_deconvolution(
        py: Python<'_>,
        model: PyRef<'_, PyFittedModel>,
        deconvolution: PyRef<'_, PyDeconvolution>,
        noise: PyRef<'_, PyNoiseModel>,
        gap_tol: f64,
    ) -> PyResult<Self> {
        let m = Arc::clone(&model.inner);
        let dec = deconvolution.inner.clone();
        let noise = noise.inner.clone();
        let s = run(py, || m.sensitivity_of_deconvolution(dec, &noise, gap_tol))?;
        Ok(Self::new(s))
    }

    /// The estimator used: 'deconvolved', 'second_order' or 'first_order'.
    #[getter]
    fn estimator(&self) -> &'static str {
        self.inner.estimator.name()
    }
    /// Why the requested estimator was replaced, or None.
    #[getter]
    fn fallback_reason(&self) -> Option<String> {
        self.inner.fallback.clone()
    }
    /// What the band describes: 'ensemble', 'jackknife' or 'none'.
    #[getter]
    fn band(&self) -> &'static str {
        self.inner.band.name()
    }
    /// `K_fitted - K_clean` (Q, Q).
    #[getter]
    fn delta_koopman<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        np2(py, self.inner.dk.as_ref())
    }
    /// The estimate of the clean Koopman operator (Q, Q).
    #[getter]
    fn clean_koopman<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        np2(py, self.inner.clean_koopman.as_ref())
    }
    /// `dG` of the expansions (None for the deconvolved estimator).
    #[getter]
    fn delta_gram<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.inner.dg.as_ref().map(|m| np2(py, m.as_ref()))
    }
    /// `dA` of the expansions (None for the deconvolved estimator).
    #[getter]
    fn delta_cross<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.inner.da.as_ref().map(|m| np2(py, m.as_ref()))
    }
    /// Rank of the perturbed Gram matrix (expansions only).
    #[getter]
    fn perturbed_rank(&self) -> Option<usize> {
        self.inner.perturbed_rank
    }
    /// Non-positive eigenvalues of the deconvolved Gram matrix that were dropped.
    #[getter]
    fn n_dropped(&self) -> usize {
        self.inner.n_dropped
    }
    /// The deconvolved fit's details (None for the expansions).
    #[getter]
    fn deconvolution(&self) -> Option<PyDeconvolution> {
        self.inner
            .deconvolved
            .clone()
            .map(|inner| PyDeconvolution { inner })
    }
    /// Band members `D_s` (S, Q, nz): the per-point std is their root mean square.
    #[getter]
    fn ensemble<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray3<f64>> {
        np3(
            py,
            &self.inner.members,
            self.inner.model.n_features(),
            self.inner.model.nz(),
        )
    }

    /// The eigen-sensitivities to `delta_koopman` (raises `NearRepeatedEigenvaluesError`).
    fn eigen(&self, py: Python<'_>) -> PyResult<PyEigenSensitivity> {
        let (m, s) = (&*self.inner.model, &self.inner);
        let e = run(py, || {
            let spec = m.spectrum()?;
            let e = s.eigen()?;
            Ok((
                e.dlambda.clone(),
                e.delta_right(spec),
                e.delta_left(spec),
                e.c.clone(),
            ))
        })?;
        Ok(PyEigenSensitivity {
            dlambda: e.0,
            dxi: e.1,
            dw: e.2,
            c: e.3,
        })
    }

    /// `(D (Q, nz), note)`: `error(z) = Psi(z) D` of the `horizon`-step prediction, `note` says
    /// why a modal request used the direct formula (or is None).
    #[pyo3(signature = (method = "direct", n_modes = None, horizon = 1))]
    fn error_matrix<'py>(
        &self,
        py: Python<'py>,
        method: &str,
        n_modes: Option<usize>,
        horizon: u64,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Option<String>)> {
        let mth = self::method(method, n_modes)?;
        let s = &self.inner;
        let e = run(py, || s.error_matrix(mth, horizon))?;
        Ok((np2(py, e.d.as_ref()), e.fallback))
    }

    /// `(error, note)`: the estimated state error at the points, (nx,) or (n, nx).
    #[pyo3(signature = (x, u = None, method = "direct", n_modes = None, horizon = 1))]
    fn prediction_error<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: Option<&Bound<'py, PyAny>>,
        method: &str,
        n_modes: Option<usize>,
        horizon: u64,
    ) -> PyResult<(Bound<'py, PyAny>, Option<String>)> {
        let m = &*self.inner.model;
        let p = Points::extract(x, u, m.nx(), m.nu())?;
        self.error_at(py, &p, false, method, n_modes, horizon)
    }

    /// The same at features `psi` (n, Q) a user dictionary evaluated.
    #[pyo3(signature = (psi, method = "direct", n_modes = None, horizon = 1))]
    fn prediction_error_features<'py>(
        &self,
        py: Python<'py>,
        psi: &Bound<'py, PyAny>,
        method: &str,
        n_modes: Option<usize>,
        horizon: u64,
    ) -> PyResult<(Bound<'py, PyAny>, Option<String>)> {
        let p = Points::extract(psi, None, self.inner.model.n_features(), 0)?;
        self.error_at(py, &p, true, method, n_modes, horizon)
    }

    /// The band's standard deviation of the state error at the points, (nx,) or (n, nx).
    #[pyo3(signature = (x, u = None))]
    fn prediction_std<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let m = &*self.inner.model;
        let p = Points::extract(x, u, m.nx(), m.nu())?;
        self.std_at(py, &p, false)
    }

    /// The same at features `psi` (n, Q) a user dictionary evaluated.
    fn prediction_std_features<'py>(
        &self,
        py: Python<'py>,
        psi: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = Points::extract(psi, None, self.inner.model.n_features(), 0)?;
        self.std_at(py, &p, true)
    }

    /// The model with the estimated clean Koopman operator.
    fn corrected_model(&self) -> PyResult<PyFittedModel> {
        let k = self.inner.clean_koopman.clone();
        Ok(PyFittedModel {
            inner: Arc::new(self.inner.model.with_koopman(k).map_err(to_py)?),
        })
    }

    /// This estimate with its band widened by a relative standard uncertainty `tolerance` of
    /// the noise's scale (`noise` is the model it was computed with).
    fn with_noise_tolerance(
        &self,
        py: Python<'_>,
        noise: PyRef<'_, PyNoiseModel>,
        tolerance: f64,
    ) -> PyResult<PyNoiseSensitivity> {
        let noise = noise.inner.clone();
        let s = &self.inner;
        let inner = run(py, || s.with_noise_tolerance(&noise, tolerance))?;
        Ok(PyNoiseSensitivity::new(inner))
    }

    /// `(estimator, note)`: the per-step estimator (outputs 'state' or 'all').
    #[pyo3(signature = (outputs = "state", method = "direct", n_modes = None))]
    fn online(
        &self,
        py: Python<'_>,
        outputs: &str,
        method: &str,
        n_modes: Option<usize>,
    ) -> PyResult<(PyOnline, Option<String>)> {
        let mth = self::method(method, n_modes)?;
        let outs: Outputs = outputs.parse().map_err(to_py)?;
        let (m, s) = (&*self.inner.model, &self.inner);
        let (est, n_out, note) = run(py, || s.online(outs, mth))?;
        Ok((
            PyOnline {
                inner: est,
                nx: m.nx(),
                nu: m.nu(),
                n_out,
            },
            note,
        ))
    }
}

/// Eigen-sensitivities: `dlambda` (Q,), `dXi` (Q, Q), `dW*` (Q, Q), `C = W* dK Xi` (Q, Q).
#[pyclass(module = "koopfast._core", name = "EigenSensitivity", frozen)]
pub struct PyEigenSensitivity {
    dlambda: Vec<faer::c64>,
    dxi: faer::Mat<faer::c64>,
    dw: faer::Mat<faer::c64>,
    c: faer::Mat<faer::c64>,
}

#[pymethods]
impl PyEigenSensitivity {
    #[getter]
    fn delta_eigenvalues<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<faer::c64>> {
        np1(py, self.dlambda.clone())
    }
    #[getter]
    fn delta_eigenvectors<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<faer::c64>> {
        np2c(py, self.dxi.as_ref())
    }
    #[getter]
    fn delta_left_eigenvectors<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<faer::c64>> {
        np2c(py, self.dw.as_ref())
    }
    #[getter]
    fn coupling<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<faer::c64>> {
        np2c(py, self.c.as_ref())
    }
}

/// The per-step online estimator (immutable; one instance serves many threads).
#[pyclass(module = "koopfast._core", name = "OnlineEstimator", frozen)]
pub struct PyOnline {
    inner: OnlineEstimator,
    nx: usize,
    nu: usize,
    n_out: usize,
}

impl PyOnline {
    fn z(&self, x: &Bound<'_, PyAny>, u: &Bound<'_, PyAny>) -> PyResult<Points> {
        let p = Points::extract(x, Some(u), self.nx, self.nu)?;
        if !p.single {
            return Err(ShapeError::new_err(format!(
                "step takes one state x ({},) and input u ({},); use step_batch for many",
                self.nx, self.nu
            )));
        }
        Ok(p)
    }
}

#[pymethods]
impl PyOnline {
    /// One step at `(x, u)`: `(prediction, error, std)`, each (n_out,).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
    )> {
        let p = self.z(x, u)?;
        let n = self.n_out;
        // The step writes straight into three fresh numpy arrays (no buffers to copy out of).
        let (a, b, c) = (fresh1(py, n), fresh1(py, n), fresh1(py, n));
        {
            let contiguous = |e: numpy::AsSliceError| {
                pyo3::exceptions::PyRuntimeError::new_err(format!("internal: {e}"))
            };
            // SAFETY: the three arrays were just created here and are distinct, not yet visible
            // to any other code: these are the only references to their data.
            let (sa, sb, sc) = unsafe { (a.as_slice_mut(), b.as_slice_mut(), c.as_slice_mut()) };
            let (sa, sb, sc) = (
                sa.map_err(contiguous)?,
                sb.map_err(contiguous)?,
                sc.map_err(contiguous)?,
            );
            run_held(|| self.inner.step(&p.z, sa, sb, sc))?;
        }
        Ok((a, b, c))
    }

    /// The corrected one-step prediction `Psi (K - dK) B` (n_out,).
    fn corrected<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let p = self.z(x, u)?;
        let mut out = vec![0.0; self.n_out];
        run_held(|| self.inner.corrected(&p.z, &mut out))?;
        Ok(array1(py, out))
    }

    /// `X` (n, nx), `U` (n, nu) -> `(prediction, error, std)`, each (n, n_out).
    #[allow(clippy::type_complexity)]
    fn step_batch<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        u: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let p = Points::extract(x, Some(u), self.nx, self.nu)?;
        if p.single {
            return Err(ShapeError::new_err(format!(
                "step_batch takes X (n, {}) and U (n, {})",
                self.nx, self.nu
            )));
        }
        let (n, k) = (p.rows, self.n_out);
        let est = &self.inner;
        let (a, b, c) = run(py, || {
            let (mut a, mut b, mut c) = (vec![0.0; n * k], vec![0.0; n * k], vec![0.0; n * k]);
            est.step_batch(&p.z, &mut a, &mut b, &mut c, k)?;
            Ok((a, b, c))
        })?;
        Ok((p.output(py, a, k), p.output(py, b, k), p.output(py, c, k)))
    }

    #[getter]
    fn n_samples(&self) -> usize {
        self.inner.n_samples()
    }
    #[getter]
    fn n_out(&self) -> usize {
        self.n_out
    }
    #[getter]
    fn nx(&self) -> usize {
        self.nx
    }
    #[getter]
    fn nu(&self) -> usize {
        self.nu
    }
}
