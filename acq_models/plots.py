"""PNG plots of the models' outputs (matplotlib, Agg canvas, no pyplot state)."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from acq_common.extras import import_extra


def new_figure(w: float, h: float):
    import_extra("matplotlib", "plots")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plot_primitive_sequence(
    t_ns: np.ndarray,
    posterior: np.ndarray,
    classes: Sequence[str],
    path: str | os.PathLike,
    *,
    truth: Sequence[str] | None = None,
    title: str = "Grasp primitives",
) -> None:
    """MAP primitive per window over time (top) and the posterior of every primitive (bottom)."""
    t = (np.asarray(t_ns, dtype=np.int64) - int(t_ns[0])) / 1e9 if len(t_ns) else np.zeros(0)
    post = np.asarray(posterior)
    fig = new_figure(10, 5.5)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=[1, 1.3])
    ymap = np.argmax(post, axis=1) if len(post) else np.zeros(0, int)
    width = float(np.median(np.diff(t))) if len(t) > 1 else 0.5
    te = np.r_[t, t[-1] + width] if len(t) else t
    top.step(te, np.r_[ymap, ymap[-1:]], where="post", color="tab:blue", label="MAP")
    if truth is not None:
        idx = {c: i for i, c in enumerate(classes)}
        yt = [idx.get(x, np.nan) for x in truth]
        top.step(te, yt + yt[-1:], where="post", color="tab:orange", ls="--", label="truth")
        top.legend(loc="upper right", fontsize=8)
    top.set_yticks(range(len(classes)), [c.replace("Primitive_", "P") for c in classes])
    top.set_ylabel("primitive")
    top.set_title(title)
    extent = (t[0] if len(t) else 0.0, (t[-1] + width) if len(t) else 1.0, -0.5, len(classes) - 0.5)
    im = bottom.imshow(post.T, aspect="auto", origin="lower", extent=extent, vmin=0, vmax=1, cmap="viridis", interpolation="nearest")
    bottom.set_yticks(range(len(classes)), [c.replace("Primitive_", "P") for c in classes])
    bottom.set_xlabel("time since first window (s)")
    bottom.set_ylabel("P(G | s)")
    fig.colorbar(im, ax=bottom, label="posterior")
    fig.savefig(path)


def plot_haptic_maps(grid, extrapolated: np.ndarray, path: str | os.PathLike) -> None:
    """MAP material and entropy, before and after extrapolation; explored cells dotted."""
    from matplotlib.colors import ListedColormap

    m = len(grid.materials)
    ny, nx = grid.shape
    extent = (grid.x0, grid.x0 + nx * grid.cell_cm, grid.y0, grid.y0 + ny * grid.cell_cm)
    from .haptic_grid import map_index
    from .stats import entropy_bits

    panels = [
        ("MAP material", grid.map_index(), "map"),
        ("MAP material, extrapolated", map_index(extrapolated), "map"),
        ("entropy (bits)", grid.entropy(), "h"),
        ("entropy, extrapolated (bits)", entropy_bits(extrapolated), "h"),
    ]
    fig = new_figure(10, 8)
    axes = fig.subplots(2, 2)
    cmap = ListedColormap([f"C{k}" for k in range(m)]).with_extremes(bad="lightgrey")
    xc, yc = grid.cell_centres()
    ex_y, ex_x = np.nonzero(grid.explored)
    for ax, (title, data, kind) in zip(axes.ravel(), panels):
        if kind == "map":
            data = np.ma.masked_less(data, 0)  # still uniform: no MAP
            im = ax.imshow(data, origin="lower", extent=extent, cmap=cmap, vmin=-0.5, vmax=m - 0.5, interpolation="nearest")
            bar = fig.colorbar(im, ax=ax, ticks=range(m))
            bar.ax.set_yticklabels(grid.materials)
        else:
            im = ax.imshow(data, origin="lower", extent=extent, cmap="magma", vmin=0, vmax=np.log2(m), interpolation="nearest")
            fig.colorbar(im, ax=ax)
        ax.plot(xc[ex_x], yc[ex_y], "k.", ms=3)
        ax.set_title(title)
        ax.set_xlabel("x (cm)")
        ax.set_ylabel("y (cm)")
    fig.savefig(path)


def plot_confusion(table: np.ndarray, labels: Sequence[str], path: str | os.PathLike, *, title: str = "confusion") -> None:
    """Confusion counts, rows = true, columns = predicted."""
    fig = new_figure(1.2 + 0.7 * len(labels), 1.0 + 0.6 * len(labels))
    ax = fig.subplots()
    ax.imshow(table, cmap="Blues")
    for i in range(table.shape[0]):
        for j in range(table.shape[1]):
            ax.text(j, i, str(table[i, j]), ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right")
    ax.set_yticks(range(len(labels)), labels)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title)
    fig.savefig(path)
