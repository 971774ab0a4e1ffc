//! n = 2 in closed form (eq. 50), eight instances at a time.
//!
//! Why: for a matching at n = 2 the scaled optimum is x_1 = x_2 = sqrt(1 - c^2), c the
//! correlation of M_m's two joints. That is the Newton iteration's start, so the general kernel
//! stops there after zero iterations, but only after a Cholesky factor, a triangular inverse and
//! the gradient test built for any n; at n = 2 that machinery is most of the cost of a solve.
//! Here the same test is done in closed form: the gradient at x from P = (C + x I)^{-1},
//! P_ii = (1 + x) / ((1 + x)^2 - c^2). A lane whose gradient is not within `tol` (a `tol` below
//! the rounding of the closed form) is reported not `ok` and the caller runs the general path on
//! it, as for every lane the kernel does not settle.
//!
//! Why 2 x 2 determinants instead of Cholesky factors: what is left of a solve is a chain of
//! square roots and divisions, and they set the pace even in lanes. sqrt(det J^T W J) is one
//! square root of p r - q^2 (not three roots and a division), sqrt(det C) is the optimum x itself,
//! and the reciprocals the outputs need share one division: 11 roots and divisions per lane, not 24.
//! The operand checks decide as `mechanism::spd_item_nolog` does, with a margin where the
//! arithmetic differs: a lane near a threshold is left to the general path, which decides it.

use super::{
    along_matching, gather, load_roots, splat, Block, Factors, Instance, Mask, HI, LANES, LO,
};
use crate::fdlog::ln_lanes;
use crate::mechanism::{SPD_FLOOR, SYM_RTOL};

/// The symmetry test without its square roots: (a - b)^2 <= SYM_RTOL^2 p r, shrunk far beyond
/// the rounding of either form, so that every lane passing it passes the general path's test.
const SYM2: f64 = SYM_RTOL * SYM_RTOL * (1.0 - 1e-6);
/// Lanes pass the positive-definiteness test only if det / (p r) exceeds this. The general path
/// tests the second Cholesky pivot r - q^2 / p against SPD_FLOOR r; both forms carry a rounding
/// error of a few units of 1e-16 relative to p r, far below the gap between the two thresholds.
const DET_FLOOR: f64 = 100.0 * SPD_FLOOR;

#[inline(always)]
pub(super) fn group<'a>(
    inst: impl Fn(usize) -> Instance<'a>,
    cnt: usize,
    tol: f64,
    out: &mut Block,
) {
    // exp G and the products of the outputs inside [LO, HI]
    let mut in_range: Mask = [true; LANES];

    // J^T W J = [[p, q], [q, r]]: symmetric, positive definite; sqrt(det)
    let (j, mut ok) = gather::<2>(|q| inst(q).jtwj);
    let mut sqrt_det_j = splat(0.0);
    for q in 0..LANES {
        let (p, r, a, b) = (j[0][0][q], j[1][1][q], j[0][1][q], j[1][0][q]);
        let pr = p * r;
        let (d, h) = (a - b, 0.5 * (a + b));
        let det = pr - h * h;
        ok[q] &= (pr > LO) & (pr < HI) & (d * d <= SYM2 * pr) & (p > 0.0) & (det > DET_FLOOR * pr);
        sqrt_det_j[q] = det.sqrt();
    }
    let (sqrt_rot, sqrt_w) = load_roots::<2>(&inst, &mut ok);

    // M_m: s_i = sqrt(M_m,ii), the symmetry test of the general path (the same roots), the
    // correlation c, and the positive-definiteness test on det C = (1 - c)(1 + c)
    let (m, good_m) = gather::<2>(|q| inst(q).mm);
    let (mut s, mut x, mut corr) = ([splat(0.0); 2], splat(0.0), splat(0.0));
    for q in 0..LANES {
        let (m00, m11, a, b) = (m[0][0][q], m[1][1][q], m[0][1][q], m[1][0][q]);
        let (s0, s1) = (m00.abs().sqrt(), m11.abs().sqrt());
        let scale = s0 * s1;
        let c = (0.5 * (a + b)) / scale;
        let det_c = (1.0 - c) * (1.0 + c);
        ok[q] &= good_m[q]
            & !((a - b).abs() > SYM_RTOL * scale.max(f64::MIN_POSITIVE))
            & (m00 > 0.0)
            & (m11 > 0.0)
            & (det_c > DET_FLOOR);
        (s[0][q], s[1][q], corr[q]) = (s0, s1, c);
        // the optimum x_1 = x_2, also sqrt(det C)
        x[q] = det_c.sqrt();
    }

    // the gradient test at x, exp G = sqrt(x_1 x_2) / det(C + X), and the gradient norm in y = sqrt(x)
    let (mut e, mut gn, mut rel, mut rx) = (splat(0.0), splat(0.0), splat(0.0), splat(0.0));
    for q in 0..LANES {
        let (xq, c) = (x[q], corr[q]);
        // det(C + x I), factored so that it keeps its accuracy when c is near +-1
        let det = (1.0 + xq - c) * (1.0 + xq + c);
        let u = 1.0 / det;
        // x g, g = 1 / (2 x) - P_ii
        let xg = 0.5 - xq * (1.0 + xq) * u;
        rx[q] = xq.sqrt();
        rel[q] = xg.abs();
        gn[q] = (2.0 * xg / rx[q]).abs();
        e[q] = xq * u;
    }
    for q in 0..LANES {
        ok[q] &= rel[q] <= tol;
        in_range[q] &= (e[q] > LO) & (e[q] < HI);
    }

    // bound = sqrt(det J^T W J prod w) / (4 sqrt(prod I) sqrt(det M_m)), sqrt(det M_m) = s_1 s_2 x
    // (plain products of at most 5 factors, all recorded in `fac`)
    let mut fac = Factors::NONE;
    let (mut num, mut den) = (splat(1.0), splat(1.0));
    fac.mul(&mut num, &sqrt_det_j);
    fac.mul(&mut den, &x);
    for i in 0..2 {
        fac.mul(&mut num, &sqrt_w[i]);
        fac.mul(&mut den, &s[i]);
    }
    let mut sm = den;
    for i in 0..2 {
        fac.mul(&mut den, &sqrt_rot[i]);
    }
    fac.check(5, &mut in_range);
    // 1 / den: the bound's division, and the reciprocal roots of A's entries (1 / sqrt(I_1) =
    // sqrt(I_2) s_1 s_2 x / den)
    let mut inv_rot = [splat(0.0); 2];
    let (mut ratio, mut bound, mut ac, mut good) = (splat(0.0), splat(0.0), splat(0.0), ok);
    for q in 0..LANES {
        let t = 1.0 / den[q];
        sm[q] *= t;
        inv_rot[0][q] = sqrt_rot[1][q] * sm[q];
        inv_rot[1][q] = sqrt_rot[0][q] * sm[q];
        ratio[q] = 4.0 * x[q] * e[q];
        bound[q] = 0.25 * (num[q] * t);
        ac[q] = ratio[q] * bound[q];
        good[q] &= in_range[q]
            & (ratio[q] > LO)
            & (bound[q] > LO)
            & (bound[q] < HI)
            & (ac[q] > LO)
            & (ac[q] < HI);
    }
    // A's entries s_i sqrt(x) / sqrt(I_sigma(i)), gathered along each lane's matching
    let inv_m = along_matching(&inst, cnt, &inv_rot, 1.0);
    for q in 0..LANES {
        for i in 0..2 {
            out.entries[i][q] = s[i][q] * rx[q] * inv_m[i][q];
            out.m_r_diag[i][q] = s[i][q] * s[i][q] * x[q];
        }
    }
    out.log_ac = ln_lanes(&ac);
    out.ok = good;
    out.ac = ac;
    out.bound = bound;
    out.ratio = ratio;
    out.grad_norm = gn;
    out.iterations = [0; LANES];
}
