"""The paper's numerical example (Section VII, Table 1), recomputed from eqs. (57)-(58)."""

from __future__ import annotations

import numpy as np

from .capacity import acceleration_capacity, capacity_bound, jtwj
from .closed_form import coupled_2dof, individual_drive_2dof

#: Eq. (57), kg cm^2.
MM = np.array([[958.0, 29.4], [29.4, 107.0]])
#: Eq. (58), cm. J^T J is computed from it (eq. 59 prints it rounded; Table 1 used the exact one).
J = np.array([[0.0, 16.38], [22.86, 6.91]])
#: Rotor inertias I_1, I_2, kg cm^2.
ROTOR_INERTIA = np.array([0.088, 0.1])

#: Table 1 as printed.
PRINTED = [
    {"name": "individual joint drive", "A": [[104.1171, 0.0], [0.0, -32.6417]], "ac": 3.12344, "note": ""},
    {
        "name": "gear-coupled",
        "A": [[103.8970, 8.9879], [0.0, 32.7109]],
        "ac": 3.13062,
        "note": "printed 3.13062 is a misprint of 3.130062 (a dropped 0): it would exceed the bound of eq. (42)",
    },
]


def mechanism():
    """(Mm, JtWJ, rotor_inertia) of the paper's 2-DOF arm."""
    return MM.copy(), jtwj(J), ROTOR_INERTIA.copy()


def table1(method: str = "closed_form") -> list[dict]:
    """Both rows of Table 1.

    ``method="closed_form"`` uses eqs. (50) and (54); ``method="optimize"`` finds the same designs
    with the general Newton solver (`gearcap.optimize`) for the "diagonal" and "upper" patterns.
    Each row's A.C. is evaluated from its A with eq. (14).
    """
    mm, jj, rot = mechanism()
    if method == "closed_form":
        designs = [individual_drive_2dof(mm, jj, rot)[0], coupled_2dof(mm, jj, rot)[0]]
    elif method == "optimize":
        from .optimize import optimize

        designs = [optimize(mm, jj, rot, p).A for p in ("diagonal", "upper")]
    else:
        raise ValueError(f"method: expected 'closed_form' or 'optimize'; got {method!r}")
    bound = float(capacity_bound(mm, jj, rot))
    rows = []
    for printed, A in zip(PRINTED, designs):
        ac = float(acceleration_capacity(mm, jj, rot, A))
        rows.append(
            {
                "name": printed["name"],
                "A": np.asarray(A).tolist(),
                "ac": ac,
                "printed_A": printed["A"],
                "printed_ac": printed["ac"],
                "bound": bound,
                "ratio": ac / bound,
                "note": printed["note"],
            }
        )
    return rows
