import math

import pytest
import torch

import navintent_torch.evaluation.metrics as metrics
from navintent_torch.evaluation.metrics import (
    ade,
    chi2_2_quantile,
    coverage,
    displacement_error,
    fde,
    kde_bandwidth,
    kde_log_density,
    nll,
    per_dimension_error,
)
from navintent_torch.inference.predictions import GaussianPrediction, GridPrediction, ParticlePrediction
from navintent_torch.testing import assert_close

D = torch.float64


def particles(xy, w=None):
    """A one-trajectory ParticlePrediction from a list of (x, y) and weights."""
    xy = torch.tensor(xy, dtype=D)
    M = xy.shape[0]
    st = torch.cat([xy, torch.zeros(M, 2, dtype=D)], -1)[None]
    w = torch.full((M,), 1.0 / M, dtype=D) if w is None else torch.tensor(w, dtype=D)
    return ParticlePrediction(states=st, log_w=w.log()[None])


def grid_2x2():
    # x centres 0, 1 (dx = 1), y centres 0, 2 (dy = 2): cell area 2
    p = torch.tensor([[[0.1, 0.2], [0.3, 0.4]]], dtype=D)
    return GridPrediction(log_p=p.log(), x=torch.tensor([0.0, 1.0], dtype=D), y=torch.tensor([0.0, 2.0], dtype=D))


# ----------------------------------------------------------------- point errors


def test_displacement_ade_fde_by_hand():
    assert_close(
        displacement_error(torch.tensor([[0.0, 0.0], [1.0, 1.0]]), torch.tensor([[3.0, 4.0], [1.0, 1.0]])), [5.0, 0.0]
    )
    pred = torch.zeros(2, 2, 2, dtype=D)
    true = torch.tensor([[[1.0, 0.0], [0.0, 2.0]], [[3.0, 0.0], [0.0, -4.0]]], dtype=D)
    assert_close(ade(pred, true), 2.5)
    assert_close(fde(pred, true), 3.0)
    mask = torch.tensor([[True, True], [True, False]])
    assert_close(ade(pred, true, mask), 2.0)  # (1 + 2 + 3) / 3
    assert_close(fde(pred, true, mask), 2.0)  # only the first trajectory has its last horizon
    with pytest.raises(ValueError, match="shape"):
        displacement_error(torch.zeros(3, 2), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="mask"):
        ade(pred, true, torch.ones(2, 3, dtype=torch.bool))


def test_per_dimension_error_wraps_heading():
    p = torch.tensor([[1.0, 2.0, 3.1, 1.0], [0.0, 0.0, 0.5, 0.2]], dtype=D)
    t = torch.tensor([[1.5, 1.0, -3.1, 1.3], [0.0, -1.0, -0.5, 0.2]], dtype=D)
    e = per_dimension_error(p, t)
    assert_close(e, [[0.5, 1.0, 2 * math.pi - 6.2, 0.3], [0.0, 1.0, 1.0, 0.0]], atol=1e-12)
    with pytest.raises(ValueError, match="NaN"):
        per_dimension_error(p, torch.full_like(t, math.nan))


# ----------------------------------------------------------------- Gaussian


def test_gaussian_nll_standard_normal_and_scipy():
    stats = pytest.importorskip("scipy.stats")
    g = GaussianPrediction(mean=torch.zeros(1, 2, dtype=D), cov=torch.eye(2, dtype=D)[None])
    assert_close(nll(g, torch.zeros(1, 2, dtype=D)), [math.log(2 * math.pi)])
    mean = torch.tensor([[1.0, -2.0], [0.5, 0.0]], dtype=D)
    cov = torch.tensor([[[2.0, 0.6], [0.6, 0.5]], [[0.1, -0.02], [-0.02, 0.3]]], dtype=D)
    x = torch.tensor([[0.3, -1.0], [0.9, 0.4]], dtype=D)
    ref = [-stats.multivariate_normal(mean[i].numpy(), cov[i].numpy()).logpdf(x[i].numpy()) for i in range(2)]
    assert_close(nll(GaussianPrediction(mean, cov), x), ref, atol=1e-12)


def test_gaussian_coverage_at_mahalanobis_2_and_2_2():
    A = torch.tensor([[1.0, 0.0], [0.7, 0.4]], dtype=D)
    cov = (A @ A.T)[None].expand(2, 2, 2)
    mean = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=D)
    u = torch.tensor([0.6, 0.8], dtype=D)  # unit vector
    x = torch.stack([mean[0] + A @ (2.0 * u), mean[1] + A @ (2.2 * u)])
    # 2^2 = 4 <= -2 ln 0.1 = 4.605 < 2.2^2 = 4.84
    assert coverage(GaussianPrediction(mean, cov), x, 0.9).tolist() == [True, False]
    assert_close(chi2_2_quantile(0.9), -2 * math.log(0.1))


@pytest.mark.parametrize("level", [0.5, 0.9])
def test_gaussian_coverage_is_calibrated(level):
    g = torch.Generator().manual_seed(1)
    N = 4000
    A = torch.randn(N, 2, 2, generator=g, dtype=D) + 2 * torch.eye(2, dtype=D)
    cov = A @ A.transpose(1, 2)
    mean = torch.randn(N, 2, generator=g, dtype=D)
    x = mean + torch.einsum("bij,bj->bi", A, torch.randn(N, 2, generator=g, dtype=D))
    rate = coverage(GaussianPrediction(mean, cov), x, level).double().mean()
    assert abs(float(rate) - level) < 4 * math.sqrt(level * (1 - level) / N)


def test_gaussian_rejects_bad_covariance():
    g = GaussianPrediction(mean=torch.zeros(1, 2), cov=torch.tensor([[[1.0, 2.0], [2.0, 1.0]]]))
    with pytest.raises(ValueError, match="positive definite"):
        nll(g, torch.zeros(1, 2))
    with pytest.raises(ValueError, match="batch size"):
        nll(GaussianPrediction(torch.zeros(1, 2), torch.eye(2)[None]), torch.zeros(2, 2))
    with pytest.raises(TypeError):
        nll(object(), torch.zeros(1, 2))


# ----------------------------------------------------------------- grid


def test_grid_nll_and_coverage_by_hand():
    g = grid_2x2()
    pts = torch.tensor(
        [
            [1.2, 1.5],  # cell (1, 1): p = 0.4
            [0.9, -0.7],  # cell (1, 0): p = 0.3
            [-0.4, 2.9],  # cell (0, 1): p = 0.2
            [0.1, 0.2],
        ],
        dtype=D,
    )  # cell (0, 0): p = 0.1
    gb = GridPrediction(g.log_p.expand(4, 2, 2), g.x, g.y)
    assert_close(nll(gb, pts), [-math.log(0.4 / 2), -math.log(0.3 / 2), -math.log(0.2 / 2), -math.log(0.1 / 2)])
    # level 0.65: cells 0.4, 0.3 (mass 0.7) make the HDR
    assert coverage(gb, pts, 0.65).tolist() == [True, True, False, False]
    # level 0.35: the 0.4 cell alone
    assert coverage(gb, pts, 0.35).tolist() == [True, False, False, False]
    # level 0.95: all four cells
    assert coverage(gb, pts, 0.95).tolist() == [True, True, True, True]


def test_grid_floor_outside_and_in_empty_cells_by_hand():
    g = grid_2x2()
    far = torch.tensor([[5.0, 5.0]], dtype=D)
    # exact moments of the piecewise-constant density
    mx, my = 0.7, 0.6 * 2.0
    vx = 0.7 * 0.3 + 1.0 / 12
    vy = 0.6 * 0.4 * 4.0 + 4.0 / 12
    cxy = 0.4 * 1.0 * 2.0 - mx * my
    s2 = 0.5**2
    a, c, b = vx + s2, vy + s2, cxy
    det = a * c - b * b
    dx, dy = 5.0 - mx, 5.0 - my
    maha = (c * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
    expect = -(math.log(1e-3) - math.log(2 * math.pi) - 0.5 * math.log(det) - 0.5 * maha)
    assert_close(nll(g, far), [expect], atol=1e-10)
    assert not coverage(g, far, 0.99).item()
    # a cell of probability 0 gets the (finite) floor too
    p = torch.tensor([[[0.5, 0.5], [0.0, 0.0]]], dtype=D)
    gz = GridPrediction(p.log(), g.x, g.y)
    val = nll(gz, torch.tensor([[1.0, 0.0]], dtype=D))
    assert torch.isfinite(val).all() and val.item() > -math.log(0.5 / 2) + 3
    assert not coverage(gz, torch.tensor([[1.0, 0.0]], dtype=D), 0.99).item()


def test_grid_validates():
    g = grid_2x2()
    with pytest.raises(ValueError, match="normalized"):
        nll(GridPrediction(g.log_p + 1.0, g.x, g.y), torch.zeros(1, 2, dtype=D))
    with pytest.raises(ValueError, match="uniformly"):
        nll(
            GridPrediction(torch.full((1, 3, 2), -math.log(6), dtype=D), torch.tensor([0.0, 1.0, 3.0]), g.y),
            torch.zeros(1, 2, dtype=D),
        )


# ----------------------------------------------------------------- particles


def test_single_particle_kde_by_hand():
    pp = particles([[1.0, 2.0]])
    h = 0.05
    assert_close(kde_bandwidth(pp), (h * h) * torch.eye(2, dtype=D)[None], atol=1e-15)
    x = torch.tensor([[1.03, 2.04]], dtype=D)
    expect = math.log(2 * math.pi * h * h) + 0.5 * (0.03**2 + 0.04**2) / h**2
    assert_close(nll(pp, x), [expect], atol=1e-10)
    # its 90% HDR is the disc of radius h sqrt(-2 ln 0.1) = 2.146 h
    pts = torch.tensor([[1.0 + 1.9 * h, 2.0], [1.0, 2.0 - 2.4 * h]], dtype=D)
    pp2 = ParticlePrediction(pp.states.expand(2, 1, 4), pp.log_w.expand(2, 1))
    assert coverage(pp2, pts, 0.9, n_samples=4000).tolist() == [True, False]


def test_two_weighted_particles_bandwidth_and_nll_by_hand():
    pp = particles([[0.0, 0.0], [2.0, 0.0]], [0.25, 0.75])
    n_eff = 1.0 / (0.25**2 + 0.75**2)  # 1.6
    var_x = 0.25 * 1.5**2 + 0.75 * 0.5**2  # 0.75, weighted variance about the mean 1.5
    hx2 = n_eff ** (-1 / 3) * var_x
    hy2 = 0.05**2  # the y spread is 0: floored
    assert_close(kde_bandwidth(pp), [[[hx2, 0.0], [0.0, hy2]]], atol=1e-14)
    x, y = 1.0, 0.1

    def comp(cx):
        return math.exp(-0.5 * ((x - cx) ** 2 / hx2 + y**2 / hy2)) / (2 * math.pi * math.sqrt(hx2 * hy2))

    expect = -math.log(0.25 * comp(0.0) + 0.75 * comp(2.0))
    assert_close(nll(pp, torch.tensor([[x, y]], dtype=D)), [expect], rtol=1e-10)


def test_kde_chunks_agree_and_translation_invariance(monkeypatch):
    g = torch.Generator().manual_seed(3)
    st = torch.randn(3, 50, 4, generator=g, dtype=D)
    lw = torch.log_softmax(torch.randn(3, 50, generator=g, dtype=D), -1)
    pp = ParticlePrediction(st, lw)
    q = torch.randn(3, 7, 2, generator=g, dtype=D)
    full = kde_log_density(pp, q)
    monkeypatch.setattr(metrics, "_CHUNK_ELEMS", 100)  # one query point per chunk
    assert_close(kde_log_density(pp, q), full)
    shift = torch.tensor([10.0, -4.0, 0.0, 0.0], dtype=D)
    moved = ParticlePrediction(st + shift, lw)
    assert_close(kde_log_density(moved, q + shift[:2]), full, atol=1e-10)


@pytest.mark.parametrize("level", [0.5, 0.9])
def test_particle_coverage_is_calibrated_on_draws_from_the_kde(level):
    # true points drawn from each prediction's own KDE (a weighted component, then a
    # kernel draw N(0, H)) fall in its `level` HDR with probability `level`
    g = torch.Generator().manual_seed(0)
    B, M = 1000, 20
    A = torch.tensor([[0.8, 0.0], [0.3, 0.5]], dtype=D)
    xy = torch.einsum("ij,bmj->bmi", A, torch.randn(B, M, 2, generator=g, dtype=D))
    xy[:, :5] += 3.0  # a second mode
    st = torch.cat([xy, torch.zeros(B, M, 2, dtype=D)], -1)
    lw = torch.log_softmax(torch.randn(B, M, generator=g, dtype=D), -1)
    pp = ParticlePrediction(st, lw)
    comp = torch.multinomial(lw.exp(), 1, generator=g)[:, 0]
    L = torch.linalg.cholesky(kde_bandwidth(pp))
    true = xy[torch.arange(B), comp] + torch.einsum("bij,bj->bi", L, torch.randn(B, 2, generator=g, dtype=D))
    rate = float(coverage(pp, true, level, n_samples=300, generator=1).double().mean())
    assert abs(rate - level) < 4 * math.sqrt(level * (1 - level) / B) + 0.01
    # reproducible with the same seed
    a = coverage(pp, true, level, n_samples=50, generator=5)
    b = coverage(pp, true, level, n_samples=50, generator=5)
    assert torch.equal(a, b)


def test_particles_validate():
    pp = particles([[0.0, 0.0], [1.0, 0.0]], [0.3, 0.3])
    with pytest.raises(ValueError, match="normalized"):
        nll(pp, torch.zeros(1, 2, dtype=D))
    pp = particles([[0.0, 0.0], [1.0, 0.0]])
    with pytest.raises(ValueError, match="level"):
        coverage(pp, torch.zeros(1, 2, dtype=D), 1.0)
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        nll(pp, torch.zeros(1, 1, 2, dtype=D))


def test_float32_follows_input_dtype():
    pp = ParticlePrediction(torch.zeros(2, 3, 4), torch.full((2, 3), -math.log(3)))
    out = nll(pp, torch.ones(2, 2))
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    g = GaussianPrediction(torch.zeros(2, 2), torch.eye(2).expand(2, 2, 2))
    assert nll(g, torch.ones(2, 2)).dtype == torch.float32
