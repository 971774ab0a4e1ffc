//! General patterns (not one entry per row and column), `LANES` (16) instances of one pattern at a
//! time, or `NARROW` (8) in a group of fewer than `WIDE_MIN`: the solver's Newton runs in lockstep,
//! one instance per SIMD lane.
//!
//! Why: the general solve is a chain of small dependent factorisations (n x n for the objective,
//! nv x nv for the Newton step), latency-bound in scalar code. Instances that share a pattern
//! (a batch against one gearing arrangement, a posture sweep) share the shapes of all of them, so
//! their arithmetic runs side by side in vector registers (`lockstep_kernels`).
//!
//! What stays scalar, per lane: the starts of each instance (`single::plan`, the same code as the
//! scalar path), and the control of `newton::maximize`, replayed here as a state machine: each lane
//! asks for derivatives, a factorisation or a line-search value, and the kernels serve all lanes
//! asking for the same thing at once (after a factorisation, the pruning test too:
//! `lockstep_prune`). Lanes are persistent: a lane that finishes an instance takes
//! the next one of the group. Each lane computes bit for bit what the scalar path computes for
//! its instance (the kernels mirror the scalar operation order, no FMA; the state machine mirrors
//! `maximize` and `single::solve` decision by decision; tests compare the two bitwise), so
//! grouping, lane position and thread count cannot change a result, and an instance can go to the
//! scalar path at any time: that is what happens when a `Scaled` product would have had to be
//! renormalised (extreme scales), which the plain-f64 kernels do not reproduce.

use nalgebra::{allocator::Allocator, DefaultAllocator};

use crate::linalg::{Scaled, Size};

use super::lockstep_kernels::{self as kern, Bufs, FALLBACK, LANES, NARROW, NONE, OK, WIDE_MIN};
use super::newton::{self, Outcome, Stop};
use super::single::{self, Plan, ScaledMech, SolveWork, Solved};
use super::structure::PatternInfo;

pub use kern::MAX_N;

/// An instance's data kept by its lane from loading to the end of its solve.
pub struct Loaded<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub mech: ScaledMech<D>,
    /// sqrt(det J^T W J), sqrt(I_i), sqrt(prod I), sqrt(prod w)
    pub sj: Scaled,
    pub rot: Vec<f64>,
    pub rot_prod: Scaled,
    pub sw: Scaled,
}

impl<D: Size> Loaded<D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    fn new(d: D, n: usize) -> Self {
        Loaded {
            mech: ScaledMech::new(d, n),
            sj: Scaled::ONE,
            rot: vec![0.0; n],
            rot_prod: Scaled::ONE,
            sw: Scaled::ONE,
        }
    }
}

/// What the caller provides: instances by index within the group, and what to do with them.
pub trait Host<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    /// Validates instance `idx` and prepares it into `into`; `Some(mechanism key)` (see
    /// `SolveWork::mech_key`), or `None` when it is invalid (the error already recorded).
    fn load(&mut self, idx: usize, into: &mut Loaded<D>) -> Option<usize>;
    /// Instance `idx` is solved: optimal Y in `w.y`.
    fn done(&mut self, idx: usize, data: &Loaded<D>, solved: &Solved, w: &mut SolveWork<D>);
    /// Instance `idx` must be solved by the scalar path.
    fn fallback(&mut self, idx: usize);
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Need {
    Nothing,
    Derivs,
    Factor,
    Value,
    /// The uniqueness test of the run that just ended (`pending`), riding on a factorisation call.
    Unique,
}

/// A lane's position in `single::solve` and `newton::maximize` (scalars only; vectors live in
/// the kernels' lane-major buffers).
#[derive(Clone, Copy, Debug)]
struct State {
    need: Need,
    idx: usize,
    // the instance
    runs: usize,
    next_run: usize,
    fmax: f64,
    best: Option<Outcome>,
    unique: bool,
    /// the outcome of the run whose uniqueness test is due (`Need::Unique`)
    pending: Option<Outcome>,
    /// whether `Bufs::beats` holds this lane's current best to prune against (`prune_checks`)
    beat_loaded: bool,
    // the run
    first: bool,
    f: f64,
    scale: f64,
    gn: f64,
    hmax: f64,
    it: u32,
    tiny: u32,
    mu: f64,
    /// the damping scale (`newton::adapt_damping`)
    lam: f64,
    failures: u32,
    dd: f64,
    noise: f64,
    t: f64,
    tries: u32,
}

impl State {
    const IDLE: State = State {
        need: Need::Nothing,
        idx: 0,
        runs: 0,
        next_run: 0,
        fmax: 0.0,
        best: None,
        unique: false,
        pending: None,
        beat_loaded: false,
        first: true,
        f: 0.0,
        scale: 0.0,
        gn: 0.0,
        hmax: 0.0,
        it: 0,
        tiny: 0,
        mu: 0.0,
        lam: newton::DAMP_START,
        failures: 0,
        dd: 0.0,
        noise: 0.0,
        t: 1.0,
        tries: 0,
    };
}

struct Lane<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    w: SolveWork<D>,
    data: Loaded<D>,
    st: State,
}

/// Per-thread state of the lockstep solver, reused across groups.
pub struct GroupWork<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    /// scratch for groups of fewer than `WIDE_MIN` instances, and for larger ones
    narrow: Bufs<NARROW>,
    wide: Bufs<LANES>,
    lanes: Vec<Lane<D>>,
    stage: Stage<D>,
}

/// Instances loaded ahead of the lanes that take them, so that their aligned starts are computed
/// for all lanes at once (`lockstep_plan`, on a cyclic band: `single::plan_is_band_aligned`).
struct Stage<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    /// whether this group's pattern is planned here
    active: bool,
    /// (index, mechanism key, data) of each loaded instance; `slots[next..len]` wait for a lane
    slots: Vec<(usize, usize, Loaded<D>)>,
    next: usize,
    len: usize,
}

impl<D: Size> GroupWork<D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    /// Tests: a narrow plain range, so that lanes fall back to the scalar path.
    #[cfg(test)]
    fn narrow_plain_range(&mut self, lo: f64, hi: f64) {
        (self.narrow.lo, self.narrow.hi) = (lo, hi);
        (self.wide.lo, self.wide.hi) = (lo, hi);
    }

    pub fn new(d: D, n: usize) -> Self {
        GroupWork {
            narrow: Bufs::new(),
            wide: Bufs::new(),
            lanes: (0..LANES)
                .map(|_| Lane {
                    w: SolveWork::new(d, n),
                    data: Loaded::new(d, n),
                    st: State::IDLE,
                })
                .collect(),
            stage: Stage {
                active: false,
                slots: (0..LANES).map(|_| (0, 0, Loaded::new(d, n))).collect(),
                next: 0,
                len: 0,
            },
        }
    }
}

/// Whether the lockstep path serves this pattern (the caller's choice; results are the same).
pub fn serves(info: &PatternInfo) -> bool {
    info.n <= MAX_N && !info.is_matching_only()
}

/// The solver for this CPU: AVX-512 or AVX2 code where available, same results (no FMA).
pub fn solve_group<D: Size, H: Host<D>>(
    info: &PatternInfo,
    count: usize,
    tol: f64,
    max_iter: u32,
    gw: &mut GroupWork<D>,
    host: &mut H,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    #[cfg(target_arch = "x86_64")]
    {
        // the same generic body compiled for an instruction set (no FMA: same results as `run`)
        macro_rules! with_feature {
            ($feature:literal, $($arg:expr),*) => {{
                #[target_feature(enable = $feature)]
                unsafe fn inner<D: Size, H: Host<D>>(
                    i: &PatternInfo,
                    c: usize,
                    t: f64,
                    m: u32,
                    g: &mut GroupWork<D>,
                    h: &mut H,
                ) where
                    DefaultAllocator: Allocator<D, D>,
                    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
                {
                    run(i, c, t, m, g, h)
                }
                // SAFETY: called only after the CPU check for this feature
                unsafe { inner($($arg),*) }
            }};
        }
        if std::is_x86_feature_detected!("avx512f") {
            return with_feature!("avx512f", info, count, tol, max_iter, gw, host);
        }
        if std::is_x86_feature_detected!("avx2") {
            return with_feature!("avx2", info, count, tol, max_iter, gw, host);
        }
    }
    run(info, count, tol, max_iter, gw, host)
}

/// The plain build of the solver (also what tests compare the vector builds against).
pub fn solve_group_plain<D: Size, H: Host<D>>(
    info: &PatternInfo,
    count: usize,
    tol: f64,
    max_iter: u32,
    gw: &mut GroupWork<D>,
    host: &mut H,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    run(info, count, tol, max_iter, gw, host)
}

struct Ctx<'a, D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    info: &'a PatternInfo,
    /// instances loaded and planned ahead (`next_instance`)
    stage: &'a mut Stage<D>,
    count: usize,
    next: usize,
    tol: f64,
    max_iter: u32,
}

/// Loads the group's next valid instance (from position `next` of `count`) into `into`: (index,
/// mechanism key), or `None` at the end.
fn load_next<D: Size, H: Host<D>>(
    next: &mut usize,
    count: usize,
    host: &mut H,
    into: &mut Loaded<D>,
) -> Option<(usize, usize)>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    while *next < count {
        let idx = *next;
        *next += 1;
        if let Some(key) = host.load(idx, into) {
            return Some((idx, key));
        }
    }
    None
}

#[inline(always)]
fn run<D: Size, H: Host<D>>(
    info: &PatternInfo,
    count: usize,
    tol: f64,
    max_iter: u32,
    gw: &mut GroupWork<D>,
    host: &mut H,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    assert!(serves(info), "lockstep: pattern not served");
    // n as a compile-time constant for `Const<N>` (the kernels' loops unroll)
    assert_eq!(if D::FIXED > 0 { D::FIXED } else { info.n }, info.n);
    // the lane count as a constant: every kernel loop over lanes unrolls
    if count >= WIDE_MIN {
        run_lanes(
            info,
            count,
            tol,
            max_iter,
            &mut gw.wide,
            &mut gw.lanes[..LANES],
            &mut gw.stage,
            host,
        )
    } else {
        run_lanes(
            info,
            count,
            tol,
            max_iter,
            &mut gw.narrow,
            &mut gw.lanes[..NARROW],
            &mut gw.stage,
            host,
        )
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn run_lanes<D: Size, H: Host<D>, const L: usize>(
    info: &PatternInfo,
    count: usize,
    tol: f64,
    max_iter: u32,
    b: &mut Bufs<L>,
    lanes: &mut [Lane<D>],
    stage: &mut Stage<D>,
    host: &mut H,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let free = &info.free[..];
    let n = if D::FIXED > 0 { D::FIXED } else { info.n };
    b.resize(n, free, info.band.as_ref(), info.yyt());
    (stage.active, stage.next, stage.len) = (single::plan_is_band_aligned(info), 0, 0);
    let mut cx = Ctx {
        info,
        stage,
        count,
        next: 0,
        tol,
        max_iter,
    };
    for (q, lane) in lanes.iter_mut().enumerate() {
        lane.st = State::IDLE;
        assign(q, lane, b, &mut cx, host);
    }
    loop {
        let mut any = [false; 3];
        for lane in lanes.iter() {
            match lane.st.need {
                Need::Derivs => any[0] = true,
                Need::Factor => any[1] = true,
                Need::Value => any[2] = true,
                Need::Unique => any[1] = true,
                Need::Nothing => {}
            }
        }
        if any == [false; 3] {
            break;
        }
        // every lane is evaluated; lanes that did not ask recompute what they already hold (their
        // point is unchanged since they last asked), so no buffer a lane relies on changes
        if any[0] {
            kern::derivs(b, n, free);
            for (q, lane) in lanes.iter_mut().enumerate() {
                if lane.st.need == Need::Derivs {
                    on_derivs(q, lane, b, &mut cx, host);
                }
            }
        }
        // A lane whose factorisation failed (damping) or whose trial point failed Armijo's test
        // asks again. Left to the next round, it would sit out that round's derivative call (its
        // most expensive kernel) and factorisation; so the kernel runs again at once while at
        // least `REFACTOR_MIN` / `REVALUE_MIN` lanes ask. Only the schedule changes: a lane that
        // did not ask recomputes what it already holds, so every lane's bits are the same.
        let waiting =
            |lanes: &[Lane<D>], need: Need| lanes.iter().filter(|l| l.st.need == need).count();
        let mut calls = 0;
        loop {
            let unique = waiting(lanes, Need::Unique);
            let k = waiting(lanes, Need::Factor) + unique;
            if k == 0 || (calls > 0 && k < REFACTOR_MIN) {
                break;
            }
            calls += 1;
            for (q, lane) in lanes.iter().enumerate() {
                if lane.st.need == Need::Unique {
                    // `newton::neg_definite`: -H itself, its floor, and the inverse iteration's
                    // start in place of the gradient (the run has ended: its gradient is spent)
                    (b.mu[q], b.rel[q]) = (0.0, UNIQUE_REL);
                    for k in 0..b.nv {
                        b.g[k][q] = newton::inverse_iteration_start(k);
                    }
                } else {
                    (b.mu[q], b.rel[q]) = (lane.st.mu, newton::FACTOR_REL);
                }
            }
            kern::factor(b, unique > 0);
            let near = prune_checks(n, lanes, b, info);
            for (q, lane) in lanes.iter_mut().enumerate() {
                match lane.st.need {
                    Need::Factor => on_factor(q, lane, b, &mut cx, host, near[q]),
                    Need::Unique => on_unique(q, lane, b, &mut cx, host),
                    _ => {}
                }
            }
        }
        let mut calls = 0;
        loop {
            let k = waiting(lanes, Need::Value);
            if k == 0 || (calls > 0 && k < REVALUE_MIN) {
                break;
            }
            calls += 1;
            for (q, lane) in lanes.iter().enumerate() {
                b.step[q] = lane.st.t;
            }
            kern::value(b, n, free);
            for (q, lane) in lanes.iter_mut().enumerate() {
                if lane.st.need == Need::Value {
                    on_value(q, lane, b, &mut cx, host);
                }
            }
        }
    }
}

/// After a factorisation call: for each lane that `on_factor` will ask whether its Newton step
/// lands near its best optimum (an undamped step, a converged best to prune against), the answer
/// of `newton::near_best`, computed for all of them at once (`lockstep_prune`); false elsewhere.
#[inline(always)]
fn prune_checks<D: Size, const L: usize>(
    n: usize,
    lanes: &mut [Lane<D>],
    b: &mut Bufs<L>,
    info: &PatternInfo,
) -> [bool; L]
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let mut want = [false; L];
    for (q, lane) in lanes.iter_mut().enumerate() {
        let st = &mut lane.st;
        // `on_factor`'s condition (`single::run_from_candidate`: only a converged best prunes)
        want[q] = st.need == Need::Factor
            && b.res[q] == OK
            && st.mu == 0.0
            && lane.w.prunes(&st.best, &info.free, info.band.as_ref());
        if want[q] && !st.beat_loaded {
            b.beats.load(q, lane.w.beat(&info.free));
            st.beat_loaded = true;
        }
    }
    if !want.contains(&true) {
        return want;
    }
    b.beats.near(n, &info.free, &b.x, &b.dir, want)
}

/// Lanes that must ask again for a factorisation / a line-search value before the kernel runs
/// again within the round (see `run_lanes`). Counted on the benchmark's cyclic band at n = 6 (10^5
/// instances, 16 lanes), kernel calls per instance: derivatives 0.876 -> 0.773, factorisations
/// 0.877 -> 0.776, values 0.876 -> 1.401; one core, best of 8 alternating runs, 8 792 -> 8 623 ns
/// per instance. Serving every lane at once (both 1) made more calls in all than it saved.
const REFACTOR_MIN: usize = 4;
const REVALUE_MIN: usize = 2;

/// The relative eigenvalue floor of the uniqueness test (`single::conclude`).
const UNIQUE_REL: f64 = 1e-10;

/// Gives the lane the next instance of the group (or leaves it idle).
fn assign<D: Size, H: Host<D>, const L: usize>(
    q: usize,
    lane: &mut Lane<D>,
    b: &mut Bufs<L>,
    cx: &mut Ctx<'_, D>,
    host: &mut H,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    lane.st.need = Need::Nothing;
    while let Some((idx, key, planned)) = next_instance(cx, host, b, &mut lane.data) {
        lane.w.mech_key = key;
        let runs = if let Some(k) = planned {
            lane.w
                .set_band_plan(&b.planner.starts[k], &b.planner.start_f[k])
        } else {
            match single::plan(&lane.data.mech, cx.info, cx.tol, cx.max_iter, &mut lane.w) {
                Plan::Solved(s) => {
                    host.done(idx, &lane.data, &s, &mut lane.w);
                    continue;
                }
                Plan::Runs(r) => r,
            }
        };
        let n = cx.info.n;
        for i in 0..n {
            for j in 0..n {
                b.c[i * n + j][q] = lane.data.mech.c[(i, j)];
            }
        }
        lane.st = State {
            idx,
            runs,
            fmax: single::f_max(&lane.data.mech),
            ..State::IDLE
        };
        if next_run(q, lane, b, cx.info) {
            return;
        }
        finish_instance(lane, cx, host);
    }
}

/// The group's next valid instance, swapped into `into`: (index, mechanism key, and its lane in
/// `b.planner` where its starts were computed there), or `None` at the end. With the stage
/// active, instances are loaded L at a time and planned together (`lockstep_plan`); loading
/// ahead changes only when `Host::load` is called, not what it does.
fn next_instance<D: Size, H: Host<D>, const L: usize>(
    cx: &mut Ctx<'_, D>,
    host: &mut H,
    b: &mut Bufs<L>,
    into: &mut Loaded<D>,
) -> Option<(usize, usize, Option<usize>)>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    if !cx.stage.active {
        return load_next(&mut cx.next, cx.count, host, into).map(|(idx, key)| (idx, key, None));
    }
    if cx.stage.next == cx.stage.len {
        let (slots, mut len) = (&mut cx.stage.slots, 0);
        while len < L {
            let slot = &mut slots[len];
            let Some((idx, key)) = load_next(&mut cx.next, cx.count, host, &mut slot.2) else {
                break;
            };
            (slot.0, slot.1) = (idx, key);
            len += 1;
        }
        (cx.stage.next, cx.stage.len) = (0, len);
        if len == 0 {
            return None;
        }
        let slots = &cx.stage.slots;
        b.planner
            .plan(cx.info, len, |k| &slots[k].2.mech, (b.lo, b.hi));
    }
    let k = cx.stage.next;
    cx.stage.next += 1;
    let (idx, key, data) = &mut cx.stage.slots[k];
    std::mem::swap(into, data);
    Some((*idx, *key, b.planner.planned[k].then_some(k)))
}

/// Starts the lane's next run, unless none is left or the best run reached the bound.
fn next_run<D: Size, const L: usize>(
    q: usize,
    lane: &mut Lane<D>,
    b: &mut Bufs<L>,
    info: &PatternInfo,
) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let st = &mut lane.st;
    if !single::run_due(
        st.next_run,
        &mut st.runs,
        &st.best,
        st.fmax,
        &lane.data.mech,
        info,
        &mut lane.w,
    ) {
        return false;
    }
    let nv = b.nv;
    let x0 = lane.w.run_start(st.next_run, nv);
    for k in 0..nv {
        b.x[k][q] = x0[k];
    }
    st.next_run += 1;
    st.first = true;
    st.it = 0;
    st.tiny = 0;
    st.lam = newton::DAMP_START;
    st.need = Need::Derivs;
    true
}

fn finish_instance<D: Size, H: Host<D>>(lane: &mut Lane<D>, cx: &Ctx<'_, D>, host: &mut H)
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    // the uniqueness test was taken at the end of the best run (`on_unique`)
    let solved = single::conclude_tested(lane.st.best, lane.st.unique, &cx.info.free, &mut lane.w);
    host.done(lane.st.idx, &lane.data, &solved, &mut lane.w);
}

/// A run ended (`single::run_from_candidate` after `maximize`): keep it if better, go on. A run
/// that improves on the best takes the uniqueness test first (`Need::Unique`), on the Hessian at
/// its point, which the lane still holds: `single::conclude` takes it on that same Hessian of the
/// best run, and a test per improving run costs a lane of one factorisation call, not the scalar
/// factorisation and two solves (5 % of a cyclic band solve at n = 6).
fn end_run<D: Size, H: Host<D>, const L: usize>(
    q: usize,
    lane: &mut Lane<D>,
    b: &mut Bufs<L>,
    cx: &mut Ctx<'_, D>,
    host: &mut H,
    out: Outcome,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let nv = b.nv;
    for k in 0..nv {
        lane.w.cand[k] = b.x[k][q];
    }
    if single::improves(&out, &lane.st.best) && out.stop != Stop::Infeasible {
        lane.st.pending = Some(out);
        lane.st.need = Need::Unique;
        return;
    }
    go_on(q, lane, b, cx, host, out, None);
}

/// After the uniqueness test: its verdict from the kernel's factor and its two solves
/// (`newton::neg_definite`, the same operations).
fn on_unique<D: Size, H: Host<D>, const L: usize>(
    q: usize,
    lane: &mut Lane<D>,
    b: &mut Bufs<L>,
    cx: &mut Ctx<'_, D>,
    host: &mut H,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let definite = b.res[q] == OK && {
        let (n1, n2) = b.inverse_iteration_norms(q);
        newton::passes_inverse_iteration(n1, n2, UNIQUE_REL * b.dmax[q])
    };
    let out = lane.st.pending.take().expect("a pending run");
    go_on(q, lane, b, cx, host, out, Some(definite));
}

/// The rest of `end_run`: the run is recorded (with its uniqueness verdict if it improved), and
/// the lane starts the next run or the next instance.
fn go_on<D: Size, H: Host<D>, const L: usize>(
    q: usize,
    lane: &mut Lane<D>,
    b: &mut Bufs<L>,
    cx: &mut Ctx<'_, D>,
    host: &mut H,
    out: Outcome,
    definite: Option<bool>,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let nv = b.nv;
    let better = definite.is_some();
    if single::improves(&out, &lane.st.best) {
        // a new best: the lanes' copy of the old one is stale
        lane.st.beat_loaded = false;
    }
    single::record(
        out,
        nv,
        &mut lane.w,
        &mut lane.st.best,
        &mut lane.st.unique,
        false,
    );
    if let Some(d) = definite {
        lane.st.unique &= d;
    }
    if next_run(q, lane, b, cx.info) {
        if better && out.stop == Stop::Converged {
            // a later run will be pruned against this new best. The ended run's point had not
            // moved since its last derivatives (trial points live in `xt`; the uniqueness test
            // wrote only the factor, `dir` and `g`), and starting the next run wrote only `x`, so
            // the lane's Y^{-1} is still the one at the best
            lane.w
                .set_best_inverse(&cx.info.free, |i, j| b.inverse_entry(q, i, j));
        }
        return;
    }
    finish_instance(lane, cx, host);
    assign(q, lane, b, cx, host);
}

fn drop_to_scalar<D: Size, H: Host<D>, const L: usize>(
    q: usize,
    lane: &mut Lane<D>,
    b: &mut Bufs<L>,
    cx: &mut Ctx<'_, D>,
    host: &mut H,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    host.fallback(lane.st.idx);
    assign(q, lane, b, cx, host);
}

fn outcome(st: &State, stop: Stop) -> Outcome {
    Outcome {
        f: st.f,
        iterations: st.it,
        grad_norm: st.gn,
        stop,
    }
}

/// After the derivatives at the lane's point: the top of `maximize`'s loop.
fn on_derivs<D: Size, H: Host<D>, const L: usize>(
    q: usize,
    lane: &mut Lane<D>,
    b: &mut Bufs<L>,
    cx: &mut Ctx<'_, D>,
    host: &mut H,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    match b.res[q] {
        FALLBACK => return drop_to_scalar(q, lane, b, cx, host),
        NONE => {
            let out = if lane.st.first {
                Outcome {
                    f: f64::NEG_INFINITY,
                    iterations: 0,
                    grad_norm: f64::NAN,
                    stop: Stop::Infeasible,
                }
            } else {
                outcome(&lane.st, Stop::Infeasible)
            };
            return end_run(q, lane, b, cx, host, out);
        }
        _ => {}
    }
    let st = &mut lane.st;
    st.first = false;
    st.f = b.f[q];
    st.scale = b.scale[q];
    st.gn = b.gn[q];
    st.hmax = b.hmax[q];
    if st.gn <= cx.tol * st.scale.max(1.0) {
        let out = outcome(st, Stop::Converged);
        return end_run(q, lane, b, cx, host, out);
    }
    if st.it >= cx.max_iter {
        let out = outcome(st, Stop::MaxIter);
        return end_run(q, lane, b, cx, host, out);
    }
    st.it += 1;
    st.mu = 0.0;
    st.failures = 0;
    st.need = Need::Factor;
}

/// After factoring -H + mu I: damping, the Newton step's tests, the line search's start. `near`:
/// the pruning test's verdict on this step (`prune_checks`; false where it does not apply).
fn on_factor<D: Size, H: Host<D>, const L: usize>(
    q: usize,
    lane: &mut Lane<D>,
    b: &mut Bufs<L>,
    cx: &mut Ctx<'_, D>,
    host: &mut H,
    near: bool,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let nv = b.nv;
    let st = &mut lane.st;
    if b.res[q] != OK {
        st.failures += 1;
        if st.failures >= 40 {
            let out = outcome(st, Stop::LineSearch);
            return end_run(q, lane, b, cx, host, out);
        }
        st.mu = newton::next_shift(st.mu, st.lam, st.hmax, st.gn);
        return; // factor again
    }
    let dd: f64 = (0..nv).map(|k| b.g[k][q] * b.dir[k][q]).sum();
    st.dd = dd;
    let f = st.f;
    if dd <= 8.0 * f64::EPSILON * (1.0 + f.abs()) && st.mu == 0.0 {
        st.tiny += 1;
        if st.tiny >= 2 {
            let out = outcome(st, Stop::Converged);
            return end_run(q, lane, b, cx, host, out);
        }
    } else {
        st.tiny = 0;
    }
    // undamped, and near a converged best (`single::run_from_candidate`'s pruning)
    if near {
        debug_assert!(st.mu == 0.0);
        let out = outcome(st, Stop::Pruned);
        return end_run(q, lane, b, cx, host, out);
    }
    // dec_tol = 0 for the single-instance problem
    if dd <= 0.0 * (1.0 + f.abs()) {
        let out = outcome(st, Stop::Converged);
        return end_run(q, lane, b, cx, host, out);
    }
    st.noise = 1e-14 * (1.0 + f.abs());
    st.t = 1.0;
    st.tries = 0;
    st.need = Need::Value;
}

/// After the objective at the trial point: Armijo's test, or the next halving.
fn on_value<D: Size, H: Host<D>, const L: usize>(
    q: usize,
    lane: &mut Lane<D>,
    b: &mut Bufs<L>,
    cx: &mut Ctx<'_, D>,
    host: &mut H,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let st = &mut lane.st;
    let good = match b.res[q] {
        FALLBACK => return drop_to_scalar(q, lane, b, cx, host),
        OK => {
            let (ft, t, f) = (b.ft[q], st.t, st.f);
            if t * st.dd < st.noise {
                ft >= f - st.noise
            } else {
                ft >= f + 1e-4 * t * st.dd
            }
        }
        _ => false,
    };
    if good {
        st.lam = newton::adapt_damping(st.lam, st.mu, st.t);
        for k in 0..b.nv {
            b.x[k][q] = b.xt[k][q];
        }
        st.need = Need::Derivs;
        return;
    }
    st.t *= 0.5;
    st.tries += 1;
    if st.tries < 50 && !newton::stalled(st.t, st.dd, st.noise) {
        return; // evaluate again
    }
    let floor = st.dd <= 1e-10 * (1.0 + st.f.abs());
    let stop = if floor || st.gn <= 1e-8 * st.scale.max(1.0) {
        Stop::Converged
    } else {
        Stop::LineSearch
    };
    let out = outcome(st, stop);
    end_run(q, lane, b, cx, host, out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::broadcast::Operand;
    use crate::optimize::scaled_mech_into;
    use crate::optimize::structure::analyse;
    use nalgebra::Const;

    fn rng(seed: &mut u64) -> f64 {
        let mut lcg = crate::test_rng::Lcg(*seed);
        let u = lcg.unit();
        *seed = lcg.0;
        u
    }

    /// Random SPD M_m (row-major) of joints with very different sizes.
    fn mechanisms(n: usize, count: usize, seed: &mut u64) -> Vec<f64> {
        let mut out = vec![0.0; count * n * n];
        for k in 0..count {
            let g: Vec<f64> = (0..n * n).map(|_| rng(seed) - 0.5).collect();
            let d: Vec<f64> = (0..n).map(|_| (6.0 * rng(seed) - 3.0).exp()).collect();
            for i in 0..n {
                for j in 0..n {
                    let mut s = if i == j { 0.05 * n as f64 } else { 0.0 };
                    for l in 0..n {
                        s += g[i * n + l] * g[j * n + l];
                    }
                    out[k * n * n + i * n + j] = d[i] * s * d[j];
                }
            }
        }
        out
    }

    fn patterns(n: usize, seed: &mut u64) -> Vec<Vec<f64>> {
        let mut pats = Vec::new();
        let mk = |f: &dyn Fn(usize, usize) -> bool| -> Vec<f64> {
            (0..n * n).map(|e| f(e / n, e % n) as u8 as f64).collect()
        };
        // upper with zeros, cyclic band, lower, full (a family of optima), anti-diagonal band
        pats.push(mk(&|i, j| {
            j >= i && !(i == 0 && j == n - 1) && !(i + 2 == n && j == n - 1)
        }));
        pats.push(mk(&|i, j| j == i || j == (i + 1) % n));
        pats.push(mk(&|i, j| j <= i));
        pats.push(mk(&|_, _| true));
        pats.push(mk(&|i, j| i + j == n - 1 || i + j == n));
        // random sparse patterns that are structurally nonsingular (a permuted diagonal plus noise)
        for _ in 0..4 {
            let mut p = vec![0.0; n * n];
            let shift = (rng(seed) * n as f64) as usize;
            for i in 0..n {
                p[i * n + (i + shift) % n] = 1.0;
            }
            for e in p.iter_mut() {
                if rng(seed) < 0.3 {
                    *e = 1.0;
                }
            }
            pats.push(p);
        }
        pats
    }

    struct Recorder<'a, D: Size>
    where
        DefaultAllocator: Allocator<D, D>,
        <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
    {
        op: Operand<'a>,
        d: D,
        n: usize,
        got: Vec<Option<(Solved, Vec<f64>)>>,
        fell: Vec<usize>,
    }

    impl<D: Size> Host<D> for Recorder<'_, D>
    where
        DefaultAllocator: Allocator<D, D>,
        <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
    {
        fn load(&mut self, idx: usize, into: &mut Loaded<D>) -> Option<usize> {
            scaled_mech_into(self.d, &self.op, idx, &mut into.mech).ok()?;
            Some(idx)
        }
        fn done(&mut self, idx: usize, _: &Loaded<D>, s: &Solved, w: &mut SolveWork<D>) {
            let n = self.n;
            let y = (0..n * n).map(|e| w.y[(e / n, e % n)]).collect();
            self.got[idx] = Some((*s, y));
        }
        fn fallback(&mut self, idx: usize) {
            self.fell.push(idx);
        }
    }

    fn same(a: &Solved, b: &Solved) -> bool {
        a.f.to_bits() == b.f.to_bits()
            && a.iterations == b.iterations
            && (a.grad_norm.to_bits() == b.grad_norm.to_bits()
                || (a.grad_norm.is_nan() && b.grad_norm.is_nan()))
            && a.stop == b.stop
            && a.unique == b.unique
    }

    /// Every lane's result equals the scalar solve of its instance bit for bit, for every build
    /// (AVX-512 / AVX2 where the CPU has them, and the plain one), whatever the group size.
    fn check<const N: usize>(count: usize, seed: u64) {
        let mut seed = seed;
        let mm = mechanisms(N, count, &mut seed);
        let mut fell = 0;
        for pat in patterns(N, &mut seed) {
            let Ok(info) = analyse("pattern", &pat, N) else {
                continue;
            };
            if !serves(&info) {
                continue;
            }
            fell += compare::<N>(&mm, count, &info, &pat).1;
        }
        assert!(
            fell > 0,
            "n={N}: the narrow range never made a lane fall back"
        );
    }

    /// The `count` mechanisms `mm` against one pattern, by the scalar path and by each lockstep
    /// build (full and partial groups, production and narrowed plain range), asserting bitwise
    /// equality; the scalar results and how many lanes fell back.
    fn compare<const N: usize>(
        mm: &[f64],
        count: usize,
        info: &PatternInfo,
        pat: &[f64],
    ) -> (Vec<Solved>, usize) {
        let d = Const::<N>;
        let op = Operand::new("Mm", mm, vec![count], N * N).unwrap();
        let (tol, max_iter) = (1e-12, 100);
        let mut fell = 0;
        // the scalar path, one instance at a time
        let mut w = SolveWork::new(d, N);
        let mut mech = ScaledMech::new(d, N);
        let mut want = Vec::new();
        for k in 0..count {
            scaled_mech_into(d, &op, k, &mut mech).unwrap();
            w.mech_key = usize::MAX;
            let s = single::solve(&mech, info, tol, max_iter, &mut w);
            let y: Vec<f64> = (0..N * N).map(|e| w.y[(e / N, e % N)]).collect();
            want.push((s, y));
        }
        let mut gw = GroupWork::new(d, N);
        type Solver<'a, D> =
            fn(&PatternInfo, usize, f64, u32, &mut GroupWork<D>, &mut Recorder<'a, D>);
        let solvers: [Solver<Const<N>>; 2] = [solve_group, solve_group_plain];
        // the production range, then a narrow one: lanes whose products leave it fall back
        for (solver, narrow) in solvers.into_iter().flat_map(|s| [(s, false), (s, true)]) {
            if narrow {
                gw.narrow_plain_range(0.9, 1.1);
            } else {
                gw.narrow_plain_range(crate::linalg::RENORM_LO, crate::linalg::RENORM_HI);
            }
            // a full run, and a short one (a partial group: idle lanes)
            for cnt in [count, 3.min(count)] {
                let mut host = Recorder {
                    op: Operand::new("Mm", mm, vec![count], N * N).unwrap(),
                    d,
                    n: N,
                    got: vec![None; cnt],
                    fell: Vec::new(),
                };
                solver(info, cnt, tol, max_iter, &mut gw, &mut host);
                for k in 0..cnt {
                    match &host.got[k] {
                        Some((s, y)) => {
                            let (ws, wy) = &want[k];
                            assert!(
                                same(s, ws),
                                "n={N} pattern {pat:?} instance {k}: {s:?} vs {ws:?}"
                            );
                            let eq = y.iter().zip(wy).all(|(a, b)| a.to_bits() == b.to_bits());
                            assert!(eq, "n={N} instance {k}: Y differs");
                        }
                        None => assert!(host.fell.contains(&k), "instance {k} lost"),
                    }
                }
                assert!(
                    narrow || host.fell.is_empty(),
                    "fallback in the plain range"
                );
                // each fallen-back instance reported once, and not also solved
                let mut f = host.fell.clone();
                f.sort();
                f.dedup();
                assert_eq!(f.len(), host.fell.len());
                assert!(f.iter().all(|&k| host.got[k].is_none()));
                fell += f.len();
            }
        }
        (want.into_iter().map(|(s, _)| s).collect(), fell)
    }

    /// Two dense n = 6 instances (found by sampling the Python tests' random-pattern
    /// distribution) whose best run used to shorten its line search below the rounding of F and
    /// then repeat the same vanishing step until max_iter. The search now ends there, in the
    /// scalar path and in the lanes alike: both converge, case 1 at the bound.
    #[test]
    fn searches_that_stall_at_the_rounding_of_f_end_alike_in_lanes() {
        const CASE1: [f64; 36] = [
            211.11881739332017,
            -1.0632519857132519,
            2.7203829510543884,
            -0.5589410757642426,
            -8.916286047860305,
            65.45418496778736,
            -1.0632519857132519,
            0.4410765639643086,
            0.08409611525501799,
            -0.049988624388056256,
            0.0028448521125048,
            -7.12502343845474,
            2.7203829510543884,
            0.08409611525501799,
            0.44600777209881576,
            -0.2484832022122699,
            -0.778106050706171,
            -8.175535118833455,
            -0.5589410757642426,
            -0.049988624388056256,
            -0.2484832022122699,
            0.14405766542687146,
            0.41247586211656473,
            5.328855042726325,
            -8.916286047860305,
            0.0028448521125048,
            -0.778106050706171,
            0.41247586211656473,
            2.031692767822292,
            12.348575879575801,
            65.45418496778736,
            -7.12502343845474,
            -8.175535118833455,
            5.328855042726325,
            12.348575879575801,
            440.13382268861614,
        ];
        const CASE2: [f64; 36] = [
            9.762512560247693,
            3.106836944529748,
            -0.7368966371330102,
            3.8656759780089613,
            0.8766277765275212,
            -3.6269809193129356,
            3.106836944529748,
            6.185335488664774,
            4.126678782709505,
            2.860739912825924,
            2.160309577244377,
            5.4362691830976955,
            -0.7368966371330102,
            4.126678782709505,
            8.869984557781418,
            1.8827728349160295,
            4.2816743149249525,
            3.293827863492155,
            3.8656759780089613,
            2.860739912825924,
            1.8827728349160295,
            4.387734072554121,
            0.7606275249287893,
            -0.807876897018616,
            0.8766277765275212,
            2.160309577244377,
            4.2816743149249525,
            0.7606275249287893,
            2.853488364837429,
            1.4655401184032906,
            -3.6269809193129356,
            5.4362691830976955,
            3.293827863492155,
            -0.807876897018616,
            1.4655401184032906,
            12.045328450062206,
        ];
        let bits = |s: &str| -> Vec<f64> { s.bytes().map(|b| (b - b'0') as f64).collect() };
        let cases = [
            (CASE1, bits("001110111101011111011101111011111010"), true),
            (CASE2, bits("111110100100110110010011000111101110"), false),
        ];
        let mut seed = 11;
        for (mm, pat, attains) in cases {
            // the case first, then random mechanisms: a full group of lanes
            let mut all = mm.to_vec();
            all.extend(mechanisms(6, LANES - 1, &mut seed));
            let info = analyse("pattern", &pat, 6).unwrap();
            let (scalar, _) = compare::<6>(&all, LANES, &info, &pat);
            let s = scalar[0];
            assert_eq!(s.stop, Stop::Converged, "{s:?}");
            assert!(s.iterations < 100, "{s:?}");
            let op = Operand::new("Mm", &all, vec![LANES], 36).unwrap();
            let mut mech = ScaledMech::new(Const::<6>, 6);
            scaled_mech_into(Const::<6>, &op, 0, &mut mech).unwrap();
            let fmax = single::f_max(&mech);
            assert_eq!(
                s.f >= fmax - 1e-12 * (1.0 + fmax.abs()),
                attains,
                "{s:?} {fmax}"
            );
        }
    }

    #[test]
    fn lanes_equal_the_scalar_path_bitwise() {
        check::<2>(40, 1);
        check::<3>(40, 2);
        check::<4>(30, 3);
        check::<5>(20, 4);
        check::<6>(20, 5);
        check::<8>(LANES + 4, 6);
    }
}
