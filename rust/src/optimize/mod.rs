//! Optimal gear ratios: maximise A.C. over the free entries of the structure matrix, for batches
//! of (mechanism, pattern) instances. See `objective` for the scaled problem, `single` for one
//! instance, `newton` for the globalised Newton method.

pub mod diagonal;
pub mod newton;
pub mod objective;
pub mod postures;
pub mod single;
pub mod structure;

use nalgebra::{allocator::Allocator, DefaultAllocator};
use rayon::prelude::*;

use crate::broadcast::{Broadcast, Operand};
use crate::dispatch::CHUNK;
use crate::error::{Error, ErrorKind, Result};
use crate::linalg::{cholesky_into, spd_inverse_from_chol, zeros, Mat, Size};
use crate::mechanism::{check_finite, spd_item};

use newton::Stop;
use single::{ScaledMech, SolveWork};
use structure::PatternInfo;

/// Status codes, one per instance (exposed to Python as `gearcap.STATUS`).
pub mod status {
    pub const OK: u8 = 0;
    pub const MAX_ITER: u8 = 1;
    pub const STALLED: u8 = 2;
    pub const INVALID_MECHANISM: u8 = 3;
    pub const INVALID_PATTERN: u8 = 4;
    pub const STRUCTURALLY_SINGULAR: u8 = 5;
    pub const NUMERICAL_FAILURE: u8 = 6;
}

/// Ratio to the bound from which a design counts as attaining it.
pub const ATTAIN_RTOL: f64 = 1e-9;

pub struct OptimizeArgs<'a> {
    pub mm: Operand<'a>,
    pub jtwj: Operand<'a>,
    pub rotor: Operand<'a>,
    pub pattern: Operand<'a>,
    pub w_phi: Option<Operand<'a>>,
    pub n: usize,
}

#[derive(Clone, Copy, Debug)]
pub struct Options {
    pub tol: f64,
    pub max_iter: u32,
    /// true: the first invalid element raises; false: it gets NaN results and a status code.
    pub raise: bool,
}

impl Options {
    pub fn validate(&self) -> Result<()> {
        if !(self.tol > 0.0 && self.tol < 1.0) {
            return Err(Error::value(
                "tol",
                format!("expected 0 < tol < 1; got {}", self.tol),
            ));
        }
        Ok(())
    }
}

/// Scalars per instance, in this order.
pub const SCALARS: [&str; 5] = ["ac", "log_ac", "bound", "ratio", "grad_norm"];
/// Flags per instance, in this order.
pub const FLAGS: [&str; 3] = ["converged", "attains_bound", "unique"];

#[derive(Debug, Default)]
pub struct OptimizeOutput {
    pub shape: Vec<usize>,
    pub n: usize,
    /// Optimal A, row-major (N, n, n), columns sign-canonical (largest-magnitude entry positive).
    pub a: Vec<f64>,
    /// M_r = A diag(I) A^T, (N, n, n).
    pub m_r: Vec<f64>,
    /// (N, 5): see `SCALARS`.
    pub scalars: Vec<f64>,
    /// (N, 3): see `FLAGS`.
    pub flags: Vec<u8>,
    pub iterations: Vec<u32>,
    pub status: Vec<u8>,
}

/// Per-operand precomputation; `Err` items become a status code (errors="nan") or the error.
pub(crate) struct Prepared<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub mech: Vec<Result<ScaledMech<D>>>,
    pub half_ld_j: Vec<Result<f64>>,
    pub rotor: Vec<Result<(Vec<f64>, f64)>>,
    pub w: Vec<Result<f64>>,
    pub pattern: Vec<Result<PatternInfo>>,
}

pub(crate) fn scaled_mech<D: Size>(d: D, op: &Operand, k: usize) -> Result<ScaledMech<D>>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let spd = spd_item(d, op, k)?;
    let n = spd.m.nrows();
    let s: Vec<f64> = (0..n).map(|i| spd.m[(i, i)].sqrt()).collect();
    let mut c = zeros(d);
    for i in 0..n {
        for j in 0..n {
            c[(i, j)] = spd.m[(i, j)] / (s[i] * s[j]);
        }
    }
    let mut lc = zeros(d);
    cholesky_into(&c, &mut lc, 0.0).ok_or_else(|| {
        Error::new(
            ErrorKind::NotPositiveDefinite,
            op.name,
            "expected a symmetric positive-definite matrix; numerically singular",
        )
        .at(op.unravel(k))
    })?;
    let logdet_c = crate::linalg::chol_logdet(&lc);
    let (mut inv, mut tmp) = (zeros(d), zeros(d));
    spd_inverse_from_chol(&lc, &mut inv, &mut tmp);
    let cinv_diag = (0..n).map(|i| inv[(i, i)]).collect();
    // reverse Cholesky: U U^T = C with U upper = J chol(J C J) J
    let mut jcj = zeros(d);
    for i in 0..n {
        for j in 0..n {
            jcj[(i, j)] = c[(n - 1 - i, n - 1 - j)];
        }
    }
    cholesky_into(&jcj, &mut tmp, 0.0).ok_or_else(|| {
        Error::new(
            ErrorKind::NotPositiveDefinite,
            op.name,
            "expected a symmetric positive-definite matrix; numerically singular",
        )
        .at(op.unravel(k))
    })?;
    let mut uc = zeros(d);
    for i in 0..n {
        for j in 0..n {
            uc[(i, j)] = tmp[(n - 1 - i, n - 1 - j)];
        }
    }
    Ok(ScaledMech {
        s,
        c,
        lc,
        uc,
        logdet_c,
        cinv_diag,
    })
}

pub(crate) fn positive_item(op: &Operand, k: usize, what: &str) -> Result<(Vec<f64>, f64)> {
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
    Ok((
        v.iter().map(|x| x.sqrt()).collect(),
        v.iter().map(|x| x.ln()).sum(),
    ))
}

pub(crate) fn pattern_item(op: &Operand, k: usize, n: usize) -> Result<PatternInfo> {
    check_finite(op, k)?;
    structure::analyse(op.name, op.item(k), n).map_err(|e| e.at(op.unravel(k)))
}

fn par_items<T: Send>(
    count: usize,
    f: impl Fn(usize) -> Result<T> + Sync + Send,
) -> Vec<Result<T>> {
    (0..count).into_par_iter().with_min_len(16).map(f).collect()
}

pub(crate) fn first_error<T>(items: &[Result<T>]) -> Result<()> {
    for it in items {
        if let Err(e) = it {
            return Err(e.clone());
        }
    }
    Ok(())
}

pub(crate) fn status_of_error(e: &Error) -> u8 {
    match e.kind {
        ErrorKind::StructurallySingular => status::STRUCTURALLY_SINGULAR,
        _ if e.arg == "pattern" => status::INVALID_PATTERN,
        _ => status::INVALID_MECHANISM,
    }
}

fn prepare<D: Size>(d: D, args: &OptimizeArgs, raise: bool) -> Result<Prepared<D>>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let mech = par_items(args.mm.count(), |k| scaled_mech(d, &args.mm, k));
    let half_ld_j = par_items(args.jtwj.count(), |k| {
        spd_item(d, &args.jtwj, k).map(|s| 0.5 * s.logdet)
    });
    let rotor = par_items(args.rotor.count(), |k| {
        positive_item(&args.rotor, k, "rotor inertias")
    });
    let w = match &args.w_phi {
        Some(op) => par_items(op.count(), |k| positive_item(op, k, "weights").map(|x| x.1)),
        None => vec![Ok(0.0)],
    };
    let pattern = par_items(args.pattern.count(), |k| {
        pattern_item(&args.pattern, k, args.n)
    });
    if raise {
        first_error(&mech)?;
        first_error(&half_ld_j)?;
        first_error(&rotor)?;
        first_error(&w)?;
        first_error(&pattern)?;
    }
    Ok(Prepared {
        mech,
        half_ld_j,
        rotor,
        w,
        pattern,
    })
}

/// Sign convention: the largest-magnitude entry of each column of A is positive (first on ties).
pub fn canonical_signs(a: &mut [f64], n: usize) {
    for j in 0..n {
        let mut best = 0;
        for i in 1..n {
            if a[i * n + j].abs() > a[best * n + j].abs() {
                best = i;
            }
        }
        if a[best * n + j] < 0.0 {
            for i in 0..n {
                a[i * n + j] = -a[i * n + j];
            }
        }
    }
}

/// Maps scaled Y back: A = diag(s) Y diag(I)^{-1/2}, canonical signs, and M_r = A diag(I) A^T.
pub(crate) fn unscale<D: Size>(
    y: &Mat<D>,
    s: &[f64],
    sqrt_d: &[f64],
    a: &mut [f64],
    m_r: &mut [f64],
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = s.len();
    for i in 0..n {
        for j in 0..n {
            a[i * n + j] = s[i] * y[(i, j)] / sqrt_d[j];
        }
    }
    canonical_signs(a, n);
    for i in 0..n {
        for j in 0..=i {
            let mut v = 0.0;
            for k in 0..n {
                v += y[(i, k)] * y[(j, k)];
            }
            v *= s[i] * s[j];
            m_r[i * n + j] = v;
            m_r[j * n + i] = v;
        }
    }
}

fn optimize_impl<D: Size>(d: D, args: &OptimizeArgs, opts: &Options) -> Result<OptimizeOutput>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    opts.validate()?;
    let empty: &[usize] = &[];
    let bc = Broadcast::new(&[
        (args.mm.name, &args.mm.batch),
        (args.jtwj.name, &args.jtwj.batch),
        (args.rotor.name, &args.rotor.batch),
        (args.pattern.name, &args.pattern.batch),
        (
            "w_phi",
            args.w_phi.as_ref().map(|w| &w.batch[..]).unwrap_or(empty),
        ),
    ])?;
    let p = prepare(d, args, opts.raise)?;
    let n = args.n;
    let n2 = n * n;
    let total = bc.total;
    let mut out = OptimizeOutput {
        shape: bc.shape.clone(),
        n,
        a: vec![0.0; total * n2],
        m_r: vec![0.0; total * n2],
        scalars: vec![0.0; total * SCALARS.len()],
        flags: vec![0; total * FLAGS.len()],
        iterations: vec![0; total],
        status: vec![0; total],
    };
    let ln2 = std::f64::consts::LN_2;
    out.a
        .par_chunks_mut(CHUNK * n2)
        .zip(out.m_r.par_chunks_mut(CHUNK * n2))
        .zip(out.scalars.par_chunks_mut(CHUNK * SCALARS.len()))
        .zip(out.flags.par_chunks_mut(CHUNK * FLAGS.len()))
        .zip(out.iterations.par_chunks_mut(CHUNK))
        .zip(out.status.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(ci, (((((a, mr), sc), fl), its), st))| {
            let mut w = SolveWork::new(d, n);
            let start = ci * CHUNK;
            bc.for_range(start, start + st.len(), |i, o| {
                let k = i - start;
                let (a, mr) = (&mut a[k * n2..(k + 1) * n2], &mut mr[k * n2..(k + 1) * n2]);
                let sc = &mut sc[k * SCALARS.len()..(k + 1) * SCALARS.len()];
                let fl = &mut fl[k * FLAGS.len()..(k + 1) * FLAGS.len()];
                let fail = |a: &mut [f64], mr: &mut [f64], sc: &mut [f64], code: u8| {
                    a.fill(f64::NAN);
                    mr.fill(f64::NAN);
                    sc.fill(f64::NAN);
                    code
                };
                let (mech, hj, rot, lw, pat) = match (
                    &p.mech[o[0]],
                    &p.half_ld_j[o[1]],
                    &p.rotor[o[2]],
                    &p.w[o[4]],
                    &p.pattern[o[3]],
                ) {
                    (Ok(m), Ok(j), Ok(r), Ok(w), Ok(pt)) => (m, *j, r, *w, pt),
                    (m, j, r, w, pt) => {
                        let e = [
                            m.as_ref().err(),
                            j.as_ref().err(),
                            r.as_ref().err(),
                            w.as_ref().err(),
                            pt.as_ref().err(),
                        ];
                        let code = e
                            .iter()
                            .flatten()
                            .map(|e| status_of_error(e))
                            .next()
                            .unwrap_or(status::INVALID_MECHANISM);
                        st[k] = fail(a, mr, sc, code);
                        return;
                    }
                };
                let solved = single::solve(mech, pat, opts.tol, opts.max_iter, &mut w);
                its[k] = solved.iterations;
                let code = match solved.stop {
                    Stop::Converged => status::OK,
                    Stop::MaxIter => status::MAX_ITER,
                    Stop::LineSearch => status::STALLED,
                    Stop::Infeasible => status::NUMERICAL_FAILURE,
                };
                st[k] = code;
                if code == status::NUMERICAL_FAILURE || (code != status::OK && !opts.raise) {
                    fail(a, mr, sc, code);
                    fl.fill(0);
                    return;
                }
                unscale(&w.y, &mech.s, &rot.0, a, mr);
                let sum_log_s: f64 = mech.s.iter().map(|v| v.ln()).sum();
                let log_ac = solved.f - sum_log_s - 0.5 * rot.1 + hj + 0.5 * lw;
                let log_ratio = solved.f + n as f64 * ln2 + 0.5 * mech.logdet_c;
                let log_bound = log_ac - log_ratio;
                let ratio = log_ratio.exp();
                sc[0] = log_ac.exp();
                sc[1] = log_ac;
                sc[2] = log_bound.exp();
                sc[3] = ratio;
                sc[4] = solved.grad_norm;
                fl[0] = (code == status::OK) as u8;
                fl[1] = (ratio >= 1.0 - ATTAIN_RTOL) as u8;
                fl[2] = solved.unique as u8;
            });
        });
    Ok(out)
}

/// Optimal structure matrices for every broadcast (mechanism, pattern) combination.
pub fn optimize(args: &OptimizeArgs, opts: &Options) -> Result<OptimizeOutput> {
    crate::dispatch_n!(args.n, optimize_impl, args, opts)
}
