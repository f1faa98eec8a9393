"""Tests of navintent_torch.data.smoothing: the standing-still heading rule,
the bounded controls, and tracks from samples (grid, causal and smoothed
estimates, ghosts counted, on injected and on the real data). The Kalman/RTS
smoother itself is tested in tests/data/test_kalman.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from walk_helpers import assert_close, gentle_walk

from navintent_torch.data.smoothing import (
    UNRELIABLE_HEADING_STD,
    TrackConfig,
    controls_from_states,
    heading_from_velocity,
    tracks_from_samples,
)
from navintent_torch.model.dynamics import step, wrap_angle


def test_heading_hand_case():
    vel = torch.tensor(
        [
            [[0.0, 0.0], [1.0, 0.0], [0.05, 0.05], [0.0, 1.0], [0.0, 0.0]],
            [[0.01, 0.0], [0.0, 0.02], [0.0, 0.0], [0.1, 0.0], [0.0, 0.0]],
        ],
        dtype=torch.float64,
    )
    var = torch.full((2, 5), 0.01, dtype=torch.float64)
    theta, rel, std = heading_from_velocity(vel, None, 0.15, var)
    assert rel.tolist() == [[False, True, False, True, False], [False] * 5]
    assert_close(theta[0], [0.0, 0.0, 0.0, math.pi / 2, math.pi / 2], atol=1e-12)
    assert_close(theta[1], torch.zeros(5), atol=0)  # never reliable: 0
    assert_close(std[0], [UNRELIABLE_HEADING_STD, 0.1, UNRELIABLE_HEADING_STD, 0.1, UNRELIABLE_HEADING_STD], atol=1e-12)
    assert_close(std[1], torch.full((5,), UNRELIABLE_HEADING_STD, dtype=torch.float64), atol=1e-12)
    # the leading standing part takes the first reliable heading
    vel2 = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [-1.0, 0.0], [-1.0, -1.0]]], dtype=torch.float64)
    theta2, rel2, _ = heading_from_velocity(vel2, None, 0.15)
    assert_close(theta2[0], [-math.pi, -math.pi, -math.pi, -3 * math.pi / 4], atol=1e-12)
    # a masked step is never reliable
    mask = torch.tensor([[True, True, True, False]])
    _, rel3, _ = heading_from_velocity(vel2, mask, 0.15)
    assert rel3.tolist() == [[False, False, True, False]]


def test_controls_reproduce_dynamics_and_clip():
    h = 0.2
    theta_obs = torch.tensor(
        [[0.0, 0.1, 0.2, math.pi / 2 + 0.2, math.pi / 2 + 0.2, math.pi / 2 + 0.2, 3.0, -3.0]], dtype=torch.float64
    )
    v_obs = torch.tensor([[0.0, 0.1, 0.5, 0.5, 0.6, 2.2, 2.2, 1.0]], dtype=torch.float64)
    theta, v, u, clipped = controls_from_states(theta_obs, v_obs, h)
    assert (u[..., 0].abs() <= 1.5 + 1e-12).all() and (u[..., 1].abs() <= 1.0 + 1e-12).all()
    # hand-computed: step 0 and 1 unclipped, then a pi/2 turn in one step is clipped to 0.3 rad
    assert_close(u[0, :2, 0], [0.5, 0.5], atol=1e-12)
    assert_close(u[0, 2, 0], 1.5, atol=0)
    assert clipped[0, :, 0].tolist()[:3] == [False, False, True]
    assert_close(theta[0, 3], 0.5, atol=1e-12)  # lags: 0.2 + 0.3
    assert clipped[0, 1, 1]  # (0.5 - 0.1) / 0.2 = 2 m/s^2 clipped to 1
    assert_close(u[0, 1, 1], 1.0, atol=0)
    assert_close(v[0, 2], 0.3, atol=1e-12)
    # wrap: 3.0 -> -3.0 is a +0.283 rad turn, not -6 rad
    assert_close(wrap_angle(theta_obs[0, 7] - theta_obs[0, 6]), 2 * math.pi - 6.0, atol=1e-12)
    # re-integrate with the package's dynamics
    s = torch.stack([torch.zeros(8), torch.zeros(8), theta[0], v[0]], -1).double()
    for k in range(7):
        nxt = step(s[k], u[0, k], h)
        assert_close(wrap_angle(nxt[2] - s[k + 1, 2]), 0.0, atol=1e-12)
        assert_close(nxt[3], s[k + 1, 3], atol=1e-12)
    # no clipping: the targets are reproduced exactly
    theta_obs2 = torch.tensor([[0.0, 0.2, 0.3, 0.1]], dtype=torch.float64)
    v_obs2 = torch.tensor([[1.0, 1.1, 1.0, 0.9]], dtype=torch.float64)
    th2, v2, _, cl2 = controls_from_states(theta_obs2, v_obs2, h)
    assert not cl2.any()
    assert_close(th2, theta_obs2, atol=1e-12)
    assert_close(v2, v_obs2, atol=1e-12)


def test_tracks_from_samples_grid_and_validation():
    # two segments of a straight walk at 1 m/s sampled at 20 Hz; one too short
    t_a = torch.arange(0, 2.01, 0.05, dtype=torch.float64)
    t_b = torch.tensor([5.0, 5.05], dtype=torch.float64)
    times = torch.cat([t_a, t_b])
    xy = torch.stack([times, torch.zeros_like(times)], -1)
    seg = torch.cat([torch.zeros(len(t_a), dtype=torch.int64), torch.ones(2, dtype=torch.int64)])
    st = TrackConfig(h=0.2, meas_std=0.01, accel_std=1.0)
    tracks, stats = tracks_from_samples(seg, times, xy, ["a", "b"], st, "test", "rec")
    assert [t.name for t in tracks] == ["a"] and stats["dropped_short"] == 1
    tr = tracks[0]
    assert len(tr) == 11 and tr.h == 0.2
    assert_close(tr.times, torch.arange(11, dtype=torch.float64) * 0.2, atol=1e-9)
    assert_close(tr.states[:, 0], tr.times, atol=5e-3)
    assert_close(tr.states[:, 3], torch.ones(11), atol=0.02)
    assert tr.heading_reliable.all() and tr.clip_counts == {"omega": 0, "a": 0, "v": 0}
    with pytest.raises(ValueError, match="sorted"):
        tracks_from_samples(seg, times.flip(0), xy, ["a", "b"], st, "test")
    with pytest.raises(ValueError, match="min_steps"):
        TrackConfig(min_steps=1)


# ---------------------------------------------------------------- causal mode


def test_heading_causal_hand_case():
    # speeds 0.05, 0.1, 0.02 (standing, threshold 0.15), then walking west, then standing
    vel = torch.tensor([[[0.05, 0.0], [0.0, 0.1], [0.0, 0.02], [-1.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    th_s, rel_s, std_s = heading_from_velocity(vel, None, 0.15)
    th_c, rel_c, std_c = heading_from_velocity(vel, None, 0.15, causal=True)
    assert_close(th_s[0], [-math.pi] * 5, atol=1e-12)  # smoothed: the first reliable heading, from the future
    # causal: the raw heading of the fastest step so far, then the reliable one, then held
    assert_close(th_c[0], [0.0, math.pi / 2, math.pi / 2, -math.pi, -math.pi], atol=1e-12)
    assert torch.equal(rel_s, rel_c) and torch.equal(std_s, std_c)
    # never reliable: causal still never looks ahead
    still = torch.tensor([[[0.01, 0.0], [0.0, -0.03], [0.02, 0.0]]], dtype=torch.float64)
    th, rel, _ = heading_from_velocity(still, None, 0.15, causal=True)
    assert not rel.any()
    assert_close(th[0], [0.0, -math.pi / 2, -math.pi / 2], atol=1e-12)
    # a masked (padding) step is never the fastest
    mask = torch.tensor([[True, True, True, False, True]])
    vel2 = torch.tensor([[[0.05, 0.0], [0.0, 0.1], [0.0, 0.02], [0.0, -0.14], [0.0, 0.0]]], dtype=torch.float64)
    th2, _, _ = heading_from_velocity(vel2, mask, 0.15, causal=True)
    assert_close(th2[0, 3:], [math.pi / 2, math.pi / 2], atol=1e-12)
    # prefix invariance on random velocities with a mask
    g = torch.Generator().manual_seed(7)
    v = 0.2 * torch.randn(3, 12, 2, generator=g, dtype=torch.float64)
    var = 0.01 * torch.rand(3, 12, generator=g, dtype=torch.float64)
    full = heading_from_velocity(v, None, 0.15, var, causal=True)
    for k in range(1, 13):
        part = heading_from_velocity(v[:, :k], None, 0.15, var[:, :k], causal=True)
        for x, y in zip(full, part):
            assert torch.equal(x[:, :k], y)


def ramp_walk(seed, noise=0.03, phi=0.7):
    """Irregular ~67 Hz samples of a walk: stand until 2 s, speed up at 0.8 m/s^2 to 1 m/s
    (until 3.25 s), walk straight at heading phi until 10 s; returns times, noisy xy and the truth."""

    def dist(t):
        return torch.where(t < 2, 0 * t, torch.where(t < 3.25, 0.4 * (t - 2) ** 2, 0.625 + (t - 3.25)))

    def truth(t):
        s = dist(t)
        return torch.stack([2 + s * math.cos(phi), -1 + s * math.sin(phi)], -1)

    g = torch.Generator().manual_seed(seed)
    t = torch.cumsum(0.01 + 0.02 * torch.rand(700, generator=g, dtype=torch.float64), 0)
    t = t[t < 10.0]
    z = truth(t) + noise * torch.randn(len(t), 2, generator=g, dtype=torch.float64)
    return t, z, truth


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_causal_track_of_a_noisy_walk_lags_and_errs_more_but_boundedly(seed):
    noise, phi = 0.03, 0.7
    t, z, truth = ramp_walk(seed, noise, phi)
    seg = torch.zeros(len(t), dtype=torch.int64)
    err = {}
    for causal in (False, True):
        st = TrackConfig(h=0.2, accel_std=0.5, meas_std=noise, causal=causal)
        (tr,), stats = tracks_from_samples(seg, t, z, ["walk"], st, "test")
        assert stats["causal"] is causal and tr.meta["estimate"] == ("causal" if causal else "smoothed")
        tt = tr.times
        walk = tt > 4.5
        ramp = (tt > 2.2) & (tt < 3.25)  # speeding up: the true speed is 0.8 (t - 2)
        pos_err = (tr.states[:, :2] - truth(tt)).norm(dim=-1)[walk]
        err[causal] = dict(
            pos=pos_err.pow(2).mean().sqrt(),
            heading=wrap_angle(tr.states[walk, 2] - phi).pow(2).mean().sqrt(),
            speed=(tr.states[walk, 3] - 1.0).pow(2).mean().sqrt(),
            lag=(tr.states[ramp, 3] - 0.8 * (tt[ramp] - 2)).mean(),
        )
        # the controls still reproduce theta and v
        s = tr.states[0]
        for k in range(len(tr) - 1):
            s = step(s, tr.controls[k], tr.h)
            assert_close(wrap_angle(s[2] - tr.states[k + 1, 2]), 0.0, atol=1e-9)
            assert_close(s[3], tr.states[k + 1, 3], atol=1e-9)
    sm, ca = err[False], err[True]
    for key in ("pos", "heading", "speed"):  # the filter has half the data of the smoother
        assert ca[key] > 1.5 * sm[key], key
    # but stays useful: below the measurement noise, a few degrees, a few cm/s
    assert ca["pos"] < 0.7 * noise and ca["heading"] < 0.1 and ca["speed"] < 0.1
    # while speeding up, the causal speed lags behind the truth; the smoothed one hardly
    assert ca["lag"] < -0.02 and ca["lag"] < sm["lag"] - 0.02 and abs(sm["lag"]) < 0.03


# ---------------------------------------------------------------- the innovation gate (ghosts)
from pathlib import Path  # noqa: E402

from navintent_torch.data import load_paired  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


@pytest.mark.parametrize(
    "bad,match",
    [
        (dict(gate_quantile=1.0), "gate_quantile"),
        (dict(gate_quantile=0), "gate_quantile"),
        (dict(gate_max_rejections=0), "gate_max_rejections"),
        (dict(gate_max_rejections=2.5), "gate_max_rejections"),
        (dict(gate_std=-0.1), "gate_std"),
        (dict(gate_std=float("nan")), "gate_std"),
    ],
)
def test_gate_settings_are_checked(bad, match):
    with pytest.raises(ValueError, match=match):
        TrackConfig(**bad)


def test_tracks_count_ghosts_and_the_truth_is_that_without_them():
    t, xy = gentle_walk(n=120, dt=0.05, seed=5)
    ghost = xy.clone()
    ghost[[30, 70, 71]] += torch.tensor([1.5, 2.0], dtype=torch.float64)
    seg = torch.zeros(len(t), dtype=torch.int64)
    keep = torch.ones(len(t), dtype=torch.bool)
    keep[[30, 70, 71]] = False
    for causal in (False, True):
        st = TrackConfig(h=0.2, accel_std=1.0, meas_std=0.05, causal=causal)
        (a,), sa = tracks_from_samples(seg, t, ghost, ["w"], st, "test")
        (b,), sb = tracks_from_samples(seg[keep], t[keep], xy[keep], ["w"], st, "test")
        assert sa["ghosts_gated"] == 3 and sb["ghosts_gated"] == 0 and a.meta["ghosts_gated"] == 3
        assert_close(a.states, b.states, atol=1e-8)


def _inject(rows: np.ndarray, idx, offset):
    rows = rows.copy()
    for i in idx:
        rows[i, 1:3] += offset
    return rows


def _max_dev(a, b, min_speed=0.3):
    pos = max(float((x.states[:, :2] - y.states[:, :2]).norm(dim=-1).max()) for x, y in zip(a.tracks, b.tracks))
    head = max(
        float((wrap_angle(x.states[:, 2] - y.states[:, 2]).abs() * (x.states[:, 3] > min_speed)).max())
        for x, y in zip(a.tracks, b.tracks)
    )
    return pos, head


@pytest.mark.skipif(not (SHARED / "sfu_store_nav").is_dir(), reason=f"SFU-Store-Nav data not found at {SHARED}")
def test_ghosts_injected_into_sfu_store_nav_are_counted_and_move_nothing(tmp_path):
    src = SHARED / "sfu_store_nav" / "vicon_hat_3_hat_3_translation.csv"
    rows = np.loadtxt(src, delimiter=",", max_rows=3000)
    g = np.random.default_rng(0)
    starts = np.arange(100, 2900, 140)[:20]
    idx = [int(i) for j, i in enumerate(starts) for i in ([i, i + 1] if j % 3 == 0 else [i])]  # singles and pairs
    offs = g.uniform(1.0, 3.0, (len(idx), 1)) * np.array([[1.0, -0.6]])
    dirty = rows.copy()
    dirty[idx, 1:3] += offs
    dirty[idx, 3] += 0.4  # a marker swap: another height too
    clean_f, dirty_f = tmp_path / "clean_translation.csv", tmp_path / "dirty_translation.csv"
    np.savetxt(clean_f, rows, delimiter=",", fmt="%.10f")
    np.savetxt(dirty_f, dirty, delimiter=",", fmt="%.10f")
    oc, tc = load_paired("sfu-store-nav", clean_f)
    od, td = load_paired("sfu-store-nav", dirty_f)
    assert oc.stats["ghosts_gated"] == tc.stats["ghosts_gated"] == 0
    assert od.stats["ghosts_gated"] == td.stats["ghosts_gated"] == len(idx)
    for a, b in ((oc, od), (tc, td)):
        pos, head = _max_dev(a, b)
        assert pos < 0.02 and head < 0.05, (pos, head)
    # without the gate the same ghosts move the causal track by decimetres and the truth by centimetres
    nog = load_paired("sfu-store-nav", dirty_f, gate_quantile=None)
    assert _max_dev(oc, nog[0])[0] > 0.2 and _max_dev(tc, nog[1])[0] > 0.05


@pytest.mark.skipif(
    not (SHARED / "eth_ucy" / "crowds_zara01.txt").is_file(), reason=f"ETH/UCY data not found at {SHARED}"
)
def test_ghosts_injected_into_eth_ucy_are_counted_and_move_little(tmp_path):
    src = SHARED / "eth_ucy" / "crowds_zara01.txt"
    rows = np.loadtxt(src)
    order = np.lexsort((rows[:, 0], rows[:, 1]))
    g = np.random.default_rng(1)
    idx = []
    for ped in np.unique(rows[:, 1])[::4]:  # one ghost in the middle of every 4th long enough track
        r = order[rows[order, 1] == ped]
        if len(r) >= 12 and np.all(np.diff(rows[r, 0]) == 10):
            idx.append(int(r[len(r) // 2]))
        if len(idx) == 25:
            break
    dirty = rows.copy()
    ang = g.uniform(0, 2 * np.pi, len(idx))
    dirty[idx, 2:4] += g.uniform(1.5, 3.0, (len(idx), 1)) * np.stack([np.cos(ang), np.sin(ang)], -1)
    clean_f, dirty_f = tmp_path / "clean.txt", tmp_path / "dirty.txt"
    np.savetxt(clean_f, rows, fmt="%.6f", delimiter="\t")
    np.savetxt(dirty_f, dirty, fmt="%.6f", delimiter="\t")
    oc, tc = load_paired("eth-ucy", clean_f)
    od, td = load_paired("eth-ucy", dirty_f)
    assert oc.stats["ghosts_gated"] == 0 and od.stats["ghosts_gated"] == td.stats["ghosts_gated"] == len(idx)
    pos_t, head_t = _max_dev(tc, td, min_speed=0.5)
    assert pos_t < 0.1 and head_t < 0.15, (pos_t, head_t)  # the truth: interpolated across the ghost
    # the causal estimate at a ghost's own frame is the prediction (2.5 Hz: decimetres off); elsewhere little
    pos_c, _ = _max_dev(oc, od)
    assert pos_c < 0.5, pos_c
    nog = load_paired("eth-ucy", dirty_f, gate_quantile=None)
    assert _max_dev(tc, nog[1])[0] > 0.5


@pytest.mark.skipif(
    not (SHARED / "sfu_store_nav").is_dir() or not (SHARED / "eth_ucy").is_dir(),
    reason=f"real data not found at {SHARED}",
)
def test_the_gate_leaves_the_real_files_alone():
    """On the shipped recordings the gate drops no sample (a genuine start of walking or a fast
    turn is never a ghost); see the README's data hygiene paragraph for every file."""
    for name, path in (
        ("sfu-store-nav", SHARED / "sfu_store_nav"),
        ("eth-ucy", SHARED / "eth_ucy" / "crowds_zara01.txt"),
    ):
        obs, truth = load_paired(name, path)
        assert obs.stats["ghosts_gated"] == truth.stats["ghosts_gated"] == 0
        assert obs.stats["gate_resets"] == 0


def test_measured_positions_at_the_steps():
    """Each step's measured position: the latest accepted sample since the step before, moved to
    the step by the estimate's velocity (the sample itself on the step); NaN in a gap; a ghost the
    gate holds back is not taken."""
    # 1 m/s along x; samples on the 0.2 s steps until 1.0 s, then off them (0.15 s before the next),
    # none in (2.0, 2.2], and a ghost at 1.3 s
    t = torch.tensor(
        [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.05, 1.25, 1.3, 1.45, 1.65, 1.85, 2.25, 2.4, 2.6], dtype=torch.float64
    )
    xy = torch.stack([t, torch.zeros_like(t)], -1)
    xy[8] = torch.tensor([6.0, 6.0], dtype=torch.float64)  # the ghost
    st = TrackConfig(h=0.2, meas_std=0.01, accel_std=1.0, causal=True)
    (tr,), stats = tracks_from_samples(torch.zeros(len(t), dtype=torch.int64), t, xy, ["a"], st, "test", "rec")
    assert stats["ghosts_gated"] == 1
    m = tr.measured
    assert m.shape == (len(tr), 2)
    assert torch.equal(m[:6], xy[:6])  # on the steps: the samples themselves
    k = {round(float(x), 6): i for i, x in enumerate(tr.times)}
    # the step at 1.2 takes the sample at 1.05, moved 0.15 s by the causal velocity (about 1 m/s)
    vel = tr.states[k[1.2], 3] * torch.stack([torch.cos(tr.states[k[1.2], 2]), torch.sin(tr.states[k[1.2], 2])])
    torch.testing.assert_close(m[k[1.2]], xy[6] + 0.15 * vel, atol=1e-9, rtol=0)
    # 1.4: the ghost at 1.3 is held back, so the sample at 1.25 (not the ghost) is moved to 1.4
    assert float(m[k[1.4], 0]) == pytest.approx(1.4, abs=0.02) and abs(float(m[k[1.4], 1])) < 0.05
    assert float(m[k[2.0], 0]) == pytest.approx(2.0, abs=0.02)  # 1.85 moved to 2.0
    assert bool(torch.isnan(m[k[2.2]]).all())  # no sample in (2.0, 2.2]: the gap
    assert float(m[k[2.4], 0]) == pytest.approx(2.4, abs=1e-12)
