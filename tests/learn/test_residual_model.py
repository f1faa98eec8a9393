"""A value residual on top of a fitted human model: a zero residual is the base model (filter
likelihoods and forecasts to 1e-12 in float64), the fit's objective on the base is the base filter's
own online likelihood, and a residual checkpoint records its base and refuses any other."""

from __future__ import annotations

import copy
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from navintent_torch import HumanModel, TrajectoryRNG
from navintent_torch.data.synthetic import random_scenarios, simulate
from navintent_torch.inference.filter import FilterConfig
from navintent_torch.inference.human_model import ForecastConfig
from navintent_torch.inference.proposals import ProposalConfig
from navintent_torch.learn.fit import FitConfig, fit_residual, fit_residual_command, fit_residual_on_model
from navintent_torch.learn.likelihood import marginal_control_log_likelihood, online_control_log_likelihood
from navintent_torch.learn.model_checkpoints import load_human_model, save_human_model
from navintent_torch.learn.residual import ResidualMLP, ResidualPolicy, load_residual, save_residual
from navintent_torch.learn.residual_model import (
    base_model_record,
    load_residual_model,
    model_fingerprint,
    residual_model,
)
from navintent_torch.learn.windows import filter_windows
from navintent_torch.model.habit import HabitConfig, HabitPrior
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.value import QFunction
from navintent_torch.testing import assert_close
from navintent_torch.utils.checkpoints import CheckpointError, payload_checksum

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def _habit(controls: torch.Tensor, seed: int, kind: str = "markov") -> HabitPrior:
    """A peaked, random habit prior (keeping the previous control is likely), as a fit makes."""
    U = controls.shape[0]
    g = torch.Generator().manual_seed(seed)
    st = HabitConfig(kind, speed_edges=(0.8,))
    counts = torch.rand(st.n_speed_bins, st.n_contexts(U), U, generator=g, dtype=torch.float64) * 3.0
    if kind == "markov":
        counts[:, torch.arange(U), torch.arange(U)] += 20.0
    return HabitPrior.from_counts(counts, controls.double(), st)


FIT_FILTER = FilterConfig(
    n_goals=16,
    betas=(0.0, 1.0),
    beta_prior=(0.3, 0.7),
    gammas=(0.9, 0.99),
    gamma_prior=(0.4, 0.6),
    walk_sigma=(0.3, 0.3, 0.15),
    zeta_threshold=0.7,
    proposals=ProposalConfig(motion_fraction=0.5),
)
"""Filter settings unlike the thesis's in every part a fit chooses (grids, priors, walk, proposals)."""


@pytest.fixture(scope="module")
def q64(small_table):
    return QFunction(copy.deepcopy(small_table).double())


@pytest.fixture(scope="module")
def base(q64):
    """A 'fitted' float64 model: a Markov habit prior with a speed bin, fitted-like filter and spread."""
    pol = BoltzmannPolicy(q64, habit=_habit(q64.controls, 1))
    fc = ForecastConfig(n_particles=40, state_noise_scale=1.7, control_jitter=(0.2, 0.1))
    return HumanModel(pol, FIT_FILTER, fc, name="fit", info={"fit": {"what": "test"}})


@pytest.fixture(scope="module")
def people(base):
    gen = torch.Generator().manual_seed(5)
    starts, goals = random_scenarios(4, gen, region=5.0, min_goal_distance=2.0, dtype=torch.float64)
    return simulate(base.policy, starts, goals, 1.0, 0.99, t_max=2.4, generator=6)


def _random_mlp(seed: int, scale: float = 0.5) -> ResidualMLP:
    m = ResidualMLP(hidden=(8,), seed=seed, dtype=torch.float64)
    g = torch.Generator().manual_seed(seed + 1000)
    with torch.no_grad():
        m.net[-1].weight.copy_(torch.randn(m.net[-1].weight.shape, generator=g, dtype=torch.float64) * scale)
    return m


def _run(model: HumanModel, batch, k: int = 4):
    """The filter along the tracks (with the tracker's spread) and a ``k``-step forecast from the last state."""
    B, T = batch.states.shape[:2]
    rng = TrajectoryRNG(torch.arange(B) + 11)
    std = torch.tensor([0.05, 0.05, 0.2, 0.1], dtype=torch.float64).expand(B, 4)
    belief = model.init(batch.states[:, 0], generator=rng, state_std=std)
    n = int(batch.lengths.min())
    for t in range(n):
        belief = model.update(belief, batch.states[:, t], batch.controls[:, t], generator=rng, state_std=std)
    pred = model.predict(batch.states[:, n], belief, k, generator=rng, state_std=std)
    return belief, pred


def test_zero_residual_on_a_fitted_base_is_the_base(base, people):
    zero = residual_model(base)
    assert isinstance(zero.policy, ResidualPolicy) and zero.policy.habit is base.policy.habit
    assert zero.config == base.config and zero.forecast == base.forecast and zero.name == "fit+residual"
    ba, pa = _run(base, people)
    bb, pb = _run(zero, people)
    assert_close(bb.log_w, ba.log_w, atol=1e-12, rtol=0)
    assert_close(bb.goals, ba.goals, atol=1e-12, rtol=0)
    assert_close(bb.last_control, ba.last_control, atol=0, rtol=0)
    for k in pa:
        assert_close(pb[k].states, pa[k].states, atol=1e-12, rtol=0)
    on_a = online_control_log_likelihood(base.policy, people.states, people.controls, people.state_mask, base.config, 3)
    on_b = online_control_log_likelihood(zero.policy, people.states, people.controls, people.state_mask, base.config, 3)
    assert_close(on_b, on_a, atol=1e-12, rtol=0)
    # the comparison can fail: without the base's habit prior, or with a nonzero residual, it differs
    bare = HumanModel(ResidualPolicy(base.policy.q), base.config, base.forecast)
    assert float((_run(bare, people)[0].log_w - ba.log_w).abs().max()) > 1e-3
    other = residual_model(base, _random_mlp(3))
    assert float((_run(other, people)[0].log_w - ba.log_w).abs().max()) > 1e-3


def test_fit_objective_on_a_base_is_its_filter_likelihood(base, people):
    """The per-step objective of windows of the base filter's belief (short windows, so the habit's
    previous control crosses window boundaries) is the base filter's own online likelihood, and so
    are the fit's epoch-0 losses."""
    tracks = people.to_tracks("sim", heading_std=0.0)
    cfg = base.config
    w = filter_windows(base.policy, tracks, window=4, config=cfg, seed=3)
    assert w.prev_controls is not None and bool(torch.isnan(w.prev_controls[:, 0]).sum() == len(tracks) * 2)
    online = online_control_log_likelihood(
        base.policy, people.states, people.controls, people.state_mask, cfg, generator=3
    )
    n = w.n_controls
    assert_close(marginal_control_log_likelihood(base.policy, w, cfg).sum(), online.sum(), atol=1e-9)
    # in-window previous controls (none at each window's start) are another, lower-scoring number
    inwin = replace(w, prev_controls=None)
    assert abs(float(marginal_control_log_likelihood(base.policy, inwin, cfg).sum() - online.sum())) > 1e-3
    _, hist = fit_residual(
        base.policy,
        w,
        w,
        FitConfig(epochs=2, batch_size=4, filter=cfg, seed=3),
        online_val=(people.states, people.controls, people.state_mask),
        progress=False,
    )
    assert_close(hist["train"][0], -float(online.sum()) / n, atol=1e-9)
    assert_close(hist["val_online"][0], -float(online.sum()) / n, atol=1e-9)
    assert hist["train"][-1] < hist["train"][0]
    # the library function: the base's filter settings replace the config's, the model carries the base
    model, hist2 = fit_residual_on_model(
        base, tracks, tracks, window=4, seed=3, config=FitConfig(epochs=2, batch_size=4), progress=False
    )
    assert_close(hist2["val_online"][0], -float(online.sum()) / n, atol=1e-9)
    assert model.config == base.config and model.forecast == base.forecast
    assert model.info["base_model"]["fingerprint"] == model_fingerprint(base)
    assert model.info["residual_fit"]["base_model"]["fingerprint"] == model_fingerprint(base)
    with pytest.raises(ValueError, match="step"):
        fit_residual_on_model(
            base,
            [replace(t, h=0.4, times=2 * t.times) for t in tracks],
            [replace(t, h=0.4, times=2 * t.times) for t in tracks],
            progress=False,
        )


def test_fingerprint_survives_a_save_and_float32(base, small_table, tmp_path):
    path = save_human_model(tmp_path / "m.pt", base)
    back = load_human_model(path, table=base.policy.q.table)
    assert model_fingerprint(back) == model_fingerprint(base)
    f32 = HumanModel(
        BoltzmannPolicy(
            QFunction(small_table),
            habit=HabitPrior(
                base.policy.habit.chain_log_table.float(), small_table_controls(small_table), base.policy.habit.settings
            ),
        ),
        base.config,
        base.forecast,
    )
    assert model_fingerprint(f32) == model_fingerprint(base)
    # every part the residual is fitted with changes it; the forecast does not
    assert model_fingerprint(
        HumanModel(base.policy, replace(base.config, betas=(0.0, 2.0)), base.forecast)
    ) != model_fingerprint(base)
    assert model_fingerprint(
        HumanModel(BoltzmannPolicy(base.policy.q, _habit(base.policy.controls, 2)), base.config, base.forecast)
    ) != model_fingerprint(base)
    assert model_fingerprint(HumanModel(base.policy, base.config, ForecastConfig())) == model_fingerprint(base)
    # a persistent Markov habit: the same fingerprint in float32, another than the plain chain's
    hab = base.policy.habit
    lam = replace(hab.settings, persistence=0.5)

    def with_habit(table, dtype, settings):
        h = HabitPrior(hab.chain_log_table.to(dtype), small_table_controls(small_table).to(dtype), settings)
        return HumanModel(BoltzmannPolicy(QFunction(table), habit=h), base.config, base.forecast)

    p64 = with_habit(base.policy.q.table, torch.float64, lam)
    assert model_fingerprint(with_habit(small_table, torch.float32, lam)) == model_fingerprint(p64)
    assert model_fingerprint(p64) != model_fingerprint(base)
    # a persistence of 1 is not hashed: fingerprints written before the persistence stay valid
    old = {"kind": "navintent-residual-base", **residual_parts_without_persistence(base)}
    assert payload_checksum(old) == model_fingerprint(base)


def residual_parts_without_persistence(model):
    """The fingerprinted parts as they were before ``HabitConfig.persistence`` existed."""
    from dataclasses import asdict

    from navintent_torch.learn.model_checkpoints import _jsonable
    from navintent_torch.learn.residual_model import _f32

    pol = model.policy
    hs = {k: v for k, v in asdict(pol.habit.settings).items() if k != "persistence"}
    return {
        "table_key": pol.q.table.settings.key(),
        "h": float(pol.q.h),
        "controls": _f32(pol.controls),
        "habit": {"settings": _jsonable(hs), "log_table": _f32(pol.habit.log_table)},
        "filter": _jsonable(asdict(model.config)),
    }


def small_table_controls(table):
    return QFunction(table).controls


@pytest.fixture
def saved(base, tmp_path):
    """A base model's file and a residual fitted on it (as ``fit-residual --base-model`` writes it)."""
    bpath = save_human_model(tmp_path / "base.pt", base)
    rec = base_model_record(base, bpath)
    res = _random_mlp(7)
    q = base.policy.q
    rpath = save_residual(tmp_path / "r.pt", res, q.table, q.h, q.controls, {"seed": 7}, base_model=rec)
    return bpath, rpath, res, rec


def test_residual_on_base_checkpoint_round_trip(saved, base, people):
    bpath, rpath, res, rec = saved
    assert rec["file_sha256"] == torch.load(bpath, weights_only=True)["sha256"]
    assert rec["table_key"] == base.policy.q.table.settings.key() and rec["habit"]["kind"] == "markov"
    _, info = load_residual(rpath)
    assert info["base_model"] == rec  # the record round trip, JSON-clean
    for b in (bpath, base):  # from the file or from the model in memory
        m = load_residual_model(rpath, b, table=base.policy.q.table)
        assert isinstance(m.policy, ResidualPolicy) and m.config == base.config and m.forecast == base.forecast
        assert_close(m.policy.habit.log_table, base.policy.habit.log_table, atol=0, rtol=0)
        assert m.info["base_model"]["fingerprint"] == rec["fingerprint"] and m.info["residual"]["path"] == str(rpath)
        z = people.states[:, 3]
        g = people.states[:, -1, :3][:, None].expand(-1, 5, 3).contiguous()
        prev = people.controls[:, 2]
        want = residual_model(base, res).policy.log_probs_grid(
            z, g, torch.tensor([0.0, 1.0], dtype=torch.float64), torch.tensor([0.9, 0.99], dtype=torch.float64), prev
        )
        got = m.policy.log_probs_grid(
            z, g, torch.tensor([0.0, 1.0], dtype=torch.float64), torch.tensor([0.9, 0.99], dtype=torch.float64), prev
        )
        assert_close(got, want, atol=0, rtol=0)
    # a base with another forecast spread is the same base for the residual (it takes the base's forecast)
    m = load_residual_model(rpath, HumanModel(base.policy, base.config, ForecastConfig()))
    assert m.forecast == ForecastConfig()


def test_residual_refuses_another_base(saved, base, q64, tmp_path):
    bpath, rpath, res, rec = saved
    others = {
        "betas": HumanModel(base.policy, replace(base.config, betas=(0.1, 10.0)), base.forecast),
        "walk": HumanModel(base.policy, replace(base.config, walk_sigma=(0.2, 0.2, 0.1)), base.forecast),
        "proposals": HumanModel(base.policy, replace(base.config, proposals=ProposalConfig()), base.forecast),
        "habit table": HumanModel(BoltzmannPolicy(q64, _habit(q64.controls, 9)), base.config, base.forecast),
        "no habit": HumanModel(BoltzmannPolicy(q64), base.config, base.forecast),
    }
    for why, other in others.items():
        with pytest.raises(CheckpointError, match="another model") as err:
            load_residual_model(rpath, other)
        if why in ("betas", "walk", "proposals"):
            assert "filter" in str(err.value), why
        if why == "no habit":
            assert "habit" in str(err.value)
    # another table (goal family): refused by the table check
    other_table = copy.deepcopy(q64.table)
    other_table.settings = replace(other_table.settings, target="position")
    with pytest.raises(CheckpointError, match="TTR table"):
        load_residual_model(
            rpath, HumanModel(BoltzmannPolicy(QFunction(other_table), base.policy.habit), base.config, base.forecast)
        )
    # the thesis path refuses a residual fitted on a base, and a thesis residual refuses a base
    with pytest.raises(CheckpointError, match="load_residual_model"):
        ResidualPolicy.from_checkpoint(rpath, base.policy.q)
    q = base.policy.q
    thesis_r = save_residual(tmp_path / "thesis.pt", res, q.table, q.h, q.controls, {"seed": 1})
    assert isinstance(ResidualPolicy.from_checkpoint(thesis_r, q), ResidualPolicy)
    with pytest.raises(CheckpointError, match="thesis policy"):
        load_residual_model(thesis_r, base)
    # the record is covered by the checksum; a consistent rewrite with another fingerprint is refused
    p = torch.load(rpath, weights_only=True)
    p["base_model"]["fingerprint"] = "0" * 64
    torch.save(p, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="checksum|changed|corrupt"):
        load_residual_model(tmp_path / "edited.pt", base)
    p["sha256"] = payload_checksum(p)
    torch.save(p, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="another model"):
        load_residual_model(tmp_path / "edited.pt", base)
    del p["base_model"]["fingerprint"]
    p["sha256"] = payload_checksum(p)
    torch.save(p, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="fingerprint"):
        load_residual(tmp_path / "edited.pt")
    with pytest.raises(TypeError, match="TTR policy"):
        residual_model(residual_model(base))
    with pytest.raises(ValueError, match="fingerprint"):
        save_residual(tmp_path / "bad.pt", res, q.table, q.h, q.controls, base_model={"name": "x"})


def test_command_checks_its_base_and_splits(tmp_path):
    with pytest.raises(FileNotFoundError, match="base-model"):
        fit_residual_command("eth-ucy", str(tmp_path), out=str(tmp_path / "r.pt"), base_model=str(tmp_path / "no.pt"))
    with pytest.raises(ValueError, match="splits"):
        fit_residual_command("sfu-store-nav", str(tmp_path), out=str(tmp_path / "r.pt"), splits=True)


@pytest.mark.skipif(not (DATA / "eth_ucy" / "train").is_dir(), reason=f"ETH/UCY splits not found at {DATA}")
def test_command_fits_on_a_base_file_with_the_benchmark_splits(small_table, tmp_path):
    """``fit-residual --base-model FILE --splits --holdout eth`` on real data (tiny): the checkpoint
    records the base file and loads on that base only; the scored scene's files are not read."""
    pol = BoltzmannPolicy(QFunction(small_table, h=0.4), habit=_habit(QFunction(small_table).controls, 4))
    base = HumanModel(pol, replace(FIT_FILTER, n_goals=8), ForecastConfig(n_particles=20), name="fit")
    bpath = save_human_model(tmp_path / "base.pt", base)
    out = tmp_path / "res.pt"
    res = fit_residual_command(
        "eth-ucy",
        str(DATA / "eth_ucy"),
        out=str(out),
        holdout="eth",
        seed=0,
        epochs=1,
        window=20,
        episode=20,
        max_windows=12,
        hidden=(4,),
        progress=False,
        base_model=str(bpath),
        splits=True,
    )
    assert res["base_model"]["file"] == str(bpath) and res["base_model"]["fingerprint"] == model_fingerprint(base)
    assert all("biwi_eth" not in f for f in res["split"]["train_files"] + res["split"]["val_files"])
    assert res["split"]["n_train_windows"] == 12 and res["split"]["n_val_windows"] == 12
    m = load_residual_model(out, bpath, table=small_table)
    assert isinstance(m.policy, ResidualPolicy) and m.policy.habit is not None and m.config == base.config
    with pytest.raises(CheckpointError, match="another model"):
        load_residual_model(out, HumanModel(BoltzmannPolicy(QFunction(small_table, h=0.4)), base.config))
    assert math.isfinite(res["val_online"]) and res["val_online"] <= res["val_online_ttr_only"] + 1e-9
