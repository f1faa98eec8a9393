"""Does the fit's validation coverage agree with the benchmark's on the same windows? (README,
"Choosing with a place held out", last item.)

    python experiments/coverage_estimators.py --fold hotel

For the leave-one-scene-out fold of ``--fold`` (its *test* scene is never read): the benchmark's
quick fit on the other scenes' files, then, on the very validation windows the fit chose its
spread on (the same seeded draw of the ``val/`` files), the fit's own forecast score (the
harness's particle KDE, the model's particles, every horizon of the criterion) beside the
benchmark's scores of the same model on the same windows (``pf_forecast`` with 300 and with 2000
samples, Trajectron++'s KDE and its 90 % HDR coverage at 4.8 s).

Prints JSON.
"""

from __future__ import annotations

import argparse
import json


def main(argv=None) -> int:
    from fold_validation import fold_arguments, fold_plan

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fold_arguments(ap)
    args = ap.parse_args(argv)

    from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol, make_windows
    from navintent_torch.evaluation.benchmark.runner import BenchmarkSettings, _scores, pf_forecast
    from navintent_torch.learn.fit_model import FitModelConfig, _forecast_score
    from navintent_torch.workflows.benchmark import _place_subsample, benchmark_fit_data, place_of, scene_model
    from navintent_torch.workflows.fit_model import QUICK_FIT

    plan, proto = fold_plan(args.data, args.fold), BenchmarkProtocol()
    val = [p for p in plan.train_files if p.parent.name == "val"]
    model = scene_model("fit", plan, h=proto.annotation_step, progress=False, fit_overrides=QUICK_FIT)
    cfg = FitModelConfig(**{**dict(episode=20, observed=8, seed=0, max_pieces=800), **QUICK_FIT})
    val_d = benchmark_fit_data(val, cfg.max_pieces, cfg.seed + 1)  # scene_model's validation draw
    fit_score = _forecast_score(model, val_d, cfg, cfg.episode, cfg.seed)
    w = make_windows(val, "fit", proto, cfg.seed + 1)  # the same windows, as benchmark_fit_data takes them
    if len(w) > cfg.max_pieces:
        file_places = [place_of(f) for f in w.files]
        w = w.index(_place_subsample([file_places[i] for i in w.file_index.tolist()], cfg.max_pieces,
                                     cfg.seed + 1, False))
    if w.names() != list(val_d.names):
        raise SystemExit("the benchmark's windows are not the fit's validation windows")
    obs, truth = w.observed.double(), w.xy[:, proto.n_obs:].double()
    out = {"fold": args.fold, "windows": len(w), "fit's validation score": fit_score, "benchmark": {}}
    for n in (300, 2000):
        settings = BenchmarkSettings(n_samples=n)
        point, samples = pf_forecast(obs.float(), w.seeds, model, proto, settings)
        sc = _scores(point, samples, truth, w.seeds, settings)
        out["benchmark"][f"{n} samples"] = {"ade": float(sc["ade"].mean()), "nll@4.8s": float(sc["nll_final"].mean()),
                                            "coverage90@4.8s": float(sc["coverage90"].mean())}
    print(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
