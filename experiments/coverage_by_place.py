"""A diagnostic of the benchmark's per-scene coverage (README, "The noise bank's process noise"):
it reads the *test* scenes, so nothing may be chosen from it.

    python experiments/coverage_by_place.py --part cv [--data DIR] [--out FILE]
    python experiments/coverage_by_place.py --part pf --scene hotel [--max-windows N] [--data DIR] [--out FILE]

``--part cv``: for each test scene (eth, hotel, univ, zara1), the constant-velocity line from the
noise bank's mean over the 8 observed positions, and the coverage at 4.8 s of two isotropic Gaussian
spreads around it, each with one factor fitted on the fold's ``train/`` windows (the 90 % quantile
of the squared error over the variance): a fixed variance, and the bank's own Kalman predictive
variance at 4.8 s (the mixture over its hypotheses: position-velocity covariance carried 4.8 s
ahead plus each hypothesis's white acceleration, ``sigma_a^2 t^3 / 3`` per axis). Also the median
over windows of the bank's posterior mean acceleration noise, on the test scene and on the fold's
training windows.

``--part pf``: the fold's quick fit (as ``navintent benchmark --model fit --quick-fit`` fits it),
the test scene's windows (at most ``--max-windows``, evenly spread) scored with the benchmark's
quick settings, and the PF's coverage90 at 4.8 s, FDE and NLL @4.8 s by the bank's speed
(bins 0-0.3, 0.3-0.8, 0.8-1.3, 1.3-1.8, above; m/s).

Prints JSON (written to ``--out`` too where given; an existing file is refused).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

SCENES = ("eth", "hotel", "univ", "zara1")
SPEED_BINS = ((0.0, 0.3), (0.3, 0.8), (0.8, 1.3), (1.3, 1.8), (1.8, math.inf))
HORIZON = 4.8
CHI2_90 = -2.0 * math.log(0.1)  # the 90 % quantile of a 2-D isotropic Gaussian's squared radius / variance


def _bank_features(w, step: float):
    """Per window: ``(squared error at 4.8 s of the bank's line (m^2), its predictive variance per
    axis there (m^2), mean posterior acceleration noise (m/s^2 per sqrt(s)), speed (m/s))``."""
    from navintent_torch.inference.noise_bank import noise_bank_posterior

    est = noise_bank_posterior(w.observed, step)
    wgt = est.log_post.exp()  # (W, H)
    T = HORIZON
    P = est.cov
    var_j = P[..., 0, 0] + 2 * T * P[..., 0, 1] + T * T * P[..., 1, 1] + est.accel_std**2 * T**3 / 3
    mean_j = est.mean[..., 0] + T * est.mean[..., 1]  # (W, H, 2)
    mean = (wgt[..., None] * mean_j).sum(1)
    var = (wgt * (var_j + ((mean_j - mean[:, None]) ** 2).sum(-1) / 2)).sum(1)
    err2 = ((mean - w.future[:, -1].double()) ** 2).sum(-1)
    speed = torch.linalg.vector_norm((wgt[..., None] * est.mean[..., 1]).sum(1), dim=-1)
    return err2, var, (wgt * est.accel_std).sum(1), speed


def part_cv(data: Path) -> dict:
    from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol, make_windows, plan_scenes

    step = BenchmarkProtocol().annotation_step
    plans, _ = plan_scenes(data, list(SCENES))
    out = {}
    for p in plans:
        train = make_windows([f for f in p.train_files if f.parent.name == "train"], "train")
        test = make_windows(list(p.test_files), p.scene)
        e2, var, acc, _ = _bank_features(train, step)
        te2, tvar, tacc, _ = _bank_features(test, step)
        fixed = float(torch.quantile(e2, 0.9))  # the squared radius covering 90 % of the training windows
        factor = float(torch.quantile(e2 / var, 0.9))
        out[p.scene] = {
            "windows": len(test),
            "coverage90 fixed spread": float((te2 <= fixed).double().mean()),
            "coverage90 bank predictive spread": float((te2 <= factor * tvar).double().mean()),
            "median accel noise, test scene": float(tacc.median()),
            "median accel noise, training windows": float(acc.median()),
        }
    return out


def part_pf(data: Path, scene: str, max_windows: int | None) -> dict:
    from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol, make_windows, plan_scenes
    from navintent_torch.evaluation.benchmark.runner import SceneContext, score_chunk
    from navintent_torch.workflows.benchmark import QUICK_SETTINGS, scene_model
    from navintent_torch.workflows.fit_model import QUICK_FIT

    proto = BenchmarkProtocol()
    plans, _ = plan_scenes(data, [scene])
    if not plans:
        raise SystemExit(f"scene {scene} not found in {data}")
    p = plans[0]
    model = scene_model("fit", p, fit_overrides=dict(QUICK_FIT), progress=False)
    w = make_windows(list(p.test_files), p.scene)
    if max_windows is not None and len(w) > max_windows:
        w = w.index(torch.linspace(0, len(w) - 1, max_windows).long())
    ctx = SceneContext(p.scene, proto, QUICK_SETTINGS, ("pf",), model=model)
    parts = [score_chunk(w.xy[i : i + 128], w.seeds[i : i + 128], ctx)["methods"]["pf"] for i in range(0, len(w), 128)]
    cov = torch.cat([torch.as_tensor(r["coverage90"]) for r in parts])
    fde = torch.cat([torch.as_tensor(r["fde"]) for r in parts])
    nll = torch.cat([torch.as_tensor(r["nll_final"]) for r in parts])
    _, _, _, speed = _bank_features(w, proto.annotation_step)
    bins = []
    for lo, hi in SPEED_BINS:
        k = (speed >= lo) & (speed < hi)
        if int(k.sum()):
            bins.append(
                {
                    "speed m/s": [lo, hi],
                    "windows": int(k.sum()),
                    "coverage90": float(cov[k].mean()),
                    "fde": float(fde[k].mean()),
                    "nll@4.8s": float(nll[k].mean()),
                }
            )
    return {
        scene: {
            "windows": len(w),
            "coverage90": float(cov.mean()),
            "by speed": bins,
            "forecast": dict(vars(model.forecast)),
        }
    }


def main(argv=None) -> int:
    from navintent_torch.utils.paths import default_data_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("cv", "pf"), required=True)
    ap.add_argument("--scene", choices=SCENES, help="with --part pf")
    ap.add_argument("--max-windows", type=int, default=None, help="with --part pf: at most this many windows")
    ap.add_argument("--data", default=None, help="the ETH/UCY folder (default ../shared/data/eth_ucy)")
    ap.add_argument("--out", default=None, help="also write the JSON here (must not exist)")
    args = ap.parse_args(argv)
    data = Path(args.data) if args.data else default_data_dir() / "eth_ucy"
    if not data.is_dir():
        raise SystemExit(f"ETH/UCY data not found at {data} (see shared/data/README.md)")
    if args.part == "pf" and args.scene is None:
        raise SystemExit("--part pf needs --scene")
    if args.max_windows is not None and args.max_windows < 1:
        raise SystemExit(f"--max-windows must be at least 1, got {args.max_windows}")
    if args.out and Path(args.out).exists():
        raise SystemExit(f"{args.out} exists; not overwritten")
    res = part_cv(data) if args.part == "cv" else part_pf(data, args.scene, args.max_windows)
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
