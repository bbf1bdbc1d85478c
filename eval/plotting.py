"""Figure helpers shared by the sections: headless matplotlib, colours, hatched
out-of-distribution cells and bars (the paper's convention)."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

HATCH = "///"


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib
    if matplotlib.get_backend().lower() != "agg":
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def color(k: int):
    return pyplot().get_cmap("tab10")(k % 10)


def save(fig, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
    return path


def heatmap(ax, values: np.ndarray, x_labels: Sequence[str], y_labels: Sequence[str],
            ood: np.ndarray, vmin: float = 0.0, vmax: float = 2.0, cmap: str = "viridis"):
    """values[i, j] at row i (y) and column j (x); out-of-distribution cells hatched;
    NaN cells (no defined score) left grey. Returns the image for a colour bar."""
    values = np.asarray(values, dtype=float)
    masked = np.ma.masked_invalid(values)
    colormap = pyplot().get_cmap(cmap).with_extremes(bad="lightgrey")
    image = ax.imshow(masked, origin="lower", cmap=colormap, vmin=vmin, vmax=vmax,
                      aspect="auto")
    from matplotlib.patches import Rectangle
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            if ood[i, j]:
                ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch=HATCH,
                                       edgecolor="0.55", linewidth=0.0))
            text = "n/a" if not np.isfinite(values[i, j]) else f"{values[i, j]:.2f}"
            shade = 0.0 if not np.isfinite(values[i, j]) else (values[i, j] - vmin) / (vmax - vmin)
            ax.text(j, i, text, ha="center", va="center", fontsize=8,
                    color="black" if shade > 0.6 else "white")
    ax.set_xticks(range(len(x_labels)), x_labels)
    ax.set_yticks(range(len(y_labels)), y_labels)
    return image


def bars(ax, x: np.ndarray, means: Sequence[float], stds: Sequence[float],
         ood: Sequence[bool], width: float, colour, label: str | None = None):
    """Bars with error bars; out-of-distribution bars hatched."""
    for k, (xi, mean, std, out) in enumerate(zip(x, means, stds, ood)):
        ax.bar(xi, mean if np.isfinite(mean) else 0.0, width,
               yerr=std if np.isfinite(std) and std > 0 else None, capsize=3, color=colour,
               edgecolor="black", linewidth=0.5, hatch=HATCH if out else None,
               label=label if k == 0 else None)
