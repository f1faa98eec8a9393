"""From noisy position samples to Dubins-car tracks.

Three steps, each batched over tracks (loops run over time only):

1. :func:`kalman_rts_smooth` (:mod:`navintent_torch.data.kalman`, the Kalman front
   end's home): a Kalman filter and Rauch-Tung-Striebel smoother
   with a constant-acceleration model in ``x`` and ``y`` (continuous white-noise
   jerk), on irregular time stamps, with a per-sample observation mask (padding
   and "prediction only" times, e.g. the output grid, are unobserved samples).
   With ``causal=True`` it stops after the forward (Kalman filter) pass. The
   forward pass is :func:`kalman_gate_step` (predict, gate, update) for all
   tracks at once; its Mahalanobis innovation gate drops *ghosts* (a marker
   swap or an annotation slip: a sample far off the predicted path, after which
   the track goes on) so they reach neither the causal estimates nor the smoothed
   truth, and re-initialises a track after ``max_rejections`` consecutive
   outliers (a real jump). :func:`tracks_from_samples` gates by default
   (:class:`TrackConfig`: 99.99 % chi-square level, 0.2 m tolerance, re-start
   at the third outlier) and counts the ghosts in its stats.
2. :func:`heading_from_velocity`: heading ``theta = atan2(vy, vx)`` where the
   estimated speed exceeds a threshold; elsewhere (standing) the heading is
   undefined and is *held*: the last reliable heading, or for a leading standing
   part the first reliable heading (0 if the track never walks; in causal mode,
   which may not look ahead, the heading of the fastest step so far); its
   standard deviation is then ``pi / sqrt(3)`` (a uniform heading).
3. :func:`controls_from_states`: controls ``omega_k = wrap(theta_{k+1} -
   theta_k) / h``, ``a_k = (v_{k+1} - v_k) / h`` clipped to the model's bounds,
   computed by *tracking* so that the Euler dynamics reproduce the stored
   ``theta`` and ``v`` exactly: the stored heading/speed after a clipped step
   lag the observed ones and catch up at the bound.

:func:`tracks_from_samples` chains them on segments of samples, evaluating the
smoother directly on the fixed output grid ``t_0 + k h`` (grid times are
merged into the sample sequence as unobserved samples, so no interpolation).

Two modes (``TrackConfig.causal``, the loaders' ``causal`` argument):

* **smoothed** (``causal=False``, the default): every estimate uses all the
  samples of its segment, past and future (RTS smoother). Use it for ground
  truth: fitting, reference trajectories, the states a prediction is scored
  against.
* **causal** (``causal=True``): the estimate at grid time ``t`` uses only the
  samples at times ``<= t`` (forward Kalman filter; between samples, the
  prediction from the last filtered estimate). Use it for the *input* of an
  online predictor evaluated at ``t``, which must not see the future. Heading,
  its reliability and std, speed and controls are computed from the causal
  estimates (control ``k``, from ``t_k`` to ``t_{k+1}``, uses data up to
  ``t_{k+1}``). Segmentation, names, grid times and track lengths are the same
  in both modes (they depend only on the sample times), so a causal track pairs
  with the smoothed track of the same name (see
  :func:`navintent_torch.data.load_paired`). A grid time within 1 us of a
  sample is read off that sample, so "up to ``t``" holds to within 1 us.
  Start-up: at a track's first state one position is known, so the causal
  speed is 0 and the heading unreliable; the stored heading then turns to the
  walking direction at most ``OMEGA_MAX * h`` per step (a few steps of lag,
  reflected in ``heading_std``), and the errors shrink to their steady level
  after about 5 steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..model.dynamics import A_MAX, OMEGA_MAX, V_MAX, wrap_angle

# The Kalman front end's home is .kalman. Its names are re-exported here (those this module does
# not use itself too: SUSPECT_QUANTILE, KalmanState, GateStep, chi2_2_quantile, kalman_gate_step)
# so that every import from navintent_torch.data.smoothing keeps working.
from .kalman import (  # noqa: F401
    DEFAULT_ACCEL_STD,
    DEFAULT_MEAS_STD,
    GATE_MAX_REJECTIONS,
    GATE_QUANTILE,
    GATE_STD,
    SUSPECT_QUANTILE,
    GateStep,
    KalmanState,
    chi2_2_quantile,
    kalman_gate_step,
    kalman_rts_smooth,
)
from .tracks import Track

__all__ = [
    "kalman_rts_smooth",
    "heading_from_velocity",
    "controls_from_states",
    "TrackConfig",
    "tracks_from_samples",
    "tracks_from_files",
    "segment_durations",
    "UNRELIABLE_HEADING_STD",
    "DEFAULT_ACCEL_STD",
    "DEFAULT_MEAS_STD",
    "GATE_QUANTILE",
    "GATE_MAX_REJECTIONS",
    "GATE_STD",
    "chi2_2_quantile",
    "KalmanState",
    "GateStep",
    "kalman_gate_step",
]

UNRELIABLE_HEADING_STD = math.pi / math.sqrt(3.0)
"""Standard deviation (rad) of a heading uniform on the circle: used where the heading is unreliable."""

_SAME_TIME = 1e-6
"""Two times closer than this (s) are the same time (grid points on samples)."""


def heading_from_velocity(
    vel: torch.Tensor,
    mask: torch.Tensor | None = None,
    speed_threshold: float = 0.15,
    vel_var: torch.Tensor | None = None,
    causal: bool = False,
):
    """Heading from velocity, with the standing-still heading held.

    Where the speed ``|vel|`` exceeds ``speed_threshold`` (and ``mask``), the
    heading is reliable, ``theta = atan2(vy, vx)``, with std
    ``min(sigma_v / |vel|, pi/sqrt(3))`` (first-order, ``sigma_v`` the per-axis
    velocity std from ``vel_var``; 0 when ``vel_var`` is None). Elsewhere the
    heading is undefined: ``theta`` holds the last reliable heading of the
    track; before the first reliable step it is the first reliable heading; a
    track with none gets 0. Its std is ``pi/sqrt(3)``.

    With ``causal``, ``theta[:, k]`` depends on ``vel[:, :k+1]`` only: before
    the first reliable step (and on tracks that never get one) it is the raw
    heading ``atan2(vy, vx)`` of the fastest (masked) step so far instead of a
    later heading. After the first reliable step both modes agree.

    Args:
        vel: ``(B, T, 2)`` velocity (m/s).
        mask: ``(B, T)`` bool, True on real steps (padding never counts as reliable); None: all.
        speed_threshold: speed (m/s) above which the heading is reliable.
        vel_var: ``(B, T)`` per-axis velocity variance (m^2/s^2), or None.
        causal: never look ahead (see above).

    Returns:
        ``(theta (B, T) rad in [-pi, pi), reliable (B, T) bool, heading_std (B, T) rad)``.
    """
    if vel.dim() != 3 or vel.shape[-1] != 2:
        raise ValueError(f"vel must have shape (B, T, 2), got {tuple(vel.shape)}")
    B, T, _ = vel.shape
    speed = torch.linalg.vector_norm(vel, dim=-1)
    reliable = speed > speed_threshold
    if mask is not None:
        reliable = reliable & mask
    raw = wrap_angle(torch.atan2(vel[..., 1], vel[..., 0]))
    ar = torch.arange(T, device=vel.device).expand(B, T)
    last = torch.where(reliable, ar, torch.full_like(ar, -1)).cummax(dim=1).values
    if causal:
        live = speed if mask is None else torch.where(mask, speed, torch.full_like(speed, -1.0))
        fastest = torch.cummax(live, dim=1).indices  # fastest step so far
        theta = raw.gather(1, torch.where(last >= 0, last, fastest))
    else:
        first = reliable.to(torch.int8).argmax(1)  # 0 if none
        src = torch.where(last >= 0, last, first[:, None])
        theta = raw.gather(1, src)
        theta = torch.where(reliable.any(1, keepdim=True), theta, torch.zeros_like(theta))
    if vel_var is None:
        rel_std = torch.zeros_like(speed)
    else:
        rel_std = vel_var.clamp_min(0).sqrt() / speed.clamp_min(1e-12)
    std = torch.where(
        reliable, rel_std.clamp(max=UNRELIABLE_HEADING_STD), torch.full_like(speed, UNRELIABLE_HEADING_STD)
    )
    return theta, reliable, std


def controls_from_states(
    theta_obs: torch.Tensor,
    v_obs: torch.Tensor,
    h: float,
    omega_max: float = OMEGA_MAX,
    a_max: float = A_MAX,
    v_max: float = V_MAX,
):
    """Bounded controls that make the Euler dynamics track a heading/speed sequence.

    For ``k = 0..T-2`` (a loop over time, batched over tracks)::

        omega_k = clip(wrap(theta_obs[k+1] - theta[k]) / h, -omega_max, omega_max)
        a_k     = clip((v_obs[k+1] - v[k]) / h, -a_max, a_max)
        theta[k+1] = wrap(theta[k] + h omega_k);  v[k+1] = clip(v[k] + h a_k, 0, v_max)

    with ``theta[0] = theta_obs[0]``, ``v[0] = v_obs[0]``. Without clipping,
    ``theta = theta_obs`` and ``v = v_obs``; after a clipped step they lag and
    catch up at the bound. ``theta, v`` are then exactly what
    :func:`navintent_torch.model.dynamics.step` gives from the controls.

    Args:
        theta_obs: ``(B, T)`` target headings (rad).
        v_obs: ``(B, T)`` target speeds (m/s) in ``[0, v_max]``.
        h: time step (s).

    Returns:
        ``(theta (B, T), v (B, T), controls (B, T-1, 2), clipped (B, T-1, 2) bool)``;
        ``controls[..., 0]`` is omega (rad/s), ``[..., 1]`` is a (m/s^2);
        ``clipped`` marks the controls whose raw value exceeded the bound.
    """
    if theta_obs.dim() != 2 or v_obs.shape != theta_obs.shape:
        raise ValueError(
            f"theta_obs and v_obs must have the same shape (B, T), got {tuple(theta_obs.shape)}, {tuple(v_obs.shape)}"
        )
    if not h > 0:
        raise ValueError(f"h must be positive, got {h}")
    th, v = theta_obs[:, 0], v_obs[:, 0]
    thetas, vs, ctrls, clips = [th], [v], [], []
    for k in range(theta_obs.shape[1] - 1):
        w = wrap_angle(theta_obs[:, k + 1] - th) / h
        a = (v_obs[:, k + 1] - v) / h
        wc = w.clamp(-omega_max, omega_max)
        ac = a.clamp(-a_max, a_max)
        clips.append(torch.stack([w.abs() > omega_max, a.abs() > a_max], -1))
        ctrls.append(torch.stack([wc, ac], -1))
        th = wrap_angle(th + h * wc)
        v = (v + h * ac).clamp(0.0, v_max)
        thetas.append(th)
        vs.append(v)
    B = theta_obs.shape[0]
    if ctrls:
        controls, clipped = torch.stack(ctrls, 1), torch.stack(clips, 1)
    else:
        controls = theta_obs.new_zeros(B, 0, 2)
        clipped = torch.zeros(B, 0, 2, dtype=torch.bool, device=theta_obs.device)
    return torch.stack(thetas, 1), torch.stack(vs, 1), controls, clipped


@dataclass(frozen=True)
class TrackConfig:
    """How samples become tracks.

    Attributes:
        h: output time step (s).
        accel_std: smoother jerk noise (m/s^2 per sqrt(s)), see :func:`kalman_rts_smooth`.
        meas_std: smoother position noise (m).
        speed_threshold: smoothed speed (m/s) above which the heading is reliable.
        min_steps: shortest track kept (grid states); shorter segments are
            dropped and counted (``dropped_short``).
        causal: False (default): smoothed estimates from all samples (ground
            truth); True: forward-filtered estimates from the samples up to each
            grid time only (an online predictor's input). Segmentation, grid
            times and names do not depend on it (see the module docstring).
        gate_quantile: level of the innovation gate of the forward filter
            (:func:`kalman_gate_step`): a sample whose squared Mahalanobis
            innovation exceeds this quantile of the chi-square distribution with
            2 degrees of freedom is a ghost and is dropped, from the causal and
            the smoothed estimates alike (the gate is causal, so both modes drop
            the same samples); counted in ``stats["ghosts_gated"]``. Default
            :data:`GATE_QUANTILE` (0.9999, a squared distance of 18.4); None: no gate.
        gate_max_rejections: the ``gate_max_rejections``-th consecutive ghost of a
            track re-initialises the filter on it instead (counted in
            ``stats["gate_resets"]``), so a track that really jumped is not locked out.
        gate_std: position errors (m) the gate tolerates on top of the filter's
            innovation variance (:data:`GATE_STD`, 0.2 m).
    """

    h: float = 0.2
    accel_std: float = DEFAULT_ACCEL_STD
    meas_std: float = DEFAULT_MEAS_STD
    speed_threshold: float = 0.15
    min_steps: int = 2
    causal: bool = False
    gate_quantile: float | None = GATE_QUANTILE
    gate_max_rejections: int = GATE_MAX_REJECTIONS
    gate_std: float = GATE_STD

    def __post_init__(self):
        for k in ("h", "accel_std", "meas_std"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number, got {v!r}")
        if not (math.isfinite(self.speed_threshold) and self.speed_threshold >= 0):
            raise ValueError(f"speed_threshold must be >= 0, got {self.speed_threshold!r}")
        if int(self.min_steps) != self.min_steps or self.min_steps < 2:
            raise ValueError(f"min_steps must be an integer >= 2, got {self.min_steps!r}")
        if not isinstance(self.causal, bool):
            raise ValueError(f"causal must be a bool, got {self.causal!r}")
        if self.gate_quantile is not None:
            q = self.gate_quantile
            if isinstance(q, bool) or not isinstance(q, (int, float)) or not 0.0 < q < 1.0:
                raise ValueError(f"gate_quantile must lie in (0, 1) (or be None: no gate), got {q!r}")
        r = self.gate_max_rejections
        if isinstance(r, bool) or not isinstance(r, int) or r < 1:
            raise ValueError(f"gate_max_rejections must be an integer >= 1, got {r!r}")
        g = self.gate_std
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not (0 <= g < math.inf):
            raise ValueError(f"gate_std must be a finite number >= 0 (m), got {g!r}")


def _pack(seg: torch.Tensor, n_seg: int, *values: torch.Tensor, fill=0.0):
    """Scatter rows sorted by segment ``seg (N,)`` into padded ``(n_seg, L, ...)``
    tensors; returns ``(mask (n_seg, L), padded values...)``."""
    counts = torch.bincount(seg, minlength=n_seg)
    L = int(counts.max()) if n_seg else 0
    start = torch.cumsum(counts, 0) - counts
    pos = torch.arange(seg.numel(), device=seg.device) - start[seg]
    mask = torch.zeros(n_seg, L, dtype=torch.bool, device=seg.device)
    mask[seg, pos] = True
    outs = []
    for v in values:
        o = torch.full((n_seg, L, *v.shape[1:]), fill, dtype=v.dtype, device=v.device)
        o[seg, pos] = v
        outs.append(o)
    return (mask, *outs)


def _measured_at_grid(t_abs, xy, accepted, t0, n_grid, gtime, gvel, h: float) -> torch.Tensor:
    """``(S, G, 2)`` each grid step's measured position (m): the latest accepted sample after the
    step before (within 1 us) and up to the step (within 1 us), moved to the step's time by the
    estimate's velocity ``gvel (S, G, 2)`` (m/s; not moved within 1 us); NaN where none.

    ``t_abs``, ``xy``, ``accepted``: ``(S, L)`` sample times (s), ``(S, L, 2)`` positions, bool
    (packed by segment, increasing in time); ``t0 (S,)`` and ``n_grid (S,)``: the grids' first
    times and lengths; ``gtime (S, G)`` the grid times."""
    S, L = accepted.shape
    G = gtime.shape[1]
    dev = t_abs.device
    k = (
        torch.ceil((t_abs - t0[:, None] - _SAME_TIME) / h).clamp(min=0).to(torch.int64)
    )  # the step each sample counts for
    use = accepted & (k < n_grid[:, None])
    b = torch.arange(S, device=dev)[:, None].expand(S, L)
    l_idx = torch.arange(L, device=dev)[None, :].expand(S, L)
    best = torch.full((S * G,), -1, dtype=torch.int64, device=dev)
    best.scatter_reduce_(0, (b * G + k)[use], l_idx[use], reduce="amax", include_self=True)
    best = best.view(S, G)
    has = best >= 0
    bl = best.clamp(min=0)
    sx = xy.gather(1, bl[..., None].expand(S, G, 2))
    dt = gtime - t_abs.gather(1, bl)
    dt = torch.where(dt.abs() < _SAME_TIME, torch.zeros_like(dt), dt)
    moved = sx + dt[..., None] * gvel
    return torch.where(has[..., None], moved, torch.full_like(moved, math.nan))


def tracks_from_samples(
    seg: torch.Tensor,
    times: torch.Tensor,
    xy: torch.Tensor,
    names: list[str],
    settings: TrackConfig,
    source: str,
    recording: str | list[str] = "",
    progress: bool = False,
):
    """Smooth segments of position samples and resample them as :class:`Track`.

    Each segment ``s`` gives the grid ``t_s0 + k h``, ``k = 0..floor((t_s1 -
    t_s0) / h)`` (``t_s0, t_s1`` its first and last sample times; the tail
    shorter than ``h`` is dropped). Smoothed (``settings.causal``: forward-filtered)
    positions and velocities at the grid times come from
    :func:`kalman_rts_smooth` over the segment's samples (a grid time that
    falls on a sample, within 1 us, is read off that sample; the others are
    inserted as unobserved samples); then :func:`heading_from_velocity`, speed
    clipping to ``[0, V_MAX]`` and :func:`controls_from_states`. The grid, the
    kept segments and their order do not depend on ``settings.causal``. Each
    track's ``meta["estimate"]`` is ``"causal"`` or ``"smoothed"``, and its ``measured``
    the raw position at each step (:class:`Track`; :func:`_measured_at_grid`, the estimate's
    velocity moving an off-grid sample to the step, the online predictor's rule).

    Args:
        seg: ``(N,)`` int64 segment index in ``0..S-1``, rows sorted by segment
            then time (every index present).
        times: ``(N,)`` float64 sample times (s), strictly increasing within a segment.
        xy: ``(N, 2)`` float64 positions (m).
        names: ``S`` track names.
        settings: :class:`TrackConfig`.
        source: data set name for the tracks.
        recording: recording name (one for all, or one per segment).
        progress: show the smoother's progress bar.

    Returns:
        ``(tracks, stats)``: the kept tracks in segment order and a dict with
        ``segments``, ``dropped_short``, ``steps``, ``samples``, ``clip_counts``
        (``omega``, ``a``, ``v``), ``position_residual_rms``/``_max`` (m, the
        Euler dynamics' position error against the smoothed positions),
        ``reliable_fraction``, ``causal``, ``ghosts_gated`` (samples dropped by
        the innovation gate, from the causal and the smoothed estimates),
        ``gate_resets`` (re-starts after ``settings.gate_max_rejections``
        consecutive outliers), ``gate_released`` (samples held back before a
        re-start, then used) and ``gate_quantile``; each track's ``meta`` has its
        own ``ghosts_gated``, ``gate_resets`` and ``gate_released``.
    """
    S = len(names)
    recs = [recording] * S if isinstance(recording, str) else list(recording)
    h = float(settings.h)
    dev = times.device
    f64 = torch.float64
    empty_stats = dict(
        segments=0,
        dropped_short=0,
        steps=0,
        samples=0,
        clip_counts={"omega": 0, "a": 0, "v": 0},
        position_residual_rms=0.0,
        position_residual_max=0.0,
        reliable_fraction=0.0,
        causal=settings.causal,
        ghosts_gated=0,
        gate_resets=0,
        gate_released=0,
        gate_quantile=settings.gate_quantile,
    )
    if S == 0:
        return [], empty_stats
    if seg.dim() != 1 or times.shape != seg.shape or tuple(xy.shape) != (seg.numel(), 2):
        raise ValueError(
            f"tracks_from_samples: need seg (N,), times (N,), xy (N, 2), got {tuple(seg.shape)}, "
            f"{tuple(times.shape)}, {tuple(xy.shape)}"
        )
    if not (torch.isfinite(times).all() and torch.isfinite(xy).all()):
        raise ValueError("tracks_from_samples: times or positions contain NaN or inf")
    if seg.numel() > 1:
        same = seg[1:] == seg[:-1]
        if (seg[1:] < seg[:-1]).any() or (same & (torch.diff(times) <= 0)).any():
            raise ValueError(
                "tracks_from_samples: rows must be sorted by segment, with strictly increasing times within a segment"
            )
    counts = torch.bincount(seg, minlength=S)
    if counts.numel() != S or (counts == 0).any():
        raise ValueError("tracks_from_samples: every segment index 0..S-1 needs samples")
    end = torch.cumsum(counts, 0) - 1
    start = end - counts + 1
    t0, t1 = times[start], times[end]
    n_grid = torch.floor((t1 - t0) / h + 1e-9).to(torch.int64) + 1
    keep = n_grid >= settings.min_steps
    dropped = int((~keep).sum())
    if not keep.any():
        st = dict(empty_stats)
        st["dropped_short"] = dropped
        return [], st
    # renumber the kept segments
    new_id = torch.cumsum(keep.to(torch.int64), 0) - 1
    row_keep = keep[seg]
    seg_k = new_id[seg[row_keep]]
    t_k, xy_k = times[row_keep].to(f64), xy[row_keep].to(f64)
    kept_idx = keep.nonzero().squeeze(1)
    S2 = int(kept_idx.numel())
    t0k, ng = t0[kept_idx].to(f64), n_grid[kept_idx]
    t_ref = t0k.min()
    # grid times: a grid time within _SAME_TIME of a sample of its segment is
    # read off that sample; the others are added as unobserved samples
    g_seg = torch.repeat_interleave(torch.arange(S2, device=dev), ng)
    g_start = torch.cumsum(ng, 0) - ng
    g_k = torch.arange(g_seg.numel(), device=dev) - g_start[g_seg]
    span = float((t1[kept_idx].to(f64) - t0k).max()) + 10.0 * h + 1.0
    key_m = seg_k.to(f64) * span + (t_k - t0k[seg_k])  # sorted (rows sorted by segment, then time)
    key_g = g_seg.to(f64) * span + h * g_k.to(f64)
    j = (
        torch.searchsorted(key_m, key_g).clamp(1, key_m.numel() - 1)
        if key_m.numel() > 1
        else torch.zeros_like(key_g, dtype=torch.int64)
    )
    cand = torch.stack([j - 1, j], 1).clamp(0, key_m.numel() - 1)  # (Ng, 2)
    err = (key_m[cand] - key_g[:, None]).abs()
    best = cand.gather(1, err.argmin(1, keepdim=True)).squeeze(1)
    hit = (err.min(1).values < _SAME_TIME) & (seg_k[best] == g_seg)
    m_gk = torch.full_like(seg_k, -1)
    m_gk[best[hit]] = g_k[hit]
    miss = ~hit
    g_seg_u, g_k_u = g_seg[miss], g_k[miss]
    g_t = t0k[g_seg_u] + h * g_k_u.to(f64)
    all_seg = torch.cat([seg_k, g_seg_u])
    all_t = torch.cat([t_k, g_t]) - t_ref
    all_obs = torch.cat([torch.ones_like(seg_k, dtype=torch.bool), torch.zeros_like(g_seg_u, dtype=torch.bool)])
    all_xy = torch.cat([xy_k, torch.zeros(g_seg_u.numel(), 2, dtype=f64, device=dev)])
    all_gk = torch.cat([m_gk, g_k_u])
    order = torch.argsort(all_t, stable=True)
    order = order[torch.argsort(all_seg[order], stable=True)]
    valid, T_p, XY_p, OBS_p, GK_p = _pack(
        all_seg[order], S2, all_t[order], all_xy[order], all_obs[order].to(f64), all_gk[order].to(f64), fill=-1.0
    )
    # pad times with each row's last time (zero-length steps)
    row_last = torch.where(valid, T_p, torch.full_like(T_p, -math.inf)).max(1).values
    T_p = torch.where(valid, T_p, row_last[:, None])
    obs = (OBS_p > 0.5) & valid
    pos, vel, _, cov, gate = kalman_rts_smooth(
        T_p,
        XY_p,
        obs,
        settings.accel_std,
        settings.meas_std,
        return_cov=True,
        progress=progress,
        causal=settings.causal,
        gate_quantile=settings.gate_quantile,
        max_rejections=settings.gate_max_rejections,
        gate_std=settings.gate_std,
        return_gate=True,
    )
    n_ghosts = (gate["gated"] & obs).sum(1)  # (S2,) samples dropped by the gate, per track
    n_resets = (gate["reset"] & obs).sum(1)
    n_released = (gate["released"] & obs).sum(1)
    # pick the grid samples: (S2, G) with G = max grid length
    is_grid = valid & (GK_p >= 0)
    b_idx, l_idx = is_grid.nonzero(as_tuple=True)
    k_idx = GK_p[b_idx, l_idx].to(torch.int64)
    G = int(ng.max())
    gmask = torch.arange(G, device=dev)[None, :] < ng[:, None]
    gpos = torch.zeros(S2, G, 2, dtype=f64, device=dev)
    gvel = torch.zeros(S2, G, 2, dtype=f64, device=dev)
    gvar = torch.zeros(S2, G, dtype=f64, device=dev)
    gpos[b_idx, k_idx] = pos[b_idx, l_idx]
    gvel[b_idx, k_idx] = vel[b_idx, l_idx]
    gvar[b_idx, k_idx] = cov[b_idx, l_idx, 1, 1]
    gtime = t0k[:, None] + h * torch.arange(G, device=dev, dtype=f64)[None, :]
    mvel = gvel  # the load's own estimate: the causal filter's in a causal load (the online predictor's)
    # the samples the gate let through as they came (not those a later reset released or a later
    # retraction turned into ghosts): what a streaming tracker holds at each step
    measured = _measured_at_grid(T_p + t_ref, XY_p, obs & gate["accepted_on_arrival"], t0k, ng, gtime, mvel, h)

    theta_obs, reliable, hstd = heading_from_velocity(
        gvel, gmask, settings.speed_threshold, gvar, causal=settings.causal
    )
    speed = torch.linalg.vector_norm(gvel, dim=-1)
    v_clipped = (speed > V_MAX) & gmask
    v_obs = speed.clamp(0.0, V_MAX)
    theta, v, controls, c_clipped = controls_from_states(theta_obs, v_obs, h)
    c_clipped = c_clipped & gmask[:, 1:, None]
    lag = wrap_angle(theta - theta_obs).abs()
    hstd = torch.sqrt(hstd**2 + lag**2).clamp(max=UNRELIABLE_HEADING_STD)
    hstd = torch.where(reliable, hstd, torch.full_like(hstd, UNRELIABLE_HEADING_STD))
    states = torch.cat([gpos, theta[..., None], v[..., None]], -1)
    # Euler position residual
    pred = gpos[:, :-1] + h * v[:, :-1, None] * torch.stack([torch.cos(theta[:, :-1]), torch.sin(theta[:, :-1])], -1)
    res = torch.linalg.vector_norm(gpos[:, 1:] - pred, dim=-1) * gmask[:, 1:]
    n_res = (ng - 1).clamp_min(1).to(f64)
    res_rms = torch.sqrt((res**2).sum(1) / n_res)
    res_max = res.max(1).values
    n_samples = torch.bincount(seg_k, minlength=S2)
    lag_max = (lag * gmask).max(1).values

    tracks = []
    for j in range(S2):  # build the containers (no numerics here)
        T = int(ng[j])
        i = int(kept_idx[j])
        cc, sc = c_clipped[j, : T - 1], v_clipped[j, :T]
        tracks.append(
            Track(
                states=states[j, :T].clone(),
                controls=controls[j, : T - 1].clone(),
                times=gtime[j, :T].clone(),
                h=h,
                heading_reliable=reliable[j, :T].clone(),
                heading_std=hstd[j, :T].clone(),
                name=names[i],
                source=source,
                clip_counts={"omega": int(cc[:, 0].sum()), "a": int(cc[:, 1].sum()), "v": int(sc.sum())},
                recording=recs[i],
                control_clipped=cc.clone(),
                speed_clipped=sc.clone(),
                measured=measured[j, :T].clone(),
                meta={
                    "samples": int(n_samples[j]),
                    "position_residual_rms": float(res_rms[j]),
                    "position_residual_max": float(res_max[j]),
                    "heading_lag_max": float(lag_max[j]),
                    "t_first_sample": float(t0k[j]),
                    "t_last_sample": float(t1[i]),
                    "ghosts_gated": int(n_ghosts[j]),
                    "gate_resets": int(n_resets[j]),
                    "gate_released": int(n_released[j]),
                    "estimate": "causal" if settings.causal else "smoothed",
                },
            )
        )
    n_steps = int(ng.sum())
    tot_res = float(torch.sqrt((res**2).sum() / max(n_steps - S2, 1)))
    stats = dict(
        segments=S2,
        dropped_short=dropped,
        steps=n_steps,
        samples=int(seg_k.numel()),
        clip_counts={
            "omega": int(c_clipped[..., 0].sum()),
            "a": int(c_clipped[..., 1].sum()),
            "v": int(v_clipped.sum()),
        },
        position_residual_rms=tot_res,
        position_residual_max=float(res.max()),
        reliable_fraction=float(reliable.sum()) / n_steps,
        causal=settings.causal,
        ghosts_gated=int(n_ghosts.sum()),
        gate_resets=int(n_resets.sum()),
        gate_released=int(n_released.sum()),
        gate_quantile=settings.gate_quantile,
    )
    return tracks, stats


def segment_durations(seg: np.ndarray, times: np.ndarray, n_seg: int) -> np.ndarray:
    """``(n_seg,)`` time (s) from the first to the last sample of each segment.

    Args:
        seg: ``(N,)`` segment indices ``0..n_seg-1``, sorted (every index present).
        times: ``(N,)`` sample times (s), increasing within a segment.
        n_seg: the number of segments.
    """
    ids = np.arange(n_seg)
    first = np.searchsorted(seg, ids, side="left")
    last = np.searchsorted(seg, ids, side="right") - 1
    return times[last] - times[first]


def tracks_from_files(parsed: list, names: list[list[str]], settings: TrackConfig, source: str, progress: bool = False):
    """:func:`tracks_from_samples` over the samples of several files, the recording of each
    track being its file's name.

    Args:
        parsed: ``(path, d)`` pairs, ``d`` with ``"seg" (n,)`` segment indices from 0 (sorted),
            ``"times" (n,)`` (s) and ``"xy" (n, 2)`` (m) numpy arrays.
        names: for each file, the names of its segments (one per segment index).
        settings, source, progress: as for :func:`tracks_from_samples`.

    Returns:
        ``(tracks, stats)`` of :func:`tracks_from_samples`.
    """
    segs, recs, offset = [], [], 0
    for (f, d), nm in zip(parsed, names):
        segs.append(d["seg"] + offset)
        recs += [f.name] * len(nm)
        offset += len(nm)
    return tracks_from_samples(
        torch.from_numpy(np.concatenate(segs)),
        torch.from_numpy(np.concatenate([d["times"] for _, d in parsed])),
        torch.from_numpy(np.concatenate([d["xy"] for _, d in parsed])),
        [n for nm in names for n in nm],
        settings,
        source,
        recs,
        progress=progress,
    )
