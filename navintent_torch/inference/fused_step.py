"""Where the filter's Bayes step runs as one fused C++ pass (:func:`navintent_torch.kernels.filter_terms`).

:func:`filter_terms` returns the fused step's numbers for the TTR policy itself (a
:class:`~navintent_torch.model.policy.BoltzmannPolicy` whose advantages are the class's own, on
a :class:`~navintent_torch.model.value.QFunction` over a product control set and a plain
:class:`~navintent_torch.model.ttr.TTRTable`), for CPU tensors in the table's dtype without
autograd, and ``None`` everywhere else; the filter then uses its tensor path
(``IntentFilter._terms``), which computes the same numbers. A policy on another value (e.g.
:class:`~navintent_torch.learn.residual.ResidualPolicy`) always takes the tensor path.
"""

from __future__ import annotations

import torch

from ..kernels import ops as kernel_ops
from ..model.dynamics import V_MAX, check_states
from ..model.habit import HabitPrior
from ..model.policy import BoltzmannPolicy, _check_beta, _check_gamma
from ..model.value import QFunction

__all__ = ["filter_terms", "filter_terms_available", "pf_step_table", "pf_step"]


def _fused_table(policy):
    """The TTR table of ``policy`` when the fused Bayes step computes its policy's numbers (the TTR
    policy itself over a product control set, the table's own look-up), else ``None``."""
    cls = type(policy)
    if (
        not isinstance(policy, BoltzmannPolicy)
        or cls.advantages is not BoltzmannPolicy.advantages
        or cls.advantages_grid is not BoltzmannPolicy.advantages_grid
    ):
        return None
    q = policy.q
    if (
        not isinstance(q, QFunction)
        or type(q).ttr_next is not QFunction.ttr_next
        or type(q)._ttr_successors is not QFunction._ttr_successors
        or not q._product
    ):
        return None
    table = q.table
    if not table.kernel_available():
        return None
    return table


def filter_terms_available(policy) -> bool:
    """Whether :meth:`~navintent_torch.inference.filter.IntentFilter.update` with ``policy`` runs
    the fused Bayes step for beliefs in the table's dtype on the CPU; builds the kernels if needed."""
    return _fused_table(policy) is not None


def filter_terms(
    policy,
    states: torch.Tensor,
    goals: torch.Tensor,
    betas: torch.Tensor,
    gammas: torch.Tensor,
    log_w: torch.Tensor,
    idx: torch.Tensor,
    log_wc: torch.Tensor,
    log_prior: torch.Tensor | None = None,
):
    """The Bayes step of one filter update in one fused pass, or ``None`` where the kernel does
    not apply (see the module docstring).

    Args:
        policy: the filter's policy.
        states: ``(B, 4)`` world-frame states (m, m, rad, m/s).
        goals: ``(B, G, 3)`` goal poses (m, m, rad).
        betas: ``(Nb,)`` optimalities (>= 0); gammas: ``(Ng,)`` discounts in (0, 1].
        log_w: ``(B, G, Nb, Ng)`` log-weights of the belief before the update.
        idx: ``(B, C)`` int64 indices of the observed control's grid corners; ``log_wc (B, C)``
            their log-weights.
        log_prior: optional ``(B, U)`` habit-prior rows (:meth:`BoltzmannPolicy.habit_log_prior
            <navintent_torch.model.policy.BoltzmannPolicy.habit_log_prior>`).

    Returns:
        ``(log_w_post (B, G, Nb, Ng), pbar (B, U), ess (B,))`` as
        :func:`navintent_torch.kernels.filter_terms`, or ``None``.

    Raises:
        ValueError: states or goals with NaN/inf, a beta < 0 or a gamma outside (0, 1] (as the
            tensor path).
    """
    if torch.is_grad_enabled() and any(t.requires_grad for t in (states, goals, log_w, log_wc)):
        return None
    table = _fused_table(policy)
    if table is None:
        return None
    tensors = (states, goals, log_w, log_wc) + (() if log_prior is None else (log_prior,))
    if (
        any(t.device.type != "cpu" or t.dtype != table.values.dtype for t in tensors)
        or idx.device.type != "cpu"
        or (torch.is_grad_enabled() and table.values.requires_grad)
    ):
        return None
    check_states(states, "states", 4)
    check_states(goals, "goals", 3)
    q = policy.q
    betas = _check_beta(torch.as_tensor(betas).detach().to("cpu", torch.float64).reshape(-1))
    gammas = _check_gamma(torch.as_tensor(gammas).detach().to("cpu", torch.float64).reshape(-1))
    return kernel_ops.filter_terms(
        table.xy_major(),
        table.kernel_geometry(),
        states,
        goals,
        q._omegas.detach().to(torch.float64),
        q._accels.detach().to(torch.float64),
        betas,
        gammas,
        log_w,
        idx,
        log_wc,
        float(q.h),
        float(V_MAX),
        log_prior=log_prior,
    )


def pf_step_table(policy, z: torch.Tensor):
    """The TTR table when the fused particle step (:func:`navintent_torch.kernels.pf_step`) computes
    ``policy``'s forecast for goal-frame particles ``z`` (the TTR policy itself, CPU, the table's
    dtype, no autograd; a habit prior of the package's own class), else ``None``."""
    table = _fused_table(policy)
    if table is None or z.device.type != "cpu" or z.dtype != table.values.dtype:
        return None
    if torch.is_grad_enabled() and (z.requires_grad or table.values.requires_grad):
        return None
    habit = getattr(policy, "habit", None)
    if habit is not None and type(habit).log_prior_index is not HabitPrior.log_prior_index:
        return None
    return table


def pf_step(
    policy,
    table,
    z: torch.Tensor,
    gamma: torch.Tensor,
    beta: torch.Tensor,
    draws: torch.Tensor,
    jitter: torch.Tensor | None,
    lp_rows: torch.Tensor | None,
    prev: torch.Tensor | None,
):
    """One fused forecast step of particles ``z (..., 4)`` (goal frames): ``(z_next (..., 4), u (...))``.

    ``gamma``, ``beta``, ``draws`` are ``(...)``; ``jitter`` ``(..., 2)`` or ``None``; the habit
    prior's context is ``lp_rows (..., U)`` (the first step) or ``prev (...)`` int64 (later steps);
    see :func:`navintent_torch.kernels.pf_step`."""
    q = policy.q
    lead = z.shape[:-1]
    habit = getattr(policy, "habit", None)
    table_lp = edges = pv = None
    rows = None
    if habit is not None:
        if lp_rows is not None:
            rows = lp_rows.reshape(-1, lp_rows.shape[-1])
        else:
            table_lp = habit.log_table.detach().to(torch.float64)
            edges = habit.speed_edges.detach().to(torch.float64)
            pv = prev.reshape(-1)
    zn, u = kernel_ops.pf_step(
        table.xy_major(),
        table.kernel_geometry(),
        z.reshape(-1, 4),
        gamma.reshape(-1),
        beta.reshape(-1),
        q._omegas.detach(),
        q._accels.detach(),
        draws.reshape(-1),
        float(q.h),
        float(V_MAX),
        None if jitter is None else jitter.reshape(-1, 2),
        rows,
        table_lp,
        edges,
        pv,
    )
    return zn.reshape(*lead, 4), u.reshape(lead)
