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

use super::{
    load_roots, load_spd, prod_mul, splat, Instance, LaneOut, Mask, ATTAIN_RTOL, HI, LANES, LO, V,
};
use crate::fdlog::ln_lanes;

#[inline(always)]
pub(super) fn group(insts: &[Instance], tol: f64, out: &mut [LaneOut]) {
    let cnt = insts.len();
    let inst = |q: usize| &insts[q.min(cnt - 1)];
    let mut ok: Mask = [true; LANES];
    // every plain product below stayed inside [LO, HI]
    let mut in_range: Mask = [true; LANES];

    let (_, lj, _) = load_spd::<2>(|q| inst(q).jtwj, &mut ok);
    let (sqrt_rot, sqrt_w) = load_roots::<2>(&inst, &mut ok);
    // s_i = sqrt(M_m,ii): the roots of the checks (the diagonal of a valid M_m is positive)
    let (m, lm, s) = load_spd::<2>(|q| inst(q).mm, &mut ok);
    // bound = sqrt(det J^T W J prod w) / (4 sqrt(prod I) sqrt(det M_m))
    let mut num = splat(1.0);
    let mut den = splat(1.0);
    for i in 0..2 {
        prod_mul(&mut num, &mut in_range, &lj[i][i]);
        prod_mul(&mut num, &mut in_range, &sqrt_w[i]);
        prod_mul(&mut den, &mut in_range, &sqrt_rot[i]);
        prod_mul(&mut den, &mut in_range, &lm[i][i]);
    }
    let mut lc = [splat(0.0); 2];
    for i in 0..2 {
        for q in 0..LANES {
            // C's factor is diag(s)^-1 L
            lc[i][q] = lm[i][i][q] / s[i][q];
        }
    }
    let mut sqrt_det_c = splat(1.0);
    for i in 0..2 {
        prod_mul(&mut sqrt_det_c, &mut in_range, &lc[i]);
    }
    let (mut x, mut e, mut gn, mut rel): (V, V, V, V) =
        (splat(0.0), splat(0.0), splat(0.0), splat(0.0));
    for q in 0..LANES {
        let c = m[0][1][q] / (s[0][q] * s[1][q]);
        let xq = ((1.0 - c) * (1.0 + c)).sqrt();
        // det(C + x I), factored so that it keeps its accuracy when c is near +-1
        let det = (1.0 + xq - c) * (1.0 + xq + c);
        let g = 0.5 / xq - (1.0 + xq) / det;
        x[q] = xq;
        rel[q] = (xq * g).abs();
        gn[q] = (2.0 * xq.sqrt() * g).abs();
        // exp G = sqrt(x_1 x_2) / det(C + X)
        e[q] = xq / det;
    }
    for q in 0..LANES {
        ok[q] &= rel[q] <= tol;
    }
    for q in 0..LANES {
        in_range[q] &= (e[q] > LO) & (e[q] < HI);
    }
    // the outputs in lanes (square roots, divisions and the logarithm vectorise), then per lane
    let (mut ratio, mut bound, mut ac, mut good) = (splat(0.0), splat(0.0), splat(0.0), ok);
    let mut rot_m = [splat(1.0); 2];
    for q in 0..cnt {
        let mt = inst(q).matching;
        for i in 0..2 {
            rot_m[i][q] = sqrt_rot[mt[i]][q];
        }
    }
    let mut ent = [splat(0.0); 2];
    for q in 0..LANES {
        ratio[q] = 4.0 * sqrt_det_c[q] * e[q];
        bound[q] = num[q] / den[q] / 4.0;
        ac[q] = ratio[q] * bound[q];
        good[q] &= in_range[q]
            & (ratio[q] > LO)
            & (bound[q] > LO)
            & (bound[q] < HI)
            & (ac[q] > LO)
            & (ac[q] < HI);
        let rx = x[q].sqrt();
        for i in 0..2 {
            ent[i][q] = s[i][q] * rx / rot_m[i][q];
        }
    }
    let log_ac = ln_lanes(&ac);
    for q in 0..cnt {
        let o = &mut out[q];
        o.ok = good[q];
        if !o.ok {
            continue;
        }
        for i in 0..2 {
            o.entries[i] = ent[i][q];
            o.m_r_diag[i] = s[i][q] * s[i][q] * x[q];
        }
        o.scalars = [ac[q], log_ac[q], bound[q], ratio[q], gn[q]];
        o.iterations = 0;
        o.attains = ratio[q] >= 1.0 - ATTAIN_RTOL;
    }
}
