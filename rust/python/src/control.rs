//! Bindings of the Koopman layer: `KoopmanRefiner.refine(x, u_o, target) -> u_hat` (the plain layer
//! of a given `F`) and `KoopmanLayer.step` (the layer built from a model and its correction), one
//! call per control step, allocating only the returned arrays. Both wrap the core's
//! `KoopmanLayer` in one [`Shared`] cell: its scratch buffers sit behind a mutex, so an object is
//! shared safely by several Python threads (each call locks it for the solve, with the GIL
//! released).

use std::sync::{Mutex, MutexGuard};

use koopfast::control::KoopmanRefiner;
use koopfast::trust::{positive_count, KoopmanLayer, LayerOptions, LayerStep, Reason, Trust};
use numpy::PyUntypedArrayMethods;
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use crate::convert::array1;
use crate::model::PyFittedModel;
use crate::sensitivity::PyNoiseSensitivity;
use crate::{run, slice2, PyDictionary};

fn vec1<'a>(a: &'a PyReadonlyArray1<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    a.as_slice().map_err(|_| {
        crate::ShapeError::new_err(format!("{what} must be a contiguous float64 array"))
    })
}

type StateAndJacobian<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray2<f64>>);

/// `bounds` (nu, 2) as `[lo, hi]` rows, split into `lo` and `hi`.
fn bound_columns(bounds: &PyReadonlyArray2<'_, f64>) -> PyResult<(Vec<f64>, Vec<f64>)> {
    let b = bounds.shape();
    if b[1] != 2 {
        return Err(crate::ShapeError::new_err(format!(
            "bounds must be (nu, 2) rows [lo, hi], got shape {b:?}"
        )));
    }
    let bs = slice2(bounds, "bounds")?;
    Ok((
        bs.iter().step_by(2).copied().collect(),
        bs.iter().skip(1).step_by(2).copied().collect(),
    ))
}

/// The core layer behind both Python classes (`KoopmanRefiner` is the plain layer of a given
/// `F`, `KoopmanLayer` the one built from a model and its correction): a mutex around the layer
/// and its last step, and the calls both expose.
struct Shared {
    cell: Mutex<Cell>,
    nx: usize,
    nu: usize,
    horizon: usize,
}

struct Cell {
    layer: KoopmanLayer,
    last: Option<LayerStep>,
}

impl Shared {
    fn new(layer: KoopmanLayer) -> Self {
        Shared {
            nx: layer.nx(),
            nu: layer.nu(),
            horizon: layer.horizon(),
            cell: Mutex::new(Cell { layer, last: None }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Cell> {
        // A panic inside a solve (a bug, reported as such by `run`) leaves only scratch buffers
        // behind, which every call overwrites: the poisoned state is safe to reuse.
        self.cell.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// One layer step: (applied u, refined u*, std, report), all nu.
    fn step(
        &self,
        py: Python<'_>,
        x: &PyReadonlyArray1<'_, f64>,
        u_o: &PyReadonlyArray1<'_, f64>,
        target: &PyReadonlyArray1<'_, f64>,
    ) -> PyResult<PyLayerStep> {
        let (xs, us, ts) = (vec1(x, "x")?, vec1(u_o, "u_o")?, vec1(target, "target")?);
        let nu = self.nu;
        let (mut u, mut refined, mut std) = (vec![0.0; nu], vec![0.0; nu], vec![0.0; nu]);
        let step = run(py, || {
            let mut c = self.lock();
            let s = c.layer.step(xs, us, ts, &mut u, &mut refined, &mut std)?;
            c.last = Some(s);
            Ok(s)
        })?;
        Ok(PyLayerStep {
            u,
            refined,
            std,
            step,
        })
    }

    /// The (corrected) model's `x^(H)` (nx) after holding `u` from `x`, with `d x^(H) / d u`
    /// (nx x nu, row-major) if `jacobian`.
    fn rollout(
        &self,
        py: Python<'_>,
        x: &PyReadonlyArray1<'_, f64>,
        u: &PyReadonlyArray1<'_, f64>,
        jacobian: bool,
    ) -> PyResult<(Vec<f64>, Vec<f64>)> {
        let (xs, us) = (vec1(x, "x")?, vec1(u, "u")?);
        let mut out = vec![0.0; self.nx];
        let mut jac = vec![0.0; if jacobian { self.nx * self.nu } else { 0 }];
        run(py, || {
            let j = jacobian.then_some(&mut jac[..]);
            self.lock().layer.refiner_mut().rollout(xs, us, &mut out, j)
        })?;
        Ok((out, jac))
    }

    /// The last step's report (by any thread), or None before the first.
    fn last(&self) -> Option<LayerStep> {
        self.lock().last
    }
}

/// The Koopman layer of the hierarchical controller: the input `u`, held for `horizon` holds,
/// that brings the model's state closest to `target`,
/// `u_hat = argmin_{lo <= u <= hi} sum_i w_i (x^(H)_i(x, u) - target_i)^2 + sum_j rho_j (u_j - u_o_j)^2`
/// with `x^(0) = x`, `x^(k+1) = Psi([x^(k), u]) F`, by projected Newton (the dictionary's
/// second derivatives).
///
/// `F` (Q, nx), `weights` (nx,), `rho` (nu,), `bounds` (nu, 2) as `[lo, hi]` rows.
#[pyclass(module = "koopfast._core", name = "KoopmanRefiner", frozen)]
pub(crate) struct PyRefiner {
    shared: Shared,
}

#[pymethods]
impl PyRefiner {
    #[new]
    #[pyo3(signature = (dictionary, f, nx, weights, rho, bounds, horizon = 1, iters = 20))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        dictionary: PyRef<'_, PyDictionary>,
        f: PyReadonlyArray2<'_, f64>,
        nx: usize,
        weights: PyReadonlyArray1<'_, f64>,
        rho: PyReadonlyArray1<'_, f64>,
        bounds: PyReadonlyArray2<'_, f64>,
        horizon: usize,
        iters: usize,
    ) -> PyResult<Self> {
        let q = koopfast::dictionary::Dictionary::n_features(&dictionary.inner);
        if f.shape() != [q, nx] {
            return Err(crate::ShapeError::new_err(format!(
                "F must be (Q, nx) = ({q}, {nx}) (the state columns of K B), got shape {:?}",
                f.shape()
            )));
        }
        let fs = slice2(&f, "F")?;
        let (lo, hi) = bound_columns(&bounds)?;
        let inner = KoopmanRefiner::new(
            dictionary.inner.clone(),
            fs,
            nx,
            horizon,
            vec1(&weights, "weights")?,
            vec1(&rho, "rho")?,
            &lo,
            &hi,
            iters,
        )
        .map_err(crate::to_py)?;
        Ok(PyRefiner {
            shared: Shared::new(KoopmanLayer::plain(inner)),
        })
    }

    /// The refined input (nu,) for state `x` (nx,), nominal input `u_o` (nu,), target (nx,).
    fn refine<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u_o: PyReadonlyArray1<'py, f64>,
        target: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let s = self.shared.step(py, &x, &u_o, &target)?;
        Ok(array1(py, s.u))
    }

    /// The model's state after holding `u` (nu,) for `horizon` holds from `x` (nx,): (nx,).
    fn rollout<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (out, _) = self.shared.rollout(py, &x, &u, false)?;
        Ok(array1(py, out))
    }

    /// The rollout `x^(H)` (nx,) and its Jacobian `d x^(H) / d u` (nx, nu).
    fn rollout_jacobian<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<StateAndJacobian<'py>> {
        let (out, jac) = self.shared.rollout(py, &x, &u, true)?;
        let jac = array1(py, jac).reshape([self.shared.nx, self.shared.nu])?;
        Ok((array1(py, out), jac))
    }

    /// Whether the last `refine` (by any thread) converged (not stopped by the iteration cap or
    /// a failed line search).
    #[getter]
    fn last_converged(&self) -> bool {
        self.shared.last().is_some_and(|s| s.converged)
    }

    /// Newton iterations of the last `refine` (by any thread).
    #[getter]
    fn last_iterations(&self) -> usize {
        self.shared.last().map_or(0, |s| s.iterations)
    }

    /// Cost at the input returned by the last `refine` (by any thread).
    #[getter]
    fn last_cost(&self) -> f64 {
        self.shared.last().map_or(f64::NAN, |s| s.cost)
    }

    #[getter]
    fn nx(&self) -> usize {
        self.shared.nx
    }

    #[getter]
    fn nu(&self) -> usize {
        self.shared.nu
    }

    #[getter]
    fn horizon(&self) -> usize {
        self.shared.horizon
    }
}

/// One step of the Koopman layer: what it applied and why.
#[pyclass(module = "koopfast._core", name = "LayerStep", frozen)]
pub(crate) struct PyLayerStep {
    u: Vec<f64>,
    refined: Vec<f64>,
    std: Vec<f64>,
    step: LayerStep,
}

#[pymethods]
impl PyLayerStep {
    /// The applied input (nu,).
    #[getter]
    fn u<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.u)
    }
    /// The refinement `u*` of the (corrected) model (nu,); `u_o` where it was not run.
    #[getter]
    fn refined<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.refined)
    }
    /// The band's standard deviation of `u*` (nu,); 0 without a band.
    #[getter]
    fn std<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.std)
    }
    /// 'trusted', 'shrunk' or 'fallback'.
    #[getter]
    fn status(&self) -> &'static str {
        self.step.status.name()
    }
    /// Why it shrank or fell back: 'band', 'support', 'model', 'numerical'; None if trusted.
    #[getter]
    fn reason(&self) -> Option<&'static str> {
        match self.step.reason {
            Reason::None => None,
            r => Some(r.name()),
        }
    }
    /// Newton iterations of the refinement (0 where it was not run).
    #[getter]
    fn iterations(&self) -> usize {
        self.step.iterations
    }
    /// Whether the refinement converged (False where it was not run).
    #[getter]
    fn converged(&self) -> bool {
        self.step.converged
    }
    /// Cost at `u*` (NaN where the refinement was not run).
    #[getter]
    fn cost(&self) -> f64 {
        self.step.cost
    }
    fn __repr__(&self) -> String {
        format!(
            "LayerStep(status={:?}, reason={:?}, u={:?}, refined={:?}, std={:?}, iterations={}, \
             converged={})",
            self.step.status.name(),
            self.step.reason.name(),
            self.u,
            self.refined,
            self.std,
            self.step.iterations,
            self.step.converged
        )
    }
}

/// The Koopman layer built in the core from a fitted model and, optionally, its correction
/// (`F = (K - dK) B`), with the trust checks (`trust='band'`) or without (`None`).
#[pyclass(module = "koopfast._core", name = "KoopmanLayer", frozen)]
pub(crate) struct PyKoopmanLayer {
    shared: Shared,
    trust: Trust,
    n_members: usize,
    model_fallback: Option<String>,
    support: Option<(Vec<f64>, Vec<f64>)>,
}

#[pymethods]
impl PyKoopmanLayer {
    #[new]
    #[pyo3(signature = (model, correction, weights, rho, bounds, horizon, iters, trust, trust_level))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        model: PyRef<'_, PyFittedModel>,
        correction: Option<PyRef<'_, PyNoiseSensitivity>>,
        weights: PyReadonlyArray1<'_, f64>,
        rho: PyReadonlyArray1<'_, f64>,
        bounds: PyReadonlyArray2<'_, f64>,
        horizon: i64,
        iters: i64,
        trust: Option<&str>,
        trust_level: f64,
    ) -> PyResult<Self> {
        let (lo, hi) = bound_columns(&bounds)?;
        let (w, r) = (vec1(&weights, "weights")?, vec1(&rho, "rho")?);
        let m = model.inner.clone();
        let corr = correction.as_ref().map(|c| c.core());
        let layer = run(py, || {
            let opts = LayerOptions {
                weights: w,
                rho: r,
                lo: &lo,
                hi: &hi,
                horizon: positive_count("horizon", horizon)?,
                iters: positive_count("iters", iters)?,
                trust: Trust::parse(trust)?,
                trust_level,
            };
            KoopmanLayer::new(&m, corr, &opts)
        })?;
        Ok(PyKoopmanLayer {
            trust: layer.trust(),
            n_members: layer.n_members(),
            model_fallback: layer.model_fallback().map(str::to_string),
            support: layer.support().map(|(a, b)| (a.to_vec(), b.to_vec())),
            shared: Shared::new(layer),
        })
    }

    /// One control step: the `LayerStep` at state `x` (nx,), nominal input `u_o` (nu,) and
    /// target (nx,).
    fn step(
        &self,
        py: Python<'_>,
        x: PyReadonlyArray1<'_, f64>,
        u_o: PyReadonlyArray1<'_, f64>,
        target: PyReadonlyArray1<'_, f64>,
    ) -> PyResult<PyLayerStep> {
        self.shared.step(py, &x, &u_o, &target)
    }

    /// The (corrected) model's state after holding `u` (nu,) for `horizon` holds from `x`.
    fn rollout<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (out, _) = self.shared.rollout(py, &x, &u, false)?;
        Ok(array1(py, out))
    }

    /// 'band' or None.
    #[getter]
    fn trust(&self) -> Option<&'static str> {
        match self.trust {
            Trust::None => None,
            Trust::Band => Some("band"),
        }
    }
    /// Band members the trust checks use (0 for the plain layer).
    #[getter]
    fn n_members(&self) -> usize {
        self.n_members
    }
    /// Why every step falls back to `u_o` (the model check), or None.
    #[getter]
    fn model_fallback(&self) -> Option<String> {
        self.model_fallback.clone()
    }
    /// Per-feature `(lo, hi)` (Q,) of the training data's features, or None.
    #[getter]
    fn support<'py>(&self, py: Python<'py>) -> Option<Range<'py>> {
        self.support
            .as_ref()
            .map(|(a, b)| (PyArray1::from_slice(py, a), PyArray1::from_slice(py, b)))
    }
    #[getter]
    fn nx(&self) -> usize {
        self.shared.nx
    }
    #[getter]
    fn nu(&self) -> usize {
        self.shared.nu
    }
    #[getter]
    fn horizon(&self) -> usize {
        self.shared.horizon
    }
}

type Range<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>);

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyRefiner>()?;
    m.add_class::<PyKoopmanLayer>()?;
    m.add_class::<PyLayerStep>()?;
    Ok(())
}
