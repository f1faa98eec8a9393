"""A complete human model: the policy, the filter's settings and the forecast's settings in one object.

:class:`HumanModel` is what the evaluation harness, the standard benchmark, the streaming
predictor and the command line's ``--model`` option pass around: everything needed to turn
observed states and controls into a belief, and a belief into a forecast. Its methods are thin,
documented wrappers of :class:`~navintent_torch.inference.filter.IntentFilter` and
:func:`~navintent_torch.inference.predict.predict_pf`, so a model gives exactly the numbers of
those calls.

:meth:`HumanModel.thesis` is the thesis's configuration, unchanged: the TTR policy on the
at-rest goal-pose table, ``beta in {0.1, 10}``, ``gamma in {0.9, 0.99}``, 50 goal particles on
rings, the default walk and re-draw settings, 200 forecast particles started from the tracker's
uncertainty. Every extension of the model is compared against it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch

from ..model.dynamics import DEFAULT_H
from .belief import Belief
from .filter import FilterConfig, IntentFilter
from .noise_bank import DEFAULT_NOISE_BANK, NoiseBankConfig, noise_bank_posterior
from .predict import _make_generator, predict_pf
from .predictions import POINT_KINDS, ParticlePrediction
from .rng import TrajectoryRNG

__all__ = ["ForecastConfig", "HumanModel", "FORECAST_STARTS", "HABIT_STARTS", "last_step_states"]

FORECAST_STARTS = ("tracker", "last_step", "noise_bank")
"""Where a forecast may start (:attr:`ForecastConfig.start`)."""

HABIT_STARTS = ("tracker", "marginal")
"""The habit prior's context at the forecast's first step (:attr:`ForecastConfig.habit_start`)."""


def last_step_states(states: torch.Tensor, recent_xy: torch.Tensor, dt: float) -> torch.Tensor:
    """The constant-velocity start states from the last two measured positions.

    Args:
        states: ``(B, 4)`` the tracker's states (m, m, rad, m/s); their heading is kept where the
            two positions coincide (no direction).
        recent_xy: ``(B, 2, 2)`` the last two measured positions (m), older first.
        dt: seconds between them (> 0).

    Returns:
        ``(B, 4)``: x, y the last position; theta the direction of the displacement; v its length
        over ``dt``; the tracker's state where either position is a missed measurement (NaN).
    """
    if recent_xy.shape != (states.shape[0], 2, 2):
        raise ValueError(
            f"recent_xy must be ({states.shape[0]}, 2, 2): the last two measured positions of "
            f"each person, got {tuple(recent_xy.shape)}"
        )
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be positive and finite, got {dt}")
    if bool(torch.isinf(recent_xy).any()):
        raise ValueError("recent_xy has infinite positions")
    recent_xy = recent_xy.to(states.dtype)
    missed = torch.isnan(recent_xy).any(-1).any(-1)  # (B,)
    recent_xy = torch.where(missed[:, None, None], states[:, None, :2].expand(-1, 2, -1), recent_xy)
    d = recent_xy[:, 1] - recent_xy[:, 0]
    dist = torch.linalg.vector_norm(d, dim=-1)
    theta = torch.where(dist > 1e-9, torch.atan2(d[:, 1], d[:, 0]), states[:, 2])
    out = torch.stack([recent_xy[:, 1, 0], recent_xy[:, 1, 1], theta, dist / dt], -1)
    return torch.where(missed[:, None], states, out)


@dataclass(frozen=True)
class ForecastConfig:
    """Settings of the particle forecast of a :class:`HumanModel`.

    Attributes:
        n_particles: ``M``, forecast particles per person.
        state_noise: start the particles from the tracker's state uncertainty (``state_std``)
            where the caller gives one.
        state_noise_scale: factor (> 0) on ``state_std`` before the particles start from it
            (1 = the tracker's own uncertainty; a fitted model may calibrate it).
        control_jitter: ``(sigma_omega [rad/s], sigma_a [m/s^2])`` Gaussian noise on each sampled
            control (see :func:`~navintent_torch.inference.predict.predict_pf`); ``(0, 0)`` none.
        tail_fraction, tail_scale: a heavy-tailed start spread: that share of the particles starts
            from ``tail_scale`` times the (scaled) ``state_std``.
        start: where the particles start. ``"tracker"`` (the thesis): the tracker's state estimate
            passed to :meth:`HumanModel.predict`. ``"last_step"``: the last measured position with
            the velocity of the last two measured positions (heading its direction, speed its
            length; the tracker's heading where the two coincide), the constant-velocity estimate,
            which does not lag a turn or a change of pace as a smoothing tracker does; the caller
            passes the two positions as ``recent_xy`` (:func:`last_step_states`).
            ``"noise_bank"``: each particle from the noise bank's mixture over the last measured
            positions (:mod:`~navintent_torch.inference.noise_bank`, with the settings
            ``noise_bank``): a constant-velocity
            Kalman filter under a grid of acceleration and position noises, weighed per person
            by how well each explains the positions, so smooth tracks start from their last
            step and jittery ones from a smoothed velocity; its position and velocity spread
            (times ``state_noise_scale``, and ``tail_scale`` for the tail) replaces
            ``state_std``; the caller passes the positions as ``recent_xy``.
        habit_start: the context of a Markov habit prior at the forecast's first step:
            ``"tracker"``: the belief's last control (the tracker's estimate of the person's turn
            rate and acceleration); ``"marginal"``: none, the habit's "no previous control" row
            (its marginal over transitions), so a noisy control estimate is not carried into the
            forecast; from the second step each particle's own last control. No effect on a
            state-free habit or without one.
        cell_jitter: move each sampled grid control by a triangular offset of one grid spacing
            (:func:`~navintent_torch.inference.predict.predict_pf`'s ``cell_jitter``): the
            continuous controls of the habit's interpolated likelihood; meant for a habit fitted
            by EM on that likelihood (``fit_habit(..., em_iterations > 0)``), which sharpens
            toward grid controls.
        point: the point forecast of the particles (:data:`~navintent_torch.inference.predictions.POINT_KINDS`):
            ``"mean"`` (the thesis) or ``"median"``, the geometric median, which minimises the
            expected distance that ADE/FDE average (:meth:`HumanModel.point_xy`).
        bank_accel_scale: with ``start = "noise_bank"``, a factor (>= 0) on the white acceleration
            noise of the bank hypothesis each particle was drawn from, which then kicks the
            particle's velocity every step of the forecast (``predict_pf``'s ``accel_noise``): a
            person whose measured positions wandered off a straight line (a large ``sigma_a``
            posterior) is forecast with a wider spread, a steady walker with a narrower one. 0
            (the default): none. No effect with another start or with one position.
        noise_bank: the bank's hypotheses, priors and window (a
            :class:`~navintent_torch.inference.noise_bank.NoiseBankConfig`; default
            :data:`~navintent_torch.inference.noise_bank.DEFAULT_NOISE_BANK`), part of the model,
            so a checkpoint keeps the bank it was fitted with. Used with ``start="noise_bank"``.
    """

    n_particles: int = 200
    state_noise: bool = True
    state_noise_scale: float = 1.0
    control_jitter: tuple[float, float] = (0.0, 0.0)
    tail_fraction: float = 0.0
    tail_scale: float = 1.0
    start: str = "tracker"
    point: str = "mean"
    habit_start: str = "tracker"
    cell_jitter: bool = False
    bank_accel_scale: float = 0.0
    noise_bank: NoiseBankConfig = DEFAULT_NOISE_BANK

    def __post_init__(self):
        if not isinstance(self.noise_bank, NoiseBankConfig):
            raise ValueError(f"noise_bank must be a NoiseBankConfig, got {type(self.noise_bank).__name__}")
        if (
            isinstance(self.bank_accel_scale, bool)
            or not isinstance(self.bank_accel_scale, (int, float))
            or not (self.bank_accel_scale >= 0 and math.isfinite(self.bank_accel_scale))
        ):
            raise ValueError(f"bank_accel_scale must be a finite number >= 0, got {self.bank_accel_scale!r}")
        if not isinstance(self.cell_jitter, bool):
            raise ValueError(f"cell_jitter must be a bool, got {self.cell_jitter!r}")
        if self.habit_start not in HABIT_STARTS:
            raise ValueError(f"habit_start must be one of {HABIT_STARTS}, got {self.habit_start!r}")
        if self.point not in POINT_KINDS:
            raise ValueError(f"point must be one of {POINT_KINDS}, got {self.point!r}")
        if self.start not in FORECAST_STARTS:
            raise ValueError(f"start must be one of {FORECAST_STARTS}, got {self.start!r}")
        if len(self.control_jitter) != 2 or any(not (x >= 0 and math.isfinite(x)) for x in self.control_jitter):
            raise ValueError(f"control_jitter must be two finite values >= 0, got {self.control_jitter}")
        if not 0.0 <= self.tail_fraction < 1.0 or not (self.tail_scale > 0 and math.isfinite(self.tail_scale)):
            raise ValueError(
                f"tail_fraction must lie in [0, 1) and tail_scale be positive and finite, got "
                f"{self.tail_fraction}, {self.tail_scale}"
            )
        if isinstance(self.n_particles, bool) or not isinstance(self.n_particles, int) or self.n_particles < 1:
            raise ValueError(f"n_particles must be a positive int, got {self.n_particles!r}")
        if not (self.state_noise_scale > 0 and math.isfinite(self.state_noise_scale)):
            raise ValueError(f"state_noise_scale must be positive and finite, got {self.state_noise_scale}")


class HumanModel(torch.nn.Module):
    """The policy, filter and forecast settings of one human model.

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy` (or a subclass such as
            :class:`~navintent_torch.learn.residual.ResidualPolicy`); its step ``policy.q.h`` (s)
            is the model's step.
        filter_config: the :class:`~navintent_torch.inference.filter.FilterConfig`.
        forecast: the :class:`ForecastConfig`.
        name: a short name for tables and results (``"thesis"``, ``"fit"``, ...).
        info: free-form provenance (what it was fitted on, ...), JSON-serialisable.
    """

    def __init__(
        self,
        policy,
        filter_config: FilterConfig = FilterConfig(),
        forecast: ForecastConfig = ForecastConfig(),
        name: str = "custom",
        info: dict | None = None,
    ):
        super().__init__()
        if not isinstance(forecast, ForecastConfig):
            raise TypeError(f"forecast must be a ForecastConfig, got {type(forecast).__name__}")
        self.filter = IntentFilter(policy, filter_config)
        self.forecast = forecast
        self.name = str(name)
        self.info = dict(info or {})

    @classmethod
    def thesis(cls, table=None, h: float = DEFAULT_H) -> HumanModel:
        """The thesis's model on ``table`` (default: :func:`~navintent_torch.model.ttr.load_or_build`'s
        default table) with step ``h`` (s)."""
        from ..model.policy import BoltzmannPolicy
        from ..model.ttr import load_or_build
        from ..model.value import QFunction

        table = load_or_build() if table is None else table
        return cls(BoltzmannPolicy(QFunction(table, h=h)), FilterConfig(), ForecastConfig(), name="thesis")

    # -- parts -----------------------------------------------------------------------------
    @property
    def policy(self):
        """The policy (a :class:`~navintent_torch.model.policy.BoltzmannPolicy`)."""
        return self.filter.policy

    @property
    def config(self) -> FilterConfig:
        """The filter's settings."""
        return self.filter.config

    @property
    def h(self) -> float:
        """The model's time step (s)."""
        return float(self.policy.q.h)

    def describe(self) -> dict:
        """The model's settings as a JSON-serialisable dict (for ``results.json``)."""
        table = getattr(self.policy.q, "table", None)
        settings = getattr(table, "settings", None)
        return {
            "name": self.name,
            "policy": type(self.policy).__name__,
            "h": self.h,
            "table_key": settings.key() if settings is not None else None,
            "filter": asdict(self.config),
            "forecast": asdict(self.forecast),
            "info": self.info,
        }

    # -- inference -----------------------------------------------------------------------------
    def init(
        self,
        states: torch.Tensor,
        generator=None,
        goal_candidates: torch.Tensor | None = None,
        state_std: torch.Tensor | None = None,
        scene_goals: torch.Tensor | None = None,
    ) -> Belief:
        """The initial belief of ``B`` people at ``states (B, 4)`` (m, m, rad, m/s); ``state_std (B, 4)``
        the tracker's uncertainty (its heading part spreads the motion proposals), ``scene_goals
        (K, 3)`` an optional user-supplied scene prior; see :meth:`IntentFilter.init
        <navintent_torch.inference.filter.IntentFilter.init>`."""
        return self.filter.init(
            states,
            generator=generator,
            goal_candidates=goal_candidates,
            heading_std=None if state_std is None else state_std[:, 2],
            scene_goals=scene_goals,
        )

    def update(
        self,
        belief: Belief,
        states: torch.Tensor,
        controls: torch.Tensor,
        mask: torch.Tensor | None = None,
        generator=None,
        state_std: torch.Tensor | None = None,
        scene_goals: torch.Tensor | None = None,
    ) -> Belief:
        """Condition ``belief`` on the controls ``(B, 2)`` (rad/s, m/s^2) taken from ``states (B, 4)``;
        ``state_std`` and ``scene_goals`` as in :meth:`init` (for re-drawn particles); see
        :meth:`IntentFilter.update <navintent_torch.inference.filter.IntentFilter.update>`."""
        return self.filter.update(
            belief,
            states,
            controls,
            mask=mask,
            generator=generator,
            heading_std=None if state_std is None else state_std[:, 2],
            scene_goals=scene_goals,
        )

    def predict(
        self,
        states: torch.Tensor,
        belief: Belief,
        k_steps,
        generator=None,
        state_std: torch.Tensor | None = None,
        n_particles: int | None = None,
        return_all_steps: bool = True,
        recent_xy: torch.Tensor | None = None,
        recent_dt: float | None = None,
    ):
        """Particle forecast ``k`` steps of ``h`` s ahead of ``states (B, 4)``.

        ``state_std (B, 4)`` (m, m, rad, m/s) is the tracker's uncertainty, used (times
        ``forecast.state_noise_scale``) when ``forecast.state_noise`` is on. ``recent_xy (B, n, 2)``
        (m) are the latest measured positions, oldest first, ``recent_dt`` s apart (default ``h``):
        with ``forecast.start == "last_step"`` the last two replace the start (see
        :func:`last_step_states`; the tracker's state where either is a missed, NaN, one); with ``"noise_bank"`` the particles start from the noise bank
        over them (its last ``window``, NaN rows missed measurements; a person at rest keeps the
        tracker's heading where a draw has no velocity; with fewer than two measured positions, no
        velocity yet, from the tracker's state as with ``"tracker"``; a batch mixing both is
        forecast in two calls, :meth:`_predict_apart`); a model with either start refuses a call
        without them. With ``forecast.bank_accel_scale > 0`` and the bank's start, each particle's
        velocity is kicked every step by that factor times its hypothesis's acceleration noise.
        Random streams:
        with a :class:`~navintent_torch.inference.rng.TrajectoryRNG` a batch gives its members'
        numbers one at a time; with a ``torch.Generator`` not (each draw is one call for the whole
        batch). Returns
        :func:`~navintent_torch.inference.predict.predict_pf`'s dict ``{k: ParticlePrediction}``
        (``states (B, M, 4)``).
        """
        fc = self.forecast
        if fc.start in ("last_step", "noise_bank"):
            if recent_xy is None:
                raise ValueError(
                    f"this model's forecast starts from the latest measured positions "
                    f"(ForecastConfig.start={fc.start!r}): pass recent_xy (B, n, 2), or use a copy "
                    f"with start='tracker'"
                )
            if (
                recent_xy.dim() != 3
                or recent_xy.shape[0] != states.shape[0]
                or recent_xy.shape[2] != 2
                or recent_xy.shape[1] < (2 if fc.start == "last_step" else 1)
            ):
                raise ValueError(
                    f"recent_xy must be ({states.shape[0]}, n, 2), n >= "
                    f"{2 if fc.start == 'last_step' else 1}: the latest measured positions of each "
                    f"person, got {tuple(recent_xy.shape)}"
                )
        dt = None
        if fc.start != "tracker":
            dt = self.h if recent_dt is None else float(recent_dt)
        if fc.start == "last_step":
            states = last_step_states(states, recent_xy[:, -2:], dt)
        if fc.habit_start == "marginal":  # the habit's first context: no previous control
            belief = replace(belief, last_control=torch.full_like(belief.last_control, float("nan")))
        M = n_particles or fc.n_particles
        sd, starts, accel = None, None, None
        n_seen = None
        if fc.start == "noise_bank":  # measured positions per person in the bank's window (NaN: missed)
            win = recent_xy[:, -fc.noise_bank.window :]
            n_seen = (~torch.isnan(win).any(-1)).sum(1)
            two = n_seen >= 2
            if bool(two.any()) and not bool(two.all()):
                return self._predict_apart(
                    two,
                    states,
                    belief,
                    k_steps,
                    generator,
                    state_std,
                    n_particles,
                    return_all_steps,
                    recent_xy,
                    recent_dt,
                )
        if fc.start == "noise_bank" and bool((n_seen >= 2).all()):  # one position: no velocity, the tracker's start
            generator = _make_generator(generator)  # one stream for the start draws and the forecast
            bank = noise_bank_posterior(recent_xy.to(states.device), dt, fc.noise_bank)
            starts, j = bank.sample_states(
                M,
                generator,
                scale=fc.state_noise_scale if fc.state_noise else 0.0,
                tail_fraction=fc.tail_fraction,
                tail_scale=fc.tail_scale,
                dtype=states.dtype,
                heading=states[:, 2],
                return_hypotheses=True,
            )
            if fc.bank_accel_scale > 0:
                accel = (fc.bank_accel_scale * bank.accel_std[j]).to(states.dtype)  # (B, M)
        elif state_std is not None and fc.state_noise:
            sd = state_std if fc.state_noise_scale == 1.0 else state_std * fc.state_noise_scale
        return predict_pf(
            self.policy,
            states,
            belief,
            k_steps,
            n_particles=M,
            generator=generator,
            return_all_steps=return_all_steps,
            state_std=sd,
            control_jitter=fc.control_jitter,
            tail_fraction=fc.tail_fraction,
            tail_scale=fc.tail_scale,
            cell_jitter=fc.cell_jitter,
            start_particles=starts,
            accel_noise=accel,
        )

    def _predict_apart(
        self, two, states, belief, k_steps, generator, state_std, n_particles, return_all_steps, recent_xy, recent_dt
    ):
        """:meth:`predict` of a batch in which only the people ``two (B,)`` have two measured
        positions: those from the bank, the others from the tracker's state, in two calls (each
        group's own streams with a ``TrajectoryRNG``, whose counter then moves on as one call's
        would; one after the other from a ``torch.Generator``), merged in the batch's order."""
        gen = _make_generator(generator)
        groups = (two.nonzero().squeeze(1), (~two).nonzero().squeeze(1))
        per = isinstance(gen, TrajectoryRNG)
        gens = [gen.index(g) if per else gen for g in groups]
        tracker = HumanModel(self.policy, self.config, replace(self.forecast, start="tracker"), name=self.name)
        outs = []
        for g, model, gg in zip(groups, (self, tracker), gens):
            outs.append(
                model.predict(
                    states[g],
                    belief.index(g),
                    k_steps,
                    generator=gg,
                    state_std=None if state_std is None else state_std[g],
                    n_particles=n_particles,
                    return_all_steps=return_all_steps,
                    recent_xy=recent_xy[g] if model is self else None,
                    recent_dt=recent_dt,
                )
            )
        if per and hasattr(gen, "counters"):  # per-row counters (a SlotRNG): each row's own
            for g, gg in zip(groups, gens):
                gen.counters[g] = gg.counters
        elif per:
            gen.counter = max(x.counter for x in gens)
        single = isinstance(outs[0], ParticlePrediction)
        dicts = [{0: o} if single else o for o in outs]
        B = states.shape[0]
        merged = {}
        for k in dicts[0]:
            a = dicts[0][k]
            st = a.states.new_zeros(B, *a.states.shape[1:])
            lw = a.log_w.new_zeros(B, *a.log_w.shape[1:])
            for g, d in zip(groups, dicts):
                st[g], lw[g] = d[k].states, d[k].log_w
            merged[k] = ParticlePrediction(states=st, log_w=lw)
        return merged[0] if single else merged

    def point_xy(self, prediction) -> torch.Tensor:
        """``(B, 2)`` the point forecast (m) of one of :meth:`predict`'s predictions, as
        ``forecast.point`` says (the particles' weighted mean or geometric median)."""
        return prediction.point_xy(self.forecast.point)

    def extra_repr(self) -> str:
        return f"name={self.name!r}, h={self.h:g}, n_particles={self.forecast.n_particles}"
