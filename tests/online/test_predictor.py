"""OnlinePredictor: the streaming path gives the batch evaluation's beliefs and forecasts (synthetic
samples and an ETH/UCY cut), faults leave the other people alone, a restart from state_dict gives
the same forecasts, and memory is bounded by the people present.

"The batch evaluation" here: the loaders' causal tracks (tracks_from_samples / load_paired with
causal=True) of the same detections, run_filter over them with per-track TrajectoryRNG streams
(seed person_seed(seed, id, birth tick)), and at every state k the model's forecast from that state
and belief with TrajectoryRNG(forecast_seed(...), counter=k * FORECAST_COUNTER_STRIDE) and the
harness's start noise (0.05 m, the track's heading_std, 0.1 m/s).
"""

from __future__ import annotations

import copy
import io
import math
from dataclasses import fields, replace

import numpy as np
import pytest
import torch

from navintent_torch import Belief, HumanModel, OnlineConfig, OnlinePredictor, TrajectoryRNG, run_filter
from navintent_torch.data.smoothing import TrackConfig, tracks_from_samples
from navintent_torch.inference.human_model import ForecastConfig
from navintent_torch.inference.proposals import ProposalConfig
from navintent_torch.inference.rng import FORECAST_COUNTER_STRIDE, forecast_seed, person_seed
from navintent_torch.online import synthetic_crowd
from navintent_torch.utils.paths import default_data_dir


def _model(small_table, h=0.2, M=24, dtype=torch.float64, extended=False):
    """The thesis model with fewer goal particles (and forecast particles): the tests are about the
    streaming layer, not the sizes. ``extended``: with motion proposals (they use the tracker's
    heading uncertainty), control and cell jitter and a heavy-tailed start (more random draws)."""
    base = HumanModel.thesis(small_table, h=h)
    cfg = replace(base.config, n_goals=12)
    fc = ForecastConfig(n_particles=M)
    if extended:
        cfg = replace(cfg, proposals=ProposalConfig(motion_fraction=0.5))
        fc = ForecastConfig(
            n_particles=M, control_jitter=(0.2, 0.1), tail_fraction=0.1, tail_scale=3.0, cell_jitter=True
        )
    m = HumanModel(base.policy, cfg, fc, name="test")
    return copy.deepcopy(m).to(dtype)


@pytest.fixture(scope="module")
def model_h04(small_table):
    return _model(small_table, h=0.4, extended=True)


@pytest.fixture(scope="module")
def model_h02(small_table):
    return _model(small_table, h=0.2)


# -- the batch path ---------------------------------------------------------------------------
def _stream(predictor, frames):
    """Feed frames; after every tick record each person's belief and forecast by (id, birth, k)."""
    seen = {}
    for t, ids, xy in frames:
        tick = predictor.last_tick
        predictor.observe(t, ids, xy)
        if predictor.flush() or predictor.last_tick != tick:
            fc = predictor.predict()
            bel = predictor.belief()
            for i, pid in enumerate(fc.ids):
                info = predictor.person(pid)
                seen[(pid, info["birth_tick"], info["steps"] - 1)] = (bel.index([i]), fc[pid], info)
    return seen


def _compare_with_batch(model, tracks, seen, predictor, ids_of, atol, raw=None):
    """Beliefs and forecasts of every state of every track against run_filter + model.predict
    (``raw``: ``{(id, time): xy}`` the detections, for a model starting from the noise bank over the
    last measured positions, as the harness passes them)."""
    h = model.h
    seeds, births = [], []
    for tr in tracks:
        birth = round((float(tr.times[0]) - predictor.t_origin) / h)
        births.append(birth)
        seeds.append(person_seed(predictor.config.seed, ids_of(tr), birth))
    from navintent_torch.data import pad_tracks

    states, controls, mask, lengths = pad_tracks(tracks)
    sd = torch.zeros_like(states)  # the harness's (EvalData.from_tracks) standard deviations
    sd[..., :2], sd[..., 3] = 0.05, 0.1
    for b, tr in enumerate(tracks):
        sd[b, : len(tr), 2] = tr.heading_std
        sd[b, len(tr) :, 2] = tr.heading_std[-1]
    # the harness's loop: init at the first state, then one update per step, per-track streams
    gen = TrajectoryRNG(torch.tensor(seeds))
    beliefs = [model.init(states[:, 0], generator=gen, state_std=sd[:, 0])]
    for t in range(1, states.shape[1]):
        beliefs.append(
            model.update(
                beliefs[-1],
                states[:, t - 1],
                controls[:, t - 1],
                mask=mask[:, t],
                generator=gen,
                state_std=sd[:, t - 1],
            )
        )
    if not extended_ok(model):  # the thesis model: the same as run_filter
        run = run_filter(
            model.policy,
            states,
            controls,
            mask,
            config=model.config,
            generator=TrajectoryRNG(torch.tensor(seeds)),
            record_beliefs=True,
        )
        for a, b in zip(run.beliefs, beliefs):
            torch.testing.assert_close(a.log_w, b.log_w, atol=1e-12, rtol=0)
    fseeds = torch.tensor([forecast_seed(s) for s in seeds])
    checked = 0
    for k in range(states.shape[1]):
        rows = (lengths > k).nonzero().squeeze(1)
        keys = [(ids_of(tracks[b]), births[b], k) for b in rows.tolist()]
        assert all(key in seen for key in keys), [key for key in keys if key not in seen][:3]
        bel = beliefs[k].index(rows)
        recent = None
        if model.forecast.start == "last_step":  # the harness's: the last two, at the first state the first twice
            lo = max(0, k - 1)
            recent = torch.stack(
                [tracks[b].measured[lo : k + 1] if k else tracks[b].measured[0:1].expand(2, 2) for b in rows.tolist()]
            ).to(states.dtype)
        if model.forecast.start == "noise_bank":
            lo = max(0, k + 1 - model.forecast.noise_bank.window)
            if raw is None:  # the loader's measured positions (its rule for detections off the steps)
                recent = torch.stack([tracks[b].measured[lo : k + 1] for b in rows.tolist()]).to(states.dtype)
            else:
                recent = torch.tensor(
                    np.array(
                        [
                            [raw[(ids_of(tracks[b]), round(float(tracks[b].times[j]), 6))] for j in range(lo, k + 1)]
                            for b in rows.tolist()
                        ]
                    ),
                    dtype=states.dtype,
                )
        ref = model.predict(
            states[rows, k],
            bel,
            list(predictor.steps),
            generator=TrajectoryRNG(fseeds[rows], counter=k * FORECAST_COUNTER_STRIDE),
            state_std=sd[rows, k],
            return_all_steps=False,
            recent_xy=recent,
            recent_dt=model.h,
        )
        for j, key in enumerate(keys):
            b_on, f_on, _ = seen[key]
            for fl in fields(bel):
                a, e = getattr(b_on, fl.name), getattr(bel, fl.name)
                e = e[j : j + 1] if fl.name in Belief.per_trajectory() else e
                torch.testing.assert_close(
                    a,
                    e.to(a.dtype),
                    atol=atol,
                    rtol=0,
                    equal_nan=True,
                    msg=lambda m, key=key, fl=fl: f"{key} belief.{fl.name}: {m}",
                )
            torch.testing.assert_close(f_on["state"], states[rows[j], k].to(f_on["state"].dtype), atol=atol, rtol=0)
            for ki, kk in enumerate(predictor.steps):
                torch.testing.assert_close(
                    f_on["particles"][ki],
                    ref[kk].states[j].to(f_on["particles"].dtype),
                    atol=100 * atol,
                    rtol=0,
                    msg=f"{key} forecast k={kk}",
                )
            checked += 1
    return checked


def extended_ok(model) -> bool:
    """Whether the model's filter uses the heading uncertainty (motion proposals)."""
    return model.config.proposals.motion_fraction > 0


def _samples(seed=0):
    """Four people, irregular samples, entering at different times, on and off the tick lattice."""
    rng = np.random.default_rng(seed)
    people = []
    for pid, t0, n, dt, v, th in (
        (7, 0.0, 40, "irr", 1.0, 0.3),
        (3, 1.2, 20, 0.4, 1.2, 2.0),
        (11, 2.0, 30, "irr", 0.8, -1.0),
        (5, 2.8, 25, 0.4, 0.3, 1.0),
    ):
        if dt == "irr":
            t = t0 + np.r_[0.0, np.cumsum(rng.uniform(0.05, 0.3, n - 1))]
        else:  # on the tick lattice, the same time stamps for everyone there (one frame)
            t = dt * (round(t0 / dt) + np.arange(n))
        xy = np.stack([v * np.cos(th) * (t - t0), v * np.sin(th) * (t - t0) + 0.3 * np.sin(t)], -1)
        xy = xy + rng.normal(0, 0.03, xy.shape)
        if pid == 7:
            xy[15] += np.array([2.5, 2.0])  # a ghost: both front ends' gates hold it back
        people.append((pid, t, xy))
    return people


def _frames_of(people):
    times = sorted({float(x) for _, t, _ in people for x in t})
    frames = []
    for t in times:
        ids = [pid for pid, ts, _ in people if np.any(ts == t)]
        xy = np.array([p[np.nonzero(ts == t)[0][0]] for _, ts, p in people if np.any(ts == t)])
        frames.append((t, np.array(ids), xy))
    return frames


@pytest.mark.parametrize(
    "extended", [False, True, "bank", "last_step", "moves"], ids=["thesis", "extended", "bank", "last_step", "moves"]
)
def test_streaming_equals_batch_on_synthetic_samples(small_table, extended):
    """``bank`` / ``last_step``: a model starting from the noise bank / the last two positions,
    against the batch path given the loader's ``measured`` positions (irregular detections moved to
    the steps by the same rule). ``moves``: goal moves at every update (the window travels with each
    person's slot)."""
    model_h04 = _model(small_table, h=0.4, extended=bool(extended))
    if extended == "moves":
        from navintent_torch.inference.moves import MoveConfig

        model_h04 = HumanModel(
            model_h04.policy,
            replace(model_h04.config, moves=MoveConfig(window=4, always=True)),
            model_h04.forecast,
            name="moves",
        )
    if extended in ("bank", "last_step"):
        model_h04 = HumanModel(
            model_h04.policy,
            model_h04.config,
            replace(
                model_h04.forecast, start="noise_bank" if extended == "bank" else "last_step", bank_accel_scale=0.3
            ),
            name=extended,
        )
    people = _samples()
    settings = TrackConfig(h=0.4, accel_std=1.0, meas_std=0.05, speed_threshold=0.15, causal=True)
    seg = np.concatenate([np.full(t.size, i) for i, (_, t, _) in enumerate(people)])
    tracks, _ = tracks_from_samples(
        torch.from_numpy(seg),
        torch.from_numpy(np.concatenate([p[1] for p in people])),
        torch.from_numpy(np.concatenate([p[2] for p in people])),
        [str(p[0]) for p in people],
        settings,
        "test",
    )
    pred = OnlinePredictor(model_h04, (0.8, 1.6), OnlineConfig(drop_after=1.0, seed=5), dtype=torch.float64)
    seen = _stream(pred, _frames_of(people))
    n = _compare_with_batch(model_h04, tracks, seen, pred, lambda tr: int(tr.name), atol=1e-10)
    assert n == sum(len(t) for t in tracks)
    assert pred.stats["people_created"] == 4 and pred.stats["model_updates"] > 0
    assert pred.stats["detections_held_back"] == 1 and pred.stats["gate_resets"] == 0
    if extended == "moves":
        assert int(pred.state_dict()["belief"]["moves"].sum()) > 0


def _zara_cut(tmp_path, t0=60.0, dur=16.0):
    src = default_data_dir() / "eth_ucy" / "crowds_zara01.txt"
    if not src.exists():
        pytest.skip(f"ETH/UCY data not found at {src} (see shared/data/README.md)")
    rows = np.loadtxt(src)
    t = rows[:, 0] * 0.04
    keep = (t >= t.min() + t0) & (t <= t.min() + t0 + dur)
    path = tmp_path / "zara01_cut.txt"
    np.savetxt(path, rows[keep], fmt="%.6f", delimiter="\t")
    return path


def test_streaming_equals_batch_on_eth_ucy(tmp_path, model_h04):
    """A 16 s cut of crowds_zara01 (the loader's causal tracks vs the same frames streamed)."""
    from navintent_torch.data import load_paired
    from navintent_torch.online.replay import read_frames

    path = _zara_cut(tmp_path)
    obs, _ = load_paired("eth-ucy", path)
    frames = read_frames("eth-ucy", path)
    # the loader cuts a track where a frame is missing (gap > 0.6 s): drop after 0.5 s does the same
    pred = OnlinePredictor(
        model_h04, (1.2, 2.4), OnlineConfig.for_dataset("eth-ucy", drop_after=0.5, seed=2), dtype=torch.float64
    )
    seen = _stream(pred, frames)

    def pid(tr):
        return int(tr.name.split(":ped")[1].split(".")[0])

    n = _compare_with_batch(model_h04, obs.tracks, seen, pred, pid, atol=1e-9)
    assert len(obs.tracks) >= 5 and n == sum(len(t) for t in obs.tracks)


def test_streaming_noise_bank_equals_batch_on_eth_ucy(tmp_path, model_h04):
    """A model starting from the noise bank (with its process noise): on ETH/UCY the detections are
    at the ticks, so the predictor's bank window holds the raw positions the harness passes, and
    every forecast equals the batch path's (a track's first state from the tracker in both)."""
    from navintent_torch.data import load_paired
    from navintent_torch.online.replay import read_frames

    path = _zara_cut(tmp_path, dur=12.0)
    obs, _ = load_paired("eth-ucy", path)
    frames = read_frames("eth-ucy", path)
    from navintent_torch.inference.noise_bank import DEFAULT_NOISE_BANK

    nb = replace(DEFAULT_NOISE_BANK, window=5)  # the model's own bank window, not the default's
    bank = HumanModel(
        model_h04.policy,
        model_h04.config,
        replace(model_h04.forecast, start="noise_bank", state_noise_scale=0.5, bank_accel_scale=0.4, noise_bank=nb),
        name="bank",
    )
    pred = OnlinePredictor(
        bank, (1.2, 2.4), OnlineConfig.for_dataset("eth-ucy", drop_after=0.5, seed=2), dtype=torch.float64
    )
    assert pred.model.forecast.start == "noise_bank" and pred._recent.shape[1] == 5
    seen = _stream(pred, frames)
    raw = {(int(i), round(float(t), 6)): xy for t, ids, xys in frames for i, xy in zip(ids, xys)}

    def pid(tr):
        return int(tr.name.split(":ped")[1].split(".")[0])

    n = _compare_with_batch(bank, obs.tracks, seen, pred, pid, atol=1e-9, raw=raw)
    assert len(obs.tracks) >= 5 and n == sum(len(t) for t in obs.tracks)
    assert pred.stats["detections_held_back"] == 0


def test_the_bank_window_holds_the_positions_at_the_ticks(model_h02):
    """Each tick appends the latest accepted detection since the tick before, moved to the tick's
    time by the tracker's velocity (the detection itself at the tick), NaN where there was none;
    a ghost held back by the gate is not taken; a new person starts an empty window."""
    bank = HumanModel(model_h02.policy, model_h02.config, replace(model_h02.forecast, start="noise_bank"), name="b")
    p = OnlinePredictor(bank, (0.4,), OnlineConfig(t_origin=0.0, drop_after=1.0), dtype=torch.float64)
    p.observe(0.0, [1], [[0.0, 0.0]])
    p.observe(0.2, [1], [[0.2, 0.0]])
    p.observe(0.35, [1], [[0.35, 0.01]])  # off the lattice: moved to the tick at 0.4
    p.flush()
    p.observe(0.45, [1], [[0.45, 0.0]])  # belongs to the tick at 0.6 ...
    p.observe(0.6, [1], [[0.6, 0.0]])  # ... and is superseded by this one at it
    p.flush()
    p.observe(1.0, [1], [[1.0, 0.0]])  # nothing at 0.8: a missed measurement there
    p.observe(1.2, [1], [[9.0, 9.0]])  # a ghost
    p.flush()
    r = int((p._ids == 1).nonzero()[0])
    w = p._recent[r]
    assert bool(torch.isnan(w[:-7]).all())  # ticks 0.0 .. 1.2: seven
    got = w[-7:]
    torch.testing.assert_close(got[0], torch.tensor([0.0, 0.0], dtype=torch.float64), atol=0, rtol=0)
    torch.testing.assert_close(got[1], torch.tensor([0.2, 0.0], dtype=torch.float64), atol=0, rtol=0)
    assert p.stats["detections_held_back"] == 1
    assert bool(torch.isnan(got[4]).all()) and bool(torch.isnan(got[6]).all())  # 0.8: none; 1.2: the ghost
    torch.testing.assert_close(got[3], torch.tensor([0.6, 0.0], dtype=torch.float64), atol=0, rtol=0)
    torch.testing.assert_close(got[5], torch.tensor([1.0, 0.0], dtype=torch.float64), atol=0, rtol=0)
    # 0.35 moved by 0.05 s at the tracker's velocity then (about 1 m/s along x)
    assert float(got[2, 0]) == pytest.approx(0.40, abs=0.01) and float(got[2, 1]) == pytest.approx(0.01, abs=0.01)
    assert float(got[2, 0]) != 0.35
    fc = p.predict()  # four measured positions: the bank's start
    assert fc.particles.shape[0] == 1 and bool(torch.isfinite(fc.particles).all())
    # a reused slot: the next person's window starts empty
    p.observe(3.0, [2], [[5.0, 5.0]])
    p.flush()
    r2 = int((p._ids == 2).nonzero()[0])
    assert int((~torch.isnan(p._recent[r2]).any(-1)).sum()) == 1


def test_a_bank_forecast_does_not_depend_on_company_and_survives_a_restart(model_h02):
    """People with two bank positions and people with fewer are forecast apart (the bank's and
    the tracker's start), each as alone; a restart from state_dict gives the same forecasts."""
    bank = HumanModel(model_h02.policy, model_h02.config, replace(model_h02.forecast, start="noise_bank"), name="b")
    frames = _crowd(n=4, duration=3.0)
    t, ids, xy = frames[-1]
    frames[-1] = (t, np.append(ids, 99), np.concatenate([xy, [[0.0, 0.0]]]))  # a newcomer: one position
    full = _run(bank, frames)
    fc = full.predict()
    assert 99 in fc.ids and len(fc.ids) == 5
    for pid in fc.ids:
        alone = _run(bank, [(t, ids[ids == pid], xy[ids == pid]) for t, ids, xy in frames])
        torch.testing.assert_close(
            alone.predict([pid]).particles[0], fc.particles[fc.ids.index(pid)], atol=1e-12, rtol=0
        )
    q = OnlinePredictor(bank, (0.4, 1.0), OnlineConfig(t_origin=0.0), dtype=torch.float64)
    buf = io.BytesIO()
    torch.save(full.state_dict(), buf)
    buf.seek(0)
    q.load_state_dict(torch.load(buf, weights_only=False))
    torch.testing.assert_close(q.predict().particles, fc.particles, atol=0, rtol=0)


# -- faults -------------------------------------------------------------------------------------
def _crowd(n=4, duration=8.0, seed=1, **kw):
    return list(synthetic_crowd(n_people=n, duration=duration, frame_dt=0.2, seed=seed, **kw))


def _run(model, frames, **cfg):
    cfg.setdefault("t_origin", 0.0)
    p = OnlinePredictor(model, (0.4, 1.0), OnlineConfig(**cfg), dtype=torch.float64)
    for t, ids, xy in frames:
        p.observe(t, ids, xy)
    return p


def _assert_same_people(p, q, ids):
    """The beliefs and forecasts of ``ids`` are the same in both predictors."""
    bp, bq = p.belief(ids), q.belief(ids)
    for fl in fields(bp):
        torch.testing.assert_close(getattr(bp, fl.name), getattr(bq, fl.name), atol=1e-12, rtol=0, equal_nan=True)
    fp, fq = p.predict(ids), q.predict(ids)
    torch.testing.assert_close(fp.particles, fq.particles, atol=1e-12, rtol=0)


def test_late_frames_are_dropped_and_counted(model_h02):
    frames = _crowd()
    clean = _run(model_h02, frames)
    bad = list(frames)
    t, ids, xy = frames[10]
    bad.insert(11, (t - 0.05, ids, xy + 5.0))  # out of order: before the frame it follows
    bad.insert(20, bad[19])  # the same time again
    p = _run(model_h02, bad)
    assert p.stats["late_frames"] == 2 and p.stats["late_detections"] == 2 * len(ids)
    _assert_same_people(p, clean, clean.present_ids())
    strict = OnlinePredictor(model_h02, (0.4,), OnlineConfig(late="raise"), dtype=torch.float64)
    strict.observe(1.0, [1], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="not after"):
        strict.observe(0.9, [1], [[0.0, 0.0]])


def test_nan_detection_is_a_missed_detection(model_h02):
    frames = _crowd()
    victim = int(frames[0][1][0])
    missed, nanned = [], []
    for i, (t, ids, xy) in enumerate(frames):
        if 12 <= i < 15:  # three frames: victim missed / reported at NaN
            keep = ids != victim
            missed.append((t, ids[keep], xy[keep]))
            xy = xy.copy()
            xy[ids == victim] = np.nan
        else:
            missed.append((t, ids, xy))
        nanned.append((t, ids, xy))
    p, q = _run(model_h02, nanned), _run(model_h02, missed)
    assert p.stats["nan_detections"] == 3 and q.stats["nan_detections"] == 0
    _assert_same_people(p, q, p.present_ids())  # the victim included: NaN == not detected


def test_empty_frames_advance_the_clock_only(model_h02):
    frames = _crowd()
    extra = []
    for t, ids, xy in frames:
        extra.append((t, ids, xy))
        extra.append((t + 0.05, np.zeros(0, dtype=np.int64), np.zeros((0, 2))))
    a, b = _run(model_h02, frames), _run(model_h02, extra)
    assert b.stats["empty_frames"] == len(frames)
    _assert_same_people(a, b, a.present_ids())
    # an empty frame instead of a frame: everyone predicted through, as if the frame were absent
    blank = [(t, ids[:0], xy[:0]) if i == 20 else (t, ids, xy) for i, (t, ids, xy) in enumerate(frames)]
    gone = [f for i, f in enumerate(frames) if i != 20]
    _assert_same_people(_run(model_h02, blank), _run(model_h02, gone), a.present_ids())


def test_reused_id_starts_afresh_and_leaves_others_alone(model_h02):
    frames = _crowd()
    with_99, later_99 = [], []
    for i, (t, ids, xy) in enumerate(frames):
        if i < 10 or 25 <= i < 35:  # id 99 is seen, gone 3 s (> drop_after), back
            ids, xy = np.r_[ids, 99], np.r_[xy, [[3.0 + 0.2 * i, -2.0]]]
        with_99.append((t, ids, xy))
        if i >= 25:
            later_99.append((t, np.array([99])[: int(i < 35)], np.array([[3.0 + 0.2 * i, -2.0]])[: int(i < 35)]))
    p, clean = _run(model_h02, with_99), _run(model_h02, frames)
    assert p.stats["ids_reused"] == 1 and p.stats["people_created"] == clean.stats["people_created"] + 2
    _assert_same_people(p, clean, clean.present_ids())
    # the second 99 is a new person: the same as a predictor that only ever saw the second appearance
    p2 = _run(model_h02, with_99[:34])
    q = _run(model_h02, later_99[:9])
    assert p2.person(99)["birth_tick"] == q.person(99)["birth_tick"] == 25
    _assert_same_people(p2, q, [99])


def test_clock_jump_drops_everyone_and_skips_empty_ticks(model_h02):
    frames = _crowd(duration=12.0)
    jumped = [(t + (30.0 if t > 4.0 else 0.0), ids, xy) for t, ids, xy in frames]
    p = _run(model_h02, jumped)
    assert p.stats["clock_jumps"] == 1
    assert p.stats["ticks_skipped_empty"] > 100  # 30 s of nobody present cost nothing
    assert p.stats["ids_reused"] == len(frames[0][1])
    # after the jump everyone starts afresh: as a predictor that saw only the frames after it
    q = _run(model_h02, [f for f in jumped if f[0] > 30.0])
    _assert_same_people(p, q, p.present_ids())


def test_bad_frames_raise_and_change_nothing(model_h02):
    p = _run(model_h02, _crowd(duration=2.0))
    before = p.state_dict()
    with pytest.raises(ValueError, match="more than once"):
        p.observe(10.0, [1, 2, 1], np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"xy must be \(2, 2\)"):
        p.observe(10.0, [1, 2], np.zeros((3, 2)))
    with pytest.raises(ValueError, match="finite"):
        p.observe(float("nan"), [1], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="xy_std"):
        p.observe(10.0, [1], [[0.0, 0.0]], xy_std=[-1.0])
    with pytest.raises(ValueError, match="integers"):
        p.observe(10.0, [1.5], [[0.0, 0.0]])
    after = p.state_dict()
    assert before["clock"] == after["clock"] and before["stats"] == after["stats"]
    for k in before["slots"]:  # (the bank's windows hold NaN for ticks without a measurement)
        torch.testing.assert_close(before["slots"][k], after["slots"][k], atol=0, rtol=0, equal_nan=True)
    with pytest.raises(KeyError, match="not present"):
        p.predict([12345])


# -- restart, memory, slots ------------------------------------------------------------------------
@pytest.mark.parametrize("moves", [False, True], ids=["thesis", "moves"])
def test_restart_from_state_dict_gives_identical_forecasts(model_h02, moves):
    if moves:  # goal moves at every update: their window is part of the saved state
        from navintent_torch.inference.moves import MoveConfig

        model_h02 = HumanModel(
            model_h02.policy,
            replace(model_h02.config, moves=MoveConfig(window=3, always=True)),
            model_h02.forecast,
            name="moves",
        )
    frames = _crowd(n=6, duration=10.0, stay=3.0, dropout=0.1, jitter=0.04, reuse_ids=True, seed=4)
    a = OnlinePredictor(model_h02, (0.4, 1.0), OnlineConfig(capacity=2, seed=9), dtype=torch.float64)
    half = len(frames) // 2
    for f in frames[:half]:
        a.observe(*f)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = OnlinePredictor(model_h02, (0.4, 1.0), OnlineConfig(capacity=2, seed=9), dtype=torch.float64)
    b.load_state_dict(torch.load(buf, weights_only=False))
    compared = 0
    for f in frames[half:]:
        a.observe(*f)
        b.observe(*f)
        fa, fb = a.predict(), b.predict()
        assert fa.ids == fb.ids
        assert torch.equal(fa.particles, fb.particles)
        compared += len(fa)
    assert compared > 20 and a.stats == b.stats
    with pytest.raises(ValueError, match="config"):
        OnlinePredictor(model_h02, (0.4, 1.0), OnlineConfig(seed=1), dtype=torch.float64).load_state_dict(
            a.state_dict()
        )


def test_memory_is_bounded_by_people_present(model_h02):
    frames = _crowd(n=5, duration=30.0, stay=2.0, seed=2)
    p = OnlinePredictor(model_h02, (0.4,), OnlineConfig(capacity=4, reuse_memory=8), dtype=torch.float64)
    peak = 0
    for f in frames:
        p.observe(*f)
        peak = max(peak, p.num_present)
        assert p.capacity < max(5, 2 * peak)  # grows by doubling only when the slots run out
    assert p.stats["people_created"] > 3 * p.capacity  # far more people seen than slots
    assert len(p._dropped) <= 8
    assert p.stats["capacity_changes"] >= 2  # it grew and shrank


def test_forecast_does_not_depend_on_slots_or_company(model_h02):
    frames = _crowd(n=5, duration=5.0, seed=3)
    a = _run(model_h02, frames, capacity=1)  # grows 1 -> 2 -> 4 -> 8
    b = _run(model_h02, frames, capacity=64)
    _assert_same_people(a, b, a.present_ids())
    alone = [(t, ids[ids == 2], xy[ids == 2]) for t, ids, xy in frames]
    _assert_same_people(a, _run(model_h02, alone), [2])


def test_prediction_container_and_occupancy(model_h02):
    xe, ye = torch.linspace(-15, 15, 61), torch.linspace(-15, 15, 61)
    p = OnlinePredictor(model_h02, (0.4, 1.0, 2.0), OnlineConfig(), x_edges=xe, y_edges=ye)  # float32
    for f in _crowd(duration=3.0):
        p.observe(*f)
    fc = p.predict()
    P, K, M = len(fc), 3, 24
    assert fc.steps == (2, 5, 10) and fc.particles.shape == (P, K, M, 4) and fc.particles.dtype == torch.float32
    assert fc.occupancy.shape == (P, K, 60, 60)
    inside = ((fc.particles[..., 0].abs() < 15) & (fc.particles[..., 1].abs() < 15)).double().mean(-1)
    torch.testing.assert_close(fc.occupancy.sum((-1, -2)).double(), inside, atol=1e-5, rtol=0)
    one = fc[fc.ids[0]]
    torch.testing.assert_close(one["mean"], fc.particles[0, :, :, :2].mean(1), atol=1e-5, rtol=0)
    assert torch.equal(one["point"], one["mean"])  # the thesis's point forecast: the mean
    from navintent_torch.inference.predictions import geometric_median

    med = HumanModel(model_h02.policy, model_h02.config, replace(model_h02.forecast, point="median"))
    pm = OnlinePredictor(med, (0.4, 1.0, 2.0), OnlineConfig())
    for f in _crowd(duration=3.0):
        pm.observe(*f)
    fm = pm.predict()
    torch.testing.assert_close(fm.mean, fc.mean, atol=0, rtol=0)  # the same particles
    torch.testing.assert_close(fm.point, geometric_median(fm.particles[..., :2]), atol=1e-5, rtol=0)
    assert not torch.allclose(fm.point, fm.mean)
    assert torch.isfinite(one["cov"]).all() and (torch.linalg.eigvalsh(one["cov"].double()) >= -1e-9).all()
    with pytest.raises(KeyError):
        fc[424242]
    with pytest.raises(ValueError, match="whole number"):
        OnlinePredictor(model_h02, (0.3,))
    with pytest.raises(ValueError, match="both"):
        OnlinePredictor(model_h02, (0.4,), x_edges=xe)


def test_detected_heading_and_detection_noise(model_h02):
    """``heading`` sets a standing person's heading; a detection with a large ``xy_std`` moves the
    estimate less than a precise one."""
    p = OnlinePredictor(model_h02, (0.4,), OnlineConfig(), dtype=torch.float64)
    for k in range(4):
        p.observe(0.2 * k, [1, 2], [[0.0, 0.0], [3.0, 0.0]], heading=[2.0, float("nan")])
    p.flush()
    assert p.person(1)["state"][2].item() == pytest.approx(2.0)
    assert p.person(1)["heading_std"] == pytest.approx(0.3)
    assert p.person(2)["heading_std"] == pytest.approx(math.pi / math.sqrt(3))  # no heading: unreliable
    a = OnlinePredictor(model_h02, (0.4,), OnlineConfig(), dtype=torch.float64)
    b = OnlinePredictor(model_h02, (0.4,), OnlineConfig(), dtype=torch.float64)
    for q, sd in ((a, 0.01), (b, 1.0)):
        q.observe(0.0, [1], [[0.0, 0.0]])
        q.observe(0.2, [1], [[0.5, 0.0]], xy_std=[sd])
        q.flush()
    assert 0.0 < b.person(1)["state"][0].item() < 0.25 < 0.45 < a.person(1)["state"][0].item() <= 0.5


def test_the_bank_window_is_the_loaders_measured_through_ghosts_and_jumps(model_h02):
    """A ghost and a real jump (the gate holds back the first samples after it, then re-starts):
    the predictor's window at every tick is the causal loader's ``Track.measured``, both taking
    the samples the gate let through as they came (not the ones a re-start released later)."""
    rng = np.random.default_rng(3)
    t = np.cumsum(np.r_[0.0, rng.uniform(0.05, 0.15, 80)])
    xy = np.stack([0.9 * t, 0.2 * np.sin(t)], -1) + rng.normal(0, 0.02, (t.size, 2))
    xy[20] += np.array([3.0, -2.0])  # a ghost
    xy[50:] += np.array([4.0, 0.0])  # a real jump
    settings = TrackConfig(h=0.2, accel_std=1.0, meas_std=0.05, speed_threshold=0.15, causal=True)
    (tr,), stats = tracks_from_samples(
        torch.zeros(t.size, dtype=torch.int64), torch.from_numpy(t), torch.from_numpy(xy), ["1"], settings, "test"
    )
    assert stats["ghosts_gated"] >= 1 and stats["gate_resets"] == 1
    bank = HumanModel(model_h02.policy, model_h02.config, replace(model_h02.forecast, start="noise_bank"), name="b")
    p = OnlinePredictor(
        bank,
        (0.4,),
        OnlineConfig(drop_after=1.0, accel_std=1.0, meas_std=0.05, speed_threshold=0.15),
        dtype=torch.float64,
    )
    seen = []
    for ti, xi in zip(t, xy):
        tick = p.last_tick
        p.observe(float(ti), [1], xi[None])
        if p.last_tick != tick:
            seen.append((p.last_tick, p._recent[int((p._ids == 1).nonzero()[0])][-1].clone()))
    if p.flush():
        seen.append((p.last_tick, p._recent[int((p._ids == 1).nonzero()[0])][-1].clone()))
    assert p.stats["gate_resets"] == 1 and p.stats["detections_held_back"] >= 2
    assert len(seen) == len(tr)
    for k, (_n, pos) in enumerate(seen):
        torch.testing.assert_close(pos, tr.measured[k], atol=1e-9, rtol=0, equal_nan=True, msg=f"step {k}")
    assert bool(torch.isnan(tr.measured[:, 0]).any())  # the held-back samples left a step without one
