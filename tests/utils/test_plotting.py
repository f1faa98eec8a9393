import numpy as np
import pytest
import torch
from matplotlib.collections import PathCollection, QuadMesh
from matplotlib.figure import Figure

from navintent_torch.inference.predict import occupancy_grid
from navintent_torch.inference.predictions import ParticlePrediction
from navintent_torch.testing import assert_close
from navintent_torch.utils.plotting import (
    make_figure,
    plot_belief_over_time,
    plot_error_vs_horizon,
    plot_heatmap,
    save_figure,
)


def _heatmap_inputs():
    g = torch.Generator().manual_seed(0)
    states = torch.randn(1, 400, 4, generator=g, dtype=torch.float64)
    pred = ParticlePrediction(states=states, log_w=torch.full((1, 400), -np.log(400.0), dtype=torch.float64))
    x_edges = torch.linspace(-3.0, 3.0, 13, dtype=torch.float64)  # H = 12
    y_edges = torch.linspace(-2.0, 2.0, 9, dtype=torch.float64)  # W = 8: not square, catches a transpose
    probs = occupancy_grid(pred, x_edges, y_edges)[0]
    return probs, x_edges, y_edges


def test_heatmap_draws_the_input_array_and_writes_a_file(tmp_path):
    probs, x_edges, y_edges = _heatmap_inputs()
    goals = torch.tensor([[1.0, 1.0, 0.5], [-2.0, 0.5, 2.0], [0.0, -1.5, -1.0]])
    weights = torch.tensor([0.6, 0.3, 0.1])
    true_path = torch.tensor([[0.0, 0.0], [0.5, 0.3], [1.0, 0.7]])
    observed = torch.tensor([[-1.0, -0.5], [-0.5, -0.2], [0.0, 0.0]])
    fig, ax = make_figure()
    assert isinstance(fig, Figure)
    mesh = plot_heatmap(
        ax,
        probs,
        x_edges,
        y_edges,
        goals=goals,
        goal_weights=weights,
        true_path=true_path,
        observed_path=observed,
        title="k = 3",
    )
    assert isinstance(mesh, QuadMesh)
    drawn = np.asarray(mesh.get_array()).reshape(8, 12)  # rows are y
    assert_close(drawn.T, probs.numpy(), atol=0.0, rtol=0.0)
    coords = mesh.get_coordinates()  # (W + 1, H + 1, 2)
    assert_close(coords[0, :, 0], x_edges.numpy(), atol=1e-12)
    assert_close(coords[:, 0, 1], y_edges.numpy(), atol=1e-12)
    # goal dots at the goals, sized in the order of their weights
    dots = [c for c in ax.collections if isinstance(c, PathCollection)]
    assert len(dots) == 1
    assert_close(dots[0].get_offsets(), goals[:, :2].numpy(), atol=1e-7)
    sizes = dots[0].get_sizes()
    assert sizes[0] > sizes[1] > sizes[2]
    # the paths are drawn as given
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert_close(np.asarray(lines["true path"].get_xydata()), true_path.numpy(), atol=1e-7)
    assert_close(np.asarray(lines["observed"].get_xydata()), observed.numpy(), atol=1e-7)
    assert ax.get_title() == "k = 3"
    path = save_figure(fig, tmp_path / "new" / "folder" / "heat.png")
    assert path.exists() and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from matplotlib.image import imread

    img = imread(path)
    assert img.ndim == 3 and img[..., :3].std() > 0.05  # not a blank image


def test_heatmap_bad_input():
    probs, x_edges, y_edges = _heatmap_inputs()
    fig, ax = make_figure()
    with pytest.raises(ValueError, match="grid"):
        plot_heatmap(ax, probs.T, x_edges, y_edges)
    bad = probs.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        plot_heatmap(ax, bad, x_edges, y_edges)
    with pytest.raises(ValueError, match="goal_weights"):
        plot_heatmap(ax, probs, x_edges, y_edges, goals=torch.zeros(3, 3), goal_weights=torch.ones(2))
    with pytest.raises(ValueError, match="true_path"):
        plot_heatmap(ax, probs, x_edges, y_edges, true_path=torch.zeros(4, 3))


def test_belief_over_time_lines_carry_the_marginals(tmp_path):
    t = np.linspace(0.0, 4.0, 21)
    p = np.stack([1.0 / (1.0 + np.exp(-t + 2)), 1.0 - 1.0 / (1.0 + np.exp(-t + 2))], -1)
    fig, ax = make_figure()
    lines = plot_belief_over_time(ax, torch.as_tensor(t), torch.as_tensor(p), labels=["beta=0.1", "beta=10"])
    assert len(lines) == 2
    for j, ln in enumerate(lines):
        assert_close(np.asarray(ln.get_xdata()), t, atol=0.0, rtol=0.0)
        assert_close(np.asarray(ln.get_ydata()), p[:, j], atol=0.0, rtol=0.0)
        assert ln.get_label() == ["beta=0.1", "beta=10"][j]
    assert save_figure(fig, tmp_path / "belief.pdf").stat().st_size > 0
    with pytest.raises(ValueError, match="rows"):
        plot_belief_over_time(ax, t[:-1], p)
    with pytest.raises(ValueError, match="labels"):
        plot_belief_over_time(ax, t, p, labels=["one"])


def test_error_vs_horizon_one_line_per_method(tmp_path):
    hz = [0.2, 0.4, 0.6, 0.8]
    errors = {
        "PF": [0.05, 0.12, 0.2, 0.31],
        "BF": [0.05, 0.11, 0.19, float("nan")],
        "CV": np.array([0.1, 0.2, 0.3, 0.4]),
    }
    fig, ax = make_figure(figsize=(5, 3))
    lines = plot_error_vs_horizon(ax, hz, errors, xlabel="horizon (s)")
    assert set(lines) == {"PF", "BF", "CV"}
    for name, ln in lines.items():
        np.testing.assert_array_equal(np.asarray(ln.get_ydata()), np.asarray(errors[name], dtype=float))
    assert save_figure(fig, tmp_path / "err.png").stat().st_size > 0
    with pytest.raises(ValueError, match="horizons"):
        plot_error_vs_horizon(ax, hz, {"PF": [1.0, 2.0]})
    with pytest.raises(ValueError, match="inf"):
        plot_error_vs_horizon(ax, hz, {"PF": [1.0, 2.0, float("inf"), 1.0]})
    with pytest.raises(ValueError, match="non-empty"):
        plot_error_vs_horizon(ax, hz, {})
