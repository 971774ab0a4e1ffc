"""Mechanism models that produce the link inertia matrix M_m and the Jacobian J at a posture.

- `planar`: a planar serial chain of revolute joints (numpy only).
- `urdf`: any URDF through Pinocchio (optional extra ``gearcap[urdf]``).
- `transmissions`: URDF ``<transmission>`` elements -> as-built structure matrix and rotor inertias.
"""
