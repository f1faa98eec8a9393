"""Resample-move: Metropolis-Hastings moves of the goal particles over a window of recent controls.

After a systematic resampling many goal particles are copies of a few, and the random walk spreads
them without looking at the data. A *move* (the resample-move step of Gilks and Berzuini, 2001)
instead proposes for each particle ``i`` of a resampled trajectory (of every trajectory at every
update with ``always``) a nearby goal
``g' = g + N(0, diag(step_std^2))`` (heading wrapped) and accepts it with the Metropolis-Hastings
probability ``min(1, pi_i(g') / pi_i(g))`` of the goal's posterior given the last ``window``
observed controls:

    log pi_i(g) = logsumexp_{beta, gamma} [ c_i(beta, gamma) + L_W(g; beta, gamma) ]
    L_W(g; beta, gamma) = sum_{s in window} log P(u_s | z_s; g, beta, gamma)

``P`` is the filter's own likelihood: the habit prior's row and the bilinear corners of a continuous
control as the filter used them at step ``s`` (kept in the belief's window fields, see
:class:`~navintent_torch.inference.belief.Belief`). ``c_i`` is the particle's ``(beta, gamma)``
log-conditional with the window's evidence at its current goal taken out: the evidence older than
the window, which the move keeps as a constant in ``g``. The goal prior is flat on the disc of
``radius`` m around the person's current position: proposals outside it are refused. Where the user
supplies a scene prior (goal poses ``s_k`` from earlier tracks of the same scene), the prior inside
the disc is instead the kernel density ``(1/K) sum_k N(g_xy; s_k, scene_bandwidth^2 I)`` of their
positions (headings flat), so that the particles stay where that scene's people went. The disc
is centred on the position of the update's state and so travels with the person, and the scene
density is the user's knowledge rather than the filter's own proposals: either way the moves pull
the particles toward that prior's posterior, which is the intent. After
``sweeps`` sweeps each particle keeps its goal-marginal weight and its ``(beta, gamma)`` conditional
becomes ``softmax(c_i + L_W(g_i))`` at its final goal.

The window must hold no evidence the particles' conditionals lack: the filter clears it on a
re-draw (whose particles start from the prior) and gives renewed particles (``refresh_fraction``)
the window's likelihood in their conditional. With no random walk, no re-draws and a window at
least as long as the track, ``c_i`` is the prior and each sweep leaves the exact static-goal
posterior (flat on the disc) invariant: the particles are then
a resample-move sampler of it. With the filter's random walk, or a window shorter than the track,
the target is an approximation (older evidence enters through ``c_i`` only). A window of 0 (the
default, and the thesis) makes no moves.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, replace

import torch

from ..model.dynamics import wrap_angle
from .belief import Belief

__all__ = [
    "MoveConfig",
    "CORNERS",
    "empty_window",
    "push_window",
    "window_log_likelihood",
    "scene_log_prior",
    "move_goals",
]

CORNERS = 4
"""Grid controls kept per observed step: the four bilinear corners of a continuous control."""


@dataclass(frozen=True)
class MoveConfig:
    """Settings of the goal moves (see the module docstring).

    Attributes:
        window: observed controls kept for the moves (the last ``window`` steps); 0 makes no moves.
        sweeps: Metropolis-Hastings sweeps over all particles per move.
        step_std: proposal standard deviations ``(x [m], y [m], theta [rad])``.
        radius: the goal prior's support, a disc of this radius (m) around the person's position.
        scene_bandwidth: the kernel width (m) of the scene prior's density, where scene goals are given.
        always: move at every update, not only after a resampling (a kernel that leaves the target
            invariant may move weighted particles too; costs a move per step).
    """

    window: int = 0
    sweeps: int = 2
    step_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    radius: float = 10.0
    scene_bandwidth: float = 1.0
    always: bool = False

    def __post_init__(self):
        for name in ("window", "sweeps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0:
                raise ValueError(f"{name} must be a whole number >= 0, got {v!r}")
        if self.window > 0 and self.sweeps < 1:
            raise ValueError("moves need at least one sweep (or window = 0 for none)")
        if not isinstance(self.always, bool):
            raise ValueError(f"always must be a bool, got {self.always!r}")
        if len(self.step_std) != 3 or any(not (s >= 0 and math.isfinite(s)) for s in self.step_std):
            raise ValueError(f"step_std must be three finite values >= 0 (x, y, theta), got {self.step_std}")
        for name in ("radius", "scene_bandwidth"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")

    @property
    def enabled(self) -> bool:
        return self.window > 0


def empty_window(B: int, window: int, num_controls: int, dtype, device) -> dict:
    """The :class:`~navintent_torch.inference.belief.Belief` window fields of ``B`` trajectories with
    ``window`` empty slots for a policy of ``num_controls`` controls (keyword arguments of ``Belief``)."""
    return dict(
        window_states=torch.zeros(B, window, 4, dtype=dtype, device=device),
        window_controls=torch.zeros(B, window, CORNERS, dtype=torch.int64, device=device),
        window_log_weights=torch.full((B, window, CORNERS), -math.inf, dtype=dtype, device=device),
        window_log_prior=torch.zeros(B, window, num_controls, dtype=dtype, device=device),
        window_valid=torch.zeros(B, window, dtype=torch.bool, device=device),
    )


def push_window(
    belief: Belief,
    states: torch.Tensor,
    idx: torch.Tensor,
    log_wts: torch.Tensor,
    log_prior: torch.Tensor | None,
    observed: torch.Tensor,
) -> Belief:
    """The belief with one observed step appended to its window (the oldest slot dropped).

    Args:
        belief: ``B`` trajectories with a window of ``W >= 1`` slots for ``U`` controls
            (:func:`empty_window`; the filter gives a belief without one an empty one).
        states: ``(B, 4)`` the states (m, m, rad, m/s) the controls were taken from.
        idx: ``(B, C)`` int64 grid controls (``C <= 4``), ``log_wts (B, C)`` their log-weights.
        log_prior: ``(B, U)`` the habit prior's rows, or ``None`` (no habit prior: zeros).
        observed: ``(B,)`` bool, whether the step was observed (else the slot is marked empty).

    Returns:
        A new :class:`Belief` (the input is not modified).
    """
    B = states.shape[0]
    dtype, device = belief.log_w.dtype, belief.log_w.device
    num_controls = belief.window_log_prior.shape[-1]
    if belief.window < 1:
        raise ValueError("the belief has no window to push to (see empty_window)")
    if log_prior is not None and tuple(log_prior.shape) != (B, num_controls):
        raise ValueError(f"log_prior must be ({B}, {num_controls}) for this window, got {tuple(log_prior.shape)}")
    C = idx.shape[1]
    if C > CORNERS:
        raise ValueError(f"at most {CORNERS} grid controls per step, got {C}")
    pad = CORNERS - C
    idx = torch.cat([idx, idx.new_zeros(B, pad)], 1)
    lw = torch.cat([log_wts.to(dtype), log_wts.new_full((B, pad), -math.inf).to(dtype)], 1)
    # one layout whatever the corners' order or how many the caller kept: live corners by index, then
    # the zero-weight ones as index 0 (so a person's window does not depend on the rest of the batch)
    dead = ~torch.isfinite(lw)
    order = torch.argsort(torch.where(dead, torch.full_like(idx, num_controls), idx), dim=1, stable=True)
    idx = torch.where(dead, torch.zeros_like(idx), idx).gather(1, order)
    lw = lw.gather(1, order)
    lp = torch.zeros(B, num_controls, dtype=dtype, device=device) if log_prior is None else log_prior.to(dtype)

    def shift(old, new):
        return torch.cat([old[:, 1:], new[:, None]], 1)

    return replace(
        belief,
        window_states=shift(belief.window_states, states.to(dtype)),
        window_controls=shift(belief.window_controls, idx),
        window_log_weights=shift(belief.window_log_weights, lw),
        window_log_prior=shift(belief.window_log_prior, lp),
        window_valid=shift(belief.window_valid, observed.to(torch.bool)),
    )


def window_log_likelihood(policy, belief: Belief, goals: torch.Tensor) -> torch.Tensor:
    """``L_W``: the log-likelihood of the window's observed controls under goals ``goals (B, G, 3)``
    (m, m, rad, world frame) and every ``(beta, gamma)`` of ``belief``; ``(B, G, Nb, Ng)``, 0 for an
    empty window. Loops over the window's time slots only."""
    B, G = goals.shape[:2]
    betas, gammas = belief.betas.to(goals.dtype), belief.gammas.to(goals.dtype)
    Nb, Ng = betas.numel(), gammas.numel()
    out = torch.zeros(B, G, Nb, Ng, dtype=goals.dtype, device=goals.device)
    for s in range(belief.window):
        ok = belief.window_valid[:, s]
        if not bool(ok.any()):
            continue
        z = torch.where(ok[:, None], belief.window_states[:, s], torch.zeros_like(belief.window_states[:, s]))
        adv = policy.advantages_grid(z, goals, gammas).to(goals.dtype)  # (B, G, Ng, U)
        x = betas[:, None, None] * adv.unsqueeze(-3) + belief.window_log_prior[:, s, None, None, None, :]
        lp = torch.log_softmax(x, -1)  # (B, G, Nb, Ng, U)
        c = belief.window_controls[:, s]  # (B, 4)
        at = lp.gather(-1, c[:, None, None, None, :].expand(B, G, Nb, Ng, CORNERS))
        ll = torch.logsumexp(at + belief.window_log_weights[:, s, None, None, None, :], -1)  # (B, G, Nb, Ng)
        out = out + torch.where(ok[:, None, None, None], ll, torch.zeros_like(ll))
    return out


def scene_log_prior(goals: torch.Tensor, scene_goals: torch.Tensor | None, bandwidth: float) -> torch.Tensor:
    """``(B, G)`` log-density (up to a constant) of the scene prior at goals ``(B, G, 3)``: the kernel
    density of the ``(K, 3)`` scene goals' positions (m) with isotropic width ``bandwidth`` (m); zeros
    without scene goals."""
    if scene_goals is None:
        return goals.new_zeros(goals.shape[:2])
    sg = scene_goals[:, :2].to(goals)
    d2 = ((goals[..., None, :2] - sg) ** 2).sum(-1)  # (B, G, K)
    return torch.logsumexp(-0.5 * d2 / bandwidth**2, -1)


def move_goals(
    policy,
    belief: Belief,
    states: torch.Tensor,
    config: MoveConfig,
    noise: torch.Tensor,
    uniforms: torch.Tensor,
    scene_goals: torch.Tensor | None = None,
) -> Belief:
    """Metropolis-Hastings moves of every goal particle of ``belief`` (see the module docstring).

    Args:
        policy: the filter's :class:`~navintent_torch.model.policy.BoltzmannPolicy`.
        belief: ``B`` trajectories with their windows.
        states: ``(B, 4)`` current states; the prior's disc is centred on their positions.
        config: the :class:`MoveConfig`.
        noise: ``(B, S, G, 3)`` standard normals of the proposals (``S = config.sweeps``).
        uniforms: ``(B, S, G)`` uniforms in ``[0, 1)`` of the acceptances.
        scene_goals: optional ``(K, 3)`` scene prior goal poses (m, m, rad): the prior's density
            (:func:`scene_log_prior`); ``None``: flat on the disc.

    Returns:
        The moved :class:`Belief`: new goals, each particle's goal-marginal weight kept, its
        ``(beta, gamma)`` conditional at its final goal, ``moves`` counting the accepted proposals.
    """
    B, G = belief.goals.shape[:2]
    dtype = belief.log_w.dtype
    std = torch.tensor(config.step_std, dtype=dtype, device=belief.goals.device)
    log_m = torch.logsumexp(belief.log_w, dim=(2, 3))  # (B, G)
    cond = belief.log_w - log_m[..., None, None]
    goals = belief.goals
    ll = window_log_likelihood(policy, belief, goals)
    pre = torch.nan_to_num(cond - ll, nan=-math.inf)  # the evidence older than the window
    bw = config.scene_bandwidth
    log_pi = torch.logsumexp(pre + ll, dim=(2, 3)) + scene_log_prior(goals, scene_goals, bw)  # (B, G)
    accepted = torch.zeros(B, dtype=torch.int64, device=goals.device)
    for s in range(config.sweeps):
        prop = goals + noise[:, s].to(dtype) * std
        prop = torch.cat([prop[..., :2], wrap_angle(prop[..., 2:])], -1)
        inside = (prop[..., :2] - states[:, None, :2].to(dtype)).norm(dim=-1) <= config.radius
        ll_p = window_log_likelihood(policy, belief, prop)
        log_pi_p = torch.logsumexp(pre + ll_p, dim=(2, 3)) + scene_log_prior(prop, scene_goals, bw)
        acc = inside & (torch.log(uniforms[:, s].to(dtype)) < log_pi_p - log_pi)
        goals = torch.where(acc[..., None], prop, goals)
        ll = torch.where(acc[..., None, None], ll_p, ll)
        log_pi = torch.where(acc, log_pi_p, log_pi)
        accepted = accepted + acc.sum(1)
    post = pre + ll
    post = post - torch.logsumexp(post, dim=(2, 3), keepdim=True)
    log_w = torch.where(torch.isfinite(log_m)[..., None, None], log_m[..., None, None] + post, belief.log_w)
    return replace(belief, goals=goals, log_w=log_w, moves=belief.moves + accepted)
