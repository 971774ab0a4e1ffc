//! The pyo3 binding: borrows numpy buffers zero-copy, releases the GIL around the kernels (which
//! parallelize with rayon's global pool) and maps the one `Error` type to `GearcapError`, once, here.
//! Argument conversion and friendlier shape handling for Python users live in `python/gearcap/`.
//! One file per kernel family; each exposes `register`.

use std::borrow::Cow;

use numpy::{IntoPyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::error::Error;

mod capacity;
mod optimize;
mod patterns;

create_exception!(
    _core,
    GearcapError,
    PyValueError,
    "Invalid input to a gearcap function (a ValueError)."
);

pub(crate) fn to_py(e: Error) -> PyErr {
    GearcapError::new_err(e.to_string())
}

/// Contiguous arrays are borrowed; anything else is copied once (correct, never an error).
pub(crate) fn buf<'a>(a: &'a PyReadonlyArrayDyn<'_, f64>) -> (Cow<'a, [f64]>, Vec<usize>) {
    let shape = a.shape().to_vec();
    match a.as_slice() {
        Ok(s) => (Cow::Borrowed(s), shape),
        Err(_) => (Cow::Owned(a.as_array().iter().copied().collect()), shape),
    }
}

/// The optional W_phi operand, shape (..., n), when the caller gave one.
pub(crate) fn optional_vectors<'a>(
    name: &'static str,
    w: &'a Option<(Cow<'_, [f64]>, Vec<usize>)>,
    n: usize,
) -> crate::Result<Option<crate::broadcast::Operand<'a>>> {
    w.as_ref()
        .map(|(d, s)| crate::shapes::vectors_n(name, d, s, n))
        .transpose()
}

pub(crate) fn out_array<'py>(
    py: Python<'py>,
    shape: Vec<usize>,
    data: Vec<f64>,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    data.into_pyarray(py).reshape(shape)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("GearcapError", m.py().get_type::<GearcapError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    capacity::register(m)?;
    optimize::register(m)?;
    patterns::register(m)?;
    Ok(())
}
