"""The evaluation harness: every method run online along every track, scored at every horizon.

At each scored step ``t`` (after a warm-up of ``warmup`` observed steps, then every
``stride`` steps) each method has seen the track up to state ``t`` and predicts
the person's state ``k = H / h`` steps ahead for every horizon ``H`` (a whole number of
steps, else an error: :mod:`~navintent_torch.evaluation.horizons`); the
prediction is scored against what happened (``truth[t + k]``) wherever the track
lasts that long. Nothing is fitted on the tracks being scored: the CV noise scale,
WA-CA's goal set and speed, and the goal candidates that can seed our goal
particles come from ``train`` data, or from documented built-in defaults.

Scores (all in ``results.json``):

* ``ade`` / ``fde``: mean displacement error (m) of the predicted mean position,
  averaged over steps ``1..k`` (ADE) or at step ``k`` (FDE);
* ``nll``: negative log-likelihood (nats) of the true x-y position under the
  predicted distribution (kernel density for particles, exact for grids and
  Gaussians; see :mod:`navintent_torch.evaluation.metrics`);
* ``coverage90``: share of true positions inside the predicted 90 % highest-density region;
* ``de``: mean absolute error of the predicted mean in x, y, theta, v at 1 and 3 steps;
* ``seconds_per_step``: wall time of the method per trajectory and scored step
  (belief updates over the steps in between included);
* ``hygiene``: the loaders' counts for the data (``EvalData.stats``: ghost samples gated by the
  Kalman front end, segments dropped, gaps split, values clipped), ``null`` for simulated people.

A method that cannot predict a horizon (BF beyond 3 steps) leaves it out
(``null`` in the JSON), never a made-up number.
"""

from __future__ import annotations

import math
import textwrap
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from ..baselines import WACA, CVBaseline
from ..inference.filter import FilterConfig
from ..inference.human_model import ForecastConfig, HumanModel
from ..inference.predict import BF_MAX_STEPS, occupancy_grid, predict_bf
from ..inference.predictions import GaussianPrediction, GridPrediction, ParticlePrediction
from ..utils.validation import check_int
from .horizons import default_horizons, horizon_label, horizon_steps
from .metrics import coverage, nll, per_dimension_error

__all__ = ["EvalData", "EvalConfig", "evaluate", "literature_windows", "METHODS"]


METHODS = ("pf", "bf", "waca", "cv")


@dataclass
class EvalData:
    """Tracks to score, padded to a common length.

    Attributes:
        states: ``(B, T, 4)`` the states the methods observe (x [m], y [m], theta [rad], v [m/s]);
            for real data a causal (forward-only) estimate, so no method sees the future.
        controls: ``(B, T-1, 2)`` the observed controls (omega [rad/s], a [m/s^2]).
        truth: ``(B, T, 4)`` the states predictions are scored against (the smoothed track).
        mask: ``(B, T)`` bool, valid states (a prefix of each row).
        h: time step (s).
        names: ``B`` track names.
        dataset: data set name.
        state_std: optional ``(B, T, 4)`` standard deviations (m, m, rad, m/s) of the observed
            states (the tracker's uncertainty), which the PF starts its particles from; ``None``
            for exactly known states (synthetic data).
        stats: optional data-hygiene counts of the loads the tracks come from (ghosts gated,
            segments dropped, values clipped..., see
            :func:`~navintent_torch.workflows.evaluate.load_eval_data`); :func:`evaluate` reports them
            in its results (``"hygiene"``).
        measured: optional ``(B, T, 2)`` measured positions (m), causal like ``states``: what a
            model whose forecast starts from the last two measurements
            (``ForecastConfig.start == "last_step"``) or the noise bank over the latest ones
            (``"noise_bank"``) starts from; such a model needs them.
    """

    states: torch.Tensor
    controls: torch.Tensor
    truth: torch.Tensor
    mask: torch.Tensor
    h: float
    names: list
    dataset: str = "synthetic"
    state_std: torch.Tensor | None = None
    stats: dict | None = None
    measured: torch.Tensor | None = None

    def __post_init__(self):
        B, T = self.mask.shape
        if self.measured is not None and self.measured.shape != (B, T, 2):
            raise ValueError(f"measured must be (B, T, 2) = ({B}, {T}, 2), got {tuple(self.measured.shape)}")
        if self.states.shape != (B, T, 4) or self.truth.shape != (B, T, 4):
            raise ValueError(
                f"states and truth must be (B, T, 4) = ({B}, {T}, 4), got "
                f"{tuple(self.states.shape)} and {tuple(self.truth.shape)}"
            )
        if self.controls.shape != (B, max(T - 1, 0), 2):
            raise ValueError(f"controls must be ({B}, {T - 1}, 2), got {tuple(self.controls.shape)}")
        if len(self.names) != B:
            raise ValueError(f"{len(self.names)} names for {B} tracks")
        if not self.h > 0:
            raise ValueError(f"h must be positive, got {self.h}")

    @property
    def batch_size(self) -> int:
        return self.mask.shape[0]

    def index(self, idx) -> EvalData:
        names = (
            [self.names[i] for i in torch.as_tensor(idx).reshape(-1).tolist()]
            if not isinstance(idx, slice)
            else self.names[idx]
        )
        return EvalData(
            self.states[idx],
            self.controls[idx],
            self.truth[idx],
            self.mask[idx],
            self.h,
            names,
            self.dataset,
            None if self.state_std is None else self.state_std[idx],
            self.stats,
            None if self.measured is None else self.measured[idx],
        )

    @classmethod
    def from_synthetic(cls, batch) -> EvalData:
        """From a :class:`~navintent_torch.data.synthetic.SyntheticBatch` (observed = truth, exact controls)."""
        sm = batch.state_mask if not callable(batch.state_mask) else batch.state_mask()
        B = batch.states.shape[0]
        return cls(
            states=batch.states,
            controls=batch.controls,
            truth=batch.states,
            mask=sm,
            h=float(batch.h),
            names=[f"synthetic-{i}" for i in range(B)],
            dataset="synthetic",
        )

    @classmethod
    def from_tracks(
        cls,
        observed: list,
        truth: list | None = None,
        dataset: str = "",
        position_std: float = 0.05,
        speed_std: float = 0.1,
    ) -> EvalData:
        """From :class:`~navintent_torch.data.Track` lists; ``truth`` pairs with ``observed`` by position
        (same names and lengths), default the observed tracks themselves. ``state_std`` takes the
        tracks' per-step ``heading_std`` and the given position (m) and speed (m/s) deviations;
        ``measured`` the observed tracks' raw positions where they carry them (the loaders' do)."""
        from ..data import pad_measured, pad_tracks

        if not observed:
            raise ValueError("no tracks to evaluate")
        truth = observed if truth is None else truth
        if len(truth) != len(observed) or any(a.name != b.name or len(a) != len(b) for a, b in zip(observed, truth)):
            raise ValueError("observed and truth tracks do not pair up (names or lengths differ)")
        s, c, m, _ = pad_tracks(observed)
        st, _, _, _ = pad_tracks(truth)
        std = torch.zeros_like(s)
        std[..., 0] = position_std
        std[..., 1] = position_std
        std[..., 3] = speed_std
        for b, t in enumerate(observed):  # set-up only
            std[b, : len(t), 2] = t.heading_std.to(s.dtype)
            std[b, len(t) :, 2] = std[b, len(t) - 1, 2]
        return cls(
            states=s,
            controls=c,
            truth=st,
            mask=m,
            h=float(observed[0].h),
            names=[t.name for t in observed],
            dataset=dataset or observed[0].source,
            state_std=std,
            measured=pad_measured(observed),
        )


def literature_windows(data: EvalData, n_obs: int = 8, n_pred: int = 12, stride: int = 1) -> EvalData:
    """Cut every track into windows of ``n_obs + n_pred`` states (the ETH/UCY protocol:
    observe 8 steps, predict 12), starting every ``stride`` steps. Each window is a track of its own."""
    L = n_obs + n_pred
    rows, starts = [], []
    lengths = data.mask.sum(1)
    for b in range(data.batch_size):  # set-up only, not a hot path
        for s0 in range(0, int(lengths[b]) - L + 1, stride):
            rows.append(b)
            starts.append(s0)
    if not rows:
        raise ValueError(f"no track has {L} states for the {n_obs}+{n_pred} protocol")
    rows_t = torch.tensor(rows)
    idx = torch.tensor(starts)[:, None] + torch.arange(L)[None]
    st = data.states[rows_t[:, None], idx]
    tr = data.truth[rows_t[:, None], idx]
    ct = data.controls[rows_t[:, None], idx[:, :-1]]
    sd = None if data.state_std is None else data.state_std[rows_t[:, None], idx]
    me = None if data.measured is None else data.measured[rows_t[:, None], idx]
    names = [f"{data.names[b]}@{s0}" for b, s0 in zip(rows, starts)]
    return EvalData(
        st, ct, tr, torch.ones(len(rows), L, dtype=torch.bool), data.h, names, data.dataset, sd, data.stats, me
    )


def _recent_xy(d: EvalData, model, active: torch.Tensor, t: int):
    """``(A, n, 2)`` the measured positions up to ``t`` a model's forecast starts from, else ``None``:
    the two at ``t - 1, t`` for ``ForecastConfig.start == "last_step"`` (at ``t = 0`` the first one
    twice), the last ``window`` (fewer near a track's start) for ``"noise_bank"``."""
    fc = getattr(model, "forecast", None)
    if fc is None or fc.start not in ("last_step", "noise_bank"):
        return None
    if d.measured is None:
        raise ValueError(
            f"the model {getattr(model, 'name', '')!r} starts its forecast from the latest measured "
            f"positions (start {fc.start!r}), and the {d.dataset!r} data gives none (EvalData.measured)"
        )
    if fc.start == "noise_bank":
        return d.measured[active, max(t + 1 - fc.noise_bank.window, 0) : t + 1]
    return d.measured[active, max(t - 1, 0) : t + 1] if t > 0 else d.measured[active, 0:1].expand(-1, 2, -1)


@dataclass(frozen=True)
class EvalConfig:
    """Settings of :func:`evaluate`.

    Attributes:
        horizons: prediction horizons (s), each a whole number of the data's steps (checked by
            :func:`evaluate`, which refuses others with the nearest valid ones); None: the
            defaults for the data's step (:func:`~navintent_torch.evaluation.horizons.default_horizons`).
        methods: any of ``pf``, ``bf``, ``waca``, ``cv`` (and names given in ``extra_policies``).
        warmup: observed steps before the first scored prediction.
        stride: score every ``stride`` steps after the warm-up (1 = every step).
        n_particles: PF particles per prediction.
        batch_size: tracks evaluated together.
        seed: seed of every random draw (filter, PF, metrics).
        filter: the :class:`~navintent_torch.inference.filter.FilterConfig` of our method.
        goal_seed: ``"rings"`` (the filter's spread-out set around the person) or
            ``"train"`` (the goal candidates fitted on training data, as WA-CA's, each with
            ``goal_headings`` headings) for the initial goal particles; with ``"train"`` they are
            also the scene prior of the filter's re-draws and goal moves
            (:class:`~navintent_torch.inference.proposals.ProposalConfig`'s ``scene_fraction``,
            :class:`~navintent_torch.inference.moves.MoveConfig`).
        n_train_goals: WA-CA goal clusters fitted on training end points.
        goal_headings: headings per candidate goal when ``goal_seed == "train"``.
        coverage_samples: Monte-Carlo samples of the particle HDR threshold.
        coverage_particles: larger particle sets (BF) are resampled to this many for the
            coverage threshold only (NLL uses every particle).
        n_heatmaps: tracks for which heat maps are drawn.
        heatmap_horizons: horizons (s) of the heat maps, whole numbers of steps; None: the
            whole numbers of steps nearest 0.6 s and 1.6 s.
        waca_cell: WA-CA grid cell (m).
        pf_state_noise: start PF particles from the tracker's state uncertainty
            (``EvalData.state_std``) where the data has one.
    """

    horizons: tuple[float, ...] | None = None
    methods: tuple[str, ...] = METHODS
    warmup: int = 5
    stride: int = 5
    n_particles: int = 200
    batch_size: int = 64
    seed: int = 0
    filter: FilterConfig = field(default_factory=FilterConfig)
    goal_seed: str = "rings"
    n_train_goals: int = 8
    goal_headings: int = 4
    coverage_samples: int = 500
    coverage_particles: int = 2000
    n_heatmaps: int = 3
    heatmap_horizons: tuple[float, ...] | None = None
    waca_cell: float = 0.25
    pf_state_noise: bool = True

    def __post_init__(self):
        for name in ("horizons", "heatmap_horizons"):
            hs = getattr(self, name)
            if hs is None:
                continue
            if isinstance(hs, (str, bytes)) or not hasattr(hs, "__len__") or len(hs) == 0:
                raise ValueError(f"{name} must be a non-empty tuple of seconds or None (the defaults), got {hs!r}")
            for H in hs:
                if isinstance(H, bool) or not isinstance(H, (int, float)) or not math.isfinite(H) or H <= 0:
                    raise ValueError(f"{name} must be positive, finite numbers of seconds, got {H!r}")
            if len(set(hs)) != len(hs):
                raise ValueError(f"{name} lists a horizon twice: {tuple(hs)}")
        if isinstance(self.methods, str) or not self.methods:
            raise ValueError(f"methods must be a non-empty tuple of names, got {self.methods!r}")
        if len(set(self.methods)) != len(self.methods):
            dup = sorted({m for m in self.methods if list(self.methods).count(m) > 1})
            raise ValueError(f"methods lists {', '.join(dup)} more than once (each would be scored twice)")
        check_int(self.warmup, "warmup", 0)
        for name in (
            "stride",
            "n_particles",
            "batch_size",
            "n_train_goals",
            "goal_headings",
            "coverage_samples",
            "coverage_particles",
        ):
            check_int(getattr(self, name), name, 1)
        check_int(self.n_heatmaps, "n_heatmaps", 0)
        if not (isinstance(self.waca_cell, (int, float)) and math.isfinite(self.waca_cell) and self.waca_cell > 0):
            raise ValueError(f"waca_cell must be a positive number of metres, got {self.waca_cell!r}")
        if self.goal_seed not in ("rings", "train"):
            raise ValueError("goal_seed must be 'rings' or 'train'")


def _hkey(h: float) -> str:
    return horizon_label(h)


class _Fitted:
    """What is fitted on training data (or built-in defaults): CV, WA-CA, goal candidates."""

    def __init__(
        self,
        train: EvalData | None,
        config: EvalConfig,
        steps: list[int],
        h: float,
        reference_xy,
        goal_train: EvalData | None = None,
    ):
        self.notes = {}
        dtype = reference_xy.dtype
        if train is not None:
            lengths = train.mask.sum(1)
            states = [train.truth[b, : int(lengths[b])] for b in range(train.batch_size)]
            self.cv = CVBaseline.fit(states, h, steps)
            if goal_train is not None:  # goals live in the scored scene's frame: fit them there
                gl = goal_train.mask.sum(1)
                states = [goal_train.truth[b, : int(gl[b])] for b in range(goal_train.batch_size)]
                self.notes["goal_data"] = "separate goal-training tracks of the scored scene"
            ends = torch.stack([s[-1, :2] for s in states])
            K = max(1, min(config.n_train_goals, ends.shape[0]))
            goals = WACA.fit_goals(ends.double(), K, seed=config.seed).to(dtype)
            src = goal_train if goal_train is not None else train
            speeds = src.truth[..., 3][src.mask]
            speed = float(WACA.fit_speed(speeds.double()))
            self.notes.update(
                cv="fitted on training tracks (closed-form ML per horizon)",
                waca_goals=f"{K} k-means clusters of {ends.shape[0]} training end points",
                waca_speed=f"{speed:.3f} m/s, median training walking speed",
            )
        else:
            self.cv = CVBaseline.default()
            c = reference_xy.mean(0)
            g = torch.linspace(-4.0, 4.0, 3, dtype=dtype)
            goals = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2) + c
            speed = 1.2
            self.notes.update(
                cv="built-in default (CVBaseline.default())",
                waca_goals="built-in default: 3x3 grid, 4 m apart, centred on the mean first observed position",
                waca_speed="built-in default 1.2 m/s",
            )
        self.waca_goals = goals
        self.waca = WACA(goals, speed=max(speed, 0.3), h=h, cell=config.waca_cell)
        heads = torch.arange(config.goal_headings, dtype=dtype) * (2 * math.pi / config.goal_headings) - math.pi
        cand = torch.cat(
            [goals[:, None, :].expand(-1, heads.numel(), 2), heads[None, :, None].expand(goals.shape[0], -1, 1)], -1
        ).reshape(-1, 3)
        self.goal_candidates = cand


def evaluate(
    data: EvalData,
    policy,
    config: EvalConfig = EvalConfig(),
    train: EvalData | None = None,
    extra_policies: dict | None = None,
    progress: bool = True,
    heatmap_dir: str | Path | None = None,
    goal_train: EvalData | None = None,
) -> dict:
    """Run every method online along every track of ``data`` and score it.

    Args:
        data: the tracks to score (:class:`EvalData`).
        policy: the :class:`~navintent_torch.inference.human_model.HumanModel` of ``pf`` and ``bf``,
            or a :class:`~navintent_torch.model.policy.BoltzmannPolicy` (then with ``config.filter``,
            ``config.n_particles`` and ``config.pf_state_noise``).
        config: :class:`EvalConfig`.
        train: tracks to fit the baselines (and goal candidates) on; ``None`` = built-in defaults.
        extra_policies: ``{name: policy or HumanModel}`` of further PF variants (e.g. a learned
            residual, the thesis's model beside a fitted one), run like ``pf`` with their own filter.
        progress: tqdm bar over time steps.
        heatmap_dir: where to draw heat maps of the first tracks (``None`` = none).
        goal_train: optional tracks (in the scored tracks' world frame, never the scored ones) to
            fit WA-CA's goal set and speed and the goal candidates on, when ``train`` comes from
            elsewhere (ETH/UCY leave-one-scene-out: CV from the other scenes, goals from the
            scene's own earlier training split).

    Returns:
        The results dict (see the module docstring); ``write_report`` writes it with tables and figures.
    """
    extra_policies = dict(extra_policies or {})
    methods = list(config.methods)
    for m in methods:
        if m not in METHODS and m not in extra_policies:
            raise ValueError(f"unknown method {m!r}; choose from {METHODS + tuple(extra_policies)}")
    h = data.h
    model = _as_model(policy, config)
    extra_models = {k: _as_model(v, config) for k, v in extra_policies.items()}
    model_of_all = {"pf": model, "bf": model, **extra_models}
    for name, mod in [("pf", model)] + list(extra_models.items()):
        if abs(h - mod.h) > 1e-9:
            raise ValueError(f"the data's step h = {h} s differs from the model's h = {mod.h} s ({name})")
    # every horizon a whole number of steps (else an error naming the nearest ones), labelled as scored
    hsteps = {k * h: k for k in horizon_steps(config.horizons or default_horizons(h), h).values()}
    horizons = list(hsteps)
    if config.heatmap_horizons is None:
        heat_steps = sorted({max(1, round(0.6 / h)), max(1, round(1.6 / h))})
    else:
        heat_steps = list(horizon_steps(config.heatmap_horizons, h).values())
    k_max = max(hsteps.values())
    dtype = data.states.dtype
    fitted = _Fitted(train, config, sorted(hsteps.values()), h, data.states[:, 0, :2], goal_train)

    # accumulators: per method, per horizon lists
    acc = {
        m: {
            "err": {H: [] for H in horizons},
            "ade": {H: [] for H in horizons},
            "nll": {H: [] for H in horizons},
            "cov": {H: [] for H in horizons},
            "de": {1: [], 3: []},
            "seconds": 0.0,
            "pairs": 0,
        }
        for m in methods
    }
    heat = []
    gen = torch.Generator().manual_seed(config.seed)
    B_all, T = data.mask.shape
    n_chunks = math.ceil(B_all / config.batch_size)
    bar = None
    if progress:
        from ..utils.progress import progress_bar

        bar = progress_bar(total=n_chunks * T, desc=f"evaluate {data.dataset}", unit="step", leave=False)
    for ci in range(n_chunks):
        sl = slice(ci * config.batch_size, min(B_all, (ci + 1) * config.batch_size))
        d = data.index(sl)
        B = d.batch_size
        filters = {}
        beliefs = {}
        model_of = {}
        sd_all = d.state_std
        for m in methods:
            if m in ("pf", "bf"):
                model_of[m] = model
                key = "ours"
            elif m in extra_models:
                model_of[m] = extra_models[m]
                key = m
            else:
                continue
            if key not in filters:
                filters[key] = model_of[m]
                cand = fitted.goal_candidates if (config.goal_seed == "train") else None
                beliefs[key] = filters[key].init(
                    d.states[:, 0],
                    generator=gen,
                    goal_candidates=cand,
                    state_std=None if sd_all is None else sd_all[:, 0],
                )
        fkey = {m: ("ours" if m in ("pf", "bf") else m) for m in methods if m in model_of}
        # the training goals are also the scene prior of re-draws and goal moves (a model without a
        # scene share or moves does not use it)
        scene = fitted.goal_candidates if config.goal_seed == "train" else None
        waca_b = fitted.waca.init_belief(B, dtype=dtype) if "waca" in methods else None
        t_spent = {m: 0.0 for m in methods}
        t_filter = {k: 0.0 for k in filters}
        for t in range(T):
            if t > 0:
                valid = d.mask[:, t]
                for key, flt in filters.items():
                    t0 = time.perf_counter()
                    beliefs[key] = flt.update(
                        beliefs[key],
                        d.states[:, t - 1],
                        d.controls[:, t - 1],
                        mask=valid,
                        generator=gen,
                        state_std=None if sd_all is None else sd_all[:, t - 1],
                        scene_goals=scene,
                    )
                    t_filter[key] += time.perf_counter() - t0
                if waca_b is not None:
                    t0 = time.perf_counter()
                    waca_b = fitted.waca.update(waca_b, d.states[:, t - 1, :2], d.states[:, t, :2], valid=valid)
                    t_spent["waca"] += time.perf_counter() - t0
            if bar is not None:
                bar.update(1)
            if t < config.warmup or (t - config.warmup) % config.stride:
                continue
            active = d.mask[:, t].nonzero()[:, 0]
            if active.numel() == 0:
                continue
            z = d.states[active, t]
            truth = d.truth[active]
            valid_at = {
                k: (d.mask[active, t + k] if t + k < T else torch.zeros(active.numel(), dtype=torch.bool))
                for k in range(1, k_max + 1)
            }
            for m in methods:
                t0 = time.perf_counter()
                if m in fkey:
                    bel = beliefs[fkey[m]].index(active)
                    if m == "bf":
                        ks = [k for k in range(1, min(k_max, BF_MAX_STEPS) + 1)]
                        preds = predict_bf(model_of[m].policy, z, bel, ks, return_all_steps=True)
                    else:
                        sd = sd_all[active, t] if sd_all is not None else None
                        preds = model_of[m].predict(
                            z,
                            bel,
                            k_max,
                            generator=gen,
                            state_std=sd,
                            return_all_steps=True,
                            recent_xy=_recent_xy(d, model_of[m], active, t),
                        )
                elif m == "cv":
                    preds = {k: fitted.cv.predict(z, k, h) for k in range(1, k_max + 1)}
                else:  # waca
                    preds = fitted.waca.predict(waca_b[active], z[:, :2], list(range(1, k_max + 1)))
                t_spent[m] += time.perf_counter() - t0
                acc[m]["pairs"] += int(active.numel())
                point = model_of[m].forecast.point if m in fkey and hasattr(model_of[m], "forecast") else "mean"
                _score(acc[m], preds, truth, t, valid_at, hsteps, config, gen, point)
                if (
                    heatmap_dir is not None
                    and m == "pf"
                    and ci == 0
                    and len(heat) < config.n_heatmaps
                    and t >= config.warmup + config.stride
                ):
                    heat.extend(
                        _heat_items(
                            d,
                            active,
                            t,
                            preds,
                            beliefs["ours"].index(active),
                            heat_steps,
                            h,
                            config.n_heatmaps - len(heat),
                        )
                    )
        for m in methods:
            extra = t_filter.get(fkey.get(m, ""), 0.0)
            acc[m]["seconds"] += t_spent[m] + extra
    if bar is not None:
        bar.close()
    results = _summarize(acc, data, config, fitted, hsteps)
    results["models"] = {m: model_of_all[m].describe() for m in methods if m in model_of_all}
    if heatmap_dir is not None and heat:
        results["heatmaps"] = _draw_heatmaps(heat, Path(heatmap_dir), data.dataset)
    return results


def _as_model(policy, config: EvalConfig) -> HumanModel:
    """A :class:`HumanModel` as given, or a policy with the evaluation's filter and forecast settings."""
    if isinstance(policy, HumanModel):
        return policy
    return HumanModel(
        policy,
        config.filter,
        ForecastConfig(n_particles=config.n_particles, state_noise=config.pf_state_noise),
        name="pf",
    )


def _mean_state(pred):
    if isinstance(pred, ParticlePrediction):
        return pred.mean()
    if isinstance(pred, GaussianPrediction):
        return pred.state_mean
    return None


def _score(a, preds, truth, t, valid_at, hsteps, config, gen, point: str = "mean"):
    """Add one scored step's errors to the accumulators ``a`` of one method (``point``: the point
    forecast of every prediction, see :data:`~navintent_torch.inference.predictions.POINT_KINDS`)."""
    errs = {}
    for k, pred in preds.items():
        ok = valid_at[k]
        true_xy = truth[:, t + k, :2] if t + k < truth.shape[1] else None
        if true_xy is None:
            continue
        errs[k] = ((pred.point_xy(point) - true_xy).norm(dim=-1), ok)
    for H, k in hsteps.items():
        if k not in preds:
            continue
        ok = valid_at[k]
        if not bool(ok.any()):
            continue
        err_k = errs[k][0]
        a["err"][H].append(err_k[ok])
        path = torch.stack([errs[j][0] for j in range(1, k + 1)], -1)
        a["ade"][H].append(path[ok].mean(-1))
        pred = preds[k]
        true_xy = truth[:, t + k, :2]
        sub = _subset(pred, ok)
        a["nll"][H].append(nll(sub, true_xy[ok]))
        a["cov"][H].append(
            coverage(
                _thin(sub, config.coverage_particles, gen),
                true_xy[ok],
                0.9,
                n_samples=config.coverage_samples,
                generator=int(torch.randint(0, 2**31 - 1, (1,), generator=gen)),
            ).float()
        )
    for k in (1, 3):
        if k in preds and bool(valid_at[k].any()):
            ms = _mean_state(preds[k])
            ok = valid_at[k]
            if ms is None:  # grids: position only
                xy = preds[k].mean_xy()
                err = torch.full((int(ok.sum()), 4), float("nan"), dtype=xy.dtype)
                err[:, :2] = (xy[ok] - truth[ok, t + k, :2]).abs()
            else:
                err = per_dimension_error(ms[ok], truth[ok, t + k])
            a["de"][k].append(err)


def _thin(pred, m: int, gen):
    """A weighted particle set with more than ``m`` particles (BF's 35^k sequences) as ``m``
    equally weighted ones by systematic resampling, for the Monte-Carlo HDR threshold of
    ``coverage`` (its cost grows with samples x particles); other predictions pass through."""
    if not isinstance(pred, ParticlePrediction) or pred.states.shape[1] <= m:
        return pred
    B = pred.states.shape[0]
    w = pred.log_w.exp()
    cdf = torch.cumsum(w, -1)
    cdf = cdf / cdf[:, -1:]
    u = (torch.rand(B, 1, generator=gen, dtype=w.dtype) + torch.arange(m, dtype=w.dtype)) / m
    idx = torch.searchsorted(cdf, u.to(cdf.device)).clamp(max=w.shape[1] - 1)
    states = pred.states.gather(1, idx[..., None].expand(B, m, pred.states.shape[-1]))
    return ParticlePrediction(states, torch.full((B, m), -math.log(m), dtype=pred.log_w.dtype, device=w.device))


def _subset(pred, ok):
    if isinstance(pred, ParticlePrediction):
        return ParticlePrediction(pred.states[ok], pred.log_w[ok])
    if isinstance(pred, GaussianPrediction):
        return GaussianPrediction(pred.mean[ok], pred.cov[ok], None if pred.state_mean is None else pred.state_mean[ok])
    return GridPrediction(pred.log_p[ok], pred.x, pred.y)


def _summarize(acc, data, config, fitted, hsteps) -> dict:
    out_methods = {}
    n_pred = 0
    for m, a in acc.items():

        def agg(key, a=a):
            res = {}
            for H in hsteps:
                vals = a[key][H]
                res[_hkey(H)] = float(torch.cat(vals).mean()) if vals else None
            return res

        counts = {_hkey(H): int(sum(v.numel() for v in a["err"][H])) for H in hsteps}
        de = {}
        for k in (1, 3):
            if a["de"][k]:
                e = torch.cat(a["de"][k])
                de[str(k)] = {
                    name: (None if torch.isnan(e[:, i]).all() else float(e[:, i].mean()))
                    for i, name in enumerate(("x", "y", "theta", "v"))
                }
            else:
                de[str(k)] = None
        out_methods[m] = {
            "ade": agg("ade"),
            "fde": agg("err"),
            "nll": agg("nll"),
            "coverage90": agg("cov"),
            "de": de,
            "seconds_per_step": a["seconds"] / max(a["pairs"], 1),
            "n": counts,
        }
        n_pred = max(n_pred, max(counts.values()) if counts else 0)
    cfg = asdict(config)
    cfg["filter"] = asdict(config.filter)
    return {
        "dataset": data.dataset,
        "h": data.h,
        "n_tracks": data.batch_size,
        "n_predictions": n_pred,
        "horizons": [_hkey(H) for H in hsteps],
        "horizon_steps": {_hkey(H): k for H, k in hsteps.items()},
        "methods": out_methods,
        "fitted": fitted.notes,
        "config": cfg,
        "hygiene": data.stats,
    }


def _heat_items(d, active, t, preds, belief, ks, h, n):
    items = []
    for i in range(min(n, active.numel())):
        b = int(active[i])
        L = int(d.mask[b].sum())
        if any(k not in preds for k in ks):
            continue
        items.append(
            {
                "name": d.names[b],
                "t": t,
                "h": h,
                "particles": {k * h: preds[k].states[i, :, :2].clone() for k in ks},
                "goals": belief.goals[i].clone(),
                "goal_w": belief.goal_marginal()[i].clone(),
                "observed": d.states[b, : t + 1, :2].clone(),
                "future": d.truth[b, t:L, :2].clone(),
            }
        )
    return items


def _draw_heatmaps(items, out: Path, dataset: str) -> list:
    from ..utils.plotting import make_figure, plot_heatmap, save_figure

    paths = []
    for j, it in enumerate(items):
        hs = list(it["particles"])
        fig, axes = make_figure(1, len(hs), figsize=(5.5 * len(hs), 5))
        axes = list(axes.ravel()) if hasattr(axes, "ravel") else [axes]
        pts = torch.cat([it["observed"], it["future"]] + [p for p in it["particles"].values()])
        lo, hi = pts.min(0).values - 1.0, pts.max(0).values + 1.0
        span = float((hi - lo).max())
        c = (lo + hi) / 2
        xe = torch.linspace(float(c[0]) - span / 2, float(c[0]) + span / 2, 81, dtype=pts.dtype)
        ye = torch.linspace(float(c[1]) - span / 2, float(c[1]) + span / 2, 81, dtype=pts.dtype)
        for ax, H in zip(axes, hs):
            p = it["particles"][H]
            pred = ParticlePrediction(
                torch.cat([p, torch.zeros_like(p)], -1)[None],
                torch.full((1, p.shape[0]), -math.log(p.shape[0]), dtype=p.dtype),
            )
            occ = occupancy_grid(pred, xe, ye, bandwidth=0.1)[0]
            plot_heatmap(
                ax,
                occ,
                xe,
                ye,
                goals=it["goals"],
                goal_weights=it["goal_w"],
                true_path=it["future"],
                observed_path=it["observed"],
                title=f"{horizon_label(H)} s ahead",
            )
        # the long track name once, over the panels (wrapped), not in every panel's title
        when = f"t = {horizon_label(it['t'] * it['h'])} s (step {it['t']})" if "h" in it else f"step {it['t']}"
        fig.suptitle("\n".join(textwrap.wrap(f"{it['name']}, {when}", width=int(55 * len(hs)))), fontsize=11)
        paths.append(str(save_figure(fig, out / f"heatmap_{dataset}_{j}.png")))
    return paths
