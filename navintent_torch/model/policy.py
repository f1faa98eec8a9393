"""The Boltzmann (noisily rational) policy ``P(u | z; beta, gamma, g) ∝ exp(beta Q)``.

``beta`` is optimality: ``beta -> 0`` gives the uniform policy, large ``beta``
the arg-max of ``Q``. Everything is returned in log space (log-softmax).

The policy is computed from the *advantages* ``A(z, u) = Q(z, u) - max_u' Q(z, u')``
(s, ``<= 0``, exactly 0 at the best control): ``log P = beta A - logsumexp_u(beta A)``.
``beta A`` is at most 0, so ``exp(beta A)`` neither overflows nor loses the likely
controls, and one ``A`` serves every ``beta`` (the filter's hot path uses this:
:meth:`BoltzmannPolicy.advantages_grid`). A policy on another value (e.g.
:class:`~navintent_torch.learn.residual.ResidualPolicy`) overrides the ``advantages``
methods only: ``advantages`` (required; ``advantages_grid`` then falls back to
it), and ``advantages_grid`` and ``advantages_local`` for speed
(:func:`check_policy` refuses subclasses that override the log-probability
methods instead).

Habit prior. With a :class:`~navintent_torch.model.habit.HabitPrior` ``p0`` (``habit=``), the
policy is ``P(u | z, c) ∝ p0(u | c) exp(beta A)``: ``log P = beta A + log p0 - logsumexp_u(beta A +
log p0)``, where the context ``c`` is the current speed and the previous control
(``prev_controls``: continuous ``(..., 2)`` with NaN rows for none, or int64 indices with ``-1``).
The prior does not depend on the goal or on ``(beta, gamma)``: one ``(..., U)`` row
(:meth:`BoltzmannPolicy.habit_log_prior`) serves every hypothesis. Without it (``habit=None``, the
thesis's policy) nothing changes.
"""

from __future__ import annotations

import math

import torch

from .dynamics import check_states
from .habit import HabitPrior
from .value import QFunction

__all__ = ["BoltzmannPolicy", "check_policy"]


class BoltzmannPolicy(torch.nn.Module):
    """Log-probabilities of the discrete controls of a :class:`QFunction`.

    Args:
        q: the action-value module (holds the TTR table and the control set).
        habit: optional :class:`~navintent_torch.model.habit.HabitPrior` over the same controls.
    """

    def __init__(self, q: QFunction, habit: HabitPrior | None = None):
        super().__init__()
        self.q = q
        self.set_habit(habit)

    def set_habit(self, habit: HabitPrior | None) -> None:
        """Set (or remove, with ``None``) the habit prior; its controls must be the policy's."""
        if habit is not None:
            if not isinstance(habit, HabitPrior):
                raise TypeError(f"habit must be a HabitPrior or None, got {type(habit).__name__}")
            if habit.controls.shape != self.q.controls.shape or not torch.allclose(
                habit.controls.to(self.q.controls), self.q.controls, atol=1e-9
            ):
                raise ValueError("the habit prior's controls differ from the policy's")
        self.habit = habit

    def habit_log_prior(self, states: torch.Tensor, prev_controls: torch.Tensor | None = None) -> torch.Tensor | None:
        """``(..., U)`` ``log p0(u | context)`` at ``states (..., 4)`` (their speeds) after the previous
        controls ``prev_controls`` (continuous ``(..., 2)``, NaN rows for none, or int64 ``(...)``
        with ``-1`` for none, or ``None``), in the states' dtype; ``None`` without a habit prior."""
        if self.habit is None:
            return None
        return self.habit.log_prior(states[..., 3], prev_controls)

    @property
    def controls(self) -> torch.Tensor:
        """``(U, 2)`` controls ``(omega [rad/s], a [m/s^2])``."""
        return self.q.controls

    def advantages(self, states: torch.Tensor, goals: torch.Tensor, gamma: torch.Tensor | float) -> torch.Tensor:
        """``A = Q - max_u Q`` for broadcastable hypotheses.

        Args:
            states: ``(..., 4)`` world-frame states.
            goals: ``(..., 3)`` goal poses, broadcast against ``states``.
            gamma: discount in (0, 1], a float or a tensor broadcast against ``(...)``.

        Returns:
            ``(..., U)`` advantages (s), ``<= 0``, 0 at the best control.
        """
        ttr = self.q.ttr_next(states, goals)  # (..., U), checks the states
        gamma = _check_gamma(torch.as_tensor(gamma, dtype=ttr.dtype, device=ttr.device))
        return _advantages_from_ttr(ttr, gamma.unsqueeze(-1) if gamma.dim() else gamma, self.q.h)

    def advantages_local(self, states: torch.Tensor, gamma: torch.Tensor | float) -> torch.Tensor:
        """:meth:`advantages` of states given in their goal's frame.

        Args:
            states: ``(..., 4)`` goal-frame states (goal pose at the origin): e.g.
                ``to_goal_frame(z, g)``; the dynamics commute with rigid motions, so a
                predictor can step its particles in their goals' frames.
            gamma: discount in (0, 1], a float or a tensor broadcast against ``(...)``.

        Returns:
            ``(..., U)`` advantages (s), the numbers of :meth:`advantages` for the
            world-frame state and goal of this relative pose.
        """
        cls = type(self)
        if (
            cls.advantages is not BoltzmannPolicy.advantages
            and cls.advantages_local is BoltzmannPolicy.advantages_local
        ):
            raise TypeError(
                f"{type(self).__name__} overrides advantages() but not advantages_local(): "
                "override both (the particle forecast then steps in the goals' frames) or neither"
            )
        ttr = self.q.ttr_next_local(states)
        gamma = _check_gamma(torch.as_tensor(gamma, dtype=ttr.dtype, device=ttr.device))
        return _advantages_from_ttr(ttr, gamma.unsqueeze(-1) if gamma.dim() else gamma, self.q.h)

    def advantages_grid(
        self, states: torch.Tensor, goals: torch.Tensor, gammas: torch.Tensor, out: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Advantages over a grid of goals and discounts.

        Args:
            states: ``(B, 4)`` world-frame states.
            goals: ``(B, G, 3)`` goal hypotheses per trajectory.
            gammas: ``(Ng,)`` discounts.
            out: optional ``(B, G, Ng, U)`` tensor to write the result into (used when its
                shape, dtype and device fit).

        Returns:
            ``(B, G, Ng, U)`` advantages (s); the successor states and the TTR
            look-ups are computed once per (trajectory, goal, control).
        """
        check_states(states, "states", 4)
        check_states(goals, "goals", 3)
        if states.dim() != 2 or goals.dim() != 3 or goals.shape[0] != states.shape[0]:
            raise ValueError(
                f"expected states (B, 4) and goals (B, G, 3), got {tuple(states.shape)} and {tuple(goals.shape)}"
            )
        cls = type(self)
        if cls.advantages is not BoltzmannPolicy.advantages and cls.advantages_grid is BoltzmannPolicy.advantages_grid:
            # a subclass with its own value and no grid method of its own: use its advantages
            gam = torch.as_tensor(gammas, dtype=states.dtype, device=states.device).reshape(-1)
            return self.advantages(states[:, None, None, :], goals[:, :, None, :], gam)
        ttr = self.q.ttr_next(states[:, None, :], goals)  # (B, G, U), ours to overwrite
        gammas = _check_gamma(torch.as_tensor(gammas, dtype=ttr.dtype, device=ttr.device).reshape(-1))
        shape = (*ttr.shape[:-1], gammas.numel(), ttr.shape[-1])
        if out is not None and (out.dtype != ttr.dtype or out.device != ttr.device or tuple(out.shape) != shape):
            out = None
        # computed gamma-major, (Ng, B, G, U), where the per-gamma factors broadcast over whole
        # contiguous blocks; returned as the (B, G, Ng, U) view of it
        adv = _advantages_from_ttr(
            ttr.unsqueeze(0),
            gammas.reshape(-1, 1, 1, 1),
            self.q.h,
            out=None if out is None else out.permute(2, 0, 1, 3),
            inplace=True,
        )
        return adv.permute(1, 2, 0, 3)

    def advantages_from_ttr(self, ttr: torch.Tensor, gammas: torch.Tensor) -> torch.Tensor:
        """``(..., U)`` next-state TTR (s) -> ``(..., Ng, U)`` advantages (s) of the TTR value."""
        gammas = _check_gamma(torch.as_tensor(gammas, dtype=ttr.dtype, device=ttr.device).reshape(-1))
        return _advantages_from_ttr(ttr.unsqueeze(-2), gammas[:, None], self.q.h)

    def forward(
        self,
        states: torch.Tensor,
        goals: torch.Tensor,
        beta: torch.Tensor | float,
        gamma: torch.Tensor | float,
        prev_controls: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Log-probabilities for broadcastable hypotheses.

        Args:
            states: ``(..., 4)`` world-frame states.
            goals: ``(..., 3)`` goal poses.
            beta: optimality (>= 0), a float or tensor broadcast against ``(...)``.
            gamma: discount in (0, 1], likewise.
            prev_controls: the habit prior's previous controls (see :meth:`habit_log_prior`),
                broadcast against ``(...)``; ignored without a habit prior.

        Returns:
            ``(..., U)`` log P(u | z; beta, gamma, g), normalized over ``U``.
        """
        x = self.scaled_advantages(states, goals, beta, gamma)
        lp0 = self.habit_log_prior(states, prev_controls)
        return torch.log_softmax(x if lp0 is None else x + lp0.to(x.dtype), -1)

    def scaled_advantages(
        self, states: torch.Tensor, goals: torch.Tensor, beta: torch.Tensor | float, gamma: torch.Tensor | float
    ) -> torch.Tensor:
        """``beta A``: the log-probabilities up to their normalization.

        Same arguments as :meth:`forward`. Returns ``(..., U)`` values ``<= 0``
        (0 at the best control) with ``log P = beta A - logsumexp(beta A)``.
        """
        adv = self.advantages(states, goals, gamma)
        beta = _check_beta(torch.as_tensor(beta, dtype=adv.dtype, device=adv.device))
        return (beta.unsqueeze(-1) if beta.dim() else beta) * adv

    def log_probs_grid(
        self,
        states: torch.Tensor,
        goals: torch.Tensor,
        betas: torch.Tensor,
        gammas: torch.Tensor,
        prev_controls: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Log-probabilities over the joint hypothesis grid, sharing work across it.

        Args:
            states: ``(B, 4)`` world-frame states.
            goals: ``(B, G, 3)`` goal hypotheses per trajectory.
            betas: ``(Nb,)`` optimality values.
            gammas: ``(Ng,)`` discounts.
            prev_controls: the habit prior's previous controls, ``(B, 2)`` or ``(B,)`` (see
                :meth:`habit_log_prior`); ignored without a habit prior.

        Returns:
            ``(B, G, Nb, Ng, U)`` log-probabilities. The successor states and the
            TTR lookups are computed once per (trajectory, goal, control) and
            serve every (beta, gamma).
        """
        lp0 = self.habit_log_prior(states, prev_controls)
        return _log_softmax_betas(
            self.advantages_grid(states, goals, gammas), betas, None if lp0 is None else lp0[:, None, None, None, :]
        )

    def log_probs_from_ttr(
        self, ttr: torch.Tensor, betas: torch.Tensor, gammas: torch.Tensor, log_prior: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(..., U)`` next-state TTR (s) -> ``(..., Nb, Ng, U)`` log-probabilities of the TTR value;
        ``log_prior`` an optional ``(..., U)`` habit row (:meth:`habit_log_prior`)."""
        return _log_softmax_betas(
            BoltzmannPolicy.advantages_from_ttr(self, ttr, gammas),
            betas,
            None if log_prior is None else log_prior[..., None, None, :],
        )


def check_policy(policy) -> None:
    """Refuse a :class:`BoltzmannPolicy` subclass whose overrides the filter and predictors would bypass.

    They compute everything from the advantages (:meth:`BoltzmannPolicy.advantages`,
    :meth:`~BoltzmannPolicy.advantages_grid`, :meth:`~BoltzmannPolicy.advantages_local`); a
    subclass that changes the policy by overriding ``forward``, ``log_probs_grid``,
    ``log_probs_from_ttr`` or ``scaled_advantages`` instead would be silently ignored.

    Raises:
        TypeError: such a subclass, or an object that is not a :class:`BoltzmannPolicy`.
    """
    if not isinstance(policy, BoltzmannPolicy):
        raise TypeError(f"policy must be a BoltzmannPolicy (or subclass), got {type(policy).__name__}")
    cls = type(policy)
    if cls.advantages is not BoltzmannPolicy.advantages:
        return
    other = [
        m
        for m in ("forward", "log_probs_grid", "log_probs_from_ttr", "scaled_advantages")
        if getattr(cls, m) is not getattr(BoltzmannPolicy, m)
    ]
    if other:
        raise TypeError(
            f"{cls.__name__} overrides {', '.join(other)} but not advantages(): the filter and the "
            "predictors use the advantages; override advantages (and advantages_grid, "
            "advantages_local for speed) instead"
        )


def _check_beta(beta: torch.Tensor) -> torch.Tensor:
    if not bool(((beta >= 0) & (beta < math.inf)).all()):  # NaN fails both
        raise ValueError("beta must be finite and >= 0")
    return beta


def _check_gamma(gamma: torch.Tensor) -> torch.Tensor:
    if not bool(((gamma > 0) & (gamma <= 1)).all()):
        raise ValueError("gamma must lie in (0, 1]")
    return gamma


def _log_softmax_betas(adv: torch.Tensor, betas: torch.Tensor, log_prior: torch.Tensor | None = None) -> torch.Tensor:
    """``(..., Ng, U)`` advantages and ``(Nb,)`` betas -> ``(..., Nb, Ng, U)`` log-probabilities;
    ``log_prior`` an optional habit row broadcast against ``(..., 1, 1, U)``."""
    betas = _check_beta(torch.as_tensor(betas, dtype=adv.dtype, device=adv.device).reshape(-1))
    x = betas[:, None, None] * adv.unsqueeze(-3)
    return torch.log_softmax(x if log_prior is None else x + log_prior.to(x.dtype), -1)


def _advantages_from_ttr(
    ttr: torch.Tensor, gamma: torch.Tensor, h: float, out: torch.Tensor | None = None, inplace: bool = False
) -> torch.Tensor:
    """``Q - max_u Q`` (s) from the next-state TTR ``ttr (..., U)`` (s) and ``gamma`` broadcast
    against ``(..., 1)``; checked by the callers.

    With ``K = ttr / h`` and ``Q = -c (1 - gamma^(K+1))``, ``c = h / (1 - gamma)``, the best
    control has the least TTR ``t*`` and

        ``Q - Q* = -c gamma^(K*+1) (1 - gamma^((ttr - t*) / h))``,

    computed as ``f (exp((ttr - t*) log(gamma) / h) - 1)`` with ``f = c gamma^(K*+1)`` per
    (state, goal, gamma): exactly 0 at the best control, one exponential per (state, goal,
    gamma, control). While every ``gamma < 1`` is at most 0.99 (float32 and narrower) or
    ``1 - 1e-6`` (float64), ``exp(x) - 1`` is used (its absolute error, about
    ``eps h / (1 - gamma)`` seconds, is then below 1e-5 s in float32 and 1e-9 s in float64);
    otherwise ``expm1`` (slower, no cancellation for ``gamma`` near 1). For ``gamma = 1`` it is ``-(ttr - t*)``. ``out``: a tensor of the
    result's shape to write into; ``inplace``: ``ttr`` may be overwritten. Under autograd
    (an input that requires grad) everything is out of place and ``out`` is not used.
    """
    grad = torch.is_grad_enabled() and (ttr.requires_grad or gamma.requires_grad)
    if grad:
        out, inplace = None, False
    tmin = ttr.amin(-1, keepdim=True)
    dt = ttr.sub_(tmin) if inplace else ttr - tmin  # >= 0
    g_lo, g_hi = (float(g) for g in torch.aminmax(gamma.detach())) if gamma.numel() > 1 else (float(gamma),) * 2
    if g_lo >= 1.0:
        res = (-dt).expand(torch.broadcast_shapes(dt.shape, gamma.shape))
        return out.copy_(res) if out is not None else res.clone()
    one = gamma >= 1.0 if g_hi >= 1.0 else None
    g_below = gamma if one is None else torch.where(one, torch.full_like(gamma, 0.5), gamma)
    lg = torch.log(g_below)
    f = (-h / torch.expm1(lg)) * torch.exp((tmin / h + 1.0) * lg)  # c gamma^(K* + 1) per (state, gamma)
    exp_ok = float(g_below.detach().max()) <= (1.0 - 1e-6 if ttr.dtype == torch.float64 else 0.99)
    if grad:
        x = dt * (lg / h)
        adv = f * (torch.exp(x) - 1.0 if exp_ok else torch.expm1(x))
    elif exp_ok:
        adv = torch.mul(dt, lg / h, out=out).exp_()  # gamma^((ttr - t*) / h), in (0, 1]
        adv.mul_(f).sub_(f)  # f (gamma^(...) - 1): exactly 0 at the best control
    else:
        adv = torch.mul(dt, lg / h, out=out).expm1_().mul_(f)
    if one is not None:
        res = torch.where(one, -dt, adv)
        adv = adv.copy_(res) if out is not None else res
    return adv
