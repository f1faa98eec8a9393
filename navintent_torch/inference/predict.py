"""Predictions of a person's future states from the filter's belief.

Two predictors of the state ``k`` Euler steps (``k h`` seconds) ahead, both
mixing over every joint hypothesis ``(goal particle, beta, gamma)`` of a
:class:`~navintent_torch.inference.belief.Belief` with its weight:

* :func:`predict_pf` (particle forecast): ``M`` state particles per
  trajectory; each draws one hypothesis from the belief, then ``k`` controls
  from the Boltzmann policy, stepping the Euler dynamics. Equal weights. The
  cost is ``k`` policy evaluations of ``B M`` states; any ``k``.
* :func:`predict_bf` (brute force): exact enumeration of all ``U^k`` control
  sequences (``U = 35``). The state after a sequence is deterministic; its
  probability is ``sum_h w_h prod_t P(u_t | z_t; h)``. Only for ``k <= 3``.

:func:`occupancy_grid` turns either into an x-y occupancy heat map
(histogram, or a Gaussian kernel density integrated over each cell).

Cost of :func:`predict_bf` (per trajectory, ``H = G Nb Ng`` hypotheses, ``U = 35``):
the policy is evaluated at the ``1 + U + ... + U^(k-1)`` internal nodes of
the tree only (the ``U^k`` leaves need just the dynamics), i.e. ``(U^k - 1) /
(U - 1) * G * U`` TTR look-ups: ``1 261 * 50 * 35 = 2.2 M`` for ``k = 3, G = 50``.
Level ``t < k`` keeps ``U^t H`` log-weights; the last level is mixed over the
hypotheses chunk by chunk, so only ``U^k`` weights, states and sequences are
stored there (about ``(U^(k-1) H + 8 U^k) B`` numbers: 0.6 M for ``k = 3,
G = 50, Nb = Ng = 2, B = 1``), plus the work of one policy call of at most
``BF_CHUNK_POINTS`` look-ups (~100 MB). Time and memory grow linearly in
``B`` and ``G``; ``navintent perf`` measures both predictors (the default
table, ``B = 1, G = 50``: of the order of 1 / 5 / 120 ms for ``k = 1 / 2 / 3``, and
about 1 ms per step for the particle forecast with ``M = 200``).

The particle forecast steps every particle in its own goal's frame (the Euler
step commutes with rigid motions), so the policy needs no change of frame per
step (:meth:`~navintent_torch.model.policy.BoltzmannPolicy.advantages_local`); the
kept steps are moved back to the world frame at the end.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, replace

import torch

from ..kernels.build import fused_enabled
from ..model.control_grid import grid_spacing
from ..model.dynamics import V_MAX, _step, check_states, step, wrap_angle
from ..model.policy import check_policy
from ..model.value import from_goal_frame, to_goal_frame
from ..utils.progress import progress_bar
from .belief import Belief
from .fused_step import pf_step, pf_step_table
from .predictions import ParticlePrediction
from .rng import TrajectoryRNG

__all__ = [
    "predict_pf",
    "predict_bf",
    "occupancy_grid",
    "SequencePrediction",
    "BF_MAX_STEPS",
    "BF_CHUNK_POINTS",
    "ACCEL_NOISE_MIN_SPEED",
]


ACCEL_NOISE_MIN_SPEED = 0.3
"""m/s: the speed below which :func:`predict_pf`'s ``accel_noise`` turns a particle as if at this speed
(a cross-track kick of a person at rest cannot be a turn rate of its size over zero)."""

BF_MAX_STEPS = 3
"""Largest horizon (steps) :func:`predict_bf` accepts: ``35^4 = 1.5 M`` sequences per trajectory
times the hypotheses is past what exact enumeration is for; use :func:`predict_pf`."""

BF_CHUNK_POINTS = 2**19
"""TTR look-ups (states x goals x controls) per policy call in :func:`predict_bf`; bounds its memory."""


@dataclass
class SequencePrediction(ParticlePrediction):
    """A :class:`ParticlePrediction` whose particles are control sequences (the output of :func:`predict_bf`).

    Attributes:
        states: ``(B, M, 4)`` state after each sequence ``(x [m], y [m], theta [rad], v [m/s])``.
        log_w: ``(B, M)`` normalized log-probabilities of the sequences (``-inf`` for padding).
        sequences: ``(B, M, k)`` int64 control indices ``(u_1, ..., u_k)`` into
            ``policy.controls``. Without pruning, particle ``m`` is the sequence
            whose base-``U`` digits are ``(u_1, ..., u_k)`` (``u_1`` most significant).
    """

    sequences: torch.Tensor | None = None


# ---------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------


def _is_int(x) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _parse_steps(k_steps, return_all_steps: bool) -> tuple[list[int], bool]:
    """The horizons to return and whether the result is a dict keyed by step."""
    if _is_int(k_steps):
        ks = [int(k_steps)]
        as_dict = bool(return_all_steps)
    elif isinstance(k_steps, (list, tuple)) and len(k_steps) > 0 and all(_is_int(k) for k in k_steps):
        ks = sorted({int(k) for k in k_steps})
        as_dict = True
    else:
        raise ValueError(f"k_steps must be a positive int or a non-empty list of positive ints, got {k_steps!r}")
    if ks[0] < 1:
        raise ValueError(f"k_steps must be >= 1, got {k_steps!r}")
    if return_all_steps:
        ks = list(range(1, ks[-1] + 1))
    return ks, as_dict


def _check_inputs(states: torch.Tensor, belief: Belief) -> Belief:
    """Validate ``states (B, 4)`` and ``belief``; return the belief on ``states``' device and dtype."""
    check_states(states, "states", 4)
    if states.dim() != 2:
        raise ValueError(f"states must have shape (B, 4), got {tuple(states.shape)}")
    if not isinstance(belief, Belief):
        raise TypeError(f"belief must be a navintent_torch.Belief, got {type(belief).__name__}")
    B = states.shape[0]
    if belief.batch_size != B:
        raise ValueError(f"belief is for {belief.batch_size} trajectories but states has {B} rows")
    check_states(belief.goals, "belief.goals", 3)
    if torch.isnan(belief.log_w).any() or (belief.log_w == math.inf).any():
        raise ValueError("belief.log_w contains NaN or +inf")
    for name in ("betas", "gammas"):
        t = getattr(belief, name)
        if t.dim() != 1 or t.numel() == 0 or not torch.isfinite(t).all():
            raise ValueError(f"belief.{name} must be a non-empty finite 1-D tensor, got {t}")
    if bool((belief.betas < 0).any()):
        raise ValueError(f"belief.betas must be >= 0, got {belief.betas}")
    if not bool(((belief.gammas > 0) & (belief.gammas <= 1)).all()):
        raise ValueError(f"belief.gammas must lie in (0, 1], got {belief.gammas}")
    # the tolerance follows the precision the weights were normalized in (a float32 belief used
    # with float64 states, or cast to float64, is normalized to float32 precision only)
    low = belief.log_w.dtype in (torch.float16, torch.bfloat16)
    tol = 1e-2 if low else 1e-4
    belief = belief.to(device=states.device, dtype=states.dtype)
    total = torch.logsumexp(belief.log_w.reshape(B, belief.log_w[0].numel() if B else 1), -1)
    if not (total.abs() <= tol).all():
        bad = int((total.abs() > tol).nonzero()[0])
        raise ValueError(
            f"belief.log_w is not normalized: trajectory {bad} has total probability "
            f"{float(total[bad].double().exp()):.7g} (log {float(total[bad]):.3g}; the tolerance on the "
            f"log is {tol:g})"
        )
    if B and belief.log_w.numel():  # renormalize in log space: the forecasts' weights sum to 1 exactly
        belief = replace(belief, log_w=belief.log_w - total.reshape(B, *([1] * (belief.log_w.dim() - 1))))
    return belief


def _make_generator(generator) -> torch.Generator | TrajectoryRNG | None:
    if generator is None or isinstance(generator, (torch.Generator, TrajectoryRNG)):
        return generator
    if _is_int(generator):
        return torch.Generator().manual_seed(int(generator))
    raise TypeError(
        f"generator must be a torch.Generator, a TrajectoryRNG, an int seed or None, got {type(generator).__name__}"
    )


def _inverse_cdf(probs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Categorical draws by inversion.

    Args:
        probs: ``(..., N)`` non-negative (unnormalized) probabilities, positive sum.
        u: ``(..., S)`` uniforms in ``[0, 1)``, ``S`` draws per distribution.

    Returns:
        ``(..., S)`` int64 indices ``i`` with ``P(i) = probs_i / sum(probs)``; an
        index of zero probability is never returned.
    """
    cdf = probs.cumsum(-1)
    total = cdf[..., -1:]
    # v < total, so the draw is at most the last index of positive probability (whose
    # cumulative sum is the total); an index of zero probability repeats the previous
    # cumulative sum, and searchsorted (right) never stops at it
    v = torch.minimum(u * total, torch.nextafter(total, torch.zeros_like(total)))
    if probs.shape[-1] <= 64:  # the index is the number of cumulative sums <= v: one compare and a sum
        return (cdf.unsqueeze(-2) <= v.unsqueeze(-1)).sum(-1).clamp_(max=probs.shape[-1] - 1)
    return torch.searchsorted(cdf, v, right=True).clamp_(max=probs.shape[-1] - 1)


# ---------------------------------------------------------------------------
# particle forecast
# ---------------------------------------------------------------------------


@torch.no_grad()
def predict_pf(
    policy,
    states: torch.Tensor,
    belief: Belief,
    k_steps: int | list[int],
    n_particles: int = 200,
    generator: torch.Generator | int | None = None,
    return_all_steps: bool = True,
    progress: bool = False,
    state_std: torch.Tensor | None = None,
    control_jitter: tuple[float, float] | None = None,
    tail_fraction: float = 0.0,
    tail_scale: float = 1.0,
    cell_jitter: bool = False,
    start_particles: torch.Tensor | None = None,
    accel_noise: torch.Tensor | None = None,
):
    """Particle forecast of the states ``k`` steps ahead.

    Each of ``M = n_particles`` particles per trajectory draws a joint
    hypothesis ``(goal particle, beta, gamma)`` from ``belief`` (probability
    ``exp(log_w)``), then for ``t = 1..k`` a control ``u_t ~ P(u | z_{t-1}; goal,
    beta, gamma)`` from ``policy`` and steps ``z_t = step(z_{t-1}, u_t, policy.q.h)``.
    Batched over trajectories and particles; loops over time steps only.

    Randomness: all uniforms are drawn up front as ``torch.rand((B, 1 + K, M))``
    with ``K = max(k_steps)`` (one for the hypothesis and one per step per
    particle; categorical draws by inverse CDF). Trajectory ``b`` uses the
    ``b``-th consecutive block of the generator's stream, so with a CPU
    generator, predicting ``B`` trajectories at once gives the same particles
    as predicting them one at a time in order with the same generator (and the
    same ``M`` and ``K``) where the uniforms are the only draw (with a start spread,
    jitter or ``start_particles`` drawn from the same generator, only a
    ``TrajectoryRNG`` keeps that). The uniforms are drawn on the generator's device
    (``states``' device when ``generator`` is ``None``: the global RNG). With a
    :class:`~navintent_torch.inference.rng.TrajectoryRNG` (one counter-based stream per
    trajectory) the same draws come from trajectory ``b``'s own stream instead, so a
    trajectory's particles do not depend on the others in the batch nor on its position in it
    (draw calls in the same order: the uniforms, the start-state normals where ``state_std`` is
    given, the control jitter's normals where ``control_jitter`` is given, the cell jitter's
    uniforms where ``cell_jitter`` is on, the acceleration noise's normals where ``accel_noise``
    is given).

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy`.
        states: ``(B, 4)`` current states ``(x [m], y [m], theta [rad], v [m/s])``.
        belief: the joint belief of the ``B`` trajectories.
        k_steps: a horizon ``k >= 1`` (steps of ``policy.q.h`` s) or a list of horizons.
        n_particles: ``M``, particles per trajectory.
        generator: a ``torch.Generator``, a ``TrajectoryRNG`` of ``B`` streams, an int seed
            (a fresh CPU generator), or ``None`` for the global RNG.
        return_all_steps: return every step ``1..max(k_steps)``.
        progress: show a progress bar over the time steps.
        state_std: optional ``(B, 4)`` standard deviations (m, m, rad, m/s) of the current
            state estimate: each particle then starts from ``states + state_std * N(0, I)``
            (heading wrapped, speed clipped to ``[0, v_max]``), so the forecast carries the
            tracker's uncertainty. The normals are drawn after the uniforms, so ``None``
            leaves the random stream as before.
        control_jitter: optional ``(sigma_omega [rad/s], sigma_a [m/s^2])``: each sampled discrete
            control is moved by Gaussian noise of these standard deviations before the step (the
            grid's controls are coarse, real controls continuous); the habit prior's context stays
            the sampled grid control. The normals are drawn after all others.
        tail_fraction: share in ``[0, 1)`` of the particles (the first ``round(tail_fraction M)``)
            whose start noise is ``tail_scale`` times ``state_std``: a heavy-tailed start spread.
        cell_jitter: move each sampled grid control by a triangular offset of half-width one grid
            spacing per axis (``spacing * (U1 - U2)``, the grid must be evenly spaced): the
            continuous control density whose bilinear interpolation is the likelihood the filter
            scores observed controls with (a mixture of the grid's hat functions, weighted by the
            policy's probabilities). An edge control's offset reaches a full spacing past the grid's
            bound, where the likelihood, which clips observed controls to the bounds, has half a hat.
            Added to ``control_jitter`` where both are given; the habit's context stays the grid
            control. The uniforms are drawn after all others.
        start_particles: optional ``(B, M, 4)`` start state of every particle (m, m, rad, m/s),
            instead of ``states`` for all of them (e.g. drawn from the noise bank,
            :meth:`~navintent_torch.inference.noise_bank.NoiseBankEstimate.sample_states`);
            ``state_std`` must then be ``None`` (the spread is in the draws).
        accel_noise: optional ``(B, M)`` white acceleration noise of each particle, ``sigma``
            (m/s^2 per sqrt(s), >= 0; e.g. the noise bank's hypothesis it was drawn from): each
            step its velocity vector takes a Gaussian kick of ``sigma sqrt(h)`` (m/s) per axis, as
            the bank's constant-velocity model has it, on top of the sampled control: the
            acceleration moves by ``sigma / sqrt(h) N(0, 1)`` and the turn rate by
            ``sigma / (sqrt(h) max(v, ACCEL_NOISE_MIN_SPEED)) N(0, 1)`` (the cross-track kick over
            the particle's speed ``v``, floored so that a person at rest turns at a finite rate).
            Added to the jitters above; the habit's context stays the grid control. The
            ``(K, M, 2)`` normals are drawn after all others.

    Returns:
        A dict ``{k: ParticlePrediction}`` (``states (B, M, 4)``, ``log_w (B, M)``
        all ``-log M``) keyed by step, for every step ``1..max(k_steps)`` if
        ``return_all_steps`` else for the listed ``k_steps``; a single
        :class:`ParticlePrediction` if ``k_steps`` is an int and
        ``return_all_steps`` is false. Same dtype and device as ``states``.
    """
    check_policy(policy)
    belief = _check_inputs(states, belief)
    steps, as_dict = _parse_steps(k_steps, return_all_steps)
    if not _is_int(n_particles) or n_particles < 1:
        raise ValueError(f"n_particles must be a positive int, got {n_particles!r}")
    if control_jitter is not None:
        control_jitter = tuple(float(x) for x in control_jitter)
        if len(control_jitter) != 2 or any(not (x >= 0 and math.isfinite(x)) for x in control_jitter):
            raise ValueError(f"control_jitter must be two finite values >= 0, got {control_jitter}")
        if control_jitter == (0.0, 0.0):
            control_jitter = None
    if not isinstance(cell_jitter, bool):
        raise ValueError(f"cell_jitter must be a bool, got {cell_jitter!r}")
    if not (0.0 <= tail_fraction < 1.0) or not (tail_scale > 0 and math.isfinite(tail_scale)):
        raise ValueError(
            f"tail_fraction must lie in [0, 1) and tail_scale be positive, got {tail_fraction}, {tail_scale}"
        )
    gen = _make_generator(generator)
    B, M, K = states.shape[0], int(n_particles), steps[-1]
    if accel_noise is not None:
        if (
            tuple(accel_noise.shape) != (B, M)
            or not bool(torch.isfinite(accel_noise).all())
            or bool((accel_noise < 0).any())
        ):
            raise ValueError(
                f"accel_noise must be a finite, non-negative ({B}, {M}) tensor (m/s^2 per sqrt(s)), "
                f"got {tuple(accel_noise.shape)}"
            )
    G, Nb, Ng = belief.log_w.shape[1:]
    dtype, device = states.dtype, states.device
    if B == 0:  # an empty batch: empty forecasts
        out = {k: ParticlePrediction(states=states.new_zeros(0, M, 4), log_w=states.new_zeros(0, M)) for k in steps}
        return out if as_dict else out[steps[0]]
    controls = policy.controls.to(device=device, dtype=dtype)
    h = policy.q.h

    per_trajectory = isinstance(gen, TrajectoryRNG)
    if per_trajectory and gen.batch_size != B:
        raise ValueError(f"the TrajectoryRNG has {gen.batch_size} streams for a batch of {B}")
    noise_device = device if (gen is None or per_trajectory) else gen.device
    if per_trajectory:
        noise = gen.rand((1 + K, M), dtype=dtype, device=device)
    else:
        noise = torch.rand((B, 1 + K, M), generator=gen, dtype=dtype, device=noise_device).to(device)

    # joint hypotheses, flattened (goal, beta, gamma) in C order
    hyp = _inverse_cdf(belief.log_w.reshape(B, -1).exp(), noise[:, 0])  # (B, M)
    g_idx = torch.div(hyp, Nb * Ng, rounding_mode="floor")
    b_idx = torch.div(hyp, Ng, rounding_mode="floor") % Nb
    c_idx = hyp % Ng
    goals = belief.goals.gather(1, g_idx[..., None].expand(B, M, 3))  # (B, M, 3)
    beta = belief.betas[b_idx]  # (B, M)
    gamma = belief.gammas[c_idx]  # (B, M)

    log_w = torch.full((B, M), -math.log(M), dtype=dtype, device=device)
    z = states[:, None, :].expand(B, M, 4)
    if start_particles is not None:
        if state_std is not None:
            raise ValueError(
                "give state_std or start_particles, not both (the particles' start spread is in their draws)"
            )
        if tuple(start_particles.shape) != (B, M, 4) or not bool(torch.isfinite(start_particles).all()):
            raise ValueError(
                f"start_particles must be a finite ({B}, {M}, 4) tensor, got {tuple(start_particles.shape)}"
            )
        sp = start_particles.to(device=device, dtype=dtype)
        z = torch.stack([sp[..., 0], sp[..., 1], wrap_angle(sp[..., 2]), sp[..., 3].clamp(0.0, V_MAX)], -1)
    if state_std is not None:
        if state_std.shape != (B, 4) or not torch.isfinite(state_std).all() or (state_std < 0).any():
            raise ValueError(f"state_std must be a finite, non-negative ({B}, 4) tensor, got {tuple(state_std.shape)}")
        if per_trajectory:
            eps = gen.randn((M, 4), dtype=dtype, device=device)
        else:
            eps = torch.randn((B, M, 4), generator=gen, dtype=dtype, device=noise_device).to(device)
        n_tail = int(round(tail_fraction * M))
        if n_tail and tail_scale != 1.0:
            eps[:, :n_tail] *= tail_scale
        z = z + state_std.to(dtype)[:, None, :] * eps
        z = torch.stack([z[..., 0], z[..., 1], wrap_angle(z[..., 2]), z[..., 3].clamp(0.0, V_MAX)], -1)
    out = {}
    # each particle is stepped in its goal's frame (the dynamics commute with rigid motions),
    # so the policy needs no frame change per step; the kept steps go back to the world at the end
    local = _has_local_advantages(policy)
    if local:
        z = to_goal_frame(z, goals)
    beta = beta[..., None]
    kept = []
    draws = noise[:, 1:, :, None].unbind(1)  # K of (B, M, 1)
    jit = None
    if control_jitter is not None:
        jn = (
            gen.randn((K, M, 2), dtype=dtype, device=device)
            if per_trajectory
            else torch.randn((B, K, M, 2), generator=gen, dtype=dtype, device=noise_device).to(device)
        )
        jit = (jn * torch.tensor(control_jitter, dtype=dtype, device=device)).unbind(1)  # K of (B, M, 2)
    if cell_jitter:
        cn = (
            gen.rand((K, M, 4), dtype=dtype, device=device)
            if per_trajectory
            else torch.rand((B, K, M, 4), generator=gen, dtype=dtype, device=noise_device).to(device)
        )
        cj = ((cn[..., 0::2] - cn[..., 1::2]) * grid_spacing(controls)).unbind(1)  # K of (B, M, 2)
        jit = cj if jit is None else tuple(a + b for a, b in zip(jit, cj))
    kick = None
    if accel_noise is not None:
        an = (
            gen.randn((K, M, 2), dtype=dtype, device=device)
            if per_trajectory
            else torch.randn((B, K, M, 2), generator=gen, dtype=dtype, device=noise_device).to(device)
        )
        kick = (an * (accel_noise.to(device=device, dtype=dtype) / math.sqrt(h))[:, None, :, None]).unbind(1)
    habit = getattr(policy, "habit", None)
    u = None
    fused = pf_step_table(policy, z) if (local and fused_enabled()) else None
    if fused is not None:
        gam64, beta64 = gamma.to(torch.float64), beta[..., 0].to(torch.float64)
    for t in progress_bar(range(K), desc="PF prediction", disable=not progress):
        jt = None if jit is None else jit[t]
        if kick is not None:  # (omega, a) of the velocity kick at the particle's present speed
            kt = torch.stack([kick[t][..., 0] / z[..., 3].clamp(min=ACCEL_NOISE_MIN_SPEED), kick[t][..., 1]], -1)
            jt = kt if jt is None else jt + kt
        if fused is not None:  # one C++ pass per particle: look-ups, advantages, p0 exp(beta A), draw, step
            rows = (
                policy.habit_log_prior(z, belief.last_control.to(dtype)[:, None, :].expand(B, M, 2))
                if (habit is not None and u is None)
                else None
            )
            z, u = pf_step(policy, fused, z.contiguous(), gam64, beta64, draws[t][..., 0], jt, rows, u)
            if t + 1 in steps:
                kept.append(z)
            continue
        adv = policy.advantages_local(z, gamma) if local else policy.advantages(z, goals, gamma)
        x = torch.mul(adv.to(dtype), beta)  # (B, M, U) log-probabilities up to their normalization
        if habit is not None:  # p0(u | speed, previous control): the belief's last control, then the particle's own
            lp0 = (
                policy.habit_log_prior(z, belief.last_control.to(dtype)[:, None, :].expand(B, M, 2))
                if u is None
                else habit.log_prior_index(z[..., 3], u)
            )
            x.add_(lp0.to(dtype))
        p = x.exp_()  # (B, M, U) unnormalized probabilities
        u = _inverse_cdf(p, draws[t]).squeeze(-1)  # (B, M)
        z = _step(z, controls[u] if jt is None else controls[u] + jt, h)
        if t + 1 in steps:
            kept.append(z)
    if kept:
        zk = torch.stack(kept)  # (S, B, M, 4)
        if local:
            zk = from_goal_frame(zk, goals)
        for k, zs in zip([k for k in range(1, K + 1) if k in steps], zk.unbind(0)):
            out[k] = ParticlePrediction(states=zs, log_w=log_w)
    return out if as_dict else out[steps[0]]


def _has_local_advantages(policy) -> bool:
    """Whether ``policy.advantages_local`` belongs with its ``advantages`` (a subclass that
    overrides only :meth:`~navintent_torch.model.policy.BoltzmannPolicy.advantages` is stepped in
    the world frame)."""
    from ..model.policy import BoltzmannPolicy

    cls = type(policy)
    if not isinstance(policy, BoltzmannPolicy):
        return False
    return (cls.advantages is BoltzmannPolicy.advantages) or (
        cls.advantages_local is not BoltzmannPolicy.advantages_local
    )


# ---------------------------------------------------------------------------
# brute force
# ---------------------------------------------------------------------------


def _prune(z, lw, marg, seq, log_thresh):
    """Drop the sequences of probability below ``exp(log_thresh)``, keeping the original order.

    ``z (B, S, 4)``, ``lw (B, S, H)`` or ``None``, ``marg (B, S)``, ``seq (B, S, t)``. Every
    trajectory keeps the same number of columns (the largest count kept); the
    extra columns of a trajectory that keeps fewer get ``marg = -inf``.
    """
    keep = marg >= log_thresh
    n_keep = max(int(keep.sum(1).max()), 1)
    order = torch.sort((~keep).to(torch.int8), dim=1, stable=True).indices[:, :n_keep]  # kept first
    z = z.gather(1, order[..., None].expand(-1, -1, z.shape[-1]))
    seq = seq.gather(1, order[..., None].expand(-1, -1, seq.shape[-1]))
    marg = marg.gather(1, order)
    kept = keep.gather(1, order)
    marg = marg.masked_fill(~kept, -math.inf)
    if lw is not None:
        lw = lw.gather(1, order[..., None].expand(-1, -1, lw.shape[-1]))
        lw = lw.masked_fill(~kept[..., None], -math.inf)
    return z, lw, marg, seq


@torch.no_grad()
def predict_bf(
    policy,
    states: torch.Tensor,
    belief: Belief,
    k_steps: int | list[int],
    prune: float = 0.0,
    return_all_steps: bool = False,
    chunk_size: int | None = None,
    progress: bool = False,
):
    """Exact prediction by enumerating every control sequence (``k <= 3``).

        Level by level: at level ``t`` each trajectory has ``S_t = U^t`` sequences
        with deterministic states ``z_t`` and joint log-weights
        ``log w_h + sum_{s<=t} log P(u_s | z_{s-1}; h)`` for every hypothesis
        ``h = (goal, beta, gamma)`` (``H = G Nb Ng``). Expanding level ``t`` calls
        ``policy.log_probs_grid`` on the ``B S_t`` states (in chunks of at most
        ``BF_CHUNK_POINTS`` TTR look-ups), adds the log-probabilities and steps the
        dynamics under all ``U`` controls. The probability of a sequence is the
        ``logsumexp`` over hypotheses; at the last level it is taken chunk by
        chunk, so the per-hypothesis weights of the ``U^k`` leaves are never stored.
        See the module docstring for the cost.

        Pruning (``prune > 0``): after each level, the sequences of probability
    below ``prune`` are dropped. A prefix's probability bounds those of all its
    extensions, so this is exact: the result at every returned step holds
    exactly the sequences of probability ``>= prune`` (in their original order,
    padded with ``-inf`` weights where trajectories keep different numbers),
    with the weights renormalized to sum to 1. Without pruning the weights are
    not renormalized: they sum to 1 by construction (up to round-off).

        Args:
            policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy`.
            states: ``(B, 4)`` current states ``(x [m], y [m], theta [rad], v [m/s])``.
            belief: the joint belief of the ``B`` trajectories.
            k_steps: a horizon ``1 <= k <= 3`` (steps of ``policy.q.h`` s) or a list of them.
            prune: probability threshold in ``[0, 1)``; 0 is exact.
            return_all_steps: return every step ``1..max(k_steps)`` (the tree's levels, no extra cost).
            chunk_size: states per policy call (default from ``BF_CHUNK_POINTS``).
            progress: show a progress bar over the policy calls.

        Returns:
            A :class:`SequencePrediction` (``states (B, M, 4)``, ``log_w (B, M)``,
            ``sequences (B, M, k)``; ``M = U^k`` without pruning), or a dict of them
            keyed by step if ``k_steps`` is a list or ``return_all_steps`` is true.
            Same dtype and device as ``states``.

        Raises:
            ValueError: ``k > 3``, bad shapes, NaN, or a bad ``prune``.
    """
    check_policy(policy)
    belief = _check_inputs(states, belief)
    steps, as_dict = _parse_steps(k_steps, return_all_steps)
    K = steps[-1]
    if K > BF_MAX_STEPS:
        raise ValueError(
            f"predict_bf enumerates 35^k control sequences and is only for k <= {BF_MAX_STEPS} "
            f"steps, got k = {K}; use predict_pf for longer horizons"
        )
    prune = float(prune)
    if not (0.0 <= prune < 1.0):
        raise ValueError(f"prune must lie in [0, 1), got {prune}")
    log_thresh = math.log(prune) if prune > 0 else None
    dtype, device = states.dtype, states.device
    B = states.shape[0]
    G, Nb, Ng = belief.log_w.shape[1:]
    H = G * Nb * Ng
    controls = policy.controls.to(device=device, dtype=dtype)
    U = controls.shape[0]
    h = policy.q.h
    if B == 0:  # an empty batch: empty forecasts
        out = {
            k: SequencePrediction(
                states=states.new_zeros(0, U**k, 4),
                log_w=states.new_zeros(0, U**k),
                sequences=torch.zeros(0, U**k, k, dtype=torch.int64, device=device),
            )
            for k in steps
        }
        return out if as_dict else out[steps[0]]
    if chunk_size is None:
        chunk_size = max(1, BF_CHUNK_POINTS // (G * U))
    elif not _is_int(chunk_size) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")

    z = states[:, None, :]  # (B, S, 4)
    lw = belief.log_w.reshape(B, 1, H)  # (B, S, H) joint log P(h, u_1..t)
    seq = torch.zeros((B, 1, 0), dtype=torch.int64, device=device)
    u_ids = torch.arange(U, device=device)
    out = {}
    n_calls = sum(math.ceil(B * U**t / chunk_size) for t in range(K))  # upper bound with pruning
    bar = progress_bar(total=n_calls, desc="BF prediction", disable=not progress)
    for t in range(K):
        last = t == K - 1
        S = z.shape[1]
        rows = B * S
        zr = z.reshape(rows, 4)
        gr = belief.goals[:, None].expand(B, S, G, 3).reshape(rows, G, 3)
        lwr = lw.reshape(rows, H)
        # the habit prior's context: the belief's last control, then each sequence's own last control
        prev = (
            belief.last_control.to(dtype)[:, None, :].expand(B, S, 2).reshape(rows, 2)
            if t == 0
            else seq[:, :, -1].reshape(rows)
        )
        pieces = []
        for c0 in range(0, rows, chunk_size):
            c1 = min(rows, c0 + chunk_size)
            lp = policy.log_probs_grid(
                zr[c0:c1], gr[c0:c1], belief.betas, belief.gammas, prev_controls=prev[c0:c1]
            )  # (c, G, Nb, Ng, U)
            joint = lwr[c0:c1, :, None] + lp.reshape(c1 - c0, H, U).to(dtype)  # (c, H, U)
            pieces.append(torch.logsumexp(joint, 1) if last else joint.transpose(1, 2))
            bar.update(1)
        new = torch.cat(pieces, 0)
        z = step(z[:, :, None, :], controls, h).reshape(B, S * U, 4)
        seq = torch.cat([seq[:, :, None, :].expand(B, S, U, t), u_ids.expand(B, S, U)[..., None]], -1)
        seq = seq.reshape(B, S * U, t + 1)
        if last:
            lw, marg = None, new.reshape(B, S * U)
        else:
            lw = new.reshape(B, S * U, H)
            marg = torch.logsumexp(lw, -1)
        if log_thresh is not None:
            z, lw, marg, seq = _prune(z, lw, marg, seq, log_thresh)
            marg = marg - torch.logsumexp(marg, -1, keepdim=True)
        if t + 1 in steps:
            out[t + 1] = SequencePrediction(states=z, log_w=marg, sequences=seq)
    bar.close()
    return out if as_dict else out[steps[0]]


# ---------------------------------------------------------------------------
# occupancy heat map
# ---------------------------------------------------------------------------


def _check_edges(edges, name: str, like: torch.Tensor) -> torch.Tensor:
    edges = torch.as_tensor(edges).to(device=like.device, dtype=like.dtype)
    if edges.dim() != 1 or edges.numel() < 2:
        raise ValueError(f"{name} must be a 1-D tensor of at least 2 edges, got shape {tuple(edges.shape)}")
    if not torch.isfinite(edges).all():
        raise ValueError(f"{name} contains NaN or inf")
    if not (edges[1:] > edges[:-1]).all():
        raise ValueError(f"{name} must be strictly increasing")
    return edges


def occupancy_grid(
    prediction: ParticlePrediction,
    x_edges: torch.Tensor,
    y_edges: torch.Tensor,
    bandwidth: float | tuple[float, float] | None = None,
) -> torch.Tensor:
    """Probability of each x-y cell under a particle prediction.

    Args:
        prediction: weighted particles ``states (B, M, 4)``, ``log_w (B, M)``.
        x_edges: ``(H + 1,)`` strictly increasing cell edges in x (m).
        y_edges: ``(W + 1,)`` strictly increasing cell edges in y (m).
        bandwidth: ``None`` for a weighted histogram (cells ``[e_i, e_{i+1})``,
            the last one closed, like ``numpy.histogram2d``); else the standard
            deviation (m) of an isotropic Gaussian kernel, or ``(sigma_x,
            sigma_y)``, integrated exactly over each cell.

    Returns:
        ``(B, H, W)`` probabilities (H indexes x, W indexes y); the mass outside
        the grid is left out, so each map sums to at most 1.
    """
    if not isinstance(prediction, ParticlePrediction):
        raise TypeError(f"prediction must be a ParticlePrediction, got {type(prediction).__name__}")
    xy = prediction.xy
    check_states(xy, "prediction.states[..., :2]", 2)
    if xy.dim() != 3 or tuple(prediction.log_w.shape) != tuple(xy.shape[:2]):
        raise ValueError(
            f"expected states (B, M, 4) and log_w (B, M), got {tuple(prediction.states.shape)} "
            f"and {tuple(prediction.log_w.shape)}"
        )
    if torch.isnan(prediction.log_w).any():
        raise ValueError("prediction.log_w contains NaN")
    xe = _check_edges(x_edges, "x_edges", xy)
    ye = _check_edges(y_edges, "y_edges", xy)
    w = prediction.log_w.exp()  # (B, M)
    B, M = w.shape
    Hx, Wy = xe.numel() - 1, ye.numel() - 1
    x, y = xy[..., 0].contiguous(), xy[..., 1].contiguous()
    if bandwidth is None:
        ix = torch.searchsorted(xe, x, right=True) - 1
        iy = torch.searchsorted(ye, y, right=True) - 1
        ix = torch.where(x == xe[-1], Hx - 1, ix)
        iy = torch.where(y == ye[-1], Wy - 1, iy)
        inside = (ix >= 0) & (ix < Hx) & (iy >= 0) & (iy < Wy)
        flat = ix.clamp(0, Hx - 1) * Wy + iy.clamp(0, Wy - 1)
        grid = torch.zeros((B, Hx * Wy), dtype=w.dtype, device=w.device)
        grid.scatter_add_(1, flat, torch.where(inside, w, torch.zeros_like(w)))
        return grid.reshape(B, Hx, Wy)
    bw = torch.as_tensor(bandwidth, dtype=w.dtype, device=w.device).reshape(-1)
    if bw.numel() == 1:
        bw = bw.expand(2)
    if bw.numel() != 2 or not torch.isfinite(bw).all() or not (bw > 0).all():
        raise ValueError(f"bandwidth must be a positive number or a pair of them, got {bandwidth!r}")
    cx = torch.special.ndtr((xe - x[..., None]) / bw[0])  # (B, M, H + 1)
    cy = torch.special.ndtr((ye - y[..., None]) / bw[1])
    px, py = cx.diff(dim=-1), cy.diff(dim=-1)
    return torch.einsum("bm,bmi,bmj->bij", w, px, py)
