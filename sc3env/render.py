"""Renderers of the env: a text table and an RGB bar chart of the last cycle.

:func:`render_ansi` and :func:`render_rgb` read a :class:`~sc3env.core.SimCore`'s last
``info`` (the first env of a batch); they serve ``render()`` of the single and vector envs.
"""

from __future__ import annotations

import math

import numpy as np

from sc3env.core import SimCore

__all__ = ["render_ansi", "render_rgb"]


def _last_rows(core: SimCore) -> dict[str, np.ndarray] | None:
    info = core.last_info
    if info is None:
        return None
    if core.batch:
        return {k: np.asarray(v)[0] for k, v in info.items()}
    return info


def render_ansi(core: SimCore) -> str:
    """A text table of the last cycle (the first env of a batch)."""
    info = _last_rows(core)
    head = f"cycle {core.t}/{core.horizon}  scenario {core.scenario.name}  K={core.k}"
    if info is None:
        return head + "  (no step yet)\n"
    lines = [
        head,
        f"{'loop':>4} {'B_u kHz':>9} {'B_d kHz':>9} {'f GHz':>7} {'D bits':>9} "
        f"{'excess':>10} {'stable':>6} {'g_u dB':>8} {'g_d dB':>8}",
    ]
    for i in range(core.k):  # rendering only, not the step path
        lines.append(
            f"{i:>4} {info['bandwidth_ul_hz'][i] / 1e3:9.2f} "
            f"{info['bandwidth_dl_hz'][i] / 1e3:9.2f} "
            f"{info['cpu_hz'][i] / 1e9:7.3f} {info['task_bits'][i]:9.1f} "
            f"{info['excess_cost'][i]:10.4g} {bool(info['stable'][i])!s:>6} "
            f"{10 * math.log10(info['gain_ul'][i]):8.1f} {10 * math.log10(info['gain_dl'][i]):8.1f}"
        )
    lines.append(f"reward {-float(np.mean(info['excess_cost'])):.6g}")
    return "\n".join(lines) + "\n"


def render_rgb(core: SimCore) -> np.ndarray:
    """Per-loop allocation (UL/DL bandwidth) and excess-cost bars, as an RGB array."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    info = _last_rows(core)
    k = core.k
    fig = Figure(figsize=(6.4, 3.6), dpi=80)
    canvas = FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    idx = np.arange(k)
    if info is not None:
        bu = np.asarray(info["bandwidth_ul_hz"]) / 1e3
        bd = np.asarray(info["bandwidth_dl_hz"]) / 1e3
        ax1.bar(idx, bu, color="tab:blue", label="UL")
        ax1.bar(idx, bd, bottom=bu, color="tab:orange", label="DL")
        ex = np.asarray(info["excess_cost"])
        colors = np.where(np.asarray(info["stable"]), "tab:green", "tab:red")
        ax2.bar(idx, ex, color=list(colors))
        ax1.legend(loc="upper right", fontsize=7)
    ax1.set_title("bandwidth (kHz)", fontsize=9)
    ax2.set_title(f"excess cost, cycle {core.t}", fontsize=9)
    for ax in (ax1, ax2):
        ax.set_xlabel("loop", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
