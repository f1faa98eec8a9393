"""Exact inference in the trajectory model by three independent routes (closed form, Pyro's
parallel enumeration, ``infer_discrete`` draws), and the online filter's agreement with it.
"""

from __future__ import annotations

import math

import torch

from ..inference.filter import FilterConfig, run_filter
from .model import _SITES, PosteriorProblem, _guide, make_problem, trajectory_model

__all__ = [
    "direct_log_posterior",
    "direct_log_evidence",
    "enumerated_log_posterior",
    "pyro_marginals",
    "pyro_log_evidence",
    "sample_posterior",
    "posterior_over_time",
    "joint_marginals",
    "total_variation",
    "filter_joint_posterior",
    "agreement_check",
]


# -- exact inference ---------------------------------------------------------------
def direct_log_posterior(problem: PosteriorProblem) -> torch.Tensor:
    """Closed-form joint posterior: ``(B, K, Nb, Ng)`` normalized log-probabilities of ``(goal, beta, gamma)``.

    ``log p(h | u) = log p(h) + tau sum_t log P(u_t | z_t; h) - logsumexp_h(...)``.
    """
    lj = problem.log_prior() + problem.likelihood_scale * problem.terms.log_lik.sum(1)
    return lj - torch.logsumexp(lj, dim=(1, 2, 3), keepdim=True)


def direct_log_evidence(problem: PosteriorProblem) -> torch.Tensor:
    """``(B,)`` log marginal likelihood ``log sum_h p(h) prod_t P(u_t | z_t; h)^tau`` (nats)."""
    lj = problem.log_prior() + problem.likelihood_scale * problem.terms.log_lik.sum(1)
    return torch.logsumexp(lj, dim=(1, 2, 3))


def enumerated_log_posterior(problem: PosteriorProblem) -> torch.Tensor:
    """Joint posterior from Pyro's parallel enumeration of :func:`trajectory_model`.

    The model runs once under ``poutine.enum`` (enumeration dims left of the two
    plates); the log-probabilities of all sites (``Trace.compute_log_prob``:
    masks and plates applied) are summed over the time plate and broadcast into
    the joint over the enumerated values, then normalized.

    Returns:
        ``(B, K, Nb, Ng)`` normalized log-probabilities of ``(goal, beta, gamma)``.
    """
    from pyro import poutine

    B, K, Nb, Ng = problem.shape
    with torch.no_grad():
        tr = poutine.trace(poutine.enum(trajectory_model, first_available_dim=-3)).get_trace(**problem.model_kwargs())
        tr.compute_log_prob()
    total = None
    dims = {}
    for name, site in tr.nodes.items():
        if site["type"] != "sample":
            continue
        lp = site["log_prob"]
        if any(f.name == "time" for f in site["cond_indep_stack"]):
            lp = lp.sum(-2, keepdim=True)
        total = lp if total is None else total + lp
        if name in _SITES:
            dims[name] = site["infer"]["_enumerate_dim"]
    nd = max(-min(dims.values()), total.dim())
    total = total.reshape((1,) * (nd - total.dim()) + tuple(total.shape))  # dims [..., time(1), B]
    order = [nd - 1] + [nd + dims[s] for s in _SITES]
    rest = [d for d in range(nd) if d not in order]
    joint = total.permute(order + rest)  # (B, K, Nb, Ng, 1, ...): the rest are size-1 dims
    joint = joint.reshape(joint.shape[:4]).expand(B, K, Nb, Ng)
    return joint - torch.logsumexp(joint, dim=(1, 2, 3), keepdim=True)


def pyro_marginals(problem: PosteriorProblem) -> dict:
    """Posterior marginals from ``TraceEnum_ELBO.compute_marginals``.

    Returns:
        dict ``goal (B, K)``, ``beta (B, Nb)``, ``gamma (B, Ng)`` probabilities.
    """
    from pyro.infer import TraceEnum_ELBO

    with torch.no_grad():
        m = TraceEnum_ELBO(max_plate_nesting=2).compute_marginals(trajectory_model, _guide, **problem.model_kwargs())
    return {s: torch.softmax(m[s].logits, -1) for s in _SITES}


def pyro_log_evidence(problem: PosteriorProblem) -> float:
    """Total log marginal likelihood of all ``B`` trajectories (nats), ``-TraceEnum_ELBO.loss``.

    With every latent site enumerated and an empty guide the ELBO is exact.
    """
    from pyro.infer import TraceEnum_ELBO

    with torch.no_grad():
        return -float(TraceEnum_ELBO(max_plate_nesting=2).loss(trajectory_model, _guide, **problem.model_kwargs()))


def sample_posterior(problem: PosteriorProblem, num_draws: int, seed: int = 0, max_elements: int = 2**23) -> dict:
    """Exact joint posterior draws of ``(goal, beta, gamma)`` by ``infer_discrete``.

    :func:`trajectory_model` runs inside a ``pyro.plate("draws", n, dim=-3)``
    under ``infer_discrete(temperature=1)`` (forward filtering, backward
    sampling over the enumerated sites), so each trajectory gets independent
    exact draws. Pyro broadcasts the observation site over the draws plate,
    which makes tensors of ``K Nb Ng n (T-1) B`` elements; the draws are
    therefore made in chunks of ``n`` with ``K Nb Ng n (T-1) B <= max_elements``
    (memory, not accuracy: the chunks are independent draws too). Pyro samples
    from torch's global generator; it is seeded with ``seed`` inside
    ``torch.random.fork_rng`` so the caller's global random state is left as it was.

    Args:
        problem: the :class:`PosteriorProblem`.
        num_draws: draws per trajectory ``S``.
        seed: random seed.
        max_elements: memory bound of one chunk (see above).

    Returns:
        dict ``goal``, ``beta``, ``gamma``: ``(B, S)`` int64 indices.
    """
    import pyro
    from pyro import poutine
    from pyro.infer import infer_discrete

    if num_draws < 1:
        raise ValueError(f"num_draws must be positive, got {num_draws}")
    B, K, Nb, Ng = problem.shape
    T1 = problem.terms.log_lik.shape[1]
    chunk = int(max(1, min(num_draws, max_elements // max(1, K * Nb * Ng * T1 * B))))
    kw = problem.model_kwargs()

    def draws_model(n):
        with pyro.plate("draws", n, dim=-3):
            trajectory_model(**kw)

    sampler = infer_discrete(draws_model, first_available_dim=-4, temperature=1)
    parts = {s: [] for s in _SITES}
    dev = problem.states.device
    with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []), torch.no_grad():
        torch.manual_seed(int(seed))
        done = 0
        while done < num_draws:
            n = min(chunk, num_draws - done)
            tr = poutine.trace(sampler).get_trace(n)
            for s in _SITES:
                parts[s].append(tr.nodes[s]["value"].reshape(n, B))  # (n, 1, B) -> (n, B)
            done += n
    return {s: torch.cat(v, 0).T.contiguous().to(torch.int64) for s, v in parts.items()}


def posterior_over_time(problem: PosteriorProblem) -> torch.Tensor:
    """Exact joint posterior after each prefix of the controls.

    Returns:
        ``(B, T, K, Nb, Ng)`` normalized log-probabilities; index ``t`` has
        seen the controls ``0..t-1`` (``t = 0`` is the prior), as
        :class:`~navintent_torch.inference.filter.FilterRun` records.
    """
    ll = problem.likelihood_scale * problem.terms.log_lik
    cum = torch.cat([torch.zeros_like(ll[:, :1]), torch.cumsum(ll, 1)], 1)
    lj = problem.log_prior()[:, None] + cum
    return lj - torch.logsumexp(lj, dim=(2, 3, 4), keepdim=True)


def joint_marginals(log_post: torch.Tensor) -> dict:
    """``(..., K, Nb, Ng)`` joint log-probabilities -> dict of marginal probabilities
    ``goal (..., K)``, ``beta (..., Nb)``, ``gamma (..., Ng)``."""
    p = log_post.exp()
    return {"goal": p.sum((-1, -2)), "beta": p.sum((-1, -3)), "gamma": p.sum((-2, -3))}


# -- agreement with the filter ---------------------------------------------------------
def total_variation(log_p: torch.Tensor, log_q: torch.Tensor, dims=(1, 2, 3)) -> torch.Tensor:
    """``0.5 sum |p - q|`` over ``dims`` of two log-probability tensors (e.g. ``(B, K, Nb, Ng)`` -> ``(B,)``)."""
    return 0.5 * (log_p.exp() - log_q.exp()).abs().sum(dims)


def _float_tuple(x):
    """A tuple of Python floats (via float64: a float32 tensor of 0.1 is not 0.1), or ``None``."""
    return None if x is None else tuple(float(v) for v in torch.as_tensor(x, dtype=torch.float64).reshape(-1))


def filter_joint_posterior(
    policy,
    states: torch.Tensor,
    controls: torch.Tensor,
    state_mask,
    goal_grid,
    betas,
    gammas,
    beta_prior=None,
    gamma_prior=None,
    control_tolerance: float = 1e-3,
) -> torch.Tensor:
    """The online filter run with ``goal_grid`` as a static particle set.

    :func:`~navintent_torch.inference.filter.run_filter` with
    ``FilterConfig(walk_sigma=(0, 0, 0), zeta_threshold=inf, ess_fraction=0)``
    (no random walk, no re-draws, no resampling) and ``goal_candidates=goal_grid``.

    Args:
        policy, states ``(B, T, 4)``, controls ``(B, T-1)`` or ``(B, T-1, 2)``,
        state_mask ``(B, T)`` bool or ``(B,)`` lengths or ``None``: as
        :func:`~navintent_torch.inference.filter.run_filter`.
        goal_grid: ``(K, 3)``; betas, gammas, beta_prior, gamma_prior: the hypotheses and priors.

    Returns:
        ``(B, K, Nb, Ng)`` the filter's final joint log-weights.
    """
    bt = _float_tuple
    cfg = FilterConfig(
        betas=bt(betas),
        gammas=bt(gammas),
        beta_prior=bt(beta_prior),
        gamma_prior=bt(gamma_prior),
        walk_sigma=(0.0, 0.0, 0.0),
        zeta_threshold=float("inf"),
        ess_fraction=0.0,
        control_tolerance=control_tolerance,
    )
    run = run_filter(policy, states, controls, mask=state_mask, config=cfg, record=False, goal_candidates=goal_grid)
    return run.belief.log_w


def _control_mask(state_mask, B: int, T: int, device) -> torch.Tensor:
    """Control mask ``(B, T-1)`` as the filter derives it from a state mask or lengths."""
    if state_mask is None:
        return torch.ones(B, T - 1, dtype=torch.bool, device=device)
    sm = state_mask.to(device)
    if sm.dtype != torch.bool:
        sm = torch.arange(T, device=device)[None, :] < sm[:, None]
    return sm[:, :-1] & sm[:, 1:]


def agreement_check(
    policy,
    states: torch.Tensor,
    controls: torch.Tensor,
    state_mask,
    goal_grid,
    betas,
    gammas,
    beta_prior=None,
    gamma_prior=None,
) -> dict:
    """Online filter (static grid) versus the exact Pyro posterior, per trajectory.

    Args: as :func:`filter_joint_posterior` (uniform goal prior: the filter's).

    Returns:
        dict: ``tv (B,)`` total variation between the filter's joint and
        :func:`enumerated_log_posterior`, ``tv_max``, ``tv_direct_max`` (filter
        against :func:`direct_log_posterior`), ``pyro_vs_direct_max`` (largest
        absolute difference of the two exact log posteriors at entries with
        probability > 1e-12), and the three log posteriors.
    """
    B, T = states.shape[:2]
    cmask = _control_mask(state_mask, B, T, states.device)
    prob = make_problem(
        policy, states, controls, cmask, goal_grid, betas, gammas, beta_prior=beta_prior, gamma_prior=gamma_prior
    )
    lp_filter = filter_joint_posterior(
        policy, states, controls, state_mask, prob.goal_grid, betas, gammas, beta_prior, gamma_prior
    )
    lp_pyro = enumerated_log_posterior(prob)
    lp_direct = direct_log_posterior(prob)
    tv = total_variation(lp_filter.to(lp_pyro), lp_pyro)
    sig = lp_direct > math.log(1e-12)
    return {
        "tv": tv,
        "tv_max": float(tv.max()),
        "tv_direct_max": float(total_variation(lp_filter.to(lp_pyro), lp_direct).max()),
        "pyro_vs_direct_max": float((lp_pyro - lp_direct)[sig].abs().max()),
        "log_post_filter": lp_filter,
        "log_post_pyro": lp_pyro,
        "log_post_direct": lp_direct,
    }
