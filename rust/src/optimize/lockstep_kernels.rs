//! The arithmetic of one Newton iteration for `LANES` instances of one pattern at once, lane by lane
//! in the exact operation order of the scalar code (`objective::derivs`, `objective::value`,
//! `newton::ldl_in_place` and `newton::ldl_solve`, `linalg`'s factorisations), so that every
//! lane computes bit for bit what the scalar path computes for its instance. No FMA contraction.
//!
//! Matrices are lane-major: entry (i, j) of an n x n matrix is `buf[i * n + j]`, one value per
//! lane. Pivoting (Gauss-Jordan, LU) is per lane, by selects. The scalar code keeps products in
//! `Scaled` form, renormalising when they leave [RENORM_LO, RENORM_HI]; here every such product is
//! checked instead, and a lane whose product would have been renormalised is reported `FALLBACK`:
//! its instance is then solved by the scalar path.

use super::band::{entry_plain, BandCycle};
use super::lockstep_plan::Planner;
use super::lockstep_prune::Beats;
use super::yyt::YytTerms;
use crate::fdlog::ln_lanes;
use crate::linalg::{RENORM_HI, RENORM_LO};

/// Lanes for a group of at least `WIDE_MIN` instances. Sixteen, not eight: a value is then two
/// AVX-512 vectors (four AVX2 ones), and the kernels are chains of dependent divisions, square roots and pivot selects, so two
/// independent chains per instruction hide more of their latency. Measured on one core (session
/// 15, alternating builds, best of 14): cyclic band n = 6 9 460 -> 8 377 ns per instance; n = 3,
/// upper with zeros n = 6 and bidiagonal n = 3 unchanged within the noise; 32 lanes were no faster
/// than 8 at n = 6. The matching kernel (`matching::LANES`) stays at eight: sixteen made its n = 3
/// and n = 6 solves slower (153 -> 176 and 636 -> 722 ns).
pub const LANES: usize = 16;
/// Lanes for a smaller group: with sixteen, a group of ten instances (a sweep with ten postures
/// per pattern) leaves six lanes idle in every kernel call, and `bench_enumerate`'s n = 4 general
/// family took 2.19-2.35 s instead of 1.94-2.06 s. Every kernel is generic in the lane count `L`.
pub const NARROW: usize = 8;
/// The fewest instances of a group for which it runs in `LANES` lanes, not `NARROW` (random sparse
/// n = 5 patterns, one core, best of 3: 31 instances per pattern in 8 lanes 24 030 ns per
/// instance, 32 in 16 lanes 23 144).
pub const WIDE_MIN: usize = 32;
/// Largest n on this path.
pub const MAX_N: usize = 8;

/// One value per lane.
pub type V<const L: usize> = [f64; L];

/// Per-lane outcome of an evaluation.
pub const OK: u8 = 0;
/// The scalar code returns `None` here (outside the domain, or not SPD).
pub const NONE: u8 = 1;
/// A product left the plain range: only the scalar path reproduces it.
pub const FALLBACK: u8 = 2;

/// Lane-major scratch of one thread, sized for n and nv.
pub struct Bufs<const L: usize> {
    pub n: usize,
    pub nv: usize,
    pub c: Vec<V<L>>,
    y: Vec<V<L>>,
    m: Vec<V<L>>,
    l: Vec<V<L>>,
    t: Vec<V<L>>,
    ti: Vec<V<L>>,
    z: Vec<V<L>>,
    p: Vec<V<L>>,
    r: Vec<V<L>>,
    s: Vec<V<L>>,
    /// current point, trial point, gradient, Newton direction
    pub x: Vec<V<L>>,
    pub xt: Vec<V<L>>,
    pub g: Vec<V<L>>,
    pub dir: Vec<V<L>>,
    /// the uniqueness test's second inverse-iteration solve (`factor` with `second`): L D L^T
    /// dir2 = dir
    pub dir2: Vec<V<L>>,
    /// Hessian (row-major nv x nv) and the factor of -H + mu I
    pub h: Vec<V<L>>,
    chol: Vec<V<L>>,
    /// reciprocals of the factor's pivots, and a row of L D (the factorisation's scratch)
    dinv: Vec<V<L>>,
    wk: Vec<V<L>>,
    /// results of `derivs`: F, the gradient scale, max |g|, max |H| (floored as `maximize` does)
    pub f: V<L>,
    pub scale: V<L>,
    pub gn: V<L>,
    pub hmax: V<L>,
    /// inputs of `factor` (damping, and the pivot floor relative to the largest diagonal entry:
    /// `maximize`'s 1e-13, or `neg_definite`'s 1e-10 for a lane that takes the uniqueness test)
    /// and of `value` (step length); result of `value`
    pub mu: V<L>,
    pub rel: V<L>,
    /// result of `factor`: max(0, -H_ii), folded in index order as `newton::neg_definite` folds it
    pub dmax: V<L>,
    pub step: V<L>,
    pub ft: V<L>,
    pub res: [u8; L],
    /// The pattern's non-zero terms of the products with Y, as index lists (ascending, so the
    /// terms are added in the dense loops' order): for each entry (i, j <= i) of Y Y^T, in that
    /// order, the k with (i, k) and (j, k) both free (`yyt_k[yyt_off[e]..yyt_off[e + 1]]`, a copy
    /// of the pattern's `YytTerms`, so the kernels read only `Bufs`); for each column j, the rows
    /// k with (k, j) free (`col_k`, `col_off`).
    yyt_k: Vec<usize>,
    yyt_off: Vec<usize>,
    col_k: Vec<usize>,
    col_off: Vec<usize>,
    /// A cyclic band's cycle (`band::BandCycle`, empty otherwise): the free entries a_k and b_k,
    /// and the row-major position of each entry of the closed-form inverse, in its order.
    band_a: Vec<usize>,
    band_b: Vec<usize>,
    band_z: Vec<usize>,
    /// each lane's optimum to prune against, and the pruning test's scratch
    pub beats: Beats<L>,
    /// the aligned starts of a cyclic band, computed for all lanes at once
    pub planner: Planner<L>,
    /// the plain range, [RENORM_LO, RENORM_HI] (narrowed by tests to exercise the fallback)
    pub lo: f64,
    pub hi: f64,
}

impl<const L: usize> Bufs<L> {
    pub fn new() -> Self {
        Bufs {
            n: 0,
            nv: 0,
            c: Vec::new(),
            y: Vec::new(),
            m: Vec::new(),
            l: Vec::new(),
            t: Vec::new(),
            ti: Vec::new(),
            z: Vec::new(),
            p: Vec::new(),
            r: Vec::new(),
            s: Vec::new(),
            x: Vec::new(),
            xt: Vec::new(),
            g: Vec::new(),
            dir: Vec::new(),
            dir2: Vec::new(),
            h: Vec::new(),
            chol: Vec::new(),
            dinv: Vec::new(),
            wk: Vec::new(),
            f: [0.0f64; L],
            scale: [0.0f64; L],
            gn: [0.0f64; L],
            hmax: [0.0f64; L],
            mu: [0.0f64; L],
            rel: [0.0f64; L],
            dmax: [0.0f64; L],
            step: [0.0f64; L],
            ft: [0.0f64; L],
            res: [OK; L],
            yyt_k: Vec::new(),
            yyt_off: Vec::new(),
            col_k: Vec::new(),
            col_off: Vec::new(),
            band_a: Vec::new(),
            band_b: Vec::new(),
            band_z: Vec::new(),
            beats: Beats::new(),
            planner: Planner::new(),
            lo: RENORM_LO,
            hi: RENORM_HI,
        }
    }

    /// Sizes every buffer for n and the pattern's free entries (contents: finite values, so idle
    /// lanes stay harmless). Entries that the kernels never write (Y outside the pattern, the
    /// upper triangles of the triangular factors) are zeroed here, once per group, instead of
    /// once per evaluation; the index lists of the products with Y are built here too (those of
    /// Y Y^T copied from the pattern's `yyt`), and the cycle of a cyclic band (`band`).
    pub fn resize(
        &mut self,
        n: usize,
        free: &[(usize, usize)],
        band: Option<&BandCycle>,
        yyt: &YytTerms,
    ) {
        let nv = free.len();
        self.band_a.clear();
        self.band_b.clear();
        self.band_z.clear();
        if let Some(band) = band {
            debug_assert_eq!(band.n(), n);
            self.band_a.extend(&band.a);
            self.band_b.extend(&band.b);
            self.band_z
                .extend(band.zpos.iter().map(|&(r, c)| r * n + c));
            // `band_inverse` writes z at these positions unchecked (z has n * n entries)
            assert!(self.band_z.len() == n * n && self.band_z.iter().all(|&e| e < n * n));
        }
        debug_assert_eq!(yyt.off.len(), n * (n + 1) / 2 + 1);
        self.yyt_k.clear();
        self.yyt_k.extend_from_slice(&yyt.k);
        self.yyt_off.clear();
        self.yyt_off.extend_from_slice(&yyt.off);
        let is_free = |i: usize, j: usize| free.contains(&(i, j));
        self.col_k.clear();
        self.col_off.clear();
        self.col_off.push(0);
        for j in 0..n {
            self.col_k.extend((0..n).filter(|&k| is_free(k, j)));
            self.col_off.push(self.col_k.len());
        }
        self.n = n;
        self.nv = nv;
        self.beats.resize(n, nv);
        for b in [
            &mut self.c,
            &mut self.y,
            &mut self.m,
            &mut self.l,
            &mut self.t,
            &mut self.ti,
            &mut self.z,
            &mut self.p,
            &mut self.r,
            &mut self.s,
        ] {
            b.clear();
            b.resize(n * n, [0.0f64; L]);
        }
        for i in 0..n {
            self.c[i * n + i] = [1.0; L];
        }
        for b in [
            &mut self.x,
            &mut self.xt,
            &mut self.g,
            &mut self.dir,
            &mut self.dir2,
            &mut self.dinv,
            &mut self.wk,
        ] {
            b.clear();
            b.resize(nv, [1.0; L]);
        }
        for b in [&mut self.h, &mut self.chol] {
            b.clear();
            b.resize(nv * nv, [0.0f64; L]);
        }
    }
}

impl<const L: usize> Bufs<L> {
    /// |dir|^2 and |dir2|^2 of lane q after `factor` with `second`: the uniqueness test's n1 and
    /// n2 (`newton::passes_inverse_iteration`), summed in index order as `newton::squared_norm`.
    pub fn inverse_iteration_norms(&self, q: usize) -> (f64, f64) {
        let norm = |v: &[V<L>]| v.iter().fold(0.0, |s, x| s + x[q] * x[q]);
        (norm(&self.dir[..self.nv]), norm(&self.dir2[..self.nv]))
    }

    /// (Y^{-1})_ij in lane q, as the last `derivs` left it (`linalg::gj_inverse`'s bits).
    pub fn inverse_entry(&self, q: usize, i: usize, j: usize) -> f64 {
        self.z[i * self.n + j][q]
    }
}

impl<const L: usize> Default for Bufs<L> {
    fn default() -> Self {
        Self::new()
    }
}

/// A per-lane flag as a mask: every bit set (true) or none (false). Why not `[bool; L]`: a
/// comparison of f64 lanes yields this mask in a vector register, and `&=` of two is one vector
/// AND, while bools are packed to bytes (and unpacked) at every update: on the cyclic band at
/// n = 6 the masks took the solver from 468.9 M to 464.1 M instructions for 4 000 instances.
pub(super) type Mask<const L: usize> = [u64; L];

/// All lanes set.
pub(super) const fn all_set<const L: usize>() -> Mask<L> {
    [!0; L]
}

/// `c` as a lane mask (a sign extension of the comparison: no branch, no packing).
#[inline(always)]
pub(super) fn bit(c: bool) -> u64 {
    (c as u64).wrapping_neg()
}

/// `Scaled::mul` on a plain mantissa: the product, and whether it stayed plain.
#[inline(always)]
#[allow(clippy::manual_range_contains)] // `&` of comparisons: branch-free, so the loop vectorises
pub(super) fn plain_mul<const L: usize>(
    acc: &mut V<L>,
    plain: &mut Mask<L>,
    x: &V<L>,
    (lo, hi): (f64, f64),
) {
    for q in 0..L {
        let p = acc[q] * x[q];
        plain[q] &= bit((p >= lo) & (p <= hi));
        acc[q] = p;
    }
}

/// Y from the free entries (the others stay zero from `Bufs<L>::resize`).
#[inline(always)]
pub(super) fn fill_y<const L: usize>(
    n: usize,
    free: &[(usize, usize)],
    x: &[V<L>],
    y: &mut [V<L>],
) {
    for (k, &(i, j)) in free.iter().enumerate() {
        y[i * n + j] = x[k];
    }
}

/// m := C + Y Y^T (`objective::c_plus_yyt`), over the pattern's non-zero terms only (`yyt_k`).
/// Its lower triangle only: `cholesky` and `ldl_det`, its only readers, read nothing above the
/// diagonal (the mirror store had been 0.9 % of the band's solver instructions at n = 6).
/// The same bits as the dense loop: the terms it skips are products with a structural zero of Y,
/// +-0, and adding +-0 changes no sum that is not -0; a sum here starts at C_ij, which is never
/// -0 (`scaled_mech_into` adds +0 to every entry), and a sum of terms is -0 only if all are.
#[inline(always)]
pub(super) fn c_plus_yyt<const L: usize>(
    n: usize,
    c: &[V<L>],
    y: &[V<L>],
    m: &mut [V<L>],
    (ks, off): (&[usize], &[usize]),
) {
    let (c, y, m) = (&c[..n * n], &y[..n * n], &mut m[..n * n]);
    assert!(
        off.len() > n * (n + 1) / 2
            && off[n * (n + 1) / 2] <= ks.len()
            && ks.iter().all(|&k| k < n)
    );
    let mut e = 0;
    for i in 0..n {
        for j in 0..=i {
            let mut s = c[i * n + j];
            // SAFETY: e + 1 < off.len(), off[e + 1] <= ks.len() and every k < n (asserted above)
            let (lo, hi) = unsafe { (*off.get_unchecked(e), *off.get_unchecked(e + 1)) };
            for &k in unsafe { ks.get_unchecked(lo..hi) } {
                let (a, b) = unsafe { (y.get_unchecked(i * n + k), y.get_unchecked(j * n + k)) };
                for q in 0..L {
                    s[q] += a[q] * b[q];
                }
            }
            m[i * n + j] = s;
            e += 1;
        }
    }
}

/// `linalg::cholesky_into` with rel_floor 0; lanes with a failed pivot are cleared in `ok`.
#[inline(always)]
pub(super) fn cholesky<const L: usize>(n: usize, m: &[V<L>], l: &mut [V<L>], ok: &mut Mask<L>) {
    let (m, l) = (&m[..n * n], &mut l[..n * n]); // the upper triangle of l stays zero
    for j in 0..n {
        let mut d = m[j * n + j];
        for k in 0..j {
            let v = l[j * n + k];
            for q in 0..L {
                d[q] -= v[q] * v[q];
            }
        }
        let mjj = m[j * n + j];
        let mut ljj = [0.0f64; L];
        for q in 0..L {
            ok[q] &= bit((d[q] > 0.0 * mjj[q]) & d[q].is_finite());
            ljj[q] = d[q].sqrt();
        }
        l[j * n + j] = ljj;
        for i in j + 1..n {
            let mut s = m[i * n + j];
            for k in 0..j {
                let (a, b) = (l[i * n + k], l[j * n + k]);
                for q in 0..L {
                    s[q] -= a[q] * b[q];
                }
            }
            for q in 0..L {
                s[q] /= ljj[q];
            }
            l[i * n + j] = s;
        }
    }
}

/// The per-lane pivot row of column k (largest |entry| from row k down, first on ties), and
/// its magnitude, as the scalar loops choose it.
#[inline(always)]
fn pivot<const L: usize>(n: usize, a: &[V<L>], k: usize) -> (V<L>, [usize; L]) {
    let mut best = [0.0f64; L];
    let d = a[k * n + k];
    for q in 0..L {
        best[q] = d[q].abs();
    }
    let mut piv = [k; L];
    for i in k + 1..n {
        let v = a[i * n + k];
        for q in 0..L {
            let av = v[q].abs();
            let gt = av > best[q];
            best[q] = if gt { av } else { best[q] };
            piv[q] = if gt { i } else { piv[q] };
        }
    }
    (best, piv)
}

/// Applies the per-lane row exchange k <-> piv to `m` from column `from`. Each lane takes its
/// pivot from one row at most, so row k's new value is gathered by selects over the rows some
/// lane pivots from, in one pass per column, with the old row k in registers. Before, each such
/// row was swapped with row k in turn (row k stored and loaded back each time, and the row's lane
/// mask built anew): 14 % of an n = 6 cyclic band's samples, and this form is 6-9 % faster there
/// (the same at n = 3, where a branch-free form over every row was not faster either). Only data
/// moves, so the values are those of the row-by-row exchange.
#[inline(always)]
fn exchange<const L: usize>(n: usize, m: &mut [V<L>], k: usize, piv: &[usize; L], from: usize) {
    // the rows below k that some lane pivots from (pivots are >= k)
    let mut rows = 0u32;
    for &p in piv {
        rows |= 1 << p;
    }
    rows &= !(1 << k);
    if rows == 0 {
        return;
    }
    for j in from..n {
        let old = m[k * n + j];
        let mut acc = old;
        for i in k + 1..n {
            if rows & (1 << i) == 0 {
                continue;
            }
            let v = m[i * n + j];
            let mut nv = v;
            for q in 0..L {
                let sel = piv[q] == i;
                acc[q] = if sel { v[q] } else { acc[q] };
                nv[q] = if sel { old[q] } else { v[q] };
            }
            m[i * n + j] = nv;
        }
        m[k * n + j] = acc;
    }
}

/// Row i -= f row k over columns from..n, in the lanes where f != 0 (the scalar code skips the
/// update for a zero multiplier, which matters for signed zeros and non-finite entries).
#[inline(always)]
fn eliminate<const L: usize>(n: usize, m: &mut [V<L>], i: usize, k: usize, f: &V<L>, from: usize) {
    for j in from..n {
        let (a, b) = (m[i * n + j], m[k * n + j]);
        let mut r = a;
        for q in 0..L {
            let u = a[q] - f[q] * b[q];
            r[q] = if f[q] != 0.0 { u } else { a[q] };
        }
        m[i * n + j] = r;
    }
}

/// `linalg::gj_inverse`: z := y^{-1}, returns |det y|; lanes with a zero or non-finite pivot
/// are cleared in `ok`, lanes whose determinant left the plain range in `plain`. Columns of the
/// work matrix left of the pivot are never read again, so they are not updated.
#[inline(always)]
fn gj_inverse<const L: usize>(
    n: usize,
    y: &[V<L>],
    t: &mut [V<L>],
    z: &mut [V<L>],
    ok: &mut Mask<L>,
    plain: &mut Mask<L>,
    range: (f64, f64),
) -> V<L> {
    let (y, t, z) = (&y[..n * n], &mut t[..n * n], &mut z[..n * n]);
    let mut det = [1.0; L];
    t.copy_from_slice(y);
    for i in 0..n {
        for j in 0..n {
            z[i * n + j] = if i == j { [1.0; L] } else { [0.0f64; L] };
        }
    }
    for k in 0..n {
        let (best, piv) = pivot(n, t, k);
        for q in 0..L {
            ok[q] &= bit((best[q] != 0.0) & best[q].is_finite());
        }
        exchange(n, t, k, &piv, k);
        exchange(n, z, k, &piv, 0);
        plain_mul(&mut det, plain, &best, range);
        let tk = t[k * n + k];
        let mut ip = [0.0f64; L];
        for q in 0..L {
            ip[q] = 1.0 / tk[q];
        }
        for j in k + 1..n {
            for q in 0..L {
                t[k * n + j][q] *= ip[q];
            }
        }
        for j in 0..n {
            for q in 0..L {
                z[k * n + j][q] *= ip[q];
            }
        }
        for i in 0..n {
            if i == k {
                continue;
            }
            let f = t[i * n + k];
            eliminate(n, t, i, k, &f, k + 1);
            eliminate(n, z, i, k, &f, 0);
        }
    }
    det
}

/// The cycle of a band, as the kernels read it.
#[derive(Clone, Copy)]
struct Band<'a> {
    a: &'a [usize],
    b: &'a [usize],
    z: &'a [usize],
}

impl<const L: usize> Bufs<L> {
    fn band(&self) -> Band<'_> {
        Band {
            a: &self.band_a,
            b: &self.band_b,
            z: &self.band_z,
        }
    }
}

/// `band::det` at the point `x`, every lane: det Y (signed); lanes where it is zero or not finite
/// are cleared in `ok` (`BandDet::Singular`), lanes where an entry is out of `band::ENTRY_LO`..
/// `ENTRY_HI` or det out of `range` in `plain` (`BandDet::NotPlain`).
#[inline(always)]
#[allow(clippy::manual_range_contains)] // `&` of comparisons: branch-free, so the loop vectorises
fn band_det<const L: usize>(
    n: usize,
    band: Band<'_>,
    x: &[V<L>],
    ok: &mut Mask<L>,
    plain: &mut Mask<L>,
    range: (f64, f64),
) -> V<L> {
    let (mut pa, mut pb) = ([1.0f64; L], [1.0f64; L]);
    for k in 0..n {
        let (xa, xb) = (&x[band.a[k]], &x[band.b[k]]);
        for q in 0..L {
            plain[q] &= bit(entry_plain(xa[q]) & entry_plain(xb[q]));
            pa[q] *= xa[q];
            pb[q] *= xb[q];
        }
    }
    let mut d = [0.0f64; L];
    for q in 0..L {
        d[q] = if n % 2 == 1 {
            pa[q] + pb[q]
        } else {
            pa[q] - pb[q]
        };
        let a = d[q].abs();
        ok[q] &= bit((a != 0.0) & a.is_finite());
        plain[q] &= bit((a >= range.0) & (a <= range.1));
    }
    d
}

/// `band::inverse` at the point `x`, every lane: z := Y^{-1} (row-major), returns |det Y|; `ok`
/// and `plain` as `band_det` clears them (the products of plain entries need no test of their own).
#[inline(always)]
fn band_inverse<const L: usize>(
    n: usize,
    band: Band<'_>,
    x: &[V<L>],
    z: &mut [V<L>],
    ok: &mut Mask<L>,
    plain: &mut Mask<L>,
    range: (f64, f64),
) -> V<L> {
    let d = band_det(n, band, x, ok, plain, range);
    let (mut inv, mut da) = ([0.0f64; L], [0.0f64; L]);
    for q in 0..L {
        inv[q] = 1.0 / d[q];
        da[q] = d[q].abs();
    }
    // every position is < n * n (asserted once per group, in `resize`)
    assert!(n <= MAX_N && band.z.len() == n * n && z.len() >= n * n);
    let mut ap = [[1.0f64; L]; MAX_N];
    for j in 0..n {
        // ap[len] = a_{j+1} ... a_{j+len}
        for len in 1..n {
            let xa = &x[band.a[(j + len) % n]];
            for q in 0..L {
                ap[len][q] = ap[len - 1][q] * xa[q];
            }
        }
        let mut bp = [1.0f64; L];
        for k in 0..n {
            if k > 0 {
                let xb = &x[band.b[(j + n - k) % n]];
                for q in 0..L {
                    bp[q] *= xb[q];
                }
            }
            let am = &ap[n - 1 - k];
            let mut v = [0.0f64; L];
            for q in 0..L {
                let e = (bp[q] * am[q]) * inv[q];
                v[q] = if k % 2 == 1 { -e } else { e };
            }
            // SAFETY: every position is < n * n <= z.len() (asserted here and in `resize`)
            unsafe {
                *z.get_unchecked_mut(*band.z.get_unchecked(j * n + k)) = v;
            }
        }
    }
    da
}

/// `linalg::spd_inverse_from_chol`: p := (L L^T)^{-1}, t scratch.
#[inline(always)]
fn spd_inverse<const L: usize>(n: usize, l: &[V<L>], p: &mut [V<L>], t: &mut [V<L>]) {
    // t = L^{-1}: its upper triangle is never written and stays zero
    let (l, p, t) = (&l[..n * n], &mut p[..n * n], &mut t[..n * n]);
    for c in 0..n {
        for i in c..n {
            let mut s = if i == c { [1.0; L] } else { [0.0f64; L] };
            for k in c..i {
                let (a, b) = (l[i * n + k], t[k * n + c]);
                for q in 0..L {
                    s[q] -= a[q] * b[q];
                }
            }
            let d = l[i * n + i];
            for q in 0..L {
                s[q] /= d[q];
            }
            t[i * n + c] = s;
        }
    }
    for i in 0..n {
        for j in 0..=i {
            let mut s = [0.0f64; L];
            for k in i..n {
                let (a, b) = (t[k * n + i], t[k * n + j]);
                for q in 0..L {
                    s[q] += a[q] * b[q];
                }
            }
            p[i * n + j] = s;
            p[j * n + i] = s;
        }
    }
}

/// max |v| over the entries, per lane, as `newton::max_abs` (four running maxima: the same
/// value as one fold from 0, without one chain of dependent comparisons).
#[inline(always)]
fn max_abs<const L: usize>(v: &[V<L>]) -> V<L> {
    let mut m = [[0.0f64; L]; 4];
    let mut quads = v.chunks_exact(4);
    for c in &mut quads {
        for k in 0..4 {
            for q in 0..L {
                m[k][q] = m[k][q].max(c[k][q].abs());
            }
        }
    }
    for (k, e) in quads.remainder().iter().enumerate() {
        for q in 0..L {
            m[k][q] = m[k][q].max(e[q].abs());
        }
    }
    let mut r = [0.0f64; L];
    for q in 0..L {
        r[q] = m[0][q].max(m[1][q]).max(m[2][q].max(m[3][q]));
    }
    r
}

/// `n` is `b.n`, passed by the caller as a compile-time constant where it can be (then every loop
/// over the n x n matrices unrolls and needs no bounds checks).
/// `Smooth::derivs` of the single-instance objective at `b.x`, every lane: F, gradient, Hessian,
/// gradient scale, max |g| and floored max |H| into `b`; per-lane outcome in `b.res`.
#[inline(always)]
pub fn derivs<const L: usize>(b: &mut Bufs<L>, n: usize, free: &[(usize, usize)]) {
    let nv = b.nv;
    let range = (b.lo, b.hi);
    debug_assert!(n == b.n && free.iter().all(|&(i, j)| i < n && j < n));
    fill_y(n, free, &b.x, &mut b.y);
    c_plus_yyt(n, &b.c, &b.y, &mut b.m, (&b.yyt_k, &b.yyt_off));
    let mut ok = all_set::<L>();
    let mut plain = all_set::<L>();
    cholesky(n, &b.m, &mut b.l, &mut ok);
    // chol_logdet: 2 ln(prod l_ii)
    let mut pl = [1.0; L];
    for i in 0..n {
        let d = b.l[i * n + i];
        plain_mul(&mut pl, &mut plain, &d, range);
    }
    let dy = if b.band_a.is_empty() {
        gj_inverse(n, &b.y, &mut b.t, &mut b.z, &mut ok, &mut plain, range)
    } else {
        let band = Band {
            a: &b.band_a,
            b: &b.band_b,
            z: &b.band_z,
        };
        band_inverse(n, band, &b.x, &mut b.z, &mut ok, &mut plain, range)
    };
    spd_inverse(n, &b.l, &mut b.p, &mut b.ti);
    let (p, y, r, z, sm) = (
        &b.p[..n * n],
        &b.y[..n * n],
        &mut b.r[..n * n],
        &b.z[..n * n],
        &mut b.s[..n * n],
    );
    // R = P Y, and below S = Y^T R, over the rows k where column j (i) of Y is free: the same
    // bits as the dense sums (see `c_plus_yyt`; these start at +0)
    let (ks, off) = (&b.col_k[..], &b.col_off[..]);
    assert!(off.len() > n && off[n] <= ks.len() && ks.iter().all(|&k| k < n));
    // SAFETY: j < n < off.len(), off[j + 1] <= off[n] <= ks.len() and every k < n (asserted)
    let column =
        |j: usize| unsafe { ks.get_unchecked(*off.get_unchecked(j)..*off.get_unchecked(j + 1)) };
    for i in 0..n {
        for j in 0..n {
            let mut s = [0.0f64; L];
            for &k in column(j) {
                let (a, c) = unsafe { (p.get_unchecked(i * n + k), y.get_unchecked(k * n + j)) };
                for q in 0..L {
                    s[q] += a[q] * c[q];
                }
            }
            r[i * n + j] = s;
        }
    }
    // `Scaled::ln_fd` of plain products (exponent 0); lanes that are not plain fall back anyway
    let (lpl, ldy) = (ln_lanes(&pl), ln_lanes(&dy));
    for q in 0..L {
        let ldm = 2.0 * (lpl[q] + 0.0);
        b.f[q] = (ldy[q] + 0.0) - ldm;
    }
    let mut scale = [0.0f64; L];
    for (a, &(i, j)) in free.iter().enumerate() {
        let (z, r) = (z[j * n + i], r[i * n + j]);
        let mut g = [0.0f64; L];
        for q in 0..L {
            let (t1, t2) = (z[q], 2.0 * r[q]);
            g[q] = t1 - t2;
            scale[q] = scale[q].max(t1.abs()).max(t2.abs());
        }
        b.g[a] = g;
    }
    b.scale = scale;
    // S = Y^T R (symmetric)
    for i in 0..n {
        for j in 0..=i {
            let mut s = [0.0f64; L];
            for &k in column(i) {
                let (a, c) = unsafe { (y.get_unchecked(k * n + i), r.get_unchecked(k * n + j)) };
                for q in 0..L {
                    s[q] += a[q] * c[q];
                }
            }
            sm[i * n + j] = s;
            sm[j * n + i] = s;
        }
    }
    // the Hessian's lower triangle (the only part `factor` reads; `lower_to_full` mirrors it for
    // the scalar code), with max |H| taken on the way in four running maxima: the entries above
    // the diagonal are the same values, so the maximum is the one over the whole matrix that
    // `newton::max_abs` gives, without a second pass over 144 entries (max_abs over the stored
    // matrix had been 7 % of the kernel at n = 6). Every index comes from the pattern (< n,
    // checked by the caller's `serves` and asserted here once), and a, bb < nv = h's side.
    assert!(free.iter().all(|&(i, j)| i < n && j < n) && b.h.len() >= nv * nv && free.len() == nv);
    let (sm, r) = (&*sm, &*r);
    let at = |m: &[V<L>], i: usize| unsafe { *m.get_unchecked(i) };
    let mut hm = [[0.0f64; L]; 4];
    let mut e = 0;
    for (a, &(i, j)) in free.iter().enumerate() {
        for (bb, &(k, l)) in free.iter().enumerate().take(a + 1) {
            let delta = if j == l { 1.0 } else { 0.0 };
            let (zjk, zli, pik, slj, ril, rkj) = (
                at(z, j * n + k),
                at(z, l * n + i),
                at(p, i * n + k),
                at(sm, l * n + j),
                at(r, i * n + l),
                at(r, k * n + j),
            );
            let mut v = [0.0f64; L];
            let acc = &mut hm[e & 3];
            for q in 0..L {
                v[q] = -zjk[q] * zli[q] - 2.0 * (pik[q] * (delta - slj[q]) - ril[q] * rkj[q]);
                acc[q] = acc[q].max(v[q].abs());
            }
            e += 1;
            // SAFETY: a, bb < nv and h.len() >= nv * nv (asserted above)
            unsafe {
                *b.h.get_unchecked_mut(a * nv + bb) = v;
            }
        }
    }
    b.gn = max_abs(&b.g[..nv]);
    for q in 0..L {
        b.hmax[q] = (hm[0][q].max(hm[1][q]))
            .max(hm[2][q].max(hm[3][q]))
            .max(1e-300);
    }
    for q in 0..L {
        b.res[q] = if ok[q] == 0 {
            NONE
        } else if plain[q] == 0 {
            FALLBACK
        } else {
            OK
        };
    }
}

/// `Smooth::value` of the single-instance objective at `b.xt` = `b.x` + `b.step` `b.dir`, every
/// lane, into `b.ft` and `b.res`.
#[inline(always)]
#[allow(clippy::manual_range_contains)] // `&` of comparisons: branch-free
pub fn value<const L: usize>(b: &mut Bufs<L>, n: usize, free: &[(usize, usize)]) {
    let nv = b.nv;
    let range = (b.lo, b.hi);
    debug_assert!(n == b.n);
    for k in 0..nv {
        let (x, p) = (b.x[k], b.dir[k]);
        let mut v = [0.0f64; L];
        for q in 0..L {
            v[q] = x[q] + b.step[q] * p[q];
        }
        b.xt[k] = v;
    }
    fill_y(n, free, &b.xt, &mut b.y);
    c_plus_yyt(n, &b.c, &b.y, &mut b.m, (&b.yyt_k, &b.yyt_off));
    let mut ok = all_set::<L>();
    let mut plain = all_set::<L>();
    let dm = ldl_det(n, &mut b.m, &mut ok, &mut plain, range);
    // |det Y|: the band's closed form (`band::det`), or lu_abs_det(Y)
    let (dy, nonzero) = if !b.band_a.is_empty() {
        let mut d = band_det(n, b.band(), &b.xt, &mut ok, &mut plain, range);
        for v in d.iter_mut() {
            *v = v.abs();
        }
        (d, all_set::<L>())
    } else {
        // lu_abs_det(Y)
        let t = &mut b.t[..n * n];
        t.copy_from_slice(&b.y[..n * n]);
        let mut dy = [1.0; L];
        let mut nonzero = all_set::<L>();
        for k in 0..n {
            let (best, piv) = pivot(n, t, k);
            for q in 0..L {
                nonzero[q] &= bit(best[q] != 0.0);
            }
            exchange(n, t, k, &piv, k);
            let pv = t[k * n + k];
            plain_mul(&mut dy, &mut plain, &best, range);
            for i in k + 1..n {
                let a = t[i * n + k];
                let mut l = [0.0f64; L];
                for q in 0..L {
                    l[q] = a[q] / pv[q];
                }
                eliminate(n, t, i, k, &l, k + 1);
            }
        }
        (dy, nonzero)
    };
    let (ft, in_range) = ln_ratio(&dy, &dm, range);
    for q in 0..L {
        b.ft[q] = ft[q];
        b.res[q] = if (ok[q] & nonzero[q]) == 0 {
            NONE
        } else if (plain[q] & in_range[q]) == 0 {
            FALLBACK
        } else {
            OK
        };
    }
}

/// `linalg::ldl_det(m, 0)` in place: det(m) as the plain product of the pivots (`plain` cleared
/// where a product left `range`, `ok` where a pivot failed).
#[inline(always)]
pub(super) fn ldl_det<const L: usize>(
    n: usize,
    m: &mut [V<L>],
    ok: &mut Mask<L>,
    plain: &mut Mask<L>,
    range: (f64, f64),
) -> V<L> {
    let m = &mut m[..n * n];
    for j in 0..n {
        let orig = m[j * n + j];
        let mut d = orig;
        for k in 0..j {
            let (l, mkk) = (m[j * n + k], m[k * n + k]);
            for q in 0..L {
                d[q] -= l[q] * l[q] * mkk[q];
            }
        }
        for q in 0..L {
            ok[q] &= bit((d[q] > 0.0 * orig[q]) & d[q].is_finite());
        }
        m[j * n + j] = d;
        let mut inv = [0.0f64; L];
        for q in 0..L {
            inv[q] = 1.0 / d[q];
        }
        for i in j + 1..n {
            let mut s = m[i * n + j];
            for k in 0..j {
                let (a, c, e) = (m[i * n + k], m[j * n + k], m[k * n + k]);
                for q in 0..L {
                    s[q] -= a[q] * c[q] * e[q];
                }
            }
            for q in 0..L {
                s[q] *= inv[q];
            }
            m[i * n + j] = s;
        }
    }
    // det(m): the pivots' product in their order, as `linalg::ldl_det` takes it, once they are
    // all known. Taken inside the loop, pivot by pivot, the product's lanes had been compiled to
    // scalars on the stack, gathered into vectors at every pivot (band at n = 6: 464.1 M ->
    // 456.0 M solver instructions for 4 000 instances).
    let mut dm = [1.0; L];
    for j in 0..n {
        plain_mul(&mut dm, plain, &m[j * n + j], range);
    }
    dm
}

/// `dy.div(dm).ln_fd()` of plain `Scaled` numbers: ln(dy / dm), and whether the ratio stayed in
/// `range` (else `Scaled::div` would have renormalised it).
#[inline(always)]
pub(super) fn ln_ratio<const L: usize>(dy: &V<L>, dm: &V<L>, range: (f64, f64)) -> (V<L>, Mask<L>) {
    let mut r = [0.0f64; L];
    for q in 0..L {
        r[q] = dy[q] * (1.0 / dm[q]);
    }
    let lr = ln_lanes(&r);
    let (mut ft, mut in_range) = ([0.0f64; L], [0u64; L]);
    for q in 0..L {
        ft[q] = lr[q] + 0.0;
        in_range[q] = bit((r[q] >= range.0) & (r[q] <= range.1));
    }
    (ft, in_range)
}

/// Factors -H + mu I (`newton::ldl_in_place`, relative floor `rel`) and solves L D L^T dir = g
/// (`newton::ldl_solve`), every lane; `res` is OK where the factorisation succeeded. `second`:
/// also L D L^T dir2 = dir, the uniqueness test's second solve (`newton::neg_definite`).
#[inline(always)]
pub fn factor<const L: usize>(b: &mut Bufs<L>, second: bool) {
    // The free-entry counts of the cyclic bands the lanes serve (2n, n = 4..8) get their size as a
    // constant: the loops unroll with no bounds checks, the same operations in the same order (so
    // the same bits). Only these five: one arm per size is inlined into every solver (each n,
    // instruction set and lane count), and every size up to 21 had doubled the crate's build time.
    match b.nv {
        8 => factor_n::<L, 8>(b, second),
        10 => factor_n::<L, 10>(b, second),
        12 => factor_n::<L, 12>(b, second),
        14 => factor_n::<L, 14>(b, second),
        16 => factor_n::<L, 16>(b, second),
        _ => factor_n::<L, 0>(b, second),
    }
}

/// `factor` with the size a constant `NV` (0: `b.nv`, known at run time).
#[inline(always)]
fn factor_n<const L: usize, const NV: usize>(b: &mut Bufs<L>, second: bool) {
    debug_assert!(NV == 0 || NV == b.nv);
    let nv = if NV > 0 { NV } else { b.nv };
    // the factor is built from -H entry by entry as it is first read (`ldl_in_place` gets a copy
    // of -H first; negation is exact, so the values are the same)
    let (a, h, dinv, wk) = (
        &mut b.chol[..nv * nv],
        &b.h[..nv * nv],
        &mut b.dinv[..nv],
        &mut b.wk[..nv],
    );
    let neg = |v: V<L>| {
        let mut r = v;
        for q in 0..L {
            r[q] = -v[q];
        }
        r
    };
    let mu = b.mu;
    let mut dmax = [0.0f64; L];
    for i in 0..nv {
        let d = neg(h[i * nv + i]);
        for q in 0..L {
            dmax[q] = dmax[q].max(d[q]);
        }
    }
    let mut floor = [0.0f64; L];
    for q in 0..L {
        floor[q] = b.rel[q] * (dmax[q] + mu[q]).max(f64::MIN_POSITIVE);
    }
    b.dmax = dmax;
    let mut ok = all_set::<L>();
    // L D L^T: the pivots on the diagonal, their reciprocals to `dinv` (as `ldl_in_place`)
    for j in 0..nv {
        let mut d = neg(h[j * nv + j]);
        for q in 0..L {
            d[q] += mu[q];
        }
        for k in 0..j {
            let (l, dk) = (a[j * nv + k], a[k * nv + k]);
            for q in 0..L {
                wk[k][q] = l[q] * dk[q];
                d[q] -= l[q] * wk[k][q];
            }
        }
        let mut inv = [0.0f64; L];
        for q in 0..L {
            ok[q] &= bit((d[q] > floor[q]) & d[q].is_finite());
            inv[q] = 1.0 / d[q];
        }
        a[j * nv + j] = d;
        dinv[j] = inv;
        for i in j + 1..nv {
            let mut s = neg(h[i * nv + j]);
            for k in 0..j {
                let (u, w) = (a[i * nv + k], wk[k]);
                for q in 0..L {
                    s[q] -= u[q] * w[q];
                }
            }
            for q in 0..L {
                s[q] *= inv[q];
            }
            a[i * nv + j] = s;
        }
    }
    let p = &mut b.dir[..nv];
    p.copy_from_slice(&b.g[..nv]);
    ldl_solve(a, dinv, nv, p);
    if second {
        let p2 = &mut b.dir2[..nv];
        p2.copy_from_slice(&b.dir[..nv]);
        ldl_solve(a, dinv, nv, p2);
    }
    for q in 0..L {
        b.res[q] = if ok[q] != 0 { OK } else { NONE };
    }
}

/// L D L^T p = p in place (`newton::ldl_solve`'s operations, in its order): forward with dot
/// products, D^-1, backward by columns.
#[inline(always)]
fn ldl_solve<const L: usize>(a: &[V<L>], dinv: &[V<L>], nv: usize, p: &mut [V<L>]) {
    for i in 0..nv {
        let mut dot = [0.0f64; L];
        for k in 0..i {
            let (l, v) = (a[i * nv + k], p[k]);
            for q in 0..L {
                dot[q] += l[q] * v[q];
            }
        }
        for q in 0..L {
            p[i][q] -= dot[q];
        }
    }
    for i in 0..nv {
        let d = dinv[i];
        for q in 0..L {
            p[i][q] *= d[q];
        }
    }
    for i in (0..nv).rev() {
        let xi = p[i];
        for k in 0..i {
            let l = a[i * nv + k];
            for q in 0..L {
                p[k][q] -= l[q] * xi[q];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lanes' inverse is `linalg::gj_inverse` bit for bit (what `Bufs::inverse_entry` hands to
    /// the pruning test in place of the scalar inverse), pivoting included: entries of both signs
    /// and very different sizes, exact zeros (skipped eliminations), a singular lane.
    #[test]
    fn lane_inverse_is_the_scalar_inverse_bitwise() {
        inverse_check::<NARROW>();
        inverse_check::<LANES>();
    }

    fn inverse_check<const L: usize>() {
        let mut lcg = crate::test_rng::Lcg(31);
        for n in 1..=MAX_N {
            for _ in 0..30 {
                let y: Vec<V<L>> = (0..n * n)
                    .map(|_| {
                        std::array::from_fn(|_| {
                            let u = lcg.unit();
                            if u < 0.2 {
                                0.0
                            } else {
                                (lcg.unit() - 0.5) * (8.0 * lcg.unit() - 4.0).exp()
                            }
                        })
                    })
                    .collect();
                let mut y = y;
                if n > 1 {
                    // lane 0: row 1 a multiple of row 0 (singular)
                    for j in 0..n {
                        y[n + j][0] = 3.0 * y[j][0];
                    }
                }
                let (mut t, mut z) = (vec![[0.0; L]; n * n], vec![[0.0; L]; n * n]);
                let (mut ok, mut plain) = (all_set::<L>(), all_set::<L>());
                gj_inverse(
                    n,
                    &y,
                    &mut t,
                    &mut z,
                    &mut ok,
                    &mut plain,
                    (0.0, f64::INFINITY),
                );
                for q in 0..L {
                    let a = nalgebra::DMatrix::from_fn(n, n, |i, j| y[i * n + j][q]);
                    let (mut w, mut inv) = (a.clone(), a.clone());
                    let got = crate::linalg::gj_inverse(&a, &mut w, &mut inv);
                    assert_eq!(got.is_some(), ok[q] != 0, "n {n} lane {q}");
                    if ok[q] != 0 {
                        for i in 0..n {
                            for j in 0..n {
                                assert_eq!(
                                    z[i * n + j][q].to_bits(),
                                    inv[(i, j)].to_bits(),
                                    "n {n} lane {q} ({i}, {j})"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// Each lane's rows k and piv swapped, one lane at a time: what `exchange` must equal.
    fn by_lane<const L: usize>(
        n: usize,
        m: &[V<L>],
        k: usize,
        piv: &[usize; L],
        from: usize,
    ) -> Vec<V<L>> {
        let mut out = m.to_vec();
        for q in 0..L {
            for j in from..n {
                let (a, b) = (out[k * n + j][q], out[piv[q] * n + j][q]);
                out[k * n + j][q] = b;
                out[piv[q] * n + j][q] = a;
            }
        }
        out
    }

    #[test]
    fn exchange_swaps_each_lanes_pivot_row_with_row_k() {
        exchange_check::<NARROW>();
        exchange_check::<LANES>();
    }

    fn exchange_check<const L: usize>() {
        let mut lcg = crate::test_rng::Lcg(7);
        let mut next = || (lcg.next_u64() >> 33) as usize;
        for n in 1..=MAX_N {
            for k in 0..n {
                for from in [0, k] {
                    for _ in 0..20 {
                        let m: Vec<V<L>> = (0..n * n)
                            .map(|e| std::array::from_fn(|q| (e * L + q) as f64))
                            .collect();
                        // pivots from row k down, some lanes keeping row k
                        let piv: [usize; L] = std::array::from_fn(|_| k + next() % (n - k));
                        let mut got = m.clone();
                        exchange(n, &mut got, k, &piv, from);
                        assert_eq!(got, by_lane(n, &m, k, &piv, from), "n {n} k {k} {piv:?}");
                    }
                }
            }
        }
    }
}
