//! Gear ratios within limits: a projected Newton method (Bertsekas 1982) on the box that the ratio
//! limits make in the solver's scaled variables (`objective`; the method's choices are explained in
//! `python/gearcap/bounded.py`'s module docstring).
//!
//! Each run maximizes sum_k w_k F_k(Y) (or min_k (F_k(Y) + o_k), below), F_k(Y) = log|det Y| -
//! log det(C_k + Y Y^T), over the free
//! entries of its design's pattern, each entry within [lo, hi]. Python (`gearcap.bounded`) sets up
//! the scaling, the boxes (oriented by the continuous optimum's signs) and the starts, and keeps the
//! best run of each design; this kernel runs the starts, every run on its own (so results depend
//! neither on the batch nor on the thread count).
//!
//! An iteration: the entries at a limit whose gradient points out of the box are held (moved
//! along the gradient, and so kept at the limit by the projection); the others take a Newton step
//! with the Hessian of their block, its eigenvalues replaced by their magnitudes (floored at 1e-8
//! of the largest) so that the step ascends (`bounded_step`: by Cholesky where the block is safely
//! definite, the eigen-solve otherwise); an Armijo search along the projection arc. A run stops
//! at a Karush-Kuhn-Tucker point (projected gradient <= tol), or when no step is measurable (then
//! converged if the projected gradient is at rounding level, 1e-7).
//!
//! The max-min objectives (the smallest A.C., or A.C./bound, over the postures: `offsets` given) run
//! the same iteration on a log-barrier function of (Y, t) for mu = 1e-2 .. 1e-10 (`max_min_run`).
//! It replaced session 39's numpy code (the same method), about 30 times faster. The tests compare
//! the results with scipy: L-BFGS-B on the same boxes, and SLSQP on the max-min's epigraph form
//! (`tests/test_bounded.py`).

use nalgebra::{allocator::Allocator, DefaultAllocator};
use rayon::prelude::*;

use super::bounded_step::{newton_direction, StepWork};
use super::objective::{self, YWork};
use crate::error::{Error, Result};
use crate::linalg::{load_row_major, zeros, Mat, Size};

/// Armijo's sufficient-increase constant and the line search's halvings, as in the numpy reference.
const ARMIJO: f64 = 1e-4;
const HALVINGS: usize = 60;
/// Runs per rayon task: fixed, so that splitting (and nothing else) depends on the batch only.
const RUNS_PER_TASK: usize = 4;

/// B designs with R starts each; matrices row-major n x n.
pub struct BoxArgs<'a> {
    pub n: usize,
    /// postures per design
    pub k: usize,
    /// starts per design
    pub r: usize,
    /// (B, K, n, n) scaled link inertias C_k of each design (symmetric positive definite)
    pub c: &'a [f64],
    /// (K) posture weights, summing to 1
    pub weights: &'a [f64],
    /// (B, n, n) each design's pattern (non-zero: free)
    pub pattern: &'a [f64],
    /// (B, R, n, n) the starts (entries off the pattern ignored)
    pub y0: &'a [f64],
    /// (B, n, n) each free entry's box
    pub lo: &'a [f64],
    pub hi: &'a [f64],
    /// None: maximize sum_k w_k F_k. Some((B, K) offsets o_k): maximize min_k (F_k + o_k) (the max-min
    /// objectives: o_k turns F_k into log A.C._k, or log A.C._k / bound_k), by the barrier path.
    pub offsets: Option<&'a [f64]>,
    pub tol: f64,
    pub max_iter: u32,
}

/// What a run keeps fixed: its pattern's free entries, each one's box, and when to stop.
struct Task<'a> {
    free: &'a [(usize, usize)],
    lo: &'a [f64],
    hi: &'a [f64],
    tol: f64,
    max_iter: u32,
}

/// The function one projected Newton run maximizes.
#[derive(Clone, Copy)]
enum Obj<'a> {
    /// sum_k w_k F_k(y), over z = y
    Mean(&'a [f64]),
    /// t + mu sum_k log(F_k(y) + o_k - t), over z = (y, t): its maximizer tends to the max-min optimum
    /// as mu -> 0, within K mu in the objective
    Barrier { o: &'a [f64], mu: f64 },
}

/// Per run (B * R of them, design-major): the end point (n x n, zero off the pattern), its
/// objective (-inf where the start gave a singular Y), converged, projected gradient, iterations.
#[derive(Debug, Default)]
pub struct BoxOutput {
    pub y: Vec<f64>,
    pub f: Vec<f64>,
    pub converged: Vec<bool>,
    pub grad_norm: Vec<f64>,
    pub iterations: Vec<i64>,
}

struct RunOut {
    f: f64,
    converged: bool,
    grad_norm: f64,
    iterations: i64,
}

pub fn projected_newton(a: &BoxArgs) -> Result<BoxOutput> {
    check(a)?;
    crate::dispatch_n!(a.n, run_all, a)
}

fn check(a: &BoxArgs) -> Result<()> {
    let (n, k, r) = (a.n, a.k, a.r);
    let nn = n * n;
    if n == 0 || k == 0 {
        return Err(Error::shape(
            "Mm",
            "expected n >= 1 joints and K >= 1 postures",
        ));
    }
    let b = a.pattern.len() / nn;
    let sizes = [
        ("C", a.c.len(), b * k * nn),
        ("weights", a.weights.len(), k),
        ("pattern", a.pattern.len(), b * nn),
        ("y0", a.y0.len(), b * r * nn),
        ("lo", a.lo.len(), b * nn),
        ("hi", a.hi.len(), b * nn),
        ("offsets", a.offsets.map_or(b * k, |o| o.len()), b * k),
    ];
    for (name, got, want) in sizes {
        if got != want {
            return Err(Error::shape(
                name,
                format!("expected {want} numbers for {b} designs, {k} postures, {r} starts, n = {n}; got {got}"),
            ));
        }
    }
    if let Some(e) = a
        .offsets
        .and_then(|o| o.iter().position(|v| !v.is_finite()))
    {
        return Err(Error::new(
            crate::error::ErrorKind::NonFinite,
            "offsets",
            "expected finite offsets",
        )
        .at(vec![e / k, e % k]));
    }
    if !(a.tol > 0.0 && a.tol < 1.0) {
        return Err(Error::value(
            "tol",
            format!("expected a number in (0, 1); got {}", a.tol),
        ));
    }
    for d in 0..b {
        for e in 0..nn {
            let (l, h) = (a.lo[d * nn + e], a.hi[d * nn + e]);
            if a.pattern[d * nn + e] != 0.0
                && !(l <= h && l < f64::INFINITY && h > f64::NEG_INFINITY)
            {
                return Err(Error::value(
                    "lo, hi",
                    format!("expected lo <= hi, not both infinite on one side; got [{l}, {h}]"),
                )
                .at(vec![d, e / n, e % n]));
            }
        }
        for q in 0..r {
            let y = &a.y0[(d * r + q) * nn..(d * r + q + 1) * nn];
            if let Some(e) = y.iter().position(|v| !v.is_finite()) {
                return Err(Error::new(
                    crate::error::ErrorKind::NonFinite,
                    "y0",
                    "expected finite starts",
                )
                .at(vec![d, q, e / n, e % n]));
            }
        }
    }
    Ok(())
}

/// Scratch of one thread: the matrices of `objective`, the postures' C_k, gradient, Hessian.
struct Work<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    yw: YWork<D>,
    c: Vec<Mat<D>>,
    fk: Vec<f64>,
    g: Vec<f64>,
    gk: Vec<f64>,
    h: Vec<f64>,
    hk: Vec<f64>,
}

impl<D: Size> Work<D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    fn new(d: D, k: usize) -> Self {
        Work {
            yw: YWork::new(d),
            c: (0..k).map(|_| zeros(d)).collect(),
            fk: Vec::with_capacity(k),
            g: Vec::new(),
            gk: Vec::new(),
            h: Vec::new(),
            hk: Vec::new(),
        }
    }
}

fn run_all<D: Size>(d: D, a: &BoxArgs) -> Result<BoxOutput>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let (n, k, r) = (a.n, a.k, a.r);
    let nn = n * n;
    let b = a.pattern.len() / nn;
    let runs = b * r;
    let mut y = vec![0.0; runs * nn];
    let mut outs: Vec<RunOut> = Vec::with_capacity(runs);
    y.par_chunks_mut(RUNS_PER_TASK * nn)
        .enumerate()
        .map(|(chunk, ys)| {
            let mut w = Work::new(d, k);
            let mut free = Vec::with_capacity(nn);
            // the current design's free entries (row-major indices) and their boxes, shared by its runs
            let (mut idx, mut lo, mut hi) = (Vec::new(), Vec::new(), Vec::new());
            let mut last_design = usize::MAX;
            let mut res = Vec::with_capacity(RUNS_PER_TASK);
            for (q, yq) in ys.chunks_mut(nn).enumerate() {
                let run = chunk * RUNS_PER_TASK + q;
                let des = run / r;
                if des != last_design {
                    last_design = des;
                    free.clear();
                    free.extend(
                        (0..nn)
                            .filter(|&e| a.pattern[des * nn + e] != 0.0)
                            .map(|e| (e / n, e % n)),
                    );
                    idx = free.iter().map(|&(i, j)| i * n + j).collect();
                    lo = idx.iter().map(|&e| a.lo[des * nn + e]).collect();
                    hi = idx.iter().map(|&e| a.hi[des * nn + e]).collect();
                    for (kk, ck) in w.c.iter_mut().enumerate() {
                        load_row_major(ck, &a.c[(des * k + kk) * nn..(des * k + kk + 1) * nn]);
                    }
                }
                let mut z: Vec<f64> = idx
                    .iter()
                    .zip(lo.iter().zip(&hi))
                    .map(|(&e, (&l, &h))| a.y0[run * nn + e].clamp(l, h))
                    .collect();
                let task = Task {
                    free: &free,
                    lo: &lo,
                    hi: &hi,
                    tol: a.tol,
                    max_iter: a.max_iter,
                };
                let out = match a.offsets {
                    None => one_run(&task, Obj::Mean(a.weights), &mut z, &mut w),
                    Some(o) => max_min_run(&task, &o[des * k..(des + 1) * k], &mut z, &mut w),
                };
                yq.fill(0.0);
                for (&e, &v) in idx.iter().zip(&z) {
                    yq[e] = v;
                }
                res.push(out);
            }
            res
        })
        .collect::<Vec<_>>()
        .into_iter()
        .for_each(|v| outs.extend(v));
    Ok(BoxOutput {
        y,
        f: outs.iter().map(|o| o.f).collect(),
        converged: outs.iter().map(|o| o.converged).collect(),
        grad_norm: outs.iter().map(|o| o.grad_norm).collect(),
        iterations: outs.iter().map(|o| o.iterations).collect(),
    })
}

/// F_k(y) for every posture into w.fk; false where Y or some C_k + Y Y^T is singular.
fn posture_values<D: Size>(free: &[(usize, usize)], y: &[f64], w: &mut Work<D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    w.fk.clear();
    for ck in &w.c {
        match objective::value(ck, free, None, y, &mut w.yw) {
            Some(v) => w.fk.push(v),
            None => return false,
        }
    }
    true
}

/// The objective at z, or -inf where Y or some C_k + Y Y^T is singular (or, for the barrier, where
/// some F_k + o_k <= t).
fn value<D: Size>(free: &[(usize, usize)], obj: Obj, z: &[f64], w: &mut Work<D>) -> f64
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let m = free.len();
    if !posture_values(free, &z[..m], w) {
        return f64::NEG_INFINITY;
    }
    match obj {
        Obj::Mean(wts) => w.fk.iter().zip(wts).map(|(f, wk)| wk * f).sum(),
        Obj::Barrier { o, mu } => {
            let t = z[m];
            let mut s = 0.0;
            for (f, ok) in w.fk.iter().zip(o) {
                let gap = f + ok - t;
                if !(gap > 0.0) {
                    return f64::NEG_INFINITY;
                }
                s += gap.ln();
            }
            t + mu * s
        }
    }
}

/// The objective's gradient (and Hessian, row-major) at z into w.g (w.h); false where a
/// factorisation fails or a barrier gap is not positive.
fn derivatives<D: Size>(
    free: &[(usize, usize)],
    obj: Obj,
    z: &[f64],
    hess: bool,
    w: &mut Work<D>,
) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let m = free.len();
    let nz = z.len();
    w.g.clear();
    w.g.resize(nz, 0.0);
    w.gk.resize(m, 0.0);
    if hess {
        w.h.clear();
        w.h.resize(nz * nz, 0.0);
        w.hk.resize(m * m, 0.0);
    }
    if let Obj::Barrier { .. } = obj {
        w.g[m] = 1.0;
    }
    for kk in 0..w.c.len() {
        let h = if hess { Some(&mut w.hk[..]) } else { None };
        let Some((fk, _)) =
            objective::derivs(&w.c[kk], free, None, &z[..m], &mut w.yw, &mut w.gk, h)
        else {
            return false;
        };
        // the weight of posture k's gradient, and of its outer product (the barrier's second term)
        let (a1, a2) = match obj {
            Obj::Mean(wts) => (wts[kk], 0.0),
            Obj::Barrier { o, mu } => {
                let gap = fk + o[kk] - z[m];
                if !(gap > 0.0) {
                    return false;
                }
                let inv = 1.0 / gap;
                w.g[m] -= mu * inv;
                if hess {
                    for a in 0..m {
                        w.h[a * nz + m] += mu * inv * inv * w.gk[a];
                    }
                    w.h[m * nz + m] -= mu * inv * inv;
                }
                (mu * inv, mu * inv * inv)
            }
        };
        for (g, gk) in w.g.iter_mut().zip(&w.gk) {
            *g += a1 * gk;
        }
        if hess {
            // row by row over slices: the same operations, in the same order, as indexing h[a nz + b],
            // which had kept the bounds checks in the loop (22 % of the samples of an n = 6 max-min
            // solve over 4 postures; that solve 9.7-11.0 s -> 7.7-7.9 s, the same bits)
            let (h, hk, gk) = (&mut w.h, &w.hk, &w.gk[..m]);
            for a in 0..m {
                let ga = a2 * gk[a];
                let row = &mut h[a * nz..a * nz + m];
                for ((x, hab), gb) in row.iter_mut().zip(&hk[a * m..(a + 1) * m]).zip(gk) {
                    *x += a1 * hab - ga * gb;
                }
            }
        }
    }
    if hess && nz > m {
        for a in 0..m {
            w.h[m * nz + a] = w.h[a * nz + m];
        }
    }
    true
}

/// max_y min_k (F_k + o_k) within the box, along the barrier path mu = 1e-2, 1e-3, .., 1e-10, each
/// stage a projected Newton run from the last; `z` (y) in and out. The result's objective is
/// min_k (F_k + o_k), and "converged" is judged on the max-min's own optimality condition: the
/// barrier's multipliers lambda_k = mu / (F_k + o_k - t), normalised to sum 1, weight the postures'
/// gradients; at a max-min optimum their weighted gradient is stationary within the box, here to
/// max(tol, 1e-5) in scaled variables. (At mu = 1e-10 the stage's own gradient is rounding: the gaps
/// carry F's absolute error.) A first stage at 1e-1 smooths the max-min so much that runs leave their
/// starts' basins (on 120 test designs with 24 starts: 1 maximum missed against SLSQP from 1e-1, none
/// from 1e-2, in the numpy version of this path).
fn max_min_run<D: Size>(task: &Task, o: &[f64], z: &mut [f64], w: &mut Work<D>) -> RunOut
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let (free, lo, hi) = (task.free, task.lo, task.hi);
    let m = free.len();
    let mut out = RunOut {
        f: f64::NEG_INFINITY,
        converged: false,
        grad_norm: f64::INFINITY,
        iterations: 0,
    };
    if !posture_values(free, z, w) {
        return out;
    }
    let fmin =
        w.fk.iter()
            .zip(o)
            .map(|(f, ok)| f + ok)
            .fold(f64::INFINITY, f64::min);
    let mut zt: Vec<f64> = z.iter().copied().chain([fmin - 1.0]).collect();
    let lo_t: Vec<f64> = lo.iter().copied().chain([f64::NEG_INFINITY]).collect();
    let hi_t: Vec<f64> = hi.iter().copied().chain([f64::INFINITY]).collect();
    for stage in 2..=10 {
        let mu = 10f64.powi(-stage);
        let stage_task = Task {
            lo: &lo_t,
            hi: &hi_t,
            ..*task
        };
        out.iterations += one_run(&stage_task, Obj::Barrier { o, mu }, &mut zt, w).iterations;
    }
    z.copy_from_slice(&zt[..m]);
    let t = zt[m];
    if !posture_values(free, z, w) {
        return out;
    }
    let gaps: Vec<f64> = w.fk.iter().zip(o).map(|(f, ok)| f + ok - t).collect();
    out.f =
        w.fk.iter()
            .zip(o)
            .map(|(f, ok)| f + ok)
            .fold(f64::INFINITY, f64::min);
    // the multiplier-weighted gradient of the postures
    let mut lam: Vec<f64> = gaps.iter().map(|g| 1.0 / g.max(1e-300)).collect();
    let total: f64 = lam.iter().sum();
    lam.iter_mut().for_each(|l| *l /= total);
    let mut gl = vec![0.0; m];
    for (kk, l) in lam.iter().enumerate() {
        if objective::derivs(&w.c[kk], free, None, z, &mut w.yw, &mut w.gk, None).is_none() {
            return out;
        }
        for (g, gk) in gl.iter_mut().zip(&w.gk) {
            *g += l * gk;
        }
    }
    out.grad_norm = projected_norm(z, &gl, lo, hi);
    out.converged = out.grad_norm <= task.tol.max(1e-5);
    out
}

/// max_a |clip(z_a + g_a) - z_a|: zero exactly at a KKT point of the box problem.
fn projected_norm(z: &[f64], g: &[f64], lo: &[f64], hi: &[f64]) -> f64 {
    z.iter()
        .zip(g)
        .zip(lo.iter().zip(hi))
        .map(|((&z, &g), (&l, &h))| ((z + g).clamp(l, h) - z).abs())
        .fold(0.0, f64::max)
}

fn one_run<D: Size>(task: &Task, obj: Obj, z: &mut [f64], w: &mut Work<D>) -> RunOut
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let (free, lo, hi, tol) = (task.free, task.lo, task.hi, task.tol);
    let m = z.len();
    let mut f = value(free, obj, z, w);
    let mut out = RunOut {
        f,
        converged: false,
        grad_norm: f64::INFINITY,
        iterations: 0,
    };
    if !f.is_finite() {
        return out;
    }
    let mut held = vec![false; m];
    let mut dir = vec![0.0; m];
    let mut zt = vec![0.0; m];
    let mut sw = StepWork::new(m);
    for _ in 0..task.max_iter {
        if !derivatives(free, obj, z, true, w) {
            break;
        }
        let pg = projected_norm(z, &w.g, lo, hi);
        out.grad_norm = pg;
        if pg <= tol {
            out.converged = true;
            break;
        }
        let eps = pg.min(1e-3);
        for a in 0..m {
            let width = (hi[a] - lo[a]).min(1.0);
            let g = w.g[a];
            held[a] = (z[a] <= lo[a] + eps * width && g < 0.0)
                || (z[a] >= hi[a] - eps * width && g > 0.0);
        }
        // the Newton direction of -H made positive definite on the entries not held (`bounded_step`)
        newton_direction(&w.h, &w.g, &held, &mut dir, &mut sw);
        let mut slope = 0.0;
        for a in 0..m {
            if held[a] {
                dir[a] = w.g[a];
            } else {
                slope += w.g[a] * dir[a];
            }
        }
        // Armijo along the projection arc
        let mut t = 1.0;
        let mut accepted = false;
        let mut ft = f64::NEG_INFINITY;
        for _ in 0..HALVINGS {
            let mut gain = t * slope;
            for a in 0..m {
                zt[a] = (z[a] + t * dir[a]).clamp(lo[a], hi[a]);
                if held[a] {
                    gain += w.g[a] * (zt[a] - z[a]);
                }
            }
            ft = value(free, obj, &zt, w);
            if ft > f64::NEG_INFINITY && ft >= f + ARMIJO * gain {
                accepted = true;
                break;
            }
            t *= 0.5;
        }
        out.iterations += 1;
        let zmax = z.iter().fold(0.0f64, |s, v| s.max(v.abs()));
        let step = z
            .iter()
            .zip(&zt)
            .fold(0.0f64, |s, (a, b)| s.max((a - b).abs()));
        let tiny = step <= 1e-15 * (1.0 + zmax);
        if accepted {
            z.copy_from_slice(&zt);
            f = ft;
        }
        if !accepted || tiny {
            // no measurable step: converged if the projected gradient is at rounding level
            if derivatives(free, obj, z, false, w) {
                out.grad_norm = projected_norm(z, &w.g, lo, hi);
                out.converged = out.grad_norm <= tol.max(1e-7);
            }
            break;
        }
    }
    out.f = f;
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3 x 3 correlation matrix, row-major.
    fn corr() -> Vec<f64> {
        vec![1.0, 0.3, -0.2, 0.3, 1.0, 0.4, -0.2, 0.4, 1.0]
    }

    fn args<'a>(
        c: &'a [f64],
        pat: &'a [f64],
        y0: &'a [f64],
        lo: &'a [f64],
        hi: &'a [f64],
        r: usize,
    ) -> BoxArgs<'a> {
        BoxArgs {
            n: 3,
            k: 1,
            r,
            c,
            weights: &[1.0],
            pattern: pat,
            y0,
            lo,
            hi,
            offsets: None,
            tol: 1e-10,
            max_iter: 200,
        }
    }

    #[test]
    fn an_unlimited_diagonal_run_reaches_the_closed_form_condition() {
        // diagonal: optimum has x_i (M^-1)_ii = 1/2 (docs/solver.md), x_i = y_i^2
        let c = corr();
        let pat = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let y0 = [0.5, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.7];
        let lo = [0.0; 9];
        let hi = [f64::INFINITY; 9];
        let o = projected_newton(&args(&c, &pat, &y0, &lo, &hi, 1)).unwrap();
        assert!(o.converged[0], "{:?}", o);
        let cm = nalgebra::Matrix3::from_row_slice(&c);
        let mut m = cm;
        for i in 0..3 {
            m[(i, i)] += o.y[i * 4] * o.y[i * 4];
        }
        let p = m.try_inverse().unwrap();
        for i in 0..3 {
            let x = o.y[i * 4] * o.y[i * 4];
            assert!((x * p[(i, i)] - 0.5).abs() < 1e-9, "{i}: {}", x * p[(i, i)]);
        }
    }

    #[test]
    fn a_binding_cap_holds_and_the_rest_is_stationary() {
        let c = corr();
        let pat = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let y0 = [0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.5];
        let lo = [0.0; 9];
        let mut hi = [f64::INFINITY; 9];
        hi[0] = 0.3; // below the unlimited optimum's y_0 (about 0.7)
        let o = projected_newton(&args(&c, &pat, &y0, &lo, &hi, 1)).unwrap();
        assert!(o.converged[0]);
        assert_eq!(o.y[0], 0.3);
        // the free entries: zero gradient, by central differences of the value
        let free = [(0, 0), (1, 1), (2, 2)];
        let mut w = Work::new(nalgebra::Const::<3>, 1);
        load_row_major(&mut w.c[0], &c);
        let z = [o.y[0], o.y[4], o.y[8]];
        for a in 1..3 {
            let (mut zp, mut zm) = (z, z);
            zp[a] += 1e-6;
            zm[a] -= 1e-6;
            let fd = (value(&free, Obj::Mean(&[1.0]), &zp, &mut w)
                - value(&free, Obj::Mean(&[1.0]), &zm, &mut w))
                / 2e-6;
            assert!(fd.abs() < 1e-7, "{a}: {fd}");
        }
        // and the capped entry wants more
        let (mut zp, zm) = (z, z);
        zp[0] += 1e-6;
        assert!(
            value(&free, Obj::Mean(&[1.0]), &zp, &mut w)
                > value(&free, Obj::Mean(&[1.0]), &zm, &mut w)
        );
    }

    #[test]
    fn runs_do_not_depend_on_the_batch() {
        let c = corr();
        let pat = [1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 1.0];
        let hi = [2.0; 9];
        let lo = [0.0; 9];
        let starts: Vec<f64> = (0..9 * 9)
            .map(|e| 0.1 + 0.9 * (((e * 37) % 17) as f64 / 17.0))
            .collect();
        let all = projected_newton(&args(&c, &pat, &starts, &lo, &hi, 9)).unwrap();
        for q in 0..9 {
            let one = projected_newton(&args(&c, &pat, &starts[q * 9..(q + 1) * 9], &lo, &hi, 1))
                .unwrap();
            assert_eq!(one.y, all.y[q * 9..(q + 1) * 9].to_vec());
            assert_eq!(one.f[0].to_bits(), all.f[q].to_bits());
        }
    }

    #[test]
    fn the_max_min_of_one_posture_is_its_maximum() {
        // min over one posture is that posture's F + o: the barrier path ends where the plain run does
        let c = corr();
        let pat = [1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 1.0];
        let y0 = [0.6, 0.1, 0.0, 0.0, 0.5, 0.2, 0.1, 0.0, 0.7];
        let lo = [0.0; 9];
        let hi = [0.45; 9];
        let plain = projected_newton(&args(&c, &pat, &y0, &lo, &hi, 1)).unwrap();
        let mut a = args(&c, &pat, &y0, &lo, &hi, 1);
        a.offsets = Some(&[2.5]);
        let mm = projected_newton(&a).unwrap();
        assert!(plain.converged[0] && mm.converged[0]);
        assert!(
            (mm.f[0] - 2.5 - plain.f[0]).abs() < 1e-9,
            "{} vs {}",
            mm.f[0] - 2.5,
            plain.f[0]
        );
        for (p, q) in plain.y.iter().zip(&mm.y) {
            assert!((p - q).abs() < 1e-4, "{p} vs {q}");
        }
    }

    #[test]
    fn bad_boxes_and_shapes_are_named_errors() {
        let c = corr();
        let pat = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let y0 = [0.5; 9];
        let mut lo = [0.0; 9];
        let hi = [1.0; 9];
        lo[4] = 2.0;
        let e = projected_newton(&args(&c, &pat, &y0, &lo, &hi, 1)).unwrap_err();
        assert_eq!(e.index, Some(vec![0, 1, 1]));
        let e = projected_newton(&args(&c, &pat, &y0[..8], &[0.0; 9], &hi, 1)).unwrap_err();
        assert_eq!(e.arg, "y0");
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        /// Any SPD C, a pattern holding the diagonal plus random entries, a random box around a
        /// random start: the run ends inside the box, never below its start, and at a KKT point
        /// when it says it converged (the projected gradient, recomputed here, is small).
        #[test]
        fn runs_stay_in_the_box_and_ascend(
            n in 2usize..5,
            g in proptest::collection::vec(-1.0..1.0f64, 16),
            extra in proptest::collection::vec(proptest::bool::ANY, 16),
            y in proptest::collection::vec(0.2..2.0f64, 16),
            width in proptest::collection::vec(0.0..3.0f64, 32),
        ) {
            let nn = n * n;
            let gm = nalgebra::DMatrix::from_row_slice(n, n, &g[..nn]);
            let cm = &gm * gm.transpose() + nalgebra::DMatrix::identity(n, n) * 0.2;
            let c: Vec<f64> = cm.transpose().as_slice().to_vec();
            let pat: Vec<f64> = (0..nn).map(|e| if e / n == e % n || extra[e] { 1.0 } else { 0.0 }).collect();
            let y0: Vec<f64> = (0..nn).map(|e| pat[e] * y[e]).collect();
            let lo: Vec<f64> = (0..nn).map(|e| (y0[e] - width[e]).max(0.0)).collect();
            let hi: Vec<f64> = (0..nn).map(|e| y0[e] + width[16 + e]).collect();
            let a = BoxArgs { n, k: 1, r: 1, c: &c, weights: &[1.0], pattern: &pat, y0: &y0, lo: &lo, hi: &hi,
                              offsets: None, tol: 1e-9, max_iter: 200 };
            let o = projected_newton(&a).unwrap();
            for e in 0..nn {
                proptest::prop_assert!(o.y[e] >= lo[e] && o.y[e] <= hi[e] || pat[e] == 0.0);
            }
            let free: Vec<(usize, usize)> = (0..nn).filter(|&e| pat[e] != 0.0).map(|e| (e / n, e % n)).collect();
            let at = |v: &[f64]| -> Vec<f64> { free.iter().map(|&(i, j)| v[i * n + j]).collect() };
            crate::dispatch_n!(n, check_run, &c, &free, &at(&y0), &at(&o.y), &at(&lo), &at(&hi), o.f[0], o.converged[0])?;
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn check_run<D: Size>(
        d: D,
        c: &[f64],
        free: &[(usize, usize)],
        z0: &[f64],
        z: &[f64],
        lo: &[f64],
        hi: &[f64],
        f: f64,
        converged: bool,
    ) -> std::result::Result<(), proptest::test_runner::TestCaseError>
    where
        DefaultAllocator: Allocator<D, D>,
        <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
    {
        let mut w = Work::new(d, 1);
        load_row_major(&mut w.c[0], c);
        let f0 = value(free, Obj::Mean(&[1.0]), z0, &mut w);
        proptest::prop_assert!(f >= f0 || !f0.is_finite(), "{f} below its start {f0}");
        if converged {
            // the projected gradient by central differences of the value (not the kernel's gradient)
            let mut g = vec![0.0; z.len()];
            for a in 0..z.len() {
                let h = 1e-6 * (1.0 + z[a].abs());
                let (mut zp, mut zm) = (z.to_vec(), z.to_vec());
                zp[a] += h;
                zm[a] -= h;
                g[a] = (value(free, Obj::Mean(&[1.0]), &zp, &mut w)
                    - value(free, Obj::Mean(&[1.0]), &zm, &mut w))
                    / (2.0 * h);
            }
            let pg = projected_norm(z, &g, lo, hi);
            proptest::prop_assert!(pg < 1e-5, "projected gradient {pg} at a converged run");
        }
        Ok(())
    }
}
