//! Turning (data, shape) pairs from a caller into operands, with the shape errors users see.

use crate::broadcast::Operand;
use crate::error::{Error, Result};

fn fmt_shape(shape: &[usize]) -> String {
    let parts: Vec<String> = shape.iter().map(|s| s.to_string()).collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

/// A stack of square matrices, shape (..., n, n). Returns the operand and n.
pub fn square_matrices<'a>(
    name: &'static str,
    data: &'a [f64],
    shape: &[usize],
) -> Result<(Operand<'a>, usize)> {
    if shape.len() < 2 || shape[shape.len() - 1] != shape[shape.len() - 2] {
        return Err(Error::shape(
            name,
            format!(
                "expected an array of shape (..., n, n) (square matrices); got shape {}",
                fmt_shape(shape)
            ),
        ));
    }
    let n = shape[shape.len() - 1];
    if n == 0 {
        return Err(Error::shape(name, "expected n >= 1; got n = 0"));
    }
    let op = Operand::new(name, data, shape[..shape.len() - 2].to_vec(), n * n)?;
    Ok((op, n))
}

/// A stack of square matrices whose n must equal `n`.
pub fn square_matrices_n<'a>(
    name: &'static str,
    data: &'a [f64],
    shape: &[usize],
    n: usize,
) -> Result<Operand<'a>> {
    let (op, m) = square_matrices(name, data, shape)?;
    if m != n {
        return Err(Error::shape(
            name,
            format!(
                "expected shape (..., {n}, {n}) to match Mm (n = {n}); got shape {}",
                fmt_shape(shape)
            ),
        ));
    }
    Ok(op)
}

/// A stack of length-n vectors, shape (..., n).
pub fn vectors_n<'a>(
    name: &'static str,
    data: &'a [f64],
    shape: &[usize],
    n: usize,
) -> Result<Operand<'a>> {
    if shape.is_empty() || shape[shape.len() - 1] != n {
        return Err(Error::shape(
            name,
            format!(
                "expected an array of shape (..., {n}) to match Mm (n = {n}); got shape {}",
                fmt_shape(shape)
            ),
        ));
    }
    Operand::new(name, data, shape[..shape.len() - 1].to_vec(), n)
}
