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
:class:`~navintent_torch.model.policy.BoltzmannPolicy` with the same interface (``forward``,
``log_probs_grid``, ``controls``, ``q``), so the filter, the PF/BF predictors, the synthetic
generator and the Pyro model use it unchanged: passing a ``ResidualPolicy`` instead of a
``BoltzmannPolicy`` is the one switch. Successor states are computed once per (state,
control) with :meth:`QFunction.next_states` and moved into each goal's frame with
:func:`~navintent_torch.model.value.to_goal_frame`; the TTR part is the base policy's own code.

Fitting (:func:`fit_residual`): maximum likelihood of the observed continuous controls
(bilinear interpolation on the control grid, :func:`~navintent_torch.inference.controls.control_log_likelihood`)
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
the whole file (metadata and weights, :func:`~navintent_torch.utils.checkpoints.payload_checksum`).
Loading checks the checksum, refuses NaN or infinite weights, checks everything against the
table in use and raises :class:`~navintent_torch.utils.checkpoints.CheckpointError` on any
mismatch.

On a fitted human model: ``ResidualPolicy(q, residual, habit=p0)`` is the policy
``P ∝ p0(u | c) exp(beta (A_TTR + r_phi))`` (the habit prior is the base's, unchanged by the
residual). :func:`~navintent_torch.learn.fit.fit_residual_on_model` fits ``r_phi`` with a base
model's table, habit prior and filter settings, and :mod:`navintent_torch.learn.residual_model`
records the base in the checkpoint (``base_model``, covered by the checksum), builds the combined
:class:`~navintent_torch.inference.human_model.HumanModel` and loads it on that base only. A
checkpoint without that record is a thesis-path residual (the TTR-only policy, the default filter
settings) and loads with :meth:`ResidualPolicy.from_checkpoint`, which refuses one that has it.

Command line: ``navintent fit-residual --dataset sfu-store-nav --data PATH --out
checkpoints/residual-sfu.pt`` (:func:`add_fit_residual`, :func:`fit_residual_command`); on a
fitted model ``navintent fit-residual ... --base-model model.pt``.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import torch

from ..model.dynamics import A_MAX, OMEGA_MAX, V_MAX, check_states
from ..model.policy import BoltzmannPolicy
from ..model.value import QFunction, to_goal_frame
from ..utils.checkpoints import CheckpointError, read_versioned, write_versioned

__all__ = [
    "FEATURES",
    "FEATURE_VERSION",
    "residual_features",
    "ResidualMLP",
    "ResidualPolicy",
    "save_residual",
    "load_residual",
    "RESIDUAL_FORMAT",
    "RESIDUAL_VERSION",
]


FEATURES = (
    "x/(1+d)",
    "y/(1+d)",
    "log1p(d)",
    "sin(theta)",
    "cos(theta)",
    "sin(bearing)",
    "cos(bearing)",
    "v/v_max",
    "omega/omega_max",
    "a/a_max",
)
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
    ds = torch.sqrt(x * x + y * y + _BEARING_SOFTENING**2)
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

    def __init__(
        self,
        n_features: int = len(FEATURES),
        hidden: tuple[int, ...] = (32, 32),
        activation: str = "tanh",
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        device=None,
    ):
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
        return {
            "class": "ResidualMLP",
            "n_features": self.n_features,
            "hidden": list(self.hidden),
            "activation": self.activation,
        }

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``(..., F)`` features -> ``(...)`` residual (s)."""
        if features.shape[-1] != self.n_features:
            raise ValueError(f"expected (..., {self.n_features}) features, got {tuple(features.shape)}")
        p = self.net[0].weight
        return self.net(features.to(dtype=p.dtype, device=p.device)).squeeze(-1)


# -- the policy --------------------------------------------------------------------------------
class ResidualPolicy(BoltzmannPolicy):
    """The Boltzmann policy on ``Q_TTR + r_phi``: ``P(u | z; g, beta, gamma) ∝ exp(beta (Q_TTR + r_phi))``.

    A drop-in replacement for :class:`~navintent_torch.model.policy.BoltzmannPolicy` (same methods,
    shapes and units) for the filter, the predictors, :func:`~navintent_torch.data.synthetic.simulate`
    and the Pyro model of :mod:`navintent_torch.offline.check`.

    Args:
        q: the :class:`~navintent_torch.model.value.QFunction` (TTR table, controls, ``h``).
        residual: a module mapping ``(..., F)`` features to ``(...)`` residuals in seconds
            (default a fresh, zero :class:`ResidualMLP` in the dtype of ``q``).
        info: metadata (e.g. the checkpoint's), kept as ``self.info``.
    """

    def __init__(self, q: QFunction, residual: torch.nn.Module | None = None, info: dict | None = None, habit=None):
        super().__init__(q, habit)
        if residual is None:
            residual = ResidualMLP(dtype=q.controls.dtype, device=q.controls.device)
        n = getattr(residual, "n_features", len(FEATURES))
        if n != len(FEATURES):
            raise ValueError(f"the residual takes {n} features, this version computes {len(FEATURES)}")
        self.residual = residual
        self.info = dict(info or {})

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, q: QFunction) -> ResidualPolicy:
        """Load a residual saved by :func:`save_residual`, checked against ``q``'s table, step and controls."""
        residual, info = load_residual(path, q.table, h=q.h, controls=q.controls)
        base = info.get("base_model")
        if base is not None:
            raise CheckpointError(
                f"{path} was fitted on top of the human model {base.get('name')!r} (with its habit "
                f"prior and filter settings; fingerprint {str(base.get('fingerprint'))[:12]}); "
                f"load it with navintent_torch.learn.residual_model.load_residual_model(path, base)"
            )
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

    def advantages_grid(
        self, states: torch.Tensor, goals: torch.Tensor, gammas: torch.Tensor, out: torch.Tensor | None = None
    ) -> torch.Tensor:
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


def _settings_summary(d) -> str:
    if not isinstance(d, dict):
        return "unknown settings"
    return ", ".join(f"{k}={d[k]}" for k in ("n_xy", "n_theta", "n_v", "extent") if k in d)


RESIDUAL_FORMAT = "navintent-value-residual"
RESIDUAL_VERSION = 2
"""2: the checksum covers the whole file (metadata and weights), not the weights only."""


# -- checkpoints --------------------------------------------------------------------------------
def _jsonable(x):
    return json.loads(json.dumps(x, default=lambda o: o.tolist() if isinstance(o, torch.Tensor) else str(o)))


def save_residual(
    path: str | os.PathLike,
    residual: ResidualMLP,
    table,
    h: float,
    controls: torch.Tensor,
    meta: dict | None = None,
    base_model: dict | None = None,
) -> Path:
    """Write a fitted residual with its metadata (atomic replace).

    Args:
        path: the ``.pt`` file (parents are created).
        residual: the :class:`ResidualMLP`.
        table: the :class:`~navintent_torch.model.ttr.TTRTable` it was fitted with (its settings and key are stored).
        h: the time step (s) of the model it was fitted with.
        controls: ``(U, 2)`` the control set.
        meta: JSON-like metadata (data set, split, seed, fit settings, losses, history...).
        base_model: the record of the human model the residual was fitted on
            (:func:`~navintent_torch.learn.residual_model.base_model_record`); ``None`` (the thesis
            path) stores none, and such a file loads with :meth:`ResidualPolicy.from_checkpoint`.

    Returns:
        The path.
    """
    if not isinstance(residual, ResidualMLP):
        raise TypeError(f"only a ResidualMLP can be saved, got {type(residual).__name__}")
    state = {k: v.detach().cpu().clone() for k, v in residual.state_dict().items()}
    payload = {
        "format": RESIDUAL_FORMAT,
        "version": RESIDUAL_VERSION,
        "architecture": residual.architecture(),
        "features": list(FEATURES),
        "feature_version": FEATURE_VERSION,
        "table": {"key": table.settings.key(), "settings": table.settings.to_dict()},
        "h": float(h),
        "controls": controls.detach().cpu().double().tolist(),
        "dtype": str(next(residual.parameters()).dtype).replace("torch.", ""),
        "state_dict": state,
        "meta": _jsonable(dict(meta or {})),
    }
    if base_model is not None:
        if not isinstance(base_model, dict) or not isinstance(base_model.get("fingerprint"), str):
            raise ValueError("base_model must be a base_model_record dict (with a 'fingerprint')")
        payload["base_model"] = _jsonable(base_model)
    if not all(bool(torch.isfinite(v).all()) for v in state.values() if v.is_floating_point()):
        raise ValueError("the residual's weights contain NaN or inf; refusing to save them")
    return write_versioned(path, payload)  # the checksum of the whole payload, atomically


def load_residual(
    path: str | os.PathLike, table=None, h: float | None = None, controls: torch.Tensor | None = None
) -> tuple[ResidualMLP, dict]:
    """Read a residual written by :func:`save_residual`, checked against the model in use.

    Args:
        path: the file.
        table: the :class:`~navintent_torch.model.ttr.TTRTable` in use: its settings key must be the
            one the residual was fitted with (``None`` skips the check).
        h: the time step in use (``None`` skips the check).
        controls: ``(U, 2)`` the control set in use (``None`` skips the check).

    Returns:
        ``(residual, info)``: the :class:`ResidualMLP` (parameters frozen, eval mode) and the
        file's metadata (``architecture``, ``features``, ``table``, ``h``, ``meta``..., and
        ``base_model``: the record of the human model it was fitted on, ``None`` for the thesis
        path). The base itself is checked by
        :func:`~navintent_torch.learn.residual_model.load_residual_model`.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: unreadable or corrupt file (anything in it changed: metadata or
            weights), NaN or infinite weights, another format or version, features of another
            version, an architecture the weights do not fit, or another table, step or control
            set than the ones in use.
    """
    path = Path(path)
    p = read_versioned(
        path,
        RESIDUAL_FORMAT,
        RESIDUAL_VERSION,
        CheckpointError,
        "value-residual checkpoint",
        "fit it again (navintent fit-residual)",
        checksum=True,
        finite=True,
    )
    missing = [
        k
        for k in ("architecture", "features", "feature_version", "table", "h", "controls", "state_dict", "sha256")
        if k not in p
    ]
    if missing:
        raise CheckpointError(f"{path} lacks {missing}")
    if list(p["features"]) != list(FEATURES) or p["feature_version"] != FEATURE_VERSION:
        raise CheckpointError(
            f"{path} was fitted on the features {p['features']} (version {p['feature_version']}); "
            f"this code computes {list(FEATURES)} (version {FEATURE_VERSION})"
        )
    state = p["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path} is corrupt: its weights are not a dict of tensors")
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
            raise CheckpointError(
                f"{path} was fitted with the TTR table {p['table'].get('key')} "
                f"({_settings_summary(p['table'].get('settings'))}); the table in use is {key} "
                f"({_settings_summary(table.settings.to_dict())}): fit a residual for this table"
            )
    if h is not None and not math.isclose(float(p["h"]), float(h), rel_tol=0, abs_tol=1e-9):
        raise CheckpointError(f"{path} was fitted with the time step h = {p['h']} s; the model in use has h = {h} s")
    if controls is not None:
        saved = torch.tensor(p["controls"], dtype=torch.float64)
        if saved.shape != controls.shape or not torch.allclose(saved, controls.detach().cpu().double(), atol=1e-9):
            raise CheckpointError(f"{path} was fitted with another control set ({tuple(saved.shape)[0]} controls)")
    base = p.get("base_model")
    if base is not None and (not isinstance(base, dict) or not isinstance(base.get("fingerprint"), str)):
        raise CheckpointError(f"{path} is corrupt: its base_model record has no fingerprint")
    residual.requires_grad_(False)
    residual.eval()
    info = {k: v for k, v in p.items() if k not in ("state_dict",)}
    info.setdefault("base_model", None)
    info["path"] = str(path)
    return residual, info
