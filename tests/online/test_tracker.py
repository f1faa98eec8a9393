"""The streaming front end against the loaders' batch path (tracks_from_samples, causal; the
same gated one-step Kalman filter), ghosts gated alike, and the detected heading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navintent_torch.data.smoothing import TrackConfig, tracks_from_samples
from navintent_torch.online.tracker import SAME_TIME, StreamingTracker, TrackerConfig


def _people(seed=0):
    """Three people, irregular samples: one who stands first (no reliable heading for a while),
    walks and stops (held heading); one who turns hard and speeds up past V_MAX (clipped controls
    and speed); one sampled on a lattice."""
    rng = np.random.default_rng(seed)
    out = []
    # 1: stand 2 s, walk at 1.2 m/s turning slowly, stand again
    t = np.cumsum(np.r_[0.0, rng.uniform(0.03, 0.25, 70)])
    v = np.where((t > 2.0) & (t < 6.0), 1.2, 0.0)
    th = 0.3 + 0.2 * t
    xy = np.zeros((t.size, 2))
    for i in range(1, t.size):
        d = t[i] - t[i - 1]
        xy[i] = xy[i - 1] + d * v[i] * np.array([math.cos(th[i]), math.sin(th[i])])
    out.append((t + 0.5, xy + rng.normal(0, 0.01, xy.shape)))
    # 2: fast, hard turns, up to 2.8 m/s
    t = np.cumsum(np.r_[0.0, rng.uniform(0.05, 0.4, 30)])
    ang = 2.5 * np.sin(1.5 * t)
    sp = 0.5 + 0.8 * t
    xy = np.stack(
        [np.cumsum(np.r_[0, np.diff(t)] * sp * np.cos(ang)), np.cumsum(np.r_[0, np.diff(t)] * sp * np.sin(ang))], -1
    )
    out.append((t + 1.3, xy + rng.normal(0, 0.03, xy.shape)))
    # 3: lattice (every sample on the grid)
    t = 0.2 * np.arange(25)
    xy = np.stack([0.9 * t, -0.4 * t + 0.2 * np.sin(2 * t)], -1)
    out.append((t + 2.0, xy + rng.normal(0, 0.02, xy.shape)))
    return out


def _batch_tracks(people, settings: TrackConfig):
    seg = np.concatenate([np.full(t.size, i) for i, (t, _) in enumerate(people)])
    times = np.concatenate([t for t, _ in people])
    xy = np.concatenate([p for _, p in people])
    tracks, _ = tracks_from_samples(
        torch.from_numpy(seg),
        torch.from_numpy(times),
        torch.from_numpy(xy),
        [str(i) for i in range(len(people))],
        settings,
        "test",
    )
    return tracks


def _stream(people, settings: TrackerConfig, meas_std: float):
    """Drive one StreamingTracker over every person at once: each person's grid t0 + k h; events
    in time order, a grid time after a sample within 1 us of it."""
    tr = StreamingTracker(settings, capacity=len(people))
    events = []
    for i, (t, xy) in enumerate(people):
        n = int(math.floor((t[-1] - t[0]) / settings.h + 1e-9)) + 1
        for j in range(t.size):
            events.append((t[j], 0, i, xy[j]))
        for k in range(n):
            events.append((t[0] + k * settings.h, 1, i, None))
    events.sort(key=lambda e: (e[0] + (SAME_TIME if e[1] else 0.0), e[1]))
    started = set()
    states = {i: [] for i in range(len(people))}
    controls = {i: [] for i in range(len(people))}
    hstd = {i: [] for i in range(len(people))}
    var = torch.tensor([meas_std], dtype=torch.float64)  # the detection's position std (m)
    nan = torch.tensor([math.nan], dtype=torch.float64)
    for t, kind, i, xy in events:
        row = torch.tensor([i])
        if kind == 0:
            z = torch.as_tensor(xy, dtype=torch.float64)[None]
            if i in started:
                tr.measure(row, float(t), z, var, nan)
            else:
                tr.start(row, float(t), z, var, nan)
                started.add(i)
        else:
            out = tr.tick(row, float(t))
            states[i].append(tr.t["state"][i].clone())
            hstd[i].append(float(tr.t["heading_std"][i]))
            if not bool(out["first"][0]):
                controls[i].append(tr.t["control"][i].clone())
    return states, controls, hstd


def test_streaming_front_end_is_the_loaders_causal_path():
    people = _people()
    ts = TrackConfig(h=0.2, accel_std=0.5, meas_std=0.05, speed_threshold=0.15, causal=True)
    tracks = _batch_tracks(people, ts)
    states, controls, hstd = _stream(
        people, TrackerConfig(h=0.2, accel_std=0.5, meas_std=0.05, speed_threshold=0.15), 0.05
    )
    clipped = 0
    for i, track in enumerate(tracks):
        assert len(states[i]) == len(track)
        torch.testing.assert_close(torch.stack(states[i]), track.states, atol=1e-12, rtol=0)
        torch.testing.assert_close(torch.stack(controls[i]), track.controls, atol=1e-12, rtol=0)
        torch.testing.assert_close(torch.tensor(hstd[i], dtype=torch.float64), track.heading_std, atol=1e-12, rtol=0)
        clipped += sum(track.clip_counts.values())
    assert clipped > 0  # the clipped branches were exercised
    assert not bool(tracks[0].heading_reliable[:5].any())  # a leading unreliable part (fastest-so-far rule)
    assert bool(tracks[0].heading_reliable.any()) and not bool(tracks[0].heading_reliable[-3:].any())


def test_ghost_detections_are_gated_as_the_loaders_gate_them():
    """A sample 3 m off the path (a swapped track) and a real jump of 4 m: the streaming front end's
    gate holds back the ghost and re-starts on the jump exactly where the loaders' causal filter does."""
    people = _people(seed=1)
    t, xy = people[2]
    xy = xy.copy()
    xy[9] += np.array([3.0, -1.0])  # one ghost
    xy[17:] += np.array([4.0, 0.0])  # the person really is elsewhere from here on
    people[2] = (t, xy)
    ts = TrackConfig(h=0.2, accel_std=0.5, meas_std=0.05, speed_threshold=0.15, causal=True)
    tracks = _batch_tracks(people, ts)
    states, controls, hstd = _stream(
        people, TrackerConfig(h=0.2, accel_std=0.5, meas_std=0.05, speed_threshold=0.15), 0.05
    )
    for i, track in enumerate(tracks):
        torch.testing.assert_close(torch.stack(states[i]), track.states, atol=1e-12, rtol=0)
        torch.testing.assert_close(torch.stack(controls[i]), track.controls, atol=1e-12, rtol=0)
    # the ghost did not pull the estimate (the loaders' gate at work), the jump was followed
    assert float((tracks[2].states[9, :2] - torch.as_tensor(people[2][1][9])).norm()) > 2.0
    assert float((tracks[2].states[-1, :2] - torch.as_tensor(people[2][1][-1])).norm()) < 0.3
    nogate = TrackerConfig(h=0.2, accel_std=0.5, meas_std=0.05, speed_threshold=0.15, gate_quantile=None)
    plain, _, _ = _stream(people, nogate, 0.05)
    assert float((plain[2][9][:2] - tracks[2].states[9, :2]).norm()) > 0.5  # without the gate it differs


def test_detected_heading_stands_in_while_standing():
    """A standing person's held heading follows a detected heading (with its std); a walking
    person's heading comes from the velocity whatever is detected."""
    s = TrackerConfig(h=0.2, detected_heading_std=0.25)
    tr = StreamingTracker(s, capacity=2)
    var = torch.full((2,), 0.05, dtype=torch.float64)
    xy = torch.tensor([[0.0, 0.0], [5.0, 0.0]], dtype=torch.float64)
    head = torch.tensor([1.0, -2.0], dtype=torch.float64)
    tr.start(torch.tensor([0, 1]), 0.0, xy, var, head)
    tr.tick(torch.tensor([0, 1]), 0.0)
    assert float(tr.t["state"][0, 2]) == pytest.approx(1.0)
    assert float(tr.t["heading_std"][0]) == pytest.approx(0.25)
    for k in range(1, 15):  # person 0 stands (no more headings detected), person 1 walks along +x
        t = 0.2 * k
        tr.measure(
            torch.tensor([0, 1]),
            t,
            torch.tensor([[0.0, 0.0], [5.0 + 1.2 * t, 0.0]], dtype=torch.float64),
            var,
            torch.tensor([math.nan, -2.0], dtype=torch.float64),
        )
        tr.tick(torch.tensor([0, 1]), t)
    assert float(tr.t["state"][0, 2]) == pytest.approx(1.0)  # held from the detected heading
    assert abs(float(tr.t["state"][1, 2])) < 0.05  # the velocity's heading, not the detected -2
    tr.measure(
        torch.tensor([0]),
        3.1,
        torch.tensor([[0.0, 0.0]], dtype=torch.float64),
        var[:1],
        torch.tensor([2.5], dtype=torch.float64),
    )
    tr.tick(torch.tensor([0]), 3.2)
    # the stored heading tracks the new detected heading within the turn-rate bound (1.5 rad/s * 0.2 s)
    assert float(tr.t["state"][0, 2]) == pytest.approx(1.0 + 0.3)


def test_tracker_state_dict_round_trip():
    s = TrackerConfig()
    tr = StreamingTracker(s, capacity=3)
    tr.start(
        torch.tensor([1]),
        0.0,
        torch.tensor([[1.0, 2.0]], dtype=torch.float64),
        torch.tensor([0.1], dtype=torch.float64),
        torch.tensor([math.nan], dtype=torch.float64),
    )
    tr.tick(torch.tensor([1]), 0.0)
    sd = tr.state_dict()
    other = StreamingTracker(s, capacity=1)
    other.load_state_dict(sd)
    assert other.capacity == 3
    for k, v in tr.t.items():
        assert torch.equal(v, other.t[k]) or (v.is_floating_point() and torch.equal(v.isnan(), other.t[k].isnan()))
    bad = dict(sd, tensors={k: v for k, v in sd["tensors"].items() if k != "kf_x"})
    with pytest.raises(ValueError, match="fields"):
        other.load_state_dict(bad)
