//! The pyo3 binding: borrows numpy buffers zero-copy, releases the GIL around the kernels (which
//! parallelize with rayon's global pool) and maps the one `Error` type to `GearcapError`, once, here.
//! Argument conversion and friendlier shape handling for Python users live in `python/gearcap/`.
//! One file per kernel family; each exposes `register`.

use std::borrow::Cow;

use numpy::ndarray::{ArrayViewD, IxDyn};
use numpy::{PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::error::Error;
use crate::pool;

mod bounded;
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

/// The owner of result columns handed to numpy (the arrays' base object): gives each buffer back
/// to `crate::pool` when numpy frees it, so that the next call reuses memory that is already
/// mapped (see `pool` for why).
#[pyclass(frozen, module = "gearcap._core")]
pub(crate) struct ResultBuffer {
    f: Vec<f64>,
    i: Vec<i64>,
}

impl Drop for ResultBuffer {
    fn drop(&mut self) {
        pool::give(std::mem::take(&mut self.f));
        pool::give(std::mem::take(&mut self.i));
    }
}

/// Element types of pooled result columns.
pub(crate) trait Pooled: pool::Word + numpy::Element {
    fn wrap(v: Vec<Self>) -> ResultBuffer;
    fn data(b: &ResultBuffer) -> &[Self];
}

impl Pooled for f64 {
    fn wrap(v: Vec<f64>) -> ResultBuffer {
        ResultBuffer {
            f: v,
            i: Vec::new(),
        }
    }
    fn data(b: &ResultBuffer) -> &[f64] {
        &b.f
    }
}

impl Pooled for i64 {
    fn wrap(v: Vec<i64>) -> ResultBuffer {
        ResultBuffer {
            f: Vec::new(),
            i: v,
        }
    }
    fn data(b: &ResultBuffer) -> &[i64] {
        &b.i
    }
}

/// A result column as a numpy array of `shape`, without a copy.
pub(crate) fn out_array<'py, T: Pooled>(
    py: Python<'py>,
    shape: Vec<usize>,
    data: Vec<T>,
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let owner = Bound::new(py, T::wrap(data))?;
    let base = owner.clone().into_any();
    let view = ArrayViewD::from_shape(IxDyn(&shape), T::data(owner.get()))
        .map_err(|e| PyValueError::new_err(format!("result shape {shape:?}: {e}")))?;
    // SAFETY: the buffer is owned by `owner`, which becomes the array's base object, so it lives as
    // long as the array; `owner` is frozen and its buffers are only touched again in its `Drop`,
    // so they are never reallocated while the array exists.
    Ok(unsafe { PyArrayDyn::borrow_from_array(&view, base) })
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("GearcapError", m.py().get_type::<GearcapError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    bounded::register(m)?;
    capacity::register(m)?;
    optimize::register(m)?;
    patterns::register(m)?;
    Ok(())
}
