"""The learned value residual against the TTR-only model (and WA-CA, CV) on held-out real data.

    # SFU-Store-Nav: fitted on the first 70 % of the recording, scored on the last 30 %
    python experiments/residual_eval.py --dataset sfu-store-nav --residual checkpoints/residual-sfu.pt \
        --methods pf,pf+residual,waca,cv --split 0.7 --stride 1 --seeds 0,1,2 --out results/residual_sfu

    # ETH/UCY: fitted on the other scenes (``navintent fit-residual --dataset eth-ucy --holdout SCENE``),
    # scored on the held-out scene with the literature protocol (8 observed, 12 predicted steps)
    python experiments/residual_eval.py --dataset eth-ucy --holdout crowds_zara01 \
        --residual checkpoints/residual-eth-zara01.pt --out results/residual_eth_zara01

For every seed, :func:`navintent_torch.evaluation.harness.evaluate` runs every method online along the
held-out tracks with ``extra_policies={"pf+residual": ResidualPolicy(...)}`` (the same PF, with
its own filter, on ``Q_TTR + r_phi``). Reported (``residual_report.json`` / ``.md`` in ``--out``,
plus each seed's ``results.json`` / figures):

* NLL, ADE and 90 % coverage at every horizon for every method (mean over seeds, with the
  seed-to-seed standard deviation), and the change pf+residual - pf;
* the log-likelihood of the observed controls with and without the residual, on the held-out
  data and on the data it was fitted on (to show overfitting), in two forms:
  *online*: the one-step predictive log-likelihood under the online filter (causal; the
  filter's own goal particles), and, for SFU-Store-Nav, *offline*: the window mixture over
  goal candidates that the fit maximises (candidates: hindsight stops of the training part).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _per_control(ll: torch.Tensor, n: int) -> float:
    return float(ll.sum()) / max(n, 1)


def control_likelihoods(policies: dict, parts: dict, cfg, seeds: list, offline: dict | None, progress: bool) -> dict:
    """Online (mean and sd over the filter seeds) and offline nats per control of each policy on each part."""
    from navintent_torch.learn.likelihood import marginal_control_log_likelihood, online_control_log_likelihood

    out = {}
    for part, d in parts.items():
        n = int((d.mask[:, :-1] & d.mask[:, 1:]).sum())
        row = {"n_controls": n}
        for name, pol in policies.items():
            vals = [
                _per_control(
                    online_control_log_likelihood(
                        pol, d.states, d.controls, d.mask, cfg, generator=sd, progress=progress
                    ),
                    n,
                )
                for sd in seeds
            ]
            row[f"online/{name}"] = statistics.fmean(vals)
            row[f"online/{name} (sd over seeds)"] = statistics.stdev(vals) if len(vals) > 1 else 0.0
            if offline is not None and part in offline:
                w = offline[part]
                row[f"offline/{name}"] = _per_control(marginal_control_log_likelihood(pol, w, cfg), w.n_controls)
        out[part] = row
    return out


def histogram_reference(parts: dict, fit_part: str, controls_set: torch.Tensor) -> dict:
    """Nats per control of a state-independent categorical over the control grid (soft counts of the
    fitted-on part's controls, add-one smoothing): how much a plain control histogram explains."""
    from navintent_torch.inference.controls import control_grid, interpolation_weights

    omegas, accels = control_grid(controls_set)
    U = controls_set.shape[0]

    def flat(d):
        cm = d.mask[:, :-1] & d.mask[:, 1:]
        return d.controls[cm].to(controls_set.dtype)

    idx, w = interpolation_weights(flat(parts[fit_part]), omegas, accels)
    counts = torch.ones(U, dtype=controls_set.dtype).index_add_(0, idx.reshape(-1), w.reshape(-1))
    logp = torch.log(counts / counts.sum())
    out = {}
    for name, d in parts.items():
        i, ww = interpolation_weights(flat(d), omegas, accels)
        out[name] = float(torch.logsumexp(logp[i] + torch.log(ww), -1).mean())
    return out


def _mean_sd(vals):
    vals = [v for v in vals if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not vals:
        return None, None
    return statistics.fmean(vals), (statistics.stdev(vals) if len(vals) > 1 else 0.0)


def summarize(runs: list[dict]) -> dict:
    """Mean and seed-to-seed sd of every (method, metric, horizon), and pf+residual - pf per seed."""
    hs = runs[0]["horizons"]
    methods = list(runs[0]["methods"])
    table = {}
    for m in methods:
        table[m] = {}
        for key in ("nll", "ade", "fde", "coverage90"):
            table[m][key] = {h: _mean_sd([r["methods"][m][key][h] for r in runs]) for h in hs}
    delta = {}
    if "pf" in methods and "pf+residual" in methods:
        for key in ("nll", "ade", "fde", "coverage90"):
            delta[key] = {}
            for h in hs:
                d = [
                    r["methods"]["pf+residual"][key][h] - r["methods"]["pf"][key][h]
                    for r in runs
                    if r["methods"]["pf"][key][h] is not None and r["methods"]["pf+residual"][key][h] is not None
                ]
                delta[key][h] = _mean_sd(d)
    return {"horizons": hs, "methods": table, "delta": delta, "n": runs[0]["methods"][methods[0]]["n"]}


def markdown(report: dict) -> str:
    s = report["summary"]
    hs = s["horizons"]

    def f(ms, nd=3):
        m, sd = ms
        if m is None:
            return "—"
        return f"{m:.{nd}f}" if not sd else f"{m:.{nd}f} ± {sd:.{nd}f}"

    lines = [
        f"### {report['dataset']}: value residual ({len(report['seeds'])} seed(s): {report['seeds']}; "
        f"mean ± seed-to-seed sd)",
        "",
        f"Residual: `{report['residual']}` (table {report['table_key']}); scored predictions per horizon: {s['n']}",
        "",
    ]
    for key, label in (("nll", "NLL (nats)"), ("ade", "ADE (m)"), ("coverage90", "90% coverage")):
        lines.append(f"| {label} | " + " | ".join(f"{h} s" for h in hs) + " |")
        lines.append("|---|" + "---|" * len(hs))
        for m, r in s["methods"].items():
            lines.append(f"| {m} | " + " | ".join(f(r[key][h]) for h in hs) + " |")
        if s["delta"]:
            lines.append("| **pf+residual − pf** | " + " | ".join(f(s["delta"][key][h]) for h in hs) + " |")
        lines.append("")
    ll = report["control_log_likelihood"]
    lines.append(
        "| control log-likelihood (nats / control, higher is better) | controls | "
        + " | ".join(k for k in next(iter(ll.values())) if k != "n_controls")
        + " |"
    )
    cols = [k for k in next(iter(ll.values())) if k != "n_controls"]
    lines.append("|---|---|" + "---|" * len(cols))
    for part, row in ll.items():
        lines.append(f"| {part} | {row['n_controls']} | " + " | ".join(f"{row[k]:.3f}" for k in cols) + " |")
    lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="sfu-store-nav", choices=["sfu-store-nav", "eth-ucy"])
    ap.add_argument("--data", default=None, help="default ../shared/data/<dataset>")
    ap.add_argument("--residual", required=True, help="checkpoint from navintent fit-residual")
    ap.add_argument("--methods", default="pf,pf+residual,waca,cv")
    ap.add_argument("--split", type=float, default=0.7, help="SFU: scored part = after the first SPLIT")
    ap.add_argument("--holdout", default=None, help="ETH/UCY: the held-out scene (file stem)")
    ap.add_argument(
        "--horizons",
        default=None,
        help="seconds, comma-separated (default: 0.2,0.6,1.2,2.4,4.8 for SFU; 0.4, 0.8, ..., 4.8 for ETH/UCY)",
    )
    ap.add_argument("--stride", type=int, default=5, help="SFU: score every STRIDE steps")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--particles", type=int, default=200)
    ap.add_argument("--seeds", default="0", help="comma-separated evaluation seeds")
    ap.add_argument(
        "--goal-seed",
        default="rings",
        choices=["rings", "train"],
        help="initial goal particles (rings: the filter's default, as in the online likelihood and the fit)",
    )
    ap.add_argument("--max-windows", type=int, default=100, help="ETH/UCY: windows scored (evenly spread)")
    ap.add_argument("--window-stride", type=int, default=10, help="ETH/UCY: steps between window starts")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--out", default="results/residual_eval")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    progress = not args.quiet

    from navintent_torch.data import load_dataset, load_paired, split_tracks_by_time
    from navintent_torch.evaluation.harness import EvalConfig, EvalData, evaluate, literature_windows
    from navintent_torch.evaluation.report import write_report
    from navintent_torch.inference.filter import FilterConfig
    from navintent_torch.learn.residual import ResidualPolicy
    from navintent_torch.learn.windows import control_windows, hindsight_stops, pool_goals
    from navintent_torch.workflows.evaluate import _policy, load_eval_data

    t_start = time.perf_counter()
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    out = Path(args.out)
    h = 0.4 if args.dataset == "eth-ucy" else 0.2
    policy = _policy(args.preset, progress, h=h)
    rpol = ResidualPolicy.from_checkpoint(args.residual, policy.q)  # refuses another table / step / controls
    fit_split = rpol.info.get("meta", {}).get("split", {})
    offline = None
    if args.dataset == "sfu-store-nav":
        root = Path(args.data) if args.data else DATA / "sfu_store_nav"
        fitted_on = float(fit_split.get("fit_fraction", args.split))
        if fit_split.get("kind") == "time" and abs(fitted_on - args.split) > 1e-9:
            raise SystemExit(
                f"the residual was fitted on the first {fitted_on:.0%}, not {args.split:.0%}: "
                f"scoring would include data it was fitted on"
            )
        d, tr, info = load_eval_data("sfu-store-nav", str(root), None, args.split, policy, 0, seeds[0], progress)
        hs = tuple(float(x) for x in (args.horizons or "0.2,0.6,1.2,2.4,4.8").split(","))
        cfg_kw = dict(warmup=args.warmup, stride=args.stride)
        # control likelihoods: held-out part (causal, as scored) and the fitted-on part (causal)
        obs, truth = load_paired("sfu-store-nav", root)
        o_fit, o_test = split_tracks_by_time(obs.tracks, args.split)
        t_fit, t_test = split_tracks_by_time(truth.tracks, args.split)
        parts = {
            "held-out (last 30 %)" if abs(args.split - 0.7) < 1e-9 else "held-out": d,
            "fitted on (first 70 %)" if abs(args.split - 0.7) < 1e-9 else "fitted on": EvalData.from_tracks(
                o_fit, t_fit, dataset="sfu-store-nav"
            ),
        }
        stops = pool_goals(torch.cat([hindsight_stops(t.states, t.h) for t in t_fit]), 32)
        win = int(fit_split.get("window", 25))
        offline = {
            list(parts)[0]: control_windows(o_test, win, goals=stops.to(policy.controls.dtype)),
            list(parts)[1]: control_windows(o_fit, win, goals=stops.to(policy.controls.dtype)),
        }
    else:
        root = Path(args.data) if args.data else DATA / "eth_ucy"
        if not args.holdout:
            raise SystemExit("--holdout SCENE is required for eth-ucy")
        if fit_split.get("holdout") != args.holdout:
            raise SystemExit(
                f"the residual was fitted with holdout {fit_split.get('holdout')!r}, not "
                f"{args.holdout!r}: the scored scene may be in its training data"
            )
        files = sorted(p for p in root.iterdir() if p.suffix == ".txt" and p.is_file())
        test = [p for p in files if p.stem == args.holdout]
        if not test:
            raise SystemExit(f"no scene {args.holdout!r} in {root}")
        obs, truth = load_paired("eth-ucy", test[0])
        train_tracks = []
        for other in files:
            if other != test[0]:
                train_tracks += load_dataset("eth-ucy", other).tracks
        d = literature_windows(
            EvalData.from_tracks(obs.tracks, truth.tracks, dataset=f"eth-ucy/{args.holdout}"),
            8,
            12,
            stride=args.window_stride,
        )
        if d.batch_size > args.max_windows:
            d = d.index(torch.linspace(0, d.batch_size - 1, args.max_windows).round().long())
        tr = EvalData.from_tracks(train_tracks, dataset="eth-ucy/train")
        info = {"scene": str(test[0]), "train_scenes": [p.stem for p in files if p != test[0]]}
        hs = (
            tuple(float(x) for x in args.horizons.split(","))
            if args.horizons
            else tuple(round(0.4 * k, 6) for k in range(1, 13))
        )
        cfg_kw = dict(warmup=7, stride=10_000)
        # fitted-on sample: the same protocol's windows from the training scenes (evenly spread)
        fit_o, fit_t = [], []
        for other in files:
            if other != test[0]:
                o, t = load_paired("eth-ucy", other)
                fit_o += o.tracks
                fit_t += t.tracks
        fit_w = literature_windows(
            EvalData.from_tracks(fit_o, fit_t, dataset="eth-ucy/train"), 8, 12, stride=args.window_stride
        )
        fit_w = fit_w.index(
            torch.linspace(0, fit_w.batch_size - 1, min(fit_w.batch_size, args.max_windows)).round().long()
        )
        parts = {f"held-out scene {args.holdout}": d, "fitted-on scenes (sample)": fit_w}

    runs = []
    for seed in seeds:
        cfg = EvalConfig(
            horizons=hs, methods=methods, n_particles=args.particles, seed=seed, goal_seed=args.goal_seed, **cfg_kw
        )
        with torch.no_grad():
            res = evaluate(
                d,
                policy,
                cfg,
                train=tr,
                extra_policies={"pf+residual": rpol},
                progress=progress,
                heatmap_dir=out / f"seed{seed}",
            )
        res["data"] = info
        res["table"] = {"preset": args.preset, "key": policy.q.table.settings.key()}
        res["residual"] = args.residual
        runs.append(write_report(res, out / f"seed{seed}"))
        print(f"[residual_eval] seed {seed} done ({time.perf_counter() - t_start:.0f} s)", flush=True)

    fcfg = FilterConfig()
    ll = control_likelihoods({"pf": policy, "pf+residual": rpol}, parts, fcfg, seeds, offline, progress)
    hist_ref = histogram_reference(parts, list(parts)[1], policy.controls)
    for part in ll:
        ll[part]["histogram (reference)"] = hist_ref[part]
    report = {
        "dataset": args.dataset,
        "residual": args.residual,
        "table_key": policy.q.table.settings.key(),
        "seeds": seeds,
        "summary": summarize(runs),
        "control_log_likelihood": ll,
        "residual_fit": rpol.info.get("meta", {}).get("final_losses"),
        "fit_split": fit_split,
        "seconds": round(time.perf_counter() - t_start, 1),
        "notes": {
            "online": "mean over controls of log sum_h w_t(h) P(u_t | z_t; h), belief from the past only "
            "(the filter's default goal particles around the person); mean over the filter "
            "seeds (the evaluation seeds), with the seed-to-seed sd",
            "offline": "window mixture over hindsight-stop candidates of the training part "
            "(the fit criterion); SFU only",
            "histogram (reference)": "a state-independent categorical over the 35 grid controls fitted "
            "on the fitted-on part (soft counts): not a predictor, a yardstick "
            "for how much of the gain is the marginal control statistics",
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "residual_report.json").write_text(json.dumps(report, indent=2))
    md = markdown(report)
    (out / "residual_report.md").write_text(md)
    print(md)
    print(f"wrote {out}/residual_report.json and .md ({report['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
