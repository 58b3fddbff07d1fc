"""Helpers shared by several test modules (import them as ``from _helpers import ...``)."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
from hypothesis import strategies as st

from baselines.joint_problem import JointProblem
from sc3env import LoopConfig

JOINT_PER_LOOP_FIELDS = tuple(
    f.name
    for f in fields(JointProblem)
    if f.type in ("np.ndarray", np.ndarray) and f.name not in ("bandwidth_hz", "cpu_hz")
)
"""The per-loop ``(N, K)`` fields of :class:`~baselines.joint_problem.JointProblem` besides
``cpu_hz`` (per loop only without a shared CPU) and ``penalty``: ``c_ul_hz, c_dl_hz, rho,
alpha_cycles_per_bit, cycle_s, n_state, log2_det_a, lqr_scale``."""


def paper_loops(*, power_dl_w: bool = True) -> st.SearchStrategy[LoopConfig]:
    """Loops of :meth:`LoopConfig.paper` over wide ranges of their numbers (``power_dl_w``:
    the DL power too, else the paper's)."""
    fields = {
        "bandwidth_hz": st.floats(1e3, 5e7),
        "cpu_hz": st.floats(1e7, 1e11),
        "power_ul_w": st.floats(1e-3, 10.0),
    }
    if power_dl_w:
        fields["power_dl_w"] = st.floats(1e-3, 10.0)
    fields |= {
        "distance_ul_m": st.floats(10.0, 2e4),
        "distance_dl_m": st.floats(10.0, 2e4),
        "cycle_s": st.floats(1e-3, 1.0),
        "rho": st.floats(1e-3, 0.99),
        "alpha_cycles_per_bit": st.floats(1.0, 1e4),
    }
    return st.builds(LoopConfig.paper, **fields)
