"""Horizons are whole numbers of the data's step: refused otherwise (with the nearest valid ones),
defaults that follow the step, tables labelled with what was scored; the settings' checks; the
heat maps' titles."""

import math

import pytest
import torch

from navintent_torch.evaluation.harness import EvalConfig, EvalData, _draw_heatmaps, evaluate
from navintent_torch.evaluation.horizons import default_horizons, horizon_steps, parse_horizons


def lines(h, B=2, T=40):
    t = torch.arange(T, dtype=torch.float64) * h
    s = torch.zeros(B, T, 4, dtype=torch.float64)
    s[..., 0] = t
    s[..., 3] = 1.0
    return EvalData(
        s,
        torch.zeros(B, T - 1, 2, dtype=torch.float64),
        s.clone(),
        torch.ones(B, T, dtype=torch.bool),
        h,
        [f"l{b}" for b in range(B)],
        "lines",
    )


def test_horizon_steps_are_whole_numbers_or_an_error():
    assert horizon_steps((0.2, 0.6, 1.2, 4.8), 0.2) == {0.2: 1, 0.6: 3, 1.2: 6, 4.8: 24}  # 0.6 / 0.2 = 2.99999...
    assert horizon_steps((0.4, 1.2, 4.8), 0.4) == {0.4: 1, 1.2: 3, 4.8: 12}
    with pytest.raises(ValueError, match=r"0.5 s .*nearest valid horizons are 0.4 s and 0.6 s"):
        horizon_steps((0.4, 0.5), 0.2)
    with pytest.raises(ValueError, match=r"nearest valid horizons are 0.4 s"):
        horizon_steps((0.2,), 0.4)
    with pytest.raises(ValueError, match="twice"):
        horizon_steps((0.4, 0.4000000001), 0.2)
    for bad in (math.inf, math.nan, -0.2, 0.0):
        with pytest.raises(ValueError, match="positive, finite"):
            horizon_steps((bad,), 0.2)
    with pytest.raises(ValueError):
        horizon_steps((), 0.2)


def test_default_horizons_follow_the_step():
    assert default_horizons(0.2) == (0.2, 0.6, 1.2, 2.4, 4.8)
    assert default_horizons(0.4) == (0.4, 0.8, 1.2, 2.4, 4.8)
    for h in (0.1, 0.25, 0.4, 1.0 / 3.0):
        hs = default_horizons(h)
        steps = horizon_steps(hs, h)  # each is a whole number of steps, none twice
        assert len(set(steps.values())) == len(hs)


def test_parse_horizons():
    assert parse_horizons(None) is None and parse_horizons(" ") is None
    assert parse_horizons("0.2, 0.6") == (0.2, 0.6)
    for bad in ("inf", "nan", "0.2,,0.6", "x", "-1", "0.2,0.2"):
        with pytest.raises(ValueError, match="--horizons"):
            parse_horizons(bad)


def test_evaluate_scores_the_horizons_it_says(small_policy):
    # at h = 0.2 s, 0.4 and 0.5 s used to be two columns of 2 steps each, labelled 0.4 and 0.5
    with pytest.raises(ValueError, match="0.5 s is not a whole number of steps"):
        evaluate(lines(0.2), small_policy, EvalConfig(horizons=(0.4, 0.5), methods=("cv",)), progress=False)
    # the default horizons at h = 0.4 s: five distinct step counts, labelled by what is scored
    from navintent_torch.model.policy import BoltzmannPolicy
    from navintent_torch.model.value import QFunction

    pol4 = BoltzmannPolicy(QFunction(small_policy.q.table, h=0.4))
    res = evaluate(lines(0.4), pol4, EvalConfig(methods=("cv",), warmup=2, stride=4), progress=False)
    assert res["horizon_steps"] == {"0.4": 1, "0.8": 2, "1.2": 3, "2.4": 6, "4.8": 12}
    assert list(res["methods"]["cv"]["fde"]) == res["horizons"]


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(batch_size=0), "batch_size"),
        (dict(batch_size=2.5), "batch_size"),
        (dict(methods=("pf", "pf")), "twice|once"),
        (dict(methods=()), "methods"),
        (dict(horizons=(0.2, math.nan)), "horizons"),
        (dict(horizons=(0.2, 0.2)), "twice"),
        (dict(horizons=()), "horizons"),
        (dict(n_particles=0), "n_particles"),
        (dict(stride=0), "stride"),
        (dict(warmup=-1), "warmup"),
        (dict(heatmap_horizons=(math.inf,)), "heatmap_horizons"),
    ],
)
def test_eval_config_refuses_bad_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        EvalConfig(**kw)


def test_heatmap_panel_titles_do_not_overlap(tmp_path):
    """A long track name is the figure's (wrapped) title, the panels only say the horizon; the
    rendered title boxes of neighbouring panels are apart and inside the figure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401 - the renderer below

    import navintent_torch.utils.plotting as plotting

    figs = []
    real = plotting.save_figure

    def keep(fig, path, dpi=150):
        figs.append(fig)
        return real(fig, path, dpi)

    g = torch.Generator().manual_seed(0)
    obs = torch.cumsum(torch.rand(12, 2, generator=g), 0)
    item = {
        "name": "vicon_hat_3_hat_3_translation.csv:seg001@test",
        "t": 25,
        "h": 0.2,
        "particles": {0.6: obs[-1] + torch.randn(50, 2, generator=g), 1.6: obs[-1] + torch.randn(50, 2, generator=g)},
        "goals": torch.zeros(4, 3),
        "goal_w": torch.ones(4),
        "observed": obs,
        "future": obs[-1] + obs[:5] * 0.1,
    }
    plotting.save_figure = keep
    try:
        paths = _draw_heatmaps([item], tmp_path, "sfu-store-nav")
    finally:
        plotting.save_figure = real
    assert len(paths) == 1 and (tmp_path / "heatmap_sfu-store-nav_0.png").is_file()
    fig = figs[0]
    r = fig.canvas.get_renderer()
    boxes = [ax.title.get_window_extent(r) for ax in fig.axes if ax.get_title()]
    assert len(boxes) == 2
    assert boxes[0].x1 < boxes[1].x0  # side by side, apart
    sup = fig._suptitle.get_window_extent(r)
    W = fig.bbox.width
    assert 0 <= sup.x0 and sup.x1 <= W and all(0 <= b.x0 and b.x1 <= W for b in boxes)
    assert "seg001@test" in fig._suptitle.get_text() and all(
        ax.get_title().endswith("s ahead") for ax in fig.axes if ax.get_title()
    )
