"""Sweeps on a Dask cluster (optional extra ``gearcap[distributed]``).

Work units are chunks of pattern ids: the driver streams the family from Rust, sends each chunk's ids
(a few hundred kB) to a worker, which optimizes it with the same function the local sweep uses, and
the tables come back **in chunk order**, so results are identical to ``gearcap.sweep`` run locally.
At most a few chunks per worker are in flight, so the driver's memory stays flat.

    from gearcap.distributed import connect, dask_sweep
    with connect("local") as ex:                  # a LocalCluster on this machine
        run = gearcap.sweep(Mm, JtWJ, I, "general", executor=ex)
        for table in run: ...
    # or connect("tcp://scheduler:8786") to use an existing cluster
"""

from __future__ import annotations

from collections import deque
from typing import Any, Callable, Iterable, Iterator

from ._core import GearcapError

__all__ = ["DaskExecutor", "connect", "dask_sweep"]


def _import_distributed():
    try:
        import distributed  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the environment
        raise GearcapError("Dask is not installed: pip install 'gearcap[distributed]'") from None
    return distributed


class DaskExecutor:
    """Runs sweep chunks on a dask.distributed cluster, yielding results in submission order.

    ``client``: a `distributed.Client`. ``in_flight``: chunks submitted ahead of the one awaited
    (default 2 per worker thread). Use as a context manager when it owns the client (see `connect`).
    """

    def __init__(self, client, in_flight: int | None = None, *, cluster=None, owns_client: bool = False):
        self.client = client
        self.cluster = cluster
        self.owns_client = owns_client
        self.in_flight = in_flight

    def _limit(self) -> int:
        if self.in_flight:
            return max(int(self.in_flight), 1)
        try:
            threads = sum(self.client.nthreads().values())
        except Exception:  # noqa: BLE001 - a scheduler that does not answer yet
            threads = 1
        return max(2 * threads, 2)

    def map(self, fn: Callable, problem: Any, items: Iterable[tuple]) -> Iterator[Any]:
        # the mechanism goes to every worker once; each task then carries only its chunk of ids
        [prob] = self.client.scatter([problem], broadcast=True)
        pending: deque = deque()
        limit = self._limit()
        try:
            for item in items:
                key = f"gearcap-chunk-{item[0]}-{id(self)}-{prob.key}"
                pending.append(self.client.submit(fn, prob, *item, key=key, pure=False))
                while len(pending) >= limit:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()

    def close(self) -> None:
        if self.owns_client:
            self.client.close()
            if self.cluster is not None:
                self.cluster.close()

    def __enter__(self) -> "DaskExecutor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def connect(target="local", *, n_workers: int | None = None, threads_per_worker: int | None = None,
            in_flight: int | None = None, processes: bool = True) -> DaskExecutor:
    """A `DaskExecutor` for ``target``: "local" starts a `distributed.LocalCluster` on this machine
    (``n_workers`` processes, ``threads_per_worker`` Dask threads each; the Rust kernels of a worker
    use RAYON_NUM_THREADS = ``threads_per_worker``, default: cores / workers); an address such as
    "tcp://host:8786" connects to a running scheduler; a `distributed.Client` is used as is."""
    _import_distributed()
    from distributed import Client, LocalCluster

    if isinstance(target, Client):
        return DaskExecutor(target, in_flight)
    if not isinstance(target, str) or not target:
        raise GearcapError(f"dask: expected 'local', a scheduler address or a Client; got {target!r}")
    if target == "local":
        import os

        cores = os.cpu_count() or 1
        workers = n_workers or min(cores, 2)
        threads = threads_per_worker or 1
        rayon = max(cores // workers, 1) if threads_per_worker is None else threads
        kwargs: dict[str, Any] = dict(n_workers=workers, threads_per_worker=threads, processes=processes,
                                      dashboard_address=":0")
        if processes:
            kwargs["env"] = {"RAYON_NUM_THREADS": str(rayon)}
        cluster = LocalCluster(**kwargs)
        client = Client(cluster)
        return DaskExecutor(client, in_flight, cluster=cluster, owns_client=True)
    try:
        client = Client(target, timeout="20s")
    except (OSError, TimeoutError) as exc:
        raise GearcapError(f"dask: cannot connect to the scheduler at {target} ({exc})") from None
    return DaskExecutor(client, in_flight, owns_client=True)


def dask_sweep(Mm, JtWJ, rotor_inertia, patterns, w_phi=None, *, executor: DaskExecutor, **kwargs):
    """`gearcap.sweep` with its chunks run on ``executor`` (from `connect`)."""
    from .sweep import sweep

    return sweep(Mm, JtWJ, rotor_inertia, patterns, w_phi, executor=executor, **kwargs)
