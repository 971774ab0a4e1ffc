"""Gear ratios from a catalog (`gearcap.catalog.catalog_design`, `[gearing] catalog`, `--catalog`).

Every best design is checked against a brute force written here: eq. (14) in numpy
(`posture_reference.log_ac_np`) over every combination of catalog ratios, signed like the continuous
optimum's entries, with itertools.product; never against gearcap's own output.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from posture_reference import log_ac_np, log_bound_np, random_mechanism

import gearcap
from gearcap.catalog import catalog_design
from gearcap.cli import main
from gearcap.config import parse_config

MM = np.array([[958.0, 29.4], [29.4, 107.0]])
JJ = np.array([[0.0, 16.38], [22.86, 6.91]]).T @ np.array([[0.0, 16.38], [22.86, 6.91]])
ROT = np.array([0.088, 0.1])
CATALOG = [10.0, 20.0, 30.0, 50.0, 80.0, 100.0, 120.0, 160.0]


def _mechanism(rng, n, K=None):
    return random_mechanism(rng, n, K)


def _score_np(Mm, J, rot, A, objective="mean_log", weights=None):
    Mm = np.asarray(Mm, float)
    lac = log_ac_np(Mm if Mm.ndim == 3 else Mm[None], J if np.ndim(J) == 3 else np.asarray(J)[None], rot, A)
    if objective == "worst":
        return lac.min()
    if objective == "worst_ratio":
        return (lac - log_bound_np(Mm if Mm.ndim == 3 else Mm[None], J, rot)).min()
    w = np.ones(lac.size) if weights is None else np.asarray(weights, float)
    return float(lac @ (w / w.sum()))


def _brute(Mm, J, rot, A, choices, objective="mean_log", weights=None):
    """The best score over every combination of ``choices`` (one list per non-zero entry of A, row-major)."""
    free = list(zip(*np.nonzero(A)))
    best = -np.inf
    for combo in itertools.product(*choices):
        B = np.array(A, float)
        for (i, j), v in zip(free, combo):
            B[i, j] = v
        s = _score_np(Mm, J, rot, B, objective, weights)
        best = max(best, s)
    return best


def _signed_full(A, cat):
    return [list(np.copysign(sorted(cat), A[i, j])) for i, j in zip(*np.nonzero(A))]


@pytest.mark.parametrize("pattern", ["diagonal", "upper", "lower", "full"])
def test_exhaustive_over_the_whole_catalog_is_the_brute_force_optimum(pattern):
    A = gearcap.optimize(MM, JJ, ROT, pattern, thorough=True).A
    res = catalog_design(MM, JJ, ROT, A, CATALOG, neighbors=None)
    want = _brute(MM, JJ, ROT, A, _signed_full(A, CATALOG))
    assert res.search == "exhaustive"
    assert res.log_score == pytest.approx(want, abs=1e-12)
    assert _score_np(MM, JJ, ROT, res.A) == pytest.approx(want, abs=1e-12)  # the reported A achieves it
    assert set(np.abs(res.A[res.A != 0]).tolist()) <= set(CATALOG)
    assert np.array_equal(res.A != 0, A != 0) and np.all(np.sign(res.A) == np.sign(A))
    # the continuous optimum is an upper limit; the reported numbers are eq. (14)
    assert res.log_score <= res.log_score_continuous + 1e-12
    assert res.log_score_continuous == pytest.approx(_score_np(MM, JJ, ROT, A), abs=1e-12)
    assert res.log_score_nearest == pytest.approx(_score_np(MM, JJ, ROT, res.A_nearest), abs=1e-12)
    assert 0 <= res.loss < 1


def test_random_mechanisms_and_the_nearest_rounding():
    """n = 3, random mechanisms and patterns: neighbors=2 equals the brute force over its candidates
    (the 2 catalog ratios below each |entry| and the 2 at or above), the whole-catalog search equals
    the brute force over the catalog, and searching beats rounding each entry in some cases."""
    rng = np.random.default_rng(7)
    cat = np.array([3.0, 5.0, 10.0, 20.0, 50.0])
    beat_rounding = 0
    for trial in range(12):
        Mm, J, rot = _mechanism(rng, 3)
        pattern = ["diagonal", "upper", "cyclic"][trial % 3]
        A = gearcap.optimize(Mm, J, rot, pattern, thorough=True).A
        near = catalog_design(Mm, J, rot, A, cat, neighbors=2)
        choices = []
        for i, j in zip(*np.nonzero(A)):
            k = np.searchsorted(cat, abs(A[i, j]))
            choices.append(list(np.copysign(cat[max(0, k - 2):k + 2], A[i, j])))
        assert near.log_score == pytest.approx(_brute(Mm, J, rot, A, choices), abs=1e-11)
        assert near.log_score >= near.log_score_nearest - 1e-15
        full = catalog_design(Mm, J, rot, A, cat, neighbors=None)
        assert full.log_score == pytest.approx(_brute(Mm, J, rot, A, _signed_full(A, cat)), abs=1e-11)
        assert full.log_score >= near.log_score - 1e-12
        beat_rounding += near.gain_over_nearest > 1e-9
    assert beat_rounding >= 1


@pytest.mark.parametrize("chunk", [1, 5, 16, 1 << 16])
def test_chunking_does_not_change_the_answer(monkeypatch, chunk):
    """Small chunks split the combinations into an inner block and outer entries: same best design,
    found first in the same order, as one chunk (and as the brute force)."""
    import gearcap.catalog as gc

    monkeypatch.setattr(gc, "_CHUNK", chunk)
    rng = np.random.default_rng(5)
    Mm, J, rot = _mechanism(rng, 3)
    A = gearcap.optimize(Mm, J, rot, "upper", thorough=True).A
    cat = [2.0, 5.0, 10.0, 20.0]
    res = catalog_design(Mm, J, rot, A, cat, neighbors=None)
    assert res.search == "exhaustive" and res.evaluated == 4 ** 6 + 2
    assert res.log_score == pytest.approx(_brute(Mm, J, rot, A, _signed_full(A, cat)), abs=1e-12)
    monkeypatch.setattr(gc, "_CHUNK", 1 << 16)
    assert np.array_equal(catalog_design(Mm, J, rot, A, cat, neighbors=None).A, res.A)


def test_local_search_is_a_local_optimum_and_never_worse_than_rounding():
    """Over one- and two-entry changes (checked by numpy over every entry, pair and catalog ratio)."""
    rng = np.random.default_rng(3)
    cat = [2.0, 4.0, 8.0, 16.0, 32.0, 64.0]
    for _ in range(4):
        Mm, J, rot = _mechanism(rng, 4)
        A = gearcap.optimize(Mm, J, rot, "upper", thorough=True).A
        res = catalog_design(Mm, J, rot, A, cat, neighbors=None, max_combinations=100)
        assert res.search == "local"
        assert res.log_score >= res.log_score_nearest - 1e-15
        assert res.log_score == pytest.approx(_score_np(Mm, J, rot, res.A), abs=1e-11)
        free = list(zip(*np.nonzero(A)))
        for (i, j), (p, q) in itertools.combinations_with_replacement(free, 2):
            for u, v in itertools.product(cat, cat):
                B = res.A.copy()
                B[i, j] = np.copysign(u, A[i, j])
                B[p, q] = np.copysign(v, A[p, q])
                assert _score_np(Mm, J, rot, B) <= res.log_score + 1e-11


def test_local_search_leaves_a_singular_rounding():
    """Every entry of A (all near 2) rounds to 1 (nearest in log scale), down to 1 and up to 5: three
    singular starts; the local search still moves to an invertible design, one no change of one or two
    entries improves (numpy), not above the brute force over the 16 combinations."""
    A = np.array([[2.0, 2.0], [2.0, 2.01]])
    cat = [1.0, 5.0]
    res = catalog_design(MM, JJ, ROT, A, cat, neighbors=None, max_combinations=1)
    assert res.search == "local" and res.log_score_nearest == -np.inf and np.isfinite(res.log_score)
    assert res.log_score == pytest.approx(_score_np(MM, JJ, ROT, res.A), abs=1e-12)
    assert res.log_score <= _brute(MM, JJ, ROT, A, _signed_full(A, cat)) + 1e-12
    for (i, j), (p, q) in itertools.combinations_with_replacement(list(zip(*np.nonzero(A))), 2):
        for u, v in itertools.product(cat, cat):
            B = res.A.copy()
            B[i, j], B[p, q] = u, v
            assert _score_np(MM, JJ, ROT, B) <= res.log_score + 1e-12


def test_local_search_against_the_exhaustive_one():
    """Never above the exhaustive optimum over the same candidates, and equal to it on most designs."""
    rng = np.random.default_rng(4)
    cat = [5, 7, 10, 15, 20, 30, 50, 70, 100, 150, 200]
    gaps = []
    for _ in range(10):
        Mm, J, rot = _mechanism(rng, 4)
        rot = rot * 1e-2  # optimal ratios mostly 5-100, inside the catalog
        for pat in ("upper", "cyclic"):
            A = gearcap.optimize(Mm, J, rot, pat, thorough=True).A
            ex = catalog_design(Mm, J, rot, A, cat)
            lo = catalog_design(Mm, J, rot, A, cat, max_combinations=1)
            assert ex.search == "exhaustive" and lo.search == "local"
            gaps.append(ex.log_score - lo.log_score)
    gaps = np.array(gaps)
    assert np.all(gaps >= -1e-12)
    assert np.mean(gaps < 1e-12) >= 0.8


@pytest.mark.parametrize("objective", ["mean_log", "worst", "worst_ratio"])
def test_several_postures_against_the_brute_force(objective):
    rng = np.random.default_rng(11)
    Mm, J, rot = _mechanism(rng, 2, K=3)
    weights = [1.0, 2.0, 0.5] if objective == "mean_log" else None
    A = gearcap.optimize_over_postures(Mm, J, rot, "upper", weights=weights, objective=objective, thorough=True).A
    cat = [1.0, 2.0, 4.0, 8.0, 16.0]
    res = catalog_design(Mm, J, rot, A, cat, objective=objective, weights=weights, neighbors=None)
    assert res.log_score == pytest.approx(_brute(Mm, J, rot, A, _signed_full(A, cat), objective, weights), abs=1e-12)
    assert res.log_ac.shape == (3,)
    # by default an exhaustive search takes at most 2e6 evaluations of eq. (14): 2e6 / 3 combinations here
    import gearcap.catalog as gc

    assert gc._EVALUATIONS == 2_000_000
    wide = np.geomspace(1.0, 16.0, 300)  # 4 candidates per entry: 64 combinations
    assert catalog_design(Mm, J, rot, A, wide, objective=objective, weights=weights).search == "exhaustive"
    big = catalog_design(Mm, J, rot, A, wide, objective=objective, weights=weights, neighbors=60)
    assert 2_000_000 // 3 < np.prod(big.candidates) <= 2_000_000 and big.search == "local"
    assert np.allclose(res.log_ac, log_ac_np(Mm, J, rot, res.A), atol=1e-12)


def test_one_catalog_per_joint_and_scale_invariance():
    A = gearcap.optimize(MM, JJ, ROT, "upper", thorough=True).A
    per_row = [[60.0, 90.0, 110.0], [5.0, 12.0, 25.0, 40.0]]
    res = catalog_design(MM, JJ, ROT, A, per_row, neighbors=None)
    for i in range(2):
        assert set(np.abs(res.A[i][res.A[i] != 0]).tolist()) <= set(per_row[i])
    choices = [per_row[i] for i, j in zip(*np.nonzero(A))]
    as_array = catalog_design(MM, JJ, ROT, A, np.array([[60.0, 90.0, 110.0], [5.0, 12.0, 25.0]]), neighbors=None)
    assert set(np.abs(as_array.A[1][as_array.A[1] != 0]).tolist()) <= {5.0, 12.0, 25.0}
    assert res.log_score == pytest.approx(_brute(MM, JJ, ROT, A, choices), abs=1e-12)
    # SI units (kg m^2 = 1e-4 kg cm^2): the same ratios are best; A.C. scales, its log shifts
    si = catalog_design(MM * 1e-4, JJ * 1e-4, ROT * 1e-4, A, per_row, neighbors=None)
    assert np.array_equal(si.A, res.A)
    assert np.isfinite(si.log_score)


@pytest.mark.parametrize("kwargs, message", [
    ({"catalog": []}, "catalog: expected a non-empty sequence"),
    ({"catalog": [10.0, -5.0]}, "catalog: expected positive finite gear ratios"),
    ({"catalog": [10.0, float("nan")]}, "entry 1 is nan"),
    ({"catalog": [[10.0], [20.0], [30.0]]}, "or 2 sequences (one per row of A), or 2 x 2 (one per entry); got 3"),
    ({"catalog": [[[10.0], [20.0]], [[30.0]]]}, "catalog[1]: expected 2 sequences (one per entry of row 1); got 1"),
    ({"catalog": {"diagonal": [10.0], "lateral": [1.0]}}, "catalog: a table of catalogs takes the keys diagonal and off_diagonal"),
    ({"catalog": {"off_diagonal": [1.0]}}, "catalog: no ratios for entry (0, 0), which is non-zero in A"),
    ({"catalog": [[10.0], []]}, "catalog[1]: expected a non-empty sequence"),
    ({"neighbors": 0}, "neighbors: expected a positive integer"),
    ({"max_combinations": 0}, "max_combinations: expected a positive integer"),
    ({"objective": "best"}, "objective: expected one of"),
    ({"objective": "worst"}, "objective: needs several postures"),
    ({"weights": [1.0]}, "weights: needs several postures"),
    ({"A": np.zeros((2, 2))}, "A: all entries are zero"),
    ({"A": np.ones((2, 2))}, "A: the continuous design has no finite A.C."),
    ({"A": np.eye(3)}, "Mm: expected shape (3, 3) or (K, 3, 3) to match A"),
    ({"A": np.eye(2)[None]}, "A: expected one (n, n) structure matrix"),
    ({"A": np.array([[2.0, 1.0], [1.0, 2.0]]), "catalog": [5.0]}, "catalog: no combination of the candidate ratios gives an invertible A"),
])
def test_bad_input_names_the_argument(kwargs, message):
    args = {"A": np.diag([100.0, 30.0]), "catalog": CATALOG, **kwargs}
    A, catalog = args.pop("A"), args.pop("catalog")
    with pytest.raises(gearcap.GearcapError) as e:
        catalog_design(MM, JJ, ROT, A, catalog, **args)
    assert message in str(e.value)


def test_bad_weights_with_several_postures():
    Mm = np.stack([MM, MM * 2])
    with pytest.raises(gearcap.GearcapError, match="weights: expected 2 finite non-negative weights"):
        catalog_design(Mm, JJ, ROT, np.diag([100.0, 30.0]), CATALOG, weights=[1.0, -1.0])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), log_scale=st.floats(-8, 6), n=st.integers(2, 4),
       pattern=st.sampled_from(["diagonal", "upper", "cyclic", "full"]))
def test_any_scale_gives_finite_catalog_designs(seed, log_scale, n, pattern):
    """SI to kg cm^2 and beyond (inertias scaled by 10^-8 .. 10^6, ratios unchanged): a finite score, entries
    from the catalog with the optimum's signs, never worse than rounding, never above the continuous optimum
    and the bound, and the same design at scale 1 (eq. 14 is homogeneous: scaling M_m and I together
    leaves the best ratios unchanged)."""
    rng = np.random.default_rng(seed)
    Mm, J, rot = _mechanism(rng, n)
    A = gearcap.optimize(Mm, J, rot, pattern, thorough=True).A
    cat = np.geomspace(0.5, 500.0, 15)
    s = 10.0 ** log_scale
    res = catalog_design(Mm * s, J * s, rot * s, A, cat)
    assert np.isfinite(res.log_score) and np.isfinite(res.log_ac)
    nz = res.A != 0
    assert np.array_equal(nz, A != 0) and np.all(np.sign(res.A[nz]) == np.sign(A[nz]))
    assert np.all(np.isclose(np.abs(res.A[nz])[:, None], cat[None, :], rtol=0, atol=0).any(axis=1))
    assert res.log_score >= res.log_score_nearest - 1e-12
    assert res.log_score <= res.log_score_continuous + 1e-9
    assert res.log_score <= float(log_bound_np((Mm * s)[None], J * s, rot * s)[0]) + 1e-9
    ref = catalog_design(Mm, J, rot, A, cat)
    assert res.log_score - ref.log_score == pytest.approx(-0.5 * n * np.log(s), abs=1e-9)  # A.C. scales as s^(-n/2)
    # the same design, unless two designs tie to rounding (then either is the best)
    assert np.array_equal(res.A, ref.A) or abs(_score_np(Mm, J, rot, res.A) - ref.log_score) < 1e-9


_leaf = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 500), st.text(max_size=3), st.none(),
                 st.booleans())


@settings(max_examples=300, deadline=None)
@given(spec=st.recursive(_leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.sampled_from(["diagonal", "off_diagonal", "x"]), inner, max_size=2)),
    max_leaves=12), n=st.integers(1, 3))
def test_any_catalog_value_is_a_grid_or_a_named_error(spec, n):
    """Whatever a user passes as a catalog: an n x n grid of sorted positive finite ratios, or a
    GearcapError that names the argument (never another exception)."""
    from gearcap.catalog import parse_catalog

    try:
        grid = parse_catalog(spec, n)
    except gearcap.GearcapError as exc:
        assert str(exc).startswith("catalog")
        return
    assert len(grid) == n and all(len(row) == n for row in grid)
    for row in grid:
        for c in row:
            assert c.ndim == 1 and np.all(np.isfinite(c)) and np.all(c > 0) and np.all(np.diff(c) > 0)


# ---- config and command line -----------------------------------------------------------------------

CONFIG = {
    "name": "arm",
    "mechanism": {"inertia": MM.tolist(), "jtwj": JJ.tolist()},
    "motors": {"rotor_inertia": ROT.tolist()},
    "gearing": {"pattern": ["diagonal", "upper"], "catalog": CATALOG},
}


def test_config_catalog_reaches_the_result_and_round_trips(tmp_path, capsys):
    src = tmp_path / "r0.json"
    src.write_text(json.dumps({"gearcap_version": gearcap.__version__, "inputs": CONFIG, "results": {}}))
    out = tmp_path / "r1.json"
    assert main(["optimize", str(src), "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    cat = doc["results"]["catalog"]
    assert cat["ratios"] == CATALOG and cat["neighbors"] == 2
    for des, cont in zip(cat["designs"], doc["results"]["designs"]):
        A = np.asarray(des["A"])
        assert set(np.abs(A[A != 0]).tolist()) <= set(CATALOG)
        assert des["score"] == pytest.approx(np.exp(_score_np(MM, JJ, ROT, A)), rel=1e-12)
        assert des["score"] <= cont["ac"] * (1 + 1e-12)
        assert des["loss"] == pytest.approx(1 - des["score"] / cont["ac"], abs=1e-12)
    assert doc["inputs"]["gearing"]["catalog"] == CATALOG
    # the result file re-runs to the same catalog designs
    assert main(["optimize", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)["results"]["catalog"]
    assert [d["A"] for d in again["designs"]] == [d["A"] for d in cat["designs"]]


def test_cli_catalog_table_and_errors(capsys):
    assert main(["optimize", "--catalog", "10, 20,30,50,80,100,120,160"]) == 0
    out = capsys.readouterr().out
    assert "designs with catalog ratios (10, 20, 30, 50, 80, 100, 120, 160" in out and "catalog, upper" in out
    for bad, message in (("10,abc", "--catalog: expected positive gear ratios separated by commas"),
                         (" , ", "--catalog: expected positive gear ratios separated by commas, e.g. 30,50,80,100; got none"),
                         ("10,-3", "--catalog: expected positive finite gear ratios")):
        assert main(["optimize", "--catalog", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("gearcap: error: ") and message in err


@pytest.mark.parametrize("gearing, message", [
    ({"catalog": "10,20"}, "gearing.catalog: expected a list of gear ratios"),
    ({"catalog": [10, "a"]}, "gearing.catalog: expected a list of gear ratios"),
    ({"catalog": [[10], [20], [30]]}, "gearing.catalog: expected one sequence of ratios for every entry, or 2 sequences"),
    ({"catalog": [10, 0]}, "gearing.catalog: expected positive finite gear ratios"),
    ({"catalog_neighbors": 2}, "gearing.catalog_neighbors: needs gearing.catalog"),
    ({"catalog": [10], "catalog_neighbors": 0}, "gearing.catalog_neighbors: expected a positive integer"),
    ({"catalog": [10], "catalog_neighbors": "some"}, "gearing.catalog_neighbors: expected a positive integer"),
])
def test_config_errors(gearing, message):
    cfg = {**CONFIG, "gearing": gearing}
    with pytest.raises(gearcap.GearcapError) as e:
        parse_config(cfg, origin="c.toml")
    assert str(e.value).startswith("c.toml: ") and message in str(e.value)


def test_config_per_joint_catalog_and_all_neighbors():
    p = parse_config({**CONFIG, "gearing": {"catalog": [[60, 90, 110], [5, 12, 25, 40]], "catalog_neighbors": "all"}})
    assert p.catalog_neighbors is None
    assert [[c.tolist() for c in row] for row in p.catalog] == [[[60, 90, 110]] * 2, [[5, 12, 25, 40]] * 2]
    assert p.inputs()["gearing"]["catalog"] == [[60.0, 90.0, 110.0], [5.0, 12.0, 25.0, 40.0]]
    assert p.inputs()["gearing"]["catalog_neighbors"] == "all"


@pytest.mark.parametrize("spec", [
    [10.0, 20.0],
    {"diagonal": [50.0, 100.0], "off_diagonal": [2.0, 5.0]},
    [[50.0, 100.0], [20.0, 30.0]],
    [[[50.0, 100.0], [2.0, 5.0]], [[], [20.0, 30.0]]],
])
def test_catalog_forms_round_trip(spec):
    """Each config form comes back from inputs() in the same form (so result files re-run)."""
    p = parse_config({**CONFIG, "gearing": {"catalog": spec}})
    assert p.inputs()["gearing"]["catalog"] == spec
    assert parse_config(p.inputs()).catalog is not None


def test_diagonal_and_coupling_catalogs():
    """Reducers on the diagonal, coupling ratios off it: the upper design takes each from its own list
    (the brute force over the product of the two)."""
    A = gearcap.optimize(MM, JJ, ROT, "upper", thorough=True).A
    spec = {"diagonal": [30.0, 50.0, 80.0, 100.0, 120.0, 160.0], "off_diagonal": [1.0, 2.0, 5.0, 10.0]}
    res = catalog_design(MM, JJ, ROT, A, spec, neighbors=None)
    assert res.A[0, 0] in spec["diagonal"] and res.A[1, 1] in spec["diagonal"] and abs(res.A[0, 1]) in spec["off_diagonal"]
    choices = [spec["diagonal"], list(np.copysign(spec["off_diagonal"], A[0, 1])), spec["diagonal"]]
    assert res.log_score == pytest.approx(_brute(MM, JJ, ROT, A, choices), abs=1e-12)
    # with one list for everything, the coupling would have to be at least 30: a far worse design
    one = catalog_design(MM, JJ, ROT, A, spec["diagonal"], neighbors=None)
    assert res.log_score > one.log_score + 0.01


def test_several_postures_from_a_config(capsys):
    """Matrices form with two postures: the catalog design maximizes the config's objective."""
    cfg = {**CONFIG, "mechanism": {"inertia": [MM.tolist(), (MM * [[1.0, 0.5], [0.5, 1.5]]).tolist()], "jtwj": JJ.tolist()},
           "postures": {"objective": "worst"}, "gearing": {"pattern": ["upper"], "catalog": CATALOG, "catalog_neighbors": "all"}}
    from gearcap.report import analyze, render
    from rich.console import Console

    p = parse_config(cfg)
    res = analyze(p)
    des = res["results"]["catalog"]["designs"][0]
    A0 = np.asarray(res["results"]["designs"][0]["A"])
    Mm = np.asarray(p.Mm)
    want = _brute(Mm, JJ, ROT, A0, _signed_full(A0, CATALOG), "worst")
    assert np.log(des["score"]) == pytest.approx(want, abs=1e-12)
    assert len(des["ac"]) == 2 and len(des["ratio"]) == 2
    render(res, Console(width=200))
    assert "designs with catalog ratios" in capsys.readouterr().out


def test_a_design_without_an_invertible_catalog_version_is_reported_on_its_row(capsys):
    """One catalog ratio: a full design with positive signs has the single candidate [[r, r], [r, r]],
    singular; the report says so on that design's row and keeps the others."""
    from gearcap.report import analyze, render
    from gearcap.report_catalog import catalog_results
    from rich.console import Console

    p = parse_config({**CONFIG, "gearing": {"pattern": ["diagonal"], "catalog": [50]}})
    res = analyze(p)
    designs = [res["results"]["designs"][0], {"label": "full", "pattern": [[1, 1], [1, 1]], "A": [[2.0, 1.0], [1.0, 2.0]]}]
    cat = catalog_results(p, designs, res["results"]["log_bound"])
    diag, full = cat["designs"]
    assert diag["A"] == [[50.0, 0.0], [0.0, 50.0]] and full["score"] is None and "invertible" in full["error"]
    assert cat["best"] == 0
    res["results"]["catalog"] = cat
    render(res, Console(width=250))
    assert "no combination of the candidate ratios" in capsys.readouterr().out


def test_enumerate_ranks_the_top_patterns_again_by_their_catalog_designs(tmp_path, capsys):
    """n = 2 upper family (diagonal and upper): each top pattern's catalog design is the numpy brute force
    over the whole catalog around its continuous optimum, and the catalog ranking sorts by it."""
    cfg = {**CONFIG, "gearing": {"catalog": [10, 20, 30, 50, 80, 100, 120, 160], "catalog_neighbors": "all"}}
    src = tmp_path / "c.json"
    src.write_text(json.dumps({"gearcap_version": gearcap.__version__, "inputs": cfg, "results": {}}))
    assert main(["enumerate", str(src), "--family", "upper", "--no-progress", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    cat = doc["catalog"]
    assert [d["pattern_id"] for d in cat["designs"]] == [r["pattern_id"] for r in doc["summary"]["top"]]
    for d in cat["designs"]:
        P = np.asarray(d["pattern"], bool)
        A = gearcap.optimize(MM, JJ, ROT, P, thorough=True).A
        want = _brute(MM, JJ, ROT, A, _signed_full(A, CATALOG))
        assert np.log(d["score"]) == pytest.approx(want, abs=1e-12)
    scores = [cat["designs"][k]["score"] for k in cat["order"]]
    assert scores == sorted(scores, reverse=True)
    assert main(["enumerate", str(src), "--family", "upper", "--no-progress", "--out", str(tmp_path / "r.csv")]) == 0
    assert "the top patterns with catalog ratios" in capsys.readouterr().out
    # the results file's meta holds the catalog ranking the command printed (the --json run's)
    assert json.loads((tmp_path / "r.csv.meta.json").read_text())["studies"] == {"catalog": cat}
