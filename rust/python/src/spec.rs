//! The core's one description of a dictionary or noise model ([`Spec`]) as Python values:
//! `(kind, {name: value})`, used to build, pickle and inspect them.

use koopfast::identity::{Spec, SpecValue};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyList, PyString, PyTuple};

use crate::convert::{npd, Values};
use crate::errors::KoopfastError;

/// `(kind, {name: value})`: integers as int, integer lists as list, reals as float, arrays as
/// read-only ndarrays, strings as str, nested specs as a list of such tuples.
pub fn spec_to_py<'py>(py: Python<'py>, spec: &Spec) -> PyResult<Bound<'py, PyTuple>> {
    let params = PyDict::new(py);
    for (name, v) in &spec.params {
        let value: Bound<'py, PyAny> = match v {
            SpecValue::Int(i) => i.into_pyobject(py)?.into_any(),
            SpecValue::Ints(v) => PyList::new(py, v)?.into_any(),
            SpecValue::Real(x) => PyFloat::new(py, *x).into_any(),
            SpecValue::Array { shape, data } => npd(py, shape, data.clone())?.into_any(),
            SpecValue::Text(t) => PyString::new(py, t).into_any(),
            SpecValue::List(l) => {
                let items = l
                    .iter()
                    .map(|s| spec_to_py(py, s))
                    .collect::<PyResult<Vec<_>>>()?;
                PyList::new(py, items)?.into_any()
            }
        };
        params.set_item(name, value)?;
    }
    (spec.kind.as_str(), params).into_pyobject(py)
}

/// The spec `kind` with `params` (a mapping of name to value, converted as [`spec_to_py`]
/// writes them; any real array-like is an array).
pub fn spec_from_py(kind: &str, params: &Bound<'_, PyDict>) -> PyResult<Spec> {
    let mut out = Vec::with_capacity(params.len());
    for (name, value) in params.iter() {
        let name: String = name
            .extract()
            .map_err(|_| PyTypeError::new_err("spec parameter names must be strings"))?;
        let v = value_from_py(&name, &value)?;
        out.push((name, v));
    }
    Ok(Spec {
        kind: kind.to_string(),
        params: out,
    })
}

fn is_integer(obj: &Bound<'_, PyAny>) -> bool {
    !obj.is_instance_of::<PyFloat>()
        && !obj.hasattr("shape").unwrap_or(false)
        && obj.hasattr("__index__").unwrap_or(false)
}

fn int_from_py(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<usize> {
    let v: i128 = obj.call_method0("__index__")?.extract().map_err(|_| {
        KoopfastError::new_err(format!("{name} must be an integer that fits 64 bits"))
    })?;
    usize::try_from(v)
        .map_err(|_| KoopfastError::new_err(format!("{name} must be an integer >= 0, got {v}")))
}

fn value_from_py(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<SpecValue> {
    if obj.is_instance_of::<PyBool>() {
        return Err(PyTypeError::new_err(format!(
            "{name} must be a number or an array, got a bool"
        )));
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(SpecValue::Text(s.to_string()));
    }
    if is_integer(obj) {
        return Ok(SpecValue::Int(int_from_py(name, obj)?));
    }
    let items: Option<Vec<Bound<'_, PyAny>>> = if let Ok(l) = obj.cast::<PyList>() {
        Some(l.iter().collect())
    } else {
        obj.cast::<PyTuple>().ok().map(|t| t.iter().collect())
    };
    if let Some(items) = items {
        if items.is_empty() {
            return Ok(SpecValue::Ints(Vec::new()));
        }
        if items.iter().all(|i| i.cast::<PyTuple>().is_ok()) {
            let specs = items
                .iter()
                .enumerate()
                .map(|(k, i)| {
                    let t = i.cast::<PyTuple>()?;
                    let bad =
                        || PyTypeError::new_err(format!("{name}[{k}] must be (kind, params)"));
                    if t.len() != 2 {
                        return Err(bad());
                    }
                    let kind: String = t.get_item(0)?.extract().map_err(|_| bad())?;
                    let params = t.get_item(1)?;
                    let params = params.cast::<PyDict>().map_err(|_| bad())?;
                    spec_from_py(&kind, params)
                })
                .collect::<PyResult<Vec<_>>>()?;
            return Ok(SpecValue::List(specs));
        }
        if items
            .iter()
            .all(|i| is_integer(i) && !i.is_instance_of::<PyBool>())
        {
            let v = items
                .iter()
                .enumerate()
                .map(|(k, i)| int_from_py(&format!("{name}[{k}]"), i))
                .collect::<PyResult<Vec<_>>>()?;
            return Ok(SpecValue::Ints(v));
        }
    }
    if obj.is_instance_of::<PyFloat>() {
        return Ok(SpecValue::Real(obj.extract()?));
    }
    let v = Values::extract(obj, name)?;
    Ok(SpecValue::Array {
        shape: v.shape().to_vec(),
        data: v.slice().to_vec(),
    })
}
