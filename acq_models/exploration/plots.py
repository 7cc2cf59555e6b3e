"""PNG plots of the exploration experiments (matplotlib, Agg canvas, as :mod:`acq_models.plots`)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np

from ..plots import new_figure


def plot_gamma_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], path: str | os.PathLike, *, title: str = "Gamma") -> None:
    """Mean Gamma against the iteration with an SEM band, one curve per configuration (Fig 7.16)."""
    fig = new_figure(7, 4.5)
    ax = fig.subplots()
    for label, (mean, err) in curves.items():
        k = np.arange(len(mean))
        ax.plot(k, mean, label=label)
        ax.fill_between(k, mean - err, mean + err, alpha=0.25)
    ax.set_xlabel("iteration k")
    ax.set_ylabel("Gamma (cm, lower is better)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.savefig(path)


def _extent(layout) -> tuple[float, float, float, float]:
    ny, nx = layout.shape
    return (0.0, nx * layout.cell_cm, 0.0, ny * layout.cell_cm)


def plot_visits(layout, counts: np.ndarray, border: np.ndarray, path: str | os.PathLike, *, title: str = "visits") -> None:
    """Visit counts over all runs (Fig 7.17), the ground-truth border cells outlined."""
    fig = new_figure(4, 6.5)
    ax = fig.subplots()
    im = ax.imshow(counts, origin="lower", extent=_extent(layout), cmap="hot", interpolation="nearest")
    ax.contour(border.astype(float), levels=[0.5], colors="cyan", linewidths=0.6, origin="lower", extent=_extent(layout))
    fig.colorbar(im, ax=ax, label="visits")
    ax.set_title(title)
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    fig.savefig(path)


def plot_decision(layout, run, k: int, path: str | os.PathLike) -> None:
    """At iteration k of one run: the truth, the path so far, each factor map and the attention map (Fig 7.18)."""
    from matplotlib.colors import ListedColormap

    d = run.kept[k]
    centres = layout.centres()
    xy = centres[run.path[: k + 1]]
    nxt = centres[d.next_cell]
    panels: list[tuple[str, np.ndarray, str]] = [("truth + path", layout.truth, "mat")]
    for name, arr in (("inhibition I", d.inhibition), ("uncertainty U", d.uncertainty), ("saliency S", d.saliency), ("shape F", d.shape)):
        if arr is not None:
            panels.append((name, arr, "unit"))
    panels.append(("attention P(O | ...)", d.attention, "att"))
    fig = new_figure(2.6 * len(panels), 5.5)
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    cmap = ListedColormap([f"C{i}" for i in range(len(layout.materials))])
    for ax, (name, arr, kind) in zip(axes, panels):
        if kind == "mat":
            ax.imshow(arr, origin="lower", extent=_extent(layout), cmap=cmap, vmin=-0.5, vmax=len(layout.materials) - 0.5, interpolation="nearest")
        else:
            im = ax.imshow(arr, origin="lower", extent=_extent(layout), cmap="viridis", interpolation="nearest",
                           vmin=0 if kind == "unit" else None, vmax=1 if kind == "unit" else None)
            fig.colorbar(im, ax=ax, shrink=0.6)
        ax.plot(xy[:, 0], xy[:, 1], "w-", lw=0.7)
        ax.plot(xy[-1, 0], xy[-1, 1], "wo", ms=4)
        ax.plot(nxt[0], nxt[1], "r*", ms=8)
        ax.set_title(f"{name}, k={k}", fontsize=8)
    fig.savefig(path)


def plot_grid(layout, run, path: str | os.PathLike, materials: Sequence[str]) -> None:
    """The explored grid at the end of a run: MAP material of the explored cells, and the entropy."""
    from matplotlib.colors import ListedColormap

    grid = run.grid
    fig = new_figure(6, 5.5)
    a, b = fig.subplots(1, 2)
    mapi = np.ma.masked_where(~grid.explored, np.argmax(grid.log_post, axis=-1))
    cmap = ListedColormap([f"C{i}" for i in range(len(materials))]).with_extremes(bad="lightgrey")
    im = a.imshow(mapi, origin="lower", extent=_extent(layout), cmap=cmap, vmin=-0.5, vmax=len(materials) - 0.5, interpolation="nearest")
    bar = fig.colorbar(im, ax=a, ticks=range(len(materials)), shrink=0.6)
    bar.ax.set_yticklabels(materials, fontsize=6)
    a.set_title("MAP of explored cells", fontsize=8)
    im = b.imshow(grid.entropy(), origin="lower", extent=_extent(layout), cmap="magma", vmin=0, vmax=np.log2(len(materials)), interpolation="nearest")
    fig.colorbar(im, ax=b, shrink=0.6, label="bits")
    b.set_title("entropy", fontsize=8)
    fig.savefig(path)
