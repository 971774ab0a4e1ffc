//! Binding for the ratio-limits kernel (`optimize::bounded`); `gearcap.bounded` prepares its
//! operands (scaling, boxes, starts) and keeps each design's best run.

use numpy::{IntoPyArray, PyArrayMethods, PyReadonlyArrayDyn};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::{buf, out_array, to_py};
use crate::error::Error;
use crate::optimize::bounded::{projected_newton, BoxArgs};

/// c (B, K, n, n), weights (K), pattern (B, n, n), y0 (B, R, n, n), lo and hi (B, n, n), offsets (B, K)
/// for the max-min (None: the weighted mean) -> a dict of y (B, R, n, n), f, converged, grad_norm,
/// iterations (B, R).
#[pyfunction]
#[pyo3(signature = (c, weights, pattern, y0, lo, hi, offsets=None, tol=1e-9, max_iter=200))]
#[allow(clippy::too_many_arguments)]
fn bounded_newton<'py>(
    py: Python<'py>,
    c: PyReadonlyArrayDyn<'py, f64>,
    weights: Vec<f64>,
    pattern: PyReadonlyArrayDyn<'py, f64>,
    y0: PyReadonlyArrayDyn<'py, f64>,
    lo: PyReadonlyArrayDyn<'py, f64>,
    hi: PyReadonlyArrayDyn<'py, f64>,
    offsets: Option<PyReadonlyArrayDyn<'py, f64>>,
    tol: f64,
    max_iter: u32,
) -> PyResult<Bound<'py, PyDict>> {
    let (c_d, c_s) = buf(&c);
    let (p_d, p_s) = buf(&pattern);
    let (y_d, y_s) = buf(&y0);
    let (l_d, l_s) = buf(&lo);
    let (h_d, h_s) = buf(&hi);
    let o = offsets.as_ref().map(buf);
    if c_s.len() != 4 || y_s.len() != 4 || c_s[2] != c_s[3] {
        return Err(to_py(Error::shape(
            "c, y0",
            format!("expected (B, K, n, n) and (B, R, n, n); got {c_s:?} and {y_s:?}"),
        )));
    }
    let (b, k, n, r) = (c_s[0], c_s[1], c_s[2], y_s[1]);
    for (name, s, want) in [
        ("pattern", &p_s, vec![b, n, n]),
        ("y0", &y_s, vec![b, r, n, n]),
        ("lo", &l_s, vec![b, n, n]),
        ("hi", &h_s, vec![b, n, n]),
        (
            "offsets",
            o.as_ref().map_or(&vec![b, k], |(_, s)| s),
            vec![b, k],
        ),
    ] {
        if *s != want {
            return Err(to_py(Error::shape(
                name,
                format!("expected shape {want:?}; got {s:?}"),
            )));
        }
    }
    let out = py
        .detach(|| {
            projected_newton(&BoxArgs {
                n,
                k,
                r,
                c: &c_d,
                weights: &weights,
                pattern: &p_d,
                y0: &y_d,
                lo: &l_d,
                hi: &h_d,
                offsets: o.as_ref().map(|(d, _)| &d[..]),
                tol,
                max_iter,
            })
        })
        .map_err(to_py)?;
    let d = PyDict::new(py);
    d.set_item("y", out_array(py, vec![b, r, n, n], out.y)?)?;
    d.set_item("f", out_array(py, vec![b, r], out.f)?)?;
    d.set_item("grad_norm", out_array(py, vec![b, r], out.grad_norm)?)?;
    d.set_item("iterations", out_array(py, vec![b, r], out.iterations)?)?;
    d.set_item(
        "converged",
        out.converged.into_pyarray(py).reshape(vec![b, r])?,
    )?;
    Ok(d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(bounded_newton, m)?)?;
    Ok(())
}
