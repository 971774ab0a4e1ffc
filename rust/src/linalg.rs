//! Small dense factorizations on nalgebra matrices, generic over the dimension so that one code path
//! serves fixed-size `SMatrix<f64, N, N>` (unrolled, on the stack) and the dynamic fallback for large n.
//! Nothing here allocates: callers own the storage.

use nalgebra::{allocator::Allocator, Const, DefaultAllocator, Dim, Dyn, OMatrix};

pub type Mat<D> = OMatrix<f64, D, D>;

/// Dimensions that the kernels run on. `Const<N>` for n <= 8, `Dyn` above.
pub trait Size: Dim + Copy + Send + Sync {
    /// N for `Const<N>`, 0 for `Dyn`: lets lane kernels see n as a compile-time constant.
    const FIXED: usize;
}
impl<const N: usize> Size for Const<N> {
    const FIXED: usize = N;
}
impl Size for Dyn {
    const FIXED: usize = 0;
}

pub fn zeros<D: Size>(d: D) -> Mat<D>
where
    DefaultAllocator: Allocator<D, D>,
{
    Mat::<D>::zeros_generic(d, d)
}

/// Copies a row-major n x n block into `m`.
#[inline(always)]
pub fn load_row_major<D: Size>(m: &mut Mat<D>, src: &[f64])
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = m.nrows();
    for i in 0..n {
        for j in 0..n {
            m[(i, j)] = src[i * n + j];
        }
    }
}

/// Writes `m` as a row-major block.
#[inline(always)]
pub fn store_row_major<D: Size>(m: &Mat<D>, dst: &mut [f64])
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = m.nrows();
    for i in 0..n {
        for j in 0..n {
            dst[i * n + j] = m[(i, j)];
        }
    }
}

/// A positive number kept as `m * exp(e)`, so that products of many pivots neither overflow nor
/// underflow. `e` stays 0 in the common case, which keeps the hot path free of logarithms.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scaled {
    pub m: f64,
    pub e: f64,
}

/// `Scaled` keeps mantissas in [RENORM_LO, RENORM_HI] without renormalising.
pub const RENORM_HI: f64 = 1e150;
pub const RENORM_LO: f64 = 1e-150;

impl Scaled {
    pub const ONE: Scaled = Scaled { m: 1.0, e: 0.0 };
    pub const ZERO: Scaled = Scaled { m: 0.0, e: 0.0 };

    /// self *= x for x >= 0 (or NaN/inf, which propagate). Extreme factors go through logarithms
    /// before they can overflow or underflow the mantissa.
    #[inline(always)]
    pub fn mul(&mut self, x: f64) {
        let p = self.m * x;
        if (RENORM_LO..=RENORM_HI).contains(&p) {
            self.m = p;
        } else {
            self.mul_slow(x);
        }
    }

    #[cold]
    #[inline(never)]
    fn mul_slow(&mut self, x: f64) {
        if x == 0.0 || self.m == 0.0 || !x.is_finite() || !self.m.is_finite() {
            self.m *= x;
            return;
        }
        self.e += self.m.abs().ln() + x.abs().ln();
        self.m = if (self.m < 0.0) != (x < 0.0) {
            -1.0
        } else {
            1.0
        };
    }

    #[inline(always)]
    #[allow(clippy::should_implement_trait)] // Scaled / Scaled would hide the renormalisation
    pub fn div(self, other: Scaled) -> Scaled {
        let mut r = Scaled {
            m: self.m,
            e: self.e - other.e,
        };
        r.mul(1.0 / other.m);
        r
    }

    #[inline(always)]
    pub fn times(self, other: Scaled) -> Scaled {
        let mut r = Scaled {
            m: self.m,
            e: self.e + other.e,
        };
        r.mul(other.m);
        r
    }

    /// Natural log (-inf for zero).
    #[inline(always)]
    pub fn ln(self) -> f64 {
        self.m.ln() + self.e
    }

    /// ln of the value by `fdlog::ln` (within 1 ulp of libm): the optimizer's objective, whose
    /// lockstep lanes compute the same logarithm eight at a time and must match it bit for bit.
    #[inline(always)]
    pub fn ln_fd(self) -> f64 {
        crate::fdlog::ln(self.m) + self.e
    }

    /// The value as an f64 (may over- or underflow, which is then the honest answer).
    #[inline(always)]
    pub fn value(self) -> f64 {
        if self.e == 0.0 {
            self.m
        } else {
            (self.m.ln() + self.e).exp()
        }
    }

    #[inline(always)]
    pub fn sqrt(self) -> Scaled {
        Scaled {
            m: self.m.sqrt(),
            e: 0.5 * self.e,
        }
    }

    #[inline(always)]
    pub fn from_f64(x: f64) -> Scaled {
        let mut s = Scaled::ONE;
        s.mul(x);
        s
    }

    pub fn from_ln(l: f64) -> Scaled {
        Scaled { m: 1.0, e: l }
    }

    /// Whether `mul` keeps a product `p` as it is (no renormalisation): callers that multiply plain
    /// f64s and check every partial product with this get exactly `Scaled`'s mantissa, with `e = 0`.
    #[inline(always)]
    pub fn is_plain(p: f64) -> bool {
        (RENORM_LO..=RENORM_HI).contains(&p)
    }
}

/// |det| of a general square matrix by LU with partial pivoting, destroying `a`. Exactly singular
/// matrices give zero.
#[inline(always)]
pub fn lu_abs_det<D: Size>(a: &mut Mat<D>) -> Scaled
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = a.nrows();
    let mut det = Scaled::ONE;
    for k in 0..n {
        let mut p = k;
        let mut best = a[(k, k)].abs();
        for i in k + 1..n {
            let v = a[(i, k)].abs();
            if v > best {
                best = v;
                p = i;
            }
        }
        if best == 0.0 {
            return Scaled::ZERO;
        }
        if p != k {
            a.swap_rows(p, k);
        }
        let piv = a[(k, k)];
        det.mul(best);
        for i in k + 1..n {
            // a true division: a[i,k] * (1/piv) can miss 1 by an ulp, leaving equal rows non-singular
            let l = a[(i, k)] / piv;
            if l != 0.0 {
                for j in k + 1..n {
                    a[(i, j)] -= l * a[(k, j)];
                }
            }
        }
    }
    det
}

/// det of a symmetric positive-definite matrix by LDL^T (no square roots), reading only the lower
/// triangle and overwriting it with the factor. Returns `None` when a pivot is not safely positive:
/// below `rel_floor` times the original diagonal entry, where cancellation would make it inaccurate.
#[inline(always)]
pub fn ldl_det<D: Size>(m: &mut Mat<D>, rel_floor: f64) -> Option<Scaled>
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = m.nrows();
    let mut det = Scaled::ONE;
    for j in 0..n {
        let orig = m[(j, j)];
        let mut d = orig;
        for k in 0..j {
            let l = m[(j, k)];
            d -= l * l * m[(k, k)];
        }
        if !(d > rel_floor * orig) || !d.is_finite() {
            return None;
        }
        m[(j, j)] = d;
        det.mul(d);
        let inv = 1.0 / d;
        for i in j + 1..n {
            let mut s = m[(i, j)];
            for k in 0..j {
                s -= m[(i, k)] * m[(j, k)] * m[(k, k)];
            }
            m[(i, j)] = s * inv;
        }
    }
    Some(det)
}

/// Lower Cholesky factor L (L L^T = m) into `l`, reading the lower triangle of `m`.
/// `None` when a pivot is not above `rel_floor` times its diagonal entry (not numerically SPD).
pub fn cholesky_into<D: Size>(m: &Mat<D>, l: &mut Mat<D>, rel_floor: f64) -> Option<()>
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = m.nrows();
    l.fill(0.0);
    for j in 0..n {
        let mut d = m[(j, j)];
        for k in 0..j {
            d -= l[(j, k)] * l[(j, k)];
        }
        if !(d > rel_floor * m[(j, j)]) || !d.is_finite() {
            return None;
        }
        let ljj = d.sqrt();
        l[(j, j)] = ljj;
        for i in j + 1..n {
            let mut s = m[(i, j)];
            for k in 0..j {
                s -= l[(i, k)] * l[(j, k)];
            }
            l[(i, j)] = s / ljj;
        }
    }
    Some(())
}

/// log det of an SPD matrix from its Cholesky factor.
pub fn chol_logdet<D: Size>(l: &Mat<D>) -> f64
where
    DefaultAllocator: Allocator<D, D>,
{
    2.0 * chol_pivot_product(l).ln()
}

/// prod l_ii of a Cholesky factor, overflow-safe: sqrt(det). One logarithm of it (`chol_logdet`,
/// or `Scaled::ln_fd` in the optimizer's objective) rather than n logarithms.
pub fn chol_pivot_product<D: Size>(l: &Mat<D>) -> Scaled
where
    DefaultAllocator: Allocator<D, D>,
{
    let mut p = Scaled::ONE;
    for i in 0..l.nrows() {
        p.mul(l[(i, i)]);
    }
    p
}

/// Solves L X = B in place (B := L^{-1} B) for lower-triangular L.
#[inline(always)]
pub fn forward_solve_in_place<D: Size>(l: &Mat<D>, b: &mut Mat<D>)
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = l.nrows();
    for c in 0..n {
        for i in 0..n {
            let mut s = b[(i, c)];
            for k in 0..i {
                s -= l[(i, k)] * b[(k, c)];
            }
            b[(i, c)] = s / l[(i, i)];
        }
    }
}

/// The symmetric positive definite square root of the symmetric `a` (destroyed: it ends as the
/// diagonal of its eigenvalues) into `out`, by cyclic Jacobi rotations (`v`: the eigenvectors).
/// Jacobi because it is accurate to rounding for every eigenvalue and needs no allocation; it
/// runs once per solve of a two-block pattern (`single::split_factor`). `None`: an eigenvalue is
/// not positive, or the rotations did not settle in 60 sweeps.
pub fn sym_sqrt_into<D: Size>(a: &mut Mat<D>, v: &mut Mat<D>, out: &mut Mat<D>) -> Option<()>
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = a.nrows();
    v.fill(0.0);
    for i in 0..n {
        v[(i, i)] = 1.0;
    }
    let mut settled = false;
    for _ in 0..60 {
        let mut off = 0.0;
        let mut diag = 0.0;
        for i in 0..n {
            diag += a[(i, i)] * a[(i, i)];
            for j in i + 1..n {
                off += a[(i, j)] * a[(i, j)];
            }
        }
        if !(off.is_finite() && diag.is_finite()) {
            return None;
        }
        if off <= 1e-32 * diag {
            settled = true;
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[(p, q)];
                if apq == 0.0 {
                    continue;
                }
                // the rotation J (J_pp = J_qq = c, J_pq = -J_qp = s) with (J^T a J)_pq = 0
                let theta = (a[(q, q)] - a[(p, p)]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for r in 0..n {
                    let (x, y) = (a[(r, p)], a[(r, q)]);
                    a[(r, p)] = c * x - s * y;
                    a[(r, q)] = s * x + c * y;
                }
                for r in 0..n {
                    let (x, y) = (a[(p, r)], a[(q, r)]);
                    a[(p, r)] = c * x - s * y;
                    a[(q, r)] = s * x + c * y;
                }
                for r in 0..n {
                    let (x, y) = (v[(r, p)], v[(r, q)]);
                    v[(r, p)] = c * x - s * y;
                    v[(r, q)] = s * x + c * y;
                }
            }
        }
    }
    if !settled || (0..n).any(|i| !(a[(i, i)] > 0.0)) {
        return None;
    }
    // out = V diag(sqrt(lambda)) V^T
    for i in 0..n {
        for j in 0..n {
            out[(i, j)] = (0..n)
                .map(|k| v[(i, k)] * a[(k, k)].sqrt() * v[(j, k)])
                .sum();
        }
    }
    Some(())
}

/// Inverse of an SPD matrix from its lower Cholesky factor: out = (L L^T)^{-1}. `tmp` is scratch.
pub fn spd_inverse_from_chol<D: Size>(l: &Mat<D>, out: &mut Mat<D>, tmp: &mut Mat<D>)
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = l.nrows();
    // tmp = L^{-1}
    tmp.fill(0.0);
    for c in 0..n {
        for i in c..n {
            let mut s = if i == c { 1.0 } else { 0.0 };
            for k in c..i {
                s -= l[(i, k)] * tmp[(k, c)];
            }
            tmp[(i, c)] = s / l[(i, i)];
        }
    }
    // out = L^{-T} L^{-1}
    for i in 0..n {
        for j in 0..=i {
            let mut s = 0.0;
            for k in i..n {
                s += tmp[(k, i)] * tmp[(k, j)];
            }
            out[(i, j)] = s;
            out[(j, i)] = s;
        }
    }
}

/// Inverse by Gauss-Jordan elimination with partial pivoting: `inv` := a^{-1}, `work` is scratch.
/// Returns |det a|, or `None` when a pivot is exactly zero (singular).
#[inline(always)]
pub fn gj_inverse<D: Size>(a: &Mat<D>, work: &mut Mat<D>, inv: &mut Mat<D>) -> Option<Scaled>
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = a.nrows();
    work.copy_from(a);
    inv.fill(0.0);
    for i in 0..n {
        inv[(i, i)] = 1.0;
    }
    let mut det = Scaled::ONE;
    for k in 0..n {
        let mut p = k;
        let mut best = work[(k, k)].abs();
        for i in k + 1..n {
            let v = work[(i, k)].abs();
            if v > best {
                best = v;
                p = i;
            }
        }
        if best == 0.0 || !best.is_finite() {
            return None;
        }
        if p != k {
            work.swap_rows(p, k);
            inv.swap_rows(p, k);
        }
        det.mul(best);
        let ip = 1.0 / work[(k, k)];
        for j in 0..n {
            work[(k, j)] *= ip;
            inv[(k, j)] *= ip;
        }
        for i in 0..n {
            if i != k {
                let f = work[(i, k)];
                if f != 0.0 {
                    for j in 0..n {
                        work[(i, j)] -= f * work[(k, j)];
                        inv[(i, j)] -= f * inv[(k, j)];
                    }
                }
            }
        }
    }
    Some(det)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, Matrix3};

    #[test]
    fn jacobi_square_root_squares_back_and_has_positive_eigenvalues() {
        let mut rng = crate::test_rng::Lcg(21);
        for n in 1..=7 {
            for _ in 0..20 {
                let g = DMatrix::from_fn(n, n, |_, _| rng.unit() - 0.5);
                // eigenvalues spread over 1e-6..1: conditioned as the two-block solve's I - K K^T
                let a = &g * g.transpose() + DMatrix::identity(n, n) * 1e-6;
                let mut work = a.clone();
                let (mut v, mut out) = (DMatrix::zeros(n, n), DMatrix::zeros(n, n));
                sym_sqrt_into(&mut work, &mut v, &mut out).unwrap();
                let back = &out * &out;
                assert!((back - &a).abs().max() < 1e-13 * a.abs().max(), "n {n}");
                assert!((&out - out.transpose()).abs().max() < 1e-14);
                assert!(out.clone().symmetric_eigenvalues().min() > 0.0);
            }
        }
        // not positive definite: refused
        let mut a = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        let (mut v, mut out) = (DMatrix::zeros(2, 2), DMatrix::zeros(2, 2));
        assert!(sym_sqrt_into(&mut a, &mut v, &mut out).is_none());
    }

    #[test]
    fn lu_det_matches_nalgebra() {
        let a: Matrix3<f64> = Matrix3::new(0.0, 2.0, 1.0, 3.0, -1.0, 4.0, 1.0, 1.0, 1.0);
        let want: f64 = a.determinant().abs();
        let mut w = a;
        assert!((lu_abs_det(&mut w).value() - want).abs() < 1e-12 * want);
    }

    #[test]
    fn gauss_jordan_inverse() {
        let a = Matrix3::new(0.0, 2.0, 1.0, 3.0, -1.0, 4.0, 1.0, 1.0, 1.0);
        let (mut w, mut inv) = (Matrix3::zeros(), Matrix3::zeros());
        let d = gj_inverse(&a, &mut w, &mut inv).unwrap();
        assert!(((a * inv) - Matrix3::identity()).abs().max() < 1e-12);
        assert!((d.value() - a.determinant().abs()).abs() < 1e-12);
        let s = Matrix3::new(1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 1.0, 1.0);
        assert!(gj_inverse(&s, &mut w, &mut inv).is_none());
    }

    #[test]
    fn singular_is_zero() {
        let mut a = Matrix3::new(1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 1.0, 1.0);
        assert_eq!(lu_abs_det(&mut a).value(), 0.0);
    }

    #[test]
    fn scaled_survives_overflow() {
        let mut s = Scaled::ONE;
        for _ in 0..100 {
            s.mul(1e100);
        }
        assert!((s.ln() - 100.0 * 1e100f64.ln()).abs() < 1e-9 * s.ln());
    }

    #[test]
    fn ldl_and_cholesky_agree() {
        let m = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0]);
        let mut w = m.clone();
        let d = ldl_det(&mut w, 1e-12).unwrap().value();
        let mut l = DMatrix::zeros(3, 3);
        cholesky_into(&m, &mut l, 1e-14).unwrap();
        assert!((chol_logdet(&l) - d.ln()).abs() < 1e-12);
        assert!((d - m.determinant()).abs() < 1e-12 * d);
        let mut inv = DMatrix::zeros(3, 3);
        let mut tmp = DMatrix::zeros(3, 3);
        spd_inverse_from_chol(&l, &mut inv, &mut tmp);
        let id = &m * &inv;
        assert!((id - DMatrix::identity(3, 3)).abs().max() < 1e-12);
    }

    #[test]
    fn not_pd_is_none() {
        let mut m = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert!(ldl_det(&mut m.clone(), 0.0).is_none());
        let mut l = DMatrix::zeros(2, 2);
        assert!(cholesky_into(&m, &mut l, 0.0).is_none());
        m[(0, 0)] = f64::NAN;
        assert!(ldl_det(&mut m, 0.0).is_none());
    }
}
