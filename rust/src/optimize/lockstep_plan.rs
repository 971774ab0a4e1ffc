//! The aligned starts of a cyclic band (`single::push_aligned`) for up to `L` instances at once,
//! one per lane, with the scalar code's bits.
//!
//! Why: on the band at n = 6 every instance has n + 1 aligned starts, each a reverse-Cholesky
//! factor of C in its order and a value (|det Y| from the factor's diagonal, det(C + Y Y^T) by
//! L D L^T). Done instance by instance (`single::plan`) that was 15 % of the lockstep solver's
//! instructions and, measured by running it twice per instance, 14 % of its time. The orders are
//! the pattern's, the same for every lane, so the factorisations run side by side like the
//! Newton kernels.
//!
//! Every lane computes what `triangle_factor`, `push_start` and `value_with_abs_det` compute for
//! its instance, in their order (the kernels of `lockstep_kernels`, no FMA). Where the scalar code
//! would have renormalised a `Scaled` product, the lane is not planned here and its instance
//! takes `single::plan` as before; so does a nearly singular mechanism (`single::rotations_due`),
//! whose starts are more.

use nalgebra::{allocator::Allocator, DefaultAllocator};

use super::band_scaling;
use super::lockstep_kernels::{
    all_set, bit, c_plus_yyt, cholesky, fill_y, ldl_det, ln_ratio, plain_mul, Mask, V,
};
use super::single::{self, ScaledMech};
use super::structure::PatternInfo;
use crate::linalg::Size;

/// Scratch of the planner, and its results per lane.
pub struct Planner<const L: usize> {
    c: Vec<V<L>>,
    tmp: Vec<V<L>>,
    l: Vec<V<L>>,
    y: Vec<V<L>>,
    m: Vec<V<L>>,
    cand: Vec<V<L>>,
    pr: Vec<usize>,
    qr: Vec<usize>,
    pos_p: Vec<usize>,
    pos_q: Vec<usize>,
    /// per lane: the starts `push_start` keeps (concatenated) and their values
    pub starts: Vec<Vec<f64>>,
    pub start_f: Vec<Vec<f64>>,
    /// per lane: whether its plan is the one above (else `single::plan` must run)
    pub planned: [bool; L],
    /// per lane: whether its starts take the column scaling (`band_scaling::due`)
    scaled: Mask<L>,
}

impl<const L: usize> Planner<L> {
    pub fn new() -> Self {
        Planner {
            c: Vec::new(),
            tmp: Vec::new(),
            l: Vec::new(),
            y: Vec::new(),
            m: Vec::new(),
            cand: Vec::new(),
            pr: Vec::new(),
            qr: Vec::new(),
            pos_p: Vec::new(),
            pos_q: Vec::new(),
            starts: (0..L).map(|_| Vec::new()).collect(),
            start_f: (0..L).map(|_| Vec::new()).collect(),
            planned: [false; L],
            scaled: [0; L],
        }
    }

    /// Plans `count` instances (at most L; lane k's mechanism is `mech(k)`) on the pattern `info`
    /// (`single::plan_is_band_aligned`), products checked against `range` (the kernels' plain
    /// range).
    pub fn plan<'m, D: Size + 'm>(
        &mut self,
        info: &PatternInfo,
        count: usize,
        mech: impl Fn(usize) -> &'m ScaledMech<D>,
        range: (f64, f64),
    ) where
        DefaultAllocator: Allocator<D, D>,
        <DefaultAllocator as Allocator<D, D>>::Buffer<f64>: Send + Sync,
    {
        assert!(single::plan_is_band_aligned(info) && count > 0 && count <= L);
        let (n, free) = (info.n, &info.free[..]);
        let nv = free.len();
        assert!(free.iter().all(|&(i, j)| i < n && j < n));
        for v in [
            &mut self.c,
            &mut self.tmp,
            &mut self.l,
            &mut self.y,
            &mut self.m,
        ] {
            v.clear();
            v.resize(n * n, [0.0; L]);
        }
        self.cand.clear();
        self.cand.resize(nv, [0.0; L]);
        self.pos_p.resize(n, 0);
        self.pos_q.resize(n, 0);
        // C lane-major; lanes past the instances repeat the first (their results are dropped)
        for q in 0..L {
            let m = mech(if q < count { q } else { 0 });
            for i in 0..n {
                for j in 0..n {
                    self.c[i * n + j][q] = m.c[(i, j)];
                }
            }
            self.starts[q].clear();
            self.start_f[q].clear();
            self.planned[q] = q < count && !single::rotations_due(m);
            self.scaled[q] = bit(band_scaling::due(m.det_c, n));
        }
        let yyt = info.yyt();
        let (mut pr, mut qr) = (std::mem::take(&mut self.pr), std::mem::take(&mut self.qr));
        single::for_each_aligned_order(info, false, &mut pr, &mut qr, |p, q| {
            self.start(n, free, (&yyt.k, &yyt.off), p, q, range)
        });
        (self.pr, self.qr) = (pr, qr);
    }

    /// One aligned start (rows p, columns q) for every lane: `single::triangle_factor`, its
    /// |det Y|, and `single::push_start`.
    #[inline(always)]
    fn start(
        &mut self,
        n: usize,
        free: &[(usize, usize)],
        yyt: (&[usize], &[usize]),
        p: &[usize],
        q: &[usize],
        range: (f64, f64),
    ) {
        // the reverse-Cholesky factor of C in the order p: K_ab = C[p_{n-1-a}, p_{n-1-b}]
        for a in 0..n {
            for b in 0..n {
                self.tmp[a * n + b] = self.c[p[n - 1 - a] * n + p[n - 1 - b]];
            }
        }
        let mut factored = all_set::<L>();
        cholesky(n, &self.tmp, &mut self.l, &mut factored);
        for a in 0..n {
            (self.pos_p[p[a]], self.pos_q[q[a]]) = (a, a);
        }
        // Y[p_a, q_b] = L[n-1-a, n-1-b] inside the triangle a <= b, zero outside
        for (v, &(i, j)) in self.cand.iter_mut().zip(free) {
            let (a, b) = (self.pos_p[i], self.pos_q[j]);
            *v = if a <= b {
                self.l[(n - 1 - a) * n + (n - 1 - b)]
            } else {
                [0.0; L]
            };
        }
        // |det Y|: the product of the factor's diagonal (Y is triangular in the orders p, q)
        let (mut dy, mut dy_plain) = ([1.0; L], all_set::<L>());
        for a in 0..n {
            plain_mul(&mut dy, &mut dy_plain, &self.l[a * n + a], range);
        }
        // objective::value_with_abs_det: det(C + Y Y^T) by L D L^T, then ln(|det Y| / det)
        fill_y(n, free, &self.cand, &mut self.y);
        c_plus_yyt(n, &self.c, &self.y, &mut self.m, yyt);
        let (mut valued, mut dm_plain) = (all_set::<L>(), all_set::<L>());
        let dm = ldl_det(n, &mut self.m, &mut valued, &mut dm_plain, range);
        let (f, in_range) = ln_ratio(&dy, &dm, range);
        // `single::push_aligned`'s column scaling of the start, on the factor just taken
        band_scaling::scale_columns_lanes(n, free, &mut self.cand, &self.m, &self.scaled);
        for lane in 0..L {
            if !self.planned[lane] || factored[lane] == 0 {
                continue; // not this planner's lane, or no start here (C not SPD in this order)
            }
            if dy_plain[lane] == 0 {
                self.planned[lane] = false; // the scalar |det Y| was renormalised
                continue;
            }
            if valued[lane] == 0 {
                continue; // value None: the start is not kept
            }
            if (dm_plain[lane] & in_range[lane]) == 0 {
                self.planned[lane] = false;
                continue;
            }
            self.starts[lane].extend(self.cand.iter().map(|v| v[lane]));
            self.start_f[lane].push(f[lane]);
        }
    }
}

impl<const L: usize> Default for Planner<L> {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::broadcast::Operand;
    use crate::linalg::{RENORM_HI, RENORM_LO};
    use crate::optimize::lockstep_kernels::{LANES, NARROW};
    use crate::optimize::scaled_mech_into;
    use crate::optimize::single::{Plan, SolveWork};
    use crate::optimize::structure::analyse;
    use crate::test_rng::Lcg;
    use nalgebra::Const;

    /// Every planned lane leaves the plan `single::plan` leaves (the same starts bit for bit, run
    /// in the same order, the band's radius), on shuffled cyclic bands n = 4..8, for mechanisms
    /// of very different conditioning; nearly singular mechanisms (`rotations_due`) and lanes
    /// whose products leave a narrowed plain range are left to `single::plan`.
    #[test]
    fn planned_lanes_leave_the_scalar_plan() {
        check::<4, LANES>();
        check::<5, NARROW>();
        check::<6, LANES>();
        check::<6, NARROW>();
        check::<8, LANES>();
    }

    fn check<const N: usize, const L: usize>() {
        let d = Const::<N>;
        let mut lcg = Lcg(40 + N as u64 + L as u64);
        let (mut planned, mut left) = (0, 0);
        for round in 0..12 {
            // a cyclic band with rows and columns shuffled
            let (mut pr, mut pc): (Vec<usize>, Vec<usize>) = ((0..N).collect(), (0..N).collect());
            for v in [&mut pr, &mut pc] {
                for i in (1..N).rev() {
                    v.swap(i, (lcg.next_u64() % (i as u64 + 1)) as usize);
                }
            }
            let mut pat = vec![0.0; N * N];
            for i in 0..N {
                pat[pr[i] * N + pc[i]] = 1.0;
                pat[pr[i] * N + pc[(i + 1) % N]] = 1.0;
            }
            let info = analyse("pattern", &pat, N).unwrap();
            assert!(single::plan_is_band_aligned(&info));
            // mechanisms: G G^T + ridge, joints scaled by e^(+-4); a quarter nearly rank 2
            let count = L;
            let mut mm = vec![0.0; count * N * N];
            for k in 0..count {
                let rank = if lcg.unit() < 0.25 { 2 } else { N };
                let ridge = if rank == 2 { 1e-4 } else { 0.05 };
                let g: Vec<f64> = (0..N * rank).map(|_| lcg.unit() - 0.5).collect();
                let s: Vec<f64> = (0..N).map(|_| (8.0 * lcg.unit() - 4.0).exp()).collect();
                for i in 0..N {
                    for j in 0..N {
                        let mut v = if i == j { ridge } else { 0.0 };
                        for r in 0..rank {
                            v += g[i * rank + r] * g[j * rank + r];
                        }
                        mm[k * N * N + i * N + j] = s[i] * v * s[j];
                    }
                }
            }
            let op = Operand::new("Mm", &mm, vec![count], N * N).unwrap();
            let mechs: Vec<ScaledMech<Const<N>>> = (0..count)
                .map(|k| {
                    let mut m = ScaledMech::new(d, N);
                    scaled_mech_into(d, &op, k, &mut m).unwrap();
                    m
                })
                .collect();
            // the production range, and (every third round) a narrow one that forces fallbacks
            let narrow = round % 3 == 2;
            let range = if narrow {
                (0.5, 2.0)
            } else {
                (RENORM_LO, RENORM_HI)
            };
            let mut planner = Planner::<L>::new();
            let used = count - round % 3; // partial groups too
            planner.plan(&info, used, |k| &mechs[k], range);
            let nv = info.free.len();
            let (mut w, mut w2) = (SolveWork::new(d, N), SolveWork::new(d, N));
            for (k, mech) in mechs.iter().enumerate().take(used) {
                let Plan::Runs(runs) = single::plan(mech, &info, 1e-12, 100, &mut w) else {
                    panic!("a band is never solved by its plan");
                };
                if !planner.planned[k] {
                    assert!(single::rotations_due(mech) || narrow, "lane {k} left out");
                    left += 1;
                    continue;
                }
                planned += 1;
                let got = w2.set_band_plan(&planner.starts[k], &planner.start_f[k]);
                assert_eq!(got, runs, "N {N} lane {k}: runs");
                for r in 0..runs {
                    let (a, b) = (w.run_start(r, nv), w2.run_start(r, nv));
                    assert!(
                        a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                        "N {N} lane {k} run {r}: {a:?} against {b:?}"
                    );
                }
                assert_eq!(w.beat(&info.free).rtol, w2.beat(&info.free).rtol);
            }
            assert!(planner.planned[used..].iter().all(|&p| !p));
        }
        // both kinds of lane occur
        assert!(
            planned > 3 * L && left > 10,
            "N {N}: {planned} planned, {left} left"
        );
    }
}
