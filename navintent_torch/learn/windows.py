"""Training data for the value residual: windows of observed controls with their goal
marginalisation (hindsight goal candidates of training tracks, or the online filter's belief).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..inference.filter import FilterConfig
from ..model.dynamics import check_states

__all__ = ["ControlData", "hindsight_stops", "pool_goals", "control_windows", "filter_windows"]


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
        prev_controls: ``None`` or ``(B, T-1, 2)`` the previous control before each control
            (rad/s, m/s^2; NaN for none), the context of a habit prior ``p0(u | previous control)``
            (:func:`filter_windows` records the filter's own, which crosses window boundaries).
            ``None``: the previous control within the window (none at its first step); see
            :meth:`previous_controls`.
    """

    states: torch.Tensor
    controls: torch.Tensor
    mask: torch.Tensor
    goals: torch.Tensor
    goal_mask: torch.Tensor | None = None
    names: list | None = None
    log_w: torch.Tensor | None = None
    prev_controls: torch.Tensor | None = None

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
                raise ValueError(
                    f"log_w must be ({B}, {T - 1}, {g.shape[2]}, Nb, Ng), got {tuple(getattr(lw, 'shape', ()))}"
                )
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
        pc = self.prev_controls
        if pc is not None:
            if not isinstance(pc, torch.Tensor) or not pc.is_floating_point() or tuple(pc.shape) != (B, T - 1, 2):
                raise ValueError(
                    f"prev_controls must be a floating-point ({B}, {T - 1}, 2) tensor, got "
                    f"{tuple(getattr(pc, 'shape', ()))}"
                )
            if bool((pc == math.inf).any() | (pc == -math.inf).any()):
                raise ValueError("prev_controls contains inf (NaN marks 'no previous control')")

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

    def index(self, idx) -> ControlData:
        """The windows ``idx`` (a slice or index tensor)."""
        names = None
        if self.names is not None:
            sel = range(self.batch_size)[idx] if isinstance(idx, slice) else torch.as_tensor(idx).reshape(-1).tolist()
            names = [self.names[i] for i in sel]
        return ControlData(
            self.states[idx],
            self.controls[idx],
            self.mask[idx],
            self.goals[idx],
            self.goal_mask[idx],
            names,
            None if self.log_w is None else self.log_w[idx],
            None if self.prev_controls is None else self.prev_controls[idx],
        )

    def to(self, dtype=None, device=None) -> ControlData:
        """A copy with the floating-point tensors in ``dtype`` on ``device``."""

        def f(t):
            return None if t is None else t.to(dtype=dtype or t.dtype, device=device)

        return ControlData(
            f(self.states),
            f(self.controls),
            self.mask.to(device),
            f(self.goals),
            self.goal_mask.to(device),
            self.names,
            f(self.log_w),
            f(self.prev_controls),
        )

    def previous_controls(self) -> torch.Tensor:
        """``(B, T-1, 2)`` the previous control before each control (NaN for none): ``prev_controls``
        where given, else control ``t - 1`` of the window where it counts (none at the first step
        and after an invalid step)."""
        if self.prev_controls is not None:
            return self.prev_controls
        c = self.controls
        cm = self.control_mask
        prev = torch.full_like(c, math.nan)
        prev[:, 1:] = torch.where(cm[:, :-1, None], c[:, :-1], torch.full_like(c[:, :-1], math.nan))
        return prev

    def clean(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``states`` with invalid entries zeroed and ``controls`` with unused entries zeroed."""
        s = torch.where(self.mask[..., None], self.states, torch.zeros_like(self.states))
        c = torch.where(self.control_mask[..., None], self.controls, torch.zeros_like(self.controls))
        return s, c


def hindsight_stops(
    states: torch.Tensor, h: float, speed_threshold: float = 0.15, min_duration: float = 1.0, include_end: bool = True
) -> torch.Tensor:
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
    from ..baselines import WACA

    xy = WACA.fit_goals(poses[:, :2].double(), int(max_goals), seed=seed).to(poses.dtype)
    near = torch.cdist(poses[:, :2], xy).argmin(1)  # (N,)
    onehot = torch.nn.functional.one_hot(near, xy.shape[0]).to(poses.dtype)  # (N, K)
    c = onehot.t() @ torch.cos(poses[:, 2])
    s = onehot.t() @ torch.sin(poses[:, 2])
    return torch.cat([xy, torch.atan2(s, c)[:, None]], 1)


def control_windows(
    tracks: list,
    window: int = 25,
    goals: dict | torch.Tensor | None = None,
    truth: list | None = None,
    max_goals: int = 32,
    speed_threshold: float = 0.15,
    min_stop: float = 1.0,
    seed: int = 0,
) -> ControlData:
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
    from ..data import pad_tracks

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


def filter_windows(
    policy, tracks: list, window: int = 25, config: FilterConfig = FilterConfig(), seed: int = 0, progress: bool = False
) -> ControlData:
    """Per-step belief hypotheses: the online filter's goal particles and weights before each control.

    The filter (:func:`~navintent_torch.inference.filter.run_filter` with ``policy``, ``config`` and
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
        :class:`ControlData` with ``goals (B, T-1, G, 3)``, ``log_w (B, T-1, G, Nb, Ng)`` and
        ``prev_controls (B, T-1, 2)`` (the belief's last control, the habit prior's context).
    """
    from ..data import pad_tracks
    from ..inference.filter import run_filter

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
    last = torch.stack([b.last_control for b in run.beliefs[:-1]], 1)  # (B, T-1, 2): the habit's context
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
    wl = torch.full(
        (n, W - 1) + tuple(log_w.shape[2:]), -math.log(log_w[0, 0].numel()), dtype=log_w.dtype, device=device
    )
    wp = torch.full((n, W - 1, 2), math.nan, dtype=last.dtype, device=device)
    for i, (b, s0, e) in enumerate(rows):
        L = e - s0
        ws[i, :L] = s[b, s0:e]
        ws[i, L:] = s[b, e - 1]
        wm[i, :L] = True
        wc[i, : L - 1] = c[b, s0 : e - 1]
        wg[i, : L - 1] = goals[b, s0 : e - 1]
        wg[i, L - 1 :] = goals[b, e - 2]
        wl[i, : L - 1] = log_w[b, s0 : e - 1]
        wp[i, : L - 1] = last[b, s0 : e - 1]
    return ControlData(ws, wc, wm, wg, None, names, wl, wp)
