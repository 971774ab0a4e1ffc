//! Validation and per-element precomputation of the mechanism operands (M_m, J^T W_x J, rotor
//! inertias, W_phi). Done once per element of each operand's own batch, never per broadcast output,
//! so one mechanism against 10^6 structure matrices is checked and factored once.

use nalgebra::{allocator::Allocator, DefaultAllocator};
use rayon::prelude::*;

use crate::broadcast::Operand;
use crate::error::{Error, ErrorKind, Result};
use crate::linalg::{chol_logdet, cholesky_into, load_row_major, zeros, Mat, Scaled, Size};

/// Relative asymmetry tolerated in M_m and J^T W J: |a_ij - a_ji| <= SYM_RTOL sqrt(|a_ii a_jj|).
pub const SYM_RTOL: f64 = 1e-8;
/// A Cholesky pivot below this fraction of its diagonal entry means "numerically singular".
pub const SPD_FLOOR: f64 = 1e-14;

/// Maps `f` over `0..count` in parallel and returns the results in order, or the error of the
/// lowest failing index (deterministic whatever the thread count).
pub fn par_map_first_err<T: Send>(
    count: usize,
    f: impl Fn(usize) -> Result<T> + Sync + Send,
) -> Result<Vec<T>> {
    let results: Vec<Result<T>> = (0..count).into_par_iter().with_min_len(64).map(f).collect();
    let mut out = Vec::with_capacity(count);
    for r in results {
        out.push(r?);
    }
    Ok(out)
}

/// Whether every entry is finite: one pass without a branch per entry (the exponent field plus
/// one carries into the sign bit exactly for inf and NaN), which the compiler vectorises. As an
/// early-exit search in a function of its own it was 4 % of a 3 x 3 cyclic band's instructions.
#[inline]
fn all_finite(v: &[f64]) -> bool {
    const EXP: u64 = 0x7ff0_0000_0000_0000;
    const ONE: u64 = 1 << 52;
    v.iter()
        .fold(0u64, |acc, x| acc | ((x.to_bits() & EXP) + ONE))
        >> 63
        == 0
}

/// Item k of `op` has finite entries only; else the error names the first that is not.
#[inline]
pub fn check_finite(op: &Operand, k: usize) -> Result<()> {
    if all_finite(op.item(k)) {
        Ok(())
    } else {
        Err(non_finite(op, k))
    }
}

/// The error for an item with a non-finite entry (kept out of line: the valid path is the hot one).
#[cold]
#[inline(never)]
fn non_finite(op: &Operand, k: usize) -> Error {
    let v = op.item(k);
    let j = v.iter().position(|x| !x.is_finite()).unwrap_or(0);
    Error::new(
        ErrorKind::NonFinite,
        op.name,
        format!("entry {} is {}; all entries must be finite", j, v[j]),
    )
    .at(op.unravel(k))
}

/// A validated symmetric positive-definite matrix: symmetrized, with its Cholesky factor.
pub struct Spd<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub m: Mat<D>,
    pub l: Mat<D>,
    pub logdet: f64,
}

pub fn spd_item<D: Size>(d: D, op: &Operand, k: usize) -> Result<Spd<D>>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let mut s = spd_item_nolog(d, op, k)?;
    s.logdet = chol_logdet(&s.l);
    Ok(s)
}

/// As `spd_item`, without the log-determinant (left NaN): for callers that use the factor only.
pub fn spd_item_nolog<D: Size>(d: D, op: &Operand, k: usize) -> Result<Spd<D>>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    check_finite(op, k)?;
    let mut m = zeros(d);
    load_row_major(&mut m, op.item(k));
    let n = m.nrows();
    // the diagonal's square roots once (the loop below leaves the diagonal as it is): n square
    // roots instead of n (n - 1), the same values; on the stack up to n = 16
    let mut sd_small = [0.0f64; 16];
    let mut sd_big = Vec::new();
    let sd: &mut [f64] = if n <= 16 {
        &mut sd_small[..n]
    } else {
        sd_big.resize(n, 0.0);
        &mut sd_big
    };
    for (i, v) in sd.iter_mut().enumerate() {
        *v = m[(i, i)].abs().sqrt();
    }
    for i in 0..n {
        for j in 0..i {
            // product of square roots: the product itself underflows for tiny (but valid) inertias
            let scale = sd[i] * sd[j];
            let (a, b) = (m[(i, j)], m[(j, i)]);
            if (a - b).abs() > SYM_RTOL * scale.max(f64::MIN_POSITIVE) {
                return Err(Error::new(
                    ErrorKind::NotSymmetric,
                    op.name,
                    format!(
                        "expected a symmetric positive-definite ({n}, {n}) matrix; entries ({i}, {j}) = {a} and ({j}, {i}) = {b} differ beyond the relative tolerance {SYM_RTOL:e}"
                    ),
                )
                .at(op.unravel(k)));
            }
            let s = 0.5 * (a + b);
            m[(i, j)] = s;
            m[(j, i)] = s;
        }
    }
    let mut l = zeros(d);
    if cholesky_into(&m, &mut l, SPD_FLOOR).is_none() {
        return Err(Error::new(
            ErrorKind::NotPositiveDefinite,
            op.name,
            format!("expected a symmetric positive-definite ({n}, {n}) matrix; it is not positive definite (or is numerically singular)"),
        )
        .at(op.unravel(k)));
    }
    Ok(Spd {
        m,
        l,
        logdet: f64::NAN,
    })
}

pub fn spd_batch<D: Size>(d: D, op: &Operand) -> Result<Vec<Spd<D>>>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    par_map_first_err(op.count(), |k| spd_item(d, op, k))
}

/// Strictly positive, finite vectors (rotor inertias, W_phi weights). Returns per item the square
/// roots (n numbers, concatenated) and the sum of logs.
pub struct PositiveVec {
    pub sqrt: Vec<f64>,
    pub sum_log: Vec<f64>,
    pub n: usize,
}

impl PositiveVec {
    pub fn sqrt_item(&self, k: usize) -> &[f64] {
        &self.sqrt[k * self.n..(k + 1) * self.n]
    }
}

/// Item k must be finite and strictly positive (rotor inertias, weights).
pub fn check_positive(op: &Operand, k: usize, what: &str) -> Result<()> {
    check_finite(op, k)?;
    let v = op.item(k);
    if let Some(j) = v.iter().position(|&x| !(x > 0.0)) {
        return Err(Error::new(
            ErrorKind::NotPositive,
            op.name,
            format!(
                "expected {what} > 0 (shape (..., {})); entry {j} is {}",
                op.item_len, v[j]
            ),
        )
        .at(op.unravel(k)));
    }
    Ok(())
}

/// The earlier of two (output index, error) records: a parallel reduction that reports the first
/// bad element whatever the thread count.
pub fn earliest<T>(x: Option<(usize, T)>, y: Option<(usize, T)>) -> Option<(usize, T)> {
    match (x, y) {
        (Some(a), Some(b)) => Some(if a.0 <= b.0 { a } else { b }),
        (a, b) => a.or(b),
    }
}

pub fn positive_batch(op: &Operand, what: &str) -> Result<PositiveVec> {
    let n = op.item_len;
    let per = par_map_first_err(op.count(), |k| {
        check_positive(op, k, what)?;
        let v = op.item(k);
        let s: Vec<f64> = v.iter().map(|x| x.sqrt()).collect();
        Ok((s, v.iter().map(|x| x.ln()).sum::<f64>()))
    })?;
    let mut sqrt = Vec::with_capacity(n * per.len());
    let mut sum_log = Vec::with_capacity(per.len());
    for (s, l) in per {
        sqrt.extend_from_slice(&s);
        sum_log.push(l);
    }
    Ok(PositiveVec { sqrt, sum_log, n })
}

/// All-ones weights for an omitted W_phi.
pub fn unit_weights(n: usize) -> PositiveVec {
    PositiveVec {
        sqrt: vec![1.0; n],
        sum_log: vec![0.0],
        n,
    }
}

/// The mechanism part of A.C. that does not depend on A: 0.5 (log det J^T W J + sum log w).
/// Kept split so that the linear path can use precomputed exponentials.
pub fn half_exp(l: f64) -> Scaled {
    let v = (0.5 * l).exp();
    if v.is_normal() {
        Scaled { m: v, e: 0.0 }
    } else {
        Scaled { m: 1.0, e: 0.5 * l }
    }
}

#[cfg(test)]
mod tests {
    use super::all_finite;

    #[test]
    fn all_finite_agrees_with_is_finite_on_every_kind_of_value() {
        let specials = [
            0.0,
            -0.0,
            1.0,
            -1.5e300,
            f64::MAX,
            f64::MIN,
            f64::MIN_POSITIVE,
            5e-324,
            -5e-324,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            -f64::NAN,
            f64::from_bits(0x7ff0_0000_0000_0001), // a signalling NaN
            f64::from_bits(0x7fef_ffff_ffff_ffff), // the largest finite, by its bits
        ];
        for (i, &a) in specials.iter().enumerate() {
            assert_eq!(all_finite(&[a]), a.is_finite(), "{a:e}");
            for &b in &specials[i..] {
                let v = [1.0, a, 2.0, b, 3.0];
                assert_eq!(
                    all_finite(&v),
                    a.is_finite() && b.is_finite(),
                    "{a:e} {b:e}"
                );
            }
        }
        assert!(all_finite(&[]));
    }
}
