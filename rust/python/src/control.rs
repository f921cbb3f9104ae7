//! Bindings of the control refinement: `KoopmanRefiner.refine(x, u_o, target) -> u_hat`, one call
//! per control step, allocating only the returned array.

use koopfast::control::KoopmanRefiner;
use numpy::{PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::{slice2, to_py, PyDictionary};

fn vec1<'a>(a: &'a PyReadonlyArray1<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    a.as_slice().map_err(|_| {
        crate::ShapeError::new_err(format!("{what} must be a contiguous float64 array"))
    })
}

/// The Koopman layer of the hierarchical controller:
/// `u_hat = argmin_{lo <= u <= hi} sum_i w_i (pred_i(x, u) - target_i)^2 + sum_j rho_j (u_j - u_o_j)^2`
/// with `pred(x, u) = Psi([x, u]) F`, by projected Gauss-Newton.
///
/// `F` (Q, n_out), `weights` (n_out,), `rho` (nu,), `bounds` (nu, 2) as `[lo, hi]` rows.
#[pyclass(module = "koopfast._core", name = "KoopmanRefiner")]
pub(crate) struct PyRefiner {
    inner: KoopmanRefiner,
    u: Vec<f64>,
    iterations: usize,
    cost: f64,
}

#[pymethods]
impl PyRefiner {
    #[new]
    #[pyo3(signature = (dictionary, f, nx, weights, rho, bounds, iters = 20))]
    fn new(
        dictionary: PyRef<'_, PyDictionary>,
        f: PyReadonlyArray2<'_, f64>,
        nx: usize,
        weights: PyReadonlyArray1<'_, f64>,
        rho: PyReadonlyArray1<'_, f64>,
        bounds: PyReadonlyArray2<'_, f64>,
        iters: usize,
    ) -> PyResult<Self> {
        let q = koopfast::dictionary::Dictionary::n_features(&dictionary.inner);
        if f.shape()[0] != q {
            return Err(crate::ShapeError::new_err(format!(
                "F must have Q = {q} rows, got shape {:?}",
                f.shape()
            )));
        }
        let n_out = f.shape()[1];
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
            n_out,
            nx,
            vec1(&weights, "weights")?,
            vec1(&rho, "rho")?,
            &lo,
            &hi,
            iters,
        )
        .map_err(to_py)?;
        let nu = inner.nu();
        Ok(PyRefiner {
            inner,
            u: vec![0.0; nu],
            iterations: 0,
            cost: f64::NAN,
        })
    }

    /// The refined input (nu,) for state `x` (nx,), nominal input `u_o` (nu,), target (n_out,).
    fn refine<'py>(
        &mut self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u_o: PyReadonlyArray1<'py, f64>,
        target: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (xs, us, ts) = (vec1(&x, "x")?, vec1(&u_o, "u_o")?, vec1(&target, "target")?);
        let info = self.inner.refine(xs, us, ts, &mut self.u).map_err(to_py)?;
        self.iterations = info.iterations;
        self.cost = info.cost;
        Ok(PyArray1::from_slice(py, &self.u))
    }

    /// The model's one-step prediction `Psi([x, u]) F`, (n_out,).
    fn predict<'py>(
        &mut self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let mut out = vec![0.0; self.inner.n_out()];
        self.inner
            .predict(vec1(&x, "x")?, vec1(&u, "u")?, &mut out)
            .map_err(to_py)?;
        Ok(PyArray1::from_vec(py, out))
    }

    /// Gauss-Newton iterations of the last `refine`.
    #[getter]
    fn last_iterations(&self) -> usize {
        self.iterations
    }

    /// Cost at the input returned by the last `refine`.
    #[getter]
    fn last_cost(&self) -> f64 {
        self.cost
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
    fn n_out(&self) -> usize {
        self.inner.n_out()
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyRefiner>()?;
    Ok(())
}
