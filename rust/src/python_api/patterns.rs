//! Bindings for gearing-pattern enumeration (owned by the topology-enumeration work).

use pyo3::prelude::*;

pub fn register(_m: &Bound<'_, PyModule>) -> PyResult<()> {
    Ok(())
}
