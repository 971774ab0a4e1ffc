//! The optimizer's results, one column per reported quantity, in the dtypes Python hands out
//! (f64, bool, i64): the binding wraps each column as a numpy array without copying, and no
//! de-interleaving pass or dtype conversion touches the batch afterwards.

use crate::optimize::matching::{Block, LANES};
use crate::optimize::status;
use crate::pool;

/// Results for a batch of `shape` (row-major), n x n matrices per instance.
#[derive(Debug, Default)]
pub struct OptimizeOutput {
    pub shape: Vec<usize>,
    pub n: usize,
    /// Optimal A, row-major (N, n, n), columns sign-canonical (largest-magnitude entry positive).
    pub a: Vec<f64>,
    /// M_r = A diag(I) A^T, (N, n, n).
    pub m_r: Vec<f64>,
    pub ac: Vec<f64>,
    pub log_ac: Vec<f64>,
    pub bound: Vec<f64>,
    pub ratio: Vec<f64>,
    pub grad_norm: Vec<f64>,
    pub converged: Vec<bool>,
    pub attains_bound: Vec<bool>,
    pub unique: Vec<bool>,
    pub iterations: Vec<i64>,
    pub status: Vec<i64>,
}

/// The scalar results of one instance.
pub struct Row {
    pub ac: f64,
    pub log_ac: f64,
    pub bound: f64,
    pub ratio: f64,
    pub grad_norm: f64,
    pub converged: bool,
    pub attains_bound: bool,
    pub unique: bool,
    pub iterations: u32,
    pub status: u8,
}

/// A contiguous range of instances of every column (one rayon task's share).
pub struct Cols<'a> {
    n2: usize,
    pub a: &'a mut [f64],
    pub m_r: &'a mut [f64],
    ac: &'a mut [f64],
    log_ac: &'a mut [f64],
    bound: &'a mut [f64],
    ratio: &'a mut [f64],
    grad_norm: &'a mut [f64],
    converged: &'a mut [bool],
    attains_bound: &'a mut [bool],
    unique: &'a mut [bool],
    iterations: &'a mut [i64],
    status: &'a mut [i64],
}

impl OptimizeOutput {
    /// Columns for `total` instances; the numeric ones come from the buffer pool (see `pool`)
    /// unfilled: every slot is written exactly once, by `Cols::set` with `Cols::matrices` or by
    /// `Cols::fail`, so no clearing pass touches the batch (it had cost 8-10 % of a matching batch).
    pub fn new(shape: Vec<usize>, n: usize, total: usize) -> Self {
        OptimizeOutput {
            shape,
            n,
            a: pool::take_unfilled(total * n * n),
            m_r: pool::take_unfilled(total * n * n),
            ac: pool::take_unfilled(total),
            log_ac: pool::take_unfilled(total),
            bound: pool::take_unfilled(total),
            ratio: pool::take_unfilled(total),
            grad_norm: pool::take_unfilled(total),
            converged: vec![false; total],
            attains_bound: vec![false; total],
            unique: vec![false; total],
            iterations: pool::take_unfilled(total),
            status: pool::take_unfilled(total),
        }
    }

    /// The columns cut into consecutive ranges of `chunk` instances (one per rayon task).
    pub fn chunks(&mut self, chunk: usize) -> Vec<Cols<'_>> {
        let n2 = self.n * self.n;
        let mut a = self.a.chunks_mut(chunk * n2);
        let mut m_r = self.m_r.chunks_mut(chunk * n2);
        let mut ac = self.ac.chunks_mut(chunk);
        let mut log_ac = self.log_ac.chunks_mut(chunk);
        let mut bound = self.bound.chunks_mut(chunk);
        let mut ratio = self.ratio.chunks_mut(chunk);
        let mut grad_norm = self.grad_norm.chunks_mut(chunk);
        let mut converged = self.converged.chunks_mut(chunk);
        let mut attains_bound = self.attains_bound.chunks_mut(chunk);
        let mut unique = self.unique.chunks_mut(chunk);
        let mut iterations = self.iterations.chunks_mut(chunk);
        let mut out = Vec::new();
        for status in self.status.chunks_mut(chunk) {
            // every column has the same number of instances, hence of chunks
            out.push(Cols {
                n2,
                a: a.next().unwrap_or_default(),
                m_r: m_r.next().unwrap_or_default(),
                ac: ac.next().unwrap_or_default(),
                log_ac: log_ac.next().unwrap_or_default(),
                bound: bound.next().unwrap_or_default(),
                ratio: ratio.next().unwrap_or_default(),
                grad_norm: grad_norm.next().unwrap_or_default(),
                converged: converged.next().unwrap_or_default(),
                attains_bound: attains_bound.next().unwrap_or_default(),
                unique: unique.next().unwrap_or_default(),
                iterations: iterations.next().unwrap_or_default(),
                status,
            });
        }
        out
    }
}

/// The numeric columns go back to the pool (those moved out, e.g. into numpy arrays, are empty
/// here and their new owner gives them back).
impl Drop for OptimizeOutput {
    fn drop(&mut self) {
        for v in [
            &mut self.a,
            &mut self.m_r,
            &mut self.ac,
            &mut self.log_ac,
            &mut self.bound,
            &mut self.ratio,
            &mut self.grad_norm,
        ] {
            pool::give(std::mem::take(v));
        }
        pool::give(std::mem::take(&mut self.iterations));
        pool::give(std::mem::take(&mut self.status));
    }
}

impl Cols<'_> {
    pub fn len(&self) -> usize {
        self.status.len()
    }

    pub fn is_empty(&self) -> bool {
        self.status.is_empty()
    }

    /// A and M_r of instance k (chunk-relative).
    pub fn matrices(&mut self, k: usize) -> (&mut [f64], &mut [f64]) {
        let r = k * self.n2..(k + 1) * self.n2;
        (&mut self.a[r.clone()], &mut self.m_r[r])
    }

    /// The results of a whole lane group of the matching kernel, every lane settled and sharing
    /// `matching`, into the `matching::LANES` slots from k on (chunk-relative): what `set` and
    /// `matrices` with `LaneOut::write_matrices` write lane by lane, stored as whole lanes (at
    /// n = 2 storing results one instance at a time cost as much as the solve).
    pub fn store_block(&mut self, k: usize, b: &Block, matching: &[usize]) {
        debug_assert!(b.ok.iter().all(|&o| o));
        let r = k..k + LANES;
        b.write_matrices(
            matching,
            &mut self.a[k * self.n2..],
            &mut self.m_r[k * self.n2..],
        );
        self.ac[r.clone()].copy_from_slice(&b.ac);
        self.log_ac[r.clone()].copy_from_slice(&b.log_ac);
        self.bound[r.clone()].copy_from_slice(&b.bound);
        self.ratio[r.clone()].copy_from_slice(&b.ratio);
        self.grad_norm[r.clone()].copy_from_slice(&b.grad_norm);
        self.converged[r.clone()].fill(true);
        self.unique[r.clone()].fill(true);
        self.status[r.clone()].fill(status::OK as i64);
        // whole slices, so that one bounds check covers the lanes
        for (q, x) in self.attains_bound[r.clone()].iter_mut().enumerate() {
            *x = b.attains(q);
        }
        for (x, &it) in self.iterations[r].iter_mut().zip(&b.iterations) {
            *x = it as i64;
        }
    }

    pub fn set(&mut self, k: usize, r: Row) {
        self.ac[k] = r.ac;
        self.log_ac[k] = r.log_ac;
        self.bound[k] = r.bound;
        self.ratio[k] = r.ratio;
        self.grad_norm[k] = r.grad_norm;
        self.converged[k] = r.converged;
        self.attains_bound[k] = r.attains_bound;
        self.unique[k] = r.unique;
        self.iterations[k] = r.iterations as i64;
        self.status[k] = r.status as i64;
    }

    /// Instance k failed with status `code`: NaN results, flags false, no iterations (a failed
    /// solve sets its count afterwards with `set_iterations`).
    pub fn fail(&mut self, k: usize, code: u8) {
        let (a, m_r) = self.matrices(k);
        a.fill(f64::NAN);
        m_r.fill(f64::NAN);
        for c in [
            &mut self.ac,
            &mut self.log_ac,
            &mut self.bound,
            &mut self.ratio,
            &mut self.grad_norm,
        ] {
            c[k] = f64::NAN;
        }
        self.converged[k] = false;
        self.attains_bound[k] = false;
        self.unique[k] = false;
        self.iterations[k] = 0;
        self.status[k] = code as i64;
    }

    pub fn set_iterations(&mut self, k: usize, it: u32) {
        self.iterations[k] = it as i64;
    }
}
