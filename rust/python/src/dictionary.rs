//! Dictionaries: the built-in ones held in Rust, and features a Python dictionary evaluated.

use koopfast::dictionary::{
    AnyDictionary, Concat, Dictionary, Polynomial, RadialBasis, RbfKind, Trigonometric,
};
use koopfast::features::{evaluate_rows, Precomputed};
use koopfast::model::Features;
use numpy::{PyReadonlyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::convert::{matrix, npd, slice2, Points, Rows2};
use crate::errors::{run, to_py, KoopfastError, ShapeError};

/// A built-in dictionary held in Rust (immutable).
#[pyclass(module = "koopfast._core", name = "Dictionary", frozen, from_py_object)]
#[derive(Clone)]
pub struct PyDictionary {
    pub inner: AnyDictionary,
}

fn rbf_kind(kind: &str) -> PyResult<RbfKind> {
    match kind {
        "thin_plate" => Ok(RbfKind::ThinPlate),
        "gaussian" => Ok(RbfKind::Gaussian),
        _ => Err(KoopfastError::new_err(format!(
            "unknown RBF kind {kind:?}: use 'thin_plate' or 'gaussian'"
        ))),
    }
}

/// The constructor call that rebuilds `d` (for pickling): a nested tuple.
fn spec<'py>(py: Python<'py>, d: &AnyDictionary) -> PyResult<Bound<'py, PyTuple>> {
    match d {
        AnyDictionary::Polynomial(p) => ("polynomial", p.dim_z(), p.degree()).into_pyobject(py),
        AnyDictionary::Trigonometric(t) => (
            "trigonometric",
            t.dim_z(),
            t.angles().to_vec(),
            t.multipliers().to_vec(),
        )
            .into_pyobject(py),
        AnyDictionary::RadialBasis(r) => {
            let kind = match r.kind() {
                RbfKind::ThinPlate => "thin_plate",
                RbfKind::Gaussian => "gaussian",
            };
            let c = npd(py, &[r.n_centers(), r.dim_z()], r.centers().to_vec())?;
            ("radial_basis", c, kind, r.epsilon()).into_pyobject(py)
        }
        AnyDictionary::Concat(c) => {
            let parts = c
                .parts()
                .iter()
                .map(|p| spec(py, p))
                .collect::<PyResult<Vec<_>>>()?;
            ("concat", parts).into_pyobject(py)
        }
    }
}

fn from_spec(spec: &Bound<'_, PyTuple>) -> PyResult<AnyDictionary> {
    let kind: String = spec.get_item(0)?.extract()?;
    let d: AnyDictionary = match kind.as_str() {
        "polynomial" => Polynomial::new(spec.get_item(1)?.extract()?, spec.get_item(2)?.extract()?)
            .map_err(to_py)?
            .into(),
        "trigonometric" => Trigonometric::new(
            spec.get_item(1)?.extract()?,
            spec.get_item(2)?.extract()?,
            spec.get_item(3)?.extract()?,
        )
        .map_err(to_py)?
        .into(),
        "radial_basis" => {
            let c = matrix(&spec.get_item(1)?, "centers")?;
            let (n, nz) = (c.nrows(), c.ncols());
            let flat = (0..n)
                .flat_map(|i| (0..nz).map(move |j| (i, j)))
                .map(|(i, j)| c[(i, j)])
                .collect();
            let kind: String = spec.get_item(2)?.extract()?;
            RadialBasis::new(nz, flat, n, rbf_kind(&kind)?, spec.get_item(3)?.extract()?)
                .map_err(to_py)?
                .into()
        }
        "concat" => {
            let parts: Vec<Bound<'_, PyTuple>> = spec.get_item(1)?.extract()?;
            Concat::new(parts.iter().map(from_spec).collect::<PyResult<_>>()?)
                .map_err(to_py)?
                .into()
        }
        other => {
            return Err(KoopfastError::new_err(format!(
                "unknown dictionary kind {other:?}"
            )))
        }
    };
    Ok(d)
}

#[pymethods]
impl PyDictionary {
    #[staticmethod]
    fn polynomial(nz: usize, degree: usize) -> PyResult<Self> {
        Ok(PyDictionary {
            inner: Polynomial::new(nz, degree).map_err(to_py)?.into(),
        })
    }

    #[staticmethod]
    fn trigonometric(nz: usize, angles: Vec<usize>, multipliers: Vec<usize>) -> PyResult<Self> {
        Ok(PyDictionary {
            inner: Trigonometric::new(nz, angles, multipliers)
                .map_err(to_py)?
                .into(),
        })
    }

    #[staticmethod]
    fn radial_basis(
        centers: PyReadonlyArray2<'_, f64>,
        kind: &str,
        epsilon: f64,
    ) -> PyResult<Self> {
        let s = centers.shape();
        let c = slice2(&centers, "centers")?.to_vec();
        Ok(PyDictionary {
            inner: RadialBasis::new(s[1], c, s[0], rbf_kind(kind)?, epsilon)
                .map_err(to_py)?
                .into(),
        })
    }

    #[staticmethod]
    fn concat(parts: Vec<PyDictionary>) -> PyResult<Self> {
        Ok(PyDictionary {
            inner: Concat::new(parts.into_iter().map(|p| p.inner).collect())
                .map_err(to_py)?
                .into(),
        })
    }

    #[staticmethod]
    fn _from_spec(spec: &Bound<'_, PyTuple>) -> PyResult<Self> {
        Ok(PyDictionary {
            inner: from_spec(spec)?,
        })
    }

    fn __reduce__<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let ctor = py.get_type::<PyDictionary>().getattr("_from_spec")?;
        Ok((ctor, PyTuple::new(py, [spec(py, &self.inner)?])?))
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
        "features must be a koopfast._core.Dictionary or PrecomputedFeatures",
    ))
}
