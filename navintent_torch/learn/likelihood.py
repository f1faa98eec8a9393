"""Control log-likelihoods used to fit and judge the residual: marginal over goal candidates or the
filter's belief (:func:`marginal_control_log_likelihood`) and the online one-step predictive
(:func:`online_control_log_likelihood`).
"""

from __future__ import annotations

import math

import torch

from ..inference.controls import control_grid, control_log_likelihood
from ..inference.filter import FilterConfig, IntentFilter
from .windows import ControlData

__all__ = ["marginal_control_log_likelihood", "online_control_log_likelihood"]


# -- likelihoods ----------------------------------------------------------------------------
def _hypothesis_prior(config: FilterConfig, goal_mask: torch.Tensor, dtype, device) -> torch.Tensor:
    """``(B, K, Nb, Ng)`` log prior: uniform over the real candidates times the ``(beta, gamma)`` prior."""
    lk = torch.where(goal_mask, 0.0, -math.inf).to(dtype=dtype, device=device)
    lk = lk - torch.logsumexp(lk, 1, keepdim=True)
    return lk[:, :, None, None] + config.log_prior(dtype, device)[None, None]


def marginal_control_log_likelihood(
    policy, data: ControlData, config: FilterConfig = FilterConfig(), progress: bool = False
) -> torch.Tensor:
    """Log-likelihood of each window's controls, goal and ``(beta, gamma)`` unknown.

    Window mixture (``data.log_w is None``): ``log p(w) = logsumexp_h [log prior(h) + sum_t
    log P(u_t | z_t; h)]`` over ``h = (g_k, beta, gamma)`` with the candidates of ``data``
    (uniform) and the ``(beta, gamma)`` grid and prior of ``config``, held fixed over the window.
    Per-step belief (``data.log_w`` given): ``sum_t logsumexp_h [log w_t(h) + log P(u_t | z_t; h)]``
    (then ``config.betas``/``gammas`` must be the grid of ``log_w``). A policy with a habit prior
    gets each step's previous control from :meth:`ControlData.previous_controls`.

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy` or :class:`ResidualPolicy`.
        data: the windows.
        config: ``betas``, ``gammas``, their priors and ``control_tolerance`` are used.
        progress: tqdm bar over time steps.

    Returns:
        ``(B,)`` log-likelihoods (nats), in the policy's dtype; divide their sum by
        ``data.n_controls`` for nats per control.
    """
    dtype, device = policy.controls.dtype, policy.controls.device
    omegas, accels = control_grid(policy.controls)
    states, controls = (t.to(dtype=dtype, device=device) for t in data.clean())
    goals = data.goals.to(dtype=dtype, device=device)
    cm = data.control_mask.to(device)
    prev = data.previous_controls().to(dtype=dtype, device=device) if policy.habit is not None else None
    betas = torch.tensor(config.betas, dtype=dtype, device=device)
    gammas = torch.tensor(config.gammas, dtype=dtype, device=device)
    B = states.shape[0]
    if data.per_step:
        _check_grid_of(data, config)
        log_w = data.log_w.to(dtype=dtype, device=device)
        total = states.new_zeros(B)
    else:
        total = _hypothesis_prior(config, data.goal_mask.to(device), dtype, device)
    steps = range(states.shape[1] - 1)
    if progress:
        from ..utils.progress import progress_bar

        steps = progress_bar(steps, desc="control log-likelihood", unit="step")
    with torch.no_grad():
        for t in steps:
            lp = policy.log_probs_grid(
                states[:, t],
                goals[:, t] if data.per_step else goals,
                betas,
                gammas,
                prev_controls=None if prev is None else prev[:, t],
            )
            ll = control_log_likelihood(lp, controls[:, t], omegas, accels, config.control_tolerance)
            if data.per_step:
                step_ll = torch.logsumexp((log_w[:, t] + ll).reshape(B, -1), -1)
                total = total + torch.where(cm[:, t], step_ll, torch.zeros_like(step_ll))
            else:
                total = total + torch.where(cm[:, t, None, None, None], ll, torch.zeros_like(ll))
    if data.per_step:
        return total
    return torch.logsumexp(total.reshape(B, -1), -1)


def _check_grid_of(data: ControlData, config: FilterConfig) -> None:
    nb, ng = data.log_w.shape[-2:]
    if (nb, ng) != (len(config.betas), len(config.gammas)):
        raise ValueError(
            f"the per-step weights are over {nb} betas x {ng} gammas, the config has "
            f"{len(config.betas)} x {len(config.gammas)}"
        )


def online_control_log_likelihood(
    policy,
    states: torch.Tensor,
    controls: torch.Tensor,
    mask: torch.Tensor | None = None,
    config: FilterConfig = FilterConfig(),
    generator=0,
    goal_candidates: torch.Tensor | None = None,
    progress: bool = False,
) -> torch.Tensor:
    """One-step predictive log-likelihood of each observed control under the online filter.

    At step ``t`` the filter's belief (built from the controls ``0..t-1`` only) gives the
    predictive ``Pbar(u) = sum_h w_t(h) P(u | z_t; h)``; the result is ``log Pbar(u_t)``
    (bilinear interpolation for continuous controls); then the belief is updated with
    ``u_t`` by :class:`~navintent_torch.inference.filter.IntentFilter`. Loops over time only.

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy` or :class:`ResidualPolicy`.
        states: ``(B, T, 4)`` world-frame states.
        controls: ``(B, T-1, 2)`` continuous controls (omega [rad/s], a [m/s^2]).
        mask: ``(B, T)`` bool valid states (a prefix per row); ``None`` = all valid.
        config: the filter's settings.
        generator: seed or generator of the filter (see :func:`~navintent_torch.inference.filter.run_filter`).
        goal_candidates: initial goal particles (see :meth:`IntentFilter.init`).
        progress: tqdm bar.

    Returns:
        ``(B, T-1)`` log-likelihoods (nats), 0 where a control does not count (an end state invalid).
    """
    from ..inference.rng import _check_generator

    if states.dim() != 3 or states.shape[-1] != 4 or tuple(controls.shape) != (states.shape[0], states.shape[1] - 1, 2):
        raise ValueError(
            f"expected states (B, T, 4) and controls (B, T-1, 2), got {tuple(states.shape)} and {tuple(controls.shape)}"
        )
    B, T = states.shape[:2]
    dtype, device = policy.controls.dtype, policy.controls.device
    mask = torch.ones(B, T, dtype=torch.bool, device=device) if mask is None else mask.to(device)
    states = states.to(dtype=dtype, device=device)
    states = torch.where(mask[..., None], states, torch.zeros_like(states))
    cm = mask[:, :-1] & mask[:, 1:]
    controls = controls.to(dtype=dtype, device=device)
    controls = torch.where(cm[..., None], controls, torch.zeros_like(controls))
    filt = IntentFilter(policy, config)
    gen = _check_generator(generator, B)
    belief = filt.init(states[:, 0], gen, goal_candidates)
    out = []
    steps = range(T - 1)
    if progress:
        from ..utils.progress import progress_bar

        steps = progress_bar(steps, desc="online control log-likelihood", unit="step")
    with torch.no_grad():
        for t in steps:
            lp = policy.log_probs_grid(
                states[:, t], belief.goals, belief.betas, belief.gammas, prev_controls=belief.last_control
            )
            log_pred = torch.logsumexp(belief.log_w[..., None] + lp, dim=(1, 2, 3))  # (B, U)
            ll = control_log_likelihood(log_pred, controls[:, t], filt.omegas, filt.accels, config.control_tolerance)
            out.append(torch.where(cm[:, t], ll, torch.zeros_like(ll)))
            belief = filt.update(belief, states[:, t], controls[:, t], cm[:, t], gen)
    return torch.stack(out, 1) if out else states.new_zeros(B, 0)
