"""The common set-up of the experiments that look at one leave-one-scene-out fold's *validation*
windows (``habit_persistence.py``, ``standing_people.py``): the fold's test scene is never read.

:func:`fold_validation` fits the benchmark's quick model on the other scenes' ``train/`` files
and takes evenly spread windows of their ``val/`` files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

DEFAULT_DATA = str(Path(__file__).resolve().parents[2] / "shared" / "data" / "eth_ucy")


def fold_arguments(ap, windows: int | None = None) -> None:
    """Add the fold experiments' common options to the parser ``ap``: ``--data`` (the ETH/UCY
    folder), ``--fold`` (the held-out scene) and, where ``windows`` is given, ``--windows`` with
    that default."""
    ap.add_argument("--data", default=DEFAULT_DATA, help="the ETH/UCY folder")
    ap.add_argument("--fold", default="hotel", help="the held-out scene whose fold's training scenes are used")
    if windows is not None:
        ap.add_argument("--windows", type=int, default=windows)


def fold_plan(data: str, fold: str):
    """The :class:`~navintent_torch.evaluation.benchmark.protocol.ScenePlan` of the held-out scene
    ``fold`` in the ETH/UCY folder ``data`` (exits with a message where it is absent)."""
    from navintent_torch.evaluation.benchmark.protocol import plan_scenes

    plans, _ = plan_scenes(data, [fold])
    if not plans:
        raise SystemExit(f"scene {fold} not found in {data}")
    return plans[0]


@dataclass
class Fold:
    """One fold's validation set-up.

    Attributes:
        plan: the fold's :class:`~navintent_torch.evaluation.benchmark.protocol.ScenePlan`.
        protocol: the benchmark protocol (8 observed, 12 predicted, 0.4 s).
        train: the ``train/`` files of the other scenes (what the model is fitted on).
        windows: the validation windows (``observed (C, 8, 2)``, ``xy (C, 20, 2)`` m, ``seeds (C,)``).
        model: the quick fit (:data:`~navintent_torch.workflows.fit_model.QUICK_FIT`) on ``train``.
        obs, truth: ``(C, 8, 2)`` observed and ``(C, 12, 2)`` true future positions (m), float64.
    """

    plan: object
    protocol: object
    train: list
    windows: object
    model: object
    obs: torch.Tensor
    truth: torch.Tensor


def fold_validation(data: str, fold: str, n_windows: int) -> Fold:
    """The fold of the held-out scene ``fold`` (eth, hotel, univ, zara1, ...) in the ETH/UCY folder
    ``data``: at most ``n_windows`` evenly spread validation windows and the quick fit."""
    from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol, make_windows
    from navintent_torch.workflows.benchmark import scene_model
    from navintent_torch.workflows.fit_model import QUICK_FIT

    if n_windows < 1:
        raise SystemExit(f"--windows must be at least 1, got {n_windows}")
    plan, proto = fold_plan(data, fold), BenchmarkProtocol()
    train = [p for p in plan.train_files if p.parent.name == "train"]
    val = [p for p in plan.train_files if p.parent.name == "val"]
    w = make_windows(val, "val", proto, 0)
    w = w.index(torch.linspace(0, len(w) - 1, min(n_windows, len(w))).long())
    model = scene_model("fit", plan, h=proto.annotation_step, progress=False, fit_overrides=QUICK_FIT)
    return Fold(plan, proto, train, w, model, w.observed.double(), w.xy[:, proto.n_obs :].double())
