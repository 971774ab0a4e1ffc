"""Pattern families, ids and merging, checked against brute-force enumerations written here."""

import itertools

import numpy as np
import pytest

import gearcap
from gearcap.enumerate import (
    PatternFamily,
    count_patterns,
    enumerate_pattern_ids,
    enumerate_patterns,
    interchangeable_columns,
    iter_pattern_chunks,
    pattern_bits,
    pattern_from_id,
    pattern_id,
    patterns_from_ids,
    structurally_nonsingular,
)


def all_patterns(n):
    """Every n x n 0/1 matrix, in ascending id order (row-major bits, entry (0, 0) most significant)."""
    ids = np.arange(1 << (n * n), dtype=np.int64)
    bits = (ids[:, None] >> (n * n - 1 - np.arange(n * n))) & 1
    return ids, bits.reshape(-1, n, n).astype(bool)


def brute_nonsingular(P):
    """Positive permanent: some permutation with all its entries non-zero."""
    n = P.shape[-1]
    out = np.zeros(P.shape[0], dtype=bool)
    for perm in itertools.permutations(range(n)):
        out |= P[:, np.arange(n), perm].all(axis=1)
    return out


def brute_upper(P):
    n = P.shape[-1]
    diag = P[:, np.arange(n), np.arange(n)].all(axis=1)
    below = P[:, np.tril(np.ones((n, n), bool), -1)].any(axis=1)
    return diag & ~below


def test_ids_and_bits():
    A = np.array([[1, 1], [0, 1]])
    assert pattern_id(A) == 0b1101 == 13
    assert pattern_bits(A) == "1101"
    assert pattern_bits(13, 2) == "1101"
    assert np.array_equal(pattern_from_id(13, 2), A.astype(bool))
    rng = np.random.default_rng(1)
    for n in range(1, 9):
        P = rng.random((50, n, n)) < 0.5
        ids = pattern_id(P)
        assert ids.dtype == np.uint64
        assert np.array_equal(patterns_from_ids(ids, n), P)
        bits = pattern_bits(P)
        want = ["".join("1" if b else "0" for b in p.reshape(-1)) for p in P]
        assert list(bits) == want
        assert [int(b, 2) for b in want] == [int(i) for i in ids]
    with pytest.raises(gearcap.GearcapError, match=r"16 is not the id of a 2 x 2 pattern \(ids are < 2\^4\)"):
        pattern_from_id(16, 2)
    # beyond uint64: the message still gives the range
    with pytest.raises(gearcap.GearcapError, match=r"^id: expected non-negative integers below 2\^9; got 1180591620717411303424$"):
        pattern_from_id(2**70, 3)
    with pytest.raises(gearcap.GearcapError):
        pattern_id(np.zeros((9, 9)))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
def test_upper_family(n):
    ids = enumerate_pattern_ids(n, "upper")
    assert len(ids) == 2 ** (n * (n - 1) // 2) == count_patterns(n, "upper")
    assert np.all(np.diff(ids.astype(np.float64)) > 0)  # ascending
    P = enumerate_patterns(n)
    assert P.dtype == bool and P.shape == (len(ids), n, n)
    assert brute_upper(P).all()
    if n <= 4:
        all_ids, allP = all_patterns(n)
        assert np.array_equal(ids, all_ids[brute_upper(allP)].astype(np.uint64))


@pytest.mark.parametrize("n", [2, 3, 4])
def test_general_family_against_brute_force(n):
    all_ids, allP = all_patterns(n)
    mask = brute_nonsingular(allP)
    ids = enumerate_pattern_ids(n, "general")
    assert np.array_equal(ids, all_ids[mask].astype(np.uint64))
    assert count_patterns(n, "general") == int(mask.sum())
    assert np.array_equal(structurally_nonsingular(allP), mask)


def test_general_counts():
    assert [count_patterns(n, "general") for n in (1, 2, 3, 4)] == [1, 7, 247, 37823]
    # counted without listing: the n = 5 and 6 families are OEIS A088672's (0/1 matrices with a
    # positive permanent); at n = 6 listing them would take most of a day
    assert count_patterns(5, "general") == 23191071
    assert count_patterns(6, "general") == 54812742655


def test_nonzero_limits():
    all_ids, allP = all_patterns(3)
    nz = allP.reshape(-1, 9).sum(axis=1)
    for fam, mask in (("upper", brute_upper(allP)), ("general", brute_nonsingular(allP))):
        for lo, hi in ((None, None), (4, None), (None, 5), (5, 7), (9, 9)):
            want = mask & (nz >= (lo or 0)) & (nz <= (9 if hi is None else hi))
            got = enumerate_pattern_ids(3, fam, min_nonzeros=lo, max_nonzeros=hi)
            assert np.array_equal(got, all_ids[want].astype(np.uint64)), (fam, lo, hi)


def test_chunks_stream_and_resume():
    want = enumerate_pattern_ids(4, "general")
    got, starts = [], []
    for ch in iter_pattern_chunks(4, "general", chunk=1000):
        assert len(ch) <= 1000
        assert np.all(ch.multiplicity == 1)
        got.append(ch.ids)
        starts.append((ch.index, ch.next_start))
    assert np.array_equal(np.concatenate(got), want)
    assert [i for i, _ in starts] == list(range(len(starts)))
    assert starts[-1][1] is None
    # resuming from any chunk's next_start gives exactly the rest
    k, nxt = starts[10]
    rest = np.concatenate([c.ids for c in iter_pattern_chunks(4, "general", chunk=777, start=nxt)])
    assert np.array_equal(rest, want[want >= nxt])
    assert np.array_equal(np.concatenate(got[: k + 1] + [rest]), want)


def test_n5_general_is_streamed():
    fam = PatternFamily(5, "general")
    assert fam.count() == 23_191_071
    with pytest.raises(gearcap.GearcapError, match="stream"):
        enumerate_patterns(5, "general")
    # two chunks from the middle of the id space against the brute-force definition
    start = 0b01101_10010_00111_10000_00001
    it = fam.chunks(10_000, start=start)
    first = [next(it) for _ in range(2)]
    assert first[1].start == first[0].next_start
    ids = np.concatenate([c.ids for c in first])
    cand = np.arange(start, int(ids[-1]) + 1, dtype=np.int64)
    bits = ((cand[:, None] >> (24 - np.arange(25))) & 1).reshape(-1, 5, 5).astype(bool)
    assert np.array_equal(ids, cand[brute_nonsingular(bits)].astype(np.uint64))


def _orbit_minima(n, ids, groups):
    """Brute force: keep a pattern iff no permutation of columns within the groups gives a smaller id;
    also the orbit sizes."""
    P = patterns_from_ids(ids, n)
    perms = [list(range(n))]
    for g in groups:
        new = []
        for base in perms:
            for p in itertools.permutations(g):
                q = list(base)
                for src, dst in zip(g, p):
                    q[dst] = base[src]
                new.append(q)
        perms = new
    orbit_ids = np.stack([pattern_id(P[:, :, q]) for q in perms], axis=1)  # (K, |G|)
    keep = orbit_ids.min(axis=1) == ids
    sizes = np.array([len(set(row)) for row in orbit_ids.tolist()])
    return keep, sizes


@pytest.mark.parametrize("groups", [[(0, 1)], [(1, 3)], [(0, 2, 3)], [(0, 1), (2, 3)], [(0, 1, 2, 3)]])
def test_merging_keeps_one_per_orbit(groups):
    n = 4
    full = enumerate_pattern_ids(n, "general")
    keep, sizes = _orbit_minima(n, full, groups)
    fam = PatternFamily(n, "general", interchangeable=groups)
    chunks = list(fam.chunks(4096))
    ids = np.concatenate([c.ids for c in chunks])
    mult = np.concatenate([c.multiplicity for c in chunks])
    assert np.array_equal(ids, full[keep])
    assert np.array_equal(mult, sizes[keep])
    assert int(mult.sum()) == len(full)
    assert fam.count() == len(ids)  # Burnside's count against the listing
    # resuming anywhere (a prefix the cursor prunes, or not) gives the members from there on
    for start in (0, 1, 777, int(full[len(full) // 3]), int(full[-1]) + 1):
        tail = np.concatenate([c.ids for c in fam.chunks(1000, start=start)] or [np.zeros(0, np.uint64)])
        assert np.array_equal(tail, ids[ids >= start])


def test_upper_family_is_never_merged():
    a = enumerate_pattern_ids(4, "upper")
    b = enumerate_pattern_ids(4, "upper", interchangeable=[(0, 1, 2, 3)])
    assert np.array_equal(a, b)


def test_interchangeable_columns():
    assert interchangeable_columns([1.0, 2.0, 1.0, 2.0, 3.0]) == ((0, 2), (1, 3))
    assert interchangeable_columns([1.0, 1.0, 1.0], w_phi=[1.0, 2.0, 1.0]) == ((0, 2),)
    assert interchangeable_columns([1.0, 1.0 + 1e-15]) == ()


def test_bad_arguments():
    with pytest.raises(gearcap.GearcapError):
        enumerate_patterns(3, "lower")
    with pytest.raises(gearcap.GearcapError):
        enumerate_patterns(0)
    with pytest.raises(gearcap.GearcapError):
        enumerate_patterns(7, "general")
    with pytest.raises(gearcap.GearcapError):
        PatternFamily(3, "general", interchangeable=[(0, 1), (1, 2)])
    with pytest.raises(gearcap.GearcapError):
        PatternFamily(3, "general", interchangeable=[(0, 3)])
    with pytest.raises(gearcap.GearcapError):
        list(iter_pattern_chunks(3, chunk=0))


def test_progress_lines_of_a_long_sweep(capsys, monkeypatch):
    # without a terminal: a line every ~10 %, and at least every LOG_EVERY seconds with the time left
    from gearcap.commands import enumerate as cmd

    monkeypatch.setattr(cmd._Progress, "LOG_EVERY", 0.0)
    p = cmd._Progress(54812742655, enabled=True)
    p.advance(1000)
    p.advance(1000)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and err[1].startswith("  2000/54812742655 patterns (") and err[1].endswith(" left)")
    monkeypatch.setattr(cmd._Progress, "LOG_EVERY", 3600.0)
    q = cmd._Progress(100, enabled=True)
    for _ in range(10):
        q.advance(5)
    assert len(capsys.readouterr().err.splitlines()) == 5  # 10 %, 20 %, ..., 50 %
    assert cmd._duration(30 * 86400) == "30 days" and cmd._duration(90) == "90 s" and cmd._duration(float("nan")) == "?"
