//! Thin pyo3 bindings: borrow numpy arrays, release the GIL around real work, map the core's one
//! error enum to Python exceptions. No math lives here.

mod control;

use std::panic::{catch_unwind, AssertUnwindSafe};

use faer::{c64, Mat, MatRef};
use koopfast::data::{Data, Trajectory};
use koopfast::dictionary::{
    AnyDictionary, Concat, Dictionary, Polynomial, RadialBasis, RbfKind, Trigonometric,
};
use koopfast::edmd::{self, EdmdFit, GramAccumulator};
use koopfast::eigen_sensitivity::{self as es, EigenSensitivity};
use koopfast::features::{FeatureMap, Precomputed};
use koopfast::linalg::Regularization;
use koopfast::noise::NoiseModel;
use koopfast::online::OnlineEstimator;
use koopfast::sensitivity::{self, Order};
use koopfast::spectrum::Spectrum;
use koopfast::KoopError;
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2,
    PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

create_exception!(
    _core,
    KoopfastError,
    PyValueError,
    "Base class of koopfast's errors (a ValueError)."
);
create_exception!(
    _core,
    ShapeError,
    KoopfastError,
    "An array has the wrong shape."
);
create_exception!(
    _core,
    NonFiniteError,
    KoopfastError,
    "An input has NaN or infinite values."
);
create_exception!(
    _core,
    NotEnoughDataError,
    KoopfastError,
    "Too few snapshots or pairs."
);
create_exception!(
    _core,
    NearRepeatedEigenvaluesError,
    KoopfastError,
    "Eigenvalues too close for the modal formulas."
);
create_exception!(
    _core,
    NumericalError,
    KoopfastError,
    "A numerical routine failed."
);
create_exception!(
    _core,
    UnsupportedError,
    KoopfastError,
    "No estimator of the requested kind exists for this dictionary and noise model."
);
create_exception!(
    _core,
    ResourceLimitError,
    KoopfastError,
    "A computation would exceed the configured memory limit."
);

pub(crate) fn to_py(e: KoopError) -> PyErr {
    let msg = e.to_string();
    match e {
        KoopError::Shape(_) => ShapeError::new_err(msg),
        KoopError::NonFinite(_) => NonFiniteError::new_err(msg),
        KoopError::NotEnoughData(_) => NotEnoughDataError::new_err(msg),
        KoopError::InvalidArgument(_) => KoopfastError::new_err(msg),
        KoopError::NearRepeatedEigenvalues(_) => NearRepeatedEigenvaluesError::new_err(msg),
        KoopError::Numerical(_) => NumericalError::new_err(msg),
        KoopError::Unsupported(_) => UnsupportedError::new_err(msg),
        KoopError::ResourceLimit(_) => ResourceLimitError::new_err(msg),
    }
}

/// Runs core work without the GIL; a panic becomes a `KoopfastError`, never a crash.
pub(crate) fn run<T: Send, F: Send + FnOnce() -> koopfast::Result<T>>(
    py: Python<'_>,
    f: F,
) -> PyResult<T> {
    py.detach(|| catch_unwind(AssertUnwindSafe(f)))
        .map_err(|p| {
            let what = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            KoopfastError::new_err(format!(
                "internal error in the Rust core (please report): {what}"
            ))
        })?
        .map_err(to_py)
}

pub(crate) fn slice2<'a>(a: &'a PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    a.as_slice()
        .map_err(|_| ShapeError::new_err(format!("{what} must be a C-contiguous float64 array")))
}

pub(crate) fn mat<'a>(a: &'a PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<MatRef<'a, f64>> {
    let s = a.shape();
    Ok(MatRef::from_row_major_slice(slice2(a, what)?, s[0], s[1]))
}

pub(crate) fn to_np2<'py>(py: Python<'py>, m: MatRef<'_, f64>) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((m.nrows(), m.ncols()), |(i, j)| m[(i, j)]).into_pyarray(py)
}

fn to_np2c<'py>(py: Python<'py>, m: MatRef<'_, c64>) -> Bound<'py, PyArray2<c64>> {
    Array2::from_shape_fn((m.nrows(), m.ncols()), |(i, j)| m[(i, j)]).into_pyarray(py)
}

fn to_np3<'py>(py: Python<'py>, ms: &[Mat<f64>]) -> Bound<'py, PyArray3<f64>> {
    let (r, c) = ms.first().map_or((0, 0), |m| (m.nrows(), m.ncols()));
    Array3::from_shape_fn((ms.len(), r, c), |(s, i, j)| ms[s][(i, j)]).into_pyarray(py)
}

fn regularization(rcond: Option<f64>, alpha: Option<f64>) -> PyResult<Regularization> {
    match (rcond, alpha) {
        (_, Some(alpha)) => Ok(Regularization::Tikhonov { alpha }),
        (Some(rcond), None) => Ok(Regularization::Pinv { rcond }),
        (None, None) => Err(KoopfastError::new_err(
            "give rcond (pseudo-inverse) or alpha (Tikhonov)",
        )),
    }
}

/// A built-in dictionary held in Rust.
#[pyclass(module = "koopfast._core", name = "Dictionary", frozen, from_py_object)]
#[derive(Clone)]
pub(crate) struct PyDictionary {
    pub(crate) inner: AnyDictionary,
}

#[pymethods]
impl PyDictionary {
    #[staticmethod]
    fn polynomial(nz: usize, degree: usize) -> PyResult<Self> {
        Ok(PyDictionary {
            inner: AnyDictionary::Polynomial(Polynomial::new(nz, degree).map_err(to_py)?),
        })
    }

    #[staticmethod]
    fn trigonometric(nz: usize, angles: Vec<usize>, multipliers: Vec<usize>) -> PyResult<Self> {
        let d = Trigonometric::new(nz, angles, multipliers).map_err(to_py)?;
        Ok(PyDictionary {
            inner: AnyDictionary::Trigonometric(d),
        })
    }

    #[staticmethod]
    fn radial_basis(
        centers: PyReadonlyArray2<'_, f64>,
        kind: &str,
        epsilon: f64,
    ) -> PyResult<Self> {
        let k = match kind {
            "thin_plate" => RbfKind::ThinPlate,
            "gaussian" => RbfKind::Gaussian,
            _ => {
                return Err(KoopfastError::new_err(format!(
                    "unknown RBF kind {kind:?}: use 'thin_plate' or 'gaussian'"
                )))
            }
        };
        let s = centers.shape();
        let c = slice2(&centers, "centers")?.to_vec();
        let d = RadialBasis::new(s[1], c, s[0], k, epsilon).map_err(to_py)?;
        Ok(PyDictionary {
            inner: AnyDictionary::RadialBasis(d),
        })
    }

    #[staticmethod]
    fn concat(parts: Vec<PyDictionary>) -> PyResult<Self> {
        let d = Concat::new(parts.into_iter().map(|p| p.inner).collect()).map_err(to_py)?;
        Ok(PyDictionary {
            inner: AnyDictionary::Concat(d),
        })
    }

    #[getter]
    fn n_features(&self) -> usize {
        Dictionary::n_features(&self.inner)
    }

    #[getter]
    fn dim_z(&self) -> usize {
        Dictionary::dim_z(&self.inner)
    }

    #[getter]
    fn selection(&self) -> Vec<usize> {
        Dictionary::selection(&self.inner)
    }

    /// Values (T, Q), and optionally the Jacobian (T, Q, nz) and second derivatives (T, Q, nz, nz).
    #[pyo3(signature = (z, jacobian = false, hessian = false))]
    fn evaluate<'py>(
        &self,
        py: Python<'py>,
        z: PyReadonlyArray2<'py, f64>,
        jacobian: bool,
        hessian: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (q, nz) = (self.n_features(), self.dim_z());
        let t = z.shape()[0];
        if z.shape()[1] != nz {
            return Err(ShapeError::new_err(format!(
                "z must have {nz} columns, got {}",
                z.shape()[1]
            )));
        }
        let zs = slice2(&z, "z")?;
        koopfast::error::check_finite("z", zs.iter().copied()).map_err(to_py)?;
        let d = &self.inner;
        let (psi, jac, hess) = run(py, || {
            let mut psi = vec![0.0; t * q];
            let mut jac = vec![0.0; if jacobian { t * q * nz } else { 0 }];
            let mut hess = vec![0.0; if hessian { t * q * nz * nz } else { 0 }];
            for r in 0..t {
                let j = jacobian.then(|| &mut jac[r * q * nz..(r + 1) * q * nz]);
                let h = hessian.then(|| &mut hess[r * q * nz * nz..(r + 1) * q * nz * nz]);
                d.eval(
                    &zs[r * nz..(r + 1) * nz],
                    &mut psi[r * q..(r + 1) * q],
                    j,
                    h,
                );
            }
            Ok((psi, jac, hess))
        })?;
        let out = PyDict::new(py);
        out.set_item(
            "values",
            Array2::from_shape_vec((t, q), psi)
                .map_err(|e| KoopfastError::new_err(e.to_string()))?
                .into_pyarray(py),
        )?;
        if jacobian {
            let a = numpy::ndarray::Array::from_shape_vec((t, q, nz), jac)
                .map_err(|e| KoopfastError::new_err(e.to_string()))?;
            out.set_item("jacobian", a.into_pyarray(py))?;
        }
        if hessian {
            let a = numpy::ndarray::Array::from_shape_vec((t, q, nz, nz), hess)
                .map_err(|e| KoopfastError::new_err(e.to_string()))?;
            out.set_item("hessian", a.into_pyarray(py))?;
        }
        Ok(out)
    }

    fn __repr__(&self) -> String {
        format!("Dictionary(Q={}, nz={})", self.n_features(), self.dim_z())
    }
}

/// Features of a user dictionary evaluated beforehand on every training trajectory.
#[pyclass(module = "koopfast._core", name = "PrecomputedFeatures", frozen)]
struct PyPrecomputed {
    inner: Precomputed,
}

#[pymethods]
impl PyPrecomputed {
    /// `values[k]` (T_k, Q), `jacobians[k]` (T_k, Q, nz), `hessians[k]` (T_k, Q, nz, nz) or None.
    #[new]
    #[pyo3(signature = (selection, values, jacobians, hessians = None))]
    fn new(
        selection: Vec<usize>,
        values: Vec<PyReadonlyArray2<'_, f64>>,
        jacobians: Vec<PyReadonlyArrayDyn<'_, f64>>,
        hessians: Option<Vec<PyReadonlyArrayDyn<'_, f64>>>,
    ) -> PyResult<Self> {
        let q = values.first().map_or(0, |v| v.shape()[1]);
        let nz = selection.len();
        let flat = |a: &PyReadonlyArrayDyn<'_, f64>| -> PyResult<Vec<f64>> {
            Ok(a.as_slice()
                .map_err(|_| ShapeError::new_err("features must be C-contiguous float64"))?
                .to_vec())
        };
        let psi = values
            .iter()
            .map(|v| Ok(slice2(v, "values")?.to_vec()))
            .collect::<PyResult<Vec<_>>>()?;
        let jac = jacobians.iter().map(flat).collect::<PyResult<Vec<_>>>()?;
        let hess = hessians
            .map(|h| h.iter().map(flat).collect::<PyResult<Vec<_>>>())
            .transpose()?;
        Ok(PyPrecomputed {
            inner: Precomputed::new(q, nz, selection, psi, jac, hess).map_err(to_py)?,
        })
    }
}

/// The feature map behind a Python argument: a built-in dictionary or precomputed features.
enum Features<'py> {
    Dict(PyRef<'py, PyDictionary>),
    Pre(PyRef<'py, PyPrecomputed>),
}

impl Features<'_> {
    fn get(&self) -> &dyn FeatureMap {
        match self {
            Features::Dict(d) => &d.inner,
            Features::Pre(p) => &p.inner,
        }
    }
}

fn features<'py>(obj: &Bound<'py, PyAny>) -> PyResult<Features<'py>> {
    if let Ok(d) = obj.extract::<PyRef<'py, PyDictionary>>() {
        return Ok(Features::Dict(d));
    }
    if let Ok(p) = obj.extract::<PyRef<'py, PyPrecomputed>>() {
        return Ok(Features::Pre(p));
    }
    Err(KoopfastError::new_err(
        "features must be a koopfast._core.Dictionary or PrecomputedFeatures",
    ))
}

/// Borrowed trajectories; the arrays stay alive (and read-only) while the slices are used.
struct Trajs<'py> {
    xs: Vec<PyReadonlyArray2<'py, f64>>,
    us: Vec<PyReadonlyArray2<'py, f64>>,
}

impl<'py> Trajs<'py> {
    fn data(&self, f: &Features<'_>) -> PyResult<Data<'_>> {
        let pre = match f {
            Features::Pre(p) => Some(&p.inner),
            Features::Dict(_) => None,
        };
        if self.xs.len() != self.us.len() {
            return Err(ShapeError::new_err(format!(
                "{} state arrays but {} input arrays",
                self.xs.len(),
                self.us.len()
            )));
        }
        let nx = self.xs.first().map_or(0, |x| x.shape()[1]);
        let nu = self.us.first().map_or(0, |u| u.shape()[1]);
        let mut ts = Vec::with_capacity(self.xs.len());
        for (k, (x, u)) in self.xs.iter().zip(&self.us).enumerate() {
            if x.shape()[1] != nx || u.shape()[1] != nu {
                return Err(ShapeError::new_err(format!(
                    "trajectory {k}: X is {:?} and U is {:?}, but the first has {nx} states and {nu} inputs",
                    x.shape(),
                    u.shape()
                )));
            }
            let len = x.shape()[0];
            ts.push(Trajectory {
                x: slice2(x, "X")?,
                u: slice2(u, "U")?,
                len,
            });
        }
        let data = Data::new(nx, nu, ts).map_err(to_py)?;
        if let Some(p) = pre {
            for (k, t) in data.trajectories.iter().enumerate() {
                if p.rows(k) != t.len {
                    return Err(ShapeError::new_err(format!(
                        "precomputed features of trajectory {k} have {} rows, X has {}",
                        p.rows(k),
                        t.len
                    )));
                }
            }
        }
        Ok(data)
    }
}

fn fit_dict<'py>(py: Python<'py>, f: &EdmdFit) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("koopman_operator", to_np2(py, f.k.as_ref()))?;
    d.set_item("gram", to_np2(py, f.g.as_ref()))?;
    d.set_item("cross", to_np2(py, f.a.as_ref()))?;
    d.set_item("rank", f.inverse.rank)?;
    d.set_item(
        "singular_values",
        PyArray1::from_vec(py, f.inverse.singular_values.clone()),
    )?;
    d.set_item("n_pairs", f.n_pairs)?;
    Ok(d)
}

/// Fits EDMDc: `xs[k]` (T_k, nx), `us[k]` (T_k, nu). Returns a dict of the fitted matrices.
#[pyfunction]
#[pyo3(signature = (features, xs, us, rcond = None, alpha = None))]
fn fit<'py>(
    py: Python<'py>,
    features: &Bound<'py, PyAny>,
    xs: Vec<PyReadonlyArray2<'py, f64>>,
    us: Vec<PyReadonlyArray2<'py, f64>>,
    rcond: Option<f64>,
    alpha: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let reg = regularization(rcond, alpha)?;
    let f = self::features(features)?;
    let fm = f.get();
    let t = Trajs { xs, us };
    let data = t.data(&f)?;
    let r = run(py, || edmd::fit(fm, &data, reg))?;
    fit_dict(py, &r)
}

/// An accumulator's identity in its state: (dictionary fingerprint or None, Q, nx, nu).
type AccState = (Option<u64>, usize, usize, usize);

/// Mergeable sums of a fit over chunks of a data set.
#[pyclass(module = "koopfast._core", name = "GramAccumulator")]
struct PyGramAccumulator {
    inner: GramAccumulator,
}

#[pymethods]
impl PyGramAccumulator {
    #[new]
    fn new(n_features: usize) -> PyResult<Self> {
        Ok(PyGramAccumulator {
            inner: GramAccumulator::new(n_features).map_err(to_py)?,
        })
    }

    fn accumulate<'py>(
        &mut self,
        py: Python<'py>,
        features: &Bound<'py, PyAny>,
        xs: Vec<PyReadonlyArray2<'py, f64>>,
        us: Vec<PyReadonlyArray2<'py, f64>>,
    ) -> PyResult<()> {
        let f = self::features(features)?;
        let fm = f.get();
        let t = Trajs { xs, us };
        let data = t.data(&f)?;
        let acc = &mut self.inner;
        run(py, || acc.accumulate(fm, &data))
    }

    fn merge(&mut self, other: PyRef<'_, PyGramAccumulator>) -> PyResult<()> {
        self.inner.merge(&other.inner).map_err(to_py)
    }

    #[pyo3(signature = (rcond = None, alpha = None))]
    fn fit<'py>(
        &self,
        py: Python<'py>,
        rcond: Option<f64>,
        alpha: Option<f64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let reg = regularization(rcond, alpha)?;
        let acc = &self.inner;
        let r = run(py, || acc.fit(reg))?;
        fit_dict(py, &r)
    }

    #[getter]
    fn n_pairs(&self) -> usize {
        self.inner.n_pairs
    }

    /// (g_sum, a_sum, n_pairs, identity), for pickling and sending to other processes.
    #[allow(clippy::type_complexity)]
    fn state<'py>(
        &self,
        py: Python<'py>,
    ) -> (
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
        usize,
        Option<AccState>,
    ) {
        (
            to_np2(py, self.inner.g_sum.as_ref()),
            to_np2(py, self.inner.a_sum.as_ref()),
            self.inner.n_pairs,
            self.inner
                .identity
                .map(|i| (i.dictionary, i.n_features, i.nx, i.nu)),
        )
    }

    #[staticmethod]
    #[pyo3(signature = (g_sum, a_sum, n_pairs, identity = None))]
    fn from_state(
        g_sum: PyReadonlyArray2<'_, f64>,
        a_sum: PyReadonlyArray2<'_, f64>,
        n_pairs: usize,
        identity: Option<AccState>,
    ) -> PyResult<Self> {
        let g = mat(&g_sum, "g_sum")?.to_owned();
        let a = mat(&a_sum, "a_sum")?.to_owned();
        if g.nrows() != g.ncols() || a.nrows() != g.nrows() || a.ncols() != g.ncols() {
            return Err(ShapeError::new_err(
                "g_sum and a_sum must be square of the same size",
            ));
        }
        Ok(PyGramAccumulator {
            inner: GramAccumulator {
                g_sum: g,
                a_sum: a,
                n_pairs,
                identity: identity.map(|(dictionary, n_features, nx, nu)| {
                    koopfast::identity::AccumulatorIdentity {
                        dictionary,
                        n_features,
                        nx,
                        nu,
                    }
                }),
            },
        })
    }
}

fn rebuild_fit(
    g: &PyReadonlyArray2<'_, f64>,
    a: &PyReadonlyArray2<'_, f64>,
    n_pairs: usize,
    reg: Regularization,
) -> PyResult<EdmdFit> {
    EdmdFit::from_gram(
        mat(g, "gram")?.to_owned(),
        mat(a, "cross")?.to_owned(),
        n_pairs,
        reg,
    )
    .map_err(to_py)
}

fn delta_dict<'py>(py: Python<'py>, d: &sensitivity::DeltaKoopman) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    out.set_item("delta_koopman", to_np2(py, d.dk.as_ref()))?;
    out.set_item("delta_gram", to_np2(py, d.dg.as_ref()))?;
    out.set_item("delta_cross", to_np2(py, d.da.as_ref()))?;
    out.set_item("perturbed_rank", d.perturbed_rank)?;
    Ok(out)
}

/// First-order `dK` for explicit state perturbations `dxs[k]` (T_k, nx).
#[pyfunction]
#[pyo3(signature = (features, xs, us, gram, cross, dxs, rcond = None, alpha = None))]
#[allow(clippy::too_many_arguments)]
fn delta_koopman<'py>(
    py: Python<'py>,
    features: &Bound<'py, PyAny>,
    xs: Vec<PyReadonlyArray2<'py, f64>>,
    us: Vec<PyReadonlyArray2<'py, f64>>,
    gram: PyReadonlyArray2<'py, f64>,
    cross: PyReadonlyArray2<'py, f64>,
    dxs: Vec<PyReadonlyArray2<'py, f64>>,
    rcond: Option<f64>,
    alpha: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let reg = regularization(rcond, alpha)?;
    let f = self::features(features)?;
    let fm = f.get();
    let t = Trajs { xs, us };
    let data = t.data(&f)?;
    let fit = rebuild_fit(&gram, &cross, data.n_pairs(), reg)?;
    let d: Vec<&[f64]> = dxs
        .iter()
        .map(|a| slice2(a, "dX"))
        .collect::<PyResult<_>>()?;
    let r = run(py, || sensitivity::delta_koopman(fm, &data, &fit, &d))?;
    delta_dict(py, &r)
}

fn noise_model(
    kind: &str,
    a: PyReadonlyArrayDyn<'_, f64>,
    b: Option<PyReadonlyArrayDyn<'_, f64>>,
) -> PyResult<NoiseModel> {
    let v = |x: &PyReadonlyArrayDyn<'_, f64>| -> PyResult<Vec<f64>> {
        Ok(x.as_slice()
            .map_err(|_| ShapeError::new_err("noise parameters must be C-contiguous float64"))?
            .to_vec())
    };
    let need_b = || {
        b.as_ref().ok_or_else(|| {
            KoopfastError::new_err(format!("{kind} noise needs two parameter arrays"))
        })
    };
    match kind {
        "uniform" => Ok(NoiseModel::Uniform {
            low: v(&a)?,
            high: v(need_b()?)?,
        }),
        "gaussian" => Ok(NoiseModel::Gaussian {
            mean: v(&a)?,
            std: v(need_b()?)?,
        }),
        "samples" => {
            let s = a.shape();
            if s.len() != 2 {
                return Err(ShapeError::new_err(
                    "noise samples must be a 2-D (S, nx) array",
                ));
            }
            Ok(NoiseModel::Samples {
                rows: v(&a)?,
                nx: s[1],
            })
        }
        _ => Err(KoopfastError::new_err(format!(
            "unknown noise kind {kind:?}: use 'uniform', 'gaussian' or 'samples'"
        ))),
    }
}

/// Expected `dK` under a noise model, to `order` 1 or 2.
#[pyfunction]
#[pyo3(signature = (features, xs, us, gram, cross, kind, p1, p2, order, rcond = None, alpha = None))]
#[allow(clippy::too_many_arguments)]
fn noise_mean_delta_koopman<'py>(
    py: Python<'py>,
    features: &Bound<'py, PyAny>,
    xs: Vec<PyReadonlyArray2<'py, f64>>,
    us: Vec<PyReadonlyArray2<'py, f64>>,
    gram: PyReadonlyArray2<'py, f64>,
    cross: PyReadonlyArray2<'py, f64>,
    kind: &str,
    p1: PyReadonlyArrayDyn<'py, f64>,
    p2: Option<PyReadonlyArrayDyn<'py, f64>>,
    order: u8,
    rcond: Option<f64>,
    alpha: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let reg = regularization(rcond, alpha)?;
    let order = match order {
        1 => Order::First,
        2 => Order::Second,
        o => {
            return Err(KoopfastError::new_err(format!(
                "order must be 1 or 2, got {o}"
            )))
        }
    };
    let noise = noise_model(kind, p1, p2)?;
    let f = self::features(features)?;
    let fm = f.get();
    let t = Trajs { xs, us };
    let data = t.data(&f)?;
    let fit = rebuild_fit(&gram, &cross, data.n_pairs(), reg)?;
    let r = run(py, || {
        sensitivity::noise_mean_delta_koopman(fm, &data, &fit, &noise, order)
    })?;
    delta_dict(py, &r)
}

/// First-order responses `dK_s B` (S, Q, nz) to `n_samples` zero-mean noise draws.
#[pyfunction]
#[pyo3(signature = (features, xs, us, gram, cross, kind, p1, p2, n_samples, seed, rcond = None, alpha = None))]
#[allow(clippy::too_many_arguments)]
fn noise_ensemble<'py>(
    py: Python<'py>,
    features: &Bound<'py, PyAny>,
    xs: Vec<PyReadonlyArray2<'py, f64>>,
    us: Vec<PyReadonlyArray2<'py, f64>>,
    gram: PyReadonlyArray2<'py, f64>,
    cross: PyReadonlyArray2<'py, f64>,
    kind: &str,
    p1: PyReadonlyArrayDyn<'py, f64>,
    p2: Option<PyReadonlyArrayDyn<'py, f64>>,
    n_samples: usize,
    seed: u64,
    rcond: Option<f64>,
    alpha: Option<f64>,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let reg = regularization(rcond, alpha)?;
    let noise = noise_model(kind, p1, p2)?;
    let f = self::features(features)?;
    let fm = f.get();
    let t = Trajs { xs, us };
    let data = t.data(&f)?;
    let fit = rebuild_fit(&gram, &cross, data.n_pairs(), reg)?;
    let r = run(py, || {
        sensitivity::noise_ensemble(fm, &data, &fit, &noise, n_samples, seed)
    })?;
    if r.is_empty() {
        let q = fm.n_features();
        return Ok(Array3::<f64>::zeros((0, q, data.nz())).into_pyarray(py));
    }
    Ok(to_np3(py, &r))
}

/// Spectrum of K: dict with eigenvalues (Q,), eigenvectors Xi (Q, Q), left_eigenvectors W* (Q, Q),
/// min_gap, condition.
#[pyfunction]
fn spectrum<'py>(py: Python<'py>, k: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyDict>> {
    let km = mat(&k, "K")?;
    let s = run(py, || Spectrum::new(km))?;
    let d = PyDict::new(py);
    d.set_item(
        "eigenvalues",
        Array1::from_vec(s.eigenvalues.clone()).into_pyarray(py),
    )?;
    d.set_item("eigenvectors", to_np2c(py, s.xi.as_ref()))?;
    d.set_item("left_eigenvectors", to_np2c(py, s.w.as_ref()))?;
    d.set_item("min_gap", s.min_gap)?;
    d.set_item("condition", s.condition)?;
    Ok(d)
}

/// Eigen-sensitivities of K to dK: dict with delta_eigenvalues (Q,), delta_eigenvectors (Q, Q),
/// delta_left_eigenvectors (Q, Q), and the coupling C = W* dK Xi.
#[pyfunction]
fn eigen_sensitivity<'py>(
    py: Python<'py>,
    k: PyReadonlyArray2<'py, f64>,
    dk: PyReadonlyArray2<'py, f64>,
    gap_tol: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let (km, dkm) = (mat(&k, "K")?, mat(&dk, "dK")?);
    let (s, e) = run(py, || {
        let s = Spectrum::new(km)?;
        let e = EigenSensitivity::new(&s, dkm, gap_tol)?;
        Ok((s, e))
    })?;
    let d = PyDict::new(py);
    d.set_item(
        "delta_eigenvalues",
        Array1::from_vec(e.dlambda.clone()).into_pyarray(py),
    )?;
    d.set_item(
        "delta_eigenvectors",
        to_np2c(py, e.delta_right(&s).as_ref()),
    )?;
    d.set_item(
        "delta_left_eigenvectors",
        to_np2c(py, e.delta_left(&s).as_ref()),
    )?;
    d.set_item("coupling", to_np2c(py, e.c.as_ref()))?;
    Ok(d)
}

/// `D_r` (Q, nz) of the modal prediction error with the modes `kept`.
#[pyfunction]
fn modal_error_matrix<'py>(
    py: Python<'py>,
    k: PyReadonlyArray2<'py, f64>,
    dk: PyReadonlyArray2<'py, f64>,
    selection: Vec<usize>,
    kept: Vec<usize>,
    gap_tol: f64,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (km, dkm) = (mat(&k, "K")?, mat(&dk, "dK")?);
    let q = km.nrows();
    if selection.iter().chain(&kept).any(|&i| i >= q) {
        return Err(KoopfastError::new_err(format!(
            "selection and kept modes must be below Q = {q}"
        )));
    }
    let m = run(py, || {
        let s = Spectrum::new(km)?;
        let e = EigenSensitivity::new(&s, dkm, gap_tol)?;
        e.modal_error_matrix(&s, &selection, &kept)
    })?;
    Ok(to_np2(py, m.as_ref()))
}

/// `d(K^n) B` (Q, nz): by the divided-difference modal formula (`modal=True`) or by the exact
/// power sum.
#[pyfunction]
fn horizon_error_matrix<'py>(
    py: Python<'py>,
    k: PyReadonlyArray2<'py, f64>,
    dk: PyReadonlyArray2<'py, f64>,
    selection: Vec<usize>,
    n: usize,
    modal: bool,
    gap_tol: f64,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (km, dkm) = (mat(&k, "K")?, mat(&dk, "dK")?);
    let q = km.nrows();
    if km.ncols() != q || dkm.nrows() != q || dkm.ncols() != q {
        return Err(ShapeError::new_err(format!(
            "K and dK must both be {q} x {q}"
        )));
    }
    if selection.iter().any(|&i| i >= q) {
        return Err(KoopfastError::new_err(format!(
            "selection must be below Q = {q}"
        )));
    }
    let m = run(py, || {
        if modal {
            let s = Spectrum::new(km)?;
            let e = EigenSensitivity::new(&s, dkm, gap_tol)?;
            e.horizon_error_matrix(&s, &selection, n)
        } else {
            let b = edmd::select_columns(Mat::<f64>::identity(q, q).as_ref(), &selection);
            es::power_delta(km, dkm, b.as_ref(), n)
        }
    })?;
    Ok(to_np2(py, m.as_ref()))
}

/// The paper's per-element tensors (c_lambda (Q, Q, Q), c_xi (Q, Q, Q, Q), c_w (Q, Q, Q, Q)),
/// indexed [q, a, b(, r)]; refused for Q > max_q.
#[pyfunction]
#[pyo3(signature = (k, max_q = 24))]
#[allow(clippy::type_complexity)]
fn paper_tensors<'py>(
    py: Python<'py>,
    k: PyReadonlyArray2<'py, f64>,
    max_q: usize,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let km = mat(&k, "K")?;
    let q = km.nrows();
    let (cl, cx, cw) = run(py, || {
        let s = Spectrum::new(km)?;
        es::paper_tensors(&s, max_q, 1e-8)
    })?;
    let e = |e: numpy::ndarray::ShapeError| KoopfastError::new_err(e.to_string());
    let cl = numpy::ndarray::Array::from_shape_vec((q, q, q), cl)
        .map_err(e)?
        .into_pyarray(py)
        .into_any();
    let cx = numpy::ndarray::Array::from_shape_vec((q, q, q, q), cx)
        .map_err(e)?
        .into_pyarray(py)
        .into_any();
    let cw = numpy::ndarray::Array::from_shape_vec((q, q, q, q), cw)
        .map_err(e)?
        .into_pyarray(py)
        .into_any();
    Ok((cl, cx, cw))
}

/// The per-step online estimator. `f = K B`, `d = dK B` (Q, nz), `ensemble` (S, Q, nz);
/// `n_out` outputs are reported (nx for the state).
#[pyclass(module = "koopfast._core", name = "OnlineEstimator")]
struct PyOnline {
    inner: OnlineEstimator,
    n_out: usize,
    z: Vec<f64>,
}

#[pymethods]
impl PyOnline {
    #[new]
    fn new(
        dictionary: PyRef<'_, PyDictionary>,
        f: PyReadonlyArray2<'_, f64>,
        d: PyReadonlyArray2<'_, f64>,
        ensemble: numpy::PyReadonlyArray3<'_, f64>,
        n_out: usize,
    ) -> PyResult<Self> {
        let fm = mat(&f, "F")?.to_owned();
        let dm = mat(&d, "D")?.to_owned();
        let sh = ensemble.shape();
        let es = ensemble
            .as_slice()
            .map_err(|_| ShapeError::new_err("ensemble must be C-contiguous"))?;
        let ens: Vec<Mat<f64>> = (0..sh[0])
            .map(|s| {
                MatRef::from_row_major_slice(
                    &es[s * sh[1] * sh[2]..(s + 1) * sh[1] * sh[2]],
                    sh[1],
                    sh[2],
                )
                .to_owned()
            })
            .collect();
        let inner =
            OnlineEstimator::new(dictionary.inner.clone(), &fm, &dm, &ens).map_err(to_py)?;
        let nz = inner.dim_z();
        if n_out == 0 || n_out > nz {
            return Err(KoopfastError::new_err(format!("n_out must be in 1..={nz}")));
        }
        Ok(PyOnline {
            inner,
            n_out,
            z: vec![0.0; nz],
        })
    }

    /// One step at (x, u): (prediction, error, std), each (n_out,).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<(
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
    )> {
        self.load(&x, &u)?;
        let n = self.n_out;
        let mut out = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        let [p, e, s] = &mut out;
        self.inner.step(&self.z, p, e, s);
        let [p, e, s] = out;
        Ok((
            PyArray1::from_vec(py, p),
            PyArray1::from_vec(py, e),
            PyArray1::from_vec(py, s),
        ))
    }

    /// The prediction corrected by the estimated error (`K - dK`), (n_out,).
    fn corrected<'py>(
        &mut self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        u: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.load(&x, &u)?;
        let n = self.n_out;
        let (mut p, mut e, mut s) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        self.inner.step(&self.z, &mut p, &mut e, &mut s);
        Ok(PyArray1::from_vec(
            py,
            p.iter().zip(&e).map(|(a, b)| a - b).collect(),
        ))
    }

    /// Batch form: X (n, nx), U (n, nu) -> three (n, n_out) arrays.
    #[allow(clippy::type_complexity)]
    fn step_batch<'py>(
        &mut self,
        py: Python<'py>,
        x: PyReadonlyArray2<'py, f64>,
        u: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
    )> {
        let nz = self.inner.dim_z();
        let (n, nx, nu) = (x.shape()[0], x.shape()[1], u.shape()[1]);
        if u.shape()[0] != n || nx + nu != nz {
            return Err(ShapeError::new_err(format!(
                "X (n, nx) and U (n, nu) need the same n and nx + nu = {nz}"
            )));
        }
        let (xs, us) = (slice2(&x, "X")?, slice2(&u, "U")?);
        koopfast::error::check_finite("X", xs.iter().copied()).map_err(to_py)?;
        koopfast::error::check_finite("U", us.iter().copied()).map_err(to_py)?;
        let k = self.n_out;
        let est = &mut self.inner;
        let (p, e, s) = run(py, || {
            let (mut p, mut e, mut s) = (vec![0.0; n * k], vec![0.0; n * k], vec![0.0; n * k]);
            let mut z = vec![0.0; nz];
            for r in 0..n {
                z[..nx].copy_from_slice(&xs[r * nx..(r + 1) * nx]);
                z[nx..].copy_from_slice(&us[r * nu..(r + 1) * nu]);
                est.step(
                    &z,
                    &mut p[r * k..(r + 1) * k],
                    &mut e[r * k..(r + 1) * k],
                    &mut s[r * k..(r + 1) * k],
                );
            }
            Ok((p, e, s))
        })?;
        let a = |v: Vec<f64>| {
            Array2::from_shape_vec((n, k), v)
                .map(|a| a.into_pyarray(py))
                .map_err(|e| KoopfastError::new_err(e.to_string()))
        };
        Ok((a(p)?, a(e)?, a(s)?))
    }

    #[getter]
    fn n_samples(&self) -> usize {
        self.inner.n_samples()
    }
}

impl PyOnline {
    fn load(
        &mut self,
        x: &PyReadonlyArray1<'_, f64>,
        u: &PyReadonlyArray1<'_, f64>,
    ) -> PyResult<()> {
        let (xs, us) = (
            x.as_slice()
                .map_err(|_| ShapeError::new_err("x must be contiguous float64"))?,
            u.as_slice()
                .map_err(|_| ShapeError::new_err("u must be contiguous float64"))?,
        );
        if xs.len() + us.len() != self.z.len() {
            return Err(ShapeError::new_err(format!(
                "x and u must have {} entries together, got {} + {}",
                self.z.len(),
                xs.len(),
                us.len()
            )));
        }
        self.z[..xs.len()].copy_from_slice(xs);
        self.z[xs.len()..].copy_from_slice(us);
        if self.z.iter().any(|v| !v.is_finite()) {
            return Err(NonFiniteError::new_err("x or u has NaN or infinite values"));
        }
        Ok(())
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("KoopfastError", py.get_type::<KoopfastError>())?;
    m.add("ShapeError", py.get_type::<ShapeError>())?;
    m.add("NonFiniteError", py.get_type::<NonFiniteError>())?;
    m.add("NotEnoughDataError", py.get_type::<NotEnoughDataError>())?;
    m.add(
        "NearRepeatedEigenvaluesError",
        py.get_type::<NearRepeatedEigenvaluesError>(),
    )?;
    m.add("NumericalError", py.get_type::<NumericalError>())?;
    m.add("UnsupportedError", py.get_type::<UnsupportedError>())?;
    m.add("ResourceLimitError", py.get_type::<ResourceLimitError>())?;
    m.add_class::<PyDictionary>()?;
    m.add_class::<PyPrecomputed>()?;
    m.add_class::<PyGramAccumulator>()?;
    m.add_class::<PyOnline>()?;
    m.add_function(wrap_pyfunction!(fit, m)?)?;
    m.add_function(wrap_pyfunction!(delta_koopman, m)?)?;
    m.add_function(wrap_pyfunction!(noise_mean_delta_koopman, m)?)?;
    m.add_function(wrap_pyfunction!(noise_ensemble, m)?)?;
    m.add_function(wrap_pyfunction!(spectrum, m)?)?;
    m.add_function(wrap_pyfunction!(eigen_sensitivity, m)?)?;
    m.add_function(wrap_pyfunction!(modal_error_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(horizon_error_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(paper_tensors, m)?)?;
    control::register(m)?;
    Ok(())
}
