"""The bodies of the ``navintent evaluate`` command: loading the data to score and to fit on, and
running the harness (argument parsing in :mod:`navintent_torch.cli.evaluate`)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from ..evaluation.horizons import parse_horizons
from ..inference.filter import FilterConfig
from ..inference.human_model import ForecastConfig, HumanModel
from ..model.dynamics import DEFAULT_H
from ..utils.outputs import check_output_dir
from ..utils.paths import default_data_dir
from ..utils.validation import check_fraction, check_int, check_seed, parse_names

__all__ = ["default_data_dir", "load_eval_data", "evaluate_command"]


DATASETS = ("synthetic", "sfu-store-nav", "eth-ucy")

REPORT_FILES = ("results.json", "results.md", "*_vs_horizon.png", "heatmap_*.png")
"""What :func:`evaluate_command` writes into its output folder."""

HYGIENE_KEYS = (
    "samples",
    "ghosts_gated",
    "gate_resets",
    "gate_released",
    "dropped_short",
    "gaps_split",
    "duplicate_times",
    "clip_counts",
    "files_read",
    "files_skipped",
)
"""The loaders' counts that go into ``results.json`` (``data.hygiene``)."""


def _policy(preset: str, progress: bool, h: float = DEFAULT_H):
    from ..model.policy import BoltzmannPolicy
    from ..model.ttr import PRESETS, load_or_build
    from ..model.value import QFunction

    table = load_or_build(PRESETS[preset], progress=progress)
    return BoltzmannPolicy(QFunction(table, h=h))


def load_eval_data(
    dataset: str,
    data: str | None,
    train: str | None,
    split: float | None,
    policy,
    n: int,
    seed: int,
    progress: bool = True,
    max_tracks: int | None = None,
):
    """The tracks to score and the tracks to fit on, as :class:`~navintent_torch.evaluation.harness.EvalData`.

    * ``synthetic``: ``data``/``train`` are files written by ``navintent synth``; when absent,
      ``n`` trajectories are simulated (seed ``seed`` to score, ``seed + 1`` to fit).
    * ``sfu-store-nav`` / ``eth-ucy``: ``data`` is a file or a directory. Observed states are
      causal (forward Kalman filter) estimates and the truth is the RTS-smoothed track. With
      ``split`` in (0, 1) and no ``train``, the first ``split`` of each recording is the training
      data and the rest is scored. ``info["hygiene"]`` holds the loaders' counts (ghosts gated,
      segments dropped, gaps split, values clipped...) of the scored files (``"observed"`` and
      ``"truth"`` loads, before any split) and of ``train``.

    ``policy`` is the policy that simulates synthetic people, or a function ``h -> policy`` of
    the time step (s), called with the step of the data (:data:`~navintent_torch.model.dynamics.DEFAULT_H`
    for simulated people).

    Returns ``(data, train_or_None, info)``.

    Raises:
        ValueError: a ``split`` outside (0, 1), ``split`` with ``train``, ``split`` or a data path
            with simulated data, ``max_tracks < 1``.
        FileNotFoundError: ``data`` or ``train`` does not exist.
    """
    import torch

    if split is not None:
        split = check_fraction(split, "--split")
        if train:
            raise ValueError("give --train (data to fit on) or --split (fit on the start of each recording), not both")
        if dataset == "synthetic":
            raise ValueError("--split applies to recordings (sfu-store-nav, eth-ucy); synthetic data has --train")
    max_tracks = check_int(max_tracks, "--max-tracks", 1, allow_none=True)
    for what, path in (("--data", data), ("--train", train)):
        if path and not Path(path).exists():
            raise FileNotFoundError(f"{what} {path} does not exist")
    if callable(policy) and not isinstance(policy, torch.nn.Module):
        policy = policy(DEFAULT_H) if dataset == "synthetic" and not (data and train) else None
    from ..evaluation.harness import EvalData

    info = {}
    if dataset == "synthetic":
        from ..data.synthetic import load_synthetic, make_dataset

        b = load_synthetic(data) if data else make_dataset(n, seed, policy=policy, progress=progress)
        t = load_synthetic(train) if train else make_dataset(max(n // 2, 4), seed + 1, policy=policy, progress=progress)
        d, tr = EvalData.from_synthetic(b), EvalData.from_synthetic(t)
        info["source"] = data or f"simulated, seed {seed}"
        info["train"] = train or f"simulated, seed {seed + 1}"
    elif dataset in ("sfu-store-nav", "eth-ucy"):
        from ..data import load_dataset, load_paired, split_tracks_by_time

        if not data:
            sub = "sfu_store_nav" if dataset == "sfu-store-nav" else "eth_ucy"
            data = str(default_data_dir() / sub)
        if not Path(data).exists():
            raise FileNotFoundError(f"{dataset} data not found at {data}; pass --data (see shared/data/README.md)")
        obs, truth = load_paired(dataset, data)
        info.update(source=str(data), skipped=obs.skipped, stats=_plain(obs.stats))
        info["hygiene"] = {"observed": _hygiene(obs.stats), "truth": _hygiene(truth.stats)}
        o_tracks, t_tracks = obs.tracks, truth.tracks
        tr = None
        if train:
            tr_res = load_dataset(dataset, train)
            tr = EvalData.from_tracks(tr_res.tracks, dataset=dataset)
            info["train"] = str(train)
            info["hygiene"]["train"] = _hygiene(tr_res.stats)
        elif split is not None:
            o_fit, o_test = split_tracks_by_time(o_tracks, split)
            t_fit, t_test = split_tracks_by_time(t_tracks, split)
            o_tracks, t_tracks = o_test, t_test
            tr = EvalData.from_tracks(t_fit, dataset=dataset)
            info["train"] = f"first {split:.0%} of each recording"
        if max_tracks is not None:
            o_tracks, t_tracks = o_tracks[:max_tracks], t_tracks[:max_tracks]
        d = EvalData.from_tracks(o_tracks, t_tracks, dataset=dataset)
        d.stats = info["hygiene"]
    else:
        raise ValueError(f"unknown dataset {dataset!r}; choose from {DATASETS}")
    return d, tr, info


def _hygiene(stats: dict) -> dict:
    return _plain({k: stats[k] for k in HYGIENE_KEYS if k in stats})


def _plain(x):
    try:
        json.dumps(x)
        return x
    except TypeError:
        return json.loads(json.dumps(x, default=str))


def evaluate_command(
    dataset: str = "synthetic",
    data: str | None = None,
    train: str | None = None,
    methods: str = "pf,bf,waca,cv",
    horizons: str | None = None,
    out: str = "results/eval",
    split: float | None = None,
    protocol: str = "online",
    preset: str = "default",
    n: int = 40,
    seed: int = 0,
    stride: int = 5,
    warmup: int = 5,
    particles: int = 200,
    max_tracks: int | None = None,
    goal_seed: str = "rings",
    progress: bool = True,
    residual: str | None = None,
    model: str = "auto",
    quick_fit: bool = False,
    force: bool = False,
) -> dict:
    """Evaluate methods on a data set and write ``results.json``, ``results.md`` and figures to ``out``.

    ``horizons``: comma-separated seconds, each a whole number of the data's steps (else an error
    naming the nearest valid ones); None: the defaults for the data's step. ``split``: fit on the
    first ``split`` of each recording (in (0, 1); None: no split).

    ``model``: the human model of ``pf`` and ``bf``: ``"fit"`` (fitted on the training data by
    :func:`~navintent_torch.learn.fit_model.fit_human_model`; needs ``train`` or ``split``),
    ``"thesis"`` (the thesis's configuration), a file written by ``navintent fit-model``, or
    ``"auto"``: ``fit`` for real data with training data, else ``thesis``. ``quick_fit``: the smaller
    search of ``fit-model --quick``. The method ``pf-thesis`` adds the thesis's model beside it.

    ``residual``: a checkpoint of ``navintent fit-residual``; adds the method ``pf+residual``
    (the thesis's filter and PF with the learned value residual) when it is listed in ``methods``.
    ``force``: allow overwriting files tracked by git in ``out``. Every argument and the output
    folder are checked before any work.

    Raises:
        ValueError: a bad argument (the message names it), or an output folder that cannot be written.
        FileNotFoundError: a data, training or residual path that does not exist.
    """
    from ..evaluation.harness import METHODS, EvalConfig, evaluate, literature_windows
    from ..evaluation.report import write_report

    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; choose from {DATASETS}")
    if protocol not in ("online", "literature"):
        raise ValueError("protocol must be 'online' or 'literature'")
    method_list = parse_names(methods, "--methods", METHODS + ("pf-thesis",) + (("pf+residual",) if residual else ()))
    if "pf+residual" in method_list and not residual:
        raise ValueError("method pf+residual needs --residual CHECKPOINT")
    hs = parse_horizons(horizons)
    seed = check_seed(seed, "--seed")
    for name, v, lo in (("--n", n, 1), ("--stride", stride, 1), ("--warmup", warmup, 0), ("--particles", particles, 1)):
        check_int(v, name, lo)
    if goal_seed not in ("rings", "train"):
        raise ValueError(f"--goal-seed must be 'rings' or 'train', got {goal_seed!r}")
    if residual and not Path(residual).is_file():
        raise FileNotFoundError(f"--residual {residual} does not exist")
    if model not in ("auto", "fit", "thesis") and not Path(model).is_file():
        raise FileNotFoundError(f"--model {model} does not exist (and is not fit, thesis or auto)")
    check_output_dir(out, force=force, what="--out folder", writes=REPORT_FILES)
    policies = {}

    def policy_for(h: float):  # the model's step is the data's (0.2 s SFU/synthetic, 0.4 s ETH/UCY)
        key = round(h, 9)
        if key not in policies:
            policies[key] = _policy(preset, progress, h=h)
        return policies[key]

    d, tr, info = load_eval_data(dataset, data, train, split, policy_for, n, seed, progress, max_tracks)
    if hs is not None:  # the horizons against the data's step, before the table is built
        from ..evaluation.horizons import horizon_steps

        horizon_steps(hs, d.h)
    policy = policy_for(d.h)
    human = _resolve_model(
        model, dataset, data, train, split, d.h, policy, preset, seed, particles, quick_fit, progress
    )
    extra = {}
    thesis = HumanModel(policy, FilterConfig(), ForecastConfig(n_particles=particles), name="thesis")
    if "pf-thesis" in method_list:
        extra["pf-thesis"] = thesis
    if residual:
        from ..learn.residual import ResidualPolicy

        extra["pf+residual"] = ResidualPolicy.from_checkpoint(residual, policy.q)
    cfg = dict(
        horizons=hs,
        methods=method_list,
        warmup=warmup,
        stride=stride,
        n_particles=particles,
        seed=seed,
        goal_seed=goal_seed,
    )
    if protocol == "literature":
        d = literature_windows(d, 8, 12, stride=stride)
        if max_tracks:
            d = d.index(slice(0, max_tracks))
        cfg.update(warmup=7, stride=10_000, horizons=hs or tuple(round(d.h * k, 6) for k in range(1, 13)))
    config = EvalConfig(**cfg)
    res = evaluate(d, human, config, train=tr, progress=progress, heatmap_dir=out, extra_policies=extra)
    if residual:
        res["residual"] = {"path": str(residual)}
    res["data"] = info
    res["protocol"] = protocol
    res["table"] = {"preset": preset, "key": policy.q.table.settings.key()}
    res["model"] = human.describe()
    return write_report(res, out)


def _resolve_model(
    model: str,
    dataset: str,
    data,
    train,
    split,
    h: float,
    policy,
    preset: str,
    seed: int,
    particles: int,
    quick: bool,
    progress: bool,
) -> HumanModel:
    """The :class:`HumanModel` named by ``model`` (see :func:`evaluate_command`)."""
    real = dataset in ("sfu-store-nav", "eth-ucy")
    has_train = bool(train) or (bool(split) and 0 < split < 1)
    if model == "auto":
        model = "fit" if (real and has_train) else "thesis"
    if model == "thesis":
        return HumanModel(policy, FilterConfig(), ForecastConfig(n_particles=particles), name="thesis")
    if model == "fit":
        if not real:
            raise ValueError("--model fit needs real training data (sfu-store-nav or eth-ucy with --train or --split)")
        if not has_train:
            raise ValueError("--model fit needs training data: pass --train DATA or --split FRACTION")
        from ..data import load_paired, split_tracks_by_time
        from ..learn.fit_model import FitModelConfig, fit_human_model
        from .fit_model import QUICK_FIT

        if train:
            obs, truth = load_paired(dataset, train)
            o_fit, t_fit = obs.tracks, truth.tracks
        else:
            obs, truth = load_paired(dataset, data or str(default_data_dir() / dataset.replace("-", "_")))
            o_fit, _ = split_tracks_by_time(obs.tracks, split)
            t_fit, _ = split_tracks_by_time(truth.tracks, split)
        cfg = FitModelConfig(preset=preset, seed=seed)
        if dataset == "eth-ucy":
            cfg = replace(cfg, episode=20, observed=8)
        if quick:
            cfg = replace(cfg, **QUICK_FIT)
        fitted = fit_human_model(
            o_fit, t_fit, table=policy.q.table, config=cfg, progress=progress, log=print if progress else None
        )
        fitted.forecast = replace(fitted.forecast, n_particles=particles)
        return fitted
    from ..learn.fit_model import load_human_model

    if not Path(model).is_file():
        raise FileNotFoundError(
            f"--model must be fit, thesis or a model file from navintent fit-model; {model} does not exist"
        )
    loaded = load_human_model(model, progress=progress)
    if abs(loaded.h - h) > 1e-9:
        raise ValueError(f"the model {model} has step h = {loaded.h} s, the data {h} s")
    return loaded
