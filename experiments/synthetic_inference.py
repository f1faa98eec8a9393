"""Online intent inference on synthetic people (issue 3): does the filter find beta, gamma and the goal,
and how well do the predictors (PF, BF) do a few steps ahead?

    python experiments/synthetic_inference.py --out results/synthetic [--n 200] [--seed 0]
        [--preset default|small] [--de-tracks 40] [--stride 5] [--motion-fraction 0.5]

What it does:

1. ``n`` synthetic trajectories (:func:`navintent_torch.data.synthetic.make_dataset`), balanced over the
   four ``(beta, gamma)`` in ``{0.1, 10} x {0.9, 0.99}`` (``n / 4`` each, one ``make_dataset(fixed=...)``
   per combination, seed ``4 seed + i`` for group ``i``). Each trajectory has its own fixed
   true goal (goals 3-11 m from the start in an 8 m square) and stops on arrival (0.3 m) or at
   ``t_max``.
2. The filter (:func:`navintent_torch.inference.filter.run_filter`, default :class:`FilterConfig`, seed
   ``seed``) on all of them, recording the belief at every state.
3. Belief metrics per group and overall: the share of trajectories with ``P(true beta) > 0.9``
   at t = 1, 2, 3, 5 s among those still running and at their end; the share that has exceeded
   0.9 by t (all trajectories); the first time it exceeds 0.9; the same for gamma; the distance
   from the posterior mean goal to the true goal position at t = 0, 1, 2, 3, 5, 8 s (running
   trajectories only) and at the end. As a reference, the same beta/gamma metrics of the update
   with the true goal as the only goal hypothesis (:func:`known_goal_run`): what is left when the
   goal search is taken away.
4. The DE table (the thesis's per-dimension displacement errors): mean absolute error of the
   predicted *mean* state in (x, y, theta, v) at k = 1 and k = 3 steps, for the particle forecast
   (PF, ``--particles`` particles) and the exact enumeration (BF), predicted from the filter's
   belief at every ``stride``-th state of ``--de-tracks`` trajectories (balanced over the groups)
   against the true state k steps later. Only states with k = 3 future steps count, so both
   horizons use the same points.
5. Figures: ``belief_over_time.png`` (median and quartile band of P(true beta), P(true gamma)
   and the goal error against time, per group, running trajectories only; dashed: the known-goal
   reference) and
   ``heatmaps.png`` (PF occupancy 0.6 s and 1.6 s ahead, goal particles sized by weight, the
   observed and the true future path, for 3 trajectories).

Writes ``OUT/synthetic_inference.json``, ``OUT/synthetic_inference.md`` (also printed) and the
figures. The Markdown is meant for the README.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from navintent_torch.data.synthetic import SyntheticBatch, make_dataset
from navintent_torch.evaluation.metrics import per_dimension_error
from navintent_torch.inference.belief import Belief
from navintent_torch.inference.filter import FilterConfig, FilterRun, run_filter
from navintent_torch.inference.moves import MoveConfig
from navintent_torch.inference.predict import occupancy_grid, predict_bf, predict_pf
from navintent_torch.inference.proposals import ProposalConfig
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.ttr import PRESETS, load_or_build
from navintent_torch.model.value import QFunction
from navintent_torch.utils.plotting import make_figure, plot_heatmap, save_figure
from navintent_torch.utils.progress import progress_bar

__all__ = [
    "GROUPS",
    "SHARE_TIMES",
    "GOAL_TIMES",
    "DIMS",
    "load_policy",
    "concat_batches",
    "balanced_dataset",
    "true_marginal",
    "belief_metrics",
    "curve_metrics",
    "bayes_limit",
    "bayes_limit_curves",
    "de_points",
    "gather_beliefs",
    "de_predictions",
    "de_summary",
    "known_goal_run",
    "scene_prior",
    "pick_tracks",
    "plot_over_time",
    "plot_heatmaps",
    "markdown_summary",
    "main",
]

GROUPS = ((0.1, 0.9), (0.1, 0.99), (10.0, 0.9), (10.0, 0.99))
"""The four ``(beta, gamma)`` combinations, in group-index order."""
SHARE_TIMES = (1.0, 2.0, 3.0, 5.0)
"""Times (s) at which the share of ``P(true value) > threshold`` is reported."""
GOAL_TIMES = (0.0, 1.0, 2.0, 3.0, 5.0, 8.0)
"""Times (s) at which the goal error is reported."""
DIMS = ("x", "y", "theta", "v")
THRESHOLD = 0.9


def group_label(beta: float, gamma: float) -> str:
    return f"beta={beta:g}, gamma={gamma:g}"


def load_policy(preset: str = "default", progress: bool = True) -> BoltzmannPolicy:
    """The Boltzmann policy on the cached TTR table of ``preset`` (built on first use)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    return BoltzmannPolicy(QFunction(load_or_build(PRESETS[preset], progress=progress)))


def concat_batches(batches: list[SyntheticBatch]) -> SyntheticBatch:
    """Stack batches along the trajectory dimension, padding to the longest (final states repeated,
    control index -1, controls 0, mask false), like :func:`navintent_torch.data.synthetic.simulate` does."""
    if not batches:
        raise ValueError("no batches to concatenate")
    T = max(b.num_steps for b in batches)
    h = batches[0].h
    cs = batches[0].control_set
    parts = {k: [] for k in ("states", "control_indices", "controls", "mask")}
    for b in batches:
        if not math.isclose(b.h, h) or not torch.equal(b.control_set, cs):
            raise ValueError("batches differ in time step or control set")
        pad = T - b.num_steps
        parts["states"].append(torch.cat([b.states, b.states[:, -1:].expand(-1, pad, -1)], 1))
        parts["control_indices"].append(
            torch.cat([b.control_indices, b.control_indices.new_full((len(b), pad), -1)], 1)
        )
        parts["controls"].append(torch.cat([b.controls, b.controls.new_zeros((len(b), pad, 2))], 1))
        parts["mask"].append(torch.cat([b.mask, b.mask.new_zeros((len(b), pad))], 1))
    rest = {
        k: torch.cat([getattr(b, k) for b in batches], 0) for k in ("lengths", "arrived", "goals", "betas", "gammas")
    }
    return SyntheticBatch(**{k: torch.cat(v, 0) for k, v in parts.items()}, **rest, control_set=cs, h=h)


def balanced_dataset(policy, n: int, seed: int, t_max: float = 20.0, progress: bool = True):
    """``n`` trajectories, ``n / 4`` per ``(beta, gamma)`` of :data:`GROUPS` (the first ``n mod 4``
    groups get one more), group ``i`` simulated by ``make_dataset(fixed=GROUPS[i], seed=4 seed + i)``.

    Returns:
        ``(batch, group)``: the :class:`SyntheticBatch` and ``(n,)`` int64 group indices.
    """
    if n < 1:
        raise ValueError(f"n must be positive, got {n}")
    sizes = [n // 4 + (1 if i < n % 4 else 0) for i in range(4)]
    batches, group = [], []
    for i, ((beta, gamma), m) in enumerate(zip(GROUPS, sizes)):
        if m == 0:
            continue
        batches.append(
            make_dataset(m, seed=4 * seed + i, fixed=(beta, gamma), policy=policy, t_max=t_max, progress=progress)
        )
        group += [i] * m
    return concat_batches(batches), torch.tensor(group, dtype=torch.int64)


def true_marginal(marginal: torch.Tensor, grid: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """``P(true value)`` over time.

    Args:
        marginal: ``(B, T, N)`` posterior marginals over the ``N`` grid values.
        grid: ``(N,)`` the hypothesis values (e.g. ``belief.betas``).
        truth: ``(B,)`` the true values; each must be on the grid.

    Returns:
        ``(B, T)`` the posterior probability of each trajectory's true value.
    """
    hit = torch.isclose(truth[:, None].to(grid), grid[None, :], rtol=1e-5, atol=1e-8)  # (B, N)
    if not bool(hit.any(1).all()):
        bad = int((~hit.any(1)).nonzero()[0])
        raise ValueError(
            f"true value {float(truth[bad])} of trajectory {bad} is not among the hypotheses {grid.tolist()}"
        )
    idx = hit.to(torch.int64).argmax(1)
    return marginal.gather(2, idx[:, None, None].expand(-1, marginal.shape[1], 1))[..., 0]


def _stats(x: torch.Tensor) -> dict:
    x = x.double()
    if x.numel() == 0:
        return {"n": 0, "mean": None, "median": None}
    return {"n": int(x.numel()), "mean": float(x.mean()), "median": float(x.quantile(0.5))}


def _time_index(t: float, h: float) -> int:
    return int(round(t / h))


def _param_metrics(p: torch.Tensor, smask: torch.Tensor, lengths: torch.Tensor, h: float) -> dict:
    """Metrics of ``P(true value)`` ``p (B, T+1)`` for one group."""
    B, T1 = p.shape
    above = (p > THRESHOLD) & smask
    out = {"at": {}, "ever_by": {}}
    for t in SHARE_TIMES:
        i = _time_index(t, h)
        if i < T1:
            run = smask[:, i]
            ever = above[:, : i + 1].any(1)
        else:
            run = torch.zeros(B, dtype=torch.bool)
            ever = above.any(1)
        n_run = int(run.sum())
        out["at"][f"{t:g}"] = {"n": n_run, "share": float((p[run, i] > THRESHOLD).double().mean()) if n_run else None}
        out["ever_by"][f"{t:g}"] = float(ever.double().mean())
    p_end = p.gather(1, lengths[:, None])[:, 0]
    out["at"]["end"] = {"n": B, "share": float((p_end > THRESHOLD).double().mean())}
    out["ever_by"]["end"] = float(above.any(1).double().mean())
    first = torch.where(above.any(1), above.to(torch.int8).argmax(1), torch.full((B,), -1))
    ok = first >= 0
    times = first[ok].double() * h
    out["first_exceed_s"] = {
        "n": int(ok.sum()),
        "median": float(times.quantile(0.5)) if ok.any() else None,
        "mean": float(times.mean()) if ok.any() else None,
        "never_share": float((~ok).double().mean()),
    }
    out["mean_p_end"] = float(p_end.double().mean())
    return out


def _goal_metrics(err: torch.Tensor, smask: torch.Tensor, lengths: torch.Tensor, h: float) -> dict:
    T1 = err.shape[1]
    out = {}
    for t in GOAL_TIMES:
        i = _time_index(t, h)
        out[f"{t:g}"] = _stats(err[smask[:, i], i]) if i < T1 else _stats(err[:0, 0])
    out["end"] = _stats(err.gather(1, lengths[:, None])[:, 0])
    return out


def belief_metrics(batch: SyntheticBatch, run: FilterRun, group: torch.Tensor) -> dict:
    """Per group (:data:`GROUPS` labels) and ``"all"``: beta, gamma and goal metrics (see the module docstring).

    Args:
        batch: the ``B`` trajectories (``T`` steps, ``T + 1`` states).
        run: :func:`run_filter` on them with ``record=True`` (marginals ``(B, T+1, .)``).
        group: ``(B,)`` int64 group indices into :data:`GROUPS`.

    Returns:
        ``{label: {"n", "arrived_share", "duration_s": {...}, "beta": {...}, "gamma": {...},
        "goal_error_m": {...}}}``, all plain Python numbers; shares in [0, 1].
    """
    p_beta, p_gamma, err, smask = _curves(batch, run)
    return curve_metrics(batch, p_beta, p_gamma, err, smask, group)


def curve_metrics(
    batch: SyntheticBatch,
    p_beta: torch.Tensor,
    p_gamma: torch.Tensor,
    err: torch.Tensor,
    smask: torch.Tensor,
    group: torch.Tensor,
    lengths: torch.Tensor | None = None,
) -> dict:
    """:func:`belief_metrics` from the curves ``P(true beta)``, ``P(true gamma)`` and the goal error (m),
    each ``(B, T1)`` on the CPU, with the state mask ``smask (B, T1)``; ``lengths (B,)``: the index of
    each trajectory's last state among the ``T1`` (default ``batch.lengths``)."""
    lengths = (batch.lengths if lengths is None else lengths).cpu()
    h = batch.h
    out = {}
    sel_list = [(group_label(*GROUPS[i]), group == i) for i in range(len(GROUPS))] + [
        ("all", torch.ones_like(group, dtype=torch.bool))
    ]
    for label, sel in sel_list:
        if not bool(sel.any()):
            continue
        out[label] = {
            "n": int(sel.sum()),
            "arrived_share": float(batch.arrived.cpu()[sel].double().mean()),
            "duration_s": _stats(lengths[sel].double() * h),
            "beta": _param_metrics(p_beta[sel], smask[sel], lengths[sel], h),
            "gamma": _param_metrics(p_gamma[sel], smask[sel], lengths[sel], h),
            "goal_error_m": _goal_metrics(err[sel], smask[sel], lengths[sel], h),
        }
    return out


def _curves(batch: SyntheticBatch, run: FilterRun):
    """``P(true beta)``, ``P(true gamma)``, goal position error (m), all ``(B, T+1)`` on the CPU, and the state mask."""
    if run.beta is None:
        raise ValueError("the filter run must be recorded (run_filter(record=True))")
    bel = run.belief
    p_beta = true_marginal(run.beta, bel.betas, batch.betas).cpu().double()
    p_gamma = true_marginal(run.gamma, bel.gammas, batch.gammas).cpu().double()
    err = (run.mean_goal[..., :2] - batch.goals[:, None, :2].to(run.mean_goal)).norm(dim=-1).cpu().double()
    return p_beta, p_gamma, err, batch.state_mask.cpu()


def bayes_limit(
    policy,
    batch: SyntheticBatch,
    group: torch.Tensor,
    horizon: float = 5.0,
    step: float = 0.5,
    n_headings: int = 8,
    region: float = 8.0,
    min_goal_distance: float = 3.0,
    chunk: int = 10,
    progress: bool = False,
    disc_radius: float | None = None,
) -> dict:
    """:func:`curve_metrics` of :func:`bayes_limit_curves` (arguments as there) per group: the first
    ``horizon / h`` steps, so ``end`` and ``ever`` mean by ``horizon`` at the latest."""
    p_beta, p_gamma, err, smask, lengths = bayes_limit_curves(
        policy, batch, horizon, step, n_headings, region, min_goal_distance, chunk, progress, disc_radius=disc_radius
    )
    return curve_metrics(batch, p_beta, p_gamma, err, smask, group, lengths=lengths)


def bayes_limit_curves(
    policy,
    batch: SyntheticBatch,
    horizon: float = 5.0,
    step: float = 0.5,
    n_headings: int = 8,
    region: float = 8.0,
    min_goal_distance: float = 3.0,
    chunk: int = 10,
    progress: bool = False,
    return_grid: bool = False,
    disc_radius: float | None = None,
):
    """The best any belief can do on these people: the exact posterior under the simulator's own prior.

    The prior is the one :func:`navintent_torch.data.synthetic.random_scenarios` draws from: the goal
    position uniform in the ``region`` square at ``min_goal_distance`` or more from the start (here the
    centres of ``step``-m cells, those nearer than ``min_goal_distance`` to the start left out, per
    trajectory), the goal heading uniform (``n_headings`` values), ``(beta, gamma)`` uniform over the
    filter's grids (as :data:`GROUPS` are balanced). The posterior after each prefix of the controls comes
    from :func:`navintent_torch.offline.exact.posterior_over_time` (no particles, no walk), up to
    ``horizon`` s. A calibrated belief that knows where goals lie cannot tell beta sooner on average; a
    filter that does not know the square can at best match it.

    With ``disc_radius`` (m) the prior is instead what a filter that does not know the square can
    assume: goal positions flat on the disc of that radius around the start, headings uniform;
    ``region`` and ``min_goal_distance`` are then not used. Each person is then taken in the frame
    translated to their start (the dynamics, the TTR and the habit prior do not depend on where the
    frame's origin is), so one grid of cells serves all; the returned grid is in that frame.

    Returns:
        ``(p_beta, p_gamma, err, smask, lengths)``: ``P(true beta)``, ``P(true gamma)`` and the distance
        (m) from the posterior mean goal position to the true one, each ``(B, n + 1)`` float64 on the CPU
        for the first ``n = horizon / h`` steps; the state mask ``(B, n + 1)``; each trajectory's last
        state index, at most ``n`` ``(B,)``. With ``return_grid``, also the ``(K, 3)`` goal cells and the
        ``(B, K)`` bool prior support.
    """
    from navintent_torch.offline.exact import posterior_over_time
    from navintent_torch.offline.model import make_goal_grid, make_problem

    n_t = min(_time_index(horizon, batch.h), batch.num_steps)
    dtype = batch.states.dtype
    heads = torch.arange(n_headings, dtype=torch.float64) * 2 * math.pi / n_headings - math.pi
    if disc_radius is None:
        xs = torch.arange(step / 2, region, step, dtype=torch.float64)
        grid = make_goal_grid(xs, xs, heads, dtype=dtype, device=batch.states.device)
        far = (grid[None, :, :2] - batch.states[:, 0, None, :2]).norm(dim=-1) >= min_goal_distance  # (B, K)
    else:  # the model is the same in every translated frame: each person in their own, starting at 0
        xs = torch.arange(-disc_radius, disc_radius + step / 2, step, dtype=torch.float64)
        grid = make_goal_grid(xs, xs, heads, dtype=dtype, device=batch.states.device)
        grid = grid[grid[:, :2].norm(dim=-1) <= disc_radius]
        origin = batch.states[:, 0, :2].clone()
        shift = torch.cat([origin, origin.new_zeros(len(batch), 2)], -1)[:, None]
        batch = replace(
            batch,
            states=batch.states - shift,
            goals=batch.goals - torch.cat([origin, origin.new_zeros(len(batch), 1)], -1),
        )
        far = torch.ones(len(batch), grid.shape[0], dtype=torch.bool, device=grid.device)
    if not bool(far.any(1).all()):
        raise ValueError(f"some start has no goal cell {min_goal_distance} m or farther inside the {region} m square")
    cfg = FilterConfig()
    curves = {"beta": [], "gamma": [], "goal": []}
    rows = range(0, len(batch), chunk)
    if progress:
        rows = progress_bar(rows, desc="bayes limit", unit="chunk")
    for i in rows:
        sl = slice(i, i + chunk)
        prob = make_problem(
            policy,
            batch.states[sl, : n_t + 1],
            batch.control_indices[sl, :n_t],
            batch.mask[sl, :n_t],
            grid,
            cfg.betas,
            cfg.gammas,
            goal_prior=far[sl].to(dtype),
        )
        lp = posterior_over_time(prob).double()  # (b, n_t + 1, K, Nb, Ng)
        curves["beta"].append(lp.logsumexp(dim=(2, 4)).exp())
        curves["gamma"].append(lp.logsumexp(dim=(2, 3)).exp())
        curves["goal"].append((lp.logsumexp(dim=(3, 4)).exp()[..., None] * grid[:, :2].double()).sum(2))
    beta, gamma, goal = (torch.cat(curves[k], 0).cpu() for k in ("beta", "gamma", "goal"))
    p_beta = true_marginal(beta, torch.tensor(cfg.betas, dtype=torch.float64), batch.betas.cpu().double())
    p_gamma = true_marginal(gamma, torch.tensor(cfg.gammas, dtype=torch.float64), batch.gammas.cpu().double())
    err = (goal - batch.goals[:, None, :2].cpu().double()).norm(dim=-1)
    out = (p_beta, p_gamma, err, batch.state_mask.cpu()[:, : n_t + 1], batch.lengths.cpu().clamp(max=n_t))
    return out + (grid, far) if return_grid else out


def scene_prior(n: int, seed: int, dtype=torch.float32) -> torch.Tensor:
    """``(n, 3)`` goal poses of ``n`` other people of the same scene: drawn by
    :func:`~navintent_torch.data.synthetic.random_scenarios` (the scored people's own prior) with the seed
    ``10_000 + seed``, which no scored group uses. What a user who has watched the scene before supplies."""
    from navintent_torch.data.synthetic import random_scenarios

    _, goals = random_scenarios(n, torch.Generator().manual_seed(10_000 + int(seed)), dtype=dtype)
    return goals


def known_goal_run(policy, batch: SyntheticBatch, seed: int = 0) -> FilterRun:
    """Reference run: the same Bayesian update with the true goal as the only goal hypothesis
    (``goal_candidates`` = the true goals, no random walk, no re-draws, no resampling), so only
    ``(beta, gamma)`` are inferred. It separates what the goal search costs from how identifiable
    ``beta`` and ``gamma`` are from the controls at all."""
    cfg = FilterConfig(walk_sigma=(0.0, 0.0, 0.0), zeta_threshold=math.inf, ess_fraction=0.0)
    return run_filter(
        policy,
        batch.states,
        batch.control_indices,
        batch.lengths + 1,
        config=cfg,
        generator=seed,
        record=True,
        goal_candidates=batch.goals[:, None, :],
    )


# --------------------------------------------------------------------------- DE table


def de_points(batch: SyntheticBatch, tracks: torch.Tensor, stride: int, k_max: int = 3) -> torch.Tensor:
    """``(P, 2)`` int64 ``(trajectory, time step)`` pairs: every ``stride``-th state ``t = 0, stride, ...``
    of the trajectories ``tracks`` with ``t + k_max <= length`` (the true state ``k_max`` steps later exists)."""
    if stride < 1:
        raise ValueError(f"stride must be positive, got {stride}")
    pts = []
    for b in tracks.tolist():
        L = int(batch.lengths[b])
        pts += [(b, t) for t in range(0, L - k_max + 1, stride)]
    return torch.tensor(pts, dtype=torch.int64).reshape(-1, 2)


def gather_beliefs(run: FilterRun, points: torch.Tensor) -> Belief:
    """The belief at state ``t`` of trajectory ``b`` for each ``(b, t)`` of ``points (P, 2)``, as one
    :class:`Belief` of batch size ``P`` (needs ``run_filter(record_beliefs=True)``)."""
    if run.beliefs is None:
        raise ValueError("the filter run must keep its beliefs (run_filter(record_beliefs=True))")
    b, t = points[:, 0], points[:, 1]

    def stack(name):
        return torch.stack([getattr(bl, name) for bl in run.beliefs], 0)[t, b]

    first = run.beliefs[0]
    shared = {name: getattr(first, name) for name in Belief.SHARED}
    return Belief(**shared, **{name: stack(name) for name in Belief.per_trajectory()})


def de_predictions(
    policy,
    batch: SyntheticBatch,
    run: FilterRun,
    points: torch.Tensor,
    ks=(1, 3),
    n_particles: int = 200,
    seed: int = 0,
    bf_batch: int = 8,
    methods=("PF", "BF"),
    progress: bool = True,
) -> dict:
    """Predicted mean states and their per-dimension errors at the points of :func:`de_points`.

    Args:
        policy: the Boltzmann policy.
        batch: the trajectories.
        run: the filter run with its beliefs.
        points: ``(P, 2)`` ``(trajectory, step)`` pairs with ``step + max(ks) <= length``.
        ks: horizons (steps, <= 3 for BF).
        n_particles: PF particles per prediction.
        seed: PF generator seed.
        bf_batch: predictions per :func:`predict_bf` call (memory grows linearly in it).
        methods: any of ``"PF"``, ``"BF"``.
        progress: a tqdm bar over the BF calls.

    Returns:
        ``{"points": (P, 2), "true": {k: (P, 4)}, "mean": {method: {k: (P, 4)}},
        "error": {method: {k: (P, 4)}}}`` (tensors; errors as in
        :func:`navintent_torch.evaluation.metrics.per_dimension_error`: ``|dx|, |dy|`` m, ``|wrap dtheta|`` rad, ``|dv|`` m/s).
    """
    ks = sorted(int(k) for k in ks)
    b, t = points[:, 0], points[:, 1]
    if points.numel() and bool((t + ks[-1] > batch.lengths[b]).any()):
        raise ValueError("every point needs its true state max(ks) steps later")
    states = batch.states[b, t]
    true = {k: batch.states[b, t + k] for k in ks}
    belief = gather_beliefs(run, points)
    out = {"points": points, "true": true, "mean": {}, "error": {}}
    P = points.shape[0]
    for method in methods:
        if P == 0:
            out["mean"][method] = {k: states[:0] for k in ks}
            continue
        if method == "PF":
            pred = predict_pf(
                policy, states, belief, ks, n_particles=n_particles, generator=seed, return_all_steps=False
            )
            means = {k: pred[k].mean() for k in ks}
        elif method == "BF":
            parts = {k: [] for k in ks}
            for i in progress_bar(range(0, P, bf_batch), desc="BF predictions", unit="batch", disable=not progress):
                sl = slice(i, min(P, i + bf_batch))
                pred = predict_bf(policy, states[sl], belief.index(sl), ks)
                for k in ks:
                    parts[k].append(pred[k].mean())
            means = {k: torch.cat(parts[k], 0) for k in ks}
        else:
            raise ValueError(f"unknown method {method!r}")
        out["mean"][method] = means
    for method, means in out["mean"].items():
        out["error"][method] = {k: per_dimension_error(means[k], true[k]) for k in ks}
    return out


def de_summary(pred: dict, group: torch.Tensor) -> dict:
    """Mean absolute error per dimension: ``{"all" | group label: {method: {"k=1": {"x": .., ..., "n": P}}}}``."""
    b = pred["points"][:, 0]
    pg = group[b]
    out = {}
    sels = [("all", torch.ones_like(pg, dtype=torch.bool))] + [
        (group_label(*GROUPS[i]), pg == i) for i in range(len(GROUPS))
    ]
    for label, sel in sels:
        if not bool(sel.any()):
            continue
        out[label] = {
            m: {
                f"k={k}": {**{d: float(e[sel, j].double().mean()) for j, d in enumerate(DIMS)}, "n": int(sel.sum())}
                for k, e in errs.items()
            }
            for m, errs in pred["error"].items()
        }
    return out


def pick_tracks(group: torch.Tensor, n_tracks: int) -> torch.Tensor:
    """``n_tracks`` trajectory indices balanced over the groups: the first ones of each group, interleaved."""
    per = [(group == i).nonzero()[:, 0].tolist() for i in range(len(GROUPS))]
    out, j = [], 0
    while len(out) < min(n_tracks, len(group)):
        for lst in per:
            if j < len(lst) and len(out) < n_tracks:
                out.append(lst[j])
        j += 1
    return torch.tensor(sorted(out), dtype=torch.int64)


# --------------------------------------------------------------------------- figures


def _band(ax, times, curves, mask, label, color, min_n):
    """Median and quartiles of ``curves (B, T)`` over the rows where ``mask`` is true, per time, while >= min_n rows."""
    n = mask.sum(0)
    keep = n >= min_n
    if not bool(keep.any()):
        return
    last = int(keep.nonzero()[-1]) + 1
    med, q1, q3 = [], [], []
    for i in range(last):
        v = curves[mask[:, i], i]
        if v.numel() < min_n:
            med.append(np.nan)
            q1.append(np.nan)
            q3.append(np.nan)
            continue
        q = torch.quantile(v, torch.tensor([0.25, 0.5, 0.75], dtype=v.dtype))
        q1.append(float(q[0]))
        med.append(float(q[1]))
        q3.append(float(q[2]))
    tt = times[:last]
    ax.plot(tt, med, color=color, label=label)
    ax.fill_between(tt, q1, q3, color=color, alpha=0.2, lw=0)


def _median_line(ax, times, curves, mask, color, min_n, ls="--"):
    n = mask.sum(0)
    med = [float(curves[mask[:, i], i].quantile(0.5)) if int(n[i]) >= min_n else np.nan for i in range(len(times))]
    ax.plot(times, med, ls, color=color, lw=1.2)


def plot_over_time(
    batch: SyntheticBatch,
    run: FilterRun,
    group: torch.Tensor,
    path,
    min_n: int = 5,
    reference: FilterRun | None = None,
    limit: tuple | None = None,
) -> Path:
    """P(true beta), P(true gamma) and the goal error against time: median and quartile band per group,
    over the trajectories still running (drawn while at least ``min_n`` of a group, or all of a smaller
    group, are). ``reference`` (e.g. :func:`known_goal_run`) adds its medians of P(true beta) and
    P(true gamma) as dashed lines; ``limit``, the first four of :func:`bayes_limit_curves`, the Bayes
    limit's medians of all three as dotted lines."""
    p_beta, p_gamma, err, smask = _curves(batch, run)
    ref = _curves(batch, reference) if reference is not None else None
    times = batch.times.cpu().double().numpy()
    fig, axes = make_figure(1, 3, figsize=(15, 4.2))
    colors = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    for i, (beta, gamma) in enumerate(GROUPS):
        sel = group == i
        if not bool(sel.any()):
            continue
        lab = f"β={beta:g}, γ={gamma:g} (n={int(sel.sum())})"
        need = max(1, min(min_n, int(sel.sum())))
        for ax, c in zip(axes, (p_beta, p_gamma, err)):
            _band(ax, times, c[sel], smask[sel], lab, colors[i], need)
        if ref is not None:
            for ax, c in zip(axes[:2], ref[:2]):
                _median_line(ax, times, c[sel], smask[sel], colors[i], need)
        if limit is not None:
            n1 = limit[0].shape[1]
            for ax, c in zip(axes, limit[:3]):
                _median_line(ax, times[:n1], c[sel], limit[3][sel], colors[i], need, ls=":")
    axes[0].set_ylabel("P(true β)")
    axes[1].set_ylabel("P(true γ)")
    axes[2].set_ylabel("|mean goal − true goal| (m)")
    for ax in axes[:2]:
        ax.axhline(THRESHOLD, color="gray", ls=":", lw=1)
        ax.set_ylim(-0.02, 1.02)
    for ax in axes:
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if ref is not None:
        axes[1].plot([], [], "--", color="gray", label="true goal known (median)")
    if limit is not None:
        axes[1].plot([], [], ":", color="gray", label="Bayes limit, the square's prior (median)")
    if ref is not None or limit is not None:
        axes[1].legend(fontsize=8)
    fig.suptitle("Posterior of the true parameters and goal error over time (median, quartiles; running trajectories)")
    return save_figure(fig, path)


def _pick_heatmap_tracks(batch: SyntheticBatch, group: torch.Tensor, need: int) -> list[int]:
    out = []
    for gi in (3, 2, 1):  # beta=10 first: their beliefs are the interesting ones
        idx = (group == gi).nonzero()[:, 0]
        if idx.numel() == 0:
            continue
        L = batch.lengths[idx]
        ok = idx[L >= need]
        out.append(int(ok[0]) if ok.numel() else int(idx[L.argmax()]))
    return out


def plot_heatmaps(
    policy,
    batch: SyntheticBatch,
    run: FilterRun,
    group: torch.Tensor,
    path,
    t_obs: float = 2.0,
    horizons=(3, 8),
    n_particles: int = 2000,
    seed: int = 0,
    cell: float = 0.1,
) -> tuple[Path, list]:
    """PF occupancy ``horizons`` steps ahead (0.6 s and 1.6 s at h = 0.2) from the belief after ``t_obs`` s,
    for 3 trajectories (one per group with beta = 10, gamma = 0.99 / 0.9, then beta = 0.1, gamma = 0.99).

    Returns:
        The figure path and a list of ``{"trajectory", "group", "t_obs_s", "horizons_s"}``.
    """
    h = batch.h
    k_obs = _time_index(t_obs, h)
    tracks = _pick_heatmap_tracks(batch, group, k_obs + max(horizons))
    fig, axes = make_figure(
        max(1, len(tracks)), len(horizons), figsize=(5.2 * len(horizons), 4.6 * max(1, len(tracks)))
    )
    axes = np.asarray(axes).reshape(max(1, len(tracks)), len(horizons))
    info = []
    gen = torch.Generator().manual_seed(seed)
    for r, b in enumerate(tracks):
        L = int(batch.lengths[b])
        t0 = max(0, min(k_obs, L - max(horizons)))
        bel = run.beliefs[t0].index([b])
        z = batch.states[b : b + 1, t0]
        pred = predict_pf(
            policy, z, bel, list(horizons), n_particles=n_particles, generator=gen, return_all_steps=False
        )
        obs = batch.states[b, : t0 + 1, :2]
        fut = batch.states[b, t0 : L + 1, :2]
        goal = batch.goals[b]
        pts = torch.cat([obs, fut[: max(horizons) + 1], goal[None, :2], z[:, :2] - 2.5, z[:, :2] + 2.5], 0)
        lo, hi = pts.min(0).values - 0.5, pts.max(0).values + 0.5
        side = float((hi - lo).max())
        centre = (lo + hi) / 2
        n_cells = max(10, int(math.ceil(side / cell)))
        xe = torch.linspace(float(centre[0]) - side / 2, float(centre[0]) + side / 2, n_cells + 1, dtype=z.dtype)
        ye = torch.linspace(float(centre[1]) - side / 2, float(centre[1]) + side / 2, n_cells + 1, dtype=z.dtype)
        w_goal = bel.goal_marginal()[0]
        beta, gamma = GROUPS[int(group[b])]
        for c, k in enumerate(horizons):
            ax = axes[r, c]
            occ = occupancy_grid(pred[k], xe, ye, bandwidth=0.05)[0]
            plot_heatmap(
                ax,
                occ,
                xe,
                ye,
                goals=bel.goals[0],
                goal_weights=w_goal,
                true_path=fut,
                observed_path=obs,
                title=f"traj {b} (β={beta:g}, γ={gamma:g}): t={t0 * h:.1f} s, +{k * h:.1f} s",
            )
            ax.plot(
                [float(goal[0])],
                [float(goal[1])],
                marker="*",
                ms=14,
                color="magenta",
                mec="black",
                ls="none",
                zorder=5,
                label="true goal",
            )
            zk = batch.states[b, min(L, t0 + k)]
            ax.plot(
                [float(zk[0])],
                [float(zk[1])],
                marker="x",
                ms=9,
                mew=2,
                color="white",
                ls="none",
                zorder=5,
                label=f"true position at +{k * h:.1f} s",
            )
            if r == 0 and c == 0:
                ax.legend(fontsize=7, loc="upper left")
        info.append(
            {
                "trajectory": b,
                "group": group_label(beta, gamma),
                "t_obs_s": round(t0 * h, 6),
                "horizons_s": [round(k * h, 6) for k in horizons],
            }
        )
    fig.suptitle(f"PF occupancy ({n_particles} particles, Gaussian kernel 0.05 m) with the goal particles")
    return save_figure(fig, path), info


# --------------------------------------------------------------------------- report


def _f(x, nd=2):
    return "–" if x is None else f"{x:.{nd}f}"


def _pct(x):
    return "–" if x is None else f"{100 * x:.0f}%"


def markdown_summary(result: dict) -> str:
    """The Markdown tables of ``result`` (the dict :func:`main` writes as JSON)."""
    bm = result["belief"]
    cfg = result["config"]
    lines = [
        f"Synthetic online inference: {cfg['n']} trajectories ({cfg['n'] // 4} per (β, γ)), "
        f"TTR preset `{cfg['preset']}`, `FilterConfig` with motion fraction {cfg.get('proposals', {}).get('motion_fraction', 0.0):g}, seed {cfg['seed']}. "
        f"Command: `{cfg['command']}`.",
        "",
    ]
    lines += [
        "Trajectories: share that arrived (within 0.3 m of the goal) and median duration.",
        "",
        "| group | n | arrived | median duration (s) |",
        "|---|---|---|---|",
    ]
    for label, m in bm.items():
        lines.append(f"| {label} | {m['n']} | {_pct(m['arrived_share'])} | {_f(m['duration_s']['median'], 1)} |")
    for par, sym in (("beta", "β"), ("gamma", "γ")):
        ts = [f"{t:g}" for t in SHARE_TIMES]
        lines += [
            "",
            f"Share of trajectories with P(true {sym}) > {THRESHOLD} at t (among those still running; "
            f"n running in brackets), at their end, and having exceeded it at some time by 3 s / 5 s / "
            f"ever; median time of first exceeding it (those that did); mean P(true {sym}) at the end.",
            "",
            "| group | "
            + " | ".join(f"t={t} s" for t in ts)
            + " | end | by 3 s | by 5 s | ever | first > 0.9 (s) | mean P at end |",
            "|---|" + "---|" * (len(ts) + 6),
        ]
        for label, m in bm.items():
            p = m[par]
            cells = [f"{_pct(p['at'][t]['share'])} ({p['at'][t]['n']})" for t in ts]
            lines.append(
                f"| {label} | " + " | ".join(cells) + f" | {_pct(p['at']['end']['share'])} | "
                f"{_pct(p['ever_by']['3'])} | {_pct(p['ever_by']['5'])} | {_pct(p['ever_by']['end'])} | "
                f"{_f(p['first_exceed_s']['median'], 1)} | {_f(p['mean_p_end'])} |"
            )
    ts = [f"{t:g}" for t in GOAL_TIMES]
    lines += [
        "",
        "Distance (m) from the posterior mean goal to the true goal position: median / mean over the "
        "trajectories still running at t (n in brackets), and at their end.",
        "",
        "| group | " + " | ".join(f"t={t} s" for t in ts) + " | end |",
        "|---|" + "---|" * (len(ts) + 1),
    ]
    for label, m in bm.items():
        g = m["goal_error_m"]
        cells = [f"{_f(g[t]['median'])} / {_f(g[t]['mean'])} ({g[t]['n']})" for t in ts + ["end"]]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    kg = result.get("belief_known_goal")
    if kg:
        lines += [
            "",
            "Reference: the same update with the true goal as the only goal hypothesis (no walk, no "
            "re-draws), i.e. only (β, γ) inferred. Share with P(true value) > 0.9 at t (running), having "
            "exceeded it by 5 s / ever, and the mean P(true value) at the end.",
            "",
            "| group | β: t=1 s | t=3 s | t=5 s | by 5 s | ever | mean P end | γ: t=3 s | t=5 s | by 5 s | ever | mean P end |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for label, m in kg.items():
            b, g = m["beta"], m["gamma"]
            lines.append(
                f"| {label} | "
                + " | ".join(_pct(b["at"][t]["share"]) for t in ("1", "3", "5"))
                + f" | {_pct(b['ever_by']['5'])} | {_pct(b['ever_by']['end'])} | {_f(b['mean_p_end'])} | "
                + " | ".join(_pct(g["at"][t]["share"]) for t in ("3", "5"))
                + f" | {_pct(g['ever_by']['5'])} | {_pct(g['ever_by']['end'])} | {_f(g['mean_p_end'])} |"
            )
    bl = result.get("bayes_limit")
    if bl:
        grid = result["bayes_limit_grid"]
        lines += [
            "",
            f"Reference: the exact posterior under the simulator's own prior (goal uniform in the 8 m "
            f"square at 3 m or more from the start, on {grid['step_m']:g} m cells with {grid['n_headings']} "
            f"headings; (β, γ) uniform), up to {grid['horizon_s']:g} s: what a calibrated belief that "
            f"knows where goals lie gets; and under a prior flat on a disc around the start, which does "
            f"not know the square. Share with P(true value) > 0.9 by 1 / 3 / 5 s and the median "
            f"distance (m) from its mean goal to the true goal at 1 / 3 / 5 s.",
            "",
            "| group | P(true β) > 0.9 by 1 / 3 / 5 s | P(true γ) > 0.9 by 1 / 3 / 5 s | median goal error at 1 / 3 / 5 s |",
            "|---|---|---|---|",
        ]
        rows = [("square prior", bl)]
        if result.get("bayes_limit_disc"):
            rows.append((f"flat on a {grid['disc_radius_m']:g} m disc", result["bayes_limit_disc"]))
        for prior, lim in rows:
            for label, m in lim.items():
                b, g, e = m["beta"]["ever_by"], m["gamma"]["ever_by"], m["goal_error_m"]
                lines.append(
                    f"| {label}, {prior} | "
                    + " / ".join(_pct(b[t]) for t in ("1", "3", "5"))
                    + " | "
                    + " / ".join(_pct(g[t]) for t in ("1", "3", "5"))
                    + " | "
                    + " / ".join(_f(e[t]["median"]) for t in ("1", "3", "5"))
                    + " |"
                )
    de = result.get("de")
    if de:
        s = de["summary"]
        n_pts = de["n_points"]
        lines += [
            "",
            f"Mean absolute error of the predicted mean state (DE), k steps of {result['h']:g} s ahead, "
            f"from the filter's belief at every {de['stride']}-th state of {de['tracks']} trajectories "
            f"({n_pts} predictions; PF with {de['particles']} particles, BF exact).",
            "",
            "| method | k | x (m) | y (m) | θ (rad) | v (m/s) |",
            "|---|---|---|---|---|---|",
        ]
        for method, per_k in s["all"].items():
            for k, e in per_k.items():
                lines.append(f"| {method} | {k[2:]} | " + " | ".join(_f(e[d], 3) for d in DIMS) + " |")
        lines += [
            "",
            "DE at k = 3 per group (PF / BF).",
            "",
            "| group | n | x (m) | y (m) | θ (rad) | v (m/s) |",
            "|---|---|---|---|---|---|",
        ]
        for label, per_m in s.items():
            if label == "all":
                continue
            pf, bf = per_m.get("PF", {}).get("k=3"), per_m.get("BF", {}).get("k=3")
            n = (pf or bf)["n"]
            cells = [f"{_f(pf[d] if pf else None, 3)} / {_f(bf[d] if bf else None, 3)}" for d in DIMS]
            lines.append(f"| {label} | {n} | " + " | ".join(cells) + " |")
    tm = result["seconds"]
    lines += [
        "",
        "Run time (s): "
        + ", ".join(f"{k} {v:.0f}" for k, v in tm.items())
        + f" ({result['machine']['threads']} threads).",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--n", type=int, default=200, help="number of trajectories (balanced over 4 (beta, gamma))")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="default", choices=sorted(PRESETS), help="TTR table preset")
    ap.add_argument("--t-max", type=float, default=20.0, help="longest trajectory (s)")
    ap.add_argument("--de-tracks", type=int, default=40, help="trajectories used for the DE table (0: none)")
    ap.add_argument("--stride", type=int, default=5, help="predict at every stride-th state")
    ap.add_argument("--particles", type=int, default=200, help="PF particles for the DE table")
    ap.add_argument("--bf-batch", type=int, default=8, help="predictions per BF call")
    ap.add_argument("--heatmap-particles", type=int, default=2000)
    ap.add_argument(
        "--motion-fraction",
        type=float,
        default=0.0,
        help="share of goal particles proposed where the motion points (0: the thesis's rings)",
    )
    ap.add_argument(
        "--refresh-fraction",
        type=float,
        default=0.0,
        help="share of goal particles renewed from the motion at every update (0: none)",
    )
    ap.add_argument(
        "--heading-offsets",
        default="0",
        help="goal headings of the motion proposals relative to their bearing (rad, comma-separated)",
    )
    ap.add_argument("--n-goals", type=int, default=50, help="goal particles of the filter")
    ap.add_argument(
        "--move-window",
        type=int,
        default=0,
        help="resample-move: observed steps the goal moves look back on (0: no moves, the thesis)",
    )
    ap.add_argument("--move-sweeps", type=int, default=2, help="Metropolis-Hastings sweeps per move")
    ap.add_argument("--move-step", default="0.5,0.5,0.5", help="proposal std x (m), y (m), heading (rad)")
    ap.add_argument("--move-always", action="store_true", help="move at every update, not only after resampling")
    ap.add_argument("--move-radius", type=float, default=10.0, help="goal prior's disc around the person (m)")
    ap.add_argument(
        "--scene-goals",
        type=int,
        default=0,
        help="a scene prior: the goals of this many other people of the same square (drawn with "
        "another seed, never the scored people's), 0: none",
    )
    ap.add_argument(
        "--scene-fraction",
        type=float,
        default=0.5,
        help="share of initial and re-drawn goal particles drawn from the scene prior (with --scene-goals)",
    )
    ap.add_argument("--scene-bandwidth", type=float, default=1.0, help="kernel width (m) of the moves' scene prior")
    ap.add_argument("--walk-sigma", default="0.2,0.2,0.1", help="goal random walk per step x (m), y (m), heading (rad)")
    ap.add_argument(
        "--bayes-limit-step",
        type=float,
        default=0.5,
        help="cell size (m) of the exact posterior under the simulator's prior (0: not computed)",
    )
    ap.add_argument("--bayes-limit-headings", type=int, default=8, help="goal headings of that posterior")
    ap.add_argument(
        "--bayes-limit-disc",
        type=float,
        default=10.0,
        help="also the exact posterior under a prior flat on this disc (m) around the start, which "
        "does not know the square (0: not computed)",
    )
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    progress = not args.no_progress
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    secs = {}

    t0 = time.perf_counter()
    policy = load_policy(args.preset, progress)
    secs["table"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    batch, group = balanced_dataset(policy, args.n, args.seed, args.t_max, progress)
    secs["simulate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    config = FilterConfig(
        n_goals=args.n_goals,
        proposals=ProposalConfig(
            motion_fraction=args.motion_fraction,
            refresh_fraction=args.refresh_fraction,
            heading_offsets=tuple(float(x) for x in args.heading_offsets.split(",")),
            scene_fraction=min(args.scene_fraction, 1.0 - args.motion_fraction) if args.scene_goals else 0.0,
        ),
        walk_sigma=_triple(args.walk_sigma, "--walk-sigma"),
        moves=MoveConfig(
            window=args.move_window,
            sweeps=args.move_sweeps,
            step_std=_triple(args.move_step, "--move-step"),
            radius=args.move_radius,
            scene_bandwidth=args.scene_bandwidth,
            always=args.move_always,
        ),
    )
    scene = scene_prior(args.scene_goals, args.seed, policy.controls.dtype) if args.scene_goals else None
    run = run_filter(
        policy,
        batch.states,
        batch.control_indices,
        batch.lengths + 1,
        config=config,
        generator=args.seed,
        record=True,
        record_beliefs=True,
        progress=progress,
        scene_goals=scene,
    )
    secs["filter"] = time.perf_counter() - t0

    belief = belief_metrics(batch, run, group)
    t0 = time.perf_counter()
    ref_run = known_goal_run(policy, batch, args.seed)
    belief_known = belief_metrics(batch, ref_run, group)
    secs["known_goal_filter"] = time.perf_counter() - t0

    limit = limit_disc = limit_curves = None
    if args.bayes_limit_step > 0:
        t0 = time.perf_counter()
        limit_curves = bayes_limit_curves(
            policy, batch, step=args.bayes_limit_step, n_headings=args.bayes_limit_headings, progress=progress
        )
        limit = curve_metrics(batch, *limit_curves[:4], group, lengths=limit_curves[4])
        if args.bayes_limit_disc > 0:
            limit_disc = bayes_limit(
                policy,
                batch,
                group,
                step=args.bayes_limit_step,
                n_headings=args.bayes_limit_headings,
                progress=progress,
                disc_radius=args.bayes_limit_disc,
            )
        secs["bayes_limit"] = time.perf_counter() - t0

    de = None
    if args.de_tracks > 0:
        t0 = time.perf_counter()
        tracks = pick_tracks(group, args.de_tracks)
        points = de_points(batch, tracks, args.stride, 3)
        pred = de_predictions(
            policy, batch, run, points, (1, 3), args.particles, args.seed, args.bf_batch, progress=progress
        )
        de = {
            "tracks": int(tracks.numel()),
            "stride": args.stride,
            "particles": args.particles,
            "n_points": int(points.shape[0]),
            "trajectories": tracks.tolist(),
            "summary": de_summary(pred, group),
        }
        secs["de"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    figs = {
        "belief_over_time": str(
            plot_over_time(batch, run, group, out_dir / "belief_over_time.png", reference=ref_run, limit=limit_curves)
        )
    }
    hm_path, hm_info = plot_heatmaps(
        policy, batch, run, group, out_dir / "heatmaps.png", n_particles=args.heatmap_particles, seed=args.seed
    )
    figs["heatmaps"] = str(hm_path)
    secs["figures"] = time.perf_counter() - t0
    secs["total"] = sum(secs.values())

    cmd = "python experiments/synthetic_inference.py " + " ".join(sys.argv[1:] if argv is None else argv)
    result = {
        "config": {
            "n": args.n,
            "seed": args.seed,
            "preset": args.preset,
            "t_max_s": args.t_max,
            "table_key": PRESETS[args.preset].key(),
            "groups": [list(g) for g in GROUPS],
            "threshold": THRESHOLD,
            "filter": {k: getattr(config, k) for k in config.__dataclass_fields__ if k not in ("proposals", "moves")},
            "moves": {k: getattr(config.moves, k) for k in config.moves.__dataclass_fields__},
            "scene_goals": args.scene_goals,
            "proposals": {k: getattr(config.proposals, k) for k in config.proposals.__dataclass_fields__},
            "command": cmd,
        },
        "h": batch.h,
        "belief": belief,
        "belief_known_goal": belief_known,
        "bayes_limit": limit,
        "bayes_limit_disc": limit_disc,
        "bayes_limit_grid": {
            "step_m": args.bayes_limit_step,
            "n_headings": args.bayes_limit_headings,
            "horizon_s": 5.0,
            "disc_radius_m": args.bayes_limit_disc if limit_disc else None,
        }
        if limit
        else None,
        "de": de,
        "figures": figs,
        "heatmaps": hm_info,
        "seconds": secs,
        "machine": {
            "cores": os.cpu_count(),
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
    }
    (out_dir / "synthetic_inference.json").write_text(json.dumps(result, indent=2, default=_json_default))
    md = markdown_summary(result)
    (out_dir / "synthetic_inference.md").write_text(md)
    print(md)
    return result


def _triple(text: str, flag: str) -> tuple[float, float, float]:
    v = tuple(float(x) for x in text.split(","))
    if len(v) != 3:
        raise SystemExit(f"{flag} needs three comma-separated numbers (x, y, heading), got {text!r}")
    return v


def _json_default(x):
    import dataclasses

    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return dataclasses.asdict(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"cannot serialize {type(x).__name__}")


if __name__ == "__main__":
    main()
