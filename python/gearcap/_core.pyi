# Hand-written stubs for the Rust extension module gearcap._core.
import numpy as np
import numpy.typing as npt

__version__: str

class GearcapError(ValueError): ...

def acceleration_capacity(
    mm: npt.NDArray[np.float64],
    jtwj: npt.NDArray[np.float64],
    rotor_inertia: npt.NDArray[np.float64],
    a: npt.NDArray[np.float64],
    w_phi: npt.NDArray[np.float64] | None = None,
    log: bool = False,
) -> npt.NDArray[np.float64]: ...
def capacity_bound(
    mm: npt.NDArray[np.float64],
    jtwj: npt.NDArray[np.float64],
    rotor_inertia: npt.NDArray[np.float64],
    w_phi: npt.NDArray[np.float64] | None = None,
    log: bool = False,
) -> npt.NDArray[np.float64]: ...
def optimize(
    mm: npt.NDArray[np.float64],
    jtwj: npt.NDArray[np.float64],
    rotor_inertia: npt.NDArray[np.float64],
    pattern: npt.NDArray[np.float64],
    w_phi: npt.NDArray[np.float64] | None = None,
    tol: float = 1e-12,
    max_iter: int = 100,
    raise_errors: bool = True,
    thorough: bool = False,
) -> dict[str, np.ndarray]: ...
# keys: "A", "M_r" (..., n, n) float64; "ac", "log_ac", "bound", "ratio", "grad_norm" float64;
# "converged", "attains_bound", "unique" bool; "iterations", "status" int64 (all of the batch shape)
def optimize_postures(
    mm: npt.NDArray[np.float64],
    jtwj: npt.NDArray[np.float64],
    rotor_inertia: npt.NDArray[np.float64],
    pattern: npt.NDArray[np.float64],
    weights: list[float],
    objective: str,
    w_phi: npt.NDArray[np.float64] | None = None,
    tol: float = 1e-12,
    max_iter: int = 100,
    raise_errors: bool = True,
    thorough: bool = False,
) -> dict[str, np.ndarray]: ...
def bounded_newton(
    c: npt.NDArray[np.float64],
    weights: list[float],
    pattern: npt.NDArray[np.float64],
    y0: npt.NDArray[np.float64],
    lo: npt.NDArray[np.float64],
    hi: npt.NDArray[np.float64],
    offsets: npt.NDArray[np.float64] | None = None,
    tol: float = 1e-9,
    max_iter: int = 200,
) -> dict[str, np.ndarray]: ...
# c (B, K, n, n), pattern/lo/hi (B, n, n), y0 (B, R, n, n), offsets (B, K) for the max-min (None: the
# weighted mean) -> "y" (B, R, n, n), "f", "grad_norm" float64, "converged" bool, "iterations" int64
# (B, R): gearcap.bounded's projected Newton runs (scaled variables)
def pattern_family_chunk(
    n: int,
    family: str,
    min_nonzeros: int | None = None,
    max_nonzeros: int | None = None,
    interchangeable: list[list[int]] = ...,
    start: int = 0,
    end: int | None = None,
    max_count: int = 65536,
) -> tuple[npt.NDArray[np.uint64], npt.NDArray[np.uint64], int | None]: ...
def pattern_family_count(
    n: int,
    family: str,
    min_nonzeros: int | None = None,
    max_nonzeros: int | None = None,
    interchangeable: list[list[int]] = ...,
) -> int: ...
def structurally_nonsingular(n: int, ids: npt.NDArray[np.uint64]) -> npt.NDArray[np.bool_]: ...
