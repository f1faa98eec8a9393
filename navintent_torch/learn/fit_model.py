"""Fitting a whole human model to training tracks (``navintent fit-model``), and its checkpoints.

:func:`fit_human_model` chooses, on training tracks only, every part of a
:class:`~navintent_torch.inference.human_model.HumanModel` that the thesis fixes by hand:

1. **the habit prior** ``p0(u | c)`` (:mod:`navintent_torch.model.habit`): its conditioning
   (state-free or Markov in the previous control, with or without speed bins, fixed ones or at
   quantiles of the training speeds) and pseudo-count,
   by the held-out log-likelihood of the validation controls under ``p0`` alone; counts from the
   fitting tracks (:mod:`navintent_torch.learn.habit`);
2. **the goal family and the preferred speed**: the TTR target (the goal pose at rest, or a
   pass-through goal position) and the table's ``v_max``;
3. **the goal proposals** (the share of particles placed where the motion points), **the beta and
   gamma grids** and **the goal walk / re-draw settings**;
4. **the (beta, gamma) prior**, by empirical-Bayes EM: the prior becomes the average posterior of
   the validation windows, a few times over;

2-4 by maximum marginal likelihood of the validation controls under the online filter (the
one-step predictive log-likelihood, :func:`model_control_log_likelihood`: empirical Bayes, one
coordinate at a time, each choice kept only if it raises the validation likelihood);

5. **the forecast's start and spread**: where the particles start (the tracker's estimate, or,
   where the data give the measured positions, the last two of them or the noise bank over the
   last eight, :mod:`~navintent_torch.inference.noise_bank`), the factor on the tracker's start
   uncertainty, a small heavy-tailed share of the particles (and, for a Markov habit, its context
   at the first step; a Gaussian jitter of the sampled controls only where ``control_jitters``
   offers one, and the bank's process noise only where ``bank_accel_scales`` does, neither by
   default), one at a time, by the particle forecast on the validation truth:
   the candidate whose 90 % regions miss the coverage band (``coverage_band``, 0.85-0.95) least at
   the worst horizon, where the misses differ by more than one standard error of the validation
   coverage (:func:`coverage_bin`), else the lower NLL over the horizons (:func:`_forecast_better`);
6. **the habit's kind and the beta grid once more**, in the same order, each pair of a kind's best
   prior of 1. (and, with ``habit_speed_quantiles`` or ``habit_pool_chains``, its best at quantile
   speed bins or with a pooled chain) and a beta grid with its own spread tuned as in 5. (the one-step likelihood of the
   tracker's noisy controls favours a Markov prior and a large beta, which forecast worse over
   many steps);
7. **the point forecast**: the particles' mean or their geometric median, by the validation ADE
   over the whole predicted path.

The validation split is the last ``val_fraction`` of each training recording (or the given
validation tracks); nothing of the data a model is scored on is used. Every choice and its
score are kept in ``HumanModel.info["fit"]``. :func:`save_human_model` / :func:`load_human_model`
write and read the model with its metadata; loading refuses a file whose content was changed
(a checksum over everything loaded), non-finite numbers, another format or version, or a table
that differs from the one the model was fitted with.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace

import torch

from ..data import common_step, pad_measured, pad_tracks, split_tracks_by_time
from ..inference.controls import control_log_likelihood
from ..inference.filter import FilterConfig
from ..inference.human_model import FORECAST_STARTS, HABIT_STARTS, ForecastConfig, HumanModel
from ..inference.predictions import POINT_KINDS
from ..inference.proposals import ProposalConfig
from ..inference.rng import TrajectoryRNG
from ..model.habit import HabitConfig, HabitPrior
from ..model.policy import BoltzmannPolicy
from ..model.ttr import PRESETS, TTRTable, load_or_build
from ..model.value import QFunction
from .habit import check_quantile_levels, fit_habit, habit_log_likelihood, speed_quantile_edges

# the checkpoints' home is .model_checkpoints; re-exported here (same names from the same places)
from .model_checkpoints import MODEL_FORMAT, MODEL_VERSION, _jsonable, _tuples, load_human_model, save_human_model

__all__ = [
    "FitModelConfig",
    "FitData",
    "fit_data",
    "fit_human_model",
    "ablations",
    "ABLATIONS",
    "model_control_log_likelihood",
    "save_human_model",
    "coverage_bin",
    "load_human_model",
    "MODEL_FORMAT",
    "MODEL_VERSION",
    "thesis_model",
]


@dataclass(frozen=True)
class FitModelConfig:
    """The search space and sizes of :func:`fit_human_model`.

    Attributes:
        val_fraction: share of each training recording (its last part) held out for the choices.
        episode: cut the tracks into pieces of this many states, each filtered from its own start
            (the ETH/UCY protocol: 20 = 8 observed + 12 predicted); ``None`` keeps whole tracks.
        observed: states the filter sees before a forecast when ``episode`` is set (8 on ETH/UCY).
        max_pieces: at most this many fitting and validation pieces (a seeded subsample).
        habit_kinds, habit_speed_edges, pseudo_counts: the habit prior's candidates.
        habit_speed_quantiles: further speed-bin candidates of the habit, each a set of quantile
            levels of the habit's fitting speeds (:func:`~navintent_torch.learn.habit.speed_quantile_edges`;
            say ``((0.25, 0.5, 0.75),)`` for the quartiles), so the bins follow the people at hand
            (a shopper at 0.25 m/s, a street walker at 1.3 m/s) where the fixed
            ``habit_speed_edges`` suit one of them. Step 1 ranks them with the rest; step 6
            forecasts each kind's best prior at the fixed edges and its best at quantile bins.
            Default ``()``, none: measured as not helping (README, "What did not help").
        habit_pool_chains: for a Markov habit with speed bins, whether its previous-control rows
            are counted over all bins together (``HabitConfig.pool_chain``): ``(False,)`` (the
            default) a chain per bin, ``(True,)`` one pooled chain, ``(False, True)`` both, each a
            candidate of step 1 and its own kind in step 6. Measured as not helping (README).
        habit_persistences: a Markov habit's persistence candidates (``HabitConfig.persistence``):
            step 1 counts the plain chain (1); each other value is one more habit of step 6, chosen
            by its forecast like the kinds.
        targets, v_maxes: TTR goal families (``"pose"``, ``"position"``) and preferred top speeds (m/s).
        motion_fractions: shares of goal particles proposed from the motion.
        beta_grids, gamma_grids: candidate hypothesis grids.
        walks: candidate ``(walk_sigma, zeta_threshold)`` pairs.
        em_iterations: EM steps for the (beta, gamma) prior.
        habit_em_iterations: candidates (step 1, by the same held-out likelihood) for the EM
            iterations of the habit's counts (:func:`~navintent_torch.learn.habit.fit_habit`); 0 (the
            default, alone) shares each control among its grid corners by the bilinear weights. More
            iterations raise the likelihood of the smoothed validation controls by about 0.2 nats
            but forecast worse (README, "What did not help"), so they are not searched by default.
        cell_jitters: candidates for ``ForecastConfig.cell_jitter`` (tuned with the spread, step 5);
            by default only off (the same README section).
        noise_scales, control_jitters, tail_fractions, tail_scale: the forecast's spread candidates.
            ``control_jitters`` is by default only ``(0, 0)``: where a fit chose a jitter (0.3 rad/s,
            0.2 m/s^2) on its own validation windows, the same fit without it forecast a training
            place it had not seen better in ADE, FDE and NLL in 6 of 7 cases (README, "Choosing with
            a place held out"); pass more candidates to search it.
        bank_accel_scales: candidates for ``ForecastConfig.bank_accel_scale`` (the noise bank's
            acceleration noise kicking the forecast's particles), tuned with the spread where the
            start is the noise bank's; by default only 0 (none): opt-in until measured (README,
            "The noise bank's process noise").
        starts: where the forecast may start (``ForecastConfig.start``), tried where the data
            give the measured positions; the noise bank's start (``"noise_bank"``) is among them
            by default since the nested check of README's "The noise bank".
        habit_starts: a Markov habit's context at the forecast's first step
            (``ForecastConfig.habit_start``), tuned with the spread.
        points: candidate point forecasts (``ForecastConfig.point``), chosen last by the validation
            ADE over the whole predicted path.
        coverage_band: ``(low, high)``: the spread (and the habit and beta grid of step 6) is chosen
            by the validation forecast NLL among candidates whose 90 % regions cover within the band
            at every horizon; a candidate nearer the band by more than the tolerance below beats one
            farther out, closer ones go to the NLL (:func:`_forecast_better`, not a ranking).
            ``None``: by the NLL alone.
        coverage_tolerance: misses of the band closer than this are a tie, left to the NLL (the
            validation coverage is itself an estimate).
        coverage_se_factor: and closer than this many standard errors of a 90 % coverage
            estimated from the ``n`` validation predictions scored at a horizon,
            ``sqrt(0.9 * 0.1 / n)`` (0.024 for 150 windows, 0.011 for 800): a difference the
            validation set cannot tell apart does not override the NLL (:func:`coverage_bin`,
            :func:`_forecast_better`). 0 gives the fixed ``coverage_tolerance`` alone, under which
            a 0.7 % coverage difference at one horizon chose a model 0.3 nats worse in NLL and
            0.2 m in ADE (README, "Choosing with a place held out").
            With ``episode`` set the predictions are disjoint windows and ``n`` their number; with
            ``episode = None`` they are every ``spread_every``-th state of whole tracks, which are
            correlated, so the standard error is understated there (SFU-Store-Nav's quick fit: 26
            predictions at 4.8 s along one validation track, a tolerance of 0.059).
        coverage_selection: how a search keeps candidates: ``"sequential"`` (default): each
            candidate in turn replaces the best so far where :func:`_forecast_better` says so (not
            transitive: the search may drift and depends on the order); ``"anchored"``: each
            coordinate of step 5, and step 6's pairs, keep the lowest NLL among the candidates
            (the current one included) whose miss is within the tolerance of the smallest miss
            among them (:func:`_select_forecast`; opt-in, README "The noise bank").
        spread_particles: forecast particles while choosing the spread.
        spread_passes: at most this many passes of the spread's coordinate ascent (step 5 and each
            candidate of step 6), fewer where a pass changes nothing (1: one pass, as before).
        spread_every: forecast at every ``spread_every``-th state of whole validation tracks
            (``episode = None``).
        horizons: forecast horizons (s) of the spread criterion (``None``: one step, a quarter, half
            and all of 4.8 s, or of the episode's predicted steps).
        preset: TTR table size (``TTRConfig`` of ``PRESETS[preset]`` with each target and ``v_max``).
        seed: every random draw.
    """

    val_fraction: float = 0.25
    episode: int | None = None
    observed: int = 8
    max_pieces: int = 400
    habit_kinds: tuple[str, ...] = ("state_free", "markov")
    habit_speed_edges: tuple[tuple[float, ...], ...] = ((), (0.4, 0.9, 1.4))
    habit_speed_quantiles: tuple[tuple[float, ...], ...] = ()
    habit_pool_chains: tuple[bool, ...] = (False,)
    pseudo_counts: tuple[float, ...] = (0.5, 5.0)
    habit_persistences: tuple[float, ...] = (1.0, 0.75, 0.5)
    habit_em_iterations: tuple[int, ...] = (0,)
    targets: tuple[str, ...] = ("pose", "position")
    v_maxes: tuple[float, ...] = (2.2, 1.6)
    motion_fractions: tuple[float, ...] = (0.0, 0.5, 0.9)
    beta_grids: tuple[tuple[float, ...], ...] = ((0.1, 10.0), (0.0, 1.0, 10.0), (0.0, 1.0))
    gamma_grids: tuple[tuple[float, ...], ...] = ((0.9, 0.99),)
    walks: tuple[tuple[tuple[float, float, float], float], ...] = (
        ((0.2, 0.2, 0.1), 0.8),
        ((0.05, 0.05, 0.05), math.inf),
    )
    em_iterations: int = 5
    noise_scales: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)
    control_jitters: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    cell_jitters: tuple[bool, ...] = (False,)
    tail_fractions: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2)
    tail_scale: float = 4.0
    bank_accel_scales: tuple[float, ...] = (0.0,)
    starts: tuple[str, ...] = ("tracker", "last_step", "noise_bank")
    habit_starts: tuple[str, ...] = ("tracker", "marginal")
    points: tuple[str, ...] = ("mean", "median")
    coverage_band: tuple[float, float] | None = (0.85, 0.95)
    coverage_tolerance: float = 0.005
    coverage_se_factor: float = 1.0
    coverage_selection: str = "sequential"
    spread_particles: int = 200
    spread_passes: int = 3
    spread_every: int = 5
    horizons: tuple[float, ...] | None = None
    preset: str = "default"
    seed: int = 0

    def __post_init__(self):
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction}")
        if self.episode is not None and (not isinstance(self.episode, int) or self.episode < self.observed + 1):
            raise ValueError(f"episode must be None or an int > observed = {self.observed}, got {self.episode!r}")
        if not isinstance(self.max_pieces, int) or self.max_pieces < 1:
            raise ValueError(f"max_pieces must be a positive int, got {self.max_pieces!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        for name in (
            "targets",
            "v_maxes",
            "motion_fractions",
            "beta_grids",
            "gamma_grids",
            "walks",
            "noise_scales",
            "control_jitters",
            "tail_fractions",
            "habit_kinds",
            "habit_speed_edges",
            "pseudo_counts",
            "starts",
        ):
            if len(getattr(self, name)) == 0:
                raise ValueError(f"{name} needs at least one candidate")
        if len(self.habit_pool_chains) == 0 or any(not isinstance(x, bool) for x in self.habit_pool_chains):
            raise ValueError(
                f"habit_pool_chains must be a non-empty selection of (False, True), got {self.habit_pool_chains}"
            )
        for qs in self.habit_speed_quantiles:
            check_quantile_levels(qs, "habit_speed_quantiles")
        if len(self.bank_accel_scales) == 0 or any(
            isinstance(x, bool) or not (float(x) >= 0 and math.isfinite(float(x))) for x in self.bank_accel_scales
        ):
            raise ValueError(
                f"bank_accel_scales must be a non-empty tuple of finite values >= 0, got {self.bank_accel_scales}"
            )
        if any(x not in FORECAST_STARTS for x in self.starts):
            raise ValueError(f"starts must be drawn from {FORECAST_STARTS}, got {self.starts}")
        if len(self.habit_persistences) == 0 or any(
            isinstance(x, bool) or not 0.0 <= x <= 1.0 for x in self.habit_persistences
        ):
            raise ValueError(
                f"habit_persistences must be a non-empty selection of [0, 1], got {self.habit_persistences}"
            )
        if isinstance(self.spread_passes, bool) or not isinstance(self.spread_passes, int) or self.spread_passes < 1:
            raise ValueError(f"spread_passes must be a whole number >= 1, got {self.spread_passes!r}")
        if len(self.habit_em_iterations) == 0 or any(
            isinstance(x, bool) or not isinstance(x, int) or x < 0 for x in self.habit_em_iterations
        ):
            raise ValueError(f"habit_em_iterations must be whole numbers >= 0, got {self.habit_em_iterations}")
        if len(self.cell_jitters) == 0 or any(not isinstance(x, bool) for x in self.cell_jitters):
            raise ValueError(f"cell_jitters must be a non-empty selection of (False, True), got {self.cell_jitters}")
        if len(self.habit_starts) == 0 or any(x not in HABIT_STARTS for x in self.habit_starts):
            raise ValueError(f"habit_starts must be a non-empty selection of {HABIT_STARTS}, got {self.habit_starts}")
        if len(self.points) == 0 or any(x not in POINT_KINDS for x in self.points):
            raise ValueError(f"points must be a non-empty selection of {POINT_KINDS}, got {self.points}")
        if self.coverage_band is not None:
            lo, hi = self.coverage_band
            if not 0.0 <= lo < hi <= 1.0:
                raise ValueError(
                    f"coverage_band must be (low, high) with 0 <= low < high <= 1, got {self.coverage_band}"
                )
        if not (self.coverage_tolerance > 0 and math.isfinite(self.coverage_tolerance)):
            raise ValueError(f"coverage_tolerance must be finite and > 0, got {self.coverage_tolerance}")
        if self.coverage_selection not in ("sequential", "anchored"):
            raise ValueError(f"coverage_selection must be 'sequential' or 'anchored', got {self.coverage_selection!r}")
        if isinstance(self.coverage_se_factor, bool) or not (
            isinstance(self.coverage_se_factor, (int, float)) and 0 <= self.coverage_se_factor < math.inf
        ):
            raise ValueError(f"coverage_se_factor must be a finite number >= 0, got {self.coverage_se_factor!r}")

    def with_overrides(self, overrides: dict) -> FitModelConfig:
        """A copy with ``overrides`` (``{field: value}``, e.g. parsed JSON: lists are taken as tuples)
        laid over it.

        Raises:
            ValueError: not a dict, a name that is not a field (listing the fields), or a value the
                config refuses (its message).
        """
        if not isinstance(overrides, dict):
            raise ValueError(f"overrides must be an object of FitModelConfig fields, got {overrides!r}")
        from dataclasses import fields

        known = {f.name for f in fields(FitModelConfig)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise ValueError(f"unknown FitModelConfig field(s) {bad}; choose from {sorted(known)}")
        try:
            return replace(self, **{k: _tuples(v) for k, v in overrides.items()})
        except TypeError as e:
            raise ValueError(str(e)) from None


def thesis_model(table: TTRTable | None = None, h: float = 0.2) -> HumanModel:
    """The thesis's configuration, unchanged (:meth:`HumanModel.thesis`)."""
    return HumanModel.thesis(table, h=h)


# -- the criterion ---------------------------------------------------------------------------------
@dataclass
class FitData:
    """Padded pieces of tracks for :func:`fit_human_model`: what the model observes and what it is scored on.

    Attributes:
        states: ``(B, T, 4)`` observed states (m, m, rad, m/s); controls: ``(B, T-1, 2)`` (rad/s, m/s^2).
        truth: ``(B, T, 4)`` the states forecasts are scored against.
        mask: ``(B, T)`` bool valid states (a prefix per row).
        state_std: ``(B, T, 4)`` the tracker's standard deviations (m, m, rad, m/s).
        names: ``B`` names.
        n_obs: where only the first ``n_obs`` states are observed (windows of the standard protocol:
            8), the controls after them do not count in the likelihoods and only ``truth`` is used
            beyond; ``None``: every state is observed.
        measured: optional ``(B, T, 2)`` measured positions (m) where the raw measurements are
            known (the standard benchmark's windows): with them the fit also chooses where the
            forecast starts (``ForecastConfig.start``).
    """

    states: torch.Tensor
    controls: torch.Tensor
    truth: torch.Tensor
    mask: torch.Tensor
    state_std: torch.Tensor
    names: list
    n_obs: int | None = None
    measured: torch.Tensor | None = None

    @property
    def n(self) -> int:
        return self.states.shape[0]


def fit_data(
    observed: list, truth: list, episode: int | None = None, max_pieces: int = 400, seed: int = 0, dtype=torch.float32
) -> FitData:
    """:class:`FitData` from paired :class:`~navintent_torch.data.Track` lists: whole tracks, or pieces of
    ``episode`` states; at most ``max_pieces`` (a seeded subsample). ``state_std`` follows
    :meth:`EvalData.from_tracks <navintent_torch.evaluation.harness.EvalData.from_tracks>` (0.05 m,
    the track's heading std, 0.1 m/s)."""
    obs, tru = list(observed), list(truth)
    if episode:
        o2, t2 = [], []
        for a, b in zip(obs, tru):
            for s0 in range(0, len(a) - episode + 1, episode):
                o2.append(a.slice(s0, s0 + episode, f"{a.name}#{s0}"))
                t2.append(b.slice(s0, s0 + episode, f"{b.name}#{s0}"))
        obs, tru = o2, t2
    if not obs:
        raise ValueError(f"no training track has {episode} states" if episode else "no training tracks")
    if len(obs) > max_pieces:
        g = torch.Generator().manual_seed(seed)
        keep = torch.randperm(len(obs), generator=g)[:max_pieces].sort().values.tolist()
        obs, tru = [obs[i] for i in keep], [tru[i] for i in keep]
    s, c, m, _ = pad_tracks(obs)
    st, _, _, _ = pad_tracks(tru)
    std = torch.zeros_like(s)
    std[..., 0] = 0.05
    std[..., 1] = 0.05
    std[..., 3] = 0.1
    for b, t in enumerate(obs):  # set-up only
        std[b, : len(t), 2] = t.heading_std.to(s.dtype)
        std[b, len(t) :, 2] = std[b, len(t) - 1, 2]
    meas = pad_measured(obs)
    return FitData(
        s.to(dtype),
        c.to(dtype),
        st.to(dtype),
        m,
        std.to(dtype),
        [t.name for t in obs],
        measured=None if meas is None else meas.to(dtype),
    )


def model_control_log_likelihood(
    model: HumanModel,
    states: torch.Tensor,
    controls: torch.Tensor,
    mask: torch.Tensor | None = None,
    state_std: torch.Tensor | None = None,
    seed: int = 0,
) -> torch.Tensor:
    """One-step predictive log-likelihood (nats) of each observed control under ``model``'s online filter.

    At step ``t`` the belief built from the controls before ``t`` gives ``Pbar(u) = sum_h w(h)
    P(u | z_t, c_t; h)`` (the habit prior's context ``c_t`` included); the result is ``log
    Pbar(u_t)`` (bilinear interpolation of continuous controls), then the belief is updated
    with ``u_t``. The product over a track is its marginal likelihood under the model.

    Args:
        model: the :class:`HumanModel`.
        states: ``(B, T, 4)`` observed states; controls: ``(B, T-1, 2)`` continuous controls.
        mask: ``(B, T)`` valid states (a prefix per row); ``state_std``: ``(B, T, 4)`` tracker std.
        seed: seeds per-trajectory streams (trajectory ``b``: ``seed + b``).

    Returns:
        ``(B, T-1)`` log-likelihoods, 0 where a control does not count.
    """
    B, T = states.shape[:2]
    pol, flt = model.policy, model.filter
    dtype = pol.controls.dtype
    mask = torch.ones(B, T, dtype=torch.bool) if mask is None else mask
    states = torch.where(mask[..., None], states.to(dtype), torch.zeros_like(states, dtype=dtype))
    cm = mask[:, :-1] & mask[:, 1:]
    controls = torch.where(cm[..., None], controls.to(dtype), torch.zeros_like(controls, dtype=dtype))
    rng = TrajectoryRNG(torch.arange(B, dtype=torch.int64) + int(seed))
    sd = None if state_std is None else state_std.to(dtype)
    belief = model.init(states[:, 0], rng, state_std=None if sd is None else sd[:, 0])
    out = []
    with torch.no_grad():
        for t in range(T - 1):
            lp = pol.log_probs_grid(
                states[:, t], belief.goals, belief.betas, belief.gammas, prev_controls=belief.last_control
            )
            log_pred = torch.logsumexp(belief.log_w[..., None] + lp, dim=(1, 2, 3))  # (B, U)
            ll = control_log_likelihood(
                log_pred, controls[:, t], flt.omegas, flt.accels, model.config.control_tolerance
            )
            out.append(torch.where(cm[:, t], ll, torch.zeros_like(ll)))
            belief = model.update(
                belief,
                states[:, t],
                controls[:, t],
                mask=cm[:, t],
                generator=rng,
                state_std=None if sd is None else sd[:, t],
            )
    return torch.stack(out, 1) if out else states.new_zeros(B, 0)


def _observed_mask(p: FitData) -> torch.Tensor:
    if p.n_obs is None:
        return p.mask
    return p.mask & (torch.arange(p.mask.shape[1]) < p.n_obs)[None, :]


def _mean_ll(model: HumanModel, p: FitData, seed: int) -> float:
    m = _observed_mask(p)
    ll = model_control_log_likelihood(model, p.states, p.controls, m, p.state_std, seed)
    n = int((m[:, :-1] & m[:, 1:]).sum())
    return float(ll.sum()) / max(n, 1)


def _posterior_bg(model: HumanModel, p: FitData, seed: int) -> torch.Tensor:
    """``(Nb, Ng)`` average over the pieces of the filter's final (beta, gamma) posterior."""
    B, T = p.mask.shape
    rng = TrajectoryRNG(torch.arange(B, dtype=torch.int64) + int(seed))
    dtype = model.policy.controls.dtype
    om = _observed_mask(p)
    cm = om[:, :-1] & om[:, 1:]
    bel = model.init(p.states[:, 0].to(dtype), rng, state_std=p.state_std[:, 0])
    with torch.no_grad():
        for t in range(T - 1):
            c = torch.where(cm[:, t, None], p.controls[:, t], torch.zeros_like(p.controls[:, t]))
            bel = model.update(bel, p.states[:, t], c, mask=cm[:, t], generator=rng, state_std=p.state_std[:, t])
    return torch.logsumexp(bel.log_w, dim=1).exp().mean(0).double()


def _forecast_score(model: HumanModel, p: FitData, cfg: FitModelConfig, episode: int | None, seed: int) -> dict:
    """The particle forecast's mean NLL and 90 % coverage on the validation pieces (every horizon)."""
    from ..evaluation.harness import EvalConfig, EvalData, evaluate, literature_windows

    h = model.h
    data = EvalData(p.states, p.controls, p.truth, p.mask, h, list(p.names), "fit", p.state_std, measured=p.measured)
    if episode:
        n_obs = cfg.observed
        n_pred = episode - n_obs
        data = literature_windows(data, n_obs, n_pred, stride=episode)
        hs = cfg.horizons or tuple(
            sorted({round(h * k, 6) for k in (1, max(1, n_pred // 4), max(1, n_pred // 2), n_pred)})
        )
        ec = EvalConfig(
            horizons=hs,
            methods=("pf",),
            warmup=n_obs - 1,
            stride=10_000,
            seed=seed,
            coverage_samples=200,
            batch_size=256,
        )
    else:
        K = max(1, int(round(4.8 / h)))
        hs = cfg.horizons or tuple(sorted({round(h * k, 6) for k in (1, max(1, K // 4), max(1, K // 2), K)}))
        ec = EvalConfig(
            horizons=hs,
            methods=("pf",),
            warmup=5,
            stride=cfg.spread_every,
            seed=seed,
            coverage_samples=200,
            batch_size=256,
        )
    res = evaluate(data, model, ec, progress=False)
    r = res["methods"]["pf"]
    nll = [v for v in r["nll"].values() if v is not None]
    cov = [v for v in r["coverage90"].values() if v is not None]
    ade = [v for v in r["ade"].values() if v is not None]
    band = cfg.coverage_band
    miss = 0.0 if band is None or not cov else max(max(0.0, band[0] - c, c - band[1]) for c in cov)
    n = min((k for H, k in r["n"].items() if r["coverage90"].get(H) is not None), default=0)
    return {
        "nll": sum(nll) / len(nll),
        "coverage90": dict(r["coverage90"]),
        "coverage_mean": sum(cov) / len(cov),
        "coverage_miss": miss,
        "ade_last": ade[-1] if ade else None,
        "n": n,
    }


def coverage_bin(n: int, cfg: FitModelConfig) -> float:
    """The coverage tolerance of :func:`_forecast_better`: the larger of ``cfg.coverage_tolerance``
    and ``cfg.coverage_se_factor`` standard errors of a 90 % coverage estimated from ``n``
    predictions, ``sqrt(0.9 * 0.1 / n)`` (``n < 1``: the tolerance alone). Two misses of the band
    closer than this are a difference the validation set cannot tell apart."""
    se = math.sqrt(0.9 * 0.1 / n) if n >= 1 else 0.0
    return max(cfg.coverage_tolerance, cfg.coverage_se_factor * se)


def _forecast_better(new: dict, old: dict, cfg: FitModelConfig) -> bool:
    """Whether the forecast scores ``new`` beat ``old``: a miss of the coverage band (worst horizon)
    smaller by more than :func:`coverage_bin`'s tolerance (for the fewer validation predictions of
    the two, ``n``) wins, a larger one by more loses, and where they differ by no more than it the
    lower validation NLL wins. (Until this version the misses were compared in fixed bins of that
    width, so that two misses half a standard error apart could fall into different bins and decide
    against a much better NLL: README, "The noise bank".)

    The rule is not transitive (misses 0, 0.02 and 0.04 with falling NLLs: each beats the one
    before, the first beats the last), and the searches keep a candidate that beats the best so
    far, so a search may drift by more than one tolerance from the smallest miss it saw and
    depends on the order of its candidates; ``FitModelConfig.coverage_selection = "anchored"``
    chooses among each coordinate's candidates by :func:`_select_forecast` instead (measured a tie
    on the nested check, so not the default: README, "The noise bank")."""
    width = coverage_bin(min(new["n"], old["n"]), cfg)
    d = new["coverage_miss"] - old["coverage_miss"]
    if d < -width:
        return True
    if d > width:
        return False
    return new["nll"] < old["nll"] - 1e-6


def _select_forecast(scores: list, cfg: FitModelConfig) -> int:
    """The index of the candidate ``coverage_selection = "anchored"`` keeps among forecast
    ``scores``: the lowest validation NLL among those whose miss of the coverage band is within
    :func:`coverage_bin`'s tolerance (for the fewest validation predictions among them) of the
    smallest miss among them; ties go to the earlier. A choice among a set, so it does not depend
    on the candidates' order nor drift as a chain of pairwise comparisons can."""
    if not scores:
        raise ValueError("no candidates to select from")
    width = coverage_bin(min(sc["n"] for sc in scores), cfg)
    anchor = min(sc["coverage_miss"] for sc in scores)
    best = None
    for i, sc in enumerate(scores):
        if sc["coverage_miss"] <= anchor + width and (best is None or sc["nll"] < scores[best]["nll"] - 1e-6):
            best = i
    return best


# -- the fit ---------------------------------------------------------------------------------------
def _table_for(target: str, v_max: float, cfg: FitModelConfig, tables: dict, progress: bool) -> TTRTable:
    key = (target, float(v_max))
    if key not in tables:
        settings = replace(PRESETS[cfg.preset], target=target, v_max=float(v_max))
        tables[key] = load_or_build(settings, progress=progress)
    return tables[key]


def fit_human_model(
    train_observed: list,
    train_truth: list | None = None,
    *,
    table: TTRTable | None = None,
    val_observed: list | None = None,
    val_truth: list | None = None,
    config: FitModelConfig = FitModelConfig(),
    seed: int | None = None,
    progress: bool = True,
    log=print,
    fit: FitData | None = None,
    val: FitData | None = None,
    h: float | None = None,
    habit_fit: FitData | None = None,
    habit_val: FitData | None = None,
) -> HumanModel:
    """Fit a :class:`HumanModel` to training tracks (see the module docstring).

    Args:
        train_observed: :class:`~navintent_torch.data.Track` list: the states the model sees (causal
            estimates for real data) with their controls.
        train_truth: the same tracks as scored (smoothed or raw positions), paired by position with
            ``train_observed``; default ``train_observed``.
        table: a TTR table for the pose target at the default ``v_max``, used instead of building one
            (the other candidates are built with ``config.preset``, cached under ``checkpoints/``).
        val_observed, val_truth: validation tracks; default the last ``config.val_fraction`` of each
            training recording.
        config: the :class:`FitModelConfig`.
        seed: overrides ``config.seed``.
        progress: progress bars of the table builds.
        log: where progress lines go (``print``; ``None`` for silence).
        fit, val, h: instead of tracks, the fitting and validation pieces as :class:`FitData` and
            their step ``h`` (s) (e.g. the standard benchmark's windows, cut and estimated exactly
            as the scored ones); ``train_observed`` is then ignored (pass ``[]``).
        habit_fit, habit_val: the pieces the habit prior is counted on and validated against
            (with ``fit``/``val``; default those). The habit prior is the model's account of how
            people move, so it is fitted on motion estimated with hindsight (smoothed whole
            tracks), not on the controls of a causal tracker's first steps, whose warm-up (a speed
            that ramps up from the prior's zero, a heading that swings) it would learn as habit.
            With tracks, the smoothed ``train_truth`` / ``val_truth`` tracks are used, whole.

    Returns:
        The fitted model, ``name="fit"``, with every choice and score in ``info["fit"]``.
    """
    t_start = time.perf_counter()
    say = log or (lambda *a, **k: None)
    cfg = config if seed is None else replace(config, seed=int(seed))
    tables = {}
    if table is not None:
        tables[(table.settings.target, float(table.settings.v_max))] = table
    base_table = _table_for("pose", 2.2, cfg, tables, progress)
    dtype = base_table.values.dtype
    if fit is not None:
        if val is None or h is None:
            raise ValueError("fit pieces need val pieces and the step h")
        fit_p, val_p = fit, val
        hab = (habit_fit or fit, habit_val or val)
    else:
        fit_p, val_p, h, hab = _split_tracks(train_observed, train_truth, val_observed, val_truth, cfg, dtype)
    return _fit(fit_p, val_p, float(h), cfg, tables, progress, say, t_start, hab)


def _split_tracks(train_observed, train_truth, val_observed, val_truth, cfg, dtype):
    truth = train_truth if train_truth is not None else train_observed
    if len(truth) != len(train_observed):
        raise ValueError("train_observed and train_truth do not pair up")
    h = common_step(list(train_observed), "fit-model")
    if val_observed is None:
        fit_o, val_o = split_tracks_by_time(list(train_observed), 1.0 - cfg.val_fraction)
        fit_t, val_t = split_tracks_by_time(list(truth), 1.0 - cfg.val_fraction)
    else:
        fit_o, fit_t = list(train_observed), list(truth)
        val_o = list(val_observed)
        val_t = list(val_truth) if val_truth is not None else val_o
    if not fit_o or not val_o:
        raise ValueError("the training data is too short for a validation split")
    fit_p = fit_data(fit_o, fit_t, cfg.episode, cfg.max_pieces, cfg.seed, dtype)
    val_p = fit_data(val_o, val_t, cfg.episode, cfg.max_pieces, cfg.seed + 1, dtype)
    hab = (
        fit_data(fit_t, fit_t, None, cfg.max_pieces, cfg.seed, dtype),
        fit_data(val_t, val_t, None, cfg.max_pieces, cfg.seed + 1, dtype),
    )
    return fit_p, val_p, h, hab


def _fit(
    fit_p: FitData,
    val_p: FitData,
    h: float,
    cfg: FitModelConfig,
    tables: dict,
    progress: bool,
    say,
    t_start: float,
    habit_pieces: tuple[FitData, FitData],
) -> HumanModel:
    base_table = _table_for("pose", 2.2, cfg, tables, progress)
    controls = QFunction(base_table, h=h).controls
    record: dict = {
        "config": _jsonable(asdict(cfg)),
        "h": h,
        "n_fit_pieces": fit_p.n,
        "n_val_pieces": val_p.n,
        "steps": [],
    }
    say(f"[fit-model] {fit_p.n} fitting and {val_p.n} validation pieces, h = {h:g} s")

    # 1. the habit prior, by held-out likelihood under p0 alone (on the habit's own pieces)
    hab_f, hab_v = habit_pieces
    record["n_habit_pieces"] = [hab_f.n, hab_v.n]
    best_h, best_hs, best_ll, best_em = None, None, -math.inf, 0
    by_kind: dict = {}  # the best habit of each kind (and of each kind at quantile bins), for step 6
    scores = []
    edge_sets = [(tuple(e), False) for e in cfg.habit_speed_edges]
    for qs in cfg.habit_speed_quantiles:  # bins at quantiles of the habit's own fitting speeds
        e = speed_quantile_edges(hab_f.states, hab_f.controls, _observed_mask(hab_f), qs)
        if all(e != x for x, _ in edge_sets):
            edge_sets.append((e, True))
    record["habit_speed_edge_sets"] = [list(e) for e, _ in edge_sets]
    combos = [
        (kind, edges, q, pool)
        for kind in cfg.habit_kinds
        for edges, q in edge_sets
        for pool in (cfg.habit_pool_chains if kind == "markov" and edges else (False,))
    ]
    for kind, edges, at_quantiles, pool in combos:
        for pc in cfg.pseudo_counts:
            for em in cfg.habit_em_iterations:
                hs = HabitConfig(kind=kind, speed_edges=tuple(edges), pseudo_count=pc, pool_chain=pool)
                hp = fit_habit(hab_f.states, hab_f.controls, _observed_mask(hab_f), controls, hs, em_iterations=em)
                ll = habit_log_likelihood(hp, hab_v.states, hab_v.controls, _observed_mask(hab_v))
                scores.append({"habit": _jsonable(asdict(hs)), "em_iterations": em, "val_ll": ll})
                key = kind + (" at quantiles" if at_quantiles else "") + (" pooled" if pool else "")
                if ll > by_kind.get(key, (None, None, -math.inf))[2]:
                    by_kind[key] = (hp, hs, ll, em)
                if ll > best_ll:
                    best_h, best_hs, best_ll, best_em = hp, hs, ll, em
    record["steps"].append(
        {"part": "habit", "candidates": scores, "chosen": _jsonable(asdict(best_hs)), "em_iterations": best_em}
    )
    say(
        f"[fit-model] habit prior: {best_hs.kind}, speed bins {best_hs.speed_edges}, pseudo-count "
        f"{best_hs.pseudo_count:g}, {best_em} EM iterations: {best_ll:.4f} nats per validation control under p0 alone"
    )

    # 2-3. coordinate ascent on the online filter's validation likelihood
    state = {
        "target": "pose",
        "v_max": 2.2,
        "motion": cfg.motion_fractions[0],
        "betas": cfg.beta_grids[0],
        "gammas": cfg.gamma_grids[0],
        "walk": cfg.walks[0],
    }

    def build(st, prior=None, habit_fit=None) -> HumanModel:
        tab = _table_for(st["target"], st["v_max"], cfg, tables, progress)
        hp, hs = (best_h, best_hs) if habit_fit is None else habit_fit
        habit = HabitPrior(hp.chain_log_table.to(tab.values.dtype), controls.to(tab.values.dtype), hs)
        pol = BoltzmannPolicy(QFunction(tab, h=h), habit=habit)
        bp, gp = (None, None) if prior is None else prior
        fc = FilterConfig(
            betas=tuple(st["betas"]),
            gammas=tuple(st["gammas"]),
            beta_prior=bp,
            gamma_prior=gp,
            walk_sigma=tuple(st["walk"][0]),
            zeta_threshold=st["walk"][1],
            proposals=ProposalConfig(motion_fraction=st["motion"]),
        )
        return HumanModel(pol, fc, ForecastConfig(), name="fit")

    cur = _mean_ll(build(state), val_p, cfg.seed)
    record["steps"].append({"part": "start", "state": _jsonable(state), "val_ll": cur})
    say(f"[fit-model] start (pose goals, v_max 2.2, thesis grids): {cur:.4f} nats per validation control")
    choices = [
        ("goal family", "target_vmax", [(t, v) for t in cfg.targets for v in cfg.v_maxes]),
        ("goal proposals", "motion", list(cfg.motion_fractions)),
        ("beta grid", "betas", list(cfg.beta_grids)),
        ("gamma grid", "gammas", list(cfg.gamma_grids)),
        ("goal walk and re-draws", "walk", list(cfg.walks)),
    ]
    for label, key, cands in choices:
        tried = []
        for cand in cands:
            st = dict(state)
            if key == "target_vmax":
                st["target"], st["v_max"] = cand
            else:
                st[key] = cand
            if st == state:
                tried.append({"value": _jsonable(cand), "val_ll": cur})
                continue
            ll = _mean_ll(build(st), val_p, cfg.seed)
            tried.append({"value": _jsonable(cand), "val_ll": ll})
            if ll > cur + 1e-6:
                state, cur = st, ll
        record["steps"].append({"part": label, "candidates": tried, "chosen": _jsonable(state), "val_ll": cur})
        say(f"[fit-model] {label}: {_short(state, key)} -> {cur:.4f}")

    # 4. the (beta, gamma) prior by EM (the average posterior of the fitting pieces)
    prior = None
    Nb, Ng = len(state["betas"]), len(state["gammas"])
    pbg = torch.full((Nb, Ng), 1.0 / (Nb * Ng), dtype=torch.float64)
    em = []
    for _ in range(cfg.em_iterations):
        m = build(state, (tuple(pbg.sum(1).tolist()), tuple(pbg.sum(0).tolist())))
        post = _posterior_bg(m, fit_p, cfg.seed)
        post = post / post.sum()
        # independent factors, as FilterConfig's prior is (beta prior x gamma prior)
        pbg = (post.sum(1)[:, None] * post.sum(0)[None, :]).clamp(min=1e-4)
        pbg = pbg / pbg.sum()
        em.append({"beta_prior": pbg.sum(1).tolist(), "gamma_prior": pbg.sum(0).tolist()})
    if em:
        cand_prior = (tuple(pbg.sum(1).tolist()), tuple(pbg.sum(0).tolist()))
        ll = _mean_ll(build(state, cand_prior), val_p, cfg.seed)
        em_rec = {"part": "beta-gamma prior (EM)", "iterations": em, "val_ll": ll, "previous_val_ll": cur}
        if ll > cur - 1e-6:
            prior, cur = cand_prior, ll
        em_rec["kept"] = prior is not None
        record["steps"].append(em_rec)
        say(f"[fit-model] (beta, gamma) prior by EM: {cand_prior} -> {ll:.4f} ({'kept' if prior else 'dropped'})")
    model = build(state, prior)

    # 5. the forecast's start and spread, by the validation forecast NLL
    starts = cfg.starts if val_p.measured is not None else ("tracker",)
    # the search starts from the tracker's start where it is a candidate (or no positions are measured)
    spread = {
        "start": "tracker" if "tracker" in starts else starts[0],
        "noise": 1.0,
        "jitter": cfg.control_jitters[0],
        "tail": cfg.tail_fractions[0],
        "habit_start": cfg.habit_starts[0],
        "point": cfg.points[0],
        "cell": cfg.cell_jitters[0],
        "bank": 0.0,
    }

    def with_spread(sp, base=None) -> HumanModel:
        base = model if base is None else base
        fc = ForecastConfig(
            n_particles=cfg.spread_particles,
            state_noise=True,
            state_noise_scale=sp["noise"],
            control_jitter=tuple(sp["jitter"]),
            tail_fraction=sp["tail"],
            tail_scale=cfg.tail_scale if sp["tail"] > 0 else 1.0,
            start=sp["start"],
            point=sp["point"],
            habit_start=sp["habit_start"],
            cell_jitter=bool(sp["cell"]),
            bank_accel_scale=float(sp["bank"]) if sp["start"] == "noise_bank" else 0.0,
        )
        return HumanModel(base.policy, base.config, fc, name="fit")

    sc = _forecast_score(with_spread(spread), val_p, cfg, cfg.episode, cfg.seed)
    record["steps"].append({"part": "spread start", "spread": _jsonable(spread), **_jsonable(sc)})

    def tune_spread(spread, sc, tag="", base=None, log=True):
        hab = (model if base is None else base).policy.habit
        markov = hab is not None and hab.settings.kind == "markov"
        if not markov:  # no effect without a Markov habit: recorded as the default, not a leftover
            spread = dict(spread, habit_start=HABIT_STARTS[0])
        coords = (
            ("forecast start", "start", starts),
            ("habit's first context", "habit_start", cfg.habit_starts if markov else ()),
            ("start spread", "noise", cfg.noise_scales),
            ("bank's process noise", "bank", cfg.bank_accel_scales),
            ("cell jitter", "cell", cfg.cell_jitters),
            ("control jitter", "jitter", cfg.control_jitters),
            ("heavy tail", "tail", cfg.tail_fractions),
        )
        scored = {}  # candidates already scored (a later pass re-visits them)
        for n_pass in range(cfg.spread_passes):  # coordinate ascent until a pass changes nothing
            at_start = dict(spread)
            for label, key, cands in coords:
                if key == "bank" and spread["start"] != "noise_bank":  # no effect: recorded as none
                    spread = dict(spread, bank=0.0)
                    continue
                if not cands:
                    continue
                tried = []
                pool = [(spread, sc)]  # the current spread and each candidate (for "anchored")
                for cand in cands:
                    sp = dict(spread, **{key: cand})
                    if sp == spread:
                        tried.append({"value": _jsonable(cand), **_jsonable(sc)})
                        continue
                    skey = repr(sorted(sp.items()))
                    if skey not in scored:
                        scored[skey] = _forecast_score(with_spread(sp, base), val_p, cfg, cfg.episode, cfg.seed)
                    s2 = scored[skey]
                    tried.append({"value": _jsonable(cand), **_jsonable(s2)})
                    pool.append((sp, s2))
                    if cfg.coverage_selection == "sequential" and _forecast_better(s2, sc, cfg):
                        spread, sc = sp, s2
                if cfg.coverage_selection == "anchored":
                    spread, sc = pool[_select_forecast([x[1] for x in pool], cfg)]
                if not log:
                    continue
                ptag = f" (pass {n_pass + 1})" if n_pass else ""
                record["steps"].append(
                    {"part": label + tag + ptag, "candidates": tried, "chosen": _jsonable(spread), **_jsonable(sc)}
                )
                say(
                    f"[fit-model] {label}{tag}{ptag}: {spread[key]} -> forecast NLL {sc['nll']:.3f}, mean coverage90 "
                    f"{sc['coverage_mean']:.3f} (miss of the band {sc['coverage_miss']:.3f})"
                )
            if spread == at_start:
                break
        return spread, sc

    spread, sc = tune_spread(spread, sc)

    # 6. the habit's kind and the beta grid once more, by the forecast: the one-step likelihood of
    # 1.-3. favours what explains the tracker's noisy controls (a Markov prior, a large beta) over
    # what forecasts many steps ahead; each kind's best prior (a Markov one also at each other
    # persistence) and each grid, the rest kept, each compared with its own spread (tuned as in 5.:
    # a structure is worth its calibrated forecast)
    for key in [k for k in by_kind if k.startswith("markov")]:
        mhs, mem = by_kind[key][1], by_kind[key][3]
        for lam in cfg.habit_persistences:
            if lam != mhs.persistence:
                hs_l = replace(mhs, persistence=float(lam))
                by_kind[f"{key} {lam:g}"] = (
                    fit_habit(hab_f.states, hab_f.controls, _observed_mask(hab_f), controls, hs_l, em_iterations=mem),
                    hs_l,
                    None,
                    mem,
                )
    tried = [
        {
            "habit": _jsonable(asdict(best_hs)),
            "em_iterations": best_em,
            "betas": _jsonable(state["betas"]),
            "spread": _jsonable(spread),
            **_jsonable(sc),
        }
    ]
    cands = [
        (k, tuple(b))
        for k in by_kind
        for b in cfg.beta_grids
        if not (by_kind[k][1] == best_hs and tuple(b) == tuple(state["betas"]))
    ]
    best_kind = None
    pool = [(model, sc, None)]  # the current pair and each other (for "anchored")
    for kind, betas in cands:  # every pair: one coordinate at a time misses a better pair
        hfit, em_k = by_kind[kind][:2], by_kind[kind][3]
        st = dict(state, betas=tuple(betas))
        alt = build(st, prior if tuple(betas) == tuple(state["betas"]) else None, hfit)
        s0 = _forecast_score(with_spread(spread, alt), val_p, cfg, cfg.episode, cfg.seed)
        sp2, s2 = tune_spread(spread, s0, base=alt, log=False)
        tried.append(
            {
                "habit": _jsonable(asdict(hfit[1])),
                "em_iterations": em_k,
                "betas": _jsonable(st["betas"]),
                "spread": _jsonable(sp2),
                **_jsonable(s2),
            }
        )
        kept = (hfit, st, prior if tuple(betas) == tuple(state["betas"]) else None, sp2, em_k)
        pool.append((alt, s2, kept))
        if cfg.coverage_selection == "sequential" and _forecast_better(s2, sc, cfg):
            model, sc, best_kind = alt, s2, kept
    if cfg.coverage_selection == "anchored":
        model, sc, best_kind = pool[_select_forecast([x[1] for x in pool], cfg)]
    if best_kind is not None:
        (best_h, best_hs), state, prior, spread, best_em = best_kind
    record["steps"].append(
        {
            "part": "habit and beta grid by forecast",
            "candidates": tried,
            "chosen": {
                "habit": _jsonable(asdict(best_hs)),
                "betas": _jsonable(state["betas"]),
                "spread": _jsonable(spread),
            },
        }
    )
    say(
        f"[fit-model] habit and beta grid by forecast: {best_hs.kind}"
        f"{f' (persistence {best_hs.persistence:g})' if best_hs.kind == 'markov' else ''}"
        f"{f', speed bins {best_hs.speed_edges}' if best_hs.speed_edges else ''}, betas {tuple(state['betas'])}, spread "
        f"{spread} -> forecast NLL {sc['nll']:.3f}, mean coverage90 {sc['coverage_mean']:.3f} (miss of the band "
        f"{sc['coverage_miss']:.3f})"
    )

    # 7. the point forecast, by the validation ADE over the whole predicted path (the spread,
    # and so every other score, does not depend on it)
    tried = [{"value": spread["point"], **_jsonable(sc)}]
    for cand in cfg.points:
        if cand == spread["point"]:
            continue
        sp = dict(spread, point=cand)
        s2 = _forecast_score(with_spread(sp), val_p, cfg, cfg.episode, cfg.seed)
        tried.append({"value": cand, **_jsonable(s2)})
        if None not in (s2["ade_last"], sc["ade_last"]) and s2["ade_last"] < sc["ade_last"] - 1e-6:
            spread, sc = sp, s2
    record["steps"].append({"part": "point forecast", "candidates": tried, "chosen": spread["point"]})
    say(f"[fit-model] point forecast: {spread['point']} -> validation ADE {sc['ade_last']:.3f} m")
    final = with_spread(spread)
    final.forecast = replace(final.forecast, n_particles=ForecastConfig().n_particles)
    record["chosen"] = {
        "model": _jsonable(state),
        "prior": _jsonable(prior),
        "habit": _jsonable(asdict(best_hs)),
        "habit_em_iterations": best_em,
        "spread": _jsonable(spread),
    }
    record["validation"] = {"control_ll": cur, "forecast": _jsonable(sc)}
    record["seconds"] = time.perf_counter() - t_start
    final.info = {"fit": record}
    say(f"[fit-model] done in {record['seconds']:.0f} s")
    return final


def _short(state: dict, key: str) -> str:
    if key == "target_vmax":
        return f"target {state['target']}, v_max {state['v_max']:g} m/s"
    return f"{key} {state[key]}"


# -- ablations -------------------------------------------------------------------------------------
ABLATIONS = ("habit", "persistence", "goals", "proposals", "grids", "spread", "bank", "bank noise", "point")
"""The parts of a fitted model that :func:`ablations` switches off one at a time (the issue's 1-5:
the habit prior, and a Markov habit's persistence alone; the goal family and preferred speed; the
motion proposals; the fitted beta/gamma
grids, priors and walk settings; the fitted forecast spread; the noise bank's start alone, where it
was chosen; the bank's process noise alone, where it was chosen; and the fitted point forecast, the particles' geometric median where it was chosen)."""


def ablations(model: HumanModel, thesis: HumanModel) -> dict:
    """``{"fit": model, "no <part>": model with that part set back to the thesis's, ..., "thesis": thesis}``.

    Nothing is refitted: each variant is ``model`` with one part replaced by the thesis's (the
    uniform habit prior; a Markov habit's plain chain, persistence 1 (the fitted model itself where
    its habit is one already or is not Markov); the at-rest goal pose table at ``v_max = 2.2``; rings only; the thesis's
    beta/gamma grids, uniform priors, walk and re-draw settings; the tracker's own start and start
    spread, no jitter, no tail, the habit's first context from the tracker; the last-step start
    instead of the noise bank's, the rest of the spread kept (the fitted model itself where its start
    is not the bank's); no process noise from the bank (the fitted model itself where it has none);
    the particles' mean as the point forecast), so a table of them shows what
    each part buys on the same runs.
    """
    pol = model.policy
    out = {"fit": model}
    tcfg = thesis.config
    # 1. habit prior off
    out["no habit prior"] = HumanModel(
        BoltzmannPolicy(pol.q, habit=None), model.config, model.forecast, name="no habit prior"
    )
    chain = None if pol.habit is None else pol.habit.plain_chain()
    out["no habit persistence"] = (
        model
        if chain is pol.habit
        else HumanModel(BoltzmannPolicy(pol.q, habit=chain), model.config, model.forecast, name="no habit persistence")
    )
    # 2. the thesis's goal family and top speed
    q_thesis = QFunction(thesis.policy.q.table, pol.q.controls, h=pol.q.h)
    out["no pass-through goals / preferred speed"] = HumanModel(
        BoltzmannPolicy(q_thesis, habit=pol.habit), model.config, model.forecast, name="no goal family"
    )
    # 3. rings only
    out["no motion proposals"] = HumanModel(
        pol, replace(model.config, proposals=tcfg.proposals), model.forecast, name="no motion proposals"
    )
    # 4. the thesis's grids, priors, walk and re-draws
    out["no fitted grids / priors / walk"] = HumanModel(
        pol,
        replace(
            model.config,
            betas=tcfg.betas,
            gammas=tcfg.gammas,
            beta_prior=tcfg.beta_prior,
            gamma_prior=tcfg.gamma_prior,
            walk_sigma=tcfg.walk_sigma,
            zeta_threshold=tcfg.zeta_threshold,
        ),
        model.forecast,
        name="no fitted grids",
    )
    # 5. the tracker's own start and spread
    out["no calibrated spread"] = HumanModel(
        pol,
        model.config,
        replace(
            model.forecast,
            state_noise_scale=1.0,
            control_jitter=(0.0, 0.0),
            tail_fraction=0.0,
            tail_scale=1.0,
            start="tracker",
            habit_start="tracker",
            cell_jitter=False,
            bank_accel_scale=0.0,
        ),
        name="no calibrated spread",
    )
    # the noise bank's start alone: the last step's instead, the rest of the spread kept
    out["no noise bank"] = (
        HumanModel(pol, model.config, replace(model.forecast, start="last_step"), name="no noise bank")
        if model.forecast.start == "noise_bank"
        else model
    )
    # the bank's process noise alone: none, the rest kept
    out["no bank process noise"] = (
        HumanModel(pol, model.config, replace(model.forecast, bank_accel_scale=0.0), name="no bank process noise")
        if model.forecast.bank_accel_scale > 0 and model.forecast.start == "noise_bank"
        else model
    )
    # the point forecast: the particles' mean (the thesis's)
    out["mean point forecast"] = HumanModel(
        pol, model.config, replace(model.forecast, point="mean"), name="mean point forecast"
    )
    out["thesis"] = thesis
    return out
