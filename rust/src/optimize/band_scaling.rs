//! One Newton step in the column scales of a cyclic band's aligned start, for the scalar plan
//! (`single::push_aligned`) and for the lanes' planner (`lockstep_plan`), with the same bits.
//!
//! Why: an aligned start is the reverse-Cholesky factor of C restricted to the band, and its
//! columns are badly scaled for F: on the benchmark's band at n = 6 only 10 % of the later runs'
//! first Newton steps landed within the pruning radius of the first run's optimum, so each later
//! run took a second iteration (about a tenth of a solve each; docs/solver.md, session 32).
//! Scaling column j of Y by s_j changes F(Y) by sum_j ln s_j - ln det(C' + S^2) + const, with
//! C' = Y^{-1} C Y^{-T}: the individual-drive problem in x = s^2 (`diagonal.rs`), whose Newton
//! step in u = ln x from x = 1 needs only W = Y^T (C + Y Y^T)^{-1} Y: the gradient is
//! 1/2 - diag(W) and the negated Hessian diag(W) - W o W (positive definite). M = C + Y Y^T is
//! already factored (L D L^T) for the start's value, so W = V^T D^{-1} V with V = L^{-1} Y.
//! x = exp(u) is taken to second order, 1 + u + u^2 / 2 (positive for every u, and no libm call,
//! so the lanes compute what the scalar code does), with u clamped to [-2, 2]. A start whose
//! step fails (a pivot not positive, a non-finite u) is kept as it was. The zero entry that
//! breaks the band's cycle stays zero, so the start still starts in the same place along the
//! cycle; the start's value (which orders the runs) is the unscaled start's.

use super::lockstep_kernels::{bit, Mask, V};

/// Largest n served (the lanes' planner serves bands up to n = 8).
pub const MAX_N: usize = 8;

/// The u clamp: x = 1 + u + u^2 / 2 within [1/2, 5].
const U_MAX: f64 = 2.0;

/// The starts are scaled only where det C >= SCALE_GM^n (C's eigenvalues' geometric mean at
/// least 0.6). Why: below it the band's maxima are several, and the scaled starts reach other
/// ones than the aligned starts do, in both directions. Scaled wherever
/// `single::rotations_due` is false (above 0.3), `benches/compare_band_builds.py` (1.2 x 10^6
/// mechanisms per seed) had 49 and 47 instances lower than with the aligned starts, by up to
/// 0.41 in log A.C., and 19 and 12 higher (seeds 21 and 22), at geometric means from 0.30 to
/// 0.574. With 0.6 (chosen on seed 21), no instance of seeds 21, 22 and 23 changed.
pub const SCALE_GM: f64 = 0.6;

/// Whether a band's starts are scaled for a mechanism with det C = `det_c` (`SCALE_GM`).
pub fn due(det_c: crate::linalg::Scaled, n: usize) -> bool {
    det_c.ln() >= n as f64 * SCALE_GM.ln()
}

/// Scales the columns of the start `cand` (free entries in `free`'s order) by one Newton step;
/// `factor(i, k)` is the L D L^T factor of C + Y Y^T at the start (k < i: L's entry; k = i: the
/// pivot d_i), as `linalg::ldl_det` leaves it.
pub fn scale_columns(
    n: usize,
    free: &[(usize, usize)],
    cand: &mut [f64],
    factor: impl Fn(usize, usize) -> f64,
) {
    assert!(n <= MAX_N && cand.len() >= free.len());
    assert!(free.iter().all(|&(i, j)| i < n && j < n));
    let mut v = [[0.0f64; MAX_N]; MAX_N];
    for (a, &(i, j)) in free.iter().enumerate() {
        v[i][j] = cand[a];
    }
    // V = L^{-1} Y, row by row
    for i in 0..n {
        for k in 0..i {
            let l = factor(i, k);
            for j in 0..n {
                v[i][j] -= l * v[k][j];
            }
        }
    }
    let mut dinv = [0.0f64; MAX_N];
    for (i, d) in dinv.iter_mut().enumerate().take(n) {
        *d = 1.0 / factor(i, i);
    }
    // W = V^T D^{-1} V (lower triangle) into -H = diag(W) - W o W, and g = 1/2 - diag(W)
    let mut h = [[0.0f64; MAX_N]; MAX_N];
    let mut g = [0.0f64; MAX_N];
    for j in 0..n {
        for k in 0..=j {
            let mut s = 0.0;
            for i in 0..n {
                s += v[i][j] * dinv[i] * v[i][k];
            }
            if j == k {
                g[j] = 0.5 - s;
                h[j][j] = s - s * s;
            } else {
                h[j][k] = -(s * s);
            }
        }
    }
    // Cholesky of -H in place
    let mut ok = true;
    for j in 0..n {
        let mut d = h[j][j];
        for k in 0..j {
            d -= h[j][k] * h[j][k];
        }
        ok &= d > 0.0 && d.is_finite();
        let r = d.sqrt();
        h[j][j] = r;
        for i in j + 1..n {
            let mut s = h[i][j];
            for k in 0..j {
                s -= h[i][k] * h[j][k];
            }
            h[i][j] = s / r;
        }
    }
    if !ok {
        return;
    }
    let mut u = g;
    for i in 0..n {
        let mut s = u[i];
        for k in 0..i {
            s -= h[i][k] * u[k];
        }
        u[i] = s / h[i][i];
    }
    for i in (0..n).rev() {
        let mut s = u[i];
        for k in i + 1..n {
            s -= h[k][i] * u[k];
        }
        u[i] = s / h[i][i];
    }
    let mut sc = [1.0f64; MAX_N];
    for j in 0..n {
        if !u[j].is_finite() {
            return;
        }
        // max/min, as the lanes' loop below (where clamp's NaN would differ), for the same bits
        #[allow(clippy::manual_clamp)]
        let t = u[j].max(-U_MAX).min(U_MAX);
        sc[j] = (1.0 + t + 0.5 * t * t).sqrt();
    }
    for (a, &(_, j)) in free.iter().enumerate() {
        cand[a] *= sc[j];
    }
}

/// `scale_columns` for every lane at once: `cand` the lanes' starts (one vector per free entry),
/// `m` their L D L^T factors (row-major n x n, as `lockstep_kernels::ldl_det` leaves them). Each
/// lane computes what `scale_columns` computes for it, in its order; a lane whose step fails
/// keeps its start, as does a lane not in `want` (`due` false for it).
#[inline(always)]
pub fn scale_columns_lanes<const L: usize>(
    n: usize,
    free: &[(usize, usize)],
    cand: &mut [V<L>],
    m: &[V<L>],
    want: &Mask<L>,
) {
    assert!(n <= MAX_N && cand.len() >= free.len() && m.len() >= n * n);
    assert!(free.iter().all(|&(i, j)| i < n && j < n));
    let mut v = [[[0.0f64; L]; MAX_N]; MAX_N];
    for (a, &(i, j)) in free.iter().enumerate() {
        v[i][j] = cand[a];
    }
    for i in 0..n {
        for k in 0..i {
            let l = m[i * n + k];
            for j in 0..n {
                let vk = v[k][j];
                let vi = &mut v[i][j];
                for q in 0..L {
                    vi[q] -= l[q] * vk[q];
                }
            }
        }
    }
    let mut dinv = [[0.0f64; L]; MAX_N];
    for (i, d) in dinv.iter_mut().enumerate().take(n) {
        let p = m[i * n + i];
        for q in 0..L {
            d[q] = 1.0 / p[q];
        }
    }
    let mut h = [[[0.0f64; L]; MAX_N]; MAX_N];
    let mut g = [[0.0f64; L]; MAX_N];
    for j in 0..n {
        for k in 0..=j {
            let mut s = [0.0f64; L];
            for i in 0..n {
                let (a, b, e) = (v[i][j], dinv[i], v[i][k]);
                for q in 0..L {
                    s[q] += a[q] * b[q] * e[q];
                }
            }
            for q in 0..L {
                if j == k {
                    g[j][q] = 0.5 - s[q];
                    h[j][j][q] = s[q] - s[q] * s[q];
                } else {
                    h[j][k][q] = -(s[q] * s[q]);
                }
            }
        }
    }
    let mut ok: Mask<L> = *want;
    for j in 0..n {
        let mut d = h[j][j];
        for k in 0..j {
            let a = h[j][k];
            for q in 0..L {
                d[q] -= a[q] * a[q];
            }
        }
        let mut r = [0.0f64; L];
        for q in 0..L {
            ok[q] &= bit((d[q] > 0.0) & d[q].is_finite());
            r[q] = d[q].sqrt();
        }
        h[j][j] = r;
        for i in j + 1..n {
            let mut s = h[i][j];
            for k in 0..j {
                let (a, b) = (h[i][k], h[j][k]);
                for q in 0..L {
                    s[q] -= a[q] * b[q];
                }
            }
            for q in 0..L {
                s[q] /= r[q];
            }
            h[i][j] = s;
        }
    }
    let mut u = g;
    for i in 0..n {
        let mut s = u[i];
        for k in 0..i {
            let (a, b) = (h[i][k], u[k]);
            for q in 0..L {
                s[q] -= a[q] * b[q];
            }
        }
        let d = h[i][i];
        for q in 0..L {
            s[q] /= d[q];
        }
        u[i] = s;
    }
    for i in (0..n).rev() {
        let mut s = u[i];
        for k in i + 1..n {
            let (a, b) = (h[k][i], u[k]);
            for q in 0..L {
                s[q] -= a[q] * b[q];
            }
        }
        let d = h[i][i];
        for q in 0..L {
            s[q] /= d[q];
        }
        u[i] = s;
    }
    let mut sc = [[1.0f64; L]; MAX_N];
    for j in 0..n {
        for q in 0..L {
            ok[q] &= bit(u[j][q].is_finite());
            // not clamp: a NaN here (a lane already marked not ok) maps into the range instead of
            // flowing on, and max/min vectorise without clamp's NaN test
            #[allow(clippy::manual_clamp)]
            let t = u[j][q].max(-U_MAX).min(U_MAX);
            sc[j][q] = (1.0 + t + 0.5 * t * t).sqrt();
        }
    }
    for (a, &(_, j)) in free.iter().enumerate() {
        let c = &mut cand[a];
        for q in 0..L {
            if ok[q] != 0 {
                c[q] *= sc[j][q];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::ldl_det;
    use crate::test_rng::Lcg;
    use nalgebra::DMatrix;

    /// A random SPD C with a unit diagonal, a cyclic band's free entries (shuffled rows and
    /// columns) and a start on it with one entry of the cycle zero, as an aligned start has.
    fn instance(n: usize, rng: &mut Lcg) -> (DMatrix<f64>, Vec<(usize, usize)>, Vec<f64>) {
        let g = DMatrix::from_fn(n, n, |_, _| rng.unit() - 0.5);
        let m = &g * g.transpose() + DMatrix::identity(n, n) * 0.3;
        let s: Vec<f64> = (0..n).map(|i| m[(i, i)].sqrt()).collect();
        let c = DMatrix::from_fn(n, n, |i, j| m[(i, j)] / (s[i] * s[j]));
        let (pr, pc) = (perm(n, rng), perm(n, rng));
        let free: Vec<(usize, usize)> = (0..n)
            .flat_map(|i| [(pr[i], pc[i]), (pr[i], pc[(i + 1) % n])])
            .collect();
        let zero = (rng.next_u64() >> 33) as usize % n;
        let cand = (0..2 * n)
            .map(|a| {
                if a == 2 * zero + 1 {
                    0.0
                } else {
                    0.2 + rng.unit()
                }
            })
            .collect();
        (c, free, cand)
    }

    fn perm(n: usize, rng: &mut Lcg) -> Vec<usize> {
        let mut v: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            v.swap(i, (rng.next_u64() >> 33) as usize % (i + 1));
        }
        v
    }

    fn dense_y(n: usize, free: &[(usize, usize)], cand: &[f64]) -> DMatrix<f64> {
        let mut y = DMatrix::zeros(n, n);
        for (a, &(i, j)) in free.iter().enumerate() {
            y[(i, j)] = cand[a];
        }
        y
    }

    /// The L D L^T factor of C + Y Y^T, as `linalg::ldl_det` leaves it.
    fn factor(c: &DMatrix<f64>, y: &DMatrix<f64>) -> DMatrix<f64> {
        let mut m = c + y * y.transpose();
        ldl_det(&mut m, 0.0).expect("C + Y Y^T is SPD");
        m
    }

    /// The scales are those of the Newton step in u = ln x computed independently: W from an
    /// explicit inverse of C + Y Y^T, the step by nalgebra's LU, exp(u) to second order.
    #[test]
    fn the_scales_are_the_newton_step_in_the_column_scales() {
        let mut rng = Lcg(32);
        for trial in 0..300 {
            let n = 3 + trial % 6;
            let (c, free, cand) = instance(n, &mut rng);
            let y = dense_y(n, &free, &cand);
            let f = factor(&c, &y);
            let mut out = cand.clone();
            scale_columns(n, &free, &mut out, |i, k| f[(i, k)]);
            let w = y.transpose() * (&c + &y * y.transpose()).try_inverse().unwrap() * &y;
            let g = nalgebra::DVector::from_fn(n, |j, _| 0.5 - w[(j, j)]);
            let neg_h = DMatrix::from_fn(n, n, |j, k| {
                (if j == k { w[(j, j)] } else { 0.0 }) - w[(j, k)] * w[(j, k)]
            });
            let u = neg_h.lu().solve(&g).unwrap();
            for (a, &(_, j)) in free.iter().enumerate() {
                let t = u[j].clamp(-U_MAX, U_MAX);
                let want = cand[a] * (1.0 + t + 0.5 * t * t).sqrt();
                assert!(
                    (out[a] - want).abs() <= 1e-9 * want.abs().max(1e-300),
                    "trial {trial}, entry {a}: {} against {want}",
                    out[a]
                );
            }
            // the zero that breaks the cycle stays zero
            assert!(cand
                .iter()
                .zip(&out)
                .all(|(&a, &b)| (a == 0.0) == (b == 0.0)));
        }
    }

    /// The lanes compute what the scalar step computes, bit for bit, lane by lane; a lane whose
    /// step fails (a NaN planted in its factor) keeps its start in both.
    #[test]
    fn the_lanes_scale_as_the_scalar_step_bit_for_bit() {
        const L: usize = 16;
        let mut rng = Lcg(33);
        for trial in 0..60 {
            let n = 3 + trial % 6;
            let (_, free, _) = instance(n, &mut rng);
            let mut cand = vec![[0.0f64; L]; free.len()];
            let mut m = vec![[0.0f64; L]; n * n];
            let mut want = Vec::new();
            for q in 0..L {
                let (c, _, start) = instance(n, &mut rng);
                let y = dense_y(n, &free, &start);
                let mut f = factor(&c, &y);
                if q == 5 {
                    f[(n - 1, 0)] = f64::NAN;
                }
                for a in 0..free.len() {
                    cand[a][q] = start[a];
                }
                for i in 0..n {
                    for k in 0..n {
                        m[i * n + k][q] = f[(i, k)];
                    }
                }
                let mut s = start.clone();
                if q != 9 {
                    scale_columns(n, &free, &mut s, |i, k| f[(i, k)]);
                }
                if q == 5 {
                    assert_eq!(s, start, "a failed step keeps the start");
                }
                want.push(s);
            }
            let mut mask = [u64::MAX; L];
            mask[9] = 0;
            scale_columns_lanes(n, &free, &mut cand, &m, &mask);
            for (q, w) in want.iter().enumerate() {
                for a in 0..free.len() {
                    assert_eq!(
                        cand[a][q].to_bits(),
                        w[a].to_bits(),
                        "trial {trial} lane {q} entry {a}"
                    );
                }
            }
        }
    }
}
