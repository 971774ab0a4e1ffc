//! The one error type of gearcap's kernels. The Python binding maps it, once, to `gearcap.GearcapError`.

use std::fmt;

/// What went wrong, in words a user can act on: the argument, the expected form and, in a batch,
/// the (multi-)index of the first offending element.
#[derive(Debug, Clone, PartialEq)]
pub struct Error {
    pub kind: ErrorKind,
    /// The user-facing argument name (`"Mm"`, `"A"`, `"rotor_inertia"`, ...).
    pub arg: String,
    /// Multi-index into the argument's own batch dimensions, when the problem is one element of a batch.
    pub index: Option<Vec<usize>>,
    pub detail: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// Wrong number of dimensions, wrong trailing shape, or batch shapes that do not broadcast.
    Shape,
    /// NaN or infinity.
    NonFinite,
    /// A matrix that should be symmetric is not (beyond the relative tolerance).
    NotSymmetric,
    /// A matrix that should be positive definite is not (or is numerically singular).
    NotPositiveDefinite,
    /// A value that must be strictly positive is not.
    NotPositive,
    /// A gearing pattern with which no structure matrix is invertible.
    StructurallySingular,
    /// Any other invalid argument value (an unknown option, a bad tolerance, ...).
    Value,
}

impl Error {
    pub fn new(kind: ErrorKind, arg: impl Into<String>, detail: impl Into<String>) -> Self {
        Error {
            kind,
            arg: arg.into(),
            index: None,
            detail: detail.into(),
        }
    }

    pub fn at(mut self, index: Vec<usize>) -> Self {
        self.index = Some(index);
        self
    }

    pub fn shape(arg: impl Into<String>, detail: impl Into<String>) -> Self {
        Error::new(ErrorKind::Shape, arg, detail)
    }

    pub fn value(arg: impl Into<String>, detail: impl Into<String>) -> Self {
        Error::new(ErrorKind::Value, arg, detail)
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.arg)?;
        if let Some(ix) = &self.index {
            let parts: Vec<String> = ix.iter().map(|i| i.to_string()).collect();
            write!(f, "[{}]", parts.join(", "))?;
        }
        write!(f, ": {}", self.detail)
    }
}

impl std::error::Error for Error {}

pub type Result<T> = std::result::Result<T, Error>;
