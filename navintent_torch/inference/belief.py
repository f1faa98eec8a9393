"""The filter's state: goal particles and the log-weights of the joint belief over
(goal particle, beta, gamma), batched over trajectories."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

__all__ = ["Belief", "select"]


@dataclass
class Belief:
    """Joint belief over (goal, beta, gamma) for ``B`` trajectories.

    Attributes:
        goals: ``(B, G, 3)`` goal particles ``(x [m], y [m], theta [rad])``, world frame.
        log_w: ``(B, G, Nb, Ng)`` normalized log-probabilities of the joint
            hypotheses (``logsumexp`` over the last three dimensions is 0).
        betas: ``(Nb,)`` optimality values.
        gammas: ``(Ng,)`` discounts.
        zeta: ``(B,)`` latest model-mismatch index in ``[0, 1]`` (0 before any update).
        redraws: ``(B,)`` number of goal re-draws so far (int64).
        last_control: ``(B, 2)`` the last observed control ``(omega [rad/s], a [m/s^2])``, NaN
            before the first one: the context of a habit prior
            (:mod:`navintent_torch.model.habit`). Default: NaN.
        resamples: ``(B,)`` number of systematic resamplings of the goal particles so far (int64).
            Default: zeros.
        window_states: ``(B, W, 4)`` the states (m, m, rad, m/s) of the last ``W`` observed controls,
            oldest first, for the goal moves (:mod:`navintent_torch.inference.moves`); ``W = 0``
            (the default) when the filter makes no moves.
        window_controls: ``(B, W, 4)`` int64 grid controls of those steps: the bilinear corners of a
            continuous control, or the index itself, padded with 0.
        window_log_weights: ``(B, W, 4)`` log-weights of those corners (``-inf`` padding).
        window_log_prior: ``(B, W, U)`` the habit prior's rows ``log p0(u | context)`` at those steps
            (zeros without a habit prior); ``(B, W, 0)`` when ``W = 0``.
        window_valid: ``(B, W)`` bool, which of the ``W`` slots hold an observed step.
        moves: ``(B,)`` int64 number of accepted goal moves so far. Default: zeros.

    Every field but ``betas`` and ``gammas`` is per trajectory (batch-first), so :meth:`index`,
    :meth:`to` and :func:`select` treat them alike; a new field needs no change there.
    """

    goals: torch.Tensor
    log_w: torch.Tensor
    betas: torch.Tensor
    gammas: torch.Tensor
    zeta: torch.Tensor
    redraws: torch.Tensor
    last_control: torch.Tensor | None = None
    resamples: torch.Tensor | None = None
    window_states: torch.Tensor | None = None
    window_controls: torch.Tensor | None = None
    window_log_weights: torch.Tensor | None = None
    window_log_prior: torch.Tensor | None = None
    window_valid: torch.Tensor | None = None
    moves: torch.Tensor | None = None

    SHARED = ("betas", "gammas")
    """Fields that are not per trajectory."""

    def __post_init__(self):
        B, G = self.goals.shape[:2]
        if self.last_control is None:
            self.last_control = torch.full((B, 2), float("nan"), dtype=self.goals.dtype, device=self.goals.device)
        if tuple(self.last_control.shape) != (B, 2):
            raise ValueError(f"last_control must be ({B}, 2), got {tuple(self.last_control.shape)}")
        if self.resamples is None:
            self.resamples = torch.zeros(B, dtype=torch.int64, device=self.goals.device)
        if tuple(self.resamples.shape) != (B,):
            raise ValueError(f"resamples must be ({B},), got {tuple(self.resamples.shape)}")
        if self.moves is None:
            self.moves = torch.zeros(B, dtype=torch.int64, device=self.goals.device)
        if tuple(self.moves.shape) != (B,):
            raise ValueError(f"moves must be ({B},), got {tuple(self.moves.shape)}")
        self._check_window(B)
        if self.goals.dim() != 3 or self.goals.shape[-1] != 3:
            raise ValueError(f"goals must be (B, G, 3), got {tuple(self.goals.shape)}")
        expect = (B, G, self.betas.numel(), self.gammas.numel())
        if tuple(self.log_w.shape) != expect:
            raise ValueError(f"log_w must be {expect}, got {tuple(self.log_w.shape)}")

    WINDOW = ("window_states", "window_controls", "window_log_weights", "window_log_prior", "window_valid")
    """The fields of the observation window of the goal moves."""

    def _check_window(self, B: int) -> None:
        given = [n for n in self.WINDOW if getattr(self, n) is not None]
        if not given:  # no window: the filter makes no moves
            dtype, device = self.goals.dtype, self.goals.device
            self.window_states = torch.zeros(B, 0, 4, dtype=dtype, device=device)
            self.window_controls = torch.zeros(B, 0, 4, dtype=torch.int64, device=device)
            self.window_log_weights = torch.zeros(B, 0, 4, dtype=dtype, device=device)
            self.window_log_prior = torch.zeros(B, 0, 0, dtype=dtype, device=device)
            self.window_valid = torch.zeros(B, 0, dtype=torch.bool, device=device)
            return
        if len(given) != len(self.WINDOW):
            raise ValueError(f"the window fields come together: got only {', '.join(given)}")
        W = self.window_valid.shape[1] if self.window_valid.dim() == 2 else -1
        want = {
            "window_states": (B, W, 4),
            "window_controls": (B, W, 4),
            "window_log_weights": (B, W, 4),
            "window_valid": (B, W),
        }
        for n, shape in want.items():
            if tuple(getattr(self, n).shape) != shape:
                raise ValueError(f"{n} must be {shape}, got {tuple(getattr(self, n).shape)}")
        lp = self.window_log_prior
        if lp.dim() != 3 or tuple(lp.shape[:2]) != (B, W):
            raise ValueError(f"window_log_prior must be ({B}, {W}, U), got {tuple(lp.shape)}")
        if self.window_controls.dtype != torch.int64 or self.window_valid.dtype != torch.bool:
            raise ValueError("window_controls must be int64 and window_valid bool")

    @property
    def window(self) -> int:
        """``W``, the number of observation slots of the goal moves (0: none)."""
        return self.window_valid.shape[1]

    @property
    def batch_size(self) -> int:
        return self.goals.shape[0]

    def to(self, *args, **kwargs) -> Belief:
        """A copy with every tensor moved/cast like ``Tensor.to`` (integer tensors keep their dtype)."""
        out = {}
        for f in fields(self):
            t = getattr(self, f.name)
            if t.is_floating_point():
                out[f.name] = t.to(*args, **kwargs)
            else:
                dev = kwargs.get("device", next((a for a in args if isinstance(a, (str, torch.device))), None))
                out[f.name] = t.to(dev) if dev is not None else t
        return Belief(**out)

    def clone(self) -> Belief:
        return replace(self, **{f.name: getattr(self, f.name).clone() for f in fields(self)})

    def probs(self) -> torch.Tensor:
        """``(B, G, Nb, Ng)`` joint probabilities."""
        return self.log_w.exp()

    def beta_marginal(self) -> torch.Tensor:
        """``(B, Nb)`` posterior of beta."""
        return torch.logsumexp(self.log_w, dim=(1, 3)).exp()

    def gamma_marginal(self) -> torch.Tensor:
        """``(B, Ng)`` posterior of gamma."""
        return torch.logsumexp(self.log_w, dim=(1, 2)).exp()

    def goal_marginal(self) -> torch.Tensor:
        """``(B, G)`` posterior weight of each goal particle."""
        return torch.logsumexp(self.log_w, dim=(2, 3)).exp()

    def mean_goal(self) -> torch.Tensor:
        """``(B, 3)`` posterior mean goal; the heading is the circular mean (rad)."""
        w = self.goal_marginal()
        xy = (w[..., None] * self.goals[..., :2]).sum(1)
        c = (w * torch.cos(self.goals[..., 2])).sum(1)
        s = (w * torch.sin(self.goals[..., 2])).sum(1)
        return torch.cat([xy, torch.atan2(s, c)[:, None]], -1)

    @classmethod
    def per_trajectory(cls) -> tuple[str, ...]:
        """The names of the per-trajectory (batch-first) fields."""
        return tuple(f.name for f in fields(cls) if f.name not in cls.SHARED)

    def index(self, idx) -> Belief:
        """The belief of a subset of trajectories (``idx`` indexes the batch dimension)."""
        return replace(self, **{n: getattr(self, n)[idx] for n in self.per_trajectory()})

    def put(self, rows: torch.Tensor, other: Belief) -> Belief:
        """A copy with the trajectories ``rows (R,)`` replaced by those of ``other`` (``R`` trajectories)."""
        return replace(
            self, **{n: getattr(self, n).index_put((rows,), getattr(other, n)) for n in self.per_trajectory()}
        )


def select(cond: torch.Tensor, a: Belief, b: Belief) -> Belief:
    """Per trajectory: ``a`` where ``cond (B,)`` is true, else ``b`` (``betas``, ``gammas`` of ``b``)."""
    out = {}
    for n in Belief.per_trajectory():
        x, y = getattr(a, n), getattr(b, n)
        out[n] = torch.where(cond.reshape((-1,) + (1,) * (x.dim() - 1)), x, y)
    return replace(b, **out)
