"""The habit prior: a reference policy ``p0(u | c)`` over the discrete controls.

With a habit prior the Boltzmann policy becomes::

    P(u | z; g, beta, gamma, c) ∝ p0(u | c) exp(beta A(z, u; g, gamma))

(``A = Q - max_u Q`` the advantages). With ``beta -> 0`` a person then walks as people walk
(keeps their heading and speed, keeps turning) instead of picking controls uniformly at random;
with large ``beta`` the value still dominates. Without a habit prior (``p0`` uniform) the policy
is the thesis's.

Contexts ``c`` (:class:`HabitConfig`):

* ``kind="state_free"``: one context, ``p0(u)``;
* ``kind="markov"``: the previous control, ``p0(u | u_prev)``: ``U`` contexts plus one for "no
  previous control" (the first step of a track, whose row is the marginal over every
  transition). A continuous previous control (real data) is represented by its four bilinear
  grid corners (:func:`~navintent_torch.model.control_grid.interpolation_weights`) and its row is
  the mixture ``sum_k w_k p0(u | c_k)``, a proper distribution;
* ``persistence`` (Markov only): ``lambda`` in ``[0, 1]``, the share of a row that follows the
  previous control: ``lambda p0(u | u_prev) + (1 - lambda) p0(u | none)`` (the "no previous control"
  row of the same speed bin, which is the state-free prior's estimate): a person keeps turning
  with probability ``lambda`` and otherwise picks a control as anyone does. ``1`` is the plain
  first-order chain, ``0`` forecasts exactly as the state-free prior (a fitted model chooses it by
  its forecast, :mod:`navintent_torch.learn.fit_model`);
* ``speed_edges``: optionally, the current speed's bin (m/s) as a further context (the rows are
  per (speed bin, previous control));
* ``pool_chain`` (Markov with speed bins only): the previous-control rows counted over every speed
  bin together (one chain, the same in every bin), the "no previous control" row per bin: with a
  persistence below 1 a person keeps turning as anyone does and otherwise picks a control as people
  at their speed do, from far fewer numbers than a chain per bin (``35 x 35`` per bin).

The table is stored as log-probabilities ``(S, C, U)`` (``S`` speed bins, ``C`` contexts),
normalized per row and floored at ``floor`` times the row's largest probability (then
renormalized), so that ``p0(u | c) exp(beta A)`` never vanishes for every control: the best
control (``A = 0``) always keeps at least the floor. It is estimated from training controls by
:meth:`HabitPrior.from_counts` (Dirichlet pseudo-counts); counting the transitions of tracks is
:func:`~navintent_torch.learn.habit.transition_counts`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

from .control_grid import control_grid, interpolation_weights

__all__ = ["HabitConfig", "HabitPrior", "KINDS"]

KINDS = ("state_free", "markov")


@dataclass(frozen=True)
class HabitConfig:
    """How a :class:`HabitPrior` is conditioned and smoothed.

    Attributes:
        kind: ``"state_free"`` (``p0(u)``) or ``"markov"`` (``p0(u | previous control)``).
        speed_edges: increasing speed bin edges (m/s); ``()`` for no speed context.
        pseudo_count: Dirichlet pseudo-count added to every cell before normalizing (> 0).
        floor: least probability of a control relative to its row's most likely one, in (0, 1).
        persistence: ``lambda`` in ``[0, 1]`` (``kind="markov"`` only; see the module docstring):
            each previous-control row is ``lambda`` times its own estimate plus ``1 - lambda``
            times the "no previous control" row, after the floor. ``1`` is the plain chain.
        pool_chain: the previous-control rows counted over all speed bins together (``kind="markov"``
            with ``speed_edges`` only; the module docstring); the table keeps its ``(S, C, U)`` layout.
    """

    kind: str = "markov"
    speed_edges: tuple[float, ...] = ()
    pseudo_count: float = 1.0
    floor: float = 1e-4
    persistence: float = 1.0
    pool_chain: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        e = tuple(float(x) for x in self.speed_edges)
        if any(not math.isfinite(x) for x in e) or any(b <= a for a, b in zip(e, e[1:])):
            raise ValueError(f"speed_edges must be finite and increasing, got {self.speed_edges}")
        if not (self.pseudo_count > 0 and math.isfinite(self.pseudo_count)):
            raise ValueError(f"pseudo_count must be positive and finite, got {self.pseudo_count}")
        if not 0 < self.floor < 1:
            raise ValueError(f"floor must lie in (0, 1), got {self.floor}")
        if isinstance(self.persistence, bool) or not 0.0 <= self.persistence <= 1.0:
            raise ValueError(f"persistence must lie in [0, 1], got {self.persistence!r}")
        if not isinstance(self.pool_chain, bool):
            raise ValueError(f"pool_chain must be a bool, got {self.pool_chain!r}")
        if self.pool_chain and (self.kind != "markov" or not self.speed_edges):
            raise ValueError(
                "pool_chain applies to a markov habit with speed bins only (it pools the "
                "previous-control rows over the bins)"
            )
        if self.kind != "markov" and self.persistence != 1.0:
            raise ValueError(
                f"persistence applies to a markov habit only (kind {self.kind!r} has no previous "
                f"control to persist), got {self.persistence}"
            )

    @property
    def n_speed_bins(self) -> int:
        return len(self.speed_edges) + 1

    def n_contexts(self, n_controls: int) -> int:
        """``C``: 1 for ``state_free``, ``U + 1`` for ``markov`` (the last is "no previous control")."""
        return 1 if self.kind == "state_free" else n_controls + 1


class HabitPrior(torch.nn.Module):
    """A fitted habit prior ``p0(u | speed bin, previous control)`` over a product control grid.

    Args:
        log_table: ``(S, C, U)`` log-probabilities (rows normalized over ``U``), ``S =
            settings.n_speed_bins``, ``C = settings.n_contexts(U)``: for a Markov prior the plain
            chain's (persistence 1); the prior's own rows mix it with ``settings.persistence``
            (kept as ``chain_log_table``, the prior used everywhere as ``log_table``).
        controls: ``(U, 2)`` the control set (omega-major product grid, rad/s and m/s^2).
        settings: the :class:`HabitConfig`.
    """

    def __init__(self, log_table: torch.Tensor, controls: torch.Tensor, settings: HabitConfig):
        super().__init__()
        if not isinstance(settings, HabitConfig):
            raise TypeError(f"settings must be a HabitConfig, got {type(settings).__name__}")
        U = controls.shape[0]
        expect = (settings.n_speed_bins, settings.n_contexts(U), U)
        if tuple(log_table.shape) != expect:
            raise ValueError(
                f"log_table must be {expect} for {U} controls and {settings}, got {tuple(log_table.shape)}"
            )
        if not bool(torch.isfinite(log_table).all()):
            raise ValueError("log_table must be finite (every control keeps the floor probability)")
        norm = torch.logsumexp(log_table.double(), -1)
        if not bool((norm.abs() < 1e-6).all()):
            raise ValueError(
                f"the rows of log_table must be normalized (largest |log sum| {float(norm.abs().max()):.3g})"
            )
        omegas, accels = control_grid(controls)
        self.settings = settings
        self.register_buffer("chain_log_table", log_table.clone())
        lam = settings.persistence
        if settings.kind == "markov" and lam != 1.0:
            p = log_table.double().exp()
            p = torch.cat([lam * p[:, :-1] + (1.0 - lam) * p[:, -1:], p[:, -1:]], 1)
            log_table = (p / p.sum(-1, keepdim=True)).log().to(log_table.dtype)
        self.register_buffer("log_table", log_table.clone())
        self.register_buffer("controls", controls.clone())
        self.register_buffer("omegas", omegas.clone())
        self.register_buffer("accels", accels.clone())
        self.register_buffer("speed_edges", torch.tensor(settings.speed_edges, dtype=log_table.dtype))

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_counts(cls, counts: torch.Tensor, controls: torch.Tensor, settings: HabitConfig) -> HabitPrior:
        """The prior from transition counts ``(S, C, U)`` (non-negative; fractional counts of
        interpolated controls are fine): ``(counts + pseudo_count)`` normalized per row, floored,
        then (a Markov prior) each previous-control row mixed with its speed bin's "no previous
        control" row by ``settings.persistence`` (a mixture of floored rows keeps the floor)."""
        if not bool(torch.isfinite(counts).all()) or bool((counts < 0).any()):
            raise ValueError("counts must be finite and non-negative")
        c = counts.double() + settings.pseudo_count
        p = c / c.sum(-1, keepdim=True)
        p = torch.maximum(p, settings.floor * p.amax(-1, keepdim=True))
        p = p / p.sum(-1, keepdim=True)
        return cls(p.log().to(counts.dtype if counts.is_floating_point() else torch.float64), controls, settings)

    @classmethod
    def uniform(cls, controls: torch.Tensor, settings: HabitConfig = HabitConfig("state_free")) -> HabitPrior:
        """The uniform prior (the thesis's policy, for tests)."""
        U = controls.shape[0]
        shape = (settings.n_speed_bins, settings.n_contexts(U), U)
        return cls(torch.full(shape, -math.log(U), dtype=controls.dtype), controls, settings)

    def plain_chain(self) -> HabitPrior:
        """This prior at persistence 1 (the first-order chain it was mixed from; itself where it is
        already one or not Markov): the ablation of the persistence."""
        if self.settings.kind != "markov" or self.settings.persistence == 1.0:
            return self
        return HabitPrior(self.chain_log_table, self.controls, replace(self.settings, persistence=1.0))

    # -- contexts ----------------------------------------------------------------------------
    @property
    def num_controls(self) -> int:
        return self.controls.shape[0]

    def speed_bin(self, speeds: torch.Tensor) -> torch.Tensor:
        """``(...)`` speeds (m/s) -> ``(...)`` int64 bin indices in ``[0, S)``."""
        if self.speed_edges.numel() == 0:
            return torch.zeros(speeds.shape, dtype=torch.int64, device=speeds.device)
        return torch.bucketize(speeds.contiguous(), self.speed_edges.to(speeds), right=True)

    def context_weights(
        self, prev_controls: torch.Tensor | None, batch_shape, dtype, device, tolerance: float = 1e-3
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The contexts of previous controls and their weights.

        Args:
            prev_controls: ``(..., 2)`` continuous previous controls (rad/s, m/s^2) with NaN rows
                for "none", or ``(...)`` int64 indices with ``-1`` for "none", or ``None`` (none
                for every row).
            batch_shape: the leading shape ``(...)`` (used when ``prev_controls`` is ``None``).

        Returns:
            ``ctx (..., K)`` int64 context indices and ``w (..., K)`` weights summing to 1.
        """
        U = self.num_controls
        none_ctx = 0 if self.settings.kind == "state_free" else U
        if self.settings.kind == "state_free" or prev_controls is None:
            shape = tuple(batch_shape) + (1,)
            return (
                torch.full(shape, none_ctx, dtype=torch.int64, device=device),
                torch.ones(shape, dtype=dtype, device=device),
            )
        if not prev_controls.is_floating_point():
            idx = prev_controls.to(torch.int64)
            if bool(((idx < -1) | (idx >= U)).any()):
                raise ValueError(f"previous control indices must lie in [-1, {U})")
            idx = torch.where(idx < 0, torch.full_like(idx, none_ctx), idx)
            return idx[..., None], torch.ones(idx.shape + (1,), dtype=dtype, device=device)
        missing = torch.isnan(prev_controls).any(-1)
        safe = torch.where(missing[..., None], torch.zeros_like(prev_controls), prev_controls)
        idx, w = interpolation_weights(safe, self.omegas.to(safe), self.accels.to(safe), tolerance)
        idx = torch.where(missing[..., None], torch.full_like(idx, none_ctx), idx)
        w = torch.where(missing[..., None], torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=w.dtype, device=w.device), w)
        return idx, w.to(dtype)

    def log_prior(
        self, speeds: torch.Tensor, prev_controls: torch.Tensor | None = None, tolerance: float = 1e-3
    ) -> torch.Tensor:
        """``log p0(u | context)`` for every control.

        Args:
            speeds: ``(...)`` current speeds (m/s) (the state the control is taken from).
            prev_controls: see :meth:`context_weights`.

        Returns:
            ``(..., U)`` log-probabilities (normalized over ``U``) in the dtype of ``speeds``.
        """
        dtype, device = speeds.dtype, speeds.device
        table = self.log_table.to(device=device, dtype=dtype)
        s = self.speed_bin(speeds)  # (...)
        ctx, w = self.context_weights(prev_controls, speeds.shape, dtype, device, tolerance)  # (..., K)
        rows = table[s[..., None].expand(ctx.shape), ctx]  # (..., K, U)
        if ctx.shape[-1] == 1:
            return rows[..., 0, :]
        lw = torch.where(w > 0, w.log(), torch.full_like(w, -math.inf))
        return torch.logsumexp(rows + lw[..., None], -2)

    def log_prior_index(self, speeds: torch.Tensor, prev_index: torch.Tensor) -> torch.Tensor:
        """:meth:`log_prior` for int64 previous control indices ``(...)`` (``-1`` for none): one
        gather, for the particle forecast's inner loop."""
        U = self.num_controls
        table = self.log_table.to(device=speeds.device, dtype=speeds.dtype)
        if self.settings.kind == "state_free":
            ctx = torch.zeros_like(prev_index)
        else:
            ctx = torch.where(prev_index < 0, torch.full_like(prev_index, U), prev_index)
        return table[self.speed_bin(speeds), ctx]

    def extra_repr(self) -> str:
        s = self.settings
        pool = ", pool_chain=True" if s.pool_chain else ""
        return (
            f"kind={s.kind!r}, speed_edges={s.speed_edges}, persistence={s.persistence:g}{pool}, U={self.num_controls}"
        )
