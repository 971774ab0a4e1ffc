//! Y on a cyclic band (two free entries in each row and column, forming one cycle): |det Y| and
//! Y^{-1} in closed form, without the pivoted elimination of `linalg::gj_inverse`.
//!
//! In the band's own orders (`structure::band_cycle`: rows p, columns q) Y is cyclic
//! bidiagonal, a_k = Y[p_k, q_k] and b_k = Y[p_k, q_{k+1 mod n}], so
//!     det = prod a + (-1)^(n+1) prod b            (up to the sign of the reordering),
//!     (Y^{-1})[q_{j-k}, p_j] = (-1)^k (b_{j-k} ... b_{j-1}) (a_{j+1} ... a_{j-k-1}) / det,
//! indices mod n, k = 0..n-1 (the a-product runs over the n - 1 - k indices outside j-k..j).
//! Each entry is a product of n - 1 entries of Y over det: no cancellation but det's own.
//!
//! Why: on the band, the pivoted elimination (per-lane pivot search and row exchanges by
//! selects) was 36 % of the lockstep kernels' instructions at n = 6, and this form needs about
//! 4 n^2 multiplications. `objective` (scalar) and `lockstep_kernels` (lanes) compute it in the
//! same operation order, so the two paths keep the same bits. Where an entry is outside
//! `ENTRY_LO`..`ENTRY_HI` (so a product could leave the plain range) or det Y is outside
//! `RENORM_LO`..`RENORM_HI` (the range in which `Scaled` is not renormalised) the scalar path takes
//! the pivoted elimination instead, and the lanes hand the instance to it.

use crate::linalg::{RENORM_HI, RENORM_LO};

/// A cyclic band's cycle as indices into the pattern's free entries.
#[derive(Clone, Debug, PartialEq)]
pub struct BandCycle {
    /// a_k = x[a[k]] is Y[p_k, q_k]; b_k = x[b[k]] is Y[p_k, q_{k+1 mod n}]
    pub a: Vec<usize>,
    pub b: Vec<usize>,
    /// (row, column) of the inverse's entry (j, k) of the formula: (q_{j-k mod n}, p_j), at
    /// `zpos[j * n + k]`
    pub zpos: Vec<(usize, usize)>,
}

impl BandCycle {
    /// From the band's orders (row p[k] free in columns q[k] and q[k + 1 mod n]) and the free list.
    pub fn new(p: &[usize], q: &[usize], free: &[(usize, usize)]) -> Self {
        let n = p.len();
        let idx = |e: (usize, usize)| {
            free.iter()
                .position(|&f| f == e)
                .expect("a band entry is free")
        };
        let mut zpos = Vec::with_capacity(n * n);
        for j in 0..n {
            for k in 0..n {
                zpos.push((q[(j + n - k) % n], p[j]));
            }
        }
        BandCycle {
            a: (0..n).map(|k| idx((p[k], q[k]))).collect(),
            b: (0..n).map(|k| idx((p[k], q[(k + 1) % n]))).collect(),
            zpos,
        }
    }

    pub fn n(&self) -> usize {
        self.a.len()
    }
}

/// What the closed form gives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BandDet {
    /// det Y (signed), every product in the plain range
    Plain(f64),
    /// det Y is zero or not finite: Y is singular (F = -inf), as `gj_inverse` says of a zero pivot
    Singular,
    /// a product left the plain range: take the pivoted elimination
    NotPlain,
}

/// Band entries within `ENTRY_LO`..`ENTRY_HI` in magnitude (or exactly zero) keep every product
/// of up to `MAX_N` of them (1e18^8 = 1e144) and each entry of Y^{-1} (a product of n - 1 of them
/// over a det in the plain range: at most 1e126 x 1e150) inside the range where f64 is exact to
/// rounding: no overflow, no subnormals.
///
/// Why the entries, not each partial product against `RENORM_LO`..`RENORM_HI`: the per-product test
/// had been 7 % of the band's solver instructions at n = 6 (n^2 tests per inverse); this is 2 n, and the
/// products themselves are unchanged. Entries outside the range (never seen on well-scaled
/// problems, whose Y entries are near 1) take the pivoted elimination, as before.
pub const ENTRY_LO: f64 = 1e-18;
pub const ENTRY_HI: f64 = 1e18;

/// Whether one entry keeps the closed form plain (see `ENTRY_LO`). Exact zeros do: the band's
/// aligned starts have one b exactly zero.
#[inline(always)]
#[allow(clippy::manual_range_contains)] // `&` of comparisons: branch-free, as in the lanes
pub fn entry_plain(x: f64) -> bool {
    let a = x.abs();
    ((a >= ENTRY_LO) & (a <= ENTRY_HI)) | (x == 0.0)
}

/// det Y from the free entries `x`.
#[inline]
pub fn det(band: &BandCycle, x: &[f64]) -> BandDet {
    let n = band.n();
    let (mut pa, mut pb, mut plain) = (1.0, 1.0, true);
    for k in 0..n {
        let (xa, xb) = (x[band.a[k]], x[band.b[k]]);
        plain &= entry_plain(xa) & entry_plain(xb);
        pa *= xa;
        pb *= xb;
    }
    let d = if n % 2 == 1 { pa + pb } else { pa - pb };
    classify(d, plain)
}

#[inline(always)]
#[allow(clippy::manual_range_contains)]
fn classify(d: f64, plain: bool) -> BandDet {
    let a = d.abs();
    if !(a != 0.0 && a.is_finite()) {
        BandDet::Singular
    } else if !(plain & (a >= RENORM_LO) & (a <= RENORM_HI)) {
        BandDet::NotPlain
    } else {
        BandDet::Plain(d)
    }
}

/// det Y, and Y^{-1} into `z(row, col, value)` where it is `Plain` (in the lanes' order).
#[inline]
pub fn inverse(band: &BandCycle, x: &[f64], mut z: impl FnMut(usize, usize, f64)) -> BandDet {
    let n = band.n();
    let d = match det(band, x) {
        BandDet::Plain(d) => d,
        other => return other,
    };
    // every entry is plain (`det` checked them): the products below stay in range (`ENTRY_LO`)
    let inv = 1.0 / d;
    let mut ap = [1.0f64; MAX_N];
    for j in 0..n {
        // ap[len] = a_{j+1} ... a_{j+len}
        for len in 1..n {
            ap[len] = ap[len - 1] * x[band.a[(j + len) % n]];
        }
        let mut bp = 1.0;
        for k in 0..n {
            if k > 0 {
                bp *= x[band.b[(j + n - k) % n]];
            }
            let e = (bp * ap[n - 1 - k]) * inv;
            let (r, c) = band.zpos[j * n + k];
            z(r, c, if k % 2 == 1 { -e } else { e });
        }
    }
    BandDet::Plain(d)
}

/// The largest band on this path (the lanes' `MAX_N`; above it `structure` records no cycle).
pub const MAX_N: usize = 8;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_rng::Lcg;
    use nalgebra::DMatrix;

    /// A random band of size n in shuffled rows and columns, as a pattern's free list.
    fn shuffled_band(n: usize, rng: &mut Lcg) -> (Vec<usize>, Vec<usize>, Vec<(usize, usize)>) {
        let mut p: Vec<usize> = (0..n).collect();
        let mut q: Vec<usize> = (0..n).collect();
        for k in (1..n).rev() {
            p.swap(k, (rng.next_u64() >> 33) as usize % (k + 1));
            q.swap(k, (rng.next_u64() >> 33) as usize % (k + 1));
        }
        let mut free: Vec<(usize, usize)> = (0..n)
            .flat_map(|k| [(p[k], q[k]), (p[k], q[(k + 1) % n])])
            .collect();
        free.sort();
        (p, q, free)
    }

    #[test]
    fn the_closed_form_matches_an_lu_inverse_and_determinant() {
        let mut rng = Lcg(0xba4d_0001);
        for trial in 0..600 {
            let n = 3 + trial % 6;
            let (p, q, free) = shuffled_band(n, &mut rng);
            let band = BandCycle::new(&p, &q, &free);
            // entries over several orders of magnitude, either sign; now and then one b zero (the
            // aligned starts) or a tiny a (near where the cycle breaks)
            let mut x: Vec<f64> = (0..free.len())
                .map(|_| (rng.unit() - 0.5) * 10f64.powf(4.0 * rng.unit() - 2.0))
                .collect();
            if trial % 5 == 0 {
                x[band.b[trial % n]] = 0.0;
            }
            if trial % 7 == 0 {
                x[band.a[trial % n]] *= 1e-9;
            }
            let y = DMatrix::from_fn(n, n, |i, j| {
                free.iter().position(|&e| e == (i, j)).map_or(0.0, |k| x[k])
            });
            let mut z = DMatrix::<f64>::zeros(n, n);
            let d = match inverse(&band, &x, |r, c, v| z[(r, c)] = v) {
                BandDet::Plain(d) => d,
                other => panic!("{trial}: {other:?}"),
            };
            let lu = y.clone().lu();
            let want = lu.determinant();
            assert!(
                (d.abs() - want.abs()).abs() <= 1e-12 * want.abs().max(1e-300) * n as f64
                    || (d.abs() - want.abs()).abs() <= 1e-13 * y.abs().max().powi(n as i32),
                "{trial}: det {d} vs {want}"
            );
            assert_eq!(det(&band, &x), BandDet::Plain(d));
            // Y Z = I to the conditioning of Y
            let zi = lu.try_inverse().unwrap();
            let cond = y.abs().max() * zi.abs().max() * n as f64;
            let res = (&y * &z - DMatrix::<f64>::identity(n, n)).abs().max();
            assert!(
                res <= 1e-14 * cond * n as f64,
                "{trial}: residual {res:e}, cond {cond:e}"
            );
        }
    }

    #[test]
    fn singular_and_extreme_bands_are_reported() {
        let mut rng = Lcg(0xba4d_0002);
        let (p, q, free) = shuffled_band(4, &mut rng);
        let band = BandCycle::new(&p, &q, &free);
        // a = b = 1 at n = 4: det = 1 - 1 = 0
        let ones = vec![1.0; 8];
        assert_eq!(det(&band, &ones), BandDet::Singular);
        assert_eq!(inverse(&band, &ones, |_, _, _| {}), BandDet::Singular);
        let mut x = ones.clone();
        x[band.a[0]] = f64::NAN;
        assert_eq!(det(&band, &x), BandDet::Singular);
        // an entry past ENTRY_HI (a product past RENORM_HI): the pivoted elimination takes over
        let mut x = ones.clone();
        for k in 0..4 {
            x[band.a[k]] = 1e40;
        }
        assert_eq!(det(&band, &x), BandDet::NotPlain);
        // a determinant in range (1e80 1e-80 1e-80) whose inverse would need a product below
        // RENORM_LO: its entries are out of range, so neither is taken
        let mut x = vec![1.0; 8];
        x[band.a[0]] = 1e80;
        x[band.a[1]] = 1e-80;
        x[band.a[2]] = 1e-80;
        x[band.b[0]] = 0.0;
        assert_eq!(det(&band, &x), BandDet::NotPlain);
        assert_eq!(inverse(&band, &x, |_, _, _| {}), BandDet::NotPlain);
        // the edges of the entry range, and zero, are plain; just outside is not
        for (v, plain) in [
            (1e-18, true),
            (1e18, true),
            (0.0, true),
            (9.9e-19, false),
            (1.01e18, false),
        ] {
            let mut x = vec![1.5; 8];
            x[band.b[1]] = -v;
            assert_eq!(matches!(det(&band, &x), BandDet::Plain(_)), plain, "{v}");
            assert_eq!(
                matches!(inverse(&band, &x, |_, _, _| {}), BandDet::Plain(_)),
                plain,
                "{v}"
            );
        }
    }
}
