"""A learned residual on the TTR action value, fitted by maximum likelihood of observed controls.

The TTR value assumes an idealised walker: obstacle-free, time-optimal, heading for one goal
pose. People in a store browse, stand, turn on the spot and avoid shelves. This module adds a
small learned correction to the value::

    Q_phi(z, u; g, gamma) = Q_TTR(z, u; g, gamma) + r_phi(features(f(z, u) in g's frame, u))

and the Boltzmann policy becomes ``P(u | z; g, beta, gamma) ∝ exp(beta Q_phi)``. ``r_phi`` is in
the units of ``Q`` (seconds of discounted time) and does **not** depend on ``gamma`` (it is one
correction shared by both discounts; ``beta`` scales it like the rest of ``Q``).

Features (:data:`FEATURES`, :func:`residual_features`), of the successor state
``f(z, u) = (x, y, theta, v)`` expressed in the goal's frame (the goal pose at the origin,
facing +x) and of the control ``u = (omega, a)``; ``d = sqrt(x^2 + y^2)`` (m):

=================  ===================================================================
``x/(1+d)``        goal-frame position, squashed into (-1, 1): where the person is
``y/(1+d)``        relative to the goal pose, without blowing up for far goals
``log1p(d)``       distance to the goal (log m)
``sin(theta)``     goal-frame heading of the successor (relative to the goal heading)
``cos(theta)``
``sin(bearing)``   bearing of the goal seen from the person, relative to the heading:
``cos(bearing)``   ``bearing = atan2(-y, -x) - theta``, computed as a cross/dot product
                   with ``d`` softened to ``sqrt(d^2 + 0.05^2)`` (0 at the goal itself)
``v/v_max``        successor speed, ``v_max = 2.2`` m/s
``omega/omega_max``  the control's turn rate, ``omega_max = 1.5`` rad/s
``a/a_max``        the control's acceleration, ``a_max = 1`` m/s^2
=================  ===================================================================

All features lie in [-1, 1] except ``log1p(d)`` (0 at the goal, 2.2 at 8 m, 3 at 20 m).

Model (:class:`ResidualMLP`): an MLP ``F -> 32 -> 32 -> 1`` (``tanh``) by default. Hidden
layers get a seeded uniform ``±1/sqrt(fan_in)`` initialisation; the last layer starts with zero
weights and bias, so an untrained residual is exactly zero and the model is exactly the TTR
model. The last bias has no effect on the policy (a constant added to every control's value).

Policy (:class:`ResidualPolicy`): a subclass of
:class:`~navintent_torch.policy.BoltzmannPolicy` with the same interface (``forward``,
``log_probs_grid``, ``controls``, ``q``), so the filter, the PF/BF predictors, the synthetic
generator and the Pyro model use it unchanged: passing a ``ResidualPolicy`` instead of a
``BoltzmannPolicy`` is the one switch. Successor states are computed once per (state,
control) with :meth:`QFunction.next_states` and moved into each goal's frame with
:func:`~navintent_torch.value.to_goal_frame`; the TTR part is the base policy's own code.

Fitting (:func:`fit_residual`): maximum likelihood of the observed continuous controls
(bilinear interpolation on the control grid, :func:`~navintent_torch.filter.control_log_likelihood`)
on windows of training tracks, the goal and ``(beta, gamma)`` unknown and marginalised in one
of two ways (:class:`ControlData`, :func:`marginal_control_log_likelihood`):

* *filter belief, per step* (:func:`filter_windows`, the default of the command): the online
  filter runs along each training track with the TTR-only policy; its belief before control
  ``t`` (goal particles and weights over ``(g, beta, gamma)``, built from the past only) weights
  that step: ``sum_t log sum_h w_t(h) P_phi(u_t | z_t; h)``. The residual is trained on the
  goals it meets when it is used (the filter's particles), the weights are held fixed;
* *hindsight goals, per window* (:func:`control_windows`): a mixture over goal candidates
  held fixed over a window of controls ``u_1..u_n``::

      log p(w) = logsumexp_{k, beta, gamma} [log prior + sum_t log P_phi(u_t | z_t; g_k, beta, gamma)]

  with the candidates uniform times the filter's ``(beta, gamma)`` prior. The candidates are
  hindsight goals of *training* tracks (:func:`hindsight_stops`, :func:`pool_goals`): where the
  person stops (smoothed speed below 0.15 m/s for at least 1 s) and where each track ends,
  with the heading of the last walking state before; a recording's stops are pooled (k-means
  to at most ``max_goals`` positions, circular-mean headings) for all its windows. Nothing of
  a track that is scored is used.

The loss is the negative log-likelihood per control (nats). Adam on mini-batches of windows,
weight decay, a seed for the initialisation and the batch order; early stopping (the best
epoch's weights are kept) on the validation split, by default (``online_val``) on the online
filter's predictive NLL of the validation controls with the residual *in* the filter, the
criterion of use; a tqdm bar with the losses and a plot of the curves (:func:`plot_loss_curves`).
The TTR part does not depend on ``phi``: it is computed once, before the first epoch.

Held-out criteria: :func:`marginal_control_log_likelihood` (either objective, on held-out
windows), and :func:`online_control_log_likelihood`, the one-step predictive log-likelihood
of each observed control under the online filter's belief built from the past of the track
only (the filter's own view of the model). Neither is the multi-step prediction quality,
which ``experiments/residual_eval.py`` measures separately.

Since ``beta`` multiplies the residual, a correction that is to matter under ``beta = 0.1``
must be large, and then it makes the ``beta = 10`` hypotheses very peaked. On SFU-Store-Nav
the fitted residual moves the filter's belief onto ``beta = 0.1`` and acts there as a learned,
state-dependent model of the (noisy, causally estimated) controls; see the README's results.

Checkpoints (:func:`save_residual`, :func:`load_residual`): the weights with their metadata
(format and version, architecture, feature list, the TTR table's settings and key, the time
step and control set, the data split, seed, fit settings and final losses) and a checksum of
the weights. Loading checks all of it against the table in use and raises
:class:`~navintent_torch.ttr.CheckpointError` on any mismatch.

Command line: ``navintent fit-residual --dataset sfu-store-nav --data PATH --out
checkpoints/residual-sfu.pt`` (:func:`add_fit_residual`, :func:`fit_residual_command`).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from .dynamics import A_MAX, OMEGA_MAX, V_MAX, check_states
from .filter import FilterConfig, IntentFilter, control_grid, control_log_likelihood
from .policy import BoltzmannPolicy
from .fileio import read_versioned
from .ttr import CheckpointError
from .value import QFunction, to_goal_frame

__all__ = ["FEATURES", "FEATURE_VERSION", "residual_features", "ResidualMLP", "ResidualPolicy", "ControlData",
           "FitConfig", "fit_residual", "marginal_control_log_likelihood", "online_control_log_likelihood",
           "hindsight_stops", "pool_goals", "control_windows", "filter_windows", "save_residual", "load_residual",
           "plot_loss_curves", "fit_residual_command", "add_fit_residual", "RESIDUAL_FORMAT", "RESIDUAL_VERSION"]

RESIDUAL_FORMAT = "navintent-value-residual"
RESIDUAL_VERSION = 1

FEATURES = ("x/(1+d)", "y/(1+d)", "log1p(d)", "sin(theta)", "cos(theta)", "sin(bearing)", "cos(bearing)",
            "v/v_max", "omega/omega_max", "a/a_max")
"""Names of the residual's input features, in order (see the module docstring)."""

FEATURE_VERSION = 1
"""Bumped whenever the definition of a feature changes (checked when loading a checkpoint)."""

_BEARING_SOFTENING = 0.05  # m
_ACTIVATIONS = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU, "silu": torch.nn.SiLU}


# -- features ------------------------------------------------------------------------------
def residual_features(next_states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
    """The residual's input features (:data:`FEATURES`).

    Args:
        next_states: ``(..., U, 4)`` successor states in the goal's frame
            ``(x [m], y [m], theta [rad], v [m/s])``.
        controls: ``(U, 2)`` (or broadcastable ``(..., U, 2)``) controls ``(omega [rad/s], a [m/s^2])``
            that led to them.

    Returns:
        ``(..., U, F)`` features, ``F = len(FEATURES)``, dtype of ``next_states``.
    """
    check_states(next_states, "next_states", 4)
    check_states(controls, "controls", 2)
    x, y, th, v = next_states.unbind(-1)
    d = torch.sqrt(x * x + y * y)
    ds = torch.sqrt(x * x + y * y + _BEARING_SOFTENING ** 2)
    c, s = torch.cos(th), torch.sin(th)
    ux, uy = -x / ds, -y / ds  # towards the goal
    cos_b = c * ux + s * uy
    sin_b = c * uy - s * ux
    w, a = controls.to(next_states).unbind(-1)
    feats = (x / (1.0 + d), y / (1.0 + d), torch.log1p(d), s, c, sin_b, cos_b, v / V_MAX, w / OMEGA_MAX, a / A_MAX)
    return torch.stack(torch.broadcast_tensors(*feats), -1)


# -- the residual network ------------------------------------------------------------------------
class ResidualMLP(torch.nn.Module):
    """``r_phi``: features ``(..., F)`` -> residual value ``(...)`` in seconds (the units of ``Q``).

    Args:
        n_features: ``F`` (default ``len(FEATURES)``).
        hidden: hidden layer widths, e.g. ``(32, 32)``; ``()`` is a linear model.
        activation: ``"tanh"``, ``"relu"`` or ``"silu"``.
        seed: seed of the hidden layers' initialisation (uniform ``±1/sqrt(fan_in)``).
        dtype, device: of the parameters.

    The last layer's weights and bias start at zero: the output is exactly 0 until trained.
    Inputs are cast to the parameters' dtype and the output is returned in it.
    """

    def __init__(self, n_features: int = len(FEATURES), hidden: tuple[int, ...] = (32, 32),
                 activation: str = "tanh", seed: int = 0, dtype: torch.dtype = torch.float32, device=None):
        super().__init__()
        hidden = tuple(int(n) for n in hidden)
        if int(n_features) < 1 or any(n < 1 for n in hidden):
            raise ValueError(f"n_features and hidden widths must be positive, got {n_features}, {hidden}")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}")
        self.n_features = int(n_features)
        self.hidden = hidden
        self.activation = activation
        self.seed = int(seed)
        gen = torch.Generator().manual_seed(self.seed)
        layers = []
        width = self.n_features
        for n in hidden:
            lin = torch.nn.Linear(width, n, dtype=dtype, device=device)
            bound = 1.0 / math.sqrt(width)
            with torch.no_grad():
                lin.weight.copy_(torch.rand(lin.weight.shape, generator=gen, dtype=torch.float64) * 2 * bound - bound)
                lin.bias.copy_(torch.rand(lin.bias.shape, generator=gen, dtype=torch.float64) * 2 * bound - bound)
            layers += [lin, _ACTIVATIONS[activation]()]
            width = n
        last = torch.nn.Linear(width, 1, dtype=dtype, device=device)
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()
        layers.append(last)
        self.net = torch.nn.Sequential(*layers)

    def architecture(self) -> dict:
        """The constructor arguments that fix the parameter shapes (stored in checkpoints)."""
        return {"class": "ResidualMLP", "n_features": self.n_features, "hidden": list(self.hidden),
                "activation": self.activation}

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``(..., F)`` features -> ``(...)`` residual (s)."""
        if features.shape[-1] != self.n_features:
            raise ValueError(f"expected (..., {self.n_features}) features, got {tuple(features.shape)}")
        p = self.net[0].weight
        return self.net(features.to(dtype=p.dtype, device=p.device)).squeeze(-1)


# -- the policy --------------------------------------------------------------------------------
class ResidualPolicy(BoltzmannPolicy):
    """The Boltzmann policy on ``Q_TTR + r_phi``: ``P(u | z; g, beta, gamma) ∝ exp(beta (Q_TTR + r_phi))``.

    A drop-in replacement for :class:`~navintent_torch.policy.BoltzmannPolicy` (same methods,
    shapes and units) for the filter, the predictors, :func:`~navintent_torch.synth.simulate`
    and the Pyro model of :mod:`navintent_torch.posterior`.

    Args:
        q: the :class:`~navintent_torch.value.QFunction` (TTR table, controls, ``h``).
        residual: a module mapping ``(..., F)`` features to ``(...)`` residuals in seconds
            (default a fresh, zero :class:`ResidualMLP` in the dtype of ``q``).
        info: metadata (e.g. the checkpoint's), kept as ``self.info``.
    """

    def __init__(self, q: QFunction, residual: torch.nn.Module | None = None, info: dict | None = None):
        super().__init__(q)
        if residual is None:
            residual = ResidualMLP(dtype=q.controls.dtype, device=q.controls.device)
        n = getattr(residual, "n_features", len(FEATURES))
        if n != len(FEATURES):
            raise ValueError(f"the residual takes {n} features, this version computes {len(FEATURES)}")
        self.residual = residual
        self.info = dict(info or {})

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, q: QFunction) -> "ResidualPolicy":
        """Load a residual saved by :func:`save_residual`, checked against ``q``'s table, step and controls."""
        residual, info = load_residual(path, q.table, h=q.h, controls=q.controls)
        residual = residual.to(device=q.controls.device)
        return cls(q, residual, info=info)

    def residual_values(self, states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """``r_phi`` (s) of every control.

        Args:
            states: ``(..., 4)`` world-frame states.
            goals: ``(..., 3)`` goal poses, broadcast against ``states``.

        Returns:
            ``(..., U)`` residuals, dtype of ``states``. The successors are computed once per
            (state, control) and moved into each goal's frame.
        """
        check_states(states, "states", 4)
        check_states(goals, "goals", 3)
        nxt = self.q.next_states(states)  # (..., U, 4)
        gf = to_goal_frame(nxt, goals.to(nxt.dtype).unsqueeze(-2))  # (..., U, 4)
        feats = residual_features(gf, self.q.controls)
        return self.residual(feats).to(states.dtype)

    # The three advantages methods take and return what BoltzmannPolicy's do (same shapes and
    # units); each adds r_phi to the TTR advantages and re-centres so that the best control has 0.

    def advantages(self, states: torch.Tensor, goals: torch.Tensor, gamma: torch.Tensor | float) -> torch.Tensor:
        """``(Q_TTR + r_phi) - max_u (Q_TTR + r_phi)``: ``(..., U)`` (s); see :meth:`BoltzmannPolicy.advantages`."""
        adv = super().advantages(states, goals, gamma)  # checks the states and gamma
        return _recentre(adv + self.residual_values(states, goals).to(adv.dtype))

    def advantages_local(self, states: torch.Tensor, gamma: torch.Tensor | float) -> torch.Tensor:
        """:meth:`advantages` of goal-frame states (``(..., 4)`` -> ``(..., U)``, s); see
        :meth:`BoltzmannPolicy.advantages_local`."""
        adv = super().advantages_local(states, gamma)
        feats = residual_features(self.q.next_states(states), self.q.controls)  # goal-frame successors
        return _recentre(adv + self.residual(feats).to(adv.dtype))

    def advantages_grid(self, states: torch.Tensor, goals: torch.Tensor, gammas: torch.Tensor,
                        out: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`advantages` over a grid, ``(B, G, Ng, U)`` (s); see :meth:`BoltzmannPolicy.advantages_grid`.
        The TTR look-ups and the residual are computed once per (trajectory, goal, control)."""
        adv = super().advantages_grid(states, goals, gammas)  # checks the shapes; a fresh tensor
        r = self.residual_values(states[:, None, :], goals).to(adv.dtype)[:, :, None, :]
        if torch.is_grad_enabled() and (adv.requires_grad or r.requires_grad):  # out of place for autograd
            return _recentre(adv + r)
        val = adv.add_(r)
        amax = val.amax(-1, keepdim=True)
        if out is not None and out.shape == val.shape and out.dtype == val.dtype and out.device == val.device:
            return torch.sub(val, amax, out=out)
        return val.sub_(amax)


def _recentre(val: torch.Tensor) -> torch.Tensor:
    """``val - max_u val`` over the last dimension (controls)."""
    return val - val.amax(-1, keepdim=True)


# -- data ----------------------------------------------------------------------------------
@dataclass
class ControlData:
    """Windows of observed controls to fit on or score, with their goal hypotheses.

    Two kinds of hypotheses:

    * *window mixture* (``log_w`` is ``None``): ``goals (B, K, 3)`` candidates held fixed over
      the window, uniform prior over the real ones (``goal_mask``) times the ``(beta, gamma)``
      prior; the window's likelihood is the mixture of its whole control sequence;
    * *per-step belief* (``log_w`` given): ``goals (B, T-1, K, 3)`` and ``log_w (B, T-1, K, Nb, Ng)``,
      the hypotheses and their normalized log-weights before each control (e.g. the online
      filter's belief, :func:`filter_windows`); the likelihood is
      ``sum_t log sum_h w_t(h) P(u_t | z_t; h)``.

    Attributes:
        states: ``(B, T, 4)`` world-frame states ``(x [m], y [m], theta [rad], v [m/s])``.
        controls: ``(B, T-1, 2)`` observed controls ``(omega [rad/s], a [m/s^2])``; control
            ``t`` is used when states ``t`` and ``t + 1`` are both valid.
        mask: ``(B, T)`` bool, valid states.
        goals: ``(B, K, 3)`` or ``(B, T-1, K, 3)`` goal poses ``(x_g [m], y_g [m], theta_g [rad])``.
        goal_mask: ``(B, K)`` bool, real candidates (padding false); ``None`` = all real.
        names: optional ``B`` window names.
        log_w: ``None`` or ``(B, T-1, K, Nb, Ng)`` per-step log-weights (normalized over ``K, Nb, Ng``).
    """

    states: torch.Tensor
    controls: torch.Tensor
    mask: torch.Tensor
    goals: torch.Tensor
    goal_mask: torch.Tensor | None = None
    names: list | None = None
    log_w: torch.Tensor | None = None

    def __post_init__(self):
        s, c, m, g = self.states, self.controls, self.mask, self.goals
        for name, t in (("states", s), ("controls", c), ("goals", g)):
            if not isinstance(t, torch.Tensor) or not t.is_floating_point():
                raise ValueError(f"{name} must be a floating-point tensor")
        if s.dim() != 3 or s.shape[-1] != 4 or s.shape[1] < 2:
            raise ValueError(f"states must be (B, T, 4) with T >= 2, got {tuple(s.shape)}")
        B, T = s.shape[:2]
        if tuple(c.shape) != (B, T - 1, 2):
            raise ValueError(f"controls must be ({B}, {T - 1}, 2), got {tuple(c.shape)}")
        if not isinstance(m, torch.Tensor) or m.dtype != torch.bool or tuple(m.shape) != (B, T):
            raise ValueError(f"mask must be a ({B}, {T}) bool tensor, got {tuple(getattr(m, 'shape', ()))}")
        if self.log_w is None:
            if g.dim() != 3 or g.shape[0] != B or g.shape[-1] != 3 or g.shape[1] < 1:
                raise ValueError(f"goals must be ({B}, K, 3), K >= 1, got {tuple(g.shape)}")
        else:
            lw = self.log_w
            if g.dim() != 4 or tuple(g.shape[:2]) != (B, T - 1) or g.shape[-1] != 3 or g.shape[2] < 1:
                raise ValueError(f"per-step goals must be ({B}, {T - 1}, K, 3), got {tuple(g.shape)}")
            if not isinstance(lw, torch.Tensor) or lw.dim() != 5 or tuple(lw.shape[:3]) != tuple(g.shape[:3]):
                raise ValueError(f"log_w must be ({B}, {T - 1}, {g.shape[2]}, Nb, Ng), got "
                                 f"{tuple(getattr(lw, 'shape', ()))}")
            if torch.isnan(lw).any() or (lw == math.inf).any():
                raise ValueError("log_w contains NaN or +inf")
        K = g.shape[-2]
        if self.goal_mask is None:
            self.goal_mask = torch.ones(B, K, dtype=torch.bool, device=g.device)
        gm = self.goal_mask
        if gm.dtype != torch.bool or tuple(gm.shape) != (B, K):
            raise ValueError(f"goal_mask must be a ({B}, {K}) bool tensor, got {tuple(gm.shape)}")
        if not bool(gm.any(1).all()):
            raise ValueError("every window needs at least one goal candidate (goal_mask has an empty row)")
        bad = m & ~torch.isfinite(s).all(-1)
        if bool(bad.any()):
            b, t = bad.nonzero()[0].tolist()
            raise ValueError(f"states contains NaN or inf at a valid state (window {b}, step {t})")
        cm = self.control_mask
        if bool((cm & ~torch.isfinite(c).all(-1)).any()):
            raise ValueError("controls contains NaN or inf at a valid step")
        gmx = gm if g.dim() == 3 else gm[:, None, :]
        if bool((gmx & ~torch.isfinite(g).all(-1)).any()):
            raise ValueError("goals contains NaN or inf")
        if self.names is not None and len(self.names) != B:
            raise ValueError(f"{len(self.names)} names for {B} windows")

    @property
    def batch_size(self) -> int:
        return self.states.shape[0]

    @property
    def control_mask(self) -> torch.Tensor:
        """``(B, T-1)`` bool, the controls that count (both end states valid)."""
        return self.mask[:, :-1] & self.mask[:, 1:]

    @property
    def n_controls(self) -> int:
        return int(self.control_mask.sum())

    @property
    def per_step(self) -> bool:
        """True for per-step belief hypotheses (``log_w`` given)."""
        return self.log_w is not None

    def index(self, idx) -> "ControlData":
        """The windows ``idx`` (a slice or index tensor)."""
        names = None
        if self.names is not None:
            sel = range(self.batch_size)[idx] if isinstance(idx, slice) else torch.as_tensor(idx).reshape(-1).tolist()
            names = [self.names[i] for i in sel]
        return ControlData(self.states[idx], self.controls[idx], self.mask[idx], self.goals[idx], self.goal_mask[idx],
                           names, None if self.log_w is None else self.log_w[idx])

    def to(self, dtype=None, device=None) -> "ControlData":
        """A copy with the floating-point tensors in ``dtype`` on ``device``."""
        def f(t):
            return None if t is None else t.to(dtype=dtype or t.dtype, device=device)
        return ControlData(f(self.states), f(self.controls), self.mask.to(device), f(self.goals),
                           self.goal_mask.to(device), self.names, f(self.log_w))

    def clean(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``states`` with invalid entries zeroed and ``controls`` with unused entries zeroed."""
        s = torch.where(self.mask[..., None], self.states, torch.zeros_like(self.states))
        c = torch.where(self.control_mask[..., None], self.controls, torch.zeros_like(self.controls))
        return s, c


def hindsight_stops(states: torch.Tensor, h: float, speed_threshold: float = 0.15, min_duration: float = 1.0,
                    include_end: bool = True) -> torch.Tensor:
    """Where a person stops along a (training) track: hindsight goal poses.

    A stop is a maximal run of states with speed below ``speed_threshold`` that lasts at least
    ``min_duration`` (``ceil(min_duration / h)`` states, the run's span ``(n - 1) h`` at least
    ``min_duration - h``). Its pose is the position of the run's first state and the heading of
    the last state before it moving at ``speed_threshold`` or more (the final walking
    direction; the run's own heading when the track starts standing). With ``include_end``
    the track's last state is a goal too unless the track ends in a stop.

    Args:
        states: ``(T, 4)`` states (use the smoothed track: this looks at the future).
        h: time step (s).
        speed_threshold: m/s.
        min_duration: s.
        include_end: add the final position.

    Returns:
        ``(S, 3)`` goal poses ``(x [m], y [m], theta [rad])`` in time order.
    """
    check_states(states, "states", 4)
    if states.dim() != 2 or states.shape[0] < 1:
        raise ValueError(f"states must be (T, 4), got {tuple(states.shape)}")
    n_min = max(1, math.ceil(min_duration / h - 1e-9))
    slow = (states[:, 3] < speed_threshold).tolist()
    T = len(slow)
    poses, i, ends_in_stop = [], 0, False
    while i < T:  # set-up over one track's steps, not a hot path
        if not slow[i]:
            i += 1
            continue
        j = i
        while j < T and slow[j]:
            j += 1
        if j - i >= n_min:
            moving = [k for k in range(i - 1, -1, -1) if not slow[k]]
            th = states[moving[0], 2] if moving else states[i, 2]
            poses.append(torch.stack([states[i, 0], states[i, 1], th]))
            ends_in_stop = j == T
        i = j
    if include_end and not ends_in_stop:
        moving = [k for k in range(T - 1, -1, -1) if not slow[k]]
        th = states[moving[0], 2] if moving else states[-1, 2]
        poses.append(torch.stack([states[-1, 0], states[-1, 1], th]))
    if not poses:
        return states.new_zeros(0, 3)
    return torch.stack(poses)


def pool_goals(poses: torch.Tensor, max_goals: int = 32, seed: int = 0) -> torch.Tensor:
    """At most ``max_goals`` candidate goal poses from many hindsight goals.

    ``N <= max_goals`` poses are returned as they are; more are clustered by position
    (k-means, :meth:`~navintent_torch.baselines.WACA.fit_goals`, seeded), each centre taking
    the circular mean heading of the poses nearest to it.

    Args:
        poses: ``(N, 3)`` goal poses (m, m, rad), ``N >= 1``.
        max_goals: largest number of candidates.
        seed: k-means seed.

    Returns:
        ``(K, 3)`` poses, ``K = min(N, max_goals)``.
    """
    check_states(poses, "poses", 3)
    if poses.dim() != 2 or poses.shape[0] < 1:
        raise ValueError(f"poses must be (N, 3) with N >= 1, got {tuple(poses.shape)}")
    if max_goals < 1:
        raise ValueError(f"max_goals must be positive, got {max_goals}")
    if poses.shape[0] <= max_goals:
        return poses.clone()
    from .baselines import WACA
    xy = WACA.fit_goals(poses[:, :2].double(), int(max_goals), seed=seed).to(poses.dtype)
    near = torch.cdist(poses[:, :2], xy).argmin(1)  # (N,)
    onehot = torch.nn.functional.one_hot(near, xy.shape[0]).to(poses.dtype)  # (N, K)
    c = onehot.t() @ torch.cos(poses[:, 2])
    s = onehot.t() @ torch.sin(poses[:, 2])
    return torch.cat([xy, torch.atan2(s, c)[:, None]], 1)


def control_windows(tracks: list, window: int = 25, goals: dict | torch.Tensor | None = None,
                    truth: list | None = None, max_goals: int = 32, speed_threshold: float = 0.15,
                    min_stop: float = 1.0, seed: int = 0) -> ControlData:
    """Cut tracks into windows of ``window`` states, each with its goal candidates.

    Consecutive windows share their boundary state (``window - 1`` controls each), so every
    control of a track is in exactly one window; the last window of a track may be shorter
    (padded, masked).

    Args:
        tracks: :class:`~navintent_torch.data.Track` list (the states and controls to fit on,
            e.g. the causal estimates an online filter sees).
        window: states per window (>= 2).
        goals: goal candidates: ``(K, 3)`` for all windows, or ``{recording: (K_r, 3)}``, or
            ``None``: the hindsight stops (:func:`hindsight_stops`) of the ``truth`` tracks (default
            ``tracks``) pooled per recording with :func:`pool_goals`.
        truth: tracks paired with ``tracks`` (same names and lengths), e.g. the smoothed ones,
            used for the hindsight stops.
        max_goals, speed_threshold, min_stop, seed: see :func:`hindsight_stops` and :func:`pool_goals`.

    Returns:
        :class:`ControlData` (names ``"<track>@<start>"``); candidates padded to the largest
        ``K`` with ``goal_mask``.
    """
    from .data import pad_tracks
    if window < 2:
        raise ValueError(f"window must be >= 2 states, got {window}")
    if not tracks:
        raise ValueError("no tracks to cut into windows")
    truth = tracks if truth is None else truth
    if len(truth) != len(tracks) or any(a.name != b.name or len(a) != len(b) for a, b in zip(tracks, truth)):
        raise ValueError("tracks and truth do not pair up (names or lengths differ)")
    if goals is None:
        per_rec: dict = {}
        for t in truth:
            per_rec.setdefault(t.recording, []).append(hindsight_stops(t.states, t.h, speed_threshold, min_stop))
        goals = {}
        for rec, lst in per_rec.items():
            p = torch.cat(lst)
            if p.shape[0] == 0:
                raise ValueError(f"recording {rec!r} has no hindsight goal")
            goals[rec] = pool_goals(p, max_goals, seed)
    parts, cand = [], []
    for t in tracks:
        g = goals.get(t.recording) if isinstance(goals, dict) else goals
        if g is None:
            raise ValueError(f"no goal candidates for recording {t.recording!r}")
        for s0 in range(0, len(t) - 1, window - 1):
            parts.append(t.slice(s0, min(s0 + window, len(t)), f"{t.name}@{s0}"))
            cand.append(g)
    if not parts:
        raise ValueError("no track has two states")
    s, c, m, _ = pad_tracks(parts)
    K = max(g.shape[0] for g in cand)
    gt = s.new_zeros(len(cand), K, 3)
    gm = torch.zeros(len(cand), K, dtype=torch.bool)
    for i, g in enumerate(cand):  # set-up only
        gt[i, : g.shape[0]] = g.to(gt)
        gm[i, : g.shape[0]] = True
    return ControlData(s, c, m, gt, gm, [p.name for p in parts])


def filter_windows(policy, tracks: list, window: int = 25, config: FilterConfig = FilterConfig(),
                   seed: int = 0, progress: bool = False) -> ControlData:
    """Per-step belief hypotheses: the online filter's goal particles and weights before each control.

    The filter (:func:`~navintent_torch.filter.run_filter` with ``policy``, ``config`` and
    ``generator=seed``) runs once along each whole track, from its first state (the default
    spread-out goal particles around the person, as in the evaluation); its belief before
    control ``t`` (built from the controls ``0..t-1``) gives ``goals[t]`` and ``log_w[t]``. The
    tracks are then cut into windows of ``window`` states as in :func:`control_windows` (the
    windows only batch the steps; the belief is the whole track's).

    Args:
        policy: the policy the filter runs with (the TTR-only one to fit a residual).
        tracks: :class:`~navintent_torch.data.Track` list.
        window: states per window.
        config: the filter's settings.
        seed: the filter's seed.
        progress: tqdm bar of the filter.

    Returns:
        :class:`ControlData` with ``goals (B, T-1, G, 3)`` and ``log_w (B, T-1, G, Nb, Ng)``.
    """
    from .data import pad_tracks
    from .filter import run_filter
    if window < 2:
        raise ValueError(f"window must be >= 2 states, got {window}")
    if not tracks:
        raise ValueError("no tracks")
    dtype, device = policy.controls.dtype, policy.controls.device
    s, c, m, lengths = pad_tracks(tracks)
    s, c, m = s.to(dtype=dtype, device=device), c.to(dtype=dtype, device=device), m.to(device)
    run = run_filter(policy, s, c, m, config, generator=seed, record=False, record_beliefs=True, progress=progress)
    goals = torch.stack([b.goals for b in run.beliefs[:-1]], 1)  # (B, T-1, G, 3)
    log_w = torch.stack([b.log_w for b in run.beliefs[:-1]], 1)  # (B, T-1, G, Nb, Ng)
    rows, names = [], []
    for b, t in enumerate(tracks):  # set-up only: slicing windows
        for s0 in range(0, len(t) - 1, window - 1):
            rows.append((b, s0, min(s0 + window, len(t))))
            names.append(f"{t.name}@{s0}")
    W = max(e - s0 for _, s0, e in rows)
    n = len(rows)
    G = goals.shape[2]
    ws = s.new_zeros(n, W, 4)
    wc = c.new_zeros(n, W - 1, 2)
    wm = torch.zeros(n, W, dtype=torch.bool, device=device)
    wg = goals.new_zeros(n, W - 1, G, 3)
    wl = torch.full((n, W - 1) + tuple(log_w.shape[2:]), -math.log(log_w[0, 0].numel()), dtype=log_w.dtype,
                    device=device)
    for i, (b, s0, e) in enumerate(rows):
        L = e - s0
        ws[i, :L] = s[b, s0:e]
        ws[i, L:] = s[b, e - 1]
        wm[i, :L] = True
        wc[i, :L - 1] = c[b, s0:e - 1]
        wg[i, :L - 1] = goals[b, s0:e - 1]
        wg[i, L - 1:] = goals[b, e - 2]
        wl[i, :L - 1] = log_w[b, s0:e - 1]
    return ControlData(ws, wc, wm, wg, None, names, wl)


# -- likelihoods ----------------------------------------------------------------------------
def _hypothesis_prior(config: FilterConfig, goal_mask: torch.Tensor, dtype, device) -> torch.Tensor:
    """``(B, K, Nb, Ng)`` log prior: uniform over the real candidates times the ``(beta, gamma)`` prior."""
    lk = torch.where(goal_mask, 0.0, -math.inf).to(dtype=dtype, device=device)
    lk = lk - torch.logsumexp(lk, 1, keepdim=True)
    return lk[:, :, None, None] + config.log_prior(dtype, device)[None, None]


def marginal_control_log_likelihood(policy, data: ControlData, config: FilterConfig = FilterConfig(),
                                    progress: bool = False) -> torch.Tensor:
    """Log-likelihood of each window's controls, goal and ``(beta, gamma)`` unknown.

    Window mixture (``data.log_w is None``): ``log p(w) = logsumexp_h [log prior(h) + sum_t
    log P(u_t | z_t; h)]`` over ``h = (g_k, beta, gamma)`` with the candidates of ``data``
    (uniform) and the ``(beta, gamma)`` grid and prior of ``config``, held fixed over the window.
    Per-step belief (``data.log_w`` given): ``sum_t logsumexp_h [log w_t(h) + log P(u_t | z_t; h)]``
    (then ``config.betas``/``gammas`` must be the grid of ``log_w``).

    Args:
        policy: a :class:`~navintent_torch.policy.BoltzmannPolicy` or :class:`ResidualPolicy`.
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
        from tqdm.auto import tqdm
        steps = tqdm(steps, desc="control log-likelihood", unit="step")
    with torch.no_grad():
        for t in steps:
            lp = policy.log_probs_grid(states[:, t], goals[:, t] if data.per_step else goals, betas, gammas)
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
        raise ValueError(f"the per-step weights are over {nb} betas x {ng} gammas, the config has "
                         f"{len(config.betas)} x {len(config.gammas)}")


def online_control_log_likelihood(policy, states: torch.Tensor, controls: torch.Tensor,
                                  mask: torch.Tensor | None = None, config: FilterConfig = FilterConfig(),
                                  generator=0, goal_candidates: torch.Tensor | None = None,
                                  progress: bool = False) -> torch.Tensor:
    """One-step predictive log-likelihood of each observed control under the online filter.

    At step ``t`` the filter's belief (built from the controls ``0..t-1`` only) gives the
    predictive ``Pbar(u) = sum_h w_t(h) P(u | z_t; h)``; the result is ``log Pbar(u_t)``
    (bilinear interpolation for continuous controls); then the belief is updated with
    ``u_t`` by :class:`~navintent_torch.filter.IntentFilter`. Loops over time only.

    Args:
        policy: a :class:`~navintent_torch.policy.BoltzmannPolicy` or :class:`ResidualPolicy`.
        states: ``(B, T, 4)`` world-frame states.
        controls: ``(B, T-1, 2)`` continuous controls (omega [rad/s], a [m/s^2]).
        mask: ``(B, T)`` bool valid states (a prefix per row); ``None`` = all valid.
        config: the filter's settings.
        generator: seed or generator of the filter (see :func:`~navintent_torch.filter.run_filter`).
        goal_candidates: initial goal particles (see :meth:`IntentFilter.init`).
        progress: tqdm bar.

    Returns:
        ``(B, T-1)`` log-likelihoods (nats), 0 where a control does not count (an end state invalid).
    """
    from .filter import _check_generator
    if states.dim() != 3 or states.shape[-1] != 4 or tuple(controls.shape) != (states.shape[0], states.shape[1] - 1, 2):
        raise ValueError(f"expected states (B, T, 4) and controls (B, T-1, 2), got {tuple(states.shape)} and "
                         f"{tuple(controls.shape)}")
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
        from tqdm.auto import tqdm
        steps = tqdm(steps, desc="online control log-likelihood", unit="step")
    with torch.no_grad():
        for t in steps:
            lp = policy.log_probs_grid(states[:, t], belief.goals, belief.betas, belief.gammas)
            log_pred = torch.logsumexp(belief.log_w[..., None] + lp, dim=(1, 2, 3))  # (B, U)
            ll = control_log_likelihood(log_pred, controls[:, t], filt.omegas, filt.accels, config.control_tolerance)
            out.append(torch.where(cm[:, t], ll, torch.zeros_like(ll)))
            belief = filt.update(belief, states[:, t], controls[:, t], cm[:, t], gen)
    return torch.stack(out, 1) if out else states.new_zeros(B, 0)


# -- fitting ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_residual`.

    Attributes:
        hidden: hidden widths of the :class:`ResidualMLP`.
        activation: its activation.
        lr: Adam learning rate.
        weight_decay: L2 penalty (Adam's ``weight_decay``).
        epochs: most passes over the training windows.
        batch_size: windows per gradient step.
        patience: stop after this many epochs without a validation improvement of ``min_delta``.
        min_delta: nats per control.
        seed: seed of the initialisation and the batch order.
        filter: the ``(beta, gamma)`` grid and prior and the control tolerance (those of the filter).
    """

    hidden: tuple[int, ...] = (32, 32)
    activation: str = "tanh"
    lr: float = 3e-3
    weight_decay: float = 1e-3
    epochs: int = 600
    batch_size: int = 16
    patience: int = 40
    min_delta: float = 1e-4
    seed: int = 0
    filter: FilterConfig = field(default_factory=FilterConfig)

    def __post_init__(self):
        if self.epochs < 0 or self.batch_size < 1 or self.patience < 1:
            raise ValueError("epochs >= 0, batch_size >= 1 and patience >= 1 are required")
        if not (self.lr > 0 and self.weight_decay >= 0 and self.min_delta >= 0):
            raise ValueError("lr > 0, weight_decay >= 0 and min_delta >= 0 are required")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")


class _Prepared:
    """The parts of the likelihood that do not depend on ``phi``, computed once per data set.

    ``gf (B, T-1, K, U, 4)`` goal-frame successors, ``ttr (B, T-1, K, U)``, cleaned controls
    ``(B, T-1, 2)``, control mask ``(B, T-1)`` and the log prior ``(B, K, Nb, Ng)``."""

    def __init__(self, policy, data: ControlData, config: FilterConfig):
        dtype, device = policy.controls.dtype, policy.controls.device
        states, controls = (t.to(dtype=dtype, device=device) for t in data.clean())
        goals = data.goals.to(dtype=dtype, device=device)
        q = policy.q
        step_goals = goals if data.per_step else goals[:, None]  # (B, T-1 or 1, K, 3)
        with torch.no_grad():
            z = states[:, :-1]  # (B, T-1, 4)
            nxt = q.next_states(z)  # (B, T-1, U, 4): once per (state, control)
            self.gf = to_goal_frame(nxt[:, :, None], step_goals[:, :, :, None, :])  # (B, T-1, K, U, 4)
            self.ttr = q.ttr_next(z[:, :, None, :], step_goals)  # (B, T-1, K, U)
        self.controls = controls
        self.cmask = data.control_mask.to(device)
        self.per_step = data.per_step
        if data.per_step:
            _check_grid_of(data, config)
            self.log_prior = data.log_w.to(dtype=dtype, device=device)  # (B, T-1, K, Nb, Ng)
        else:
            self.log_prior = _hypothesis_prior(config, data.goal_mask.to(device), dtype, device)
        self.n = data.n_controls
        self.batch_size = data.batch_size


def _batch_log_lik(policy, residual, prep: _Prepared, idx, betas, gammas, omegas, accels, tol) -> torch.Tensor:
    """``(b,)`` window log marginal likelihoods of the windows ``idx``, differentiable in ``residual``."""
    gf, ttr = prep.gf[idx], prep.ttr[idx]
    b, Tm, K, U = ttr.shape
    r = residual(residual_features(gf, policy.q.controls)).to(ttr.dtype)  # (b, T-1, K, U)
    lp = policy.log_probs_from_ttr(ttr, betas, gammas)  # (b, T-1, K, Nb, Ng, U): log_softmax(beta Q_TTR)
    lp = torch.log_softmax(lp + betas[:, None, None] * r[..., None, None, :], -1)
    Nb, Ng = lp.shape[3:5]
    ll = control_log_likelihood(lp.reshape(b * Tm, K, Nb, Ng, U), prep.controls[idx].reshape(b * Tm, 2),
                                omegas, accels, tol).reshape(b, Tm, K, Nb, Ng)
    if prep.per_step:
        step_ll = torch.logsumexp((ll + prep.log_prior[idx]).reshape(b, Tm, -1), -1)  # (b, T-1)
        return torch.where(prep.cmask[idx], step_ll, torch.zeros_like(step_ll)).sum(1)
    ll = torch.where(prep.cmask[idx][:, :, None, None, None], ll, torch.zeros_like(ll)).sum(1)
    return torch.logsumexp((ll + prep.log_prior[idx]).reshape(b, -1), -1)


def _loss(policy, residual, prep, cfg, idx_all, chunk: int = 64) -> float:
    """Nats per control over all windows of ``prep`` (no gradient)."""
    tot = 0.0
    with torch.no_grad():
        for i0 in range(0, idx_all.numel(), chunk):
            tot += float(_batch_log_lik(policy, residual, prep, idx_all[i0:i0 + chunk], *cfg).sum())
    return -tot / max(prep.n, 1)


def fit_residual(policy, train: ControlData, val: ControlData | None = None, config: FitConfig = FitConfig(),
                 residual: torch.nn.Module | None = None, online_val: tuple | None = None,
                 progress: bool = True) -> tuple[torch.nn.Module, dict]:
    """Fit ``r_phi`` by maximum likelihood of the observed controls (see the module docstring).

    Args:
        policy: the base :class:`~navintent_torch.policy.BoltzmannPolicy` (its ``q`` is used;
            a :class:`ResidualPolicy`'s own residual is ignored).
        train: training windows with their goal candidates.
        val: validation windows for early stopping (``None``: the training loss is used,
            which cannot detect overfitting).
        config: :class:`FitConfig`.
        residual: the module to train (modified in place); default a fresh :class:`ResidualMLP`
            with ``config.hidden``, ``config.activation``, seeded by ``config.seed``, in the
            policy's dtype.
        online_val: optional validation tracks ``(states (B, T, 4), controls (B, T-1, 2), mask (B, T))``:
            then the early-stopping criterion is the online filter's predictive NLL of their
            controls with the residual in the filter (:func:`online_control_log_likelihood`,
            ``config.filter``, seed ``config.seed``), the number that matters when the residual
            is used, instead of the objective on ``val``.
        progress: tqdm bar over epochs with the training and validation losses.

    Returns:
        ``(residual, history)``: the residual with the best epoch's weights, and a dict with
        ``epoch``, ``train``, ``val``, ``val_online`` (nats per control, one entry per epoch,
        epoch 0 = before training = the TTR-only model; ``None`` where not computed),
        ``criterion``, ``best_epoch``, ``best_val``, ``best_train``, ``best_val_online``,
        ``stopped`` (``"early"`` or ``"epochs"``), ``seconds``, ``n_train`` / ``n_val`` (controls).
    """
    if not isinstance(train, ControlData) or (val is not None and not isinstance(val, ControlData)):
        raise TypeError("train and val must be ControlData")
    dtype, device = policy.controls.dtype, policy.controls.device
    if residual is None:
        residual = ResidualMLP(len(FEATURES), config.hidden, config.activation, seed=config.seed, dtype=dtype,
                               device=device)
    fc = config.filter
    omegas, accels = control_grid(policy.controls)
    betas = torch.tensor(fc.betas, dtype=dtype, device=device)
    gammas = torch.tensor(fc.gammas, dtype=dtype, device=device)
    lcfg = (betas, gammas, omegas, accels, fc.control_tolerance)
    base = BoltzmannPolicy(policy.q)
    t0 = time.perf_counter()
    p_train = _Prepared(base, train, fc)
    p_val = _Prepared(base, val, fc) if val is not None else None
    gen = torch.Generator().manual_seed(int(config.seed))
    all_tr = torch.arange(train.batch_size, device=device)
    all_va = torch.arange(val.batch_size, device=device) if val is not None else None
    opt = torch.optim.Adam(residual.parameters(), lr=config.lr, weight_decay=config.weight_decay)

    if online_val is not None:
        ov_s, ov_c, ov_m = online_val
        ov_m = ov_m.to(device)
        ov_n = int((ov_m[:, :-1] & ov_m[:, 1:]).sum())
        if ov_n == 0:
            raise ValueError("online_val has no control")
        ov_pol = ResidualPolicy(policy.q, residual)

    def evaluate_losses():
        tr = _loss(base, residual, p_train, lcfg, all_tr)
        va = _loss(base, residual, p_val, lcfg, all_va) if p_val is not None else None
        on = None
        if online_val is not None:
            ll = online_control_log_likelihood(ov_pol, ov_s, ov_c, ov_m, fc, generator=int(config.seed))
            on = -float(ll.sum()) / ov_n
        return tr, va, on

    def criterion(tr, va, on):
        return on if on is not None else (va if va is not None else tr)

    tr0, va0, on0 = evaluate_losses()
    hist = {"epoch": [0], "train": [tr0], "val": [va0], "val_online": [on0], "n_train": p_train.n,
            "n_val": p_val.n if p_val is not None else 0,
            "criterion": "online" if online_val is not None else ("val" if val is not None else "train")}
    best = criterion(tr0, va0, on0)
    best_epoch, best_state, since = 0, copy.deepcopy(residual.state_dict()), 0
    stopped = "epochs"
    epochs = range(1, config.epochs + 1)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(epochs, desc="fit residual", unit="epoch")
        bar.set_postfix(train=f"{tr0:.4f}", val="-" if va0 is None else f"{va0:.4f}",
                        online="-" if on0 is None else f"{on0:.4f}")
        epochs = bar
    for ep in epochs:
        residual.train()
        perm = torch.randperm(train.batch_size, generator=gen).to(device)
        for i0 in range(0, perm.numel(), config.batch_size):
            idx = perm[i0:i0 + config.batch_size]
            n = int(p_train.cmask[idx].sum())
            if n == 0:
                continue
            loss = -_batch_log_lik(base, residual, p_train, idx, *lcfg).sum() / n
            opt.zero_grad()
            loss.backward()
            opt.step()
        residual.eval()
        tr, va, on = evaluate_losses()
        hist["epoch"].append(ep)
        hist["train"].append(tr)
        hist["val"].append(va)
        hist["val_online"].append(on)
        crit = criterion(tr, va, on)
        if bar is not None:
            bar.set_postfix(train=f"{tr:.4f}", val="-" if va is None else f"{va:.4f}",
                            online="-" if on is None else f"{on:.4f}", best=f"{best:.4f}")
        if crit < best - config.min_delta:
            best, best_epoch, since = crit, ep, 0
            best_state = copy.deepcopy(residual.state_dict())
        else:
            since += 1
            if since >= config.patience:
                stopped = "early"
                break
    if bar is not None:
        bar.close()
    residual.load_state_dict(best_state)
    residual.eval()
    hist.update(best_epoch=best_epoch, best_val=hist["val"][best_epoch], best_train=hist["train"][best_epoch],
                best_val_online=hist["val_online"][best_epoch], stopped=stopped, seconds=time.perf_counter() - t0)
    return residual, hist


def plot_loss_curves(history: dict, path: str | os.PathLike, title: str = "value residual fit") -> Path:
    """Training and validation loss (nats per control) against the epoch, saved to ``path``.

    Epoch 0 is the TTR-only model (dotted lines); the best epoch is marked; the online filter's
    validation NLL is drawn too when it was computed.
    """
    from .plotting import make_figure, save_figure
    fig, ax = make_figure(1, 1, figsize=(6, 4))
    ep = history["epoch"]
    ax.plot(ep, history["train"], "-", label="train")
    ax.axhline(history["train"][0], ls=":", color="C0", lw=1, label="train, TTR only")
    if history["val"] and history["val"][0] is not None:
        ax.plot(ep, history["val"], "-", label="validation")
        ax.axhline(history["val"][0], ls=":", color="C1", lw=1, label="validation, TTR only")
    on = history.get("val_online") or []
    if on and on[0] is not None:
        ax.plot(ep, on, "-", color="C2", label="validation, online filter")
        ax.axhline(on[0], ls=":", color="C2", lw=1, label="validation, online filter, TTR only")
    ax.axvline(history["best_epoch"], ls="--", color="gray", lw=1, label=f"best epoch {history['best_epoch']}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("NLL of the observed controls (nats / control)")
    ax.set_title(title)
    ax.legend(fontsize=7, framealpha=0.6)
    return save_figure(fig, path)


# -- checkpoints --------------------------------------------------------------------------------
def _weights_checksum(state: dict) -> str:
    hsh = hashlib.sha256()
    for k in sorted(state):
        hsh.update(k.encode())
        hsh.update(state[k].detach().to("cpu", torch.float64).contiguous().numpy().tobytes())
    return hsh.hexdigest()


def _jsonable(x):
    return json.loads(json.dumps(x, default=lambda o: o.tolist() if isinstance(o, torch.Tensor) else str(o)))


def save_residual(path: str | os.PathLike, residual: ResidualMLP, table, h: float, controls: torch.Tensor,
                  meta: dict | None = None) -> Path:
    """Write a fitted residual with its metadata (atomic replace).

    Args:
        path: the ``.pt`` file (parents are created).
        residual: the :class:`ResidualMLP`.
        table: the :class:`~navintent_torch.ttr.TTRTable` it was fitted with (its settings and key are stored).
        h: the time step (s) of the model it was fitted with.
        controls: ``(U, 2)`` the control set.
        meta: JSON-like metadata (data set, split, seed, fit settings, losses, history...).

    Returns:
        The path.
    """
    if not isinstance(residual, ResidualMLP):
        raise TypeError(f"only a ResidualMLP can be saved, got {type(residual).__name__}")
    state = {k: v.detach().cpu().clone() for k, v in residual.state_dict().items()}
    payload = {
        "format": RESIDUAL_FORMAT, "version": RESIDUAL_VERSION,
        "architecture": residual.architecture(), "features": list(FEATURES), "feature_version": FEATURE_VERSION,
        "table": {"key": table.settings.key(), "settings": table.settings.to_dict()},
        "h": float(h), "controls": controls.detach().cpu().double().tolist(),
        "dtype": str(next(residual.parameters()).dtype).replace("torch.", ""),
        "state_dict": state, "sha256": _weights_checksum(state), "meta": _jsonable(dict(meta or {})),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_residual(path: str | os.PathLike, table=None, h: float | None = None,
                  controls: torch.Tensor | None = None) -> tuple[ResidualMLP, dict]:
    """Read a residual written by :func:`save_residual`, checked against the model in use.

    Args:
        path: the file.
        table: the :class:`~navintent_torch.ttr.TTRTable` in use: its settings key must be the
            one the residual was fitted with (``None`` skips the check).
        h: the time step in use (``None`` skips the check).
        controls: ``(U, 2)`` the control set in use (``None`` skips the check).

    Returns:
        ``(residual, info)``: the :class:`ResidualMLP` (parameters frozen, eval mode) and the
        file's metadata (``architecture``, ``features``, ``table``, ``h``, ``meta``...).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: unreadable or corrupt file, another format or version, features of
            another version, an architecture the weights do not fit, or another table,
            step or control set than the ones in use.
    """
    path = Path(path)
    p = read_versioned(path, RESIDUAL_FORMAT, RESIDUAL_VERSION, CheckpointError, "value-residual checkpoint",
                       "fit it again (navintent fit-residual)")
    missing = [k for k in ("architecture", "features", "feature_version", "table", "h", "controls", "state_dict",
                           "sha256") if k not in p]
    if missing:
        raise CheckpointError(f"{path} lacks {missing}")
    if list(p["features"]) != list(FEATURES) or p["feature_version"] != FEATURE_VERSION:
        raise CheckpointError(f"{path} was fitted on the features {p['features']} (version {p['feature_version']}); "
                              f"this code computes {list(FEATURES)} (version {FEATURE_VERSION})")
    state = p["state_dict"]
    if not isinstance(state, dict) or _weights_checksum(state) != p["sha256"]:
        raise CheckpointError(f"{path} is corrupt: its weights do not match their checksum")
    arch = p["architecture"]
    try:
        if arch.get("class") != "ResidualMLP":
            raise ValueError(f"unknown class {arch.get('class')!r}")
        dtype = getattr(torch, str(p.get("dtype", "float32")))
        residual = ResidualMLP(int(arch["n_features"]), tuple(arch["hidden"]), str(arch["activation"]), dtype=dtype)
        residual.load_state_dict(state, strict=True)
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"{path}: the weights do not fit the recorded architecture {arch}: {exc}") from exc
    if table is not None:
        key = table.settings.key()
        if p["table"].get("key") != key:
            raise CheckpointError(f"{path} was fitted with the TTR table {p['table'].get('key')} "
                                  f"({_settings_summary(p['table'].get('settings'))}); the table in use is {key} "
                                  f"({_settings_summary(table.settings.to_dict())}): fit a residual for this table")
    if h is not None and not math.isclose(float(p["h"]), float(h), rel_tol=0, abs_tol=1e-9):
        raise CheckpointError(f"{path} was fitted with the time step h = {p['h']} s; the model in use has h = {h} s")
    if controls is not None:
        saved = torch.tensor(p["controls"], dtype=torch.float64)
        if saved.shape != controls.shape or not torch.allclose(saved, controls.detach().cpu().double(), atol=1e-9):
            raise CheckpointError(f"{path} was fitted with another control set ({tuple(saved.shape)[0]} controls)")
    residual.requires_grad_(False)
    residual.eval()
    info = {k: v for k, v in p.items() if k not in ("state_dict",)}
    info["path"] = str(path)
    return residual, info


def _settings_summary(d) -> str:
    if not isinstance(d, dict):
        return "unknown settings"
    return ", ".join(f"{k}={d[k]}" for k in ("n_xy", "n_theta", "n_v", "extent") if k in d)


# -- the command ---------------------------------------------------------------------------------
def fit_residual_command(dataset: str = "sfu-store-nav", data: str | None = None,
                         out: str = "checkpoints/residual-sfu.pt", split: float = 0.7, val_fraction: float = 0.2,
                         holdout: str | None = None, seed: int = 0, epochs: int = 600, preset: str = "default",
                         window: int = 25, hidden: tuple[int, ...] = (32, 32), lr: float = 3e-3,
                         weight_decay: float = 1e-3, batch_size: int = 16, patience: int = 40, max_goals: int = 32,
                         estimate: str = "causal", max_windows: int | None = None, goals: str = "filter",
                         episode: int | None = None, progress: bool = True, table=None) -> dict:
    """Fit a residual on real data and save it: the body of ``navintent fit-residual``.

    Data: ``sfu-store-nav``: the first ``split`` of each recording is the fitting data (the
    rest is never read); ``eth-ucy``: every scene file in ``data`` except ``holdout``. The
    last ``val_fraction`` of each fitting recording is the validation split (by time, like
    the train/test split). The windows hold the ``estimate`` (``"causal"``: the forward
    Kalman estimates the online filter sees; ``"smoothed"``) states and controls. Goal
    hypotheses (``goals``): ``"filter"`` (default): per step, the online filter's belief
    (TTR-only policy, default filter settings, seed ``seed``) along each track
    (:func:`filter_windows`), the distribution of goals the residual meets when it is used;
    ``"stops"``: a window mixture over the hindsight stops of the smoothed training tracks of
    each recording (validation windows use those of the training part).

    Early stopping, whatever the objective, is on the online filter's predictive NLL of the
    validation controls with the residual in the filter (``val_online``; ``val_online_ttr_only``
    without it), the criterion that matters when the residual is used and one common to both
    objectives.

    ``episode``: cut the fitting tracks into pieces of ``episode`` states, each filtered from its
    own start (ETH/UCY: 20, the literature protocol's 8 observed + 12 predicted states);
    ``max_windows`` then subsamples pieces (training; proportionally fewer for validation).

    Writes ``out`` (the checkpoint), ``<out stem>-loss.png`` (the curves) and returns a summary.
    """
    from .data import load_paired, split_tracks_by_time
    from .ttr import PRESETS, load_or_build
    if estimate not in ("causal", "smoothed"):
        raise ValueError(f"estimate must be 'causal' or 'smoothed', got {estimate!r}")
    if goals not in ("filter", "stops"):
        raise ValueError(f"goals must be 'filter' or 'stops', got {goals!r}")
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must lie in (0, 1), got {val_fraction}")
    if dataset not in ("sfu-store-nav", "eth-ucy"):
        raise ValueError(f"unknown dataset {dataset!r}; choose sfu-store-nav or eth-ucy")
    root = Path(data) if data else Path(__file__).resolve().parent.parent.parent / "shared" / "data" / (
        "sfu_store_nav" if dataset == "sfu-store-nav" else "eth_ucy")
    if not root.exists():
        raise FileNotFoundError(f"{dataset} data not found at {root}; pass --data (see shared/data/README.md)")
    h = 0.4 if dataset == "eth-ucy" else 0.2
    split_info: dict = {"val_fraction": val_fraction, "estimate": estimate, "window": window, "goals": goals}
    if dataset == "sfu-store-nav":
        if not 0 < split < 1:
            raise ValueError(f"split must lie in (0, 1), got {split}")
        obs, truth = load_paired(dataset, root)
        o_fit, _ = split_tracks_by_time(obs.tracks, split)
        t_fit, _ = split_tracks_by_time(truth.tracks, split)
        split_info.update(kind="time", fit_fraction=split, source=str(root))
    else:
        files = sorted(p for p in root.iterdir() if p.suffix == ".txt" and p.is_file()) if root.is_dir() else [root]
        if holdout:
            if not any(p.stem == holdout for p in files):
                raise ValueError(f"no scene {holdout!r} in {root} (scenes: {[p.stem for p in files]})")
            files = [p for p in files if p.stem != holdout]
        o_fit, t_fit = [], []
        for f in files:
            o, t = load_paired(dataset, f)
            o_fit += o.tracks
            t_fit += t.tracks
        split_info.update(kind="leave-one-scene-out", holdout=holdout, scenes=[p.stem for p in files],
                          source=str(root))
    o_tr, o_va = split_tracks_by_time(o_fit, 1 - val_fraction)
    t_tr, t_va = split_tracks_by_time(t_fit, 1 - val_fraction)
    if not o_tr or not o_va:
        raise ValueError("the fitting data is too short for a validation split")
    fit_tracks = (o_tr, o_va) if estimate == "causal" else (t_tr, t_va)
    nv_max = max(1, int(max_windows * val_fraction / (1 - val_fraction))) if max_windows else None
    if episode:
        # the filter restarts at each piece, as in the literature protocol; subsample pieces first
        g = torch.Generator().manual_seed(seed)

        def cut(tracks, n_max):
            pieces = [t.slice(s0, s0 + episode, f"{t.name}#{s0}") for t in tracks
                      for s0 in range(0, len(t) - episode + 1, episode)]
            if n_max and len(pieces) > n_max:
                keep = torch.randperm(len(pieces), generator=g)[:n_max].sort().values.tolist()
                pieces = [pieces[i] for i in keep]
            return pieces
        fit_tracks = (cut(fit_tracks[0], max_windows), cut(fit_tracks[1], nv_max))
        if not fit_tracks[0] or not fit_tracks[1]:
            raise ValueError(f"no track has {episode} states for the episodes")
        split_info.update(episode=episode)
    if table is None:
        table = load_or_build(PRESETS[preset], progress=progress)
    policy = BoltzmannPolicy(QFunction(table, h=h))
    dtype = policy.controls.dtype
    fcfg = FilterConfig()
    n_cand = {}
    if goals == "stops":
        # goal candidates: hindsight stops of the smoothed *training* tracks, per recording
        per_rec: dict = {}
        for t in t_tr:
            per_rec.setdefault(t.recording, []).append(hindsight_stops(t.states, t.h))
        cands = {rec: pool_goals(torch.cat(lst), max_goals, seed).to(dtype) for rec, lst in per_rec.items()
                 if sum(x.shape[0] for x in lst) > 0}
        missing = {t.recording for t in fit_tracks[1]} - set(cands)
        if missing:
            raise ValueError(f"recordings without training stops for their validation windows: {sorted(missing)}")
        tr = control_windows(fit_tracks[0], window, goals=cands).to(dtype)
        va = control_windows(fit_tracks[1], window, goals=cands).to(dtype)
        n_cand = {k: int(v.shape[0]) for k, v in cands.items()}
    else:
        tr = filter_windows(policy, fit_tracks[0], window, fcfg, seed)
        va = filter_windows(policy, fit_tracks[1], window, fcfg, seed)
    if max_windows and not episode:
        g = torch.Generator().manual_seed(seed)
        if tr.batch_size > max_windows:
            tr = tr.index(torch.randperm(tr.batch_size, generator=g)[:max_windows].sort().values)
        if va.batch_size > nv_max:
            va = va.index(torch.randperm(va.batch_size, generator=g)[:nv_max].sort().values)
    cfg = FitConfig(hidden=tuple(hidden), lr=lr, weight_decay=weight_decay, epochs=epochs, batch_size=batch_size,
                    patience=patience, seed=seed, filter=fcfg)
    # early stopping on the online filter's predictive NLL of the whole validation tracks
    from .data import pad_tracks
    vs, vc, vm, _ = pad_tracks(fit_tracks[1])
    residual, hist = fit_residual(policy, tr, va, cfg, online_val=(vs.to(dtype), vc.to(dtype), vm),
                                  progress=progress)
    on_base, on_res = hist["val_online"][0], hist["best_val_online"]
    out = Path(out)
    split_info.update(n_train_windows=tr.batch_size, n_val_windows=va.batch_size, n_train_controls=tr.n_controls,
                      n_val_controls=va.n_controls, goal_candidates=n_cand)
    fit = asdict(cfg)
    fit["filter"] = asdict(cfg.filter)
    meta = {"dataset": dataset, "split": split_info, "seed": seed, "fit": fit,
            "final_losses": {"train": hist["best_train"], "val": hist["best_val"], "train_ttr_only": hist["train"][0],
                             "val_ttr_only": hist["val"][0], "val_online": on_res, "val_online_ttr_only": on_base,
                             "best_epoch": hist["best_epoch"],
                             "stopped": hist["stopped"], "unit": "nats per control"},
            "history": {k: hist[k] for k in ("epoch", "train", "val", "val_online")}, "preset": preset,
            "created": time.strftime("%Y-%m-%d %H:%M:%S")}
    save_residual(out, residual, table, h, policy.controls, meta)
    fig = plot_loss_curves(hist, out.with_name(out.stem + "-loss.png"), title=f"value residual on {dataset}")
    return {"path": str(out), "bytes": out.stat().st_size, "loss_plot": str(fig), "table_key": table.settings.key(),
            **meta["final_losses"], "epochs_run": hist["epoch"][-1], "seconds": round(hist["seconds"], 1),
            "split": split_info}


def add_fit_residual(sub) -> None:
    """Register ``navintent fit-residual`` on an ``argparse`` subparsers object."""
    p = sub.add_parser("fit-residual", help="fit a learned residual on the TTR value from real tracks")
    p.add_argument("--dataset", default="sfu-store-nav", choices=["sfu-store-nav", "eth-ucy"])
    p.add_argument("--data", default=None, help="file or directory (default ../shared/data/<dataset>)")
    p.add_argument("--out", default="checkpoints/residual-sfu.pt", help="checkpoint to write (.pt)")
    p.add_argument("--split", type=float, default=0.7, help="SFU: fit on the first SPLIT of each recording")
    p.add_argument("--val-fraction", type=float, default=0.2, help="last share of the fitting data for validation")
    p.add_argument("--holdout", default=None, help="ETH/UCY: the scene left out of the fit (e.g. biwi_eth)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, default=600)
    p.add_argument("--preset", default="default", choices=["small", "coarse", "default", "fine"])
    p.add_argument("--window", type=int, default=25, help="states per window (goal fixed within a window)")
    p.add_argument("--hidden", default="32,32", help="hidden widths, comma-separated")
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--weight-decay", type=float, default=1e-3)
    p.add_argument("--batch-size", type=int, default=16, help="windows per step")
    p.add_argument("--patience", type=int, default=40)
    p.add_argument("--max-goals", type=int, default=32, help="goal candidates per recording")
    p.add_argument("--estimate", default="causal", choices=["causal", "smoothed"],
                   help="states/controls to fit on (causal: what the online filter sees)")
    p.add_argument("--max-windows", type=int, default=None, help="subsample the training windows")
    p.add_argument("--episode", type=int, default=None,
                   help="filter pieces of EPISODE states from their own start (e.g. 20 for ETH/UCY's protocol)")
    p.add_argument("--goals", default="filter", choices=["filter", "stops"],
                   help="goal hypotheses: the online filter's belief per step, or a window mixture over "
                        "hindsight stops")
    p.add_argument("--quiet", action="store_true")

    def run(args):
        hidden = tuple(int(x) for x in args.hidden.split(",") if x.strip())
        res = fit_residual_command(args.dataset, args.data, args.out, args.split, args.val_fraction, args.holdout,
                                   args.seed, args.epochs, args.preset, args.window, hidden, args.lr,
                                   args.weight_decay, args.batch_size, args.patience, args.max_goals, args.estimate,
                                   args.max_windows, args.goals, args.episode, progress=not args.quiet)
        print(json.dumps(res, indent=2))
        return 0
    p.set_defaults(func=run)
