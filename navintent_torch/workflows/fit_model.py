"""The body of ``navintent fit-model``: load training tracks, fit a human model, save it.

* ``sfu-store-nav``: the first ``split`` of the recording (default 70 %) is the training data;
* ``eth-ucy``: the ``train/`` and ``val/`` splits of every scene but ``--holdout`` (leave one scene
  out; the training-only files included), cut into pieces of 20 states (8 observed + 12 predicted)
  as the standard protocol scores them.

The observed states are the loaders' causal estimates (what a model sees online), the truth the
smoothed tracks. The model is written with :func:`~navintent_torch.learn.fit_model.save_human_model`
and a JSON summary of every choice beside it (``<out>.json``).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from ..data import load_paired, split_tracks_by_time
from ..data.eth_ucy import training_files
from ..learn.fit_model import FitModelConfig, fit_human_model, save_human_model
from ..model.ttr import PRESETS
from ..utils.paths import default_data_dir

__all__ = ["fit_model_command", "fit_config", "training_tracks", "QUICK_FIT"]

QUICK_FIT = dict(
    habit_speed_edges=((),),
    pseudo_counts=(1.0,),
    habit_persistences=(1.0, 0.5),
    targets=("pose", "position"),
    v_maxes=(2.2,),
    motion_fractions=(0.0, 0.7),
    beta_grids=((0.1, 10.0), (0.0, 1.0)),
    walks=(((0.2, 0.2, 0.1), 0.8),),
    em_iterations=2,
    noise_scales=(0.25, 0.5, 1.0, 2.0),
    control_jitters=((0.0, 0.0),),
    tail_fractions=(0.0, 0.05, 0.1, 0.2),
    max_pieces=150,
    spread_particles=100,
)
"""A smaller search for ``--quick`` (minutes instead of tens of minutes)."""


def training_tracks(dataset: str, data: str | None, holdout: str | None = None, split: float = 0.7):
    """``(observed, truth, val_observed, val_truth, info)`` training tracks of a data set (see the
    module docstring); ``val_*`` is ``None`` where the validation split is taken by time."""
    if dataset not in ("sfu-store-nav", "eth-ucy"):
        raise ValueError(f"unknown dataset {dataset!r}; choose sfu-store-nav or eth-ucy")
    root = Path(data) if data else default_data_dir() / ("sfu_store_nav" if dataset == "sfu-store-nav" else "eth_ucy")
    if not root.exists():
        raise FileNotFoundError(f"{dataset} data not found at {root}; pass --data (see shared/data/README.md)")
    if dataset == "sfu-store-nav":
        if not 0 < split < 1:
            raise ValueError(f"--split must lie in (0, 1), got {split}")
        obs, truth = load_paired(dataset, root)
        o_fit, _ = split_tracks_by_time(obs.tracks, split)
        t_fit, _ = split_tracks_by_time(truth.tracks, split)
        return o_fit, t_fit, None, None, {"kind": "time split", "fit_fraction": split, "source": str(root)}
    if not root.is_dir():
        raise ValueError(f"eth-ucy fitting needs the data folder with train/ and val/ splits, got the file {root}")
    train, val = training_files(root, holdout)
    out = []
    for files in (train, val):
        o_all, t_all = [], []
        for f in files:
            o, t = load_paired(dataset, f)
            o_all += o.tracks
            t_all += t.tracks
        out += [o_all, t_all]
    info = {
        "kind": "leave one scene out",
        "holdout": holdout,
        "train_files": [p.name for p in train],
        "val_files": [p.name for p in val],
        "source": str(root),
    }
    return out[0], out[1], out[2], out[3], info


def fit_config(
    dataset: str, preset: str = "default", seed: int = 0, quick: bool = False, overrides: dict | None = None
) -> FitModelConfig:
    """The :class:`~navintent_torch.learn.fit_model.FitModelConfig` of ``fit-model``: the whole
    search (or :data:`QUICK_FIT`'s with ``quick``), the ETH/UCY protocol's pieces for ``eth-ucy``,
    then ``overrides`` (``{field: value}``, JSON lists taken as tuples) over it.

    Raises:
        ValueError: an override that is not a field of the config, or a value it refuses (the
            message names it).
    """
    cfg = FitModelConfig(preset=preset, seed=seed)
    if dataset == "eth-ucy":
        cfg = replace(cfg, episode=20, observed=8)
    if quick:
        cfg = replace(cfg, **QUICK_FIT)
    if overrides is not None:
        try:
            cfg = cfg.with_overrides(overrides)
        except ValueError as e:
            raise ValueError(f"--fit-overrides: {e}") from None
    return cfg


def fit_model_command(
    dataset: str,
    data: str | None = None,
    out: str = "results/model.pt",
    holdout: str | None = None,
    split: float = 0.7,
    preset: str = "default",
    seed: int = 0,
    quick: bool = False,
    force: bool = False,
    progress: bool = True,
    overrides: dict | None = None,
) -> dict:
    """Fit a human model on a data set's training tracks and save it to ``out`` (see the module docstring).

    ``overrides``: :class:`~navintent_torch.learn.fit_model.FitModelConfig` fields over the search
    (:func:`fit_config`), checked before any work.

    Returns a summary dict (also written to ``<out>.json``)."""
    from ..utils.outputs import check_output_file
    from ..utils.validation import check_fraction, check_seed

    out_path = Path(out)
    summary_path = out_path.with_suffix(out_path.suffix + ".json")
    for p in (out_path, summary_path):  # before any work
        if p.exists() and p.is_dir():
            raise IsADirectoryError(f"{p} is a folder, not a file")
        if p.exists() and not force:
            raise FileExistsError(f"{p} exists; pass --force to replace it")
        check_output_file(p, force=force, what="--out file")  # not under a file, writable, not tracked by git
    check_fraction(split, "--split")
    check_seed(seed, "--seed")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    cfg = fit_config(dataset, preset, seed, quick, overrides)
    obs, truth, v_obs, v_truth, info = training_tracks(dataset, data, holdout, split)
    model = fit_human_model(
        obs,
        truth,
        val_observed=v_obs,
        val_truth=v_truth,
        config=cfg,
        progress=progress,
        log=print if progress else None,
    )
    model.info["data"] = dict(info, dataset=dataset)
    save_human_model(out_path, model)
    summary = {
        "out": str(out_path),
        "data": model.info["data"],
        "chosen": model.info["fit"]["chosen"],
        "validation": model.info["fit"]["validation"],
        "seconds": model.info["fit"]["seconds"],
        "model": model.describe(),
    }
    summary_path.write_text(json.dumps(summary, indent=2, default=str))
    return summary
