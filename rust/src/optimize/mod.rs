//! Optimal gear ratios: maximise A.C. over the free entries of the structure matrix, for batches
//! of (mechanism, pattern) instances. See `objective` for the scaled problem, `single` for one
//! instance, `newton` for the globalised Newton method.

pub mod diagonal;
pub mod matching;
pub mod newton;
pub mod objective;
pub mod output;
pub mod postures;
pub mod single;
pub mod structure;

use nalgebra::{allocator::Allocator, DefaultAllocator};
use rayon::prelude::*;

use crate::broadcast::{Broadcast, Operand, MAX_OPERANDS};
use crate::dispatch::CHUNK;
use crate::error::{Error, ErrorKind, Result};
use crate::linalg::{cholesky_into, spd_inverse_from_chol, Mat, Scaled, Size};
use crate::mechanism::{check_finite, check_positive, earliest, spd_item_nolog};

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

pub use output::OptimizeOutput;
use output::Row;

/// A per-thread cache of one operand item's precomputation, keyed by the item index: recomputed
/// only when the broadcast moves to another item, so one mechanism is prepared once per chunk and
/// a batch of distinct mechanisms costs no intermediate arrays.
pub(crate) struct Slot<T> {
    key: usize,
    err: Option<Error>,
    pub val: T,
}

impl<T> Slot<T> {
    pub fn new(val: T) -> Self {
        Slot {
            key: usize::MAX,
            err: None,
            val,
        }
    }

    #[inline(always)]
    pub fn ensure(
        &mut self,
        key: usize,
        f: impl FnOnce(&mut T) -> Result<()>,
    ) -> std::result::Result<&T, &Error> {
        if self.key != key {
            self.key = key;
            self.err = f(&mut self.val).err();
        }
        match &self.err {
            None => Ok(&self.val),
            Some(e) => Err(e),
        }
    }
}

/// Scaled form of M_m item k, written into `out` (no allocation).
pub(crate) fn scaled_mech_into<D: Size>(
    d: D,
    op: &Operand,
    k: usize,
    out: &mut ScaledMech<D>,
) -> Result<()>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let spd = spd_item_nolog(d, op, k)?;
    let n = spd.m.nrows();
    let mut prod_s = Scaled::ONE;
    for i in 0..n {
        out.s[i] = spd.m[(i, i)].sqrt();
        prod_s.mul(out.s[i]);
    }
    out.prod_s = prod_s;
    for i in 0..n {
        for j in 0..n {
            out.c[(i, j)] = spd.m[(i, j)] / (out.s[i] * out.s[j]);
        }
    }
    let singular = || {
        Error::new(
            ErrorKind::NotPositiveDefinite,
            op.name,
            "expected a symmetric positive-definite matrix; numerically singular",
        )
        .at(op.unravel(k))
    };
    cholesky_into(&out.c, &mut out.lc, 0.0).ok_or_else(singular)?;
    let mut det_c = Scaled::ONE;
    for i in 0..n {
        let l = out.lc[(i, i)];
        det_c.mul(l * l);
    }
    out.det_c = det_c;
    // diag(C^-1), for the diagonal solver's starting point
    spd_inverse_from_chol(&out.lc, &mut out.cinv, &mut out.scratch);
    for i in 0..n {
        out.cinv_diag[i] = out.cinv[(i, i)];
    }
    Ok(())
}

/// sqrt(I_i) into `sqrt`, and sqrt(prod I) as a scaled number.
pub(crate) fn positive_into(
    op: &Operand,
    k: usize,
    what: &str,
    sqrt: &mut [f64],
) -> Result<Scaled> {
    check_positive(op, k, what)?;
    let v = op.item(k);
    let mut p = Scaled::ONE;
    for (s, &x) in sqrt.iter_mut().zip(v) {
        *s = x.sqrt();
        p.mul(*s);
    }
    Ok(p)
}

/// sqrt(det J^T W J) of item k as a scaled number (validated SPD).
pub(crate) fn sqrt_det_spd<D: Size>(d: D, op: &Operand, k: usize) -> Result<Scaled>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let spd = spd_item_nolog(d, op, k)?;
    let mut r = Scaled::ONE;
    for i in 0..spd.l.nrows() {
        r.mul(spd.l[(i, i)]);
    }
    Ok(r)
}

pub(crate) fn pattern_item(op: &Operand, k: usize, n: usize) -> Result<PatternInfo> {
    check_finite(op, k)?;
    structure::analyse(op.name, op.item(k), n).map_err(|e| e.at(op.unravel(k)))
}

/// The status code of how a solve ended (a pruned run never ends a solve).
pub(crate) fn status_of_stop(stop: Stop) -> u8 {
    match stop {
        Stop::Converged => status::OK,
        Stop::MaxIter => status::MAX_ITER,
        Stop::LineSearch => status::STALLED,
        Stop::Infeasible | Stop::Pruned => status::NUMERICAL_FAILURE,
    }
}

pub(crate) fn status_of_error(e: &Error) -> u8 {
    match e.kind {
        ErrorKind::StructurallySingular => status::STRUCTURALLY_SINGULAR,
        _ if e.arg == "pattern" => status::INVALID_PATTERN,
        _ => status::INVALID_MECHANISM,
    }
}

/// Per-thread caches of the mechanism operands.
pub(crate) struct MechCache<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub mm: Slot<ScaledMech<D>>,
    pub j: Slot<Scaled>,
    pub rot: Slot<(Vec<f64>, Scaled)>,
    pub w: Slot<(Vec<f64>, Scaled)>,
}

impl<D: Size> MechCache<D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub fn new(d: D, n: usize) -> Self {
        MechCache {
            mm: Slot::new(ScaledMech::new(d, n)),
            j: Slot::new(Scaled::ONE),
            rot: Slot::new((vec![0.0; n], Scaled::ONE)),
            w: Slot::new((vec![0.0; n], Scaled::ONE)),
        }
    }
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

/// The broadcast of the five operands of an optimization, and each pattern item analysed once (an
/// allocation-heavy step shared by all the instances that use the pattern). In raise mode the first
/// bad pattern is the error.
pub(crate) fn broadcast_with_patterns(
    mm: &Operand,
    jtwj: &Operand,
    rotor: &Operand,
    pattern: &Operand,
    w_phi: Option<&Operand>,
    n: usize,
    raise: bool,
) -> Result<(Broadcast, Vec<Result<PatternInfo>>)> {
    let empty: &[usize] = &[];
    let bc = Broadcast::new(&[
        (mm.name, &mm.batch),
        (jtwj.name, &jtwj.batch),
        (rotor.name, &rotor.batch),
        (pattern.name, &pattern.batch),
        ("w_phi", w_phi.map(|w| &w.batch[..]).unwrap_or(empty)),
    ])?;
    let patterns: Vec<Result<PatternInfo>> = (0..pattern.count())
        .into_par_iter()
        .with_min_len(16)
        .map(|k| pattern_item(pattern, k, n))
        .collect();
    if raise {
        if let Some(Err(e)) = patterns.iter().find(|p| p.is_err()) {
            return Err(e.clone());
        }
    }
    Ok((bc, patterns))
}

fn optimize_impl<D: Size>(d: D, args: &OptimizeArgs, opts: &Options) -> Result<OptimizeOutput>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    opts.validate()?;
    let (bc, patterns) = broadcast_with_patterns(
        &args.mm,
        &args.jtwj,
        &args.rotor,
        &args.pattern,
        args.w_phi.as_ref(),
        args.n,
        opts.raise,
    )?;
    let n = args.n;
    let n2 = n * n;
    let total = bc.total;
    let mut out = OptimizeOutput::new(bc.shape.clone(), n, total);
    let two_n = Scaled::from_f64((n as f64).exp2());
    let group = matching::group_fn(n);
    let first_err = out
        .chunks(CHUNK)
        .into_par_iter()
        .enumerate()
        .map(|(ci, mut cols)| {
            let mut w = SolveWork::new(d, n);
            let mut cache = MechCache::new(d, n);
            let mut first: Option<(usize, Error)> = None;
            let start = ci * CHUNK;
            let mut items: Vec<(usize, [usize; MAX_OPERANDS])> = Vec::with_capacity(cols.len());
            bc.for_range(start, start + cols.len(), |i, o| items.push((i, *o)));
            // instance i (operand items o) into its output slots: from the lane kernel's result
            // when it has one, else by the general path
            let mut emit = |i: usize,
                            o: &[usize; MAX_OPERANDS],
                            fast: Option<&matching::LaneOut>| {
                let k = i - start;
                if let Some(r) = fast.filter(|r| r.ok) {
                    let (a, mr) = cols.matrices(k);
                    a.copy_from_slice(&r.a[..n2]);
                    mr.copy_from_slice(&r.m_r[..n2]);
                    let [ac, log_ac, bound, ratio, grad_norm] = r.scalars;
                    cols.set(
                        k,
                        Row {
                            ac,
                            log_ac,
                            bound,
                            ratio,
                            grad_norm,
                            converged: true,
                            attains_bound: r.attains,
                            unique: true,
                            iterations: r.iterations,
                            status: status::OK,
                        },
                    );
                    return;
                }
                let mech = cache
                    .mm
                    .ensure(o[0], |v| scaled_mech_into(d, &args.mm, o[0], v));
                let sj = cache
                    .j
                    .ensure(o[1], |v| sqrt_det_spd(d, &args.jtwj, o[1]).map(|x| *v = x));
                let rot = cache.rot.ensure(o[2], |v| {
                    positive_into(&args.rotor, o[2], "rotor inertias", &mut v.0).map(|p| v.1 = p)
                });
                let sw = match &args.w_phi {
                    Some(op) => cache
                        .w
                        .ensure(o[4], |v| {
                            positive_into(op, o[4], "weights", &mut v.0).map(|p| v.1 = p)
                        })
                        .map(|v| &v.1),
                    None => Ok(&Scaled::ONE),
                };
                let pat = patterns[o[3]].as_ref();
                let (mech, sj, rot, sw, pat) = match (mech, sj, rot, sw, pat) {
                    (Ok(m), Ok(j), Ok(r), Ok(w), Ok(p)) => (m, *j, r, *w, p),
                    (m, j, r, w, p) => {
                        let e = [m.err(), j.err(), r.err(), w.err(), p.err()]
                            .into_iter()
                            .flatten()
                            .next()
                            .unwrap()
                            .clone();
                        cols.fail(k, status_of_error(&e));
                        // instances are not visited in index order (lane groups): keep the lowest
                        if first.as_ref().is_none_or(|(j, _)| i < *j) {
                            first = Some((i, e));
                        }
                        return;
                    }
                };
                w.mech_key = o[0];
                let solved = single::solve(mech, pat, opts.tol, opts.max_iter, &mut w);
                cols.set_iterations(k, solved.iterations);
                let code = status_of_stop(solved.stop);
                w.yw.y.copy_from(&w.y);
                let ratio_y = objective::ratio_at_y(&mech.c, &mut w.yw);
                let Some(r) = ratio_y.filter(|_| {
                    code != status::NUMERICAL_FAILURE && (code == status::OK || opts.raise)
                }) else {
                    cols.fail(
                        k,
                        if code == status::OK {
                            status::NUMERICAL_FAILURE
                        } else {
                            code
                        },
                    );
                    return;
                };
                let (a, mr) = cols.matrices(k);
                unscale(&w.y, &mech.s, &rot.0, a, mr);
                // ratio = 2^n sqrt(det C) |det Y| / det(C + Y Y^T);  bound = 2^-n sqrt(det J^T W J prod w / (prod I det C)) / prod s
                let ratio = r.times(two_n).times(mech.det_c.sqrt());
                let bound = sj
                    .times(sw)
                    .div(rot.1)
                    .div(mech.det_c.sqrt())
                    .div(mech.prod_s)
                    .div(two_n);
                let ac = ratio.times(bound);
                let rv = ratio.value();
                cols.set(
                    k,
                    Row {
                        ac: ac.value(),
                        log_ac: ac.ln(),
                        bound: bound.value(),
                        ratio: rv,
                        grad_norm: solved.grad_norm,
                        converged: code == status::OK,
                        attains_bound: rv >= 1.0 - ATTAIN_RTOL,
                        unique: solved.unique,
                        iterations: solved.iterations,
                        status: code,
                    },
                );
            };
            // matching instances in groups of LANES through the lane kernel, the rest one by one
            let mut lane_items = Vec::new();
            for &(i, o) in &items {
                match &patterns[o[3]] {
                    Ok(p) if group.is_some() && p.is_matching_only() => lane_items.push((i, o, p)),
                    _ => emit(i, &o, None),
                }
            }
            if let Some(gf) = group {
                let mut insts = Vec::with_capacity(matching::LANES);
                let mut lane_out = vec![matching::LaneOut::default(); matching::LANES];
                for g in lane_items.chunks(matching::LANES) {
                    insts.clear();
                    insts.extend(g.iter().map(|(_, o, p)| matching::Instance {
                        mm: args.mm.item(o[0]),
                        jtwj: args.jtwj.item(o[1]),
                        rotor: args.rotor.item(o[2]),
                        w_phi: args.w_phi.as_ref().map(|op| op.item(o[4])),
                        matching: &p.matching,
                    }));
                    gf(&insts, opts.tol, opts.max_iter, &mut lane_out[..g.len()]);
                    for ((i, o, _), r) in g.iter().zip(&lane_out) {
                        emit(*i, o, Some(r));
                    }
                }
            }
            first
        })
        .reduce(|| None, earliest);
    if opts.raise {
        if let Some((_, e)) = first_err {
            return Err(e);
        }
    }
    Ok(out)
}

/// Optimal structure matrices for every broadcast (mechanism, pattern) combination.
pub fn optimize(args: &OptimizeArgs, opts: &Options) -> Result<OptimizeOutput> {
    crate::dispatch_n!(args.n, optimize_impl, args, opts)
}
