"""Matplotlib set up once for every report (headless Agg backend, one house style)."""

from __future__ import annotations

from typing import Any

__all__ = ["pyplot"]


def pyplot(font_size: float = 10.0, legend_size: float = 8.5) -> Any:
    """``matplotlib.pyplot`` on the Agg backend with the reports' style."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(
        {
            "font.size": font_size,
            "axes.labelsize": font_size,
            "legend.fontsize": legend_size,
            "axes.grid": True,
            "grid.alpha": 0.3,
            "savefig.dpi": 150,
        }
    )
    return plt
