//! Bindings for gearing-pattern enumeration (owned by the topology-enumeration work).
//!
//! Stateless: a chunk is fetched by (family, start id, end id, size) and returns the id to resume
//! from, so Python can stream a family of tens of millions of patterns in bounded memory, hand chunks
//! to other processes, and resume after an interruption.

use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyUntypedArrayMethods};
use pyo3::prelude::*;

use super::to_py;
use crate::error::Error;
use crate::patterns::{self, Family, FamilySpec};

fn spec(
    n: usize,
    family: &str,
    min_nonzeros: Option<u32>,
    max_nonzeros: Option<u32>,
    interchangeable: &[Vec<usize>],
) -> Result<FamilySpec, Error> {
    FamilySpec::new(
        n,
        Family::parse(family)?,
        min_nonzeros,
        max_nonzeros,
        interchangeable,
    )
}

type Chunk<'py> = (
    Bound<'py, PyArray1<u64>>,
    Bound<'py, PyArray1<u64>>,
    Option<u64>,
);

/// Up to `max_count` ids of the family in ascending order from `start` (inclusive) to `end`
/// (exclusive), their multiplicities, and the id to resume from (None when exhausted).
#[pyfunction]
#[pyo3(signature = (n, family, min_nonzeros=None, max_nonzeros=None, interchangeable=Vec::new(), start=0, end=None, max_count=65536))]
#[allow(clippy::too_many_arguments)]
fn pattern_family_chunk<'py>(
    py: Python<'py>,
    n: usize,
    family: &str,
    min_nonzeros: Option<u32>,
    max_nonzeros: Option<u32>,
    interchangeable: Vec<Vec<usize>>,
    start: u64,
    end: Option<u64>,
    max_count: usize,
) -> PyResult<Chunk<'py>> {
    let (ids, mult, next) = py
        .detach(|| {
            let s = spec(n, family, min_nonzeros, max_nonzeros, &interchangeable)?;
            if max_count == 0 {
                return Err(Error::value(
                    "max_count",
                    "expected a chunk size >= 1; got 0",
                ));
            }
            Ok(patterns::family_chunk(&s, start, end, max_count))
        })
        .map_err(to_py)?;
    Ok((ids.into_pyarray(py), mult.into_pyarray(py), next))
}

/// The number of patterns in the family (after merging), without materializing it.
#[pyfunction]
#[pyo3(signature = (n, family, min_nonzeros=None, max_nonzeros=None, interchangeable=Vec::new()))]
fn pattern_family_count(
    py: Python<'_>,
    n: usize,
    family: &str,
    min_nonzeros: Option<u32>,
    max_nonzeros: Option<u32>,
    interchangeable: Vec<Vec<usize>>,
) -> PyResult<u64> {
    py.detach(|| spec(n, family, min_nonzeros, max_nonzeros, &interchangeable).map(|s| s.count()))
        .map_err(to_py)
}

/// Structural nonsingularity (a perfect matching of rows onto columns along non-zeros) of n x n
/// pattern ids.
#[pyfunction]
fn structurally_nonsingular<'py>(
    py: Python<'py>,
    n: usize,
    ids: PyReadonlyArray1<'py, u64>,
) -> PyResult<Bound<'py, PyArray1<bool>>> {
    let data: Vec<u64> = match ids.as_slice() {
        Ok(s) => s.to_vec(),
        Err(_) => ids.as_array().iter().copied().collect(),
    };
    debug_assert_eq!(data.len(), ids.len());
    let out = py
        .detach(|| patterns::structurally_nonsingular_batch(n, &data))
        .map_err(to_py)?;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(pattern_family_chunk, m)?)?;
    m.add_function(wrap_pyfunction!(pattern_family_count, m)?)?;
    m.add_function(wrap_pyfunction!(structurally_nonsingular, m)?)?;
    Ok(())
}
