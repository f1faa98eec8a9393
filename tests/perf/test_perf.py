"""The performance benchmark (``navintent perf``) and the fast paths it measures.

The benchmark itself is not timed here: one ``--quick`` run (tiny sizes, small
table) checks that the JSON holds every figure of issue 7 and that the
figures are consistent with each other. The fast paths (the look-up without
autograd, the goal-frame successors, the folded discounted cost) are checked
against the plain formulations they replace.
"""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

from navintent_torch import perf
from navintent_torch.cli.perf import _cmd_perf, main_from_args
from navintent_torch.model.dynamics import default_controls, step
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.value import QFunction, discounted_cost, to_goal_frame
from navintent_torch.perf.workload import _percentile
from navintent_torch.testing import assert_close


def _cli_has_perf() -> bool:
    from navintent_torch import cli

    sub = next(a for a in cli.build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    return "perf" in sub.choices


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory, small_table):
    """One ``navintent perf --quick`` run: through the CLI when ``perf`` is registered there."""
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    argv = ["perf", "--quick", "--quiet", "--threads", "1", "--out", str(out)]
    if _cli_has_perf():
        from navintent_torch.cli import main

        code = main(argv)
    else:
        code = main_from_args(argv)
    assert code == 0
    return out, json.loads(out.read_text())


# -- the JSON -------------------------------------------------------------------------
def test_update_figures_for_every_batch_size(quick_run):
    _, r = quick_run
    assert set(r["update"]) == {str(b) for b in perf.QUICK.batch_sizes}
    for B, f in r["update"].items():
        for key in ("batched_steps_per_s", "reference_steps_per_s", "speedup"):
            assert math.isfinite(f[key]) and f[key] > 0, (B, key)
        # the speedup is the median of the measured per-step ratios (interleaved timings), and the
        # throughput is B over the median step time
        n = f["reference_trajectories_timed"]
        ratios = [(int(B) / b) / (n / r) for b, r in zip(f["batched_step_ms_each"], f["reference_loop_ms_each"])]
        assert len(ratios) == perf.QUICK.repeats
        assert f["speedup"] == pytest.approx(float(np.median(ratios)), rel=1e-9)
        assert f["batched_step_ms"] == pytest.approx(float(np.median(f["batched_step_ms_each"])), rel=1e-9)
        assert f["batched_steps_per_s"] == pytest.approx(int(B) / (1e-3 * f["batched_step_ms"]), rel=1e-9)
        assert f["reference_trajectories_timed"] == min(int(B), perf.QUICK.reference_trajectories)
        assert f["lookups_per_update"] == int(B) * perf.QUICK.n_goals * 35


def test_reference_path_does_the_same_work(quick_run):
    """The B = 1 loop reproduces the batched beliefs (per-trajectory random streams)."""
    _, r = quick_run
    for f in r["update"].values():
        assert f["reference_max_abs_diff"] < 1e-5


def test_latency_bf_memory_and_lookup_figures(quick_run):
    _, r = quick_run
    lat = r["latency_ms"]
    assert 0 < lat["min"] <= lat["median"] <= lat["p95"] <= lat["max"]
    assert lat["calls"] == perf.QUICK.latency_repeats
    assert lat["horizon_steps"] == 15 and lat["particles"] == perf.QUICK.latency_particles
    core = r["latency_per_core_ms"]
    assert 0 < core["min"] <= core["median"] <= core["p95"] <= core["max"] and core["threads"] == 1
    assert r["targets"]["latency_median_ms"]["value"] == core["median"]
    rt = r["people_realtime"]
    assert rt["one_at_a_time"] == pytest.approx(0.2 / (1e-3 * lat["median"]), rel=1e-9)
    assert rt["per_core_one_at_a_time"] == pytest.approx(0.2 / (1e-3 * core["median"]), rel=1e-9)
    together = r["latency_people_ms"]
    assert set(together) == {str(p) for p in perf.QUICK.latency_people if p > 1}
    for P, v in together.items():
        assert rt[f"batched_{P}"] == pytest.approx(int(P) * 0.2 / (1e-3 * v["median"]), rel=1e-9)
    assert rt["per_process"] == max(v for k, v in rt.items() if k == "one_at_a_time" or k.startswith("batched_"))
    assert set(r["bf_ms"]) == {"1", "2", "3"} and all(v > 0 for v in r["bf_ms"].values())
    assert r["peak_memory_batch"] == perf.QUICK.memory_batch
    # the child's peak covers its own memory before the updates, and torch alone takes tens of MB
    assert r["peak_memory_mb"] >= r["memory"]["before_updates_mb"] > 20
    lk = r["lookup"]
    assert lk["lookups"] == perf.QUICK.lookup_batch * perf.QUICK.n_goals * 35
    per_step = [a / u for a, u in zip(lk["alone_ms_each"], lk["update_ms_each"])]
    assert r["lookup_ratio"] == pytest.approx(float(np.median(per_step)), rel=1e-9)
    assert lk["alone_per_s"] == pytest.approx(lk["lookups"] / (1e-3 * float(np.median(lk["alone_ms_each"]))), rel=1e-9)
    assert r["lookup_ratio"] > 0
    assert lk["ttr_next_per_s"] > 0 and lk["ttr_next_share_of_update"] > 0


def test_machine_scaling_targets_and_plot(quick_run):
    out, r = quick_run
    m = r["machine"]
    assert m["cpu_count"] >= 1 and m["cores_available"] >= 1
    assert m["lookup_backend"] in ("fused C++ kernel (navintent_torch.kernels)", "grid_sample")
    assert m["torch"] == torch.__version__ and m["threads"] == 1
    assert "loadavg_start" in m and "loadavg_end" in m
    sc = r["scaling"]
    assert sc["batch"]["values"] == list(perf.QUICK.batch_sizes)
    assert sc["goals"]["values"] == list(perf.QUICK.scaling_goals)
    assert sc["particles"]["values"] == list(perf.QUICK.scaling_particles)
    for part in sc.values():
        assert len(part["ms"]) == len(part["values"]) and all(v > 0 for v in part["ms"])
    assert set(r["targets"]) == set(perf.TARGETS)
    assert r["targets"]["speedup_at_1024"]["met"] is None  # no B = 1024 in a quick run
    assert r["targets"]["lookup_ratio"]["met"] == (r["lookup_ratio"] >= 0.5)
    png = out.with_name(r["plot"])
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert r["profile_top_ops"]["ops"] and r["settings"]["quick"] is True
    text = perf.summary(r)
    assert f"{r['lookup_ratio']:.2f}" in text


def test_online_figures(quick_run):
    """The streaming predictor's section: latency at 2 threads (where there are 2 cores) and at 1,
    with the reference beside it, and memory sampled over the stream."""
    _, r = quick_run
    on = r["online"]
    q = perf.QUICK
    assert on["people"] == q.online_people and on["particles"] == q.online_particles
    assert on["horizons_s"][-1] == pytest.approx(q.horizon_s)
    assert "1" in on["latency"] and ("2" in on["latency"]) == (r["machine"]["cores_available"] >= 2)
    for th, v in on["latency"].items():
        assert v["threads"] == int(th) and v["frames"] == q.online_frames
        assert 0 < v["min_ms"] <= v["median_ms"] <= v["p95_ms"] <= v["max_ms"]
        assert v["median_ms"] == pytest.approx(float(np.median(v["frame_ms_each"])), rel=1e-9)
        assert v["people"]["min"] == v["people"]["max"] == q.online_people  # everyone in view every frame
        assert v["reference_median_ms"] > 0 and v["overhead"] > 0
    mem = on["memory"]
    assert mem["simulated_s"] == q.online_memory_s
    assert len(mem["samples"]) == int(q.online_memory_s / q.online_memory_sample_s) + 1
    assert mem["people_seen"] > mem["present_max"] >= 1  # people came and went
    assert all(x["capacity"] >= x["present"] for x in mem["samples"])
    assert mem["rss_growth_mb"] == pytest.approx(mem["samples"][-1]["rss_mb"] - mem["rss_base_mb"])
    assert r["targets"]["online_median_ms"]["met"] is None  # not 50 people in a quick run
    assert "Streaming predictor" in perf.summary(r)


def test_cli_registration():
    if not _cli_has_perf():
        pytest.skip("perf is not registered in navintent_torch.cli yet")
    from navintent_torch.cli import build_parser

    args = build_parser().parse_args(["perf", "--quick", "--out", "x.json"])
    assert args.func is _cmd_perf and args.quick


# -- helpers and bad input --------------------------------------------------------------
@pytest.mark.parametrize("q", [0.0, 0.5, 0.95, 1.0])
def test_percentile_matches_numpy(q):
    xs = [3.0, 1.0, 4.0, 1.5, 9.0, 2.6, 5.3]
    assert _percentile(xs, q) == pytest.approx(float(np.percentile(xs, 100 * q)))


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"batch_sizes": ()}, "batch_sizes"),
        ({"n_goals": 0}, "n_goals"),
        ({"warmup": -1}, "warmup"),
        ({"lookup_batch": 3}, "lookup_batch"),
        ({"horizon_s": 0.0}, "horizon_s"),
        ({"latency_people": (2, 4)}, "include 1"),
    ],
)
def test_bad_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        perf.PerfConfig(**kw)


def test_bad_output_preset_threads(tmp_path):
    with pytest.raises(ValueError, match="json"):
        perf.run_perf(tmp_path / "out.txt", quick=True)
    with pytest.raises(ValueError, match="preset"):
        perf.run_perf(tmp_path / "out.json", quick=True, preset="huge")
    with pytest.raises(ValueError, match="threads"):
        perf.run_perf(tmp_path / "out.json", quick=True, threads=0)


# -- the fast paths compute the plain numbers ----------------------------------------------
def _states(n, gen, dtype=torch.float64, spread=10.0):
    return torch.stack(
        [
            (torch.rand(n, generator=gen) * 2 - 1) * spread,
            (torch.rand(n, generator=gen) * 2 - 1) * spread,
            (torch.rand(n, generator=gen) * 2 - 1) * 7.0,
            torch.rand(n, generator=gen) * 3.0 - 0.4,
        ],
        -1,
    ).to(dtype)


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-10), (torch.float32, 5e-5)])
def test_fast_lookup_matches_differentiable_lookup(small_table, dtype, atol):
    """Inside and outside the grid, on the target ball, headings of any winding, speeds out of range."""
    table = copy.deepcopy(small_table).to(dtype)
    gen = torch.Generator().manual_seed(3)
    z = _states(3000, gen, dtype)
    z[:200] *= 0.02  # on or near the target ball
    with torch.no_grad():
        fast = table(z)
    plain = table(z.clone().requires_grad_(True))  # autograd path: the original formulation
    assert (fast == 0).sum() > 0 and bool(((fast == 0) == (plain == 0)).all())
    assert_close(fast, plain.detach(), atol=atol)


@pytest.mark.parametrize(
    "shapes",
    [
        ((6, 5, 1), (6, 5, 1), (6, 5, 35), (6, 1, 35)),  # as in QFunction.ttr_next
        ((6, 5, 35), (6, 1, 1), (6, 1, 35), (1, 5, 1)),
        ((1, 35), (4, 1), (4, 1), (1,)),
    ],
)
def test_structured_lookup_equals_stacked_states(small_table, shapes):
    """Components of smaller, broadcast shapes give the numbers of the full states."""
    table = copy.deepcopy(small_table).double()
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(shapes[0], generator=gen, dtype=torch.float64) * 6
    y = torch.randn(shapes[1], generator=gen, dtype=torch.float64) * 6
    th = torch.randn(shapes[2], generator=gen, dtype=torch.float64) * 4
    v = torch.rand(shapes[3], generator=gen, dtype=torch.float64) * 2.6 - 0.2
    full = torch.stack(torch.broadcast_tensors(x, y, th, v), -1)
    with torch.no_grad():
        assert_close(table.lookup(x, y, th, v), table(full), atol=1e-12)


def test_structured_lookup_on_the_target_ball(small_table):
    """The factored shapes of QFunction.ttr_next (position per goal, heading per turn rate, speed
    per acceleration) with points on and near the target ball: zeros exactly where the stacked
    states have them."""
    table = copy.deepcopy(small_table).double()
    gen = torch.Generator().manual_seed(6)
    x = torch.randn(8, 5, 1, 1, generator=gen, dtype=torch.float64) * 0.12
    y = torch.randn(8, 5, 1, 1, generator=gen, dtype=torch.float64) * 0.12
    th = torch.randn(8, 5, 1, 1, generator=gen, dtype=torch.float64) * 0.1 + torch.linspace(-0.3, 0.3, 7)[:, None]
    v = (torch.rand(8, 1, 1, 1, generator=gen, dtype=torch.float64) * 0.2 + torch.linspace(-0.2, 0.2, 5)).clamp(min=0)
    full = torch.stack(torch.broadcast_tensors(x, y, th, v), -1)
    with torch.no_grad():
        got = table.lookup(x, y, th, v)
    expect = table(full.requires_grad_(True)).detach()  # the plain (autograd) formulation
    assert got.shape == (8, 5, 7, 5) and 0 < int((expect == 0).sum()) < expect.numel()
    assert torch.equal(got == 0, expect == 0)
    assert_close(got, expect, atol=1e-12)


def test_lookup_independent_of_threads(small_table):
    """Splitting the samples over threads does not change a single number."""
    gen = torch.Generator().manual_seed(5)
    z = _states(40000, gen, torch.float32)
    old = torch.get_num_threads()
    try:
        with torch.no_grad():
            torch.set_num_threads(1)
            one = small_table(z)
            torch.set_num_threads(2)
            two = small_table(z)
    finally:
        torch.set_num_threads(old)
    assert torch.equal(one, two)


def test_lookup_follows_in_place_changes_of_the_values(small_table):
    """The cached two-channel volume is rebuilt when the table's values change."""
    table = copy.deepcopy(small_table).double()
    z = torch.tensor([[-3.0, 0.7, 0.3, 0.9], [2.0, -1.5, 2.0, 1.2]], dtype=torch.float64)
    with torch.no_grad():
        before = table(z)
        table.values.mul_(2.0)  # interpolation is linear in the values; no extra terms inside the grid
        assert_close(table(z), 2.0 * before, atol=1e-12)


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-10), (torch.float32, 2e-5)])
def test_ttr_next_equals_goal_frame_of_the_successors(small_table, dtype, atol):
    """Stepping in the goal frame = the goal frame of the world-frame step (rigid-motion invariance)."""
    table = copy.deepcopy(small_table).to(dtype)
    q = QFunction(table)
    gen = torch.Generator().manual_seed(6)
    B, G = 7, 9
    states = torch.cat(
        [
            torch.randn(B, 2, generator=gen) * 4,
            torch.rand(B, 1, generator=gen) * 6.28 - 3.14,
            torch.rand(B, 1, generator=gen) * 2.2,
        ],
        -1,
    ).to(dtype)
    states[0, 3] = 0.0  # braking at rest and accelerating at top speed: the speed clip
    states[1, 3] = 2.2
    goals = torch.cat(
        [torch.randn(B, G, 2, generator=gen) * 6, torch.rand(B, G, 1, generator=gen) * 6.28 - 3.14], -1
    ).to(dtype)
    with torch.no_grad():
        fast = q.ttr_next(states[:, None], goals)
        nxt = step(states[:, None, None, :], default_controls(dtype), q.h)  # (B, 1, U, 4) world frame
        plain = table(to_goal_frame(nxt, goals.unsqueeze(-2)))
    assert fast.shape == (B, G, 35)
    assert_close(fast, plain, atol=atol)


def test_folded_discounted_cost_in_the_policy_grid(small_table):
    """``log_probs_from_ttr`` (factors folded per beta, gamma) equals softmax(beta * discounted_cost)."""
    pol = BoltzmannPolicy(QFunction(copy.deepcopy(small_table).double()))
    gen = torch.Generator().manual_seed(7)
    ttr = torch.rand(4, 3, 35, generator=gen, dtype=torch.float64) * 12
    betas = torch.tensor([0.1, 1.0, 10.0], dtype=torch.float64)
    for gammas in (torch.tensor([0.5, 0.9, 0.99], dtype=torch.float64), torch.tensor([0.9, 1.0], dtype=torch.float64)):
        qv = discounted_cost(ttr.unsqueeze(-2), gammas[:, None], pol.q.h)
        expect = torch.log_softmax(betas[:, None, None] * qv.unsqueeze(-3), -1)
        assert_close(pol.log_probs_from_ttr(ttr, betas, gammas), expect, atol=1e-10)


def test_a_fitted_model_is_what_the_bench_runs(tmp_path, small_table):
    """--model: the bench runs the model's policy (its habit prior) and grids, and records it; the
    peak-memory child rebuilds the same policy."""
    from navintent_torch import FilterConfig, ForecastConfig, HumanModel
    from navintent_torch.data.synthetic import make_dataset
    from navintent_torch.learn.habit import fit_habit
    from navintent_torch.model.habit import HabitConfig

    pol = BoltzmannPolicy(QFunction(small_table))
    people = make_dataset(6, seed=2, policy=pol, progress=False)
    hs = HabitConfig(kind="markov", pseudo_count=1.0)
    hp = fit_habit(people.states, people.controls, None, pol.controls, hs)
    model = HumanModel(BoltzmannPolicy(pol.q, habit=hp), FilterConfig(betas=(0.0, 1.0)), ForecastConfig(), name="fit")
    res = perf.run_perf(tmp_path / "b.json", quick=True, progress=False, threads=1, model=model)
    rec = res["settings"]["model"]
    assert rec["name"] == "fit" and rec["habit"] == "markov" and rec["betas"] == [0.0, 1.0]
    assert res["memory"]["peak_memory_mb"] > 0 and res["online"]
    with pytest.raises(FileNotFoundError, match="no such file"):
        perf.run_perf(tmp_path / "c.json", quick=True, progress=False, model=str(tmp_path / "none.pt"))
