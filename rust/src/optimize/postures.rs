//! One design for many postures (the paper can only optimise at one posture).
//!
//! With one common scaling s_i (geometric mean over the postures of sqrt(M_m,ii)), posture k has
//! log A.C._k = F_k(Y) + kappa_k, F_k(Y) = log|det Y| - log det(C_k + Y Y^T),
//! C_k = diag(s)^-1 M_m,k diag(s)^-1, kappa_k a constant of the posture.
//! - "mean_log": maximise sum_k w_k log A.C._k (the weighted geometric-mean capacity) by the same
//!   Newton method as one posture (the derivatives add up).
//! - "worst": maximise min_k log A.C._k, a non-smooth max-min problem, solved exactly by a
//!   primal log-barrier path on (Y, t): maximise t + mu sum_k log(F_k + kappa_k - t) for mu -> 0.
//!   The barrier's optimality gap is at most K mu (a bound, not an estimate), and mu ends at
//!   `MU_FINAL` = 1e-10, so the result is the max-min optimum to ~1e-10 relative, not a smoothed
//!   surrogate whose error would not shrink.

use nalgebra::{allocator::Allocator, DefaultAllocator};
use rayon::prelude::*;

use crate::broadcast::{Broadcast, Operand};
use crate::dispatch::CHUNK;
use crate::error::{Error, Result};
use crate::linalg::{cholesky_into, zeros, Mat, Scaled, Size};
use crate::mechanism::spd_item_nolog;

use super::band::BandCycle;
use super::newton::{maximize, NewtonWork, Smooth, Stop};
use super::objective::{self, fill_y, YWork};
use super::single::{self, ScaledMech, SolveWork};
use super::{canonical_signs, positive_into, status, status_of_error, Options, PatternInfo};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PostureObjective {
    MeanLog,
    Worst,
}

pub struct PostureArgs<'a> {
    /// (..., K, n, n) as an operand of batch (...) with items of K*n*n numbers.
    pub mm: Operand<'a>,
    pub jtwj: Operand<'a>,
    pub rotor: Operand<'a>,
    pub pattern: Operand<'a>,
    pub w_phi: Option<Operand<'a>>,
    /// Posture weights (K), positive; normalised to sum 1.
    pub weights: Vec<f64>,
    pub k: usize,
    pub n: usize,
    pub objective: PostureObjective,
}

#[derive(Debug, Default)]
pub struct PostureOutput {
    pub shape: Vec<usize>,
    pub n: usize,
    pub k: usize,
    pub a: Vec<f64>,
    /// (N): the objective: weighted mean of log A.C. ("mean_log") or min A.C. ("worst")
    pub objective: Vec<f64>,
    /// (N, K) per-posture log A.C., and log of each posture's bound
    pub log_ac: Vec<f64>,
    pub log_bound: Vec<f64>,
    pub grad_norm: Vec<f64>,
    pub iterations: Vec<u32>,
    pub status: Vec<u8>,
}

struct Postures<'a, D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    c: &'a [Mat<D>],
    kappa: &'a [f64],
    weights: &'a [f64],
    free: &'a [(usize, usize)],
    band: Option<&'a BandCycle>,
    w: &'a mut YWork<D>,
    /// per-posture gradients (K x nv) and Hessian scratch (nv x nv)
    gk: &'a mut [f64],
    hk: &'a mut [f64],
    mu: f64,
    objective: PostureObjective,
}

impl<D: Size> Postures<'_, D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    fn nvy(&self) -> usize {
        self.free.len()
    }
}

impl<D: Size> Smooth for Postures<'_, D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    fn nv(&self) -> usize {
        self.nvy() + (self.objective == PostureObjective::Worst) as usize
    }

    fn value(&mut self, x: &[f64]) -> Option<f64> {
        let nv = self.nvy();
        match self.objective {
            PostureObjective::MeanLog => {
                let mut f = 0.0;
                for (k, c) in self.c.iter().enumerate() {
                    f += self.weights[k]
                        * (objective::value(c, self.free, self.band, &x[..nv], self.w)?
                            + self.kappa[k]);
                }
                Some(f)
            }
            PostureObjective::Worst => {
                let t = x[nv];
                let mut f = t;
                for (k, c) in self.c.iter().enumerate() {
                    let slack = objective::value(c, self.free, self.band, &x[..nv], self.w)?
                        + self.kappa[k]
                        - t;
                    if !(slack > 0.0) {
                        return None;
                    }
                    f += self.mu * slack.ln();
                }
                Some(f)
            }
        }
    }

    fn derivs(&mut self, x: &[f64], g: &mut [f64], h: &mut [f64]) -> Option<(f64, f64)> {
        let ny = self.nvy();
        let nv = self.nv();
        g[..nv].fill(0.0);
        h[..nv * nv].fill(0.0);
        let mut scale: f64 = 0.0;
        let mut f = if self.objective == PostureObjective::Worst {
            x[ny]
        } else {
            0.0
        };
        for (k, c) in self.c.iter().enumerate() {
            let gk = &mut self.gk[k * ny..(k + 1) * ny];
            let (fk, sk) = objective::derivs(
                c,
                self.free,
                self.band,
                &x[..ny],
                self.w,
                gk,
                Some(&mut self.hk[..ny * ny]),
            )?;
            match self.objective {
                PostureObjective::MeanLog => {
                    let wk = self.weights[k];
                    f += wk * (fk + self.kappa[k]);
                    scale = scale.max(wk * sk);
                    for a in 0..ny {
                        g[a] += wk * gk[a];
                        for b in 0..ny {
                            h[a * nv + b] += wk * self.hk[a * ny + b];
                        }
                    }
                }
                PostureObjective::Worst => {
                    let slack = fk + self.kappa[k] - x[ny];
                    if !(slack > 0.0) {
                        return None;
                    }
                    let (m1, m2) = (self.mu / slack, self.mu / (slack * slack));
                    f += self.mu * slack.ln();
                    scale = scale.max(m1 * sk);
                    for a in 0..ny {
                        g[a] += m1 * gk[a];
                        for b in 0..ny {
                            h[a * nv + b] += m1 * self.hk[a * ny + b] - m2 * gk[a] * gk[b];
                        }
                        h[a * nv + ny] += m2 * gk[a];
                        h[ny * nv + a] += m2 * gk[a];
                    }
                    g[ny] -= m1;
                    h[ny * nv + ny] -= m2;
                }
            }
        }
        if self.objective == PostureObjective::Worst {
            g[ny] += 1.0;
            scale = scale.max(1.0);
        }
        Some((f, scale))
    }
}

/// Per-thread scratch for one design instance.
struct PostureWork<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    c: Vec<Mat<D>>,
    kappa: Vec<f64>,
    s: Vec<f64>,
    sqrt_d: Vec<f64>,
    sqrt_w: Vec<f64>,
    sw: SolveWork<D>,
    mech: ScaledMech<D>,
    nw: NewtonWork,
    gk: Vec<f64>,
    hk: Vec<f64>,
    x: Vec<f64>,
    best: Vec<f64>,
    /// the default single-posture start of the current posture (the thorough search skips its own
    /// start where it is the same)
    start0: Vec<f64>,
}

fn fail_index(e: Error, design: &[usize], k: Option<usize>) -> Error {
    let mut ix = design.to_vec();
    if let Some(k) = k {
        ix.push(k);
    }
    let mut e = e;
    e.index = Some(ix);
    e
}

fn posture_impl<D: Size>(d: D, args: &PostureArgs, opts: &Options) -> Result<PostureOutput>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    opts.validate()?;
    let (n, kk) = (args.n, args.k);
    if args.weights.len() != kk || args.weights.iter().any(|w| !(*w > 0.0) || !w.is_finite()) {
        return Err(Error::value(
            "weights",
            format!("expected {kk} finite positive posture weights"),
        ));
    }
    let wsum: f64 = args.weights.iter().sum();
    let weights: Vec<f64> = args.weights.iter().map(|w| w / wsum).collect();
    let (bc, patterns) = super::broadcast_with_patterns(
        &args.mm,
        &args.jtwj,
        &args.rotor,
        &args.pattern,
        args.w_phi.as_ref(),
        n,
        opts.raise,
    )?;
    let total = bc.total;
    let mut out = PostureOutput {
        shape: bc.shape.clone(),
        n,
        k: kk,
        a: vec![0.0; total * n * n],
        objective: vec![0.0; total],
        log_ac: vec![0.0; total * kk],
        log_bound: vec![0.0; total * kk],
        grad_norm: vec![0.0; total],
        iterations: vec![0; total],
        status: vec![0; total],
    };
    // a design with K postures costs K single solves: small chunks keep both cores busy
    let ch = (CHUNK / kk.max(1)).max(1);
    let first_err = out
        .a
        .par_chunks_mut(ch * n * n)
        .zip(out.objective.par_chunks_mut(ch))
        .zip(out.log_ac.par_chunks_mut(ch * kk))
        .zip(out.log_bound.par_chunks_mut(ch * kk))
        .zip(out.grad_norm.par_chunks_mut(ch))
        .zip(out.iterations.par_chunks_mut(ch))
        .zip(out.status.par_chunks_mut(ch))
        .enumerate()
        .map(|(ci, ((((((a, obj), lac), lb), gn), its), st))| {
            let maxnv = n * n + 1;
            let mut pw = PostureWork {
                c: (0..kk).map(|_| zeros(d)).collect(),
                kappa: vec![0.0; kk],
                s: vec![0.0; n],
                sqrt_d: vec![0.0; n],
                sqrt_w: vec![0.0; n],
                sw: SolveWork::new(d, n),
                mech: ScaledMech::new(d, n),
                nw: NewtonWork::new(maxnv),
                gk: vec![0.0; kk * maxnv],
                hk: vec![0.0; maxnv * maxnv],
                x: vec![0.0; maxnv],
                best: vec![0.0; maxnv],
                start0: vec![0.0; maxnv],
            };
            let mut first: Option<(usize, Error)> = None;
            let start = ci * ch;
            bc.for_range(start, start + st.len(), |i, o| {
                let j = i - start;
                let a = &mut a[j * n * n..(j + 1) * n * n];
                let (lac, lb) = (
                    &mut lac[j * kk..(j + 1) * kk],
                    &mut lb[j * kk..(j + 1) * kk],
                );
                let design = bc_index(&bc, i);
                let r = solve_design(
                    d, args, &weights, &patterns, o, &design, opts, &mut pw, a, lac, lb,
                );
                match r {
                    Ok((f, g, it, code)) => {
                        obj[j] = f;
                        gn[j] = g;
                        its[j] = it;
                        st[j] = code;
                        if code != status::OK && !opts.raise {
                            a.fill(f64::NAN);
                            lac.fill(f64::NAN);
                            obj[j] = f64::NAN;
                        }
                    }
                    Err(e) => {
                        st[j] = status_of_error(&e);
                        a.fill(f64::NAN);
                        lac.fill(f64::NAN);
                        lb.fill(f64::NAN);
                        obj[j] = f64::NAN;
                        gn[j] = f64::NAN;
                        if first.is_none() {
                            first = Some((i, e));
                        }
                    }
                }
            });
            first
        })
        .reduce(|| None, crate::mechanism::earliest);
    if opts.raise {
        if let Some((_, e)) = first_err {
            return Err(e);
        }
    }
    Ok(out)
}

fn bc_index(bc: &Broadcast, i: usize) -> Vec<usize> {
    crate::broadcast::unravel(i, &bc.shape)
}

#[allow(clippy::too_many_arguments)]
fn solve_design<D: Size>(
    d: D,
    args: &PostureArgs,
    weights: &[f64],
    patterns: &[Result<PatternInfo>],
    o: &[usize; crate::broadcast::MAX_OPERANDS],
    design: &[usize],
    opts: &Options,
    pw: &mut PostureWork<D>,
    a_out: &mut [f64],
    log_ac: &mut [f64],
    log_bound: &mut [f64],
) -> Result<(f64, f64, u32, u8)>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let (n, kk) = (args.n, args.k);
    let n2 = n * n;
    let info = patterns[o[3]].as_ref().map_err(|e| e.clone())?;
    let rot = positive_into(&args.rotor, o[2], "rotor inertias", &mut pw.sqrt_d)?;
    let sw = match &args.w_phi {
        Some(op) => positive_into(op, o[4], "weights", &mut pw.sqrt_w)?,
        None => Scaled::ONE,
    };
    // per-posture views of this design's M_m and J^T W J
    let mm_items = args.mm.item(o[0]);
    let j_items = args.jtwj.item(o[1]);
    let jk = j_items.len() / n2; // K or 1
    let mm_op = Operand::new(args.mm.name, mm_items, vec![kk], n2)?;
    let j_op = Operand::new(args.jtwj.name, j_items, vec![jk], n2)?;
    let mut spds = Vec::with_capacity(kk);
    for k in 0..kk {
        spds.push(spd_item_nolog(d, &mm_op, k).map_err(|e| fail_index(e, design, Some(k)))?);
    }
    // common scaling: geometric mean over postures of sqrt(M_m,ii)
    for i in 0..n {
        pw.s[i] = (spds.iter().map(|s| s.m[(i, i)].ln()).sum::<f64>() / (2.0 * kk as f64)).exp();
    }
    let sum_log_s: f64 = pw.s.iter().map(|v| v.ln()).sum();
    let half_sld = rot.ln();
    let half_slw = sw.ln();
    let mut cbar = zeros(d);
    for (k, spd) in spds.iter().enumerate() {
        for i in 0..n {
            for j in 0..n {
                pw.c[k][(i, j)] = spd.m[(i, j)] / (pw.s[i] * pw.s[j]);
            }
        }
        cbar += &pw.c[k] * weights[k];
        let jj = spd_item_nolog(d, &j_op, if jk == 1 { 0 } else { k })
            .map_err(|e| fail_index(e, design, Some(k)))?;
        let half_ldj = 0.5 * crate::linalg::chol_logdet(&jj.l);
        pw.kappa[k] = half_ldj + half_slw - sum_log_s - half_sld;
        // this posture's own bound, eq. (42)
        let ld_mm = crate::linalg::chol_logdet(&spd.l);
        log_bound[k] =
            -(n as f64) * std::f64::consts::LN_2 + half_ldj + half_slw - half_sld - 0.5 * ld_mm;
    }
    // starting points: the single-posture optimum of the weighted-mean C, and of the first few postures
    let free = &info.free[..];
    let ny = free.len();
    let nv = ny + (args.objective == PostureObjective::Worst) as usize;
    let mut best_f = f64::NEG_INFINITY;
    let mut best_out = None;
    let n_starts = 1 + kk.min(3);
    // The thorough search (`Options::thorough`) starts from the thorough single-posture optimum as
    // well, after the default one (where the two differ): a superset of the default's runs, so
    // never below it.
    let searches: &[bool] = if opts.thorough {
        &[false, true]
    } else {
        &[false]
    };
    for (sidx, &thorough) in (0..n_starts).flat_map(|s| searches.iter().map(move |t| (s, t))) {
        let c0 = if sidx == 0 {
            cbar.clone()
        } else {
            pw.c[sidx - 1].clone()
        };
        if !set_mech(&mut pw.mech, &c0) {
            continue;
        }
        pw.sw.thorough = thorough;
        let s0 = single::solve(&pw.mech, info, 1e-10, opts.max_iter, &mut pw.sw);
        if s0.stop == Stop::Infeasible || (thorough && pw.start0[..ny] == pw.sw.best[..ny]) {
            continue;
        }
        if !thorough {
            pw.start0[..ny].copy_from_slice(&pw.sw.best[..ny]);
        }
        pw.x[..ny].copy_from_slice(&pw.sw.best[..ny]);
        let (c, kappa) = (std::mem::take(&mut pw.c), std::mem::take(&mut pw.kappa));
        let res = run_objective(args.objective, &c, &kappa, weights, info, opts, pw);
        (pw.c, pw.kappa) = (c, kappa);
        if let Some(out) = res {
            if out.f > best_f || best_out.is_none() {
                best_f = out.f;
                pw.best[..nv].copy_from_slice(&pw.x[..nv]);
                best_out = Some(out);
            }
        }
    }
    let Some(out) = best_out else {
        return Ok((f64::NAN, f64::NAN, 0, status::NUMERICAL_FAILURE));
    };
    // per-posture log A.C. at the design
    fill_y(free, &pw.best[..ny], &mut pw.sw.yw.y);
    let mut objective_value = f64::INFINITY;
    let mut mean = 0.0;
    for k in 0..kk {
        let r = objective::ratio_at_y(&pw.c[k], &mut pw.sw.yw).unwrap_or(Scaled::ZERO);
        log_ac[k] = r.ln() + pw.kappa[k];
        objective_value = objective_value.min(log_ac[k]);
        mean += weights[k] * log_ac[k];
    }
    for i in 0..n {
        for j in 0..n {
            a_out[i * n + j] = pw.s[i] * pw.sw.yw.y[(i, j)] / pw.sqrt_d[j];
        }
    }
    canonical_signs(a_out, n);
    let code = super::status_of_stop(out.stop);
    let f = match args.objective {
        PostureObjective::MeanLog => mean,
        PostureObjective::Worst => objective_value.exp(),
    };
    Ok((f, out.grad_norm, out.iterations, code))
}

/// Fills a ScaledMech from a (scaled) SPD matrix, for the single-posture start.
fn set_mech<D: Size>(m: &mut ScaledMech<D>, c: &Mat<D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = c.nrows();
    m.c.copy_from(c);
    if cholesky_into(&m.c, &mut m.lc, 0.0).is_none() {
        return false;
    }
    let mut det = Scaled::ONE;
    for i in 0..n {
        det.mul(m.lc[(i, i)] * m.lc[(i, i)]);
        m.s[i] = 1.0;
    }
    m.det_c = det;
    m.prod_s = Scaled::ONE;
    true
}

struct Run {
    f: f64,
    grad_norm: f64,
    iterations: u32,
    stop: Stop,
}

/// Newton on the posture objective from `pw.x[..ny]`; leaves the optimum in `pw.x`.
fn run_objective<D: Size>(
    objective: PostureObjective,
    c: &[Mat<D>],
    kappa: &[f64],
    weights: &[f64],
    info: &PatternInfo,
    opts: &Options,
    pw: &mut PostureWork<D>,
) -> Option<Run>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let (free, band) = (&info.free[..], info.band.as_ref());
    let ny = free.len();
    let (gk, hk, w, nw) = (&mut pw.gk, &mut pw.hk, &mut pw.sw.yw, &mut pw.nw);
    let mut x = std::mem::take(&mut pw.x);
    // mean_log first: it is the objective itself, or the start of the worst-case path
    let mut obj = Postures {
        c,
        kappa,
        weights,
        free,
        band,
        w,
        gk,
        hk,
        mu: 0.0,
        objective: PostureObjective::MeanLog,
    };
    let mut out = maximize(
        &mut obj,
        &mut x[..ny],
        opts.tol,
        opts.max_iter,
        nw,
        0.0,
        None,
    );
    let mut total_it = out.iterations;
    if objective == PostureObjective::Worst && out.stop != Stop::Infeasible {
        // strictly feasible t below the smallest posture value, then shrink mu
        let mut fmin = f64::INFINITY;
        for (k, ck) in c.iter().enumerate() {
            fmin = fmin.min(objective::value(ck, free, band, &x[..ny], obj.w)? + kappa[k]);
        }
        x[ny] = fmin - 1.0;
        obj.objective = PostureObjective::Worst;
        // mu stops at 1e-10: below that the slacks F_k + kappa_k - t (about mu) drown in the
        // rounding of F_k. The optimality gap is then at most K mu in log A.C.
        let mut mu = 1.0;
        loop {
            obj.mu = mu;
            let last = mu <= MU_FINAL;
            let tol = if last { opts.tol } else { 1e-8 };
            out = maximize(
                &mut obj,
                &mut x[..ny + 1],
                tol,
                opts.max_iter,
                nw,
                1e-13,
                None,
            );
            total_it += out.iterations;
            if out.stop == Stop::Infeasible || last {
                break;
            }
            mu *= 0.1;
        }
    }
    pw.x = x;
    Some(Run {
        f: out.f,
        grad_norm: out.grad_norm,
        iterations: total_it,
        stop: out.stop,
    })
}

/// Smallest barrier weight of the worst-case path.
pub const MU_FINAL: f64 = 1e-10;

/// One structure matrix per design for all its postures.
pub fn optimize_postures(args: &PostureArgs, opts: &Options) -> Result<PostureOutput> {
    crate::dispatch_n!(args.n, posture_impl, args, opts)
}
