//! Acceleration capacity, eq. (14) with eq. (22), and its bound, eq. (42), over broadcast batches.
//!
//! A.C. = sqrt(det J^T W_x J) |det A| sqrt(det W_phi) / det(M_m + A D A^T),   D = diag(rotor inertia).
//!
//! |det A| comes from LU (never det(A W A^T), which squares A's conditioning) and det M from LDL^T.
//! Determinants are products of pivots kept as `Scaled` numbers, so nothing overflows and the hot
//! path needs no logarithm; the log variant stays finite where A.C. itself under- or overflows.

use nalgebra::{allocator::Allocator, DefaultAllocator};
use rayon::prelude::*;

mod fast;

use crate::broadcast::{Broadcast, Operand};
use crate::dispatch::CHUNK;
use crate::error::{Error, ErrorKind, Result};
use crate::linalg::{
    forward_solve_in_place, ldl_det, load_row_major, lu_abs_det, zeros, Mat, Scaled, Size,
};
use crate::mechanism::{half_exp, positive_batch, spd_batch, unit_weights, PositiveVec, Spd};

/// The arguments of `acceleration_capacity`, as operands (see `shapes` for building them).
pub struct CapacityArgs<'a> {
    pub mm: Operand<'a>,
    pub jtwj: Operand<'a>,
    pub rotor: Operand<'a>,
    pub a: Operand<'a>,
    pub w_phi: Option<Operand<'a>>,
    pub n: usize,
}

/// Pivots of M = M_m + B B^T below this fraction of their diagonal entry are too cancelled to trust;
/// such elements take the well-conditioned path det(M_m) det(I + K^T K), K = L_m^{-1} B.
const FAST_PIVOT_FLOOR: f64 = 1e-4;

/// Per-thread scratch matrices, allocated once per chunk (on the stack for fixed sizes).
struct Work<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    a: Mat<D>,
    b: Mat<D>,
    m: Mat<D>,
}

impl<D: Size> Work<D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    fn new(d: D) -> Self {
        Work {
            a: zeros(d),
            b: zeros(d),
            m: zeros(d),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Bad {
    NonFinite,
    Unevaluable,
}

/// |det A| / det(M_m + A D A^T) for one structure matrix.
#[inline(always)]
fn ratio_one<D: Size>(
    w: &mut Work<D>,
    mm: &Spd<D>,
    sqrt_d: &[f64],
    a: &[f64],
) -> std::result::Result<Scaled, Bad>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = w.a.nrows();
    // A cheap finiteness test: a sum of finite numbers is finite unless it overflows.
    let s: f64 = a.iter().sum();
    if !s.is_finite() && a.iter().any(|x| !x.is_finite()) {
        return Err(Bad::NonFinite);
    }
    load_row_major(&mut w.a, a);
    for i in 0..n {
        for j in 0..n {
            w.b[(i, j)] = w.a[(i, j)] * sqrt_d[j];
        }
    }
    // |det A| first: a singular A is a valid design with A.C. = 0, whatever M is
    let det_a = lu_abs_det(&mut w.a);
    if det_a.m == 0.0 {
        return Ok(Scaled::ZERO);
    }
    for i in 0..n {
        for j in 0..=i {
            let mut s = mm.m[(i, j)];
            for k in 0..n {
                s += w.b[(i, k)] * w.b[(j, k)];
            }
            w.m[(i, j)] = s;
        }
    }
    let bmax = w.b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    if bmax > HUGE {
        return Ok(det_a.div(row_scaled_det_m(w, mm)?));
    }
    let det_m = match ldl_det(&mut w.m, FAST_PIVOT_FLOOR) {
        Some(d) => d,
        None => robust_det_m(w, mm)?,
    };
    Ok(det_a.div(det_m))
}

/// Entries of B = A sqrt(D) beyond this would overflow B B^T.
const HUGE: f64 = 1e150;

/// det(M_m + B B^T) for huge gear ratios: M = D_r M' D_r with D_r the row sizes of B (at least
/// sqrt(M_m,ii)), so that M' has entries of order one. Cholesky-type factorizations are insensitive
/// to such a diagonal scaling, so the pivots of M' are as accurate as M's would be, without overflow.
#[cold]
#[inline(never)]
fn row_scaled_det_m<D: Size>(w: &mut Work<D>, mm: &Spd<D>) -> std::result::Result<Scaled, Bad>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = w.a.nrows();
    let mut dr = [0.0f64; 64];
    if n > 64 {
        return Err(Bad::Unevaluable);
    }
    let mut det = Scaled::ONE;
    for i in 0..n {
        let big = (0..n).fold(0.0f64, |m, k| m.max(w.b[(i, k)].abs()));
        let norm = if big > 0.0 {
            big * (0..n)
                .map(|k| (w.b[(i, k)] / big).powi(2))
                .sum::<f64>()
                .sqrt()
        } else {
            0.0
        };
        dr[i] = norm.max(mm.m[(i, i)].sqrt());
        det.mul(dr[i]);
        det.mul(dr[i]);
    }
    for i in 0..n {
        for k in 0..n {
            w.b[(i, k)] /= dr[i];
        }
    }
    for i in 0..n {
        for j in 0..=i {
            let mut s = mm.m[(i, j)] / dr[i] / dr[j];
            for k in 0..n {
                s += w.b[(i, k)] * w.b[(j, k)];
            }
            w.m[(i, j)] = s;
        }
    }
    let dm = ldl_det(&mut w.m, 0.0).ok_or(Bad::Unevaluable)?;
    Ok(det.times(dm))
}

/// det(M_m + B B^T) = det(M_m) det(I + K^T K) with K = L_m^{-1} B: I + K^T K has every eigenvalue
/// at least 1, so its LDL^T never cancels. B is pre-scaled by its largest entry so that K^T K cannot
/// overflow for absurdly large gear ratios.
#[cold]
#[inline(never)]
fn robust_det_m<D: Size>(w: &mut Work<D>, mm: &Spd<D>) -> std::result::Result<Scaled, Bad>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = w.a.nrows();
    let smax = w.b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    if !smax.is_finite() {
        return Err(Bad::Unevaluable);
    }
    // capped so that 1/s^2 stays a normal number (the identity term must survive)
    let s = if smax > 1e64 { smax.min(1e100) } else { 1.0 };
    w.b /= s;
    forward_solve_in_place(&mm.l, &mut w.b); // b := K / s
    let inv_s2 = 1.0 / (s * s);
    for i in 0..n {
        for j in 0..=i {
            let mut g = if i == j { inv_s2 } else { 0.0 };
            for k in 0..n {
                g += w.b[(k, i)] * w.b[(k, j)];
            }
            w.m[(i, j)] = g;
        }
    }
    let mut det = ldl_det(&mut w.m, 0.0).ok_or(Bad::Unevaluable)?;
    // det(M) = det(M_m) s^{2n} det(I/s^2 + K'^T K')
    det = det.times(Scaled::from_ln(mm.logdet + 2.0 * n as f64 * s.ln()));
    Ok(det)
}

fn half_logdets<D: Size>(spd: &[Spd<D>]) -> Vec<f64>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    spd.iter().map(|s| 0.5 * s.logdet).collect()
}

fn bad_error(kind: Bad, op: &Operand, k: usize) -> Error {
    match kind {
        Bad::NonFinite => Error::new(
            ErrorKind::NonFinite,
            op.name,
            "expected finite entries; found NaN or infinity",
        )
        .at(op.unravel(k)),
        Bad::Unevaluable => Error::new(
            ErrorKind::Value,
            op.name,
            "entries too large to evaluate M_m + A diag(I) A^T in double precision",
        )
        .at(op.unravel(k)),
    }
}

struct Prepared<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    mm: Vec<Spd<D>>,
    half_ld_j: Vec<f64>,
    rotor: PositiveVec,
    w: PositiveVec,
}

fn prepare<D: Size>(d: D, args: &CapacityArgs) -> Result<Prepared<D>>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let mm = spd_batch(d, &args.mm)?;
    let jt = spd_batch(d, &args.jtwj)?;
    let rotor = positive_batch(&args.rotor, "rotor inertias")?;
    let w = match &args.w_phi {
        Some(op) => positive_batch(op, "weights")?,
        None => unit_weights(args.n),
    };
    Ok(Prepared {
        mm,
        half_ld_j: half_logdets(&jt),
        rotor,
        w,
    })
}

fn mechanism_shapes<'b>(args: &'b CapacityArgs) -> Vec<(&'static str, &'b [usize])> {
    let empty: &'b [usize] = &[];
    vec![
        (args.mm.name, &args.mm.batch[..]),
        (args.jtwj.name, &args.jtwj.batch[..]),
        (args.rotor.name, &args.rotor.batch[..]),
        (
            args.w_phi.as_ref().map(|w| w.name).unwrap_or("w_phi"),
            args.w_phi.as_ref().map(|w| &w.batch[..]).unwrap_or(empty),
        ),
    ]
}

/// The general evaluation of one broadcast element: any operand layout, every fallback.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn general_value<D: Size>(
    w: &mut Work<D>,
    p: &Prepared<D>,
    c_j: &[Scaled],
    c_w: &[Scaled],
    o: &[usize; crate::broadcast::MAX_OPERANDS],
    a: &[f64],
    log: bool,
) -> std::result::Result<f64, Bad>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let (imm, ij, ir, iw) = (o[0], o[1], o[2], o[3]);
    let r = ratio_one(w, &p.mm[imm], p.rotor.sqrt_item(ir), a)?;
    Ok(if log {
        r.ln() + p.half_ld_j[ij] + 0.5 * p.w.sum_log[iw]
    } else {
        r.times(c_j[ij]).times(c_w[iw]).value()
    })
}

/// The earliest of two (output index, A index, kind) reports.
fn first_of(
    x: Option<(usize, usize, Bad)>,
    y: Option<(usize, usize, Bad)>,
) -> Option<(usize, usize, Bad)> {
    match (x, y) {
        (Some(a), Some(b)) => Some(if a.0 <= b.0 { a } else { b }),
        (a, b) => a.or(b),
    }
}

/// Validated, precomputed operands and the broadcast of their batch shapes.
struct Setup<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    bc: Broadcast,
    p: Prepared<D>,
    c_j: Vec<Scaled>,
    c_w: Vec<Scaled>,
}

fn setup<D: Size>(d: D, args: &CapacityArgs) -> Result<Setup<D>>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let mut shapes = mechanism_shapes(args);
    shapes.push((args.a.name, &args.a.batch[..]));
    let bc = Broadcast::new(&shapes)?;
    let p = prepare(d, args)?;
    let c_j: Vec<Scaled> = p.half_ld_j.iter().map(|&l| half_exp(2.0 * l)).collect();
    let c_w: Vec<Scaled> = p.w.sum_log.iter().map(|&l| half_exp(l)).collect();
    Ok(Setup { bc, p, c_j, c_w })
}

/// Every element through `general_value`, over any broadcast layout.
fn general_loop<D: Size>(d: D, s: &Setup<D>, args: &CapacityArgs, log: bool) -> Result<Vec<f64>>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    // every element is written below (`crate::pool`: a kept buffer, not fresh pages)
    let mut out: Vec<f64> = crate::pool::take_unfilled(s.bc.total);
    let first_bad = out
        .par_chunks_mut(CHUNK)
        .enumerate()
        .map(|(ci, chunk)| {
            let mut w = Work::new(d);
            let start = ci * CHUNK;
            let mut bad: Option<(usize, usize, Bad)> = None;
            s.bc.for_range(start, start + chunk.len(), |i, o| {
                let ia = o[4];
                chunk[i - start] =
                    match general_value(&mut w, &s.p, &s.c_j, &s.c_w, o, args.a.item(ia), log) {
                        Ok(v) => v,
                        Err(kind) => {
                            if bad.is_none() {
                                bad = Some((i, ia, kind));
                            }
                            f64::NAN
                        }
                    };
            });
            bad
        })
        .reduce(|| None, first_of);
    if let Some((_, ia, kind)) = first_bad {
        return Err(bad_error(kind, &args.a, ia));
    }
    Ok(out)
}

fn capacity_impl<D: Size>(d: D, args: &CapacityArgs, log: bool) -> Result<(Vec<usize>, Vec<f64>)>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let s = setup(d, args)?;
    let out = general_loop(d, &s, args, log)?;
    Ok((s.bc.shape, out))
}

/// Fixed n: the specialised loop of `fast` when its conditions hold (one mechanism, hoisted
/// constants in range), otherwise the general loop.
fn capacity_const<const N: usize>(
    args: &CapacityArgs,
    log: bool,
) -> Result<(Vec<usize>, Vec<f64>)> {
    let d = nalgebra::Const::<N>;
    let s = setup(d, args)?;
    let out = match fast::Hoisted::<N>::new(&s, args, log) {
        Some(h) => fast::run(&h, &s, args, log)?,
        None => general_loop(d, &s, args, log)?,
    };
    Ok((s.bc.shape, out))
}

/// Eq. (14): A.C. for every broadcast combination; returns (batch shape, values).
/// With `log`, the natural log of A.C. (-inf for a singular A, whose A.C. is exactly 0).
pub fn acceleration_capacity(args: &CapacityArgs, log: bool) -> Result<(Vec<usize>, Vec<f64>)> {
    match args.n {
        1 => capacity_const::<1>(args, log),
        2 => capacity_const::<2>(args, log),
        3 => capacity_const::<3>(args, log),
        4 => capacity_const::<4>(args, log),
        5 => capacity_const::<5>(args, log),
        6 => capacity_const::<6>(args, log),
        7 => capacity_const::<7>(args, log),
        8 => capacity_const::<8>(args, log),
        n => capacity_impl(nalgebra::Dyn(n), args, log),
    }
}

fn bound_impl<D: Size>(d: D, args: &CapacityArgs, log: bool) -> Result<(Vec<usize>, Vec<f64>)>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let bc = Broadcast::new(&mechanism_shapes(args))?;
    let p = prepare(d, args)?;
    let n = args.n as f64;
    // every element is written below (`crate::pool`: a kept buffer, not fresh pages)
    let mut out: Vec<f64> = crate::pool::take_unfilled(bc.total);
    out.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(ci, chunk)| {
            let start = ci * CHUNK;
            bc.for_range(start, start + chunk.len(), |i, o| {
                let l = -n * std::f64::consts::LN_2 + p.half_ld_j[o[1]]
                    - 0.5 * p.rotor.sum_log[o[2]]
                    + 0.5 * p.w.sum_log[o[3]]
                    - 0.5 * p.mm[o[0]].logdet;
                chunk[i - start] = if log { l } else { l.exp() };
            });
        });
    Ok((bc.shape, out))
}

/// Eq. (42): the largest A.C. any structure matrix can give (`args.a` is ignored).
pub fn capacity_bound(args: &CapacityArgs, log: bool) -> Result<(Vec<usize>, Vec<f64>)> {
    crate::dispatch_n!(args.n, bound_impl, args, log)
}
