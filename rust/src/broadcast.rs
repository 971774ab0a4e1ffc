//! Batches of small matrices or vectors, and numpy-style broadcasting of their batch dimensions.
//!
//! An operand is a contiguous row-major buffer of `prod(batch)` items of `item_len` numbers each.
//! Broadcasting never copies: it maps every output index to one item offset per operand, so one
//! mechanism evaluated against 10^6 candidate structure matrices is read from one place.

use crate::error::{Error, Result};

/// The most operands one broadcast joins (capacity and optimize take five).
pub const MAX_OPERANDS: usize = 6;

/// A batch of equally shaped items, borrowed.
#[derive(Clone, Debug)]
pub struct Operand<'a> {
    pub name: &'static str,
    pub data: &'a [f64],
    pub batch: Vec<usize>,
    pub item_len: usize,
    /// prod(batch), kept: the matching kernels ask for it once per group of eight instances,
    /// where the product over the batch shape cost 6 % of an n = 2 diagonal solve.
    count: usize,
}

impl<'a> Operand<'a> {
    /// Checks that `data` holds exactly `prod(batch) * item_len` numbers.
    pub fn new(
        name: &'static str,
        data: &'a [f64],
        batch: Vec<usize>,
        item_len: usize,
    ) -> Result<Self> {
        let count: usize = batch.iter().product();
        if count.checked_mul(item_len) != Some(data.len()) {
            return Err(Error::shape(
                name,
                format!(
                    "buffer of {} numbers does not match batch {:?} of items of {}",
                    data.len(),
                    batch,
                    item_len
                ),
            ));
        }
        Ok(Operand {
            name,
            data,
            batch,
            item_len,
            count,
        })
    }

    #[inline]
    pub fn count(&self) -> usize {
        self.count
    }

    pub fn item(&self, k: usize) -> &'a [f64] {
        &self.data[k * self.item_len..(k + 1) * self.item_len]
    }

    /// The multi-index (in this operand's own batch shape) of flat item `k`, for error messages.
    pub fn unravel(&self, k: usize) -> Vec<usize> {
        unravel(k, &self.batch)
    }
}

pub fn unravel(mut k: usize, shape: &[usize]) -> Vec<usize> {
    let mut ix = vec![0; shape.len()];
    for d in (0..shape.len()).rev() {
        if shape[d] > 0 {
            ix[d] = k % shape[d];
            k /= shape[d];
        }
    }
    ix
}

/// The broadcast of several batch shapes, with per-operand item strides (0 along broadcast axes).
#[derive(Clone, Debug)]
pub struct Broadcast {
    pub shape: Vec<usize>,
    strides: Vec<Vec<usize>>,
    /// Per operand: 0 = one item for all, 1 = same shape as the output (offset = index), 2 = general.
    kinds: Vec<u8>,
    pub total: usize,
}

impl Broadcast {
    /// Broadcasts the batch shapes of `ops` as numpy does (align on the right; sizes equal or 1).
    pub fn new(ops: &[(&str, &[usize])]) -> Result<Self> {
        assert!(ops.len() <= MAX_OPERANDS);
        let nd = ops.iter().map(|(_, s)| s.len()).max().unwrap_or(0);
        let mut shape = vec![1usize; nd];
        for d in 0..nd {
            let mut owner: Option<&str> = None;
            for (name, s) in ops {
                let pad = nd - s.len();
                if d < pad {
                    continue;
                }
                let size = s[d - pad];
                if size == 1 {
                    continue;
                }
                if shape[d] == 1 {
                    shape[d] = size;
                    owner = Some(name);
                } else if shape[d] != size {
                    let other = owner.unwrap_or("?");
                    let shapes: Vec<String> =
                        ops.iter().map(|(n, s)| format!("{} {:?}", n, s)).collect();
                    return Err(Error::shape(
                        *name,
                        format!(
                            "batch shape {:?} does not broadcast with {} (batch shapes: {})",
                            s,
                            other,
                            shapes.join(", ")
                        ),
                    ));
                }
            }
        }
        let mut strides = Vec::with_capacity(ops.len());
        let mut kinds = Vec::with_capacity(ops.len());
        for (_, s) in ops {
            let pad = nd - s.len();
            let mut st = vec![0usize; nd];
            let mut acc = 1usize;
            for d in (0..nd).rev() {
                if d >= pad {
                    let size = s[d - pad];
                    st[d] = if size == 1 { 0 } else { acc };
                    acc *= size;
                }
            }
            let count: usize = s.iter().product();
            let kind = if count == 1 {
                0
            } else if s.len() == nd && s.iter().zip(&shape).all(|(a, b)| a == b) {
                1
            } else {
                2
            };
            strides.push(st);
            kinds.push(kind);
        }
        let total = shape.iter().product();
        Ok(Broadcast {
            shape,
            strides,
            kinds,
            total,
        })
    }

    pub fn n_operands(&self) -> usize {
        self.strides.len()
    }

    /// Per operand, whether it follows the batch (item i for output index i) rather than being one
    /// item for all, when every operand is one or the other (`None` for any other broadcast).
    pub fn direct_kinds(&self) -> Option<[bool; MAX_OPERANDS]> {
        let mut follows = [false; MAX_OPERANDS];
        for (f, &k) in follows.iter_mut().zip(&self.kinds) {
            match k {
                0 => {}
                1 => *f = true,
                _ => return None,
            }
        }
        Some(follows)
    }

    /// The item offset of each operand for output index `i`: what `for_range` passes for `i`,
    /// for the rare instance whose offsets were not kept (copying the array `for_range` has just
    /// written, a word at a time, stalls on its wider reads: store forwarding fails).
    pub fn offsets(&self, mut i: usize) -> [usize; MAX_OPERANDS] {
        let mut offs = [0usize; MAX_OPERANDS];
        for d in (0..self.shape.len()).rev() {
            let size = self.shape[d];
            if size == 0 {
                continue;
            }
            let x = i % size;
            i /= size;
            for (o, st) in offs.iter_mut().zip(&self.strides) {
                *o += x * st[d];
            }
        }
        offs
    }

    /// Calls `f(i, offsets)` for every output index `i` in `start..end`, with the item offset of
    /// each operand. Amortised O(1) per index: an odometer, no division in the loop.
    #[inline]
    pub fn for_range(
        &self,
        start: usize,
        end: usize,
        mut f: impl FnMut(usize, &[usize; MAX_OPERANDS]),
    ) {
        let k = self.strides.len();
        let mut offs = [0usize; MAX_OPERANDS];
        if self.kinds.iter().all(|&t| t < 2) {
            // each operand either follows the batch (offset i) or is one item (offset 0): a mask
            // per operand, so the loop has no branch (it runs once per instance of a batch)
            let mut sel = [0usize; MAX_OPERANDS];
            for j in 0..k {
                sel[j] = if self.kinds[j] == 1 { usize::MAX } else { 0 };
            }
            for i in start..end {
                for j in 0..MAX_OPERANDS {
                    offs[j] = i & sel[j];
                }
                f(i, &offs);
            }
            return;
        }
        let nd = self.shape.len();
        let mut idx = unravel(start, &self.shape);
        for j in 0..k {
            offs[j] = (0..nd).map(|d| idx[d] * self.strides[j][d]).sum();
        }
        for i in start..end {
            f(i, &offs);
            // advance the odometer
            let mut d = nd;
            while d > 0 {
                d -= 1;
                idx[d] += 1;
                for j in 0..k {
                    offs[j] += self.strides[j][d];
                }
                if idx[d] < self.shape[d] {
                    break;
                }
                for j in 0..k {
                    offs[j] -= self.strides[j][d] * self.shape[d];
                }
                idx[d] = 0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcasts_like_numpy() {
        let b = Broadcast::new(&[("x", &[3, 1]), ("y", &[4]), ("z", &[])]).unwrap();
        assert_eq!(b.shape, vec![3, 4]);
        let mut seen = vec![];
        b.for_range(0, 12, |i, o| seen.push((i, o[0], o[1], o[2])));
        for (i, ox, oy, oz) in seen {
            assert_eq!(ox, i / 4);
            assert_eq!(oy, i % 4);
            assert_eq!(oz, 0);
        }
    }

    #[test]
    fn odometer_from_the_middle() {
        let b = Broadcast::new(&[("x", &[2, 3, 4]), ("y", &[3, 1])]).unwrap();
        let mut seen = vec![];
        b.for_range(5, 24, |i, o| seen.push((i, o[0], o[1])));
        for (i, ox, oy) in seen {
            assert_eq!(ox, i);
            assert_eq!(oy, (i / 4) % 3);
        }
    }

    #[test]
    fn offsets_of_one_index_are_those_of_the_odometer() {
        // every kind of operand: the batch itself, one item, and broadcast along some axes
        let cases: [&[(&str, &[usize])]; 3] = [
            &[
                ("x", &[2, 3, 4]),
                ("y", &[3, 1]),
                ("z", &[]),
                ("w", &[2, 1, 4]),
            ],
            &[("x", &[5]), ("y", &[5]), ("z", &[1])],
            &[("x", &[0, 3]), ("y", &[3])],
        ];
        for ops in cases {
            let b = Broadcast::new(ops).unwrap();
            let mut seen = 0;
            b.for_range(0, b.total, |i, o| {
                assert_eq!(&b.offsets(i), o, "index {i} of {ops:?}");
                // and by hand: the multi-index, each operand's own row-major offset
                let ix = unravel(i, &b.shape);
                for (j, (_, s)) in ops.iter().enumerate() {
                    let pad = b.shape.len() - s.len();
                    let mut own = 0;
                    for (d, &size) in s.iter().enumerate() {
                        own = own * size + if size == 1 { 0 } else { ix[pad + d] };
                    }
                    assert_eq!(o[j], own, "operand {j}, index {i} of {ops:?}");
                }
                seen += 1;
            });
            assert_eq!(seen, b.total);
        }
    }

    #[test]
    fn direct_kinds_only_where_offsets_are_the_index_or_zero() {
        let b = Broadcast::new(&[("x", &[4, 3]), ("y", &[]), ("z", &[1, 1])]).unwrap();
        let f = b.direct_kinds().unwrap();
        assert_eq!(&f[..3], &[true, false, false]);
        b.for_range(0, b.total, |i, o| {
            for j in 0..3 {
                assert_eq!(o[j], if f[j] { i } else { 0 });
            }
        });
        assert!(Broadcast::new(&[("x", &[4, 3]), ("y", &[3])])
            .unwrap()
            .direct_kinds()
            .is_none());
    }

    #[test]
    fn mismatch_names_the_argument() {
        let e = Broadcast::new(&[("Mm", &[3]), ("A", &[4])]).unwrap_err();
        assert_eq!(e.arg, "A");
        assert!(e.detail.contains("Mm"));
    }
}
