//! Optimal gear ratios: maximise A.C. over the free entries of the structure matrix, for batches
//! of (mechanism, pattern) instances. See `objective` for the scaled problem, `single` for one
//! instance, `newton` for the globalised Newton method.

pub mod band;
mod band_scaling;
pub mod bounded;
mod bounded_step;
mod cycle3;
pub mod diagonal;
pub mod lockstep;
mod lockstep_kernels;
mod lockstep_plan;
mod lockstep_prune;
pub mod matching;
pub mod newton;
pub mod objective;
pub mod output;
pub mod postures;
pub mod single;
pub mod structure;
pub mod yyt;

use nalgebra::{allocator::Allocator, DefaultAllocator};
use rayon::prelude::*;

use crate::broadcast::{Broadcast, Operand, MAX_OPERANDS};
use crate::dispatch::CHUNK;
use crate::error::{Error, ErrorKind, Result};
use crate::linalg::{cholesky_into, Mat, Scaled, Size};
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
    /// The thorough search of general patterns (`SolveWork::thorough`), one instance at a time
    /// on the scalar path: for a designer's few instances, not for sweeps.
    pub thorough: bool,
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
            // + 0.0: no entry of C is -0 (the lockstep kernels skip the structural zeros of Y
            // in their sums, which is exact only then)
            out.c[(i, j)] = spd.m[(i, j)] / (out.s[i] * out.s[j]) + 0.0;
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
    if n == 0 {
        return;
    }
    let a = &mut a[..n * n];
    for j in 0..n {
        // the column's largest |entry| so far and its sign, by rows (whole rows: no index checks)
        let (mut best, mut neg) = (a[j].abs(), a[j] < 0.0);
        for row in a.chunks_exact(n).skip(1) {
            if row[j].abs() > best {
                (best, neg) = (row[j].abs(), row[j] < 0.0);
            }
        }
        if neg {
            for row in a.chunks_exact_mut(n) {
                row[j] = -row[j];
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

/// Fewest instances of one pattern in a chunk for which the lockstep solver is used (below,
/// one by one: the results are the same either way).
const LOCKSTEP_MIN: usize = 4;

/// One chunk's context: operands, per-thread caches and work space, and its output columns.
struct Chunk<'a, 'b, D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    d: D,
    args: &'a OptimizeArgs<'b>,
    opts: &'a Options,
    patterns: &'a [Result<PatternInfo>],
    two_n: Scaled,
    start: usize,
    cols: output::Cols<'a>,
    cache: MechCache<D>,
    w: SolveWork<D>,
    /// the lowest-index error of the chunk (instances are not visited in index order)
    first: Option<(usize, Error)>,
}

impl<D: Size> Chunk<'_, '_, D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    /// Validates instance i's operand items o through the caches (each item prepared once while
    /// it repeats); on error, its output slot gets the status and the error is kept.
    fn prepare(&mut self, i: usize, o: &[usize; MAX_OPERANDS]) -> bool {
        let (d, args, c) = (self.d, self.args, &mut self.cache);
        let mech =
            c.mm.ensure(o[0], |v| scaled_mech_into(d, &args.mm, o[0], v))
                .err();
        let sj =
            c.j.ensure(o[1], |v| sqrt_det_spd(d, &args.jtwj, o[1]).map(|x| *v = x))
                .err();
        let rot = c
            .rot
            .ensure(o[2], |v| {
                positive_into(&args.rotor, o[2], "rotor inertias", &mut v.0).map(|p| v.1 = p)
            })
            .err();
        let sw = match &args.w_phi {
            Some(op) => {
                c.w.ensure(o[4], |v| {
                    positive_into(op, o[4], "weights", &mut v.0).map(|p| v.1 = p)
                })
                .err()
            }
            None => None,
        };
        let pat = self.patterns[o[3]].as_ref().err();
        let Some(e) = [mech, sj, rot, sw, pat].into_iter().flatten().next() else {
            return true;
        };
        let e = e.clone();
        self.cols.fail(i - self.start, status_of_error(&e));
        if self.first.as_ref().is_none_or(|(j, _)| i < *j) {
            self.first = Some((i, e));
        }
        false
    }

    /// sqrt(prod w) of the instance last prepared.
    fn sw(&self) -> Scaled {
        if self.args.w_phi.is_none() {
            Scaled::ONE
        } else {
            self.cache.w.val.1
        }
    }

    /// The chunk's instances (up to `end`), all of one matching, a `matching::Run` of LANES at a
    /// time through the run kernel `rf`; a group is stored whole when all its lanes settled.
    fn matching_runs(
        &mut self,
        rf: matching::RunFn,
        bc: &Broadcast,
        follows: [bool; MAX_OPERANDS],
        matching: &[usize],
        end: usize,
    ) {
        if self.start >= end {
            return;
        }
        let mut block = matching::Block::EMPTY;
        let a = self.args;
        let ops = [&a.mm, &a.jtwj, &a.rotor];
        // the operands' checks once per chunk; a group's run is then one comparison
        let from = matching::Run::new(ops, a.w_phi.as_ref(), follows, self.start, matching)
            .expect("the broadcast's operands hold every instance of the batch");
        for first in (self.start..end).step_by(matching::LANES) {
            let cnt = (end - first).min(matching::LANES);
            let run = from
                .at(first)
                .expect("the broadcast's operands hold every instance of the batch");
            rf(&run, cnt, self.opts.tol, self.opts.max_iter, &mut block);
            if cnt == matching::LANES && block.ok.iter().all(|&o| o) {
                self.cols.store_block(first - self.start, &block, matching);
            } else {
                self.emit_lanes(bc, &block, first..first + cnt);
            }
        }
    }

    /// Lane q of `block` as instance `who[q]`, one by one (a group that is not stored whole;
    /// the lanes that did not settle go to the general path).
    fn emit_lanes(
        &mut self,
        bc: &Broadcast,
        block: &matching::Block,
        who: impl IntoIterator<Item = usize>,
    ) {
        for (q, i) in who.into_iter().enumerate() {
            self.emit(i, &bc.offsets(i), Some(&block.lane(q)));
        }
    }

    /// Instance i (operand items o) into its output slot: from the matching kernel's result when
    /// it has one, else by the scalar general path.
    fn emit(&mut self, i: usize, o: &[usize; MAX_OPERANDS], fast: Option<&matching::LaneOut>) {
        let k = i - self.start;
        if let Some(r) = fast.filter(|r| r.ok) {
            let matching = &self.patterns[o[3]]
                .as_ref()
                .expect("lane instances have valid patterns")
                .matching;
            let (a, mr) = self.cols.matrices(k);
            r.write_matrices(matching, a, mr);
            let [ac, log_ac, bound, ratio, grad_norm] = r.scalars;
            self.cols.set(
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
        if !self.prepare(i, o) {
            return;
        }
        let sw = self.sw();
        let c = &self.cache;
        let pat = self.patterns[o[3]].as_ref().expect("checked by prepare");
        self.w.mech_key = o[0];
        let solved = single::solve(
            &c.mm.val,
            pat,
            self.opts.tol,
            self.opts.max_iter,
            &mut self.w,
        );
        let fin = Finish {
            opts: self.opts,
            two_n: self.two_n,
            mech: &c.mm.val,
            sj: c.j.val,
            rot: &c.rot.val.0,
            rot_prod: c.rot.val.1,
            sw,
        };
        fin.row(&mut self.cols, k, &solved, &mut self.w);
    }
}

/// What an instance's output row is computed from besides its solve.
struct Finish<'a, D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    opts: &'a Options,
    two_n: Scaled,
    mech: &'a ScaledMech<D>,
    sj: Scaled,
    rot: &'a [f64],
    rot_prod: Scaled,
    sw: Scaled,
}

impl<D: Size> Finish<'_, D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    /// Output slot k from the solve (optimal Y in `w.y`).
    fn row(
        &self,
        cols: &mut output::Cols,
        k: usize,
        solved: &single::Solved,
        w: &mut SolveWork<D>,
    ) {
        let (opts, mech) = (self.opts, self.mech);
        let code = status_of_stop(solved.stop);
        w.yw.y.copy_from(&w.y);
        let ratio_y = objective::ratio_at_y(&mech.c, &mut w.yw);
        let Some(r) = ratio_y
            .filter(|_| code != status::NUMERICAL_FAILURE && (code == status::OK || opts.raise))
        else {
            cols.fail(
                k,
                if code == status::OK {
                    status::NUMERICAL_FAILURE
                } else {
                    code
                },
            );
            cols.set_iterations(k, solved.iterations);
            return;
        };
        let (a, mr) = cols.matrices(k);
        unscale(&w.y, &mech.s, self.rot, a, mr);
        // ratio = 2^n sqrt(det C) |det Y| / det(C + Y Y^T);  bound = 2^-n sqrt(det J^T W J prod w / (prod I det C)) / prod s
        let two_n = self.two_n;
        let ratio = r.times(two_n).times(mech.det_c.sqrt());
        let bound = self
            .sj
            .times(self.sw)
            .div(self.rot_prod)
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
    }
}

/// The lockstep solver's view of one run of same-pattern instances of a chunk.
struct LaneHost<'c, 'a, 'b, D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    cx: &'c mut Chunk<'a, 'b, D>,
    items: &'c [(usize, [usize; MAX_OPERANDS])],
    fallbacks: &'c mut Vec<usize>,
}

impl<D: Size> lockstep::Host<D> for LaneHost<'_, '_, '_, D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    fn load(&mut self, idx: usize, into: &mut lockstep::Loaded<D>) -> Option<usize> {
        let (i, o) = self.items[idx];
        if !self.cx.prepare(i, &o) {
            return None;
        }
        let c = &self.cx.cache;
        into.mech.copy_from(&c.mm.val);
        into.sj = c.j.val;
        into.rot.copy_from_slice(&c.rot.val.0);
        into.rot_prod = c.rot.val.1;
        into.sw = self.cx.sw();
        Some(o[0])
    }

    fn done(
        &mut self,
        idx: usize,
        data: &lockstep::Loaded<D>,
        solved: &single::Solved,
        w: &mut SolveWork<D>,
    ) {
        let fin = Finish {
            opts: self.cx.opts,
            two_n: self.cx.two_n,
            mech: &data.mech,
            sj: data.sj,
            rot: &data.rot,
            rot_prod: data.rot_prod,
            sw: data.sw,
        };
        let k = self.items[idx].0 - self.cx.start;
        fin.row(&mut self.cx.cols, k, solved, w);
    }

    fn fallback(&mut self, idx: usize) {
        self.fallbacks.push(idx);
    }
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
    let total = bc.total;
    let mut out = OptimizeOutput::new(bc.shape.clone(), n, total);
    let two_n = Scaled::from_f64((n as f64).exp2());
    let group = matching::group_fn(n);
    // the common batch: one matching pattern for all, every other operand following the batch or
    // one item; its groups are runs of consecutive instances, read by the run kernel without the
    // per-instance dispatch of `for_range` and without building `Instance`s (together a third of
    // an n = 2 diagonal batch)
    let run_kernel = matching::run_fn(n);
    let one_matching = match (bc.direct_kinds(), &patterns[..]) {
        (Some(follows), [Ok(p)]) if !follows[3] && p.is_matching_only() => {
            Some((follows, &p.matching[..]))
        }
        _ => None,
    };
    let first_err = out
        .chunks(CHUNK)
        .into_par_iter()
        .enumerate()
        .map(|(ci, cols)| {
            let start = ci * CHUNK;
            let end = start + cols.len();
            let mut cx = Chunk {
                d,
                args,
                opts,
                patterns: &patterns,
                two_n,
                start,
                cols,
                cache: MechCache::new(d, n),
                w: {
                    let mut w = SolveWork::new(d, n);
                    w.thorough = opts.thorough;
                    w
                },
                first: None,
            };
            if let (Some(rf), Some((follows, matching))) = (run_kernel, one_matching) {
                cx.matching_runs(rf, &bc, follows, matching, end);
                return cx.first;
            }
            // matching instances in groups of LANES through the matching kernel (each group as soon
            // as it is full); general ones that share a pattern through the lockstep solver; the
            // rest one by one
            let mut general: Vec<(usize, [usize; MAX_OPERANDS])> = Vec::new();
            // the matching kernel's group being filled: its instances and their batch indices
            // (only the indices: copying the offsets `for_range` has just written stalled the
            // loop, about a sixth of an n = 2 diagonal batch; the rare instance stored on its own
            // gets them back from `bc.offsets`)
            let mut insts = Vec::with_capacity(matching::LANES);
            let mut who = [0usize; matching::LANES];
            let mut block = matching::Block::EMPTY;
            let mut flush =
                |insts: &mut Vec<matching::Instance>, who: &[usize], cx: &mut Chunk<D>| {
                    if let (Some(gf), false) = (group, insts.is_empty()) {
                        let cnt = insts.len();
                        gf(insts, opts.tol, opts.max_iter, &mut block);
                        // the common case, a full group of consecutive instances of one matching that
                        // all settled, is stored lane-wise; anything else instance by instance
                        let first = who[0];
                        let whole = cnt == matching::LANES
                            && block.ok.iter().all(|&o| o)
                            && who.iter().enumerate().all(|(q, &i)| i == first + q)
                            && insts.iter().all(|t| {
                                // one pattern item: the same slice (no comparison of contents)
                                std::ptr::eq(t.matching, insts[0].matching)
                                    || t.matching == insts[0].matching
                            });
                        if whole {
                            cx.cols
                                .store_block(first - cx.start, &block, insts[0].matching);
                        } else {
                            cx.emit_lanes(&bc, &block, who[..cnt].iter().copied());
                        }
                        insts.clear();
                    }
                };
            bc.for_range(start, end, |i, o| match &patterns[o[3]] {
                Ok(p) if group.is_some() && p.is_matching_only() => {
                    who[insts.len()] = i;
                    insts.push(matching::Instance {
                        mm: args.mm.item(o[0]),
                        jtwj: args.jtwj.item(o[1]),
                        rotor: args.rotor.item(o[2]),
                        w_phi: args.w_phi.as_ref().map(|op| op.item(o[4])),
                        matching: &p.matching,
                    });
                    if insts.len() == matching::LANES {
                        flush(&mut insts, &who, &mut cx);
                    }
                }
                Ok(p) if !opts.thorough && lockstep::serves(p) => general.push((i, *o)),
                _ => cx.emit(i, o, None),
            });
            flush(&mut insts, &who, &mut cx);
            if !general.is_empty() {
                // runs of one pattern item (stable: the order within a run is the batch order)
                general.sort_by_key(|&(i, o)| (o[3], i));
                let mut gw = None;
                let mut fallbacks = Vec::new();
                for run in general.chunk_by(|a, b| a.1[3] == b.1[3]) {
                    if run.len() < LOCKSTEP_MIN {
                        for (i, o) in run {
                            cx.emit(*i, o, None);
                        }
                        continue;
                    }
                    let info = patterns[run[0].1[3]]
                        .as_ref()
                        .expect("served patterns are valid");
                    let gw = gw.get_or_insert_with(|| lockstep::GroupWork::new(d, n));
                    let mut host = LaneHost {
                        cx: &mut cx,
                        items: run,
                        fallbacks: &mut fallbacks,
                    };
                    lockstep::solve_group(info, run.len(), opts.tol, opts.max_iter, gw, &mut host);
                    for &q in &fallbacks {
                        let (i, o) = run[q];
                        cx.emit(i, &o, None);
                    }
                    fallbacks.clear();
                }
            }
            cx.first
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

#[cfg(test)]
mod tests {
    use super::canonical_signs;
    use crate::test_rng::Lcg;

    /// The convention written out index by index: the first row of the largest |entry| of each
    /// column, which must not be negative.
    fn by_definition(a: &[f64], n: usize) -> Vec<f64> {
        let mut out = a.to_vec();
        for j in 0..n {
            let col: Vec<f64> = (0..n).map(|i| a[i * n + j]).collect();
            let top = col.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let first = col.iter().position(|v| v.abs() == top).unwrap_or(0);
            if col[first] < 0.0 {
                for i in 0..n {
                    out[i * n + j] = -a[i * n + j];
                }
            }
        }
        out
    }

    #[test]
    fn canonical_signs_follow_the_convention_with_ties_and_zeros() {
        let mut rng = Lcg(7);
        for n in 1..=8 {
            for _ in 0..300 {
                // few distinct magnitudes, so that ties and zero columns are common
                let a: Vec<f64> = (0..n * n)
                    .map(|_| {
                        let m = (rng.unit() * 3.0).floor();
                        if rng.unit() < 0.5 {
                            -m
                        } else {
                            m
                        }
                    })
                    .collect();
                let mut got = a.clone();
                canonical_signs(&mut got, n);
                let want = by_definition(&a, n);
                assert_eq!(
                    got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    "n = {n}, a = {a:?}"
                );
            }
        }
        canonical_signs(&mut [], 0);
    }
}
