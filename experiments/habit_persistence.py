"""The validation check behind the habit's persistence (README, "The human model").

    python experiments/habit_persistence.py --fold hotel [--windows 600]

For the leave-one-scene-out fold of ``--fold`` (the fold's *test* scene is never read): the quick
fit of ``navintent benchmark --quick-fit`` on the other scenes' ``train/`` files, then, on
``--windows`` evenly spread windows of their ``val/`` files, the particle forecast (1000 particles,
the benchmark's scores) with a Markov habit counted on the same training tracks at persistence
lambda = 0, 0.25, 0.5, 0.75, 1 (lambda = 0 forecasts as the state-free prior), every other part and
the spread as the fit chose them, beside the fit itself and constant velocity. ADE/FDE (m), KDE-NLL
and NLL at 4.8 s (nats), coverage90 at 4.8 s.

Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace


def main(argv=None) -> int:
    from fold_validation import fold_arguments

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fold_arguments(ap, windows=600)
    ap.add_argument("--persistences", default="0,0.25,0.5,0.75,1")
    args = ap.parse_args(argv)

    from fold_validation import fold_validation

    from navintent_torch.evaluation.benchmark.protocol import make_windows
    from navintent_torch.evaluation.benchmark.runner import (
        BenchmarkConfig,
        _scores,
        cv_forecast,
        fit_cv_spread,
        pf_forecast,
    )
    from navintent_torch.inference.human_model import HumanModel
    from navintent_torch.learn.fit_model import _observed_mask
    from navintent_torch.learn.habit import fit_habit
    from navintent_torch.model.habit import HabitConfig
    from navintent_torch.model.policy import BoltzmannPolicy
    from navintent_torch.workflows.benchmark import benchmark_habit_data

    lams = [float(x) for x in args.persistences.split(",")]
    f = fold_validation(args.data, args.fold, args.windows)
    proto, train, w, model, obs, truth = f.protocol, f.train, f.windows, f.model, f.obs, f.truth
    settings = BenchmarkConfig(n_samples=1000)

    def score(point, samples):
        s = _scores(point, samples, truth, w.seeds, settings)
        return {k: float(s[k].mean()) for k in ("ade", "fde", "kde_nll", "nll_final", "coverage90")}

    out = {"fold": args.fold, "val_windows": len(w), "fit": model.info["fit"]["chosen"], "rows": {}}
    out["rows"]["cv"] = score(
        *cv_forecast(
            obs, w.seeds, fit_cv_spread(make_windows(train, "train", proto, 0), proto), proto, settings.n_samples
        )
    )
    out["rows"]["fit"] = score(*pf_forecast(obs, w.seeds, model, proto, settings))
    hs = model.policy.habit.settings
    hab = benchmark_habit_data(train, 8000, 0)
    for lam in lams:  # a handful of settings, each a whole batched forecast
        mk = HabitConfig(
            "markov", speed_edges=hs.speed_edges, pseudo_count=hs.pseudo_count, floor=hs.floor, persistence=lam
        )
        hp = fit_habit(hab.states, hab.controls, _observed_mask(hab), model.policy.q.controls, mk)
        m = HumanModel(BoltzmannPolicy(model.policy.q, habit=hp), model.config, replace(model.forecast), name="lambda")
        out["rows"][f"markov persistence {lam:g}"] = score(*pf_forecast(obs, w.seeds, m, proto, settings))
        print(f"[habit_persistence] {args.fold} lambda {lam:g} done", file=sys.stderr, flush=True)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
