"""The check behind leaving the habit's EM and the cell jitter out of the default fit (README,
"What did not help").

    python experiments/habit_em.py --fold hotel [--em 10]

For the leave-one-scene-out fold of ``--fold`` (its *test* scene is never read), on the other
scenes' files only: the benchmark's quick fit (``scene_model("fit", plan, fit_overrides=QUICK_FIT)``,
what ``navintent benchmark --model fit --quick-fit`` fits), and the same fit with the habit counted
by ``--em`` EM iterations on the interpolated likelihood (``habit_em_iterations=(EM,)``), with the
cell jitter among the spread's candidates (``cell_jitters=(False, True)``), and with both. Per fit: the habit's
held-out log-likelihood of the smoothed ``val/`` controls under ``p0`` alone (nats per control),
the filter's one-step likelihood of the causal ``val/`` pieces' controls, and the fit's own
validation forecast scores (forecast NLL over the horizons, coverage90 per horizon, ADE over the
path), with what each fit chose.

Prints JSON.
"""

from __future__ import annotations

import argparse
import json


def main(argv=None) -> int:
    from fold_validation import fold_arguments

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    fold_arguments(ap)
    ap.add_argument("--em", type=int, default=10, help="EM iterations of the habit's counts in the second fit")
    args = ap.parse_args(argv)
    if args.em < 1:
        raise SystemExit(f"--em must be at least 1, got {args.em}")

    from fold_validation import fold_plan

    from navintent_torch.workflows.benchmark import scene_model
    from navintent_torch.workflows.fit_model import QUICK_FIT

    plan = fold_plan(args.data, args.fold)
    out = {"fold": args.fold, "fits": {}}
    variants = {
        "quick fit": {},
        f"habit EM x{args.em}": dict(habit_em_iterations=(args.em,)),
        "cell jitter candidate": dict(cell_jitters=(False, True)),
        f"habit EM x{args.em} + cell jitter candidate": dict(
            habit_em_iterations=(args.em,), cell_jitters=(False, True)
        ),
    }
    for name, extra in variants.items():
        model = scene_model("fit", plan, h=0.4, progress=False, fit_overrides=dict(QUICK_FIT, **extra))
        rec = model.info["fit"]
        habit = next(s for s in rec["steps"] if s["part"] == "habit")
        out["fits"][name] = {
            "habit_val_ll": max(c["val_ll"] for c in habit["candidates"]),
            "filter_control_ll": rec["validation"]["control_ll"],
            "forecast": rec["validation"]["forecast"],
            "chosen": rec["chosen"],
        }
    print(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
