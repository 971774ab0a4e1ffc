//! One instance: a scaled mechanism (correlation matrix C) and a pattern -> the optimal Y.
//!
//! Starting points, best first:
//! - the pattern contains a full triangle after reordering: the reverse-Cholesky factor of the
//!   reordered C (eq. 54 generalised to n) attains Y Y^T = C, the bound, exactly;
//! - one free entry per row and column: the concave diagonal problem (`diagonal`), global;
//! - a 3 x 3 cyclic band after reordering (`cycle3`): where Y Y^T = C has a solution on it, that
//!   solution; elsewhere the factor of the nearest point of the band's Y Y^T, on the fold where
//!   the maxima lie. The starts below follow only if its run misses the bound (inside) or does
//!   not converge (outside);
//! - two blocks (no free entry joins them), each with a full triangle (`PatternInfo::split`;
//!   one block 1 x 1: an entry alone in its row and column): the optimum in closed form
//!   (`split_factor`); the starts below follow only if its run does not converge;
//! - otherwise: along each of a few perfect matchings m, the reverse-Cholesky factor of C in an
//!   ordering whose triangle has m on its diagonal, restricted to the pattern; Newton runs from
//!   each and the best is kept.

use nalgebra::{allocator::Allocator, DefaultAllocator};

use crate::linalg::{cholesky_into, spd_inverse_from_chol, Mat, Scaled, Size};

use super::band::BandCycle;
use super::band_scaling;
use super::cycle3;
use super::diagonal::{self, DiagOutcome};
use super::matching::{self, DiagInput, DiagLane};
use super::newton::{
    maximize, neg_definite, Beat, NewtonWork, Outcome, Smooth, Stop, BAND_PRUNE_RTOL, PRUNE_RTOL,
};
use super::objective::{self, fill_y, YWork};
use super::structure::PatternInfo;

/// The mechanism in scaled form, computed once per M_m item (and reused in place).
pub struct ScaledMech<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    /// s_i = sqrt(M_m,ii)
    pub s: Vec<f64>,
    /// prod(s_i), and det C, as scaled numbers
    pub prod_s: Scaled,
    pub det_c: Scaled,
    /// C = diag(s)^-1 M_m diag(s)^-1
    pub c: Mat<D>,
    /// Cholesky factor of C (lower)
    pub lc: Mat<D>,
}

impl<D: Size> ScaledMech<D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub fn new(d: D, n: usize) -> Self {
        ScaledMech {
            s: vec![0.0; n],
            prod_s: Scaled::ONE,
            det_c: Scaled::ONE,
            c: crate::linalg::zeros(d),
            lc: crate::linalg::zeros(d),
        }
    }

    /// A copy of another instance's scaled mechanism (same n), without allocating.
    pub fn copy_from(&mut self, o: &Self) {
        self.s.copy_from_slice(&o.s);
        self.prod_s = o.prod_s;
        self.det_c = o.det_c;
        self.c.copy_from(&o.c);
        self.lc.copy_from(&o.lc);
    }
}

pub struct SolveWork<D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub yw: YWork<D>,
    pub nw: NewtonWork,
    pub best: Vec<f64>,
    /// the Hessian at `best` (row-major nv x nv), for the uniqueness test once the solve ends
    best_h: Vec<f64>,
    /// Y^{-1} at `best`, against which later runs are pruned (`newton::near_best`), computed when
    /// a run first asks for it; `zinv_ok`: `None` until then for this best, else whether Y was
    /// invertible
    zinv: Mat<D>,
    zinv_ok: Option<bool>,
    /// the diagonal of Y Y^T at `best` (`newton::Beat`)
    gdiag: Vec<f64>,
    /// the pruning radius of this instance's runs (`newton::Beat::rtol`): reset by `plan`,
    /// widened by `push_aligned` on a cyclic band that is not nearly singular
    prune_rtol: f64,
    pub cand: Vec<f64>,
    /// diag(C^-1), the diagonal solver's start, and the diagonal optimum
    cinv_diag: Vec<f64>,
    xdiag: Vec<f64>,
    /// starting points (concatenated) and their objective values
    starts: Vec<f64>,
    start_f: Vec<f64>,
    /// the run order of the starts (indices into `starts`)
    order: Vec<usize>,
    /// a rotated aligned order's rows and columns (`push_aligned`), kept to reuse their memory
    rot_p: Vec<usize>,
    rot_q: Vec<usize>,
    /// the positions of each row in p and of each column in q (`triangle_factor`)
    pos_p: Vec<usize>,
    pos_q: Vec<usize>,
    /// Whether the aligned starts wait for `more_runs`, and on what.
    held: Held,
    /// The thorough search (`Options::thorough`): every rotation of every aligned start, the tight
    /// pruning radius, and held-back starts run whenever the bound is not reached.
    pub thorough: bool,
    pub y: Mat<D>,
    tmp: Mat<D>,
    tmp2: Mat<D>,
    /// scratch of the two-block closed form (`block_optimum`)
    blk: Mat<D>,
    blk2: Mat<D>,
    /// Identifies the mechanism of the next solve (usize::MAX: unknown). The diagonal optimum
    /// depends on the mechanism only, so consecutive solves of one mechanism against many
    /// patterns (a topology sweep) compute it once.
    pub mech_key: usize,
    /// The mechanism whose diagonal optimum `xdiag` holds, and how that solve ended.
    diag_key: usize,
    diag_out: DiagOutcome,
}

impl<D: Size> SolveWork<D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    pub fn new(d: D, n: usize) -> Self {
        let nv = n * n;
        SolveWork {
            yw: YWork::new(d),
            nw: NewtonWork::new(nv + 1),
            best: vec![0.0; nv],
            best_h: vec![0.0; nv * nv],
            zinv: crate::linalg::zeros(d),
            zinv_ok: None,
            prune_rtol: PRUNE_RTOL,
            gdiag: vec![0.0; n],
            cand: vec![0.0; nv],
            cinv_diag: vec![0.0; n],
            xdiag: vec![0.0; n],
            starts: Vec::with_capacity(nv * (super::structure::MAX_MATCHINGS + 2)),
            start_f: Vec::with_capacity(super::structure::MAX_MATCHINGS + 2),
            order: Vec::with_capacity(super::structure::MAX_MATCHINGS + 2),
            rot_p: Vec::with_capacity(n),
            rot_q: Vec::with_capacity(n),
            pos_p: vec![0; n],
            pos_q: vec![0; n],
            held: Held::Nothing,
            thorough: false,
            y: crate::linalg::zeros(d),
            tmp: crate::linalg::zeros(d),
            tmp2: crate::linalg::zeros(d),
            blk: crate::linalg::zeros(d),
            blk2: crate::linalg::zeros(d),
            mech_key: usize::MAX,
            diag_key: usize::MAX,
            diag_out: DiagOutcome {
                f: f64::NEG_INFINITY,
                iterations: 0,
                grad_norm: f64::NAN,
                stop: Stop::Infeasible,
            },
        }
    }
}

impl<D: Size> SolveWork<D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    /// What `plan` leaves for a cyclic band whose mechanism is not nearly singular
    /// (`plan_is_band_aligned`, not `rotations_due`), from starts computed elsewhere with the same
    /// bits (`lockstep_plan`): the starts (concatenated) that `push_start` kept and their values.
    /// Returns the number of runs.
    pub fn set_band_plan(&mut self, starts: &[f64], start_f: &[f64]) -> usize {
        self.starts.clear();
        self.starts.extend_from_slice(starts);
        self.start_f.clear();
        self.start_f.extend_from_slice(start_f);
        self.order.clear();
        self.held = Held::Nothing;
        self.prune_rtol = BAND_PRUNE_RTOL;
        order_runs(0, self);
        self.order.len()
    }

    /// The k-th start of the plan (nv free entries).
    pub fn run_start(&self, k: usize, nv: usize) -> &[f64] {
        let s = self.order[k] * nv;
        &self.starts[s..s + nv]
    }

    /// What later runs are pruned against, once `prunes` said yes.
    pub fn beat<'a>(&'a self, free: &'a [(usize, usize)]) -> Beat<'a> {
        Beat {
            zinv: self.zinv.as_slice(),
            gdiag: &self.gdiag,
            free,
            n: self.gdiag.len(),
            rtol: self.prune_rtol,
        }
    }

    /// Whether later runs are pruned against the best run so far (`best`, its point in
    /// `self.best`): only a converged one prunes (see `run_from_candidate`). Computes the
    /// inverse of its Y into `self.zinv` once per best (`newton::Beat`).
    pub fn prunes(
        &mut self,
        best: &Option<Outcome>,
        free: &[(usize, usize)],
        band: Option<&BandCycle>,
    ) -> bool {
        if !converged(best) {
            return false;
        }
        if self.zinv_ok.is_none() {
            self.best_y_and_gdiag(free);
            // as `objective::derivs` inverts Y (the lanes' Y^{-1} at the best has these bits)
            let x = &self.best[..free.len()];
            let ok =
                objective::y_inverse(band, x, &self.tmp2, &mut self.tmp, &mut self.zinv).is_some();
            self.zinv_ok = Some(ok && self.zinv.iter().all(|v| v.is_finite()));
        }
        self.zinv_ok == Some(true)
    }

    /// What `prunes` would compute for a converged best, from a Y^{-1} computed elsewhere:
    /// `zinv(i, j)` = (Y^{-1})_ij of the Y at `self.best`, as `linalg::gj_inverse` gives it (the
    /// lockstep solver's derivatives leave exactly that in their lane: same operations, same bits).
    /// Saves the scalar inverse, 2.8 % of a cyclic band solve at n = 6.
    pub fn set_best_inverse(
        &mut self,
        free: &[(usize, usize)],
        zinv: impl Fn(usize, usize) -> f64,
    ) {
        self.best_y_and_gdiag(free);
        let n = self.gdiag.len();
        for i in 0..n {
            for j in 0..n {
                self.zinv[(i, j)] = zinv(i, j);
            }
        }
        self.zinv_ok = Some(self.zinv.iter().all(|v| v.is_finite()));
    }

    /// Y at `self.best` into `self.tmp2`, and the diagonal of its Y Y^T into `self.gdiag`.
    fn best_y_and_gdiag(&mut self, free: &[(usize, usize)]) {
        fill_y(free, &self.best[..free.len()], &mut self.tmp2);
        let y = &self.tmp2;
        for (i, d) in self.gdiag.iter_mut().enumerate() {
            *d = (0..y.ncols()).map(|j| y[(i, j)] * y[(i, j)]).sum();
        }
    }
}

#[derive(Clone, Copy, Debug)]
pub struct Solved {
    pub f: f64,
    pub iterations: u32,
    pub grad_norm: f64,
    pub stop: Stop,
    pub unique: bool,
}

struct Single<'a, D: Size>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    c: &'a Mat<D>,
    free: &'a [(usize, usize)],
    band: Option<&'a BandCycle>,
    w: &'a mut YWork<D>,
}

impl<D: Size> Smooth for Single<'_, D>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    fn nv(&self) -> usize {
        self.free.len()
    }
    fn value(&mut self, x: &[f64]) -> Option<f64> {
        objective::value(self.c, self.free, self.band, x, self.w)
    }
    fn derivs(&mut self, x: &[f64], g: &mut [f64], h: &mut [f64]) -> Option<(f64, f64)> {
        objective::derivs(self.c, self.free, self.band, x, self.w, g, Some(h))
    }
}

fn gather<D: Size>(y: &Mat<D>, free: &[(usize, usize)], out: &mut [f64])
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    for (k, &(i, j)) in free.iter().enumerate() {
        out[k] = y[(i, j)];
    }
}

/// The free entries (`free`) of Y with Y Y^T = C inside the triangle (p[a], q[b]), a <= b, into
/// `w.cand`: the reverse-Cholesky factor of C with rows taken in the order p, zero outside the
/// triangle; the factor stays in `w.tmp2` (its diagonal: `push_aligned`'s |det Y|). What
/// `reverse_factor_into_y` and `gather` would give, without forming Y. `false`: C in that order
/// is not numerically SPD.
fn triangle_factor<D: Size>(
    mech: &ScaledMech<D>,
    p: &[usize],
    q: &[usize],
    free: &[(usize, usize)],
    w: &mut SolveWork<D>,
) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = p.len();
    for a in 0..n {
        for b in 0..n {
            w.tmp[(a, b)] = mech.c[(p[n - 1 - a], p[n - 1 - b])];
        }
    }
    if cholesky_into(&w.tmp, &mut w.tmp2, 0.0).is_none() {
        return false;
    }
    for a in 0..n {
        (w.pos_p[p[a]], w.pos_q[q[a]]) = (a, a);
    }
    for (v, &(i, j)) in w.cand.iter_mut().zip(free) {
        let (a, b) = (w.pos_p[i], w.pos_q[j]);
        *v = if a <= b {
            w.tmp2[(n - 1 - a, n - 1 - b)]
        } else {
            0.0
        };
    }
    true
}

/// Y with Y Y^T = G inside the triangle (p[a], q[b]), a <= b, where `w.tmp` holds G in the
/// reversed order p: K_ab = G[p_{n-1-a}, p_{n-1-b}]. With L = chol(K), Y[p_a, q_b] =
/// L[n-1-a, n-1-b]. `false`: K is not numerically SPD.
fn reverse_factor_into_y<D: Size>(p: &[usize], q: &[usize], w: &mut SolveWork<D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = p.len();
    if cholesky_into(&w.tmp, &mut w.tmp2, 0.0).is_none() {
        return false;
    }
    w.y.fill(0.0);
    for a in 0..n {
        for b in a..n {
            w.y[(p[a], q[b])] = w.tmp2[(n - 1 - a, n - 1 - b)];
        }
    }
    true
}

/// The optimum of a two-block pattern (`PatternInfo::split`: rows p[..k] with columns q[..k],
/// and rows p[k..] with columns q[k..], each block with a full triangle in those orders) into
/// `w.y`. Y Y^T ranges over every SPD G = blockdiag(G_1, G_2), and F = 1/2 log det G -
/// log det(C + G) is stationary where each block equals its Schur complement in C + G:
/// G_1 = C_11 - C_12 (C_22 + G_2)^-1 C_21 and G_2 = C_22 - C_21 (C_11 + G_1)^-1 C_12.
///
/// Whitened (C_bb = L_b L_b^T, K = L_1^-1 C_12 L_2^-T, A = I + L_1^-1 G_1 L_1^-T), these give
/// A^2 - 2 A + K K^T = 0 (with K's singular values in the basis of its SVD; docs/solver.md), so
/// (A - I)^2 = I - K K^T: G_1 = L_1 (I - K K^T)^1/2 L_1^T, the one SPD solution, and G_2 =
/// L_2 (I - K^T K)^1/2 L_2^T likewise. That is the matrix geometric mean of C_bb and its Schur
/// complement in C; with a 1 x 1 block, g = sqrt(C_jj s_jj), eq. (50)'s form, taken here without
/// the square root of a matrix. F tends to -inf at the boundary of the SPD cone and at infinity,
/// so this only stationary point is the global maximum. `false`: not numerically SPD (the
/// aligned starts take over).
fn split_factor<D: Size>(
    mech: &ScaledMech<D>,
    p: &[usize],
    q: &[usize],
    k: usize,
    w: &mut SolveWork<D>,
) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = p.len();
    let ok = if n - k == 1 {
        scalar_block_optimum(mech, p, w)
    } else {
        block_optimum(mech, p, k, w)
    };
    ok && reverse_factor_into_y(p, q, w)
}

/// C with rows and columns taken in the order p.
fn c_in_order<D: Size>(c: &Mat<D>, p: &[usize], out: &mut Mat<D>)
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    for (a, &r) in p.iter().enumerate() {
        for (b, &k) in p.iter().enumerate() {
            out[(a, b)] = c[(r, k)];
        }
    }
}

/// `split_factor` with the second block 1 x 1 (row j = p[n-1]): G in the reversed order p into
/// `w.tmp`. g = sqrt(C_jj s), s = C_jj - c^T C_RR^-1 c (c = C_Rj) the last pivot of the
/// Cholesky factor of C in the order p, squared; G_R = C_RR - c c^T / (C_jj + g).
fn scalar_block_optimum<D: Size>(mech: &ScaledMech<D>, p: &[usize], w: &mut SolveWork<D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = p.len();
    let j = p[n - 1];
    c_in_order(&mech.c, p, &mut w.tmp);
    if cholesky_into(&w.tmp, &mut w.tmp2, 0.0).is_none() {
        return false;
    }
    let cjj = mech.c[(j, j)];
    let g = (cjj * w.tmp2[(n - 1, n - 1)].powi(2)).sqrt();
    let t = cjj + g;
    // G in the reversed order p: g first, then G_R
    for a in 0..n {
        for b in 0..n {
            w.tmp[(a, b)] = if a == 0 || b == 0 {
                0.0
            } else {
                let (r, k) = (p[n - 1 - a], p[n - 1 - b]);
                mech.c[(r, k)] - mech.c[(r, j)] * mech.c[(k, j)] / t
            };
        }
    }
    w.tmp[(0, 0)] = g;
    true
}

/// `split_factor` with blocks of sizes k and n - k >= 2: G in the reversed order p into `w.tmp`.
fn block_optimum<D: Size>(mech: &ScaledMech<D>, p: &[usize], k: usize, w: &mut SolveWork<D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = p.len();
    let same = |a: usize, b: usize| (a < k) == (b < k);
    // blockdiag(C_11, C_22) in the order p, whose Cholesky factor is Lb = blockdiag(L_1, L_2)
    for a in 0..n {
        for b in 0..n {
            w.tmp[(a, b)] = if same(a, b) {
                mech.c[(p[a], p[b])]
            } else {
                0.0
            };
        }
    }
    if cholesky_into(&w.tmp, &mut w.blk, 0.0).is_none() {
        return false;
    }
    // Lb^-1 C Lb^-T = [[I, K], [K^T, I]]
    c_in_order(&mech.c, p, &mut w.tmp);
    crate::linalg::forward_solve_in_place(&w.blk, &mut w.tmp);
    w.tmp.transpose_mut();
    crate::linalg::forward_solve_in_place(&w.blk, &mut w.tmp);
    // blockdiag(I - K K^T, I - K^T K), and its square root into tmp
    for a in 0..n {
        for b in 0..n {
            w.blk2[(a, b)] = if !same(a, b) {
                0.0
            } else {
                let other = if a < k { k..n } else { 0..k };
                let kk: f64 = other.map(|c| w.tmp[(a, c)] * w.tmp[(b, c)]).sum();
                if a == b {
                    1.0 - kk
                } else {
                    -kk
                }
            };
        }
    }
    if crate::linalg::sym_sqrt_into(&mut w.blk2, &mut w.tmp2, &mut w.tmp).is_none() {
        return false;
    }
    // G = Lb (.)^1/2 Lb^T: Lb times the root into blk2, then times Lb^T, reversed, into tmp
    for a in 0..n {
        for b in 0..n {
            w.blk2[(a, b)] = (0..=a).map(|c| w.blk[(a, c)] * w.tmp[(c, b)]).sum();
        }
    }
    for a in 0..n {
        for b in 0..n {
            let g = if same(a, b) {
                (0..=b).map(|c| w.blk2[(a, c)] * w.blk[(b, c)]).sum()
            } else {
                0.0
            };
            w.tmp[(n - 1 - a, n - 1 - b)] = g;
        }
    }
    true
}

/// The diagonal optimum of the mechanism into `w.xdiag`, solved once per `w.mech_key`: by the
/// lane iteration (`matching::diagonal_fn`) for one mechanism, and by `diagonal::solve` where that
/// does not settle it. Both start from diag(C^-1), computed here: only matching patterns need it.
fn diagonal_optimum<D: Size>(
    mech: &ScaledMech<D>,
    tol: f64,
    max_iter: u32,
    w: &mut SolveWork<D>,
) -> DiagOutcome
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    if w.mech_key == usize::MAX || w.diag_key != w.mech_key {
        let n = mech.c.nrows();
        spd_inverse_from_chol(&mech.lc, &mut w.tmp, &mut w.tmp2);
        for i in 0..n {
            w.cinv_diag[i] = w.tmp[(i, i)];
        }
        let mut lanes = [DiagLane::default()];
        if let Some(f) = matching::diagonal_fn(n) {
            let input = DiagInput {
                c: mech.c.as_slice(),
                cinv_diag: &w.cinv_diag,
            };
            f(&[input], tol, max_iter, &mut lanes);
        }
        let lane = &lanes[0];
        w.diag_out = if lane.ok {
            w.xdiag.copy_from_slice(&lane.x[..n]);
            DiagOutcome {
                f: lane.f,
                iterations: lane.iterations,
                grad_norm: lane.grad_norm,
                stop: Stop::Converged,
            }
        } else {
            diagonal::solve(
                &mech.c,
                &w.cinv_diag,
                &mut w.xdiag,
                tol,
                max_iter,
                &mut w.yw,
            )
        };
        w.diag_key = w.mech_key;
    }
    w.diag_out
}

/// How a solve proceeds after `plan`.
pub enum Plan {
    /// Solved without Newton runs (one free entry per row and column).
    Solved(Solved),
    /// Newton runs from `w.run_start(k)`, k < the count, in this order.
    Runs(usize),
}

/// The start points of one instance, best first, into `w` (or the whole solve for a matching).
pub fn plan<D: Size>(
    mech: &ScaledMech<D>,
    info: &PatternInfo,
    tol: f64,
    max_iter: u32,
    w: &mut SolveWork<D>,
) -> Plan
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = info.n;
    let free = &info.free[..];
    let nv = free.len();
    w.starts.clear();
    w.start_f.clear();
    w.order.clear();
    w.held = Held::Nothing;
    w.prune_rtol = PRUNE_RTOL;

    if info.is_matching_only() {
        let out = diagonal_optimum(mech, tol, max_iter, w);
        w.y.fill(0.0);
        for i in 0..n {
            w.y[(i, info.matching[i])] = w.xdiag[i].sqrt();
        }
        gather(&w.y, free, &mut w.best[..nv]);
        return Plan::Solved(Solved {
            f: out.f,
            iterations: out.iterations,
            grad_norm: out.grad_norm,
            stop: out.stop,
            unique: true,
        });
    }

    if let Some((p, q)) = &info.triangle {
        // the exact optimum: one run, which only confirms it
        if triangle_factor(mech, p, q, free, w) {
            w.starts.extend_from_slice(&w.cand[..nv]);
            w.order.push(0);
            return Plan::Runs(1);
        }
    }
    if let Some((p, q, k)) = &info.split {
        // the exact optimum; the aligned starts join only if its run does not converge
        if split_factor(mech, p, q, *k, w) {
            return only_start(free, Held::NotConverged, w);
        }
    }
    if let Some((p, q)) = &info.cycle3 {
        if let Some(held) = cycle_factor(mech, p, q, w) {
            return only_start(free, held, w);
        }
    }
    push_aligned(mech, info, w);
    Plan::Runs(w.order.len())
}

/// A plan of one run, from the closed form in `w.y`, with the aligned starts held as `held` says.
fn only_start<D: Size>(free: &[(usize, usize)], held: Held, w: &mut SolveWork<D>) -> Plan
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let nv = free.len();
    gather(&w.y, free, &mut w.cand[..nv]);
    w.starts.extend_from_slice(&w.cand[..nv]);
    w.start_f.push(f64::NAN);
    w.order.push(0);
    w.held = held;
    Plan::Runs(1)
}

/// The aligned starts that `plan` holds back for `more_runs` when the first run starts from a
/// closed form: the 3 x 3 cyclic band's (`cycle3`) or a two-block pattern's (`split_factor`).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Held {
    Nothing,
    /// Inside the band's cone, from the exact optimum: they join only if its run misses the bound.
    BelowBound,
    /// They join only if the first run does not converge:
    /// - outside the band's cone, from the nearest point of the fold. Measured on 8.2 x 10^5
    ///   instances of five distributions of M_m (3 x 10^5 of them outside the cone): where that
    ///   run converged, running the aligned starts as well never changed the result by more than
    ///   the rounding of ill-conditioned C (docs/solver.md, "Starting points", item 1);
    /// - a two-block pattern, from its global optimum (proved at `split_factor`).
    NotConverged,
}

/// Whether run k of the plan is due (both paths ask this before each run): the best run so far
/// has not reached the bound, and run k exists once the starts `plan` held back have joined where
/// they are due (`runs` is updated).
pub fn run_due<D: Size>(
    k: usize,
    runs: &mut usize,
    best: &Option<Outcome>,
    fmax: f64,
    mech: &ScaledMech<D>,
    info: &PatternInfo,
    w: &mut SolveWork<D>,
) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    if at_bound(best, fmax) {
        return false;
    }
    if k >= *runs {
        *runs = more_runs(mech, info, converged(best), w);
    }
    k < *runs
}

/// The number of runs in the plan once the runs so far have not reached the bound (`converged`:
/// whether the best of them converged): the aligned starts join if `plan` held them back for this.
fn more_runs<D: Size>(
    mech: &ScaledMech<D>,
    info: &PatternInfo,
    converged: bool,
    w: &mut SolveWork<D>,
) -> usize
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    match std::mem::replace(&mut w.held, Held::Nothing) {
        Held::BelowBound => push_aligned(mech, info, w),
        // (a two-block pattern's run from its proved global optimum needs no more, thorough or not)
        Held::NotConverged if !converged || (w.thorough && info.split.is_none()) => {
            push_aligned(mech, info, w)
        }
        _ => {}
    }
    w.order.len()
}

/// Whether the best run so far converged (it may still be below the bound).
pub fn converged(best: &Option<Outcome>) -> bool {
    matches!(best, Some(b) if b.stop == Stop::Converged)
}

/// One start along each of a few perfect matchings (see `PatternInfo::aligned`) appended to the
/// plan, run best initial value first (so that later runs can be pruned against it).
fn push_aligned<D: Size>(mech: &ScaledMech<D>, info: &PatternInfo, w: &mut SolveWork<D>)
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let free = &info.free[..];
    let nv = free.len();
    let base = w.start_f.len();
    // how many rotations of matching k's order start: all of them on a nearly singular mechanism
    // (`rotations_due`); on a cyclic band all of the first matching's, one of the second's. The
    // band's local maxima differ in where its cycle is nearly broken, and rotation r of the order
    // breaks it at another place (the one entry left outside the start's triangle is zero there).
    // Measured against a 24-start search, 72 000 correlated mechanisms at n = 4..6: session 19's
    // one start per matching missed the best maximum on about 1 in 1 000 (by up to 0.17 in log
    // A.C.), this rule on 1; all 2n rotations on none, at 2-3 times this rule's cost (docs/solver.md)
    // The thorough search takes every rotation too, and the tight radius: it reaches the maxima
    // that this rule misses (the pinned cases of `tests/test_optimize.py`), at several times the
    // cost (docs/solver.md, "The thorough search").
    let near_singular = rotations_due(mech);
    let all = near_singular || w.thorough;
    // the band's later runs are pruned within a wider radius, except on a nearly singular
    // mechanism (`newton::BAND_PRUNE_RTOL`)
    if info.cyclic_band && !all {
        w.prune_rtol = BAND_PRUNE_RTOL;
    }
    let only = info.aligned.len() == 1 && aligned_turns(info, all, 0) == 1;
    // a band's starts take one Newton step in their column scales (`band_scaling`), where the
    // lanes' planner serves the band (it does the same)
    let scaled = !near_singular
        && plan_is_band_aligned(info)
        && info.n <= band_scaling::MAX_N
        && band_scaling::due(mech.det_c, info.n);
    // taken out of `w` while `w` is lent to `triangle_factor`, and put back
    let (mut pr, mut qr) = (std::mem::take(&mut w.rot_p), std::mem::take(&mut w.rot_q));
    for_each_aligned_order(info, all, &mut pr, &mut qr, |p, q| {
        if triangle_factor(mech, p, q, free, w) {
            if only {
                // a start's value only orders the starts (and it is triangular with a positive
                // diagonal in its orders, so nonsingular); the run's first step evaluates it
                w.starts.extend_from_slice(&w.cand[..nv]);
                w.start_f.push(f64::NAN);
            } else {
                // Y is triangular in the orders (p, q), with the factor's diagonal on the matching
                debug_assert!((0..p.len()).all(|a| free.contains(&(p[a], q[a]))));
                let mut dy = Scaled::ONE;
                for a in 0..p.len() {
                    dy.mul(w.tmp2[(a, a)]);
                }
                let kept = w.start_f.len();
                push_start(mech, info, dy, w);
                if scaled && w.start_f.len() > kept {
                    // the factor of C + Y Y^T that `push_start` valued the start with
                    let (m, s) = (&w.yw.m, w.starts.len() - nv);
                    band_scaling::scale_columns(p.len(), free, &mut w.starts[s..], |i, k| {
                        m[(i, k)]
                    });
                }
            }
        }
    });
    (w.rot_p, w.rot_q) = (pr, qr);
    order_runs(base, w);
}

/// How many rotations of aligned order k start (`push_aligned`): all of them on a nearly
/// singular mechanism (`all`, from `rotations_due`), all of the first matching's on a cyclic
/// band, else one.
fn aligned_turns(info: &PatternInfo, all: bool, k: usize) -> usize {
    if all || (info.cyclic_band && k == 0) {
        info.n
    } else {
        1
    }
}

/// Calls `f(p, q)` for each aligned start's orders, in the order `push_aligned` runs them (the
/// lockstep planner, `lockstep_plan`, takes the same sequence): rotation r of order k is rows
/// p0[r..] then p0[..r], columns alike (the matching's pairs (p[a], q[a]) stay on the diagonal).
/// `pr`, `qr`: scratch for the rotated orders.
pub fn for_each_aligned_order(
    info: &PatternInfo,
    all: bool,
    pr: &mut Vec<usize>,
    qr: &mut Vec<usize>,
    mut f: impl FnMut(&[usize], &[usize]),
) {
    for (k, (p0, q0)) in info.aligned.iter().enumerate() {
        for r in 0..aligned_turns(info, all, k) {
            if r == 0 {
                f(p0, q0);
            } else {
                pr.clear();
                pr.extend(p0[r..].iter().chain(&p0[..r]));
                qr.clear();
                qr.extend(q0[r..].iter().chain(&q0[..r]));
                f(pr, qr);
            }
        }
    }
}

/// The runs of the starts from index `base` on, best start value first (ties: the earlier start).
fn order_runs<D: Size>(base: usize, w: &mut SolveWork<D>)
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let first = w.order.len();
    w.order.extend(base..w.start_f.len());
    let sf = &w.start_f;
    w.order[first..].sort_by(|&a, &b| {
        sf[b]
            .partial_cmp(&sf[a])
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.cmp(&b))
    });
}

/// Whether `plan` on this pattern is `push_aligned` alone for every mechanism: a cyclic band at
/// n >= 4 (no full triangle, no split, no 3 x 3 closed form). The lockstep planner computes those
/// starts for many instances at once, for the mechanisms that are not nearly singular.
pub fn plan_is_band_aligned(info: &PatternInfo) -> bool {
    info.cyclic_band
        && !info.is_matching_only()
        && info.triangle.is_none()
        && info.split.is_none()
        && info.cycle3.is_none()
}

/// Whether the aligned starts also run from every rotation of their orders: on a nearly singular
/// mechanism, det C below `ROTATE_GM`^n (the geometric mean of C's eigenvalues below it; C has a
/// unit diagonal, so det C <= 1).
///
/// Why: on M_m of rank 2 plus a small ridge the cyclic band has several maxima, and the one start
/// per matching often missed the best. Against scipy's 12 random starts, 60 mechanisms per row
/// (misses by 1e-3 to 0.66 in log A.C. before): n = 4 with a ridge of 1e-6..1e-1, 15 misses of 56
/// converged, now 1 of 58; with a ridge of 1e-3..1e-1, 9 of 60, now 1; n = 6, 5 of 59, now none.
/// With the first threshold, 0.2, 3 were left in each n = 4 row, four of them with det C between
/// 0.2^n and 0.3^n (pinned in `tests/test_optimize.py`). Of 10^5 benchmark mechanisms, 56 fall
/// below 0.3^n at n = 3, 2 at n = 4 and none at n = 5 or 6; on 3 x 10^4 others per benchmark
/// pattern the results moved by at most 3.1e-15 in log A.C.
pub fn rotations_due<D: Size>(mech: &ScaledMech<D>) -> bool
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = mech.s.len();
    n > 2 && mech.det_c.ln() < n as f64 * ROTATE_GM.ln()
}

/// See `rotations_due`.
const ROTATE_GM: f64 = 0.3;

/// The first start on the 3 x 3 cyclic band (rows p, columns q: `PatternInfo::cycle3`) into
/// `w.y`, computed in the band's own order: Y Y^T = C where C lies in the cone
/// (`cycle3::exact_factor`), else the factor of the cone's point nearest to C
/// (`cycle3::nearest_fold_factor`); with what it leaves to the aligned starts. `None`: neither
/// (C within rounding of the cone's boundary).
fn cycle_factor<D: Size>(
    mech: &ScaledMech<D>,
    p: &[usize; 3],
    q: &[usize; 3],
    w: &mut SolveWork<D>,
) -> Option<Held>
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let mut c = [[0.0; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            c[a][b] = mech.c[(p[a], p[b])];
        }
    }
    let (yc, held) = match cycle3::exact_factor(&c) {
        Some(y) => (y, Held::BelowBound),
        None => (cycle3::nearest_fold_factor(&c)?, Held::NotConverged),
    };
    w.y.fill(0.0);
    for a in 0..3 {
        for b in 0..3 {
            w.y[(p[a], q[b])] = yc[a][b];
        }
    }
    Some(held)
}

/// F at the bound (Y Y^T = C): no start can do better.
pub fn f_max<D: Size>(mech: &ScaledMech<D>) -> f64
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let n = mech.s.len();
    -(n as f64) * std::f64::consts::LN_2 - 0.5 * mech.det_c.ln()
}

/// The best run so far converged at the bound: the remaining starts are skipped.
pub fn at_bound(best: &Option<Outcome>, fmax: f64) -> bool {
    matches!(best, Some(b) if b.stop == Stop::Converged && b.f >= fmax - 1e-12 * (1.0 + fmax.abs()))
}

/// The result of a solve from its best run; Y into `w.y`.
pub fn conclude<D: Size>(
    best: Option<Outcome>,
    unique: bool,
    free: &[(usize, usize)],
    w: &mut SolveWork<D>,
) -> Solved
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let nv = free.len();
    // unique: the best run was feasible (`record`) and its Hessian is negative definite
    let unique = unique && neg_definite(&w.best_h[..nv * nv], nv, 1e-10, &mut w.nw.chol);
    conclude_tested(best, unique, free, w)
}

/// `conclude` where the uniqueness test has been taken already (the lockstep solver's lanes take
/// it in their factorisation kernel): `unique` is final.
pub fn conclude_tested<D: Size>(
    best: Option<Outcome>,
    unique: bool,
    free: &[(usize, usize)],
    w: &mut SolveWork<D>,
) -> Solved
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let out = best.unwrap_or(Outcome {
        f: f64::NEG_INFINITY,
        iterations: 0,
        grad_norm: f64::NAN,
        stop: Stop::Infeasible,
    });
    let nv = free.len();
    fill_y(free, &w.best[..nv], &mut w.y);
    Solved {
        f: out.f,
        iterations: out.iterations,
        grad_norm: out.grad_norm,
        stop: out.stop,
        unique,
    }
}

/// Solves one instance; the optimal free entries are left in `w.best` and Y in `w.y`.
pub fn solve<D: Size>(
    mech: &ScaledMech<D>,
    info: &PatternInfo,
    tol: f64,
    max_iter: u32,
    w: &mut SolveWork<D>,
) -> Solved
where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let mut runs = match plan(mech, info, tol, max_iter, w) {
        Plan::Solved(s) => return s,
        Plan::Runs(r) => r,
    };
    let (free, band) = (&info.free[..], info.band.as_ref());
    let nv = free.len();
    let fmax = f_max(mech);
    let mut best: Option<Outcome> = None;
    let mut unique = false;
    for k in 0.. {
        if !run_due(k, &mut runs, &best, fmax, mech, info, w) {
            break;
        }
        let src = w.order[k] * nv;
        w.cand[..nv].copy_from_slice(&w.starts[src..src + nv]); // = run_start(k), borrowed apart
        run_from_candidate(mech, free, band, tol, max_iter, w, &mut best, &mut unique);
    }
    conclude(best, unique, free, w)
}

/// Records the candidate in `w.cand` as a start, with its value; `abs_det` is |det Y| there, known
/// from the start's triangular form (its diagonal's product), so no LU factorisation of Y is
/// needed (`objective::value` had been 4 % of a cyclic band solve at n = 6, most of it the LU).
fn push_start<D: Size>(
    mech: &ScaledMech<D>,
    info: &PatternInfo,
    abs_det: Scaled,
    w: &mut SolveWork<D>,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let nv = info.free.len();
    let (c, yyt) = (&mech.c, info.yyt());
    if let Some(f) = objective::value_with_abs_det(c, yyt, &w.cand[..nv], abs_det, &mut w.yw) {
        w.starts.extend_from_slice(&w.cand[..nv]);
        w.start_f.push(f);
    }
}

/// Newton from the candidate in `w.cand`; keeps it in `w.best` if it beats `best`.
#[allow(clippy::too_many_arguments)]
fn run_from_candidate<D: Size>(
    mech: &ScaledMech<D>,
    free: &[(usize, usize)],
    band: Option<&BandCycle>,
    tol: f64,
    max_iter: u32,
    w: &mut SolveWork<D>,
    best: &mut Option<Outcome>,
    unique: &mut bool,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    let nv = free.len();
    let prunes = w.prunes(best, free, band);
    let mut x = std::mem::take(&mut w.cand);
    let mut obj = Single {
        c: &mech.c,
        free,
        band,
        w: &mut w.yw,
    };
    // Only a run that converged prunes later ones: a run heading for the point where another
    // stopped at max_iter or in a stalled search may converge there (seen on the 3 x 3 cyclic band
    // with cond C > 1e6: the aligned starts then rescue the run from the fold's nearest point).
    let beat = prunes.then(|| Beat {
        zinv: w.zinv.as_slice(),
        gdiag: &w.gdiag,
        free,
        n: mech.s.len(),
        rtol: w.prune_rtol,
    });
    let out = maximize(&mut obj, &mut x[..nv], tol, max_iter, &mut w.nw, 0.0, beat);
    w.cand = x;
    record(out, nv, w, best, unique, true);
}

/// Values of F this close count as equal when a converged run competes with one that is not.
const TIE_RTOL: f64 = 1e-10;

/// Whether a run's outcome replaces the best so far. Between a converged run and one that ended
/// otherwise (max_iter, a stalled search), values within TIE_RTOL are a tie, won by the converged
/// run: several starts often reach the same maximum, and the one that did not certify it must
/// not win by the rounding of F (seen: a max_iter run above seven converged ones by 5e-13).
pub fn improves(out: &Outcome, best: &Option<Outcome>) -> bool {
    match best {
        _ if out.stop == Stop::Pruned => false,
        None => true,
        Some(_) if out.stop == Stop::Infeasible => false,
        Some(b) if b.stop == Stop::Infeasible => true,
        Some(b) => {
            let tie = TIE_RTOL * (1.0 + b.f.abs());
            match (out.stop == Stop::Converged, b.stop == Stop::Converged) {
                (true, false) => out.f >= b.f - tie,
                (false, true) => out.f > b.f + tie,
                _ => out.f > b.f,
            }
        }
    }
}

/// Keeps the run that ended at `w.cand` if it beats `best`, with its Hessian (in `w.nw.h`) for
/// `conclude`'s uniqueness test when `keep_h` (the lockstep solver takes that test in its lanes
/// as the run ends, and its `w.nw.h` holds nothing of the run).
pub fn record<D: Size>(
    out: Outcome,
    nv: usize,
    w: &mut SolveWork<D>,
    best: &mut Option<Outcome>,
    unique: &mut bool,
    keep_h: bool,
) where
    DefaultAllocator: Allocator<D, D>,
    <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
{
    if improves(&out, best) {
        // the uniqueness test itself (a factorisation and inverse iteration) waits for
        // `conclude`: runs that improve on each other would each pay for it
        *unique = out.stop != Stop::Infeasible;
        if keep_h {
            w.best_h[..nv * nv].copy_from_slice(&w.nw.h[..nv * nv]);
        }
        w.best[..nv].copy_from_slice(&w.cand[..nv]);
        w.zinv_ok = None;
        *best = Some(out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::broadcast::Operand;
    use nalgebra::Const;

    fn band_mech(m: [f64; 9]) -> ScaledMech<Const<3>> {
        let op = Operand::new("Mm", &m, vec![1], 9).unwrap();
        let mut mech = ScaledMech::new(Const::<3>, 3);
        super::super::scaled_mech_into(Const::<3>, &op, 0, &mut mech).unwrap();
        mech
    }

    /// `triangle_factor` reads the start's free entries straight off the factor: the same bits
    /// as forming Y (`reverse_factor_into_y`) and gathering it, for random orders (p, q), random
    /// patterns (free entries inside and outside the triangle) and n = 1..8.
    #[test]
    fn the_start_read_off_the_factor_is_the_formed_and_gathered_y() {
        use crate::test_rng::Lcg;
        use nalgebra::Dyn;
        let mut rng = Lcg(5);
        let (mut inside, mut outside) = (0, 0);
        let perm = |n: usize, rng: &mut Lcg| {
            let mut v: Vec<usize> = (0..n).collect();
            for i in (1..n).rev() {
                v.swap(i, (rng.next_u64() >> 33) as usize % (i + 1));
            }
            v
        };
        for trial in 0..200 {
            let n = 1 + trial % 8;
            // an SPD M_m: G G^T + I
            let g: Vec<f64> = (0..n * n).map(|_| rng.unit() - 0.5).collect();
            let mut m = vec![0.0; n * n];
            for i in 0..n {
                for j in 0..n {
                    m[i * n + j] = (0..n).map(|k| g[i * n + k] * g[j * n + k]).sum::<f64>()
                        + if i == j { 1.0 } else { 0.0 };
                }
            }
            let op = Operand::new("Mm", &m, vec![1], n * n).unwrap();
            let mut mech = ScaledMech::new(Dyn(n), n);
            super::super::scaled_mech_into(Dyn(n), &op, 0, &mut mech).unwrap();
            let (p, q) = (perm(n, &mut rng), perm(n, &mut rng));
            let free: Vec<(usize, usize)> = (0..n * n)
                .map(|e| (e / n, e % n))
                .filter(|_| rng.unit() < 0.5)
                .collect();
            let mut w = SolveWork::new(Dyn(n), n);
            assert!(triangle_factor(&mech, &p, &q, &free, &mut w));
            let got = w.cand[..free.len()].to_vec();
            // the factor left in tmp2, formed into Y and gathered
            assert!(reverse_factor_into_y(&p, &q, &mut w));
            let mut want = vec![0.0; free.len()];
            gather(&w.y, &free, &mut want);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "trial {trial}");
            // both kinds of entries occur: inside the triangle (non-zero) and outside (zero)
            inside += got.iter().filter(|&&v| v != 0.0).count();
            outside += got.iter().filter(|&&v| v == 0.0).count();
        }
        assert!(inside > 100 && outside > 100, "{inside} {outside}");
    }

    #[test]
    fn the_rotated_orders_and_the_pruning_radius_follow_the_band_and_the_mechanism() {
        // the n = 4 cyclic band: two matchings, one aligned order each
        let mut pat = [0.0; 16];
        for i in 0..4 {
            pat[i * 4 + i] = 1.0;
            pat[i * 4 + (i + 1) % 4] = 1.0;
        }
        let info = super::super::structure::analyse("pattern", &pat, 4).unwrap();
        assert_eq!(info.aligned.len(), 2);
        let mech = |m: &[f64; 16]| {
            let op = Operand::new("Mm", m, vec![1], 16).unwrap();
            let mut mech = ScaledMech::new(Const::<4>, 4);
            super::super::scaled_mech_into(Const::<4>, &op, 0, &mut mech).unwrap();
            mech
        };
        // u u^T + v v^T + ridge: det C ~ 1e-5, below 0.3^4; and a well-conditioned one
        let (u, v) = ([1.0, 0.8, -0.5, 0.3], [0.2, -0.6, 0.9, 0.7]);
        let mut near = [0.0; 16];
        let mut well = [0.0; 16];
        for i in 0..4 {
            for j in 0..4 {
                let r = if i == j { 1e-3 } else { 0.0 };
                near[i * 4 + j] = u[i] * u[j] + v[i] * v[j] + r;
                well[i * 4 + j] = if i == j { 2.0 } else { 0.3 };
            }
        }
        let (near, well) = (mech(&near), mech(&well));
        assert!(rotations_due(&near) && !rotations_due(&well));
        let mut w = SolveWork::new(Const::<4>, 4);
        let Plan::Runs(r) = plan(&well, &info, 1e-12, 100, &mut w) else {
            panic!("a general pattern has runs")
        };
        // a band: the four rotations of the first matching's order, one start of the second;
        // later runs pruned within the band's radius
        assert!(info.cyclic_band);
        assert_eq!(r, 5);
        assert_eq!(w.beat(&info.free).rtol, BAND_PRUNE_RTOL);
        let starts: Vec<&[f64]> = (0..r).map(|k| w.run_start(k, 8)).collect();
        for a in 0..r {
            for b in 0..a {
                assert_ne!(starts[a], starts[b], "starts {a} and {b}");
            }
        }
        let Plan::Runs(r) = plan(&near, &info, 1e-12, 100, &mut w) else {
            panic!("a general pattern has runs")
        };
        // up to 2 x 4 (a rotation whose factor is not numerically SPD is left out), best first
        assert!(r > 5 && r <= 8, "{r}");
        // nearly singular: the narrow radius (the wide one lost a better maximum there)
        assert_eq!(w.beat(&info.free).rtol, PRUNE_RTOL);
        let f: Vec<f64> = (0..r).map(|k| w.start_f[w.order[k]]).collect();
        assert!(f.windows(2).all(|p| p[0] >= p[1]), "{f:?}");
        // not a band (one more entry): one start per matching on the well-conditioned mechanism
        let mut more = pat;
        more[2] = 1.0;
        let info = super::super::structure::analyse("pattern", &more, 4).unwrap();
        assert!(!info.cyclic_band && info.triangle.is_none());
        let Plan::Runs(r) = plan(&well, &info, 1e-12, 100, &mut w) else {
            panic!("a general pattern has runs")
        };
        assert_eq!(r, info.aligned.len());
        assert_eq!(w.beat(&info.free).rtol, PRUNE_RTOL);
        // the thorough search: every rotation of every order, the narrow radius, on both
        // mechanisms; on the band its starts include the default's (scaled alike)
        let band = super::super::structure::analyse("pattern", &pat, 4).unwrap();
        let mut d = SolveWork::new(Const::<4>, 4);
        let Plan::Runs(rd) = plan(&well, &band, 1e-12, 100, &mut d) else {
            panic!("a general pattern has runs")
        };
        w.thorough = true;
        for (m, inf, most) in [
            (&well, &band, 8),
            (&near, &band, 8),
            (&well, &info, 4 * info.aligned.len()),
        ] {
            let Plan::Runs(r) = plan(m, inf, 1e-12, 100, &mut w) else {
                panic!("a general pattern has runs")
            };
            assert!(r > inf.aligned.len() && r <= most, "{r}");
            assert_eq!(w.beat(&inf.free).rtol, PRUNE_RTOL);
        }
        let Plan::Runs(r) = plan(&well, &band, 1e-12, 100, &mut w) else {
            panic!("a general pattern has runs")
        };
        let thorough: Vec<&[f64]> = (0..r).map(|k| w.run_start(k, 8)).collect();
        for k in 0..rd {
            assert!(thorough.contains(&d.run_start(k, 8)), "default start {k}");
        }
    }

    #[test]
    fn the_cyclic_band_starts_from_its_closed_forms_and_keeps_the_aligned_starts_behind() {
        // rows 0 -> (1, 2), 1 -> (0, 2), 2 -> (0, 1): a cyclic band after reordering
        let pat = [0.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0];
        let info = super::super::structure::analyse("pattern", &pat, 3).unwrap();
        assert!(info.cycle3.is_some() && info.aligned.len() == 2);
        let nv = info.free.len();
        // weakly coupled joints: inside the cone (the bound is attained); the last one outside
        let inside = band_mech([2.0, 0.3, 0.2, 0.3, 1.0, 0.1, 0.2, 0.1, 3.0]);
        let outside = band_mech([1.0, 0.6, 0.6, 0.6, 1.0, 0.6, 0.6, 0.6, 1.0]);
        let mut w = SolveWork::new(Const::<3>, 3);
        assert!(matches!(
            plan(&inside, &info, 1e-12, 100, &mut w),
            Plan::Runs(1)
        ));
        // the closed form: Y Y^T = C on the pattern
        let exact = w.run_start(0, nv).to_vec();
        fill_y(&info.free, &exact, &mut w.y);
        let yyt = w.y * w.y.transpose();
        assert!((yyt - inside.c).abs().max() < 1e-12);
        // should its run miss the bound, the aligned starts follow it, the first start kept
        assert_eq!(more_runs(&inside, &info, true, &mut w), 3);
        assert_eq!(w.run_start(0, nv), &exact[..]);
        assert_eq!(more_runs(&inside, &info, true, &mut w), 3);
        // outside the cone: the factor of the nearest point of the cone, on the fold (the two
        // transversal products equal); the aligned starts only if its run does not converge
        let Plan::Runs(r) = plan(&outside, &info, 1e-12, 100, &mut w) else {
            panic!("a general pattern has runs")
        };
        assert_eq!(r, 1);
        let start = w.run_start(0, nv).to_vec(); // apart from w.y, which it fills
        fill_y(&info.free, &start, &mut w.y);
        let y = w.y;
        let prods = [
            y[(0, 1)] * y[(1, 2)] * y[(2, 0)],
            y[(0, 2)] * y[(1, 0)] * y[(2, 1)],
        ];
        assert!(
            (prods[0] - prods[1]).abs() < 1e-9 * prods[0].abs(),
            "{prods:?}"
        );
        assert_eq!(more_runs(&outside, &info, true, &mut w), 1);
        plan(&outside, &info, 1e-12, 100, &mut w);
        assert_eq!(more_runs(&outside, &info, false, &mut w), 3);
        assert_eq!(more_runs(&outside, &info, false, &mut w), 3);
        // behind the closed form, the aligned starts of a plan without it
        let mut w2 = SolveWork::new(Const::<3>, 3);
        plan(&inside, &info, 1e-12, 100, &mut w2);
        more_runs(&inside, &info, true, &mut w2);
        w.held = Held::Nothing;
        w.starts.clear();
        w.start_f.clear();
        w.order.clear();
        push_aligned(&inside, &info, &mut w);
        for k in 0..2 {
            assert_eq!(w2.run_start(k + 1, nv), w.run_start(k, nv));
        }
        // and the whole solve reaches the bound from the closed form without a Newton step
        let s = solve(&inside, &info, 1e-12, 100, &mut w);
        assert_eq!(s.stop, Stop::Converged);
        assert_eq!(s.iterations, 0);
        assert!(s.f >= f_max(&inside) - 1e-12);
        let s = solve(&outside, &info, 1e-12, 100, &mut w);
        assert_eq!(s.stop, Stop::Converged);
        assert!(s.f < f_max(&outside) - 1e-6);
    }

    #[test]
    fn a_two_block_pattern_starts_at_its_optimum_and_needs_no_other_start() {
        use crate::test_rng::Lcg;
        use nalgebra::{DMatrix, Dyn};
        let mut rng = Lcg(0x5eed_0003);
        for trial in 0..120 {
            let n = 3 + trial % 5;
            let k2 = 1 + (trial / 5) % (n / 2); // 1 x 1 up to n / 2 x n / 2
            let k1 = n - k2;
            // blocks [0, k1) and [k1, n): a triangle each (with extra entries on odd trials);
            // rows and columns shuffled
            let mut pr: Vec<usize> = (0..n).collect();
            let mut pc: Vec<usize> = (0..n).collect();
            for k in (1..n).rev() {
                pr.swap(k, (rng.next_u64() >> 33) as usize % (k + 1));
                pc.swap(k, (rng.next_u64() >> 33) as usize % (k + 1));
            }
            let mut pat = vec![0.0; n * n];
            let mut bare = 0;
            for (lo, hi) in [(0, k1), (k1, n)] {
                bare += (hi - lo) * (hi - lo + 1) / 2;
                for a in lo..hi {
                    for b in lo..hi {
                        if b >= a || (trial % 2 == 1 && rng.unit() < 0.3) {
                            pat[pr[a] * n + pc[b]] = 1.0;
                        }
                    }
                }
            }
            let info = super::super::structure::analyse("pattern", &pat, n).unwrap();
            assert!(info.split.is_some(), "{trial}");
            // M_m: a random Gram matrix with joints of scales e^(+-4), nearly singular at times
            let g = DMatrix::from_fn(n, n, |_, _| rng.unit() - 0.5);
            let ridge = 10f64.powf(-6.0 * rng.unit());
            let sc: Vec<f64> = (0..n).map(|_| (8.0 * rng.unit() - 4.0).exp()).collect();
            let m = DMatrix::from_fn(n, n, |i, k| {
                let gg: f64 = (0..n).map(|l| g[(i, l)] * g[(k, l)]).sum();
                sc[i] * sc[k] * (gg + if i == k { ridge } else { 0.0 })
            });
            let flat: Vec<f64> = m.transpose().iter().copied().collect(); // row-major
            let op = Operand::new("Mm", &flat, vec![1], n * n).unwrap();
            let mut mech = ScaledMech::new(Dyn(n), n);
            super::super::scaled_mech_into(Dyn(n), &op, 0, &mut mech).unwrap();
            let mut w = SolveWork::new(Dyn(n), n);
            let nv = info.free.len();
            assert!(matches!(
                plan(&mech, &info, 1e-12, 100, &mut w),
                Plan::Runs(1)
            ));
            // the start's G = Y Y^T is block diagonal and each block is half the inverse of its
            // block of (C + G)^-1 (stationarity in G), checked by an independent inverse
            let start = w.run_start(0, nv).to_vec();
            fill_y(&info.free, &start, &mut w.y);
            let y = DMatrix::from_fn(n, n, |i, k| w.y[(i, k)]);
            let gm = &y * y.transpose();
            let c = DMatrix::from_fn(n, n, |i, k| mech.c[(i, k)]);
            let minv = (&c + &gm).try_inverse().unwrap();
            let cond = c.clone().symmetric_eigenvalues().max() / c.symmetric_eigenvalues().min();
            let tol = 1e-13 * cond;
            let blocks = [&pr[..k1], &pr[k1..]];
            for (b, rows) in blocks.iter().enumerate() {
                for &r in *rows {
                    for &o in blocks[1 - b] {
                        assert!(gm[(r, o)].abs() < 1e-12, "{trial}");
                    }
                }
                let m = rows.len();
                let gb = DMatrix::from_fn(m, m, |a, b| gm[(rows[a], rows[b])]);
                let mb = DMatrix::from_fn(m, m, |a, b| minv[(rows[a], rows[b])]);
                let eye = DMatrix::<f64>::identity(m, m);
                let res = (2.0 * &gb * &mb - eye).abs().max();
                assert!(res < tol, "{trial} block {b}: {res:e}, cond {cond:e}");
            }
            // the solve ends there, no aligned start joins, and Newton from the aligned starts
            // alone (the plan without the closed form) finds nothing better
            let s = solve(&mech, &info, 1e-12, 100, &mut w);
            assert_eq!(s.stop, Stop::Converged, "{trial}");
            assert!(s.iterations <= 1, "{trial}: {}", s.iterations);
            assert_eq!(w.order.len(), 1);
            assert_eq!(s.unique, nv == bare, "{trial}");
            let mut plain = info.clone();
            plain.split = None;
            let s2 = solve(&mech, &plain, 1e-12, 200, &mut w);
            assert!(s2.f <= s.f + 1e-12 * (1.0 + s.f.abs()) * cond, "{trial}");
            if s2.stop == Stop::Converged {
                assert!(s2.f >= s.f - 1e-9 * (1.0 + s.f.abs()), "{trial}");
            }
        }
    }

    fn run(f: f64, stop: Stop) -> Outcome {
        Outcome {
            f,
            iterations: 1,
            grad_norm: 0.0,
            stop,
        }
    }

    #[test]
    fn a_converged_run_wins_a_tie_with_one_that_is_not() {
        let f = -0.0278228252360284;
        let lower = f - 5e-13; // the rounding gap seen on a dense n = 6 pattern
        let best_unconverged = Some(run(f, Stop::MaxIter));
        let best_converged = Some(run(lower, Stop::Converged));
        // within the tie: the converged run replaces, the unconverged one does not
        assert!(improves(&run(lower, Stop::Converged), &best_unconverged));
        assert!(!improves(&run(f, Stop::MaxIter), &best_converged));
        assert!(!improves(&run(f, Stop::LineSearch), &best_converged));
        // beyond it, the value decides
        assert!(improves(&run(lower + 1e-9, Stop::MaxIter), &best_converged));
        assert!(!improves(
            &run(f - 1e-9, Stop::Converged),
            &best_unconverged
        ));
        // between runs of the same kind, strictly the value
        assert!(improves(
            &run(f + 1e-15, Stop::Converged),
            &Some(run(f, Stop::Converged))
        ));
        assert!(!improves(
            &run(f, Stop::Converged),
            &Some(run(f, Stop::Converged))
        ));
        assert!(!improves(&run(f - 1e-15, Stop::MaxIter), &best_unconverged));
        // infeasible and pruned runs never replace a feasible best; anything replaces nothing
        assert!(!improves(&run(0.0, Stop::Infeasible), &best_converged));
        assert!(!improves(&run(1.0, Stop::Pruned), &best_converged));
        assert!(improves(
            &run(f, Stop::MaxIter),
            &Some(run(1.0, Stop::Infeasible))
        ));
        assert!(improves(&run(f, Stop::MaxIter), &None));
    }
}
