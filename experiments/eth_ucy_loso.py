"""NON-STANDARD "seen scene" experiment on ETH/UCY: NOT the published benchmark protocol.

For the standard ETH/UCY benchmark (Social-GAN / Trajectron++ test sets, every window, errors
against the raw annotations, best-of-20 and KDE-NLL) use ``navintent benchmark``
(navintent_torch/evaluation/benchmark). This script differs from it on purpose, so its figures
cannot be set beside a published table: it scores a few windows of each scene's *validation*
split against the *smoothed* track, with WA-CA's goals and our goal candidates fitted on the
*same scene's* training split (the scene is "seen"), and it scores every method online.

8 observed steps, 12 predicted, h = 0.4 s.

    python experiments/eth_ucy_loso.py --data ../shared/data/eth_ucy --out results/eth_ucy \
        [--scenes biwi_eth,biwi_hotel,...] [--max-windows 100] [--window-stride 10] [--preset default]

For each scene (a file directly in --data): CV is fitted on the other scenes' tracks; WA-CA's
known goal set and speed (and our goal candidates, with --goal-seed train) must be in the scene's
own frame, so they are fitted on the scene's training split (`train/<scene>_train.txt`, the
earlier frames), and the scene's validation split (`val/<scene>_val.txt`, later frames) is scored
(`--score whole` scores the whole scene file and fits goals on the other scenes instead). Writes one results folder per scene
(results.json, results.md, figures) and a summary table (summary.md, summary.json) over scenes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description="NON-STANDARD seen-scene ETH/UCY experiment (not the benchmark: see navintent benchmark)"
    )
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "eth_ucy"))
    ap.add_argument("--out", default="results/eth_ucy")
    ap.add_argument("--scenes", default=None, help="comma-separated scene file stems (default: all)")
    ap.add_argument("--methods", default="pf,bf,waca,cv")
    ap.add_argument("--max-windows", type=int, default=100, help="windows scored per scene (evenly spread)")
    ap.add_argument("--window-stride", type=int, default=10, help="steps between window starts")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--particles", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--goal-seed", default="train", choices=["rings", "train"])
    ap.add_argument("--score", default="val", choices=["val", "whole"])
    args = ap.parse_args(argv)

    from navintent_torch.data import load_dataset, load_paired
    from navintent_torch.evaluation.harness import EvalConfig, EvalData, evaluate, literature_windows
    from navintent_torch.evaluation.report import write_report
    from navintent_torch.workflows.evaluate import _policy

    root = Path(args.data)
    if not root.is_dir():
        raise SystemExit(f"ETH/UCY data not found at {root} (see shared/data/README.md)")
    files = sorted(p for p in root.iterdir() if p.suffix == ".txt" and p.is_file())
    if args.scenes:
        want = set(args.scenes.split(","))
        test_files = [p for p in files if p.stem in want]
    else:
        test_files = files
    policy = _policy(args.preset, True, h=0.4)
    horizons = tuple(round(0.4 * k, 6) for k in range(1, 13))
    cfg = EvalConfig(
        horizons=horizons,
        methods=tuple(args.methods.split(",")),
        warmup=7,
        stride=10_000,
        n_particles=args.particles,
        seed=args.seed,
        goal_seed=args.goal_seed,
    )
    summary = {}
    for test in test_files:
        print(f"== {test.stem}: fit on {len(files) - 1} other scenes", flush=True)
        scored = root / "val" / f"{test.stem}_val.txt" if args.score == "val" else test
        obs, truth = load_paired("eth-ucy", scored)
        goal_tr = None
        if args.score == "val":
            goal_tr = EvalData.from_tracks(
                load_dataset("eth-ucy", root / "train" / f"{test.stem}_train.txt").tracks, dataset="eth-ucy/goals"
            )
        train_tracks = []
        for other in files:
            if other != test:
                train_tracks += load_dataset("eth-ucy", other).tracks
        d = literature_windows(
            EvalData.from_tracks(obs.tracks, truth.tracks, dataset=f"eth-ucy/{test.stem}"),
            8,
            12,
            stride=args.window_stride,
        )
        if d.batch_size > args.max_windows:
            idx = torch.linspace(0, d.batch_size - 1, args.max_windows).round().long()
            d = d.index(idx)
        tr = EvalData.from_tracks(train_tracks, dataset="eth-ucy/train")
        res = evaluate(
            d, policy, cfg, train=tr, progress=True, heatmap_dir=Path(args.out) / test.stem, goal_train=goal_tr
        )
        res["protocol"] = "literature (8 observed, 12 predicted)"
        res["data"] = {
            "scored": str(scored),
            "train_scenes": [p.stem for p in files if p != test],
            "goal_data": None if goal_tr is None else f"train/{test.stem}_train.txt",
            "skipped": obs.skipped,
        }
        res = write_report(res, Path(args.out) / test.stem)
        summary[test.stem] = {
            m: {
                "ade": r["ade"]["4.8"],
                "fde": r["fde"]["4.8"],
                "nll_4.8": r["nll"]["4.8"],
                "coverage90_4.8": r["coverage90"]["4.8"],
                "nll_1.2": r["nll"]["1.2"],
                "n": r["n"]["4.8"],
            }
            for m, r in res["methods"].items()
        }
        print(json.dumps(summary[test.stem], indent=1), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    methods = list(next(iter(summary.values())).keys()) if summary else []
    lines = [
        "| scene | "
        + " | ".join(f"{m} ADE/FDE (m)" for m in methods)
        + " | "
        + " | ".join(f"{m} NLL@4.8s" for m in methods)
        + " | "
        + " | ".join(f"{m} cov90@4.8s" for m in methods)
        + " |",
        "|---|" + "---|" * (3 * len(methods)),
    ]

    def f(v):
        return "—" if v is None else f"{v:.2f}"

    for scene, r in summary.items():
        lines.append(
            f"| {scene} | "
            + " | ".join(f"{f(r[m]['ade'])}/{f(r[m]['fde'])}" for m in methods)
            + " | "
            + " | ".join(f(r[m]["nll_4.8"]) for m in methods)
            + " | "
            + " | ".join(f(r[m]["coverage90_4.8"]) for m in methods)
            + " |"
        )
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
