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
    assert torch.allclose(q.cov_xy(), p.cov_xy(), atol=1e-9 * offset**2 * 1e-6, rtol=1e-6)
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


# -- the geometric median point forecast ----------------------------------------------------------
def _brute_median(xy, w, n=401, half=3.0):
    """The minimiser of sum_i w_i ||x_i - m|| over a fine grid around the mean (an independent reference)."""
    c = (w[:, None] * xy).sum(0)
    g = torch.linspace(-half, half, n, dtype=torch.float64)
    mx, my = torch.meshgrid(c[0] + g, c[1] + g, indexing="ij")
    m = torch.stack([mx, my], -1).reshape(-1, 2)
    obj = ((m[:, None, :] - xy[None]).norm(dim=-1) * w[None]).sum(-1)
    return m[obj.argmin()]


def test_geometric_median_matches_a_grid_search_and_beats_the_mean_in_distance():
    from navintent_torch.inference.predictions import geometric_median

    g = torch.Generator().manual_seed(3)
    xy = torch.randn(40, 2, generator=g, dtype=torch.float64)
    xy[:5] += torch.tensor(
        [6.0, 0.0], dtype=torch.float64
    )  # a lump of outliers: the mean is pulled, the median much less
    w = torch.rand(40, generator=g, dtype=torch.float64) + 0.1
    w = w / w.sum()
    med = geometric_median(xy, w)
    ref = _brute_median(xy, w)
    assert (med - ref).norm() < 2 * 6.0 / 400  # within a grid cell or two

    def obj(m):
        return float(((xy - m).norm(dim=-1) * w).sum())

    mean = (w[:, None] * xy).sum(0)
    assert obj(med) <= obj(ref) + 1e-9 and obj(med) < obj(mean) - 1e-3


def test_geometric_median_closed_forms():
    from navintent_torch.inference.predictions import geometric_median

    # collinear points: the (weighted) median of the coordinate
    xy = torch.tensor([[0.0, 1.0], [1.0, 1.0], [5.0, 1.0], [20.0, 1.0], [21.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(
        geometric_median(xy, iterations=200), torch.tensor([5.0, 1.0], dtype=torch.float64), atol=1e-5
    )
    # a symmetric set: its centre; a majority weight on one point: that point
    sq = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=torch.float64) + 7.0
    assert torch.allclose(geometric_median(sq), torch.full((2,), 7.0, dtype=torch.float64), atol=1e-12)
    w = torch.tensor([0.7, 0.1, 0.1, 0.1], dtype=torch.float64)
    assert torch.allclose(geometric_median(sq, w, iterations=300), sq[0], atol=1e-4)


def test_geometric_median_is_equivariant_batched_and_checked():
    from navintent_torch.inference.predictions import geometric_median

    g = torch.Generator().manual_seed(5)
    xy = torch.randn(3, 50, 2, generator=g, dtype=torch.float64)
    med = geometric_median(xy)
    one = torch.stack([geometric_median(xy[i]) for i in range(3)])
    assert torch.equal(med, one)  # a batch gives its members' numbers
    d = torch.tensor([1e5, -3e5], dtype=torch.float64)
    assert torch.allclose(geometric_median(xy + d), med + d, atol=1e-7)
    a = 0.7
    R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
    assert torch.allclose(geometric_median(xy @ R.T), med @ R.T, atol=1e-9)
    assert geometric_median(xy.float()).dtype == torch.float32
    with pytest.raises(ValueError, match="weights must be"):
        geometric_median(xy, torch.ones(3, 49, dtype=torch.float64))
    with pytest.raises(ValueError, match="non-negative"):
        geometric_median(xy, -torch.ones(3, 50, dtype=torch.float64))
    with pytest.raises(ValueError, match="xy must be"):
        geometric_median(xy[..., :1])


def test_particle_prediction_point_kinds():
    from navintent_torch.inference.predictions import ParticlePrediction

    g = torch.Generator().manual_seed(1)
    st = torch.randn(2, 30, 4, generator=g, dtype=torch.float64)
    lw = torch.log_softmax(torch.randn(2, 30, generator=g, dtype=torch.float64), -1)
    p = ParticlePrediction(st, lw)
    assert torch.equal(p.point_xy("mean"), p.mean_xy())
    assert torch.equal(p.point_xy("median"), p.median_xy())
    assert not torch.allclose(p.median_xy(), p.mean_xy())
    with pytest.raises(ValueError, match="point kind"):
        p.point_xy("mode")


def test_grid_point_forecasts():
    """A grid's median is the probability-weighted geometric median of its cell centres; all its
    mass on one cell puts both points there."""
    from navintent_torch.inference.predictions import geometric_median

    x = torch.linspace(-2.0, 3.0, 11, dtype=torch.float64)
    y = torch.linspace(1.0, 4.0, 7, dtype=torch.float64)
    g = torch.Generator().manual_seed(4)
    logits = torch.randn(2, 11, 7, generator=g, dtype=torch.float64) * 3
    grid = GridPrediction(torch.log_softmax(logits.reshape(2, -1), -1).reshape(2, 11, 7), x, y)
    assert torch.equal(grid.point_xy("mean"), grid.mean_xy())
    cells = torch.tensor([[float(a), float(b)] for a in x for b in y], dtype=torch.float64)  # x-major, as log_p
    p = torch.softmax(logits.reshape(2, -1), -1)
    ref = torch.stack([geometric_median(cells, p[i]) for i in range(2)])
    assert torch.allclose(grid.point_xy("median"), ref, atol=1e-12)
    assert not torch.allclose(grid.point_xy("median"), grid.mean_xy(), atol=1e-3)
    one = torch.full((1, 11, 7), -1e9, dtype=torch.float64)
    one[0, 3, 5] = 0.0
    peak = GridPrediction(one, x, y)
    expect = torch.stack([x[3], y[5]])[None]
    assert torch.allclose(peak.point_xy("median"), expect, atol=1e-6) and torch.allclose(peak.mean_xy(), expect)
    with pytest.raises(ValueError, match="point kind"):
        peak.point_xy("mode")
