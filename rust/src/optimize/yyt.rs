//! The products that make up Y Y^T on a pattern: entry (i, j) of Y Y^T sums Y_ik Y_jk over the
//! columns k where both (i, k) and (j, k) are free; every other term is a product with a
//! structural zero of Y. Listed once per pattern (`PatternInfo::yyt`) for the lockstep lanes
//! (`lockstep_kernels::c_plus_yyt`) and the scalar start values (`c_plus_yyt_free`).

use nalgebra::{allocator::Allocator, DefaultAllocator};

use crate::linalg::{Mat, Size};

/// The non-zero terms of Y Y^T, per entry e of its lower triangle in row-major order ((i, j),
/// j <= i): the terms `off[e]..off[e + 1]`, in ascending column k.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct YytTerms {
    /// the column k of each term
    pub k: Vec<usize>,
    /// each term as the indices of (i, k) and (j, k) in the free-entry list
    pub pairs: Vec<(usize, usize)>,
    /// n (n + 1) / 2 + 1 offsets into `k` and `pairs`
    pub off: Vec<usize>,
}

impl YytTerms {
    /// `free`: the pattern's free entries in row-major order (`PatternInfo::free`), rows 0..n.
    pub fn new(n: usize, free: &[(usize, usize)]) -> Self {
        // row i's free entries are free[start[i]..start[i + 1]], ascending in column
        let mut start = vec![0usize; n + 1];
        for &(i, _) in free {
            start[i + 1] += 1;
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        let mut t = YytTerms {
            k: Vec::new(),
            pairs: Vec::new(),
            off: Vec::with_capacity(n * (n + 1) / 2 + 1),
        };
        t.off.push(0);
        for i in 0..n {
            for j in 0..=i {
                // the columns free in both rows: a merge of two ascending runs
                let (mut a, mut b) = (start[i], start[j]);
                while a < start[i + 1] && b < start[j + 1] {
                    let (ka, kb) = (free[a].1, free[b].1);
                    if ka == kb {
                        t.k.push(ka);
                        t.pairs.push((a, b));
                    }
                    a += usize::from(ka <= kb);
                    b += usize::from(kb <= ka);
                }
                t.off.push(t.k.len());
            }
        }
        t
    }
}

/// m := C + Y Y^T (full symmetric) with Y's free entries `vars`, over the non-zero terms only.
/// The same bits as the dense sum (`objective::c_plus_yyt`, ascending k): the terms it skips are
/// +-0 (a structural zero times a finite entry), and adding +-0 leaves a sum unchanged unless the
/// sum is -0, which it never is here: it starts at C_ij, never -0 (`scaled_mech_into` adds +0 to
/// every entry), and a sum of terms is -0 only if all of them are.
pub fn c_plus_yyt_free<D: Size>(c: &Mat<D>, vars: &[f64], terms: &YytTerms, m: &mut Mat<D>)
where
    DefaultAllocator: Allocator<D, D>,
{
    let n = c.nrows();
    let mut e = 0;
    for i in 0..n {
        for j in 0..=i {
            let mut s = c[(i, j)];
            for &(a, b) in &terms.pairs[terms.off[e]..terms.off[e + 1]] {
                s += vars[a] * vars[b];
            }
            m[(i, j)] = s;
            m[(j, i)] = s;
            e += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_rng::Lcg;
    use nalgebra::DMatrix;

    /// Random patterns (a perfect matching plus random entries, n = 1..9): the listed terms are
    /// exactly the columns free in both rows, and the sparse sum is the dense one bit for bit.
    #[test]
    fn the_listed_terms_give_the_dense_sum_bit_for_bit() {
        let mut rng = Lcg(11);
        for trial in 0..300 {
            let n = 1 + trial % 9;
            let mut is_free = vec![false; n * n];
            for i in 0..n {
                is_free[i * n + (i + trial) % n] = true;
                for j in 0..n {
                    if rng.unit() < 0.35 {
                        is_free[i * n + j] = true;
                    }
                }
            }
            let free: Vec<(usize, usize)> = (0..n * n)
                .filter(|&e| is_free[e])
                .map(|e| (e / n, e % n))
                .collect();
            let t = YytTerms::new(n, &free);
            assert_eq!(t.off.len(), n * (n + 1) / 2 + 1);
            let mut e = 0;
            for i in 0..n {
                for j in 0..=i {
                    let want: Vec<usize> = (0..n)
                        .filter(|&k| is_free[i * n + k] && is_free[j * n + k])
                        .collect();
                    assert_eq!(t.k[t.off[e]..t.off[e + 1]], want[..]);
                    for (&k, &(a, b)) in want.iter().zip(&t.pairs[t.off[e]..t.off[e + 1]]) {
                        assert_eq!((free[a], free[b]), ((i, k), (j, k)));
                    }
                    e += 1;
                }
            }
            // entries of both signs and very different sizes; C with a unit diagonal, +0 added
            let vars: Vec<f64> = (0..free.len())
                .map(|_| (rng.unit() - 0.5) * 10f64.powf(6.0 * rng.unit() - 3.0))
                .collect();
            let mut c = DMatrix::from_fn(n, n, |_, _| 0.0);
            for i in 0..n {
                for j in 0..=i {
                    let v = if i == j { 1.0 } else { rng.unit() - 0.5 } + 0.0;
                    (c[(i, j)], c[(j, i)]) = (v, v);
                }
            }
            let mut y = DMatrix::from_fn(n, n, |_, _| 0.0);
            for (&(i, j), &v) in free.iter().zip(&vars) {
                y[(i, j)] = v;
            }
            let mut dense = c.clone();
            for i in 0..n {
                for j in 0..n {
                    let mut s = c[(i, j)];
                    for k in 0..n {
                        s += y[(i, k)] * y[(j, k)];
                    }
                    dense[(i, j)] = s;
                }
            }
            let mut sparse = c.clone();
            c_plus_yyt_free(&c, &vars, &t, &mut sparse);
            for (a, b) in sparse.iter().zip(dense.iter()) {
                assert_eq!(a.to_bits(), b.to_bits(), "trial {trial}");
            }
        }
    }
}
