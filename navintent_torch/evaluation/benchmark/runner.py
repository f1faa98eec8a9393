"""Scoring chunks of benchmark windows: the methods, their samples, and the per-window scores.

:func:`score_chunk` takes the raw positions of ``C`` windows, their seeds and a
:class:`SceneContext` (what was fitted for the scene) and returns every window's scores for every
method; it is what a Dask worker runs (:mod:`.sharding`), and what the in-process run calls chunk
by chunk. Each window's numbers depend only on its own positions and seed, never on the chunk it
is scored in.

Methods (each sees the ``n_obs = 8`` observed raw positions of a window only):

* ``cv``: the standard constant-velocity forecast, velocity from the last two observed
  positions, ``x_k = p_8 + k (p_8 - p_7)`` (point forecast = this line). Its spread, for the
  probabilistic scores, is a zero-mean Gaussian error along and across the velocity with one
  variance per horizon, fitted (closed-form maximum likelihood) on the windows of the other
  scenes' train/val files (:func:`fit_cv_spread`); a sample is the line plus one standard normal
  pair scaled by every step's standard deviations (so each step's marginal is the fitted
  Gaussian and a sample is a straight line, as from a velocity error).
* ``cv-bank``: the same, but the line starts at the noise bank's position and velocity over the 8
  observed positions (:mod:`~navintent_torch.inference.noise_bank`: a constant-velocity Kalman
  filter whose position and acceleration noise are inferred per window), its spread fitted the
  same way around its own line; not a published baseline: it shows what the bank alone buys,
  and what a forecast starting from it (``ForecastConfig.start = "noise_bank"``) owes the rest of
  the model.
* ``pf``: the human model's particle forecast. The package's causal Kalman front end
  (:func:`~navintent_torch.data.smoothing.tracks_from_samples` with ``causal=True``, the ETH/UCY
  loader's settings) runs over the 8 observed positions only and gives 8 states and 7 controls;
  the model's filter starts on the first state and is updated with the 7 controls (each with the
  tracker's uncertainty of its state, as the evaluation harness passes it: ``position_std``, the
  front end's heading deviation, ``speed_std``); the forecast of ``n_samples`` particles starts from
  the last state with that uncertainty, or where the model's ``forecast.start`` says so from the
  last two observed positions (``"last_step"``) or the noise bank over all 8 (``"noise_bank"``).
  Point forecast: the particles' mean at each step, or their geometric median
  (``forecast.point = "median"``).

Scores per window and method (:mod:`navintent_torch.evaluation.sample_metrics`): ADE/FDE of the
point forecast; best-of-``best_of`` ADE/FDE over the first ``best_of`` samples (the samples are
independent draws, the PF's shuffled by :func:`shuffle_samples`, so the first 20 of the 2000 are
a random 20); Trajectron++'s KDE-NLL over all
``n_samples``; whether the true final position lies in the 90 % highest-density region of the
same kernel density; and the point forecast's error at every step.

Random streams: window ``w`` with seed ``s_w`` (:func:`~.protocol.window_seeds`) draws the
filter's and the forecast's numbers from ``TrajectoryRNG(s_w ^ PF_SALT)``, the CV samples from
``s_w ^ CV_SALT``, the coverage draws from ``s_w ^ COVERAGE_SALT`` and the order of the PF's
samples (:func:`shuffle_samples`) from ``s_w ^ ORDER_SALT``.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ...baselines.cv import CVBaseline
from ...data.eth_ucy import ETH_UCY_DEFAULTS
from ...data.smoothing import TrackConfig, tracks_from_samples
from ...inference.noise_bank import noise_bank_posterior
from ...inference.predictions import geometric_median
from ...inference.rng import TrajectoryRNG
from ..sample_metrics import best_of_n, kde_hdr_coverage, kde_nll
from .protocol import BenchmarkProtocol, Windows

__all__ = [
    "METHODS",
    "PF_VARIANTS",
    "is_pf",
    "BenchmarkConfig",
    "SceneContext",
    "score_chunk",
    "fit_cv_spread",
    "cv_forecast",
    "pf_forecast",
    "observe_windows",
    "PF_SALT",
    "CV_SALT",
    "COVERAGE_SALT",
    "ORDER_SALT",
    "SCORE_KEYS",
    "shuffle_samples",
]

METHODS = ("pf", "cv", "cv-bank")
"""The base methods; further particle-forecast variants are named ``pf-<variant>`` (see
:data:`PF_VARIANTS`) and need their model in :attr:`SceneContext.models`."""

PF_VARIANTS = (
    "pf-thesis",
    "pf-no-habit",
    "pf-no-persistence",
    "pf-no-goal-family",
    "pf-no-proposals",
    "pf-no-grids",
    "pf-no-spread",
    "pf-no-bank",
    "pf-no-bank-noise",
    "pf-mean-point",
)
"""Variants of ``pf``: the thesis's model beside the chosen one, and the fitted model with one part
switched off (:func:`navintent_torch.learn.fit_model.ablations`)."""


def is_pf(method: str) -> bool:
    """Whether ``method`` is a particle forecast of a human model (``pf`` or a ``pf-`` variant)."""
    return method == "pf" or method in PF_VARIANTS


"""The benchmark's methods (``waca`` needs known goals and ``bf`` cannot forecast 12 steps: not included)."""

PF_SALT = 0x5046
CV_SALT = 0x4356
COVERAGE_SALT = 0x434F56
ORDER_SALT = 0x4F5244
"""The stream of the shuffle that makes each window's PF samples exchangeable (:func:`pf_forecast`)."""

SCORE_KEYS = ("ade", "fde", "ade_best", "fde_best", "kde_nll", "coverage90")
"""Per-window scores of every method (plus ``step_err (C, n_pred)`` and ``kde_singular``)."""


@dataclass(frozen=True)
class BenchmarkConfig:
    """Sample counts and scoring settings.

    Attributes:
        n_samples: samples per window for the KDE-NLL (Trajectron++: 2000); also the PF's particles.
        best_of: samples of the best-of-N ADE/FDE (20), the first ``best_of`` of the ``n_samples``.
        log_pdf_floor: lower clamp of each step's KDE log-density (-20).
        coverage_level: probability of the highest-density region (0.9).
        coverage_draws: points drawn from the kernel density for the region's threshold.
        position_std: the tracker's position standard deviation (m) the PF starts from.
        speed_std: the tracker's speed standard deviation (m/s) the PF starts from (the heading's
            comes from the front end).
        seed: the benchmark seed (folded into every window's seed).
        chunk_size: windows per chunk (the unit of work and of progress).
    """

    n_samples: int = 2000
    best_of: int = 20
    log_pdf_floor: float = -20.0
    coverage_level: float = 0.9
    coverage_draws: int = 64
    position_std: float = 0.05
    speed_std: float = 0.1
    seed: int = 0
    chunk_size: int = 128

    def __post_init__(self):
        for k in ("n_samples", "best_of", "coverage_draws", "chunk_size"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{k} must be a positive int, got {v!r}")
        if self.n_samples < 2:
            raise ValueError(f"n_samples must be at least 2 (a kernel density), got {self.n_samples}")
        if self.best_of > self.n_samples:
            raise ValueError(f"best_of ({self.best_of}) cannot exceed n_samples ({self.n_samples})")
        if not 2 <= self.coverage_draws <= self.n_samples:
            raise ValueError(f"coverage_draws must lie in [2, n_samples], got {self.coverage_draws}")
        if not 0.0 < self.coverage_level < 1.0:
            raise ValueError(f"coverage_level must lie in (0, 1), got {self.coverage_level}")
        if not math.isfinite(self.log_pdf_floor):
            raise ValueError(f"log_pdf_floor must be finite, got {self.log_pdf_floor}")
        for k in ("position_std", "speed_std"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)}")


@dataclass
class SceneContext:
    """What one scene's chunks need: the protocol, the settings, the methods and what was fitted.

    Attributes:
        scene: the scene's name.
        protocol: the :class:`~.protocol.BenchmarkProtocol`.
        settings: the :class:`BenchmarkConfig`.
        methods: the methods to score (a subset of :data:`METHODS`).
        cv: the fitted CV spread (a :class:`~navintent_torch.baselines.cv.CVBaseline` whose
            per-horizon variances are used), needed for ``cv``.
        cv_bank: the same for ``cv-bank`` (fitted around the noise bank's line), needed for it.
        model: the :class:`~navintent_torch.inference.human_model.HumanModel`, needed for ``pf``.
        models: the models of the ``pf-`` variants, by method name.
    """

    scene: str
    protocol: BenchmarkProtocol
    settings: BenchmarkConfig
    methods: tuple
    cv: CVBaseline | None = None
    model: object | None = None
    models: dict | None = None
    cv_bank: CVBaseline | None = None

    def model_of(self, method: str):
        """The human model of a ``pf`` method."""
        return self.model if method == "pf" else (self.models or {}).get(method)

    def __post_init__(self):
        unknown = [m for m in self.methods if m not in METHODS and m not in PF_VARIANTS]
        if unknown or not self.methods:
            raise ValueError(
                f"unknown or no methods {list(self.methods)}; choose from {', '.join(METHODS + PF_VARIANTS)}"
            )
        if "cv" in self.methods and self.cv is None:
            raise ValueError("method cv needs a fitted CV spread (SceneContext.cv)")
        if "cv-bank" in self.methods and self.cv_bank is None:
            raise ValueError("method cv-bank needs a fitted spread around its line (SceneContext.cv_bank)")
        for m in self.methods:
            if not is_pf(m):
                continue
            mdl = self.model_of(m)
            if mdl is None:
                raise ValueError(f"method {m} needs a human model (SceneContext.model / models)")
            h = float(mdl.h)
            if abs(h - self.protocol.annotation_step) > 1e-9:
                raise ValueError(
                    f"the model's step h = {h} s differs from the annotation step "
                    f"{self.protocol.annotation_step} s; build it with h = {self.protocol.annotation_step}"
                )


# -- constant velocity ----------------------------------------------------------------------------


def _line(p: torch.Tensor, v: torch.Tensor, n_pred: int, step: float):
    """Mean ``(C, K, 2)``, heading cos/sin ``(C,)`` and velocity ``(C, 2)`` of the line from positions
    ``p (C, 2)`` (m) at velocities ``v (C, 2)`` (m/s); a line that does not move has heading 0."""
    t = step * torch.arange(1, n_pred + 1, dtype=p.dtype, device=p.device)
    mean = p[:, None, :] + t[None, :, None] * v[:, None, :]
    speed = torch.linalg.vector_norm(v, dim=-1)
    moving = speed > 0
    c = torch.where(moving, v[:, 0] / speed.clamp_min(1e-300), torch.ones_like(speed))
    s = torch.where(moving, v[:, 1] / speed.clamp_min(1e-300), torch.zeros_like(speed))
    return mean, c, s, v


def _cv_line(obs: torch.Tensor, n_pred: int, step: float):
    """:func:`_line` of the CV forecast from ``obs (C, n_obs, 2)``: the last position, the velocity
    of the last two."""
    return _line(obs[:, -1], (obs[:, -1] - obs[:, -2]) / step, n_pred, step)


def _bank_line(obs: torch.Tensor, n_pred: int, step: float):
    """:func:`_line` from the noise bank's mixture position and velocity over ``obs``."""
    p, v = noise_bank_posterior(obs, step).mean_state()
    return _line(p.to(obs.dtype), v.to(obs.dtype), n_pred, step)


_LINES = {"last_step": _cv_line, "noise_bank": _bank_line}
"""The lines of :func:`fit_cv_spread` and :func:`cv_forecast` (``cv`` and ``cv-bank``)."""


def _line_of(velocity: str):
    if velocity not in _LINES:
        raise ValueError(f"velocity must be one of {tuple(_LINES)}, got {velocity!r}")
    return _LINES[velocity]


def fit_cv_spread(
    train: Windows,
    protocol: BenchmarkProtocol = BenchmarkProtocol(),
    min_std: float = 0.05,
    velocity: str = "last_step",
) -> CVBaseline:
    """The CV forecast's error spread, fitted on training windows.

    For every training window and horizon ``k`` the error ``e = p_(n_obs+k) - x_k`` of the CV line
    (``velocity``: ``"last_step"``, the standard line; ``"noise_bank"``, ``cv-bank``'s) is split
    along (``e_par``) and across (``e_perp``) the line's velocity; the
    maximum-likelihood variances of a zero-mean Gaussian are ``mean(e_par^2)`` and
    ``mean(e_perp^2)`` per horizon (a window that did not move has heading 0).

    Args:
        train: the training windows (the other scenes' train/val files).
        protocol: the window protocol.
        min_std: floor (m) of each standard deviation.

    Returns:
        A :class:`~navintent_torch.baselines.cv.CVBaseline` with one ``(var_par, var_perp)`` per
        horizon ``k h``, ``k = 1..n_pred``, and the pooled rate model.
    """
    if len(train) < 2:
        raise ValueError(f"fit_cv_spread needs at least 2 training windows, got {len(train)}")
    step = protocol.annotation_step
    mean, c, s, _ = _line_of(velocity)(train.observed, protocol.n_pred, step)
    e = train.future - mean  # (W, K, 2)
    e_par = e[..., 0] * c[:, None] + e[..., 1] * s[:, None]
    e_perp = -e[..., 0] * s[:, None] + e[..., 1] * c[:, None]
    vp, vq = (e_par**2).mean(0), (e_perp**2).mean(0)
    t2 = (step * torch.arange(1, protocol.n_pred + 1, dtype=torch.float64)) ** 2
    W = len(train)
    return CVBaseline(
        rate_par=float(((e_par**2) / t2).mean().sqrt()),
        rate_perp=float(((e_perp**2) / t2).mean().sqrt()),
        min_std=min_std,
        horizons_s=tuple(step * k for k in range(1, protocol.n_pred + 1)),
        var_par=tuple(float(x) for x in vp),
        var_perp=tuple(float(x) for x in vq),
        n_samples=tuple([W] * protocol.n_pred),
    )


def cv_forecast(
    obs: torch.Tensor,
    seeds: torch.Tensor,
    cv: CVBaseline,
    protocol: BenchmarkProtocol,
    n_samples: int,
    velocity: str = "last_step",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The CV point forecast and samples.

    Args:
        obs: ``(C, n_obs, 2)`` observed positions (m).
        seeds: ``(C,)`` int64 window seeds.
        cv: the fitted spread (:func:`fit_cv_spread` with the same ``velocity``).
        protocol: the window protocol.
        n_samples: samples per window.
        velocity: the line, as :func:`fit_cv_spread`'s (``"noise_bank"``: ``cv-bank``).

    Returns:
        ``(point (C, K, 2), samples (C, S, K, 2))`` float64 (m).
    """
    step = protocol.annotation_step
    mean, c, s, _ = _line_of(velocity)(obs.double(), protocol.n_pred, step)
    sd = torch.tensor([cv.variances(step * k) for k in range(1, protocol.n_pred + 1)], dtype=torch.float64).sqrt()
    z = TrajectoryRNG(seeds ^ CV_SALT).randn((n_samples, 2), dtype=torch.float64)  # (C, S, 2)
    a = z[..., 0, None] * sd[None, None, :, 0]  # (C, S, K) along the velocity
    b = z[..., 1, None] * sd[None, None, :, 1]  # across
    dx = a * c[:, None, None] - b * s[:, None, None]
    dy = a * s[:, None, None] + b * c[:, None, None]
    return mean, mean[:, None] + torch.stack([dx, dy], -1)


# -- particle forecast --------------------------------------------------------------------------

_FRONT_END = TrackConfig(
    h=ETH_UCY_DEFAULTS["h"],
    accel_std=ETH_UCY_DEFAULTS["accel_std"],
    meas_std=ETH_UCY_DEFAULTS["meas_std"],
    speed_threshold=ETH_UCY_DEFAULTS["speed_threshold"],
    min_steps=2,
    causal=True,
)


def observe_windows(obs: torch.Tensor, protocol: BenchmarkProtocol = BenchmarkProtocol()):
    """The causal Kalman front end over the observed positions of each window, batched.

    Args:
        obs: ``(C, n_obs, 2)`` observed raw positions (m), ``annotation_step`` s apart.
        protocol: the window protocol (its step must be the front end's, 0.4 s).

    Returns:
        ``(states (C, n_obs, 4), controls (C, n_obs - 1, 2), heading_std (C, n_obs))`` float64:
        each window's causal estimates (the state at step ``k`` uses positions ``0..k`` of that
        window only), as the ETH/UCY loader makes them with ``causal=True``.
    """
    C, n, _ = obs.shape
    if abs(protocol.annotation_step - _FRONT_END.h) > 1e-12:
        raise ValueError(
            f"the front end runs on the 0.4 s annotation step, the protocol has {protocol.annotation_step}"
        )
    seg = torch.arange(C).repeat_interleave(n)
    times = (protocol.annotation_step * torch.arange(n, dtype=torch.float64)).repeat(C)
    tracks, _ = tracks_from_samples(
        seg, times, obs.double().reshape(C * n, 2), [str(i) for i in range(C)], _FRONT_END, "eth-ucy"
    )
    if len(tracks) != C or any(len(t) != n for t in tracks):
        raise RuntimeError(f"the front end returned {len(tracks)} tracks for {C} windows of {n} positions")
    states = torch.stack([t.states for t in tracks])
    controls = torch.stack([t.controls for t in tracks])
    hstd = torch.stack([t.heading_std for t in tracks])
    return states, controls, hstd


def shuffle_samples(samples: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
    """Each window's sample paths in a random order of its own (``TrajectoryRNG(seeds ^ ORDER_SALT)``).

    The scores take the first samples as a random draw of them (best-of-N's first ``best_of``, the
    coverage region's ``coverage_draws`` threshold draws), but a particle forecast's samples come
    out of resampling in ancestor order, so its first samples are the offspring of a few particles:
    unshuffled, the PF's coverage90 at 4.8 s read 0.94 where its whole sample set gave 0.91 (README).
    Whole paths move, so every step keeps its joint draw.

    Args:
        samples: ``(C, S, K, 2)`` sampled paths (m).
        seeds: ``(C,)`` int64 window seeds.

    Returns:
        ``(C, S, K, 2)``: for each window the same paths, permuted.
    """
    C, S = samples.shape[:2]
    if tuple(seeds.shape) != (C,):
        raise ValueError(f"seeds must be ({C},), got {tuple(seeds.shape)}")
    order = torch.argsort(TrajectoryRNG(seeds ^ ORDER_SALT).rand((S,), dtype=torch.float64), dim=-1)  # (C, S)
    return samples.gather(1, order.to(samples.device)[:, :, None, None].expand_as(samples))


def pf_forecast(
    obs: torch.Tensor,
    seeds: torch.Tensor,
    model,
    protocol: BenchmarkProtocol,
    settings: BenchmarkConfig,
    timings: dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The human model's particle forecast of each window.

    Args:
        obs: ``(C, n_obs, 2)`` observed positions (m).
        seeds: ``(C,)`` int64 window seeds.
        model: a :class:`~navintent_torch.inference.human_model.HumanModel` with step ``annotation_step``.
        protocol: the window protocol.
        settings: the benchmark settings (``n_samples`` particles, the start-state deviations).
        timings: optional dict to which ``front_end``, ``filter`` and ``forecast`` seconds are added.

    Returns:
        ``(point (C, K, 2), samples (C, S, K, 2))`` in the model's dtype (m); point: the particles'
        mean, or their geometric median where the model's ``forecast.point`` is ``"median"``;
        samples: each window's paths in a random order (:func:`shuffle_samples`).
    """
    timings = {} if timings is None else timings
    t0 = time.perf_counter()
    states, controls, hstd = observe_windows(obs, protocol)
    t1 = time.perf_counter()
    dtype = next((b.dtype for b in model.buffers() if b.is_floating_point()), torch.float32)
    states, controls = states.to(dtype), controls.to(dtype)
    C, n = hstd.shape
    pos = torch.full((C, n), settings.position_std, dtype=torch.float64)
    std = torch.stack([pos, pos, hstd, torch.full((C, n), settings.speed_std, dtype=torch.float64)], -1).to(dtype)
    rng = TrajectoryRNG(seeds ^ PF_SALT)
    belief = model.init(states[:, 0], generator=rng, state_std=std[:, 0])
    for k in range(protocol.n_obs - 1):  # loop over time
        belief = model.update(belief, states[:, k], controls[:, k], generator=rng, state_std=std[:, k])
    t2 = time.perf_counter()
    preds = model.predict(
        states[:, -1],
        belief,
        protocol.n_pred,
        generator=rng,
        state_std=std[:, -1],
        recent_xy=obs.to(dtype),
        recent_dt=protocol.annotation_step,
        n_particles=settings.n_samples,
    )
    samples = torch.stack([preds[k].states[..., :2] for k in range(1, protocol.n_pred + 1)], 2)  # (C, S, K, 2)
    samples = shuffle_samples(samples, seeds)
    t3 = time.perf_counter()
    for key, dt in (("front_end", t1 - t0), ("filter", t2 - t1), ("forecast", t3 - t2)):
        timings[key] = timings.get(key, 0.0) + dt
    point = samples.mean(1) if model.forecast.point == "mean" else geometric_median(samples.transpose(1, 2))
    return point, samples


# -- a chunk ----------------------------------------------------------------------------------


def _scores(point, samples, truth, seeds, settings: BenchmarkConfig) -> dict:
    err = torch.linalg.vector_norm(point.double() - truth, dim=-1)  # (C, K)
    ade_b, fde_b = best_of_n(samples, truth, settings.best_of)
    nll, singular, nll_steps = kde_nll(samples, truth, settings.log_pdf_floor, per_step=True)
    z = TrajectoryRNG(seeds ^ COVERAGE_SALT).randn((settings.coverage_draws, 2), dtype=torch.float64)
    cov = kde_hdr_coverage(samples[:, :, -1], truth[:, -1], z, settings.coverage_level)
    return {
        "ade": err.mean(-1).numpy(),
        "fde": err[:, -1].numpy(),
        "ade_best": ade_b.numpy(),
        "fde_best": fde_b.numpy(),
        "kde_nll": nll.numpy(),
        "nll_final": nll_steps[:, -1].numpy(),
        "kde_singular": singular.numpy(),
        "coverage90": cov.double().numpy(),
        "step_err": err.numpy(),
    }


def score_chunk(xy: torch.Tensor, seeds: torch.Tensor, context: SceneContext) -> dict:
    """Every method's scores on ``C`` windows.

    Args:
        xy: ``(C, n_obs + n_pred, 2)`` raw positions (m) of the windows.
        seeds: ``(C,)`` int64 window seeds.
        context: the scene's :class:`SceneContext`.

    Returns:
        ``{"n": C, "methods": {method: {score: (C,) numpy array, "step_err": (C, n_pred)}},
        "seconds": {phase: s}, "cpu_seconds": s}`` with the wall-clock phases ``front_end``,
        ``filter``, ``forecast`` (pf), ``cv`` and ``metrics``, and the process's CPU time for the
        chunk (all its threads: what the chunk costs on an idle machine).
    """
    p = context.protocol
    xy = torch.as_tensor(xy, dtype=torch.float64)
    seeds = torch.as_tensor(seeds, dtype=torch.int64)
    if xy.dim() != 3 or xy.shape[1] != p.window_len or xy.shape[2] != 2 or seeds.shape != (xy.shape[0],):
        raise ValueError(f"need xy (C, {p.window_len}, 2) and seeds (C,), got {tuple(xy.shape)}, {tuple(seeds.shape)}")
    obs, truth = xy[:, : p.n_obs], xy[:, p.n_obs :]
    cpu0 = time.process_time()
    seconds: dict = {}
    out = {}
    with torch.no_grad():
        for m in context.methods:
            t0 = time.perf_counter()
            if m in ("cv", "cv-bank"):
                bank = m == "cv-bank"
                point, samples = cv_forecast(
                    obs,
                    seeds,
                    context.cv_bank if bank else context.cv,
                    p,
                    context.settings.n_samples,
                    "noise_bank" if bank else "last_step",
                )
                seconds[m] = seconds.get(m, 0.0) + time.perf_counter() - t0
            else:
                point, samples = pf_forecast(obs, seeds, context.model_of(m), p, context.settings, seconds)
            t1 = time.perf_counter()
            out[m] = _scores(point, samples, truth, seeds, context.settings)
            seconds["metrics"] = seconds.get("metrics", 0.0) + time.perf_counter() - t1
    return {"n": int(xy.shape[0]), "methods": out, "seconds": seconds, "cpu_seconds": time.process_time() - cpu0}


def settings_dict(settings: BenchmarkConfig) -> dict:
    """The settings as a JSON-serialisable dict."""
    return asdict(settings)


def merge_chunks(results: list[dict], methods) -> dict:
    """Concatenate chunk results (in window order) into ``{method: {score: (W,) array}}``."""
    merged = {}
    for m in methods:
        merged[m] = {k: np.concatenate([r["methods"][m][k] for r in results]) for k in results[0]["methods"][m]}
    return merged
