//! Bindings of the control refinement: `KoopmanRefiner.refine(x, u_o, target) -> u_hat`, one call
//! per control step, allocating only the returned array. The refiner's scratch buffers sit behind
//! a mutex, so the object is shared safely by several Python threads (each call locks it for the
//! few microseconds of the solve, with the GIL released).

use std::sync::{Mutex, MutexGuard};

use koopfast::control::KoopmanRefiner;
use numpy::PyUntypedArrayMethods;
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use crate::{run, slice2, PyDictionary};

fn vec1<'a>(a: &'a PyReadonlyArray1<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    a.as_slice().map_err(|_| {
        crate::ShapeError::new_err(format!("{what} must be a contiguous float64 array"))
    })
}

type StateAndJacobian<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray2<f64>>);

struct State {
    inner: KoopmanRefiner,
    iterations: usize,
    cost: f64,
}

/// The Koopman layer of the hierarchical controller: the input `u`, held for `horizon` holds,
/// that brings the model's state closest to `target`,
/// `u_hat = argmin_{lo <= u <= hi} sum_i w_i (x^(H)_i(x, u) - target_i)^2 + sum_j rho_j (u_j - u_o_j)^2`
/// with `x^(0) = x`, `x^(k+1) = Psi([x^(k), u]) F`, by projected Gauss-Newton.
///
/// `F` (Q, nx), `weights` (nx,), `rho` (nu,), `bounds` (nu, 2) as `[lo, hi]` rows.
#[pyclass(module = "koopfast._core", name = "KoopmanRefiner", frozen)]
pub(crate) struct PyRefiner {
    state: Mutex<State>,
    nx: usize,
    nu: usize,
    horizon: usize,
}

impl PyRefiner {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic inside a solve (a bug, reported as such by `run`) leaves only scratch buffers
        // behind, which every call overwrites: the poisoned state is safe to reuse.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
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
        let b = bounds.shape();
        if b[1] != 2 {
            return Err(crate::ShapeError::new_err(format!(
                "bounds must be (nu, 2) rows [lo, hi], got shape {b:?}"
            )));
        }
        let bs = slice2(&bounds, "bounds")?;
        let lo: Vec<f64> = bs.iter().step_by(2).copied().collect();
        let hi: Vec<f64> = bs.iter().skip(1).step_by(2).copied().collect();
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
        let nu = inner.nu();
        Ok(PyRefiner {
            state: Mutex::new(State {
                inner,
                iterations: 0,
                cost: f64::NAN,
            }),
            nx,
            nu,
            horizon,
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
        let (xs, us, ts) = (vec1(&x, "x")?, vec1(&u_o, "u_o")?, vec1(&target, "target")?);
        let out = PyArray1::<f64>::zeros(py, self.nu, false);
        {
            let mut rw = out.readwrite();
            let u = rw.as_slice_mut()?;
            run(py, || {
                let mut st = self.lock();
                let info = st.inner.refine(xs, us, ts, u)?;
                st.iterations = info.iterations;
                st.cost = info.cost;
                Ok(())
            })?;
        }
        Ok(out)
    }

    /// The model's state after holding `u` (nu,) for `horizon` holds from `x` (nx,): (nx,).
    fn rollout<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (xs, us) = (vec1(&x, "x")?, vec1(&u, "u")?);
        let out = PyArray1::<f64>::zeros(py, self.nx, false);
        {
            let mut rw = out.readwrite();
            let o = rw.as_slice_mut()?;
            run(py, || self.lock().inner.rollout(xs, us, o, None))?;
        }
        Ok(out)
    }

    /// The rollout `x^(H)` (nx,) and its Jacobian `d x^(H) / d u` (nx, nu).
    fn rollout_jacobian<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<StateAndJacobian<'py>> {
        let (xs, us) = (vec1(&x, "x")?, vec1(&u, "u")?);
        let out = PyArray1::<f64>::zeros(py, self.nx, false);
        let jac = PyArray2::<f64>::zeros(py, [self.nx, self.nu], false);
        {
            let (mut rw, mut rj) = (out.readwrite(), jac.readwrite());
            let o = rw.as_slice_mut()?;
            let j = rj.as_slice_mut()?;
            run(py, || self.lock().inner.rollout(xs, us, o, Some(j)))?;
        }
        Ok((out, jac))
    }

    /// Gauss-Newton iterations of the last `refine` (by any thread).
    #[getter]
    fn last_iterations(&self) -> usize {
        self.lock().iterations
    }

    /// Cost at the input returned by the last `refine` (by any thread).
    #[getter]
    fn last_cost(&self) -> f64 {
        self.lock().cost
    }

    #[getter]
    fn nx(&self) -> usize {
        self.nx
    }

    #[getter]
    fn nu(&self) -> usize {
        self.nu
    }

    #[getter]
    fn horizon(&self) -> usize {
        self.horizon
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyRefiner>()?;
    Ok(())
}
