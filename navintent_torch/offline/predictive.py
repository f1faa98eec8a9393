"""Posterior predictive checks on real data (Wasserstein distances of speed, turn rate and
acceleration, the control histogram's TV) and the online filter against the exact posterior.
"""

from __future__ import annotations

import torch

from ..inference.controls import control_grid, interpolation_weights
from ..inference.filter import FilterConfig, run_filter
from .exact import joint_marginals, posterior_over_time, sample_posterior
from .model import _SITES, PosteriorProblem

__all__ = ["wasserstein1", "histogram_tv", "posterior_predictive_check", "online_vs_offline"]


# -- distances between samples ----------------------------------------------------------
def wasserstein1(
    x: torch.Tensor, y: torch.Tensor, x_weights: torch.Tensor | None = None, y_weights: torch.Tensor | None = None
) -> float:
    """Wasserstein-1 distance between two weighted 1D samples, ``int |F_x - F_y|`` (units of the samples).

    Args:
        x: ``(N,)`` and y: ``(M,)`` samples; x_weights ``(N,)``, y_weights
            ``(M,)`` non-negative weights (``None`` = equal), normalized here.
    """
    x = torch.as_tensor(x).reshape(-1).double().cpu()
    y = torch.as_tensor(y).reshape(-1).double().cpu()
    if x.numel() == 0 or y.numel() == 0:
        raise ValueError("wasserstein1 needs non-empty samples")
    if not (torch.isfinite(x).all() and torch.isfinite(y).all()):
        raise ValueError("wasserstein1: samples contain NaN or inf")

    def cdf_at(s, w, pts):
        w = torch.ones_like(s) if w is None else torch.as_tensor(w).reshape(-1).double().cpu()
        if w.shape != s.shape or (w < 0).any() or w.sum() <= 0:
            raise ValueError("weights must match their sample, be non-negative and not all zero")
        ss, order = torch.sort(s)
        cw = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(w[order], 0) / w.sum()])
        return cw[torch.searchsorted(ss, pts, right=True)]

    pts = torch.sort(torch.cat([x, y])).values
    d = torch.diff(pts)
    fx = cdf_at(x, x_weights, pts[:-1])
    fy = cdf_at(y, y_weights, pts[:-1])
    return float(((fx - fy).abs() * d).sum())


def histogram_tv(p: torch.Tensor, q: torch.Tensor) -> float:
    """Total variation ``0.5 sum |p - q|`` between two histograms (counts or weights, normalized here)."""
    p = torch.as_tensor(p).double().reshape(-1)
    q = torch.as_tensor(q).double().reshape(-1)
    if p.shape != q.shape or p.sum() <= 0 or q.sum() <= 0:
        raise ValueError("histograms must have the same bins and positive totals")
    return float(0.5 * (p / p.sum() - q / q.sum()).abs().sum())


# -- real data: posterior predictive and online versus offline ---------------------------------
def _simulate_hypotheses(policy, starts, problem, k, b, c, n_steps, seed):
    from ..data.synthetic import simulate

    h = float(policy.q.h)
    dev = starts.device
    return simulate(
        policy,
        starts,
        problem.goal_grid[k],
        problem.betas[b],
        problem.gammas[c],
        t_max=n_steps * h,
        generator=torch.Generator().manual_seed(int(seed)) if dev.type == "cpu" else int(seed),
        arrival="position",
        arrive_radius=1e-9,
    )


def _sample_summaries(states, controls):
    """Speeds (m/s) of all states, turn rates (rad/s) and accelerations (m/s^2) of all controls, flat."""
    return states[..., 3].reshape(-1), controls[..., 0].reshape(-1), controls[..., 1].reshape(-1)


def posterior_predictive_check(problem: PosteriorProblem, num_draws: int = 20, seed: int = 0) -> dict:
    """Posterior (and prior) predictive check of real windows with continuous controls.

    For every window, ``num_draws`` exact posterior draws of ``(goal, beta, gamma)``
    (:func:`sample_posterior`); from the window's observed first state one
    trajectory per draw of the same number of steps is simulated with
    :func:`~navintent_torch.data.synthetic.simulate` (no stopping rule, as in the
    model). The pooled speeds (all states), turn rates and accelerations (all
    controls) and control-index histograms are compared with the observed
    ones: Wasserstein-1 distances for the continuous quantities, total
    variation for the 35-bin control histogram (an observed continuous control
    counts for the four grid controls around it with its bilinear weights, as
    in the likelihood). The same is done with draws from the prior as a
    reference: a model that learned something from the data is closer to it
    under the posterior than under the prior.

    Args:
        problem: a :class:`PosteriorProblem` of ``B`` windows, states ``(B, T, 4)``,
            continuous controls ``(B, T-1, 2)``, all observed.
        num_draws: simulated trajectories per window and per predictive.
        seed: seeds the draws and the simulations.

    Returns:
        dict: ``posterior`` and ``prior``, each ``{speed_w1 [m/s], turn_rate_w1
        [rad/s], accel_w1 [m/s^2], control_tv}``; ``samples`` (tensors for
        plots), ``omegas``/``accels`` (the control grid), ``num_draws``.
    """
    if problem.terms.discrete:
        raise ValueError("posterior_predictive_check expects continuous controls (real data)")
    if not bool(problem.mask.all()):
        raise ValueError("posterior_predictive_check expects fully observed windows (mask all true)")
    policy = problem.policy
    B, T = problem.states.shape[:2]
    S = int(num_draws)
    obs_v, obs_w, obs_a = _sample_summaries(problem.states, problem.controls)
    omegas, accels = control_grid(policy.controls.to(problem.states.dtype))
    U = policy.controls.shape[0]
    idx, wts = interpolation_weights(problem.controls.reshape(-1, 2), omegas, accels, 1e-3)
    obs_hist = torch.bincount(idx.reshape(-1).cpu(), weights=wts.reshape(-1).double().cpu(), minlength=U)
    starts = problem.states[:, 0].repeat_interleave(S, 0)  # (B*S, 4), window-major
    post = sample_posterior(problem, S, seed=seed)
    g = torch.Generator().manual_seed(int(seed) + 11)
    K = problem.shape[1]
    prior_draws = {"goal": torch.multinomial(problem.goal_prior.expand(B, K).cpu(), S, replacement=True, generator=g)}
    for site, pr in (("beta", problem.beta_prior), ("gamma", problem.gamma_prior)):
        prior_draws[site] = torch.multinomial(pr.cpu(), B * S, replacement=True, generator=g).reshape(B, S)
    out, samples = {}, {"observed": {"speed": obs_v, "turn_rate": obs_w, "accel": obs_a, "control_hist": obs_hist}}
    for j, (name, dr) in enumerate((("posterior", post), ("prior", prior_draws))):
        dev = problem.states.device
        k, b, c = (dr[s].reshape(-1).to(dev) for s in _SITES)
        sim = _simulate_hypotheses(policy, starts, problem, k, b, c, T - 1, int(seed) + 101 + j)
        v, w, a = _sample_summaries(sim.states, sim.controls)
        hist = torch.bincount(sim.control_indices.reshape(-1).cpu().clamp(min=0), minlength=U).double()
        out[name] = {
            "speed_w1": wasserstein1(v, obs_v),
            "turn_rate_w1": wasserstein1(w, obs_w),
            "accel_w1": wasserstein1(a, obs_a),
            "control_tv": histogram_tv(hist, obs_hist),
        }
        samples[name] = {"speed": v, "turn_rate": w, "accel": a, "control_hist": hist}
    out["samples"] = samples
    out["num_draws"] = S
    out["omegas"], out["accels"] = omegas.tolist(), accels.tolist()
    return out


def online_vs_offline(
    problem: PosteriorProblem,
    config: FilterConfig | None = None,
    seed: int = 0,
    goal_candidates: torch.Tensor | None = None,
) -> dict:
    """How far the online filter (evolving particles) is from the exact posterior over time.

    The filter (:func:`~navintent_torch.inference.filter.run_filter` with ``config``,
    default :class:`~navintent_torch.inference.filter.FilterConfig` with the problem's
    ``betas``/``gammas``/priors: 50 particles from the spread-out set, random
    walk, re-draws, resampling) runs on each window; the exact posterior is
    :func:`posterior_over_time` on the goal grid. At every time ``t`` (after
    ``t`` controls): total variation between the filter's and the exact
    marginals of ``beta`` and of ``gamma``, and the distance (m) between the
    filter's posterior-mean goal position and the exact one.

    Args:
        problem: a :class:`PosteriorProblem` of fully observed windows.
        config: the filter's settings (its betas/gammas must be the problem's).
        seed: the filter's seed (per-trajectory streams).
        goal_candidates: the filter's initial particles (``None``: its
            spread-out set); with ``problem.goal_grid`` and a static ``config``
            the distances vanish (a check of this function).

    Returns:
        dict: ``beta_tv``, ``gamma_tv``, ``goal_distance_m``: ``(B, T)``
        tensors; ``summary``: their means over windows and time, at the last
        step, and their maxima; ``times`` ``(T,)`` s.
    """
    if config is None:
        config = FilterConfig(
            betas=tuple(problem.betas.tolist()),
            gammas=tuple(problem.gammas.tolist()),
            beta_prior=tuple(problem.beta_prior.tolist()),
            gamma_prior=tuple(problem.gamma_prior.tolist()),
        )
    if (
        len(config.betas) != problem.betas.numel()
        or len(config.gammas) != problem.gammas.numel()
        or not torch.allclose(torch.tensor(config.betas, dtype=torch.float64), problem.betas.double().cpu())
        or not torch.allclose(torch.tensor(config.gammas, dtype=torch.float64), problem.gammas.double().cpu())
    ):
        raise ValueError("the filter's betas/gammas must be the problem's")
    B, T = problem.states.shape[:2]
    smask = torch.ones(B, T, dtype=torch.bool, device=problem.states.device)
    smask[:, 1:] = problem.mask
    run = run_filter(
        problem.policy,
        problem.states,
        problem.controls,
        mask=smask,
        config=config,
        generator=int(seed),
        goal_candidates=goal_candidates,
    )
    exact = joint_marginals(posterior_over_time(problem))  # (B, T, .)
    beta_tv = 0.5 * (run.beta.to(exact["beta"]) - exact["beta"]).abs().sum(-1)
    gamma_tv = 0.5 * (run.gamma.to(exact["gamma"]) - exact["gamma"]).abs().sum(-1)
    mean_xy = exact["goal"] @ problem.goal_grid[:, :2]  # (B, T, 2)
    gdist = (run.mean_goal[..., :2].to(mean_xy) - mean_xy).norm(dim=-1)

    def stats(x):
        return {"mean": float(x.mean()), "final_mean": float(x[:, -1].mean()), "max": float(x.max())}

    return {
        "beta_tv": beta_tv,
        "gamma_tv": gamma_tv,
        "goal_distance_m": gdist,
        "times": torch.arange(T, dtype=torch.float64) * float(problem.policy.q.h),
        "redraws": int(run.redraws[:, -1].sum()),
        "resamples": int(run.resamples[:, -1].sum()),
        "summary": {
            "beta_tv": stats(beta_tv),
            "gamma_tv": stats(gamma_tv),
            "goal_distance_m": stats(gdist),
            "filter_redraws_total": int(run.redraws[:, -1].sum()),
            "filter_resamples_total": int(run.resamples[:, -1].sum()),
        },
    }
