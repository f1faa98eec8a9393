"""The diagnostic behind the habit's quantile speed bins (README, "What did not help": "Speed bins at
the training speeds' quartiles").

    python experiments/sfu_displacement.py [--model checkpoints/model-sfu.pt] [--seed 0]

Runs ``navintent evaluate`` on SFU-Store-Nav as README's 3-seed rows do (fit on the first 70 %,
score the *scored* 30 % at every step, ``--goal-seed train``; methods pf, waca, cv), and reads
each scored prediction at the longest horizon (4.8 s) off the harness as it scores it: the point
forecast's displacement from the current position (m) against the true displacement, their
correlation, the point's component along the true displacement, and both by the current speed.
Since it reads the scored part, nothing may be chosen from it; it says how the methods differ.

Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SPEED_BINS = ((0.0, 0.1), (0.1, 0.3), (0.3, 0.6), (0.6, float("inf")))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "sfu_store_nav"))
    ap.add_argument("--model", default=str(ROOT / "checkpoints" / "model-sfu.pt"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not Path(args.data).exists():
        raise SystemExit(f"SFU-Store-Nav data not found at {args.data} (see shared/data/README.md)")
    if not Path(args.model).is_file():
        raise SystemExit(f"--model {args.model} does not exist")

    import navintent_torch.evaluation.harness as harness
    from navintent_torch.workflows.evaluate import evaluate_command

    kinds = {"ParticlePrediction": "pf", "GridPrediction": "waca", "GaussianPrediction": "cv"}
    seen: dict = {m: [] for m in kinds.values()}
    score = harness._score

    def recording(acc, preds, truth, t, valid_at, hsteps, config, gen, point="mean"):
        k = max(hsteps.values())
        if k in preds and t + k < truth.shape[1]:
            ok = valid_at[k]
            seen[kinds[type(preds[k]).__name__]].append(
                (preds[k].point_xy(point)[ok], truth[ok, t + k, :2], truth[ok, t, :2], truth[ok, t, 3])
            )
        return score(acc, preds, truth, t, valid_at, hsteps, config, gen, point)

    harness._score = recording  # read what is scored, score as before
    try:
        with tempfile.TemporaryDirectory() as out:
            evaluate_command(
                dataset="sfu-store-nav",
                data=args.data,
                split=0.7,
                goal_seed="train",
                methods="pf,waca,cv",
                model=args.model,
                out=out,
                stride=1,
                seed=args.seed,
                progress=False,
            )
    finally:
        harness._score = score

    report = {"model": args.model, "seed": args.seed, "horizon_s": 4.8}
    for m, rows in seen.items():
        point, true, origin, speed = (torch.cat([r[i] for r in rows]) for i in range(4))
        d_pred = (point - origin).norm(dim=-1)
        d_true = (true - origin).norm(dim=-1)
        unit = (true - origin) / d_true[:, None].clamp(min=1e-6)
        r = {
            "n": int(point.shape[0]),
            "fde": float((point - true).norm(dim=-1).mean()),
            "mean_predicted_displacement": float(d_pred.mean()),
            "mean_true_displacement": float(d_true.mean()),
            "displacement_correlation": float(torch.corrcoef(torch.stack([d_pred, d_true]))[0, 1]),
            "mean_along_true_direction": float(((point - origin) * unit).sum(-1).mean()),
            "by_speed": {},
        }
        for lo, hi in SPEED_BINS:
            sel = (speed >= lo) & (speed < hi)
            if bool(sel.any()):
                r["by_speed"][f"{lo}-{hi} m/s"] = {
                    "n": int(sel.sum()),
                    "fde": float((point - true).norm(dim=-1)[sel].mean()),
                    "mean_predicted_displacement": float(d_pred[sel].mean()),
                    "mean_true_displacement": float(d_true[sel].mean()),
                }
        report[m] = r
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
