"""Fitting the value residual by maximum likelihood of observed controls (Adam, early stopping on
the validation split), its loss plot, and the body of ``navintent fit-residual``.
"""

from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from ..inference.controls import control_grid, control_log_likelihood
from ..inference.filter import FilterConfig
from ..model.policy import BoltzmannPolicy
from ..model.value import QFunction, to_goal_frame
from ..utils.paths import default_data_dir
from .likelihood import _check_grid_of, _hypothesis_prior, online_control_log_likelihood
from .residual import _ACTIVATIONS, FEATURES, ResidualMLP, ResidualPolicy, residual_features, save_residual
from .windows import ControlData, control_windows, filter_windows, hindsight_stops, pool_goals

__all__ = ["FitConfig", "fit_residual", "fit_residual_on_model", "plot_loss_curves", "fit_residual_command"]


# -- fitting ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_residual`.

    Attributes:
        hidden: hidden widths of the :class:`ResidualMLP`.
        activation: its activation.
        lr: Adam learning rate.
        weight_decay: L2 penalty (Adam's ``weight_decay``).
        epochs: most passes over the training windows.
        batch_size: windows per gradient step.
        patience: stop after this many epochs without a validation improvement of ``min_delta``.
        min_delta: nats per control.
        seed: seed of the initialisation and the batch order.
        filter: the ``(beta, gamma)`` grid and prior and the control tolerance (those of the filter).
    """

    hidden: tuple[int, ...] = (32, 32)
    activation: str = "tanh"
    lr: float = 3e-3
    weight_decay: float = 1e-3
    epochs: int = 600
    batch_size: int = 16
    patience: int = 40
    min_delta: float = 1e-4
    seed: int = 0
    filter: FilterConfig = field(default_factory=FilterConfig)

    def __post_init__(self):
        if self.epochs < 0 or self.batch_size < 1 or self.patience < 1:
            raise ValueError("epochs >= 0, batch_size >= 1 and patience >= 1 are required")
        if not (self.lr > 0 and self.weight_decay >= 0 and self.min_delta >= 0):
            raise ValueError("lr > 0, weight_decay >= 0 and min_delta >= 0 are required")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")


class _Prepared:
    """The parts of the likelihood that do not depend on ``phi``, computed once per data set.

    ``gf (B, T-1, K, U, 4)`` goal-frame successors, ``ttr (B, T-1, K, U)``, cleaned controls
    ``(B, T-1, 2)``, control mask ``(B, T-1)``, the log prior ``(B, K, Nb, Ng)`` and, for a policy
    with a habit prior, its rows ``lp0 (B, T-1, 1, U)`` (``None`` without one)."""

    def __init__(self, policy, data: ControlData, config: FilterConfig):
        dtype, device = policy.controls.dtype, policy.controls.device
        states, controls = (t.to(dtype=dtype, device=device) for t in data.clean())
        goals = data.goals.to(dtype=dtype, device=device)
        q = policy.q
        step_goals = goals if data.per_step else goals[:, None]  # (B, T-1 or 1, K, 3)
        with torch.no_grad():
            z = states[:, :-1]  # (B, T-1, 4)
            nxt = q.next_states(z)  # (B, T-1, U, 4): once per (state, control)
            self.gf = to_goal_frame(nxt[:, :, None], step_goals[:, :, :, None, :])  # (B, T-1, K, U, 4)
            self.ttr = q.ttr_next(z[:, :, None, :], step_goals)  # (B, T-1, K, U)
            self.lp0 = None
            if policy.habit is not None:  # log p0(u | speed, previous control): one row per step, every hypothesis
                prev = data.previous_controls().to(dtype=dtype, device=device)
                self.lp0 = policy.habit_log_prior(z, prev)[:, :, None, :]  # (B, T-1, 1, U)
        self.controls = controls
        self.cmask = data.control_mask.to(device)
        self.per_step = data.per_step
        if data.per_step:
            _check_grid_of(data, config)
            self.log_prior = data.log_w.to(dtype=dtype, device=device)  # (B, T-1, K, Nb, Ng)
        else:
            self.log_prior = _hypothesis_prior(config, data.goal_mask.to(device), dtype, device)
        self.n = data.n_controls
        self.batch_size = data.batch_size


def _batch_log_lik(policy, residual, prep: _Prepared, idx, betas, gammas, omegas, accels, tol) -> torch.Tensor:
    """``(b,)`` window log marginal likelihoods of the windows ``idx``, differentiable in ``residual``."""
    gf, ttr = prep.gf[idx], prep.ttr[idx]
    b, Tm, K, U = ttr.shape
    r = residual(residual_features(gf, policy.q.controls)).to(ttr.dtype)  # (b, T-1, K, U)
    # (b, T-1, K, Nb, Ng, U): log_softmax(beta A_TTR [+ log p0]); then + beta r_phi, renormalized
    lp = policy.log_probs_from_ttr(ttr, betas, gammas, None if prep.lp0 is None else prep.lp0[idx])
    lp = torch.log_softmax(lp + betas[:, None, None] * r[..., None, None, :], -1)
    Nb, Ng = lp.shape[3:5]
    ll = control_log_likelihood(
        lp.reshape(b * Tm, K, Nb, Ng, U), prep.controls[idx].reshape(b * Tm, 2), omegas, accels, tol
    ).reshape(b, Tm, K, Nb, Ng)
    if prep.per_step:
        step_ll = torch.logsumexp((ll + prep.log_prior[idx]).reshape(b, Tm, -1), -1)  # (b, T-1)
        return torch.where(prep.cmask[idx], step_ll, torch.zeros_like(step_ll)).sum(1)
    ll = torch.where(prep.cmask[idx][:, :, None, None, None], ll, torch.zeros_like(ll)).sum(1)
    return torch.logsumexp((ll + prep.log_prior[idx]).reshape(b, -1), -1)


def _loss(policy, residual, prep, cfg, idx_all, chunk: int = 64) -> float:
    """Nats per control over all windows of ``prep`` (no gradient)."""
    tot = 0.0
    with torch.no_grad():
        for i0 in range(0, idx_all.numel(), chunk):
            tot += float(_batch_log_lik(policy, residual, prep, idx_all[i0 : i0 + chunk], *cfg).sum())
    return -tot / max(prep.n, 1)


def fit_residual(
    policy,
    train: ControlData,
    val: ControlData | None = None,
    config: FitConfig = FitConfig(),
    residual: torch.nn.Module | None = None,
    online_val: tuple | None = None,
    progress: bool = True,
) -> tuple[torch.nn.Module, dict]:
    """Fit ``r_phi`` by maximum likelihood of the observed controls (see the module docstring).

    Args:
        policy: the base :class:`~navintent_torch.model.policy.BoltzmannPolicy` (its ``q`` and its
            habit prior, if any, are used: ``P ∝ p0(u | c) exp(beta (A_TTR + r_phi))``, the context
            from the windows' :meth:`~navintent_torch.learn.windows.ControlData.previous_controls`;
            a :class:`ResidualPolicy`'s own residual is ignored).
        train: training windows with their goal candidates.
        val: validation windows for early stopping (``None``: the training loss is used,
            which cannot detect overfitting).
        config: :class:`FitConfig`.
        residual: the module to train (modified in place); default a fresh :class:`ResidualMLP`
            with ``config.hidden``, ``config.activation``, seeded by ``config.seed``, in the
            policy's dtype.
        online_val: optional validation tracks ``(states (B, T, 4), controls (B, T-1, 2), mask (B, T))``:
            then the early-stopping criterion is the online filter's predictive NLL of their
            controls with the residual in the filter (:func:`online_control_log_likelihood`,
            ``config.filter``, seed ``config.seed``), the number that matters when the residual
            is used, instead of the objective on ``val``.
        progress: tqdm bar over epochs with the training and validation losses.

    Returns:
        ``(residual, history)``: the residual with the best epoch's weights, and a dict with
        ``epoch``, ``train``, ``val``, ``val_online`` (nats per control, one entry per epoch,
        epoch 0 = before training = the TTR-only model; ``None`` where not computed),
        ``criterion``, ``best_epoch``, ``best_val``, ``best_train``, ``best_val_online``,
        ``stopped`` (``"early"`` or ``"epochs"``), ``seconds``, ``n_train`` / ``n_val`` (controls).
    """
    if not isinstance(train, ControlData) or (val is not None and not isinstance(val, ControlData)):
        raise TypeError("train and val must be ControlData")
    dtype, device = policy.controls.dtype, policy.controls.device
    if residual is None:
        residual = ResidualMLP(
            len(FEATURES), config.hidden, config.activation, seed=config.seed, dtype=dtype, device=device
        )
    fc = config.filter
    omegas, accels = control_grid(policy.controls)
    betas = torch.tensor(fc.betas, dtype=dtype, device=device)
    gammas = torch.tensor(fc.gammas, dtype=dtype, device=device)
    lcfg = (betas, gammas, omegas, accels, fc.control_tolerance)
    base = BoltzmannPolicy(policy.q, habit=policy.habit)
    t0 = time.perf_counter()
    p_train = _Prepared(base, train, fc)
    p_val = _Prepared(base, val, fc) if val is not None else None
    gen = torch.Generator().manual_seed(int(config.seed))
    all_tr = torch.arange(train.batch_size, device=device)
    all_va = torch.arange(val.batch_size, device=device) if val is not None else None
    opt = torch.optim.Adam(residual.parameters(), lr=config.lr, weight_decay=config.weight_decay)

    if online_val is not None:
        ov_s, ov_c, ov_m = online_val
        ov_m = ov_m.to(device)
        ov_n = int((ov_m[:, :-1] & ov_m[:, 1:]).sum())
        if ov_n == 0:
            raise ValueError("online_val has no control")
        ov_pol = ResidualPolicy(policy.q, residual, habit=policy.habit)

    def evaluate_losses():
        tr = _loss(base, residual, p_train, lcfg, all_tr)
        va = _loss(base, residual, p_val, lcfg, all_va) if p_val is not None else None
        on = None
        if online_val is not None:
            ll = online_control_log_likelihood(ov_pol, ov_s, ov_c, ov_m, fc, generator=int(config.seed))
            on = -float(ll.sum()) / ov_n
        return tr, va, on

    def criterion(tr, va, on):
        return on if on is not None else (va if va is not None else tr)

    tr0, va0, on0 = evaluate_losses()
    hist = {
        "epoch": [0],
        "train": [tr0],
        "val": [va0],
        "val_online": [on0],
        "n_train": p_train.n,
        "n_val": p_val.n if p_val is not None else 0,
        "criterion": "online" if online_val is not None else ("val" if val is not None else "train"),
    }
    best = criterion(tr0, va0, on0)
    best_epoch, best_state, since = 0, copy.deepcopy(residual.state_dict()), 0
    stopped = "epochs"
    epochs = range(1, config.epochs + 1)
    bar = None
    if progress:
        from ..utils.progress import progress_bar

        bar = progress_bar(epochs, desc="fit residual", unit="epoch")
        bar.set_postfix(
            train=f"{tr0:.4f}", val="-" if va0 is None else f"{va0:.4f}", online="-" if on0 is None else f"{on0:.4f}"
        )
        epochs = bar
    for ep in epochs:
        residual.train()
        perm = torch.randperm(train.batch_size, generator=gen).to(device)
        for i0 in range(0, perm.numel(), config.batch_size):
            idx = perm[i0 : i0 + config.batch_size]
            n = int(p_train.cmask[idx].sum())
            if n == 0:
                continue
            loss = -_batch_log_lik(base, residual, p_train, idx, *lcfg).sum() / n
            opt.zero_grad()
            loss.backward()
            opt.step()
        residual.eval()
        tr, va, on = evaluate_losses()
        hist["epoch"].append(ep)
        hist["train"].append(tr)
        hist["val"].append(va)
        hist["val_online"].append(on)
        crit = criterion(tr, va, on)
        if bar is not None:
            bar.set_postfix(
                train=f"{tr:.4f}",
                val="-" if va is None else f"{va:.4f}",
                online="-" if on is None else f"{on:.4f}",
                best=f"{best:.4f}",
            )
        if crit < best - config.min_delta:
            best, best_epoch, since = crit, ep, 0
            best_state = copy.deepcopy(residual.state_dict())
        else:
            since += 1
            if since >= config.patience:
                stopped = "early"
                break
    if bar is not None:
        bar.close()
    residual.load_state_dict(best_state)
    residual.eval()
    hist.update(
        best_epoch=best_epoch,
        best_val=hist["val"][best_epoch],
        best_train=hist["train"][best_epoch],
        best_val_online=hist["val_online"][best_epoch],
        stopped=stopped,
        seconds=time.perf_counter() - t0,
    )
    return residual, hist


def plot_loss_curves(history: dict, path: str | os.PathLike, title: str = "value residual fit") -> Path:
    """Training and validation loss (nats per control) against the epoch, saved to ``path``.

    Epoch 0 is the TTR-only model (dotted lines); the best epoch is marked; the online filter's
    validation NLL is drawn too when it was computed.
    """
    from ..utils.plotting import make_figure, save_figure

    fig, ax = make_figure(1, 1, figsize=(6, 4))
    ep = history["epoch"]
    ax.plot(ep, history["train"], "-", label="train")
    ax.axhline(history["train"][0], ls=":", color="C0", lw=1, label="train, TTR only")
    if history["val"] and history["val"][0] is not None:
        ax.plot(ep, history["val"], "-", label="validation")
        ax.axhline(history["val"][0], ls=":", color="C1", lw=1, label="validation, TTR only")
    on = history.get("val_online") or []
    if on and on[0] is not None:
        ax.plot(ep, on, "-", color="C2", label="validation, online filter")
        ax.axhline(on[0], ls=":", color="C2", lw=1, label="validation, online filter, TTR only")
    ax.axvline(history["best_epoch"], ls="--", color="gray", lw=1, label=f"best epoch {history['best_epoch']}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("NLL of the observed controls (nats / control)")
    ax.set_title(title)
    ax.legend(fontsize=7, framealpha=0.6)
    return save_figure(fig, path)


# -- fitting on tracks (the command's and the experiments' common part) ------------------------------
def _cut_episodes(tracks: list, episode: int, n_max: int | None, gen: torch.Generator) -> list:
    """Pieces of ``episode`` states of each track (the filter restarts at each), a seeded subsample of at
    most ``n_max`` in their order."""
    pieces = [
        t.slice(s0, s0 + episode, f"{t.name}#{s0}") for t in tracks for s0 in range(0, len(t) - episode + 1, episode)
    ]
    if n_max and len(pieces) > n_max:
        keep = torch.randperm(len(pieces), generator=gen)[:n_max].sort().values.tolist()
        pieces = [pieces[i] for i in keep]
    return pieces


def _fit_on_tracks(
    policy,
    fcfg: FilterConfig,
    fit_tracks: tuple,
    stop_tracks: list,
    window: int,
    goals: str,
    max_goals: int,
    episode: int | None,
    max_windows: int | None,
    nv_max: int | None,
    seed: int,
    cfg: FitConfig,
    progress: bool,
) -> tuple:
    """Windows of the fitting and validation tracks, and the fit. ``fit_tracks = (train, val)`` tracks
    (already cut into episodes where wanted), ``stop_tracks`` the smoothed training tracks whose
    hindsight stops are the candidates of ``goals="stops"``. Returns ``(residual, history, train
    windows, val windows, candidates per recording)``."""
    dtype = policy.controls.dtype
    n_cand = {}
    if goals == "stops":
        # goal candidates: hindsight stops of the smoothed *training* tracks, per recording
        per_rec: dict = {}
        for t in stop_tracks:
            per_rec.setdefault(t.recording, []).append(hindsight_stops(t.states, t.h))
        cands = {
            rec: pool_goals(torch.cat(lst), max_goals, seed).to(dtype)
            for rec, lst in per_rec.items()
            if sum(x.shape[0] for x in lst) > 0
        }
        missing = {t.recording for t in fit_tracks[1]} - set(cands)
        if missing:
            raise ValueError(f"recordings without training stops for their validation windows: {sorted(missing)}")
        tr = control_windows(fit_tracks[0], window, goals=cands).to(dtype)
        va = control_windows(fit_tracks[1], window, goals=cands).to(dtype)
        n_cand = {k: int(v.shape[0]) for k, v in cands.items()}
    else:
        tr = filter_windows(policy, fit_tracks[0], window, fcfg, seed)
        va = filter_windows(policy, fit_tracks[1], window, fcfg, seed)
    if max_windows and not episode:
        g = torch.Generator().manual_seed(seed)
        if tr.batch_size > max_windows:
            tr = tr.index(torch.randperm(tr.batch_size, generator=g)[:max_windows].sort().values)
        if nv_max and va.batch_size > nv_max:
            va = va.index(torch.randperm(va.batch_size, generator=g)[:nv_max].sort().values)
    # early stopping on the online filter's predictive NLL of the whole validation tracks
    from ..data import pad_tracks

    vs, vc, vm, _ = pad_tracks(fit_tracks[1])
    residual, hist = fit_residual(policy, tr, va, cfg, online_val=(vs.to(dtype), vc.to(dtype), vm), progress=progress)
    return residual, hist, tr, va, n_cand


def fit_residual_on_model(
    base,
    train_tracks: list,
    val_tracks: list,
    *,
    window: int = 20,
    episode: int | None = None,
    max_windows: int | None = None,
    max_val_windows: int | None = None,
    seed: int = 0,
    config: FitConfig = FitConfig(),
    progress: bool = True,
) -> tuple:
    """Fit a residual on top of a (fitted) human model and return the combined model.

    The residual is fitted with the base's policy parts: its ``QFunction`` (TTR table: goal family,
    preferred speed; step; controls), its habit prior (``P ∝ p0(u | c) exp(beta (A_TTR + r_phi))``)
    and its filter settings (``beta``/``gamma`` grids and priors, walk, re-draws, proposals):
    ``config.filter`` is replaced by ``base.config``. Goal hypotheses: the base filter's belief per
    step (:func:`~navintent_torch.learn.windows.filter_windows`, seed ``seed``); early stopping on
    the online filter's predictive NLL of ``val_tracks`` with the residual in it.

    Args:
        base: the base :class:`~navintent_torch.inference.human_model.HumanModel` (TTR policy, with
            or without a habit prior; e.g. :func:`~navintent_torch.learn.fit_model.fit_human_model`'s).
        train_tracks, val_tracks: :class:`~navintent_torch.data.Track` lists (the states the
            filter sees, e.g. the causal estimates) at the base's step; never a scored track.
        window: states per window (the windows only batch the steps).
        episode: cut the tracks into pieces of ``episode`` states, each filtered from its own start.
        max_windows, max_val_windows: subsample the training / validation pieces (with
            ``episode``) or windows (without), seeded by ``seed``.
        seed: the filter's seed, the subsample's, the initialisation's and the batch order's.
        config: the :class:`FitConfig` (its ``filter`` is ignored: the base's is used).
        progress: tqdm bar of the fit.

    Returns:
        ``(model, history)``: :func:`~navintent_torch.learn.residual_model.residual_model` of the base
        and the fitted residual (its ``info["residual_fit"]`` records the base's record, the
        data's sizes and the losses), and :func:`fit_residual`'s history.
    """
    from dataclasses import replace

    from ..data import common_step
    from .residual_model import base_model_record, residual_model

    rec = base_model_record(base)  # checks the base's type
    h = common_step(list(train_tracks) + list(val_tracks), "fit_residual_on_model")
    if abs(h - base.h) > 1e-9:
        raise ValueError(f"the tracks' step is {h} s, the base model's is {base.h} s")
    g = torch.Generator().manual_seed(int(seed))
    tr_t, va_t = list(train_tracks), list(val_tracks)
    if episode:
        tr_t, va_t = _cut_episodes(tr_t, episode, max_windows, g), _cut_episodes(va_t, episode, max_val_windows, g)
        if not tr_t or not va_t:
            raise ValueError(f"no track has {episode} states for the episodes")
    cfg = replace(config, filter=base.config, seed=int(seed))
    residual, hist, tr, va, _ = _fit_on_tracks(
        base.policy,
        base.config,
        (tr_t, va_t),
        [],
        window,
        "filter",
        1,
        episode,
        max_windows,
        max_val_windows,
        int(seed),
        cfg,
        progress,
    )
    info = {
        "base_model": rec,
        "n_train_windows": tr.batch_size,
        "n_val_windows": va.batch_size,
        "n_train_controls": tr.n_controls,
        "n_val_controls": va.n_controls,
        "episode": episode,
        "window": window,
        "seed": int(seed),
        "final_losses": {
            "train": hist["best_train"],
            "val": hist["best_val"],
            "train_base": hist["train"][0],
            "val_base": hist["val"][0],
            "val_online": hist["best_val_online"],
            "val_online_base": hist["val_online"][0],
            "best_epoch": hist["best_epoch"],
            "stopped": hist["stopped"],
            "unit": "nats per control",
        },
    }
    model = residual_model(base, residual)
    model.info["residual_fit"] = info
    return model, hist


# -- the command ---------------------------------------------------------------------------------
def fit_residual_command(
    dataset: str = "sfu-store-nav",
    data: str | None = None,
    out: str | None = None,
    split: float = 0.7,
    val_fraction: float = 0.2,
    holdout: str | None = None,
    seed: int = 0,
    epochs: int = 600,
    preset: str = "default",
    window: int = 25,
    hidden: tuple[int, ...] = (32, 32),
    lr: float = 3e-3,
    weight_decay: float = 1e-3,
    batch_size: int = 16,
    patience: int = 40,
    max_goals: int = 32,
    estimate: str = "causal",
    max_windows: int | None = None,
    goals: str = "filter",
    episode: int | None = None,
    progress: bool = True,
    table=None,
    force: bool = False,
    base_model=None,
    splits: bool = False,
) -> dict:
    """Fit a residual on real data and save it: the body of ``navintent fit-residual``.

    Data: ``sfu-store-nav``: the first ``split`` of each recording is the fitting data (the
    rest is never read); ``eth-ucy``: every scene file in ``data`` except ``holdout``. The
    last ``val_fraction`` of each fitting recording is the validation split (by time, like
    the train/test split). With ``splits`` (``eth-ucy`` only): the ``train/`` files of every
    scene but ``holdout`` (a scene name: eth, hotel, univ, zara1, ...) to fit and their ``val/``
    files to validate (:func:`~navintent_torch.data.eth_ucy.training_files`, the standard
    benchmark's split), no split by time. The windows hold the ``estimate`` (``"causal"``: the
    forward Kalman estimates the online filter sees; ``"smoothed"``) states and controls. Goal
    hypotheses (``goals``): ``"filter"`` (default): per step, the online filter's belief
    (seed ``seed``) along each track (:func:`filter_windows`), the distribution of goals the
    residual meets when it is used; ``"stops"``: a window mixture over the hindsight stops of the
    smoothed training tracks of each recording (validation windows use those of the training part).

    Base model (``base_model``, a :class:`~navintent_torch.inference.human_model.HumanModel` or the
    path of a ``fit-model`` file): ``None`` (the thesis path, unchanged): the TTR-only policy on the
    ``preset`` table with the default filter settings. Otherwise the residual is fitted with the
    base's policy parts (its table, so ``preset`` is not used; its habit prior; its filter
    settings: grids, priors, walk, proposals) and the checkpoint records the base
    (:func:`~navintent_torch.learn.residual_model.base_model_record`: its fingerprint, table key and
    file checksum); :func:`~navintent_torch.learn.residual_model.load_residual_model` loads it on
    that base only.

    Early stopping, whatever the objective, is on the online filter's predictive NLL of the
    validation controls with the residual in the filter (``val_online``; ``val_online_ttr_only``
    without it: the base model's), the criterion that matters when the residual is used and one
    common to both objectives.

    ``episode``: cut the fitting tracks into pieces of ``episode`` states, each filtered from its
    own start (ETH/UCY: 20, the literature protocol's 8 observed + 12 predicted states);
    ``max_windows`` then subsamples pieces (training; proportionally fewer for validation).

    Writes ``out`` (the checkpoint; default ``results/fit_residual/residual-<dataset>.pt``, never a
    committed checkpoint: a file tracked by git is overwritten only with ``force``),
    ``<out stem>-loss.png`` (the curves) and returns a summary. Every argument and both output
    files are checked before any work.

    Raises:
        ValueError: a bad argument (the message names it), or an output that cannot be written.
        FileNotFoundError: no data at ``data``, or no base model file.
    """
    from ..utils.outputs import check_output_file
    from ..utils.validation import check_fraction, check_int, check_seed

    split = check_fraction(split, "--split")
    val_fraction = check_fraction(val_fraction, "--val-fraction")
    check_seed(seed, "--seed")
    for name, v, lo in (
        ("--epochs", epochs, 1),
        ("--window", window, 2),
        ("--batch-size", batch_size, 1),
        ("--patience", patience, 1),
        ("--max-goals", max_goals, 1),
    ):
        check_int(v, name, lo)
    max_windows = check_int(max_windows, "--max-windows", 1, allow_none=True)
    episode = check_int(episode, "--episode", 2, allow_none=True)
    if episode is not None and episode < window:
        raise ValueError(
            f"--episode ({episode} states) must be at least --window ({window} states): every window "
            f"lies inside one episode"
        )
    if not hidden or any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in hidden):
        raise ValueError(f"--hidden must be positive layer widths, got {hidden!r}")
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"--lr must be a positive number, got {lr!r}")
    if not (isinstance(weight_decay, (int, float)) and math.isfinite(weight_decay) and weight_decay >= 0):
        raise ValueError(f"--weight-decay must be a number >= 0, got {weight_decay!r}")
    if splits and dataset != "eth-ucy":
        raise ValueError("--splits (the train/ and val/ files) is for --dataset eth-ucy only")
    if base_model is not None and not isinstance(base_model, (str, os.PathLike)):
        from ..inference.human_model import HumanModel

        if not isinstance(base_model, HumanModel):
            raise ValueError(f"--base-model must be a model file (or a HumanModel), got {type(base_model).__name__}")
    elif base_model is not None and not Path(base_model).is_file():
        raise FileNotFoundError(f"--base-model {base_model}: no such file (fit one with navintent fit-model)")
    if out is None:
        out = str(Path("results") / "fit_residual" / f"residual-{dataset}.pt")
    out = check_output_file(out, force=force, what="--out checkpoint")
    check_output_file(out.with_name(out.stem + "-loss.png"), force=force, what="the loss plot")
    from ..data import common_step, load_paired, split_tracks_by_time
    from ..model.ttr import PRESETS, load_or_build

    if estimate not in ("causal", "smoothed"):
        raise ValueError(f"estimate must be 'causal' or 'smoothed', got {estimate!r}")
    if goals not in ("filter", "stops"):
        raise ValueError(f"goals must be 'filter' or 'stops', got {goals!r}")
    if dataset not in ("sfu-store-nav", "eth-ucy"):
        raise ValueError(f"unknown dataset {dataset!r}; choose sfu-store-nav or eth-ucy")
    root = Path(data) if data else default_data_dir() / ("sfu_store_nav" if dataset == "sfu-store-nav" else "eth_ucy")
    if not root.exists():
        raise FileNotFoundError(f"{dataset} data not found at {root}; pass --data (see shared/data/README.md)")
    split_info: dict = {"val_fraction": val_fraction, "estimate": estimate, "window": window, "goals": goals}

    def load_files(files):
        o_all, t_all = [], []
        for f in files:
            o, t = load_paired(dataset, f)
            o_all += o.tracks
            t_all += t.tracks
        return o_all, t_all

    if splits:
        from ..data.eth_ucy import training_files

        if not root.is_dir():
            raise ValueError(f"--splits needs the ETH/UCY folder (with train/ and val/), got the file {root}")
        tr_files, va_files = training_files(root, holdout)
        o_tr, t_tr = load_files(tr_files)
        o_va, t_va = load_files(va_files)
        split_info.update(
            kind="leave-one-scene-out, train/ and val/ files",
            holdout=holdout,
            train_files=[f"train/{p.name}" for p in tr_files],
            val_files=[f"val/{p.name}" for p in va_files],
            source=str(root),
        )
        split_info.pop("val_fraction")
    else:
        if dataset == "sfu-store-nav":
            obs, truth = load_paired(dataset, root)
            o_fit, _ = split_tracks_by_time(obs.tracks, split)
            t_fit, _ = split_tracks_by_time(truth.tracks, split)
            split_info.update(kind="time", fit_fraction=split, source=str(root))
        else:
            files = sorted(p for p in root.iterdir() if p.suffix == ".txt" and p.is_file()) if root.is_dir() else [root]
            if holdout:
                if not any(p.stem == holdout for p in files):
                    raise ValueError(f"no scene {holdout!r} in {root} (scenes: {[p.stem for p in files]})")
                files = [p for p in files if p.stem != holdout]
            o_fit, t_fit = load_files(files)
            split_info.update(
                kind="leave-one-scene-out", holdout=holdout, scenes=[p.stem for p in files], source=str(root)
            )
        o_tr, o_va = split_tracks_by_time(o_fit, 1 - val_fraction)
        t_tr, t_va = split_tracks_by_time(t_fit, 1 - val_fraction)
    if not o_tr or not o_va:
        raise ValueError("the fitting data is too short for a validation split")
    fit_tracks = (o_tr, o_va) if estimate == "causal" else (t_tr, t_va)
    if splits:
        nv_max = max_windows
    else:
        nv_max = max(1, int(max_windows * val_fraction / (1 - val_fraction))) if max_windows else None
    if episode:
        # the filter restarts at each piece, as in the literature protocol; subsample pieces first
        g = torch.Generator().manual_seed(seed)
        fit_tracks = (
            _cut_episodes(fit_tracks[0], episode, max_windows, g),
            _cut_episodes(fit_tracks[1], episode, nv_max, g),
        )
        if not fit_tracks[0] or not fit_tracks[1]:
            raise ValueError(f"no track has {episode} states for the episodes")
        split_info.update(episode=episode)
    h = common_step(fit_tracks[0] + fit_tracks[1], "fit-residual")  # the model's step is the data's
    base, base_rec = None, None
    if base_model is not None:
        from .residual_model import base_model_record, load_base_model

        base, base_path = load_base_model(base_model, table=table, progress=progress)
        base_rec = base_model_record(base, base_path)
        if abs(base.h - h) > 1e-9:
            raise ValueError(f"--base-model {base_path or base.name}: the model's step is {base.h} s, the data's {h} s")
        policy, fcfg = base.policy, base.config
        table = policy.q.table
    else:
        if table is None:
            table = load_or_build(PRESETS[preset], progress=progress)
        policy = BoltzmannPolicy(QFunction(table, h=h))
        fcfg = FilterConfig()
    cfg = FitConfig(
        hidden=tuple(hidden),
        lr=lr,
        weight_decay=weight_decay,
        epochs=epochs,
        batch_size=batch_size,
        patience=patience,
        seed=seed,
        filter=fcfg,
    )
    residual, hist, tr, va, n_cand = _fit_on_tracks(
        policy, fcfg, fit_tracks, t_tr, window, goals, max_goals, episode, max_windows, nv_max, seed, cfg, progress
    )
    on_base, on_res = hist["val_online"][0], hist["best_val_online"]
    out = Path(out)
    split_info.update(
        n_train_windows=tr.batch_size,
        n_val_windows=va.batch_size,
        n_train_controls=tr.n_controls,
        n_val_controls=va.n_controls,
        goal_candidates=n_cand,
    )
    fit = asdict(cfg)
    fit["filter"] = asdict(cfg.filter)
    meta = {
        "dataset": dataset,
        "split": split_info,
        "seed": seed,
        "fit": fit,
        "final_losses": {
            "train": hist["best_train"],
            "val": hist["best_val"],
            "train_ttr_only": hist["train"][0],
            "val_ttr_only": hist["val"][0],
            "val_online": on_res,
            "val_online_ttr_only": on_base,
            "best_epoch": hist["best_epoch"],
            "stopped": hist["stopped"],
            "unit": "nats per control",
        },
        "history": {k: hist[k] for k in ("epoch", "train", "val", "val_online")},
        "preset": preset if base is None else None,
        "base": "thesis" if base is None else f"model {base.name!r} ({base_rec['fingerprint'][:12]})",
        "created": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    save_residual(out, residual, table, h, policy.controls, meta, base_model=base_rec)
    title = f"value residual on {dataset}" + ("" if base is None else f" (on model {base.name})")
    fig = plot_loss_curves(hist, out.with_name(out.stem + "-loss.png"), title=title)
    return {
        "path": str(out),
        "bytes": out.stat().st_size,
        "loss_plot": str(fig),
        "table_key": table.settings.key(),
        "base_model": None
        if base_rec is None
        else {k: base_rec[k] for k in ("name", "fingerprint", "file", "file_sha256")},
        **meta["final_losses"],
        "epochs_run": hist["epoch"][-1],
        "seconds": round(hist["seconds"], 1),
        "split": split_info,
    }
