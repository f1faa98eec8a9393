"""The diagnostic behind two of fit-model's design choices (README, "Not blind, said plainly").

    python experiments/habit_diagnostic.py --scene hotel [--windows 300]

On ``--windows`` evenly spread windows of the standard benchmark's *test* scene (which is why the
README says the benchmark figures are not blind), with everything else fitted on the other scenes'
``train/`` files:

1. the state-free habit prior counted on the causal front end's controls of benchmark windows
   (each window's tracker starts from rest) against one counted on the smoothed whole tracks:
   its mean acceleration (m/s^2) and share of accelerating controls;
2. the particle forecast's ADE/FDE (m, mean of 300 particles, last-step start) with the smoothed-track
   habit under beta in {0.1, 10} (the thesis's grid) and in {0, 1}, beside constant velocity.

Prints JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "eth_ucy"))
    ap.add_argument("--scene", default="hotel")
    ap.add_argument("--windows", type=int, default=300)
    args = ap.parse_args(argv)

    from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol, make_windows, plan_scenes
    from navintent_torch.evaluation.benchmark.runner import BenchmarkConfig, pf_forecast
    from navintent_torch.inference.filter import FilterConfig
    from navintent_torch.inference.human_model import ForecastConfig, HumanModel
    from navintent_torch.learn.habit import fit_habit
    from navintent_torch.model.habit import HabitConfig, HabitPrior
    from navintent_torch.model.policy import BoltzmannPolicy
    from navintent_torch.model.ttr import load_or_build
    from navintent_torch.model.value import QFunction
    from navintent_torch.workflows.benchmark import benchmark_fit_data, benchmark_habit_data

    plans, _ = plan_scenes(args.data, [args.scene])
    if not plans:
        raise SystemExit(f"scene {args.scene} not found in {args.data}")
    plan, proto = plans[0], BenchmarkProtocol()
    w = make_windows(plan.test_files, args.scene, proto, 0)
    w = w.index(torch.linspace(0, len(w) - 1, min(args.windows, len(w))).long())
    train = [p for p in plan.train_files if p.parent.name == "train"]
    q = QFunction(load_or_build(), h=proto.annotation_step)
    hs = HabitConfig(kind="state_free", pseudo_count=1.0)
    c = q.controls.double()
    out = {"scene": args.scene, "windows": len(w)}

    def summary(hp):
        p0 = hp.log_table.exp().reshape(-1, c.shape[0])[0]
        return {
            "mean_acceleration": float((p0 * c[:, 1]).sum()),
            "share_accelerating": float(p0[c[:, 1] > 0].sum()),
            "share_braking": float(p0[c[:, 1] < 0].sum()),
        }

    fd = benchmark_fit_data(train, 1500, 0)
    obs = torch.zeros_like(fd.mask)
    obs[:, : fd.n_obs] = True
    out["habit_from_windows"] = summary(fit_habit(fd.states.double(), fd.controls.double(), obs, c, hs))
    hd = benchmark_habit_data(train, 1500, 0)
    hp = fit_habit(hd.states.double(), hd.controls.double(), None, c, hs)
    out["habit_from_smoothed_tracks"] = summary(hp)

    truth = w.xy[:, proto.n_obs :]
    o = w.observed
    cv = o[:, -1:] + (o[:, -1] - o[:, -2])[:, None] * torch.arange(1, proto.n_pred + 1)[None, :, None]
    err = (cv - truth).norm(dim=-1)
    out["cv"] = {"ade": float(err.mean()), "fde": float(err[:, -1].mean())}
    pol = BoltzmannPolicy(q, habit=HabitPrior(hp.chain_log_table.float(), q.controls.float(), hs))
    for betas in ((0.1, 10.0), (0.0, 1.0)):
        m = HumanModel(pol, FilterConfig(betas=betas), ForecastConfig(start="last_step"))
        point, _ = pf_forecast(o.float(), w.seeds, m, proto, BenchmarkConfig(n_samples=300))
        e = (point.double() - truth).norm(dim=-1)
        out[f"pf_betas_{betas}"] = {"ade": float(e.mean()), "fde": float(e[:, -1].mean())}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
