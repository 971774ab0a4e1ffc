//! The individual-joint-drive optimum (one free entry per row and column), generalising eq. (50)
//! to any n. With x_i = Y_{i,sigma(i)}^2 the problem is
//!     max G(x) = 1/2 sum log x_i - log det(C + diag(x)),
//! strictly concave in u = log x (not in x itself, as ERRATA has it: the tests found G'' > 0 for
//! large x), with optimality x_i (M^{-1})_ii = 1/2, M = C + diag(x).
//!
//! Newton in u, written in x, from x_i = (C^{-1})_ii^{-1/2} (exact for n = 2 and for uncorrelated
//! joints): the step solves (diag(P_ii / x_i) - P o P) p = g, P = M^{-1} (the negated Hessian in
//! u, scaled by X^-1 on both sides: positive definite everywhere by the concavity in u), and the
//! Armijo search moves along x (1 + u + u^2 / 2), u = t p / x, exp(u) to second order: positive
//! for every u, so no fraction-to-the-boundary rule. Against Newton in x, this takes a third fewer
//! iterations (mean 3.55 -> 2.3 at n = 3, 4.3 -> 2.9 at n = 6 on the benchmark's mechanisms).

use nalgebra::{allocator::Allocator, DefaultAllocator};

use crate::linalg::{cholesky_into, spd_inverse_from_chol, Mat, Scaled, Size};

use super::newton::{stalled, Stop};
use super::objective::YWork;

#[derive(Clone, Copy, Debug)]
pub struct DiagOutcome {
    pub f: f64,
    pub iterations: u32,
    /// Infinity norm of the gradient in the scaled gear ratios y_i = sqrt(x_i).
    pub grad_norm: f64,
    pub stop: Stop,
}

/// Cholesky factor of C + diag(x) into `w.l`; false outside the domain.
fn factor<D: Size>(c: &Mat<D>, x: &[f64], w: &mut YWork<D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    w.m.copy_from(c);
    for i in 0..c.nrows() {
        if !(x[i] > 0.0) {
            return false;
        }
        w.m[(i, i)] += x[i];
    }
    cholesky_into(&w.m, &mut w.l, 0.0).is_some()
}

fn g_value<D: Size>(c: &Mat<D>, x: &[f64], w: &mut YWork<D>) -> Option<f64>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = c.nrows();
    w.m.copy_from(c);
    // one logarithm: sqrt(prod x) / prod(l_ii)^2, as a scaled product
    let mut r = Scaled::ONE;
    for i in 0..n {
        if !(x[i] > 0.0) {
            return None;
        }
        w.m[(i, i)] += x[i];
        r.mul(x[i].sqrt());
    }
    cholesky_into(&w.m, &mut w.l, 0.0)?;
    for i in 0..n {
        let l = w.l[(i, i)];
        r.mul(1.0 / (l * l));
    }
    Some(r.ln())
}

/// Solves for x (length n, written into `x`), starting from `x0 = 1/sqrt(diag(C^{-1}))`.
pub fn solve<D: Size>(
    c: &Mat<D>,
    cinv_diag: &[f64],
    x: &mut [f64],
    tol: f64,
    max_iter: u32,
    w: &mut YWork<D>,
) -> DiagOutcome
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = c.nrows();
    for i in 0..n {
        x[i] = 1.0 / cinv_diag[i].sqrt();
    }
    // stack scratch for the usual sizes; the heap only above 16
    let mut g = [0.0f64; 16];
    let mut p = [0.0f64; 16];
    let mut xt = [0.0f64; 16];
    let big = n > 16;
    let mut gv = vec![0.0; if big { n } else { 0 }];
    let mut pv = vec![0.0; if big { n } else { 0 }];
    let mut xv = vec![0.0; if big { n } else { 0 }];
    let (g, p, xt): (&mut [f64], &mut [f64], &mut [f64]) = if big {
        (&mut gv, &mut pv, &mut xv)
    } else {
        (&mut g[..n], &mut p[..n], &mut xt[..n])
    };
    // the value (a logarithm) is only needed once a line search runs: factor first, value lazily
    if !factor(c, x, w) {
        return DiagOutcome {
            f: f64::NEG_INFINITY,
            iterations: 0,
            grad_norm: f64::NAN,
            stop: Stop::Infeasible,
        };
    }
    let mut f = f64::NAN;
    let mut it = 0;
    let mut tiny_steps = 0;
    loop {
        // w.l holds the Cholesky factor of C + diag(x) from g_value
        spd_inverse_from_chol(&w.l, &mut w.p, &mut w.t);
        let mut rel = 0.0f64;
        let mut gn = 0.0f64;
        for i in 0..n {
            g[i] = 0.5 / x[i] - w.p[(i, i)];
            rel = rel.max((x[i] * g[i]).abs());
            gn = gn.max((2.0 * x[i].sqrt() * g[i]).abs());
        }
        if rel <= tol {
            return DiagOutcome {
                f,
                iterations: it,
                grad_norm: gn,
                stop: Stop::Converged,
            };
        }
        if it >= max_iter {
            return DiagOutcome {
                f,
                iterations: it,
                grad_norm: gn,
                stop: Stop::MaxIter,
            };
        }
        it += 1;
        // diag(P_ii / x_i) - P∘P, positive definite by strict concavity in log x; damp if
        // roundoff says otherwise
        let mut mu = 0.0;
        let mut solved = false;
        for _ in 0..30 {
            for i in 0..n {
                for j in 0..n {
                    let pij = w.p[(i, j)];
                    w.s[(i, j)] = -pij * pij
                        + if i == j {
                            2.0 * ((0.5 / x[i]) * pij) + mu
                        } else {
                            0.0
                        };
                }
            }
            if cholesky_into(&w.s, &mut w.r, 1e-14).is_some() {
                solved = true;
                break;
            }
            mu = if mu == 0.0 {
                1e-8 * w.s[(0, 0)].abs().max(1.0)
            } else {
                mu * 10.0
            };
        }
        if !solved {
            return DiagOutcome {
                f,
                iterations: it,
                grad_norm: gn,
                stop: Stop::LineSearch,
            };
        }
        // p = (-H)^{-1} g with the factor in w.r
        for i in 0..n {
            let mut s = g[i];
            for k in 0..i {
                s -= w.r[(i, k)] * p[k];
            }
            p[i] = s / w.r[(i, i)];
        }
        for i in (0..n).rev() {
            let mut s = p[i];
            for k in i + 1..n {
                s -= w.r[(k, i)] * p[k];
            }
            p[i] = s / w.r[(i, i)];
        }
        let dd: f64 = (0..n).map(|i| g[i] * p[i]).sum();
        if f.is_nan() {
            f = g_value(c, x, w).unwrap_or(f64::NEG_INFINITY);
        }
        // remaining gain below the rounding of f: converged to machine precision (see newton.rs)
        if dd <= 8.0 * f64::EPSILON * (1.0 + f.abs()) && mu == 0.0 {
            // a second such step in a row: the gradient no longer falls, it sits at its floor
            tiny_steps += 1;
            if tiny_steps >= 2 {
                return DiagOutcome {
                    f,
                    iterations: it,
                    grad_norm: gn,
                    stop: Stop::Converged,
                };
            }
        } else {
            tiny_steps = 0;
        }
        let mut t: f64 = 1.0;
        let noise = 1e-14 * (1.0 + f.abs());
        let mut accepted = false;
        for _ in 0..50 {
            // a step whose asked-for gain is below the rounding of f would be accepted on the
            // noise test without moving x measurably, and the iteration would repeat itself until
            // max_iter (as in `newton::maximize`): end the search, and let the floor below judge
            if stalled(t, dd, noise) {
                break;
            }
            for i in 0..n {
                let u = 2.0 * (t * p[i]) * (0.5 / x[i]);
                xt[i] = x[i] * (1.0 + u * (1.0 + 0.5 * u));
            }
            if let Some(ft) = g_value(c, xt, w) {
                let good = if t * dd < noise {
                    ft >= f - noise
                } else {
                    ft >= f + 1e-4 * t * dd
                };
                if good {
                    f = ft;
                    accepted = true;
                    break;
                }
            }
            t *= 0.5;
        }
        if !accepted {
            // restore the factor at x for the caller and judge the stall
            f = g_value(c, x, w).unwrap_or(f);
            // the model's predicted remaining gain dd / 2 below 1e-10 relative: A.C. within 1e-10
            // of the optimum, which an ill-conditioned M_m's rounding of f hides from Armijo
            let floor = dd <= 1e-10 * (1.0 + f.abs());
            let stop = if floor || rel <= 1e-8 {
                Stop::Converged
            } else {
                Stop::LineSearch
            };
            return DiagOutcome {
                f,
                iterations: it,
                grad_norm: gn,
                stop,
            };
        }
        x.copy_from_slice(xt);
    }
}
