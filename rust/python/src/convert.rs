//! numpy <-> core conversion: array-likes in (coerced to contiguous float64 once, with one wording
//! per error), fresh read-only arrays out.

use faer::{c64, Mat, MatRef};
use koopfast::data::{Data, Trajectory};
use numpy::ndarray::{Array1, Array2, Array3, ArrayD, IxDyn};
use numpy::npyffi::flags::NPY_ARRAY_WRITEABLE;
use numpy::{
    IntoPyArray, PyArray, PyArray1, PyArray2, PyArray3, PyArrayDyn, PyArrayMethods,
    PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::errors::ShapeError;

/// Arrays of at most this many values are copied in and out instead of borrowed and handed over:
/// for a control step's few values the copy costs less than numpy's borrow tracker, and a fresh
/// numpy-owned array less than one that keeps a Rust `Vec` alive.
const SMALL: usize = 64;

/// A (n,) array of `v`: numpy-owned (a copy) when short, else `v`'s buffer handed over.
pub fn array1(py: Python<'_>, v: Vec<f64>) -> Bound<'_, PyArray1<f64>> {
    if v.len() <= SMALL {
        PyArray1::from_slice(py, &v)
    } else {
        PyArray1::from_vec(py, v)
    }
}

/// A fresh zero-filled (n,) numpy array, for a call to write its outputs into.
pub fn fresh1(py: Python<'_>, n: usize) -> Bound<'_, PyArray1<f64>> {
    PyArray1::zeros(py, n, false)
}

/// A float64 array-like (an array or nesting of real numbers: bool, integer or float, in any
/// layout or byte order), as contiguous row-major values with its shape. Borrowed from the
/// caller's array when it already is aligned float64; complex numbers (whose imaginary part a
/// cast would drop), strings, dates and ragged nesting are a `TypeError` naming the argument.
pub struct Values<'py> {
    array: Option<numpy::PyReadonlyArrayDyn<'py, f64>>,
    copy: Option<Vec<f64>>,
    shape: Vec<usize>,
}

impl<'py> Values<'py> {
    pub fn extract(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<Self> {
        let array = match obj.cast::<PyArrayDyn<f64>>() {
            // A short contiguous array (a control step's state): copied under the GIL, which
            // costs less than registering and releasing a borrow with numpy's borrow tracker.
            Ok(a) if a.is_aligned() && a.is_c_contiguous() && a.len() <= SMALL => {
                if let Ok(v) = a.to_vec() {
                    return Ok(Values {
                        array: None,
                        shape: a.shape().to_vec(),
                        copy: Some(v),
                    });
                }
                readonly_borrow(a, name)?
            }
            // The common case, at no cost beyond the type check (the bulk calls' path).
            Ok(a) if a.is_aligned() => readonly_borrow(a, name)?,
            _ => {
                // A flat list of Python floats and ints (a state given by hand) skips numpy.
                if let Some(v) = flat_numbers(obj) {
                    return Ok(Values {
                        array: None,
                        shape: vec![v.len()],
                        copy: Some(v),
                    });
                }
                coerce(obj, name)?
            }
        };
        // `as_slice` also accepts Fortran order; only C order is row-major.
        let copy = if array.is_c_contiguous() && array.as_slice().is_ok() {
            None
        } else {
            Some(array.as_array().iter().copied().collect())
        };
        Ok(Values {
            shape: array.shape().to_vec(),
            array: Some(array),
            copy,
        })
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn ndim(&self) -> usize {
        self.shape.len()
    }

    pub fn slice(&self) -> &[f64] {
        match (&self.copy, &self.array) {
            (Some(c), _) => c,
            // Contiguous: checked at extraction.
            (None, Some(a)) => a.as_slice().unwrap_or(&[]),
            (None, None) => &[],
        }
    }
}

/// The values of a list or tuple whose items are all exactly Python floats or ints (no bool, no
/// numpy scalar, no nesting), or None (then numpy converts it). An int beyond the float range is
/// left to numpy too.
fn flat_numbers(obj: &Bound<'_, PyAny>) -> Option<Vec<f64>> {
    use pyo3::types::{PyFloat, PyInt, PyList, PyTuple};
    let items = if let Ok(l) = obj.cast::<PyList>() {
        l.iter().collect::<Vec<_>>()
    } else if let Ok(t) = obj.cast::<PyTuple>() {
        t.iter().collect::<Vec<_>>()
    } else {
        return None;
    };
    items
        .iter()
        .map(|item| {
            if item.is_exact_instance_of::<PyFloat>() || item.is_exact_instance_of::<PyInt>() {
                item.extract::<f64>().ok()
            } else {
                None
            }
        })
        .collect()
}

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_default()
}

fn readonly_borrow<'py>(
    a: &Bound<'py, PyArrayDyn<f64>>,
    name: &str,
) -> PyResult<numpy::PyReadonlyArrayDyn<'py, f64>> {
    a.try_readonly()
        .map_err(|e| pyo3::exceptions::PyTypeError::new_err(format!("{name} cannot be read: {e}")))
}

/// Anything but an aligned float64 array, through numpy: `asarray`, a check that its dtype holds
/// real numbers (or Python objects, converted one by one), then an aligned C-contiguous float64
/// copy.
fn coerce<'py>(
    obj: &Bound<'py, PyAny>,
    name: &str,
) -> PyResult<numpy::PyReadonlyArrayDyn<'py, f64>> {
    let py = obj.py();
    let np = py.import("numpy")?;
    let refuse = |detail: String| {
        pyo3::exceptions::PyTypeError::new_err(format!(
            "{name} must be an array of real numbers, got {detail}"
        ))
    };
    let arr = np
        .call_method1("asarray", (obj,))
        .map_err(|e| refuse(format!("{} ({e})", type_name(obj))))?;
    let dtype = arr.getattr("dtype")?;
    let kind: String = dtype.getattr("kind")?.extract()?;
    if !matches!(kind.as_str(), "b" | "i" | "u" | "f" | "O") {
        return Err(refuse(format!("{} of dtype {dtype}", type_name(obj))));
    }
    let kwargs = pyo3::types::PyDict::new(py);
    kwargs.set_item("dtype", np.getattr("float64")?)?;
    kwargs.set_item("requirements", "CA")?;
    let f = np
        .call_method("require", (arr,), Some(&kwargs))
        .map_err(|e| refuse(format!("{} ({e})", type_name(obj))))?;
    let f = f.cast_into::<PyArrayDyn<f64>>().map_err(PyErr::from)?;
    readonly_borrow(&f, name)
}

/// Query points `z = [x, u]`: `x` (nx,) with `u` (nu,) for one point, or (n, nx) with (n, nu)
/// for a batch; `u` may be omitted for an autonomous model (nu = 0), or `x` may hold the whole
/// `z` rows (nx + nu columns) when `u` is None.
pub struct Points {
    pub z: Vec<f64>,
    pub rows: usize,
    pub single: bool,
}

impl Points {
    pub fn extract(
        x: &Bound<'_, PyAny>,
        u: Option<&Bound<'_, PyAny>>,
        nx: usize,
        nu: usize,
    ) -> PyResult<Self> {
        if let Some(p) = Self::one_point(x, u, nx, nu) {
            return Ok(p);
        }
        let xv = Values::extract(x, "x")?;
        let single = xv.ndim() == 1;
        let (rows, xcols) = match xv.shape() {
            [c] => (1, *c),
            [r, c] => (*r, *c),
            s => {
                return Err(ShapeError::new_err(format!(
                    "x must be ({nx},) or (n, {nx}), got shape {s:?}"
                )))
            }
        };
        let nz = nx + nu;
        let uv = match u {
            Some(u) if !u.is_none() => Some(Values::extract(u, "u")?),
            _ => None,
        };
        let Some(uv) = uv else {
            if xcols == nz {
                return Ok(Points {
                    z: xv.slice().to_vec(),
                    rows,
                    single,
                });
            }
            return Err(ShapeError::new_err(if nu == 0 {
                format!("x must be ({nx},) or (n, {nx}), got shape {:?}", xv.shape())
            } else {
                format!(
                    "u must be ({nu},) or (n, {nu}) with x (or give z = [x, u] rows of {nz} columns); got x of shape {:?} and no u",
                    xv.shape()
                )
            }));
        };
        if xcols != nx {
            return Err(ShapeError::new_err(format!(
                "x must be ({nx},) or (n, {nx}), got shape {:?}",
                xv.shape()
            )));
        }
        // One column of inputs may come as a 1-D array of n values.
        let ucols_ok = match uv.shape() {
            [c] if single => *c == nu,
            [n] if !single && nu == 1 => *n == rows,
            [r, c] if !single => *r == rows && *c == nu,
            _ => false,
        };
        if !ucols_ok {
            return Err(ShapeError::new_err(format!(
                "u must be ({nu},) or (n, {nu}) matching x of shape {:?}, got shape {:?}",
                xv.shape(),
                uv.shape()
            )));
        }
        let (xs, us) = (xv.slice(), uv.slice());
        let mut z = Vec::with_capacity(rows * nz);
        for r in 0..rows {
            z.extend_from_slice(&xs[r * nx..(r + 1) * nx]);
            z.extend_from_slice(&us[r * nu..(r + 1) * nu]);
        }
        Ok(Points { z, rows, single })
    }

    /// A control step's point: `x` (nx,) and `u` (nu,) both aligned contiguous float64 arrays,
    /// copied straight into `z` (anything else, errors included, takes the general path).
    fn one_point(
        x: &Bound<'_, PyAny>,
        u: Option<&Bound<'_, PyAny>>,
        nx: usize,
        nu: usize,
    ) -> Option<Self> {
        fn ok<'py>(a: &Bound<'py, PyAny>, n: usize) -> Option<Bound<'py, PyArray1<f64>>> {
            a.cast::<PyArray1<f64>>()
                .ok()
                .filter(|a| a.len() == n && a.is_aligned() && a.is_c_contiguous())
                .cloned()
        }
        let (xa, ua) = (ok(x, nx)?, ok(u?, nu)?);
        let mut z = Vec::with_capacity(nx + nu);
        // SAFETY: read and copied at once while the GIL is held (as `to_vec` does); no reference
        // to the arrays' data outlives this statement.
        unsafe {
            z.extend_from_slice(xa.as_slice().ok()?);
            z.extend_from_slice(ua.as_slice().ok()?);
        }
        Some(Points {
            z,
            rows: 1,
            single: true,
        })
    }

    /// `values` (rows x k, row-major) as a read-only (k,) or (rows, k) array.
    pub fn output<'py>(&self, py: Python<'py>, values: Vec<f64>, k: usize) -> Bound<'py, PyAny> {
        if self.single {
            readonly(array1(py, values)).into_any()
        } else {
            readonly(
                Array2::from_shape_vec((self.rows, k), values)
                    .expect("rows x k values")
                    .into_pyarray(py),
            )
            .into_any()
        }
    }
}

/// Marks a fresh array read-only, so that editing an attribute's array in place is an error
/// instead of a silent no-op (the model keeps its own copy).
pub fn readonly<T, D>(a: Bound<'_, PyArray<T, D>>) -> Bound<'_, PyArray<T, D>> {
    // SAFETY: `a` is a valid array object that this module just created and nobody borrows.
    unsafe {
        (*a.as_array_ptr()).fields.flags &= !NPY_ARRAY_WRITEABLE;
    }
    a
}

pub fn mat_ref<'a>(a: &'a PyReadonlyArray2<'_, f64>, name: &str) -> PyResult<MatRef<'a, f64>> {
    let s = a.shape();
    Ok(MatRef::from_row_major_slice(slice2(a, name)?, s[0], s[1]))
}

/// A (rows, cols) float64 array-like as an owned matrix.
pub fn matrix(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Mat<f64>> {
    let v = Values::extract(obj, name)?;
    let (r, c) = match v.shape() {
        [r, c] => (*r, *c),
        s => {
            return Err(ShapeError::new_err(format!(
                "{name} must be a 2-D array, got shape {s:?}"
            )))
        }
    };
    let s = v.slice();
    Ok(Mat::from_fn(r, c, |i, j| s[i * c + j]))
}

/// A 1-D float64 array-like as a vector.
pub fn vector(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<f64>> {
    let v = Values::extract(obj, name)?;
    if v.ndim() != 1 {
        return Err(ShapeError::new_err(format!(
            "{name} must be a 1-D array, got shape {:?}",
            v.shape()
        )));
    }
    Ok(v.slice().to_vec())
}

pub fn np2<'py>(py: Python<'py>, m: MatRef<'_, f64>) -> Bound<'py, PyArray2<f64>> {
    readonly(Array2::from_shape_fn((m.nrows(), m.ncols()), |(i, j)| m[(i, j)]).into_pyarray(py))
}

pub fn np2c<'py>(py: Python<'py>, m: MatRef<'_, c64>) -> Bound<'py, PyArray2<c64>> {
    readonly(Array2::from_shape_fn((m.nrows(), m.ncols()), |(i, j)| m[(i, j)]).into_pyarray(py))
}

pub fn np1<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>) -> Bound<'py, PyArray1<T>> {
    readonly(Array1::from_vec(v).into_pyarray(py))
}

/// `(S, r, c)` from S matrices of one shape (`(0, r, c)` when empty).
pub fn np3<'py>(py: Python<'py>, ms: &[Mat<f64>], r: usize, c: usize) -> Bound<'py, PyArray3<f64>> {
    readonly(Array3::from_shape_fn((ms.len(), r, c), |(s, i, j)| ms[s][(i, j)]).into_pyarray(py))
}

/// A row-major buffer as a read-only array of the given shape.
pub fn npd<'py, T: numpy::Element>(
    py: Python<'py>,
    shape: &[usize],
    v: Vec<T>,
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let a = ArrayD::from_shape_vec(IxDyn(shape), v)
        .map_err(|e| ShapeError::new_err(format!("internal shape error: {e}")))?;
    Ok(readonly(a.into_pyarray(py)))
}

/// Row-major contiguous data of a validated 2-D float64 array (the Python layer coerces the
/// training trajectories once, at the boundary).
pub fn slice2<'a>(a: &'a PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    let err = || ShapeError::new_err(format!("{what} must be a C-contiguous float64 array"));
    if !a.is_c_contiguous() {
        return Err(err());
    }
    a.as_slice().map_err(|_| err())
}

/// A 2-D float64 array, borrowed when it already is aligned and C-contiguous, else converted
/// once (arrays from pickles or Dask's out-of-band frames may be unaligned views): what the
/// streaming passes read row-major.
pub struct Rows2<'py>(pub PyReadonlyArray2<'py, f64>);

impl<'a, 'py> FromPyObject<'a, 'py> for Rows2<'py> {
    type Error = PyErr;

    fn extract(ob: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        if let Ok(a) = ob.cast::<numpy::PyArray2<f64>>() {
            // SAFETY: reading the flags of a live array object.
            let aligned = unsafe {
                (*a.as_array_ptr()).fields.flags & numpy::npyffi::flags::NPY_ARRAY_ALIGNED != 0
            };
            if aligned && a.is_c_contiguous() {
                return Ok(Rows2(a.try_readonly().map_err(|e| {
                    pyo3::exceptions::PyTypeError::new_err(format!("array cannot be read: {e}"))
                })?));
            }
        }
        let any = ob.to_owned();
        let v = coerce(&any, "array")?;
        if v.ndim() != 2 {
            return Err(ShapeError::new_err(format!(
                "expected a 2-D array (snapshots as rows), got shape {:?}",
                v.shape()
            )));
        }
        let a2 = v
            .as_untyped()
            .clone()
            .cast_into::<numpy::PyArray2<f64>>()
            .map_err(PyErr::from)?;
        Ok(Rows2(a2.try_readonly().map_err(|e| {
            pyo3::exceptions::PyTypeError::new_err(format!("array cannot be read: {e}"))
        })?))
    }
}

/// Borrowed trajectories as validated core data (the Python layer coerced each array to a
/// C-contiguous float64 2-D array).
pub fn data<'a>(xs: &'a [Rows2<'_>], us: &'a [Rows2<'_>]) -> PyResult<Data<'a>> {
    if xs.len() != us.len() {
        return Err(ShapeError::new_err(format!(
            "{} state arrays but {} input arrays",
            xs.len(),
            us.len()
        )));
    }
    let nx = xs.first().map_or(0, |x| x.0.shape()[1]);
    let nu = us.first().map_or(0, |u| u.0.shape()[1]);
    let mut ts = Vec::with_capacity(xs.len());
    for (k, (x, u)) in xs
        .iter()
        .map(|a| &a.0)
        .zip(us.iter().map(|a| &a.0))
        .enumerate()
    {
        if x.shape()[1] != nx || u.shape()[1] != nu {
            return Err(ShapeError::new_err(format!(
                "trajectory {k}: X is {:?} and U is {:?}, but the first has {nx} states and {nu} inputs",
                x.shape(),
                u.shape()
            )));
        }
        ts.push(Trajectory {
            x: slice2(x, "X")?,
            u: slice2(u, "U")?,
            len: x.shape()[0],
        });
    }
    Data::new(nx, nu, ts).map_err(crate::errors::to_py)
}
