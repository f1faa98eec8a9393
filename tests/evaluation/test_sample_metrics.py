"""Best-of-N, Trajectron++'s KDE-NLL and the KDE's highest-density region, against scipy's
``gaussian_kde`` and brute-force loops."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navintent_torch.evaluation.sample_metrics import (
    best_of_n,
    kde_hdr_coverage,
    kde_nll,
    scott_kde_bandwidth,
    scott_kde_log_density,
)

stats = pytest.importorskip("scipy.stats")


def _samples(B=3, S=60, K=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(B, 1, K, 2, generator=g, dtype=torch.float64) * 3.0
    A = torch.randn(B, 1, K, 2, 2, generator=g, dtype=torch.float64) * 0.4  # correlated, anisotropic
    z = torch.randn(B, S, K, 2, generator=g, dtype=torch.float64)
    return base + (A @ z[..., None])[..., 0] + 10.0  # positions far from the origin, as in world frames


def _trajectron_kde_nll(samples: np.ndarray, truth: np.ndarray) -> float:
    """Trajectron++'s compute_kde_nll for one node: the reference, written out with scipy."""
    K = truth.shape[0]
    ll = 0.0
    for k in range(K):
        kde = stats.gaussian_kde(samples[:, k].T)
        ll += np.clip(kde.logpdf(truth[k].T), a_min=-20, a_max=None)[0] / K
    return -ll


def test_bandwidth_is_scipys_scott_covariance():
    s = _samples()
    H = scott_kde_bandwidth(s[:, :, 2])
    for b in range(s.shape[0]):
        kde = stats.gaussian_kde(s[b, :, 2].numpy().T)
        np.testing.assert_allclose(H[b].numpy(), kde.covariance, rtol=1e-12, atol=0)


@pytest.mark.parametrize("S", [5, 60, 400])
def test_log_density_matches_scipy(S):
    s = _samples(S=S, seed=S)
    g = torch.Generator().manual_seed(1)
    q = s[:, :3].transpose(1, 2) + torch.randn(3, 4, 3, 2, generator=g, dtype=torch.float64) * 0.5  # (B, K, Q, 2)
    lp = scott_kde_log_density(s, q)  # float64 sums
    lp32 = scott_kde_log_density(s.float(), q, compute_dtype=torch.float32)
    for b in range(3):
        for k in range(4):
            ref = stats.gaussian_kde(s[b, :, k].numpy().T).logpdf(q[b, k].numpy().T)
            np.testing.assert_allclose(lp[b, k].numpy(), ref, rtol=1e-9, atol=1e-9)
            ref32 = stats.gaussian_kde(s[b, :, k].float().double().numpy().T).logpdf(q[b, k].numpy().T)
            np.testing.assert_allclose(lp32[b, k].numpy(), ref32, rtol=1e-5, atol=2e-3)  # float32 sums


def test_kde_nll_matches_trajectron_reference_including_the_clamp():
    s = _samples(B=4, S=200, K=5, seed=3)
    truth = s[:, 0].clone() + 0.3
    truth[1, 2] += 40.0  # far outside: this step's log-density is clamped at -20
    truth[2] += 100.0  # every step clamped: NLL exactly 20
    nll, singular = kde_nll(s, truth, compute_dtype=torch.float64)
    nll32, _ = kde_nll(s.float(), truth.float())
    assert not singular.any()
    for b in range(4):
        ref = _trajectron_kde_nll(s[b].numpy(), truth[b].numpy())
        assert nll[b].item() == pytest.approx(ref, rel=1e-10, abs=1e-10)
        assert nll32[b].item() == pytest.approx(ref, abs=1e-3)
    assert nll[2].item() == pytest.approx(20.0, abs=1e-12)
    lp = stats.gaussian_kde(s[1, :, 2].numpy().T).logpdf(truth[1, 2].numpy())[0]
    assert lp < -20  # the clamp was active in window 1


def test_kde_nll_singular_covariance_is_nan_and_flagged():
    s = _samples(B=2, S=30, K=3)
    s[1, :, 1, 1] = 3.0  # window 1, step 1: all samples on a line (y constant)
    # Trajectron++'s scipy raised LinAlgError here and it recorded nan; a current scipy returns a
    # meaningless density from a round-off covariance instead. We flag the window.
    nll, singular = kde_nll(s, s[:, 0] + 0.1)
    assert singular.tolist() == [False, True]
    assert math.isfinite(nll[0].item()) and math.isnan(nll[1].item())


def test_kde_nll_of_a_window_does_not_depend_on_its_batch():
    s = _samples(B=5, S=100, K=3, seed=7)
    t = s[:, 3] + 0.2
    all_, _ = kde_nll(s, t, block=2)
    one = torch.cat([kde_nll(s[b : b + 1], t[b : b + 1])[0] for b in range(5)])
    assert torch.equal(all_, one)


def test_best_of_n_brute_force_and_separate_minima():
    g = torch.Generator().manual_seed(0)
    s = torch.randn(6, 30, 12, 2, generator=g)
    t = torch.randn(6, 12, 2, generator=g)
    ade, fde = best_of_n(s, t, 20)
    for b in range(6):
        errs = [[math.dist(s[b, i, k].tolist(), t[b, k].tolist()) for k in range(12)] for i in range(20)]
        assert ade[b].item() == pytest.approx(min(sum(e) / 12 for e in errs), rel=1e-6)
        assert fde[b].item() == pytest.approx(min(e[-1] for e in errs), rel=1e-6)
    # the sample with the best ADE is not the one with the best FDE: each minimised on its own
    s2 = torch.zeros(1, 2, 2, 2)
    s2[0, 0] = torch.tensor([[0.0, 0.0], [5.0, 0.0]])  # perfect first step, bad end
    s2[0, 1] = torch.tensor([[2.0, 0.0], [1.0, 0.0]])  # bad first step, perfect end
    ade, fde = best_of_n(s2, torch.tensor([[[0.0, 0.0], [1.0, 0.0]]]), 2)
    assert ade.item() == pytest.approx(1.0) and fde.item() == pytest.approx(0.0)
    with pytest.raises(ValueError, match="n must be"):
        best_of_n(s, t, 31)


def test_hdr_coverage_is_calibrated_on_the_kde_itself():
    B, S, D = 600, 300, 64
    g = torch.Generator().manual_seed(5)
    samples = torch.randn(B, S, 2, generator=g, dtype=torch.float64) * torch.tensor([1.0, 0.3], dtype=torch.float64)
    H = scott_kde_bandwidth(samples)
    # a truth drawn from the KDE itself lies in its 90 % region 90 % of the time
    pick = torch.randint(0, S, (B,), generator=g)
    L = torch.linalg.cholesky(H)
    truth = samples[torch.arange(B), pick] + (L @ torch.randn(B, 2, 1, generator=g, dtype=torch.float64))[..., 0]
    normals = torch.randn(B, D, 2, generator=g, dtype=torch.float64)
    cov = kde_hdr_coverage(samples, truth, normals, 0.9).double().mean().item()
    assert 0.86 <= cov <= 0.94
    far = kde_hdr_coverage(samples, samples[:, 0] + 50.0, normals).any()
    centre = kde_hdr_coverage(samples, samples.mean(1), normals).all()
    assert not far and centre
    with pytest.raises(ValueError, match="level"):
        kde_hdr_coverage(samples, truth, normals, 1.0)


def test_inputs_checked():
    with pytest.raises(ValueError, match=r"\(B, S, K, 2\)"):
        kde_nll(torch.zeros(3, 4, 2), torch.zeros(3, 4, 2))
    s = torch.randn(2, 10, 3, 2)
    s[0, 3, 1, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        kde_nll(s, torch.zeros(2, 3, 2))
    with pytest.raises(ValueError, match="truth must be"):
        kde_nll(torch.randn(2, 10, 3, 2), torch.zeros(2, 4, 2))


def test_kde_nll_per_step_values_average_to_the_nll():
    from navintent_torch.evaluation.sample_metrics import kde_nll

    g = torch.Generator().manual_seed(4)
    samples = torch.randn(3, 400, 5, 2, generator=g, dtype=torch.float64)
    truth = torch.randn(3, 5, 2, generator=g, dtype=torch.float64)
    truth[0, 2] = 100.0  # far out: its step is clamped at the floor
    nll, sing, steps = kde_nll(samples, truth, -20.0, per_step=True)
    assert steps.shape == (3, 5) and not sing.any()
    assert torch.allclose(steps.mean(-1), nll)
    assert steps[0, 2] == 20.0
    # each step is the KDE's own NLL at that step (a one-step call)
    one, _ = kde_nll(samples[:, :, 4:5], truth[:, 4:5], -20.0)
    assert torch.allclose(steps[:, 4], one)
