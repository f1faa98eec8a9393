"""Smoke and content tests of experiments/synthetic_inference.py and experiments/fig_beta_paths.py,
at tiny sizes on the small TTR table."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch

from navintent_torch.inference.filter import run_filter
from navintent_torch.inference.rng import TrajectoryRNG
from navintent_torch.model.dynamics import V_MAX, step
from navintent_torch.model.value import to_goal_frame
from navintent_torch.testing import assert_close

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"_exp_{name}", EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


si = _load("synthetic_inference")
fbp = _load("fig_beta_paths")


@pytest.fixture(scope="module")
def si_result(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    res = si.main(
        [
            "--out",
            str(out),
            "--n",
            "8",
            "--preset",
            "small",
            "--de-tracks",
            "2",
            "--stride",
            "20",
            "--t-max",
            "8",
            "--heatmap-particles",
            "200",
            "--bayes-limit-step",
            "1.0",
            "--no-progress",
        ]
    )
    return out, res


def _shares(param: dict):
    for v in param["at"].values():
        yield v["share"]
    yield from param["ever_by"].values()
    yield param["first_exceed_s"]["never_share"]


def test_synthetic_inference_outputs(si_result):
    out, res = si_result
    on_disk = json.loads((out / "synthetic_inference.json").read_text())
    assert set(on_disk) >= {"config", "h", "belief", "de", "figures", "heatmaps", "seconds", "machine"}
    assert on_disk["belief"].keys() == res["belief"].keys()
    for name in ("belief_over_time.png", "heatmaps.png"):
        assert (out / name).stat().st_size > 10_000
    md = (out / "synthetic_inference.md").read_text()
    assert "| PF | 3 |" in md and "| BF | 1 |" in md and "P(true β) > 0.9" in md
    assert len(res["heatmaps"]) == 3


def test_synthetic_inference_belief_numbers_are_consistent(si_result):
    _, res = si_result
    bm = res["belief"]
    groups = [k for k in bm if k != "all"]
    assert len(groups) == 4 and sum(bm[g]["n"] for g in groups) == bm["all"]["n"] == 8
    for _label, m in bm.items():
        assert 0.0 <= m["arrived_share"] <= 1.0
        for par in ("beta", "gamma"):
            p = m[par]
            for s in _shares(p):
                assert s is None or 0.0 <= s <= 1.0
            # "exceeded by t" can only grow with t, and the end value and "ever" agree with never_share
            ever = [p["ever_by"][k] for k in ("1", "2", "3", "5", "end")]
            assert all(a <= b + 1e-12 for a, b in zip(ever, ever[1:]))
            assert p["at"]["end"]["share"] <= p["ever_by"]["end"] + 1e-12
            assert math.isclose(p["first_exceed_s"]["never_share"], 1.0 - p["ever_by"]["end"], abs_tol=1e-12)
            fe = p["first_exceed_s"]
            if fe["n"]:
                assert 0 <= fe["median"] <= res["config"]["t_max_s"] and 0 <= fe["mean"] <= res["config"]["t_max_s"]
            assert 0.0 <= p["mean_p_end"] <= 1.0
            assert p["at"]["1"]["n"] == m["n"]  # nobody arrives within 1 s: goals are >= 3 m away
        g = m["goal_error_m"]
        # before any observation the particles are rings centred on the person: the mean goal is
        # about the start, so its error is about the start-goal distance (3 to 11.3 m)
        assert 2.4 <= g["0"]["median"] <= 11.9
        assert all(v["n"] == 0 or v["mean"] >= 0 for v in g.values())


def test_synthetic_inference_known_goal_reference(si_result):
    _, res = si_result
    kg = res["belief_known_goal"]
    assert kg.keys() == res["belief"].keys()
    for m in kg.values():
        # the only goal hypothesis is the true goal: the mean goal is exactly it at every time (this
        # also checks that each trajectory is compared with its own goal)
        for v in m["goal_error_m"].values():
            assert v["n"] == 0 or (v["mean"] < 1e-5 and v["median"] < 1e-5)
        for par in ("beta", "gamma"):
            assert all(s is None or 0.0 <= s <= 1.0 for s in _shares(m[par]))


def test_bayes_limit_is_the_filter_on_the_simulators_goal_cells(small_policy):
    """The exact posterior under the simulator's prior, against an independent route: the online filter
    with the trajectory's own admissible cells as fixed goal particles (no walk, re-draws or resampling),
    which weights them uniformly, as the prior does."""
    import math as _m

    from navintent_torch.inference.filter import FilterConfig

    batch, _ = si.balanced_dataset(small_policy, 4, seed=1, t_max=4.0, progress=False)
    p_beta, p_gamma, err, smask, lengths, grid, far = si.bayes_limit_curves(
        small_policy, batch, horizon=1.0, step=1.0, n_headings=4, chunk=3, return_grid=True
    )
    n = int(round(1.0 / batch.h))
    assert p_beta.shape == (len(batch), n + 1) and bool((lengths <= n).all())
    assert grid.shape[0] == 8 * 8 * 4 and not bool(far.all())  # some cells lie within 3 m of each start
    cfg = FilterConfig(walk_sigma=(0.0, 0.0, 0.0), zeta_threshold=_m.inf, ess_fraction=0.0)
    for b in range(len(batch)):
        cells = grid[far[b]]
        run = run_filter(
            small_policy,
            batch.states[b : b + 1, : n + 1],
            batch.control_indices[b : b + 1, :n],
            (batch.lengths[b : b + 1] + 1).clamp(max=n + 1),
            config=cfg,
            goal_candidates=cells,
        )
        T1 = int(lengths[b]) + 1
        truth = [
            min(range(len(grid_)), key=lambda i: abs(grid_[i] - float(v)))
            for grid_, v in ((cfg.betas, batch.betas[b]), (cfg.gammas, batch.gammas[b]))
        ]
        assert_close(p_beta[b, :T1], run.beta[0, :T1, truth[0]].double(), atol=1e-5)
        assert_close(p_gamma[b, :T1], run.gamma[0, :T1, truth[1]].double(), atol=1e-5)
        e = (run.mean_goal[0, :T1, :2].double() - batch.goals[b, :2].double()).norm(dim=-1)
        assert_close(err[b, :T1], e, atol=1e-4)
    # before any control it is the prior: P = 1/2 and the mean of the admissible cells
    assert_close(p_beta[:, 0], torch.full((len(batch),), 0.5, dtype=torch.float64))
    m0 = (far.double() @ grid[:, :2].double()) / far.double().sum(1, keepdim=True)
    assert_close(err[:, 0], (m0 - batch.goals[:, :2].double()).norm(dim=-1), atol=1e-5)
    # the prior that does not know the square: flat on a disc around the start, whose mean is the start
    _, _, err_d, _, _, grid_d, disc = si.bayes_limit_curves(
        small_policy, batch, horizon=0.4, step=0.25, n_headings=2, return_grid=True, disc_radius=3.0
    )
    start_to_goal = (batch.states[:, 0, :2] - batch.goals[:, :2]).double().norm(dim=-1)
    assert_close(err_d[:, 0], start_to_goal, atol=1e-6)  # the disc's cells are symmetric about the start
    assert bool(disc.all()) and float(grid_d[:, :2].norm(dim=-1).max()) <= 3.0 and grid_d.shape[0] > 400
    # each person is taken in their own translated frame, which assumes the policy does not depend on
    # where the origin is: check that assumption on the observed states and the disc's cells
    off = torch.tensor([1.3, -0.7], dtype=batch.states.dtype)
    z = batch.states[:, 3]
    cells = grid_d[None, ::7].to(z).expand(len(batch), -1, -1)
    lp = small_policy.log_probs_grid(z, cells, (0.1, 10.0), (0.9, 0.99))
    lp_moved = small_policy.log_probs_grid(
        torch.cat([z[:, :2] + off, z[:, 2:]], -1),
        torch.cat([cells[..., :2] + off, cells[..., 2:]], -1),
        (0.1, 10.0),
        (0.9, 0.99),
    )
    assert_close(lp_moved, lp, atol=1e-4)
    pb_d = si.bayes_limit_curves(small_policy, batch, horizon=1.0, step=1.0, n_headings=4, disc_radius=4.0)[0]
    assert float((pb_d[:, -1] - 0.5).abs().max()) > 0.01  # the controls moved the belief


def test_synthetic_inference_bayes_limit_rows(si_result):
    _, res = si_result
    bl = res["bayes_limit"]
    assert bl.keys() == res["belief"].keys()
    md = si.markdown_summary(res)
    assert "exact posterior under the simulator's own prior" in md and "flat on a 10 m disc" in md
    assert res["bayes_limit_disc"].keys() == bl.keys()
    for m in bl.values():
        assert all(s is None or 0.0 <= s <= 1.0 for s in _shares(m["beta"]))
        assert m["goal_error_m"]["8"]["n"] == 0  # past its 5 s horizon


def test_synthetic_inference_de_table(si_result):
    _, res = si_result
    de = res["de"]["summary"]["all"]
    assert set(de) == {"PF", "BF"}
    for m in ("PF", "BF"):
        assert set(de[m]) == {"k=1", "k=3"}
        # one Euler step moves x, y by h v (cos, sin)(theta), whatever the control: the predicted
        # mean is the true next position, so the error is exactly the (zero) true one-step error
        assert de[m]["k=1"]["x"] < 1e-4 and de[m]["k=1"]["y"] < 1e-4
        assert de[m]["k=3"]["x"] > 1e-3  # after three steps the control matters
        for k in ("k=1", "k=3"):
            e = de[m][k]
            assert 0 <= e["theta"] <= math.pi and 0 <= e["v"] <= V_MAX and e["n"] == res["de"]["n_points"] > 0
    # at one step PF is a Monte Carlo estimate of the BF mean: close in theta and v
    for d in ("theta", "v"):
        assert abs(de["PF"]["k=1"][d] - de["BF"]["k=1"][d]) < 0.05


def test_de_predictions_against_an_independent_one_step_mean(small_policy):
    """Belief alignment (state t, belief after t controls) and target alignment (true state t + k)."""
    batch, group = si.balanced_dataset(small_policy, 4, seed=3, t_max=4.0, progress=False)
    B = len(batch)
    run = run_filter(
        small_policy,
        batch.states,
        batch.control_indices,
        batch.lengths + 1,
        generator=5,
        record=True,
        record_beliefs=True,
    )
    pts = si.de_points(batch, torch.arange(B), stride=4, k_max=1)
    assert pts.shape[0] == sum(len(range(0, int(L), 4)) for L in batch.lengths)
    pred = si.de_predictions(small_policy, batch, run, pts, ks=(1,), n_particles=400, seed=0, progress=False)
    h = small_policy.q.h
    controls = small_policy.controls
    checked = 0
    for i in range(0, pts.shape[0], 3):
        b, t = pts[i].tolist()
        # the filter re-run on this trajectory alone, up to state t (per-trajectory random streams)
        alone = run_filter(
            small_policy,
            batch.states[b : b + 1, : t + 1],
            batch.control_indices[b : b + 1, :t],
            generator=TrajectoryRNG.from_seed(5, B).index([b]),
            record=False,
        )
        bel = alone.belief
        z = batch.states[b : b + 1, t]
        lp = small_policy.log_probs_grid(z, bel.goals, bel.betas, bel.gammas)  # (1, G, Nb, Ng, U)
        pbar = torch.logsumexp(bel.log_w[..., None] + lp, dim=(1, 2, 3)).exp()[0]  # (U,)
        v_next = (z[0, 3] + h * controls[:, 1]).clamp(0.0, V_MAX)
        th_next = z[0, 2] + h * controls[:, 0]
        mean_v = (pbar * v_next).sum()
        mean_th = torch.atan2((pbar * th_next.sin()).sum(), (pbar * th_next.cos()).sum())
        xy_next = z[0, :2] + h * z[0, 3] * torch.stack([z[0, 2].cos(), z[0, 2].sin()])
        want = torch.cat([xy_next, mean_th[None], mean_v[None]])
        got = pred["mean"]["BF"][1][i]
        assert_close(got[[0, 1, 3]], want[[0, 1, 3]], atol=1e-4)
        assert abs(math.remainder(float(got[2] - want[2]), 2 * math.pi)) < 1e-4
        assert_close(pred["true"][1][i], batch.states[b, t + 1])
        err = pred["error"]["BF"][1][i]
        assert_close(err[3], (want[3] - batch.states[b, t + 1, 3]).abs(), atol=1e-4)
        checked += 1
    assert checked >= 3
    # PF at one step: same positions, Monte Carlo speeds
    assert_close(pred["mean"]["PF"][1][:, :2], pred["mean"]["BF"][1][:, :2], atol=1e-4)
    assert (pred["mean"]["PF"][1][:, 3] - pred["mean"]["BF"][1][:, 3]).abs().max() < 0.08


def test_true_marginal_and_concat(small_policy):
    marg = torch.tensor([[[0.2, 0.8], [0.6, 0.4]], [[0.3, 0.7], [0.9, 0.1]]])  # (B=2, T=2, N=2)
    grid = torch.tensor([0.1, 10.0])
    assert_close(si.true_marginal(marg, grid, torch.tensor([10.0, 0.1])), [[0.8, 0.4], [0.3, 0.9]])
    with pytest.raises(ValueError, match="not among the hypotheses"):
        si.true_marginal(marg, grid, torch.tensor([1.0, 0.1]))
    from navintent_torch.data.synthetic import make_dataset

    a = make_dataset(2, seed=0, fixed=(10.0, 0.99), policy=small_policy, t_max=2.0)
    b = make_dataset(1, seed=1, fixed=(0.1, 0.9), policy=small_policy, t_max=4.0)
    c = si.concat_batches([a, b])
    T = max(a.num_steps, b.num_steps)
    assert c.states.shape == (3, T + 1, 4) and c.num_steps == T
    assert torch.equal(c.lengths, torch.cat([a.lengths, b.lengths]))
    assert torch.equal(c.mask, torch.arange(T)[None] < c.lengths[:, None])
    assert (c.control_indices[~c.mask] == -1).all()
    assert_close(c.states[:2, : a.num_steps + 1], a.states)
    assert_close(c.states[:2, -1], a.states[:, -1])  # padding repeats the final state
    assert_close(c.betas, [10.0, 10.0, 0.1])


def test_fig_beta_paths(tmp_path, small_policy):
    fbp.main(["--out", str(tmp_path), "--preset", "small", "--samples", "2", "--t-max", "8", "--no-progress"])
    assert (tmp_path / "fig_beta_paths.png").stat().st_size > 10_000
    on_disk = json.loads((tmp_path / "fig_beta_paths.json").read_text())
    assert set(on_disk["betas"]) == {"0.1", "1", "10", "100"}
    d = on_disk["straight_line_m"]
    assert_close(d, math.hypot(6.0, 5.0), rtol=1e-6)
    opt = on_disk["optimal"]
    assert opt["arrived"]
    # no path beats the straight line (less the 0.3 m arrival radius), nor top speed
    assert opt["path_length_m"] >= d - 0.3 - 1e-4
    assert opt["arrival_time_s"] >= (d - 0.3) / V_MAX
    for v in on_disk["betas"].values():
        assert len(v["path_lengths_m"]) == 2 and 0 <= v["arrival_share"] <= 1
        for arrived, t, L in zip(v["arrived"], v["arrival_times_s"], v["path_lengths_m"]):
            assert (t is not None) == arrived
            if arrived:
                assert L >= d - 0.3 - 1e-4 and t >= (d - 0.3) / V_MAX and t <= 8.0
    assert on_disk["betas"]["100"]["arrival_share"] == 1.0


def test_greedy_path_takes_the_argmax_of_q(small_policy):
    q = small_policy.q
    start = torch.tensor([1.0, 1.0, 0.0, 0.0])
    goal = torch.tensor([7.0, 6.0, 1.5708])
    path, arrived = fbp.greedy_path(q, start, goal, t_max=8.0)
    assert arrived and path.shape[0] >= 2
    qv = q(path[:-1], goal.expand(path.shape[0] - 1, 3), 0.99)  # (T, U)
    best = q.controls[qv.argmax(-1)]
    assert_close(path[1:], step(path[:-1], best, q.h))
    dist = to_goal_frame(path, goal.expand(path.shape[0], 3))[:, :2].norm(dim=-1)
    assert dist[-1] <= 0.3 and (dist[:-1] > 0.3).all()
    L = fbp.path_lengths(path[None], torch.tensor([path.shape[0] - 1]))
    assert_close(L, (path[1:, :2] - path[:-1, :2]).norm(dim=-1).sum()[None])
