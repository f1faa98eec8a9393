"""Constant velocity from the last step against constant velocity from the noise bank, on the
``val/`` windows of each training place of one leave-one-scene-out fold (the fold's test scene is
never read; README, "The noise bank").

    python experiments/noise_bank_cv.py --fold hotel [--data DIR] [--out FILE]

For each training place (eth, hotel, univ, zara) of the fold: every window of its ``val/`` files,
ADE/FDE of the standard line (velocity of the last two observed positions) and of the noise
bank's line (:mod:`navintent_torch.inference.noise_bank`, its default uniform prior over 6 x 6
noise hypotheses, nothing fitted), and the bank with a prior fitted by EM on the fold's ``train/``
windows pooled (``fitted prior``: what a prior learned from the training data, mostly univ's
people, does). Per place, windows are split by their last step's speed (standing < 0.1 m/s, slow
0.1-0.3, walking above), and the bank's mean posterior position noise is given. Prints JSON
(written to ``--out`` too where given; an existing file is refused).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

SPEED_CLASSES = ((0.0, 0.1, "standing"), (0.1, 0.3, "slow"), (0.3, math.inf, "walking"))


def _bank_line(obs: torch.Tensor, settings, step: float, n_pred: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(line (C, K, 2) m, mean posterior position noise (C,) m)`` of the bank with ``settings``."""
    from navintent_torch.evaluation.benchmark.runner import _line
    from navintent_torch.inference.noise_bank import noise_bank_posterior

    est = noise_bank_posterior(obs, step, settings)
    p, v = est.mean_state()
    _, sr = settings.grid()
    return _line(p, v, n_pred, step)[0], (est.log_post.exp() * sr).sum(-1)


def _fitted_prior(obs: torch.Tensor, settings, step: float, iterations: int = 50):
    """The bank's prior fitted by EM (the mixture weights) on the windows ``obs``."""
    from dataclasses import replace

    from navintent_torch.inference.noise_bank import noise_bank_posterior

    ll = noise_bank_posterior(obs, step, settings).log_evidence
    w = torch.full((ll.shape[1],), 1.0 / ll.shape[1], dtype=torch.float64)
    for _ in range(iterations):
        w = torch.softmax(ll + w.log(), -1).mean(0)
    return replace(settings, log_prior=tuple(float(x) for x in w.clamp_min(1e-300).log()))


def main(argv=None) -> int:
    from fold_validation import fold_arguments, fold_plan

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fold_arguments(ap)
    ap.add_argument("--out", default=None, help="also write the JSON here (must not exist)")
    args = ap.parse_args(argv)
    if args.out and Path(args.out).exists():
        raise SystemExit(f"{args.out} exists; not overwritten")
    if args.out and not Path(args.out).resolve().parent.is_dir():
        raise SystemExit(f"the folder of {args.out} does not exist")

    from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol, make_windows
    from navintent_torch.evaluation.benchmark.runner import _line
    from navintent_torch.inference.noise_bank import DEFAULT_NOISE_BANK
    from navintent_torch.workflows.benchmark import place_of

    plan, proto = fold_plan(args.data, args.fold), BenchmarkProtocol()
    step, n_pred = proto.annotation_step, proto.n_pred
    train = make_windows([p for p in plan.train_files if p.parent.name == "train"], "train", proto, 0)
    fitted = _fitted_prior(train.observed.double(), DEFAULT_NOISE_BANK, step)
    out = {"fold": args.fold, "train windows (fitted prior)": len(train), "places": {}}
    for q in sorted({place_of(p.name) for p in plan.train_files}):
        files = [p for p in plan.train_files if place_of(p.name) == q and p.parent.name == "val"]
        if not files:
            continue
        w = make_windows(files, "val", proto, 0)
        obs, truth = w.observed.double(), w.xy[:, proto.n_obs :].double()
        v = (obs[:, -1] - obs[:, -2]) / step
        lines = {"cv": _line(obs[:, -1], v, n_pred, step)[0]}
        lines["cv-bank"], r_post = _bank_line(obs, DEFAULT_NOISE_BANK, step, n_pred)
        lines["cv-bank, fitted prior"], _ = _bank_line(obs, fitted, step, n_pred)
        speed = v.norm(dim=-1)
        row = {"windows": len(w), "bank's mean position noise (m)": float(r_post.mean())}
        for name, line in lines.items():
            err = (line - truth).norm(dim=-1)
            row[name] = {"ade": float(err.mean()), "fde": float(err[:, -1].mean())}
            for lo, hi, label in SPEED_CLASSES:
                m = (speed >= lo) & (speed < hi)
                row[name][f"ade {label} ({int(m.sum())})"] = float(err[m].mean()) if m.any() else None
        out["places"][q] = row
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
