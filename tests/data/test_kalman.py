"""Tests of navintent_torch.data.kalman: the batched Kalman/RTS smoother
against a dense least-squares reference and known trajectories, the causal
filter, and the innovation gate against ghosts (one causal step and whole
tracks)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from walk_helpers import assert_close, gentle_walk

from navintent_torch.data.kalman import (
    _INIT_STD,
    GATE_QUANTILE,
    KalmanState,
    chi2_2_quantile,
    kalman_gate_step,
    kalman_rts_smooth,
)
from navintent_torch.model.dynamics import wrap_angle


def dense_reference(times, z, mask, accel_std, meas_std):
    """Posterior mean and marginal covariances of the same linear-Gaussian model
    by solving the joint normal equations of all T states at once (one axis)."""
    T = len(times)
    dt = np.r_[0.0, np.diff(times)]
    q = accel_std**2
    # exact discretization of the triple integrator driven by white jerk, written out independently
    F = np.array([[[1.0, d, d * d / 2], [0.0, 1.0, d], [0.0, 0.0, 1.0]] for d in dt])
    Q = np.array(
        [
            q * np.array([[d**5 / 20, d**4 / 8, d**3 / 6], [d**4 / 8, d**3 / 3, d**2 / 2], [d**3 / 6, d**2 / 2, d]])
            for d in dt
        ]
    )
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
        J[:, 3 * k : 3 * k + 3] = np.eye(3)
        J[:, 3 * k - 3 : 3 * k] = -F[k]
        A += J.T @ Qi @ J
    for k in range(T):
        if mask[k]:
            A[3 * k, 3 * k] += 1.0 / meas_std**2
            b[3 * k] += z[k] / meas_std**2
    mean = np.linalg.solve(A, b).reshape(T, 3)
    cov = np.linalg.inv(A)
    marg = np.stack([cov[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] for k in range(T)])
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
    pos, vel, acc, cov = kalman_rts_smooth(
        times[None], xy[None], mask[None], accel_std=0.7, meas_std=0.3, return_cov=True
    )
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
    xy = torch.stack([torch.cat([p, torch.full((Tm - len(p), 2), float("nan"), dtype=torch.float64)]) for _, p in rows])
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


@pytest.mark.parametrize(
    "bad, match", [("decreasing", "non-decreasing"), ("nan_obs", "NaN"), ("no_obs", "no observed"), ("shape", "shape")]
)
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


def test_process_noise_matches_van_loan():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    from navintent_torch.data.kalman import _ca_matrices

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
            mean, marg = dense_reference(
                times[0, : k + 1].numpy(), xy[0, : k + 1, axis].numpy(), mask[0, : k + 1].numpy(), 0.8, 0.2
            )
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
    xy2[:, cut + 1 :] += 5.0 * torch.randn(xy2[:, cut + 1 :].shape, generator=g, dtype=torch.float64)
    mask2[:, cut + 1 :] = ~mask2[:, cut + 1 :]  # observed <-> unobserved after the cut
    xy2[~mask2] = float("nan")  # unobserved values are never read
    kw = dict(accel_std=1.0, meas_std=0.1, return_cov=True)
    a = kalman_rts_smooth(times, xy, mask, causal=True, **kw)
    b = kalman_rts_smooth(times, xy2, mask2, causal=True, **kw)
    for x, y in zip(a, b):
        assert torch.equal(x[:, : cut + 1], y[:, : cut + 1])  # bit for bit
        assert (x[:, cut + 1 :] - y[:, cut + 1 :]).abs().max() > 1e-3  # the perturbation does reach the future
    # the smoother, by design, does look ahead
    sa = kalman_rts_smooth(times, xy, mask, **kw)[0]
    sb = kalman_rts_smooth(times, xy2, mask2, **kw)[0]
    assert (sa[:, : cut + 1] - sb[:, : cut + 1]).abs().max() > 1e-3


def test_causal_needs_first_sample_observed():
    times, xy, mask = random_samples(6, B=3, T=5, gaps=False)
    mask[1, 0] = False
    kalman_rts_smooth(times, xy, mask)  # the smoother accepts it
    with pytest.raises(ValueError, match="track 1 starts unobserved"):
        kalman_rts_smooth(times, xy, mask, causal=True)


# ---------------------------------------------------------------- the innovation gate (ghosts)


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
    pos, _, _, gate = kalman_rts_smooth(
        t[None], jump[None], accel_std=1.0, meas_std=0.05, causal=True, gate_quantile=GATE_QUANTILE, return_gate=True
    )
    assert gate["reset"][0].nonzero().squeeze(1).tolist() == [32]
    assert gate["released"][0].nonzero().squeeze(1).tolist() == [30, 31] and not gate["gated"].any()
    assert float((pos[0, 33:] - jump[33:]).norm(dim=-1).max()) < 0.2  # following the new position
    # a track that starts moving fast (a start of walking) loses no sample
    t2 = torch.arange(40, dtype=torch.float64) * 0.4
    v = torch.clamp(t2 - 4.0, 0.0, 1.5)  # standing, then up to 1.5 m/s in 1.5 s
    walk = torch.stack([torch.cumsum(v * 0.4, 0), torch.zeros_like(t2)], -1)
    g2 = kalman_rts_smooth(
        t2[None], walk[None], accel_std=1.0, meas_std=0.05, causal=True, gate_quantile=GATE_QUANTILE, return_gate=True
    )[-1]
    assert not (g2["gated"] | g2["reset"]).any()


def test_the_streaming_step_is_the_whole_track_filter_and_batches_like_its_members():
    t, xy = gentle_walk(seed=3)
    ghost = xy.clone()
    ghost[[12, 33, 34]] += 3.0
    ghost[45:] += torch.tensor([-2.5, 0.0], dtype=torch.float64)  # a jump
    pos_all = kalman_rts_smooth(
        t[None], ghost[None], accel_std=1.0, meas_std=0.05, causal=True, gate_quantile=GATE_QUANTILE
    )[0][0]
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


def test_gate_step_refuses_bad_input():
    st = KalmanState.start(torch.zeros(2, 2, dtype=torch.float64))
    z = torch.zeros(2, 2, dtype=torch.float64)
    for kw, match in (
        (dict(dt=-0.1), "dt"),
        (dict(dt=float("nan")), "dt"),
        (dict(positions=torch.zeros(3, 2)), "positions"),
        (dict(observed=torch.ones(2)), "observed"),
        (dict(max_rejections=5), "held-back"),
    ):
        args = dict(state=st, positions=z, observed=None, dt=0.1)
        args.update(kw)
        with pytest.raises(ValueError, match=match):
            kalman_gate_step(**args)
    with pytest.raises(TypeError):
        kalman_gate_step("state", z, None, 0.1)


def test_the_old_home_still_exports_the_kalman_names():
    """navintent_torch.data.smoothing re-exports the Kalman front end (its home is .kalman): the
    same objects, and every name of its __all__ resolves."""
    from navintent_torch.data import kalman, smoothing

    for name in kalman.__all__:
        assert getattr(smoothing, name) is getattr(kalman, name), name
    for name in smoothing.__all__:
        assert hasattr(smoothing, name), name
