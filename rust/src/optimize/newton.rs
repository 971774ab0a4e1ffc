//! A globalised Newton maximiser for smooth objectives of a few dozen variables.
//!
//! Step: solve (-H + mu I) p = g by Cholesky, mu = 0 when -H is safely positive definite, else the
//! smallest of a growing sequence that makes it so (a modified Hessian where H is indefinite, and a
//! Levenberg-Marquardt damping where it is singular, as on a whole family of optima). Then an Armijo
//! backtracking line search, which cannot diverge: every accepted step increases the objective.

/// What the maximiser needs from an objective.
pub trait Smooth {
    fn nv(&self) -> usize;
    /// The objective, or `None` outside its domain.
    fn value(&mut self, x: &[f64]) -> Option<f64>;
    /// Objective, gradient and Hessian (row-major); also the scale of the gradient's terms against
    /// which convergence is judged.
    fn derivs(&mut self, x: &[f64], g: &mut [f64], h: &mut [f64]) -> Option<(f64, f64)>;
}

/// `with_const_n!(n, |k| body)`: `body` with `k` the literal n for n = 1..=21 (the free entries of
/// any pattern up to n = 6 "upper"), and the variable n above. For `#[inline(always)]` bodies
/// whose loops run over k: each size gets its own unrolled copy, without bounds checks.
macro_rules! with_const_n {
    ($n:expr, |$k:ident| $body:expr) => {
        with_const_n!(@arms $n, $k, $body; 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20 21)
    };
    (@arms $n:expr, $k:ident, $body:expr; $($lit:literal)*) => {
        match $n {
            $($lit => {
                let $k: usize = $lit;
                $body
            })*
            $k => $body,
        }
    };
}

/// Scratch vectors, sized once per thread for the largest problem.
pub struct NewtonWork {
    pub g: Vec<f64>,
    pub h: Vec<f64>,
    pub chol: Vec<f64>,
    /// reciprocals of the factor's pivots, and a row of L D (the factorisation's scratch)
    dinv: Vec<f64>,
    wk: Vec<f64>,
    p: Vec<f64>,
    xt: Vec<f64>,
}

impl NewtonWork {
    pub fn new(max_nv: usize) -> Self {
        NewtonWork {
            g: vec![0.0; max_nv],
            h: vec![0.0; max_nv * max_nv],
            // also `neg_definite`'s scratch
            chol: vec![0.0; max_nv * (max_nv + 3)],
            dinv: vec![0.0; max_nv],
            wk: vec![0.0; max_nv],
            p: vec![0.0; max_nv],
            xt: vec![0.0; max_nv],
        }
    }
}

/// How close a run's Newton step must land to another start's optimum for the run to be pruned
/// (see `Stop::Pruned`), in the optimum's own geometry (see `near_best`).
pub const PRUNE_RTOL: f64 = 1e-3;

/// The radius on a cyclic band (n >= 4) whose mechanism is not nearly singular (the band's n + 1
/// aligned starts, `single::push_aligned`; `single::rotations_due` keeps `PRUNE_RTOL`).
///
/// Why wider there: most of the band's later runs head for the first run's optimum, and at 1e-3
/// they are pruned only two or three iterations before they would converge. The band's distinct
/// maxima lie far apart in this metric: over 63 000 mechanisms (four distributions, n = 4..6,
/// 28 starts each) the nearest other maximum was 0.96 from the best, 1.0-1.6 in most. Measured:
/// derivative rounds per benchmark instance at n = 6 32.3 -> 20.0 (0.5: 18.0; 1: 15.9). Against
/// the 1e-3 radius on 6 x 10^5 mechanisms (six distributions, n = 4..8, four seeds) no result
/// changed by more than 1e-9; against the 28-start search, the same single miss as at 1e-3 (0.5
/// the same; 1 lost one more). Nearly singular mechanisms keep 1e-3: with a ridge of 1e-6..1e-1
/// on rank 2, 0.3 lost one instance by 2.3e-3 (pinned in tests/data/pruning_cases.json).
/// Session 29, on a larger draw (2.4 x 10^6 mechanisms, n = 4..8, the band as is and shuffled):
/// against 1e-3, 0.3 lost 1 (by 3.3e-4: a run stopped on its way, its maximum 0.985 away;
/// `test_known_missed_maximum_band_radius_n6`) and 0.5 lost 7, two of them to maxima only 0.32
/// and 0.40 from the best (pinned as "band-wide-" cases): not widened.
pub const BAND_PRUNE_RTOL: f64 = 0.3;

/// The optimum of an earlier start, against which a run may be pruned (see `Stop::Pruned`):
/// the inverse of its Y (n x n, column-major), and the free entries of the runs' Y.
#[derive(Clone, Copy)]
pub struct Beat<'a> {
    pub zinv: &'a [f64],
    /// the diagonal of G_b
    pub gdiag: &'a [f64],
    pub free: &'a [(usize, usize)],
    pub n: usize,
    /// the radius: `PRUNE_RTOL`, or `BAND_PRUNE_RTOL` (chosen per instance by `single::plan`)
    pub rtol: f64,
}

/// Whether the point z (free entry k at `z(k)`) has its Y Y^T within `beat.rtol` of the earlier
/// optimum's G_b = Y_b Y_b^T, relative to G_b itself: with W = Y_b^{-1} Y,
/// |W W^T - I|_F = |G_b^{-1/2} (Y Y^T - G_b) G_b^{-1/2}|_F (the same for every Y_b of G_b).
///
/// Why Y Y^T: F depends on Y only through it (log|det Y| is half of log det Y Y^T), so a run
/// heading there would only repeat that optimum's value; and besides sign-flipped columns, the
/// optimum's Y Y^T often has a second Y on the pattern (seen: on the cyclic band every second run
/// converged to one, never pruned). Why relative to G_b: F's curvature in G is on that scale (its
/// Hessian's leading term is -tr(G^-1 H G^-1 H) / 2). An absolute test (|Y Y^T - G_b| per entry
/// within 1e-3 (1 + |G_b|)) pruned runs that were heading for a better maximum on nearly singular
/// M_m: with a rank-2 M_m plus a ridge of 1e-4..1e-1 (eigenvalues of C near 3e-5), 8 of 4 x 10^4
/// n = 6 cyclic-band instances ended up to 0.107 below the unpruned log A.C.
pub fn near_best(z: impl Fn(usize) -> f64, beat: Beat<'_>) -> bool {
    // n as a compile-time constant where the lanes serve it (n <= 8): the loops over W's columns
    // have a known length, so they unroll without bounds checks (this test had been 12 % of the
    // cyclic band's instructions at n = 6, most of it loop and index overhead)
    crate::dispatch_n!(beat.n, near_best_in, z, beat)
}

/// `near_best` for n = `D::FIXED`, or any n (`Dyn`: the heap, no pre-test).
#[inline(always)]
fn near_best_in<D: crate::linalg::Size>(_: D, z: impl Fn(usize) -> f64, beat: Beat<'_>) -> bool {
    const { assert!(D::FIXED <= 8) };
    let fixed = D::FIXED;
    let Beat {
        zinv,
        gdiag,
        free,
        n,
        rtol,
    } = beat;
    let n = if fixed > 0 { fixed } else { n };
    let lim = rtol * rtol;
    // the point's free entries, read once
    let mut small_z = [0.0f64; 64];
    let mut big_z = Vec::new();
    let zv = if fixed > 0 {
        &mut small_z[..free.len()]
    } else {
        big_z.resize(free.len(), 0.0);
        &mut big_z[..]
    };
    for (a, v) in zv.iter_mut().enumerate() {
        *v = z(a);
    }
    // First a necessary condition that costs one pass over the free entries: within the
    // tolerance, Y Y^T - G_b = G_b^{1/2} E G_b^{1/2} with |E|_2 <= |E|_F <= rtol, so
    // |(Y Y^T - G_b)_ii| <= |E|_2 |G_b^{1/2} e_i|^2 <= rtol (G_b)_ii. At `PRUNE_RTOL` it alone
    // rejects every check of a run but the last one before it is pruned; at `BAND_PRUNE_RTOL`
    // far fewer (counted on the band at n = 6: 8 of 12.6 checks per instance pass it, and 5.6
    // of those 8 prune).
    if fixed > 0 {
        let mut dg = [0.0f64; 8];
        for (&za, &(i, _)) in zv.iter().zip(free) {
            dg[i] += za * za;
        }
        let gdiag = &gdiag[..n];
        if (0..n).any(|i| !((dg[i] - gdiag[i]).abs() <= rtol * gdiag[i])) {
            return false;
        }
    }
    // W = Y_b^{-1} Y, column-major, on the stack for n <= 8, the heap above
    let mut small = [0.0f64; 64];
    let mut big = Vec::new();
    let wm = if fixed > 0 {
        &mut small[..n * n]
    } else {
        big.resize(n * n, 0.0);
        &mut big[..]
    };
    let zinv = &zinv[..n * n];
    // column j of W += (column i of Y_b^{-1}) Y_ij, over the free entries (i, j)
    for (&za, &(i, j)) in zv.iter().zip(free) {
        let (w, c) = (&mut wm[j * n..j * n + n], &zinv[i * n..i * n + n]);
        for r in 0..n {
            w[r] += c[r] * za;
        }
    }
    // |W^T W - I|_F^2 (= |W W^T - I|_F^2: the two have the same eigenvalues), the diagonal first
    let col = |j: usize| &wm[j * n..j * n + n];
    let dot = |a: &[f64], b: &[f64]| {
        let mut s = 0.0;
        for r in 0..n {
            s += a[r] * b[r];
        }
        s
    };
    let mut sq = 0.0;
    for j in 0..n {
        let e = dot(col(j), col(j)) - 1.0;
        sq += e * e;
    }
    if !(sq <= lim) {
        return false;
    }
    for j in 0..n {
        for k in j + 1..n {
            let e = dot(col(j), col(k));
            sq += 2.0 * e * e;
        }
    }
    sq <= lim
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stop {
    Converged,
    MaxIter,
    LineSearch,
    Infeasible,
    /// Stopped early: converging to a point with the Y Y^T (so the F) that another start
    /// already reached.
    Pruned,
}

#[derive(Clone, Copy, Debug)]
pub struct Outcome {
    pub f: f64,
    pub iterations: u32,
    pub grad_norm: f64,
    pub stop: Stop,
}

/// Solves L D L^T x = b in place (unit L strictly below the diagonal of the row-major `l`,
/// `dinv` the reciprocals of D, as `ldl_in_place` leaves them). The forward sweep reads rows of L
/// contiguously; the backward sweep goes column by column (independent updates, which pipeline).
pub fn ldl_solve(l: &[f64], dinv: &[f64], n: usize, b: &mut [f64]) {
    for i in 0..n {
        b[i] -= dot(&l[i * n..i * n + i], &b[..i]);
    }
    for i in 0..n {
        b[i] *= dinv[i];
    }
    for i in (0..n).rev() {
        let xi = b[i];
        for (bk, lik) in b[..i].iter_mut().zip(&l[i * n..i * n + i]) {
            *bk -= lik * xi;
        }
    }
}

/// max |v_k|, folded from 0. Four running maxima, merged at the end: the same number as one
/// sequential fold (a maximum does not depend on the order; NaN is skipped by `f64::max` either
/// way), without one chain of dependent comparisons through the whole Hessian.
#[inline]
pub fn max_abs(v: &[f64]) -> f64 {
    let mut m = [0.0f64; 4];
    let mut quads = v.chunks_exact(4);
    for c in &mut quads {
        for k in 0..4 {
            m[k] = m[k].max(c[k].abs());
        }
    }
    for (k, x) in quads.remainder().iter().enumerate() {
        m[k] = m[k].max(x.abs());
    }
    m[0].max(m[1]).max(m[2].max(m[3]))
}

#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut s = 0.0;
    for (x, y) in a.iter().zip(b) {
        s += x * y;
    }
    s
}

/// The pivot floor of the Newton step's factorisation, relative to the largest diagonal entry of
/// -H + mu I.
pub const FACTOR_REL: f64 = 1e-13;

/// Is -H (row-major n x n) positive definite with its smallest eigenvalue above `rel` times its
/// largest diagonal entry? False at a singular Hessian, i.e. on a family of optima.
///
/// Why the eigenvalue and not only the pivots: every pivot is at least the smallest eigenvalue,
/// but can be far above it. On a sparse n = 6 pattern whose optima form a family, the pivots all
/// passed 1e-10 at one member while the smallest eigenvalue was 6e-12 of the largest, and the
/// solve reported the optimum unique. After the factorisation, two steps of inverse iteration
/// estimate the smallest eigenvalue from above. The solves are `ldl_solve`'s, the same operations
/// as the lockstep solver's factorisation kernel, which takes the test for its lanes (the first
/// solve in the kernel, the second in scalar code on the lane's factor): the same bits.
///
/// The factorisation is `ldl_in_place` (see there; once per solve, 5-10 % of an n = 3
/// general-pattern solve with a Cholesky factor).
///
/// `scratch` holds at least n (n + 3) numbers (`NewtonWork::chol` does): the factor and three
/// vectors, none cleared first (every one is written before it is read; zeroing stack arrays for
/// them had cost 1 % of an n = 3 general-pattern solve).
pub fn neg_definite(h: &[f64], n: usize, rel: f64, scratch: &mut [f64]) -> bool {
    let (a, rest) = scratch[..n * (n + 3)].split_at_mut(n * n);
    for (d, s) in a.iter_mut().zip(&h[..n * n]) {
        *d = -*s;
    }
    let dmax = (0..n).map(|i| a[i * n + i]).fold(0.0f64, f64::max);
    let (v, rest) = rest.split_at_mut(n);
    let (wk, dinv) = rest.split_at_mut(n);
    if !ldl_in_place(a, n, 0.0, rel, dinv, wk) {
        return false;
    }
    for (i, vi) in v.iter_mut().enumerate() {
        *vi = inverse_iteration_start(i);
    }
    ldl_solve(a, dinv, n, v);
    let n1 = squared_norm(v);
    ldl_solve(a, dinv, n, v);
    let n2 = squared_norm(v);
    passes_inverse_iteration(n1, n2, rel * dmax)
}

/// The start of `neg_definite`'s inverse iteration: a fixed vector with no special direction
/// (golden-ratio sequence).
#[inline]
pub fn inverse_iteration_start(i: usize) -> f64 {
    0.5 + (i as f64 * 0.618_033_988_749_894_9).fract()
}

/// |v|^2, summed in index order (the lockstep solver sums a lane's in the same order).
#[inline]
pub fn squared_norm(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |s, x| s + x * x)
}

/// `neg_definite`'s decision from n1 = |w1|^2 and n2 = |w2|^2, w1 = A^{-1} v and w2 = A^{-1} w1
/// (A = -H): for u = w1 / |w1|, |A^{-1} u| <= 1 / lambda_min, so |w1| / |w2| bounds lambda_min
/// from above, tight once w1 has turned towards the smallest eigenvector (a direction below the
/// floor is amplified over the others by their ratio, >= 1e10 at the floor, at each solve).
/// Compared squared: no square root, no division.
#[inline]
pub fn passes_inverse_iteration(n1: f64, n2: f64, efloor: f64) -> bool {
    n1 > efloor * efloor * n2 && n1.is_finite()
}

/// Maximises `obj` from `x` (updated in place). Besides the gradient test, `dec_tol` > 0 also
/// accepts a point whose model-predicted remaining gain g.p is below dec_tol (1 + |f|), damped or
/// not: for the barrier subproblems, where a family of optima keeps the Hessian singular.
/// `beat` is the best point found from other starts, if any: see `Stop::Pruned`.
pub fn maximize(
    obj: &mut impl Smooth,
    x: &mut [f64],
    tol: f64,
    max_iter: u32,
    w: &mut NewtonWork,
    dec_tol: f64,
    beat: Option<Beat<'_>>,
) -> Outcome {
    let n = obj.nv();
    let (g, h) = (&mut w.g[..n], &mut w.h[..n * n]);
    let Some((mut f, mut scale)) = obj.derivs(x, g, h) else {
        return Outcome {
            f: f64::NEG_INFINITY,
            iterations: 0,
            grad_norm: f64::NAN,
            stop: Stop::Infeasible,
        };
    };
    let mut it = 0u32;
    let mut tiny_steps = 0;
    let mut lam = DAMP_START;
    loop {
        let gn = max_abs(g);
        if gn <= tol * scale.max(1.0) {
            return Outcome {
                f,
                iterations: it,
                grad_norm: gn,
                stop: Stop::Converged,
            };
        }
        if it >= max_iter {
            return Outcome {
                f,
                iterations: it,
                grad_norm: gn,
                stop: Stop::MaxIter,
            };
        }
        it += 1;
        // factor -H + mu I (a fresh copy per attempt: a failed attempt leaves it half overwritten)
        let neg_h: &mut [f64] = &mut w.chol[..n * n];
        let hmax = max_abs(h).max(1e-300);
        let mut mu = 0.0;
        let mut ok = false;
        for _ in 0..40 {
            for (dst, src) in neg_h.iter_mut().zip(h.iter()) {
                *dst = -*src;
            }
            if ldl_in_place(neg_h, n, mu, FACTOR_REL, &mut w.dinv[..n], &mut w.wk[..n]) {
                ok = true;
                break;
            }
            mu = next_shift(mu, lam, hmax, gn);
        }
        if !ok {
            return Outcome {
                f,
                iterations: it,
                grad_norm: gn,
                stop: Stop::LineSearch,
            };
        }
        let p = &mut w.p[..n];
        p.copy_from_slice(g);
        ldl_solve(neg_h, &w.dinv[..n], n, p);
        let dd: f64 = g.iter().zip(p.iter()).map(|(a, b)| a * b).sum();
        // g.p (the squared Newton decrement) estimates twice the remaining gain: once that is
        // below the rounding of f, no step can improve f and the gradient is at its rounding
        // floor (which grows with the conditioning of M_m): converged to machine precision.
        if dd <= 8.0 * f64::EPSILON * (1.0 + f.abs()) && mu == 0.0 {
            // a second such step in a row: the gradient no longer falls, it sits at its floor
            tiny_steps += 1;
            if tiny_steps >= 2 {
                return Outcome {
                    f,
                    iterations: it,
                    grad_norm: gn,
                    stop: Stop::Converged,
                };
            }
        } else {
            tiny_steps = 0;
        }
        // multi-start pruning: a run whose (undamped) Newton step lands within 1e-3 (relative, in
        // Y Y^T) of the point another start converged to is inside the quadratic-convergence basin
        // of that point or of a Y with its Y Y^T: finishing it would only repeat that result
        // (checked against unpruned runs in the tests' scipy comparison and on whole pattern
        // families: the optima agree to 1e-13)
        if let Some(beat) = beat {
            if mu == 0.0 && near_best(|k| x[k] + p[k], beat) {
                return Outcome {
                    f,
                    iterations: it,
                    grad_norm: gn,
                    stop: Stop::Pruned,
                };
            }
        }
        if dd <= dec_tol * (1.0 + f.abs()) {
            return Outcome {
                f,
                iterations: it,
                grad_norm: gn,
                stop: Stop::Converged,
            };
        }
        let noise = 1e-14 * (1.0 + f.abs());
        let xt = &mut w.xt[..n];
        let mut t = 1.0;
        let mut accepted = false;
        for _ in 0..50 {
            if stalled(t, dd, noise) {
                break;
            }
            for k in 0..n {
                xt[k] = x[k] + t * p[k];
            }
            if let Some(ft) = obj.value(xt) {
                let good = if t * dd < noise {
                    ft >= f - noise
                } else {
                    ft >= f + 1e-4 * t * dd
                };
                if good {
                    accepted = true;
                    break;
                }
            }
            t *= 0.5;
        }
        if !accepted {
            // No step improves f. For an ill-conditioned M_m the rounding noise of f itself grows
            // to ~cond(C) eps, and Armijo cannot see gains below it: accept when the model's
            // predicted remaining gain dd/2 in log A.C. is below 1e-10 relative (A.C. within
            // 1e-10 of the optimum), or when the gradient is small.
            let floor = dd <= 1e-10 * (1.0 + f.abs());
            let stop = if floor || gn <= 1e-8 * scale.max(1.0) {
                Stop::Converged
            } else {
                Stop::LineSearch
            };
            return Outcome {
                f,
                iterations: it,
                grad_norm: gn,
                stop,
            };
        }
        lam = adapt_damping(lam, mu, t);
        x.copy_from_slice(xt);
        match obj.derivs(x, g, h) {
            Some((fv, sc)) => {
                f = fv;
                scale = sc;
            }
            None => {
                return Outcome {
                    f,
                    iterations: it,
                    grad_norm: gn,
                    stop: Stop::Infeasible,
                }
            }
        }
    }
}

/// The damping's scale at the start of a run: the first shift tried when -H is not safely
/// positive definite is `lam` min(|g|, 1) |H| (at least 1e-10 |H|), then ten times more until the
/// factorisation succeeds.
pub const DAMP_START: f64 = 1e-3;
/// The smallest damping scale `adapt_damping` goes down to (the shift's floor is 1e-10 |H| anyway).
const DAMP_MIN: f64 = 1e-10;

/// The shift of -H + mu I to try after the factorisation failed with `mu`.
#[inline(always)]
pub fn next_shift(mu: f64, lam: f64, hmax: f64, gn: f64) -> f64 {
    if mu == 0.0 {
        (1e-10 * hmax).max(lam * gn.min(1.0) * hmax)
    } else {
        mu * 10.0
    }
}

/// The damping scale after a step with shift `mu` was accepted at step length `t`, as
/// Levenberg-Marquardt adapts its parameter: a damped step taken whole says the model is good
/// further out, so the next search for a shift starts ten times lower; a damped step that had to
/// be shortened raises it again, up to `DAMP_START`. An undamped step says nothing about the shift.
///
/// Why: with the scale fixed at 1e-3, a run that crosses a wide region where H is indefinite took
/// gradient steps of length |g| / mu with mu ~ 1e-3 |H|, and on a nearly singular M_m (|H| ~ 1e5)
/// that is a crawl: on mechanisms of rank 2 plus a ridge below 1e-4, runs on the n = 4 cyclic band
/// took a median of 188 iterations, every step accepted whole. With a ridge of 1e-6..1e-1, 12 % of
/// the n = 4..6 cyclic-band and 7-20 % of the upper-with-zeros instances ended at `max_iter` = 100.
#[inline(always)]
pub fn adapt_damping(lam: f64, mu: f64, t: f64) -> f64 {
    if mu == 0.0 {
        lam
    } else if t == 1.0 {
        (lam * 0.1).max(DAMP_MIN)
    } else {
        (lam * 10.0).min(DAMP_START)
    }
}

/// The line search has shortened the step until the gain it asks for, t g.p, is below the
/// rounding noise of f: a step accepted now would move x by next to nothing and the iteration
/// would repeat itself until `max_iter` (seen on dense n = 6 patterns, where the Hessian is nearly
/// singular). The search ends as if no step had been found, and the caller's floor tests decide.
#[inline(always)]
pub fn stalled(t: f64, dd: f64, noise: f64) -> bool {
    t < 1.0 && t * dd < noise
}

/// In-place L D L^T of `a + mu I` (row-major; unit L strictly below the diagonal, the pivots d_j
/// on it, their reciprocals into `dinv`; `wk` scratch of n). Fails when a pivot is not above `rel`
/// times the largest diagonal entry (d_j is the square of Cholesky's pivot l_jj: the test is the
/// one Cholesky makes before its square root).
///
/// Why not Cholesky: the solver's most frequent factorisation is latency-bound (each column waits
/// for the one before), and a column costs here one division instead of a square root and a
/// division.
fn ldl_in_place(
    a: &mut [f64],
    n: usize,
    mu: f64,
    rel: f64,
    dinv: &mut [f64],
    wk: &mut [f64],
) -> bool {
    // as in `solve_ldl_in_place`: constant n up to 21, the same bits
    with_const_n!(n, |n| ldl_n(a, n, mu, rel, dinv, wk))
}

#[inline(always)]
fn ldl_n(a: &mut [f64], n: usize, mu: f64, rel: f64, dinv: &mut [f64], wk: &mut [f64]) -> bool {
    assert!(a.len() >= n * n && dinv.len() >= n && wk.len() >= n);
    let (a, dinv, wk) = (&mut a[..n * n], &mut dinv[..n], &mut wk[..n]);
    let dmax = (0..n).map(|i| a[i * n + i]).fold(0.0f64, f64::max) + mu;
    let floor = rel * dmax.max(f64::MIN_POSITIVE);
    for j in 0..n {
        // wk_k = l_jk d_k, shared by the pivot and the column below it
        let mut d = a[j * n + j] + mu;
        for k in 0..j {
            wk[k] = a[j * n + k] * a[k * n + k];
            d -= a[j * n + k] * wk[k];
        }
        if !(d > floor) || !d.is_finite() {
            return false;
        }
        a[j * n + j] = d;
        let inv = 1.0 / d;
        dinv[j] = inv;
        for i in j + 1..n {
            let row = &a[i * n..i * n + j];
            let s = row
                .iter()
                .zip(&wk[..j])
                .fold(a[i * n + j], |s, (l, w)| s - l * w);
            a[i * n + j] = s * inv;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// -(x - 1)^4 with exact derivatives but values rounded to multiples of `q`: near the
    /// maximum no step can show a gain, and the gradient never reaches a tolerance of 1e-30.
    struct RoundedQuartic {
        q: f64,
        values: u32,
    }

    impl Smooth for RoundedQuartic {
        fn nv(&self) -> usize {
            1
        }
        fn value(&mut self, x: &[f64]) -> Option<f64> {
            self.values += 1;
            Some((-(x[0] - 1.0).powi(4) / self.q).round() * self.q)
        }
        fn derivs(&mut self, x: &[f64], g: &mut [f64], h: &mut [f64]) -> Option<(f64, f64)> {
            let d = x[0] - 1.0;
            g[0] = -4.0 * d.powi(3);
            h[0] = -12.0 * d * d;
            Some((self.value(x)?, 1.0))
        }
    }

    /// -K x^2 / 2 + exp(-y^2): stiff in x (|H| = K), and for |y| > 1/sqrt(2) convex in y, so
    /// every step from y = 3 is damped, with a shift above the positive curvature.
    struct StiffBump {
        k: f64,
    }

    impl Smooth for StiffBump {
        fn nv(&self) -> usize {
            2
        }
        fn value(&mut self, x: &[f64]) -> Option<f64> {
            Some(-0.5 * self.k * x[0] * x[0] + (-x[1] * x[1]).exp())
        }
        fn derivs(&mut self, x: &[f64], g: &mut [f64], h: &mut [f64]) -> Option<(f64, f64)> {
            let e = (-x[1] * x[1]).exp();
            g[0] = -self.k * x[0];
            g[1] = -2.0 * x[1] * e;
            h.copy_from_slice(&[-self.k, 0.0, 0.0, (4.0 * x[1] * x[1] - 2.0) * e]);
            Some((self.value(x)?, 1.0))
        }
    }

    #[test]
    fn the_damping_adapts_across_an_indefinite_region() {
        // With the shift's scale fixed at DAMP_START (adapt_damping returning lam unchanged) this
        // run ends at max_iter = 100 (seen): once x is at 0, 1e-3 |g| K = 0.07 at y = 3, about 17
        // times the curvature 4e-3 the shift must exceed, so the steps are a crawl. Adapted, it
        // converges.
        let mut obj = StiffBump { k: 1e5 };
        let mut w = NewtonWork::new(2);
        let mut x = [1e-3, 3.0];
        let out = maximize(&mut obj, &mut x, 1e-12, 100, &mut w, 0.0, None);
        assert_eq!(out.stop, Stop::Converged, "{out:?}");
        assert!(x[0].abs() < 1e-9 && x[1].abs() < 1e-6, "{x:?}");
        assert!(out.iterations < 60, "{out:?}");
        // the rule itself: whole damped steps lower the scale to its floor, a shortened one
        // raises it (capped), an undamped one leaves it
        let mut lam = DAMP_START;
        for _ in 0..20 {
            lam = adapt_damping(lam, 1.0, 1.0);
        }
        assert_eq!(lam, DAMP_MIN);
        assert_eq!(adapt_damping(lam, 1.0, 0.5), DAMP_MIN * 10.0);
        assert_eq!(adapt_damping(DAMP_START, 1.0, 0.25), DAMP_START);
        assert_eq!(adapt_damping(1e-6, 0.0, 0.5), 1e-6);
    }

    #[test]
    fn a_nearly_singular_hessian_with_large_pivots_is_not_definite() {
        // -H = (I - u u^T) + delta u u^T, u = 1/sqrt(n): eigenvalues 1 (n - 1 times) and delta;
        // the Cholesky pivots are all about n delta or larger, above the floor for delta = 1e-11
        let n = 36;
        let mut h = vec![0.0; n * n];
        let build = |h: &mut [f64], delta: f64| {
            for i in 0..n {
                for j in 0..n {
                    let uu = 1.0 / n as f64;
                    h[i * n + j] = -((if i == j { 1.0 } else { 0.0 }) - uu + delta * uu);
                }
            }
        };
        let mut scratch = vec![0.0; n * (n + 3)];
        build(&mut h, 1e-11);
        let mut pivots_only = h.iter().map(|x| -x).collect::<Vec<_>>();
        assert!(
            ldl_in_place(
                &mut pivots_only,
                n,
                0.0,
                1e-10,
                &mut vec![0.0; n],
                &mut vec![0.0; n]
            ),
            "pivots pass the floor"
        );
        assert!(!neg_definite(&h, n, 1e-10, &mut scratch));
        build(&mut h, 1e-6);
        assert!(neg_definite(&h, n, 1e-10, &mut scratch));
        build(&mut h, -1e-6);
        assert!(!neg_definite(&h, n, 1e-10, &mut scratch));
    }

    #[test]
    fn a_search_shortened_below_the_rounding_of_f_ends_the_run() {
        let mut obj = RoundedQuartic { q: 1e-9, values: 0 };
        let mut x = [3.0];
        let mut w = NewtonWork::new(1);
        let out = maximize(&mut obj, &mut x, 1e-30, 1000, &mut w, 0.0, None);
        // Before: each search ended by accepting 2^-k of a Newton step on the noise test, x did
        // not move measurably, and the run went on to max_iter = 1000. Now the search ends and
        // the floor tests decide: the predicted gain (6e-10) is above the 1e-10 floor and the
        // gradient above 1e-8, so the run reports a stalled search, at once.
        assert_eq!(out.stop, Stop::LineSearch, "{out:?}");
        assert!(out.iterations < 30, "{out:?}");
        // the Newton phase ((2/3)^k convergence) got as close as the rounding of f allows
        assert!((x[0] - 1.0).abs() < 1e-2, "{x:?}");
        assert!(obj.values < 1000, "{}", obj.values);
    }

    #[test]
    fn stalled_needs_a_shortened_step_and_a_gain_below_the_noise() {
        assert!(!stalled(1.0, 1e-20, 1e-14)); // a full step is always tried
        assert!(stalled(0.5, 1e-20, 1e-14));
        assert!(!stalled(0.5, 1.0, 1e-14));
        assert!(stalled(2f64.powi(-40), 1e-2, 1e-14));
    }

    /// |G_b^{-1/2} (G - G_b) G_b^{-1/2}|_F by an eigendecomposition of G_b: what `near_best`
    /// compares with the radius, computed another way.
    fn relative_distance(yb: &nalgebra::DMatrix<f64>, y: &nalgebra::DMatrix<f64>) -> f64 {
        let gb = yb * yb.transpose();
        let e = gb.clone().symmetric_eigen();
        let isq = &e.eigenvectors
            * nalgebra::DMatrix::from_diagonal(&e.eigenvalues.map(|v| 1.0 / v.sqrt()))
            * e.eigenvectors.transpose();
        (&isq * (y * y.transpose() - gb) * &isq).norm()
    }

    #[test]
    fn pruning_compares_y_yt_relative_to_the_earlier_optimum() {
        use nalgebra::DMatrix;
        let mut lcg = crate::test_rng::Lcg(11);
        let mut rnd = || lcg.unit() - 0.5;
        // a cyclic band (n = 5), an upper triangle without its corner (n = 7): the stack and the
        // diagonal pre-test (n <= 8); a cyclic band of n = 9: the heap, no pre-test; each at both
        // radii
        let cases = [(5usize, true), (7, false), (9, true)];
        for ((n, band), rtol) in cases
            .into_iter()
            .flat_map(|c| [PRUNE_RTOL, BAND_PRUNE_RTOL].map(|r| (c, r)))
        {
            let free: Vec<(usize, usize)> = (0..n)
                .flat_map(|i| (0..n).map(move |j| (i, j)))
                .filter(|&(i, j)| {
                    if band {
                        j == i || j == (i + 1) % n
                    } else {
                        j >= i && !(i == 0 && j == n - 1)
                    }
                })
                .collect();
            let mut near = [0, 0];
            for trial in 0..400 {
                // an optimum Y_b with very different scales (eigenvalues of G_b down to ~1e-6)
                let xb: Vec<f64> = free
                    .iter()
                    .map(|&(i, j)| {
                        let v = rnd();
                        if i == j {
                            (1.0 + v.abs()) * 10f64.powi(-((i % 4) as i32))
                        } else {
                            0.3 * v
                        }
                    })
                    .collect();
                let mut yb = DMatrix::zeros(n, n);
                for (k, &(i, j)) in free.iter().enumerate() {
                    yb[(i, j)] = xb[k];
                }
                // a point near it: relative perturbations over six orders of magnitude, and a
                // sign-flipped column (the same Y Y^T: it must count as near)
                let eps = rtol * 10f64.powf(-5.0 + 6.0 * (trial as f64 / 400.0));
                let flip = trial % n;
                let x: Vec<f64> = free
                    .iter()
                    .zip(&xb)
                    .map(|(&(_, j), &v)| {
                        let v = v * (1.0 + eps * rnd());
                        if j == flip {
                            -v
                        } else {
                            v
                        }
                    })
                    .collect();
                let mut y = DMatrix::zeros(n, n);
                for (k, &(i, j)) in free.iter().enumerate() {
                    y[(i, j)] = x[k];
                }
                let zinv = yb.clone().try_inverse().unwrap();
                let gdiag: Vec<f64> = (0..n).map(|i| yb.row(i).norm_squared()).collect();
                let beat = Beat {
                    zinv: zinv.as_slice(),
                    gdiag: &gdiag,
                    free: &free,
                    n,
                    rtol,
                };
                let d = relative_distance(&yb, &y);
                let got = near_best(|k| x[k], beat);
                // away from the threshold itself (rounding), the two computations agree
                if (d / rtol - 1.0).abs() > 1e-6 {
                    assert_eq!(
                        got,
                        d <= rtol,
                        "n {n} rtol {rtol} trial {trial}: distance {d}"
                    );
                }
                near[got as usize] += 1;
            }
            // both outcomes occur (the perturbations straddle the threshold)
            assert!(near[0] > 50 && near[1] > 50, "n {n} rtol {rtol}: {near:?}");
        }
    }

    #[test]
    fn pruning_sees_a_change_in_a_small_direction_of_y_yt() {
        // G_b = diag(1, 1e-4): a change of 5e-5 in its small entry is half of that entry. The
        // former test (per entry, within 1e-3 (1 + |G_b|)) called it near.
        let free = [(0usize, 0usize), (1, 1)];
        let zinv = [1.0, 0.0, 0.0, 100.0]; // Y_b = diag(1, 0.01)
        let gdiag = [1.0, 1e-4];
        let beat = Beat {
            zinv: &zinv,
            gdiag: &gdiag,
            free: &free,
            n: 2,
            rtol: PRUNE_RTOL,
        };
        let x = [1.0, (1e-4f64 + 5e-5).sqrt()];
        assert!(!near_best(|k| x[k], beat));
        let x = [1.0, (1e-4f64 * (1.0 + 1e-4)).sqrt()];
        assert!(near_best(|k| x[k], beat));
    }
}
