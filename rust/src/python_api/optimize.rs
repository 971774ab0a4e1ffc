//! Bindings for the gear-ratio optimizer.

use numpy::{IntoPyArray, PyArrayMethods, PyReadonlyArrayDyn};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::{buf, out_array, to_py};
use crate::optimize::{self as opt, OptimizeArgs, OptimizeOutput, Options};
use crate::shapes::{square_matrices, square_matrices_n, vectors_n};

fn with_tail(shape: &[usize], tail: &[usize]) -> Vec<usize> {
    shape.iter().chain(tail).copied().collect()
}

/// Packs an `OptimizeOutput` as a dict of numpy arrays of the batch shape (plus trailing axes).
pub(crate) fn output_dict<'py>(py: Python<'py>, o: OptimizeOutput) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let n = o.n;
    d.set_item("A", out_array(py, with_tail(&o.shape, &[n, n]), o.a)?)?;
    d.set_item("M_r", out_array(py, with_tail(&o.shape, &[n, n]), o.m_r)?)?;
    d.set_item(
        "scalars",
        out_array(py, with_tail(&o.shape, &[opt::SCALARS.len()]), o.scalars)?,
    )?;
    d.set_item(
        "flags",
        o.flags
            .into_pyarray(py)
            .reshape(with_tail(&o.shape, &[opt::FLAGS.len()]))?,
    )?;
    d.set_item(
        "iterations",
        o.iterations.into_pyarray(py).reshape(o.shape.clone())?,
    )?;
    d.set_item(
        "status",
        o.status.into_pyarray(py).reshape(o.shape.clone())?,
    )?;
    Ok(d)
}

#[pyfunction]
#[pyo3(signature = (mm, jtwj, rotor_inertia, pattern, w_phi=None, tol=1e-12, max_iter=100, raise_errors=true))]
#[allow(clippy::too_many_arguments)]
fn optimize<'py>(
    py: Python<'py>,
    mm: PyReadonlyArrayDyn<'py, f64>,
    jtwj: PyReadonlyArrayDyn<'py, f64>,
    rotor_inertia: PyReadonlyArrayDyn<'py, f64>,
    pattern: PyReadonlyArrayDyn<'py, f64>,
    w_phi: Option<PyReadonlyArrayDyn<'py, f64>>,
    tol: f64,
    max_iter: u32,
    raise_errors: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let (mm_d, mm_s) = buf(&mm);
    let (j_d, j_s) = buf(&jtwj);
    let (r_d, r_s) = buf(&rotor_inertia);
    let (p_d, p_s) = buf(&pattern);
    let w = w_phi.as_ref().map(buf);
    let out = py
        .detach(|| {
            let (mm_op, n) = square_matrices("Mm", &mm_d, &mm_s)?;
            let args = OptimizeArgs {
                mm: mm_op,
                jtwj: square_matrices_n("JtWJ", &j_d, &j_s, n)?,
                rotor: vectors_n("rotor_inertia", &r_d, &r_s, n)?,
                pattern: square_matrices_n("pattern", &p_d, &p_s, n)?,
                w_phi: match &w {
                    Some((d, s)) => Some(vectors_n("w_phi", d, s, n)?),
                    None => None,
                },
                n,
            };
            opt::optimize(
                &args,
                &Options {
                    tol,
                    max_iter,
                    raise: raise_errors,
                },
            )
        })
        .map_err(to_py)?;
    output_dict(py, out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(optimize, m)?)?;
    Ok(())
}
