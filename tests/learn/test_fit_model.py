"""Fitting a human model: habit counts (exact on grid controls), the habit likelihood, the fit's
coordinate ascent (never worse than where it started), and checkpoints that refuse changed content."""

from __future__ import annotations

import math

import pytest
import torch

from navintent_torch import HumanModel, TrajectoryRNG, predict_pf
from navintent_torch.data.synthetic import make_dataset
from navintent_torch.learn.fit_model import (
    FitModelConfig,
    _forecast_better,
    _forecast_score,
    _select_forecast,
    coverage_bin,
    fit_data,
    fit_human_model,
    load_human_model,
    model_control_log_likelihood,
    save_human_model,
)
from navintent_torch.learn.habit import fit_habit, habit_log_likelihood, speed_quantile_edges, transition_counts
from navintent_torch.model.habit import HabitConfig, HabitPrior
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.testing import assert_close
from navintent_torch.utils.checkpoints import CheckpointError


def _track_batch(ctrl_idx, controls, T_extra=0):
    """Padded tensors of one track whose controls are the given grid controls (states at 1 m/s)."""
    T = len(ctrl_idx) + 1
    states = torch.zeros(1, T + T_extra, 4, dtype=torch.float64)
    states[..., 3] = 1.0
    c = torch.zeros(1, T + T_extra - 1, 2, dtype=torch.float64)
    c[0, : T - 1] = controls[torch.tensor(ctrl_idx)]
    mask = torch.zeros(1, T + T_extra, dtype=torch.bool)
    mask[0, :T] = True
    return states, c, mask


def test_transition_counts_on_grid(small_q):
    ctrl = small_q.controls.double()
    s, c, m = _track_batch([3, 3, 17, 3], ctrl, T_extra=2)  # padding must not count
    counts = transition_counts(s, c, m, ctrl, HabitConfig("markov"))
    assert counts.shape == (1, 36, 35)
    marg = counts[0, 35]
    assert float(marg[3]) == 3.0 and float(marg[17]) == 1.0 and float(marg.sum()) == 4.0
    assert float(counts[0, 3, 3]) == 1.0 and float(counts[0, 3, 17]) == 1.0 and float(counts[0, 17, 3]) == 1.0
    assert float(counts[0, :35].sum()) == 3.0  # three transitions
    free = transition_counts(s, c, m, ctrl, HabitConfig("state_free"))
    assert_close(free[0, 0], marg, atol=0)


def test_transition_counts_fractional(small_q):
    ctrl = small_q.controls.double()
    s, c, m = _track_batch([0, 0], ctrl)
    c[0, 1] = 0.5 * (ctrl[0] + ctrl[1])  # halfway between controls 0 and 1 (a = -1 and -0.5)
    counts = transition_counts(s, c, m, ctrl, HabitConfig("markov"))
    assert_close(counts[0, 0, :2], torch.tensor([0.5, 0.5], dtype=torch.float64), atol=1e-12)
    assert float(counts.sum()) == pytest.approx(2.0 + 1.0)  # 2 marginal + 1 transition


def test_speed_bins(small_q):
    ctrl = small_q.controls.double()
    s, c, m = _track_batch([5, 5, 5], ctrl)
    s[0, :, 3] = torch.tensor([0.1, 0.1, 2.0, 2.0])
    counts = transition_counts(s, c, m, ctrl, HabitConfig("state_free", speed_edges=(1.0,)))
    assert float(counts[0, 0, 5]) == 2.0 and float(counts[1, 0, 5]) == 1.0


@pytest.mark.parametrize("em", [0, 2])
def test_a_pooled_chain_counts_every_bin_together(small_q, em):
    """``pool_chain``: each speed bin's previous-control rows hold the transitions of every bin (the
    sum of the per-bin chain's rows), its "no previous control" row only its own bin's controls; the
    prior's rows then the same in every bin. Continuous controls between grid nodes, with and
    without EM (whose responsibilities read the pooled rows)."""
    ctrl = small_q.controls.double()
    g = torch.Generator().manual_seed(3)
    s = torch.zeros(6, 12, 4, dtype=torch.float64)
    s[..., 3] = torch.rand(6, 12, generator=g, dtype=torch.float64) * 2.0
    lo, hi = ctrl.min(0).values, ctrl.max(0).values
    c = lo + (hi - lo) * torch.rand(6, 11, 2, generator=g, dtype=torch.float64)
    m = torch.ones(6, 12, dtype=torch.bool)
    m[2, 7:] = False
    per = HabitConfig("markov", speed_edges=(0.5, 1.2))
    pooled = HabitConfig("markov", speed_edges=(0.5, 1.2), pool_chain=True)
    a = transition_counts(s, c, m, ctrl, per)
    b = transition_counts(s, c, m, ctrl, pooled)
    assert_close(b[:, :35], a[:, :35].sum(0, keepdim=True).expand(3, -1, -1), atol=1e-12, rtol=0)
    assert_close(b[:, 35], a[:, 35], atol=1e-12, rtol=0)
    assert float(a[:, :35].sum()) == pytest.approx(float(b[0, :35].sum()))
    hp = fit_habit(s, c, m, ctrl, pooled, em_iterations=em)
    assert_close(hp.chain_log_table[1, :35], hp.chain_log_table[0, :35], atol=1e-12, rtol=0)
    assert_close(hp.chain_log_table[2, :35], hp.chain_log_table[0, :35], atol=1e-12, rtol=0)
    assert not torch.allclose(hp.chain_log_table[0, 35], hp.chain_log_table[2, 35])
    assert "pool_chain=True" in repr(hp)


def test_speed_quantile_edges_by_hand():
    """Edges at quantiles of the speeds the valid controls were taken at: the speed of the last
    state, a masked state and a control next to a masked or NaN one never count; rounded, at or
    below zero dropped, repeats merged."""
    speeds = torch.tensor(
        [
            [0.0, 0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 9.0],
            [5.0, 5.0, 5.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
        ],
        dtype=torch.float64,
    )
    states = torch.zeros(2, 11, 4, dtype=torch.float64)
    states[..., 3] = speeds
    controls = torch.zeros(2, 10, 2, dtype=torch.float64)
    mask = torch.ones(2, 11, dtype=torch.bool)
    mask[1, 3:] = False  # person 1: only the controls at states 0, 1 (5 m/s) count
    controls[0, 1] = float("nan")  # person 0: the control at state 1 (0 m/s) does not count
    # valid speeds: 0.0, 0.1, ..., 0.8 (9 values, the 9 m/s of the last state never) and 5.0, 5.0
    vals = torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 5.0, 5.0], dtype=torch.float64)
    q = (0.25, 0.5, 0.75)
    want = tuple(
        round(round(float(v) / 0.01) * 0.01, 6) for v in torch.quantile(vals, torch.tensor(q, dtype=torch.float64))
    )
    assert speed_quantile_edges(states, controls, mask, q) == want == (0.25, 0.5, 0.75)
    assert speed_quantile_edges(states, controls, mask, (0.001, 0.5)) == (0.5,)  # 0.001 m/s rounds to 0: dropped
    assert speed_quantile_edges(states, controls, mask, (0.01, 0.5)) == (0.01, 0.5)
    assert speed_quantile_edges(states, controls, mask, (0.9, 0.95)) == (5.0,)  # a repeat merged
    assert speed_quantile_edges(states, controls, mask, (0.5,), resolution=0.2) == (0.4,)
    for bad in ((), (0.5, 0.25), (0.0, 0.5), (0.5, 1.0), (True,), ("0.5",)):
        with pytest.raises(ValueError, match="quantiles"):
            speed_quantile_edges(states, controls, mask, bad)
    with pytest.raises(ValueError, match="resolution"):
        speed_quantile_edges(states, controls, mask, q, resolution=0.0)
    with pytest.raises(ValueError, match="no valid controls"):
        speed_quantile_edges(states, controls, torch.zeros_like(mask), q)
    with pytest.raises(ValueError, match="habit_speed_quantiles"):
        FitModelConfig(habit_speed_quantiles=((0.5, 0.25),))
    assert FitModelConfig(habit_speed_quantiles=()).habit_speed_quantiles == ()


def test_habit_log_likelihood_by_hand(small_q):
    ctrl = small_q.controls.double()
    s, c, m = _track_batch([3, 3, 17], ctrl)
    hp = fit_habit(s, c, m, ctrl, HabitConfig("markov", pseudo_count=1.0))
    got = habit_log_likelihood(hp, s, c, m)
    t = hp.log_table[0]
    expect = (t[35, 3] + t[3, 3] + t[3, 17]) / 3
    assert got == pytest.approx(float(expect), abs=1e-10)
    # a sharper prior fits the same data better
    hp2 = fit_habit(s, c, m, ctrl, HabitConfig("markov", pseudo_count=0.01))
    assert habit_log_likelihood(hp2, s, c, m) > got


def test_em_step_by_hand(small_q):
    """One EM step shares a control (a transition) among its corners (corner pairs) by weight x probability."""
    ctrl = small_q.controls.double()
    s, c, m = _track_batch([0, 3], ctrl)
    c[0, 0] = 0.5 * (ctrl[0] + ctrl[1])  # halfway between controls 0 and 1
    settings = HabitConfig("markov")
    p = torch.full((1, 36, 35), 1 / 35, dtype=torch.float64)
    p[0, 35] = 0.05 / 33
    p[0, 35, 0], p[0, 35, 1] = 0.8, 0.15  # the marginal row: 0 much likelier than 1
    p[0, 0], p[0, 1] = 0.7 / 34, 0.1 / 34
    p[0, 0, 3], p[0, 1, 3] = 0.3, 0.9  # after 1 the next control 3 is three times as likely as after 0
    counts = transition_counts(s, c, m, ctrl, settings, log_table=p.log())
    assert_close(counts[0, 35, :2], torch.tensor([0.8, 0.15], dtype=torch.float64) / 0.95, atol=1e-12)
    assert float(counts[0, 35, 3]) == pytest.approx(1.0)  # an exact grid control keeps its unit count
    assert_close(counts[0, :2, 3], torch.tensor([0.25, 0.75], dtype=torch.float64), atol=1e-12)
    assert float(counts.sum()) == pytest.approx(3.0)  # 2 controls + 1 transition, whatever the table
    with pytest.raises(ValueError, match="log_table must be"):
        transition_counts(s, c, m, ctrl, settings, log_table=p[:, :35].log())


def test_em_step_against_a_loop_over_every_control(small_q):
    """Speed bins, a masked gap and a padded end: the EM step's counts equal an explicit loop over each
    control (4 corners weighted by w p(corner | none)) and each transition (16 corner pairs weighted by
    w_prev w_cur p(cur | prev, speed bin))."""
    from navintent_torch.model.control_grid import control_grid, interpolation_weights

    ctrl = small_q.controls.double()
    omegas, accels = control_grid(ctrl)
    g = torch.Generator().manual_seed(11)
    B, T = 2, 9
    s = torch.zeros(B, T, 4, dtype=torch.float64)
    s[..., 3] = torch.rand(B, T, generator=g, dtype=torch.float64) * 2
    c = torch.stack(
        [
            (torch.rand(B, T - 1, generator=g, dtype=torch.float64) - 0.5) * 3,
            (torch.rand(B, T - 1, generator=g, dtype=torch.float64) - 0.5) * 2,
        ],
        -1,
    )
    m = torch.ones(B, T, dtype=torch.bool)
    m[0, 4] = False  # a gap: controls 3 and 4 of track 0 do not count
    m[1, 7:] = False  # padding
    st = HabitConfig("markov", speed_edges=(0.7, 1.4))
    lt = torch.log_softmax(torch.randn(3, 36, 35, generator=g, dtype=torch.float64) * 2, -1)
    got = transition_counts(s, c, m, ctrl, st, log_table=lt)
    expect = torch.zeros(3, 36, 35, dtype=torch.float64)
    for b in range(B):
        ok = [bool(m[b, t] and m[b, t + 1]) for t in range(T - 1)]
        for t in range(T - 1):
            if not ok[t]:
                continue
            sb = int((s[b, t, 3] >= 0.7).long() + (s[b, t, 3] >= 1.4).long())
            idx, w = interpolation_weights(c[b, t], omegas, accels)
            r = w * lt[sb, 35, idx].exp()
            expect[sb, 35].index_put_((idx,), r / r.sum(), accumulate=True)
            if t > 0 and ok[t - 1]:
                pi, pw = interpolation_weights(c[b, t - 1], omegas, accels)
                pair = pw[:, None] * w[None, :] * lt[sb][pi[:, None], idx[None, :]].exp()
                pair = pair / pair.sum()
                for i in range(4):
                    expect[sb, pi[i]].index_put_((idx,), pair[i], accumulate=True)
    assert_close(got, expect, atol=1e-12)
    with pytest.raises(ValueError, match="normalized"):
        transition_counts(s, c, m, ctrl, st, log_table=lt.exp())  # probabilities, not their logs


def test_em_from_a_uniform_table_is_the_weight_count(small_q):
    ctrl = small_q.controls.double()
    g = torch.Generator().manual_seed(4)
    s = torch.zeros(3, 9, 4, dtype=torch.float64)
    s[..., 3] = torch.rand(3, 9, generator=g, dtype=torch.float64) * 2
    c = torch.stack(
        [
            (torch.rand(3, 8, generator=g, dtype=torch.float64) - 0.5) * 3,
            (torch.rand(3, 8, generator=g, dtype=torch.float64) - 0.5) * 2,
        ],
        -1,
    )
    for st in (HabitConfig("markov", speed_edges=(1.0,)), HabitConfig("state_free")):
        flat = torch.full((st.n_speed_bins, st.n_contexts(35), 35), -math.log(35), dtype=torch.float64)
        assert_close(
            transition_counts(s, c, None, ctrl, st, log_table=flat), transition_counts(s, c, None, ctrl, st), atol=1e-12
        )


@pytest.mark.parametrize("kind", ["state_free", "markov"])
def test_em_never_lowers_the_likelihood(small_q, kind):
    """EM on the interpolated likelihood: each iteration's training likelihood at least the last one's
    (a vanishing pseudo-count and floor, so the MAP step is the ML step)."""
    ctrl = small_q.controls.double()
    g = torch.Generator().manual_seed(5)
    s = torch.zeros(6, 15, 4, dtype=torch.float64)
    s[..., 3] = 1.0
    c = torch.stack(
        [
            torch.randn(6, 14, generator=g, dtype=torch.float64).mul(0.3).clamp(-1.5, 1.5),
            torch.randn(6, 14, generator=g, dtype=torch.float64).mul(0.3).clamp(-1, 1),
        ],
        -1,
    )
    st = HabitConfig(kind, pseudo_count=1e-9, floor=1e-12)
    lls = [habit_log_likelihood(fit_habit(s, c, None, ctrl, st, em_iterations=k), s, c) for k in range(6)]
    assert all(b >= a - 1e-9 for a, b in zip(lls, lls[1:])), lls
    assert lls[-1] > lls[0] + 0.05  # continuous controls between grid nodes: EM sharpens toward the nodes
    with pytest.raises(ValueError, match="em_iterations"):
        fit_habit(s, c, None, ctrl, st, em_iterations=-1)


@pytest.fixture(scope="module")
def tiny_fit(small_table, small_policy):
    people = make_dataset(16, seed=3, policy=small_policy, progress=False)
    tracks = people.to_tracks("synthetic-train")
    cfg = FitModelConfig(
        preset="small",
        targets=("pose",),
        v_maxes=(2.2,),
        motion_fractions=(0.0, 0.6),
        beta_grids=((0.1, 10.0), (0.0, 1.0)),
        walks=(((0.2, 0.2, 0.1), 0.8),),
        habit_speed_edges=((),),
        pseudo_counts=(1.0,),
        habit_persistences=(1.0, 0.5),
        noise_scales=(1.0, 3.0),
        control_jitters=((0.0, 0.0), (0.3, 0.2)),
        tail_fractions=(0.0,),
        em_iterations=1,
        spread_particles=40,
        max_pieces=40,
        horizons=(0.6, 1.2),
        habit_em_iterations=(0, 2),
        cell_jitters=(False, True),
        habit_speed_quantiles=((0.25, 0.5, 0.75),),
        habit_pool_chains=(False, True),
    )
    model = fit_human_model(tracks, tracks, table=small_table, config=cfg, progress=False, log=None)
    return model, tracks, cfg


def test_fit_never_worse_than_its_start(tiny_fit):
    model, _, _ = tiny_fit
    rec = model.info["fit"]
    assert model.name == "fit" and model.policy.habit is not None
    start = next(s for s in rec["steps"] if s["part"] == "start")["val_ll"]
    assert rec["validation"]["control_ll"] >= start - 1e-9
    parts = [s["part"] for s in rec["steps"]]
    for p in ("habit", "goal family", "goal proposals", "beta grid", "start spread", "cell jitter", "control jitter"):
        assert p in parts
    # step 1: every habit candidate at every EM count, the chosen one the best held-out likelihood
    s1 = next(s for s in rec["steps"] if s["part"] == "habit")
    assert {c["em_iterations"] for c in s1["candidates"]} == {0, 2}
    top = max(s1["candidates"], key=lambda c: c["val_ll"])
    assert (top["em_iterations"], top["habit"]) == (s1["em_iterations"], s1["chosen"])
    cell = next(s for s in rec["steps"] if s["part"] == "cell jitter")
    assert {c["value"] for c in cell["candidates"]} == {False, True}
    # step 6: every (habit kind and persistence, beta grid) pair tried by the forecast (coverage band,
    # then NLL), the best kept
    s6 = next(s for s in rec["steps"] if s["part"] == "habit and beta grid by forecast")
    # each kind's best prior with and without the speed bins at the training speeds' quartiles
    sets = [tuple(e) for e in rec["habit_speed_edge_sets"]]
    assert len(sets) == 2 and sets[0] == () and len(sets[1]) >= 1
    assert all(b > a > 0 for a, b in zip(sets[1], sets[1][1:])) and sets[1][0] > 0
    pairs = [
        (
            c["habit"]["kind"],
            tuple(c["habit"]["speed_edges"]),
            c["habit"]["pool_chain"],
            c["habit"]["persistence"],
            tuple(c["betas"]),
        )
        for c in s6["candidates"]
    ]
    assert len(pairs) == len(set(pairs)) and set(pairs) == {
        (k, e, pool, lam, b)
        for k, lam in (("state_free", 1.0), ("markov", 1.0), ("markov", 0.5))
        for e in sets
        for pool in ((False, True) if k == "markov" and e else (False,))
        for b in ((0.1, 10.0), (0.0, 1.0))
    }
    for c in s6["candidates"]:  # each (kind, bins, pooling) group's prior is its best held-out likelihood of step 1
        group = [
            x
            for x in s1["candidates"]
            if x["habit"]["kind"] == c["habit"]["kind"]
            and tuple(x["habit"]["speed_edges"]) == tuple(c["habit"]["speed_edges"])
            and x["habit"]["pool_chain"] == c["habit"]["pool_chain"]
        ]
        top_g = max(group, key=lambda x: x["val_ll"])
        assert c["em_iterations"] == top_g["em_iterations"]
    cfg = tiny_fit[2]
    for c in s6["candidates"]:  # the recorded miss is the worst horizon's distance from the band
        lo, hi = cfg.coverage_band
        assert c["coverage_miss"] == pytest.approx(max(max(0.0, lo - v, v - hi) for v in c["coverage90"].values()))
    best = s6["candidates"][0]  # the candidates in order, each kept where it beats the best so far
    for c in s6["candidates"][1:]:
        w = coverage_bin(min(c["n"], best["n"]), cfg)
        d = c["coverage_miss"] - best["coverage_miss"]
        if d < -w or (abs(d) <= w and c["nll"] < best["nll"] - 1e-6):
            best = c
    for c in s6["candidates"][1:]:  # each pair's own spread; the habit's first context only where it acts
        assert set(c["spread"]) == {"start", "noise", "jitter", "tail", "habit_start", "point", "cell", "bank"}
        assert c["spread"]["bank"] == 0.0  # no measured positions: no bank, so none of its noise
        if c["habit"]["kind"] == "state_free":
            assert c["spread"]["habit_start"] == "tracker"
    assert (best["habit"]["kind"], tuple(best["betas"])) == (
        s6["chosen"]["habit"]["kind"],
        tuple(s6["chosen"]["betas"]),
    )
    assert model.policy.habit.settings == HabitConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in s6["chosen"]["habit"].items()}
    )
    assert tuple(model.config.betas) == tuple(s6["chosen"]["betas"])
    assert rec["chosen"]["habit_em_iterations"] == best["em_iterations"]
    assert model.forecast.cell_jitter == rec["chosen"]["spread"]["cell"]
    # step 7: the point forecast with the lower validation ADE over the path, every other score the same
    s7 = next(s for s in rec["steps"] if s["part"] == "point forecast")
    assert {c["value"] for c in s7["candidates"]} == {"mean", "median"}
    assert s7["chosen"] == min(s7["candidates"], key=lambda c: c["ade_last"])["value"] == model.forecast.point
    a, b = s7["candidates"]
    assert a["nll"] == b["nll"] and a["coverage90"] == b["coverage90"] and a["ade_last"] != b["ade_last"]
    # every coordinate's chosen value is the best it tried
    for s in rec["steps"]:
        if s["part"] in ("goal proposals", "beta grid") and s["candidates"]:
            assert s["val_ll"] >= max(c["val_ll"] for c in s["candidates"]) - 1e-9


def test_the_spread_search_runs_until_a_pass_changes_nothing(tiny_fit):
    """Step 5's coordinate ascent: a pass that changed the spread is followed by another (up to
    spread_passes), so the last pass recorded changed nothing unless the passes ran out."""
    model, _, cfg = tiny_fit
    coords = ("forecast start", "habit's first context", "start spread", "cell jitter", "control jitter", "heavy tail")
    passes: dict = {}
    for st in model.info["fit"]["steps"]:
        for c in coords:
            if st["part"] == c or st["part"].startswith(c + " (pass "):
                k = 1 if st["part"] == c else int(st["part"].rsplit(" ", 1)[1].rstrip(")"))
                passes.setdefault(k, []).append(st["chosen"])
    assert passes and sorted(passes) == list(range(1, len(passes) + 1))
    first = next(s["spread"] for s in model.info["fit"]["steps"] if s["part"] == "spread start")
    starts = [first] + [passes[k][-1] for k in sorted(passes)[:-1]]
    changed = [passes[k][-1] != starts[i] for i, k in enumerate(sorted(passes))]
    assert changed[:-1] == [True] * (len(passes) - 1)  # every pass but the last changed something
    assert not changed[-1] or len(passes) == cfg.spread_passes
    assert any(changed)  # the search moved from its start here (else the test shows nothing)


def test_model_likelihood_counts_controls(tiny_fit, small_policy):
    model, tracks, _ = tiny_fit
    from navintent_torch.data import pad_tracks

    s, c, m, _ = pad_tracks(tracks[:4])
    ll = model_control_log_likelihood(model, s, c, m)
    cm = m[:, :-1] & m[:, 1:]
    assert bool((ll[~cm] == 0).all()) and bool((ll[cm] < 0).all())
    # beta -> 0 with a uniform prior would give log(1/35) per control; the fitted model does better
    assert float(ll[cm].mean()) > math.log(1 / 35)


def test_checkpoint_round_trip(tiny_fit, small_table, tmp_path):
    model, tracks, _ = tiny_fit
    path = save_human_model(tmp_path / "model.pt", model)
    back = load_human_model(path, table=small_table)
    assert back.name == model.name and back.config == model.config and back.forecast == model.forecast
    assert_close(back.policy.habit.log_table, model.policy.habit.log_table.to(back.policy.habit.log_table), atol=1e-12)
    z = tracks[0].states[3:4]
    rng1, rng2 = TrajectoryRNG(torch.tensor([5])), TrajectoryRNG(torch.tensor([5]))
    b1, b2 = model.init(z, rng1), back.init(z, rng2)
    p1 = model.predict(z, b1, 3, generator=2)
    p2 = back.predict(z, b2, 3, generator=2)
    assert_close(p1[3].states, p2[3].states, atol=1e-6)
    # the forecast's start travels with the model
    from dataclasses import replace

    last = HumanModel(model.policy, model.config, replace(model.forecast, start="last_step"), name="fit")
    back = load_human_model(save_human_model(tmp_path / "last.pt", last), table=small_table)
    assert back.forecast.start == "last_step" and back.forecast == last.forecast
    # the noise bank's settings travel with the model (a prior, a window): the same forecast back;
    # a file from before the field loads with the default bank, as it was fitted with
    from navintent_torch.inference.noise_bank import DEFAULT_NOISE_BANK, NoiseBankConfig

    nb = NoiseBankConfig(
        accel_stds=(0.1, 1.0), meas_stds=(0.01, 0.05), window=5, log_prior=(0.0, -1.0, -2.0, -math.inf)
    )
    bm = HumanModel(model.policy, model.config, replace(model.forecast, start="noise_bank", noise_bank=nb), name="fit")
    back = load_human_model(save_human_model(tmp_path / "bank.pt", bm), table=small_table)
    assert back.forecast.noise_bank == nb and back.forecast == bm.forecast
    xy = torch.cumsum(torch.randn(1, 9, 2, generator=torch.Generator().manual_seed(4), dtype=torch.float64) * 0.2, 1)
    zb = torch.tensor([[float(xy[0, -1, 0]), float(xy[0, -1, 1]), 0.0, 1.0]], dtype=z.dtype)
    q1 = bm.predict(zb, bm.init(zb, 3), 2, generator=7, recent_xy=xy.to(z.dtype))
    q2 = back.predict(zb, back.init(zb, 3), 2, generator=7, recent_xy=xy.to(z.dtype))
    bd = HumanModel(model.policy, model.config, replace(bm.forecast, noise_bank=DEFAULT_NOISE_BANK), name="fit")
    q3 = bd.predict(zb, bd.init(zb, 3), 2, generator=7, recent_xy=xy.to(z.dtype))  # the default bank: another start
    assert_close(q1[2].states, q2[2].states, atol=1e-6)
    assert not torch.allclose(q1[2].states[..., :2], q3[2].states[..., :2], atol=1e-3)
    from navintent_torch.learn.model_checkpoints import MODEL_FORMAT, MODEL_VERSION
    from navintent_torch.utils.checkpoints import read_versioned, write_versioned

    raw = read_versioned(tmp_path / "bank.pt", MODEL_FORMAT, MODEL_VERSION, ValueError, "m", remedy="", checksum=True)
    del raw["forecast"]["noise_bank"]
    old = load_human_model(write_versioned(tmp_path / "old.pt", raw), table=small_table)
    assert old.forecast.noise_bank == DEFAULT_NOISE_BANK and old.forecast.start == "noise_bank"
    from navintent_torch import ForecastConfig

    with pytest.raises(ValueError, match="noise_bank"):
        ForecastConfig(noise_bank={"window": 5})
    # a persistent Markov habit travels as its chain and its persistence: the same prior back
    lam = HabitConfig("markov", persistence=0.4)
    counts = torch.rand(1, 36, 35, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 5
    hp = HabitPrior.from_counts(counts, model.policy.q.controls.double(), lam)
    pm = HumanModel(
        BoltzmannPolicy(
            model.policy.q,
            habit=HabitPrior(hp.chain_log_table.to(model.policy.q.controls), model.policy.q.controls, lam),
        ),
        model.config,
        model.forecast,
        name="fit",
    )
    back = load_human_model(save_human_model(tmp_path / "lam.pt", pm), table=small_table)
    assert back.policy.habit.settings == lam
    assert_close(back.policy.habit.log_table.double(), hp.log_table, atol=1e-6)
    assert_close(back.policy.habit.chain_log_table.double(), hp.chain_log_table, atol=1e-6)


def test_checkpoint_refuses_changes(tiny_fit, small_table, tmp_path):
    model, _, _ = tiny_fit
    path = save_human_model(tmp_path / "model.pt", model)
    payload = torch.load(path, weights_only=True)
    # a changed setting without a new checksum
    payload["forecast"]["n_particles"] = 7
    torch.save(payload, tmp_path / "changed.pt")
    with pytest.raises(CheckpointError, match="checksum"):
        load_human_model(tmp_path / "changed.pt", table=small_table)
    # NaN in the habit table with a recomputed checksum
    from navintent_torch.utils.checkpoints import payload_checksum

    payload = torch.load(path, weights_only=True)
    payload["habit"]["log_table"][0, 0, 0] = float("nan")
    payload["sha256"] = payload_checksum(payload)
    torch.save(payload, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match="finite"):
        load_human_model(tmp_path / "nan.pt", table=small_table)
    # another table
    import copy

    other = copy.deepcopy(small_table)
    from dataclasses import replace

    other.settings = replace(small_table.settings, v_max=1.5)
    with pytest.raises(CheckpointError, match="table"):
        load_human_model(path, table=other)
    with pytest.raises(FileNotFoundError):
        load_human_model(tmp_path / "missing.pt", table=small_table)


def test_thesis_model_saves(small_table, tmp_path):
    m = HumanModel.thesis(small_table)
    back = load_human_model(save_human_model(tmp_path / "t.pt", m), table=small_table)
    assert back.policy.habit is None and back.config == m.config and back.name == "thesis"
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    b = back.init(z, 0)
    assert_close(
        predict_pf(back.policy, z, b, 2, generator=1)[2].states,
        predict_pf(m.policy, z, m.init(z, 0), 2, generator=1)[2].states,
        atol=0,
    )


def test_the_habit_is_counted_on_its_own_pieces(small_table, small_policy):
    """habit_fit / habit_val: the habit prior is fitted on those pieces (smoothed whole tracks in
    the benchmark), not on the filter's; here the two differ, and the model's table is the one of
    the habit pieces."""
    from navintent_torch.learn.fit_model import fit_data

    a = make_dataset(8, seed=5, policy=small_policy, progress=False).to_tracks("a")
    b = make_dataset(8, seed=6, policy=small_policy, progress=False, fixed=(10.0, 0.99)).to_tracks("b")
    cfg = FitModelConfig(
        preset="small",
        targets=("pose",),
        v_maxes=(2.2,),
        motion_fractions=(0.0,),
        beta_grids=((0.1, 10.0),),
        walks=(((0.2, 0.2, 0.1), 0.8),),
        habit_kinds=("state_free",),
        habit_speed_edges=((),),
        pseudo_counts=(1.0,),
        noise_scales=(1.0,),
        control_jitters=((0.0, 0.0),),
        tail_fractions=(0.0,),
        em_iterations=0,
        spread_particles=20,
        max_pieces=20,
        horizons=(0.6,),
        starts=("tracker",),
    )
    fit_p, val_p = fit_data(a, a, None, 20, 0), fit_data(a, a, None, 20, 1)
    hab_f, hab_v = fit_data(b, b, None, 20, 0), fit_data(b, b, None, 20, 1)
    m = fit_human_model(
        [],
        table=small_table,
        config=cfg,
        progress=False,
        log=None,
        fit=fit_p,
        val=val_p,
        h=0.2,
        habit_fit=hab_f,
        habit_val=hab_v,
    )
    hs = HabitConfig(kind="state_free", pseudo_count=1.0)
    want = fit_habit(hab_f.states, hab_f.controls, hab_f.mask, small_policy.controls, hs)
    other = fit_habit(fit_p.states, fit_p.controls, fit_p.mask, small_policy.controls, hs)
    assert_close(m.policy.habit.log_table, want.log_table.to(m.policy.habit.log_table.dtype), atol=1e-6)
    assert not torch.allclose(m.policy.habit.log_table, other.log_table.to(m.policy.habit.log_table.dtype), atol=1e-3)
    assert m.info["fit"]["n_habit_pieces"] == [hab_f.n, hab_v.n]


def test_the_bank_process_noise_is_searched_with_the_banks_start(small_table, small_policy):
    """With measured positions and the bank's start, step 5 tries each bank_accel_scale (the others
    kept) and keeps one by the coverage band, then the NLL; the model forecasts with the kept one."""
    from dataclasses import replace as _r

    from navintent_torch.learn.fit_model import _forecast_better, fit_data

    a = make_dataset(10, seed=7, policy=small_policy, progress=False).to_tracks("a")
    cfg = FitModelConfig(
        preset="small",
        targets=("pose",),
        v_maxes=(2.2,),
        motion_fractions=(0.0,),
        beta_grids=((0.1, 10.0),),
        walks=(((0.2, 0.2, 0.1), 0.8),),
        habit_kinds=("state_free",),
        habit_speed_edges=((),),
        pseudo_counts=(1.0,),
        noise_scales=(1.0,),
        control_jitters=((0.0, 0.0),),
        tail_fractions=(0.0,),
        em_iterations=0,
        spread_particles=30,
        max_pieces=20,
        horizons=(0.6, 1.2),
        starts=("noise_bank",),
        bank_accel_scales=(0.0, 3.0),
        spread_passes=1,
        points=("mean",),
    )
    g = torch.Generator().manual_seed(0)

    def measured(p):
        return _r(
            p,
            measured=p.truth[..., :2] + 0.02 * torch.randn(p.truth.shape[:-1] + (2,), generator=g, dtype=p.truth.dtype),
        )

    fit_p, val_p = measured(fit_data(a, a, None, 20, 0)), measured(fit_data(a, a, None, 20, 1))
    m = fit_human_model([], table=small_table, config=cfg, progress=False, log=None, fit=fit_p, val=val_p, h=0.2)
    step = next(s for s in m.info["fit"]["steps"] if s["part"] == "bank's process noise")
    assert [c["value"] for c in step["candidates"]] == [0.0, 3.0]
    c0, c3 = step["candidates"]
    assert c0["nll"] != c3["nll"]  # the noise changes the forecast
    want = 3.0 if _forecast_better(c3, c0, cfg) else 0.0
    assert step["chosen"]["bank"] == want == m.forecast.bank_accel_scale
    assert m.forecast.start == "noise_bank"
    with pytest.raises(ValueError, match="bank_accel_scales"):
        FitModelConfig(bank_accel_scales=(-1.0,))
    with pytest.raises(ValueError, match="bank_accel_scales"):
        FitModelConfig(bank_accel_scales=())


@pytest.mark.parametrize("bad", [(), (1.5,), (-0.1,), (True,), (float("nan"),)])
def test_config_refuses_bad_persistences(bad):
    with pytest.raises(ValueError, match="habit_persistences"):
        FitModelConfig(habit_persistences=bad)


@pytest.mark.parametrize(
    "kw",
    [
        dict(habit_em_iterations=()),
        dict(habit_em_iterations=(-1,)),
        dict(habit_em_iterations=(1.5,)),
        dict(cell_jitters=()),
        dict(cell_jitters=(1,)),
    ],
)
def test_config_refuses_bad_habit_em_and_cell_candidates(kw):
    with pytest.raises(ValueError, match="habit_em_iterations|cell_jitters"):
        FitModelConfig(**kw)


def test_coverage_bin_is_the_larger_of_the_tolerance_and_the_standard_error():
    cfg = FitModelConfig()
    assert coverage_bin(150, cfg) == pytest.approx(math.sqrt(0.09 / 150))  # 0.0245
    assert coverage_bin(800, cfg) == pytest.approx(0.3 / math.sqrt(800))
    assert coverage_bin(10**7, cfg) == cfg.coverage_tolerance  # the SE under the tolerance
    assert coverage_bin(0, cfg) == cfg.coverage_tolerance
    assert coverage_bin(150, FitModelConfig(coverage_se_factor=2.0)) == pytest.approx(2 * math.sqrt(0.09 / 150))
    assert coverage_bin(150, FitModelConfig(coverage_se_factor=0.0)) == cfg.coverage_tolerance


def test_the_forecast_score_counts_its_validation_windows(tiny_fit):
    # pieces of 12 states, each one window of the 8 + 4 protocol: n is their number, the count
    # that coverage_bin's standard error is taken over
    model, tracks, _ = tiny_fit
    p = fit_data(tracks[:6], tracks[:6], episode=12, max_pieces=9, seed=1)
    cfg = FitModelConfig(observed=8, horizons=(0.4, 0.8), spread_particles=20)
    sc = _forecast_score(model, p, cfg, 12, 0)
    assert p.n == 9 and sc["n"] == 9
    assert set(sc["coverage90"]) == {"0.4", "0.8"}


def test_a_coverage_difference_within_the_standard_error_leaves_it_to_the_nll():
    # the case that made the bins: a 0.7 % worse miss at one horizon and an NLL 0.3 nats better
    near = {"coverage_miss": 0.003, "nll": 0.022, "n": 150}
    better_nll = {"coverage_miss": 0.010, "nll": -0.29, "n": 150}
    assert _forecast_better(better_nll, near, FitModelConfig())
    assert not _forecast_better(better_nll, near, FitModelConfig(coverage_se_factor=0.0))  # fixed 0.005 bins
    # a miss beyond a standard error still comes first, whatever the NLL
    far = {"coverage_miss": 0.060, "nll": -5.0, "n": 150}
    assert not _forecast_better(far, near, FitModelConfig())
    assert _forecast_better(near, far, FitModelConfig())
    # the difference counts, not which side of a bin edge each miss falls: 0.0233 and 0.0367 are
    # half a standard error (0.0245) apart (the case that replaced the bins), 0.001 and 0.024 one
    a = {"coverage_miss": 0.0233, "nll": -0.19, "n": 150}
    b = {"coverage_miss": 0.0367, "nll": -0.56, "n": 150}
    assert _forecast_better(b, a, FitModelConfig()) and not _forecast_better(a, b, FitModelConfig())
    c = {"coverage_miss": 0.0010, "nll": 0.5, "n": 150}
    d = {"coverage_miss": 0.0240, "nll": 0.1, "n": 150}
    assert _forecast_better(d, c, FitModelConfig()) and not _forecast_better(c, d, FitModelConfig())
    # the tolerance is the fewer predictions' standard error
    e = {"coverage_miss": 0.0233, "nll": -0.19, "n": 5000}
    assert _forecast_better(b, e, FitModelConfig())
    assert not _forecast_better(dict(b, n=5000), e, FitModelConfig())


@pytest.mark.parametrize("bad", [-0.1, float("inf"), float("nan"), True, "1"])
def test_config_refuses_a_bad_coverage_se_factor(bad):
    with pytest.raises(ValueError, match="coverage_se_factor"):
        FitModelConfig(coverage_se_factor=bad)


def test_config_refuses_an_unknown_start():
    with pytest.raises(ValueError, match="starts"):
        FitModelConfig(starts=("kalman",))
    with pytest.raises(ValueError, match="starts"):
        FitModelConfig(starts=())


def test_ablations_switch_off_one_part_each(tiny_fit, small_table):
    from dataclasses import replace as _r

    from navintent_torch.inference.human_model import HumanModel
    from navintent_torch.learn.fit_model import ablations

    model, _, _ = tiny_fit
    fit = HumanModel(
        model.policy,
        model.config,
        _r(model.forecast, point="median", tail_fraction=0.05, tail_scale=4.0, habit_start="marginal"),
        name="fit",
    )
    thesis = HumanModel.thesis(small_table)
    ab = ablations(fit, thesis)
    assert list(ab) == [
        "fit",
        "no habit prior",
        "no habit persistence",
        "no pass-through goals / preferred speed",
        "no motion proposals",
        "no fitted grids / priors / walk",
        "no calibrated spread",
        "no noise bank",
        "no bank process noise",
        "mean point forecast",
        "thesis",
    ]
    assert ab["no habit prior"].policy.habit is None and ab["no habit prior"].config == fit.config
    assert ab["no pass-through goals / preferred speed"].policy.q.table is thesis.policy.q.table
    assert ab["no motion proposals"].config.proposals == thesis.config.proposals
    g = ab["no fitted grids / priors / walk"].config
    assert (g.betas, g.gammas, g.walk_sigma, g.zeta_threshold) == (
        thesis.config.betas,
        thesis.config.gammas,
        thesis.config.walk_sigma,
        thesis.config.zeta_threshold,
    )
    sp = ab["no calibrated spread"].forecast
    assert (sp.state_noise_scale, sp.control_jitter, sp.tail_fraction, sp.start, sp.habit_start) == (
        1.0,
        (0.0, 0.0),
        0.0,
        "tracker",
        "tracker",
    ) and sp.point == "median"
    pt = ab["mean point forecast"].forecast
    assert pt.point == "mean" and _r(pt, point="median") == fit.forecast
    assert ab["no noise bank"] is fit  # its start is not the bank's
    banked = HumanModel(fit.policy, fit.config, _r(fit.forecast, start="noise_bank"), name="fit")
    nb = ablations(banked, thesis)["no noise bank"]
    assert nb.forecast == _r(banked.forecast, start="last_step") and nb.policy is banked.policy
    assert ablations(banked, thesis)["no bank process noise"] is banked  # it has none
    noisy = HumanModel(fit.policy, fit.config, _r(fit.forecast, start="noise_bank", bank_accel_scale=0.5), name="fit")
    ab2 = ablations(noisy, thesis)
    assert ab2["no bank process noise"].forecast == _r(noisy.forecast, bank_accel_scale=0.0)
    assert ab2["no calibrated spread"].forecast.bank_accel_scale == 0.0
    assert ab2["no noise bank"].forecast.start == "last_step"  # the kicks need the bank's hypotheses: none there
    hab = fit.policy.habit
    if hab.settings.kind == "markov" and hab.settings.persistence < 1.0:
        ch = ab["no habit persistence"].policy.habit
        assert ch.settings == _r(hab.settings, persistence=1.0) and not torch.equal(ch.log_table, hab.log_table)
        assert_close(ch.log_table, hab.chain_log_table, atol=0)
    else:
        assert ab["no habit persistence"] is fit
    # with a persistent Markov habit: its plain chain, the rest kept
    lam = _r(hab.settings, kind="markov", speed_edges=(), persistence=0.5)
    counts = torch.rand(1, 36, 35, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 5
    mk = HabitPrior.from_counts(counts, hab.controls.double(), lam)
    fitp = HumanModel(
        BoltzmannPolicy(fit.policy.q, habit=HabitPrior(mk.chain_log_table.to(hab.log_table), hab.controls, lam)),
        fit.config,
        fit.forecast,
    )
    chain = ablations(fitp, thesis)["no habit persistence"]
    assert chain.policy.habit.settings.persistence == 1.0 and chain.policy.q is fitp.policy.q
    want = HabitPrior.from_counts(counts, hab.controls.double(), _r(lam, persistence=1.0)).log_table
    assert_close(chain.policy.habit.log_table.double(), want, atol=1e-6)
    assert (chain.config, chain.forecast) == (fitp.config, fitp.forecast)
    for k, m in ab.items():  # every other part is the fitted model's
        if k not in ("thesis", "no habit prior", "no habit persistence", "no pass-through goals / preferred speed"):
            assert m.policy is fit.policy


def test_anchored_selection_keeps_the_lowest_nll_near_the_smallest_miss():
    cfg = FitModelConfig()
    a = {"coverage_miss": 0.00, "nll": 3.0, "n": 150}
    b = {"coverage_miss": 0.02, "nll": 2.0, "n": 150}
    c = {"coverage_miss": 0.04, "nll": 1.0, "n": 150}
    # the pairwise rule goes round (b beats a, c beats b, a beats c): a sequential search drifts to c
    assert _forecast_better(b, a, cfg) and _forecast_better(c, b, cfg) and _forecast_better(a, c, cfg)
    # anchored at the smallest miss (0) with the tolerance 0.0245: a and b qualify, b has the lower NLL
    assert _select_forecast([a, b, c], cfg) == 1
    for order in ([c, b, a], [b, c, a], [c, a, b]):  # the same choice in any order
        assert order[_select_forecast(order, cfg)] is b
    # the tolerance is the fewest predictions': with n = 5000 everywhere only a qualifies
    big = [dict(x, n=5000) for x in (a, b, c)]
    assert _select_forecast(big, cfg) == 0
    assert _select_forecast([dict(a, n=5000), b], cfg) == 1
    with pytest.raises(ValueError, match="no candidates"):
        _select_forecast([], cfg)
    with pytest.raises(ValueError, match="coverage_selection"):
        FitModelConfig(coverage_selection="greedy")


def test_an_anchored_fit_chooses_each_coordinate_from_its_candidates(small_table, small_policy):
    people = make_dataset(10, seed=4, policy=small_policy, progress=False)
    tracks = people.to_tracks("synthetic-train")
    cfg = FitModelConfig(
        preset="small",
        targets=("pose",),
        v_maxes=(2.2,),
        motion_fractions=(0.0,),
        beta_grids=((0.1, 10.0), (0.0, 1.0)),
        walks=(((0.2, 0.2, 0.1), 0.8),),
        habit_speed_edges=((),),
        pseudo_counts=(1.0,),
        habit_persistences=(1.0,),
        noise_scales=(0.5, 1.0, 3.0),
        tail_fractions=(0.0, 0.1),
        em_iterations=1,
        spread_particles=30,
        max_pieces=24,
        horizons=(0.6, 1.2),
        coverage_selection="anchored",
        spread_passes=2,
    )
    model = fit_human_model(tracks, tracks, table=small_table, config=cfg, progress=False, log=None)
    rec = model.info["fit"]
    checked = 0
    for st in rec["steps"]:
        if st["part"].startswith(("start spread", "heavy tail")) and st.get("candidates"):
            cands = st["candidates"]
            i = _select_forecast(cands, cfg)
            key = "noise" if st["part"].startswith("start spread") else "tail"
            assert st["chosen"][key] == cands[i]["value"]
            checked += 1
    assert checked >= 2
    s6 = next(s for s in rec["steps"] if s["part"] == "habit and beta grid by forecast")
    best = s6["candidates"][_select_forecast(s6["candidates"], cfg)]
    assert tuple(best["betas"]) == tuple(s6["chosen"]["betas"]) and best["habit"] == s6["chosen"]["habit"]
    assert tuple(model.config.betas) == tuple(s6["chosen"]["betas"])
