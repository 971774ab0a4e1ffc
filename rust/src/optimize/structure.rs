//! Structural facts about a gearing pattern (the set of entries of A that may be non-zero):
//! its free-entry list, a perfect matching (without one, every A with the pattern is singular),
//! and whether it contains a full triangle after reordering rows and columns (then the pattern
//! attains the bound of eq. 42 for every M_m, and the optimum is known in closed form), is a 3 x 3
//! cyclic band, or splits into two blocks with a triangle each (closed forms too).

use std::collections::HashSet;
use std::sync::OnceLock;

use super::band::BandCycle;
use super::yyt::YytTerms;
use crate::error::{Error, ErrorKind, Result};

/// What the optimizer needs to know about one pattern.
#[derive(Clone, Debug)]
pub struct PatternInfo {
    pub n: usize,
    /// Free entries (row, col), row-major order: the optimization variables.
    pub free: Vec<(usize, usize)>,
    /// A perfect matching: row i uses column `matching[i]`. Identity when the diagonal is free.
    pub matching: Vec<usize>,
    /// Up to `max_matchings(n)` distinct perfect matchings (the first is `matching`): local maxima
    /// differ in which transversal of the pattern carries the large gear ratios, so the optimizer
    /// starts once along each (see `aligned`).
    pub matchings: Vec<Vec<usize>>,
    /// For each of `matchings` (same order), a row order p and the column order q = m(p): the
    /// start along matching m is the reverse-Cholesky factor of C in the orders (p, q) (upper
    /// triangular there, its diagonal on m), restricted to the pattern. p keeps as many free
    /// entries inside that triangle as a greedy ordering finds (all when the pattern has no
    /// cycle through m).
    pub aligned: Vec<(Vec<usize>, Vec<usize>)>,
    /// Row order p and column order q such that (p[a], q[b]) is free for all a <= b.
    pub triangle: Option<(Vec<usize>, Vec<usize>)>,
    /// n = 3 with two free entries in every row and column: row p[a] is free in columns q[a] and
    /// q[a + 1 mod 3], the cyclic band of `cycle3`, whose first start is a closed form (the exact
    /// optimum where the bound can be attained, a point on the fold where it cannot).
    pub cycle3: Option<([usize; 3], [usize; 3])>,
    /// n >= 4 and a cyclic band after reordering (`band_cycle`): two matchings, and F's local
    /// maxima differ in where the cycle is nearly broken, so the first matching's aligned order
    /// also starts from each of its rotations (`single::push_aligned`).
    pub cyclic_band: bool,
    /// A cyclic band of any n from 3 to `band::MAX_N` (the cycle3 patterns and the cyclic bands
    /// above): its cycle as indices, for the closed-form |det Y| and Y^{-1} of `band`.
    pub band: Option<BandCycle>,
    /// Two blocks: row order p, column order q (length n) and k (1 <= n - k <= k) such that no
    /// free entry joins rows p[..k] with columns q[k..] or rows p[k..] with columns q[..k], and
    /// (p[a], q[b]) is free for a <= b < k and for k <= a <= b. Y Y^T then ranges over all SPD
    /// matrices with that two-block structure, and the optimum is a closed form
    /// (`single::split_factor`). n - k = 1: an entry alone in its row and its column.
    pub split: Option<(Vec<usize>, Vec<usize>, usize)>,
    /// The non-zero terms of Y Y^T on the pattern (`yyt`), listed when first asked for: only the
    /// start values of several starts and the lockstep lanes use them, and a topology sweep
    /// analyses tens of thousands of patterns that need neither.
    yyt: OnceLock<YytTerms>,
}

impl PatternInfo {
    pub fn is(&self, i: usize, j: usize) -> bool {
        self.free.binary_search(&(i, j)).is_ok()
    }

    /// The non-zero terms of Y Y^T on the pattern (for C + Y Y^T in the start values and lanes).
    pub fn yyt(&self) -> &YytTerms {
        self.yyt.get_or_init(|| YytTerms::new(self.n, &self.free))
    }

    /// Exactly one free entry per row and column: the optimum is the matching (diagonal) solution.
    pub fn is_matching_only(&self) -> bool {
        self.free.len() == self.n
    }
}

/// Reads a 0/1 (n x n, row-major) pattern. `Err` names the argument and the problem; `index` is
/// filled in by the caller.
pub fn analyse(name: &'static str, entries: &[f64], n: usize) -> Result<PatternInfo> {
    let mut free = Vec::with_capacity(entries.iter().filter(|&&v| v == 1.0).count());
    for i in 0..n {
        for j in 0..n {
            let v = entries[i * n + j];
            if v == 1.0 {
                free.push((i, j));
            } else if v != 0.0 {
                return Err(Error::new(
                    ErrorKind::Value,
                    name,
                    format!(
                        "expected a 0/1 or boolean ({n}, {n}) pattern; entry ({i}, {j}) is {v}"
                    ),
                ));
            }
        }
    }
    // the free columns of each row: a run of the row-major free list, collected at its length
    let mut adj: Vec<Vec<usize>> = vec![Vec::new(); n];
    for run in free.chunk_by(|a, b| a.0 == b.0) {
        adj[run[0].0] = run.iter().map(|e| e.1).collect();
    }
    let matching = perfect_matching(&adj, n).ok_or_else(|| {
        Error::new(
            ErrorKind::StructurallySingular,
            name,
            format!("pattern is structurally singular: no ({n}, {n}) structure matrix with these non-zero entries is invertible (no perfect matching of rows to columns), so A.C. = 0 for every choice of gear ratios"),
        )
    })?;
    // rows as u32 masks, which hold n <= 31 columns (`find_triangle`'s limit; above it a shift
    // by n would overflow)
    let triangle = if n <= 31 {
        let rows: Vec<u32> = (0..n)
            .map(|i| adj[i].iter().fold(0u32, |m, &j| m | (1 << j)))
            .collect();
        find_triangle(&rows, n)
    } else {
        None
    };
    let matchings = if triangle.is_some() || free.len() == n {
        vec![matching.clone()]
    } else {
        diverse_matchings(&adj, &free, n, &matching)
    };
    let aligned = matchings
        .iter()
        .map(|m| {
            let p = aligned_order(&adj, m);
            let q = p.iter().map(|&r| m[r]).collect();
            (p, q)
        })
        .collect();
    // a cyclic band: at n = 3 with its orders for `cycle3`'s closed form, above it a flag
    let band = band_cycle(&adj);
    let cycle3 = band
        .as_ref()
        .filter(|_| n == 3)
        .map(|(p, q)| ([p[0], p[1], p[2]], [q[0], q[1], q[2]]));
    let cyclic_band = n >= 4 && band.is_some();
    let band = band
        .filter(|_| n <= super::band::MAX_N)
        .map(|(p, q)| BandCycle::new(&p, &q, &free));
    let split = if n <= 31 && triangle.is_none() && free.len() > n {
        find_split(&adj, n)
    } else {
        None
    };
    Ok(PatternInfo {
        n,
        free,
        matching,
        matchings,
        aligned,
        triangle,
        cycle3,
        cyclic_band,
        band,
        split,
        yyt: OnceLock::new(),
    })
}

/// The orders of `PatternInfo::split`: the pattern's bipartite graph (rows and columns, joined by
/// the free entries) has exactly two connected components, each with a full triangle (each is
/// square, as the pattern has a perfect matching). The larger block comes first. n <= 31
/// (`find_triangle`'s masks).
fn find_split(adj: &[Vec<usize>], n: usize) -> Option<(Vec<usize>, Vec<usize>, usize)> {
    let (rows_in, cols_in) = component(adj, 0);
    let mut blocks = Vec::with_capacity(2);
    for side in [true, false] {
        let rows: Vec<usize> = (0..n).filter(|&r| rows_in[r] == side).collect();
        let cols: Vec<usize> = (0..n).filter(|&c| cols_in[c] == side).collect();
        if rows.is_empty() || rows.len() != cols.len() {
            return None;
        }
        blocks.push((rows, cols));
    }
    // the rest must be one component too
    let (rows2, cols2) = &blocks[1];
    let (r2, c2) = component(adj, rows2[0]);
    if rows2.iter().any(|&r| !r2[r]) || cols2.iter().any(|&c| !c2[c]) {
        return None;
    }
    blocks.sort_by_key(|b| std::cmp::Reverse(b.0.len()));
    let k = blocks[0].0.len();
    let (mut p, mut q) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for (rows, cols) in &blocks {
        // the block renumbered: its columns by their place in `cols`
        let masks: Vec<u32> = rows
            .iter()
            .map(|&r| {
                adj[r].iter().fold(0u32, |m, c| {
                    m | (1 << cols.binary_search(c).expect("a column of the block"))
                })
            })
            .collect();
        let (bp, bq) = find_triangle(&masks, rows.len())?;
        p.extend(bp.into_iter().map(|a| rows[a]));
        q.extend(bq.into_iter().map(|b| cols[b]));
    }
    Some((p, q, k))
}

/// The rows and columns of the pattern's bipartite graph connected to row `start`, as masks.
fn component(adj: &[Vec<usize>], start: usize) -> (Vec<bool>, Vec<bool>) {
    let n = adj.len();
    let (mut rows_in, mut cols_in) = (vec![false; n], vec![false; n]);
    let mut stack = vec![start];
    rows_in[start] = true;
    while let Some(r) = stack.pop() {
        for &c in &adj[r] {
            if !cols_in[c] {
                cols_in[c] = true;
                for (r2, a) in adj.iter().enumerate() {
                    if !rows_in[r2] && a.contains(&c) {
                        rows_in[r2] = true;
                        stack.push(r2);
                    }
                }
            }
        }
    }
    (rows_in, cols_in)
}

/// Row order p and column order q when the pattern is a cyclic band after reordering: two free
/// entries in each row and column that form one cycle row - column - row - ... through all of
/// them; row p[a] enters by column q[a] and leaves by q[a + 1 mod n]. (At n = 3 every 2-regular
/// bipartite graph on 3 + 3 vertices is one cycle: `PatternInfo::cycle3`.)
fn band_cycle(adj: &[Vec<usize>]) -> Option<(Vec<usize>, Vec<usize>)> {
    let n = adj.len();
    if n < 3 || adj.iter().any(|r| r.len() != 2) {
        return None;
    }
    let mut col_rows = vec![Vec::with_capacity(2); n];
    for (i, r) in adj.iter().enumerate() {
        for &j in r {
            col_rows[j].push(i);
        }
    }
    if col_rows.iter().any(|c| c.len() != 2) {
        return None;
    }
    let (mut p, mut q) = (vec![0; n], vec![0; n]);
    q[0] = adj[0][0];
    for a in 0..n {
        let row = p[a];
        let out = if adj[row][0] == q[a] {
            adj[row][1]
        } else {
            adj[row][0]
        };
        let next = if col_rows[out][0] == row {
            col_rows[out][1]
        } else {
            col_rows[out][0]
        };
        if a + 1 < n {
            // back at the first row early: the entries form more than one cycle
            if next == p[0] {
                return None;
            }
            (q[a + 1], p[a + 1]) = (out, next);
        } else if out != q[0] {
            return None;
        }
    }
    Some((p, q))
}

/// A row order p for the start along perfect matching m (see `PatternInfo::aligned`): the free
/// entry (i, m[k]), i != k, lies inside the start's triangle iff row i comes before row k in p.
/// That is an ordering of the digraph i -> k with as few backward edges as possible (a minimum
/// feedback arc set); found greedily (Eades, Lin and Smyth): next the row with no incoming
/// edge from the rows left if there is one, else the one with the most outgoing minus incoming,
/// ties to the lowest index. An acyclic digraph is sorted topologically, keeping every entry.
///
/// Why this start: its Newton run ends at the local maximum in which m carries the large gear
/// ratios (seen on every ordering of every matching tried, n = 5 and 6), while the matching
/// optimum embedded along m (the former start) can run off to another matching's maximum and
/// miss the best one (found: 3 sparse patterns in 480 random instances, up to 0.03 in log A.C.).
fn aligned_order(adj: &[Vec<usize>], m: &[usize]) -> Vec<usize> {
    let n = m.len();
    // one scratch allocation: the row matched to each column, in- and out-degrees within the rows
    // left (kept up to date as rows leave: O(n^2) in all), which rows are left, and the edges
    let mut scratch = vec![0i64; 4 * n + n * n];
    let (row_of, rest) = scratch.split_at_mut(n);
    let (inc, rest) = rest.split_at_mut(n);
    let (out, rest) = rest.split_at_mut(n);
    let (left, edge) = rest.split_at_mut(n);
    for (i, &c) in m.iter().enumerate() {
        row_of[c] = i as i64;
    }
    // edge[i * n + k] = 1: (i, m[k]) is free, i != k
    for (i, row) in adj.iter().enumerate() {
        for &c in row {
            let k = row_of[c] as usize;
            if k != i {
                edge[i * n + k] = 1;
                out[i] += 1;
                inc[k] += 1;
            }
        }
    }
    left.fill(1);
    let mut p = Vec::with_capacity(n);
    for _ in 0..n {
        // the rows left in ascending order; the first with the largest key wins
        let mut pick = 0;
        let mut best = (false, i64::MIN);
        for v in (0..n).filter(|&v| left[v] == 1) {
            let key = (inc[v] == 0, out[v] - inc[v]);
            if key > best {
                best = key;
                pick = v;
            }
        }
        left[pick] = 0;
        p.push(pick);
        for v in (0..n).filter(|&v| left[v] == 1) {
            inc[v] -= edge[pick * n + v];
            out[v] -= edge[v * n + pick];
        }
    }
    p
}

/// At most this many perfect matchings are used as starting points (`max_matchings`).
pub const MAX_MATCHINGS: usize = 24;

/// How many perfect matchings an n x n pattern starts from, at most: 8 up to n = 8, 24 above.
/// Why more for large n: against an 8-start scipy search on random sparse patterns (density 0.3),
/// 8 starts missed the best maximum on 2 of 3 instances at n = 10 (by 4e-4 and 6e-3 in log A.C.),
/// 24 on none of 27 at n = 8..10, at 2-6x the time per solve. Up to n = 8 (the sizes of every test
/// and benchmark, and of the lockstep solver), 8 found every maximum the comparisons found.
pub fn max_matchings(n: usize) -> usize {
    if n <= 8 {
        8
    } else {
        MAX_MATCHINGS
    }
}

/// `first`, then matchings through free entries that none of the chosen ones uses yet (row-major,
/// each found by a matching with that entry forced), then further ones in depth-first order, at
/// most `max_matchings(n)` in all. Why cover the entries: local maxima differ in which transversal
/// carries the large gear ratios, and the first matchings in depth-first order share their first
/// rows' choices (measured: on a dense n = 6 pattern all eight used entry (0, 0) and every start
/// reached a maximum at 78 % of the bound, while matchings through (0, 5) reach 98 %).
fn diverse_matchings(
    adj: &[Vec<usize>],
    free: &[(usize, usize)],
    n: usize,
    first: &[usize],
) -> Vec<Vec<usize>> {
    let cap = max_matchings(n);
    let mut out = vec![first.to_vec()];
    if n > 64 {
        return out;
    }
    let mut masks = vec![0u64; 2 * n];
    let (covered, reach) = masks.split_at_mut(n);
    for i in 0..n {
        covered[i] = 1u64 << first[i];
    }
    // Entry (i, j) lies on some perfect matching iff it is on `first` or on an alternating cycle:
    // a path from column j back to first[i] in the digraph c -> c' (the row matched to c has c'
    // free). Reachability by bit sets; entries on no perfect matching need no search.
    for (r, &c) in first.iter().enumerate() {
        reach[c] = adj[r].iter().fold(0u64, |m, &k| m | (1 << k));
    }
    loop {
        let mut changed = false;
        for c in 0..n {
            let mut r = reach[c];
            let mut todo = r;
            while todo != 0 {
                let k = todo.trailing_zeros() as usize;
                todo &= todo - 1;
                r |= reach[k];
            }
            if r != reach[c] {
                reach[c] = r;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    // no free entry off `first` on an alternating cycle: `first` is the only perfect matching
    if free
        .iter()
        .all(|&(i, j)| first[i] == j || reach[j] & (1 << first[i]) == 0)
    {
        return out;
    }
    for &(i, j) in free {
        if out.len() >= cap {
            break;
        }
        if covered[i] & (1 << j) != 0 || reach[j] & (1 << first[i]) == 0 {
            continue;
        }
        // a perfect matching with row i on column j: row i keeps only j, the others lose j
        let forced: Vec<Vec<usize>> = (0..n)
            .map(|r| {
                if r == i {
                    vec![j]
                } else {
                    adj[r].iter().copied().filter(|&c| c != j).collect()
                }
            })
            .collect();
        match perfect_matching(&forced, n) {
            Some(m) => {
                for (r, &c) in m.iter().enumerate() {
                    covered[r] |= 1 << c;
                }
                out.push(m);
            }
            None => covered[i] |= 1 << j, // on no perfect matching
        }
    }
    if out.len() < cap {
        for m in some_matchings(adj, n, first) {
            if out.len() >= cap {
                break;
            }
            if !out.contains(&m) {
                out.push(m);
            }
        }
    }
    out
}

/// `first` and then further perfect matchings in depth-first order (rows in order, columns
/// ascending), at most `max_matchings(n)`, with a bounded search. A branch is abandoned as soon as some
/// unused column is free in none of the rows still to assign (no perfect matching can complete it:
/// for a triangular pattern this makes the search linear instead of exploring dead branches).
fn some_matchings(adj: &[Vec<usize>], n: usize, first: &[usize]) -> Vec<Vec<usize>> {
    struct Search<'a> {
        adj: &'a [Vec<usize>],
        /// rows in which column j is free, as a bit mask
        col_rows: Vec<u64>,
        cur: Vec<usize>,
        out: Vec<Vec<usize>>,
        cap: usize,
        budget: u32,
    }
    fn dfs(s: &mut Search, i: usize, used: u64) {
        if s.out.len() >= s.cap || s.budget == 0 {
            return;
        }
        s.budget -= 1;
        let n = s.adj.len();
        if i == n {
            if !s.out.contains(&s.cur) {
                s.out.push(s.cur.clone());
            }
            return;
        }
        // rows i.. are still to assign
        let rest = if i == 0 { u64::MAX } else { u64::MAX << i };
        let stranded = (0..n).any(|j| used & (1 << j) == 0 && s.col_rows[j] & rest == 0);
        if stranded {
            return;
        }
        for k in 0..s.adj[i].len() {
            let j = s.adj[i][k];
            if used & (1 << j) == 0 {
                s.cur.push(j);
                dfs(s, i + 1, used | (1 << j));
                s.cur.pop();
            }
        }
    }
    let mut s = Search {
        adj,
        col_rows: vec![0; n],
        cur: Vec::with_capacity(n),
        out: vec![first.to_vec()],
        cap: max_matchings(n),
        budget: 20_000,
    };
    if n <= 64 {
        for (i, row) in adj.iter().enumerate() {
            for &j in row {
                s.col_rows[j] |= 1 << i;
            }
        }
        dfs(&mut s, 0, 0);
    }
    s.out
}

/// Kuhn's augmenting paths; prefers the identity when the diagonal is free.
fn perfect_matching(adj: &[Vec<usize>], n: usize) -> Option<Vec<usize>> {
    if (0..n).all(|i| adj[i].contains(&i)) {
        return Some((0..n).collect());
    }
    let mut col_owner: Vec<Option<usize>> = vec![None; n];
    fn augment(
        i: usize,
        adj: &[Vec<usize>],
        seen: &mut [bool],
        owner: &mut [Option<usize>],
    ) -> bool {
        for &j in &adj[i] {
            if !seen[j] {
                seen[j] = true;
                if owner[j].is_none() || augment(owner[j].unwrap(), adj, seen, owner) {
                    owner[j] = Some(i);
                    return true;
                }
            }
        }
        false
    }
    for i in 0..n {
        let mut seen = vec![false; n];
        if !augment(i, adj, &mut seen, &mut col_owner) {
            return None;
        }
    }
    let mut m = vec![0; n];
    for (j, o) in col_owner.iter().enumerate() {
        m[o.unwrap()] = j;
    }
    Some(m)
}

/// Hashes the (rows, columns) mask pairs of `find_triangle`'s memo by one multiplication (the
/// default SipHash cost more than the search it memoises).
#[derive(Clone, Copy)]
struct MaskPairHash;

impl std::hash::BuildHasher for MaskPairHash {
    type Hasher = MaskPairHasher;
    fn build_hasher(&self) -> MaskPairHasher {
        MaskPairHasher(0)
    }
}

struct MaskPairHasher(u64);

impl std::hash::Hasher for MaskPairHasher {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_u32(&mut self, v: u32) {
        self.write_u64(v as u64);
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(26) ^ v).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

/// Searches row order p and column order q with (p[a], q[b]) free for a <= b. Peels the top row:
/// it must be full on the remaining columns (any full row will do: restricted to those columns
/// all full rows are alike); then one column leaves with it. Failed (rows, cols) states are memoised.
/// Rows are u32 masks, so n <= 31 (the caller builds them only then).
fn find_triangle(rows: &[u32], n: usize) -> Option<(Vec<usize>, Vec<usize>)> {
    fn go(
        rows: &[u32],
        rmask: u32,
        cmask: u32,
        p: &mut Vec<usize>,
        q: &mut Vec<usize>,
        failed: &mut HashSet<(u32, u32), MaskPairHash>,
    ) -> bool {
        if rmask == 0 {
            return true;
        }
        if failed.contains(&(rmask, cmask)) {
            return false;
        }
        let full = (0..rows.len()).find(|&r| rmask & (1 << r) != 0 && rows[r] & cmask == cmask);
        if let Some(r) = full {
            let mut c = cmask;
            while c != 0 {
                let j = c.trailing_zeros() as usize;
                c &= c - 1;
                p.push(r);
                q.push(j);
                if go(rows, rmask & !(1 << r), cmask & !(1 << j), p, q, failed) {
                    return true;
                }
                p.pop();
                q.pop();
            }
        }
        failed.insert((rmask, cmask));
        false
    }
    debug_assert!(n <= 31 && rows.len() == n);
    // a full triangle has n (n + 1) / 2 entries and a full row: without both there is none (the
    // common case in a family sweep, settled without a search)
    let all = (1u32 << n) - 1;
    let entries: u32 = rows.iter().map(|r| r.count_ones()).sum();
    if (entries as usize) < n * (n + 1) / 2 || !rows.iter().any(|&r| r & all == all) {
        return None;
    }
    let (mut p, mut q) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let mut failed = HashSet::with_hasher(MaskPairHash);
    if go(rows, all, all, &mut p, &mut q, &mut failed) {
        // q was built first-column-first: row p[a] owns columns q[a..]
        Some((p, q))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pat(rows: &[&str]) -> Vec<f64> {
        rows.iter()
            .flat_map(|r| r.chars().map(|c| if c == '1' { 1.0 } else { 0.0 }))
            .collect()
    }

    /// All perfect matchings by brute force over the permutations (n <= 6).
    fn all_matchings(adj: &[Vec<usize>], n: usize) -> Vec<Vec<usize>> {
        fn rec(
            i: usize,
            adj: &[Vec<usize>],
            used: u64,
            cur: &mut Vec<usize>,
            out: &mut Vec<Vec<usize>>,
        ) {
            if i == adj.len() {
                out.push(cur.clone());
                return;
            }
            for j in 0..adj.len() {
                if used & (1 << j) == 0 && adj[i].contains(&j) {
                    cur.push(j);
                    rec(i + 1, adj, used | (1 << j), cur, out);
                    cur.pop();
                }
            }
        }
        let mut out = Vec::new();
        rec(0, adj, 0, &mut Vec::with_capacity(n), &mut out);
        out
    }

    /// Random structurally nonsingular patterns, one per trial: n = 2 + trial % 5, density
    /// lo + span u (u uniform), and one shifted diagonal forced free. Returns n, the 0/1 entries
    /// and the free columns of each row.
    struct RandomPatterns(u64);

    impl RandomPatterns {
        fn rnd(&mut self) -> f64 {
            let mut lcg = crate::test_rng::Lcg(self.0);
            let u = (lcg.next_u64() >> 33) as f64 / (1u64 << 31) as f64;
            self.0 = lcg.0;
            u
        }

        fn next(&mut self, trial: usize, lo: f64, span: f64) -> (usize, Vec<f64>, Vec<Vec<usize>>) {
            let n = 2 + trial % 5;
            let density = lo + span * self.rnd();
            let mut e: Vec<f64> = (0..n * n)
                .map(|_| (self.rnd() < density) as u8 as f64)
                .collect();
            let shift = trial % n;
            for i in 0..n {
                e[i * n + (i + shift) % n] = 1.0; // structurally nonsingular
            }
            let adj = (0..n)
                .map(|i| (0..n).filter(|&j| e[i * n + j] == 1.0).collect())
                .collect();
            (n, e, adj)
        }
    }

    #[test]
    fn matchings_are_valid_distinct_and_cover_the_pattern() {
        let mut pats = RandomPatterns(7);
        let mut checked = 0;
        for trial in 0..20000 {
            let (n, e, adj) = pats.next(trial, 0.2, 0.6);
            let free: Vec<(usize, usize)> = (0..n * n)
                .filter(|&k| e[k] == 1.0)
                .map(|k| (k / n, k % n))
                .collect();
            let first = perfect_matching(&adj, n).unwrap();
            let got = diverse_matchings(&adj, &free, n, &first);
            let all = all_matchings(&adj, n);
            assert_eq!(got[0], first);
            assert_eq!(got.len(), all.len().min(max_matchings(n)));
            for (k, m) in got.iter().enumerate() {
                assert!(all.contains(m), "not a perfect matching: {m:?}");
                assert!(!got[..k].contains(m), "repeated: {m:?}");
            }
            // every entry on some perfect matching is used by a chosen one, unless the cap was reached
            let on_some = |i: usize, j: usize| all.iter().any(|m| m[i] == j);
            let used = |i: usize, j: usize| got.iter().any(|m| m[i] == j);
            // the greedy covering takes row 0's entries first, and they fit under the cap (n <= 7)
            for j in 0..n {
                assert!(
                    !on_some(0, j) || used(0, j),
                    "n={n}: entry (0, {j}) unused: {got:?}"
                );
            }
            let covering_done = free.iter().all(|&(i, j)| !on_some(i, j) || used(i, j));
            // each matching after the first covers at least one new entry: the covering needs at
            // most (entries on some perfect matching) - n + 1 of them
            let admissible = free.iter().filter(|&&(i, j)| on_some(i, j)).count();
            if admissible + 1 - n <= max_matchings(n) {
                assert!(
                    covering_done,
                    "n={n}: entries left uncovered: {free:?} -> {got:?}"
                );
                checked += (got.len() == max_matchings(n)) as usize;
            }
        }
        assert!(checked > 20, "too few capped cases checked: {checked}");
        // the dense pattern where depth-first matchings all used (0, 0) and every start reached a
        // maximum at 78 % of the bound (tests/test_optimize.py: the better one uses (0, 5))
        let p = pat(&["100001", "110000", "101101", "110111", "101110", "111111"]);
        let info = analyse("p", &p, 6).unwrap();
        assert!(
            info.matchings.iter().any(|m| m[0] == 5) && info.matchings.len() == max_matchings(6)
        );
    }

    #[test]
    fn aligned_orders_put_each_matching_on_the_diagonal() {
        let mut pats = RandomPatterns(11);
        let mut acyclic = 0;
        for trial in 0..5000 {
            let (n, e, adj) = pats.next(trial, 0.1, 0.5);
            let info = analyse("p", &e, n).unwrap();
            let unique = all_matchings(&adj, n).len() == 1;
            assert_eq!(info.aligned.len(), info.matchings.len());
            for (m, (p, q)) in info.matchings.iter().zip(&info.aligned) {
                let mut sorted = p.clone();
                sorted.sort_unstable();
                assert_eq!(
                    sorted,
                    (0..n).collect::<Vec<_>>(),
                    "not a permutation: {p:?}"
                );
                for a in 0..n {
                    assert_eq!(q[a], m[p[a]], "the triangle's diagonal is not the matching");
                }
                // a pattern with one perfect matching has no cycle through it: every free entry
                // lies inside the start's triangle
                let pos = |r: usize| p.iter().position(|&x| x == r).unwrap();
                let colpos = |c: usize| q.iter().position(|&x| x == c).unwrap();
                let inside = info
                    .free
                    .iter()
                    .filter(|&&(i, j)| pos(i) <= colpos(j))
                    .count();
                if unique {
                    assert_eq!(inside, info.free.len(), "{e:?}: {p:?} {q:?}");
                    acyclic += 1;
                }
            }
        }
        assert!(acyclic > 100, "too few acyclic cases: {acyclic}");
        // the "upper" family: the identity order
        let info = analyse("p", &pat(&["1101", "0110", "0011", "0001"]), 4).unwrap();
        assert_eq!(info.aligned, vec![(vec![0, 1, 2, 3], vec![0, 1, 2, 3])]);
    }

    #[test]
    fn upper_and_permuted_triangles_are_found() {
        let info = analyse("p", &pat(&["111", "011", "001"]), 3).unwrap();
        let (p, q) = info.triangle.clone().unwrap();
        for a in 0..3 {
            for b in a..3 {
                assert!(info.is(p[a], q[b]));
            }
        }
        // rows and columns shuffled
        let info = analyse("p", &pat(&["010", "111", "011"]), 3).unwrap();
        assert!(info.triangle.is_some());
    }

    /// All permutations of 0..n (n <= 4).
    fn permutations(n: usize) -> Vec<Vec<usize>> {
        if n == 0 {
            return vec![vec![]];
        }
        let mut out = Vec::new();
        for p in permutations(n - 1) {
            for pos in 0..n {
                let mut q = p.clone();
                q.insert(pos, n - 1);
                out.push(q);
            }
        }
        out
    }

    #[test]
    fn triangles_agree_with_a_search_over_all_row_and_column_orders() {
        // every pattern up to n = 3 and every 7th at n = 4, against all (p, q) pairs
        let mut found = 0;
        for n in 1..=4usize {
            let perms = permutations(n);
            let step = if n == 4 { 7 } else { 1 };
            for id in (0u32..1 << (n * n)).step_by(step) {
                let rows: Vec<u32> = (0..n).map(|i| (id >> (i * n)) & ((1 << n) - 1)).collect();
                let free = |i: usize, j: usize| rows[i] & (1 << j) != 0;
                let brute = perms.iter().any(|p| {
                    perms
                        .iter()
                        .any(|q| (0..n).all(|a| (a..n).all(|b| free(p[a], q[b]))))
                });
                let got = find_triangle(&rows, n);
                assert_eq!(got.is_some(), brute, "n={n} rows={rows:?}");
                if let Some((p, q)) = got {
                    assert!((0..n).all(|a| (a..n).all(|b| free(p[a], q[b]))));
                    found += 1;
                }
            }
        }
        assert!(found > 500, "too few triangles: {found}");
    }

    /// Brute force: a full triangle in the orders (p, q) of `rows` x `cols`, over all orders.
    fn has_triangle_brute(free: &[(usize, usize)], rows: &[usize], cols: &[usize]) -> bool {
        let m = rows.len();
        permutations(m).iter().any(|pr| {
            permutations(m).iter().any(|pc| {
                (0..m).all(|a| (a..m).all(|b| free.contains(&(rows[pr[a]], cols[pc[b]]))))
            })
        })
    }

    /// The connected components of the pattern's bipartite graph, by repeated merging (rows r,
    /// columns n + c): each as (rows, columns).
    fn components(free: &[(usize, usize)], n: usize) -> Vec<(Vec<usize>, Vec<usize>)> {
        let mut label: Vec<usize> = (0..2 * n).collect();
        loop {
            let mut changed = false;
            for &(i, j) in free {
                let m = label[i].min(label[n + j]);
                if label[i] != m || label[n + j] != m {
                    label[i] = m;
                    label[n + j] = m;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        let mut roots: Vec<usize> = label.clone();
        roots.sort();
        roots.dedup();
        roots
            .iter()
            .map(|&l| {
                let rows = (0..n).filter(|&r| label[r] == l).collect();
                let cols = (0..n).filter(|&c| label[n + c] == l).collect();
                (rows, cols)
            })
            .collect()
    }

    #[test]
    fn two_block_patterns_agree_with_a_search_over_all_3_and_4_patterns() {
        for n in [3usize, 4] {
            let (mut found, mut two_by_two) = (0, 0);
            for bits in 0u32..1 << (n * n) {
                let e: Vec<f64> = (0..n * n).map(|k| f64::from((bits >> k) & 1)).collect();
                let Ok(info) = analyse("pattern", &e, n) else {
                    continue;
                };
                // by definition: two components, each with a triangle, more than n free entries
                // (else the matching solver owns the pattern)
                let free = &info.free;
                let comps = components(free, n);
                let expect = free.len() > n
                    && comps.len() == 2
                    && comps.iter().all(|(r, c)| has_triangle_brute(free, r, c));
                assert_eq!(info.split.is_some(), expect, "{bits:b}");
                if let Some((p, q, k)) = &info.split {
                    found += 1;
                    assert!(*k >= n - k && n - k >= 1);
                    if n - k == 2 {
                        two_by_two += 1;
                    }
                    for (lo, hi) in [(0, *k), (*k, n)] {
                        for a in lo..hi {
                            for b in a..hi {
                                assert!(info.is(p[a], q[b]), "{bits:b} {p:?} {q:?}");
                            }
                        }
                    }
                    for &(i, j) in free {
                        let (a, b) = (
                            p.iter().position(|&r| r == i).unwrap(),
                            q.iter().position(|&c| c == j).unwrap(),
                        );
                        assert_eq!(
                            a < *k,
                            b < *k,
                            "{bits:b}: entry ({i}, {j}) joins the blocks"
                        );
                    }
                    assert!(info.triangle.is_none() && info.cycle3.is_none());
                }
            }
            assert!(found > 0 && (n == 3 || two_by_two > 0));
        }
        // the benchmark's upper triangle without (0, 2) and (1, 2)
        let info = analyse("pattern", &pat(&["110", "010", "001"]), 3).unwrap();
        assert_eq!(info.split, Some((vec![0, 1, 2], vec![0, 1, 2], 2)));
    }

    #[test]
    fn three_by_three_cyclic_bands_are_recognised_in_any_order() {
        // every 3 x 3 pattern with two entries in each row and column is the complement of a
        // permutation matrix: all six are cyclic bands, and nothing else is
        for perm in permutations(3) {
            let e: Vec<f64> = (0..9)
                .map(|k| if perm[k / 3] == k % 3 { 0.0 } else { 1.0 })
                .collect();
            let info = analyse("pattern", &e, 3).unwrap();
            let (p, q) = info.cycle3.expect("a cyclic band");
            let mut band: Vec<(usize, usize)> = (0..3)
                .flat_map(|a| [(p[a], q[a]), (p[a], q[(a + 1) % 3])])
                .collect();
            band.sort();
            assert_eq!(band, info.free);
        }
        for rows in [
            ["110", "110", "101"],
            ["111", "110", "100"],
            ["111", "011", "101"],
            ["110", "011", "001"],
        ] {
            let info = analyse("pattern", &pat(&rows), 3).unwrap();
            assert!(info.cycle3.is_none(), "{rows:?}");
        }
        let band4 = pat(&["1100", "0110", "0011", "1001"]);
        assert!(analyse("pattern", &band4, 4).unwrap().cycle3.is_none());
    }

    #[test]
    fn larger_cyclic_bands_are_recognised_in_any_order_and_nothing_else_is() {
        let mut lcg = crate::test_rng::Lcg(7);
        let mut shuffled = |n: usize| {
            let mut v: Vec<usize> = (0..n).collect();
            for k in (1..n).rev() {
                v.swap(k, (lcg.next_u64() % (k as u64 + 1)) as usize);
            }
            v
        };
        for n in 4..=8 {
            for _ in 0..5 {
                // the band P[i, i], P[i, i + 1 mod n], rows and columns relabelled
                let (rows, cols) = (shuffled(n), shuffled(n));
                let mut e = vec![0.0; n * n];
                for i in 0..n {
                    e[rows[i] * n + cols[i]] = 1.0;
                    e[rows[i] * n + cols[(i + 1) % n]] = 1.0;
                }
                let info = analyse("pattern", &e, n).unwrap();
                assert!(info.cyclic_band && info.cycle3.is_none(), "n = {n}");
                assert_eq!(info.aligned.len(), 2, "one start per matching");
                // the closed forms' cycle: a_k and b_k in row k of the band, b_k beside a_{k+1}
                let band = info.band.as_ref().expect("a band's cycle");
                let at = |k: usize| info.free[k];
                for k in 0..n {
                    let (a, b, a1) = (at(band.a[k]), at(band.b[k]), at(band.a[(k + 1) % n]));
                    assert!(a.0 == b.0 && a.1 != b.1 && b.1 == a1.1, "n = {n}, k = {k}");
                }
            }
        }
        for rows in [
            // two cycles (two 2 x 2 blocks), a row with three entries, a column with three
            &["1100", "1100", "0011", "0011"][..],
            &["1110", "0110", "0011", "1001"],
            &["1100", "0110", "0110", "1001"],
            &["1000", "0100", "0010", "0001"],
        ] {
            let info = analyse("pattern", &pat(rows), 4).unwrap();
            assert!(!info.cyclic_band && info.band.is_none(), "{rows:?}");
        }
        // n = 3 is `cycle3`'s
        let info = analyse("pattern", &pat(&["110", "011", "101"]), 3).unwrap();
        assert!(info.cycle3.is_some() && !info.cyclic_band && info.band.is_some());
    }

    #[test]
    fn band_has_no_triangle_but_a_matching() {
        let info = analyse("p", &pat(&["110", "011", "101"]), 3).unwrap();
        assert!(info.triangle.is_none());
        assert_eq!(info.matching, vec![0, 1, 2]);
    }

    #[test]
    fn structurally_singular_is_an_error() {
        let e = analyse("pattern", &pat(&["110", "110", "001"]), 3);
        assert!(e.is_ok());
        let e = analyse("pattern", &pat(&["100", "100", "011"]), 3).unwrap_err();
        assert_eq!(e.kind, ErrorKind::StructurallySingular);
    }

    #[test]
    fn anti_diagonal_matching() {
        let info = analyse("p", &pat(&["001", "010", "100"]), 3).unwrap();
        assert_eq!(info.matching, vec![2, 1, 0]);
        assert!(info.is_matching_only());
    }

    #[test]
    fn non_binary_is_rejected() {
        assert!(analyse("p", &[1.0, 0.5, 0.0, 1.0], 2).is_err());
    }
}
