//! The lean path for the commonest pattern: one free entry per row and column (individual joint
//! drive, or any permutation of it), eight instances at a time in SIMD lanes.
//!
//! Why lanes: one instance of the diagonal Newton solve is a chain of dependent square roots and
//! divisions (three Cholesky-like sweeps per iteration), so a single solve leaves the core idle
//! waiting on latency. Running `LANES` independent instances through the same straight-line code,
//! each operation applied lane by lane, fills the pipeline and vectorises (AVX-512 / AVX2 where
//! the CPU has it; no FMA contraction, so every lane computes exactly what a scalar loop would).
//!
//! Why it is cheap besides: Y Y^T = diag(x) for a matching, so det(C + Y Y^T) is the square of the
//! solver's last Cholesky factor, |det Y| = sqrt(prod x), and the factor of C is that of M_m with
//! its rows scaled; there are no caches, no `Scaled` products and no recomputation of the ratio.
//!
//! The iteration is the one of `diagonal::solve` (same start, gradient test, Newton step, Armijo
//! search with the fraction-to-the-boundary rule, rounding-floor stop). It never decides anything
//! the general path would decide differently: a lane whose operands fail a check, whose products
//! leave the range where plain floating point is exact to rounding, whose Newton matrix needs
//! damping, whose search stalls or that reaches `max_iter` is reported not `ok`, and the caller
//! runs the general path on it, which then gives the error or the status exactly as before. Each
//! lane's result depends only on its own instance (padding lanes repeat the last instance and are
//! discarded), so results do not depend on how instances are grouped or on the thread count.

use crate::broadcast::{Operand, MAX_OPERANDS};
use crate::mechanism::{SPD_FLOOR, SYM_RTOL};

use super::ATTAIN_RTOL;

mod two;

/// Instances per group.
pub const LANES: usize = 8;
/// Largest n on this path.
pub const MAX_N: usize = 8;

type V = [f64; LANES];
type Mask = [bool; LANES];
type Sq<const N: usize> = [[V; N]; N];

/// Partial products are kept inside this range, where a plain product loses nothing to
/// underflow or overflow; outside it the general path's scaled arithmetic takes over.
const LO: f64 = 1e-280;
const HI: f64 = 1e280;

/// One instance's operands (items of the broadcast).
#[derive(Clone, Copy)]
pub struct Instance<'a> {
    pub mm: &'a [f64],
    pub jtwj: &'a [f64],
    pub rotor: &'a [f64],
    pub w_phi: Option<&'a [f64]>,
    /// Column of the free entry of each row.
    pub matching: &'a [usize],
}

/// One instance's results; meaningful only if `ok`. A has one non-zero per row, `entries[i]` at
/// (i, matching[i]), and M_r = A D A^T is diagonal: only what is not zero is kept (the caller
/// writes the full matrices once, straight into its output).
#[derive(Clone)]
pub struct LaneOut {
    pub ok: bool,
    /// A_{i, matching[i]}
    pub entries: [f64; MAX_N],
    /// (M_r)_ii
    pub m_r_diag: [f64; MAX_N],
    /// ac, log_ac, bound, ratio, grad_norm
    pub scalars: [f64; 5],
    pub iterations: u32,
    /// attains_bound
    pub attains: bool,
}

impl LaneOut {
    pub const EMPTY: LaneOut = LaneOut {
        ok: false,
        entries: [0.0; MAX_N],
        m_r_diag: [0.0; MAX_N],
        scalars: [0.0; 5],
        iterations: 0,
        attains: false,
    };
}

impl Default for LaneOut {
    fn default() -> Self {
        LaneOut::EMPTY
    }
}

impl LaneOut {
    /// The full row-major A and M_r (n x n each) of this result into `a` and `m_r`.
    pub fn write_matrices(&self, matching: &[usize], a: &mut [f64], m_r: &mut [f64]) {
        let (e, d) = (&self.entries, &self.m_r_diag);
        write_matching(matching, 1, |_, i| e[i], |_, i| d[i], a, m_r);
    }
}

/// A and M_r of `count` consecutive results that share `matching` (row-major n x n each, one
/// after the other in `a` and `m_r`), from result q's entries `entry(q, i)` = A_{i, matching[i]}
/// and diagonal `diag(q, i)` = (M_r)_ii. With n fixed at compile time up to `MAX_N`: a few stores
/// per row, where n known only at run time had cost two `memset` calls and a bounds check per
/// entry (18 % of an n = 2 solve when a group's results were stored that way).
#[inline(always)]
fn write_matching(
    matching: &[usize],
    count: usize,
    entry: impl Fn(usize, usize) -> f64,
    diag: impl Fn(usize, usize) -> f64,
    a: &mut [f64],
    m_r: &mut [f64],
) {
    match matching.len() {
        1 => write_fixed::<1>(matching, count, entry, diag, a, m_r),
        2 => write_fixed::<2>(matching, count, entry, diag, a, m_r),
        3 => write_fixed::<3>(matching, count, entry, diag, a, m_r),
        4 => write_fixed::<4>(matching, count, entry, diag, a, m_r),
        5 => write_fixed::<5>(matching, count, entry, diag, a, m_r),
        6 => write_fixed::<6>(matching, count, entry, diag, a, m_r),
        7 => write_fixed::<7>(matching, count, entry, diag, a, m_r),
        8 => write_fixed::<8>(matching, count, entry, diag, a, m_r),
        // the lane kernels exist for n = 1..=MAX_N only (`kernels`), and their results hold MAX_N
        // entries: a run-time-n writer here would be dead code
        n => unreachable!("a matching kernel's result at n = {n}"),
    }
}

#[inline(always)]
fn write_fixed<const N: usize>(
    matching: &[usize],
    count: usize,
    entry: impl Fn(usize, usize) -> f64,
    diag: impl Fn(usize, usize) -> f64,
    a: &mut [f64],
    m_r: &mut [f64],
) {
    let matching = &matching[..N];
    let a = a[..count * N * N].chunks_exact_mut(N * N);
    let m_r = m_r[..count * N * N].chunks_exact_mut(N * N);
    for (q, (aq, mq)) in a.zip(m_r).enumerate() {
        for i in 0..N {
            for j in 0..N {
                aq[i * N + j] = if j == matching[i] { entry(q, i) } else { 0.0 };
                mq[i * N + j] = if i == j { diag(q, i) } else { 0.0 };
            }
        }
    }
}

/// A group's results as the kernels compute them, lane by lane (lane q is instance q of the
/// group): the caller stores whole lanes into consecutive output slots when it can (`Block::
/// store`), and takes single lanes (`Block::lane`) otherwise. Only lanes with `ok` are meaningful.
#[derive(Clone)]
pub struct Block {
    pub ok: Mask,
    /// A_{i, matching[i]} per lane
    pub entries: [V; MAX_N],
    /// (M_r)_ii per lane
    pub m_r_diag: [V; MAX_N],
    pub ac: V,
    pub log_ac: V,
    pub bound: V,
    pub ratio: V,
    pub grad_norm: V,
    pub iterations: [u32; LANES],
}

impl Block {
    pub const EMPTY: Block = Block {
        ok: [false; LANES],
        entries: [[0.0; LANES]; MAX_N],
        m_r_diag: [[0.0; LANES]; MAX_N],
        ac: [0.0; LANES],
        log_ac: [0.0; LANES],
        bound: [0.0; LANES],
        ratio: [0.0; LANES],
        grad_norm: [0.0; LANES],
        iterations: [0; LANES],
    };

    /// Lane q alone.
    pub fn lane(&self, q: usize) -> LaneOut {
        LaneOut {
            ok: self.ok[q],
            entries: std::array::from_fn(|i| self.entries[i][q]),
            m_r_diag: std::array::from_fn(|i| self.m_r_diag[i][q]),
            scalars: [
                self.ac[q],
                self.log_ac[q],
                self.bound[q],
                self.ratio[q],
                self.grad_norm[q],
            ],
            iterations: self.iterations[q],
            attains: self.attains(q),
        }
    }

    /// Whether lane q attains the bound.
    pub fn attains(&self, q: usize) -> bool {
        self.ratio[q] >= 1.0 - ATTAIN_RTOL
    }

    /// A and M_r of every lane, all sharing one `matching`, into `a` and `m_r` (LANES row-major
    /// n x n matrices each, lane q's at q): the matrices `lane(q)` and `LaneOut::write_matrices`
    /// give, written as whole lanes (`output::Cols::store_block`).
    pub fn write_matrices(&self, matching: &[usize], a: &mut [f64], m_r: &mut [f64]) {
        let (e, d) = (&self.entries, &self.m_r_diag);
        write_matching(matching, LANES, |q, i| e[i][q], |q, i| d[i][q], a, m_r);
    }
}

/// Solves `insts` (1..=LANES of them) into the first `insts.len()` lanes of the block.
pub type GroupFn = fn(&[Instance], f64, u32, &mut Block);
/// Solves the first `cnt` (1..=LANES) instances of a `Run` into the first `cnt` lanes.
pub type RunFn = fn(&Run, usize, f64, u32, &mut Block);

/// Consecutive instances of a batch whose operands each follow the batch (item i for instance
/// i) or are one item for all (`Broadcast::direct_kinds`), all of one matching: the instances
/// a group takes, read from the operands inside the kernel. Why: building a group's `Instance`s
/// first cost a fifth of an n = 2 diagonal solve.
#[derive(Clone, Copy)]
pub struct Run<'a> {
    ops: [&'a Operand<'a>; 3],
    w_phi: Option<&'a Operand<'a>>,
    follows: [bool; MAX_OPERANDS],
    first: usize,
    /// How many instances the operands that follow the batch hold (the least of their counts;
    /// `usize::MAX` if none follows): the run's instances end there. Kept, so that a group's
    /// checks are one comparison (the loop over the operands cost 10 % of an n = 2 solve).
    end: usize,
    matching: &'a [usize],
}

impl<'a> Run<'a> {
    /// Instances `first..first + LANES` (or to the operands' end) of operands (mm, jtwj, rotor,
    /// w_phi); `follows` as `Broadcast::direct_kinds` gives it for (mm, jtwj, rotor, pattern,
    /// w_phi). `None` if some operand lacks an item the run would read.
    pub fn new(
        [mm, jtwj, rotor]: [&'a Operand<'a>; 3],
        w_phi: Option<&'a Operand<'a>>,
        follows: [bool; MAX_OPERANDS],
        first: usize,
        matching: &'a [usize],
    ) -> Option<Run<'a>> {
        let mut run = Run {
            ops: [mm, jtwj, rotor],
            w_phi,
            follows,
            first,
            end: usize::MAX,
            matching,
        };
        // an operand for all instances needs its one item; the others bound the run's end
        let mut has_items = true;
        for (op, follows) in run.operands().into_iter().flatten() {
            if follows {
                run.end = run.end.min(op.count());
            } else {
                has_items &= op.count() > 0;
            }
        }
        (has_items && first < run.end).then_some(run)
    }

    /// The run of the same operands from instance `first` on; `None` past their end.
    #[inline]
    pub fn at(&self, first: usize) -> Option<Run<'a>> {
        (first < self.end).then_some(Run { first, ..*self })
    }

    /// The run's operands (mm, jtwj, rotor, w_phi; the pattern has none here), each with whether
    /// it follows the batch.
    fn operands(&self) -> [Option<(&'a Operand<'a>, bool)>; 4] {
        let [mm, jtwj, rotor] = self.ops;
        let f = self.follows;
        [
            Some((mm, f[0])),
            Some((jtwj, f[1])),
            Some((rotor, f[2])),
            self.w_phi.map(|w| (w, f[4])),
        ]
    }

    /// How many instances from `first` on the operands hold (at most `LANES`).
    #[inline]
    pub fn available(&self) -> usize {
        (self.end - self.first).min(LANES)
    }

    /// Instance q of the run. Private: q < `available()` is the caller's to keep (the run
    /// kernels assert it for their count, and read only below it).
    #[inline(always)]
    fn instance(&self, q: usize) -> Instance<'a> {
        debug_assert!(q < self.available());
        let i = self.first + q;
        let item = |op: &'a Operand<'a>, follows: bool| {
            let k = if follows { i } else { 0 };
            // SAFETY: `new` and `at` keep first < end, the least count of the operands that
            // follow the batch, and `new` checked that the others hold item 0; the caller keeps
            // q < available() <= end - first, so item k is inside `data` (whose length
            // `Operand::new` checked). Unchecked, so that what a kernel does not read is not
            // computed.
            unsafe {
                op.data
                    .get_unchecked(k * op.item_len..(k + 1) * op.item_len)
            }
        };
        Instance {
            mm: item(self.ops[0], self.follows[0]),
            jtwj: item(self.ops[1], self.follows[1]),
            rotor: item(self.ops[2], self.follows[2]),
            w_phi: self.w_phi.map(|w| item(w, self.follows[4])),
            matching: self.matching,
        }
    }
}

/// The kernels for this n and CPU, or `None` when n is outside the fixed-size range.
pub fn group_fn(n: usize) -> Option<GroupFn> {
    kernels(n).map(|k| k.0)
}

/// The run kernel for this n and CPU (see `group_fn`).
pub fn run_fn(n: usize) -> Option<RunFn> {
    kernels(n).map(|k| k.1)
}

fn kernels(n: usize) -> Option<(GroupFn, RunFn)> {
    match n {
        1 => Some(pick::<1>()),
        2 => Some(pick::<2>()),
        3 => Some(pick::<3>()),
        4 => Some(pick::<4>()),
        5 => Some(pick::<5>()),
        6 => Some(pick::<6>()),
        7 => Some(pick::<7>()),
        8 => Some(pick::<8>()),
        _ => None,
    }
}

fn pick<const N: usize>() -> (GroupFn, RunFn) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return (slice_avx512::<N>, run_avx512::<N>);
        }
        if std::is_x86_feature_detected!("avx2") {
            return (slice_avx2::<N>, run_avx2::<N>);
        }
    }
    (slice_plain::<N>, run_plain::<N>)
}

/// Where a group's instances come from: a slice of them, or a `Run`.
trait Source {
    fn count(&self) -> usize;
    fn get(&self, q: usize) -> Instance<'_>;
}

impl Source for [Instance<'_>] {
    #[inline(always)]
    fn count(&self) -> usize {
        self.len()
    }
    #[inline(always)]
    fn get(&self, q: usize) -> Instance<'_> {
        self[q]
    }
}

/// A run and its length (at most `available()`, asserted by the run kernels).
struct Counted<'r, 'a>(&'r Run<'a>, usize);

impl Source for Counted<'_, '_> {
    #[inline(always)]
    fn count(&self) -> usize {
        self.1
    }
    #[inline(always)]
    fn get(&self, q: usize) -> Instance<'_> {
        self.0.instance(q)
    }
}

/// The kernel on any source: padding lanes (past the count) repeat the last instance.
#[inline(always)]
fn solve<S: Source + ?Sized, const N: usize>(src: &S, tol: f64, max_iter: u32, out: &mut Block) {
    let cnt = src.count();
    group::<N>(|q| src.get(q.min(cnt - 1)), cnt, tol, max_iter, out)
}

/// The first `cnt` instances of `run`; the bound that `Run::instance` relies on is checked here,
/// once per group.
fn counted<'r, 'a>(run: &'r Run<'a>, cnt: usize) -> Counted<'r, 'a> {
    assert!((1..=run.available()).contains(&cnt));
    Counted(run, cnt)
}

// Safe entry points, handed out by `pick` only after the CPU check: for a slice and for a run,
// per instruction set. The body is the same generic code; only the instruction set differs (no
// FMA: results are bit for bit those of the plain build).
#[cfg(target_arch = "x86_64")]
macro_rules! isa_entry_points {
    ($feature:literal, $solve:ident, $slice:ident, $run:ident) => {
        #[target_feature(enable = $feature)]
        unsafe fn $solve<S: Source + ?Sized, const N: usize>(s: &S, t: f64, m: u32, o: &mut Block) {
            solve::<S, N>(s, t, m, o)
        }

        fn $slice<const N: usize>(insts: &[Instance], tol: f64, max_iter: u32, out: &mut Block) {
            // SAFETY: returned by `pick` only when the CPU has the feature
            unsafe { $solve::<_, N>(insts, tol, max_iter, out) }
        }

        fn $run<const N: usize>(run: &Run, cnt: usize, tol: f64, max_iter: u32, out: &mut Block) {
            let src = counted(run, cnt);
            // SAFETY: as for the slice
            unsafe { $solve::<_, N>(&src, tol, max_iter, out) }
        }
    };
}

#[cfg(target_arch = "x86_64")]
isa_entry_points!("avx512f", solve_avx512, slice_avx512, run_avx512);
#[cfg(target_arch = "x86_64")]
isa_entry_points!("avx2", solve_avx2, slice_avx2, run_avx2);

fn slice_plain<const N: usize>(insts: &[Instance], tol: f64, max_iter: u32, out: &mut Block) {
    solve::<_, N>(insts, tol, max_iter, out)
}

fn run_plain<const N: usize>(run: &Run, cnt: usize, tol: f64, max_iter: u32, out: &mut Block) {
    solve::<_, N>(&counted(run, cnt), tol, max_iter, out)
}

#[inline(always)]
fn splat(x: f64) -> V {
    [x; LANES]
}

/// The running bounds of the factors of plain products, per lane: `check` clears the lanes
/// where a product of up to `factors` of them could have left [LO, HI]. Why bounds on the
/// factors and not a test of each partial product: a lane mask per product cost more than the
/// product; the test is stricter, and a lane it clears goes to the general path.
#[derive(Clone, Copy)]
struct Factors {
    lo: V,
    hi: V,
}

impl Factors {
    const NONE: Factors = Factors {
        lo: [f64::INFINITY; LANES],
        hi: [0.0; LANES],
    };

    /// p *= x, lane by lane, with x recorded.
    #[inline(always)]
    fn mul(&mut self, p: &mut V, x: &V) {
        for q in 0..LANES {
            p[q] *= x[q];
            // a NaN escapes min and max, but then so does the product, which the output tests catch
            self.lo[q] = self.lo[q].min(x[q]);
            self.hi[q] = self.hi[q].max(x[q]);
        }
    }

    /// Clears the lanes with a factor outside [1 / b, b], b = 10^floor(280 / factors): no product
    /// of up to `factors` of them leaves [LO, HI].
    #[inline(always)]
    fn check(&self, factors: usize, ok: &mut Mask) {
        let b = 10f64.powi(280 / factors.max(1) as i32);
        for q in 0..LANES {
            ok[q] &= (self.lo[q] >= 1.0 / b) & (self.hi[q] <= b);
        }
    }
}

/// An (N, N) operand in lanes, and per lane whether it has N * N entries, all finite (lanes that
/// do not are not meaningful). The gather is lane by lane; the checks run across the lanes.
#[inline(always)]
fn gather<'a, const N: usize>(item: impl Fn(usize) -> &'a [f64]) -> (Sq<N>, Mask) {
    let mut m = [[splat(0.0); N]; N];
    // the lengths first, for the whole group: in the common case (every lane's item of the size,
    // as in any run) the mask starts as a constant. Why: a mask set byte by byte in the copy loop
    // and read back as one word stalls on the store buffer (5 % of an n = 2 solve).
    let mut good = [true; LANES];
    if !(0..LANES).all(|q| item(q).len() == N * N) {
        for (q, g) in good.iter_mut().enumerate() {
            *g = item(q).len() == N * N;
        }
    }
    for q in 0..LANES {
        if good[q] {
            let src = &item(q)[..N * N];
            for i in 0..N {
                for j in 0..N {
                    m[i][j][q] = src[i * N + j];
                }
            }
        }
    }
    for i in 0..N {
        for j in 0..N {
            for q in 0..LANES {
                good[q] &= m[i][j][q].is_finite();
            }
        }
    }
    (m, good)
}

/// Loads an (N, N) operand into lanes and applies the checks of `mechanism::spd_item_nolog`
/// (finite, symmetric to SYM_RTOL, Cholesky pivots above SPD_FLOOR): the symmetrized matrix and its
/// lower factor, and the square roots of its diagonal (of the operand's, for lanes that fail). Lanes
/// that fail are cleared in `ok`.
#[inline(always)]
fn load_spd<'a, const N: usize>(
    item: impl Fn(usize) -> &'a [f64],
    ok: &mut Mask,
) -> (Sq<N>, Sq<N>, [V; N]) {
    let (mut m, mut good) = gather::<N>(item);
    let mut root = [splat(0.0); N];
    for i in 0..N {
        for q in 0..LANES {
            root[i][q] = m[i][i][q].abs().sqrt();
        }
    }
    for i in 0..N {
        for j in 0..i {
            for q in 0..LANES {
                let scale = root[i][q] * root[j][q];
                let (a, b) = (m[i][j][q], m[j][i][q]);
                good[q] &= !((a - b).abs() > SYM_RTOL * scale.max(f64::MIN_POSITIVE));
                let s = 0.5 * (a + b);
                m[i][j][q] = s;
                m[j][i][q] = s;
            }
        }
    }
    for q in 0..LANES {
        ok[q] &= good[q];
    }
    let l = cholesky(&m, SPD_FLOOR, ok);
    (m, l, root)
}

/// Lower Cholesky factor, lane by lane, in the order of `linalg::cholesky_into`; lanes whose
/// pivot is not above `rel_floor` times its diagonal entry are cleared in `ok`. The operand checks
/// use this one: it divides as the general path does, so they decide exactly as it does.
#[inline(always)]
fn cholesky<const N: usize>(m: &Sq<N>, rel_floor: f64, ok: &mut Mask) -> Sq<N> {
    let mut l = [[splat(0.0); N]; N];
    for j in 0..N {
        let mut d = m[j][j];
        for k in 0..j {
            for q in 0..LANES {
                d[q] -= l[j][k][q] * l[j][k][q];
            }
        }
        for q in 0..LANES {
            ok[q] &= (d[q] > rel_floor * m[j][j][q]) & d[q].is_finite();
            l[j][j][q] = d[q].sqrt();
        }
        for i in j + 1..N {
            let mut s = m[i][j];
            for k in 0..j {
                for q in 0..LANES {
                    s[q] -= l[i][k][q] * l[j][k][q];
                }
            }
            for q in 0..LANES {
                l[i][j][q] = s[q] / l[j][j][q];
            }
        }
    }
    l
}

/// L D L^T with unit lower L and the reciprocals of the pivots D: the factor of the Newton
/// internals. One division per column and no square root (Cholesky's pivots are the square roots
/// of these): divisions and square roots are what a lane iteration waits on.
#[derive(Clone, Copy)]
struct Fac<const N: usize> {
    /// unit lower triangle (the diagonal is not read)
    l: Sq<N>,
    /// 1 / d_j
    r: [V; N],
}

/// L D L^T of m, lane by lane; lanes whose pivot is not above `rel_floor` times its diagonal
/// entry (the test of `cholesky` on the same pivot, before its square root) are cleared in `ok`.
#[inline(always)]
fn ldl_fac<const N: usize>(m: &Sq<N>, rel_floor: f64, ok: &mut Mask) -> Fac<N> {
    let mut l = [[splat(0.0); N]; N];
    let mut d = [splat(0.0); N];
    let mut r = [splat(0.0); N];
    for j in 0..N {
        // w_k = l_jk d_k, shared by the pivot and the column below it
        let mut w = [splat(0.0); N];
        let mut dj = m[j][j];
        for k in 0..j {
            for q in 0..LANES {
                w[k][q] = l[j][k][q] * d[k][q];
                dj[q] -= l[j][k][q] * w[k][q];
            }
        }
        for q in 0..LANES {
            ok[q] &= (dj[q] > rel_floor * m[j][j][q]) & dj[q].is_finite();
            d[j][q] = dj[q];
            r[j][q] = 1.0 / dj[q];
        }
        for i in j + 1..N {
            let mut s = m[i][j];
            for k in 0..j {
                for q in 0..LANES {
                    s[q] -= l[i][k][q] * w[k][q];
                }
            }
            for q in 0..LANES {
                l[i][j][q] = s[q] * r[j][q];
            }
        }
    }
    Fac { l, r }
}

/// L^{-1} (lower), column by column: of a Cholesky factor (`r` the reciprocals of its diagonal)
/// or, with `UNIT`, of the unit factor of `ldl_fac` (`r` not read).
#[inline(always)]
fn tri_inverse<const N: usize, const UNIT: bool>(l: &Sq<N>, r: &[V; N]) -> Sq<N> {
    let mut t = [[splat(0.0); N]; N];
    for c in 0..N {
        for i in c..N {
            let mut s = splat(if i == c { 1.0 } else { 0.0 });
            for k in c..i {
                for q in 0..LANES {
                    s[q] -= l[i][k][q] * t[k][c][q];
                }
            }
            for q in 0..LANES {
                t[i][c][q] = if UNIT { s[q] } else { s[q] * r[i][q] };
            }
        }
    }
    t
}

/// (L D L^T)^{-1} = T^T D^{-1} T, T = L^{-1}.
#[inline(always)]
fn inverse_from_ldl<const N: usize>(f: &Fac<N>) -> Sq<N> {
    let t = tri_inverse::<N, true>(&f.l, &f.r);
    let mut out = [[splat(0.0); N]; N];
    for i in 0..N {
        for j in 0..=i {
            let mut s = splat(0.0);
            for k in i..N {
                for q in 0..LANES {
                    s[q] += (t[k][i][q] * f.r[k][q]) * t[k][j][q];
                }
            }
            out[i][j] = s;
            out[j][i] = s;
        }
    }
    out
}

/// Factor of C + diag(x); lanes with a non-positive x or a failed pivot are cleared in `ok`.
#[inline(always)]
fn factor<const N: usize>(c: &Sq<N>, x: &[V; N], ok: &mut Mask) -> Fac<N> {
    let mut m = *c;
    for i in 0..N {
        for q in 0..LANES {
            ok[q] &= x[i][q] > 0.0;
            m[i][i][q] += x[i][q];
        }
    }
    ldl_fac(&m, 0.0, ok)
}

/// sqrt(prod x) / prod(d_j) (= exp G) per lane, with range tracking in `ok`: one square root
/// per lane, the rest products. The range test is on the factors (a running minimum and
/// maximum, not a mask per partial product: it runs in every line-search trial); it is stricter
/// than one on the partial products, and a lane it clears goes to the general path.
#[inline(always)]
fn exp_g<const N: usize>(f: &Fac<N>, x: &[V; N], ok: &mut Mask) -> V {
    let (mut px, mut pr) = (splat(1.0), splat(1.0));
    let mut fac = Factors::NONE;
    for i in 0..N {
        fac.mul(&mut px, &x[i]);
        fac.mul(&mut pr, &f.r[i]);
    }
    // bounds for MAX_N factors (each product has N <= MAX_N): the same for every N
    fac.check(MAX_N, ok);
    let mut e = splat(0.0);
    for q in 0..LANES {
        e[q] = px[q].sqrt() * pr[q];
    }
    for q in 0..LANES {
        ok[q] &= (e[q] > LO) & (e[q] < HI);
    }
    e
}

/// Square roots of the rotor inertias and of the weights (1 without weights) in lanes; lanes
/// with an entry that is not finite and positive are cleared in `ok` (and get roots of 1).
#[inline(always)]
fn load_roots<'a, const N: usize>(
    inst: &impl Fn(usize) -> Instance<'a>,
    ok: &mut Mask,
) -> ([V; N], [V; N]) {
    let mut rot = [splat(1.0); N];
    let mut w = [splat(1.0); N];
    // the lengths for the whole group first, as in `gather`
    let sized = |q: usize| {
        let it = inst(q);
        it.rotor.len() == N && it.w_phi.is_none_or(|w| w.len() == N)
    };
    let mut good = [true; LANES];
    if !(0..LANES).all(sized) {
        for (q, g) in good.iter_mut().enumerate() {
            *g = sized(q);
        }
    }
    for q in 0..LANES {
        let it = inst(q);
        if good[q] {
            for i in 0..N {
                rot[i][q] = it.rotor[i];
            }
            if let Some(wq) = it.w_phi {
                for i in 0..N {
                    w[i][q] = wq[i];
                }
            }
        }
    }
    // the weights' square roots only where some lane has weights (they are 1 otherwise)
    roots_checked(&mut rot, &mut good);
    if (0..LANES).any(|q| inst(q).w_phi.is_some()) {
        roots_checked(&mut w, &mut good);
    }
    for q in 0..LANES {
        ok[q] &= good[q];
    }
    (rot, w)
}

/// Square roots in place; a lane with an entry that is not finite and positive is cleared in
/// `good` (its entry becomes 1). Branch-free, so that it vectorises.
#[inline(always)]
fn roots_checked<const N: usize>(v: &mut [V; N], good: &mut Mask) {
    for vi in v.iter_mut() {
        for q in 0..LANES {
            let x = vi[q];
            // x in (0, inf) by two vector comparisons: written as (x > 0) & (x < inf), LLVM
            // turns the test into a floating-point class test done lane by lane in integer
            // registers, a sixth of an n = 2 solve (x * 0 is 0 exactly for finite x, NaN else).
            // The root for every lane, then a select (where x > 0 it is x.sqrt() itself).
            let r = x.abs().sqrt();
            let pos = (x > 0.0) & (x * 0.0 == 0.0);
            good[q] &= pos;
            vi[q] = if pos { r } else { 1.0 };
        }
    }
}

/// `v` permuted along each lane's matching: entry i of lane q is `v[matching_q[i]][q]`. Lanes
/// past `cnt` (padding) keep `fill`. One permutation of whole lanes when every lane has the
/// same matching (one pattern: the common case), else lane by lane.
#[inline(always)]
fn along_matching<'a, const N: usize>(
    inst: &impl Fn(usize) -> Instance<'a>,
    cnt: usize,
    v: &[V; N],
    fill: f64,
) -> [V; N] {
    let first = &inst(0).matching[..N];
    let shared =
        cnt == LANES && (1..LANES).all(|q| std::ptr::eq(inst(q).matching, inst(0).matching));
    if shared {
        return std::array::from_fn(|i| v[first[i]]);
    }
    let mut out = [splat(fill); N];
    for q in 0..cnt {
        let mt = &inst(q).matching[..N];
        for i in 0..N {
            out[i][q] = v[mt[i]][q];
        }
    }
    out
}

#[inline(always)]
fn group<'a, const N: usize>(
    inst: impl Fn(usize) -> Instance<'a>,
    cnt: usize,
    tol: f64,
    max_iter: u32,
    out: &mut Block,
) {
    if N == 2 {
        return two::group(inst, cnt, tol, out);
    }
    debug_assert!((1..=LANES).contains(&cnt) && N <= MAX_N);
    let mut ok = [true; LANES];
    // every plain product below stays inside [LO, HI]: the bounds of their factors (at most 2N
    // per product)
    let mut fac = Factors::NONE;

    // J^T W J: sqrt(det) = prod of its Cholesky pivots; num = sqrt(det J^T W J prod w)
    let (_, lj, _) = load_spd::<N>(|q| inst(q).jtwj, &mut ok);
    let mut num = splat(1.0);
    for i in 0..N {
        fac.mul(&mut num, &lj[i][i]);
    }
    // den = sqrt(prod I) sqrt(det M_m)
    let mut den = splat(1.0);
    let (sqrt_rot, sqrt_w) = load_roots::<N>(&inst, &mut ok);
    for i in 0..N {
        fac.mul(&mut den, &sqrt_rot[i]);
        fac.mul(&mut num, &sqrt_w[i]);
    }

    // M_m: C = diag(s)^-1 M_m diag(s)^-1, its factor diag(s)^-1 L, sqrt(det C) and diag(C^-1)
    // s_i = sqrt(M_m,ii): the roots of the checks (the diagonal of a valid M_m is positive)
    let (m, mut lc, s) = load_spd::<N>(|q| inst(q).mm, &mut ok);
    for i in 0..N {
        fac.mul(&mut den, &lc[i][i]);
    }
    // by the reciprocals of s: N divisions, not N^2 (C differs from the general path's
    // quotients in the last bit at most, within the tolerance the tests hold the two to)
    let mut rs = [splat(0.0); N];
    for i in 0..N {
        for q in 0..LANES {
            rs[i][q] = 1.0 / s[i][q];
        }
    }
    let mut c = [[splat(0.0); N]; N];
    for i in 0..N {
        for j in 0..N {
            for q in 0..LANES {
                c[i][j][q] = m[i][j][q] * (rs[i][q] * rs[j][q]);
                lc[i][j][q] *= rs[i][q];
            }
        }
    }
    let mut sqrt_det_c = splat(1.0);
    for i in 0..N {
        fac.mul(&mut sqrt_det_c, &lc[i][i]);
    }
    // diag(C^-1)_i = sum_k (L^-1)_ki^2; the start x_i = diag(C^-1)_i^{-1/2} (exact at n = 2)
    let mut rc = [splat(0.0); N];
    for i in 0..N {
        for q in 0..LANES {
            rc[i][q] = 1.0 / lc[i][i][q];
        }
    }
    let t = tri_inverse::<N, false>(&lc, &rc);
    let mut x = [splat(0.0); N];
    for i in 0..N {
        let mut d = splat(0.0);
        for k in i..N {
            for q in 0..LANES {
                d[q] += t[k][i][q] * t[k][i][q];
            }
        }
        for q in 0..LANES {
            x[i][q] = 1.0 / d[q].sqrt();
        }
    }

    // the diagonal Newton iteration, lane by lane (see `diagonal::solve`)
    let Iterated {
        l,
        done,
        it,
        gn: gn_out,
        ..
    } = iterate(&c, &mut x, &mut ok, tol, max_iter);
    // results: ratio = 2^n sqrt(det C) |det Y| / det(C + diag x); l is the factor at the final x
    let mut in_range = [true; LANES];
    fac.check(2 * N, &mut in_range);
    let e = exp_g(&l, &x, &mut in_range);
    let two_n = (N as f64).exp2();
    let mut ratio = splat(0.0);
    let mut bound = splat(0.0);
    for q in 0..LANES {
        ok[q] &= done[q] & in_range[q];
        ratio[q] = two_n * sqrt_det_c[q] * e[q];
        // bound = sqrt(det J^T W J prod w) / (2^n sqrt(prod I) sqrt(det M_m))
        bound[q] = num[q] / den[q] / two_n;
    }
    let res = Settled {
        ok,
        ratio,
        bound,
        gn: gn_out,
        iterations: it,
    };
    res.write(&inst, cnt, &x, &s, &sqrt_rot, out);
}

/// One mechanism for `diagonal_fn`: its correlation matrix C (n x n, symmetric) and diag(C^-1).
pub struct DiagInput<'a> {
    pub c: &'a [f64],
    pub cinv_diag: &'a [f64],
}

/// The diagonal optimum x (first n entries) of one `DiagInput`; meaningful only if `ok`.
#[derive(Clone, Copy, Debug)]
pub struct DiagLane {
    pub ok: bool,
    pub x: [f64; MAX_N],
    /// G at x; NaN where the start was already optimal (as `diagonal::solve` reports it)
    pub f: f64,
    pub iterations: u32,
    pub grad_norm: f64,
}

impl Default for DiagLane {
    fn default() -> Self {
        DiagLane {
            ok: false,
            x: [0.0; MAX_N],
            f: f64::NAN,
            iterations: 0,
            grad_norm: f64::NAN,
        }
    }
}

/// Solves 1..=LANES `DiagInput`s into `out`.
pub type DiagFn = fn(&[DiagInput], f64, u32, &mut [DiagLane]);

/// The diagonal optimum in lanes, or `None` outside the fixed sizes: the iteration of the lane
/// kernel, started from C. Once the start of every general-pattern solve, computed for eight
/// mechanisms at once by the lockstep solver; now the scalar path's diagonal optimum for matching
/// patterns (`single::plan`), one mechanism at a time. Built for the baseline instruction set only;
/// a lane not settled here (`ok` false) is solved by `diagonal::solve`.
pub fn diagonal_fn(n: usize) -> Option<DiagFn> {
    match n {
        1 => Some(diagonal_group::<1>),
        2 => Some(diagonal_group::<2>),
        3 => Some(diagonal_group::<3>),
        4 => Some(diagonal_group::<4>),
        5 => Some(diagonal_group::<5>),
        6 => Some(diagonal_group::<6>),
        7 => Some(diagonal_group::<7>),
        8 => Some(diagonal_group::<8>),
        _ => None,
    }
}

fn diagonal_group<const N: usize>(
    ins: &[DiagInput],
    tol: f64,
    max_iter: u32,
    out: &mut [DiagLane],
) {
    let cnt = ins.len();
    debug_assert!((1..=LANES).contains(&cnt) && out.len() >= cnt && N <= MAX_N);
    let mut c = [[splat(0.0); N]; N];
    let mut x = [splat(0.0); N];
    let mut ok = [true; LANES];
    for q in 0..LANES {
        let d = &ins[q.min(cnt - 1)];
        ok[q] = d.c.len() == N * N && d.cinv_diag.len() == N;
        if !ok[q] {
            continue;
        }
        for i in 0..N {
            for j in 0..N {
                c[i][j][q] = d.c[i * N + j];
            }
            x[i][q] = 1.0 / d.cinv_diag[i].sqrt();
        }
    }
    let r = iterate(&c, &mut x, &mut ok, tol, max_iter);
    for q in 0..cnt {
        let o = &mut out[q];
        o.ok = ok[q] && r.done[q];
        for i in 0..N {
            o.x[i] = x[i][q];
        }
        // G as `diagonal::solve` reports it: NaN where the start was already optimal (ex is NaN)
        o.f = r.ex[q].ln();
        o.iterations = r.it[q];
        o.grad_norm = r.gn[q];
    }
}

/// How the lane iteration left each lane.
struct Iterated<const N: usize> {
    /// the factor of C + diag(x) at the final x
    l: Fac<N>,
    /// converged (`ok` is cleared for a lane the general path must judge)
    done: Mask,
    it: [u32; LANES],
    /// the infinity norm of the gradient in y = sqrt(x), for converged lanes
    gn: V,
    /// exp G at the final x where a line search ran; NaN where the start converged
    ex: V,
}

/// The diagonal Newton iteration of `diagonal::solve`, lane by lane, from `x` (overwritten with
/// the result) on the correlation matrices `c`; lanes not `ok` on entry stay idle. Two
/// differences, both for speed: the factors are L D L^T (no square roots), and the line search
/// tests a ratio of exp G values instead of G (no logarithm per trial; see there).
#[inline(always)]
fn iterate<const N: usize>(
    c: &Sq<N>,
    x_io: &mut [V; N],
    ok_io: &mut Mask,
    tol: f64,
    max_iter: u32,
) -> Iterated<N> {
    let mut x = *x_io;
    let mut ok = *ok_io;
    let mut active = ok;
    let mut l = factor(c, &x, &mut active);
    for q in 0..LANES {
        ok[q] &= active[q];
    }
    let mut ex = splat(f64::NAN);
    let mut it = [0u32; LANES];
    let mut tiny = [0u8; LANES];
    let mut done = [false; LANES];
    let mut gn_out = splat(0.0);
    let mut p = [splat(0.0); N];
    let mut g = [splat(0.0); N];
    let mut xt = x;
    while active.iter().any(|&a| a) {
        // the factor of C + diag(x) is current here
        let pm = inverse_from_ldl(&l);
        let mut rel = splat(0.0);
        // 1 / (2 x): the gradient's first term; it also scales the Hessian's diagonal and u = t p / x
        let mut hx = [splat(0.0); N];
        for i in 0..N {
            for q in 0..LANES {
                hx[i][q] = 0.5 / x[i][q];
                g[i][q] = hx[i][q] - pm[i][i][q];
                rel[q] = rel[q].max((x[i][q] * g[i][q]).abs());
            }
        }
        // the gradient norm in y = sqrt(x), only for a lane that stops (square roots are dear)
        let gn = |q: usize, x: &[V; N], g: &[V; N]| {
            (0..N).fold(0.0f64, |m, i| m.max((2.0 * x[i][q].sqrt() * g[i][q]).abs()))
        };
        for q in 0..LANES {
            if !active[q] {
                continue;
            }
            if rel[q] <= tol {
                done[q] = true;
                active[q] = false;
                gn_out[q] = gn(q, &x, &g);
            } else if it[q] >= max_iter {
                ok[q] = false; // the general path reports MAX_ITER
                active[q] = false;
            } else {
                it[q] += 1;
            }
        }
        if !active.iter().any(|&a| a) {
            break;
        }
        // Newton in u = log x, written in x (see `diagonal::solve`): the negated Hessian of G in
        // u, scaled by X^-1 on both sides, is diag(P_ii / x_i) - P o P, positive definite by the
        // strict concavity in u; a lane whose factorisation says otherwise (roundoff) needs the
        // damped step of the general path
        let mut nh = [[splat(0.0); N]; N];
        for i in 0..N {
            for j in 0..N {
                for q in 0..LANES {
                    let pij = pm[i][j][q];
                    nh[i][j][q] = -pij * pij + if i == j { 2.0 * (hx[i][q] * pij) } else { 0.0 };
                }
            }
        }
        let mut hok = [true; LANES];
        let r = ldl_fac(&nh, 1e-14, &mut hok);
        for q in 0..LANES {
            if active[q] && !hok[q] {
                ok[q] = false;
                active[q] = false;
            }
        }
        // p = (-H)^{-1} g = L^{-T} D^{-1} L^{-1} g
        for i in 0..N {
            let mut acc = g[i];
            for k in 0..i {
                for q in 0..LANES {
                    acc[q] -= r.l[i][k][q] * p[k][q];
                }
            }
            p[i] = acc;
        }
        for i in 0..N {
            for q in 0..LANES {
                p[i][q] *= r.r[i][q];
            }
        }
        for i in (0..N).rev() {
            let mut acc = p[i];
            for k in i + 1..N {
                for q in 0..LANES {
                    acc[q] -= r.l[k][i][q] * p[k][q];
                }
            }
            p[i] = acc;
        }
        let mut dd = splat(0.0);
        for i in 0..N {
            for q in 0..LANES {
                dd[q] += g[i][q] * p[i][q];
            }
        }
        // exp G at x once a line search runs, from the factor at x (later searches start where
        // an accepted step left it). The searches compare exp G values (products), not G: no
        // logarithm per trial.
        let mut need = [false; LANES];
        for q in 0..LANES {
            need[q] = active[q] && ex[q].is_nan();
        }
        if need.iter().any(|&b| b) {
            let mut vok = [true; LANES];
            let e = exp_g(&l, &x, &mut vok);
            for q in 0..LANES {
                if need[q] && !vok[q] {
                    ok[q] = false;
                    active[q] = false;
                    need[q] = false;
                }
                if need[q] {
                    ex[q] = e[q];
                }
            }
        }
        // |G| to within ln 2, from the binary exponent of exp G (a normal number, by the range
        // checks): it only scales the rounding tests below, so no logarithm is needed for it
        let mut gmag = splat(0.0);
        for q in 0..LANES {
            let k = ((ex[q].to_bits() >> 52) & 0x7ff) as i64 - 1023;
            gmag[q] = (k as f64).abs() * std::f64::consts::LN_2;
        }
        // remaining gain below the rounding of G twice in a row: converged to machine precision
        let mut tstep = splat(1.0);
        let mut noise = splat(0.0);
        for q in 0..LANES {
            if !active[q] {
                continue;
            }
            if dd[q] <= 8.0 * f64::EPSILON * (1.0 + gmag[q]) {
                tiny[q] += 1;
                if tiny[q] >= 2 {
                    done[q] = true;
                    active[q] = false;
                    gn_out[q] = gn(q, &x, &g);
                    continue;
                }
            } else {
                tiny[q] = 0;
            }
            noise[q] = 1e-14 * (1.0 + gmag[q]);
        }
        // Armijo search, each lane on its own step length; lanes not searching stay at x
        let mut searching = active;
        for _ in 0..50 {
            if !searching.iter().any(|&b| b) {
                break;
            }
            // along x (1 + u + u^2 / 2), u = t p / x: exp(u) to second order, positive for
            // every u (no fraction-to-the-boundary rule), and the step of Newton in log x
            for i in 0..N {
                for q in 0..LANES {
                    let u = 2.0 * (tstep[q] * p[i][q]) * hx[i][q];
                    let v = x[i][q] * (1.0 + u * (1.0 + 0.5 * u));
                    xt[i][q] = if searching[q] { v } else { x[i][q] };
                }
            }
            // a failed factor (roundoff; every trial x is positive): a shorter step; outside the
            // plain range: the general path
            let mut fok = [true; LANES];
            let lt = factor(c, &xt, &mut fok);
            let mut rok = fok;
            let e = exp_g(&lt, &xt, &mut rok);
            let mut need = [false; LANES];
            for q in 0..LANES {
                if searching[q] && fok[q] && !rok[q] {
                    ok[q] = false;
                    active[q] = false;
                    searching[q] = false;
                }
                need[q] = searching[q] && fok[q];
            }
            // Armijo's G_t >= G + 1e-4 t g.p, through rho = exp(G_t - G) and ln rho >= 1 - 1/rho:
            // accepted where rho (1 - 1e-4 t g.p) >= 1, a sufficient decrease that is stricter
            // only at second order in the gain; the noise test G_t >= G - noise likewise as
            // rho (1 + noise) >= 1
            let mut acc = [false; LANES];
            for q in 0..LANES {
                if !searching[q] {
                    continue;
                }
                let td = tstep[q] * dd[q];
                let good = need[q]
                    && if td < noise[q] {
                        e[q] * (1.0 + noise[q]) >= ex[q]
                    } else {
                        e[q] * (1.0 - 1e-4 * td) >= ex[q]
                    };
                if good {
                    acc[q] = true;
                    searching[q] = false;
                    ex[q] = e[q];
                } else {
                    tstep[q] *= 0.5;
                }
            }
            // selects, not conditional stores: they vectorise
            for i in 0..N {
                for q in 0..LANES {
                    x[i][q] = if acc[q] { xt[i][q] } else { x[i][q] };
                }
                for j in 0..=i {
                    for q in 0..LANES {
                        l.l[i][j][q] = if acc[q] { lt.l[i][j][q] } else { l.l[i][j][q] };
                    }
                }
                for q in 0..LANES {
                    l.r[i][q] = if acc[q] { lt.r[i][q] } else { l.r[i][q] };
                }
            }
        }
        for q in 0..LANES {
            if searching[q] {
                // a stalled search: the general path judges it
                ok[q] = false;
                active[q] = false;
            }
        }
    }

    *x_io = x;
    *ok_io = ok;
    Iterated {
        l,
        done,
        it,
        gn: gn_out,
        ex,
    }
}

/// What the n >= 3 kernel hands back per lane, before it is written into the `Block`.
struct Settled {
    /// the lane is settled here (else the general path takes it)
    ok: Mask,
    ratio: V,
    bound: V,
    gn: V,
    iterations: [u32; LANES],
}

impl Settled {
    /// Every lane into `out`: A's entries s_i sqrt(x_i) / sqrt(I_sigma(i)), M_r = diag(s_i^2 x_i),
    /// the scalars; a lane whose A.C. or bound leaves [LO, HI] is not `ok`. Lanes past `cnt`
    /// (padding) are computed on placeholders and never read.
    #[inline(always)]
    fn write<'a, const N: usize>(
        &self,
        inst: &impl Fn(usize) -> Instance<'a>,
        cnt: usize,
        x: &[V; N],
        s: &[V; N],
        sqrt_rot: &[V; N],
        out: &mut Block,
    ) {
        let mut ac = splat(0.0);
        let mut good = [false; LANES];
        for q in 0..LANES {
            let (r, b) = (self.ratio[q], self.bound[q]);
            ac[q] = r * b;
            good[q] = self.ok[q] & (r > LO) & (b > LO) & (b < HI) & (ac[q] > LO) & (ac[q] < HI);
        }
        // A's entries in lanes (the square roots and divisions vectorise): sqrt(I) gathered along
        // each lane's matching first
        let rot_m = along_matching(inst, cnt, sqrt_rot, 1.0);
        for i in 0..N {
            for q in 0..LANES {
                out.entries[i][q] = s[i][q] * x[i][q].sqrt() / rot_m[i][q];
                out.m_r_diag[i][q] = s[i][q] * s[i][q] * x[i][q];
            }
        }
        out.log_ac = crate::fdlog::ln_lanes(&ac);
        out.ok = good;
        out.ac = ac;
        out.bound = self.bound;
        out.ratio = self.ratio;
        out.grad_norm = self.gn;
        out.iterations = self.iterations;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::broadcast::Operand;
    use crate::optimize::single::{self, ScaledMech, SolveWork};
    use crate::optimize::{scaled_mech_into, structure, unscale};
    use nalgebra::{DMatrix, Dyn};

    struct Rng(u64);
    impl Rng {
        fn unit(&mut self) -> f64 {
            let mut lcg = crate::test_rng::Lcg(self.0);
            let u = lcg.unit();
            self.0 = lcg.0;
            u
        }
        fn spd(&mut self, n: usize, scale: f64) -> Vec<f64> {
            let g: Vec<f64> = (0..n * n).map(|_| self.unit() - 0.5).collect();
            let d: Vec<f64> = (0..n).map(|_| (3.0 * self.unit() - 1.5).exp()).collect();
            let mut m = vec![0.0; n * n];
            for i in 0..n {
                for j in 0..n {
                    let mut s = if i == j { 0.1 * n as f64 } else { 0.0 };
                    for k in 0..n {
                        s += g[i * n + k] * g[j * n + k];
                    }
                    m[i * n + j] = s * d[i] * d[j] * scale;
                }
            }
            m
        }
    }

    struct Owned {
        mm: Vec<f64>,
        j: Vec<f64>,
        rot: Vec<f64>,
        w: Option<Vec<f64>>,
        sigma: Vec<usize>,
    }

    fn random(rng: &mut Rng, n: usize) -> Owned {
        let scale = (20.0 * rng.unit() - 10.0).exp();
        let mut sigma: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let k = (rng.unit() * (i + 1) as f64) as usize;
            sigma.swap(i, k.min(i));
        }
        Owned {
            mm: rng.spd(n, scale),
            j: rng.spd(n, 300.0),
            rot: (0..n).map(|_| (8.0 * rng.unit() - 10.0).exp()).collect(),
            w: if rng.unit() < 0.5 {
                Some((0..n).map(|_| 0.5 + rng.unit()).collect())
            } else {
                None
            },
            sigma,
        }
    }

    fn inst(o: &Owned) -> Instance<'_> {
        Instance {
            mm: &o.mm,
            jtwj: &o.j,
            rotor: &o.rot,
            w_phi: o.w.as_deref(),
            matching: &o.sigma,
        }
    }

    /// Full (A, M_r) of a lane result.
    fn full(r: &LaneOut, o: &Owned) -> (Vec<f64>, Vec<f64>) {
        let n = o.sigma.len();
        let (mut a, mut mr) = (vec![0.0; n * n], vec![0.0; n * n]);
        r.write_matrices(&o.sigma, &mut a, &mut mr);
        (a, mr)
    }

    fn run(n: usize, cases: &[&Owned]) -> Vec<LaneOut> {
        let insts: Vec<Instance> = cases.iter().map(|o| inst(o)).collect();
        let mut out = Block::EMPTY;
        group_fn(n).unwrap()(&insts, 1e-12, 100, &mut out);
        (0..insts.len()).map(|q| out.lane(q)).collect()
    }

    fn dm(v: &[f64], n: usize) -> DMatrix<f64> {
        DMatrix::from_row_slice(n, n, v)
    }

    /// Eq. (14) straight from the definition: sqrt(det J^T W J prod w) |det A| / det(M_m + A D A^T).
    fn ac_direct(o: &Owned, a: &DMatrix<f64>) -> f64 {
        let n = o.rot.len();
        let d = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(o.rot.clone()));
        let m = dm(&o.mm, n) + a * d * a.transpose();
        let pw: f64 = o.w.as_ref().map_or(1.0, |w| w.iter().product());
        (dm(&o.j, n).determinant() * pw).sqrt() * a.determinant().abs() / m.determinant()
    }

    #[test]
    fn optimal_by_the_stationarity_condition_and_eq14() {
        let mut rng = Rng(7);
        for n in 1..=MAX_N {
            for _ in 0..40 {
                let cases: Vec<Owned> = (0..LANES).map(|_| random(&mut rng, n)).collect();
                let out = run(n, &cases.iter().collect::<Vec<_>>());
                for (o, r) in cases.iter().zip(&out) {
                    assert!(r.ok, "n = {n}: valid instance not solved on the lane path");
                    let (ra, rmr) = full(r, o);
                    let a = dm(&ra, n);
                    // exactly one positive entry per row, in the matched column
                    for i in 0..n {
                        for j in 0..n {
                            assert_eq!(a[(i, j)] > 0.0, j == o.sigma[i]);
                        }
                    }
                    // the optimum of the concave problem in log x: a_i^2 I_sigma(i) (M^-1)_ii = 1/2
                    let d = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(o.rot.clone()));
                    let m = dm(&o.mm, n) + &a * &d * a.transpose();
                    let minv = m.clone().try_inverse().unwrap();
                    for i in 0..n {
                        let j = o.sigma[i];
                        let r_i = a[(i, j)].powi(2) * o.rot[j] * minv[(i, i)];
                        assert!((r_i - 0.5).abs() < 1e-9, "n = {n}: stationarity {r_i}");
                    }
                    let mr = dm(&rmr, n);
                    assert!((&mr - &a * &d * a.transpose()).norm() <= 1e-12 * mr.norm());
                    let ac = ac_direct(o, &a);
                    assert!(
                        (r.scalars[0] / ac - 1.0).abs() < 1e-10,
                        "ac {} vs {ac}",
                        r.scalars[0]
                    );
                    assert!(
                        (r.scalars[1] - r.scalars[0].ln()).abs()
                            <= 1e-15 * (1.0 + r.scalars[1].abs())
                    );
                    let pw: f64 = o.w.as_ref().map_or(1.0, |w| w.iter().product());
                    let pi: f64 = o.rot.iter().product();
                    let bound =
                        (dm(&o.j, n).determinant() * pw / (pi * dm(&o.mm, n).determinant())).sqrt()
                            / (n as f64).exp2();
                    assert!((r.scalars[2] / bound - 1.0).abs() < 1e-10);
                    assert!((r.scalars[3] - r.scalars[0] / r.scalars[2]).abs() < 1e-12);
                    assert!(r.scalars[3] <= 1.0 + 1e-12);
                }
            }
        }
    }

    #[test]
    fn roots_checked_accepts_exactly_the_finite_positive_entries() {
        // the special values against the definition: x in (0, inf) gets x.sqrt(), else 1 and the
        // lane is cleared
        let specials = [
            0.0,
            -0.0,
            f64::MIN_POSITIVE / 4.0,
            f64::MIN_POSITIVE,
            1.0,
            f64::MAX,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            -1.0,
            -f64::MIN_POSITIVE / 4.0,
            2.5e-300,
        ];
        for start in 0..specials.len() {
            let mut v = [[0.0; LANES]; 2];
            for (k, slot) in v.iter_mut().flatten().enumerate() {
                *slot = specials[(start + k) % specials.len()];
            }
            let before = v;
            let mut good = [true; LANES];
            roots_checked(&mut v, &mut good);
            for q in 0..LANES {
                let ok = (0..2).all(|i| before[i][q] > 0.0 && before[i][q].is_finite());
                assert_eq!(good[q], ok, "lane {q}: {:?}", [before[0][q], before[1][q]]);
                for i in 0..2 {
                    let x = before[i][q];
                    let want = if x > 0.0 && x.is_finite() {
                        x.sqrt()
                    } else {
                        1.0
                    };
                    assert_eq!(v[i][q].to_bits(), want.to_bits(), "x = {x:e}");
                }
            }
        }
    }

    #[test]
    fn every_instruction_set_gives_the_same_bits() {
        let mut rng = Rng(13);
        // n = 2 has its own kernel (`two`)
        let c2: Vec<Owned> = (0..LANES).map(|_| random(&mut rng, 2)).collect();
        let c5: Vec<Owned> = (0..LANES).map(|_| random(&mut rng, 5)).collect();
        let (mut p2, mut p5) = (Block::EMPTY, Block::EMPTY);
        slice_plain::<2>(
            &c2.iter().map(inst).collect::<Vec<_>>(),
            1e-12,
            100,
            &mut p2,
        );
        slice_plain::<5>(
            &c5.iter().map(inst).collect::<Vec<_>>(),
            1e-12,
            100,
            &mut p5,
        );
        let plain: Vec<LaneOut> = (0..LANES)
            .map(|q| p2.lane(q))
            .chain((0..LANES).map(|q| p5.lane(q)))
            .collect();
        let mut fast = run(2, &c2.iter().collect::<Vec<_>>());
        fast.extend(run(5, &c5.iter().collect::<Vec<_>>()));
        for (p, f) in plain.iter().zip(&fast) {
            assert!(p.ok && f.ok);
            assert_eq!(p.entries.map(f64::to_bits), f.entries.map(f64::to_bits));
            assert_eq!(p.m_r_diag.map(f64::to_bits), f.m_r_diag.map(f64::to_bits));
            assert_eq!(p.scalars.map(f64::to_bits), f.scalars.map(f64::to_bits));
        }
    }

    /// One build's run kernel (`run_plain`, `run_avx2`) at the test's sizes.
    macro_rules! run_kernel_for {
        ($build:ident, $n:expr) => {
            match $n {
                2 => $build::<2> as RunFn,
                3 => $build::<3>,
                5 => $build::<5>,
                _ => unreachable!("the test's sizes"),
            }
        };
    }

    #[test]
    fn a_run_gives_the_bits_of_its_instances() {
        // a run reads its instances from the operands: stacked ones at first + q, one-item ones
        // at 0; the slice kernel on the same instances is the reference
        let mut rng = Rng(17);
        for n in [2, 3, 5] {
            let cases: Vec<Owned> = (0..11).map(|_| random(&mut rng, n)).collect();
            let one = random(&mut rng, n);
            let stack = |f: &dyn Fn(&Owned) -> &[f64]| -> Vec<f64> {
                cases.iter().flat_map(|o| f(o).to_vec()).collect()
            };
            let (mm, rot, w) = (stack(&|o| &o.mm), stack(&|o| &o.rot), vec![0.75; 11 * n]);
            let op = |name, data: &'static [f64], count: usize, len| {
                Operand::new(name, data, vec![count], len).unwrap()
            };
            let leak = |v: Vec<f64>| -> &'static [f64] { Vec::leak(v) };
            let mm = op("Mm", leak(mm), 11, n * n);
            let jtwj = op("JtWJ", leak(one.j.clone()), 1, n * n);
            let rotor = op("rotor_inertia", leak(rot), 11, n);
            let w_phi = op("w_phi", leak(w), 11, n);
            for with_w in [false, true] {
                for (first, cnt) in [(0, LANES), (3, LANES), (8, 3), (10, 1)] {
                    let follows = [true, false, true, false, true, false];
                    let (ops, w) = ([&mm, &jtwj, &rotor], with_w.then_some(&w_phi));
                    let run = Run::new(ops, w, follows, first, &one.sigma).unwrap();
                    assert_eq!(run.available(), (11 - first).min(LANES));
                    let insts: Vec<Instance> = (0..cnt).map(|q| run.instance(q)).collect();
                    // the instances are those of the cases (a check of `instance` itself)
                    for (q, t) in insts.iter().enumerate() {
                        assert_eq!(t.mm, &cases[first + q].mm[..]);
                        assert_eq!(t.rotor, &cases[first + q].rot[..]);
                        assert_eq!(t.jtwj, &one.j[..]);
                    }
                    let mut by_slice = Block::EMPTY;
                    group_fn(n).unwrap()(&insts, 1e-12, 100, &mut by_slice);
                    // the run kernel this CPU gets, and the plain build's (and AVX2's where the
                    // CPU has it, as it would on a machine without AVX-512)
                    let mut kernels: Vec<RunFn> =
                        vec![run_fn(n).unwrap(), run_kernel_for!(run_plain, n)];
                    #[cfg(target_arch = "x86_64")]
                    if std::is_x86_feature_detected!("avx2") {
                        kernels.push(run_kernel_for!(run_avx2, n));
                    }
                    for rf in kernels {
                        let mut by_run = Block::EMPTY;
                        rf(&run, cnt, 1e-12, 100, &mut by_run);
                        for q in 0..cnt {
                            let (a, b) = (by_slice.lane(q), by_run.lane(q));
                            assert!(a.ok, "n {n}, lane {q}");
                            assert_eq!(a.ok, b.ok);
                            assert_eq!(a.entries.map(f64::to_bits), b.entries.map(f64::to_bits));
                            assert_eq!(a.m_r_diag.map(f64::to_bits), b.m_r_diag.map(f64::to_bits));
                            assert_eq!(a.scalars.map(f64::to_bits), b.scalars.map(f64::to_bits));
                            assert_eq!(a.iterations, b.iterations);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_run_only_where_its_operands_hold_its_items() {
        let data: &'static [f64] = Vec::leak(vec![1.0; 3 * 4]);
        let three = Operand::new("Mm", data, vec![3], 4).unwrap();
        let one = Operand::new("JtWJ", &data[..4], vec![1], 4).unwrap();
        let none = Operand::new("w_phi", &data[..0], vec![0], 4).unwrap();
        let f = [true, false, true, false, true, false];
        let sigma = [0, 1];
        assert_eq!(
            Run::new([&three, &one, &three], None, f, 2, &sigma)
                .unwrap()
                .available(),
            1
        );
        assert!(Run::new([&three, &one, &three], None, f, 3, &sigma).is_none());
        assert!(Run::new([&three, &one, &three], Some(&none), f, 0, &sigma).is_none());
        assert!(Run::new([&three, &none, &three], None, f, 0, &sigma).is_none());
        // `at` moves along the same operands and ends where they do
        let from = Run::new([&three, &one, &three], None, f, 0, &sigma).unwrap();
        assert_eq!(from.available(), 3);
        assert_eq!(from.at(2).unwrap().available(), 1);
        assert!(from.at(3).is_none());
        // no operand following the batch: every run holds a full group
        let all = [false; MAX_OPERANDS];
        let one_item = Run::new([&one, &one, &one], None, all, 0, &sigma).unwrap();
        assert_eq!(one_item.at(1000).unwrap().available(), LANES);
        let run = Run::new([&three, &one, &three], None, f, 1, &sigma).unwrap();
        let mut block = Block::EMPTY;
        let too_many =
            std::panic::catch_unwind(move || run_fn(2).unwrap()(&run, 3, 1e-12, 9, &mut block));
        assert!(
            too_many.is_err(),
            "a run kernel must refuse more instances than the run holds"
        );
    }

    #[test]
    fn agrees_with_the_general_path() {
        let mut rng = Rng(11);
        for n in 1..=MAX_N {
            for _ in 0..30 {
                let o = random(&mut rng, n);
                let r = &run(n, &[&o])[0];
                assert!(r.ok);
                let (ra, _) = full(r, &o);
                let op = Operand::new("Mm", &o.mm, vec![], n * n).unwrap();
                let mut mech = ScaledMech::new(Dyn(n), n);
                scaled_mech_into(Dyn(n), &op, 0, &mut mech).unwrap();
                let mut pat = vec![0.0; n * n];
                for i in 0..n {
                    pat[i * n + o.sigma[i]] = 1.0;
                }
                let info = structure::analyse("pattern", &pat, n).unwrap();
                let mut w = SolveWork::new(Dyn(n), n);
                let solved = single::solve(&mech, &info, 1e-12, 100, &mut w);
                assert_eq!(solved.stop, crate::optimize::newton::Stop::Converged);
                let sqrt_rot: Vec<f64> = o.rot.iter().map(|v| v.sqrt()).collect();
                let (mut a, mut mr) = (vec![0.0; n * n], vec![0.0; n * n]);
                unscale(&w.y, &mech.s, &sqrt_rot, &mut a, &mut mr);
                for k in 0..n * n {
                    assert!(
                        (a[k] - ra[k]).abs() <= 1e-12 * a[k].abs(),
                        "n = {n}, entry {k}: general {} lanes {}",
                        a[k],
                        ra[k]
                    );
                }
            }
        }
    }

    #[test]
    fn a_lane_depends_only_on_its_own_instance() {
        let mut rng = Rng(3);
        for n in [2, 3, 6] {
            let cases: Vec<Owned> = (0..LANES).map(|_| random(&mut rng, n)).collect();
            let all = run(n, &cases.iter().collect::<Vec<_>>());
            // alone, and in a different position among others
            for (k, o) in cases.iter().enumerate() {
                let alone = &run(n, &[o])[0];
                let mut rev: Vec<&Owned> = cases.iter().rev().collect();
                rev.truncate(LANES - k);
                let moved = run(n, &rev);
                let other = moved.last().unwrap();
                for r in [alone, other] {
                    assert_eq!(
                        r.entries.map(f64::to_bits),
                        all[k].entries.map(f64::to_bits)
                    );
                    assert_eq!(
                        r.scalars.map(f64::to_bits),
                        all[k].scalars.map(f64::to_bits)
                    );
                    assert_eq!(r.iterations, all[k].iterations);
                }
            }
        }
    }

    #[test]
    fn bad_lanes_are_left_to_the_general_path_without_disturbing_the_others() {
        let mut rng = Rng(5);
        let n = 3;
        let good: Vec<Owned> = (0..LANES).map(|_| random(&mut rng, n)).collect();
        let reference = run(n, &good.iter().collect::<Vec<_>>());
        let spoil: [fn(&mut Owned); 6] = [
            |o| o.mm[4] = -1.0,            // not positive definite
            |o| o.mm[1] += 1e-3 * o.mm[0], // asymmetric
            |o| o.j[0] = f64::NAN,         // non-finite
            |o| o.rot[2] = 0.0,            // rotor inertia not positive
            |o| o.w = Some(vec![1.0, -1.0, 1.0]),
            |o| o.mm.iter_mut().for_each(|v| *v *= 1e250), // products beyond the plain range
        ];
        for (s, f) in spoil.iter().enumerate() {
            let mut rng = Rng(5);
            let mut cases: Vec<Owned> = (0..LANES).map(|_| random(&mut rng, n)).collect();
            f(&mut cases[s]);
            let out = run(n, &cases.iter().collect::<Vec<_>>());
            for q in 0..LANES {
                if q == s {
                    assert!(!out[q].ok, "spoiled lane {s} reported ok");
                } else {
                    assert!(out[q].ok);
                    assert_eq!(out[q].entries, reference[q].entries);
                }
            }
        }
    }

    /// The n = 2 kernel tests symmetry and definiteness in its own arithmetic (squares, 2 x 2
    /// determinants): near either threshold a lane it keeps must be one the general path's checks
    /// (`spd_item_nolog`) accept, and one they reject must never be kept; well inside, lanes are
    /// kept (else the test would pass with a kernel that keeps nothing).
    #[test]
    fn two_dof_checks_never_keep_what_the_general_path_rejects() {
        use crate::mechanism::{spd_item_nolog, SPD_FLOOR, SYM_RTOL};
        let mut rng = Rng(17);
        let (mut kept, mut rejected) = (0, 0);
        for round in 0..400 {
            let cases: Vec<Owned> = (0..LANES)
                .map(|q| {
                    let mut o = random(&mut rng, 2);
                    // which operand to push to a threshold, and how far
                    let f = 0.5 + rng.unit();
                    let m = if (round + q) % 2 == 0 {
                        &mut o.j
                    } else {
                        &mut o.mm
                    };
                    let scale = (m[0] * m[3]).sqrt();
                    match q % 4 {
                        // asymmetry of f times the tolerance
                        0 => m[1] = m[2] + f * SYM_RTOL * scale,
                        // det / (m00 m11) = f times 10^k SPD_FLOOR, k = 0..3
                        1 => {
                            let k = 10f64.powi((round % 4) as i32);
                            let r = (1.0 - f * k * SPD_FLOOR).sqrt();
                            let sign = if rng.unit() < 0.5 { -1.0 } else { 1.0 };
                            m[1] = sign * r * scale;
                            m[2] = m[1];
                        }
                        // both
                        2 => {
                            let r = (1.0 - f * 100.0 * SPD_FLOOR).sqrt();
                            m[1] = r * scale;
                            m[2] = m[1] * (1.0 + f * SYM_RTOL / r);
                        }
                        _ => {}
                    }
                    o
                })
                .collect();
            let out = run(2, &cases.iter().collect::<Vec<_>>());
            for (o, r) in cases.iter().zip(&out) {
                let general = [&o.j, &o.mm].iter().all(|m| {
                    let op = Operand::new("M", m, vec![], 4).unwrap();
                    spd_item_nolog(Dyn(2), &op, 0).is_ok()
                });
                if r.ok {
                    assert!(
                        general,
                        "kept a lane the general path rejects: {:?} {:?}",
                        o.j, o.mm
                    );
                    kept += 1;
                } else if !general {
                    rejected += 1;
                }
            }
        }
        // both outcomes occur near the thresholds, and the untouched lanes are all kept
        assert!(
            kept > 1000 && rejected > 300,
            "kept {kept}, rejected {rejected}"
        );
    }
}
