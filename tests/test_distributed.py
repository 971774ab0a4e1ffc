"""Sweeps on a dask.distributed LocalCluster with two worker processes give the local results exactly."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("distributed")

from gearcap.distributed import connect  # noqa: E402
from gearcap.enumerate import PatternFamily  # noqa: E402
from gearcap.sweep import ResultStore, sweep  # noqa: E402


def mechanism(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, n))
    J = rng.normal(size=(n, n))
    return X @ X.T + n * np.eye(n), J.T @ J, rng.uniform(0.5, 2.0, n)


@pytest.fixture(scope="module")
def cluster():
    with connect("local", n_workers=2) as ex:
        assert len(ex.client.nthreads()) == 2
        yield ex


def test_dask_sweep_is_identical_to_local(cluster):
    Mm, JtJ, I = mechanism(4, 0)
    I[1] = I[0]
    fam = PatternFamily(4, "general", interchangeable=[(0, 1)])
    local = sweep(Mm, JtJ, I, fam, chunk=1500)
    remote = sweep(Mm, JtJ, I, fam, chunk=1500, executor=cluster)
    a, b = list(local), list(remote)
    assert len(a) == len(b) > 4
    assert [t.chunk for t in b] == list(range(len(b)))
    assert all(x.equals(y) for x, y in zip(a, b))
    assert local.summary().to_dict() == remote.summary().to_dict()
    # both workers took part
    who = cluster.client.run(lambda dask_worker: len(dask_worker.data) + dask_worker.state.executed_count)
    assert all(v > 0 for v in who.values())


def test_dask_skips_finished_chunks(cluster):
    Mm, JtJ, I = mechanism(3, 1)
    full = list(sweep(Mm, JtJ, I, "general", chunk=30))
    part = list(sweep(Mm, JtJ, I, "general", chunk=30, executor=cluster, skip={0, 2, 3}))
    assert [t.chunk for t in part] == [k for k in range(len(full)) if k not in (0, 2, 3)]
    assert all(t.equals(full[t.chunk]) for t in part)


def test_cli_dask_matches_local_run(tmp_path, cluster):
    Mm, JtJ, I = mechanism(3, 2)
    fmt = lambda M: "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in r) + "]" for r in M) + "]"  # noqa: E731
    cfg = tmp_path / "arm.toml"
    cfg.write_text(f"[mechanism]\ninertia = {fmt(Mm)}\njtwj = {fmt(JtJ)}\n"
                   f"[motors]\nrotor_inertia = [{', '.join(repr(float(x)) for x in I)}]\n")
    outs = []
    # `--dask ADDRESS` against the test's cluster (`--dask local` is `connect("local")`, used by the fixture)
    for extra in ([], ["--dask", cluster.client.scheduler.address]):
        out = tmp_path / f"r{len(outs)}.parquet"
        r = subprocess.run([sys.executable, "-m", "gearcap", "enumerate", str(cfg), "--family", "general",
                            "--chunk", "40", "--out", str(out), "--json", *extra],
                           capture_output=True, text=True, env=dict(os.environ), timeout=120)
        assert r.returncode == 0, r.stderr
        outs.append((out, json.loads(r.stdout)["summary"]))
    (a, sa), (b, sb) = outs
    assert sa == sb
    manifest = json.loads((tmp_path / "r0.parquet.meta.json").read_text())["manifest"]
    ta = list(ResultStore(a, manifest).tables())
    tb = list(ResultStore(b, manifest).tables())
    assert len(ta) == len(tb) == 7
    assert all(x.equals(y) for x, y in zip(ta, tb))


def test_dask_one_design_over_postures_is_identical_to_local(cluster):
    # the researcher's sweep over a trajectory: every pattern, one design for all postures, weighted
    stack = [mechanism(3, 10 + k) for k in range(4)]
    Mm, JtJ = np.stack([m[0] for m in stack]), np.stack([m[1] for m in stack])
    I = stack[0][2]
    for objective, w in (("mean_log", np.array([1.0, 2.0, 1.0, 4.0])), ("worst", None)):
        local = sweep(Mm, JtJ, I, "general", postures_objective=objective, weights=w, chunk=40)
        remote = sweep(Mm, JtJ, I, "general", postures_objective=objective, weights=w, chunk=40, executor=cluster)
        a, b = list(local), list(remote)
        assert len(a) == len(b) == 7
        assert all(x.equals(y) for x, y in zip(a, b))
        assert local.summary().to_dict() == remote.summary().to_dict()


def test_connect_to_a_running_scheduler_by_address(cluster):
    Mm, JtJ, I = mechanism(3, 3)
    address = cluster.client.scheduler.address
    with connect(address) as ex:
        assert ex.client.scheduler.address == address
        got = list(sweep(Mm, JtJ, I, "upper", chunk=3, executor=ex))
    want = list(sweep(Mm, JtJ, I, "upper", chunk=3))
    assert len(got) == len(want) == 3
    assert all(a.equals(b) for a, b in zip(got, want))
    assert cluster.client.status == "running"  # closing the connection leaves the cluster up


def test_ranking_within_limits_on_the_cluster_is_the_local_one(cluster, monkeypatch):
    """`limits_ranking` with the cluster: its batches (here 1 pattern each, so several are in flight and
    some solved past the stop) run on the workers, are taken in order with the same stopping test, and give
    the local section exactly; the workers did the solving."""
    import gearcap.report_limits as rl
    from gearcap.config import parse_config
    from gearcap.sweep import sweep as run_sweep

    monkeypatch.setattr(rl, "POOL_BATCH", 1)
    Mm, JtJ, I = mechanism(3, 5)
    for gearing in ({"ratio_max": {"diagonal": 3.0, "off_diagonal": 1.0}}, {"ratio_min": {"diagonal": 0.0, "off_diagonal": 2.0}}):
        problem = parse_config({"mechanism": {"inertia": Mm.tolist(), "jtwj": JtJ.tolist()},
                                "motors": {"rotor_inertia": I.tolist()}, "gearing": gearing})
        pool = run_sweep(Mm, JtJ, I, "upper", top=8).summary().top
        union, core = np.triu(np.ones((3, 3), bool)), np.eye(3, dtype=bool)
        local = rl.limits_ranking(problem, pool, 2, 8, union, core)
        before = sum(cluster.client.run(lambda dask_worker: dask_worker.state.executed_count).values())
        remote = rl.limits_ranking(problem, pool, 2, 8, union, core, cluster)
        after = sum(cluster.client.run(lambda dask_worker: dask_worker.state.executed_count).values())
        assert json.dumps(remote, sort_keys=True) == json.dumps(local, sort_keys=True)
        assert after - before >= remote[0]["examined"]  # one task per batch examined, at least
