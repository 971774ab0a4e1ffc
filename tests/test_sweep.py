"""Sweeps: tables, ranking, the theory check, merging, result files and the `gearcap enumerate` CLI.

Independent computations: a brute-force triangle test over all row/column permutations, a scipy
multi-start optimizer of log A.C. written here, the capacity kernels (eq. 14, eq. 42) re-evaluated on
the returned A, and sorting/counting done in the test.
"""

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import optimize as so

import gearcap
from gearcap.enumerate import PatternFamily, enumerate_pattern_ids, enumerate_patterns, pattern_id, patterns_from_ids
from gearcap.sweep import ResultStore, contains_full_triangle, sweep


def mechanism(n, seed, postures=None):
    rng = np.random.default_rng(seed)
    shape = () if postures is None else (postures,)
    X = rng.normal(size=shape + (n, n))
    Mm = X @ np.swapaxes(X, -1, -2) + n * np.eye(n)
    Mm = Mm * np.logspace(0, -1, n)[:, None] * np.logspace(0, -1, n)[None, :]  # a base-to-wrist spread
    J = rng.normal(size=shape + (n, n))
    return Mm, np.swapaxes(J, -1, -2) @ J, rng.uniform(0.5, 2.0, n) * 1e-3


def concat(tables):
    return {k: np.concatenate([t[k] for t in tables]) for k in tables[0].columns}


# ---- the triangle check --------------------------------------------------------------------------


def brute_triangle(p):
    n = len(p)
    L = np.tril(np.ones((n, n), bool))
    for r in itertools.permutations(range(n)):
        rows = p[list(r)]
        for q in itertools.permutations(range(n)):
            if rows[:, list(q)][L].all():
                return True
    return False


def test_triangle_check_matches_brute_force():
    for n in (1, 2, 3):
        P = patterns_from_ids(np.arange(1 << (n * n)), n)
        assert np.array_equal(contains_full_triangle(P), [brute_triangle(p) for p in P])
    rng = np.random.default_rng(0)
    P = rng.random((300, 4, 4)) < 0.7
    assert np.array_equal(contains_full_triangle(P), [brute_triangle(p) for p in P])
    assert contains_full_triangle(np.triu(np.ones((5, 5), bool))) is True
    assert contains_full_triangle(np.eye(3, dtype=bool)) is False


# ---- an independent optimizer --------------------------------------------------------------------


def reference_ratio(Mm, I, pattern, starts=6, seed=0):
    """max over A with the pattern of A.C./bound = 2^n sqrt(det Mm det Mr) / det(Mm + Mr), by BFGS
    from random starts in the scaled variables Y = S^-1 A D^1/2 (S = sqrt(diag Mm))."""
    n = len(Mm)
    s = np.sqrt(np.diag(Mm))
    C = Mm / np.outer(s, s)
    idx = np.flatnonzero(pattern.reshape(-1))
    rng = np.random.default_rng(seed)

    def f(x):
        Y = np.zeros(n * n)
        Y[idx] = x
        Y = Y.reshape(n, n)
        sign, ld = np.linalg.slogdet(Y)
        if sign == 0:
            return 1e6, np.zeros_like(x)
        M = C + Y @ Y.T
        _, lm = np.linalg.slogdet(M)
        g = np.linalg.inv(Y).T - 2 * np.linalg.solve(M, Y)
        return -(ld - lm), -g.reshape(-1)[idx]

    best = -np.inf
    for _ in range(starts):
        x0 = rng.normal(size=len(idx))
        r = so.minimize(f, x0, jac=True, method="BFGS", options={"gtol": 1e-11, "maxiter": 2000})
        best = max(best, -r.fun)
    # ratio = 2^n exp(f) sqrt(det C) in these variables
    return 2.0 ** n * np.exp(best) * np.sqrt(np.linalg.det(C))


# ---- one posture --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def n3_general():
    Mm, JtJ, I = mechanism(3, 1)
    run = sweep(Mm, JtJ, I, "general", chunk=50, top=20)
    tables = list(run)
    return Mm, JtJ, I, tables, run.summary()


def test_sweep_tables_are_consistent(n3_general):
    Mm, JtJ, I, tables, summary = n3_general
    assert [t.chunk for t in tables] == list(range(5))
    assert [t.patterns for t in tables] == [50, 50, 50, 50, 47]
    c = concat(tables)
    ids = enumerate_pattern_ids(3, "general")
    assert np.array_equal(c["pattern_id"], ids)
    P = patterns_from_ids(ids, 3)
    assert np.array_equal(c["nonzeros"], P.reshape(-1, 9).sum(axis=1))
    assert list(c["bits"][:2]) == ["".join(map(str, p.astype(int).reshape(-1))) for p in P[:2]]
    A = np.concatenate([t.A for t in tables])
    assert np.all(A[~P] == 0)  # the optimal A has the pattern
    ok = c["status"] == 0
    assert ok.all()
    # re-evaluate eq. (14) and eq. (42) on the returned A
    ac = gearcap.acceleration_capacity(Mm, JtJ, I, A)
    assert np.allclose(c["ac"], ac, rtol=1e-12, atol=0)
    assert np.allclose(c["bound"], gearcap.capacity_bound(Mm, JtJ, I), rtol=1e-13)
    assert np.allclose(c["ratio"], ac / c["bound"], rtol=1e-12)
    assert np.array_equal(c["attains_bound"], c["ratio"] >= 1 - 1e-9)
    assert np.all(c["ratio"] <= 1 + 1e-12)


def test_theory_and_summary(n3_general):
    Mm, JtJ, I, tables, s = n3_general
    c = concat(tables)
    P = patterns_from_ids(c["pattern_id"], 3)
    tri = np.array([brute_triangle(p) for p in P])
    assert np.array_equal(c["triangle"], tri)
    assert c["attains_bound"][tri].all()  # the theory
    assert s.theory_ok is True and s.theory_violation_count == 0
    assert s.patterns == 247 and s.weighted_patterns == 247
    assert s.triangle == tri.sum() == 82
    assert s.attaining == c["attains_bound"].sum()
    assert s.attaining_without_triangle == (c["attains_bound"] & ~tri).sum()
    assert s.attaining_ids == [int(x) for x in c["pattern_id"][c["attains_bound"]]]
    # the ranking: by A.C. (ties to 1e-9 relative broken by fewer non-zeros, then id)
    key = np.round(np.log(c["ac"]) * 1e9)
    order = sorted(range(len(key)), key=lambda k: (-key[k], c["nonzeros"][k], c["pattern_id"][k]))
    assert [r["pattern_id"] for r in s.top] == [int(c["pattern_id"][k]) for k in order[:20]]
    assert [r["rank"] for r in s.top] == list(range(1, 21))
    att = np.flatnonzero(c["attains_bound"])
    fewest = att[np.lexsort((c["pattern_id"][att], c["nonzeros"][att]))[0]]
    assert s.fewest_nonzeros_attaining["pattern_id"] == int(c["pattern_id"][fewest])
    for k, row in s.best_by_nonzeros.items():
        sel = c["nonzeros"] == k
        assert row["score"] == pytest.approx(c["ac"][sel].max(), rel=1e-9)
    assert "holds" in s.format()
    json.dumps(s.to_dict())


def test_against_independent_optimizer(n3_general):
    Mm, JtJ, I, tables, _ = n3_general
    c = concat(tables)
    rng = np.random.default_rng(5)
    sample = rng.choice(len(c["pattern_id"]), 10, replace=False)
    for k in sample:
        p = patterns_from_ids(c["pattern_id"][k], 3)
        want = reference_ratio(Mm, I, p)
        assert c["ratio"][k] >= want - 1e-8, (c["bits"][k], c["ratio"][k], want)
        assert c["ratio"][k] == pytest.approx(want, rel=1e-7)


def test_upper_family_n4():
    Mm, JtJ, I = mechanism(4, 2)
    run = sweep(Mm, JtJ, I, "upper")
    c = concat(list(run))
    assert len(c["pattern_id"]) == 64
    s = run.summary()
    full_upper = pattern_id(np.triu(np.ones((4, 4), bool)))
    # only the full triangle has n(n+1)/2 free entries: it alone contains a triangle, and attains
    assert s.triangle == 1 and s.theory_ok
    assert bool(c["attains_bound"][c["pattern_id"] == full_upper][0])
    assert s.top[0]["pattern_id"] == full_upper


def test_explicit_patterns_and_ids():
    Mm, JtJ, I = mechanism(3, 3)
    P = np.stack([np.eye(3, dtype=bool), np.triu(np.ones((3, 3), bool)), np.ones((3, 3), bool), np.eye(3, dtype=bool)])
    a = concat(list(sweep(Mm, JtJ, I, P, chunk=3)))
    b = concat(list(sweep(Mm, JtJ, I, pattern_id(P))))
    for k in a:
        assert np.array_equal(a[k][:], b[k]) or k == "chunk"
    res = gearcap.optimize(Mm, JtJ, I, P)
    assert np.array_equal(a["ac"], res.ac)


def test_structurally_singular_pattern_gets_a_status():
    Mm, JtJ, I = mechanism(2, 4)
    P = np.array([[[1, 1], [0, 0]], [[1, 0], [0, 1]]], dtype=bool)
    c = concat(list(sweep(Mm, JtJ, I, P)))
    assert c["status"][0] != 0 and np.isnan(c["ac"][0])
    assert c["status"][1] == 0
    s = sweep(Mm, JtJ, I, P).summary()
    assert s.failed == 1 and s.top[0]["pattern_id"] == pattern_id(P[1])


# ---- merging ------------------------------------------------------------------------------------


def test_merging_never_changes_an_answer():
    Mm, JtJ, I = mechanism(3, 6)
    I = np.array([1e-3, 1e-3, 2e-3])  # columns 0 and 1 interchangeable
    full = concat(list(sweep(Mm, JtJ, I, "general")))
    run = sweep(Mm, JtJ, I, "general", merge_symmetric=True)
    merged = concat(list(run))
    assert run.source["family"]["interchangeable"] == [[0, 1]]
    assert merged["multiplicity"].sum() == 247
    ac = dict(zip(full["pattern_id"].tolist(), full["ac"].tolist()))
    for pid, val in zip(merged["pattern_id"].tolist(), merged["ac"].tolist()):
        p = patterns_from_ids(pid, 3)
        swapped = pattern_id(p[:, [1, 0, 2]])
        assert ac[swapped] == pytest.approx(val, rel=1e-9)  # the merged twin has the same optimum
    s = run.summary()
    assert s.weighted_patterns == 247 and s.patterns == len(merged["pattern_id"]) < 247


def test_merging_columns_with_different_inertias_is_refused():
    Mm, JtJ, I = mechanism(3, 7)
    with pytest.raises(gearcap.GearcapError, match="interchangeable"):
        sweep(Mm, JtJ, I, PatternFamily(3, "general", interchangeable=[(0, 1)]))


# ---- several postures ---------------------------------------------------------------------------


def test_every_posture():
    Mm, JtJ, I = mechanism(3, 8, postures=3)
    P = enumerate_patterns(3, "upper")
    run = sweep(Mm, JtJ, I, "upper", chunk=3)
    tables = list(run)
    c = concat(tables)
    assert len(c["ac"]) == 8 * 3
    assert np.array_equal(c["posture"], np.tile([0, 1, 2], 8))
    for k in range(3):
        res = gearcap.optimize(Mm[k], JtJ[k], I, P)
        assert np.array_equal(c["ac"][c["posture"] == k], res.ac)
    s = run.summary()
    gm = np.exp(np.log(c["ac"].reshape(8, 3)).mean(axis=1))
    assert s.top[0]["score"] == pytest.approx(gm.max(), rel=1e-12)
    assert s.theory_ok is True


def test_one_design_over_postures():
    Mm, JtJ, I = mechanism(3, 9, postures=4)
    w = np.array([1.0, 2.0, 1.0, 0.5])
    run = sweep(Mm, JtJ, I, "upper", postures_objective="mean_log", weights=w)
    tables = list(run)
    c = concat(tables)
    A = np.concatenate([t.A for t in tables]).reshape(8, 4, 3, 3)
    assert np.all(A == A[:, :1])  # one design per pattern
    ac = gearcap.acceleration_capacity(Mm[None], JtJ[None], I, A)
    assert np.allclose(c["ac"].reshape(8, 4), ac, rtol=1e-10)
    s = run.summary()
    assert s.theory_ok is None  # not applicable
    score = np.exp(np.log(ac) @ (w / w.sum()))
    assert s.top[0]["score"] == pytest.approx(score.max(), rel=1e-9)
    # one design for all postures is never better than the best per posture
    per = concat(list(sweep(Mm, JtJ, I, "upper")))
    assert np.all(c["ac"] <= per["ac"] * (1 + 1e-9))
    # "worst": the design maximizes the smallest A.C., so its worst posture beats the mean_log design's
    run_w = sweep(Mm, JtJ, I, "upper", postures_objective="worst")
    tw = list(run_w)
    cw = concat(tw)
    Aw = np.concatenate([t.A for t in tw]).reshape(8, 4, 3, 3)
    assert np.all(Aw == Aw[:, :1])
    acw = gearcap.acceleration_capacity(Mm[None], JtJ[None], I, Aw)
    assert np.allclose(cw["ac"].reshape(8, 4), acw, rtol=1e-10)
    assert np.all(acw.min(axis=1) >= ac.min(axis=1) * (1 - 1e-9))
    sw = run_w.summary()
    assert sw.top[0]["score"] == pytest.approx(acw.min(axis=1).max(), rel=1e-12)
    assert sw.theory_ok is None
    # "worst_ratio": ranked by the smallest A.C./bound (eq. 42 from numpy's slogdet), never below "worst"'s
    run_r = sweep(Mm, JtJ, I, "upper", postures_objective="worst_ratio")
    cr = concat(list(run_r))
    _, ldj = np.linalg.slogdet(JtJ)
    _, ldm = np.linalg.slogdet(Mm)
    bound = np.exp(-3 * np.log(2) + 0.5 * (ldj - np.sum(np.log(I)) - ldm))
    ratio = cr["ac"].reshape(8, 4) / bound
    np.testing.assert_allclose(cr["ratio"].reshape(8, 4), ratio, rtol=1e-9)
    assert np.all(ratio.min(axis=1) >= (acw / bound).min(axis=1) * (1 - 1e-9))
    sr = run_r.summary()
    assert sr.top[0]["score"] == pytest.approx(ratio.min(axis=1).max(), rel=1e-12)
    with pytest.raises(gearcap.GearcapError, match="weights: only used by postures_objective='mean_log'"):
        sweep(Mm, JtJ, I, "upper", postures_objective="worst_ratio", weights=w)


@pytest.mark.parametrize("objective", ["mean_log", "worst", "worst_ratio"])
def test_over_postures_sweep_passes_tol_and_max_iter(objective):
    # a sweep's tol and max_iter reach optimize_over_postures: a cap of 2 iterations leaves designs
    # unconverged, as the same call made directly does, and a loose tol stops them earlier
    Mm, JtJ, I = mechanism(3, 9, postures=4)
    pats = enumerate_patterns(3, "upper")
    for kw in ({"max_iter": 2}, {"tol": 1e-3}):
        c = concat(list(sweep(Mm, JtJ, I, "upper", postures_objective=objective, **kw)))
        direct = gearcap.optimize_over_postures(Mm, JtJ, I, pats, objective=objective, errors="nan", **kw)
        assert np.array_equal(c["converged"].reshape(8, 4)[:, 0], direct.converged)
        assert np.array_equal(c["ac"].reshape(8, 4), np.asarray(direct.ac), equal_nan=True)
    capped = concat(list(sweep(Mm, JtJ, I, "upper", postures_objective=objective, max_iter=2)))
    assert not capped["converged"].all()
    full = concat(list(sweep(Mm, JtJ, I, "upper", postures_objective=objective)))
    assert full["converged"].all()


@pytest.mark.parametrize("kw, match", [
    (dict(top=-1), r"^top: expected a non-negative integer"),
    (dict(top=2.5), r"^top: expected a non-negative integer"),
    (dict(top=True), r"^top: expected a non-negative integer"),
    (dict(skip=[-1]), r"^skip: expected an iterable of chunk indices"),
    (dict(skip="a"), r"^skip: expected an iterable of chunk indices"),
    (dict(skip=3), r"^skip: expected an iterable of chunk indices"),
    (dict(skip=[1.0]), r"^skip: expected an iterable of chunk indices"),
])
def test_bad_sweep_options_name_the_argument(kw, match):
    Mm, JtJ, I = mechanism(3, 11)
    with pytest.raises(gearcap.GearcapError, match=match):
        sweep(Mm, JtJ, I, "upper", **kw)


def test_skip_accepts_any_iterable_of_indices():
    Mm, JtJ, I = mechanism(3, 11)
    done = [t.chunk for t in sweep(Mm, JtJ, I, "upper", chunk=3, skip=np.array([0, 2]))]
    assert done == [1]


# ---- result files -------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", ["parquet", "csv"])
def test_result_store_round_trip_and_resume(tmp_path, ext):
    Mm, JtJ, I = mechanism(3, 10)
    run = sweep(Mm, JtJ, I, "general", chunk=40)
    out = tmp_path / f"r.{ext}"
    store = ResultStore(out, run.manifest())
    tables = []
    for t in run:
        tables.append(t)
        if t.chunk < 3:
            store.write(t)
    # a second store with the same manifest sees the written chunks; another manifest is refused
    again = ResultStore(out, sweep(Mm, JtJ, I, "general", chunk=40).manifest())
    assert again.done() == {0, 1, 2}
    with pytest.raises(gearcap.GearcapError, match="different sweep"):
        ResultStore(out, sweep(Mm, JtJ, I, "general", chunk=41).manifest())
    for t in tables[3:]:
        again.write(t)
    summary = again.finalize(len(tables), top=5)
    assert out.exists() and not (tmp_path / f"r.{ext}.parts").exists()
    back = list(ResultStore(out, run.manifest()).tables())
    assert len(back) == len(tables)
    assert all(a.equals(b) for a, b in zip(tables, back))
    assert summary.to_dict() == run.summary().__class__.to_dict(summary)
    assert [r["pattern_id"] for r in summary.top] == [r["pattern_id"] for r in sweep(Mm, JtJ, I, "general", top=5).summary().top]


# ---- the CLI ------------------------------------------------------------------------------------


def write_config(path, n=3, seed=11):
    Mm, JtJ, I = mechanism(n, seed)
    fmt = lambda M: "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in row) + "]" for row in M) + "]"  # noqa: E731
    path.write_text(f'name = "test arm"\n[mechanism]\ninertia = {fmt(Mm)}\njtwj = {fmt(JtJ)}\n'
                    f"[motors]\nrotor_inertia = [{', '.join(repr(float(x)) for x in I)}]\n")
    return Mm, JtJ, I


def cli(*args, env=None, **kw):
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "gearcap", *args], capture_output=True, text=True, env=e, **kw)


@pytest.mark.parametrize("ext", ["parquet", "csv"])
def test_cli_killed_run_resumes_without_loss_or_duplication(tmp_path, ext):
    cfg = tmp_path / "arm.toml"
    write_config(cfg)
    clean = tmp_path / f"clean.{ext}"
    r = cli("enumerate", str(cfg), "--family", "general", "--chunk", "25", "--out", str(clean), "--json")
    assert r.returncode == 0, r.stderr
    out = tmp_path / f"killed.{ext}"
    parts = tmp_path / f"killed.{ext}.parts"
    args = [sys.executable, "-m", "gearcap", "enumerate", str(cfg), "--family", "general", "--chunk", "25",
            "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(args, env={**os.environ, "GEARCAP_ENUMERATE_CHUNK_DELAY": "0.25"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 30
    while time.time() < deadline and len(list(parts.glob(f"chunk-*.{ext}"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    written = sorted(parts.glob(f"chunk-*.{ext}"))
    assert 3 <= len(written) < 10, "the run should have been killed mid-way"
    assert not out.exists()
    r = cli("enumerate", str(cfg), "--family", "general", "--chunk", "25", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    assert not parts.exists()
    a = list(ResultStore(clean, _manifest(clean)).tables())
    b = list(ResultStore(out, _manifest(out)).tables())
    assert [t.chunk for t in b] == list(range(10))
    ids = np.concatenate([t["pattern_id"] for t in b])
    assert len(ids) == len(set(ids.tolist())) == 247  # nothing lost, nothing duplicated
    assert all(x.equals(y) for x, y in zip(a, b))
    assert json.loads(r.stdout)["summary"] == json.loads((tmp_path / f"clean.{ext}.meta.json").read_text())["summary"]
    # re-running a finished sweep computes nothing and reports the same summary
    r2 = cli("enumerate", str(cfg), "--family", "general", "--chunk", "25", "--out", str(out), "--json")
    assert r2.returncode == 0 and json.loads(r2.stdout)["summary"] == json.loads(r.stdout)["summary"]
    # other inputs with the same --out are refused (exit 2, one line)
    r3 = cli("enumerate", str(cfg), "--family", "general", "--chunk", "26", "--out", str(out))
    assert r3.returncode == 2 and "overwrite" in r3.stderr and len(r3.stderr.strip().splitlines()) == 1


def _manifest(path):
    return json.loads(Path(str(path) + ".meta.json").read_text())["manifest"]


def test_cli_table_and_plot(tmp_path):
    cfg = tmp_path / "arm.toml"
    Mm, JtJ, I = write_config(cfg, n=3, seed=12)
    r = cli("enumerate", str(cfg), "--family", "upper", "--top", "5", "--plot", str(tmp_path / "plots"))
    assert r.returncode == 0, r.stderr
    assert "theory" in r.stdout and "holds" in r.stdout
    assert (tmp_path / "plots" / "enumerate_ranking.png").stat().st_size > 0
    # the chart's bars are the ranked ratios to the bound
    from gearcap.commands.enumerate import plot_ranking

    s = sweep(Mm, JtJ, I, "upper", top=5).summary()
    _, fig = plot_ranking(s, tmp_path / "p2")
    bars = fig.axes[0].patches
    assert [b.get_width() for b in bars] == pytest.approx([row["ratio"] for row in s.top], rel=1e-12)
    labels = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert labels == [f"#{r['rank']} {r['bits']} (id {r['pattern_id']})" for r in s.top]
    bad = cli("enumerate", str(tmp_path / "missing.toml"))
    assert bad.returncode == 2


def test_cli_thorough_flag(tmp_path):
    cfg = tmp_path / "arm.toml"
    Mm, JtJ, I = write_config(cfg, n=3, seed=12)
    docs = []
    for flag in ([], ["--thorough"]):
        r = cli("enumerate", str(cfg), "--family", "general", "--top", "5", "--json", "--no-progress", *flag)
        assert r.returncode == 0, r.stderr
        docs.append(json.loads(r.stdout))
    # the top patterns attain the bound (closed form): the same ranking either way
    assert [row["pattern_id"] for row in docs[0]["summary"]["top"]] == [row["pattern_id"] for row in docs[1]["summary"]["top"]]
    s = sweep(Mm, JtJ, I, "general", top=5, thorough=True).summary()
    assert [row["ratio"] for row in docs[1]["summary"]["top"]] == pytest.approx([row["ratio"] for row in s.top], rel=1e-12)


def test_sweep_keeps_no_tables():
    """Memory is flat in the number of patterns: a table is dropped once the consumer drops it."""
    import gc
    import weakref

    Mm, JtJ, I = mechanism(5, 13)
    run = sweep(Mm, JtJ, I, "upper", chunk=64)
    refs = []
    for t in run:
        refs.append(weakref.ref(t))
        del t
        gc.collect()
        assert all(r() is None for r in refs[:-1])  # at most the chunk in hand is alive
    assert len(refs) == 16 and run.summary().patterns == 1024


@pytest.mark.parametrize("flag, value, what", [("--top", "-1", "a non-negative integer"), ("--chunk", "0", "a positive integer"),
                                               ("--chunk", "x", "a positive integer"), ("--workers", "0", "a positive integer")])
def test_cli_bad_integer_flags_say_what_is_expected(tmp_path, flag, value, what):
    cfg = tmp_path / "arm.toml"
    write_config(cfg)
    r = cli("enumerate", str(cfg), flag, value)
    assert r.returncode == 2
    assert f"argument {flag}: expected {what}; got '{value}'" in r.stderr
