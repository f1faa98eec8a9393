"""The Pyro model of whole trajectories (:func:`trajectory_model`), its goal grids and observation
terms, and the :class:`PosteriorProblem` that the exact inference routes share.

See :mod:`navintent_torch.offline` for the model's definition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..inference.controls import control_grid, control_log_likelihood, interpolation_weights
from ..inference.filter import check_track_batch
from ..model.dynamics import check_states, wrap_angle

__all__ = [
    "make_goal_grid",
    "area_goal_grid",
    "track_windows",
    "ObservationTerms",
    "observation_terms",
    "trajectory_model",
    "PosteriorProblem",
    "make_problem",
]


_ENUM = {"enumerate": "parallel"}
_SITES = ("goal", "beta", "gamma")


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


def observation_terms(
    policy,
    states: torch.Tensor,
    controls: torch.Tensor,
    mask: torch.Tensor | None,
    goal_grid: torch.Tensor,
    betas,
    gammas,
    control_tolerance: float = 1e-3,
    keep_log_probs: bool | None = None,
    progress: bool = False,
) -> ObservationTerms:
    """Policy log-likelihood of every observed control under every hypothesis (loops over time only).

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy`.
        states: ``(B, T, 4)`` observed states ``(x [m], y [m], theta [rad], v [m/s])``;
            states only used by masked controls may be NaN.
        controls: ``(B, T-1)`` int64 control indices, or ``(B, T-1, 2)``
            continuous controls ``(omega [rad/s], a [m/s^2])``; control ``t`` is
            taken at state ``t``.
        mask: ``(B, T-1)`` bool, observed controls (``None`` = all).
        goal_grid: ``(K, 3)`` goal poses ``(x [m], y [m], theta [rad])``.
        betas: ``(Nb,)`` optimality values; gammas: ``(Ng,)`` discounts.
        control_tolerance: see :func:`navintent_torch.inference.controls.interpolation_weights`.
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
        raise ValueError(
            f"mask must be a ({B}, {T - 1}) bool tensor (observed controls), got "
            f"{tuple(getattr(mask, 'shape', ()))} {getattr(mask, 'dtype', type(mask).__name__)}"
        )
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
            raise ValueError(f"control index {int(controls[b, t])} (trajectory {b}, time step {t}) is outside [0, {U})")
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
        from ..utils.progress import progress_bar

        steps = progress_bar(steps, desc="policy log-probs", unit="step")
    # the habit prior's context: the latest observed control before step t (none at first), as the filter keeps it
    prev = (
        torch.full((B,), -1, dtype=torch.int64, device=device)
        if discrete
        else torch.full((B, 2), float("nan"), dtype=dtype, device=device)
    )
    with torch.no_grad():
        for t in steps:
            lp = policy.log_probs_grid(z[:, t], goals, betas, gammas, prev_controls=prev).to(dtype)  # (B, K, Nb, Ng, U)
            prev = torch.where(mask[:, t] if discrete else mask[:, t, None], used[:, t], prev)
            ll = control_log_likelihood(lp, used[:, t], omegas, accels, control_tolerance)  # (B, K, Nb, Ng)
            lls.append(torch.where(mask[:, t, None, None, None], ll, torch.zeros_like(ll)))
            if keep_log_probs:
                lps.append(lp)
    return ObservationTerms(
        log_lik=torch.stack(lls, 1),
        log_probs=torch.stack(lps, 1) if keep_log_probs else None,
        controls=used,
        mask=mask,
        discrete=discrete,
    )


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
def trajectory_model(
    policy,
    states: torch.Tensor,
    controls: torch.Tensor,
    mask: torch.Tensor | None,
    goal_grid: torch.Tensor,
    betas,
    gammas,
    goal_prior=None,
    beta_prior=None,
    gamma_prior=None,
    likelihood_scale: float = 1.0,
    terms: ObservationTerms | None = None,
):
    """Pyro model of ``B`` whole observed trajectories (see the module docstring).

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy` (used only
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
        return dict(
            policy=self.policy,
            states=self.states,
            controls=self.controls,
            mask=self.mask,
            goal_grid=self.goal_grid,
            betas=self.betas,
            gammas=self.gammas,
            goal_prior=self.goal_prior,
            beta_prior=self.beta_prior,
            gamma_prior=self.gamma_prior,
            likelihood_scale=self.likelihood_scale,
            terms=self.terms,
        )

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """``(B, K, Nb, Ng)``."""
        B, _, K, Nb, Ng = self.terms.log_lik.shape
        return B, K, Nb, Ng

    def log_prior(self) -> torch.Tensor:
        """``(B, K, Nb, Ng)`` joint log prior."""
        B, K, Nb, Ng = self.shape
        gp = self.goal_prior.expand(B, K)
        return (
            torch.log(gp)[:, :, None, None]
            + torch.log(self.beta_prior)[None, None, :, None]
            + torch.log(self.gamma_prior)[None, None, None, :]
        )


def make_problem(
    policy,
    states,
    controls,
    mask,
    goal_grid,
    betas,
    gammas,
    goal_prior=None,
    beta_prior=None,
    gamma_prior=None,
    likelihood_scale: float = 1.0,
    control_tolerance: float = 1e-3,
    progress: bool = False,
) -> PosteriorProblem:
    """Check the inputs of :func:`trajectory_model` and compute their :class:`ObservationTerms`.

    Arguments as :func:`trajectory_model` (and :func:`observation_terms`).
    """
    if not (math.isfinite(likelihood_scale) and likelihood_scale > 0):
        raise ValueError(f"likelihood_scale must be positive and finite, got {likelihood_scale}")
    terms = observation_terms(
        policy, states, controls, mask, goal_grid, betas, gammas, control_tolerance, progress=progress
    )
    dtype, device = states.dtype, states.device
    grid, betas, gammas = _check_grid(goal_grid, betas, gammas, dtype, device)
    B, K = states.shape[0], grid.shape[0]
    return PosteriorProblem(
        policy=policy,
        states=states,
        controls=controls,
        mask=terms.mask,
        goal_grid=grid,
        betas=betas,
        gammas=gammas,
        goal_prior=_prior(goal_prior, K, "goal_prior", dtype, device, B),
        beta_prior=_prior(beta_prior, betas.numel(), "beta_prior", dtype, device),
        gamma_prior=_prior(gamma_prior, gammas.numel(), "gamma_prior", dtype, device),
        likelihood_scale=float(likelihood_scale),
        terms=terms,
    )
