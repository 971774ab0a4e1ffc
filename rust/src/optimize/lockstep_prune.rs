//! The pruning test (`newton::near_best`) for every lane of the lockstep solver at once.
//!
//! Why in lanes: on the cyclic band at n = 6 each instance takes about 12.6 such checks (its n + 1
//! starts mostly head for the first run's maximum), and the scalar test, one lane after another
//! after each factorisation call, was a tenth of the solver's instructions (callgrind, session 28:
//! 53.7 M of 506 M for 4 000 benchmark instances). Every lane asking runs the same arithmetic on
//! its own Y_b^{-1}, so the test vectorises across lanes like the other kernels.
//!
//! Each lane computes what `newton::near_best_in` computes for it, operation for operation (no FMA),
//! so the decision is the scalar one bit for bit. The scalar test returns early twice (the
//! diagonal pre-test, and the diagonal part of the sum); here every lane runs to the end and the
//! verdict is masked. That gives the same answer: after the pre-test the sum only gains
//! non-negative terms (2 e^2, or NaN), and adding a non-negative number never lowers a
//! floating-point sum, so a diagonal part above the limit stays above it (and NaN stays NaN).

use super::lockstep_kernels::{MAX_N, V};
use super::newton::Beat;

/// Each lane's optimum to prune against (`newton::Beat`, copied once per best run), and the
/// test's scratch.
pub struct Beats<const L: usize> {
    n: usize,
    /// column i of lane q's Y_b^{-1} at `zinv[i * n..i * n + n]` (`Beat::zinv`'s column-major layout)
    zinv: Vec<V<L>>,
    /// the diagonal of G_b, and the radius
    gdiag: Vec<V<L>>,
    rtol: V<L>,
    /// the point's free entries, and W = Y_b^{-1} Y (column-major)
    z: Vec<V<L>>,
    w: Vec<V<L>>,
}

impl<const L: usize> Beats<L> {
    pub fn new() -> Self {
        Beats {
            n: 0,
            zinv: Vec::new(),
            gdiag: Vec::new(),
            rtol: [0.0; L],
            z: Vec::new(),
            w: Vec::new(),
        }
    }

    /// Sized for n and nv free entries; lanes never loaded hold finite values (their verdicts are
    /// masked, but no lane should compute with garbage).
    pub fn resize(&mut self, n: usize, nv: usize) {
        assert!(n <= MAX_N, "lockstep pruning: n = {n} above MAX_N");
        self.n = n;
        for (v, len, fill) in [
            (&mut self.zinv, n * n, 0.0),
            (&mut self.w, n * n, 0.0),
            (&mut self.gdiag, n, 1.0),
            (&mut self.z, nv, 0.0),
        ] {
            v.clear();
            v.resize(len, [fill; L]);
        }
        self.rtol = [0.0; L];
    }

    /// Lane q prunes against `beat` from now on.
    pub fn load(&mut self, q: usize, beat: Beat<'_>) {
        let n = self.n;
        assert_eq!(beat.n, n, "lockstep pruning: the optimum's n");
        for (e, v) in self.zinv.iter_mut().enumerate() {
            v[q] = beat.zinv[e];
        }
        for (i, v) in self.gdiag.iter_mut().enumerate() {
            v[q] = beat.gdiag[i];
        }
        self.rtol[q] = beat.rtol;
    }

    /// For each lane in `want`, whether the point x + dir lies within its radius of its loaded
    /// optimum (`newton::near_best`); false for the other lanes. `n` is the loaded one (passed so
    /// that an inlined caller's constant n unrolls the loops).
    #[inline(always)]
    pub fn near(
        &mut self,
        n: usize,
        free: &[(usize, usize)],
        x: &[V<L>],
        dir: &[V<L>],
        want: [bool; L],
    ) -> [bool; L] {
        assert!(n == self.n && self.z.len() == free.len() && x.len() >= free.len());
        assert!(dir.len() >= free.len() && free.iter().all(|&(i, j)| i < n && j < n));
        let (zinv, gdiag, rtol) = (&self.zinv[..n * n], &self.gdiag[..n], self.rtol);
        // the point's free entries, and the diagonal of its Y Y^T (the pre-test)
        let mut dg = [[0.0f64; L]; MAX_N];
        for (a, &(i, _)) in free.iter().enumerate() {
            let (xa, da, z) = (x[a], dir[a], &mut self.z[a]);
            for q in 0..L {
                z[q] = xa[q] + da[q];
                dg[i][q] += z[q] * z[q];
            }
        }
        let mut pass = want;
        for i in 0..n {
            for q in 0..L {
                pass[q] &= (dg[i][q] - gdiag[i][q]).abs() <= rtol[q] * gdiag[i][q];
            }
        }
        if !pass.contains(&true) {
            return pass;
        }
        // column j of W += (column i of Y_b^{-1}) Y_ij, over the free entries (i, j)
        let w = &mut self.w[..n * n];
        w.fill([0.0; L]);
        for (a, &(i, j)) in free.iter().enumerate() {
            let za = self.z[a];
            for r in 0..n {
                let c = zinv[i * n + r];
                let wr = &mut w[j * n + r];
                for q in 0..L {
                    wr[q] += c[q] * za[q];
                }
            }
        }
        // |W^T W - I|_F^2, the diagonal first, then twice each entry above it
        let dot = |j: usize, k: usize| {
            let mut s = [0.0f64; L];
            for r in 0..n {
                let (a, b) = (w[j * n + r], w[k * n + r]);
                for q in 0..L {
                    s[q] += a[q] * b[q];
                }
            }
            s
        };
        let mut sq = [0.0f64; L];
        for j in 0..n {
            let d = dot(j, j);
            for q in 0..L {
                let e = d[q] - 1.0;
                sq[q] += e * e;
            }
        }
        for j in 0..n {
            for k in j + 1..n {
                let d = dot(j, k);
                for q in 0..L {
                    let e = d[q];
                    sq[q] += 2.0 * e * e;
                }
            }
        }
        for q in 0..L {
            pass[q] &= sq[q] <= rtol[q] * rtol[q];
        }
        pass
    }
}

impl<const L: usize> Default for Beats<L> {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optimize::lockstep_kernels::{LANES, NARROW};
    use crate::optimize::newton::{near_best, BAND_PRUNE_RTOL, PRUNE_RTOL};

    /// Every lane's verdict is the scalar test's, on points at every distance from the optimum
    /// (both radii, so both verdicts occur), with non-finite entries in some lanes and lanes not
    /// asked (always false).
    #[test]
    fn lanes_decide_as_the_scalar_test() {
        check::<NARROW>();
        check::<LANES>();
    }

    fn check<const L: usize>() {
        let mut lcg = crate::test_rng::Lcg(2028);
        let (mut near_seen, mut far_seen) = (0, 0);
        for n in 1..=MAX_N {
            for _ in 0..60 {
                // a pattern: the diagonal plus random entries
                let mut free: Vec<(usize, usize)> = (0..n).map(|i| (i, i)).collect();
                for i in 0..n {
                    for j in 0..n {
                        if i != j && lcg.unit() < 0.4 {
                            free.push((i, j));
                        }
                    }
                }
                free.sort();
                let nv = free.len();
                let mut beats = Beats::<L>::new();
                beats.resize(n, nv);
                // per lane: an optimum Y_b on the pattern, its inverse and G_b's diagonal, and a
                // point Y_b + eps noise, with the step split between x and dir
                let mut scalar = Vec::new();
                let (mut x, mut dir) = (vec![[0.0; L]; nv], vec![[0.0; L]; nv]);
                let mut want = [false; L];
                for q in 0..L {
                    let yb: Vec<f64> = free
                        .iter()
                        .map(|&(i, j)| {
                            if i == j {
                                1.0 + lcg.unit()
                            } else {
                                lcg.unit() - 0.5
                            }
                        })
                        .collect();
                    let ym = nalgebra::DMatrix::from_fn(n, n, |i, j| {
                        free.iter()
                            .position(|&e| e == (i, j))
                            .map_or(0.0, |a| yb[a])
                    });
                    let Some(zinv) = ym.clone().try_inverse() else {
                        continue;
                    };
                    let gdiag: Vec<f64> = (0..n).map(|i| ym.row(i).norm_squared()).collect();
                    let rtol = if lcg.unit() < 0.5 {
                        PRUNE_RTOL
                    } else {
                        BAND_PRUNE_RTOL
                    };
                    let eps = (-12.0 * lcg.unit()).exp();
                    for a in 0..nv {
                        let z = yb[a] * (1.0 + eps * (lcg.unit() - 0.5));
                        let s = lcg.unit();
                        (x[a][q], dir[a][q]) = (z * s, z - z * s);
                    }
                    if lcg.unit() < 0.05 {
                        x[0][q] = [f64::NAN, f64::INFINITY, -f64::INFINITY][q % 3];
                    }
                    want[q] = lcg.unit() < 0.85;
                    let zinv: Vec<f64> = zinv.as_slice().to_vec();
                    let beat = Beat {
                        zinv: &zinv,
                        gdiag: &gdiag,
                        free: &free,
                        n,
                        rtol,
                    };
                    beats.load(q, beat);
                    scalar.push((q, zinv.clone(), gdiag.clone(), rtol));
                }
                let got = beats.near(n, &free, &x, &dir, want);
                for q in 0..L {
                    let expect = want[q]
                        && scalar.iter().any(|(sq, zinv, gdiag, rtol)| {
                            *sq == q && {
                                let beat = Beat {
                                    zinv,
                                    gdiag,
                                    free: &free,
                                    n,
                                    rtol: *rtol,
                                };
                                near_best(|k| x[k][q] + dir[k][q], beat)
                            }
                        });
                    assert_eq!(got[q], expect, "n {n} lane {q}");
                    if want[q] {
                        if expect {
                            near_seen += 1;
                        } else {
                            far_seen += 1;
                        }
                    }
                }
            }
        }
        // the draw reaches both verdicts often
        assert!(
            near_seen > 500 && far_seen > 500,
            "{near_seen} near, {far_seen} far"
        );
    }
}
