//! The optimization problem in well-scaled variables.
//!
//! With s_i = sqrt(M_m,ii) and A = diag(s) Y diag(I)^{-1/2}, log A.C. equals, up to a constant,
//!     F(Y) = log|det Y| - log det(C + Y Y^T),      C = diag(s)^-1 M_m diag(s)^-1 (unit diagonal),
//! so rotor inertias, units and the diagonal scale of M_m drop out (ERRATA: the ratio to the bound
//! depends only on the correlation matrix of M_m). The pattern of Y is that of A. The bound is
//! F_max = -n log 2 - log det(C) / 2, reached iff Y Y^T = C.
//!
//! Derivatives over the free entries (P = M^{-1}, M = C + Y Y^T, R = P Y, S = Y^T R, Z = Y^{-1}):
//!     dF/dY_ij          = Z_ji - 2 R_ij
//!     d2F/dY_ij dY_kl   = -Z_jk Z_li - 2 (P_ik (delta_jl - S_lj) - R_il R_kj)
//! (derived in docs/solver.md, checked against finite differences in the tests).

use nalgebra::{allocator::Allocator, DefaultAllocator};

use super::band::{self, BandCycle, BandDet};
use super::yyt::{c_plus_yyt_free, YytTerms};
use crate::linalg::{
    cholesky_into, gj_inverse, ldl_det, lu_abs_det, spd_inverse_from_chol, zeros, Mat, Scaled, Size,
};

/// Scratch matrices for one thread, reused for every instance of a chunk.
pub struct YWork<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub y: Mat<D>,
    pub m: Mat<D>,
    pub l: Mat<D>,
    pub p: Mat<D>,
    pub z: Mat<D>,
    pub r: Mat<D>,
    pub s: Mat<D>,
    pub t: Mat<D>,
}

impl<D: Size> YWork<D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub fn new(d: D) -> Self {
        YWork {
            y: zeros(d),
            m: zeros(d),
            l: zeros(d),
            p: zeros(d),
            z: zeros(d),
            r: zeros(d),
            s: zeros(d),
            t: zeros(d),
        }
    }
}

#[inline(always)]
pub fn fill_y<D: Size>(free: &[(usize, usize)], vars: &[f64], y: &mut Mat<D>)
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    y.fill(0.0);
    for (k, &(i, j)) in free.iter().enumerate() {
        y[(i, j)] = vars[k];
    }
}

/// m := C + Y Y^T (full symmetric).
#[inline(always)]
fn c_plus_yyt<D: Size>(c: &Mat<D>, y: &Mat<D>, m: &mut Mat<D>)
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = c.nrows();
    for i in 0..n {
        for j in 0..=i {
            let mut s = c[(i, j)];
            for k in 0..n {
                s += y[(i, k)] * y[(j, k)];
            }
            m[(i, j)] = s;
            m[(j, i)] = s;
        }
    }
}

/// det(C + Y Y^T) for the Y already in `w.y` (L D L^T, in `w.m`); `None` where it is not
/// numerically SPD.
#[inline(always)]
fn det_m<D: Size>(c: &Mat<D>, w: &mut YWork<D>) -> Option<crate::linalg::Scaled>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    c_plus_yyt(c, &w.y, &mut w.m);
    ldl_det(&mut w.m, 0.0)
}

/// |det Y| / det(C + Y Y^T) for the Y already in `w.y` (exp(F), kept in scaled form so that the
/// caller's outputs need no logarithm); zero for singular Y.
pub fn ratio_at_y<D: Size>(c: &Mat<D>, w: &mut YWork<D>) -> Option<crate::linalg::Scaled>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let dm = det_m(c, w)?;
    w.t.copy_from(&w.y);
    Some(lu_abs_det(&mut w.t).div(dm))
}

/// F at `vars`, or `None` where Y is singular (F = -inf). `band`: the pattern's cycle, if it is
/// a cyclic band (|det Y| in closed form, `band`).
#[inline]
pub fn value<D: Size>(
    c: &Mat<D>,
    free: &[(usize, usize)],
    band: Option<&BandCycle>,
    vars: &[f64],
    w: &mut YWork<D>,
) -> Option<f64>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    fill_y(free, vars, &mut w.y);
    let dm = det_m(c, w)?;
    let dy = match band.map(|b| band::det(b, vars)) {
        Some(BandDet::Plain(d)) => plain(d),
        Some(BandDet::Singular) => return None,
        _ => {
            w.t.copy_from(&w.y);
            lu_abs_det(&mut w.t)
        }
    };
    if dy.m == 0.0 {
        return None;
    }
    Some(dy.div(dm).ln_fd())
}

/// z := Y^{-1} for Y = `y` (free entries `vars`), returning |det Y|, or `None` where Y is
/// singular: on a cyclic band by its closed form (`band`), elsewhere, and where a product of the
/// closed form leaves the plain range, by `gj_inverse` (`work` its scratch). The one place that
/// chooses, so every Y^{-1} the solver compares (the lanes' too) has the same bits.
pub fn y_inverse<D: Size>(
    band: Option<&BandCycle>,
    vars: &[f64],
    y: &Mat<D>,
    work: &mut Mat<D>,
    z: &mut Mat<D>,
) -> Option<Scaled>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    match band.map(|b| band::inverse(b, vars, |r, k, v| z[(r, k)] = v)) {
        Some(BandDet::Plain(d)) => Some(plain(d)),
        Some(BandDet::Singular) => None,
        _ => gj_inverse(y, work, z),
    }
}

/// |d| as the plain `Scaled` number that `lu_abs_det` or `gj_inverse` would hold.
#[inline(always)]
fn plain(d: f64) -> Scaled {
    Scaled { m: d.abs(), e: 0.0 }
}

/// F at `vars` where |det Y| is known (`abs_det`, non-zero), from det(C + Y Y^T) alone; `None`
/// where C + Y Y^T is not numerically SPD. C + Y Y^T is summed over the pattern's non-zero terms
/// (`yyt`), the same bits as `det_m`'s dense sum; Y itself is not formed.
pub fn value_with_abs_det<D: Size>(
    c: &Mat<D>,
    yyt: &YytTerms,
    vars: &[f64],
    abs_det: crate::linalg::Scaled,
    w: &mut YWork<D>,
) -> Option<f64>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    if abs_det.m == 0.0 {
        return None;
    }
    c_plus_yyt_free(c, vars, yyt, &mut w.m);
    let dm = ldl_det(&mut w.m, 0.0)?;
    Some(abs_det.div(dm).ln_fd())
}

/// F, its gradient `g` and Hessian `h` (row-major, free x free) at `vars`; also returns the size of
/// the two gradient terms, the scale against which convergence is judged. `band` as for `value`
/// (Y^{-1} in closed form too).
#[inline]
pub fn derivs<D: Size>(
    c: &Mat<D>,
    free: &[(usize, usize)],
    band: Option<&BandCycle>,
    vars: &[f64],
    w: &mut YWork<D>,
    g: &mut [f64],
    h: Option<&mut [f64]>,
) -> Option<(f64, f64)>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = c.nrows();
    fill_y(free, vars, &mut w.y);
    c_plus_yyt(c, &w.y, &mut w.m);
    cholesky_into(&w.m, &mut w.l, 0.0)?;
    // log det M by `fdlog`, as the lockstep lanes take it
    let ldm = 2.0 * crate::linalg::chol_pivot_product(&w.l).ln_fd();
    let dy = y_inverse(band, vars, &w.y, &mut w.t, &mut w.z)?;
    spd_inverse_from_chol(&w.l, &mut w.p, &mut w.t);
    // R = P Y
    for i in 0..n {
        for j in 0..n {
            let mut s = 0.0;
            for k in 0..n {
                s += w.p[(i, k)] * w.y[(k, j)];
            }
            w.r[(i, j)] = s;
        }
    }
    let f = dy.ln_fd() - ldm; // derivs is never on the hot path of a 0-iteration solve
    let mut scale: f64 = 0.0;
    for (a, &(i, j)) in free.iter().enumerate() {
        let (t1, t2) = (w.z[(j, i)], 2.0 * w.r[(i, j)]);
        g[a] = t1 - t2;
        scale = scale.max(t1.abs()).max(t2.abs());
    }
    if let Some(h) = h {
        // S = Y^T R (symmetric)
        for i in 0..n {
            for j in 0..=i {
                let mut s = 0.0;
                for k in 0..n {
                    s += w.y[(k, i)] * w.r[(k, j)];
                }
                w.s[(i, j)] = s;
                w.s[(j, i)] = s;
            }
        }
        let nv = free.len();
        // the innermost loop of the solver: read the column-major storage directly (every index
        // comes from the pattern, so < n, checked once here rather than per access)
        let (z, p, s, r) = (
            w.z.as_slice(),
            w.p.as_slice(),
            w.s.as_slice(),
            w.r.as_slice(),
        );
        assert!(free.iter().all(|&(i, j)| i < n && j < n) && h.len() >= nv * nv);
        let at = |m: &[f64], i: usize, j: usize| unsafe { *m.get_unchecked(i + j * n) };
        for (a, &(i, j)) in free.iter().enumerate() {
            for (b, &(k, l)) in free.iter().enumerate().take(a + 1) {
                let delta = if j == l { 1.0 } else { 0.0 };
                let v = -at(z, j, k) * at(z, l, i)
                    - 2.0 * (at(p, i, k) * (delta - at(s, l, j)) - at(r, i, l) * at(r, k, j));
                unsafe {
                    *h.get_unchecked_mut(a * nv + b) = v;
                    *h.get_unchecked_mut(b * nv + a) = v;
                }
            }
        }
    }
    Some((f, scale))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Const, Matrix3};

    fn corr() -> Matrix3<f64> {
        Matrix3::new(1.0, 0.3, -0.2, 0.3, 1.0, 0.4, -0.2, 0.4, 1.0)
    }

    #[test]
    fn gradient_and_hessian_match_finite_differences() {
        let c = corr();
        // a 3 x 3 cyclic band: rows 0 -> (0, 1), 1 -> (1, 2), 2 -> (2, 0)
        let free = vec![(0, 0), (0, 1), (1, 1), (1, 2), (2, 0), (2, 2)];
        let cycle = BandCycle::new(&[0, 1, 2], &[0, 1, 2], &free);
        let x = vec![0.9, 0.2, 0.8, -0.3, 0.15, 1.1];
        let mut w = YWork::new(Const::<3>);
        let nv = free.len();
        let mut by_lu = None;
        // with the pivoted elimination, then with the band's closed forms
        for band in [None, Some(&cycle)] {
            let (mut g, mut h) = (vec![0.0; nv], vec![0.0; nv * nv]);
            let (f, _) = derivs(&c, &free, band, &x, &mut w, &mut g, Some(&mut h)).unwrap();
            assert!((f - value(&c, &free, band, &x, &mut w).unwrap()).abs() < 1e-13);
            let eps = 1e-5;
            for a in 0..nv {
                let (mut xp, mut xm) = (x.clone(), x.clone());
                xp[a] += eps;
                xm[a] -= eps;
                let fd = (value(&c, &free, band, &xp, &mut w).unwrap()
                    - value(&c, &free, band, &xm, &mut w).unwrap())
                    / (2.0 * eps);
                assert!((fd - g[a]).abs() < 1e-8, "grad {a}: {fd} vs {}", g[a]);
                let (mut gp, mut gm) = (vec![0.0; nv], vec![0.0; nv]);
                derivs(&c, &free, band, &xp, &mut w, &mut gp, None).unwrap();
                derivs(&c, &free, band, &xm, &mut w, &mut gm, None).unwrap();
                for b in 0..nv {
                    let fd = (gp[b] - gm[b]) / (2.0 * eps);
                    assert!(
                        (fd - h[b * nv + a]).abs() < 1e-7,
                        "hess {a},{b}: {fd} vs {}",
                        h[b * nv + a]
                    );
                }
            }
            // both ways agree to rounding
            match &by_lu {
                None => by_lu = Some((f, g, h)),
                Some((f0, g0, h0)) => {
                    assert!((f - f0).abs() < 1e-14);
                    assert!(g.iter().zip(g0).all(|(a, b)| (a - b).abs() < 1e-13));
                    assert!(h.iter().zip(h0).all(|(a, b)| (a - b).abs() < 1e-12));
                }
            }
        }
    }

    #[test]
    fn stationary_at_inertia_match() {
        // upper-triangular Y with Y Y^T = C is a stationary point with F = F_max
        let c = corr();
        let j = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0);
        let l = (j * c * j).cholesky().unwrap().l();
        let u = j * l * j;
        let free: Vec<(usize, usize)> = (0..3).flat_map(|i| (i..3).map(move |k| (i, k))).collect();
        let x: Vec<f64> = free.iter().map(|&(i, k)| u[(i, k)]).collect();
        let mut w = YWork::new(Const::<3>);
        let mut g = vec![0.0; free.len()];
        let (f, _) = derivs(&c, &free, None, &x, &mut w, &mut g, None).unwrap();
        let fmax = -3.0 * std::f64::consts::LN_2 - 0.5 * c.determinant().ln();
        assert!((f - fmax).abs() < 1e-12);
        assert!(g.iter().all(|v| v.abs() < 1e-12));
    }
}
