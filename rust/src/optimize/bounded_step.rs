//! The step of `bounded`'s projected Newton iteration: on the entries not held, the Newton direction
//! of -H made positive definite.
//!
//! The definition is the eigen-solve: p = V |Lambda|^-1 V^T g on the free block, each eigenvalue
//! replaced by its magnitude and floored at 1e-8 of the largest (at least 1), so that the step
//! ascends. Where -H on the free block is positive definite, every eigenvalue above the floor, that is
//! p = (-H)^-1 g, which Cholesky gives at a fraction of the cost: the symmetric eigensolver had been
//! half of a bounded solve's time (perf, n = 6 "upper" with floors on the couplings: 48 % of all
//! samples). So Cholesky is tried first, and the step is kept where every pivot lies above the floor
//! and the step is no longer than the floor allows (|p| <= |g| / floor, which any step with every
//! eigenvalue above the floor satisfies); otherwise the eigen-solve decides. The floor there is
//! computed from a bound on the largest eigenvalue (the largest absolute row sum), at least the
//! eigen-solve's own.

use nalgebra::{DMatrix, SymmetricEigen};

/// The eigenvalue floor, relative to the largest eigenvalue (at least 1).
const FLOOR: f64 = 1e-8;

/// Buffers for `newton_direction`, sized for m entries (allocated once per run).
pub struct StepWork {
    idx: Vec<usize>,
    a: Vec<f64>,
    x: Vec<f64>,
    hm: DMatrix<f64>,
}

impl StepWork {
    pub fn new(m: usize) -> Self {
        StepWork {
            idx: Vec::with_capacity(m),
            a: vec![0.0; m * m],
            x: vec![0.0; m],
            hm: DMatrix::zeros(m, m),
        }
    }
}

/// `dir` on the entries not held: the Newton direction of -H (``h``: m x m row-major, the Hessian)
/// made positive definite, for the gradient ``g``; 0 on the held entries (the caller moves those
/// along g).
pub fn newton_direction(h: &[f64], g: &[f64], held: &[bool], dir: &mut [f64], w: &mut StepWork) {
    let m = g.len();
    dir.iter_mut().for_each(|d| *d = 0.0);
    w.idx.clear();
    w.idx.extend((0..m).filter(|&a| !held[a]));
    // (`by_cholesky` writes dir only where it keeps its step)
    if !by_cholesky(h, g, dir, w) {
        by_eigen(h, g, m, dir, w);
    }
}

/// (-H)^-1 g on the free block (`w.idx`: the entries not held) by Cholesky into dir; false (dir
/// untouched) where a pivot is not above the floor or the step is longer than the floor allows.
fn by_cholesky(h: &[f64], g: &[f64], dir: &mut [f64], w: &mut StepWork) -> bool {
    let m = g.len();
    let k = w.idx.len();
    if k == 0 {
        return true;
    }
    let (idx, a, x) = (&w.idx, &mut w.a[..k * k], &mut w.x[..k]);
    let mut rowsum = 1.0f64;
    for (r, &p) in idx.iter().enumerate() {
        let mut s = 0.0;
        for (c, &q) in idx.iter().enumerate() {
            let v = -h[p * m + q];
            a[r * k + c] = v;
            s += v.abs();
        }
        rowsum = rowsum.max(s);
    }
    let floor = FLOOR * rowsum;
    // lower Cholesky factor in place: a[r][c] for c <= r
    for j in 0..k {
        let mut d = a[j * k + j];
        for p in 0..j {
            d -= a[j * k + p] * a[j * k + p];
        }
        if !(d > floor) || !d.is_finite() {
            return false;
        }
        let l = d.sqrt();
        a[j * k + j] = l;
        for i in j + 1..k {
            let mut s = a[i * k + j];
            for p in 0..j {
                s -= a[i * k + p] * a[j * k + p];
            }
            a[i * k + j] = s / l;
        }
    }
    // L L^T x = g on the free block
    for i in 0..k {
        let mut s = g[idx[i]];
        for p in 0..i {
            s -= a[i * k + p] * x[p];
        }
        x[i] = s / a[i * k + i];
    }
    for i in (0..k).rev() {
        let mut s = x[i];
        for p in i + 1..k {
            s -= a[p * k + i] * x[p];
        }
        x[i] = s / a[i * k + i];
    }
    let gn: f64 = idx.iter().map(|&p| g[p] * g[p]).sum::<f64>().sqrt();
    let xn: f64 = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(xn * floor <= gn) {
        return false;
    }
    for (r, &p) in idx.iter().enumerate() {
        dir[p] = x[r];
    }
    true
}

/// V |Lambda|^-1 V^T g on the free block (`w.idx`; -H there), each eigenvalue's magnitude floored at `FLOOR` of
/// the largest (at least 1). The block alone is decomposed: with the identity on the held entries
/// (as before) the matrix is block diagonal, with the same eigenvectors on the free block and
/// eigenvalues 1 on the held ones, which the floor's "at least 1" covers; the smaller matrix costs
/// (k / m)^3 as much, and entries at their floors are often held.
fn by_eigen(h: &[f64], g: &[f64], m: usize, dir: &mut [f64], w: &mut StepWork) {
    let idx = &w.idx;
    let k = idx.len();
    if k == 0 {
        return;
    }
    let hm = &mut w.hm;
    hm.resize_mut(k, k, 0.0);
    for (r, &p) in idx.iter().enumerate() {
        for (c, &q) in idx.iter().enumerate() {
            hm[(r, c)] = -h[p * m + q];
        }
    }
    let eig = SymmetricEigen::<f64, nalgebra::Dyn>::new(hm.clone());
    let top = eig
        .eigenvalues
        .iter()
        .fold(0.0f64, |s, v| s.max(v.abs()))
        .max(1.0);
    let floor = FLOOR * top;
    for (q, &ev) in eig.eigenvalues.iter().enumerate() {
        let v = eig.eigenvectors.column(q);
        let p: f64 = idx.iter().enumerate().map(|(r, &a)| v[r] * g[a]).sum();
        let s = p / ev.abs().max(floor);
        for (r, &a) in idx.iter().enumerate() {
            dir[a] += s * v[r];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_rng::Lcg;

    fn uniform(rng: &mut Lcg, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * rng.unit()
    }

    /// A random symmetric m x m matrix with eigenvalues `ev` (row-major), from a random rotation.
    fn with_eigenvalues(rng: &mut Lcg, ev: &[f64]) -> Vec<f64> {
        let m = ev.len();
        let q = DMatrix::<f64>::from_fn(m, m, |_, _| uniform(rng, -1.0, 1.0))
            .qr()
            .q();
        let a = &q * DMatrix::from_diagonal(&nalgebra::DVector::from_row_slice(ev)) * q.transpose();
        // exactly symmetric, as the Hessian is
        (0..m * m)
            .map(|e| 0.5 * (a[(e / m, e % m)] + a[(e % m, e / m)]))
            .collect()
    }

    /// The kept step, the eigen-solve's, and whether Cholesky was accepted.
    fn both(h: &[f64], g: &[f64], held: &[bool]) -> (Vec<f64>, Vec<f64>, bool) {
        let m = g.len();
        let mut w = StepWork::new(m);
        let mut d = vec![0.0; m];
        newton_direction(h, g, held, &mut d, &mut w); // (sets w.idx from held)
        let mut e = vec![0.0; m];
        by_eigen(h, g, m, &mut e, &mut w);
        let mut c = vec![0.0; m];
        let chol = by_cholesky(h, g, &mut c, &mut w);
        (d, e, chol)
    }

    #[test]
    fn a_definite_block_takes_cholesky_and_agrees_with_the_eigen_solve() {
        let mut rng = Lcg(11);
        for m in 1..=22 {
            // -H positive definite: H's eigenvalues negative, over four decades
            let ev: Vec<f64> = (0..m)
                .map(|_| -(10f64).powf(uniform(&mut rng, -2.0, 2.0)))
                .collect();
            let h = with_eigenvalues(&mut rng, &ev);
            let g: Vec<f64> = (0..m).map(|_| uniform(&mut rng, -1.0, 1.0)).collect();
            let held: Vec<bool> = (0..m).map(|a| m > 2 && a % 3 == 1).collect();
            let (d, e, chol) = both(&h, &g, &held);
            assert!(chol, "m = {m}");
            let scale = e.iter().fold(0.0f64, |s, v| s.max(v.abs()));
            for a in 0..m {
                assert!(
                    (d[a] - e[a]).abs() <= 1e-9 * scale,
                    "m = {m}, entry {a}: {} vs {}",
                    d[a],
                    e[a]
                );
                if held[a] {
                    assert_eq!(d[a], 0.0);
                }
            }
        }
    }

    #[test]
    fn an_indefinite_or_nearly_singular_block_takes_the_eigen_solve() {
        let mut rng = Lcg(12);
        for m in 2..=12 {
            let mut ev: Vec<f64> = (0..m)
                .map(|_| -(10f64).powf(uniform(&mut rng, -1.0, 1.0)))
                .collect();
            // an ascent direction of positive curvature; one of curvature below the floor
            for last in [0.5, -1e-12] {
                ev[m - 1] = last;
                let h = with_eigenvalues(&mut rng, &ev);
                let g: Vec<f64> = (0..m).map(|_| uniform(&mut rng, -1.0, 1.0)).collect();
                let held = vec![false; m];
                let (d, e, chol) = both(&h, &g, &held);
                assert!(!chol, "m = {m}, eigenvalue {last}: Cholesky's step kept");
                assert_eq!(d, e);
                assert!(
                    d.iter().zip(&g).map(|(x, y)| x * y).sum::<f64>() > 0.0,
                    "not an ascent direction"
                );
            }
        }
    }
}
