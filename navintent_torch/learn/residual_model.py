"""A value residual on top of a fitted human model: the base's identity, the combined model, loading.

A residual is fitted with the policy parts of one human model (its TTR table, i.e. its goal
family and preferred speed, its habit prior ``p0(u | c)``, its filter settings: ``beta`` and
``gamma`` grids and priors, walk, re-draws, proposals); see
:func:`~navintent_torch.learn.fit.fit_residual_on_model`. It is only meaningful on that model, so
its checkpoint records which one (:func:`base_model_record`) and loading refuses any other
(:func:`load_residual_model`).

Identity of a base model (:func:`model_fingerprint`): the SHA-256
(:func:`~navintent_torch.utils.checkpoints.payload_checksum`) of the parts the residual was
fitted with: the TTR table's settings key, the step ``h``, the control set, the habit prior
(its settings, without a persistence of 1 so that records from before the persistence still
match, and its unmixed chain table, of which the prior's table is a function) and the filter's
settings. Tensors are rounded to float32 before
hashing, so a model and its saved-and-loaded copy (the habit table is saved in float64 and
loaded in the table's dtype) have the same fingerprint whether the model runs in float32 or
float64. The forecast settings are *not* part of it: the residual does not depend on them, and
the combined model takes the base's (:func:`residual_model`). A model without a habit prior on
the thesis's table and settings has a fingerprint too, but a residual fitted by the thesis path
(``ResidualPolicy`` on the bare TTR policy, the checkpoints in ``checkpoints/``) records no
base and loads only through :meth:`ResidualPolicy.from_checkpoint
<navintent_torch.learn.residual.ResidualPolicy.from_checkpoint>`, as before.

The combined model (:func:`residual_model`): a :class:`~navintent_torch.inference.human_model.HumanModel`
with the base's filter and forecast settings and the policy replaced by a
:class:`~navintent_torch.learn.residual.ResidualPolicy` on the base's ``QFunction`` with the base's
habit prior: ``P(u | z, c; g, beta, gamma) ∝ p0(u | c) exp(beta (A_TTR + r_phi))``. With a zero
residual it is the base model (the same filter likelihoods and forecasts).
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import torch

from ..inference.human_model import HumanModel
from ..model.policy import BoltzmannPolicy
from ..utils.checkpoints import CheckpointError, payload_checksum
from .model_checkpoints import MODEL_FORMAT, MODEL_VERSION, _jsonable, load_human_model
from .residual import ResidualMLP, ResidualPolicy, load_residual

__all__ = [
    "model_fingerprint",
    "base_model_record",
    "residual_model",
    "load_residual_model",
    "load_base_model",
    "BASE_RECORD_KEYS",
]

BASE_RECORD_KEYS = ("fingerprint", "name", "table_key", "h", "habit", "filter", "forecast", "file", "file_sha256")
"""The entries of a checkpoint's ``base_model`` record (:func:`base_model_record`)."""


def _f32(t: torch.Tensor) -> torch.Tensor:
    return t.detach().cpu().to(torch.float32).to(torch.float64).contiguous()


def _base_policy(model: HumanModel) -> BoltzmannPolicy:
    if not isinstance(model, HumanModel):
        raise TypeError(f"the base must be a HumanModel, got {type(model).__name__}")
    pol = model.policy
    if type(pol) is not BoltzmannPolicy:
        raise TypeError(
            f"a residual is fitted on a model with the TTR policy (with or without a habit prior); "
            f"this model's policy is a {type(pol).__name__}"
        )
    return pol


def _parts(model: HumanModel) -> dict:
    pol = _base_policy(model)
    habit = None
    if pol.habit is not None:
        # the chain and the settings (the mixed table is a function of them, and rounds differently
        # in float32); a persistence of 1 is left out, so fingerprints from before it stay valid
        hs = asdict(pol.habit.settings)
        if hs.get("persistence") == 1.0:
            del hs["persistence"]
        habit = {"settings": _jsonable(hs), "log_table": _f32(pol.habit.chain_log_table)}
    return {
        "table_key": pol.q.table.settings.key(),
        "h": float(pol.q.h),
        "controls": _f32(pol.controls),
        "habit": habit,
        "filter": _jsonable(asdict(model.config)),
    }


def model_fingerprint(model: HumanModel) -> str:
    """SHA-256 (hex) of the parts of ``model`` a residual is fitted with (see the module docstring).

    Raises:
        TypeError: not a :class:`HumanModel`, or its policy is not the TTR :class:`BoltzmannPolicy`.
    """
    return payload_checksum({"kind": "navintent-residual-base", **_parts(model)})


def base_model_record(model: HumanModel, path: str | os.PathLike | None = None) -> dict:
    """What a residual checkpoint stores about its base (:data:`BASE_RECORD_KEYS`).

    Args:
        model: the base model.
        path: the model's file, where it was loaded from one (its stored checksum is recorded too).

    Returns:
        ``{"fingerprint", "name", "table_key", "h", "habit" (settings or None), "filter" (settings),
        "forecast" (settings, for information), "file", "file_sha256"}`` (JSON-able).
    """
    parts = _parts(model)
    file_sha = None
    if path is not None:
        from ..utils.checkpoints import read_versioned

        p = read_versioned(
            path,
            MODEL_FORMAT,
            MODEL_VERSION,
            CheckpointError,
            "human model file",
            remedy="refit it with navintent fit-model",
            checksum=True,
        )
        file_sha = p.get("sha256")
    return {
        "fingerprint": model_fingerprint(model),
        "name": model.name,
        "table_key": parts["table_key"],
        "h": parts["h"],
        "habit": None if parts["habit"] is None else parts["habit"]["settings"],
        "filter": parts["filter"],
        "forecast": _jsonable(asdict(model.forecast)),
        "file": None if path is None else str(path),
        "file_sha256": file_sha,
    }


def residual_model(
    base: HumanModel, residual: torch.nn.Module | None = None, info: dict | None = None, name: str | None = None
) -> HumanModel:
    """``base`` with its policy replaced by a :class:`ResidualPolicy` on the same ``QFunction`` and habit prior.

    Args:
        base: the fitted model (TTR policy with or without a habit prior).
        residual: the residual network (default a fresh, zero :class:`ResidualMLP` in the base's dtype).
        info: the residual's metadata (a checkpoint's, kept as the policy's ``info`` and under
            the model's ``info["residual"]``).
        name: the model's name (default ``"<base name>+residual"``).

    Returns:
        A :class:`HumanModel` with ``base``'s filter and forecast settings.
    """
    pol = _base_policy(base)
    if residual is None:
        residual = ResidualMLP(dtype=pol.controls.dtype, device=pol.controls.device)
    rp = ResidualPolicy(pol.q, residual, info=info, habit=pol.habit)
    minfo = dict(base.info)
    minfo["base_model"] = {"name": base.name, "fingerprint": model_fingerprint(base)}
    if info:
        minfo["residual"] = {k: info[k] for k in ("path", "architecture", "sha256") if k in info}
    return HumanModel(rp, base.config, base.forecast, name=name or f"{base.name}+residual", info=_jsonable(minfo))


def load_base_model(spec, table=None, progress: bool = True) -> tuple[HumanModel, str | None]:
    """``(model, path)``: ``spec`` itself when it is a :class:`HumanModel` (path ``None``), else the
    model file at ``spec`` (:func:`~navintent_torch.learn.model_checkpoints.load_human_model`)."""
    if isinstance(spec, HumanModel):
        return spec, None
    path = Path(spec)
    if not path.is_file():
        raise FileNotFoundError(f"no base model file at {path} (fit one with navintent fit-model)")
    return load_human_model(path, table=table, progress=progress), str(path)


def load_residual_model(path: str | os.PathLike, base, table=None, progress: bool = True) -> HumanModel:
    """The combined model of a residual fitted on a base model, refusing any other base.

    Args:
        path: the residual checkpoint (written by ``fit-residual --base-model``).
        base: the base :class:`HumanModel`, or the path of its file.
        table: with a file ``base``: the TTR table to load it on (default its own settings').
        progress: progress bar of a table build.

    Returns:
        :func:`residual_model` of the base and the loaded residual.

    Raises:
        CheckpointError: everything :func:`~navintent_torch.learn.residual.load_residual`
            refuses (changed content, other table, step or controls, ...), a residual that records
            no base model (fitted on the thesis policy: load it with
            :meth:`ResidualPolicy.from_checkpoint`), or a base whose fingerprint is not the one
            recorded (the message names the parts that differ).
    """
    base, base_path = load_base_model(base, table=table, progress=progress)
    pol = _base_policy(base)
    residual, info = load_residual(path, pol.q.table, h=pol.q.h, controls=pol.controls)
    rec = info.get("base_model")
    if rec is None:
        raise CheckpointError(
            f"{path} was fitted on the thesis policy (it records no base model); it cannot be "
            f"used on the model {base.name!r}: load it with ResidualPolicy.from_checkpoint, or "
            f"fit one on this model (navintent fit-residual --base-model FILE)"
        )
    if not isinstance(rec, dict) or not isinstance(rec.get("fingerprint"), str):
        raise CheckpointError(f"{path} is corrupt: its base_model record has no fingerprint")
    fp = model_fingerprint(base)
    if rec["fingerprint"] != fp:
        now = base_model_record(base)
        differ = [k for k in ("table_key", "h", "habit", "filter") if rec.get(k) != now.get(k)]
        what = ", ".join(differ) if differ else "the habit prior's table or the control set"
        raise CheckpointError(
            f"{path} was fitted on the base model {rec.get('name')!r} (fingerprint "
            f"{rec['fingerprint'][:12]}, file {rec.get('file')}); the base given"
            f"{'' if base_path is None else ' (' + base_path + ')'} is another model "
            f"(fingerprint {fp[:12]}; differs in: {what}): fit a residual on this model"
        )
    residual = residual.to(device=pol.controls.device)
    return residual_model(base, residual, info=info)
