"""The streaming front end: per-person causal Kalman filters on detections at irregular times,
resampled onto the model's step, with heading, speed and controls exactly as the loaders make them.

:class:`StreamingTracker` keeps ``C`` slots (one person each) in batched float64 tensors and
does, one detection or one model step at a time, what
:func:`~navintent_torch.data.smoothing.tracks_from_samples` does to a whole segment in causal
mode (``TrackConfig(causal=True)``):

* the Kalman filter is the loaders' own, one step at a time
  (:class:`~navintent_torch.data.kalman.KalmanState`,
  :func:`~navintent_torch.data.kalman.kalman_gate_step`: constant acceleration, white jerk
  ``accel_std``, position noise ``meas_std`` or the detection's own ``xy_std``), with its
  Mahalanobis innovation gate: a ghost detection is held back (the state coasts), a run of
  ``gate_max_rejections`` outliers re-starts the filter, a suspect accepted just before an outlier
  that agrees with the earlier track is retracted;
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
from dataclasses import dataclass, fields

import torch

from ..data.kalman import GATE_MAX_REJECTIONS, GATE_QUANTILE, GATE_STD, KalmanState, chi2_2_quantile, kalman_gate_step
from ..data.smoothing import UNRELIABLE_HEADING_STD, controls_from_states, heading_from_velocity
from ..model.dynamics import V_MAX, wrap_angle

__all__ = ["TrackerConfig", "StreamingTracker", "SAME_TIME"]

SAME_TIME = 1e-6
"""Two times closer than this (s) are the same time: a model step within 1 us of a detection
reads the state off the detection (as the loaders do)."""

_F64 = torch.float64


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of the streaming front end (the loaders' :class:`~navintent_torch.data.smoothing.TrackConfig`).

    Attributes:
        h: the model's step (s).
        accel_std: jerk noise of the Kalman filter (m/s^2 per sqrt(s)).
        meas_std: position noise (m) of a detection without its own ``xy_std``.
        speed_threshold: speed (m/s) above which the velocity gives the heading.
        detected_heading_std: standard deviation (rad) of a detected heading.
        gate_quantile, gate_max_rejections, gate_std: the innovation gate (see
            :class:`~navintent_torch.data.smoothing.TrackConfig`; ``gate_quantile`` None: no gate).
    """

    h: float = 0.2
    accel_std: float = 1.0
    meas_std: float = 0.05
    speed_threshold: float = 0.15
    detected_heading_std: float = 0.3
    gate_quantile: float | None = GATE_QUANTILE
    gate_max_rejections: int = GATE_MAX_REJECTIONS
    gate_std: float = GATE_STD

    def __post_init__(self):
        for k in ("h", "accel_std", "meas_std", "detected_heading_std"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number, got {v!r}")
        if not (math.isfinite(self.speed_threshold) and self.speed_threshold >= 0):
            raise ValueError(f"speed_threshold must be >= 0, got {self.speed_threshold!r}")
        if self.gate_quantile is not None:
            chi2_2_quantile(self.gate_quantile)  # raises outside (0, 1)
        r = self.gate_max_rejections
        if isinstance(r, bool) or not isinstance(r, int) or r < 1:
            raise ValueError(f"gate_max_rejections must be an integer >= 1, got {r!r}")
        if isinstance(self.gate_std, bool) or not (
            isinstance(self.gate_std, (int, float)) and math.isfinite(self.gate_std) and self.gate_std >= 0
        ):
            raise ValueError(f"gate_std must be a finite number >= 0 (m), got {self.gate_std!r}")


_OWN_FIELDS = {  # name: (trailing shape, dtype, fill); the KalmanState's fields come as "kf_<name>"
    "t_kf": ((), _F64, 0.0),  # time (s) of the Kalman state
    "mem_vel": ((2,), _F64, 0.0),  # velocity the heading is held from
    "has_mem": ((), torch.bool, False),  # a previous step exists (mem_vel is meaningful)
    "has_reliable": ((), torch.bool, False),  # some step so far had a reliable heading
    "det_heading": ((), _F64, math.nan),  # detected heading since the last step (NaN: none)
    "state": ((4,), _F64, 0.0),  # state at the last step (x, y, theta, v)
    "prev_state": ((4,), _F64, 0.0),  # state at the step before
    "heading_std": ((), _F64, UNRELIABLE_HEADING_STD),
    "prev_heading_std": ((), _F64, UNRELIABLE_HEADING_STD),  # at prev_state
    "control": ((2,), _F64, 0.0),  # control from prev_state to state (omega, a)
    "steps": ((), torch.int64, 0),  # states made so far
}


def _kalman_fields(max_rejections: int) -> dict:
    """``{"kf_<name>": (trailing shape, dtype, fill)}`` of the tensor fields of a
    :class:`~navintent_torch.data.kalman.KalmanState` with room for ``max_rejections - 1``
    held-back detections."""
    proto = KalmanState.start(torch.zeros(1, 2, dtype=_F64), max_rejections)
    out = {}
    for f in fields(KalmanState):
        v = getattr(proto, f.name)
        if isinstance(v, torch.Tensor):
            out["kf_" + f.name] = (tuple(v.shape[1:]), v.dtype, False if v.dtype == torch.bool else 0)
    return out


class StreamingTracker:
    """Batched per-person causal front end over ``capacity`` slots (see the module docstring).

    All tensors are float64 (the loaders' precision) on ``device``. Rows are addressed by slot
    indices ``rows (n,)`` int64; the caller (the predictor) decides which slots are in use.

    Args:
        settings: :class:`TrackerConfig`.
        capacity: number of slots.
        device: torch device.
    """

    def __init__(self, settings: TrackerConfig, capacity: int, device=None):
        if not isinstance(settings, TrackerConfig):
            raise TypeError(f"settings must be a TrackerConfig, got {type(settings).__name__}")
        self.settings = settings
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self._fields = {**_kalman_fields(settings.gate_max_rejections), **_OWN_FIELDS}
        self._kf_names = [k[3:] for k in self._fields if k.startswith("kf_")]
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
        for name, (shape, dtype, fill) in self._fields.items():
            t = torch.full((capacity, *shape), fill, dtype=dtype, device=self.device)
            if keep.numel() and name in self.t:
                t[: keep.numel()] = self.t[name][keep.to(self.device)]
            new[name] = t
        self.t = new
        self.capacity = int(capacity)

    def _put(self, rows: torch.Tensor, **values) -> None:
        for name, v in values.items():
            self.t[name] = self.t[name].index_put((rows,), v.to(self.t[name].dtype))

    def _kalman(self, rows: torch.Tensor) -> KalmanState:
        """The :class:`~navintent_torch.data.kalman.KalmanState` of the people in ``rows``."""
        return KalmanState(**{n: self.t["kf_" + n][rows] for n in self._kf_names}, quiet=None)

    def _put_kalman(self, rows: torch.Tensor, st: KalmanState) -> None:
        self._put(rows, **{"kf_" + n: getattr(st, n) for n in self._kf_names})

    def _gate_steps(self, rows, st: KalmanState, xy, observed, dt, meas_std: torch.Tensor) -> dict:
        """:func:`~navintent_torch.data.kalman.kalman_gate_step` for ``rows`` (one call per distinct
        position noise ``meas_std (n,)``, usually one); stores the new states. Returns ``(n,)`` bool
        ``gated``, ``reset``, ``retracted``."""
        s = self.settings
        n = rows.numel()
        out = {k: torch.zeros(n, dtype=torch.bool, device=self.device) for k in ("gated", "reset", "retracted")}
        for sd in torch.unique(meas_std).tolist():
            sel = (meas_std == sd).nonzero().squeeze(1)
            whole = sel.numel() == n
            sub = st if whole else KalmanState(**{k: getattr(st, k)[sel] for k in self._kf_names}, quiet=None)
            new, step = kalman_gate_step(
                sub,
                xy if whole else xy[sel],
                observed if whole else observed[sel],
                dt if whole else dt[sel],
                s.accel_std,
                float(sd),
                s.gate_quantile,
                s.gate_max_rejections,
                s.gate_std,
            )
            self._put_kalman(rows[sel], new)
            for k in out:
                out[k][sel] = getattr(step, k)
        return out

    # -- detections ------------------------------------------------------------------------
    def start(self, rows: torch.Tensor, t: float, xy: torch.Tensor, std: torch.Tensor, heading: torch.Tensor) -> dict:
        """New people in ``rows (n,)`` first detected at time ``t`` (s) at ``xy (n, 2)`` (m), position
        standard deviation ``std (n,)`` (m), detected heading ``heading (n,)`` (rad, NaN: none): the prior
        and the first step (``dt = 0``), as at a track's first sample. Returns the gate's flags."""
        n = rows.numel()
        if n == 0:
            return {}
        fresh = {
            name: torch.full((n, *shape), fill, dtype=dtype, device=self.device)
            for name, (shape, dtype, fill) in _OWN_FIELDS.items()
        }
        fresh.update(t_kf=torch.full((n,), float(t), dtype=_F64, device=self.device), det_heading=heading)
        self._put(rows, **fresh)
        st = KalmanState.start(xy, self.settings.gate_max_rejections)
        return self._gate_steps(
            rows,
            st,
            xy,
            torch.ones(n, dtype=torch.bool, device=self.device),
            torch.zeros(n, dtype=_F64, device=self.device),
            std,
        )

    def measure(self, rows: torch.Tensor, t: float, xy: torch.Tensor, std: torch.Tensor, heading: torch.Tensor) -> dict:
        """Detections at time ``t`` (s, not before any row's last estimate) of the people in ``rows``:
        one gated Kalman step each (predict to ``t``, gate ``xy (n, 2)`` with position standard
        deviations ``std (n,)`` (m), update). Returns the gate's flags (``gated``: held back as a possible ghost)."""
        n = rows.numel()
        if n == 0:
            return {}
        dt = float(t) - self.t["t_kf"][rows]
        flags = self._gate_steps(
            rows, self._kalman(rows), xy, torch.ones(n, dtype=torch.bool, device=self.device), dt, std
        )
        old = self.t["det_heading"][rows]
        self._put(
            rows,
            t_kf=torch.full((n,), float(t), dtype=_F64, device=self.device),
            det_heading=torch.where(torch.isfinite(heading), heading, old),
        )
        return flags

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
        # the estimate at T: read off a detection within 1 us, else the prediction (an unobserved
        # step of the filter, which becomes the state, as the loaders insert the grid times)
        dt = float(T) - self.t["t_kf"][rows]
        hit = dt.abs() < SAME_TIME
        coast = rows[~hit]
        if coast.numel():
            m = coast.numel()
            self._gate_steps(
                coast,
                self._kalman(coast),
                torch.zeros(m, 2, dtype=_F64, device=self.device),
                torch.zeros(m, dtype=torch.bool, device=self.device),
                dt[~hit],
                torch.full((m,), s.meas_std, dtype=_F64, device=self.device),
            )
            self._put(coast, t_kf=torch.full((m,), float(T), dtype=_F64, device=self.device))
        g = {name: self.t[name][rows] for name in self._fields}
        x, P = g["kf_x"], g["kf_P"]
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
        hstd = torch.sqrt(hstd**2 + lag**2).clamp(max=UNRELIABLE_HEADING_STD)
        hstd = torch.where(reliable, hstd, torch.full_like(hstd, UNRELIABLE_HEADING_STD))
        state = torch.cat([pos, theta[:, None], v[:, None]], -1)
        self._put(
            rows,
            mem_vel=mem_vel,
            has_mem=torch.ones_like(hit),
            has_reliable=has_reliable,
            det_heading=torch.full_like(det, math.nan),
            state=state,
            prev_state=torch.where(first[:, None], state, prev),
            heading_std=hstd,
            prev_heading_std=torch.where(first, hstd, g["heading_std"]),
            control=control,
            steps=g["steps"] + 1,
        )
        return {"first": first, "omega_clipped": clipped[:, 0], "a_clipped": clipped[:, 1], "v_clipped": v_clipped}

    # -- persistence -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The slots' tensors (clones) and the capacity."""
        return {"capacity": self.capacity, "tensors": {k: v.clone() for k, v in self.t.items()}}

    def load_state_dict(self, sd: dict) -> None:
        """Restore :meth:`state_dict` (checked: every field, with the right shape and dtype)."""
        cap = int(sd["capacity"])
        tensors = sd["tensors"]
        if set(tensors) != set(self._fields):
            raise ValueError(f"tracker state has fields {sorted(tensors)}, expected {sorted(self._fields)}")
        for name, (shape, dtype, _) in self._fields.items():
            t = tensors[name]
            if tuple(t.shape) != (cap, *shape) or t.dtype != dtype:
                raise ValueError(
                    f"tracker state {name!r} is {tuple(t.shape)} {t.dtype}, expected {(cap, *shape)} {dtype}"
                )
        self.t = {k: v.clone().to(self.device) for k, v in tensors.items()}
        self.capacity = cap
