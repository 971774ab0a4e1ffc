//! Bindings for the gear-ratio optimizer.

use numpy::{IntoPyArray, PyArrayMethods, PyReadonlyArrayDyn};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::{buf, optional_vectors, out_array, to_py};
use crate::broadcast::Operand;
use crate::error::Error;
use crate::optimize::postures::{
    optimize_postures as optimize_postures_kernel, PostureArgs, PostureObjective,
};
use crate::optimize::{self as opt, OptimizeArgs, OptimizeOutput, Options};
use crate::shapes::{square_matrices, square_matrices_n, vectors_n};

fn with_tail(shape: &[usize], tail: &[usize]) -> Vec<usize> {
    shape.iter().chain(tail).copied().collect()
}

/// Packs an `OptimizeOutput` as a dict of numpy arrays of the batch shape (A and M_r with two
/// trailing axes); every column is handed over without a copy.
pub(crate) fn output_dict<'py>(
    py: Python<'py>,
    mut o: OptimizeOutput,
) -> PyResult<Bound<'py, PyDict>> {
    use std::mem::take;
    let d = PyDict::new(py);
    let n = o.n;
    let shape = take(&mut o.shape);
    d.set_item(
        "A",
        out_array(py, with_tail(&shape, &[n, n]), take(&mut o.a))?,
    )?;
    d.set_item(
        "M_r",
        out_array(py, with_tail(&shape, &[n, n]), take(&mut o.m_r))?,
    )?;
    for (name, col) in [
        ("ac", &mut o.ac),
        ("log_ac", &mut o.log_ac),
        ("bound", &mut o.bound),
        ("ratio", &mut o.ratio),
        ("grad_norm", &mut o.grad_norm),
    ] {
        d.set_item(name, out_array(py, shape.clone(), take(col))?)?;
    }
    for (name, col) in [
        ("converged", &mut o.converged),
        ("attains_bound", &mut o.attains_bound),
        ("unique", &mut o.unique),
    ] {
        d.set_item(name, take(col).into_pyarray(py).reshape(shape.clone())?)?;
    }
    for (name, col) in [("iterations", &mut o.iterations), ("status", &mut o.status)] {
        d.set_item(name, out_array(py, shape.clone(), take(col))?)?;
    }
    Ok(d)
}

#[pyfunction]
#[pyo3(signature = (mm, jtwj, rotor_inertia, pattern, w_phi=None, tol=1e-12, max_iter=100, raise_errors=true, thorough=false))]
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
    thorough: bool,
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
                w_phi: optional_vectors("w_phi", &w, n)?,
                n,
            };
            opt::optimize(
                &args,
                &Options {
                    tol,
                    max_iter,
                    raise: raise_errors,
                    thorough,
                },
            )
        })
        .map_err(to_py)?;
    output_dict(py, out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(optimize, m)?)?;
    m.add_function(wrap_pyfunction!(optimize_postures, m)?)?;
    Ok(())
}

/// (..., K, n, n) as an operand over (...) with items of K n x n matrices.
fn posture_stack<'a>(
    name: &'static str,
    data: &'a [f64],
    shape: &[usize],
    n: usize,
) -> crate::Result<(Operand<'a>, usize)> {
    if shape.len() < 3 || shape[shape.len() - 1] != n || shape[shape.len() - 2] != n {
        return Err(Error::shape(
            name,
            format!("expected shape (..., K, {n}, {n}) (K postures); got {shape:?}"),
        ));
    }
    let k = shape[shape.len() - 3];
    if k == 0 {
        return Err(Error::shape(name, "expected at least one posture (K >= 1)"));
    }
    Ok((
        Operand::new(name, data, shape[..shape.len() - 3].to_vec(), k * n * n)?,
        k,
    ))
}

#[pyfunction]
#[pyo3(signature = (mm, jtwj, rotor_inertia, pattern, weights, objective, w_phi=None, tol=1e-12, max_iter=100, raise_errors=true, thorough=false))]
#[allow(clippy::too_many_arguments)]
fn optimize_postures<'py>(
    py: Python<'py>,
    mm: PyReadonlyArrayDyn<'py, f64>,
    jtwj: PyReadonlyArrayDyn<'py, f64>,
    rotor_inertia: PyReadonlyArrayDyn<'py, f64>,
    pattern: PyReadonlyArrayDyn<'py, f64>,
    weights: Vec<f64>,
    objective: &str,
    w_phi: Option<PyReadonlyArrayDyn<'py, f64>>,
    tol: f64,
    max_iter: u32,
    raise_errors: bool,
    thorough: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let obj = match objective {
        "mean_log" => PostureObjective::MeanLog,
        "worst" => PostureObjective::Worst,
        other => {
            return Err(to_py(Error::value(
                "objective",
                format!("expected 'mean_log' or 'worst'; got {other:?}"),
            )))
        }
    };
    let (mm_d, mm_s) = buf(&mm);
    let (j_d, j_s) = buf(&jtwj);
    let (r_d, r_s) = buf(&rotor_inertia);
    let (p_d, p_s) = buf(&pattern);
    let w = w_phi.as_ref().map(buf);
    let out = py
        .detach(|| {
            let n = *mm_s.last().unwrap_or(&0);
            let (mm_op, k) = posture_stack("Mm", &mm_d, &mm_s, n)?;
            let (j_op, kj) = posture_stack("JtWJ", &j_d, &j_s, n)?;
            if kj != k && kj != 1 {
                return Err(Error::shape(
                    "JtWJ",
                    format!("expected {k} postures (or 1) to match Mm; got {kj}"),
                ));
            }
            let args = PostureArgs {
                mm: mm_op,
                jtwj: j_op,
                rotor: vectors_n("rotor_inertia", &r_d, &r_s, n)?,
                pattern: square_matrices_n("pattern", &p_d, &p_s, n)?,
                w_phi: optional_vectors("w_phi", &w, n)?,
                weights,
                k,
                n,
                objective: obj,
            };
            optimize_postures_kernel(
                &args,
                &Options {
                    tol,
                    max_iter,
                    raise: raise_errors,
                    thorough,
                },
            )
        })
        .map_err(to_py)?;
    let d = PyDict::new(py);
    let (n, k) = (out.n, out.k);
    d.set_item("A", out_array(py, with_tail(&out.shape, &[n, n]), out.a)?)?;
    d.set_item(
        "objective",
        out_array(py, out.shape.clone(), out.objective)?,
    )?;
    d.set_item(
        "log_ac",
        out_array(py, with_tail(&out.shape, &[k]), out.log_ac)?,
    )?;
    d.set_item(
        "log_bound",
        out_array(py, with_tail(&out.shape, &[k]), out.log_bound)?,
    )?;
    d.set_item(
        "grad_norm",
        out_array(py, out.shape.clone(), out.grad_norm)?,
    )?;
    d.set_item(
        "iterations",
        out.iterations.into_pyarray(py).reshape(out.shape.clone())?,
    )?;
    d.set_item(
        "status",
        out.status.into_pyarray(py).reshape(out.shape.clone())?,
    )?;
    Ok(d)
}
