"""The online intent filter: a batched joint Bayesian belief over (goal, beta, gamma).

Belief (Eq. 4.13 of the thesis). For each trajectory the hypotheses are the
triples ``(g_i, beta_j, gamma_k)`` of ``G`` goal particles and the grids of
``beta`` and ``gamma`` values; the joint log-weights live in
:class:`~navintent_torch.inference.belief.Belief` ``log_w (B, G, Nb, Ng)``. Observing the
control ``u_t`` taken from state ``z_t`` multiplies every weight by the policy
likelihood and renormalizes, in log space::

    log w'(h) = log w(h) + log P(u_t | z_t; h) - logsumexp_h [log w(h) + log P(u_t | z_t; h)]

with one :meth:`~navintent_torch.model.policy.BoltzmannPolicy.advantages_grid` call per
step for all ``B x G x Ng`` (trajectory, goal, gamma) triples: the advantages
``A = Q - max_u Q <= 0`` serve every beta, ``log P(u; h) = beta A_u - log Z_h``
with ``Z_h = sum_u exp(beta A_u)``. The step computes ``exp(beta A)`` once
(beta-major, so that the product with beta runs over contiguous memory), sums
it for ``Z``, reads ``beta A`` at the observed control for the likelihood, and
gets the predictive below as one batched matrix product of the weights
``w_h / Z_h`` with ``exp(beta A)`` (``IntentFilter._terms``). For the TTR policy
on the CPU the same step runs as one fused C++ pass per trajectory
(:func:`~navintent_torch.inference.fused_step.filter_terms`: goal frames, look-ups, advantages,
``exp(beta A)``, likelihood, posterior, predictive and ESS with the terms kept
in cache); the tensor path is its reference and serves every other case.

Continuous controls. The policy is over the discrete product grid
``omegas x accels``. A continuous control ``(omega, a)`` gets the bilinear
interpolation of the probabilities of the four surrounding grid controls,
``P(u) = sum_c w_c P(u_c)`` with the weights of the fractional position on
each axis (an exact grid control gets exactly its probability, a midpoint the
average of its neighbours). The weights do not depend on the hypothesis, so
this is a proper likelihood up to a constant. Controls outside the grid's range
by more than ``control_tolerance`` raise ``ValueError``; within it they are
clipped to the range.

Model-mismatch index zeta. With the belief *before* the update, the
predictive control distribution is ``Pbar(u) = sum_h w(h) P(u | z_t; h)``; the
instantaneous index is ``zeta_t = 1 - Pbar(u_t) / max_u Pbar(u)`` in ``[0, 1]``
(0 when the person does what the belief finds most likely; near 1 when the
observed control is one the belief finds very unlikely; a near-uniform
predictive, e.g. ``beta`` small, gives zeta near 0 whatever the control). The
belief carries the exponential moving average
``zeta <- (1 - alpha) zeta + alpha zeta_t`` (``alpha = zeta_smoothing``) so a
single odd control does not trigger a re-draw.

Goal particles (Eq. 4.15), after the weight update, per trajectory:

1. *re-draw* if ``zeta > zeta_threshold``: the ``G`` particles are replaced by
   the fixed spread-out set around the person (:func:`redraw_set`: rings at
   ``redraw_radii`` m, ``redraw_bearings`` bearings each measured from the
   person's heading, odd rings offset by half a bearing step, goal headings
   along the bearing, i.e. pointing away from the person), particle ``i``
   taking set element ``floor(i R / G)`` (``G <= R``) or ``i mod R``
   (``G > R``), plus Gaussian jitter ``redraw_jitter``; the joint weights are
   reset to the prior (uniform over particles times the ``(beta, gamma)``
   prior), zeta is reset to 0 and ``redraws`` is incremented;
2. otherwise, *systematic resampling* when the effective sample size of the
   goal marginal, ``1 / sum_i m_i^2``, is below ``ess_fraction * G``: the goal
   index is resampled by the goal marginal (one uniform per trajectory), each
   new particle keeps its source's conditional over ``(beta, gamma)``, the
   goal marginal becomes uniform and ``resamples`` is incremented (an ESS of
   exactly ``ess_fraction * G`` is left alone);
   then, where ``config.moves`` has a window, the resampled trajectories' particles (every
   trajectory's with ``moves.always``) take Metropolis-Hastings moves over the window of their
   recent controls (:mod:`~navintent_torch.inference.moves`; the window is kept in the belief);
3. then (trajectories not re-drawn) a *random walk*
   ``g <- g + N(0, diag(walk_sigma^2))`` on every particle (heading wrapped to
   ``[-pi, pi)``).

Masked-out trajectories are left unchanged. The initial particles come from
the same spread-out set around the first state (or from given candidates);
there is no argument for the true goal.

Identifiability. With ``gamma = 0.9`` the discounted cost saturates at
``-h / (1 - gamma) = -2`` for far goals, so ``(beta = 10, gamma = 0.9, far goal)``
predicts nearly uniform controls, like ``beta = 0.1``: for a noisy person the
filter keeps a share (about a quarter on synthetic data) on ``beta = 10``;
``beta = 0.1`` is identified sharply only when ``gamma`` is known.

Randomness. ``generator`` is a ``torch.Generator`` (or ``None`` for torch's
global RNG), or a :class:`TrajectoryRNG`: per-trajectory counter-based streams
keyed by one seed per trajectory, with which a trajectory's result does not
depend on the other trajectories of the batch (a batch of ``B`` gives the same
numbers as ``B`` runs of one). The re-draw set (and its jitter) is built only on
steps where some trajectory re-draws; a :class:`TrajectoryRNG` then skips the
jitter's draw, so its streams do not depend on that, while a ``torch.Generator``
draws the jitter only on such steps. With goal moves, their normals and uniforms are drawn for
every trajectory at every update, whichever rows move.

The time loop is the only Python loop.
"""

from __future__ import annotations

import math
import numbers
import threading
from dataclasses import dataclass, field, replace

import torch

from ..model.dynamics import check_states, wrap_angle
from ..model.policy import check_policy
from .belief import Belief, select
from .controls import control_grid, interpolation_weights
from .fused_step import filter_terms
from .moves import MoveConfig, empty_window, move_goals, push_window, window_log_likelihood
from .proposals import ProposalConfig, _cover_index, motion_set, redraw_set
from .resampling import effective_sample_size, resample_belief
from .rng import TrajectoryRNG, _check_generator, _normal, _uniform

__all__ = ["FilterConfig", "IntentFilter", "FilterRun", "run_filter", "check_track_batch"]


# -- configuration -------------------------------------------------------------
@dataclass(frozen=True)
class FilterConfig:
    """Settings of the intent filter (see the module docstring for the algorithm).

    Attributes:
        n_goals: number of goal particles ``G`` (ignored when ``init`` gets candidates).
        betas: optimality hypotheses (>= 0).
        gammas: discount hypotheses in (0, 1].
        beta_prior: prior probabilities of ``betas`` (normalized here); ``None`` = uniform.
        gamma_prior: likewise for ``gammas``.
        walk_sigma: per-step standard deviations ``(x [m], y [m], theta [rad])``
            of the goal random walk; zeros disable it.
        zeta_threshold: re-draw when the smoothed zeta exceeds this; ``inf`` disables re-draws.
        zeta_smoothing: weight ``alpha`` in (0, 1] of the newest value in the moving average.
        ess_fraction: resample when ESS < ``ess_fraction * G``; 0 disables resampling.
        redraw_radii: ring radii (m) of the spread-out goal set.
        redraw_bearings: bearings per ring.
        redraw_jitter: standard deviations ``(x [m], y [m], theta [rad])`` of the
            jitter added to particles drawn from the set.
        control_tolerance: how far (rad/s, m/s^2) a continuous control may lie
            outside the control grid's range before it is an error.
        proposals: where initial and re-drawn particles go beyond the rings
            (:class:`~navintent_torch.inference.proposals.ProposalConfig`; the default is the
            thesis's rings only).
        moves: Metropolis-Hastings moves of the goal particles of each resampled trajectory over a
            window of its recent controls (:class:`~navintent_torch.inference.moves.MoveConfig`; the
            default, a window of 0, makes none, as the thesis).

    The defaults were tuned with the small test table on synthetic people
    (:mod:`navintent_torch.data.synthetic`, goals 3-11 m away in an 8 m square, beta = 10,
    gamma = 0.99): rings out to 8 m and a walk of 0.2 m / 0.1 rad per step
    located the goals best among the settings tried (median final goal error
    about 0.6 m), and with ``zeta_smoothing = 0.2`` the smoothed zeta stayed
    below 0.75 on all such trajectories (and on beta = 0.1 and gamma = 0.9
    ones), so ``zeta_threshold = 0.8`` makes re-draws rare on data the model fits.
    """

    n_goals: int = 50
    betas: tuple[float, ...] = (0.1, 10.0)
    gammas: tuple[float, ...] = (0.9, 0.99)
    beta_prior: tuple[float, ...] | None = None
    gamma_prior: tuple[float, ...] | None = None
    walk_sigma: tuple[float, float, float] = (0.2, 0.2, 0.1)
    zeta_threshold: float = 0.8
    zeta_smoothing: float = 0.2
    ess_fraction: float = 0.5
    redraw_radii: tuple[float, ...] = (2.0, 4.0, 6.0, 8.0)
    redraw_bearings: int = 12
    redraw_jitter: tuple[float, float, float] = (0.2, 0.2, 0.1)
    control_tolerance: float = 1e-3
    proposals: ProposalConfig = field(default_factory=ProposalConfig)
    moves: MoveConfig = field(default_factory=MoveConfig)

    def __post_init__(self):
        for name in ("n_goals", "redraw_bearings"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"{name} must be a whole number >= 1, got {v!r}")
        if not isinstance(self.proposals, ProposalConfig):
            raise ValueError(f"proposals must be a ProposalConfig, got {type(self.proposals).__name__}")
        if not isinstance(self.moves, MoveConfig):
            raise ValueError(f"moves must be a MoveConfig, got {type(self.moves).__name__}")
        if len(self.betas) < 1 or any(not (b >= 0 and math.isfinite(b)) for b in self.betas):
            raise ValueError(f"betas must be a non-empty tuple of finite values >= 0, got {self.betas}")
        if len(self.gammas) < 1 or any(not 0 < g <= 1 for g in self.gammas):
            raise ValueError(f"gammas must be a non-empty tuple of values in (0, 1], got {self.gammas}")
        for name, prior, grid in (
            ("beta_prior", self.beta_prior, self.betas),
            ("gamma_prior", self.gamma_prior, self.gammas),
        ):
            if prior is not None:
                if len(prior) != len(grid):
                    raise ValueError(f"{name} needs {len(grid)} values, got {len(prior)}")
                if any(not (p >= 0 and math.isfinite(p)) for p in prior) or sum(prior) <= 0:
                    raise ValueError(f"{name} must be non-negative with a positive sum, got {prior}")
        for name in ("walk_sigma", "redraw_jitter"):
            v = getattr(self, name)
            if len(v) != 3 or any(not (s >= 0 and math.isfinite(s)) for s in v):
                raise ValueError(f"{name} must be three finite values >= 0 (x, y, theta), got {v}")
        if not (self.zeta_threshold >= 0):
            raise ValueError(f"zeta_threshold must be >= 0 (inf disables re-draws), got {self.zeta_threshold}")
        if not 0 < self.zeta_smoothing <= 1:
            raise ValueError(f"zeta_smoothing must lie in (0, 1], got {self.zeta_smoothing}")
        if not 0 <= self.ess_fraction <= 1:
            raise ValueError(f"ess_fraction must lie in [0, 1], got {self.ess_fraction}")
        if len(self.redraw_radii) < 1 or any(not (r > 0 and math.isfinite(r)) for r in self.redraw_radii):
            raise ValueError(f"redraw_radii must be positive, got {self.redraw_radii}")
        if not self.control_tolerance >= 0:
            raise ValueError(f"control_tolerance must be >= 0, got {self.control_tolerance}")

    @property
    def redraw_set_size(self) -> int:
        """``R``, the number of goals in the spread-out set."""
        return len(self.redraw_radii) * self.redraw_bearings

    def log_prior(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """``(Nb, Ng)`` normalized log prior over ``(beta, gamma)`` (independent factors)."""
        pb = torch.tensor(
            self.beta_prior if self.beta_prior is not None else [1.0] * len(self.betas), dtype=dtype, device=device
        )
        pg = torch.tensor(
            self.gamma_prior if self.gamma_prior is not None else [1.0] * len(self.gammas), dtype=dtype, device=device
        )
        lp = torch.log(pb / pb.sum())[:, None] + torch.log(pg / pg.sum())[None, :]
        return lp - torch.logsumexp(lp.reshape(-1), 0)


# -- the filter --------------------------------------------------------------------
class IntentFilter(torch.nn.Module):
    """The batched joint belief filter over (goal, beta, gamma).

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy`.
        config: the :class:`FilterConfig`.
    """

    def __init__(self, policy, config: FilterConfig = FilterConfig()):
        super().__init__()
        if not isinstance(config, FilterConfig):
            raise TypeError(f"config must be a FilterConfig, got {type(config).__name__}")
        check_policy(policy)
        self.policy = policy
        self.config = config
        try:
            omegas, accels = control_grid(policy.controls)
            self._grid_ok = True
        except ValueError:
            omegas, accels = policy.controls[:1, 0], policy.controls[:1, 1]
            self._grid_ok = False
        self.register_buffer("omegas", omegas.clone(), persistent=False)
        self.register_buffer("accels", accels.clone(), persistent=False)

    @property
    def num_controls(self) -> int:
        return self.policy.controls.shape[0]

    # -- set-up ------------------------------------------------------------------
    def prior_log_w(self, B: int, G: int, dtype, device) -> torch.Tensor:
        """``(B, G, Nb, Ng)`` prior: uniform over particles times the ``(beta, gamma)`` prior."""
        lp = self.config.log_prior(dtype, device) - math.log(G)
        return lp.expand(B, G, *lp.shape).clone()

    def spread_goals(
        self,
        states: torch.Tensor,
        G: int,
        gen,
        heading_std: torch.Tensor | None = None,
        scene_goals: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``(B, G, 3)`` particles proposed around ``states (B, 4)``, with jitter: the motion set
        (``heading_std (B,)`` rad: the tracker's heading uncertainty), the scene prior
        (``scene_goals (K, 3)``, cycled) and the spread-out rings, in the shares of
        ``config.proposals``."""
        cfg = self.config
        B = states.shape[0]
        n_m, n_s, n_r = cfg.proposals.counts(G, scene_goals is not None)
        parts = []
        if n_m:
            parts.append(
                motion_set(
                    states,
                    n_m,
                    cfg.proposals.distances,
                    cfg.proposals.bearing_std,
                    heading_std,
                    cfg.proposals.heading_offsets,
                )
            )
        if n_s:
            sg = scene_goals.to(dtype=states.dtype, device=states.device)
            parts.append(sg[torch.arange(n_s, device=states.device) % sg.shape[0]].expand(B, n_s, 3))
        if n_r:
            S = redraw_set(states, cfg.redraw_radii, cfg.redraw_bearings)
            parts.append(S[:, _cover_index(n_r, S.shape[1], states.device)])
        goals = parts[0] if len(parts) == 1 else torch.cat(parts, 1)
        jit = torch.tensor(cfg.redraw_jitter, dtype=states.dtype, device=states.device)
        if bool((jit > 0).any()):
            goals = goals + _normal(gen, B, (G, 3), states.dtype, states.device) * jit
        return torch.cat([goals[..., :2], wrap_angle(goals[..., 2:])], -1)

    def init(
        self,
        states: torch.Tensor,
        generator=None,
        goal_candidates: torch.Tensor | None = None,
        heading_std: torch.Tensor | None = None,
        scene_goals: torch.Tensor | None = None,
    ) -> Belief:
        """The initial belief of ``B`` people.

        Args:
            states: ``(B, 4)`` current world-frame states.
            generator: ``torch.Generator``, :class:`TrajectoryRNG`, int seed or ``None``.
            goal_candidates: optional ``(K, 3)`` or ``(B, K, 3)`` goal poses; if
                given they are the particles exactly (``G = K``), else ``n_goals``
                particles come from the spread-out set around each person (with jitter).
            heading_std: optional ``(B,)`` tracker heading uncertainty (rad), for the motion proposals.
            scene_goals: optional ``(K, 3)`` scene prior goal poses (m, m, rad) supplied by the user
                (earlier tracks of the same scene), for ``config.proposals.scene_fraction``.

        Returns:
            A :class:`Belief` with the prior weights, zeta 0 and no re-draws or resamplings, in
            the dtype and on the device of ``states``.
        """
        _check_batch_states(states, "states")
        B, dtype, device = states.shape[0], states.dtype, states.device
        gen = _check_generator(generator, B)
        if goal_candidates is None:
            G = self.config.n_goals
            goals = self.spread_goals(states, G, gen, heading_std, _check_scene(scene_goals))
        else:
            check_states(goal_candidates, "goal_candidates", 3)
            gc = goal_candidates.to(dtype=dtype, device=device)
            if gc.dim() == 2:
                gc = gc.expand(B, *gc.shape)
            if gc.dim() != 3 or gc.shape[0] != B or gc.shape[1] < 1:
                raise ValueError(f"goal_candidates must be (K, 3) or ({B}, K, 3), got {tuple(goal_candidates.shape)}")
            G = gc.shape[1]
            goals = torch.cat([gc[..., :2], wrap_angle(gc[..., 2:])], -1).clone()
        cfg = self.config
        return Belief(
            goals=goals,
            log_w=self.prior_log_w(B, G, dtype, device),
            betas=torch.tensor(cfg.betas, dtype=dtype, device=device),
            gammas=torch.tensor(cfg.gammas, dtype=dtype, device=device),
            zeta=torch.zeros(B, dtype=dtype, device=device),
            redraws=torch.zeros(B, dtype=torch.int64, device=device),
            resamples=torch.zeros(B, dtype=torch.int64, device=device),
            **(empty_window(B, cfg.moves.window, self.num_controls, dtype, device) if cfg.moves.enabled else {}),
        )

    # -- one step ------------------------------------------------------------------
    def update(
        self,
        belief: Belief,
        states: torch.Tensor,
        controls: torch.Tensor,
        mask: torch.Tensor | None = None,
        generator=None,
        heading_std: torch.Tensor | None = None,
        scene_goals: torch.Tensor | None = None,
    ) -> Belief:
        """Condition the belief on one observed control and move the goal particles.

        Args:
            belief: the current :class:`Belief` of ``B`` people.
            states: ``(B, 4)`` states from which the controls were taken.
            controls: ``(B, 2)`` continuous controls ``(omega [rad/s], a [m/s^2])``
                or ``(B,)`` int64 indices into the policy's controls.
            mask: ``(B,)`` bool; false rows are left unchanged (and their
                states/controls are not checked). ``None`` = all true.
            generator: ``torch.Generator``, :class:`TrajectoryRNG`, int seed or ``None``.
            heading_std, scene_goals: for the proposals of re-drawn particles, as in :meth:`init`.

        Returns:
            The new :class:`Belief` (the input is not modified; unchanged parts may be shared
            with it). The update is not differentiable: it runs without autograd.
        """
        with torch.no_grad():
            return self._update(belief, states, controls, mask, generator, heading_std, _check_scene(scene_goals))

    def _update(self, belief, states, controls, mask, generator, heading_std=None, scene_goals=None):
        if not isinstance(belief, Belief):
            raise TypeError(f"belief must be a Belief, got {type(belief).__name__}")
        B, G = belief.goals.shape[:2]
        if not isinstance(states, torch.Tensor) or states.dim() != 2 or states.shape[-1] != 4:
            raise ValueError(f"states must be (B, 4), got {tuple(getattr(states, 'shape', ()))}")
        if states.shape[0] != B:
            raise ValueError(f"states has batch size {states.shape[0]}, the belief {B}")
        if not states.is_floating_point():
            raise ValueError(f"states must be floating point, got {states.dtype}")
        dtype, device = belief.log_w.dtype, belief.log_w.device
        if mask is None:
            mask = torch.ones(B, dtype=torch.bool, device=device)
        if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != (B,):
            raise ValueError(
                f"mask must be a ({B},) bool tensor, got "
                f"{tuple(getattr(mask, 'shape', ()))} {getattr(mask, 'dtype', type(mask).__name__)}"
            )
        mask = mask.to(device)
        if B == 0:  # an empty batch: nothing to update
            return belief
        gen = _check_generator(generator, B)
        states = states.to(device=device, dtype=dtype)
        controls = self._check_controls(controls, B, mask, device, dtype)
        idx, wts = self._control_weights(controls, dtype)  # (B, C) corners and weights (C = 4, or 1 for indices)
        states = torch.where(mask[:, None], states, torch.zeros_like(states))
        bad = ~torch.isfinite(states).all(-1)
        if bool(bad.any()):
            raise ValueError(f"states contains NaN or inf (first bad trajectory {int(bad.nonzero()[0])})")
        cfg = self.config
        mv = cfg.moves
        if mv.enabled and (belief.window != mv.window or belief.window_log_prior.shape[-1] != self.num_controls):
            # a belief made without this window (another filter's): it starts empty, for every row
            belief = replace(belief, **empty_window(B, mv.window, self.num_controls, dtype, device))

        betas = belief.betas.to(dtype)
        # the habit prior's row log p0(u | speed, previous control), one per trajectory (None without one)
        lp0 = self.policy.habit_log_prior(states, belief.last_control.to(dtype))
        terms = filter_terms(
            self.policy, states, belief.goals, betas, belief.gammas, belief.log_w, idx, wts.log(), log_prior=lp0
        )
        log_w, pbar, ess = terms if terms is not None else self._terms(belief, states, betas, idx, wts, lp0)
        pbar_obs = (pbar.gather(-1, idx) * wts).sum(-1)
        zeta_now = (1.0 - pbar_obs / pbar.amax(-1)).clamp(0.0, 1.0)
        zeta = (1.0 - cfg.zeta_smoothing) * belief.zeta + cfg.zeta_smoothing * zeta_now
        observed = controls if controls.is_floating_point() else self.policy.controls.to(dtype)[controls]
        new = replace(belief, log_w=log_w, zeta=zeta, last_control=observed.to(dtype))
        if mv.enabled:  # the window of the goal moves
            new = push_window(new, states, idx, wts.log(), lp0, mask)

        # resampling (where the goal marginal has degenerated)
        need = torch.zeros(B, dtype=torch.bool, device=device)
        if cfg.ess_fraction > 0:
            u = _uniform(gen, B, (), dtype, device)
            need = ess < cfg.ess_fraction * G
            if bool(need.any()):  # resample only those rows (the same numbers, less work)
                rows = need.nonzero().squeeze(1)
                new = new.put(rows, resample_belief(new.index(rows), u[rows]))
        # resample-move: the resampled rows' particles move by Metropolis-Hastings over the window
        if mv.enabled:
            noise = _normal(gen, B, (mv.sweeps, G, 3), dtype, device)  # drawn every step: streams do not
            unif = _uniform(gen, B, (mv.sweeps, G), dtype, device)  # depend on which rows resampled
            go = (need | mv.always) & mask
            if bool(go.any()):
                rows = go.nonzero().squeeze(1)
                new = new.put(
                    rows,
                    move_goals(self.policy, new.index(rows), states[rows], mv, noise[rows], unif[rows], scene_goals),
                )
        # renewal: the least probable particles become motion proposals at the current state
        n_ref = int(round(cfg.proposals.refresh_fraction * G))
        if n_ref > 0:
            new = self._refresh(new, states, n_ref, heading_std)
        # random walk
        sig = torch.tensor(cfg.walk_sigma, dtype=dtype, device=device)
        if bool((sig > 0).any()):
            noise = _normal(gen, B, (G, 3), dtype, device) * sig
            g = new.goals + noise
            new = replace(new, goals=torch.cat([g[..., :2], wrap_angle(g[..., 2:])], -1))
        # re-draw where the model does not fit
        if math.isfinite(cfg.zeta_threshold):
            redraw = (zeta > cfg.zeta_threshold) & mask
            if bool(redraw.any()):
                fresh = replace(
                    new,
                    goals=self.spread_goals(states, G, gen, heading_std, scene_goals),
                    log_w=self.prior_log_w(B, G, dtype, device),
                    zeta=torch.zeros_like(zeta),
                    redraws=belief.redraws + 1,
                )
                if mv.enabled:  # the prior holds no evidence, so neither may the window the moves read
                    fresh = replace(fresh, window_valid=torch.zeros_like(fresh.window_valid))
                new = select(redraw, fresh, new)
            elif isinstance(gen, TrajectoryRNG) and any(j > 0 for j in cfg.redraw_jitter):
                gen.skip()  # the jitter draw of spread_goals: the streams stay those of a batch that re-draws
        return new if bool(mask.all()) else select(mask, new, belief)

    def _refresh(self, belief: Belief, states: torch.Tensor, n: int, heading_std) -> Belief:
        """Replace each trajectory's ``n`` least probable goal particles by :func:`motion_set`
        proposals at ``states``; they share the replaced particles' total probability equally, with
        the prior's (beta, gamma) conditional (times the window's likelihood at their goals, where the
        filter makes goal moves, which read it). Deterministic (no random draw)."""
        B, G = belief.goals.shape[:2]
        cfg = self.config
        log_m = torch.logsumexp(belief.log_w, dim=(2, 3))  # (B, G)
        idx = torch.argsort(log_m, dim=1, stable=True)[:, :n]  # the least probable first
        mass = torch.logsumexp(log_m.gather(1, idx), dim=1)  # (B,) their total, in log
        fresh = motion_set(
            states, n, cfg.proposals.distances, cfg.proposals.bearing_std, heading_std, cfg.proposals.heading_offsets
        )  # (B, n, 3)
        goals = belief.goals.scatter(1, idx[..., None].expand(B, n, 3), fresh)
        lp = self.config.log_prior(belief.log_w.dtype, belief.log_w.device)  # (Nb, Ng)
        cond = lp[None, None].expand(B, n, *lp.shape)
        if cfg.moves.enabled and belief.window > 0:  # the moves read the window's evidence off the
            # conditional, so the new particles' conditional holds it: prior x window likelihood
            cond = cond + window_log_likelihood(self.policy, belief, fresh)
            cond = cond - torch.logsumexp(cond, dim=(2, 3), keepdim=True)
        w_new = (mass - math.log(n))[:, None, None, None] + cond  # (B, n, Nb, Ng)
        log_w = belief.log_w.scatter(1, idx[..., None, None].expand(B, n, *lp.shape), w_new)
        finite = torch.isfinite(mass)  # a row whose replaced particles had no mass keeps the zeros
        log_w = torch.where(finite[:, None, None, None], log_w, belief.log_w)
        goals = torch.where(finite[:, None, None], goals, belief.goals)
        return replace(belief, goals=goals, log_w=log_w)

    def _terms(self, belief, states, betas, idx, wts, log_prior=None):
        """The Bayes step with tensor operations (the reference for :func:`~navintent_torch.inference.fused_step.filter_terms`,
        which returns the same): ``log_w (B, G, Nb, Ng)`` the normalized posterior log-weights,
        ``pbar (B, U)`` the predictive control distribution before the update (up to a factor) and
        ``ess (B,)`` the effective sample size of the posterior's goal marginal. ``log_prior``: the
        habit prior's ``(B, U)`` rows, or ``None``."""
        B, G = belief.goals.shape[:2]
        dtype, device = belief.log_w.dtype, belief.log_w.device
        # log P = beta A - log Z with the advantages A <= 0 of one policy call: the
        # likelihood needs A at the observed control only, the predictive exp(beta A)
        Nb, Ng, U = betas.numel(), belief.gammas.numel(), self.num_controls
        ws = self._workspace("adv", (Ng, B, G, U), dtype, device)
        adv = self.policy.advantages_grid(states, belief.goals, belief.gammas, out=ws.permute(1, 2, 0, 3))
        adv = adv.to(dtype).permute(2, 0, 1, 3)  # (Ng, B, G, U); contiguous when the policy used ws
        C = idx.shape[1]
        # everything below runs hypothesis-major, (Nb, Ng, B, G, ...): the per-(beta, gamma)
        # factors broadcast over whole contiguous blocks. Unnormalized probabilities exp(beta A),
        # written into a buffer kept between steps (no fresh pages for the largest tensor):
        p = torch.mul(
            adv.unsqueeze(0), betas.reshape(Nb, 1, 1, 1, 1), out=self._workspace("p", (Nb, Ng, B, G, U), dtype, device)
        )
        if log_prior is not None:  # p0(u) exp(beta A)
            p.add_(log_prior.to(dtype).reshape(1, 1, B, 1, U))
        p.exp_()
        log_z = p.sum(-1).log_()  # (Nb, Ng, B, G)
        # beta A at the observed control's corners, corner-major (C, Nb, Ng, B, G)
        a_obs = adv.gather(-1, idx.reshape(1, B, 1, C).expand(Ng, B, G, C)).permute(3, 0, 1, 2).contiguous()
        x_obs = betas.reshape(1, Nb, 1, 1, 1) * a_obs.unsqueeze(1)
        if log_prior is not None:
            x_obs = x_obs + log_prior.to(dtype).gather(1, idx).t().reshape(C, 1, 1, B, 1)
        if C == 1:
            ll = x_obs[0] - log_z
        else:  # log sum_c w_c exp(beta A_c), in log space
            ll = torch.logsumexp(x_obs + wts.log().t().reshape(C, 1, 1, B, 1), 0) - log_z
        ll = ll.permute(2, 3, 0, 1)  # (B, G, Nb, Ng)
        # model-mismatch index from the predictive before the update: Pbar = sum_h w_h p_h / Z_h,
        # one batched product per (beta, gamma, trajectory) summed over (beta, gamma)
        a = (belief.log_w.permute(2, 3, 0, 1) - log_z).exp_()  # (Nb, Ng, B, G)
        pbar = torch.bmm(a.reshape(Nb * Ng * B, 1, G), p.reshape(Nb * Ng * B, G, U)).reshape(Nb * Ng, B, U).sum(0)
        log_w = belief.log_w + ll
        log_w = log_w - torch.logsumexp(log_w, dim=(1, 2, 3), keepdim=True)
        ess = effective_sample_size(torch.logsumexp(log_w, dim=(2, 3)))
        return log_w, pbar, ess

    def _check_controls(self, controls, B, mask, device, dtype):
        if not isinstance(controls, torch.Tensor):
            raise TypeError(f"controls must be a torch.Tensor, got {type(controls).__name__}")
        controls = controls.to(device)
        U = self.num_controls
        if controls.is_floating_point():
            if controls.dim() != 2 or tuple(controls.shape) != (B, 2):
                raise ValueError(f"continuous controls must be ({B}, 2) (omega, a), got {tuple(controls.shape)}")
            if not self._grid_ok:
                raise ValueError("the policy's controls are not a product grid: pass control indices")
            controls = torch.where(mask[:, None], controls.to(dtype), self.policy.controls[0].to(dtype))
            bad = ~torch.isfinite(controls).all(-1)
            if bool(bad.any()):
                raise ValueError(f"controls contains NaN or inf (first bad trajectory {int(bad.nonzero()[0])})")
            return controls  # the range is checked by _control_weights
        if controls.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8, torch.int8):
            raise ValueError(f"control indices must be an integer tensor, got {controls.dtype}")
        if tuple(controls.shape) != (B,):
            raise ValueError(f"control indices must be ({B},), got {tuple(controls.shape)}")
        controls = torch.where(mask, controls.to(torch.int64), torch.zeros_like(controls, dtype=torch.int64))
        bad = (controls < 0) | (controls >= U)
        if bool(bad.any()):
            i = int(bad.nonzero()[0])
            raise ValueError(f"control index {int(controls[i])} of trajectory {i} is outside [0, {U})")
        return controls

    def _workspace(self, name, shape, dtype, device) -> torch.Tensor:
        """A scratch tensor of ``shape`` for this thread, reused by the next update of the same shape
        (large fresh tensors cost page faults on every step)."""
        key = (threading.get_ident(), name)
        ws = self.__dict__.setdefault("_scratch", {})
        buf = ws.get(key)
        if buf is None or tuple(buf.shape) != tuple(shape) or buf.dtype != dtype or buf.device != torch.device(device):
            if len(ws) >= 8:  # threads come and go: keep the memory bounded
                ws.clear()
            buf = torch.empty(shape, dtype=dtype, device=device)
            ws[key] = buf
        return buf

    def _control_weights(self, controls, dtype):
        """``idx (B, C)`` int64 grid controls and ``w (B, C)`` weights of checked controls: the
        four bilinear corners of continuous ones (``C = 4``), or the index itself (``C = 1``)."""
        if controls.is_floating_point():  # raises on controls outside the grid's range
            idx, wts = interpolation_weights(controls, self.omegas, self.accels, self.config.control_tolerance)
            # drop the corners of zero weight where every row has them (controls on grid lines)
            keep = int((wts > 0).sum(1).max())
            if keep < wts.shape[1]:
                order = torch.argsort(wts, dim=1, descending=True, stable=True)[:, :keep]
                idx, wts = idx.gather(1, order), wts.gather(1, order)
            return idx, wts
        return controls[:, None], torch.ones(controls.shape[0], 1, dtype=dtype, device=controls.device)


def check_track_batch(states: torch.Tensor, controls: torch.Tensor, min_states: int = 1) -> tuple[int, int, bool]:
    """Check a batch of tracks: ``states (B, T, 4)`` floating point (m, m, rad, m/s) with
    ``T >= min_states``, and ``controls`` either ``(B, T-1, 2)`` continuous ``(omega [rad/s],
    a [m/s^2])`` or ``(B, T-1)`` integer control indices.

    Returns:
        ``(B, T, continuous)``.

    Raises:
        TypeError, ValueError: naming the argument and the shapes expected and found.
    """
    if not isinstance(states, torch.Tensor) or states.dim() != 3 or states.shape[-1] != 4:
        raise ValueError(f"states must be (B, T, 4), got {tuple(getattr(states, 'shape', ()))}")
    if not states.is_floating_point():
        raise ValueError(f"states must be floating point, got {states.dtype}")
    B, T = states.shape[:2]
    if T < min_states:
        raise ValueError(
            f"states needs at least {min_states} time step(s)" + (" (one control)" if min_states == 2 else "")
        )
    if not isinstance(controls, torch.Tensor):
        raise TypeError(f"controls must be a torch.Tensor, got {type(controls).__name__}")
    if controls.dim() < 1 or controls.shape[0] != B:
        raise ValueError(f"controls has batch size {controls.shape[0] if controls.dim() else None}, states {B}")
    cont = controls.is_floating_point()
    expect = (B, T - 1, 2) if cont else (B, T - 1)
    if tuple(controls.shape) != expect:
        raise ValueError(
            f"controls must be {expect} for states of shape {tuple(states.shape)} "
            f"({'continuous (omega, a)' if cont else 'indices'}), got {tuple(controls.shape)}"
        )
    return B, T, cont


def _check_batch_states(states, name):
    check_states(states, name, 4)
    if states.dim() != 2:
        raise ValueError(f"{name} must be (B, 4), got {tuple(states.shape)}")


def _check_scene(scene_goals):
    if scene_goals is None:
        return None
    if (
        not isinstance(scene_goals, torch.Tensor)
        or scene_goals.dim() != 2
        or scene_goals.shape[-1] != 3
        or scene_goals.shape[0] < 1
    ):
        raise ValueError(
            f"scene_goals must be a (K, 3) tensor of goal poses, got {tuple(getattr(scene_goals, 'shape', ()))}"
        )
    check_states(scene_goals, "scene_goals", 3)
    return scene_goals


# -- whole trajectories ----------------------------------------------------------------
@dataclass
class FilterRun:
    """The result of :func:`run_filter` on ``B`` trajectories of ``T`` states.

    Attributes:
        belief: the final :class:`Belief` (after the last observed control).
        mask: ``(B, T)`` bool, the valid states.
        beta: ``(B, T, Nb)`` beta marginal at each state (index ``t``: after the
            controls ``0..t-1``; ``t = 0`` is the prior), or ``None`` if not recorded.
        gamma: ``(B, T, Ng)`` gamma marginal, likewise.
        mean_goal: ``(B, T, 3)`` posterior mean goal (m, m, rad), likewise.
        zeta: ``(B, T)`` smoothed model-mismatch index, likewise.
        redraws: ``(B, T)`` int64 re-draws so far, likewise.
        resamples: ``(B, T)`` int64 systematic resamplings of the goal particles so far, likewise
            (``resamples[:, -1]`` is how often each trajectory's run resampled).
        beliefs: the full belief at each state (a list of ``T``) if requested.
    """

    belief: Belief
    mask: torch.Tensor
    beta: torch.Tensor | None = None
    gamma: torch.Tensor | None = None
    mean_goal: torch.Tensor | None = None
    zeta: torch.Tensor | None = None
    redraws: torch.Tensor | None = None
    resamples: torch.Tensor | None = None
    beliefs: list | None = field(default=None, repr=False)


def _state_mask(mask, B: int, T: int, device) -> torch.Tensor:
    if mask is None:
        return torch.ones(B, T, dtype=torch.bool, device=device)
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"mask must be a tensor, got {type(mask).__name__}")
    mask = mask.to(device)
    if mask.dtype == torch.bool:
        if tuple(mask.shape) != (B, T):
            raise ValueError(f"mask must be ({B}, {T}) bool (valid states) or ({B},) lengths, got {tuple(mask.shape)}")
        if not bool(mask[:, 0].all()):
            raise ValueError("every trajectory's first state must be valid (mask[:, 0] all true)")
        return mask
    if mask.is_floating_point() or tuple(mask.shape) != (B,):
        raise ValueError(
            f"lengths must be a ({B},) integer tensor of valid-state counts, got {tuple(mask.shape)} {mask.dtype}"
        )
    if ((mask < 1) | (mask > T)).any():
        raise ValueError(f"lengths (numbers of valid states) must lie in [1, {T}]")
    return torch.arange(T, device=device)[None, :] < mask[:, None]


def run_filter(
    policy,
    states: torch.Tensor,
    controls: torch.Tensor,
    mask: torch.Tensor | None = None,
    config: FilterConfig = FilterConfig(),
    generator=None,
    record: bool = True,
    record_beliefs: bool = False,
    goal_candidates: torch.Tensor | None = None,
    progress: bool = False,
    scene_goals: torch.Tensor | None = None,
) -> FilterRun:
    """Run the filter over whole trajectories, looping over time only.

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy`.
        states: ``(B, T, 4)`` world-frame states (m, m, rad, m/s) at a fixed step ``h``.
        controls: ``(B, T-1, 2)`` continuous controls ``(omega [rad/s], a [m/s^2])``
            or ``(B, T-1)`` int64 control indices; control ``t`` is taken from
            state ``t`` and is used when states ``t`` and ``t+1`` are both valid
            (entries elsewhere may be anything, e.g. -1 or NaN padding).
        mask: ``(B, T)`` bool valid states (the first must be valid), or
            ``(B,)`` integer numbers of valid states from the start; ``None`` = all valid.
            Invalid states may be NaN.
        config: the :class:`FilterConfig`.
        generator: ``torch.Generator``, :class:`TrajectoryRNG`, ``None``, or an
            int seed, which means ``TrajectoryRNG.from_seed(seed, B)``
            (per-trajectory streams: trajectory ``b`` of a batch equals a run of
            it alone with ``TrajectoryRNG.from_seed(seed, B).index([b])``).
        record: keep the per-state marginals, mean goal, zeta and the re-draw and resampling counts.
        record_beliefs: also keep the full belief at every state.
        goal_candidates: passed to :meth:`IntentFilter.init`.
        progress: tqdm bar over time steps.
        scene_goals: optional ``(K, 3)`` scene prior goal poses (m, m, rad) supplied by the user
            (earlier tracks of the same scene), for the proposals and the goal moves; see
            :meth:`IntentFilter.init` and :class:`~navintent_torch.inference.moves.MoveConfig`.

    Returns:
        A :class:`FilterRun`.
    """
    B, T, _ = check_track_batch(states, controls, min_states=1)
    device = states.device
    smask = _state_mask(mask, B, T, device)
    bad = smask & ~torch.isfinite(states).all(-1)
    if bool(bad.any()):
        b, t = bad.nonzero()[0].tolist()
        raise ValueError(f"states contains NaN or inf at a valid state (trajectory {b}, time step {t})")
    states = torch.where(smask[..., None], states, torch.zeros_like(states))
    cmask = smask[:, :-1] & smask[:, 1:]  # (B, T-1)
    gen = _check_generator(generator, B)
    filt = IntentFilter(policy, config)
    scene_goals = _check_scene(scene_goals)
    belief = filt.init(states[:, 0], gen, goal_candidates, scene_goals=scene_goals)
    hist = {"beta": [], "gamma": [], "mean_goal": [], "zeta": [], "redraws": [], "resamples": []}
    beliefs = [] if record_beliefs else None

    def keep(bel):
        if record:
            hist["beta"].append(bel.beta_marginal())
            hist["gamma"].append(bel.gamma_marginal())
            hist["mean_goal"].append(bel.mean_goal())
            hist["zeta"].append(bel.zeta)
            hist["redraws"].append(bel.redraws)
            hist["resamples"].append(bel.resamples)
        if record_beliefs:
            beliefs.append(bel)

    keep(belief)
    steps = range(T - 1)
    if progress:
        from ..utils.progress import progress_bar

        steps = progress_bar(steps, desc="filter", unit="step")
    with torch.no_grad():
        for t in steps:
            try:
                belief = filt.update(belief, states[:, t], controls[:, t], cmask[:, t], gen, scene_goals=scene_goals)
            except ValueError as exc:
                raise ValueError(f"at time step {t}: {exc}") from exc
            keep(belief)
    out = FilterRun(belief=belief, mask=smask, beliefs=beliefs)
    if record:
        out.beta = torch.stack(hist["beta"], 1)
        out.gamma = torch.stack(hist["gamma"], 1)
        out.mean_goal = torch.stack(hist["mean_goal"], 1)
        out.zeta = torch.stack(hist["zeta"], 1)
        out.redraws = torch.stack(hist["redraws"], 1)
        out.resamples = torch.stack(hist["resamples"], 1)
    return out
