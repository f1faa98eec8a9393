"""The noise bank: each hypothesis's filter against the joint Gaussian of the positions (an
independent reference), invariances, the posterior's choice, the start draws' moments, the
forecast start of a HumanModel and bad input."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from navintent_torch import FilterConfig, ForecastConfig, HumanModel, TrajectoryRNG
from navintent_torch.data.synthetic import make_dataset
from navintent_torch.inference.noise_bank import (
    DEFAULT_NOISE_BANK,
    NoiseBankConfig,
    noise_bank_posterior,
)
from navintent_torch.testing import assert_close


def _joint_reference(z: torch.Tensor, dt: float, sa: float, sr: float, v0: float):
    """One axis, by the joint Gaussian: ``(log N(z_1..n-1 | z_0), mean (p, v) at n-1, cov)`` of
    the model x_k = F x_{k-1} + w_k, z_k = p_k + e_k, x_0 ~ N((z_0, 0), diag(sr^2, v0^2)); NaN
    entries are not measured (leading ones dropped: the model starts at the first measured one)."""
    z = z[int(torch.isfinite(z).nonzero()[0]) :]
    n = z.shape[0]
    meas = [k for k in range(1, n) if math.isfinite(float(z[k]))]
    F = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=torch.float64)
    Q = sa**2 * torch.tensor([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]], dtype=torch.float64)
    P0 = torch.diag(torch.tensor([sr**2, v0**2], dtype=torch.float64))
    # the stacked states X = (x_0, ..., x_{n-1}) as a linear map of (x_0, w_1, ..., w_{n-1})
    A = torch.zeros(2 * n, 2 * n, dtype=torch.float64)
    for k in range(n):
        for j in range(k + 1):
            A[2 * k : 2 * k + 2, 2 * j : 2 * j + 2] = torch.linalg.matrix_power(F, k - j)
    S_src = torch.block_diag(P0, *([Q] * (n - 1)))
    cov_X = A @ S_src @ A.T
    mean_X = A @ torch.cat(
        [torch.tensor([float(z[0]), 0.0], dtype=torch.float64), torch.zeros(2 * (n - 1), dtype=torch.float64)]
    )
    m = len(meas)
    last = slice(2 * (n - 1), 2 * n)
    if m == 0:
        return torch.tensor(0.0, dtype=torch.float64), mean_X[last], cov_X[last, last]
    Hp = torch.zeros(m, 2 * n, dtype=torch.float64)
    for i, k in enumerate(meas):
        Hp[i, 2 * k] = 1.0
    cov_z = Hp @ cov_X @ Hp.T + sr**2 * torch.eye(m, dtype=torch.float64)
    mean_z = Hp @ mean_X
    zm = z[meas]
    ll = torch.distributions.MultivariateNormal(mean_z, cov_z).log_prob(zm)
    cross = cov_X[last] @ Hp.T  # (2, m)
    gain = torch.linalg.solve(cov_z, cross.T).T
    mean = mean_X[last] + gain @ (zm - mean_z)
    cov = cov_X[last, last] - gain @ cross.T
    return ll, mean, cov


def _assert_each_hypothesis_is_the_joint_gaussian(est, xy: torch.Tensor, s, dt: float = 0.4):
    """Row 0 of ``est`` against :func:`_joint_reference` of ``xy (n, 2)`` (NaN: missed), for every
    hypothesis of ``s``: the log-evidence, and per axis the posterior mean and covariance."""
    sa, sr = s.grid()
    for j in range(s.n_hypotheses):
        ll = 0.0
        for a in range(2):
            lla, mean, cov = _joint_reference(xy[:, a], dt, float(sa[j]), float(sr[j]), s.velocity_std)
            ll += lla
            assert_close(est.mean[0, j, a], mean, atol=1e-9, rtol=1e-9)
            assert_close(est.cov[0, j], cov, atol=1e-10, rtol=1e-8)
        assert float(est.log_evidence[0, j]) == pytest.approx(float(ll), abs=1e-9)


def test_each_hypothesis_is_the_joint_gaussian():
    g = torch.Generator().manual_seed(0)
    t = torch.arange(8, dtype=torch.float64) * 0.4
    xy = torch.stack([1.1 * t + 0.3, -0.4 * t + 0.1 * t**2], -1) + 0.03 * torch.randn(
        8, 2, generator=g, dtype=torch.float64
    )
    s = NoiseBankConfig(accel_stds=(0.1, 1.5), meas_stds=(0.005, 0.08), velocity_std=1.2)
    est = noise_bank_posterior(xy[None], 0.4, s)
    _assert_each_hypothesis_is_the_joint_gaussian(est, xy, s)
    post = torch.softmax(est.log_evidence[0], -1)  # uniform prior
    assert_close(est.log_post[0].exp(), post, atol=1e-12, rtol=0)


def test_missed_measurements_are_predicted_through():
    """NaN rows: the filters predict through them (the joint Gaussian without those measurements),
    leading ones as if the window began later; a batch with and without gaps equals its members."""
    g = torch.Generator().manual_seed(2)
    t = torch.arange(8, dtype=torch.float64) * 0.4
    xy = torch.stack([1.1 * t + 0.3, -0.4 * t + 0.1 * t**2], -1) + 0.03 * torch.randn(
        8, 2, generator=g, dtype=torch.float64
    )
    gappy = xy.clone()
    gappy[[0, 1, 4, 6]] = math.nan  # two leading, two inside
    s = NoiseBankConfig(accel_stds=(0.1, 1.5), meas_stds=(0.005, 0.08), velocity_std=1.2)
    est = noise_bank_posterior(torch.stack([gappy, xy]), 0.4, s)
    _assert_each_hypothesis_is_the_joint_gaussian(est, gappy, s)
    full = noise_bank_posterior(xy[None], 0.4, s)  # the gap-free row as computed alone (shared covariance)
    for f in ("log_post", "mean", "cov", "log_evidence"):
        assert_close(getattr(est, f)[1:], getattr(full, f), atol=1e-12, rtol=1e-12)
    # leading NaNs: the same as the shorter window
    late = noise_bank_posterior(gappy[None, 2:], 0.4, s)
    assert_close(est.log_post[:1], late.log_post, atol=1e-12, rtol=0)
    assert_close(est.mean[:1], late.mean, atol=1e-12, rtol=0)


def test_prior_enters_the_posterior():
    xy = torch.randn(3, 6, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    lp = (0.0, -1.0, -2.0, math.log(0.5))
    s = NoiseBankConfig(accel_stds=(0.2, 2.0), meas_stds=(0.01, 0.1), log_prior=lp)
    est = noise_bank_posterior(xy, 0.4, s)
    ref = torch.log_softmax(est.log_evidence + torch.tensor(lp, dtype=torch.float64), -1)
    assert_close(est.log_post, ref, atol=1e-9, rtol=1e-12)


def test_smooth_tracks_pick_small_noise_and_jittery_ones_large():
    g = torch.Generator().manual_seed(2)
    t = torch.arange(8, dtype=torch.float64) * 0.4
    line = torch.stack([1.2 * t, 0.3 * t], -1)
    smooth = line + 0.002 * torch.randn(8, 2, generator=g, dtype=torch.float64)
    jitter = line + 0.1 * torch.randn(8, 2, generator=g, dtype=torch.float64)
    est = noise_bank_posterior(torch.stack([smooth, jitter]), 0.4)
    _, sr = DEFAULT_NOISE_BANK.grid()
    r = (est.log_post.exp() * sr).sum(-1)
    assert float(r[0]) < 0.01 < 0.05 < float(r[1])
    _, v = est.mean_state()
    assert_close(v[0], torch.tensor([1.2, 0.3], dtype=torch.float64), atol=0.02, rtol=0)
    # the jittery track's velocity is smoothed: closer to the truth than its last step
    last = (jitter[-1] - jitter[-2]) / 0.4
    truth = torch.tensor([1.2, 0.3], dtype=torch.float64)
    assert float((v[1] - truth).norm()) < float((last - truth).norm())


def test_translation_and_rotation_invariance():
    xy = torch.randn(4, 8, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64).cumsum(1) * 0.3
    c, s_ = math.cos(0.7), math.sin(0.7)
    R = torch.tensor([[c, -s_], [s_, c]], dtype=torch.float64)
    shift = torch.tensor([5.0, -3.0], dtype=torch.float64)
    a = noise_bank_posterior(xy, 0.4)
    b = noise_bank_posterior(xy @ R.T + shift, 0.4)
    assert_close(a.log_post, b.log_post, atol=1e-8, rtol=0)
    pa, va = a.mean_state()
    pb, vb = b.mean_state()
    assert_close(pb, pa @ R.T + shift, atol=1e-9, rtol=0)
    assert_close(vb, va @ R.T, atol=1e-9, rtol=0)


def test_window_and_a_single_position():
    xy = torch.randn(2, 12, 2, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    a = noise_bank_posterior(xy, 0.4)
    b = noise_bank_posterior(xy[:, -DEFAULT_NOISE_BANK.window :], 0.4)
    assert_close(a.log_post, b.log_post, atol=1e-13, rtol=0)
    one = noise_bank_posterior(xy[:, -1:], 0.4)
    assert_close(one.log_post, DEFAULT_NOISE_BANK.prior()[None].expand(2, -1), atol=0, rtol=0)
    p, v = one.mean_state()
    assert_close(p, xy[:, -1], atol=1e-12, rtol=0)
    assert_close(v, torch.zeros(2, 2, dtype=torch.float64), atol=0, rtol=0)


def test_sample_states_moments_and_batch():
    t = torch.arange(8, dtype=torch.float64) * 0.4
    g = torch.Generator().manual_seed(5)
    xy = torch.stack(
        [
            torch.stack([0.9 * t, 0.5 * t], -1) + 0.05 * torch.randn(8, 2, generator=g, dtype=torch.float64),
            torch.stack([-0.3 * t, 0.0 * t], -1) + 0.01 * torch.randn(8, 2, generator=g, dtype=torch.float64),
        ]
    )
    est = noise_bank_posterior(xy, 0.4)
    n = 40000
    z = est.sample_states(n, TrajectoryRNG.from_seed(9, 2))
    assert z.shape == (2, n, 4) and bool((z[..., 3] >= 0).all())
    vel = torch.stack([z[..., 3] * torch.cos(z[..., 2]), z[..., 3] * torch.sin(z[..., 2])], -1)
    p, v = est.mean_state()
    w = est.log_post.exp()
    # mixture covariance of (p_x, v_x): sum_j w_j (cov_j + m_j m_j^T) - m m^T
    mx = est.mean[:, :, 0]  # (B, H, 2)
    second = (w[..., None, None] * (est.cov + mx[..., :, None] * mx[..., None, :])).sum(1)
    m = torch.stack([p[:, 0], v[:, 0]], -1)
    cov_ref = second - m[:, :, None] * m[:, None, :]
    emp = torch.stack([z[..., 0], vel[..., 0]], -1)
    emp_cov = torch.einsum("bni,bnj->bij", emp - emp.mean(1, keepdim=True), emp - emp.mean(1, keepdim=True)) / n
    for b in range(2):
        sd = cov_ref[b].diagonal().sqrt()
        assert_close(emp.mean(1)[b], m[b], atol=float(5 * sd.max() / math.sqrt(n)), rtol=0)
        assert_close(emp_cov[b].diagonal().sqrt(), sd, atol=0, rtol=0.03)
    # a batch gives the same draws as its members one at a time
    ref = noise_bank_posterior(xy[1:], 0.4).sample_states(50, TrajectoryRNG.from_seed(9, 2).index([1]))
    assert_close(est.sample_states(50, TrajectoryRNG.from_seed(9, 2))[1:], ref, atol=0, rtol=0)


def test_sample_scale_and_tail():
    xy = torch.randn(1, 8, 2, generator=torch.Generator().manual_seed(6), dtype=torch.float64).cumsum(1) * 0.2
    est = noise_bank_posterior(xy, 0.4)
    z0 = est.sample_states(500, TrajectoryRNG.from_seed(1, 1), scale=0.0)
    # scale 0: every draw at its hypothesis's mean position
    means = est.mean[0, :, :, 0]  # (H, 2)
    d = (z0[0, :, None, :2] - means[None]).norm(dim=-1).min(-1).values
    assert float(d.max()) < 1e-12
    a = est.sample_states(4000, TrajectoryRNG.from_seed(1, 1), tail_fraction=0.25, tail_scale=4.0)
    b = est.sample_states(4000, TrajectoryRNG.from_seed(1, 1))
    pa, _ = est.mean_state()

    def spread(z):
        return (z[0, :, :2] - pa[0]).norm(dim=-1)

    assert float(spread(a)[:1000].mean()) > 2.0 * float(spread(b)[:1000].mean())
    assert_close(a[:, 1000:], b[:, 1000:], atol=0, rtol=0)


@pytest.mark.parametrize(
    "kw",
    [
        dict(accel_stds=()),
        dict(meas_stds=(0.1, -1.0)),
        dict(velocity_std=0.0),
        dict(window=1),
        dict(window=True),
        dict(log_prior=(0.0,)),
        dict(accel_stds=(1.0,), meas_stds=(1.0,), log_prior=(-math.inf,)),
        dict(accel_stds=(1.0,), meas_stds=(1.0,), log_prior=(math.nan,)),
    ],
)
def test_settings_reject(kw):
    with pytest.raises(ValueError):
        NoiseBankConfig(**kw)


def test_bad_input():
    xy = torch.zeros(2, 8, 2)
    with pytest.raises(ValueError, match="positions"):
        noise_bank_posterior(torch.zeros(2, 8, 3), 0.4)
    with pytest.raises(ValueError, match="positions"):
        noise_bank_posterior(torch.zeros(2, 0, 2), 0.4)
    with pytest.raises(ValueError, match=r"person\(s\) \[1\] have no measured position"):
        noise_bank_posterior(torch.stack([xy[0], torch.full_like(xy[0], math.nan)]), 0.4)
    half = xy.clone()
    half[0, 3, 1] = math.nan
    with pytest.raises(ValueError, match="only one coordinate NaN"):
        noise_bank_posterior(half, 0.4)
    with pytest.raises(ValueError, match="infinite"):
        noise_bank_posterior(torch.full_like(xy, math.inf), 0.4)
    with pytest.raises(ValueError, match="dt"):
        noise_bank_posterior(xy, 0.0)
    est = noise_bank_posterior(xy, 0.4)
    for kw in (dict(n=0), dict(n=5, scale=-1.0), dict(n=5, tail_fraction=1.0)):
        with pytest.raises(ValueError):
            est.sample_states(**kw)


def test_noise_bank_forecast_start(small_policy):
    """A model with start='noise_bank' starts its particles from the bank's draws, on the stream it
    is given, then forecasts as predict_pf does from those particles; a batch gives the same numbers
    as its members; it refuses a call without the positions; the states passed are not used."""
    people = make_dataset(3, seed=5, policy=small_policy, progress=False)
    s = people.states
    fc = ForecastConfig(n_particles=25, start="noise_bank", state_noise_scale=0.5, tail_fraction=0.2, tail_scale=3.0)
    model = HumanModel(small_policy, FilterConfig(n_goals=8), fc)
    bel = model.init(s[:, 0], TrajectoryRNG.from_seed(1, 3))
    xy = s[:, :4, :2] + 0.01 * torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(0))
    sd = torch.full((3, 4), 0.1)
    p = model.predict(
        s[:, 3], bel, 4, generator=TrajectoryRNG.from_seed(3, 3), state_std=sd, recent_xy=xy, recent_dt=0.2
    )
    g = TrajectoryRNG.from_seed(3, 3)
    starts = noise_bank_posterior(xy, 0.2).sample_states(
        25, g, scale=0.5, tail_fraction=0.2, tail_scale=3.0, dtype=s.dtype
    )
    from navintent_torch import predict_pf

    ref = predict_pf(small_policy, s[:, 3], bel, 4, n_particles=25, generator=g, start_particles=starts)
    for k in (1, 4):
        assert_close(p[k].states, ref[k].states, atol=0, rtol=0)
    other = model.predict(s[:, 3] + 1.0, bel, 4, generator=TrajectoryRNG.from_seed(3, 3), recent_xy=xy, recent_dt=0.2)
    assert_close(other[4].states, p[4].states, atol=0, rtol=0)
    one = model.predict(
        s[1:2, 3],
        bel.index(torch.tensor([1])),
        4,
        generator=TrajectoryRNG.from_seed(3, 3).index([1]),
        recent_xy=xy[1:2],
        recent_dt=0.2,
    )
    assert_close(one[4].states, p[4].states[1:2], atol=0, rtol=0)
    with pytest.raises(ValueError, match="recent_xy"):
        model.predict(s[:, 3], bel, 4, generator=3)
    with pytest.raises(ValueError, match="recent_xy"):
        model.predict(s[:, 3], bel, 4, generator=3, recent_xy=xy[:2])
    no_noise = HumanModel(small_policy, FilterConfig(n_goals=8), replace(fc, state_noise=False))
    q = no_noise.predict(s[:, 3], bel, 2, generator=TrajectoryRNG.from_seed(3, 3), recent_xy=xy, recent_dt=0.2)
    g0 = TrajectoryRNG.from_seed(3, 3)  # without state noise: each particle at its hypothesis's mean
    st0 = noise_bank_posterior(xy, 0.2).sample_states(25, g0, scale=0.0, dtype=s.dtype, heading=s[:, 3, 2])
    q_ref = predict_pf(small_policy, s[:, 3], bel, 2, n_particles=25, generator=g0, start_particles=st0)
    assert_close(q[2].states, q_ref[2].states, atol=0, rtol=0)
    assert not torch.equal(q[2].states, p[2].states)
    # one position (no velocity yet): the tracker's start, with its spread
    tracker = HumanModel(small_policy, FilterConfig(n_goals=8), replace(fc, start="tracker"))
    a = model.predict(
        s[:, 3], bel, 3, generator=TrajectoryRNG.from_seed(3, 3), state_std=sd, recent_xy=xy[:, -1:], recent_dt=0.2
    )
    b = tracker.predict(s[:, 3], bel, 3, generator=TrajectoryRNG.from_seed(3, 3), state_std=sd)
    assert_close(a[3].states, b[3].states, atol=0, rtol=0)


def test_bank_process_noise_kicks_each_particle_by_its_hypothesis(small_policy):
    """bank_accel_scale: each particle's velocity is kicked by scale * sigma_a of the hypothesis it
    was drawn from (predict_pf's accel_noise), on the same stream after the start draws; a batch
    equals its members; no effect with another start, none at scale 0; the fit's record of the
    hypotheses is the bank's grid."""
    people = make_dataset(3, seed=5, policy=small_policy, progress=False)
    s = people.states
    fc = ForecastConfig(n_particles=25, start="noise_bank", state_noise_scale=0.5, bank_accel_scale=0.7)
    model = HumanModel(small_policy, FilterConfig(n_goals=8), fc)
    bel = model.init(s[:, 0], TrajectoryRNG.from_seed(1, 3))
    xy = s[:, :6, :2] + 0.05 * torch.randn(3, 6, 2, generator=torch.Generator().manual_seed(0))
    xy[0, :, 1] += torch.tensor([0.0, 0.3, -0.3, 0.4, -0.2, 0.5])  # a wandering track: large sigma_a
    p = model.predict(s[:, 3], bel, 4, generator=TrajectoryRNG.from_seed(3, 3), recent_xy=xy, recent_dt=0.2)
    g = TrajectoryRNG.from_seed(3, 3)
    est = noise_bank_posterior(xy, 0.2)
    assert_close(
        est.accel_std,
        torch.tensor(DEFAULT_NOISE_BANK.accel_stds, dtype=torch.float64).repeat_interleave(
            len(DEFAULT_NOISE_BANK.meas_stds)
        ),
        atol=0,
        rtol=0,
    )
    starts, j = est.sample_states(25, g, scale=0.5, dtype=s.dtype, heading=s[:, 3, 2], return_hypotheses=True)
    assert j.shape == (3, 25) and j.dtype == torch.int64
    from navintent_torch import predict_pf

    ref = predict_pf(
        small_policy,
        s[:, 3],
        bel,
        4,
        n_particles=25,
        generator=g,
        start_particles=starts,
        accel_noise=(0.7 * est.accel_std[j]).to(s.dtype),
    )
    for k in (1, 4):
        assert_close(p[k].states, ref[k].states, atol=0, rtol=0)
    off = HumanModel(small_policy, FilterConfig(n_goals=8), replace(fc, bank_accel_scale=0.0))
    q = off.predict(s[:, 3], bel, 4, generator=TrajectoryRNG.from_seed(3, 3), recent_xy=xy, recent_dt=0.2)
    assert not torch.equal(q[4].states, p[4].states)
    assert_close(q[1].states[..., :2], p[1].states[..., :2], atol=0, rtol=0)  # a kick moves a particle from step 2
    one = model.predict(
        s[1:2, 3],
        bel.index(torch.tensor([1])),
        4,
        generator=TrajectoryRNG.from_seed(3, 3).index([1]),
        recent_xy=xy[1:2],
        recent_dt=0.2,
    )
    assert_close(one[4].states, p[4].states[1:2], atol=0, rtol=0)
    for start in ("tracker", "last_step"):
        a = HumanModel(small_policy, FilterConfig(n_goals=8), replace(fc, start=start))
        b = HumanModel(small_policy, FilterConfig(n_goals=8), replace(fc, start=start, bank_accel_scale=0.0))
        kw = dict(
            generator=TrajectoryRNG.from_seed(3, 3), recent_xy=xy, recent_dt=0.2, state_std=torch.full((3, 4), 0.1)
        )
        assert_close(
            a.predict(s[:, 3], bel, 3, **kw)[3].states,
            b.predict(s[:, 3], bel, 3, **dict(kw, generator=TrajectoryRNG.from_seed(3, 3)))[3].states,
            atol=0,
            rtol=0,
        )
    for bad in (-0.1, math.inf, True, "0.5"):
        with pytest.raises(ValueError, match="bank_accel_scale"):
            ForecastConfig(bank_accel_scale=bad)


def test_a_draw_without_velocity_keeps_the_given_heading():
    still = torch.zeros(2, 8, 2, dtype=torch.float64) + torch.tensor([1.0, 2.0], dtype=torch.float64)
    est = noise_bank_posterior(still, 0.4)
    z = est.sample_states(
        5, TrajectoryRNG.from_seed(0, 2), scale=0.0, heading=torch.tensor([0.7, -2.0], dtype=torch.float64)
    )
    assert_close(z[..., 3], torch.zeros(2, 5, dtype=torch.float64), atol=1e-12, rtol=0)
    assert_close(z[..., 2], torch.tensor([0.7, -2.0], dtype=torch.float64)[:, None].expand(2, 5), atol=0, rtol=0)
    assert float(est.sample_states(5, TrajectoryRNG.from_seed(0, 2), scale=0.0)[..., 2].abs().max()) == 0.0
    with pytest.raises(ValueError, match="heading"):
        est.sample_states(5, TrajectoryRNG.from_seed(0, 2), heading=torch.zeros(3))


def test_predict_pf_start_particles_checks(small_policy):
    people = make_dataset(2, seed=1, policy=small_policy, progress=False)
    s = people.states
    model = HumanModel(small_policy, FilterConfig(n_goals=8), ForecastConfig(n_particles=10))
    bel = model.init(s[:, 0], TrajectoryRNG.from_seed(1, 2))
    from navintent_torch import predict_pf

    sp = s[:, 2, None, :].expand(2, 10, 4).clone()
    with pytest.raises(ValueError, match="not both"):
        predict_pf(small_policy, s[:, 2], bel, 2, n_particles=10, state_std=torch.full((2, 4), 0.1), start_particles=sp)
    with pytest.raises(ValueError, match="start_particles"):
        predict_pf(small_policy, s[:, 2], bel, 2, n_particles=10, start_particles=sp[:, :5])
    # particles all at the states: the forecast of states without spread
    a = predict_pf(
        small_policy, s[:, 2], bel, 3, n_particles=10, generator=TrajectoryRNG.from_seed(4, 2), start_particles=sp
    )
    b = predict_pf(small_policy, s[:, 2], bel, 3, n_particles=10, generator=TrajectoryRNG.from_seed(4, 2))
    assert_close(a[3].states, b[3].states, atol=0, rtol=0)


def test_the_bank_start_with_missed_positions(small_policy):
    """NaN rows in recent_xy are missed measurements: the start is the bank's over the measured
    ones; a batch mixing people with two and with fewer measured positions is forecast apart, each
    group as alone (the bank's and the tracker's start); the last-step start takes the tracker's state where either of
    the last two is missed."""
    people = make_dataset(2, seed=5, policy=small_policy, progress=False)
    s = people.states
    fc = ForecastConfig(n_particles=10, start="noise_bank", state_noise_scale=0.5)
    model = HumanModel(small_policy, FilterConfig(n_goals=8), fc)
    bel = model.init(s[:, 0], TrajectoryRNG.from_seed(1, 2))
    xy = s[:, :5, :2].clone()
    gappy = xy.clone()
    gappy[:, 2] = math.nan
    p = model.predict(s[:, 3], bel, 2, generator=TrajectoryRNG.from_seed(3, 2), recent_xy=gappy, recent_dt=0.2)
    g = TrajectoryRNG.from_seed(3, 2)
    starts = noise_bank_posterior(gappy, 0.2).sample_states(10, g, scale=0.5, dtype=s.dtype, heading=s[:, 3, 2])
    from navintent_torch import predict_pf

    ref = predict_pf(small_policy, s[:, 3], bel, 2, n_particles=10, generator=g, start_particles=starts)
    assert_close(p[2].states, ref[2].states, atol=0, rtol=0)
    mixed = xy.clone()
    mixed[1, :4] = math.nan  # one measured position for person 1: the tracker's start for them, each as alone
    sd1 = torch.full((2, 4), 0.1)
    gm = TrajectoryRNG.from_seed(3, 2)
    pm = model.predict(s[:, 3], bel, 2, generator=gm, state_std=sd1, recent_xy=mixed, recent_dt=0.2)
    g0 = TrajectoryRNG.from_seed(3, 2).index([0])
    alone0 = model.predict(s[:1, 3], bel.index(torch.tensor([0])), 2, generator=g0, recent_xy=mixed[:1], recent_dt=0.2)
    trk = HumanModel(small_policy, FilterConfig(n_goals=8), replace(fc, start="tracker"))
    g1 = TrajectoryRNG.from_seed(3, 2).index([1])
    alone1 = trk.predict(s[1:, 3], bel.index(torch.tensor([1])), 2, generator=g1, state_std=sd1[1:])
    assert_close(pm[2].states[:1], alone0[2].states, atol=0, rtol=0)
    assert_close(pm[2].states[1:], alone1[2].states, atol=0, rtol=0)
    assert gm.counter == max(g0.counter, g1.counter) > 0
    from navintent_torch.inference.rng import SlotRNG  # per-row counters: each row's own moves on

    sr = SlotRNG(torch.tensor([5, 6]), torch.tensor([0, 10]))
    ps = model.predict(s[:, 3], bel, 2, generator=sr, state_std=sd1, recent_xy=mixed, recent_dt=0.2)
    s0 = SlotRNG(torch.tensor([5]), torch.tensor([0]))
    a0 = model.predict(s[:1, 3], bel.index(torch.tensor([0])), 2, generator=s0, recent_xy=mixed[:1], recent_dt=0.2)
    assert_close(ps[2].states[:1], a0[2].states, atol=0, rtol=0)
    assert int(sr.counters[0]) == int(s0.counters[0]) and int(sr.counters[1]) > 10
    few = xy.clone()
    few[:, :4] = math.nan  # nobody has two: the tracker's start, as with one position
    tracker = HumanModel(small_policy, FilterConfig(n_goals=8), replace(fc, start="tracker"))
    sd = torch.full((2, 4), 0.1)
    a = model.predict(
        s[:, 3], bel, 2, generator=TrajectoryRNG.from_seed(3, 2), state_std=sd, recent_xy=few, recent_dt=0.2
    )
    b = tracker.predict(s[:, 3], bel, 2, generator=TrajectoryRNG.from_seed(3, 2), state_std=sd)
    assert_close(a[2].states, b[2].states, atol=0, rtol=0)
    from navintent_torch.inference.human_model import last_step_states

    both = last_step_states(s[:, 3], gappy[:, 2:4], 0.2)  # position 2 missed: the tracker's state
    assert_close(both, s[:, 3], atol=0, rtol=0)
    fine = last_step_states(s[:, 3], xy[:, 2:4], 0.2)
    assert not torch.equal(fine, s[:, 3])
    with pytest.raises(ValueError, match="infinite"):
        last_step_states(s[:, 3], torch.full((2, 2, 2), math.inf), 0.2)
