"""Calibration statistics: randomized ranks and PIT, highest-posterior-density sets, their p-values,
and simulation-based calibration of the exact posterior (:func:`simulation_based_calibration`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .exact import direct_log_posterior, joint_marginals, sample_posterior
from .model import _check_grid, _prior, make_problem

__all__ = [
    "randomized_ranks",
    "randomized_pit",
    "hpd_statistic",
    "rank_chi2_pvalue",
    "ks_uniform_pvalue",
    "coverage_pvalue",
    "SBCResult",
    "simulation_based_calibration",
]


def _scipy_stats():
    try:
        import scipy.stats as st
    except ImportError as exc:  # pragma: no cover - scipy is in the dev extra
        raise ImportError(
            "the posterior checks' statistical tests need scipy: pip install scipy "
            "(or the package's dev extra: pip install -e .[dev])"
        ) from exc
    return st


# -- calibration statistics ---------------------------------------------------------------
def _uniform(shape, generator, dtype=torch.float64):
    return torch.rand(shape, generator=generator, dtype=dtype)


def randomized_ranks(
    truth: torch.Tensor, draws: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """SBC rank of the truth among posterior draws, ties broken uniformly at random.

    ``rank = #{l: f_l < f*} + U{0, ..., #{l: f_l = f*}}``. When the truth and
    the ``L`` draws are exchangeable (a calibrated posterior) the rank is
    uniform on ``{0, ..., L}`` exactly, also for discrete quantities.

    Args:
        truth: ``(N,)`` true values of a scalar quantity.
        draws: ``(N, L)`` posterior draws of it.
        generator: ``torch.Generator`` (CPU) for the tie-breaking.

    Returns:
        ``(N,)`` int64 ranks in ``[0, L]``.
    """
    if draws.dim() != 2 or truth.shape != draws.shape[:1]:
        raise ValueError(f"expected truth (N,) and draws (N, L), got {tuple(truth.shape)} and {tuple(draws.shape)}")
    less = (draws < truth[:, None]).sum(1)
    ties = (draws == truth[:, None]).sum(1)
    u = _uniform(less.shape, generator).to(less.device)
    return less + torch.floor(u * (ties + 1).to(u.dtype)).to(torch.int64).clamp(max=ties)


def randomized_pit(
    values: torch.Tensor, probs: torch.Tensor, truth_index: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Randomized probability integral transform of discrete posteriors.

    ``u = P(f < f*) + V P(f = f*)`` with ``V ~ U(0, 1)``, where ``f`` takes
    the value ``values[j]`` with posterior probability ``probs[n, j]``; ``u`` is
    uniform on (0, 1) for a calibrated posterior.

    Args:
        values: ``(J,)`` the values of the quantity for each support point (ties allowed).
        probs: ``(N, J)`` posterior probabilities of the support points.
        truth_index: ``(N,)`` int64 index of the true support point.
        generator: for ``V``.

    Returns:
        ``(N,)`` PIT values in [0, 1].
    """
    f_true = values[truth_index]  # (N,)
    lt = (probs * (values[None, :] < f_true[:, None])).sum(1)
    eq = (probs * (values[None, :] == f_true[:, None])).sum(1)
    v = _uniform(lt.shape, generator, probs.dtype).to(probs.device)
    return (lt + v * eq).clamp(0.0, 1.0)


def hpd_statistic(
    log_post: torch.Tensor, truth_index: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Where the truth falls in the highest-posterior ordering of the hypotheses.

    ``s = P(p(h) > p(h*)) + V P(p(h) = p(h*))``, ``V ~ U(0, 1)``: the posterior
    mass of hypotheses more probable than the truth, randomized over ties. The
    truth lies in the randomized highest-posterior credible set of level
    ``alpha`` (the most probable hypotheses, the boundary one included with
    the probability that makes its mass exactly ``alpha``) iff ``s < alpha``;
    for a calibrated posterior ``s`` is uniform, so the set covers the truth
    with probability ``alpha`` exactly (plain highest-posterior sets, mass
    ``>= alpha``, over-cover a discrete posterior).

    Args:
        log_post: ``(N, H)`` log posterior over ``H`` hypotheses (any shape
            ``(N, ...)`` is flattened).
        truth_index: ``(N,)`` flat index of the true hypothesis.
        generator: for ``V``.

    Returns:
        ``(N,)`` values in [0, 1].
    """
    p = log_post.reshape(log_post.shape[0], -1).exp()
    pt = p.gather(1, truth_index[:, None])  # (N, 1)
    more = (p * (p > pt)).sum(1)
    eq = (p * (p == pt)).sum(1)
    v = _uniform(more.shape, generator, p.dtype).to(p.device)
    return (more + v * eq).clamp(0.0, 1.0)


def rank_chi2_pvalue(ranks: torch.Tensor, num_draws: int, n_bins: int) -> float:
    """Chi-square test that SBC ranks in ``{0..num_draws}`` are uniform, in ``n_bins`` equal bins.

    ``num_draws + 1`` must be a multiple of ``n_bins``. Returns the p-value.
    """
    if (num_draws + 1) % n_bins:
        raise ValueError(f"num_draws + 1 = {num_draws + 1} is not a multiple of n_bins = {n_bins}")
    counts = torch.bincount(ranks.cpu() // ((num_draws + 1) // n_bins), minlength=n_bins).double().numpy()
    return float(_scipy_stats().chisquare(counts).pvalue)


def ks_uniform_pvalue(u: torch.Tensor) -> float:
    """Kolmogorov-Smirnov test of ``u (N,)`` against U(0, 1) (exact small-sample p-value)."""
    return float(_scipy_stats().kstest(u.detach().cpu().double().numpy(), "uniform").pvalue)


def coverage_pvalue(covered: int, n: int, level: float) -> float:
    """Two-sided exact binomial test of ``covered`` successes in ``n`` at rate ``level``."""
    return float(_scipy_stats().binomtest(int(covered), int(n), float(level)).pvalue)


@dataclass
class SBCResult:
    """Simulation-based calibration results for ``N`` simulations.

    Attributes:
        ranks: per quantity (``goal_x``, ``goal_y``, ``goal_theta``, ``beta``,
            ``gamma``) the ``(N,)`` randomized ranks among ``num_draws`` posterior draws.
        pit: per quantity the ``(N,)`` randomized PIT values (exact posterior).
        hpd: ``(N,)`` :func:`hpd_statistic` of the joint.
        num_draws, n_bins: draws per simulation and bins of the rank test.
        rank_pvalues: per quantity the chi-square p-value of the ranks.
        pit_pvalues: per quantity the KS p-value of the PIT values, plus
            ``"joint_hpd"``: the KS p-value of ``hpd``.
        coverage50, coverage90: fraction of simulations whose truth lies in
            the randomized 50 % / 90 % joint highest-posterior set.
        coverage_pvalues: exact binomial p-values of those against 0.5 / 0.9.
        hpd_coverage50, hpd_coverage90: coverage of the plain (not randomized)
            highest-posterior sets of mass >= alpha, and ``hpd_mass50``,
            ``hpd_mass90`` their mean posterior mass (the rate a calibrated
            posterior covers at).
        arrived: simulations that hit the (vanishing) arrival radius (0 expected).
        settings: the sizes and priors used.
    """

    ranks: dict
    pit: dict
    hpd: torch.Tensor
    num_draws: int
    n_bins: int
    rank_pvalues: dict
    pit_pvalues: dict
    coverage50: float
    coverage90: float
    coverage_pvalues: dict
    hpd_coverage50: float
    hpd_coverage90: float
    hpd_mass50: float
    hpd_mass90: float
    arrived: int
    settings: dict

    @property
    def min_pvalue(self) -> float:
        """Smallest p-value of all the tests."""
        return min(
            list(self.rank_pvalues.values()) + list(self.pit_pvalues.values()) + list(self.coverage_pvalues.values())
        )

    def summary(self) -> dict:
        """JSON-serializable summary (p-values, coverages, sizes)."""
        return {
            "rank_chi2_pvalues": self.rank_pvalues,
            "pit_ks_pvalues": self.pit_pvalues,
            "coverage50": self.coverage50,
            "coverage90": self.coverage90,
            "coverage_binomial_pvalues": self.coverage_pvalues,
            "hpd_coverage50": self.hpd_coverage50,
            "hpd_coverage90": self.hpd_coverage90,
            "hpd_mean_mass50": self.hpd_mass50,
            "hpd_mean_mass90": self.hpd_mass90,
            "min_pvalue": self.min_pvalue,
            "num_draws": self.num_draws,
            "n_bins": self.n_bins,
            "arrived": self.arrived,
            **self.settings,
        }


def _plain_hpd(log_post: torch.Tensor, truth_index: torch.Tensor, level: float):
    """Coverage and mass of the smallest highest-posterior sets with mass >= level."""
    p = log_post.reshape(log_post.shape[0], -1).exp()
    ps, order = torch.sort(p, 1, descending=True)
    cum = torch.cumsum(ps, 1)
    n_in = (cum < level - 1e-12).sum(1) + 1  # include the first that reaches the level
    rank_true = (order == truth_index[:, None]).to(torch.int64).argmax(1)
    mass = cum.gather(1, (n_in - 1)[:, None]).squeeze(1)
    return (rank_true < n_in).double(), mass


def simulation_based_calibration(
    policy,
    goal_grid: torch.Tensor,
    n_sims: int = 40,
    n_steps: int = 12,
    betas=(0.1, 10.0),
    gammas=(0.9, 0.99),
    goal_prior=None,
    beta_prior=None,
    gamma_prior=None,
    num_draws: int = 19,
    n_bins: int = 5,
    seed: int = 0,
    infer_beta_prior=None,
    infer_gamma_prior=None,
    infer_likelihood_scale: float = 1.0,
    region: float = 8.0,
    max_start_speed: float = 1.5,
    progress: bool = False,
) -> SBCResult:
    """Simulation-based calibration of the exact posterior on synthetic data.

    For each of ``n_sims`` simulations: a start from
    :func:`~navintent_torch.data.synthetic.random_scenarios` (its goal is not used),
    ``(goal, beta, gamma)`` drawn from the prior (goal from ``goal_grid``), a
    trajectory of exactly ``n_steps`` controls from
    :func:`~navintent_torch.data.synthetic.simulate` (arrival radius 1e-9 m, i.e. no
    stopping rule: a goal-dependent stop would be information the model does
    not use), then inference (the prior and tempering of inference may be set
    apart from the simulation's to check that miscalibration is detected).

    Statistics (documented in :func:`randomized_ranks`, :func:`randomized_pit`,
    :func:`hpd_statistic`): for the scalar quantities ``goal_x``, ``goal_y``,
    ``goal_theta``, ``beta``, ``gamma``, the randomized rank of the truth
    among ``num_draws`` exact posterior draws (:func:`sample_posterior`, Pyro's
    ``infer_discrete``), tested for uniformity by a chi-square test on
    ``n_bins`` bins, and the randomized PIT from the exact marginal (KS test);
    for the joint, the randomized highest-posterior statistic (KS test) and
    the coverage of the 50 % and 90 % randomized highest-posterior sets
    (exact binomial tests).

    Args:
        policy: the :class:`~navintent_torch.model.policy.BoltzmannPolicy` (its dtype is used).
        goal_grid: ``(K, 3)`` goal poses (m, m, rad), the support of the goal prior.
        n_sims: number of simulations ``N``.
        n_steps: controls per trajectory.
        betas, gammas: the hypothesis grids; goal_prior ``(K,)``, beta_prior,
            gamma_prior: the prior (``None`` = uniform).
        num_draws: posterior draws per simulation ``L`` (``L + 1`` a multiple of ``n_bins``).
        n_bins: bins of the rank chi-square test.
        seed: seeds everything (scenarios, truths, controls, draws, tie-breaking).
        infer_beta_prior, infer_gamma_prior: the priors inference uses
            (``None`` = the true ones); infer_likelihood_scale: its tempering.
        region, max_start_speed: of the start states (m, m/s).
        progress: progress bars.

    Returns:
        :class:`SBCResult`.
    """
    from ..data.synthetic import random_scenarios, simulate

    if n_sims < 2 or n_steps < 1:
        raise ValueError(f"need n_sims >= 2 and n_steps >= 1, got {n_sims}, {n_steps}")
    dtype = policy.controls.dtype
    device = policy.controls.device
    grid, bt, gm = _check_grid(goal_grid, betas, gammas, dtype, device)
    K, Nb, Ng = grid.shape[0], bt.numel(), gm.numel()
    gp = _prior(goal_prior, K, "goal_prior", dtype, device)
    bp = _prior(beta_prior, Nb, "beta_prior", dtype, device)
    cp = _prior(gamma_prior, Ng, "gamma_prior", dtype, device)
    gen = torch.Generator().manual_seed(int(seed))
    starts, _ = random_scenarios(
        n_sims, gen, region=region, min_goal_distance=0.0, max_start_speed=max_start_speed, dtype=dtype
    )
    k_true = torch.multinomial(gp.cpu(), n_sims, replacement=True, generator=gen).to(device)
    b_true = torch.multinomial(bp.cpu(), n_sims, replacement=True, generator=gen).to(device)
    c_true = torch.multinomial(cp.cpu(), n_sims, replacement=True, generator=gen).to(device)
    h = float(policy.q.h)
    batch = simulate(
        policy,
        starts.to(device),
        grid[k_true],
        bt[b_true],
        gm[c_true],
        t_max=n_steps * h,
        generator=gen if device.type == "cpu" else int(seed) + 1,
        arrival="position",
        arrive_radius=1e-9,
        progress=progress,
    )
    prob = make_problem(
        policy,
        batch.states,
        batch.control_indices,
        batch.mask,
        grid,
        bt,
        gm,
        goal_prior=gp,
        beta_prior=bp if infer_beta_prior is None else infer_beta_prior,
        gamma_prior=cp if infer_gamma_prior is None else infer_gamma_prior,
        likelihood_scale=infer_likelihood_scale,
        progress=progress,
    )
    log_post = direct_log_posterior(prob)  # (N, K, Nb, Ng)
    draws = sample_posterior(prob, num_draws, seed=int(seed) + 7)
    marg = joint_marginals(log_post)
    quantities = {
        "goal_x": ("goal", grid[:, 0], k_true),
        "goal_y": ("goal", grid[:, 1], k_true),
        "goal_theta": ("goal", grid[:, 2], k_true),
        "beta": ("beta", bt, b_true),
        "gamma": ("gamma", gm, c_true),
    }
    ranks, pit, rank_p, pit_p = {}, {}, {}, {}
    for q, (site, vals, truth) in quantities.items():
        ranks[q] = randomized_ranks(vals[truth], vals[draws[site]], gen)
        pit[q] = randomized_pit(vals, marg[site], truth, gen)
        rank_p[q] = rank_chi2_pvalue(ranks[q], num_draws, n_bins)
        pit_p[q] = ks_uniform_pvalue(pit[q])
    flat_true = (k_true * Nb + b_true) * Ng + c_true
    hpd = hpd_statistic(log_post, flat_true, gen)
    pit_p["joint_hpd"] = ks_uniform_pvalue(hpd)
    cov = {a: int((hpd < a).sum()) for a in (0.5, 0.9)}
    c50, m50 = _plain_hpd(log_post, flat_true, 0.5)
    c90, m90 = _plain_hpd(log_post, flat_true, 0.9)
    settings = {
        "n_sims": int(n_sims),
        "n_steps": int(n_steps),
        "goals": int(K),
        "betas": bt.tolist(),
        "gammas": gm.tolist(),
        "seed": int(seed),
        "infer_likelihood_scale": float(infer_likelihood_scale),
        "infer_beta_prior": None if infer_beta_prior is None else [float(v) for v in infer_beta_prior],
        "infer_gamma_prior": None if infer_gamma_prior is None else [float(v) for v in infer_gamma_prior],
    }
    return SBCResult(
        ranks=ranks,
        pit=pit,
        hpd=hpd,
        num_draws=int(num_draws),
        n_bins=int(n_bins),
        rank_pvalues=rank_p,
        pit_pvalues=pit_p,
        coverage50=cov[0.5] / n_sims,
        coverage90=cov[0.9] / n_sims,
        coverage_pvalues={
            "coverage50": coverage_pvalue(cov[0.5], n_sims, 0.5),
            "coverage90": coverage_pvalue(cov[0.9], n_sims, 0.9),
        },
        hpd_coverage50=float(c50.mean()),
        hpd_coverage90=float(c90.mean()),
        hpd_mass50=float(m50.mean()),
        hpd_mass90=float(m90.mean()),
        arrived=int(batch.arrived.sum()),
        settings=settings,
    )
