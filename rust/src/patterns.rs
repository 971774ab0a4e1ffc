//! Gearing patterns (which entries of the structure matrix A may be non-zero): ids, the "upper" and
//! "general" families, merging of patterns that are equivalent for the data at hand, and a cursor
//! that streams a family in ascending id order, in chunks, resumable from any id.
//!
//! # Ids
//! A pattern of an n x n structure matrix (n <= 8) is the bit string of its entries read row by row,
//! entry (0, 0) first; its id is that bit string read as a binary number, so entry (i, j) is bit
//! `n*n - 1 - (i*n + j)` of the id (entry (0, 0) most significant). Ascending id is the documented
//! order of every family: row 0 (joint 1) varies slowest, and within a row column 0 is most significant.
//!
//! # Families
//! - `Upper`: transmission line r (column r) is routed from the base through joints 1..r-1 to joint
//!   r: column r may be non-zero only in rows 0..=r, and the diagonal is non-zero. The n(n-1)/2
//!   strictly-upper entries are free: 2^(n(n-1)/2) patterns.
//! - `General`: every structurally nonsingular pattern (some A with it is invertible), i.e. the
//!   bipartite row/column graph has a perfect matching (Hall's condition). Enumerated row by row:
//!   the cursor keeps, for each prefix of rows, the set of column subsets that those rows can be
//!   matched onto, and skips every id with a prefix that cannot be matched.
//!
//! # Merging equivalent patterns
//! Permuting columns of A together with their rotor inertias (and W_phi weights) relabels actuators
//! and leaves the acceleration capacity unchanged; if the permuted columns have *equal* rotor
//! inertias, the permuted pattern is therefore equivalent for the data at hand. The caller says which
//! columns are interchangeable (groups); by default nothing is merged. A merged family keeps, from each
//! class of equivalent patterns, the one with the smallest id: within every group the column vectors
//! (read top-down, row 0 most significant) are non-decreasing. Each kept pattern carries its
//! multiplicity (the number of family patterns it stands for).
//! In the `Upper` family no two patterns are related by a column permutation (the lowest non-zero of
//! column r is its diagonal entry, so only the identity keeps a pattern upper), so merging never
//! changes it. Row permutations are never merged: rows are joints.

use crate::error::{Error, ErrorKind, Result};

/// Largest n whose patterns have ids (n*n <= 64 bits).
pub const MAX_N: usize = 8;
/// Largest n for the `General` family (the matching state is a 64-bit set of column subsets).
pub const MAX_N_GENERAL: usize = 6;

/// Bit of the id that holds entry (i, j) of an n x n pattern.
#[inline]
pub fn bit_index(n: usize, i: usize, j: usize) -> u32 {
    (n * n - 1 - (i * n + j)) as u32
}

/// Whether entry (i, j) is set in pattern `id`.
#[inline]
pub fn entry(id: u64, n: usize, i: usize, j: usize) -> bool {
    (id >> bit_index(n, i, j)) & 1 == 1
}

/// Row i of pattern `id` as an n-bit mask in which column j is bit n-1-j (the id's own layout).
#[inline]
fn row_bits(id: u64, n: usize, i: usize) -> u32 {
    ((id >> (n * (n - 1 - i))) & ((1u64 << n) - 1)) as u32
}

/// Column j as an n-bit number in which row i is bit n-1-i (row 0 most significant).
#[inline]
fn column_value(id: u64, n: usize, j: usize) -> u32 {
    let mut v = 0u32;
    for i in 0..n {
        v = (v << 1) | entry(id, n, i, j) as u32;
    }
    v
}

/// Number of distinct ids of n x n patterns, 2^(n*n), as u128 (it is 2^64 at n = 8).
pub fn id_space(n: usize) -> u128 {
    1u128 << (n * n)
}

/// The pattern of the given n x n boolean entries (row-major).
pub fn id_from_entries(n: usize, entries: &[bool]) -> u64 {
    debug_assert_eq!(entries.len(), n * n);
    entries.iter().fold(0u64, |acc, &b| (acc << 1) | b as u64)
}

/// Structural nonsingularity by augmenting paths (Kuhn's algorithm), independent of the cursor's
/// subset-state enumeration: true iff rows and columns can be perfectly matched along non-zeros.
pub fn is_structurally_nonsingular(n: usize, id: u64) -> bool {
    fn augment(
        n: usize,
        id: u64,
        row: usize,
        seen: &mut u32,
        match_col: &mut [usize; MAX_N],
    ) -> bool {
        for c in 0..n {
            if entry(id, n, row, c) && *seen & (1 << c) == 0 {
                *seen |= 1 << c;
                if match_col[c] == usize::MAX || augment(n, id, match_col[c], seen, match_col) {
                    match_col[c] = row;
                    return true;
                }
            }
        }
        false
    }
    let mut match_col = [usize::MAX; MAX_N];
    (0..n).all(|r| {
        let mut seen = 0u32;
        augment(n, id, r, &mut seen, &mut match_col)
    })
}

/// Whether the pattern has the "upper" form: non-zero diagonal, zeros below it.
pub fn is_upper(n: usize, id: u64) -> bool {
    (0..n).all(|i| entry(id, n, i, i) && (0..i).all(|j| !entry(id, n, i, j)))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Family {
    Upper,
    General,
}

impl Family {
    pub fn parse(name: &str) -> Result<Family> {
        match name {
            "upper" => Ok(Family::Upper),
            "general" => Ok(Family::General),
            other => Err(Error::value(
                "family",
                format!("expected \"upper\" or \"general\"; got {other:?}"),
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Family::Upper => "upper",
            Family::General => "general",
        }
    }
}

/// A family of patterns with optional non-zero-count limits and groups of interchangeable columns.
#[derive(Clone, Debug)]
pub struct FamilySpec {
    n: usize,
    family: Family,
    min_nz: u32,
    max_nz: u32,
    /// Disjoint groups (each sorted, >= 2 columns) of interchangeable columns.
    groups: Vec<Vec<usize>>,
    /// Adjacent columns of every group as row-mask bits (left, right): a canonical pattern has
    /// column left <= column right, which the cursor checks row by row (`tie_step`).
    pairs: Vec<(u32, u32)>,
}

impl FamilySpec {
    pub fn new(
        n: usize,
        family: Family,
        min_nonzeros: Option<u32>,
        max_nonzeros: Option<u32>,
        interchangeable: &[Vec<usize>],
    ) -> Result<Self> {
        if n == 0 || n > MAX_N {
            return Err(Error::value(
                "n",
                format!("expected 1 <= n <= {MAX_N}; got {n}"),
            ));
        }
        if family == Family::General && n > MAX_N_GENERAL {
            return Err(Error::value(
                "n",
                format!("the \"general\" family is enumerated for n <= {MAX_N_GENERAL}; got {n}"),
            ));
        }
        let nn = (n * n) as u32;
        let min_nz = min_nonzeros.unwrap_or(0);
        let max_nz = max_nonzeros.unwrap_or(nn).min(nn);
        let mut seen = vec![false; n];
        let mut groups = Vec::new();
        for (g, group) in interchangeable.iter().enumerate() {
            let mut cols = group.clone();
            cols.sort_unstable();
            for &c in &cols {
                if c >= n {
                    return Err(Error::value(
                        "interchangeable",
                        format!("group {g}: column {c} is out of range 0..{n}"),
                    ));
                }
                if seen[c] {
                    return Err(Error::value(
                        "interchangeable",
                        format!("group {g}: column {c} appears twice (groups must be disjoint)"),
                    ));
                }
                seen[c] = true;
            }
            if cols.len() >= 2 {
                groups.push(cols);
            }
        }
        let bit = |c: usize| 1u32 << (n - 1 - c);
        let pairs = groups
            .iter()
            .flat_map(|g| g.windows(2).map(|w| (bit(w[0]), bit(w[1]))))
            .collect();
        Ok(FamilySpec {
            n,
            family,
            min_nz,
            max_nz,
            groups,
            pairs,
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn family(&self) -> Family {
        self.family
    }

    fn nz_ok(&self, id: u64) -> bool {
        let p = id.count_ones();
        p >= self.min_nz && p <= self.max_nz
    }

    /// True iff `id` is in the family and is the kept representative of its class.
    pub fn contains(&self, id: u64) -> bool {
        if (id as u128) >= id_space(self.n) || !self.nz_ok(id) {
            return false;
        }
        match self.family {
            Family::Upper => is_upper(self.n, id),
            Family::General => is_structurally_nonsingular(self.n, id) && self.is_canonical(id),
        }
    }

    /// Within every group the column values are non-decreasing (the smallest id of the class).
    fn is_canonical(&self, id: u64) -> bool {
        self.groups.iter().all(|g| {
            let mut prev = 0u32;
            g.iter().all(|&c| {
                let v = column_value(id, self.n, c);
                let ok = v >= prev;
                prev = v;
                ok
            })
        })
    }

    /// Every adjacent pair still equal (the state before any row).
    fn all_tied(&self) -> u32 {
        ((1u64 << self.pairs.len()) - 1) as u32
    }

    /// Column values compare top-down (row 0 most significant), so after a row with mask `row` a
    /// pair that was tied (bit p of `ties`) breaks: left 0 / right 1 makes it strictly increasing
    /// for good (untied), left 1 / right 0 makes every completion non-canonical (`None`).
    #[inline]
    fn tie_step(&self, mut ties: u32, row: u32) -> Option<u32> {
        let mut t = ties;
        while t != 0 {
            let p = t.trailing_zeros();
            t &= t - 1;
            let (l, r) = self.pairs[p as usize];
            match (row & l != 0, row & r != 0) {
                (true, false) => return None,
                (false, true) => ties &= !(1 << p),
                _ => {}
            }
        }
        Some(ties)
    }

    /// How many family patterns `id` stands for (1 without merging, and always 1 for `Upper`).
    pub fn multiplicity(&self, id: u64) -> u64 {
        if self.family == Family::Upper {
            return 1;
        }
        let mut m = 1u64;
        for g in &self.groups {
            let mut vals: Vec<u32> = g.iter().map(|&c| column_value(id, self.n, c)).collect();
            vals.sort_unstable();
            // |g|! / prod(count_v!) distinct arrangements
            let mut arrangements = factorial(g.len() as u64);
            let mut run = 1u64;
            for k in 1..=vals.len() {
                if k < vals.len() && vals[k] == vals[k - 1] {
                    run += 1;
                } else {
                    arrangements /= factorial(run);
                    run = 1;
                }
            }
            m *= arrangements;
        }
        m
    }

    /// A cursor over the family's ids in ascending order, from `start` (inclusive) to `end`
    /// (exclusive; `None` = to the end of the id space).
    pub fn cursor(&self, start: u64, end: Option<u64>) -> Cursor<'_> {
        Cursor::new(self, start, end)
    }

    /// The number of patterns in the family (after merging), counted, not listed (why: listing the
    /// 6 x 6 general family, about 5e10 patterns, took most of a day before a sweep could start):
    /// `Upper` in closed form (merging never changes it), `General` by dynamic programming over the
    /// rows, and a merged `General` family by Burnside's lemma over those counts (`count_merged`).
    /// Deterministic; never materializes the family.
    pub fn count(&self) -> u64 {
        match self.family {
            Family::Upper => self.count_upper(),
            Family::General if self.groups.is_empty() => self.count_general(),
            Family::General => self.count_merged(),
        }
    }

    /// sum over k of C(f, k) for the f free strictly-upper entries, n + k non-zeros within the limits.
    fn count_upper(&self) -> u64 {
        let n = self.n as u32;
        let f = n * (n - 1) / 2;
        let mut binom = 1u64; // C(f, k)
        let mut total = 0u64;
        for k in 0..=f {
            if n + k >= self.min_nz && n + k <= self.max_nz {
                total += binom;
            }
            binom = binom * u64::from(f - k) / u64::from(k + 1);
        }
        total
    }

    /// Row by row, the number of row-mask prefixes reaching each (state, non-zeros so far), where
    /// the state is the set of column subsets the rows so far can be matched onto (`step`): a pattern
    /// is in the family iff its final state is non-empty (the full column set). Prefixes with an
    /// empty state, or already over the non-zero limit, can never complete and are dropped.
    fn count_general(&self) -> u64 {
        let rows: Vec<u32> = (0..1u32 << self.n).collect();
        self.count_rows(&rows)
    }

    /// The row DP of `count_general` with every row's mask drawn from `rows`.
    fn count_rows(&self, rows: &[u32]) -> u64 {
        use std::collections::HashMap;
        let n = self.n;
        let track_nz = self.min_nz > 0 || self.max_nz < (n * n) as u32;
        let mut cur: HashMap<(u64, u32), u64> = HashMap::from([((1u64, 0u32), 1u64)]);
        for _ in 0..n {
            let mut next: HashMap<(u64, u32), u64> = HashMap::with_capacity(cur.len() * 4);
            for (&(state, nz), &ways) in &cur {
                for &row in rows {
                    let nz2 = nz + row.count_ones();
                    if nz2 > self.max_nz {
                        continue;
                    }
                    let s2 = step(state, row);
                    if s2 != 0 {
                        *next
                            .entry((s2, if track_nz { nz2 } else { 0 }))
                            .or_insert(0) += ways;
                    }
                }
            }
            cur = next;
        }
        cur.iter()
            .filter(|(&(_, nz), _)| !track_nz || nz >= self.min_nz)
            .map(|(_, &ways)| ways)
            .sum()
    }

    /// The number of classes (orbits) of the general family under the permutations of columns
    /// within each group, by Burnside's lemma: the mean over the group G of the number of family
    /// patterns each permutation g fixes. g fixes a pattern iff the columns of each of its cycles
    /// are equal, and since the family (matching, non-zero limits) is invariant under every column
    /// permutation, that number depends only on g's cycle lengths: it is the row DP with each row
    /// constant on consecutive blocks of those lengths. So a few DPs (at most one per partition of
    /// n) replace listing: n = 6 with all columns interchangeable in milliseconds, not many minutes.
    fn count_merged(&self) -> u64 {
        use std::collections::HashMap;
        let n = self.n;
        let in_group: usize = self.groups.iter().map(Vec::len).sum();
        // every combination of one cycle type per group: (class size product, cycle lengths)
        let mut combos: Vec<(u128, Vec<usize>)> = vec![(1, vec![1; n - in_group])];
        for g in &self.groups {
            let m = g.len();
            let mut next = Vec::new();
            for (size, lengths) in &combos {
                for part in partitions(m) {
                    let mut l = lengths.clone();
                    l.extend(&part);
                    next.push((size * class_size(m, &part), l));
                }
            }
            combos = next;
        }
        let mut fixed: HashMap<Vec<usize>, u64> = HashMap::new();
        let mut total = 0u128;
        for (size, mut lengths) in combos {
            lengths.sort_unstable();
            let f = *fixed.entry(lengths.clone()).or_insert_with(|| {
                let rows = block_constant_rows(n, &lengths);
                self.count_rows(&rows)
            });
            total += size * u128::from(f);
        }
        let order: u128 = self
            .groups
            .iter()
            .map(|g| u128::from(factorial(g.len() as u64)))
            .product();
        debug_assert_eq!(total % order, 0);
        (total / order) as u64
    }

    /// The count by listing (parallel over the values of the first row); tests check the counts
    /// against it.
    #[cfg(test)]
    fn count_listed(&self) -> u64 {
        use rayon::prelude::*;
        let n = self.n;
        if n == 1 {
            return self.cursor(0, None).count() as u64;
        }
        let shift = n * (n - 1);
        (0..(1u64 << n))
            .into_par_iter()
            .map(|r0| {
                let start = r0 << shift;
                let end = if r0 + 1 == 1u64 << n {
                    None
                } else {
                    Some((r0 + 1) << shift)
                };
                self.cursor(start, end).count() as u64
            })
            .sum()
    }
}

fn factorial(k: u64) -> u64 {
    (1..=k).product::<u64>().max(1)
}

/// The partitions of m (parts non-increasing).
fn partitions(m: usize) -> Vec<Vec<usize>> {
    fn rec(left: usize, max: usize, cur: &mut Vec<usize>, out: &mut Vec<Vec<usize>>) {
        if left == 0 {
            out.push(cur.clone());
            return;
        }
        for p in (1..=left.min(max)).rev() {
            cur.push(p);
            rec(left - p, p, cur, out);
            cur.pop();
        }
    }
    let mut out = Vec::new();
    rec(m, m, &mut Vec::new(), &mut out);
    out
}

/// How many permutations of m items have the cycle lengths `part`: m! / prod(l^c_l c_l!).
fn class_size(m: usize, part: &[usize]) -> u128 {
    let mut z = 1u128;
    let mut k = 0;
    while k < part.len() {
        let run = part[k..].iter().take_while(|&&l| l == part[k]).count();
        z *= (part[k] as u128).pow(run as u32) * u128::from(factorial(run as u64));
        k += run;
    }
    u128::from(factorial(m as u64)) / z
}

/// The n-bit row masks (column j = bit n-1-j) that are constant on consecutive column blocks of the
/// given lengths.
fn block_constant_rows(n: usize, lengths: &[usize]) -> Vec<u32> {
    let mut blocks = Vec::with_capacity(lengths.len());
    let mut start = 0;
    for &l in lengths {
        let ones = (1u32 << l) - 1;
        blocks.push(ones << (n - start - l));
        start += l;
    }
    debug_assert_eq!(start, n);
    (0..1u32 << blocks.len())
        .map(|sel| {
            blocks
                .iter()
                .enumerate()
                .filter(|(b, _)| sel >> b & 1 == 1)
                .fold(0, |acc, (_, &m)| acc | m)
        })
        .collect()
}

/// Streams a family in ascending id order. `position()` is the id to resume from after the last item
/// returned (`None` once exhausted), so chunks can be fetched statelessly: `cursor(position, end)`.
pub struct Cursor<'a> {
    spec: &'a FamilySpec,
    end: Option<u64>,
    done: bool,
    inner: Inner,
}

enum Inner {
    /// The free strictly-upper entries, as a counter `m` (its most significant bit is the first free
    /// entry in row-major order, so id(m) is increasing in m).
    Upper {
        m: u64,
        free_bits: Vec<u32>,
        diag: u64,
    },
    /// An odometer over the rows' bit masks with per-prefix matching states, non-zero counts and
    /// tied column pairs (so a merged family skips every non-canonical prefix instead of listing
    /// the whole family and filtering it).
    General {
        digits: [u32; MAX_N],
        states: [u64; MAX_N + 1],
        pops: [u32; MAX_N + 1],
        ties: [u32; MAX_N + 1],
        valid: usize,
    },
}

/// From the set `s` of column subsets (bit k of `s` = subset k) that the rows so far can be matched
/// onto, the set reachable after adding a row with column mask `row`.
#[inline]
fn step(mut s: u64, row: u32) -> u64 {
    let mut out = 0u64;
    while s != 0 {
        let sub = s.trailing_zeros();
        s &= s - 1;
        let mut free = row & !sub;
        while free != 0 {
            let c = free & free.wrapping_neg();
            free &= free - 1;
            out |= 1u64 << (sub | c);
        }
    }
    out
}

impl<'a> Cursor<'a> {
    fn new(spec: &'a FamilySpec, start: u64, end: Option<u64>) -> Self {
        let n = spec.n;
        let space = id_space(n);
        let mut done = (start as u128) >= space || end.is_some_and(|e| start >= e);
        let inner = match spec.family {
            Family::Upper => {
                let mut free_bits = Vec::new();
                let mut diag = 0u64;
                for i in 0..n {
                    diag |= 1u64 << bit_index(n, i, i);
                    for j in (i + 1)..n {
                        free_bits.push(bit_index(n, i, j));
                    }
                }
                let f = free_bits.len() as u32;
                let id_of = |m: u64| upper_id(m, &free_bits, diag);
                // the smallest m with id(m) >= start (binary search: id is increasing in m)
                let (mut lo, mut hi) = (0u64, 1u64 << f);
                while lo < hi {
                    let mid = lo + (hi - lo) / 2;
                    if id_of(mid) >= start {
                        hi = mid;
                    } else {
                        lo = mid + 1;
                    }
                }
                if lo == 1u64 << f {
                    done = true;
                }
                Inner::Upper {
                    m: lo,
                    free_bits,
                    diag,
                }
            }
            Family::General => {
                let mut digits = [0u32; MAX_N];
                if !done {
                    for (i, d) in digits.iter_mut().enumerate().take(n) {
                        *d = row_bits(start, n, i);
                    }
                }
                let mut states = [0u64; MAX_N + 1];
                states[0] = 1; // the empty subset
                let mut ties = [0u32; MAX_N + 1];
                ties[0] = spec.all_tied();
                Inner::General {
                    digits,
                    states,
                    pops: [0; MAX_N + 1],
                    ties,
                    valid: 0,
                }
            }
        };
        Cursor {
            spec,
            end,
            done,
            inner,
        }
    }

    /// The id to resume from: every family member >= it and not yet returned is still to come.
    pub fn position(&self) -> Option<u64> {
        if self.done {
            return None;
        }
        let n = self.spec.n;
        let pos = match &self.inner {
            Inner::Upper { m, free_bits, diag } => {
                if *m >= 1u64 << free_bits.len() {
                    return None;
                }
                upper_id(*m, free_bits, *diag)
            }
            Inner::General { digits, .. } => compose(n, digits),
        };
        match self.end {
            Some(e) if pos >= e => None,
            _ => Some(pos),
        }
    }

    /// Appends up to `max` ids (and their multiplicities) to the buffers; returns how many.
    pub fn next_chunk(&mut self, max: usize, ids: &mut Vec<u64>, mult: &mut Vec<u64>) -> usize {
        let mut k = 0;
        while k < max {
            match self.next() {
                Some(id) => {
                    ids.push(id);
                    mult.push(self.spec.multiplicity(id));
                    k += 1;
                }
                None => break,
            }
        }
        k
    }
}

#[inline]
fn upper_id(m: u64, free_bits: &[u32], diag: u64) -> u64 {
    let f = free_bits.len();
    let mut id = diag;
    for (k, &b) in free_bits.iter().enumerate() {
        id |= ((m >> (f - 1 - k)) & 1) << b;
    }
    id
}

#[inline]
fn compose(n: usize, digits: &[u32; MAX_N]) -> u64 {
    digits[..n]
        .iter()
        .fold(0u64, |acc, &d| (acc << n) | d as u64)
}

impl Iterator for Cursor<'_> {
    type Item = u64;

    fn next(&mut self) -> Option<u64> {
        let spec = self.spec;
        let n = spec.n;
        let end = self.end;
        while !self.done {
            match &mut self.inner {
                Inner::Upper { m, free_bits, diag } => {
                    let f = free_bits.len() as u32;
                    if *m >= 1u64 << f {
                        self.done = true;
                        break;
                    }
                    let id = upper_id(*m, free_bits, *diag);
                    if end.is_some_and(|e| id >= e) {
                        self.done = true;
                        break;
                    }
                    *m += 1;
                    if spec.nz_ok(id) {
                        return Some(id);
                    }
                }
                Inner::General {
                    digits,
                    states,
                    pops,
                    ties,
                    valid,
                } => {
                    let full = (1u32 << n) - 1;
                    // bring the prefix states up to date; prune at the first row that cannot match
                    let mut pruned_at = None;
                    let mut k = *valid;
                    while k < n {
                        let s = step(states[k], digits[k]);
                        let pop = pops[k] + digits[k].count_ones();
                        let rest = ((n - 1 - k) * n) as u32;
                        let tied = spec.tie_step(ties[k], digits[k]);
                        if s == 0 || pop > spec.max_nz || pop + rest < spec.min_nz || tied.is_none()
                        {
                            pruned_at = Some(k);
                            break;
                        }
                        states[k + 1] = s;
                        pops[k + 1] = pop;
                        ties[k + 1] = tied.unwrap_or(0);
                        k += 1;
                    }
                    let at = match pruned_at {
                        Some(k) => {
                            *valid = k;
                            k
                        }
                        None => {
                            *valid = n;
                            n - 1
                        }
                    };
                    let id = compose(n, digits);
                    if end.is_some_and(|e| id >= e) {
                        self.done = true;
                        break;
                    }
                    // advance the odometer at row `at` (zeroing the rows after it), carrying
                    let mut r = at;
                    loop {
                        if digits[r] < full {
                            digits[r] += 1;
                            for d in digits[(r + 1)..n].iter_mut() {
                                *d = 0;
                            }
                            *valid = (*valid).min(r);
                            break;
                        }
                        if r == 0 {
                            self.done = true;
                            break;
                        }
                        r -= 1;
                    }
                    if pruned_at.is_none() {
                        debug_assert!(spec.is_canonical(id));
                        return Some(id);
                    }
                }
            }
        }
        None
    }
}

/// One chunk of a family: up to `max` ids from `start` (inclusive) to `end` (exclusive), their
/// multiplicities, and the id to resume from (`None` when the family is exhausted).
pub fn family_chunk(
    spec: &FamilySpec,
    start: u64,
    end: Option<u64>,
    max: usize,
) -> (Vec<u64>, Vec<u64>, Option<u64>) {
    let mut cur = spec.cursor(start, end);
    let mut ids = Vec::with_capacity(max.min(1 << 20));
    let mut mult = Vec::with_capacity(max.min(1 << 20));
    cur.next_chunk(max, &mut ids, &mut mult);
    (ids, mult, cur.position())
}

/// Structural nonsingularity of a batch of ids (checks n and the id range).
pub fn structurally_nonsingular_batch(n: usize, ids: &[u64]) -> Result<Vec<bool>> {
    if n == 0 || n > MAX_N {
        return Err(Error::value(
            "n",
            format!("expected 1 <= n <= {MAX_N}; got {n}"),
        ));
    }
    ids.iter()
        .enumerate()
        .map(|(k, &id)| {
            if (id as u128) >= id_space(n) {
                Err(Error::new(
                    ErrorKind::Value,
                    "ids",
                    format!("{id} is not the id of a {n} x {n} pattern"),
                )
                .at(vec![k]))
            } else {
                Ok(is_structurally_nonsingular(n, id))
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force: some permutation sigma with entry (i, sigma(i)) set for all i.
    fn permanent_positive(n: usize, id: u64) -> bool {
        fn rec(n: usize, id: u64, row: usize, used: u32) -> bool {
            if row == n {
                return true;
            }
            (0..n).any(|c| {
                used & (1 << c) == 0 && entry(id, n, row, c) && rec(n, id, row + 1, used | (1 << c))
            })
        }
        rec(n, id, 0, 0)
    }

    fn permutations(items: &[usize]) -> Vec<Vec<usize>> {
        if items.len() <= 1 {
            return vec![items.to_vec()];
        }
        let mut out = Vec::new();
        for k in 0..items.len() {
            let mut rest = items.to_vec();
            let x = rest.remove(k);
            for mut p in permutations(&rest) {
                p.insert(0, x);
                out.push(p);
            }
        }
        out
    }

    /// Pattern with columns moved: new column `dst[k]` = old column `src[k]`.
    fn permute_columns(n: usize, id: u64, src: &[usize], dst: &[usize]) -> u64 {
        let mut map: Vec<usize> = (0..n).collect();
        for (s, d) in src.iter().zip(dst) {
            map[*d] = *s;
        }
        let entries: Vec<bool> = (0..n * n)
            .map(|k| entry(id, n, k / n, map[k % n]))
            .collect();
        id_from_entries(n, &entries)
    }

    fn all(spec: &FamilySpec) -> Vec<u64> {
        spec.cursor(0, None).collect()
    }

    #[test]
    fn id_layout() {
        // [[1, 1], [0, 1]] reads 1101
        assert_eq!(id_from_entries(2, &[true, true, false, true]), 0b1101);
        assert!(entry(0b1101, 2, 0, 0) && entry(0b1101, 2, 0, 1) && !entry(0b1101, 2, 1, 0));
        assert_eq!(column_value(0b1101, 2, 0), 0b10);
        assert_eq!(column_value(0b1101, 2, 1), 0b11);
    }

    #[test]
    fn upper_counts_and_order() {
        for n in 1..=6 {
            let spec = FamilySpec::new(n, Family::Upper, None, None, &[]).unwrap();
            let ids = all(&spec);
            assert_eq!(ids.len() as u64, 1u64 << (n * (n - 1) / 2), "n = {n}");
            assert_eq!(spec.count(), ids.len() as u64);
            assert!(ids.windows(2).all(|w| w[0] < w[1]));
            assert!(ids
                .iter()
                .all(|&id| is_upper(n, id) && is_structurally_nonsingular(n, id)));
        }
        // n = 3 exhaustive against the definition
        let brute: Vec<u64> = (0..1u64 << 9).filter(|&id| is_upper(3, id)).collect();
        assert_eq!(
            all(&FamilySpec::new(3, Family::Upper, None, None, &[]).unwrap()),
            brute
        );
    }

    #[test]
    fn general_counts_match_brute_force() {
        // n x n 0/1 matrices with a positive permanent: 1, 7, 247, 37823
        let expected = [1u64, 7, 247, 37823];
        for n in 1..=4 {
            let spec = FamilySpec::new(n, Family::General, None, None, &[]).unwrap();
            let ids = all(&spec);
            let brute: Vec<u64> = (0..1u64 << (n * n))
                .filter(|&id| permanent_positive(n, id))
                .collect();
            assert_eq!(ids, brute, "n = {n}");
            assert_eq!(ids.len() as u64, expected[n - 1]);
            assert_eq!(spec.count(), expected[n - 1]);
            assert!(ids.iter().all(|&id| is_structurally_nonsingular(n, id)));
        }
    }

    #[test]
    fn counting_equals_listing() {
        // the closed form (upper) and the row DP (general) against the cursor, with and without limits
        for fam in [Family::Upper, Family::General] {
            for n in 1..=5 {
                let nn = (n * n) as u32;
                for (lo, hi) in [
                    (None, None),
                    (Some(n as u32 + 2), None),
                    (None, Some(nn / 2)),
                    (Some(nn / 3), Some(nn - 3)),
                ] {
                    let spec = FamilySpec::new(n, fam, lo, hi, &[]).unwrap();
                    if fam == Family::General && n == 5 && lo.is_none() && hi.is_none() {
                        assert_eq!(spec.count(), 23_191_071); // the README's count (listing it takes seconds)
                        continue;
                    }
                    assert_eq!(
                        spec.count(),
                        spec.count_listed(),
                        "{fam:?} n = {n} {lo:?} {hi:?}"
                    );
                }
            }
        }
        // the 6 x 6 general family is too large to list in a test: cross-checked up to 9 non-zeros,
        // and in full against OEIS A088672 (n x n 0/1 matrices with a positive permanent)
        let spec = FamilySpec::new(6, Family::General, None, Some(9), &[]).unwrap();
        assert_eq!(spec.count(), spec.count_listed());
        let all6 = FamilySpec::new(6, Family::General, None, None, &[]).unwrap();
        assert_eq!(all6.count(), 54_812_742_655);
    }

    #[test]
    fn kuhn_matches_brute_force() {
        for n in 1..=4 {
            for id in 0..1u64 << (n * n) {
                assert_eq!(
                    is_structurally_nonsingular(n, id),
                    permanent_positive(n, id),
                    "n = {n}, id = {id}"
                );
            }
        }
    }

    #[test]
    fn nonzero_limits() {
        for fam in [Family::Upper, Family::General] {
            let n = 4;
            let all_ids = all(&FamilySpec::new(n, fam, None, None, &[]).unwrap());
            for (lo, hi) in [
                (Some(5), None),
                (None, Some(7)),
                (Some(6), Some(9)),
                (Some(16), Some(16)),
            ] {
                let spec = FamilySpec::new(n, fam, lo, hi, &[]).unwrap();
                let want: Vec<u64> = all_ids
                    .iter()
                    .copied()
                    .filter(|id| {
                        id.count_ones() >= lo.unwrap_or(0) && id.count_ones() <= hi.unwrap_or(16)
                    })
                    .collect();
                assert_eq!(all(&spec), want);
                assert_eq!(spec.count(), want.len() as u64);
            }
        }
    }

    #[test]
    fn chunks_resume_without_loss_or_duplication() {
        for (fam, n) in [
            (Family::Upper, 5),
            (Family::General, 3),
            (Family::General, 4),
        ] {
            let spec = FamilySpec::new(n, fam, None, None, &[]).unwrap();
            let want = all(&spec);
            for max in [1usize, 7, 1000] {
                let mut got = Vec::new();
                let mut pos = Some(0u64);
                while let Some(p) = pos {
                    let (ids, mult, next) = family_chunk(&spec, p, None, max);
                    assert!(ids.len() <= max);
                    assert!(mult.iter().all(|&m| m == 1));
                    if let Some(q) = next {
                        assert!(ids.last().is_none_or(|&l| q > l));
                    }
                    got.extend(ids);
                    pos = next;
                }
                assert_eq!(got, want, "{fam:?} n = {n}, chunk {max}");
            }
            // starting anywhere gives the members >= start; ranges split cleanly
            for start in [0u64, 1, 77, 1000, 4096, 50_000] {
                let tail: Vec<u64> = want.iter().copied().filter(|&id| id >= start).collect();
                assert_eq!(spec.cursor(start, None).collect::<Vec<_>>(), tail);
                let a: Vec<u64> = spec.cursor(0, Some(start)).collect();
                let b: Vec<u64> = spec.cursor(start, None).collect();
                assert_eq!([a, b].concat(), want);
            }
        }
    }

    #[test]
    fn merging_keeps_orbit_minimum_and_counts_orbit() {
        let n = 4;
        let full = all(&FamilySpec::new(n, Family::General, None, None, &[]).unwrap());
        for groups in [
            vec![vec![0, 1]],
            vec![vec![1, 3]],
            vec![vec![0, 2, 3]],
            vec![vec![0, 1], vec![2, 3]],
            vec![vec![0, 1, 2, 3]],
        ] {
            let spec = FamilySpec::new(n, Family::General, None, None, &groups).unwrap();
            // all permutations of the group (product over groups)
            let mut perms: Vec<(Vec<usize>, Vec<usize>)> = vec![(vec![], vec![])];
            for g in &groups {
                let mut next = Vec::new();
                for (s, d) in &perms {
                    for p in permutations(g) {
                        next.push(([s.clone(), g.clone()].concat(), [d.clone(), p].concat()));
                    }
                }
                perms = next;
            }
            let mut kept = Vec::new();
            let mut total = 0u64;
            for &id in &full {
                let orbit: std::collections::BTreeSet<u64> = perms
                    .iter()
                    .map(|(s, d)| permute_columns(n, id, s, d))
                    .collect();
                if *orbit.iter().next().unwrap() == id {
                    kept.push(id);
                    assert_eq!(
                        spec.multiplicity(id),
                        orbit.len() as u64,
                        "{groups:?} id {id}"
                    );
                    total += orbit.len() as u64;
                }
            }
            assert_eq!(all(&spec), kept, "{groups:?}");
            assert_eq!(total, full.len() as u64);
            assert_eq!(spec.count(), kept.len() as u64);
        }
    }

    #[test]
    fn merged_counts_equal_listing() {
        // Burnside's count against the pruned cursor, and the pruned cursor against filtering the
        // unmerged family by the canonical-form definition
        type Case = (usize, Vec<Vec<usize>>, Option<u32>, Option<u32>); // n, groups, limits
        let cases: Vec<Case> = vec![
            (2, vec![vec![0, 1]], None, None),
            (3, vec![vec![0, 1, 2]], None, None),
            (3, vec![vec![0, 2]], Some(4), None),
            (4, vec![vec![0, 1, 2, 3]], None, None),
            (4, vec![vec![1, 2]], None, Some(9)),
            (4, vec![vec![0, 3], vec![1, 2]], Some(6), Some(12)),
            (5, vec![vec![0, 1, 2, 3, 4]], None, None),
            (5, vec![vec![0, 4], vec![1, 2, 3]], None, None),
            (5, vec![vec![1, 3]], Some(8), Some(14)),
            (6, vec![vec![0, 1, 2, 3, 4, 5]], None, Some(10)),
            (6, vec![vec![0, 1, 2], vec![3, 4, 5]], Some(7), Some(9)),
        ];
        for (n, groups, lo, hi) in cases {
            let spec = FamilySpec::new(n, Family::General, lo, hi, &groups).unwrap();
            let listed = spec.count_listed();
            assert_eq!(spec.count(), listed, "n = {n} {groups:?} {lo:?} {hi:?}");
            if n <= 4 {
                let plain = FamilySpec::new(n, Family::General, lo, hi, &[]).unwrap();
                let want: Vec<u64> = all(&plain)
                    .into_iter()
                    .filter(|&id| spec.is_canonical(id))
                    .collect();
                assert_eq!(all(&spec), want, "n = {n} {groups:?}");
            }
            // the multiplicities add up to the unmerged family
            if n <= 5 {
                let plain = FamilySpec::new(n, Family::General, lo, hi, &[]).unwrap();
                let total: u64 = all(&spec).iter().map(|&id| spec.multiplicity(id)).sum();
                assert_eq!(total, plain.count(), "n = {n} {groups:?}");
            }
        }
        // n = 6, all columns interchangeable: 54 812 742 655 patterns in this many classes
        // (the sum over classes of the multiplicities is checked above for n <= 5)
        let all6 = FamilySpec::new(6, Family::General, None, None, &[(0..6).collect()]).unwrap();
        assert_eq!(all6.count(), spec_orbits_of_six());
    }

    /// Independent of Burnside: the classes of the 6 x 6 general family under all column
    /// permutations are its patterns with non-decreasing column values, i.e. multisets of 6 column
    /// vectors (6-bit, non-zero not required) whose matrix has a perfect matching. Count them by
    /// choosing the sorted columns directly (a multiset DP over column values with the matching
    /// state taken over columns instead of rows).
    fn spec_orbits_of_six() -> u64 {
        use std::collections::HashMap;
        // by_len[l]: (the set of row subsets the l columns so far can be matched onto, as `step`
        // over rows) -> ways. Non-decreasing sequences of 6 column values: values in increasing
        // order, each taken 0..=6 times in total.
        let mut by_len: Vec<HashMap<u64, u64>> = vec![HashMap::new(); 7];
        by_len[0].insert(1, 1); // no columns: the empty subset, one way
        for v in 0u32..64 {
            let mut next = by_len.clone();
            for len in 0..6 {
                for (&state, &ways) in &by_len[len] {
                    let mut s = state;
                    for extra in 1..=(6 - len) {
                        s = step(s, v);
                        if s == 0 {
                            break;
                        }
                        *next[len + extra].entry(s).or_insert(0) += ways;
                    }
                }
            }
            by_len = next;
        }
        by_len[6].values().sum()
    }

    #[test]
    fn upper_family_has_no_column_symmetric_pairs() {
        for n in 2..=4 {
            let ids = all(&FamilySpec::new(n, Family::Upper, None, None, &[]).unwrap());
            let cols: Vec<usize> = (0..n).collect();
            for &id in &ids {
                for p in permutations(&cols).into_iter().skip(1) {
                    assert!(!is_upper(n, permute_columns(n, id, &cols, &p)));
                }
            }
            // and so merging leaves it unchanged
            let merged =
                FamilySpec::new(n, Family::Upper, None, None, std::slice::from_ref(&cols)).unwrap();
            assert_eq!(all(&merged), ids);
        }
    }

    #[test]
    fn n5_general_streams() {
        // a slice of the n = 5 family against the brute-force definition
        let spec = FamilySpec::new(5, Family::General, None, None, &[]).unwrap();
        let (start, end) = (3u64 << 20, (3u64 << 20) + 200_000);
        let got: Vec<u64> = spec.cursor(start, Some(end)).collect();
        let want: Vec<u64> = (start..end)
            .filter(|&id| permanent_positive(5, id))
            .collect();
        assert_eq!(got, want);
    }

    #[test]
    fn bad_arguments() {
        assert!(FamilySpec::new(0, Family::Upper, None, None, &[]).is_err());
        assert!(FamilySpec::new(9, Family::Upper, None, None, &[]).is_err());
        assert!(FamilySpec::new(7, Family::General, None, None, &[]).is_err());
        assert!(FamilySpec::new(3, Family::General, None, None, &[vec![0, 3]]).is_err());
        assert!(
            FamilySpec::new(3, Family::General, None, None, &[vec![0, 1], vec![1, 2]]).is_err()
        );
        assert!(Family::parse("lower").is_err());
        assert!(structurally_nonsingular_batch(2, &[16]).is_err());
    }
}
