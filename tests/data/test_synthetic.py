import math

import pytest
import torch

from navintent_torch.data.synthetic import (
    SYNTH_VERSION,
    SyntheticBatch,
    SyntheticFileError,
    load_synthetic,
    make_dataset,
    random_scenarios,
    save_synthetic,
    simulate,
    synth_command,
)
from navintent_torch.model.dynamics import step
from navintent_torch.model.value import to_goal_frame
from navintent_torch.testing import assert_close


@pytest.fixture(scope="module")
def batch(small_policy):
    starts, goals = random_scenarios(12, torch.Generator().manual_seed(0))
    betas = torch.tensor([10.0, 0.1] * 6)
    gammas = torch.tensor([0.99] * 6 + [0.9] * 6)
    return simulate(small_policy, starts, goals, betas, gammas, t_max=8.0, generator=torch.Generator().manual_seed(1))


def test_batch_shapes_masks_and_padding(batch):
    B, T = len(batch), batch.num_steps
    assert batch.states.shape == (B, T + 1, 4)
    assert batch.control_indices.shape == (B, T) and batch.control_indices.dtype == torch.int64
    assert batch.controls.shape == (B, T, 2)
    assert T == int(batch.lengths.max()) and T <= 40
    t = torch.arange(T)
    assert torch.equal(batch.mask, t[None] < batch.lengths[:, None])
    assert torch.equal(batch.state_mask, torch.arange(T + 1)[None] <= batch.lengths[:, None])
    assert (batch.control_indices[~batch.mask] == -1).all()
    assert (batch.control_indices[batch.mask] >= 0).all()
    assert (batch.controls[~batch.mask] == 0).all()
    assert torch.isfinite(batch.states).all() and torch.isfinite(batch.controls).all()
    # continuous controls are the control set's rows
    assert torch.equal(batch.controls[batch.mask], batch.control_set[batch.control_indices[batch.mask]])
    # after the end, the final state repeats
    last = batch.states[torch.arange(B), batch.lengths]
    pad = ~batch.state_mask
    assert torch.equal(batch.states[pad], last[:, None].expand(B, T + 1, 4)[pad])
    assert_close(batch.times[-1], T * 0.2, atol=1e-6)


def test_states_follow_the_dynamics(batch):
    m = batch.mask
    nxt = step(batch.states[:, :-1], batch.controls, batch.h)
    assert_close(batch.states[:, 1:][m], nxt[m], atol=1e-6, rtol=0)


def test_stops_at_first_arrival(batch, small_policy):
    d = to_goal_frame(batch.states, batch.goals[:, None])[..., :2].norm(dim=-1)  # (B, T+1)
    for b in range(len(batch)):
        L = int(batch.lengths[b])
        # no state before the last one is inside the arrival radius
        assert (d[b, :L] > 0.3).all()
        if batch.arrived[b]:
            assert d[b, L] <= 0.3
        else:
            assert L == 40  # ran out of time (t_max = 8 s)
    # goal-directed people (beta = 10, gamma = 0.99) head for the goal: they halve the distance within 8 s
    d_end = d[torch.arange(len(batch)), batch.lengths]
    assert (d_end[0:6:2] < 0.5 * d[0:6:2, 0]).all()


def test_ball_arrival_uses_the_4d_target(small_policy):
    starts, goals = random_scenarios(8, torch.Generator().manual_seed(5))
    out = simulate(
        small_policy, starts, goals, 10.0, 0.99, t_max=15.0, arrival="ball", generator=torch.Generator().manual_seed(2)
    )
    loc = to_goal_frame(out.states, out.goals[:, None])
    r = loc.norm(dim=-1)
    assert out.arrived.sum() >= 4
    for b in range(8):
        L = int(out.lengths[b])
        assert (r[b, :L] > 0.2).all()
        assert (r[b, L] <= 0.2) == bool(out.arrived[b])


def test_start_at_goal_has_length_zero(small_policy):
    starts = torch.tensor([[1.0, 2.0, 0.3, 0.0], [0.0, 0.0, 0.0, 1.0]])
    goals = torch.tensor([[1.1, 2.0, 0.0], [5.0, 0.0, 0.0]])
    out = simulate(small_policy, starts, goals, 10.0, 0.99, t_max=1.0, generator=0)
    assert out.lengths.tolist() == [0, 5]
    assert out.arrived.tolist() == [True, False]
    assert (out.control_indices[0] == -1).all()


@pytest.mark.parametrize("beta", [10.0, 0.0])
def test_first_control_is_drawn_from_the_policy(small_policy, beta):
    n = 4000
    z = torch.tensor([1.0, -0.5, 0.4, 0.8]).expand(n, 4)
    g = torch.tensor([4.0, 2.0, 1.0]).expand(n, 3)
    out = simulate(small_policy, z, g, beta, 0.99, t_max=0.2, generator=torch.Generator().manual_seed(3))
    counts = torch.bincount(out.control_indices[:, 0], minlength=35).double()
    p = small_policy(z[:1], g[:1], beta, 0.99)[0].exp().double()
    if beta == 0.0:
        assert_close(p, torch.full((35,), 1 / 35.0, dtype=torch.float64), atol=1e-6)
    # every bin within 4.5 binomial standard deviations, and a chi-square far below its tail
    sd = torch.sqrt(n * p * (1 - p)) + 1e-9
    assert ((counts - n * p).abs() <= 4.5 * sd + 1).all()
    keep = n * p > 5
    chi2 = (((counts - n * p) ** 2) / (n * p))[keep].sum()
    assert chi2 < keep.sum() + 6 * math.sqrt(2 * keep.sum())


def test_reproducible_with_a_seed(small_policy):
    starts, goals = random_scenarios(4, torch.Generator().manual_seed(0))
    a = simulate(small_policy, starts, goals, 10.0, 0.99, t_max=2.0, generator=torch.Generator().manual_seed(7))
    b = simulate(small_policy, starts, goals, 10.0, 0.99, t_max=2.0, generator=torch.Generator().manual_seed(7))
    c = simulate(small_policy, starts, goals, 10.0, 0.99, t_max=2.0, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a.control_indices, b.control_indices) and torch.equal(a.states, b.states)
    assert not torch.equal(a.control_indices, c.control_indices)


def test_float64_follows_the_inputs(small_policy):
    starts, goals = random_scenarios(3, 0, dtype=torch.float64)
    out = simulate(small_policy, starts, goals, 10.0, 0.99, t_max=1.0, generator=1)
    assert out.states.dtype == torch.float64 and out.controls.dtype == torch.float64


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(starts=torch.tensor([[0.0, float("nan"), 0.0, 0.0]])), "NaN"),
        (dict(goals=torch.zeros(2, 3)), "same B"),
        (dict(starts=torch.zeros(1, 3)), "shape"),
        (dict(h=0.1), "time step"),
        (dict(betas=-1.0), "betas"),
        (dict(gammas=1.5), "gammas"),
        (dict(betas=torch.ones(3)), "betas"),
        (dict(arrival="near"), "arrival"),
        (dict(t_max=0.0), "t_max"),
    ],
)
def test_bad_simulate_input_raises(small_policy, kwargs, match):
    args = dict(starts=torch.zeros(1, 4), goals=torch.tensor([[5.0, 0.0, 0.0]]), betas=10.0, gammas=0.99)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        simulate(small_policy, **args)


def test_random_scenarios_ranges_and_distances():
    s, g = random_scenarios(500, torch.Generator().manual_seed(4), region=8.0, min_goal_distance=3.0)
    assert s.shape == (500, 4) and g.shape == (500, 3)
    assert (s[:, :2] >= 0).all() and (s[:, :2] <= 8).all() and (g[:, :2] >= 0).all() and (g[:, :2] <= 8).all()
    assert (s[:, 2] >= -math.pi).all() and (s[:, 2] < math.pi).all()
    assert (s[:, 3] >= 0).all() and (s[:, 3] <= 1.5).all()
    assert ((g[:, :2] - s[:, :2]).norm(dim=-1) >= 3.0 - 1e-5).all()
    # roughly uniform: means near the centre, headings cover the circle
    assert_close(s[:, :2].mean(0), [4.0, 4.0], atol=0.4)
    assert_close(s[:, 3].mean(), 0.75, atol=0.1)
    assert (g[:, 2] < -2.5).any() and (g[:, 2] > 2.5).any()
    s2, g2 = random_scenarios(500, torch.Generator().manual_seed(4))
    assert torch.equal(s, s2) and torch.equal(g, g2)
    with pytest.raises(ValueError, match="min_goal_distance"):
        random_scenarios(3, 0, region=2.0, min_goal_distance=3.0)


def test_make_dataset_parameters(small_policy):
    ds = make_dataset(16, seed=3, policy=small_policy, t_max=2.0)
    assert torch.isin(ds.betas, torch.tensor([0.1, 10.0])).all()
    assert torch.isin(ds.gammas, torch.tensor([0.9, 0.99])).all()
    assert len(set(ds.betas.tolist())) == 2 and len(set(ds.gammas.tolist())) == 2  # 16 draws: both appear
    fx = make_dataset(4, seed=3, fixed=(10.0, 0.99), policy=small_policy, t_max=2.0)
    assert (fx.betas == 10.0).all() and (fx.gammas == fx.gammas.new_tensor(0.99)).all()
    again = make_dataset(16, seed=3, policy=small_policy, t_max=2.0)
    assert torch.equal(ds.states, again.states)


def test_save_load_roundtrip(tmp_path, batch):
    p = tmp_path / "sub" / "synth.pt"
    save_synthetic(p, batch, info={"seed": 1})
    back, info = load_synthetic(p, with_info=True)
    assert info == {"seed": 1}
    for k in (
        "states",
        "control_indices",
        "controls",
        "mask",
        "lengths",
        "arrived",
        "goals",
        "betas",
        "gammas",
        "control_set",
    ):
        assert torch.equal(getattr(back, k), getattr(batch, k)), k
    assert back.h == batch.h


def test_bad_files_raise_clear_errors(tmp_path, batch):
    with pytest.raises(FileNotFoundError):
        load_synthetic(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(SyntheticFileError, match="cannot read"):
        load_synthetic(junk)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(SyntheticFileError, match="not a navintent synthetic"):
        load_synthetic(other)
    good = tmp_path / "good.pt"
    save_synthetic(good, batch)
    payload = torch.load(good, weights_only=True)
    payload["version"] = SYNTH_VERSION + 1
    torch.save(payload, tmp_path / "v.pt")
    with pytest.raises(SyntheticFileError, match="version"):
        load_synthetic(tmp_path / "v.pt")
    payload = torch.load(good, weights_only=True)
    payload["lengths"] = payload["lengths"] + 1
    torch.save(payload, tmp_path / "bad_len.pt")
    with pytest.raises(SyntheticFileError, match="inconsistent"):
        load_synthetic(tmp_path / "bad_len.pt")
    payload = torch.load(good, weights_only=True)
    del payload["goals"]
    torch.save(payload, tmp_path / "missing_key.pt")
    with pytest.raises(SyntheticFileError, match="goals"):
        load_synthetic(tmp_path / "missing_key.pt")


def test_index_and_to(batch):
    sub = batch.index([1, 3])
    assert len(sub) == 2 and torch.equal(sub.states, batch.states[[1, 3]])
    one = batch.index(2)
    assert len(one) == 1 and torch.equal(one.goals, batch.goals[2:3])
    d = batch.to(torch.float64)
    assert d.states.dtype == torch.float64 and d.control_indices.dtype == torch.int64
    with pytest.raises(ValueError, match="goals"):
        SyntheticBatch(**{**{k: getattr(batch, k) for k in batch.__dataclass_fields__}, "goals": torch.zeros(2, 3)})


def test_synth_command_writes_and_summarizes(tmp_path, small_table):
    out = tmp_path / "s.pt"
    summary = synth_command(out, n=6, seed=2, table=small_table, progress=False, t_max=3.0)
    data = load_synthetic(out)
    assert summary["n"] == 6 and len(data) == 6
    assert summary["steps"] == data.num_steps
    assert_close(summary["mean_duration_s"], float(data.lengths.double().mean()) * 0.2, atol=1e-9)
    assert sum(summary["counts"].values()) == 6
    assert summary["table_key"] == small_table.settings.key()
