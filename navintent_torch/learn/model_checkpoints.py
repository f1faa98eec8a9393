"""Checkpoints of a fitted human model: :func:`save_human_model` / :func:`load_human_model`.

A :class:`~navintent_torch.inference.human_model.HumanModel` on the TTR policy (with or without a
habit prior) is written with its table's settings and key, step, controls, habit prior, filter and
forecast settings, name and info (``HumanModel.info["fit"]``: every choice of
:func:`~navintent_torch.learn.fit_model.fit_human_model` and its score), with a checksum over all
of it (:func:`~navintent_torch.utils.checkpoints.write_versioned`). Loading refuses a file whose
content was changed, non-finite numbers, another format (:data:`MODEL_FORMAT`) or version
(:data:`MODEL_VERSION`), or a table that differs from the one the model was fitted with.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, fields
from pathlib import Path

import torch

from ..inference.filter import FilterConfig
from ..inference.human_model import ForecastConfig, HumanModel
from ..inference.moves import MoveConfig
from ..inference.noise_bank import NoiseBankConfig
from ..inference.proposals import ProposalConfig
from ..model.habit import HabitConfig, HabitPrior
from ..model.policy import BoltzmannPolicy
from ..model.ttr import TTRTable, load_or_build
from ..model.ttr_solver import TTRConfig
from ..model.value import QFunction
from ..utils.checkpoints import CheckpointError, read_versioned, write_versioned

__all__ = ["save_human_model", "load_human_model", "MODEL_FORMAT", "MODEL_VERSION"]

MODEL_FORMAT = "navintent-human-model"
MODEL_VERSION = 1


# JSON-able metadata (also the fitting records of fit_model), non-finite floats as strings
def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float):
        return x if math.isfinite(x) else str(x)
    if isinstance(x, (int, str, bool)) or x is None:
        return x
    if isinstance(x, torch.Tensor):
        return x.tolist()
    return str(x)


def _config_dict(cfg) -> dict:
    return _jsonable(asdict(cfg))


def _tuples(x):
    """JSON lists as tuples, and the strings ``_jsonable`` wrote for non-finite floats as floats, at any depth."""
    if isinstance(x, list):
        return tuple(_tuples(v) for v in x)
    if isinstance(x, str) and x in ("inf", "-inf", "nan"):
        return float(x)
    return x


def _from_dict(cls, d: dict):
    kw = {}
    names = {f.name for f in fields(cls)}
    for k, v in d.items():
        if k not in names:
            raise CheckpointError(f"unknown {cls.__name__} field {k!r}")
        kw[k] = _tuples(v)
    if cls is FilterConfig and isinstance(kw.get("proposals"), dict):
        kw["proposals"] = _from_dict(ProposalConfig, kw["proposals"])
    if cls is FilterConfig and isinstance(kw.get("moves"), dict):
        kw["moves"] = _from_dict(MoveConfig, kw["moves"])
    if cls is ForecastConfig and isinstance(kw.get("noise_bank"), dict):  # absent in older files: the default
        kw["noise_bank"] = _from_dict(NoiseBankConfig, kw["noise_bank"])
    return cls(**kw)


def save_human_model(path: str | os.PathLike, model: HumanModel) -> Path:
    """Write ``model`` (its table's settings and key, step, controls, habit prior, filter and
    forecast settings, name and info) with a checksum over all of it
    (:func:`~navintent_torch.utils.checkpoints.write_versioned`); atomic replace."""
    pol = model.policy
    if type(pol) is not BoltzmannPolicy:
        raise TypeError(
            f"save_human_model saves models on the TTR policy (with or without a habit prior), got {type(pol).__name__}"
        )
    table = pol.q.table
    habit = None
    if pol.habit is not None:
        habit = {
            "settings": _config_dict(pol.habit.settings),  # the chain: the prior mixes it by its persistence
            "log_table": pol.habit.chain_log_table.detach().cpu().double(),
        }
    payload = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "name": model.name,
        "table": {"key": table.settings.key(), "settings": table.settings.to_dict()},
        "h": float(model.h),
        "controls": pol.controls.detach().cpu().double(),
        "habit": habit,
        "filter": _config_dict(model.config),
        "forecast": _config_dict(model.forecast),
        "info": _jsonable(model.info),
    }
    return write_versioned(path, payload)


def load_human_model(path: str | os.PathLike, table: TTRTable | None = None, progress: bool = True) -> HumanModel:
    """Read a model written by :func:`save_human_model`.

    Args:
        path: the file.
        table: the TTR table to use; it must have the saved settings' key. ``None`` loads (or
            builds) the table of the saved settings.
        progress: progress bar of a table build.

    Raises:
        CheckpointError: not such a file, another version, a changed content (checksum), non-finite
            numbers, or a table of other settings.
        FileNotFoundError: no file at ``path``.
    """
    payload = read_versioned(
        path,
        MODEL_FORMAT,
        MODEL_VERSION,
        CheckpointError,
        "human model file",
        remedy="refit it with navintent fit-model",
        checksum=True,
        finite=True,
    )
    try:
        settings = TTRConfig.from_dict(payload["table"]["settings"])
        if settings.key() != payload["table"]["key"]:
            raise CheckpointError(f"{path}: the stored table settings do not give the stored key")
        if table is None:
            table = load_or_build(settings, progress=progress)
        elif table.settings.key() != payload["table"]["key"]:
            raise CheckpointError(
                f"{path} was fitted with TTR table {payload['table']['key']}, the table given is {table.settings.key()}"
            )
        controls = payload["controls"]
        if not isinstance(controls, torch.Tensor) or not bool(torch.isfinite(controls).all()):
            raise CheckpointError(f"{path}: the control set is not a finite tensor")
        dtype = table.values.dtype
        habit = None
        if payload["habit"] is not None:
            lt = payload["habit"]["log_table"]
            if not isinstance(lt, torch.Tensor) or not bool(torch.isfinite(lt).all()):
                raise CheckpointError(f"{path}: the habit prior is not a finite tensor")
            hs = _from_dict(HabitConfig, payload["habit"]["settings"])
            habit = HabitPrior(lt.to(dtype), controls.to(dtype), hs)
        pol = BoltzmannPolicy(QFunction(table, controls.to(dtype), h=float(payload["h"])), habit=habit)
        fc = _from_dict(FilterConfig, payload["filter"])
        fo = _from_dict(ForecastConfig, payload["forecast"])
        return HumanModel(pol, fc, fo, name=str(payload["name"]), info=payload.get("info") or {})
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: cannot rebuild the model: {exc}") from exc
