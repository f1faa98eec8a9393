"""A fit's choices checked on a training place it has not seen: a nested check inside one
leave-one-scene-out fold that reads none of the fold's scored files (README, "Choosing with a place
held out").

    python experiments/place_holdout.py --fold hotel [--windows 600] [--arms pf,balanced]
        [--fit-overrides JSON] [--out FILE]

For the leave-one-scene-out fold of ``--fold`` (its *test* scene is never read), each training
place ``q`` (eth, hotel, univ, zara: :data:`~navintent_torch.workflows.benchmark.PLACES`) in turn
plays the unseen scene: the benchmark's quick model is fitted on the fold's other training places'
``train/`` and ``val/`` files, by each of ``--arms`` (as the benchmark does by default, and with
``balance``), and each forecasts ``--windows`` evenly spread windows of ``q``'s ``val/`` files (the benchmark's
seeds, samples and scores). Constant velocity, its spread fitted on the same training windows,
is scored beside them. Per inner place and on the average over the inner places: ADE, FDE, NLL
at 4.8 s and coverage90 of each, and the PF's ADE/FDE with a polar median for its point (the
median distance from the last observed position and the median bearing, instead of the geometric
median).

``--arms`` picks the fits (``pf``: the default draw, ``balanced``: ``balance``);
``--fit-overrides`` a JSON object of
:class:`~navintent_torch.learn.fit_model.FitModelConfig` fields laid over the quick search (to
check a candidate change of the search, say ``'{"control_jitters": [[0, 0], [0.3, 0.2]]}'``; the
previous version's search is ``'{"coverage_se_factor": 0, "control_jitters": [[0, 0], [0.3, 0.2]]}'``).
A training place whose removal leaves fewer than two places is skipped and listed under
``skipped``. The ``val/`` files of the ETH/UCY release are parts of their scenes' whole files, so
a place held out here is part of *another* fold's test scene: a choice made on the pooled result
of every fold has seen those windows (README says which choices were made so).

Prints JSON (and writes it to ``--out`` where given; an existing file is refused).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def main(argv=None) -> int:
    from fold_validation import fold_arguments, fold_plan

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fold_arguments(ap, windows=600)
    ap.add_argument("--arms", default="pf,balanced", help="comma-separated fits: pf (default draw), balanced")
    ap.add_argument("--fit-overrides", default="{}", help="JSON FitModelConfig fields over the quick search")
    ap.add_argument("--out", default=None, help="also write the JSON here (must not exist)")
    args = ap.parse_args(argv)
    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    if not arms or any(a not in ARMS for a in arms) or len(set(arms)) != len(arms):
        raise SystemExit(f"--arms must name some of {sorted(ARMS)}, each once, got {args.arms!r}")
    try:
        overrides = json.loads(args.fit_overrides)
    except json.JSONDecodeError as e:
        raise SystemExit(f"--fit-overrides is not JSON: {e}") from None
    if not isinstance(overrides, dict):
        raise SystemExit("--fit-overrides must be a JSON object")
    overrides = {k: _tuples(v) for k, v in overrides.items()}
    if args.windows < 1:
        raise SystemExit(f"--windows must be at least 1, got {args.windows}")
    if args.out and Path(args.out).exists():
        raise SystemExit(f"{args.out} exists; not overwritten")
    if args.out and not Path(args.out).resolve().parent.is_dir():
        raise SystemExit(f"the folder of {args.out} does not exist")

    from navintent_torch.learn.fit_model import FitModelConfig
    from navintent_torch.workflows.fit_model import QUICK_FIT

    fit_overrides = {**QUICK_FIT, **overrides}
    try:  # the fields scene_model lays the overrides over, checked before any work
        FitModelConfig(**{**dict(episode=20, observed=8, seed=0, max_pieces=800), **fit_overrides})
    except (TypeError, ValueError) as e:
        raise SystemExit(f"--fit-overrides: {e}") from None

    from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol, ScenePlan, make_windows
    from navintent_torch.evaluation.benchmark.runner import (
        BenchmarkConfig,
        _scores,
        cv_forecast,
        fit_cv_spread,
        pf_forecast,
    )
    from navintent_torch.workflows.benchmark import place_of, scene_model

    plan, proto, S = fold_plan(args.data, args.fold), BenchmarkProtocol(), BenchmarkConfig()
    places = sorted({place_of(p.name) for p in plan.train_files})
    out = {
        "fold": args.fold,
        "training places": places,
        "windows per place": args.windows,
        "arms": arms,
        "fit overrides": overrides,
        "inner": {},
        "skipped": {},
    }
    t0 = time.perf_counter()
    for q in places:
        rest = tuple(p for p in plan.train_files if place_of(p.name) != q)
        if len({place_of(p.name) for p in rest}) < 2:
            out["skipped"][q] = "fewer than two training places without it"
            continue
        scored = [p for p in plan.train_files if place_of(p.name) == q and p.parent.name == "val"]
        w = make_windows(scored, "val", proto, 0)
        w = w.index(torch.linspace(0, len(w) - 1, min(args.windows, len(w))).long())
        obs, truth = w.observed.double(), w.xy[:, proto.n_obs :].double()
        inner = ScenePlan(scene=f"{args.fold}-without-{q}", test_files=(), train_files=rest)
        train_w = make_windows([p for p in rest if p.parent.name == "train"], "train", proto, 0)
        cv_point, cv_samples = cv_forecast(obs, w.seeds, fit_cv_spread(train_w, proto), proto, S.n_samples)
        row = {"windows": len(w), "cv": _summary(_scores(cv_point, cv_samples, truth, w.seeds, S))}
        for arm in arms:
            name, balance = ARMS[arm]
            model = scene_model(
                "fit", inner, h=proto.annotation_step, progress=False, fit_overrides=fit_overrides, balance=balance
            )
            point, samples = pf_forecast(obs.float(), w.seeds, model, proto, S)
            row[name] = _summary(_scores(point, samples, truth, w.seeds, S))
            polar = _polar_median(samples.double(), obs[:, -1])
            err = torch.linalg.vector_norm(polar - truth, dim=-1)
            row[name]["ade polar median"], row[name]["fde polar median"] = float(err.mean()), float(err[:, -1].mean())
            row[name]["chosen"] = model.info["fit"]["chosen"]
        out["inner"][q] = row
        print(f"[place_holdout] fold {args.fold}, unseen {q}: done at {time.perf_counter() - t0:.0f} s", flush=True)
    keys = ("ade", "fde", "nll@4.8s", "coverage90")
    out["average over inner places"] = (
        {
            m: {k: sum(r[m][k] for r in out["inner"].values()) / len(out["inner"]) for k in keys}
            for m in [ARMS[a][0] for a in arms] + ["cv"]
        }
        if out["inner"]
        else {}
    )
    out["seconds"] = time.perf_counter() - t0
    text = json.dumps(out, indent=1, default=str)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


ARMS = {"pf": ("pf", False), "balanced": ("pf balanced", True)}
"""The fits ``--arms`` names: the result's key and :func:`~navintent_torch.workflows.benchmark.scene_model`'s
``balance``."""


def _tuples(v):
    """JSON lists as the tuples :class:`~navintent_torch.learn.fit_model.FitModelConfig` holds."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def _polar_median(samples: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """``(C, K, 2)``: per window and step, the median distance from ``origin`` (``(C, 2)`` m) and the
    median bearing about the samples' mean bearing, of ``samples`` ``(C, S, K, 2)`` (m)."""
    d = samples - origin[:, None, None]
    ref = torch.atan2(d[..., 1].mean(1), d[..., 0].mean(1))  # (C, K)
    dev = torch.remainder(torch.atan2(d[..., 1], d[..., 0]) - ref[:, None] + torch.pi, 2 * torch.pi) - torch.pi
    r = torch.linalg.vector_norm(d, dim=-1).median(1).values
    ang = ref + dev.median(1).values
    return origin[:, None] + r[..., None] * torch.stack([torch.cos(ang), torch.sin(ang)], -1)


def _summary(sc: dict) -> dict:
    return {
        "ade": float(sc["ade"].mean()),
        "fde": float(sc["fde"].mean()),
        "nll@4.8s": float(sc["nll_final"].mean()),
        "coverage90": float(sc["coverage90"].mean()),
    }


if __name__ == "__main__":
    raise SystemExit(main())
