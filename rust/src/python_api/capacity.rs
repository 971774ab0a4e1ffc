//! Bindings for acceleration capacity and its bound.

use numpy::{PyArrayDyn, PyReadonlyArrayDyn};
use pyo3::prelude::*;

use super::{buf, optional_vectors, out_array, to_py};
use crate::capacity::{self, CapacityArgs};
use crate::shapes::{square_matrices, square_matrices_n, vectors_n};

#[pyfunction]
#[pyo3(signature = (mm, jtwj, rotor_inertia, a, w_phi=None, log=false))]
fn acceleration_capacity<'py>(
    py: Python<'py>,
    mm: PyReadonlyArrayDyn<'py, f64>,
    jtwj: PyReadonlyArrayDyn<'py, f64>,
    rotor_inertia: PyReadonlyArrayDyn<'py, f64>,
    a: PyReadonlyArrayDyn<'py, f64>,
    w_phi: Option<PyReadonlyArrayDyn<'py, f64>>,
    log: bool,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let (mm_d, mm_s) = buf(&mm);
    let (j_d, j_s) = buf(&jtwj);
    let (r_d, r_s) = buf(&rotor_inertia);
    let (a_d, a_s) = buf(&a);
    let w = w_phi.as_ref().map(buf);
    let (shape, data) = py
        .detach(|| {
            let (mm_op, n) = square_matrices("Mm", &mm_d, &mm_s)?;
            let args = CapacityArgs {
                mm: mm_op,
                jtwj: square_matrices_n("JtWJ", &j_d, &j_s, n)?,
                rotor: vectors_n("rotor_inertia", &r_d, &r_s, n)?,
                a: square_matrices_n("A", &a_d, &a_s, n)?,
                w_phi: optional_vectors("w_phi", &w, n)?,
                n,
            };
            capacity::acceleration_capacity(&args, log)
        })
        .map_err(to_py)?;
    out_array(py, shape, data)
}

#[pyfunction]
#[pyo3(signature = (mm, jtwj, rotor_inertia, w_phi=None, log=false))]
fn capacity_bound<'py>(
    py: Python<'py>,
    mm: PyReadonlyArrayDyn<'py, f64>,
    jtwj: PyReadonlyArrayDyn<'py, f64>,
    rotor_inertia: PyReadonlyArrayDyn<'py, f64>,
    w_phi: Option<PyReadonlyArrayDyn<'py, f64>>,
    log: bool,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let (mm_d, mm_s) = buf(&mm);
    let (j_d, j_s) = buf(&jtwj);
    let (r_d, r_s) = buf(&rotor_inertia);
    let w = w_phi.as_ref().map(buf);
    let (shape, data) = py
        .detach(|| {
            let (mm_op, n) = square_matrices("Mm", &mm_d, &mm_s)?;
            let empty: [f64; 0] = [];
            let args = CapacityArgs {
                mm: mm_op,
                jtwj: square_matrices_n("JtWJ", &j_d, &j_s, n)?,
                rotor: vectors_n("rotor_inertia", &r_d, &r_s, n)?,
                // the bound does not look at A; an empty batch of zero items keeps the struct whole
                a: crate::broadcast::Operand::new("A", &empty, vec![0], n * n)?,
                w_phi: optional_vectors("w_phi", &w, n)?,
                n,
            };
            capacity::capacity_bound(&args, log)
        })
        .map_err(to_py)?;
    out_array(py, shape, data)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(acceleration_capacity, m)?)?;
    m.add_function(wrap_pyfunction!(capacity_bound, m)?)?;
    Ok(())
}
