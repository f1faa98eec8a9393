"""Tests of navintent_torch.data.smoothing: the batched Kalman/RTS smoother
against a dense least-squares reference and known trajectories, the
standing-still heading rule, and the bounded controls."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navintent_torch.data.smoothing import (
    _INIT_STD,
    UNRELIABLE_HEADING_STD,
    TrackSettings,
    controls_from_states,
    heading_from_velocity,
    kalman_rts_smooth,
    tracks_from_samples,
)
from navintent_torch.model.dynamics import step, wrap_angle


def assert_close(actual, expected, atol, rtol=0.0, msg=""):
    torch.testing.assert_close(torch.as_tensor(actual, dtype=torch.float64),
                               torch.as_tensor(expected, dtype=torch.float64), atol=atol, rtol=rtol, msg=msg)


def dense_reference(times, z, mask, accel_std, meas_std):
    """Posterior mean and marginal covariances of the same linear-Gaussian model
    by solving the joint normal equations of all T states at once (one axis)."""
    T = len(times)
    dt = np.r_[0.0, np.diff(times)]
    q = accel_std ** 2
    # exact discretization of the triple integrator driven by white jerk, written out independently
    F = np.array([[[1.0, d, d * d / 2], [0.0, 1.0, d], [0.0, 0.0, 1.0]] for d in dt])
    Q = np.array([q * np.array([[d ** 5 / 20, d ** 4 / 8, d ** 3 / 6],
                                [d ** 4 / 8, d ** 3 / 3, d ** 2 / 2],
                                [d ** 3 / 6, d ** 2 / 2, d]]) for d in dt])
    n = 3 * T
    A = np.zeros((n, n))
    b = np.zeros(n)
    first = int(np.argmax(mask))
    P0 = np.diag(np.square(_INIT_STD))
    m0 = np.array([z[first], 0.0, 0.0])
    # prior on s_0 (after the k=0 "prediction" with dt=0, which is the identity)
    P0i = np.linalg.inv(P0 + Q[0])
    A[:3, :3] += P0i
    b[:3] += P0i @ (F[0] @ m0)
    for k in range(1, T):  # s_k - F_k s_{k-1} ~ N(0, Q_k)
        Qi = np.linalg.inv(Q[k])
        J = np.zeros((3, n))
        J[:, 3 * k:3 * k + 3] = np.eye(3)
        J[:, 3 * k - 3:3 * k] = -F[k]
        A += J.T @ Qi @ J
    for k in range(T):
        if mask[k]:
            A[3 * k, 3 * k] += 1.0 / meas_std ** 2
            b[3 * k] += z[k] / meas_std ** 2
    mean = np.linalg.solve(A, b).reshape(T, 3)
    cov = np.linalg.inv(A)
    marg = np.stack([cov[3 * k:3 * k + 3, 3 * k:3 * k + 3] for k in range(T)])
    return mean, marg


@pytest.mark.parametrize("with_gaps", [False, True])
def test_smoother_matches_dense_least_squares(with_gaps):
    g = torch.Generator().manual_seed(0)
    T = 14
    times = torch.cumsum(0.05 + 0.3 * torch.rand(T, generator=g, dtype=torch.float64), 0)
    xy = torch.randn(T, 2, generator=g, dtype=torch.float64)
    mask = torch.ones(T, dtype=torch.bool)
    if with_gaps:
        mask[[3, 4, 9]] = False  # unobserved interior samples
    pos, vel, acc, cov = kalman_rts_smooth(times[None], xy[None], mask[None], accel_std=0.7, meas_std=0.3,
                                           return_cov=True)
    for axis in range(2):
        mean, marg = dense_reference(times.numpy(), xy[:, axis].numpy(), mask.numpy(), 0.7, 0.3)
        assert_close(pos[0, :, axis], mean[:, 0], atol=1e-8)
        assert_close(vel[0, :, axis], mean[:, 1], atol=1e-8)
        assert_close(acc[0, :, axis], mean[:, 2], atol=1e-8)
        assert_close(cov[0], marg, atol=1e-8)


def test_batch_with_padding_equals_single_tracks():
    g = torch.Generator().manual_seed(1)
    lens = [9, 4, 6]
    rows = []
    for L in lens:
        t = torch.cumsum(0.1 + 0.2 * torch.rand(L, generator=g, dtype=torch.float64), 0) + 100.0
        rows.append((t, torch.randn(L, 2, generator=g, dtype=torch.float64)))
    Tm = max(lens)
    times = torch.stack([torch.cat([t, t[-1].repeat(Tm - len(t))]) for t, _ in rows])
    xy = torch.stack([torch.cat([p, torch.full((Tm - len(p), 2), float("nan"), dtype=torch.float64)])
                      for _, p in rows])
    mask = torch.arange(Tm)[None, :] < torch.tensor(lens)[:, None]
    pos_b, vel_b, acc_b = kalman_rts_smooth(times, xy, mask, accel_std=1.0, meas_std=0.1)
    for i, (t, p) in enumerate(rows):
        pos, vel, acc = kalman_rts_smooth(t[None], p[None], None, accel_std=1.0, meas_std=0.1)
        L = lens[i]
        assert_close(pos_b[i, :L], pos[0], atol=1e-10)
        assert_close(vel_b[i, :L], vel[0], atol=1e-10)
        assert_close(acc_b[i, :L], acc[0], atol=1e-10)
    assert torch.isfinite(pos_b).all()


def test_constant_acceleration_path_recovered_well_below_noise():
    g = torch.Generator().manual_seed(2)
    T = 400
    dt = 0.005 + 0.02 * torch.rand(T, generator=g, dtype=torch.float64)  # irregular, ~80 Hz
    t = torch.cumsum(dt, 0) - dt[0]
    p0, v0, a0 = torch.tensor([1.0, -2.0]), torch.tensor([0.3, 0.8]), torch.tensor([0.4, -0.2])
    truth = p0 + v0 * t[:, None] + 0.5 * a0 * t[:, None] ** 2
    noise = 0.02
    z = truth + noise * torch.randn(T, 2, generator=g, dtype=torch.float64)
    pos, vel, acc = kalman_rts_smooth(t[None], z[None], accel_std=0.2, meas_std=noise)
    rmse = (pos[0] - truth).pow(2).sum(-1).mean().sqrt()
    assert rmse < 0.3 * noise
    vtrue = v0 + a0 * t[:, None]
    inner = slice(20, T - 20)
    assert (vel[0, inner] - vtrue[inner]).norm(dim=-1).max() < 0.05
    assert (acc[0, inner] - a0).norm(dim=-1).max() < 0.2


def test_noisy_circle_speed_and_heading():
    g = torch.Generator().manual_seed(3)
    R, w = 2.0, 0.5  # speed 1 m/s, turn rate 0.5 rad/s
    t = torch.arange(0, 12, 1 / 50, dtype=torch.float64)
    truth = R * torch.stack([torch.cos(w * t), torch.sin(w * t)], -1)
    z = truth + 0.01 * torch.randn(truth.shape, generator=g, dtype=torch.float64)
    # the circle's jerk is R w^3 = 0.25 m/s^3: accel_std of that order
    pos, vel, _ = kalman_rts_smooth(t[None], z[None], accel_std=0.3, meas_std=0.01)
    inner = slice(25, -25)
    assert (pos[0] - truth).norm(dim=-1)[inner].max() < 0.008
    speed = vel[0].norm(dim=-1)[inner]
    assert_close(speed, torch.full_like(speed, R * w), atol=0.03)
    heading = torch.atan2(vel[0, :, 1], vel[0, :, 0])[inner]
    assert wrap_angle(heading - (w * t[inner] + math.pi / 2)).abs().max() < 0.03


@pytest.mark.parametrize("bad, match", [
    ("decreasing", "non-decreasing"), ("nan_obs", "NaN"), ("no_obs", "no observed"), ("shape", "shape")])
def test_smoother_rejects_bad_input(bad, match):
    t = torch.tensor([[0.0, 0.1, 0.2]], dtype=torch.float64)
    p = torch.zeros(1, 3, 2, dtype=torch.float64)
    m = torch.ones(1, 3, dtype=torch.bool)
    if bad == "decreasing":
        t = torch.tensor([[0.0, 0.2, 0.1]], dtype=torch.float64)
    elif bad == "nan_obs":
        p[0, 1, 0] = float("nan")
    elif bad == "no_obs":
        m[:] = False
    elif bad == "shape":
        p = torch.zeros(1, 3, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match=match):
        kalman_rts_smooth(t, p, m)


def test_smoother_keeps_dtype():
    t = torch.linspace(0, 1, 11, dtype=torch.float64)[None]
    p = torch.stack([t[0], 2 * t[0]], -1)[None].float()
    pos, vel, acc = kalman_rts_smooth(t, p, meas_std=0.01)
    assert pos.dtype == vel.dtype == acc.dtype == torch.float32
    assert_close(vel[0, 5], [1.0, 2.0], atol=0.02)


def test_heading_hand_case():
    vel = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.05, 0.05], [0.0, 1.0], [0.0, 0.0]],
                        [[0.01, 0.0], [0.0, 0.02], [0.0, 0.0], [0.1, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    var = torch.full((2, 5), 0.01, dtype=torch.float64)
    theta, rel, std = heading_from_velocity(vel, None, 0.15, var)
    assert rel.tolist() == [[False, True, False, True, False], [False] * 5]
    assert_close(theta[0], [0.0, 0.0, 0.0, math.pi / 2, math.pi / 2], atol=1e-12)
    assert_close(theta[1], torch.zeros(5), atol=0)  # never reliable: 0
    assert_close(std[0], [UNRELIABLE_HEADING_STD, 0.1, UNRELIABLE_HEADING_STD, 0.1, UNRELIABLE_HEADING_STD],
                 atol=1e-12)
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
    theta_obs = torch.tensor([[0.0, 0.1, 0.2, math.pi / 2 + 0.2, math.pi / 2 + 0.2, math.pi / 2 + 0.2, 3.0, -3.0]],
                             dtype=torch.float64)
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
    st = TrackSettings(h=0.2, meas_std=0.01, accel_std=1.0)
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
        TrackSettings(min_steps=1)


def test_process_noise_matches_van_loan():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    from navintent_torch.data.smoothing import _ca_matrices

    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    G = np.array([[0.0], [0.0], [1.0]])
    q, d = 0.49, 0.37
    M = np.block([[-A, G @ G.T * q], [np.zeros((3, 3)), A.T]]) * d
    E = scipy_linalg.expm(M)
    F_ref = E[3:, 3:].T
    Q_ref = F_ref @ E[:3, 3:]
    F, Q = _ca_matrices(torch.tensor(d, dtype=torch.float64), q)
    assert_close(F, F_ref, atol=1e-12)
    assert_close(Q, Q_ref, atol=1e-12)


# ---------------------------------------------------------------- causal mode

def random_samples(seed, B=2, T=30, gaps=True):
    g = torch.Generator().manual_seed(seed)
    # steps of 0.05-0.35 s: the dense reference inverts Q (~dt^5), ill-conditioned for much shorter steps
    times = torch.cumsum(0.05 + 0.3 * torch.rand(B, T, generator=g, dtype=torch.float64), 1)
    xy = torch.cumsum(0.3 * torch.randn(B, T, 2, generator=g, dtype=torch.float64), 1)
    mask = torch.ones(B, T, dtype=torch.bool)
    if gaps:
        mask[:, 1:] = torch.rand(B, T - 1, generator=g) > 0.3  # unobserved samples (grid-like), first observed
    return times, xy, mask


@pytest.mark.parametrize("with_gaps", [False, True])
def test_causal_filter_matches_prefix_posterior(with_gaps):
    # the filtered estimate at k is the posterior at k given the observations 0..k only: the dense
    # least-squares solution of the prefix problem, read at its last state
    times, xy, mask = random_samples(4, B=1, T=10, gaps=with_gaps)
    pos, vel, acc, cov = kalman_rts_smooth(times, xy, mask, accel_std=0.8, meas_std=0.2, return_cov=True, causal=True)
    for k in range(10):
        for axis in range(2):
            mean, marg = dense_reference(times[0, :k + 1].numpy(), xy[0, :k + 1, axis].numpy(),
                                         mask[0, :k + 1].numpy(), 0.8, 0.2)
            assert_close(pos[0, k, axis], mean[-1, 0], atol=1e-8)
            assert_close(vel[0, k, axis], mean[-1, 1], atol=1e-8)
            assert_close(acc[0, k, axis], mean[-1, 2], atol=1e-8)
            assert_close(cov[0, k], marg[-1], atol=1e-8)
    # the smoother's last estimate is the filter's (nothing comes after it); earlier ones differ
    spos = kalman_rts_smooth(times, xy, mask, accel_std=0.8, meas_std=0.2)[0]
    assert_close(spos[0, -1], pos[0, -1], atol=1e-10)
    assert (spos[0, :-1] - pos[0, :-1]).abs().max() > 1e-3


@pytest.mark.parametrize("cut", [0, 6, 17, 28])
def test_causal_estimate_ignores_future_observations(cut):
    times, xy, mask = random_samples(5)
    g = torch.Generator().manual_seed(cut)
    xy2, mask2 = xy.clone(), mask.clone()
    xy2[:, cut + 1:] += 5.0 * torch.randn(xy2[:, cut + 1:].shape, generator=g, dtype=torch.float64)
    mask2[:, cut + 1:] = ~mask2[:, cut + 1:]  # observed <-> unobserved after the cut
    xy2[~mask2] = float("nan")  # unobserved values are never read
    kw = dict(accel_std=1.0, meas_std=0.1, return_cov=True)
    a = kalman_rts_smooth(times, xy, mask, causal=True, **kw)
    b = kalman_rts_smooth(times, xy2, mask2, causal=True, **kw)
    for x, y in zip(a, b):
        assert torch.equal(x[:, :cut + 1], y[:, :cut + 1])  # bit for bit
        assert (x[:, cut + 1:] - y[:, cut + 1:]).abs().max() > 1e-3  # the perturbation does reach the future
    # the smoother, by design, does look ahead
    sa = kalman_rts_smooth(times, xy, mask, **kw)[0]
    sb = kalman_rts_smooth(times, xy2, mask2, **kw)[0]
    assert (sa[:, :cut + 1] - sb[:, :cut + 1]).abs().max() > 1e-3


def test_causal_needs_first_sample_observed():
    times, xy, mask = random_samples(6, B=3, T=5, gaps=False)
    mask[1, 0] = False
    kalman_rts_smooth(times, xy, mask)  # the smoother accepts it
    with pytest.raises(ValueError, match="track 1 starts unobserved"):
        kalman_rts_smooth(times, xy, mask, causal=True)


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
        st = TrackSettings(h=0.2, accel_std=0.5, meas_std=noise, causal=causal)
        (tr,), stats = tracks_from_samples(seg, t, z, ["walk"], st, "test")
        assert stats["causal"] is causal and tr.meta["estimate"] == ("causal" if causal else "smoothed")
        tt = tr.times
        walk = tt > 4.5
        ramp = (tt > 2.2) & (tt < 3.25)  # speeding up: the true speed is 0.8 (t - 2)
        pos_err = (tr.states[:, :2] - truth(tt)).norm(dim=-1)[walk]
        err[causal] = dict(pos=pos_err.pow(2).mean().sqrt(),
                           heading=wrap_angle(tr.states[walk, 2] - phi).pow(2).mean().sqrt(),
                           speed=(tr.states[walk, 3] - 1.0).pow(2).mean().sqrt(),
                           lag=(tr.states[ramp, 3] - 0.8 * (tt[ramp] - 2)).mean())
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
from navintent_torch.data.smoothing import (  # noqa: E402
    GATE_QUANTILE,
    KalmanState,
    chi2_2_quantile,
    kalman_gate_step,
)

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def gentle_walk(n=60, dt=0.1, seed=0):
    """A person walking a gentle curve at about 1.2 m/s, sampled every ``dt`` s with 2 cm noise."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n, dtype=torch.float64) * dt
    xy = torch.stack([1.2 * t, 0.5 * torch.sin(0.3 * t)], -1) + 0.02 * torch.randn(n, 2, generator=g,
                                                                                    dtype=torch.float64)
    return t, xy


def test_chi2_quantile_is_the_closed_form():
    # P(chi2_2 > x) = exp(-x / 2)
    for q in (0.9, 0.999, 0.9999):
        assert math.isclose(math.exp(-chi2_2_quantile(q) / 2), 1 - q, rel_tol=1e-12)
    with pytest.raises(ValueError):
        chi2_2_quantile(1.0)


@pytest.mark.parametrize("causal", [True, False])
def test_a_ghost_is_exactly_an_unobserved_sample(causal):
    """Gating a ghost is dropping it: the estimates are those without that sample (as an
    unobserved time), to round-off, in the causal filter and in the smoother alike."""
    t, xy = gentle_walk()
    ghost = xy.clone()
    ghost[25] += torch.tensor([2.0, -1.5], dtype=torch.float64)
    ghost[40:42] += torch.tensor([-1.0, 2.5], dtype=torch.float64)  # a pair
    kw = dict(accel_std=1.0, meas_std=0.05, causal=causal)
    pos, vel, _, gate = kalman_rts_smooth(t[None], ghost[None], gate_quantile=GATE_QUANTILE, return_gate=True, **kw)
    assert gate["gated"][0].nonzero().squeeze(1).tolist() == [25, 40, 41]
    assert not gate["reset"].any() and not gate["released"].any()
    mask = torch.ones(1, len(t), dtype=torch.bool)
    mask[0, [25, 40, 41]] = False
    ref_pos, ref_vel, _ = kalman_rts_smooth(t[None], xy[None], mask, **kw)
    assert_close(pos, ref_pos, atol=1e-9)
    assert_close(vel, ref_vel, atol=1e-9)
    # without the gate the ghost moves the estimates by decimetres (causal) to metres (smoothed)
    raw = kalman_rts_smooth(t[None], ghost[None], **kw)[0]
    assert float((raw - ref_pos).norm(dim=-1).max()) > 0.3


def test_a_real_jump_is_not_locked_out():
    """Three outliers in a row are the person, not a ghost: the filter re-starts with them (they are
    not counted as ghosts) and follows the new position."""
    t, xy = gentle_walk()
    jump = xy.clone()
    jump[30:] += torch.tensor([0.0, 3.0], dtype=torch.float64)
    pos, _, _, gate = kalman_rts_smooth(t[None], jump[None], accel_std=1.0, meas_std=0.05, causal=True,
                                        gate_quantile=GATE_QUANTILE, return_gate=True)
    assert gate["reset"][0].nonzero().squeeze(1).tolist() == [32]
    assert gate["released"][0].nonzero().squeeze(1).tolist() == [30, 31] and not gate["gated"].any()
    assert float((pos[0, 33:] - jump[33:]).norm(dim=-1).max()) < 0.2  # following the new position
    # a track that starts moving fast (a start of walking) loses no sample
    t2 = torch.arange(40, dtype=torch.float64) * 0.4
    v = torch.clamp(t2 - 4.0, 0.0, 1.5)  # standing, then up to 1.5 m/s in 1.5 s
    walk = torch.stack([torch.cumsum(v * 0.4, 0), torch.zeros_like(t2)], -1)
    g2 = kalman_rts_smooth(t2[None], walk[None], accel_std=1.0, meas_std=0.05, causal=True,
                           gate_quantile=GATE_QUANTILE, return_gate=True)[-1]
    assert not (g2["gated"] | g2["reset"]).any()


def test_the_streaming_step_is_the_whole_track_filter_and_batches_like_its_members():
    t, xy = gentle_walk(seed=3)
    ghost = xy.clone()
    ghost[[12, 33, 34]] += 3.0
    ghost[45:] += torch.tensor([-2.5, 0.0], dtype=torch.float64)  # a jump
    pos_all = kalman_rts_smooth(t[None], ghost[None], accel_std=1.0, meas_std=0.05, causal=True,
                                gate_quantile=GATE_QUANTILE)[0][0]
    # two people at once, the second the first one mirrored, one detection at a time
    both = torch.stack([ghost, -ghost])
    st = KalmanState.start(both[:, 0])
    out, acc = [], []
    for k in range(len(t)):
        dt = 0.0 if k == 0 else float(t[k] - t[k - 1])
        st, step_ = kalman_gate_step(st, both[:, k], None, dt, accel_std=1.0, meas_std=0.05)
        out.append(st.x[:, :, 0])
        acc.append(step_.accepted)
    out, acc = torch.stack(out, 1), torch.stack(acc, 1)
    assert_close(out[0], pos_all, atol=1e-10)
    assert_close(out[1], -pos_all, atol=1e-10)
    assert not acc[0, [12, 33, 34, 45, 46]].any() and acc[0, 47]


@pytest.mark.parametrize("bad,match", [
    (dict(gate_quantile=1.0), "gate_quantile"), (dict(gate_quantile=0), "gate_quantile"),
    (dict(gate_max_rejections=0), "gate_max_rejections"), (dict(gate_max_rejections=2.5), "gate_max_rejections"),
    (dict(gate_std=-0.1), "gate_std"), (dict(gate_std=float("nan")), "gate_std"),
])
def test_gate_settings_are_checked(bad, match):
    with pytest.raises(ValueError, match=match):
        TrackSettings(**bad)


def test_gate_step_refuses_bad_input():
    st = KalmanState.start(torch.zeros(2, 2, dtype=torch.float64))
    z = torch.zeros(2, 2, dtype=torch.float64)
    for kw, match in ((dict(dt=-0.1), "dt"), (dict(dt=float("nan")), "dt"), (dict(positions=torch.zeros(3, 2)), "positions"),
                      (dict(observed=torch.ones(2)), "observed"), (dict(max_rejections=5), "held-back")):
        args = dict(state=st, positions=z, observed=None, dt=0.1)
        args.update(kw)
        with pytest.raises(ValueError, match=match):
            kalman_gate_step(**args)
    with pytest.raises(TypeError):
        kalman_gate_step("state", z, None, 0.1)


def test_tracks_count_ghosts_and_the_truth_is_that_without_them():
    t, xy = gentle_walk(n=120, dt=0.05, seed=5)
    ghost = xy.clone()
    ghost[[30, 70, 71]] += torch.tensor([1.5, 2.0], dtype=torch.float64)
    seg = torch.zeros(len(t), dtype=torch.int64)
    keep = torch.ones(len(t), dtype=torch.bool)
    keep[[30, 70, 71]] = False
    for causal in (False, True):
        st = TrackSettings(h=0.2, accel_std=1.0, meas_std=0.05, causal=causal)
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
    head = max(float((wrap_angle(x.states[:, 2] - y.states[:, 2]).abs() * (x.states[:, 3] > min_speed)).max())
               for x, y in zip(a.tracks, b.tracks))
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


@pytest.mark.skipif(not (SHARED / "eth_ucy" / "crowds_zara01.txt").is_file(),
                    reason=f"ETH/UCY data not found at {SHARED}")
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


@pytest.mark.skipif(not (SHARED / "sfu_store_nav").is_dir() or not (SHARED / "eth_ucy").is_dir(),
                    reason=f"real data not found at {SHARED}")
def test_the_gate_leaves_the_real_files_alone():
    """On the shipped recordings the gate drops no sample (a genuine start of walking or a fast
    turn is never a ghost); see the README's data hygiene paragraph for every file."""
    for name, path in (("sfu-store-nav", SHARED / "sfu_store_nav"), ("eth-ucy", SHARED / "eth_ucy" / "crowds_zara01.txt")):
        obs, truth = load_paired(name, path)
        assert obs.stats["ghosts_gated"] == truth.stats["ghosts_gated"] == 0
        assert obs.stats["gate_resets"] == 0
