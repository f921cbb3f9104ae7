//! Dictionaries: the built-in ones held in Rust, and features a Python dictionary evaluated.

use koopfast::dictionary::{AnyDictionary, Dictionary};
use koopfast::features::{evaluate_rows, Precomputed};
use koopfast::identity::dictionary_fingerprint;
use koopfast::model::Features;
use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use crate::convert::{npd, slice2, Points, Rows2};
use crate::errors::{run, to_py, ShapeError};
use crate::spec::{spec_from_py, spec_to_py};

/// A built-in dictionary held in Rust (immutable).
#[pyclass(
    module = "koopfast._core",
    name = "DictionaryCore",
    frozen,
    from_py_object
)]
#[derive(Clone)]
pub struct PyDictionary {
    pub inner: AnyDictionary,
}

#[pymethods]
impl PyDictionary {
    /// The dictionary of kind `kind` with parameters `params` (a dict), every parameter
    /// validated in the core (see `koopfast::dictionary::AnyDictionary::from_spec`).
    #[staticmethod]
    fn from_spec(kind: &str, params: &Bound<'_, PyDict>) -> PyResult<Self> {
        let spec = spec_from_py(kind, params)?;
        Ok(PyDictionary {
            inner: AnyDictionary::from_spec(&spec).map_err(to_py)?,
        })
    }

    /// `(kind, {name: value})`: the description the dictionary is built from.
    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        spec_to_py(py, &self.inner.spec())
    }

    /// A fingerprint of the family and hyperparameters (the same in every process).
    #[getter]
    fn fingerprint(&self) -> u64 {
        dictionary_fingerprint(&self.inner)
    }

    /// The names of the `Q` features for coordinates of `z` named `names` (len nz).
    fn feature_names(&self, names: Vec<String>) -> PyResult<Vec<String>> {
        self.inner.feature_names(&names).map_err(to_py)
    }

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let ctor = py.get_type::<PyDictionary>().getattr("from_spec")?;
        Ok((ctor, spec_to_py(py, &self.inner.spec())?))
    }

    #[getter]
    fn n_features(&self) -> usize {
        self.inner.n_features()
    }

    #[getter]
    fn dim_z(&self) -> usize {
        self.inner.dim_z()
    }

    #[getter]
    fn selection(&self) -> Vec<usize> {
        self.inner.selection()
    }

    /// Values (T, Q), and on request the Jacobian (T, Q, nz) and second derivatives
    /// (T, Q, nz, nz), at the rows of `z` (T, nz).
    #[pyo3(signature = (z, jacobian = false, hessian = false))]
    fn evaluate(
        &self,
        py: Python<'_>,
        z: &Bound<'_, PyAny>,
        jacobian: bool,
        hessian: bool,
    ) -> PyResult<PyEvaluation> {
        let (q, nz) = (self.inner.n_features(), self.inner.dim_z());
        let p = Points::extract(z, None, nz, 0)?;
        if p.single {
            return Err(ShapeError::new_err(format!("z must be (T, {nz})")));
        }
        let t = p.rows;
        let d = &self.inner;
        let (psi, jac, hess) = run(py, || {
            let mut psi = vec![0.0; t * q];
            let mut jac = vec![0.0; if jacobian { t * q * nz } else { 0 }];
            let mut hess = vec![0.0; if hessian { t * q * nz * nz } else { 0 }];
            evaluate_rows(
                d,
                &p.z,
                t,
                &mut psi,
                jacobian.then_some(&mut jac[..]),
                hessian.then_some(&mut hess[..]),
            )?;
            Ok((psi, jac, hess))
        })?;
        let values = npd(py, &[t, q], psi)?.into_any().unbind();
        let jacobian = jacobian
            .then(|| npd(py, &[t, q, nz], jac).map(|a| a.into_any().unbind()))
            .transpose()?;
        let hessian = hessian
            .then(|| npd(py, &[t, q, nz, nz], hess).map(|a| a.into_any().unbind()))
            .transpose()?;
        Ok(PyEvaluation {
            values,
            jacobian,
            hessian,
        })
    }

    fn __repr__(&self) -> String {
        format!(
            "Dictionary(Q={}, nz={})",
            self.inner.n_features(),
            self.inner.dim_z()
        )
    }
}

/// A dictionary's features at T points: `values` (T, Q), `jacobian` (T, Q, nz) or None,
/// `hessian` (T, Q, nz, nz) or None.
#[pyclass(module = "koopfast._core", name = "Evaluation", frozen)]
pub struct PyEvaluation {
    #[pyo3(get)]
    values: Py<PyAny>,
    #[pyo3(get)]
    jacobian: Option<Py<PyAny>>,
    #[pyo3(get)]
    hessian: Option<Py<PyAny>>,
}

/// Features of a user dictionary evaluated beforehand on every training trajectory.
#[pyclass(module = "koopfast._core", name = "PrecomputedFeatures", frozen)]
pub struct PyPrecomputed {
    pub inner: Precomputed,
}

#[pymethods]
impl PyPrecomputed {
    /// `values[k]` (T_k, Q), `jacobians[k]` (T_k, Q, nz), `hessians[k]` (T_k, Q, nz, nz) or None.
    #[new]
    #[pyo3(signature = (selection, values, jacobians, hessians = None))]
    fn new(
        selection: Vec<usize>,
        values: Vec<Rows2<'_>>,
        jacobians: Vec<PyReadonlyArrayDyn<'_, f64>>,
        hessians: Option<Vec<PyReadonlyArrayDyn<'_, f64>>>,
    ) -> PyResult<Self> {
        let q = values.first().map_or(0, |v| v.0.shape()[1]);
        let nz = selection.len();
        let flat = |a: &PyReadonlyArrayDyn<'_, f64>| -> PyResult<Vec<f64>> {
            // Logical (row-major) order whatever the memory layout.
            Ok(a.as_array().iter().copied().collect())
        };
        let psi = values
            .iter()
            .map(|v| Ok(slice2(&v.0, "values")?.to_vec()))
            .collect::<PyResult<Vec<_>>>()?;
        let jac = jacobians.iter().map(flat).collect::<PyResult<Vec<_>>>()?;
        let hess = hessians
            .map(|h| h.iter().map(flat).collect::<PyResult<Vec<_>>>())
            .transpose()?;
        Ok(PyPrecomputed {
            inner: Precomputed::new(q, nz, selection, psi, jac, hess).map_err(to_py)?,
        })
    }

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let p = &self.inner;
        let (q, nz) = (
            koopfast::features::FeatureMap::n_features(p),
            koopfast::features::FeatureMap::dim_z(p),
        );
        let (mut vals, mut jacs, mut hess) = (Vec::new(), Vec::new(), Vec::new());
        let mut has_hess = false;
        for k in 0..p.n_trajectories() {
            let rows = p.rows(k);
            let (v, j, h) = p.parts(k);
            vals.push(npd(py, &[rows, q], v.to_vec())?);
            jacs.push(npd(py, &[rows, q, nz], j.to_vec())?);
            if let Some(h) = h {
                has_hess = true;
                hess.push(npd(py, &[rows, q, nz, nz], h.to_vec())?);
            }
        }
        let sel = koopfast::features::FeatureMap::selection(p);
        let args = (sel, vals, jacs, has_hess.then_some(hess)).into_pyobject(py)?;
        Ok((py.get_type::<PyPrecomputed>().into_any(), args))
    }
}

/// The core features behind a Python argument: a built-in dictionary or precomputed features.
pub fn features(obj: &Bound<'_, PyAny>) -> PyResult<Features> {
    if let Ok(d) = obj.cast::<PyDictionary>() {
        return Ok(Features::Dictionary(d.get().inner.clone()));
    }
    if let Ok(p) = obj.cast::<PyPrecomputed>() {
        return Ok(Features::Precomputed(p.get().inner.clone()));
    }
    Err(pyo3::exceptions::PyTypeError::new_err(
        "features must be a koopfast._core.DictionaryCore or PrecomputedFeatures",
    ))
}
