"""The Kalman front end: a constant-acceleration Kalman filter with a ghost gate, and the RTS smoother.

Per axis (``x`` and ``y`` independent, the same noise) the state is (position, velocity,
acceleration) driven by continuous white jerk, observed in position, on
irregular time stamps, batched over tracks or people (loops run over time only).

* :func:`kalman_gate_step`: one causal step (predict, gate, update) for ``B`` people at once, on a
  :class:`KalmanState`; it reports what it did in a :class:`GateStep`. Its Mahalanobis innovation
  gate (:func:`chi2_2_quantile`, :data:`GATE_QUANTILE`, :data:`GATE_STD`) holds back *ghosts* (a
  marker swap or an annotation slip: a sample far off the predicted path, after which the track
  goes on) and re-starts a track after :data:`GATE_MAX_REJECTIONS` consecutive outliers (a real
  jump). Streaming front ends (:mod:`navintent_torch.online.tracker`) call it one detection at a
  time.
* :func:`kalman_rts_smooth`: the filter and Rauch-Tung-Striebel smoother over whole tracks, with a
  per-sample observation mask (padding and "prediction only" times, e.g. the output grid, are
  unobserved samples); with ``causal=True`` it stops after the forward (Kalman filter) pass, which
  is :func:`kalman_gate_step`'s when a gate is set, so the causal estimates and the smoothed truth
  drop the same ghosts.

The tracks themselves (heading, controls, the output grid) are made from these estimates by
:mod:`navintent_torch.data.smoothing`.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import torch

from ..utils.progress import progress_bar

__all__ = [
    "kalman_rts_smooth",
    "kalman_gate_step",
    "KalmanState",
    "GateStep",
    "chi2_2_quantile",
    "DEFAULT_ACCEL_STD",
    "DEFAULT_MEAS_STD",
    "GATE_QUANTILE",
    "GATE_MAX_REJECTIONS",
    "GATE_STD",
    "SUSPECT_QUANTILE",
]

DEFAULT_ACCEL_STD = 1.0
"""Default jerk noise of :func:`kalman_rts_smooth` (m/s^2 per sqrt(s)): the
acceleration drifts by about 1 m/s^2 in one second, the scale of walking
starts, stops and turns."""

DEFAULT_MEAS_STD = 0.01
"""Default position noise of :func:`kalman_rts_smooth` (m)."""

_INIT_STD = (1.0, 2.0, 2.0)
"""Prior standard deviations of (position [m], velocity [m/s], acceleration
[m/s^2]) at a track's first time; the prior position mean is the first
observed position, velocity and acceleration start at 0. Wide enough that the
data decide."""


def _ca_matrices(dt: torch.Tensor, q: float):
    """Transition ``F (..., 3, 3)`` and process noise ``Q (..., 3, 3)`` of the
    constant-acceleration model over steps ``dt (...)`` (s), white jerk of
    spectral density ``q`` (m^2/s^5), for one axis with state (p, v, a)."""
    one, zero = torch.ones_like(dt), torch.zeros_like(dt)
    d2, d3, d4, d5 = dt**2, dt**3, dt**4, dt**5
    F = torch.stack(
        [torch.stack([one, dt, d2 / 2], -1), torch.stack([zero, one, dt], -1), torch.stack([zero, zero, one], -1)], -2
    )
    Q = q * torch.stack(
        [
            torch.stack([d5 / 20, d4 / 8, d3 / 6], -1),
            torch.stack([d4 / 8, d3 / 3, d2 / 2], -1),
            torch.stack([d3 / 6, d2 / 2, dt], -1),
        ],
        -2,
    )
    return F, Q


GATE_QUANTILE = 0.9999
"""Default level of the innovation gate (:data:`TrackConfig.gate_quantile`): a position
measurement whose squared Mahalanobis innovation exceeds the 99.99 % quantile of the chi-square
distribution with 2 degrees of freedom (18.42) is a ghost."""

GATE_STD = 0.2
"""Default :data:`TrackConfig.gate_std` (m): position errors the gate tolerates on top of the
filter's own innovation variance, ``d2 = |z - p|^2 / (P[0, 0] + meas_std^2 + gate_std^2)``. Without
it the 99.99 % gate also drops samples of ``biwi_eth.txt`` that lie on the path with uneven
spacing (annotation slips of 0.5-0.8 m along the path, one of them the first step of a person who
starts walking); with it a sample must lie about 0.9 m (SFU-Store-Nav) or 1.2 m (ETH/UCY) off the
predicted path to be gated."""

SUSPECT_QUANTILE = 0.99
"""A measurement accepted by the gate with a squared distance above this chi-square quantile
(9.21) is a suspect: if the next measurement is an outlier that agrees with the track before the
suspect, the suspect was the ghost (:func:`kalman_gate_step`)."""

GATE_MAX_REJECTIONS = 3
"""Default :data:`TrackConfig.gate_max_rejections`: a ghost lasts one or two samples; the
third consecutive outlier of a track means that the person really is there, and the filter
re-starts from its last accepted state with all the held-back samples (see :func:`kalman_gate_step`)."""


def chi2_2_quantile(level: float) -> float:
    """``level`` quantile of the chi-square distribution with 2 degrees of freedom: ``-2 ln(1 - level)``.

    Raises:
        ValueError: ``level`` outside ``(0, 1)``.
    """
    level = float(level)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    return -2.0 * math.log1p(-level)


def _prior_cov(B: int, device) -> torch.Tensor:
    return (
        torch.diag(torch.tensor([s * s for s in _INIT_STD], dtype=torch.float64, device=device))
        .expand(B, 3, 3)
        .contiguous()
    )


@dataclass
class KalmanState:
    """Causal state of the gated constant-acceleration Kalman filter of ``B`` people (or tracks).

    Attributes:
        x: ``(B, 2, 3)`` per axis (x, y) the estimate of (position [m], velocity [m/s],
            acceleration [m/s^2]).
        P: ``(B, 3, 3)`` covariance of one axis' (p, v, a) (the same for x and y: both axes
            have the same noise and are observed together).
        clock: ``(B,)`` time (s) since the person's first step.
        rejections: ``(B,)`` int64 consecutive measurements held back by the gate (0 after an
            accepted one).
        gate_P: ``(B, 3, 3)`` during a run of held-back measurements, the covariance the gate
            tests against: each held-back measurement counts as observed at the prediction, so a
            second ghost faces as narrow a gate as the first (``P`` otherwise).
        anchor_x, anchor_P, anchor_t: during a run, the state before its first held-back
            measurement and its ``clock``.
        pending_z: ``(B, C, 2)`` the held-back measurements (m) of the run (the first
            ``rejections`` of them), ``C >= max_rejections - 1``; ``pending_t (B, C)`` their ``clock``.
        can_retract: ``(B,)`` bool, the last accepted measurement was a suspect (accepted with a
            squared distance above :data:`SUSPECT_QUANTILE`'s) and may still turn out to be the
            ghost; ``prior_x, prior_P, prior_t``: the state before it and its ``clock``.
        quiet: a hint, not a tensor: True when no person is in a run or may retract (the step
            then skips those checks); None: unknown (checked).
    """

    x: torch.Tensor
    P: torch.Tensor
    clock: torch.Tensor
    rejections: torch.Tensor
    gate_P: torch.Tensor
    anchor_x: torch.Tensor
    anchor_P: torch.Tensor
    anchor_t: torch.Tensor
    pending_z: torch.Tensor
    pending_t: torch.Tensor
    can_retract: torch.Tensor
    prior_x: torch.Tensor
    prior_P: torch.Tensor
    prior_t: torch.Tensor
    quiet: bool | None = None

    @classmethod
    def start(cls, positions: torch.Tensor, max_rejections: int = GATE_MAX_REJECTIONS) -> KalmanState:
        """The prior at a track's first time: mean (``positions``, 0, 0), standard deviations
        (1 m, 2 m/s, 2 m/s^2); ``positions`` ``(B, 2)`` (m); room for ``max_rejections - 1``
        held-back measurements. float64 on ``positions``' device. Its first
        :func:`kalman_gate_step` has ``dt = 0`` and the measurement ``positions``.

        Raises:
            ValueError: bad shape, non-finite positions or ``max_rejections < 1``.
        """
        if not isinstance(positions, torch.Tensor) or positions.dim() != 2 or positions.shape[-1] != 2:
            raise ValueError(f"positions must be a (B, 2) tensor, got {tuple(getattr(positions, 'shape', ()))}")
        if not positions.is_floating_point() or not torch.isfinite(positions).all():
            raise ValueError("positions must be finite floating-point values")
        _check_gate(None, max_rejections, 0.0)
        B, dev, f64 = positions.shape[0], positions.device, torch.float64
        x = torch.zeros(B, 2, 3, dtype=f64, device=dev)
        x[:, :, 0] = positions.to(f64)
        P = _prior_cov(B, dev)
        zero = torch.zeros(B, dtype=f64, device=dev)
        C = max_rejections - 1
        return cls(
            x=x,
            P=P,
            clock=zero,
            rejections=torch.zeros(B, dtype=torch.int64, device=dev),
            gate_P=P,
            anchor_x=x,
            anchor_P=P,
            anchor_t=zero,
            pending_z=torch.zeros(B, C, 2, dtype=f64, device=dev),
            pending_t=torch.zeros(B, C, dtype=f64, device=dev),
            can_retract=torch.zeros(B, dtype=torch.bool, device=dev),
            prior_x=x,
            prior_P=P,
            prior_t=zero,
            quiet=True,
        )


@dataclass
class GateStep:
    """What one :func:`kalman_gate_step` did, per person (all ``(B,)``).

    Attributes:
        d2: squared Mahalanobis distance of the innovation (0 where nothing was observed).
        accepted: bool, the measurement updated the state now.
        gated: bool, the measurement was observed but held back as a possible ghost.
        reset: bool, the measurement was the ``max_rejections``-th consecutive outlier: the
            filter re-started from the state before the held-back measurements with the latest
            of them that agree with it and this one, or, if none does, re-initialised on the run
            (a fresh prior at its first measurement); ``accepted`` too.
        retracted: bool, an outlier that agrees (with the held-back ones) with the track before
            the last accepted measurement: that one was the ghost, and the filter re-started
            without it from the state before it (``accepted`` too).
        kept_from: int64, at a reset or a retraction: the held-back measurements from this one
            on (0-based in the run) were used after all, the ones before stay ghosts; otherwise
            the number held back.
    """

    d2: torch.Tensor
    accepted: torch.Tensor
    gated: torch.Tensor
    reset: torch.Tensor
    retracted: torch.Tensor
    kept_from: torch.Tensor


def _check_gate(threshold, max_rejections, gate_std) -> None:
    if threshold is not None and not (isinstance(threshold, (int, float)) and threshold > 0):
        raise ValueError(
            f"the gate threshold must be a positive number (squared Mahalanobis distance) or None, got {threshold!r}"
        )
    if isinstance(max_rejections, bool) or not isinstance(max_rejections, int) or max_rejections < 1:
        raise ValueError(f"max_rejections must be an integer >= 1, got {max_rejections!r}")
    if isinstance(gate_std, bool) or not isinstance(gate_std, (int, float)) or not (0 <= gate_std < math.inf):
        raise ValueError(f"gate_std must be a finite number >= 0 (m), got {gate_std!r}")


def _kf_update(x, P, z, m, R: float):
    """Kalman update of ``x (B, 2, 3)``, ``P (B, 3, 3)`` with positions ``z (B, 2)`` where the
    float weights ``m (B,)`` are 1 (0: unchanged)."""
    S = P[:, 0, 0] + R
    K = P[:, :, 0] / S[:, None]  # (B, 3) gain
    x = x + ((z - x[:, :, 0]) * m[:, None])[:, :, None] * K[:, None, :]
    P = P - (m / S)[:, None, None] * (P[:, :, :1] * P[:, None, 0, :])
    return x, 0.5 * (P + P.mT)


def _predict(x, P, F, Q):
    return x @ F.mT, F @ P @ F.mT + Q


def _replay(
    x,
    P,
    t0,
    st: KalmanState,
    rows: torch.Tensor,
    z: torch.Tensor,
    now: torch.Tensor,
    q: float,
    R: float,
    gate_var: float = 0.0,
    skip: int = 0,
):
    """A plain Kalman filter from ``x, P`` at ``clock`` ``t0 (B,)`` over the held-back measurements
    of ``rows (B,)`` but the first ``skip``, then ``z (B, 2)`` at ``now (B,)``. Returns ``(x, P, d2)``:
    the state (other rows: ``x, P``) and the largest squared innovation distance (against
    ``P[0, 0] + R + gate_var``) of the measurements filtered."""
    t_prev = t0
    worst = torch.zeros_like(t0)

    def take(x, P, t, zz, use):
        dt = torch.where(use, t - t_prev, torch.zeros_like(t))
        x, P = _predict(x, P, *_ca_matrices(dt, q))
        nu = zz - x[:, :, 0]
        d2 = torch.where(use, (nu * nu).sum(-1) / (P[:, 0, 0] + R + gate_var), torch.zeros_like(t))
        x, P = _kf_update(x, P, zz, use.to(x.dtype), R)
        return x, P, d2

    for i in range(skip, st.pending_z.shape[1]):
        use = rows & (st.rejections > i)
        if not bool(use.any()):
            break
        x, P, d2 = take(x, P, st.pending_t[:, i], st.pending_z[:, i], use)
        worst = torch.maximum(worst, d2)
        t_prev = torch.where(use, st.pending_t[:, i], t_prev)
    x, P, d2 = take(x, P, now, z, rows)
    return x, P, torch.maximum(worst, d2)


def _where(c, a, b):
    """``a`` where ``c (B,)`` else ``b``, for tensors of any trailing shape."""
    return torch.where(c.reshape(c.shape + (1,) * (a.dim() - 1)), a, b)


def _gate_update(
    st: KalmanState,
    Fk,
    Qk,
    z,
    observed,
    R: float,
    q: float,
    threshold,
    max_rejections: int,
    gate_var: float,
    suspect: float,
):
    """Predict with ``Fk, Qk (B, 3, 3)`` over ``dt (B,)`` (``Fk[:, 0, 1]``), gate and update: the body
    of :func:`kalman_gate_step` on checked float64 tensors (``z (B, 2)``, ``observed (B,)`` bool)."""
    x, P = _predict(st.x, st.P, Fk, Qk)
    clock = st.clock + Fk[:, 0, 1]
    no = torch.zeros_like(observed)
    if threshold is None:  # a plain Kalman filter
        x, P = _kf_update(x, P, z, observed.to(x.dtype), R)
        return (
            replace(st, x=x, P=P, clock=clock, gate_P=P),
            GateStep(
                d2=torch.zeros_like(clock), accepted=observed, gated=no, reset=no, retracted=no, kept_from=st.rejections
            ),
        )
    in_run = st.rejections > 0
    busy = st.quiet is not True and bool((in_run | st.can_retract).any())
    Pg = _where(in_run, Fk @ st.gate_P @ Fk.mT + Qk, P) if busy else P
    innov = z - x[:, :, 0]
    d2 = torch.where(observed, (innov * innov).sum(-1) / (Pg[:, 0, 0] + (R + gate_var)), torch.zeros_like(clock))
    if not busy and not bool((d2 > suspect).any()):  # nothing out of the ordinary: the Kalman update
        x, P = _kf_update(x, P, z, observed.to(x.dtype), R)
        new = copy.copy(st)
        new.x, new.P, new.clock, new.gate_P, new.quiet = x, P, clock, P, True
        return new, GateStep(d2=d2, accepted=observed, gated=no, reset=no, retracted=no, kept_from=st.rejections)
    outlier = observed & (d2 > threshold)
    ok = observed & ~outlier
    sus = ok & (d2 > suspect)

    retracted = no
    if bool((outlier & st.can_retract).any()):
        # an outlier that agrees (with the held-back ones) with the track before the suspect: the
        # suspect was the ghost, and the filter re-starts from the state before it
        xb, Pb, worst = _replay(
            st.prior_x, st.prior_P, st.prior_t, st, outlier & st.can_retract, z, clock, q, R, gate_var
        )
        retracted = outlier & st.can_retract & (worst <= suspect)
    reset = outlier & ~retracted & (st.rejections + 1 >= max_rejections)
    gated = outlier & ~retracted & ~reset
    xk, Pk = _kf_update(x, P, z, ok.to(x.dtype), R)
    # held back: the state coasts; the gate's covariance counts it as observed at the prediction
    Pg = _where(gated, _kf_update(x, Pg, x[:, :, 0], gated.to(x.dtype), R)[1], Pk)
    x, P = xk, Pk
    starts = gated & ~in_run  # a run begins: keep the state before it
    anchor_x, anchor_P = _where(starts, st.x, st.anchor_x), _where(starts, st.P, st.anchor_P)
    anchor_t = torch.where(starts, st.clock, st.anchor_t)
    C = st.pending_z.shape[1]
    slot = (torch.arange(C, device=z.device)[None, :] == st.rejections[:, None]) & gated[:, None]  # (B, C)
    pending_z = torch.where(slot[..., None], z[:, None, :], st.pending_z)
    pending_t = torch.where(slot, clock[:, None], st.pending_t)
    kept_from = st.rejections.clone()
    if bool(reset.any()):
        # max_rejections outliers in a row: re-filter from the state before the run with the latest
        # held-back measurements that agree with this one, the ones before stay ghosts; if none
        # agree, with all of them: the person really is there
        # (none agree: the person really is there; re-initialise on the run, a fresh prior at its
        # first measurement, so the jump itself is not taken for a velocity)
        first_z = torch.where((st.rejections > 0)[:, None], st.pending_z[:, 0], z) if C else z
        first_t = torch.where(st.rejections > 0, st.pending_t[:, 0], clock) if C else clock
        fresh = KalmanState.start(first_z)
        xa, Pa, _ = _replay(fresh.x, fresh.P, first_t, st, reset, z, clock, q, R, skip=1)
        kept_from = torch.where(reset, 0, kept_from)
        for j in range(C, 0, -1):  # the fewest dropped that make the rest agree wins (written last)
            rows = reset & (st.rejections >= j)
            if not bool(rows.any()):
                continue
            xj, Pj, worst = _replay(st.anchor_x, st.anchor_P, st.anchor_t, st, rows, z, clock, q, R, gate_var, skip=j)
            good = rows & (worst <= threshold)
            xa, Pa = _where(good, xj, xa), _where(good, Pj, Pa)
            kept_from = torch.where(good, j, kept_from)
        x, P = _where(reset, xa, x), _where(reset, Pa, P)
    if bool(retracted.any()):
        x, P = _where(retracted, xb, x), _where(retracted, Pb, P)
        kept_from = torch.where(retracted, 0, kept_from)
    restart = reset | retracted
    acc = ok | restart
    Pg = _where(acc, P, Pg)
    new = KalmanState(
        x=x,
        P=P,
        clock=clock,
        rejections=torch.where(gated, st.rejections + 1, torch.where(acc, 0, st.rejections)),
        gate_P=Pg,
        anchor_x=anchor_x,
        anchor_P=anchor_P,
        anchor_t=anchor_t,
        pending_z=pending_z,
        pending_t=pending_t,
        can_retract=torch.where(acc, sus, st.can_retract),
        prior_x=_where(sus, st.x, st.prior_x),
        prior_P=_where(sus, st.P, st.prior_P),
        prior_t=torch.where(sus, st.clock, st.prior_t),
    )
    return new, GateStep(d2=d2, accepted=acc, gated=gated, reset=reset, retracted=retracted, kept_from=kept_from)


def kalman_gate_step(
    state: KalmanState,
    positions: torch.Tensor,
    observed: torch.Tensor | None,
    dt: torch.Tensor | float,
    accel_std: float = DEFAULT_ACCEL_STD,
    meas_std: float = DEFAULT_MEAS_STD,
    gate_quantile: float | None = GATE_QUANTILE,
    max_rejections: int = GATE_MAX_REJECTIONS,
    gate_std: float = GATE_STD,
) -> tuple[KalmanState, GateStep]:
    """One causal step of the constant-acceleration Kalman filter for ``B`` people: predict over
    ``dt``, gate the position measurement, update.

    The model is that of :func:`kalman_rts_smooth`. The gate is the standard Mahalanobis
    innovation gate: with the prediction ``p`` and its per-axis variance ``P[0, 0]``, a measurement
    ``z`` is an outlier when ``d2 = |z - p|^2 / (P[0, 0] + meas_std^2 + gate_std^2)`` exceeds the
    ``gate_quantile`` quantile of the chi-square distribution with 2 degrees of freedom
    (:func:`chi2_2_quantile`; ``gate_std`` widens the gate by the position errors that are not
    ghosts, :data:`GATE_STD`). An outlier is held back: the state coasts on the prediction, and
    the gate treats it as observed at the prediction (``state.gate_P``), so a second ghost in a
    row faces the same narrow gate. A ghost lasts one or two samples: an accepted measurement
    after the run confirms that the held-back ones were ghosts (they stay dropped). The
    ``max_rejections``-th consecutive outlier instead ends the run (``reset``): the filter
    re-starts from the state before it with the latest held-back measurements that agree with
    this one (the ones before stay ghosts), or, when none do, the person really is there and the
    filter re-initialises on the run (a fresh prior at its first measurement, then the others), so
    a track that really jumped is never locked out. A measurement accepted with a squared distance
    above :data:`SUSPECT_QUANTILE`'s is a suspect: if the next one is an outlier that agrees with
    the track before the suspect, the suspect was the ghost (``retracted``) and the filter
    re-starts without it. The estimates already given out at held-back times were the predictions.
    Used by :func:`kalman_rts_smooth` over whole tracks and, one detection at a time, by
    streaming front ends.

    Args:
        state: the :class:`KalmanState` after the previous step (:meth:`KalmanState.start` for
            new people, whose first step is their first measurement with ``dt = 0``).
        positions: ``(B, 2)`` measured ``(x, y)`` (m); ignored (may be NaN) where not ``observed``.
        observed: ``(B,)`` bool, which people have a measurement now; None: all.
        dt: ``(B,)`` or a number: time (s) since the previous step, ``>= 0``.
        accel_std: jerk noise (m/s^2 per sqrt(s)), positive.
        meas_std: position noise (m), positive.
        gate_quantile: the gate's level in ``(0, 1)``; None: no gate (a plain Kalman filter).
        max_rejections: consecutive outliers that make a reset (``>= 1``, at most one more than
            the state's room for held-back measurements; 1 resets on every outlier, so nothing
            is held back).
        gate_std: extra position deviation (m, >= 0) the gate tolerates.

    Returns:
        ``(new_state, step)``: the :class:`KalmanState` after the measurement and the
        :class:`GateStep` (``step.accepted`` says whether each measurement was used now).

    Raises:
        TypeError: ``state`` is not a :class:`KalmanState`.
        ValueError: bad shapes, NaN or inf in observed positions or in ``dt``, negative ``dt``,
            bad noise or gate settings.
    """
    if not isinstance(state, KalmanState):
        raise TypeError(f"state must be a KalmanState, got {type(state).__name__}")
    B, dev = state.x.shape[0], state.x.device
    want = dict(
        x=(B, 2, 3),
        P=(B, 3, 3),
        clock=(B,),
        rejections=(B,),
        gate_P=(B, 3, 3),
        anchor_x=(B, 2, 3),
        anchor_P=(B, 3, 3),
        anchor_t=(B,),
        can_retract=(B,),
        prior_x=(B, 2, 3),
        prior_P=(B, 3, 3),
        prior_t=(B,),
    )
    bad = [
        k
        for k, shp in want.items()
        if not isinstance(getattr(state, k), torch.Tensor) or tuple(getattr(state, k).shape) != shp
    ]
    if (
        bad
        or state.pending_z.dim() != 3
        or tuple(state.pending_z.shape[::2]) != (B, 2)
        or tuple(state.pending_t.shape) != tuple(state.pending_z.shape[:2])
    ):
        raise ValueError(
            f"state does not hold {B} people (fields {bad or ['pending_z', 'pending_t']} have other "
            f"shapes); make it with KalmanState.start"
        )
    if not isinstance(positions, torch.Tensor) or tuple(positions.shape) != (B, 2) or not positions.is_floating_point():
        raise ValueError(
            f"positions must be a floating-point ({B}, 2) tensor, got {tuple(getattr(positions, 'shape', ()))}"
        )
    if observed is None:
        observed = torch.ones(B, dtype=torch.bool, device=dev)
    if not isinstance(observed, torch.Tensor) or observed.dtype != torch.bool or tuple(observed.shape) != (B,):
        raise ValueError(f"observed must be a ({B},) bool tensor or None")
    observed = observed.to(dev)
    dt = torch.as_tensor(dt, dtype=torch.float64, device=dev)
    if dt.dim() > 1 or (dt.dim() == 1 and dt.shape[0] != B):
        raise ValueError(f"dt must be a number or a ({B},) tensor, got shape {tuple(dt.shape)}")
    dt = dt.expand(B)
    if not torch.isfinite(dt).all() or (dt < 0).any():
        raise ValueError(f"dt must be finite and >= 0, got {dt.tolist()}")
    if not (
        isinstance(accel_std, (int, float))
        and isinstance(meas_std, (int, float))
        and accel_std > 0
        and meas_std > 0
        and math.isfinite(accel_std)
        and math.isfinite(meas_std)
    ):
        raise ValueError(f"accel_std and meas_std must be positive numbers, got {accel_std!r}, {meas_std!r}")
    threshold = None if gate_quantile is None else chi2_2_quantile(gate_quantile)
    _check_gate(threshold, max_rejections, gate_std)
    if threshold is not None and state.pending_z.shape[1] < max_rejections - 1:
        raise ValueError(
            f"the state holds {state.pending_z.shape[1]} held-back measurements, max_rejections = "
            f"{max_rejections} needs {max_rejections - 1}: KalmanState.start(..., max_rejections)"
        )
    z = positions.to(dev, torch.float64)
    if not torch.isfinite(z[observed]).all():
        raise ValueError("observed positions contain NaN or inf")
    z = torch.where(observed[:, None], z, torch.zeros_like(z))
    q = float(accel_std) ** 2
    Fk, Qk = _ca_matrices(dt, q)
    return _gate_update(
        state,
        Fk,
        Qk,
        z,
        observed,
        float(meas_std) ** 2,
        q,
        threshold,
        max_rejections,
        float(gate_std) ** 2,
        chi2_2_quantile(SUSPECT_QUANTILE),
    )


def kalman_rts_smooth(
    times: torch.Tensor,
    positions: torch.Tensor,
    mask: torch.Tensor | None = None,
    accel_std: float = DEFAULT_ACCEL_STD,
    meas_std: float = DEFAULT_MEAS_STD,
    return_cov: bool = False,
    progress: bool = False,
    causal: bool = False,
    gate_quantile: float | None = None,
    max_rejections: int = GATE_MAX_REJECTIONS,
    gate_std: float = GATE_STD,
    return_gate: bool = False,
):
    """Kalman filter + RTS smoother (or, with ``causal``, the filter alone),
    constant-acceleration model, batched.

    Model, per axis (x and y independent, same noise): state ``(p, v, a)``,
    ``p' = v``, ``v' = a``, ``a' = w`` with ``w`` white jerk of spectral density
    ``q = accel_std**2`` (so the acceleration random-walks by ``accel_std``
    m/s^2 in one second); measurement ``z = p + e``, ``e ~ N(0, meas_std**2)``.
    The prior at ``times[:, 0]`` has mean (first observed position, 0, 0) and
    standard deviations (1 m, 2 m/s, 2 m/s^2).

    Choosing the noise: the smoother passes motion below a bandwidth of about
    ``(accel_std**2 * rate / meas_std**2) ** (1/6)`` rad/s (``rate`` the
    sampling rate, Hz) and damps faster wiggles. Vicon (SFU-Store-Nav) is
    mm-accurate but its marker is on the head, which sways by a few cm at the
    stride frequency: the loader uses ``meas_std`` 0.05 m, ``accel_std`` 0.5
    (0.75 Hz at 116 Hz). ETH/UCY hand annotations are good to several cm:
    ``meas_std`` 0.05 m, ``accel_std`` 1 (0.5 Hz at 2.5 Hz). The function's own
    defaults (0.01 m, 1) suit clean, fast-sampled positions.

    Args:
        times: ``(B, T)`` sample times (s), non-decreasing along ``T`` (equal
            times are allowed: steps of length 0; put padding at the end with
            the last time repeated).
        positions: ``(B, T, 2)`` measured ``(x, y)`` (m); ignored (may be NaN)
            where ``mask`` is False.
        mask: ``(B, T)`` bool, True where a position is observed; None: all.
            Unobserved samples get predictions/smoothed values (interpolation on
            a grid, padding). Each row needs at least one observed sample.
        accel_std: jerk noise (m/s^2 per sqrt(s)), positive.
        meas_std: measurement noise (m), positive.
        return_cov: also return the per-axis covariance of the estimates.
        progress: show a progress bar over the time steps (both passes).
        causal: return the forward (filtered) estimates instead of the
            smoothed ones: the estimate at sample ``k`` uses only the observed
            samples ``0..k`` (at an unobserved sample, the prediction from the
            last filtered estimate), so changing observations after sample
            ``k`` leaves it unchanged. The backward pass is skipped. The first
            sample of every row must then be observed (before it there is no
            information, and the prior mean is the first observed position).
        gate_quantile: None (default): every observed sample is used. A level in
            ``(0, 1)``: the forward pass is :func:`kalman_gate_step`'s, whose
            innovation gate drops ghost samples; ``causal`` returns its estimates,
            and the smoother runs on the samples it kept (both modes drop the same
            samples).
        max_rejections, gate_std: the gate's other settings (see :func:`kalman_gate_step`).
        return_gate: also return the gate's decisions.

    Returns:
        ``(pos, vel, acc)``, each ``(B, T, 2)`` (m, m/s, m/s^2), smoothed
        (``causal``: filtered) estimates at every sample time; with
        ``return_cov``, also ``cov (B, T, 3, 3)``: covariance of ``(p, v, a)``
        of one axis (the same for x and y); with ``return_gate``, last, a dict of
        ``(B, T)`` tensors: ``gated`` (bool, observed samples dropped as ghosts),
        ``reset`` (bool, samples that re-started the filter), ``released`` (bool,
        samples held back before a reset and used after all), ``retracted`` (bool,
        samples that showed the one taken before them a ghost), ``accepted_on_arrival``
        (bool, observed samples the gate let through as they came, before any later
        reset or retraction changed its mind: a streaming tracker's view) and ``d2`` (the
        gate's squared Mahalanobis distance, 0 where unobserved). Computed in
        float64 on the inputs' device, returned in the dtype of ``positions``.
    """
    if not isinstance(times, torch.Tensor) or not isinstance(positions, torch.Tensor):
        raise TypeError("times and positions must be torch.Tensors")
    if times.dim() != 2:
        raise ValueError(f"times must have shape (B, T), got {tuple(times.shape)}")
    B, T = times.shape
    if tuple(positions.shape) != (B, T, 2):
        raise ValueError(f"positions must have shape ({B}, {T}, 2), got {tuple(positions.shape)}")
    if not positions.is_floating_point() or not times.is_floating_point():
        raise ValueError("times and positions must be floating-point tensors")
    if mask is None:
        mask = torch.ones(B, T, dtype=torch.bool, device=times.device)
    if mask.dtype != torch.bool or tuple(mask.shape) != (B, T):
        raise ValueError(f"mask must be a bool tensor of shape ({B}, {T})")
    if T == 0 or B == 0:
        raise ValueError(f"need at least one track and one sample, got shape {tuple(times.shape)}")
    if not (accel_std > 0 and meas_std > 0 and math.isfinite(accel_std) and math.isfinite(meas_std)):
        raise ValueError(f"accel_std and meas_std must be positive, got {accel_std}, {meas_std}")
    if not torch.isfinite(times).all():
        raise ValueError("times contain NaN or inf")
    if T > 1 and (torch.diff(times, dim=1) < 0).any():
        b, k = (torch.diff(times, dim=1) < 0).nonzero()[0].tolist()
        raise ValueError(f"times must be non-decreasing; track {b} goes back in time at sample {k + 1}")
    if not mask.any(1).all():
        raise ValueError(f"track {int((~mask.any(1)).nonzero()[0])} has no observed sample")
    if not torch.isfinite(positions[mask]).all():
        raise ValueError("observed positions contain NaN or inf")
    if causal and not mask[:, 0].all():
        raise ValueError(
            f"causal=True needs the first sample of every track observed; track "
            f"{int((~mask[:, 0]).nonzero()[0])} starts unobserved (its estimate there would use a "
            f"later observation)"
        )

    out_dtype = positions.dtype
    f64 = torch.float64
    dev = times.device
    t = times.to(f64) - times[:, :1].to(f64)
    z = torch.where(mask[..., None], positions.to(f64), torch.zeros((), dtype=f64, device=dev))
    m = mask
    dt = torch.cat([torch.zeros(B, 1, dtype=f64, device=dev), torch.diff(t, dim=1)], 1)
    # time-major storage: per-step slices are contiguous
    F, Q = _ca_matrices(dt.T.contiguous(), float(accel_std) ** 2)  # (T, B, 3, 3); F[k] maps k-1 -> k
    z = z.transpose(0, 1).contiguous()  # (T, B, 2)
    m = m.T.contiguous()  # (T, B)
    R = float(meas_std) ** 2

    first = mask.to(torch.int8).argmax(1)  # first observed sample per track
    z_first = z[first, torch.arange(B, device=dev)]
    q = float(accel_std) ** 2
    threshold = None if gate_quantile is None else chi2_2_quantile(gate_quantile)
    _check_gate(threshold, max_rejections, gate_std)
    gate_var = float(gate_std) ** 2
    suspect = chi2_2_quantile(SUSPECT_QUANTILE)
    gated = torch.zeros(T, B, dtype=torch.bool, device=dev)
    reset = torch.zeros(T, B, dtype=torch.bool, device=dev)
    released = torch.zeros(T, B, dtype=torch.bool, device=dev)
    retracted = torch.zeros(T, B, dtype=torch.bool, device=dev)
    kept_from = torch.zeros(T, B, dtype=torch.int64, device=dev)
    d2_all = torch.zeros(T, B, dtype=f64, device=dev)
    bar = progress_bar(
        total=T if causal else 2 * T - 1,
        desc="Kalman filter" if causal else "Kalman/RTS smoother",
        disable=not progress,
    )

    def forward(rows, gate_on):
        """The causal pass over the tracks ``rows``: filtered states ``(T, b, 2, 3)``, ``(T, b, 3, 3)``."""
        every_row = rows.numel() == B
        Fr, Qr, zr = (F, Q, z) if every_row else (F[:, rows], Q[:, rows], z[:, rows])
        obs = (m if every_row else m[:, rows]) if gate_on else (m & ~gated)[:, rows]
        st = KalmanState.start(z_first[rows], max_rejections)
        xf = torch.empty(T, int(rows.numel()), 2, 3, dtype=f64, device=dev)
        Pf = torch.empty(T, int(rows.numel()), 3, 3, dtype=f64, device=dev)
        for k in range(T):
            st, step = _gate_update(
                st, Fr[k], Qr[k], zr[k], obs[k], R, q, threshold if gate_on else None, max_rejections, gate_var, suspect
            )
            xf[k], Pf[k] = st.x, st.P
            if gate_on:
                gated[k], reset[k], retracted[k], d2_all[k] = step.gated, step.reset, step.retracted, step.d2
                kept_from[k] = step.kept_from
                bar.update()
        return xf, Pf

    every = torch.arange(B, device=dev)
    xf_all, Pf_all = forward(every, threshold is not None) if threshold is not None else (None, None)
    on_arrival = m & ~gated  # what the gate let through as each sample came (a streaming tracker's view)
    if threshold is not None:
        # held-back samples of a run that ended in a reset or a retraction, from its kept_from-th on,
        # were no ghosts: those samples count after all
        ar = torch.arange(T, device=dev)[:, None].expand(T, B)
        taken = m & ~gated
        nxt = torch.flip(torch.cummin(torch.flip(torch.where(taken, ar, torch.full_like(ar, T)), [0]), 0).values, [0])
        cg = torch.cumsum(gated.to(torch.int64), 0)
        base = torch.cummax(torch.where(taken, cg, torch.zeros_like(cg)), 0).values  # held back up to the last taken
        run_pos = cg - base - 1  # 0-based position of a held-back sample in its run
        at = nxt.clamp(max=T - 1)
        released = gated & (nxt < T) & (reset | retracted).gather(0, at) & (run_pos >= kept_from.gather(0, at))
        # ... and a retraction makes the sample taken just before it (or before its run) the ghost
        prev = torch.cummax(torch.where(taken, ar, torch.full_like(ar, -1)), 0).values
        before = torch.cat([torch.full_like(prev[:1], -1), prev[:-1]])  # the last taken sample before k
        ghost_prev = torch.zeros_like(gated)
        hit = retracted & (before >= 0)
        if bool(hit.any()):
            kk, bb = hit.nonzero(as_tuple=True)
            ghost_prev[before[kk, bb], bb] = True
        gated = (gated & ~released) | ghost_prev
    gate = {
        "gated": gated.T.contiguous(),
        "reset": reset.T.contiguous(),
        "released": released.T.contiguous(),
        "retracted": retracted.T.contiguous(),
        "d2": d2_all.T.contiguous(),
        "accepted_on_arrival": on_arrival.T.contiguous(),
    }
    if causal and threshold is not None:
        bar.close()
        return _estimates_out(xf_all, Pf_all, out_dtype, return_cov, gate if return_gate else None)

    # the smoother needs a plain Kalman filter over the samples kept: the gated pass is one on the
    # tracks where the gate did nothing; the others (and everything without a gate) are filtered again
    redo = every if threshold is None else (gated | reset | retracted).any(0).nonzero().squeeze(1)
    if redo.numel():
        xr, Pr = forward(redo, False)
        if xf_all is None:
            xf_all, Pf_all = xr, Pr
            bar.update(T)
        else:
            xf_all[:, redo], Pf_all[:, redo] = xr, Pr
    if causal:  # forward estimates only
        bar.close()
        return _estimates_out(xf_all, Pf_all, out_dtype, return_cov, gate if return_gate else None)
    x0 = KalmanState.start(z_first).x
    xp_all = torch.cat([x0[None], xf_all[:-1]]) @ F.mT  # predictions: (T, B, 2, 3)
    Pp_all = F @ torch.cat([_prior_cov(B, dev)[None], Pf_all[:-1]]) @ F.mT + Q

    # RTS gains for all steps at once: C_k = Pf_k F_{k+1}^T Pp_{k+1}^-1
    if T > 1:
        C_all = torch.linalg.solve(Pp_all[1:], F[1:] @ Pf_all[:-1]).mT  # (T-1, B, 3, 3)
    xs_all = torch.empty_like(xf_all)
    Ps_all = torch.empty_like(Pf_all)
    xs, Ps = xf_all[-1], Pf_all[-1]
    xs_all[-1], Ps_all[-1] = xs, Ps
    for k in range(T - 2, -1, -1):  # backward RTS pass
        C = C_all[k]
        xs = xf_all[k] + (xs - xp_all[k + 1]) @ C.mT
        Ps = Pf_all[k] + C @ (Ps - Pp_all[k + 1]) @ C.mT
        Ps = 0.5 * (Ps + Ps.mT)
        xs_all[k], Ps_all[k] = xs, Ps
        bar.update()
    bar.close()
    return _estimates_out(xs_all, Ps_all, out_dtype, return_cov, gate if return_gate else None)


def _estimates_out(x_all: torch.Tensor, P_all: torch.Tensor, out_dtype, return_cov: bool, gate: dict | None = None):
    """Time-major ``x_all (T, B, 2, 3)``, ``P_all (T, B, 3, 3)`` to the
    batch-first ``(pos, vel, acc[, cov][, gate])`` of :func:`kalman_rts_smooth`."""
    x_all = x_all.transpose(0, 1)  # (B, T, 2, 3)
    out = tuple(x_all[..., i].to(out_dtype) for i in range(3))
    if return_cov:
        out += (P_all.transpose(0, 1).to(out_dtype),)
    if gate is not None:
        out += (gate,)
    return out
