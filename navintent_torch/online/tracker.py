"""The streaming front end: per-person causal Kalman filters on detections at irregular times,
resampled onto the model's step, with heading, speed and controls exactly as the loaders make them.

:class:`StreamingTracker` keeps ``C`` slots (one person each) in batched float64 tensors and
does, one detection or one model step at a time, what
:func:`~navintent_torch.data.smoothing.tracks_from_samples` does to a whole segment in causal
mode (``TrackSettings(causal=True)``):

* the Kalman filter is the loaders' own (:func:`~navintent_torch.data.smoothing.kalman_prior`,
  :func:`~navintent_torch.data.smoothing.ca_transition`,
  :func:`~navintent_torch.data.smoothing.kalman_step`: constant acceleration, white jerk
  ``accel_std``, position noise ``meas_std`` or the detection's own ``xy_std``);
* a model step at time ``T`` (:meth:`StreamingTracker.tick`) reads the estimate at ``T``: off
  the last detection when it is within 1 us of ``T``, else the prediction from the last
  estimate, which then becomes the filter's state (the loaders insert the grid times as
  unobserved samples: the same sequence of operations);
* heading: :func:`~navintent_torch.data.smoothing.heading_from_velocity` (causal) on a window of
  two velocities, the newest and the one the heading is held from (the last reliable step's
  velocity, or before any, the fastest step's so far), which gives what the function gives on
  the whole history; speed clipped to ``[0, V_MAX]``;
* controls: :func:`~navintent_torch.data.smoothing.controls_from_states` on the window (stored
  heading and speed of the previous step, observed ones of this step): the same tracking
  recursion, so the stored states follow the Euler dynamics exactly; ``heading_std`` from the
  velocity's variance and the tracking lag, as the loaders compute it.

An optional detected heading (e.g. from a body-pose detector) stands in, where the velocity
gives none (speed at or below ``speed_threshold``), for the held heading, with standard
deviation ``detected_heading_std``; then it is also the heading held afterwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..data.smoothing import (
    UNRELIABLE_HEADING_STD,
    ca_transition,
    controls_from_states,
    heading_from_velocity,
    kalman_prior,
    kalman_step,
)
from ..model.dynamics import V_MAX, wrap_angle

__all__ = ["TrackerSettings", "StreamingTracker", "SAME_TIME"]

SAME_TIME = 1e-6
"""Two times closer than this (s) are the same time: a model step within 1 us of a detection
reads the state off the detection (as the loaders do)."""

_F64 = torch.float64


@dataclass(frozen=True)
class TrackerSettings:
    """Settings of the streaming front end (the loaders' :class:`~navintent_torch.data.smoothing.TrackSettings`).

    Attributes:
        h: the model's step (s).
        accel_std: jerk noise of the Kalman filter (m/s^2 per sqrt(s)).
        meas_std: position noise (m) of a detection without its own ``xy_std``.
        speed_threshold: speed (m/s) above which the velocity gives the heading.
        detected_heading_std: standard deviation (rad) of a detected heading.
    """

    h: float = 0.2
    accel_std: float = 1.0
    meas_std: float = 0.05
    speed_threshold: float = 0.15
    detected_heading_std: float = 0.3

    def __post_init__(self):
        for k in ("h", "accel_std", "meas_std", "detected_heading_std"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number, got {v!r}")
        if not (math.isfinite(self.speed_threshold) and self.speed_threshold >= 0):
            raise ValueError(f"speed_threshold must be >= 0, got {self.speed_threshold!r}")


_FIELDS = {  # name: (trailing shape, dtype, fill)
    "x": ((2, 3), _F64, 0.0),            # Kalman state per axis (p, v, a)
    "P": ((3, 3), _F64, 0.0),            # its per-axis covariance
    "t_kf": ((), _F64, 0.0),             # time (s) of the Kalman state
    "mem_vel": ((2,), _F64, 0.0),        # velocity the heading is held from
    "has_mem": ((), torch.bool, False),  # a previous step exists (mem_vel is meaningful)
    "has_reliable": ((), torch.bool, False),  # some step so far had a reliable heading
    "det_heading": ((), _F64, math.nan),  # detected heading since the last step (NaN: none)
    "state": ((4,), _F64, 0.0),          # state at the last step (x, y, theta, v)
    "prev_state": ((4,), _F64, 0.0),     # state at the step before
    "heading_std": ((), _F64, UNRELIABLE_HEADING_STD),
    "prev_heading_std": ((), _F64, UNRELIABLE_HEADING_STD),  # at prev_state
    "control": ((2,), _F64, 0.0),        # control from prev_state to state (omega, a)
    "steps": ((), torch.int64, 0),       # states made so far
}


class StreamingTracker:
    """Batched per-person causal front end over ``capacity`` slots (see the module docstring).

    All tensors are float64 (the loaders' precision) on ``device``. Rows are addressed by slot
    indices ``rows (n,)`` int64; the caller (the predictor) decides which slots are in use.

    Args:
        settings: :class:`TrackerSettings`.
        capacity: number of slots.
        device: torch device.
    """

    def __init__(self, settings: TrackerSettings, capacity: int, device=None):
        if not isinstance(settings, TrackerSettings):
            raise TypeError(f"settings must be a TrackerSettings, got {type(settings).__name__}")
        self.settings = settings
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.capacity = 0
        self.t = {}
        self.resize(torch.arange(0), int(capacity))

    # -- slots ----------------------------------------------------------------------------
    def resize(self, keep: torch.Tensor, capacity: int) -> None:
        """Rebuild the slots with ``capacity`` rows: row ``i < len(keep)`` takes old row ``keep[i]``,
        the others are empty."""
        if capacity < keep.numel():
            raise ValueError(f"capacity {capacity} cannot keep {keep.numel()} rows")
        new = {}
        for name, (shape, dtype, fill) in _FIELDS.items():
            t = torch.full((capacity, *shape), fill, dtype=dtype, device=self.device)
            if keep.numel() and name in self.t:
                t[: keep.numel()] = self.t[name][keep.to(self.device)]
            new[name] = t
        self.t = new
        self.capacity = int(capacity)

    def _put(self, rows: torch.Tensor, **values) -> None:
        for name, v in values.items():
            self.t[name] = self.t[name].index_put((rows,), v.to(self.t[name].dtype))

    # -- detections ------------------------------------------------------------------------
    def start(self, rows: torch.Tensor, t: float, xy: torch.Tensor, var: torch.Tensor,
              heading: torch.Tensor) -> None:
        """New people in ``rows (n,)`` first detected at time ``t`` (s) at ``xy (n, 2)`` (m), position
        variance ``var (n,)`` (m^2), detected heading ``heading (n,)`` (rad, NaN: none): the prior
        and the first update, as at a track's first sample."""
        n = rows.numel()
        if n == 0:
            return
        x0, P0 = kalman_prior(xy)
        F, Q = ca_transition(torch.zeros(n, dtype=_F64, device=self.device), self.settings.accel_std)
        _, _, x, P = kalman_step(x0, P0, F, Q, xy, torch.ones(n, dtype=_F64, device=self.device), var)
        fresh = {name: torch.full((n, *shape), fill, dtype=dtype, device=self.device)
                 for name, (shape, dtype, fill) in _FIELDS.items()}
        fresh.update(x=x, P=P, t_kf=torch.full((n,), float(t), dtype=_F64, device=self.device), det_heading=heading)
        self._put(rows, **fresh)

    def measure(self, rows: torch.Tensor, t: float, xy: torch.Tensor, var: torch.Tensor,
                heading: torch.Tensor) -> None:
        """Detections at time ``t`` (s, not before any row's last estimate) of the people in ``rows``:
        one Kalman step each (predict to ``t``, update with ``xy (n, 2)``, variance ``var (n,)``)."""
        n = rows.numel()
        if n == 0:
            return
        dt = float(t) - self.t["t_kf"][rows]
        F, Q = ca_transition(dt, self.settings.accel_std)
        _, _, x, P = kalman_step(self.t["x"][rows], self.t["P"][rows], F, Q, xy,
                                 torch.ones(n, dtype=_F64, device=self.device), var)
        old = self.t["det_heading"][rows]
        self._put(rows, x=x, P=P, t_kf=torch.full((n,), float(t), dtype=_F64, device=self.device),
                  det_heading=torch.where(torch.isfinite(heading), heading, old))

    # -- model steps -------------------------------------------------------------------------
    def tick(self, rows: torch.Tensor, T: float) -> dict:
        """The model step at time ``T`` (s) of the people in ``rows (n,)``.

        Returns:
            dict of ``(n,)`` tensors: ``first`` (bool, this is the person's first state),
            ``omega_clipped``, ``a_clipped``, ``v_clipped`` (bool, what the loaders count in
            ``clip_counts``). The new states, previous states and controls are in
            :attr:`t` (``state``, ``prev_state``, ``control``, ``heading_std``, ``prev_heading_std``).
        """
        n = rows.numel()
        s = self.settings
        if n == 0:
            z = torch.zeros(0, dtype=torch.bool, device=self.device)
            return {"first": z, "omega_clipped": z, "a_clipped": z, "v_clipped": z}
        g = {name: self.t[name][rows] for name in _FIELDS}
        # the estimate at T: read off a detection within 1 us, else the prediction (which becomes the state)
        dt = float(T) - g["t_kf"]
        hit = dt.abs() < SAME_TIME
        F, Q = ca_transition(dt, s.accel_std)
        _, _, xq, Pq = kalman_step(g["x"], g["P"], F, Q, torch.zeros(n, 2, dtype=_F64, device=self.device),
                                   torch.zeros(n, dtype=_F64, device=self.device), s.meas_std ** 2)
        x = torch.where(hit[:, None, None], g["x"], xq)
        P = torch.where(hit[:, None, None], g["P"], Pq)
        t_kf = torch.where(hit, g["t_kf"], torch.full_like(dt, float(T)))
        pos, vel, var = x[:, :, 0], x[:, :, 1], P[:, 1, 1]

        # heading: the window (held-from velocity, new velocity)
        win = torch.stack([g["mem_vel"], vel], 1)  # (n, 2, 2)
        wmask = torch.stack([g["has_mem"], torch.ones_like(hit)], 1)
        wvar = torch.stack([torch.zeros_like(var), var], 1)
        th_w, rel_w, std_w = heading_from_velocity(win, wmask, s.speed_threshold, wvar, causal=True)
        theta_obs, reliable, hstd = th_w[:, 1], rel_w[:, 1], std_w[:, 1]
        # the velocity the next step holds its heading from (what cummax picks in the batch)
        speed_w = torch.linalg.vector_norm(win, dim=-1)
        live = torch.where(wmask, speed_w, torch.full_like(speed_w, -1.0))
        take_new = reliable | (~g["has_reliable"] & (torch.cummax(live, dim=1).indices[:, 1] == 1))
        mem_vel = torch.where(take_new[:, None], vel, g["mem_vel"])
        has_reliable = g["has_reliable"] | reliable
        # a detected heading stands in where the velocity gives none
        det = g["det_heading"]
        use_det = ~reliable & torch.isfinite(det)
        if bool(use_det.any()):
            d = wrap_angle(torch.where(use_det, det, torch.zeros_like(det)))
            theta_obs = torch.where(use_det, d, theta_obs)
            hstd = torch.where(use_det, torch.full_like(hstd, s.detected_heading_std), hstd)
            sp = 2.0 * s.speed_threshold + 1e-3  # a velocity whose heading counts as reliable
            mem_vel = torch.where(use_det[:, None], sp * torch.stack([torch.cos(d), torch.sin(d)], -1), mem_vel)
            has_reliable = has_reliable | use_det
            reliable = reliable | use_det

        speed = torch.linalg.vector_norm(vel, dim=-1)
        v_clipped = speed > V_MAX
        v_obs = speed.clamp(0.0, V_MAX)
        first = g["steps"] == 0
        prev = g["state"]
        th_pair = torch.stack([torch.where(first, theta_obs, prev[:, 2]), theta_obs], 1)
        v_pair = torch.stack([torch.where(first, v_obs, prev[:, 3]), v_obs], 1)
        th_c, v_c, ctrl, clipped = controls_from_states(th_pair, v_pair, s.h)
        theta = torch.where(first, theta_obs, th_c[:, 1])
        v = torch.where(first, v_obs, v_c[:, 1])
        control = torch.where(first[:, None], torch.zeros_like(ctrl[:, 0]), ctrl[:, 0])
        clipped = clipped[:, 0] & ~first[:, None]
        lag = wrap_angle(theta - theta_obs).abs()
        hstd = torch.sqrt(hstd ** 2 + lag ** 2).clamp(max=UNRELIABLE_HEADING_STD)
        hstd = torch.where(reliable, hstd, torch.full_like(hstd, UNRELIABLE_HEADING_STD))
        state = torch.cat([pos, theta[:, None], v[:, None]], -1)
        self._put(rows, x=x, P=P, t_kf=t_kf, mem_vel=mem_vel, has_mem=torch.ones_like(hit),
                  has_reliable=has_reliable, det_heading=torch.full_like(det, math.nan), state=state,
                  prev_state=torch.where(first[:, None], state, prev), heading_std=hstd,
                  prev_heading_std=torch.where(first, hstd, g["heading_std"]), control=control,
                  steps=g["steps"] + 1)
        return {"first": first, "omega_clipped": clipped[:, 0], "a_clipped": clipped[:, 1], "v_clipped": v_clipped}

    # -- persistence -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The slots' tensors (clones) and the capacity."""
        return {"capacity": self.capacity, "tensors": {k: v.clone() for k, v in self.t.items()}}

    def load_state_dict(self, sd: dict) -> None:
        """Restore :meth:`state_dict` (checked: every field, with the right shape and dtype)."""
        cap = int(sd["capacity"])
        tensors = sd["tensors"]
        if set(tensors) != set(_FIELDS):
            raise ValueError(f"tracker state has fields {sorted(tensors)}, expected {sorted(_FIELDS)}")
        for name, (shape, dtype, _) in _FIELDS.items():
            t = tensors[name]
            if tuple(t.shape) != (cap, *shape) or t.dtype != dtype:
                raise ValueError(f"tracker state {name!r} is {tuple(t.shape)} {t.dtype}, expected "
                                 f"{(cap, *shape)} {dtype}")
        self.t = {k: v.clone().to(self.device) for k, v in tensors.items()}
        self.capacity = cap
