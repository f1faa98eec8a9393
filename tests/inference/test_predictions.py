"""Prediction containers: moments that do not depend on where the particles are or on the
weights' round-off (the weights are renormalized in log space, moments taken about a particle)."""

import math

import pytest
import torch

from navintent_torch.inference.filter import IntentFilter
from navintent_torch.inference.predict import predict_bf
from navintent_torch.inference.predictions import GridPrediction, ParticlePrediction


def cloud(B=3, M=50, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(B, M, 4, generator=g, dtype=dtype)
    log_w = torch.log_softmax(torch.randn(B, M, generator=g, dtype=dtype), -1)
    return ParticlePrediction(states, log_w)


@pytest.mark.parametrize("offset", [1e3, 1e6])
def test_moments_are_translation_invariant_and_renormalized(offset):
    p = cloud()
    shift = torch.tensor([offset, -offset, 0.0, 0.0], dtype=torch.float64)
    # weights normalized only to 1e-6 (float32 round-off, a sum over many hypotheses)
    q = ParticlePrediction(p.states + shift, p.log_w + 1e-6)
    assert torch.allclose(q.mean_xy() - shift[:2], p.mean_xy(), atol=1e-9 * offset, rtol=0)
    assert torch.allclose(q.mean()[:, [0, 1, 3]] - shift[[0, 1, 3]], p.mean()[:, [0, 1, 3]], atol=1e-9 * offset, rtol=0)
    assert torch.allclose(q.cov_xy(), p.cov_xy(), atol=1e-9 * offset ** 2 * 1e-6, rtol=1e-6)
    # against a direct two-pass reference with exactly normalized weights
    w = p.log_w.double().exp()
    w = w / w.sum(-1, keepdim=True)
    m = (w[..., None] * p.xy).sum(1)
    d = p.xy - m[:, None]
    assert torch.allclose(p.mean_xy(), m, atol=1e-12)
    assert torch.allclose(p.cov_xy(), torch.einsum("bm,bmi,bmj->bij", w, d, d), atol=1e-12)


def test_a_bf_forecast_far_from_the_origin_is_the_same_forecast_moved(small_policy):
    """At 1e6 m a float32 BF forecast used to move by decimetres (weights summing to 1 - 1e-7);
    now only by the rounding of the positions themselves (0.0625 m at 1e6 m in float32)."""
    flt = IntentFilter(small_policy)
    z0 = torch.tensor([[0.3, -0.2, 0.4, 1.0], [1.0, 2.0, -2.0, 0.5]])
    off = torch.tensor([1e6, -1e6, 0.0, 0.0])
    b0 = flt.init(z0, generator=0)
    b1 = flt.init(z0 + off, generator=0)
    p0 = predict_bf(small_policy, z0, b0, 2)
    p1 = predict_bf(small_policy, z0 + off, b1, 2)
    ulp = 2 * torch.finfo(torch.float32).eps * 1e6  # two roundings at 1e6 m
    assert torch.allclose(p1.mean_xy() - off[:2], p0.mean_xy(), atol=ulp, rtol=0)
    c0, c1 = p0.cov_xy(), p1.cov_xy()
    assert torch.allclose(c1, c0, atol=ulp * 0.5 + 1e-4, rtol=0.2)


def test_grid_mean_is_renormalized_and_translation_invariant():
    g = torch.Generator().manual_seed(1)
    log_p = torch.log_softmax(torch.randn(2, 30, generator=g, dtype=torch.float64), -1).reshape(2, 5, 6)
    x = torch.linspace(-1, 1, 5, dtype=torch.float64)
    y = torch.linspace(0, 2, 6, dtype=torch.float64)
    a = GridPrediction(log_p, x, y).mean_xy()
    b = GridPrediction(log_p + 1e-5, x + 1e6, y - 1e6).mean_xy()
    assert torch.allclose(b - torch.tensor([1e6, -1e6], dtype=torch.float64), a, atol=1e-6)
    p = log_p.exp()
    assert torch.allclose(a[:, 0], (p.sum(2) * x).sum(1), atol=1e-12)
    assert not math.isnan(float(a.sum()))
