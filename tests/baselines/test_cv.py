import math

import pytest
import torch

from navintent_torch.baselines import CVBaseline
from navintent_torch.evaluation.metrics import coverage, nll
from navintent_torch.testing import assert_close

D = torch.float64


@pytest.mark.parametrize("theta", [0.0, 0.3, -2.4])
def test_mean_is_exact_for_a_straight_line_walker(theta):
    z = torch.tensor([[1.0, 2.0, theta, 1.2]], dtype=D)
    pred = CVBaseline.default().predict(z, 5, 0.2)
    assert_close(pred.mean, [[1.0 + 1.2 * math.cos(theta), 2.0 + 1.2 * math.sin(theta)]])
    assert_close(pred.state_mean, [[1.0 + 1.2 * math.cos(theta), 2.0 + 1.2 * math.sin(theta), theta, 1.2]])
    assert pred.mean.dtype == D


def test_covariance_is_rotated_into_the_heading_frame():
    m = CVBaseline(rate_par=0.2, rate_perp=0.5, min_std=0.01)
    th = 0.7
    pred = m.predict(torch.tensor([[0.0, 0.0, th, 1.0]], dtype=D), 10, 0.2)  # t = 2 s
    c, s = math.cos(th), math.sin(th)
    R = torch.tensor([[c, -s], [s, c]], dtype=D)
    expect = R @ torch.diag(torch.tensor([0.4**2, 1.0**2], dtype=D)) @ R.T
    assert_close(pred.cov[0], expect, atol=1e-14)
    # floor at t = 0
    assert_close(m.predict(torch.zeros(1, 4, dtype=D), 0, 0.2).cov[0], 1e-4 * torch.eye(2, dtype=D))


def test_fit_closed_form_on_a_tiny_case_by_hand():
    # two tracks heading +x at 1 m/s, h = 1 s; errors at k = 1 are (0.1, -0.2) and (-0.3, 0.4)
    t1 = torch.tensor([[0.0, 0.0, 0.0, 1.0], [1.1, -0.2, 0.0, 1.0]], dtype=D)
    t2 = torch.tensor([[5.0, 5.0, 0.0, 1.0], [5.7, 5.4, 0.0, 1.0]], dtype=D)
    m = CVBaseline.fit([t1, t2], h=1.0, horizons_steps=[1])
    assert_close(m.var_par[0], (0.1**2 + 0.3**2) / 2)
    assert_close(m.var_perp[0], (0.2**2 + 0.4**2) / 2)
    assert m.n_samples == (2,)
    assert_close(m.rate_par, math.sqrt((0.1**2 + 0.3**2) / 2))
    # the same tracks padded with a mask give the same fit
    pad = torch.full((2, 3, 4), math.nan, dtype=D)
    pad[0, :2], pad[1, :2] = t1, t2
    mask = torch.tensor([[True, True, False], [True, True, False]])
    assert CVBaseline.fit(pad, 1.0, [1], mask=mask) == m


def synthetic_tracks(n, T, h, a_par, a_perp, seed):
    """CV walkers whose true velocity differs from the state's by a heading-frame error N(0, diag(a^2))."""
    g = torch.Generator().manual_seed(seed)
    th = (torch.rand(n, generator=g, dtype=D) * 2 - 1) * math.pi
    v = 0.5 + torch.rand(n, generator=g, dtype=D)
    p0 = torch.randn(n, 2, generator=g, dtype=D) * 5
    e = torch.randn(n, 2, generator=g, dtype=D) * torch.tensor([a_par, a_perp], dtype=D)
    c, s = torch.cos(th), torch.sin(th)
    fwd, left = torch.stack([c, s], -1), torch.stack([-s, c], -1)
    vel = (v[:, None] + e[:, :1]) * fwd + e[:, 1:] * left
    t = torch.arange(T, dtype=D) * h
    xy = p0[:, None] + t[None, :, None] * vel[:, None]
    return torch.cat([xy, th[:, None, None].expand(n, T, 1), v[:, None, None].expand(n, T, 1)], -1)


def test_mle_recovers_known_noise():
    h, a_par, a_perp = 0.4, 0.15, 0.35
    tracks = synthetic_tracks(3000, 9, h, a_par, a_perp, seed=0)
    ks = [1, 4, 8]
    m = CVBaseline.fit(tracks, h, ks)
    assert m.rate_par == pytest.approx(a_par, rel=0.06)
    assert m.rate_perp == pytest.approx(a_perp, rel=0.06)
    for k, vp, vq in zip(ks, m.var_par, m.var_perp):
        assert vp == pytest.approx((a_par * k * h) ** 2, rel=0.12)
        assert vq == pytest.approx((a_perp * k * h) ** 2, rel=0.12)
    # fitted horizons use the table, others the rate model
    assert m.variances(4 * h) == (m.var_par[1], m.var_perp[1])
    assert m.variances(6 * h) == pytest.approx(((m.rate_par * 6 * h) ** 2, (m.rate_perp * 6 * h) ** 2))
    # and the fitted predictor is calibrated on fresh data from the same model
    test = synthetic_tracks(2000, 9, h, a_par, a_perp, seed=1)
    pred = m.predict(test[:, 0], 8, h)
    rate = float(coverage(pred, test[:, 8, :2], 0.9).double().mean())
    assert abs(rate - 0.9) < 0.03
    # the MLE beats a model with twice (or half) the spread on held-out likelihood
    for f in (0.5, 2.0):
        other = CVBaseline(rate_par=f * m.rate_par, rate_perp=f * m.rate_perp)
        assert nll(pred, test[:, 8, :2]).mean() < nll(other.predict(test[:, 0], 8, h), test[:, 8, :2]).mean()


def test_fit_validates():
    tr = synthetic_tracks(3, 4, 0.2, 0.1, 0.1, seed=0)
    with pytest.raises(ValueError, match="horizon"):
        CVBaseline.fit(tr, 0.2, [5])
    with pytest.raises(ValueError, match="horizons_steps"):
        CVBaseline.fit(tr, 0.2, [0])
    bad = tr.clone()
    bad[0, 1, 0] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        CVBaseline.fit(bad, 0.2, [1])
    with pytest.raises(ValueError, match=r"\(B, 4\)"):
        CVBaseline.default().predict(torch.zeros(2, 3, 4), 1)
    with pytest.raises(ValueError, match="k_steps"):
        CVBaseline.default().predict(torch.zeros(2, 4), -1)


def test_float32_follows_input():
    pred = CVBaseline.default().predict(torch.tensor([[0.0, 0.0, 1.0, 1.0]]), 3)
    assert pred.mean.dtype == torch.float32 and pred.cov.dtype == torch.float32
