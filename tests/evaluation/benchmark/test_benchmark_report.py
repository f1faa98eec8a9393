"""The benchmark's figures: one colour per method in both."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

from matplotlib.axes import Axes  # noqa: E402

from navintent_torch.evaluation.benchmark.report import method_colours, plot_benchmark  # noqa: E402


def _res(methods):
    scenes = {}
    for s in ("eth", "hotel"):
        scenes[s] = {
            "n_windows": 3,
            "methods": {
                m: {"ade": 0.5 + i, "fde": 1.0 + i, "ade_best20": 0.3, "fde_best20": 0.6, "step_error": [0.1, 0.2, 0.3]}
                for i, m in enumerate(methods)
            },
        }
    return {
        "methods": list(methods),
        "scenes": scenes,
        "settings": {"best_of": 20},
        "protocol": {"annotation_step": 0.4},
    }


def test_a_method_has_one_colour_in_both_figures(tmp_path, monkeypatch):
    methods = ["pf", "cv", "cv-bank"]
    seen = {"bar": {}, "plot": {}}
    bar, plot = Axes.bar, Axes.plot

    def rec_bar(self, *a, label=None, color=None, **k):
        seen["bar"].setdefault(label, color)
        return bar(self, *a, label=label, color=color, **k)

    def rec_plot(self, *a, label=None, color=None, **k):
        seen["plot"].setdefault(label, color)
        return plot(self, *a, label=label, color=color, **k)

    monkeypatch.setattr(Axes, "bar", rec_bar)
    monkeypatch.setattr(Axes, "plot", rec_plot)
    files = plot_benchmark(_res(methods), tmp_path)
    assert all((tmp_path / f).is_file() for f in files)
    col = method_colours(methods)
    assert len({tuple(c) for c in col.values()}) == 3  # distinct
    for m in methods:
        assert seen["plot"][m] == col[m]
        assert seen["bar"][f"ours {m}"] == col[m] == seen["bar"][f"ours {m} best-of-20"]
    # a method's colour depends on its place in the run's list only
    assert method_colours(["pf", "cv"])["cv"] == col["cv"]
    many = method_colours([f"m{i}" for i in range(14)])
    assert len({tuple(c) for c in many.values()}) == 14
