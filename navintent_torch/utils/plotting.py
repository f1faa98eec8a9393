"""Figures of predictions and beliefs (matplotlib, headless).

Figures are built as :class:`matplotlib.figure.Figure` objects rendered with
the Agg canvas, never through ``pyplot``: nothing opens a window, and the
global backend of an interactive session is left alone. Every plotting
function draws on an ``Axes`` you pass in (from :func:`make_figure` or your
own) and returns the artists it made, so figures compose and can be checked.

* :func:`plot_heatmap`: predicted occupancy of the x-y plane with the goal
  particles (dots sized by weight, arrows for their headings), the observed
  and the true future path, as in the thesis's prediction figures;
* :func:`plot_belief_over_time`: posterior marginals (e.g. of beta) against time;
* :func:`plot_error_vs_horizon`: one error curve per method;
* :func:`save_figure`: write a figure, creating its folder.

Arrays may be torch tensors or anything NumPy converts.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["make_figure", "plot_heatmap", "plot_belief_over_time", "plot_error_vs_horizon", "save_figure"]


def _np(x, name: str, ndim: int | None = None, last: int | None = None, allow_nan: bool = False) -> np.ndarray:
    """``x`` as a float64 NumPy array, checked for its rank, last dimension and finiteness."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().to(torch.float64).numpy()
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {type(x).__name__}") from exc
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {a.shape}")
    if last is not None and a.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {a.shape}")
    bad = np.isinf(a) if allow_nan else ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"{name} contains {'inf' if allow_nan else 'NaN or inf'}")
    return a


def make_figure(
    nrows: int = 1, ncols: int = 1, figsize: tuple[float, float] | None = None, **subplot_kw
) -> tuple[Figure, np.ndarray | object]:
    """A headless figure (Agg canvas) and its axes, like ``plt.subplots`` (``figsize`` in inches)."""
    if figsize is None:
        figsize = (4.0 * ncols, 3.5 * nrows)
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=True, **subplot_kw)
    return fig, axes


def plot_heatmap(
    ax,
    probs,
    x_edges,
    y_edges,
    goals=None,
    goal_weights=None,
    true_path=None,
    observed_path=None,
    title: str | None = None,
    cmap: str = "viridis",
    vmax: float | None = None,
    colorbar: bool = True,
):
    """Predicted occupancy heat map with goal particles and paths.

    Args:
        ax: the matplotlib ``Axes``.
        probs: ``(H, W)`` cell probabilities (H indexes x, W indexes y), e.g.
            one map of :func:`~navintent_torch.inference.predict.occupancy_grid`.
        x_edges: ``(H + 1,)`` increasing cell edges in x (m).
        y_edges: ``(W + 1,)`` increasing cell edges in y (m).
        goals: optional ``(G, 3)`` goal particles ``(x [m], y [m], theta [rad])``
            (arrows show the headings) or ``(G, 2)`` positions (dots only).
        goal_weights: optional ``(G,)`` non-negative weights; dot areas are
            proportional to them (equal sizes if omitted).
        true_path: optional ``(T, 2)`` true future positions (m), a white line.
        observed_path: optional ``(T', 2)`` positions observed so far (m), a red
            line ending in a dot at the current position.
        title: axes title.
        cmap, vmax: colour map and top of the colour scale (default the map's maximum).
        colorbar: add a colour bar.

    Returns:
        The ``QuadMesh`` of the heat map; its array is ``probs.T`` (rows are y).
    """
    p = _np(probs, "probs", ndim=2)
    xe = _np(x_edges, "x_edges", ndim=1)
    ye = _np(y_edges, "y_edges", ndim=1)
    if p.shape != (xe.size - 1, ye.size - 1):
        raise ValueError(f"probs has shape {p.shape} but the edges make a ({xe.size - 1}, {ye.size - 1}) grid")
    if (np.diff(xe) <= 0).any() or (np.diff(ye) <= 0).any():
        raise ValueError("x_edges and y_edges must be strictly increasing")
    if (p < 0).any():
        raise ValueError("probs must be non-negative")
    mesh = ax.pcolormesh(xe, ye, p.T, cmap=cmap, vmin=0.0, vmax=vmax, shading="flat")
    if colorbar:
        ax.figure.colorbar(mesh, ax=ax, label="probability")
    if goals is not None:
        g = _np(goals, "goals", ndim=2)
        if g.shape[1] not in (2, 3):
            raise ValueError(f"goals must have shape (G, 2) or (G, 3), got {g.shape}")
        if goal_weights is None:
            w = np.ones(g.shape[0])
        else:
            w = _np(goal_weights, "goal_weights", ndim=1)
            if w.shape[0] != g.shape[0] or (w < 0).any():
                raise ValueError(f"goal_weights must be {g.shape[0]} non-negative numbers, got shape {w.shape}")
        top = w.max() if w.size and w.max() > 0 else 1.0
        ax.scatter(
            g[:, 0],
            g[:, 1],
            s=8.0 + 160.0 * w / top,
            c="orange",
            edgecolors="black",
            linewidths=0.5,
            zorder=3,
            label="goal particles",
        )
        if g.shape[1] == 3:
            span = max(xe[-1] - xe[0], ye[-1] - ye[0])
            ax.quiver(
                g[:, 0],
                g[:, 1],
                np.cos(g[:, 2]),
                np.sin(g[:, 2]),
                angles="xy",
                scale_units="xy",
                scale=1.0 / (0.08 * span),
                color="orange",
                width=0.004,
                zorder=3,
            )
    if observed_path is not None:
        o = _np(observed_path, "observed_path", ndim=2, last=2)
        ax.plot(o[:, 0], o[:, 1], "-", color="red", lw=1.5, label="observed", zorder=4)
        ax.plot(o[-1:, 0], o[-1:, 1], "o", color="red", ms=5, zorder=4)
    if true_path is not None:
        t = _np(true_path, "true_path", ndim=2, last=2)
        ax.plot(t[:, 0], t[:, 1], "--", color="white", lw=1.5, label="true path", zorder=4)
    ax.set_xlim(xe[0], xe[-1])
    ax.set_ylim(ye[0], ye[-1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
    return mesh


def plot_belief_over_time(
    ax,
    times,
    marginals,
    labels=None,
    title: str | None = None,
    xlabel: str = "time (s)",
    ylabel: str = "posterior probability",
):
    """Posterior marginals against time, one line per value.

    Args:
        ax: the matplotlib ``Axes``.
        times: ``(T,)`` times (s).
        marginals: ``(T, K)`` probabilities of ``K`` values (e.g. ``Belief.beta_marginal()`` over time).
        labels: optional ``K`` legend labels (e.g. ``["beta=0.1", "beta=10"]``).
        title, xlabel, ylabel: texts.

    Returns:
        The ``K`` ``Line2D`` objects.
    """
    t = _np(times, "times", ndim=1)
    m = _np(marginals, "marginals", ndim=2)
    if m.shape[0] != t.shape[0]:
        raise ValueError(f"marginals has {m.shape[0]} rows but there are {t.shape[0]} times")
    if labels is not None and len(labels) != m.shape[1]:
        raise ValueError(f"got {len(labels)} labels for {m.shape[1]} marginals")
    lines = []
    for j in range(m.shape[1]):
        lines += ax.plot(t, m[:, j], label=None if labels is None else str(labels[j]))
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if labels is not None:
        ax.legend()
    if title:
        ax.set_title(title)
    return lines


def plot_error_vs_horizon(
    ax, horizons, errors: dict, title: str | None = None, xlabel: str = "horizon (s)", ylabel: str = "error (m)"
):
    """Error of each method against the prediction horizon.

    Args:
        ax: the matplotlib ``Axes``.
        horizons: ``(N,)`` horizons (s, or steps: set ``xlabel``).
        errors: ``{method name: (N,) errors}``; NaN marks a horizon a method
            does not reach (e.g. BF beyond 3 steps) and leaves a gap.
        title, xlabel, ylabel: texts.

    Returns:
        ``{method name: Line2D}``.
    """
    hz = _np(horizons, "horizons", ndim=1)
    if not isinstance(errors, dict) or not errors:
        raise ValueError("errors must be a non-empty dict {method: values}")
    lines = {}
    for name, values in errors.items():
        v = _np(values, f"errors[{name!r}]", ndim=1, allow_nan=True)
        if v.shape != hz.shape:
            raise ValueError(f"errors[{name!r}] has {v.shape[0]} values for {hz.shape[0]} horizons")
        lines[name] = ax.plot(hz, v, "o-", label=str(name))[0]
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend()
    if title:
        ax.set_title(title)
    return lines


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = 150) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix), creating the folder; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
