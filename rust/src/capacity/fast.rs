//! The hot loop for the common case: one mechanism against a contiguous batch of structure
//! matrices, at a fixed n.
//!
//! Everything that depends on the mechanism only is hoisted out of the loop, and each element runs
//! the same algorithm as `ratio_one` (LU with partial pivoting for |det A|, LDL^T of
//! M_m + B B^T, the same operations in the same order) on plain stack arrays, with the `Scaled`
//! products kept as plain f64s. Instead of branching, every condition under which the general path
//! would do something else (a singular or non-finite A, huge entries, a cancelled LDL^T pivot, a
//! partial product outside `Scaled`'s plain range) clears one flag; an element whose flag is clear
//! is recomputed by the general path. So results are bit for bit those of the general path, and
//! depend on nothing but the element itself.

use nalgebra::Const;
use rayon::prelude::*;

use super::{
    bad_error, first_of, general_value, Bad, CapacityArgs, Setup, Work, FAST_PIVOT_FLOOR, HUGE,
};
use crate::broadcast::MAX_OPERANDS;
use crate::dispatch::CHUNK;
use crate::error::Result;
use crate::linalg::{RENORM_HI, RENORM_LO};

/// Rotor inertias below this square root could let an A with |A sqrt(D)| <= HUGE have entries
/// near overflow; the elimination below skips no zero multipliers, which is exact only while no
/// entry overflows (|A| <= HUGE / MIN_SQRT_D = 1e250, times at most 2^(n-1) growth).
const MIN_SQRT_D: f64 = 1e-100;

/// The mechanism, hoisted out of the loop.
pub(super) struct Hoisted<const N: usize> {
    /// M_m as symmetrized by validation (lower triangle used).
    mm: [[f64; N]; N],
    /// sqrt of the rotor inertias.
    sd: [f64; N],
    /// Linear path: the mantissas of the J and W_phi factors (their exponents are zero).
    cj: f64,
    cw: f64,
    /// Log path: 0.5 log det J^T W J and 0.5 sum log w.
    hj: f64,
    hw: f64,
}

impl<const N: usize> Hoisted<N> {
    /// `None` unless the batch is one mechanism against a contiguous A whose item k is output k.
    pub(super) fn new(s: &Setup<Const<N>>, args: &CapacityArgs, log: bool) -> Option<Self> {
        let p = &s.p;
        let one = p.mm.len() == 1
            && p.half_ld_j.len() == 1
            && p.rotor.sum_log.len() == 1
            && p.w.sum_log.len() == 1
            && s.c_j.len() == 1
            && s.c_w.len() == 1;
        // with every mechanism operand a single item, the broadcast shape is A's batch shape
        // padded with ones, so output k reads A item k
        if !one || args.a.count() != s.bc.total || args.a.item_len != N * N {
            return None;
        }
        if !log && (s.c_j[0].e != 0.0 || s.c_w[0].e != 0.0) {
            return None;
        }
        let mut sd = [0.0; N];
        sd.copy_from_slice(p.rotor.sqrt_item(0));
        if !sd.iter().all(|&x| x >= MIN_SQRT_D) {
            return None;
        }
        let mut mm = [[0.0; N]; N];
        for (i, row) in mm.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                *x = p.mm[0].m[(i, j)];
            }
        }
        Some(Hoisted {
            mm,
            sd,
            cj: s.c_j[0].m,
            cw: s.c_w[0].m,
            hj: p.half_ld_j[0],
            hw: 0.5 * p.w.sum_log[0],
        })
    }
}

/// A few numbers side by side, one per lane, and the operations the kernel needs. Every operation
/// acts lane by lane with the scalar IEEE operation (no FMA, no reassociation), so each lane computes
/// exactly what the scalar kernel (`Scalar`) computes: results do not depend on the lane width.
trait Lanes: Copy {
    type M: Copy;
    const L: usize;
    /// lane l := src[l * stride + off]
    fn load(src: &[f64], stride: usize, off: usize) -> Self;
    fn splat(x: f64) -> Self;
    fn add(self, o: Self) -> Self;
    fn sub(self, o: Self) -> Self;
    fn mul(self, o: Self) -> Self;
    fn div(self, o: Self) -> Self;
    fn abs(self) -> Self;
    fn gt(self, o: Self) -> Self::M;
    fn le(self, o: Self) -> Self::M;
    fn eq(self, o: Self) -> Self::M;
    fn and(a: Self::M, b: Self::M) -> Self::M;
    fn yes() -> Self::M;
    /// `m ? a : b`
    fn select(m: Self::M, a: Self, b: Self) -> Self;
    fn store(self, out: &mut [f64; 4]);
    /// bit l set when lane l of `m` is true
    fn bits(m: Self::M) -> u32;
    /// Lane-wise `Scaled::is_plain`.
    #[inline(always)]
    fn plain(self) -> Self::M {
        Self::and(
            self.le(Self::splat(RENORM_HI)),
            Self::splat(RENORM_LO).le(self),
        )
    }
}

/// One lane: plain scalar code (the portable path).
#[derive(Clone, Copy)]
struct Scalar(f64);

impl Lanes for Scalar {
    type M = bool;
    const L: usize = 1;
    #[inline(always)]
    fn load(src: &[f64], _stride: usize, off: usize) -> Self {
        Scalar(src[off])
    }
    #[inline(always)]
    fn splat(x: f64) -> Self {
        Scalar(x)
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Scalar(self.0 + o.0)
    }
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        Scalar(self.0 - o.0)
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        Scalar(self.0 * o.0)
    }
    #[inline(always)]
    fn div(self, o: Self) -> Self {
        Scalar(self.0 / o.0)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        Scalar(self.0.abs())
    }
    #[inline(always)]
    fn gt(self, o: Self) -> bool {
        self.0 > o.0
    }
    #[inline(always)]
    fn le(self, o: Self) -> bool {
        self.0 <= o.0
    }
    #[inline(always)]
    fn eq(self, o: Self) -> bool {
        self.0 == o.0
    }
    #[inline(always)]
    fn and(a: bool, b: bool) -> bool {
        a & b
    }
    #[inline(always)]
    fn yes() -> bool {
        true
    }
    #[inline(always)]
    fn select(m: bool, a: Self, b: Self) -> Self {
        if m {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn store(self, out: &mut [f64; 4]) {
        out[0] = self.0;
    }
    #[inline(always)]
    fn bits(m: bool) -> u32 {
        m as u32
    }
}

/// Four lanes in an AVX register. Only ever called (inlined) from `chunk_avx2`, which is compiled
/// with AVX2 enabled and entered only after the CPU was checked to have it.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Avx(std::arch::x86_64::__m256d);

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
impl Lanes for Avx {
    type M = std::arch::x86_64::__m256d;
    const L: usize = 4;
    #[inline(always)]
    fn load(src: &[f64], stride: usize, off: usize) -> Self {
        let (a, b, c, d) = (
            src[off],
            src[stride + off],
            src[2 * stride + off],
            src[3 * stride + off],
        );
        // SAFETY (all methods): AVX is available wherever this type is used (see above)
        unsafe { Avx(std::arch::x86_64::_mm256_set_pd(d, c, b, a)) }
    }
    #[inline(always)]
    fn splat(x: f64) -> Self {
        unsafe { Avx(std::arch::x86_64::_mm256_set1_pd(x)) }
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        unsafe { Avx(std::arch::x86_64::_mm256_add_pd(self.0, o.0)) }
    }
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        unsafe { Avx(std::arch::x86_64::_mm256_sub_pd(self.0, o.0)) }
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        unsafe { Avx(std::arch::x86_64::_mm256_mul_pd(self.0, o.0)) }
    }
    #[inline(always)]
    fn div(self, o: Self) -> Self {
        unsafe { Avx(std::arch::x86_64::_mm256_div_pd(self.0, o.0)) }
    }
    #[inline(always)]
    fn abs(self) -> Self {
        use std::arch::x86_64::*;
        unsafe { Avx(_mm256_andnot_pd(_mm256_set1_pd(-0.0), self.0)) }
    }
    #[inline(always)]
    fn gt(self, o: Self) -> Self::M {
        use std::arch::x86_64::*;
        // ordered, quiet: false for NaN, as the scalar `>`
        unsafe { _mm256_cmp_pd::<_CMP_GT_OQ>(self.0, o.0) }
    }
    #[inline(always)]
    fn le(self, o: Self) -> Self::M {
        use std::arch::x86_64::*;
        unsafe { _mm256_cmp_pd::<_CMP_LE_OQ>(self.0, o.0) }
    }
    #[inline(always)]
    fn eq(self, o: Self) -> Self::M {
        use std::arch::x86_64::*;
        unsafe { _mm256_cmp_pd::<_CMP_EQ_OQ>(self.0, o.0) }
    }
    #[inline(always)]
    fn and(a: Self::M, b: Self::M) -> Self::M {
        unsafe { std::arch::x86_64::_mm256_and_pd(a, b) }
    }
    #[inline(always)]
    fn yes() -> Self::M {
        use std::arch::x86_64::*;
        unsafe { _mm256_castsi256_pd(_mm256_set1_epi64x(-1)) }
    }
    #[inline(always)]
    fn select(m: Self::M, a: Self, b: Self) -> Self {
        unsafe { Avx(std::arch::x86_64::_mm256_blendv_pd(b.0, a.0, m)) }
    }
    #[inline(always)]
    fn store(self, out: &mut [f64; 4]) {
        unsafe { std::arch::x86_64::_mm256_storeu_pd(out.as_mut_ptr(), self.0) }
    }
    #[inline(always)]
    fn bits(m: Self::M) -> u32 {
        unsafe { std::arch::x86_64::_mm256_movemask_pd(m) as u32 }
    }
}

/// `T::L` elements side by side (lane l reads `src[l * N * N..]`): the values, and a bit per lane
/// set when it is exactly what the general path gives (clear: recompute it by the general path).
#[inline(always)]
#[allow(clippy::needless_range_loop)] // matrix code, indices as in `lu_abs_det` / `ldl_det`
fn lanes<const N: usize, T: Lanes>(h: &Hoisted<N>, src: &[f64], log: bool) -> ([f64; 4], u32) {
    let nn = N * N;
    let mut a = [[T::splat(0.0); N]; N];
    let mut b = [[T::splat(0.0); N]; N];
    let mut ok = T::yes();
    let huge = T::splat(HUGE);
    for i in 0..N {
        for j in 0..N {
            let x = T::load(src, nn, i * N + j);
            a[i][j] = x;
            let y = x.mul(T::splat(h.sd[j]));
            b[i][j] = y;
            // false for NaN too (though a NaN also fails the LDL^T pivot test below)
            ok = T::and(ok, y.abs().le(huge));
        }
    }

    // |det A|: LU with partial pivoting, as `lu_abs_det`: the first largest |a_ik| (i >= k) is the
    // pivot, its row swapped with row k. Zero multipliers are not skipped: a - 0 * x == a for finite
    // x (up to the sign of a zero, which no |pivot| sees), and no entry overflows (MIN_SQRT_D).
    let mut det_a = T::splat(1.0);
    for k in 0..N {
        let mut p = T::splat(k as f64);
        let mut best = a[k][k].abs();
        for (i, row) in a.iter().enumerate().skip(k + 1) {
            let v = row[k].abs();
            let gt = v.gt(best);
            best = T::select(gt, v, best);
            p = T::select(gt, T::splat(i as f64), p);
        }
        // swap rows k and p, lane by lane (columns before k are never read again)
        for i in k + 1..N {
            let sel = p.eq(T::splat(i as f64));
            for j in k..N {
                let (rk, ri) = (a[k][j], a[i][j]);
                a[k][j] = T::select(sel, ri, rk);
                a[i][j] = T::select(sel, rk, ri);
            }
        }
        let piv = a[k][k];
        // a zero pivot (singular A) fails here, leaving A.C. = 0 to the general path
        det_a = det_a.mul(best);
        ok = T::and(ok, det_a.plain());
        for i in k + 1..N {
            let l = a[i][k].div(piv);
            for j in k + 1..N {
                a[i][j] = a[i][j].sub(l.mul(a[k][j]));
            }
        }
    }

    // det(M_m + B B^T) by LDL^T, as `ldl_det` with the pivot floor FAST_PIVOT_FLOOR
    let mut m = [[T::splat(0.0); N]; N];
    for i in 0..N {
        for j in 0..=i {
            let mut s = T::splat(h.mm[i][j]);
            for k in 0..N {
                s = s.add(b[i][k].mul(b[j][k]));
            }
            m[i][j] = s;
        }
    }
    let mut det_m = T::splat(1.0);
    for j in 0..N {
        let orig = m[j][j];
        let mut d = orig;
        for k in 0..j {
            let l = m[j][k];
            d = d.sub(l.mul(l).mul(m[k][k]));
        }
        // false for NaN; an infinite d fails the range test of the product
        ok = T::and(ok, d.gt(T::splat(FAST_PIVOT_FLOOR).mul(orig)));
        m[j][j] = d;
        det_m = det_m.mul(d);
        ok = T::and(ok, det_m.plain());
        if j + 1 < N {
            let inv = T::splat(1.0).div(d);
            for i in j + 1..N {
                let mut s = m[i][j];
                for k in 0..j {
                    s = s.sub(m[i][k].mul(m[j][k]).mul(m[k][k]));
                }
                m[i][j] = s.mul(inv);
            }
        }
    }

    // Scaled::div, then times(c_j).times(c_w).value() or ln() + the log terms
    let r = det_a.mul(T::splat(1.0).div(det_m));
    ok = T::and(ok, r.plain());
    let mut v = [0.0; 4];
    if log {
        r.store(&mut v);
        // r.ln() is ln(r.m) + 0.0, which is ln(r.m): a logarithm is never -0
        for v in v.iter_mut().take(T::L) {
            *v = (v.ln() + h.hj) + h.hw;
        }
    } else {
        let x = r.mul(T::splat(h.cj));
        ok = T::and(ok, x.plain());
        let x = x.mul(T::splat(h.cw));
        ok = T::and(ok, x.plain());
        x.store(&mut v);
    }
    (v, T::bits(ok))
}

/// The general path for one element (mechanism item 0).
#[cold]
#[inline(never)]
fn general<const N: usize>(
    s: &Setup<Const<N>>,
    a: &[f64],
    log: bool,
) -> std::result::Result<f64, Bad> {
    let mut w = Work::new(Const::<N>);
    general_value(&mut w, &s.p, &s.c_j, &s.c_w, &[0; MAX_OPERANDS], a, log)
}

/// Evaluates one chunk (`out[k]` from A item `start + k`, `src` its matrices), `T::L` elements at
/// a time; returns the first element the general path rejects.
#[inline(always)]
fn chunk<const N: usize, T: Lanes>(
    h: &Hoisted<N>,
    s: &Setup<Const<N>>,
    start: usize,
    out: &mut [f64],
    src: &[f64],
    log: bool,
) -> Option<(usize, usize, Bad)> {
    let nn = N * N;
    let w = T::L;
    let mut bad: Option<(usize, usize, Bad)> = None;
    let mut k0 = 0;
    let mut tail = [0.0f64; 4 * 64];
    while k0 < out.len() {
        let cnt = w.min(out.len() - k0);
        let group = if cnt == w {
            &src[k0 * nn..(k0 + w) * nn]
        } else {
            // a short last group: the missing lanes repeat the last element, and are dropped
            for l in 0..w {
                let from = (k0 + l.min(cnt - 1)) * nn;
                tail[l * nn..(l + 1) * nn].copy_from_slice(&src[from..from + nn]);
            }
            &tail[..w * nn]
        };
        let (v, ok) = lanes::<N, T>(h, group, log);
        out[k0..k0 + cnt].copy_from_slice(&v[..cnt]);
        if ok & ((1 << cnt) - 1) != (1 << cnt) - 1 {
            for l in 0..cnt {
                if ok & (1 << l) == 0 {
                    let k = k0 + l;
                    out[k] = match general(s, &src[k * nn..(k + 1) * nn], log) {
                        Ok(v) => v,
                        Err(kind) => {
                            if bad.is_none() {
                                bad = Some((start + k, start + k, kind));
                            }
                            f64::NAN
                        }
                    };
                }
            }
        }
        k0 += cnt;
    }
    bad
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(unsafe_code)]
unsafe fn chunk_avx2<const N: usize>(
    h: &Hoisted<N>,
    s: &Setup<Const<N>>,
    start: usize,
    out: &mut [f64],
    src: &[f64],
    log: bool,
) -> Option<(usize, usize, Bad)> {
    // four lanes in 256-bit vectors (no FMA: every operation stays the scalar IEEE one)
    chunk::<N, Avx>(h, s, start, out, src, log)
}

pub(super) fn run<const N: usize>(
    h: &Hoisted<N>,
    s: &Setup<Const<N>>,
    args: &CapacityArgs,
    log: bool,
) -> Result<Vec<f64>> {
    // every element is written below (`crate::pool`: a kept buffer, not fresh pages)
    let mut out: Vec<f64> = crate::pool::take_unfilled(s.bc.total);
    let data = args.a.data;
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::is_x86_feature_detected!("avx2");
    let first_bad = out
        .par_chunks_mut(CHUNK)
        .enumerate()
        .map(|(ci, out)| {
            let start = ci * CHUNK;
            let src = &data[start * N * N..(start + out.len()) * N * N];
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2 (checked above)
                return unsafe { chunk_avx2(h, s, start, out, src, log) };
            }
            chunk::<N, Scalar>(h, s, start, out, src, log)
        })
        .reduce(|| None, first_of);
    if let Some((_, ia, kind)) = first_bad {
        return Err(bad_error(kind, &args.a, ia));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::capacity::{general_loop, setup};
    use crate::shapes;

    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        }
    }

    /// Structure matrices that exercise every branch: random, integer (pivot ties, exact zeros),
    /// singular, rank-deficient, huge, tiny, badly scaled columns, nearly cancelling M.
    fn batch(n: usize, count: usize, rng: &mut Rng) -> Vec<f64> {
        let mut a = Vec::with_capacity(count * n * n);
        for c in 0..count {
            let kind = c % 9;
            let scale = match kind {
                5 => 1e60,
                6 => 1e-140,
                _ => 40.0,
            };
            let start = a.len();
            for i in 0..n {
                for j in 0..n {
                    let x = rng.next();
                    a.push(match kind {
                        1 => (3.0 * x).round(),
                        2 => {
                            if i == j {
                                (1.0 + 4.0 * x.abs()).round()
                            } else {
                                0.0
                            }
                        }
                        7 => x * 10f64.powi((j as i32 - 2) * 30),
                        _ => scale * x,
                    });
                }
            }
            if kind == 3 && n > 1 {
                // two equal rows: exactly singular
                for j in 0..n {
                    a[start + n + j] = a[start + j];
                }
            }
            if kind == 4 {
                a[start + (c / 9) % (n * n)] = 0.0;
            }
            if kind == 8 {
                // a huge column: B B^T dominates M_m
                for i in 0..n {
                    a[start + i * n] *= 1e7;
                }
            }
        }
        a
    }

    fn compare(n: usize, log: bool, w: bool, rotor_scale: f64) {
        let mut rng = Rng(n as u64 * 31 + log as u64 + 2 * w as u64);
        let mut mm = vec![0.0; n * n];
        let g: Vec<f64> = (0..n * n).map(|_| rng.next()).collect();
        for i in 0..n {
            for j in 0..n {
                let mut s = if i == j { 0.5 } else { 0.0 };
                for k in 0..n {
                    s += g[i * n + k] * g[j * n + k];
                }
                mm[i * n + j] = 100.0 * s;
            }
        }
        let jt: Vec<f64> = (0..n * n)
            .map(|k| if k % (n + 1) == 0 { 3.0 } else { 0.0 })
            .collect();
        let rotor: Vec<f64> = (0..n)
            .map(|i| rotor_scale * (0.05 + 0.01 * i as f64))
            .collect();
        let wv: Vec<f64> = (0..n).map(|i| 1.0 + i as f64).collect();
        let count = 1000 + 3; // a short last group
        let a = batch(n, count, &mut rng);
        let args = CapacityArgs {
            mm: shapes::square_matrices("Mm", &mm, &[n, n]).unwrap().0,
            jtwj: shapes::square_matrices_n("JtWJ", &jt, &[n, n], n).unwrap(),
            rotor: shapes::vectors_n("rotor_inertia", &rotor, &[n], n).unwrap(),
            a: shapes::square_matrices_n("A", &a, &[count, n, n], n).unwrap(),
            w_phi: if w {
                Some(shapes::vectors_n("w_phi", &wv, &[n], n).unwrap())
            } else {
                None
            },
            n,
        };
        check_n(n, &args, log);
    }

    fn check_n(n: usize, args: &CapacityArgs, log: bool) {
        match n {
            1 => check::<1>(args, log),
            2 => check::<2>(args, log),
            3 => check::<3>(args, log),
            4 => check::<4>(args, log),
            5 => check::<5>(args, log),
            6 => check::<6>(args, log),
            7 => check::<7>(args, log),
            8 => check::<8>(args, log),
            _ => unreachable!(),
        }
    }

    fn check<const N: usize>(args: &CapacityArgs, log: bool) {
        let s = setup(Const::<N>, args).unwrap();
        let h = Hoisted::<N>::new(&s, args, log).expect("fast path applies");
        let want = match general_loop(Const::<N>, &s, args, log) {
            Ok(v) => v,
            Err(e) => {
                let f = run(&h, &s, args, log).unwrap_err();
                assert_eq!(format!("{e}"), format!("{f}"));
                return;
            }
        };
        let nn = N * N;
        let mut scalar = vec![0.0; want.len()];
        assert!(chunk::<N, Scalar>(&h, &s, 0, &mut scalar, args.a.data, log).is_none());
        let got = run(&h, &s, args, log).unwrap();
        for k in 0..want.len() {
            assert_eq!(
                want[k].to_bits(),
                got[k].to_bits(),
                "n = {N}, log = {log}, element {k} ({:?}): general {} fast {}",
                &args.a.data[k * nn..(k + 1) * nn],
                want[k],
                got[k]
            );
            assert_eq!(
                want[k].to_bits(),
                scalar[k].to_bits(),
                "scalar lanes, element {k}"
            );
        }
    }

    #[test]
    fn fast_path_is_bit_identical_to_the_general_path() {
        for n in 1..=8 {
            for log in [false, true] {
                for w in [false, true] {
                    compare(n, log, w, 1.0);
                }
            }
            compare(n, false, false, 1e-150);
            compare(n, true, false, 1e100);
        }
    }

    #[test]
    fn fast_path_reports_the_first_non_finite_a() {
        let n = 3;
        let mm = [2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 2.0];
        let rotor = [0.1, 0.2, 0.3];
        let mut a = vec![1.0; 5000 * 9];
        for k in 0..5000 {
            a[k * 9] = 1.0 + k as f64;
        }
        a[3001 * 9 + 4] = f64::NAN;
        a[4100 * 9 + 2] = f64::INFINITY;
        let args = CapacityArgs {
            mm: shapes::square_matrices("Mm", &mm, &[3, 3]).unwrap().0,
            jtwj: shapes::square_matrices_n("JtWJ", &mm, &[3, 3], 3).unwrap(),
            rotor: shapes::vectors_n("rotor_inertia", &rotor, &[3], 3).unwrap(),
            a: shapes::square_matrices_n("A", &a, &[5000, 3, 3], 3).unwrap(),
            w_phi: None,
            n,
        };
        let e = crate::capacity::acceleration_capacity(&args, false).unwrap_err();
        assert_eq!(e.arg, "A");
        assert!(format!("{e}").contains("3001"), "{e}");
    }
}
