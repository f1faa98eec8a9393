"""Offline posterior checks: a Pyro model of whole trajectories, its exact posterior, and the checks.

The model (:func:`trajectory_model`). For ``B`` observed trajectories, batched
with ``pyro.plate("trajectories", B, dim=-1)``::

    gamma_b ~ Categorical(gamma_prior)          index into gammas (Ng,)
    beta_b  ~ Categorical(beta_prior)           index into betas (Nb,)
    goal_b  ~ Categorical(goal_prior)           index into a goal grid (K, 3) of poses (x, y, theta)
    u_{b,t} ~ Categorical(logits = log_softmax(beta Q(z_{b,t}, . ; goal, gamma)))   t in plate "time"

given the observed states ``z_{b,t}``. The controls are conditionally
independent given ``(goal, beta, gamma)`` and the observed states, so the time
steps form a ``pyro.plate("time", T-1, dim=-2)`` (no ``pyro.markov``); padded
steps are masked with ``Distribution.mask``. The policy log-probabilities are
those of :meth:`navintent_torch.policy.BoltzmannPolicy.log_probs_grid`
(computed once per time step for all hypotheses, TTR lookups shared, in
:func:`observation_terms`) and the model indexes them by the enumerated values
with :class:`pyro.ops.indexing.Vindex`; nothing of Q or the policy is copied.

Continuous controls (real data). The filter scores a continuous control
``(omega, a)`` by bilinear interpolation of the probabilities of the four
surrounding grid controls (:func:`navintent_torch.filter.control_log_likelihood`).
That is not a ``Categorical`` observation, so for float controls the model adds
the same interpolated log-likelihood with ``pyro.factor`` (the interpolation
weights do not depend on the hypothesis: the posterior is that of a proper
likelihood). Integer control indices (synthetic data) are ``Categorical``
observations.

Tempering. ``likelihood_scale = tau != 1`` replaces every observation term by
``tau log P(u)`` (a ``pyro.factor``; Pyro's ``TraceEnum_ELBO`` needs a common
``poutine.scale`` across enumerated sites, so ``poutine.scale`` cannot be used
here). It exists to build deliberately miscalibrated posteriors for the tests.

Exact inference, three independent routes (they must agree):

* :func:`direct_log_posterior`: the closed form, ``log prior + tau sum_t log P(u_t | h)``
  normalized by ``logsumexp`` over all hypotheses ``h = (goal, beta, gamma)``;
* :func:`enumerated_log_posterior`: Pyro's parallel enumeration
  (``poutine.enum`` + ``Trace.compute_log_prob``, plates, masks) summed into the
  joint; :func:`pyro_marginals` (``TraceEnum_ELBO.compute_marginals``) and
  :func:`pyro_log_evidence` (``TraceEnum_ELBO.loss``) give the marginals and the evidence;
* :func:`sample_posterior`: exact joint draws by ``infer_discrete`` (forward
  filter, backward sample) at temperature 1, vectorized over a ``"draws"`` plate.

The checks:

* agreement (:func:`agreement_check`): the online filter with the goal grid as
  its static particle set (no walk, no re-draws, no resampling) against the
  exact joint posterior: total variation per trajectory;
* simulation-based calibration (:func:`simulation_based_calibration`, see its
  docstring for the rank statistics and credible sets);
* posterior predictive check on real data (:func:`posterior_predictive_check`);
* online (evolving particles) versus offline exact posterior on real data
  (:func:`online_vs_offline`);
* :func:`posterior_check_command`: all of it, writing ``report.json`` and plots
  (the ``navintent posterior-check`` command, :func:`add_posterior_check`).

Real-data windows. A store visitor changes goal many times in three minutes,
while the model has one goal per trajectory, so real tracks are cut into
windows of ``window`` steps (default 40, i.e. 8 s) and windows where the person
mostly stands (mean speed below ``min_mean_speed``) are left out; each window is
one trajectory of the model, with a goal grid over the recorded area.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from .dynamics import check_states, wrap_angle
from .filter import (FilterConfig, check_track_batch, control_grid, control_log_likelihood, interpolation_weights,
                     run_filter)

__all__ = [
    # goal grids and data
    "make_goal_grid", "area_goal_grid", "track_windows",
    # model
    "ObservationTerms", "observation_terms", "trajectory_model", "PosteriorProblem", "make_problem",
    # inference
    "direct_log_posterior", "direct_log_evidence", "enumerated_log_posterior", "pyro_marginals",
    "pyro_log_evidence", "sample_posterior", "posterior_over_time", "joint_marginals",
    # checks
    "total_variation", "filter_joint_posterior", "agreement_check",
    "randomized_ranks", "randomized_pit", "hpd_statistic", "rank_chi2_pvalue", "ks_uniform_pvalue",
    "coverage_pvalue", "SBCResult", "simulation_based_calibration",
    "wasserstein1", "histogram_tv", "posterior_predictive_check", "online_vs_offline",
    # command
    "PosteriorCheckSettings", "posterior_check_command", "add_posterior_check", "posterior_check_arguments",
    "posterior_check_main",
    "default_data_path",
]

_ENUM = {"enumerate": "parallel"}
_SITES = ("goal", "beta", "gamma")


def _scipy_stats():
    try:
        import scipy.stats as st
    except ImportError as exc:  # pragma: no cover - scipy is in the dev extra
        raise ImportError("the posterior checks' statistical tests need scipy: pip install scipy "
                          "(or the package's dev extra: pip install -e .[dev])") from exc
    return st


# -- goal grids ------------------------------------------------------------------
def make_goal_grid(xs, ys, headings, dtype=torch.float64, device=None) -> torch.Tensor:
    """The product grid of goal poses.

    Args:
        xs: ``(Nx,)`` goal x positions (m).
        ys: ``(Ny,)`` goal y positions (m).
        headings: ``(Nh,)`` goal headings (rad; wrapped to ``[-pi, pi)``).
        dtype, device: of the result.

    Returns:
        ``(Nx * Ny * Nh, 3)`` poses ``(x, y, theta)``, x-major then y then heading.
    """
    vals = []
    for name, v in (("xs", xs), ("ys", ys), ("headings", headings)):
        t = torch.as_tensor(v, dtype=dtype, device=device).reshape(-1)
        if t.numel() < 1 or not torch.isfinite(t).all():
            raise ValueError(f"{name} must be a non-empty list of finite values")
        vals.append(t)
    gx, gy, gh = torch.meshgrid(*vals, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1), wrap_angle(gh.reshape(-1))], -1)


def area_goal_grid(xy: torch.Tensor, margin: float = 1.0, step: float = 1.0, n_headings: int = 4) -> torch.Tensor:
    """Goal grid over the area a set of positions covers.

    Positions every ``step`` metres over the bounding box of ``xy`` widened by
    ``margin`` on each side (the box is covered symmetrically), times
    ``n_headings`` headings ``-pi + 2 pi k / n_headings``.

    Args:
        xy: ``(N, 2)`` observed positions (m).
        margin: widening of the box (m, >= 0).
        step: grid spacing (m, > 0).
        n_headings: headings per position (>= 1).

    Returns:
        ``(K, 3)`` goal poses in the dtype and on the device of ``xy``.
    """
    check_states(xy, "xy", 2)
    if not (margin >= 0 and step > 0 and n_headings >= 1):
        raise ValueError(f"need margin >= 0, step > 0 and n_headings >= 1, got {margin}, {step}, {n_headings}")
    xy = xy.reshape(-1, 2)
    lo, hi = xy.min(0).values - margin, xy.max(0).values + margin
    axes = []
    for d in range(2):
        n = int(math.floor(float(hi[d] - lo[d]) / step)) + 1
        c = 0.5 * float(lo[d] + hi[d])
        axes.append(c + step * (torch.arange(n, dtype=xy.dtype, device=xy.device) - 0.5 * (n - 1)))
    heads = -math.pi + 2.0 * math.pi * torch.arange(n_headings, dtype=xy.dtype, device=xy.device) / n_headings
    return make_goal_grid(axes[0], axes[1], heads, dtype=xy.dtype, device=xy.device)


def track_windows(tracks, window: int = 40, min_mean_speed: float = 0.3, max_windows: int | None = None):
    """Cut real tracks into non-overlapping windows of ``window`` steps.

    Args:
        tracks: list of :class:`~navintent_torch.data.Track` (same ``h``).
        window: controls per window (states: ``window + 1``); a track's tail
            shorter than a window is dropped.
        min_mean_speed: windows whose mean speed (m/s) over their states is
            below this are left out (the person stands or browses).
        max_windows: keep at most this many (the first ones, in track order).

    Returns:
        ``(states (B, window+1, 4), controls (B, window, 2), info)``; ``info`` is
        a dict with ``names`` (``"track@start"``), ``total`` (windows before
        the speed filter) and ``kept``.

    Raises:
        ValueError: no window is left.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1 step, got {window}")
    S, C, names, total = [], [], [], 0
    for tr in tracks:
        n = (len(tr) - 1) // window
        if n < 1:
            continue
        total += n
        st = tr.states[: n * window + 1]
        idx = torch.arange(n)[:, None] * window + torch.arange(window + 1)[None, :]  # (n, window+1)
        sw = st[idx]
        cw = tr.controls[: n * window].reshape(n, window, 2)
        keep = sw[..., 3].mean(-1) >= min_mean_speed
        S.append(sw[keep])
        C.append(cw[keep])
        names += [f"{tr.name}@{int(i) * window}" for i in keep.nonzero().reshape(-1)]
    if not names:
        raise ValueError(f"no window of {window} steps with mean speed >= {min_mean_speed} m/s in the tracks")
    states, controls = torch.cat(S), torch.cat(C)
    if max_windows is not None:
        states, controls, names = states[:max_windows], controls[:max_windows], names[:max_windows]
    return states, controls, {"names": names, "total": total, "kept": len(names)}


# -- observation terms -------------------------------------------------------------
@dataclass
class ObservationTerms:
    """Per-hypothesis observation log-likelihoods of ``B`` trajectories.

    Attributes:
        log_lik: ``(B, T-1, K, Nb, Ng)`` ``log P(u_t | z_t; goal_k, beta_j, gamma_l)``;
            0 where ``mask`` is false.
        log_probs: ``(B, T-1, K, Nb, Ng, U)`` the policy's log-probabilities of
            every control (discrete controls only, for the ``Categorical``
            observation), else ``None``.
        controls: ``(B, T-1)`` int64 indices (0 at masked steps) or
            ``(B, T-1, 2)`` continuous controls (as given).
        mask: ``(B, T-1)`` bool, which controls are observed.
        discrete: whether the controls are indices.
    """

    log_lik: torch.Tensor
    log_probs: torch.Tensor | None
    controls: torch.Tensor
    mask: torch.Tensor
    discrete: bool


def _check_grid(goal_grid, betas, gammas, dtype, device):
    check_states(goal_grid, "goal_grid", 3)
    if goal_grid.dim() != 2 or goal_grid.shape[0] < 1:
        raise ValueError(f"goal_grid must be (K, 3) with K >= 1, got {tuple(goal_grid.shape)}")
    goal_grid = goal_grid.to(dtype=dtype, device=device)
    goal_grid = torch.cat([goal_grid[:, :2], wrap_angle(goal_grid[:, 2:])], -1)
    betas = torch.as_tensor(betas, dtype=dtype, device=device).reshape(-1)
    gammas = torch.as_tensor(gammas, dtype=dtype, device=device).reshape(-1)
    if betas.numel() < 1 or not torch.isfinite(betas).all() or (betas < 0).any():
        raise ValueError(f"betas must be a non-empty list of finite values >= 0, got {betas.tolist()}")
    if gammas.numel() < 1 or ((gammas <= 0) | (gammas > 1)).any():
        raise ValueError(f"gammas must be a non-empty list of values in (0, 1], got {gammas.tolist()}")
    return goal_grid, betas, gammas


def observation_terms(policy, states: torch.Tensor, controls: torch.Tensor, mask: torch.Tensor | None,
                      goal_grid: torch.Tensor, betas, gammas, control_tolerance: float = 1e-3,
                      keep_log_probs: bool | None = None, progress: bool = False) -> ObservationTerms:
    """Policy log-likelihood of every observed control under every hypothesis (loops over time only).

    Args:
        policy: a :class:`~navintent_torch.policy.BoltzmannPolicy`.
        states: ``(B, T, 4)`` observed states ``(x [m], y [m], theta [rad], v [m/s])``;
            states only used by masked controls may be NaN.
        controls: ``(B, T-1)`` int64 control indices, or ``(B, T-1, 2)``
            continuous controls ``(omega [rad/s], a [m/s^2])``; control ``t`` is
            taken at state ``t``.
        mask: ``(B, T-1)`` bool, observed controls (``None`` = all).
        goal_grid: ``(K, 3)`` goal poses ``(x [m], y [m], theta [rad])``.
        betas: ``(Nb,)`` optimality values; gammas: ``(Ng,)`` discounts.
        control_tolerance: see :func:`navintent_torch.filter.interpolation_weights`.
        keep_log_probs: keep the full ``(.., U)`` log-probabilities (default: for
            discrete controls, which the ``Categorical`` observation needs).
        progress: tqdm bar over time steps.

    Returns:
        :class:`ObservationTerms` in the dtype and on the device of ``states``.
    """
    B, T, continuous = check_track_batch(states, controls, min_states=2)
    discrete = not continuous
    dtype, device = states.dtype, states.device
    if mask is None:
        mask = torch.ones(B, T - 1, dtype=torch.bool, device=device)
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != (B, T - 1):
        raise ValueError(f"mask must be a ({B}, {T - 1}) bool tensor (observed controls), got "
                         f"{tuple(getattr(mask, 'shape', ()))} {getattr(mask, 'dtype', type(mask).__name__)}")
    mask = mask.to(device)
    goal_grid, betas, gammas = _check_grid(goal_grid, betas, gammas, dtype, device)
    bad = mask & ~torch.isfinite(states[:, :-1]).all(-1)
    if bool(bad.any()):
        b, t = bad.nonzero()[0].tolist()
        raise ValueError(f"states contains NaN or inf at an observed step (trajectory {b}, time step {t})")
    U = policy.controls.shape[0]
    controls = controls.to(device)
    if discrete:
        controls = torch.where(mask, controls.to(torch.int64), torch.zeros_like(controls, dtype=torch.int64))
        out = (controls < 0) | (controls >= U)
        if bool(out.any()):
            b, t = out.nonzero()[0].tolist()
            raise ValueError(f"control index {int(controls[b, t])} (trajectory {b}, time step {t}) is outside "
                             f"[0, {U})")
        omegas = accels = None
        used = controls
    else:
        omegas, accels = control_grid(policy.controls.to(dtype))
        used = torch.where(mask[..., None], controls.to(dtype), policy.controls[0].to(dtype))
        badc = ~torch.isfinite(used).all(-1)
        if bool(badc.any()):
            b, t = badc.nonzero()[0].tolist()
            raise ValueError(f"controls contains NaN or inf at an observed step (trajectory {b}, time step {t})")
        interpolation_weights(used, omegas, accels, control_tolerance)  # raises on out-of-bounds controls
    if keep_log_probs is None:
        keep_log_probs = discrete
    z = torch.where(mask[..., None], states[:, :-1], torch.zeros_like(states[:, :-1]))
    goals = goal_grid.expand(B, *goal_grid.shape)
    lls, lps = [], []
    steps = range(T - 1)
    if progress:
        from tqdm.auto import tqdm
        steps = tqdm(steps, desc="policy log-probs", unit="step")
    with torch.no_grad():
        for t in steps:
            lp = policy.log_probs_grid(z[:, t], goals, betas, gammas).to(dtype)  # (B, K, Nb, Ng, U)
            ll = control_log_likelihood(lp, used[:, t], omegas, accels, control_tolerance)  # (B, K, Nb, Ng)
            lls.append(torch.where(mask[:, t, None, None, None], ll, torch.zeros_like(ll)))
            if keep_log_probs:
                lps.append(lp)
    return ObservationTerms(log_lik=torch.stack(lls, 1), log_probs=torch.stack(lps, 1) if keep_log_probs else None,
                            controls=used, mask=mask, discrete=discrete)


def _prior(p, n: int, name: str, dtype, device, B: int | None = None) -> torch.Tensor:
    """Normalized prior probabilities ``(n,)`` (or ``(B, n)`` where allowed); ``None`` = uniform."""
    if p is None:
        return torch.full((n,), 1.0 / n, dtype=dtype, device=device)
    t = torch.as_tensor(p, dtype=dtype, device=device)
    ok_shapes = [(n,)] + ([(B, n)] if B is not None else [])
    if tuple(t.shape) not in ok_shapes:
        raise ValueError(f"{name} must have shape {' or '.join(map(str, ok_shapes))}, got {tuple(t.shape)}")
    if not torch.isfinite(t).all() or (t < 0).any() or (t.sum(-1) <= 0).any():
        raise ValueError(f"{name} must be non-negative with a positive sum")
    return t / t.sum(-1, keepdim=True)


# -- the model ---------------------------------------------------------------------
def trajectory_model(policy, states: torch.Tensor, controls: torch.Tensor, mask: torch.Tensor | None,
                     goal_grid: torch.Tensor, betas, gammas, goal_prior=None, beta_prior=None, gamma_prior=None,
                     likelihood_scale: float = 1.0, terms: ObservationTerms | None = None):
    """Pyro model of ``B`` whole observed trajectories (see the module docstring).

    Args:
        policy: a :class:`~navintent_torch.policy.BoltzmannPolicy` (used only
            when ``terms`` is not given).
        states: ``(B, T, 4)`` observed states (m, m, rad, m/s).
        controls: ``(B, T-1)`` int64 control indices (``Categorical``
            observations) or ``(B, T-1, 2)`` continuous ``(omega [rad/s], a [m/s^2])``
            (``pyro.factor`` with the filter's interpolated log-likelihood).
        mask: ``(B, T-1)`` bool observed controls, or ``None`` (all).
        goal_grid: ``(K, 3)`` goal poses (m, m, rad).
        betas: ``(Nb,)``; gammas: ``(Ng,)``.
        goal_prior: ``(K,)`` or ``(B, K)`` prior probabilities (``None`` = uniform);
        beta_prior: ``(Nb,)``; gamma_prior: ``(Ng,)`` (normalized here).
        likelihood_scale: exponent ``tau`` of the likelihood (1 = the model).
        terms: precomputed :func:`observation_terms` of these inputs (saves
            the TTR lookups when the model is run many times).

    Sample sites (inside plate ``"trajectories"``, dim -1): ``"gamma"``,
    ``"beta"``, ``"goal"`` (int64 indices, enumerated in parallel), and the
    observation ``"controls"`` inside plate ``"time"`` (dim -2).
    """
    import pyro
    import pyro.distributions as dist
    from pyro.ops.indexing import Vindex

    if terms is None:
        terms = observation_terms(policy, states, controls, mask, goal_grid, betas, gammas)
    ll = terms.log_lik
    B, T1, K, Nb, Ng = ll.shape
    dtype, device = ll.dtype, ll.device
    gp = _prior(goal_prior, K, "goal_prior", dtype, device, B)
    bp = _prior(beta_prior, Nb, "beta_prior", dtype, device)
    cp = _prior(gamma_prior, Ng, "gamma_prior", dtype, device)
    b_idx = torch.arange(B, device=device)
    t_idx = torch.arange(T1, device=device)[:, None]
    mask_t = terms.mask.T  # (T-1, B): the time plate is dim -2
    with pyro.plate("trajectories", B, dim=-1):
        gamma = pyro.sample("gamma", dist.Categorical(probs=cp), infer=_ENUM)
        beta = pyro.sample("beta", dist.Categorical(probs=bp), infer=_ENUM)
        goal = pyro.sample("goal", dist.Categorical(probs=gp), infer=_ENUM)
        with pyro.plate("time", T1, dim=-2):
            if terms.discrete and likelihood_scale == 1.0:
                logits = Vindex(terms.log_probs)[b_idx, t_idx, goal, beta, gamma, :]  # (..., T-1, B, U)
                pyro.sample("controls", dist.Categorical(logits=logits).mask(mask_t), obs=terms.controls.T)
            else:
                lt = Vindex(ll)[b_idx, t_idx, goal, beta, gamma]  # (..., T-1, B); 0 where masked
                pyro.factor("controls", float(likelihood_scale) * lt)


def _guide(*args, **kwargs):
    """Empty guide: every latent site of :func:`trajectory_model` is enumerated."""


@dataclass
class PosteriorProblem:
    """The inputs of :func:`trajectory_model` with their observation terms computed once.

    Attributes: as the arguments of :func:`trajectory_model`; ``goal_grid``,
    ``betas``, ``gammas`` are tensors in the states' dtype and device, the
    priors normalized tensors, ``terms`` the :class:`ObservationTerms`.
    """

    policy: object
    states: torch.Tensor
    controls: torch.Tensor
    mask: torch.Tensor
    goal_grid: torch.Tensor
    betas: torch.Tensor
    gammas: torch.Tensor
    goal_prior: torch.Tensor
    beta_prior: torch.Tensor
    gamma_prior: torch.Tensor
    likelihood_scale: float
    terms: ObservationTerms = field(repr=False)

    def model_kwargs(self) -> dict:
        """Keyword arguments for :func:`trajectory_model`."""
        return dict(policy=self.policy, states=self.states, controls=self.controls, mask=self.mask,
                    goal_grid=self.goal_grid, betas=self.betas, gammas=self.gammas, goal_prior=self.goal_prior,
                    beta_prior=self.beta_prior, gamma_prior=self.gamma_prior,
                    likelihood_scale=self.likelihood_scale, terms=self.terms)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """``(B, K, Nb, Ng)``."""
        B, _, K, Nb, Ng = self.terms.log_lik.shape
        return B, K, Nb, Ng

    def log_prior(self) -> torch.Tensor:
        """``(B, K, Nb, Ng)`` joint log prior."""
        B, K, Nb, Ng = self.shape
        gp = self.goal_prior.expand(B, K)
        return (torch.log(gp)[:, :, None, None] + torch.log(self.beta_prior)[None, None, :, None]
                + torch.log(self.gamma_prior)[None, None, None, :])


def make_problem(policy, states, controls, mask, goal_grid, betas, gammas, goal_prior=None, beta_prior=None,
                 gamma_prior=None, likelihood_scale: float = 1.0, control_tolerance: float = 1e-3,
                 progress: bool = False) -> PosteriorProblem:
    """Check the inputs of :func:`trajectory_model` and compute their :class:`ObservationTerms`.

    Arguments as :func:`trajectory_model` (and :func:`observation_terms`).
    """
    if not (math.isfinite(likelihood_scale) and likelihood_scale > 0):
        raise ValueError(f"likelihood_scale must be positive and finite, got {likelihood_scale}")
    terms = observation_terms(policy, states, controls, mask, goal_grid, betas, gammas, control_tolerance,
                              progress=progress)
    dtype, device = states.dtype, states.device
    grid, betas, gammas = _check_grid(goal_grid, betas, gammas, dtype, device)
    B, K = states.shape[0], grid.shape[0]
    return PosteriorProblem(policy=policy, states=states, controls=controls, mask=terms.mask, goal_grid=grid,
                            betas=betas, gammas=gammas,
                            goal_prior=_prior(goal_prior, K, "goal_prior", dtype, device, B),
                            beta_prior=_prior(beta_prior, betas.numel(), "beta_prior", dtype, device),
                            gamma_prior=_prior(gamma_prior, gammas.numel(), "gamma_prior", dtype, device),
                            likelihood_scale=float(likelihood_scale), terms=terms)


# -- exact inference ---------------------------------------------------------------
def direct_log_posterior(problem: PosteriorProblem) -> torch.Tensor:
    """Closed-form joint posterior: ``(B, K, Nb, Ng)`` normalized log-probabilities of ``(goal, beta, gamma)``.

    ``log p(h | u) = log p(h) + tau sum_t log P(u_t | z_t; h) - logsumexp_h(...)``.
    """
    lj = problem.log_prior() + problem.likelihood_scale * problem.terms.log_lik.sum(1)
    return lj - torch.logsumexp(lj, dim=(1, 2, 3), keepdim=True)


def direct_log_evidence(problem: PosteriorProblem) -> torch.Tensor:
    """``(B,)`` log marginal likelihood ``log sum_h p(h) prod_t P(u_t | z_t; h)^tau`` (nats)."""
    lj = problem.log_prior() + problem.likelihood_scale * problem.terms.log_lik.sum(1)
    return torch.logsumexp(lj, dim=(1, 2, 3))


def enumerated_log_posterior(problem: PosteriorProblem) -> torch.Tensor:
    """Joint posterior from Pyro's parallel enumeration of :func:`trajectory_model`.

    The model runs once under ``poutine.enum`` (enumeration dims left of the two
    plates); the log-probabilities of all sites (``Trace.compute_log_prob``:
    masks and plates applied) are summed over the time plate and broadcast into
    the joint over the enumerated values, then normalized.

    Returns:
        ``(B, K, Nb, Ng)`` normalized log-probabilities of ``(goal, beta, gamma)``.
    """
    from pyro import poutine
    B, K, Nb, Ng = problem.shape
    with torch.no_grad():
        tr = poutine.trace(poutine.enum(trajectory_model, first_available_dim=-3)).get_trace(
            **problem.model_kwargs())
        tr.compute_log_prob()
    total = None
    dims = {}
    for name, site in tr.nodes.items():
        if site["type"] != "sample":
            continue
        lp = site["log_prob"]
        if any(f.name == "time" for f in site["cond_indep_stack"]):
            lp = lp.sum(-2, keepdim=True)
        total = lp if total is None else total + lp
        if name in _SITES:
            dims[name] = site["infer"]["_enumerate_dim"]
    nd = max(-min(dims.values()), total.dim())
    total = total.reshape((1,) * (nd - total.dim()) + tuple(total.shape))  # dims [..., time(1), B]
    order = [nd - 1] + [nd + dims[s] for s in _SITES]
    rest = [d for d in range(nd) if d not in order]
    joint = total.permute(order + rest)  # (B, K, Nb, Ng, 1, ...): the rest are size-1 dims
    joint = joint.reshape(joint.shape[:4]).expand(B, K, Nb, Ng)
    return joint - torch.logsumexp(joint, dim=(1, 2, 3), keepdim=True)


def pyro_marginals(problem: PosteriorProblem) -> dict:
    """Posterior marginals from ``TraceEnum_ELBO.compute_marginals``.

    Returns:
        dict ``goal (B, K)``, ``beta (B, Nb)``, ``gamma (B, Ng)`` probabilities.
    """
    from pyro.infer import TraceEnum_ELBO
    with torch.no_grad():
        m = TraceEnum_ELBO(max_plate_nesting=2).compute_marginals(trajectory_model, _guide, **problem.model_kwargs())
    return {s: torch.softmax(m[s].logits, -1) for s in _SITES}


def pyro_log_evidence(problem: PosteriorProblem) -> float:
    """Total log marginal likelihood of all ``B`` trajectories (nats), ``-TraceEnum_ELBO.loss``.

    With every latent site enumerated and an empty guide the ELBO is exact.
    """
    from pyro.infer import TraceEnum_ELBO
    with torch.no_grad():
        return -float(TraceEnum_ELBO(max_plate_nesting=2).loss(trajectory_model, _guide, **problem.model_kwargs()))


def sample_posterior(problem: PosteriorProblem, num_draws: int, seed: int = 0,
                     max_elements: int = 2 ** 23) -> dict:
    """Exact joint posterior draws of ``(goal, beta, gamma)`` by ``infer_discrete``.

    :func:`trajectory_model` runs inside a ``pyro.plate("draws", n, dim=-3)``
    under ``infer_discrete(temperature=1)`` (forward filtering, backward
    sampling over the enumerated sites), so each trajectory gets independent
    exact draws. Pyro broadcasts the observation site over the draws plate,
    which makes tensors of ``K Nb Ng n (T-1) B`` elements; the draws are
    therefore made in chunks of ``n`` with ``K Nb Ng n (T-1) B <= max_elements``
    (memory, not accuracy: the chunks are independent draws too). Pyro samples
    from torch's global generator; it is seeded with ``seed`` inside
    ``torch.random.fork_rng`` so the caller's global random state is left as it was.

    Args:
        problem: the :class:`PosteriorProblem`.
        num_draws: draws per trajectory ``S``.
        seed: random seed.
        max_elements: memory bound of one chunk (see above).

    Returns:
        dict ``goal``, ``beta``, ``gamma``: ``(B, S)`` int64 indices.
    """
    import pyro
    from pyro import poutine
    from pyro.infer import infer_discrete
    if num_draws < 1:
        raise ValueError(f"num_draws must be positive, got {num_draws}")
    B, K, Nb, Ng = problem.shape
    T1 = problem.terms.log_lik.shape[1]
    chunk = int(max(1, min(num_draws, max_elements // max(1, K * Nb * Ng * T1 * B))))
    kw = problem.model_kwargs()

    def draws_model(n):
        with pyro.plate("draws", n, dim=-3):
            trajectory_model(**kw)

    sampler = infer_discrete(draws_model, first_available_dim=-4, temperature=1)
    parts = {s: [] for s in _SITES}
    dev = problem.states.device
    with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []), torch.no_grad():
        torch.manual_seed(int(seed))
        done = 0
        while done < num_draws:
            n = min(chunk, num_draws - done)
            tr = poutine.trace(sampler).get_trace(n)
            for s in _SITES:
                parts[s].append(tr.nodes[s]["value"].reshape(n, B))  # (n, 1, B) -> (n, B)
            done += n
    return {s: torch.cat(v, 0).T.contiguous().to(torch.int64) for s, v in parts.items()}


def posterior_over_time(problem: PosteriorProblem) -> torch.Tensor:
    """Exact joint posterior after each prefix of the controls.

    Returns:
        ``(B, T, K, Nb, Ng)`` normalized log-probabilities; index ``t`` has
        seen the controls ``0..t-1`` (``t = 0`` is the prior), as
        :class:`~navintent_torch.filter.FilterRun` records.
    """
    ll = problem.likelihood_scale * problem.terms.log_lik
    cum = torch.cat([torch.zeros_like(ll[:, :1]), torch.cumsum(ll, 1)], 1)
    lj = problem.log_prior()[:, None] + cum
    return lj - torch.logsumexp(lj, dim=(2, 3, 4), keepdim=True)


def joint_marginals(log_post: torch.Tensor) -> dict:
    """``(..., K, Nb, Ng)`` joint log-probabilities -> dict of marginal probabilities
    ``goal (..., K)``, ``beta (..., Nb)``, ``gamma (..., Ng)``."""
    p = log_post.exp()
    return {"goal": p.sum((-1, -2)), "beta": p.sum((-1, -3)), "gamma": p.sum((-2, -3))}


# -- agreement with the filter ---------------------------------------------------------
def total_variation(log_p: torch.Tensor, log_q: torch.Tensor, dims=(1, 2, 3)) -> torch.Tensor:
    """``0.5 sum |p - q|`` over ``dims`` of two log-probability tensors (e.g. ``(B, K, Nb, Ng)`` -> ``(B,)``)."""
    return 0.5 * (log_p.exp() - log_q.exp()).abs().sum(dims)


def _float_tuple(x):
    """A tuple of Python floats (via float64: a float32 tensor of 0.1 is not 0.1), or ``None``."""
    return None if x is None else tuple(float(v) for v in torch.as_tensor(x, dtype=torch.float64).reshape(-1))


def filter_joint_posterior(policy, states: torch.Tensor, controls: torch.Tensor, state_mask, goal_grid,
                           betas, gammas, beta_prior=None, gamma_prior=None,
                           control_tolerance: float = 1e-3) -> torch.Tensor:
    """The online filter run with ``goal_grid`` as a static particle set.

    :func:`~navintent_torch.filter.run_filter` with
    ``FilterConfig(walk_sigma=(0, 0, 0), zeta_threshold=inf, ess_fraction=0)``
    (no random walk, no re-draws, no resampling) and ``goal_candidates=goal_grid``.

    Args:
        policy, states ``(B, T, 4)``, controls ``(B, T-1)`` or ``(B, T-1, 2)``,
        state_mask ``(B, T)`` bool or ``(B,)`` lengths or ``None``: as
        :func:`~navintent_torch.filter.run_filter`.
        goal_grid: ``(K, 3)``; betas, gammas, beta_prior, gamma_prior: the hypotheses and priors.

    Returns:
        ``(B, K, Nb, Ng)`` the filter's final joint log-weights.
    """
    bt = _float_tuple
    cfg = FilterConfig(betas=bt(betas), gammas=bt(gammas), beta_prior=bt(beta_prior), gamma_prior=bt(gamma_prior),
                       walk_sigma=(0.0, 0.0, 0.0), zeta_threshold=float("inf"), ess_fraction=0.0,
                       control_tolerance=control_tolerance)
    run = run_filter(policy, states, controls, mask=state_mask, config=cfg, record=False, goal_candidates=goal_grid)
    return run.belief.log_w


def _control_mask(state_mask, B: int, T: int, device) -> torch.Tensor:
    """Control mask ``(B, T-1)`` as the filter derives it from a state mask or lengths."""
    if state_mask is None:
        return torch.ones(B, T - 1, dtype=torch.bool, device=device)
    sm = state_mask.to(device)
    if sm.dtype != torch.bool:
        sm = torch.arange(T, device=device)[None, :] < sm[:, None]
    return sm[:, :-1] & sm[:, 1:]


def agreement_check(policy, states: torch.Tensor, controls: torch.Tensor, state_mask, goal_grid, betas, gammas,
                    beta_prior=None, gamma_prior=None) -> dict:
    """Online filter (static grid) versus the exact Pyro posterior, per trajectory.

    Args: as :func:`filter_joint_posterior` (uniform goal prior: the filter's).

    Returns:
        dict: ``tv (B,)`` total variation between the filter's joint and
        :func:`enumerated_log_posterior`, ``tv_max``, ``tv_direct_max`` (filter
        against :func:`direct_log_posterior`), ``pyro_vs_direct_max`` (largest
        absolute difference of the two exact log posteriors at entries with
        probability > 1e-12), and the three log posteriors.
    """
    B, T = states.shape[:2]
    cmask = _control_mask(state_mask, B, T, states.device)
    prob = make_problem(policy, states, controls, cmask, goal_grid, betas, gammas, beta_prior=beta_prior,
                        gamma_prior=gamma_prior)
    lp_filter = filter_joint_posterior(policy, states, controls, state_mask, prob.goal_grid, betas, gammas,
                                       beta_prior, gamma_prior)
    lp_pyro = enumerated_log_posterior(prob)
    lp_direct = direct_log_posterior(prob)
    tv = total_variation(lp_filter.to(lp_pyro), lp_pyro)
    sig = lp_direct > math.log(1e-12)
    return {"tv": tv, "tv_max": float(tv.max()), "tv_direct_max": float(total_variation(lp_filter.to(lp_pyro),
                                                                                      lp_direct).max()),
            "pyro_vs_direct_max": float((lp_pyro - lp_direct)[sig].abs().max()),
            "log_post_filter": lp_filter, "log_post_pyro": lp_pyro, "log_post_direct": lp_direct}


# -- calibration statistics ---------------------------------------------------------------
def _uniform(shape, generator, dtype=torch.float64):
    return torch.rand(shape, generator=generator, dtype=dtype)


def randomized_ranks(truth: torch.Tensor, draws: torch.Tensor,
                     generator: torch.Generator | None = None) -> torch.Tensor:
    """SBC rank of the truth among posterior draws, ties broken uniformly at random.

    ``rank = #{l: f_l < f*} + U{0, ..., #{l: f_l = f*}}``. When the truth and
    the ``L`` draws are exchangeable (a calibrated posterior) the rank is
    uniform on ``{0, ..., L}`` exactly, also for discrete quantities.

    Args:
        truth: ``(N,)`` true values of a scalar quantity.
        draws: ``(N, L)`` posterior draws of it.
        generator: ``torch.Generator`` (CPU) for the tie-breaking.

    Returns:
        ``(N,)`` int64 ranks in ``[0, L]``.
    """
    if draws.dim() != 2 or truth.shape != draws.shape[:1]:
        raise ValueError(f"expected truth (N,) and draws (N, L), got {tuple(truth.shape)} and {tuple(draws.shape)}")
    less = (draws < truth[:, None]).sum(1)
    ties = (draws == truth[:, None]).sum(1)
    u = _uniform(less.shape, generator).to(less.device)
    return less + torch.floor(u * (ties + 1).to(u.dtype)).to(torch.int64).clamp(max=ties)


def randomized_pit(values: torch.Tensor, probs: torch.Tensor, truth_index: torch.Tensor,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """Randomized probability integral transform of discrete posteriors.

    ``u = P(f < f*) + V P(f = f*)`` with ``V ~ U(0, 1)``, where ``f`` takes
    the value ``values[j]`` with posterior probability ``probs[n, j]``; ``u`` is
    uniform on (0, 1) for a calibrated posterior.

    Args:
        values: ``(J,)`` the values of the quantity for each support point (ties allowed).
        probs: ``(N, J)`` posterior probabilities of the support points.
        truth_index: ``(N,)`` int64 index of the true support point.
        generator: for ``V``.

    Returns:
        ``(N,)`` PIT values in [0, 1].
    """
    f_true = values[truth_index]  # (N,)
    lt = (probs * (values[None, :] < f_true[:, None])).sum(1)
    eq = (probs * (values[None, :] == f_true[:, None])).sum(1)
    v = _uniform(lt.shape, generator, probs.dtype).to(probs.device)
    return (lt + v * eq).clamp(0.0, 1.0)


def hpd_statistic(log_post: torch.Tensor, truth_index: torch.Tensor,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """Where the truth falls in the highest-posterior ordering of the hypotheses.

    ``s = P(p(h) > p(h*)) + V P(p(h) = p(h*))``, ``V ~ U(0, 1)``: the posterior
    mass of hypotheses more probable than the truth, randomized over ties. The
    truth lies in the randomized highest-posterior credible set of level
    ``alpha`` (the most probable hypotheses, the boundary one included with
    the probability that makes its mass exactly ``alpha``) iff ``s < alpha``;
    for a calibrated posterior ``s`` is uniform, so the set covers the truth
    with probability ``alpha`` exactly (plain highest-posterior sets, mass
    ``>= alpha``, over-cover a discrete posterior).

    Args:
        log_post: ``(N, H)`` log posterior over ``H`` hypotheses (any shape
            ``(N, ...)`` is flattened).
        truth_index: ``(N,)`` flat index of the true hypothesis.
        generator: for ``V``.

    Returns:
        ``(N,)`` values in [0, 1].
    """
    p = log_post.reshape(log_post.shape[0], -1).exp()
    pt = p.gather(1, truth_index[:, None])  # (N, 1)
    more = (p * (p > pt)).sum(1)
    eq = (p * (p == pt)).sum(1)
    v = _uniform(more.shape, generator, p.dtype).to(p.device)
    return (more + v * eq).clamp(0.0, 1.0)


def rank_chi2_pvalue(ranks: torch.Tensor, num_draws: int, n_bins: int) -> float:
    """Chi-square test that SBC ranks in ``{0..num_draws}`` are uniform, in ``n_bins`` equal bins.

    ``num_draws + 1`` must be a multiple of ``n_bins``. Returns the p-value.
    """
    if (num_draws + 1) % n_bins:
        raise ValueError(f"num_draws + 1 = {num_draws + 1} is not a multiple of n_bins = {n_bins}")
    counts = torch.bincount(ranks.cpu() // ((num_draws + 1) // n_bins), minlength=n_bins).double().numpy()
    return float(_scipy_stats().chisquare(counts).pvalue)


def ks_uniform_pvalue(u: torch.Tensor) -> float:
    """Kolmogorov-Smirnov test of ``u (N,)`` against U(0, 1) (exact small-sample p-value)."""
    return float(_scipy_stats().kstest(u.detach().cpu().double().numpy(), "uniform").pvalue)


def coverage_pvalue(covered: int, n: int, level: float) -> float:
    """Two-sided exact binomial test of ``covered`` successes in ``n`` at rate ``level``."""
    return float(_scipy_stats().binomtest(int(covered), int(n), float(level)).pvalue)


@dataclass
class SBCResult:
    """Simulation-based calibration results for ``N`` simulations.

    Attributes:
        ranks: per quantity (``goal_x``, ``goal_y``, ``goal_theta``, ``beta``,
            ``gamma``) the ``(N,)`` randomized ranks among ``num_draws`` posterior draws.
        pit: per quantity the ``(N,)`` randomized PIT values (exact posterior).
        hpd: ``(N,)`` :func:`hpd_statistic` of the joint.
        num_draws, n_bins: draws per simulation and bins of the rank test.
        rank_pvalues: per quantity the chi-square p-value of the ranks.
        pit_pvalues: per quantity the KS p-value of the PIT values, plus
            ``"joint_hpd"``: the KS p-value of ``hpd``.
        coverage50, coverage90: fraction of simulations whose truth lies in
            the randomized 50 % / 90 % joint highest-posterior set.
        coverage_pvalues: exact binomial p-values of those against 0.5 / 0.9.
        hpd_coverage50, hpd_coverage90: coverage of the plain (not randomized)
            highest-posterior sets of mass >= alpha, and ``hpd_mass50``,
            ``hpd_mass90`` their mean posterior mass (the rate a calibrated
            posterior covers at).
        arrived: simulations that hit the (vanishing) arrival radius (0 expected).
        settings: the sizes and priors used.
    """

    ranks: dict
    pit: dict
    hpd: torch.Tensor
    num_draws: int
    n_bins: int
    rank_pvalues: dict
    pit_pvalues: dict
    coverage50: float
    coverage90: float
    coverage_pvalues: dict
    hpd_coverage50: float
    hpd_coverage90: float
    hpd_mass50: float
    hpd_mass90: float
    arrived: int
    settings: dict

    @property
    def min_pvalue(self) -> float:
        """Smallest p-value of all the tests."""
        return min(list(self.rank_pvalues.values()) + list(self.pit_pvalues.values())
                   + list(self.coverage_pvalues.values()))

    def summary(self) -> dict:
        """JSON-serializable summary (p-values, coverages, sizes)."""
        return {"rank_chi2_pvalues": self.rank_pvalues, "pit_ks_pvalues": self.pit_pvalues,
                "coverage50": self.coverage50, "coverage90": self.coverage90,
                "coverage_binomial_pvalues": self.coverage_pvalues,
                "hpd_coverage50": self.hpd_coverage50, "hpd_coverage90": self.hpd_coverage90,
                "hpd_mean_mass50": self.hpd_mass50, "hpd_mean_mass90": self.hpd_mass90,
                "min_pvalue": self.min_pvalue, "num_draws": self.num_draws, "n_bins": self.n_bins,
                "arrived": self.arrived, **self.settings}


def _plain_hpd(log_post: torch.Tensor, truth_index: torch.Tensor, level: float):
    """Coverage and mass of the smallest highest-posterior sets with mass >= level."""
    p = log_post.reshape(log_post.shape[0], -1).exp()
    ps, order = torch.sort(p, 1, descending=True)
    cum = torch.cumsum(ps, 1)
    n_in = (cum < level - 1e-12).sum(1) + 1  # include the first that reaches the level
    rank_true = (order == truth_index[:, None]).to(torch.int64).argmax(1)
    mass = cum.gather(1, (n_in - 1)[:, None]).squeeze(1)
    return (rank_true < n_in).double(), mass


def simulation_based_calibration(policy, goal_grid: torch.Tensor, n_sims: int = 40, n_steps: int = 12,
                                 betas=(0.1, 10.0), gammas=(0.9, 0.99), goal_prior=None, beta_prior=None,
                                 gamma_prior=None, num_draws: int = 19, n_bins: int = 5, seed: int = 0,
                                 infer_beta_prior=None, infer_gamma_prior=None, infer_likelihood_scale: float = 1.0,
                                 region: float = 8.0, max_start_speed: float = 1.5,
                                 progress: bool = False) -> SBCResult:
    """Simulation-based calibration of the exact posterior on synthetic data.

    For each of ``n_sims`` simulations: a start from
    :func:`~navintent_torch.synth.random_scenarios` (its goal is not used),
    ``(goal, beta, gamma)`` drawn from the prior (goal from ``goal_grid``), a
    trajectory of exactly ``n_steps`` controls from
    :func:`~navintent_torch.synth.simulate` (arrival radius 1e-9 m, i.e. no
    stopping rule: a goal-dependent stop would be information the model does
    not use), then inference (the prior and tempering of inference may be set
    apart from the simulation's to check that miscalibration is detected).

    Statistics (documented in :func:`randomized_ranks`, :func:`randomized_pit`,
    :func:`hpd_statistic`): for the scalar quantities ``goal_x``, ``goal_y``,
    ``goal_theta``, ``beta``, ``gamma``, the randomized rank of the truth
    among ``num_draws`` exact posterior draws (:func:`sample_posterior`, Pyro's
    ``infer_discrete``), tested for uniformity by a chi-square test on
    ``n_bins`` bins, and the randomized PIT from the exact marginal (KS test);
    for the joint, the randomized highest-posterior statistic (KS test) and
    the coverage of the 50 % and 90 % randomized highest-posterior sets
    (exact binomial tests).

    Args:
        policy: the :class:`~navintent_torch.policy.BoltzmannPolicy` (its dtype is used).
        goal_grid: ``(K, 3)`` goal poses (m, m, rad), the support of the goal prior.
        n_sims: number of simulations ``N``.
        n_steps: controls per trajectory.
        betas, gammas: the hypothesis grids; goal_prior ``(K,)``, beta_prior,
            gamma_prior: the prior (``None`` = uniform).
        num_draws: posterior draws per simulation ``L`` (``L + 1`` a multiple of ``n_bins``).
        n_bins: bins of the rank chi-square test.
        seed: seeds everything (scenarios, truths, controls, draws, tie-breaking).
        infer_beta_prior, infer_gamma_prior: the priors inference uses
            (``None`` = the true ones); infer_likelihood_scale: its tempering.
        region, max_start_speed: of the start states (m, m/s).
        progress: progress bars.

    Returns:
        :class:`SBCResult`.
    """
    from .synth import random_scenarios, simulate
    if n_sims < 2 or n_steps < 1:
        raise ValueError(f"need n_sims >= 2 and n_steps >= 1, got {n_sims}, {n_steps}")
    dtype = policy.controls.dtype
    device = policy.controls.device
    grid, bt, gm = _check_grid(goal_grid, betas, gammas, dtype, device)
    K, Nb, Ng = grid.shape[0], bt.numel(), gm.numel()
    gp = _prior(goal_prior, K, "goal_prior", dtype, device)
    bp = _prior(beta_prior, Nb, "beta_prior", dtype, device)
    cp = _prior(gamma_prior, Ng, "gamma_prior", dtype, device)
    gen = torch.Generator().manual_seed(int(seed))
    starts, _ = random_scenarios(n_sims, gen, region=region, min_goal_distance=0.0, max_start_speed=max_start_speed,
                                 dtype=dtype)
    k_true = torch.multinomial(gp.cpu(), n_sims, replacement=True, generator=gen).to(device)
    b_true = torch.multinomial(bp.cpu(), n_sims, replacement=True, generator=gen).to(device)
    c_true = torch.multinomial(cp.cpu(), n_sims, replacement=True, generator=gen).to(device)
    h = float(policy.q.h)
    batch = simulate(policy, starts.to(device), grid[k_true], bt[b_true], gm[c_true], t_max=n_steps * h,
                     generator=gen if device.type == "cpu" else int(seed) + 1, arrival="position",
                     arrive_radius=1e-9, progress=progress)
    prob = make_problem(policy, batch.states, batch.control_indices, batch.mask, grid, bt, gm, goal_prior=gp,
                        beta_prior=bp if infer_beta_prior is None else infer_beta_prior,
                        gamma_prior=cp if infer_gamma_prior is None else infer_gamma_prior,
                        likelihood_scale=infer_likelihood_scale, progress=progress)
    log_post = direct_log_posterior(prob)  # (N, K, Nb, Ng)
    draws = sample_posterior(prob, num_draws, seed=int(seed) + 7)
    marg = joint_marginals(log_post)
    quantities = {"goal_x": ("goal", grid[:, 0], k_true), "goal_y": ("goal", grid[:, 1], k_true),
                  "goal_theta": ("goal", grid[:, 2], k_true), "beta": ("beta", bt, b_true),
                  "gamma": ("gamma", gm, c_true)}
    ranks, pit, rank_p, pit_p = {}, {}, {}, {}
    for q, (site, vals, truth) in quantities.items():
        ranks[q] = randomized_ranks(vals[truth], vals[draws[site]], gen)
        pit[q] = randomized_pit(vals, marg[site], truth, gen)
        rank_p[q] = rank_chi2_pvalue(ranks[q], num_draws, n_bins)
        pit_p[q] = ks_uniform_pvalue(pit[q])
    flat_true = (k_true * Nb + b_true) * Ng + c_true
    hpd = hpd_statistic(log_post, flat_true, gen)
    pit_p["joint_hpd"] = ks_uniform_pvalue(hpd)
    cov = {a: int((hpd < a).sum()) for a in (0.5, 0.9)}
    c50, m50 = _plain_hpd(log_post, flat_true, 0.5)
    c90, m90 = _plain_hpd(log_post, flat_true, 0.9)
    settings = {"n_sims": int(n_sims), "n_steps": int(n_steps), "goals": int(K), "betas": bt.tolist(),
                "gammas": gm.tolist(), "seed": int(seed), "infer_likelihood_scale": float(infer_likelihood_scale),
                "infer_beta_prior": None if infer_beta_prior is None else [float(v) for v in infer_beta_prior],
                "infer_gamma_prior": None if infer_gamma_prior is None else [float(v) for v in infer_gamma_prior]}
    return SBCResult(ranks=ranks, pit=pit, hpd=hpd, num_draws=int(num_draws), n_bins=int(n_bins),
                     rank_pvalues=rank_p, pit_pvalues=pit_p, coverage50=cov[0.5] / n_sims,
                     coverage90=cov[0.9] / n_sims,
                     coverage_pvalues={"coverage50": coverage_pvalue(cov[0.5], n_sims, 0.5),
                                       "coverage90": coverage_pvalue(cov[0.9], n_sims, 0.9)},
                     hpd_coverage50=float(c50.mean()), hpd_coverage90=float(c90.mean()),
                     hpd_mass50=float(m50.mean()), hpd_mass90=float(m90.mean()),
                     arrived=int(batch.arrived.sum()), settings=settings)


# -- distances between samples ----------------------------------------------------------
def wasserstein1(x: torch.Tensor, y: torch.Tensor, x_weights: torch.Tensor | None = None,
                 y_weights: torch.Tensor | None = None) -> float:
    """Wasserstein-1 distance between two weighted 1D samples, ``int |F_x - F_y|`` (units of the samples).

    Args:
        x: ``(N,)`` and y: ``(M,)`` samples; x_weights ``(N,)``, y_weights
            ``(M,)`` non-negative weights (``None`` = equal), normalized here.
    """
    x = torch.as_tensor(x).reshape(-1).double().cpu()
    y = torch.as_tensor(y).reshape(-1).double().cpu()
    if x.numel() == 0 or y.numel() == 0:
        raise ValueError("wasserstein1 needs non-empty samples")
    if not (torch.isfinite(x).all() and torch.isfinite(y).all()):
        raise ValueError("wasserstein1: samples contain NaN or inf")

    def cdf_at(s, w, pts):
        w = torch.ones_like(s) if w is None else torch.as_tensor(w).reshape(-1).double().cpu()
        if w.shape != s.shape or (w < 0).any() or w.sum() <= 0:
            raise ValueError("weights must match their sample, be non-negative and not all zero")
        ss, order = torch.sort(s)
        cw = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(w[order], 0) / w.sum()])
        return cw[torch.searchsorted(ss, pts, right=True)]

    pts = torch.sort(torch.cat([x, y])).values
    d = torch.diff(pts)
    fx = cdf_at(x, x_weights, pts[:-1])
    fy = cdf_at(y, y_weights, pts[:-1])
    return float(((fx - fy).abs() * d).sum())


def histogram_tv(p: torch.Tensor, q: torch.Tensor) -> float:
    """Total variation ``0.5 sum |p - q|`` between two histograms (counts or weights, normalized here)."""
    p = torch.as_tensor(p).double().reshape(-1)
    q = torch.as_tensor(q).double().reshape(-1)
    if p.shape != q.shape or p.sum() <= 0 or q.sum() <= 0:
        raise ValueError("histograms must have the same bins and positive totals")
    return float(0.5 * (p / p.sum() - q / q.sum()).abs().sum())


# -- real data: posterior predictive and online versus offline ---------------------------------
def _simulate_hypotheses(policy, starts, problem, k, b, c, n_steps, seed):
    from .synth import simulate
    h = float(policy.q.h)
    dev = starts.device
    return simulate(policy, starts, problem.goal_grid[k], problem.betas[b], problem.gammas[c], t_max=n_steps * h,
                    generator=torch.Generator().manual_seed(int(seed)) if dev.type == "cpu" else int(seed),
                    arrival="position", arrive_radius=1e-9)


def _sample_summaries(states, controls):
    """Speeds (m/s) of all states, turn rates (rad/s) and accelerations (m/s^2) of all controls, flat."""
    return states[..., 3].reshape(-1), controls[..., 0].reshape(-1), controls[..., 1].reshape(-1)


def posterior_predictive_check(problem: PosteriorProblem, num_draws: int = 20, seed: int = 0) -> dict:
    """Posterior (and prior) predictive check of real windows with continuous controls.

    For every window, ``num_draws`` exact posterior draws of ``(goal, beta, gamma)``
    (:func:`sample_posterior`); from the window's observed first state one
    trajectory per draw of the same number of steps is simulated with
    :func:`~navintent_torch.synth.simulate` (no stopping rule, as in the
    model). The pooled speeds (all states), turn rates and accelerations (all
    controls) and control-index histograms are compared with the observed
    ones: Wasserstein-1 distances for the continuous quantities, total
    variation for the 35-bin control histogram (an observed continuous control
    counts for the four grid controls around it with its bilinear weights, as
    in the likelihood). The same is done with draws from the prior as a
    reference: a model that learned something from the data is closer to it
    under the posterior than under the prior.

    Args:
        problem: a :class:`PosteriorProblem` of ``B`` windows, states ``(B, T, 4)``,
            continuous controls ``(B, T-1, 2)``, all observed.
        num_draws: simulated trajectories per window and per predictive.
        seed: seeds the draws and the simulations.

    Returns:
        dict: ``posterior`` and ``prior``, each ``{speed_w1 [m/s], turn_rate_w1
        [rad/s], accel_w1 [m/s^2], control_tv}``; ``samples`` (tensors for
        plots), ``omegas``/``accels`` (the control grid), ``num_draws``.
    """
    if problem.terms.discrete:
        raise ValueError("posterior_predictive_check expects continuous controls (real data)")
    if not bool(problem.mask.all()):
        raise ValueError("posterior_predictive_check expects fully observed windows (mask all true)")
    policy = problem.policy
    B, T = problem.states.shape[:2]
    S = int(num_draws)
    obs_v, obs_w, obs_a = _sample_summaries(problem.states, problem.controls)
    omegas, accels = control_grid(policy.controls.to(problem.states.dtype))
    U = policy.controls.shape[0]
    idx, wts = interpolation_weights(problem.controls.reshape(-1, 2), omegas, accels, 1e-3)
    obs_hist = torch.bincount(idx.reshape(-1).cpu(), weights=wts.reshape(-1).double().cpu(), minlength=U)
    starts = problem.states[:, 0].repeat_interleave(S, 0)  # (B*S, 4), window-major
    post = sample_posterior(problem, S, seed=seed)
    g = torch.Generator().manual_seed(int(seed) + 11)
    K = problem.shape[1]
    prior_draws = {"goal": torch.multinomial(problem.goal_prior.expand(B, K).cpu(), S, replacement=True, generator=g)}
    for site, pr in (("beta", problem.beta_prior), ("gamma", problem.gamma_prior)):
        prior_draws[site] = torch.multinomial(pr.cpu(), B * S, replacement=True, generator=g).reshape(B, S)
    out, samples = {}, {"observed": {"speed": obs_v, "turn_rate": obs_w, "accel": obs_a, "control_hist": obs_hist}}
    for j, (name, dr) in enumerate((("posterior", post), ("prior", prior_draws))):
        dev = problem.states.device
        k, b, c = (dr[s].reshape(-1).to(dev) for s in _SITES)
        sim = _simulate_hypotheses(policy, starts, problem, k, b, c, T - 1, int(seed) + 101 + j)
        v, w, a = _sample_summaries(sim.states, sim.controls)
        hist = torch.bincount(sim.control_indices.reshape(-1).cpu().clamp(min=0), minlength=U).double()
        out[name] = {"speed_w1": wasserstein1(v, obs_v), "turn_rate_w1": wasserstein1(w, obs_w),
                     "accel_w1": wasserstein1(a, obs_a), "control_tv": histogram_tv(hist, obs_hist)}
        samples[name] = {"speed": v, "turn_rate": w, "accel": a, "control_hist": hist}
    out["samples"] = samples
    out["num_draws"] = S
    out["omegas"], out["accels"] = omegas.tolist(), accels.tolist()
    return out


def online_vs_offline(problem: PosteriorProblem, config: FilterConfig | None = None, seed: int = 0,
                      goal_candidates: torch.Tensor | None = None) -> dict:
    """How far the online filter (evolving particles) is from the exact posterior over time.

    The filter (:func:`~navintent_torch.filter.run_filter` with ``config``,
    default :class:`~navintent_torch.filter.FilterConfig` with the problem's
    ``betas``/``gammas``/priors: 50 particles from the spread-out set, random
    walk, re-draws, resampling) runs on each window; the exact posterior is
    :func:`posterior_over_time` on the goal grid. At every time ``t`` (after
    ``t`` controls): total variation between the filter's and the exact
    marginals of ``beta`` and of ``gamma``, and the distance (m) between the
    filter's posterior-mean goal position and the exact one.

    Args:
        problem: a :class:`PosteriorProblem` of fully observed windows.
        config: the filter's settings (its betas/gammas must be the problem's).
        seed: the filter's seed (per-trajectory streams).
        goal_candidates: the filter's initial particles (``None``: its
            spread-out set); with ``problem.goal_grid`` and a static ``config``
            the distances vanish (a check of this function).

    Returns:
        dict: ``beta_tv``, ``gamma_tv``, ``goal_distance_m``: ``(B, T)``
        tensors; ``summary``: their means over windows and time, at the last
        step, and their maxima; ``times`` ``(T,)`` s.
    """
    if config is None:
        config = FilterConfig(betas=tuple(problem.betas.tolist()), gammas=tuple(problem.gammas.tolist()),
                              beta_prior=tuple(problem.beta_prior.tolist()),
                              gamma_prior=tuple(problem.gamma_prior.tolist()))
    if len(config.betas) != problem.betas.numel() or len(config.gammas) != problem.gammas.numel() or \
            not torch.allclose(torch.tensor(config.betas, dtype=torch.float64), problem.betas.double().cpu()) or \
            not torch.allclose(torch.tensor(config.gammas, dtype=torch.float64), problem.gammas.double().cpu()):
        raise ValueError("the filter's betas/gammas must be the problem's")
    B, T = problem.states.shape[:2]
    smask = torch.ones(B, T, dtype=torch.bool, device=problem.states.device)
    smask[:, 1:] = problem.mask
    run = run_filter(problem.policy, problem.states, problem.controls, mask=smask, config=config, generator=int(seed),
                     goal_candidates=goal_candidates)
    exact = joint_marginals(posterior_over_time(problem))  # (B, T, .)
    beta_tv = 0.5 * (run.beta.to(exact["beta"]) - exact["beta"]).abs().sum(-1)
    gamma_tv = 0.5 * (run.gamma.to(exact["gamma"]) - exact["gamma"]).abs().sum(-1)
    mean_xy = exact["goal"] @ problem.goal_grid[:, :2]  # (B, T, 2)
    gdist = (run.mean_goal[..., :2].to(mean_xy) - mean_xy).norm(dim=-1)

    def stats(x):
        return {"mean": float(x.mean()), "final_mean": float(x[:, -1].mean()), "max": float(x.max())}

    return {"beta_tv": beta_tv, "gamma_tv": gamma_tv, "goal_distance_m": gdist,
            "times": torch.arange(T, dtype=torch.float64) * float(problem.policy.q.h),
            "redraws": int(run.redraws[:, -1].sum()),
            "summary": {"beta_tv": stats(beta_tv), "gamma_tv": stats(gamma_tv),
                        "goal_distance_m": stats(gdist), "filter_redraws_total": int(run.redraws[:, -1].sum())}}


# -- plots ---------------------------------------------------------------------------------
def _plot_sbc(res: SBCResult, path):
    from .plotting import make_figure, save_figure
    names = list(res.ranks)
    fig, axes = make_figure(1, len(names) + 1, figsize=(2.6 * (len(names) + 1), 2.8))
    n = res.hpd.numel()
    for ax, q in zip(axes[:-1], names):
        r = res.ranks[q].cpu().numpy()
        ax.hist(r, bins=res.n_bins, range=(-0.5, res.num_draws + 0.5), color="tab:blue", alpha=0.8)
        ax.axhline(n / res.n_bins, color="k", lw=1, ls="--")
        ax.set_title(f"{q}\nchi2 p={res.rank_pvalues[q]:.2g}", fontsize=9)
        ax.set_xlabel("rank")
    ax = axes[-1]
    ax.hist(res.hpd.cpu().numpy(), bins=res.n_bins, range=(0, 1), color="tab:orange", alpha=0.8)
    ax.axhline(n / res.n_bins, color="k", lw=1, ls="--")
    ax.set_title(f"joint HPD statistic\ncov50={res.coverage50:.2f} cov90={res.coverage90:.2f}", fontsize=9)
    ax.set_xlabel("posterior mass above truth")
    return save_figure(fig, path)


def _plot_ppc(ppc: dict, path):
    from .plotting import make_figure, save_figure
    s = ppc["samples"]
    fig, axes = make_figure(1, 4, figsize=(16, 3.4))
    import numpy as np

    def grid_edges(nodes):  # one bin per control value, edges half-way between them
        nodes = np.asarray(nodes, dtype=float)
        mid = 0.5 * (nodes[1:] + nodes[:-1])
        return np.r_[nodes[0] - (mid[0] - nodes[0]), mid, nodes[-1] + (nodes[-1] - mid[-1])]

    specs = (("speed", "speed (m/s)", np.linspace(0.0, 2.2, 23)),
             ("turn_rate", "turn rate (rad/s)", grid_edges(ppc["omegas"])),
             ("accel", "acceleration (m/s^2)", grid_edges(ppc["accels"])))
    for ax, (key, label, edges) in zip(axes[:3], specs):
        for name, col in (("observed", "k"), ("posterior", "tab:blue"), ("prior", "tab:gray")):
            ax.hist(s[name][key].cpu().numpy(), bins=edges, density=True, histtype="step", color=col,
                    lw=1.5, label=name)
        ax.set_xlabel(label)
        ax.set_title(f"W1 post {ppc['posterior'][key + '_w1']:.3f}, prior {ppc['prior'][key + '_w1']:.3f}",
                     fontsize=9)
    ax = axes[3]
    for name, col in (("observed", "k"), ("posterior", "tab:blue"), ("prior", "tab:gray")):
        hst = s[name]["control_hist"]
        ax.step(range(hst.numel()), (hst / hst.sum()).numpy(), where="mid", color=col, label=name)
    ax.set_xlabel("control index (omega-major)")
    ax.set_title(f"TV post {ppc['posterior']['control_tv']:.3f}, prior {ppc['prior']['control_tv']:.3f}",
                 fontsize=9)
    axes[0].legend(fontsize=8)
    return save_figure(fig, path)


def _plot_online(ovo: dict, path):
    from .plotting import make_figure, save_figure
    fig, axes = make_figure(1, 3, figsize=(12, 3.2))
    t = ovo["times"].numpy()
    for ax, key, label in zip(axes, ("beta_tv", "gamma_tv", "goal_distance_m"),
                              ("TV of beta marginal", "TV of gamma marginal", "mean-goal distance (m)")):
        x = ovo[key].detach().cpu().double()
        for row in x:
            ax.plot(t, row.numpy(), color="tab:gray", lw=0.5, alpha=0.5)
        ax.plot(t, x.mean(0).numpy(), color="tab:red", lw=2, label="mean over windows")
        ax.set_xlabel("time in window (s)")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=8)
    return save_figure(fig, path)


# -- the command ---------------------------------------------------------------------------
def default_data_path() -> Path:
    """``<repo>/../shared/data/sfu_store_nav``, where the project keeps the real data."""
    return Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "sfu_store_nav"


@dataclass(frozen=True)
class PosteriorCheckSettings:
    """Sizes of :func:`posterior_check_command` (defaults: a few minutes on 2 CPU cores).

    Attributes:
        n_sbc: SBC simulations.
        sbc_steps: controls per SBC trajectory.
        sbc_draws: posterior draws per SBC simulation (``+1`` a multiple of ``sbc_bins``).
        sbc_bins: bins of the rank chi-square tests.
        goal_axis: SBC goal grid positions (m) on x and on y.
        goal_headings: SBC goal grid headings (rad).
        n_agree: synthetic trajectories of the agreement check.
        agree_t_max: their longest duration (s).
        window: steps per real-data window; min_mean_speed: m/s, windows kept;
        max_windows: at most this many windows (``None``: all).
        grid_step, grid_margin, grid_headings: the real-data goal grid (m, m, count).
        ppc_draws: simulated trajectories per window and predictive.
        betas, gammas: the hypothesis grids (the filter's defaults).
    """

    n_sbc: int = 500
    sbc_steps: int = 15
    sbc_draws: int = 99
    sbc_bins: int = 10
    goal_axis: tuple[float, ...] = (1.5, 4.0, 6.5)
    goal_headings: tuple[float, ...] = (-2.0 * math.pi / 3, 0.0, 2.0 * math.pi / 3)
    n_agree: int = 64
    agree_t_max: float = 6.0
    window: int = 40
    min_mean_speed: float = 0.3
    max_windows: int | None = None
    grid_step: float = 1.0
    grid_margin: float = 1.0
    grid_headings: int = 4
    ppc_draws: int = 50
    betas: tuple[float, ...] = (0.1, 10.0)
    gammas: tuple[float, ...] = (0.9, 0.99)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def posterior_check_command(out_dir, data=None, n_sbc: int | None = None, seed: int = 0, table=None,
                            progress: bool = True, settings: PosteriorCheckSettings | None = None) -> dict:
    """Run all offline posterior checks and write ``out_dir/report.json`` and the plots.

    1. Agreement: the static-grid filter against the exact Pyro posterior on
       synthetic trajectories (variable lengths, control indices) and, when
       the data is there, on real windows (continuous controls).
    2. Simulation-based calibration (:func:`simulation_based_calibration`).
    3. Real data (SFU-Store-Nav windows): posterior predictive check and
       online-versus-offline distances.

    Everything runs in float64 on the CPU.

    Args:
        out_dir: output folder (created).
        data: SFU-Store-Nav folder or file; ``None`` = :func:`default_data_path`;
            ``False`` skips the real-data parts. A missing path is reported as
            absent (the synthetic parts still run).
        n_sbc: SBC simulations (overrides ``settings.n_sbc``).
        seed: seeds everything.
        table: the :class:`~navintent_torch.ttr.TTRTable`; default the cached ``default`` table.
        progress: progress bars.
        settings: :class:`PosteriorCheckSettings` (default sizes).

    Returns:
        The report (also written as JSON): ``filter_vs_exact_tv_max``,
        ``sbc_pvalues`` (chi-square rank p-values per quantity),
        ``sbc_pit_pvalues``, ``coverage50``, ``coverage90``, ``ppc_distances``,
        ``prior_predictive_distances``, ``online_vs_offline``, ``real_data``
        (``"ok"`` or why absent), details, timings and the plot paths.
    """
    from .policy import BoltzmannPolicy
    from .synth import make_dataset
    from .ttr import load_or_build
    from .value import QFunction
    s = settings or PosteriorCheckSettings()
    if n_sbc is not None:
        s = PosteriorCheckSettings(**{**asdict(s), "n_sbc": int(n_sbc)})
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings = {}
    if table is None:
        table = load_or_build(progress=progress)
    policy = BoltzmannPolicy(QFunction(copy.deepcopy(table).double()))
    report = {"table_key": table.settings.key(), "seed": int(seed), "settings": asdict(s)}
    plots = {}

    # 1. agreement on synthetic data (variable lengths: the usual arrival rule)
    tt = time.perf_counter()
    syn = make_dataset(s.n_agree, seed, beta_choices=s.betas, gamma_choices=s.gammas, policy=policy,
                       t_max=s.agree_t_max)
    grid = make_goal_grid(s.goal_axis, s.goal_axis, s.goal_headings)
    agree = agreement_check(policy, syn.states, syn.control_indices, syn.state_mask, grid, s.betas, s.gammas)
    report["agreement_synthetic"] = {"trajectories": len(syn), "goals": grid.shape[0], "tv_max": agree["tv_max"],
                                     "tv_direct_max": agree["tv_direct_max"],
                                     "pyro_vs_direct_logp_max": agree["pyro_vs_direct_max"]}
    tv_max = agree["tv_max"]
    timings["agreement_synthetic"] = time.perf_counter() - tt

    # 2. SBC
    tt = time.perf_counter()
    sbc = simulation_based_calibration(policy, grid, n_sims=s.n_sbc, n_steps=s.sbc_steps, betas=s.betas,
                                       gammas=s.gammas, num_draws=s.sbc_draws, n_bins=s.sbc_bins, seed=seed,
                                       progress=progress)
    report["sbc"] = sbc.summary()
    report["sbc_pvalues"] = sbc.rank_pvalues
    report["sbc_pit_pvalues"] = sbc.pit_pvalues
    report["coverage50"] = sbc.coverage50
    report["coverage90"] = sbc.coverage90
    plots["sbc"] = str(_plot_sbc(sbc, out_dir / "sbc_ranks.png"))
    timings["sbc"] = time.perf_counter() - tt

    # 3. real data
    report["ppc_distances"] = None
    report["prior_predictive_distances"] = None
    report["online_vs_offline"] = None
    if data is False:
        report["real_data"] = "skipped (data=False)"
    else:
        path = Path(data) if data is not None else default_data_path()
        if not path.exists():
            report["real_data"] = f"absent: no SFU-Store-Nav data at {path}"
        else:
            from .data import load_sfu_store_nav
            tt = time.perf_counter()
            res = load_sfu_store_nav(path)
            states, controls, info = track_windows(res.tracks, s.window, s.min_mean_speed, s.max_windows)
            states, controls = states.double(), controls.double()
            rgrid = area_goal_grid(torch.cat([t.states[:, :2] for t in res.tracks]).double(), s.grid_margin,
                                   s.grid_step, s.grid_headings)
            agree_r = agreement_check(policy, states, controls, None, rgrid, s.betas, s.gammas)
            tv_max = max(tv_max, agree_r["tv_max"])
            prob = make_problem(policy, states, controls, None, rgrid, s.betas, s.gammas, progress=progress)
            ppc = posterior_predictive_check(prob, s.ppc_draws, seed)
            ovo = online_vs_offline(prob, seed=seed)
            marg = joint_marginals(direct_log_posterior(prob))
            report["real_data"] = "ok"
            report["real_data_info"] = {"path": str(path), "windows_total": info["total"],
                                        "windows_used": info["kept"], "window_steps": s.window,
                                        "goals": rgrid.shape[0],
                                        "agreement_tv_max": agree_r["tv_max"],
                                        "posterior_beta10_mean": float(marg["beta"][:, -1].mean()),
                                        "posterior_gamma099_mean": float(marg["gamma"][:, -1].mean())}
            report["ppc_distances"] = ppc["posterior"]
            report["prior_predictive_distances"] = ppc["prior"]
            report["online_vs_offline"] = ovo["summary"]
            plots["ppc"] = str(_plot_ppc(ppc, out_dir / "ppc_histograms.png"))
            plots["online_vs_offline"] = str(_plot_online(ovo, out_dir / "online_vs_offline.png"))
            timings["real_data"] = time.perf_counter() - tt
    report["filter_vs_exact_tv_max"] = tv_max
    report["plots"] = plots
    timings["total"] = time.perf_counter() - t0
    report["seconds"] = {k: round(v, 2) for k, v in timings.items()}
    report = _jsonable(report)
    (out_dir / "report.json").write_text(json.dumps(report, indent=2))
    return report


def posterior_check_arguments(p) -> None:
    """Add the ``posterior-check`` flags to an ``argparse`` parser."""
    d = PosteriorCheckSettings()
    p.add_argument("--out", required=True, help="output folder for report.json and the plots")
    p.add_argument("--data", default=None,
                   help="SFU-Store-Nav folder or translation CSV (default: ../shared/data/sfu_store_nav)")
    p.add_argument("--no-data", action="store_true", help="skip the real-data checks")
    p.add_argument("--sbc-sims", type=int, default=d.n_sbc, help="SBC simulations (default: %(default)s)")
    p.add_argument("--sbc-steps", type=int, default=d.sbc_steps, help="controls per SBC trajectory (%(default)s)")
    p.add_argument("--sbc-draws", type=int, default=d.sbc_draws,
                   help="posterior draws per SBC simulation; +1 must be a multiple of --sbc-bins (%(default)s)")
    p.add_argument("--sbc-bins", type=int, default=d.sbc_bins, help="bins of the rank test (%(default)s)")
    p.add_argument("--window", type=int, default=d.window, help="steps per real-data window (%(default)s)")
    p.add_argument("--max-windows", type=int, default=None, help="use at most this many real-data windows")
    p.add_argument("--ppc-draws", type=int, default=d.ppc_draws, help="predictive draws per window (%(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (%(default)s)")
    p.add_argument("--preset", default="default", choices=["small", "default"],
                   help="TTR table: the default one, or the small test table (%(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _settings_from_args(args) -> PosteriorCheckSettings:
    return PosteriorCheckSettings(n_sbc=args.sbc_sims, sbc_steps=args.sbc_steps, sbc_draws=args.sbc_draws,
                                  sbc_bins=args.sbc_bins, window=args.window, max_windows=args.max_windows,
                                  ppc_draws=args.ppc_draws)


def posterior_check_main(args) -> int:
    """Run :func:`posterior_check_command` from parsed :func:`posterior_check_arguments` and print the headline JSON."""
    from .ttr import PRESETS, load_or_build
    table = load_or_build(PRESETS[args.preset], progress=not args.quiet)
    rep = posterior_check_command(args.out, data=False if args.no_data else args.data, seed=args.seed, table=table,
                                  progress=not args.quiet, settings=_settings_from_args(args))
    keys = ("filter_vs_exact_tv_max", "sbc_pvalues", "sbc_pit_pvalues", "coverage50", "coverage90", "real_data",
            "ppc_distances", "prior_predictive_distances", "online_vs_offline", "plots", "seconds")
    print(json.dumps({k: rep.get(k) for k in keys}, indent=2))
    return 0


def add_posterior_check(subparsers) -> None:
    """Register ``navintent posterior-check`` on an ``argparse`` subparsers object."""
    p = subparsers.add_parser("posterior-check", help="offline posterior checks (Pyro model): agreement with the "
                                                      "filter, SBC, predictive checks on real data")
    posterior_check_arguments(p)
    p.set_defaults(func=posterior_check_main)
