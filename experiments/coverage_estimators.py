"""Does the fit's validation coverage agree with the benchmark's on the same windows? (README,
"Choosing with a place held out", last item.)

    python experiments/coverage_estimators.py --fold hotel [--windows 800]

For the leave-one-scene-out fold of ``--fold`` (its *test* scene is never read): the benchmark's
quick fit on the other scenes' files, then, on ``--windows`` validation windows drawn as the fit
draws its own (the same seeded draw of the ``val/`` files; the quick fit itself validates on
150), three 90 % coverages at 4.8 s:

* the fit's forecast score (the harness: the model's particles, its particle KDE);
* the benchmark's scoring of the same model (``pf_forecast``, 300 and 2000 samples, Trajectron++'s
  KDE with a 64-draw region threshold);
* the harness's estimator on the benchmark's 2000 samples (the estimator alone, the samples the same).

Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import math


def main(argv=None) -> int:
    from fold_validation import fold_arguments, fold_plan

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fold_arguments(ap, windows=800)
    args = ap.parse_args(argv)
    if args.windows < 1:
        raise SystemExit(f"--windows must be at least 1, got {args.windows}")

    import torch

    from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol
    from navintent_torch.evaluation.benchmark.runner import BenchmarkConfig, _scores, pf_forecast
    from navintent_torch.evaluation.metrics import coverage
    from navintent_torch.inference.predictions import ParticlePrediction
    from navintent_torch.learn.fit_model import FitModelConfig, _forecast_score
    from navintent_torch.workflows.benchmark import benchmark_fit_data, benchmark_fit_windows, scene_model
    from navintent_torch.workflows.fit_model import QUICK_FIT

    plan, proto = fold_plan(args.data, args.fold), BenchmarkProtocol()
    val = [p for p in plan.train_files if p.parent.name == "val"]
    model = scene_model("fit", plan, h=proto.annotation_step, progress=False, fit_overrides=QUICK_FIT)
    cfg = FitModelConfig(
        **{**dict(episode=20, observed=8, seed=0, max_pieces=800), **QUICK_FIT, "max_pieces": args.windows}
    )
    val_d = benchmark_fit_data(val, cfg.max_pieces, cfg.seed + 1)  # scene_model's validation draw, resized
    fit_score = _forecast_score(model, val_d, cfg, cfg.episode, cfg.seed)
    w = benchmark_fit_windows(val, cfg.max_pieces, cfg.seed + 1, proto)  # the windows val_d is made of
    if w.names() != list(val_d.names):
        raise SystemExit("the benchmark's windows are not the fit's validation windows")
    obs, truth = w.observed.double(), w.xy[:, proto.n_obs :].double()
    out = {"fold": args.fold, "windows": len(w), "fit's validation score": fit_score, "benchmark": {}}
    for n in (300, 2000):
        settings = BenchmarkConfig(n_samples=n)
        point, samples = pf_forecast(obs.float(), w.seeds, model, proto, settings)
        sc = _scores(point, samples, truth, w.seeds, settings)
        out["benchmark"][f"{n} samples"] = {
            "ade": float(sc["ade"].mean()),
            "nll@4.8s": float(sc["nll_final"].mean()),
            "coverage90@4.8s": float(sc["coverage90"].mean()),
        }
    x = samples[:, :, -1].double()  # the 2000 samples at 4.8 s, as equally weighted particles
    particles = ParticlePrediction(
        torch.cat([x, torch.zeros_like(x)], -1), torch.full(x.shape[:2], -math.log(x.shape[1]), dtype=torch.float64)
    )
    out["harness estimator on the benchmark's samples"] = [
        float(coverage(particles, truth[:, -1], 0.9, n_samples=2000, generator=s).double().mean()) for s in (0, 1, 2)
    ]
    print(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
