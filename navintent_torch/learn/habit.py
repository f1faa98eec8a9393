"""Fitting the habit prior ``p0(u | speed bin, previous control)`` to observed controls.

:func:`transition_counts` counts the control transitions of padded tracks, each continuous
control spread over its four bilinear grid corners (:func:`~navintent_torch.model.control_grid.interpolation_weights`),
so a transition ``(u_{t-1}, u_t)`` adds ``w_k(u_{t-1}) w_j(u_t)`` to 16 cells. The "no previous
control" row (and the single row of a state-free prior) holds the marginal of every control.
:func:`fit_habit` turns the counts into a :class:`~navintent_torch.model.habit.HabitPrior`;
:func:`habit_log_likelihood` scores a prior on held-out controls (nats per control), the criterion
by which :mod:`navintent_torch.learn.fit_model` chooses the conditioning and the pseudo-count.
"""

from __future__ import annotations

import math

import torch

from ..inference.controls import control_log_likelihood
from ..model.control_grid import control_grid, interpolation_weights
from ..model.habit import HabitConfig, HabitPrior
from ..utils.validation import check_int

__all__ = ["transition_counts", "fit_habit", "habit_log_likelihood", "speed_quantile_edges", "check_quantile_levels"]


def _valid_controls(states: torch.Tensor, controls: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    B, T = states.shape[:2]
    if controls.shape != (B, T - 1, 2) or not controls.is_floating_point():
        raise ValueError(f"expected continuous controls ({B}, {T - 1}, 2), got {tuple(controls.shape)}")
    mask = torch.ones(B, T, dtype=torch.bool, device=states.device) if mask is None else mask.to(states.device)
    cm = mask[:, :-1] & mask[:, 1:]
    return cm & torch.isfinite(controls).all(-1) & torch.isfinite(states[:, :-1]).all(-1)


def transition_counts(
    states: torch.Tensor,
    controls: torch.Tensor,
    mask: torch.Tensor | None,
    control_set: torch.Tensor,
    settings: HabitConfig,
    tolerance: float = 1e-3,
    log_table: torch.Tensor | None = None,
) -> torch.Tensor:
    """``(S, C, U)`` fractional transition counts of the controls of padded tracks.

    Args:
        states: ``(B, T, 4)`` states (m, m, rad, m/s); control ``t`` is taken at state ``t``.
        controls: ``(B, T-1, 2)`` continuous controls (rad/s, m/s^2).
        mask: ``(B, T)`` bool valid states (``None`` = all); a control counts where both of its
            states are valid.
        control_set: ``(U, 2)`` the product control grid.
        settings: the :class:`~navintent_torch.model.habit.HabitConfig` (conditioning).
        tolerance: see :func:`~navintent_torch.model.control_grid.interpolation_weights`.
        log_table: optional ``(S, C, U)`` log-probabilities of a current estimate (a prior's
            ``chain_log_table``): each control's (or transition's) unit count is then shared among
            its corners (corner pairs) in proportion to ``weight x probability`` under it, the
            expected counts of an EM step for the interpolated likelihood the filter uses
            (:func:`~navintent_torch.inference.controls.control_log_likelihood`); ``None``: in
            proportion to the weights alone (the first step from a uniform estimate).

    Returns:
        float64 counts: row ``(s, c)`` for speed bin ``s`` and previous control ``c`` (``c = U``,
        the last, and the only row of a state-free prior: every control, whatever came before).
    """
    U = control_set.shape[0]
    omegas, accels = control_grid(control_set.double())
    ok = _valid_controls(states, controls, mask)  # (B, T-1)
    S, C = settings.n_speed_bins, settings.n_contexts(U)
    counts = torch.zeros(S * C * U, dtype=torch.float64)
    if not bool(ok.any()):
        return counts.reshape(S, C, U)
    c = torch.where(ok[..., None], controls.double(), torch.zeros_like(controls, dtype=torch.float64))
    idx, w = interpolation_weights(c, omegas, accels, tolerance)  # (B, T-1, 4)
    w = w * ok[..., None]
    edges = torch.tensor(settings.speed_edges, dtype=torch.float64)
    speeds = states[:, :-1, 3].double()
    sbin = (
        torch.bucketize(speeds.contiguous(), edges, right=True)
        if edges.numel()
        else torch.zeros(speeds.shape, dtype=torch.int64)
    )
    none_row = C - 1
    if log_table is not None:
        if tuple(log_table.shape) != (S, C, U):
            raise ValueError(f"log_table must be {(S, C, U)} for {settings}, got {tuple(log_table.shape)}")
        lt = log_table.detach().double()
        if not bool(torch.isfinite(lt).all()) or bool((torch.logsumexp(lt, -1).abs() > 1e-6).any()):
            raise ValueError(
                "log_table must hold finite log-probabilities with rows normalized over the controls "
                "(a prior's chain_log_table)"
            )
        lt = lt.to(w.device).reshape(-1)
    # the marginal ("no previous control") row
    flat = (sbin[..., None] * C + none_row) * U + idx
    wm = w if log_table is None else _responsibilities(w, lt[flat])
    counts.index_put_((flat.reshape(-1),), wm.reshape(-1), accumulate=True)
    if settings.kind == "markov":
        prev_ok = ok[:, :-1] & ok[:, 1:]  # both the previous and this control observed
        pi, pw = idx[:, :-1], w[:, :-1] * prev_ok[..., None]  # previous control's corners
        ci, cw = idx[:, 1:], w[:, 1:] * prev_ok[..., None]
        sb = sbin[:, 1:]
        flat = (sb[..., None, None] * C + pi[..., :, None]) * U + ci[..., None, :]  # (B, T-2, 4, 4)
        pair = pw[..., :, None] * cw[..., None, :]
        if log_table is not None:
            n = pair.shape[:-2]
            pair = _responsibilities(pair.reshape(*n, 16), lt[flat].reshape(*n, 16)).reshape(pair.shape)
        if settings.pool_chain:  # one chain over all speeds, its counts in every bin's rows
            one = torch.zeros(C * U, dtype=torch.float64)
            one.index_put_(((flat % (C * U)).reshape(-1),), pair.reshape(-1), accumulate=True)
            counts += one.repeat(S)
        else:
            counts.index_put_((flat.reshape(-1),), pair.reshape(-1), accumulate=True)
    return counts.reshape(S, C, U)


def _responsibilities(w: torch.Tensor, logp: torch.Tensor) -> torch.Tensor:
    """``w * p`` renormalized to the total of ``w`` over the last dimension (zero rows stay zero)."""
    lw = torch.where(w > 0, w.log(), torch.full_like(w, -math.inf))
    r = torch.softmax(lw + logp, -1)
    return torch.where(w.sum(-1, keepdim=True) > 0, r * w.sum(-1, keepdim=True), torch.zeros_like(w))


def fit_habit(
    states: torch.Tensor,
    controls: torch.Tensor,
    mask: torch.Tensor | None,
    control_set: torch.Tensor,
    settings: HabitConfig,
    em_iterations: int = 0,
) -> HabitPrior:
    """The :class:`~navintent_torch.model.habit.HabitPrior` of ``settings`` estimated from the
    controls of padded tracks (arguments as :func:`transition_counts`), in ``control_set``'s dtype.

    ``em_iterations = 0`` shares each control among its grid corners by the bilinear weights (one
    EM step from a uniform prior); each further iteration re-shares it by weight times the current
    chain's probability (an EM step for the interpolated likelihood the filter scores observed
    controls with; the pseudo-count acts as a Dirichlet prior and the floor as a clip, so the
    plain likelihood rises at every step only as both vanish, at persistence 1, and the "no
    previous control" row is re-estimated on every control though the likelihood uses it at a
    track's first one). The prior sharpens toward the grid controls the data sit between."""
    check_int(em_iterations, "em_iterations", minimum=0)
    counts = transition_counts(states, controls, mask, control_set, settings)
    hp = HabitPrior.from_counts(counts.to(control_set.dtype), control_set, settings)
    for _ in range(em_iterations):
        counts = transition_counts(states, controls, mask, control_set, settings, log_table=hp.chain_log_table)
        hp = HabitPrior.from_counts(counts.to(control_set.dtype), control_set, settings)
    return hp


def check_quantile_levels(levels, what: str = "quantiles") -> list[float]:
    """``levels`` as floats, checked: a non-empty, strictly increasing sequence of numbers in ``(0, 1)``
    (no bools). Raises ValueError naming ``what`` otherwise."""
    try:
        q = list(levels)
    except TypeError:
        q = None
    if (
        not q
        or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not 0.0 < x < 1.0 for x in q)
        or any(b <= a for a, b in zip(q, q[1:]))
    ):
        raise ValueError(f"{what} must be increasing levels in (0, 1), got {levels!r}")
    return [float(x) for x in q]


def speed_quantile_edges(
    states: torch.Tensor, controls: torch.Tensor, mask: torch.Tensor | None, quantiles, resolution: float = 0.01
) -> tuple[float, ...]:
    """Speed bin edges (m/s) at ``quantiles`` of the speeds at which the valid controls were taken.

    Args:
        states, controls, mask: as :func:`transition_counts` (``(B, T, 4)``, ``(B, T-1, 2)``,
            ``(B, T)`` or ``None``); control ``t`` is taken at speed ``states[:, t, 3]``.
        quantiles: increasing levels in ``(0, 1)``, e.g. ``(0.25, 0.5, 0.75)`` for bins of equal mass.
        resolution: edges are rounded to this many m/s (> 0), so a fit's record and checkpoint hold
            short numbers.

    Returns:
        Strictly increasing positive edges for :class:`~navintent_torch.model.habit.HabitConfig`:
        rounded, repeats and edges at or below 0 dropped (the speed of people at rest), so fewer
        than ``len(quantiles)`` where the speeds pile up; ``()`` where none is left.

    Raises:
        ValueError: quantiles not increasing in ``(0, 1)``, a resolution not > 0, or no valid control.
    """
    q = check_quantile_levels(quantiles)
    if not (resolution > 0 and math.isfinite(resolution)):
        raise ValueError(f"resolution must be a finite number > 0, got {resolution!r}")
    ok = _valid_controls(states, controls, mask)
    if not bool(ok.any()):
        raise ValueError("no valid controls to take speed quantiles of")
    speeds = states[:, :-1, 3][ok].double()
    vals = torch.quantile(speeds, torch.tensor(q, dtype=torch.float64))
    edges = []
    for v in vals.tolist():
        e = round(round(v / resolution) * resolution, 6)
        if e > 0 and (not edges or e > edges[-1]):
            edges.append(e)
    return tuple(edges)


def habit_log_likelihood(
    habit: HabitPrior, states: torch.Tensor, controls: torch.Tensor, mask: torch.Tensor | None = None
) -> float:
    """Mean log-likelihood (nats per control) of continuous controls under ``p0`` alone (the
    ``beta -> 0`` policy), each in the context of the previous observed control as the filter
    keeps it (none at a track's first control)."""
    ok = _valid_controls(states, controls, mask)
    if not bool(ok.any()):
        raise ValueError("no valid controls to score")
    B, T1 = ok.shape
    dtype = habit.log_table.dtype
    prev = torch.full((B, 2), float("nan"), dtype=dtype)
    total, n = 0.0, 0
    for t in range(T1):  # time only
        lp = habit.log_prior(states[:, t, 3].to(dtype), prev)
        c = torch.where(ok[:, t, None], controls[:, t].to(dtype), habit.controls[0].to(dtype))
        ll = control_log_likelihood(lp, c, habit.omegas.to(dtype), habit.accels.to(dtype))
        total += float(ll[ok[:, t]].sum())
        n += int(ok[:, t].sum())
        prev = torch.where(ok[:, t, None], c, prev)
    return total / n
